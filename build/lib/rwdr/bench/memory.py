"""Item 7: the peak memory of pixelworld runs and DDPG's replay buffer."""

from __future__ import annotations

import os
import subprocess
import sys
import tempfile
from pathlib import Path

import torch

from rwdr.bench.common import (
    ROOT,
    Section,
    Sizes,
    method_overrides,
    pixelworld_config,
    table,
    task_overrides,
    yes_no,
)
from rwdr.tasks import make_task


# --------------------------------------------------------------------------- 7. peak memory
def peak_rss_of_run(sizes: Sizes, method: str, folder: Path) -> float:
    """Peak resident memory (GB) of ``python -m rwdr.train`` run in a child process."""
    k = sizes.memory_iterations
    overrides = [
        f"+method={method}",
        *task_overrides(sizes),
        *method_overrides(sizes, method),
        f"iterations={k}",
        f"eval.every={k}",
        "log.tensorboard=false",
        "log.progress=false",
        f"hydra.run.dir={folder}",
    ]
    probe = (
        "import resource, subprocess, sys; "
        "subprocess.run(sys.argv[1:], check=True, stdout=subprocess.DEVNULL); "
        "print(resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss)"
    )
    out = subprocess.run(
        [sys.executable, "-c", probe, sys.executable, "-m", "rwdr.train", *overrides],
        capture_output=True,
        text=True,
        cwd=ROOT,
        env={**os.environ, "RL_LOGGING_LEVEL": "WARNING"},
        check=True,
    )
    return int(out.stdout.split()[-1]) / 1024**2  # ru_maxrss is in KiB on Linux


def ddpg_transition_bytes(sizes: Sizes) -> int:
    """Bytes one transition takes in the storage of the run's own DDPG replay buffer, in the
    dtypes it holds: the buffer of ``run_ddpg`` (its ``compact_observations`` decision) extended
    with a short real pixelworld rollout."""
    from rwdr.baselines.ddpg import (
        TRANSITION_KEYS,
        bytes_per_transition,
        compacts_observations,
        make_replay_buffer,
    )

    cfg = pixelworld_config(sizes, "+method=ddpg")
    cpu = torch.device("cpu")
    env = make_task(cfg.task, cpu).make_env(1, 0)
    transitions = env.rollout(8).reshape(-1).select(*TRANSITION_KEYS)
    compact = compacts_observations(cfg.baseline, cfg.task, env.observation_spec["observation"])
    buffer = make_replay_buffer(cfg.baseline, transitions.numel(), cpu, 0, compact)
    buffer.extend(transitions)
    return bytes_per_transition(buffer)


def ddpg_buffer_gb(sizes: Sizes, transition_bytes: int | None = None) -> float:
    """Bytes the DDPG replay storage fills over the protocol (min(buffer, all transitions)), from
    ``transition_bytes`` (default: :func:`ddpg_transition_bytes`), in GiB."""
    if transition_bytes is None:
        transition_bytes = ddpg_transition_bytes(sizes)
    cfg = pixelworld_config(sizes, "+method=ddpg")
    capacity = min(
        cfg.baseline.buffer_size, sizes.sweep_iterations * sizes.episodes * sizes.horizon
    )
    return capacity * transition_bytes / 1024**3


def item_memory(sizes: Sizes) -> Section:
    rows = []
    peaks = {}
    with tempfile.TemporaryDirectory() as tmp:
        for method in sizes.memory_runs:
            peaks[method] = peak_rss_of_run(sizes, method, Path(tmp) / method)
            rows.append(
                [
                    f"`python -m rwdr.train +method={method}` ({sizes.memory_iterations} it., "
                    "one evaluation), peak RSS",
                    f"{peaks[method]:.2f} GB",
                    "-",
                    "-",
                    f"<= {sizes.memory_limit_gb:g} GB",
                    yes_no(peaks[method] <= sizes.memory_limit_gb),
                ]
            )
    per_transition = ddpg_transition_bytes(sizes)
    buffer = ddpg_buffer_gb(sizes, per_transition)
    rows.append(
        [
            f"DDPG replay storage after {sizes.sweep_iterations} iterations ({per_transition} "
            "bytes a transition; computed, not measured)",
            f"{buffer:.2f} GB",
            "-",
            "-",
            f"<= {sizes.memory_limit_gb:g} GB",
            yes_no(buffer <= sizes.memory_limit_gb),
        ]
    )
    body = [
        "Peak resident set size of whole training processes (`ru_maxrss` of the child), "
        f"{sizes.episodes} x {sizes.horizon} batches and a {sizes.eval_episodes}-episode "
        "evaluation. rwPCA's peak does not grow with the iterations (each batch replaces the "
        "last); pre_pca streams its pretraining samples (`reducer.pretrain_samples`, 500,000 x "
        "441) into one covariance, a collected batch at a time, at the start. DDPG's replay "
        "storage (1e6 transitions, Lillicrap et al.) fills as the run goes, so a short run "
        "does not show it: its size is the bytes a transition takes in a real buffer (the "
        "run's own, extended with a short rollout) times the transitions it ends up holding. "
        "Without pixel noise the storage keeps observation and next observation as int8 "
        "image codes (`baseline.compact_observations=auto`, every write checked to round-trip "
        "exactly; sampling casts back to the same float32), 441 bytes each instead of 1,764.",
        "",
        *table(["item", "measured", "baseline", "ratio", "target", "met?"], rows),
    ]
    return Section(
        "7. Peak memory of a pixelworld run",
        body,
        ", ".join(f"{m} {gb:.2f} GB" for m, gb in peaks.items()) + f", DDPG buffer {buffer:.2f} GB",
        {"peaks": peaks},
    )
