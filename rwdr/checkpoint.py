"""Per-iteration checkpoints, so that a killed run continues exactly where it stopped.

A checkpoint holds everything the next iteration depends on: the controller head, the reducer,
the trainer hooks' counters and histories, and every random state (Python, NumPy, torch, and the
train and evaluation envs' own generators). It is written after the iteration's metrics row, to
``checkpoint.pt.tmp`` first and then renamed, so a kill never leaves half a file; the one before
it is kept as ``checkpoint.prev.pt``. Files hold only tensors and plain Python values, so they
load with ``torch.load(weights_only=True)``.
"""

from __future__ import annotations

import json
import os
import random
from pathlib import Path
from typing import Any

import numpy as np
import torch
from omegaconf import DictConfig, OmegaConf
from torchrl.trainers import TrainerHookBase

from rwdr.recorder import flatten, strict_json

CHECKPOINT = "checkpoint.pt"
PREVIOUS = "checkpoint.prev.pt"
FORMAT = 1
# Keys a resumed run may change: they do not alter what the next iteration computes.
# ``trials``: a trial computes the same in lockstep as alone (docs/method.md, "Trials in lockstep").
RESUMABLE_CHANGES = ("resume", "skip_finished", "iterations", "threads", "trials", "log.")


class CheckpointError(RuntimeError):
    """A checkpoint that cannot be used; the message names the file and what to do."""


# ------------------------------------------------------------------------------ random states
def global_rng_state() -> dict[str, Any]:
    """Python, NumPy and torch (CPU and CUDA) generator states, as tensors and plain values."""
    version, internal, gauss = random.getstate()
    kind, keys, position, has_gauss, cached = np.random.get_state()
    return {
        "python": [version, torch.tensor(internal, dtype=torch.int64), gauss],
        "numpy": [kind, torch.from_numpy(keys.astype(np.int64)), position, has_gauss, cached],
        "torch": torch.get_rng_state(),
        "cuda": torch.cuda.get_rng_state_all() if torch.cuda.is_available() else [],
    }


def set_global_rng_state(state: dict[str, Any]) -> None:
    version, internal, gauss = state["python"]
    random.setstate((version, tuple(internal.tolist()), gauss))
    kind, keys, position, has_gauss, cached = state["numpy"]
    np.random.set_state((kind, keys.numpy().astype(np.uint32), position, has_gauss, cached))
    torch.set_rng_state(state["torch"])
    if state["cuda"] and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


def env_rng_state(env) -> list[torch.Tensor] | None:
    """The env's own generator states, or None for envs that do not expose them."""
    getter = getattr(env, "rng_state", None)
    return getter() if callable(getter) else None


def set_env_rng_state(env, state: list[torch.Tensor] | None) -> bool:
    """Restore what :func:`env_rng_state` returned; False where the env cannot."""
    setter = getattr(env, "set_rng_state", None)
    if state is None or not callable(setter):
        return False
    setter(state)
    return True


# ------------------------------------------------------------------------------ files
def save_checkpoint(run_dir: Path, state: dict[str, Any]) -> Path:
    """Write ``state`` atomically to ``run_dir/checkpoint.pt``; the old one becomes ``.prev``."""
    path = run_dir / CHECKPOINT
    tmp = run_dir / f"{CHECKPOINT}.tmp"
    with open(tmp, "wb") as file:
        torch.save({"format": FORMAT, **state}, file)
        file.flush()
        os.fsync(file.fileno())
    if path.exists():
        os.replace(path, run_dir / PREVIOUS)
    os.replace(tmp, path)
    return path


def latest_checkpoint(run_dir: Path) -> Path | None:
    """``checkpoint.pt``, else ``checkpoint.prev.pt`` (a kill between the two renames)."""
    for name in (CHECKPOINT, PREVIOUS):
        if (run_dir / name).exists():
            return run_dir / name
    return None


def load_checkpoint(path: Path) -> dict[str, Any]:
    """Read a checkpoint with ``weights_only=True``; anything unreadable is a CheckpointError."""
    advice = "run with resume=false to start this run over"
    previous = path.with_name(PREVIOUS)
    if path.name == CHECKPOINT and previous.exists():
        advice = f"the previous checkpoint {previous} is kept: move it to {path} to resume from it"
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as error:  # truncated zip, not a torch file, unpickling refused, ...
        reason = str(error).splitlines()[0] if str(error) else type(error).__name__
        raise CheckpointError(f"{path} is not a readable checkpoint ({reason}); {advice}") from None
    if not isinstance(state, dict) or state.get("format") != FORMAT:
        found = state.get("format") if isinstance(state, dict) else type(state).__name__
        raise CheckpointError(f"{path}: format {found!r}, expected {FORMAT}; {advice}")
    missing = [key for key in ("iteration", "config", "modules", "rng") if key not in state]
    if missing:
        raise CheckpointError(f"{path} lacks {', '.join(missing)}; {advice}")
    return state


# ------------------------------------------------------------------------------ config check
def _comparable(flat: dict[str, Any], also: tuple[str, ...] = ()) -> dict[str, Any]:
    """The flattened config's keys that identify a run: all but ``RESUMABLE_CHANGES``, bar the
    keys in ``also``."""
    return {k: v for k, v in flat.items() if k in also or not k.startswith(RESUMABLE_CHANGES)}


def comparable_config(config: DictConfig, also: tuple[str, ...] = ()) -> dict[str, Any]:
    # strict_json: the form summary.json stores (NaN as null, tuples as lists)
    return _comparable(flatten(strict_json(OmegaConf.to_container(config, resolve=True))), also)


def _differences(before: dict[str, Any], now: dict[str, Any], keys) -> str:
    """``key=old (now new)`` for the first three keys that differ, and how many more; empty
    when none does."""
    changed = [k for k in sorted(keys) if before.get(k) != now.get(k)]
    shown = ", ".join(f"{k}={before.get(k)!r} (now {now.get(k)!r})" for k in changed[:3])
    more = f" and {len(changed) - 3} more" if len(changed) > 3 else ""
    return shown + more


def check_same_run(path: Path, stored: dict[str, Any], config: DictConfig) -> None:
    """A checkpoint only continues the run that wrote it: the same config, bar the keys in
    ``RESUMABLE_CHANGES``."""
    current = comparable_config(config)
    differences = _differences(stored, current, set(stored) | set(current))
    if differences:
        raise CheckpointError(
            f"{path} was written by another config: {differences}; resume with the same "
            "config, or use a new run folder"
        )


def check_finished_run(summary_path: Path, config: DictConfig) -> None:
    """``skip_finished``: the finished run in this folder must be the one asked for, the same
    config bar the keys in ``RESUMABLE_CHANGES`` and with the same ``iterations``; otherwise a
    skip would report another experiment under this one's name. Keys that only one side has
    (added or renamed by a later version of rwdr) are not compared, so a sweep resumed with
    newer code still skips what it finished."""
    try:
        stored = json.loads(summary_path.read_text()).get("config")
    except (OSError, ValueError, AttributeError) as error:
        raise CheckpointError(f"{summary_path} is not a readable summary ({error})") from None
    if not isinstance(stored, dict):
        raise CheckpointError(f"{summary_path} holds no config: cannot tell which run it is")
    before = _comparable(flatten(stored), also=("iterations",))
    now = comparable_config(config, also=("iterations",))
    differences = _differences(before, now, set(before) & set(now))
    if differences:
        raise CheckpointError(
            f"skip_finished: {summary_path.parent} holds a finished run of another config: "
            f"{differences}; use another run folder (or skip_finished=false to run it again)"
        )


# ------------------------------------------------------------------------------ trainer hook
class Checkpointer(TrainerHookBase):
    """After each iteration's log row: save the run's modules, hooks and random states.

    ``modules`` are saved by ``state_dict()`` (torch modules and the trainer hooks alike);
    ``envs`` contribute their generator states where they expose them. ``random``: the run's
    own Python, NumPy and torch streams (a trial in lockstep, ``rwdr.lockstep.TrialRandom``)
    instead of the global ones, in the same form.
    """

    def __init__(
        self, run_dir: Path, config: DictConfig, modules: dict, envs: dict, log, random=None
    ):
        self.run_dir = run_dir
        self.config = comparable_config(config)
        self.modules = modules
        self.envs = envs
        self.log = log  # the IterationLog: its iteration counter names the checkpoint
        self.random = random

    def state(self) -> dict[str, Any]:
        return {
            "iteration": self.log.iteration,
            "config": self.config,
            "modules": {name: module.state_dict() for name, module in self.modules.items()},
            "rng": {
                "global": global_rng_state() if self.random is None else self.random.state(),
                "envs": {name: env_rng_state(env) for name, env in self.envs.items()},
            },
        }

    def __call__(self, batch=None) -> None:
        save_checkpoint(self.run_dir, self.state())

    def restore(self, state: dict[str, Any]) -> list[str]:
        """Load ``state`` into the modules and generators; returns the envs left unrestored."""
        for name, module in self.modules.items():
            module.load_state_dict(state["modules"][name])
        if self.random is None:
            set_global_rng_state(state["rng"]["global"])
        else:
            self.random.set_state(state["rng"]["global"])
        stored = state["rng"]["envs"]
        return [name for name, env in self.envs.items() if not set_env_rng_state(env, stored[name])]

    def register(self, trainer, name: str = "checkpointer") -> None:
        """At ``post_steps_log``; use :func:`rwdr.hooks.register_hooks`, which puts it after
        the iteration's log."""
        trainer.register_op("post_steps_log", self)

    def state_dict(self) -> dict:
        return {}

    def load_state_dict(self, state_dict) -> None:
        pass
