"""Item 9: one task=gym iteration against Gymnasium's own vector env stepping the same actions."""

from __future__ import annotations

import dataclasses
import time

import numpy as np
import torch

from rwdr.bench.common import Section, Sizes, median, run_config, spread, table, yes_no

GYM_ENV = "InvertedPendulum-v5"  # ends its episodes early: the collector resets rows often
TARGET = 1.5
# Both sides run on one thread, so the CPU time of this process is the work each does; on a
# shared machine its wall time also counts how long the other jobs held the cores.
CLOCK = time.process_time


def gym_config(sizes: Sizes):
    return run_config(
        "task=gym",
        f"task.id={GYM_ENV}",
        f"task.episodes={sizes.gym_episodes}",
        f"task.horizon={sizes.gym_horizon}",
    )


def _first_iteration(cfg, seed: int) -> tuple[float, float, float, np.ndarray, int]:
    """(collect CPU seconds, refit CPU seconds, their wall seconds, the actions taken [B, T, a],
    samples refitted) of a fresh run's first iteration, through the objects
    ``python -m rwdr.train`` builds."""
    from rwdr.builders import build_learner, make_collector, seed_everything
    from rwdr.tasks import make_task

    seed_everything(seed)
    task = make_task(cfg.task, torch.device("cpu"))
    learner = build_learner(cfg, task, fresh=True)
    env = task.make_env(task.episodes, seed)
    collector = make_collector(env, learner.policy, task.episodes * task.horizon)
    try:
        start, wall = CLOCK(), time.perf_counter()
        batch = next(iter(collector))
        collected = CLOCK()
        with torch.no_grad():
            learner.stepper._refit(batch)
        refitted, wall = CLOCK(), time.perf_counter() - wall
        actions = batch.get("action").numpy().copy()
    finally:
        collector.shutdown()
    return collected - start, refitted - collected, wall, actions, learner.stepper.last["samples"]


def _gymnasium_steps(actions: np.ndarray, horizon: int, seed: int) -> tuple[float, float]:
    """(CPU, wall) seconds Gymnasium's SyncVectorEnv takes to step ``actions`` (clipped to the
    box, rows reset by Gymnasium itself as they end)."""
    import gymnasium as gym

    rows = actions.shape[0]
    vector = gym.vector.SyncVectorEnv(
        [lambda: gym.make(GYM_ENV, max_episode_steps=horizon)] * rows,
        autoreset_mode=gym.vector.AutoresetMode.SAME_STEP,
    )
    low, high = vector.single_action_space.low, vector.single_action_space.high
    clipped = np.clip(actions, low, high)
    vector.reset(seed=seed)
    start, wall = CLOCK(), time.perf_counter()
    for t in range(actions.shape[1]):
        vector.step(clipped[:, t])
    seconds, wall = CLOCK() - start, time.perf_counter() - wall
    vector.close()
    return seconds, wall


def _replayed(cfg, actions: np.ndarray, seed: int, tensordicts: bool) -> float:
    """CPU seconds a fresh ``GymBatchEnv`` of the run's seed takes to step ``actions`` with no
    policy and no Collector: through ``step_and_maybe_reset`` (its TensorDicts), or, with
    ``tensordicts`` false, its rows alone (the Gymnasium envs and their numpy bookkeeping)."""
    from rwdr.tasks import make_task

    task = make_task(cfg.task, torch.device("cpu"))
    env = task.make_env(actions.shape[0], seed)
    td = env.reset()
    td = env.reset()  # as the Collector: built with a reset, and reset at each batch
    steps = torch.from_numpy(actions).unbind(1)
    start = CLOCK()
    if tensordicts:
        for action in steps:
            td.set("action", action)
            _, td = env.step_and_maybe_reset(td)
    else:
        for action in steps:
            env._step_rows(action)
            ended = env._terminated | env._truncated
            if ended.any():
                env._reset_rows(np.flatnonzero(ended))
    seconds = CLOCK() - start
    env.close()
    return seconds


def _side_by_side(cfg, horizon: int, repeats: int, rounds: int = 1, breakdown: bool = False):
    """CPU seconds of ``repeats`` seeds, run in turn: ours (collect + refit), collect, refit,
    theirs, and with ``breakdown`` the rows alone and the env's TensorDict steps; the wall
    seconds of ours and theirs; the samples refitted. Each seed runs ``rounds`` times a side,
    interleaved, and keeps each measurement's fastest round: a seed's run is deterministic,
    so a slower round only adds what other processes took of the caches and the cores
    (timeit's rule), which is what made single rounds' ratios move by 2x here."""
    keys = ("ours", "collect", "refit", "theirs", "rows", "env", "ours_wall", "theirs_wall")
    times: dict[str, list[float]] = {key: [] for key in keys}
    samples = 0
    for repeat in range(repeats):
        measured = []
        for _ in range(rounds):
            c, r, wall, actions, samples = _first_iteration(cfg, repeat)
            theirs, theirs_wall = _gymnasium_steps(actions, horizon, repeat)
            round_ = {
                "collect": c,
                "refit": r,
                "ours": c + r,
                "ours_wall": wall,
                "theirs": theirs,
                "theirs_wall": theirs_wall,
            }
            if breakdown:
                round_["rows"] = _replayed(cfg, actions, repeat, tensordicts=False)
                round_["env"] = _replayed(cfg, actions, repeat, tensordicts=True)
            measured.append(round_)
        for key in measured[0]:
            times[key].append(min(round_[key] for round_ in measured))
    return times, samples


def _compared(times: dict[str, list[float]], ours: str, theirs: str) -> list[str]:
    """Cells: ours and theirs as median (spread), and the ratio of the medians with the
    spread of the repeats' own ratios (each pair run in turn)."""
    o, t = times[ours], times[theirs]
    pairs = [a / b for a, b in zip(o, t, strict=True)]
    return [
        f"{median(o):.3g} ({spread(o)})",
        f"{median(t):.3g} ({spread(t)})",
        f"{median(o) / median(t):.2f}x (pairs {min(pairs):.2f}-{max(pairs):.2f})",
    ]


def item_gym(sizes: Sizes, repeats: int) -> Section:
    times, samples = _side_by_side(
        gym_config(sizes), sizes.gym_horizon, repeats, sizes.gym_rounds, breakdown=True
    )
    ours, theirs = times["ours"], times["theirs"]
    ratio = median(ours) / median(theirs)
    more_rows = []
    for rows in sizes.gym_more_rows:
        cfg = gym_config(dataclasses.replace(sizes, gym_episodes=rows))
        more, _ = _side_by_side(cfg, sizes.gym_horizon, repeats, sizes.gym_rounds)
        more_rows.append(
            [f"  the same with {rows} episodes (rows), CPU s", *_compared(more, "ours", "theirs")]
            + [""] * 2
        )
    rows = [
        [
            f"one iteration (collect + refit), CPU s; {samples} samples refitted",
            *_compared(times, "ours", "theirs"),
            f"<= {TARGET}x",
            yes_no(ratio <= TARGET),
        ],
        [
            "  of which collection (rwdr's Collector, GymBatchEnv), CPU s",
            f"{median(times['collect']):.3g}",
        ]
        + [""] * 4,
        [
            "  of which the refit (dual, reducer, controller), CPU s",
            f"{median(times['refit']):.3g}",
        ]
        + [""] * 4,
        [
            "  the iteration in wall-clock s (counts the other jobs on the cores too)",
            *_compared(times, "ours_wall", "theirs_wall"),
        ]
        + [""] * 2,
        *more_rows,
    ]
    # where a step goes: the same actions replayed, layer by layer (medians, per step)
    steps = sizes.gym_horizon
    per_step = {key: median(values) / steps * 1e6 for key, values in times.items()}
    layers = [
        ["Gymnasium's SyncVectorEnv stepping the actions (the baseline)", per_step["theirs"]],
        ["GymBatchEnv's rows alone (the envs, rwdr's checks, numpy bookkeeping)", per_step["rows"]],
        ["GymBatchEnv.step_and_maybe_reset (its TensorDicts added)", per_step["env"]],
        ["the Collector's batch (the policy and the storing added)", per_step["collect"]],
        ["the iteration (the refit added)", per_step["ours"]],
    ]
    breakdown = [
        [
            name,
            f"{us:.0f}",
            f"{us - previous:+.0f}" if index else "",
            f"{us / per_step['theirs']:.2f}x",
        ]
        for index, ((name, us), previous) in enumerate(
            zip(layers, [0.0] + [us for _, us in layers[:-1]], strict=True)
        )
    ]
    body = [
        f"{GYM_ENV}, {sizes.gym_episodes} episodes x {sizes.gym_horizon} steps, the start "
        "controller's first iteration, no evaluation, built as `python -m rwdr.train task=gym` "
        "builds it. Baseline: Gymnasium's `SyncVectorEnv` (autoreset `SAME_STEP`) stepping the "
        "same actions, clipped. The start controller's episodes last a few steps, so rows "
        "end and are reset at most collector steps. `GymBatchEnv` steps its rows, builds the "
        "next root and resets ended rows without `EnvBase`'s generic machinery, and rwdr's "
        "Collector (`RolloutCollector`) holds the policy fixed for a batch and runs TorchRL's "
        "loop without the options rwdr leaves off; its batches are TorchRL's own Collector's, "
        "entry for entry (`tests/test_gym.py`). What the ratio still measures is a cost per "
        "collected step, not per row, so the ratio falls as rows are added (docs/method.md, "
        f'"Gymnasium tasks"). Medians of {repeats} seeds, each seed timed as the fastest of '
        f"{sizes.gym_rounds} rounds a side, the sides interleaved; times are "
        "this process's CPU seconds (both sides run on one thread; on a shared machine wall "
        "time also counts the other jobs), the wall-clock ratio is given beside.",
        "",
        *table(["item", "measured", "baseline", "ratio", "target", "met?"], rows),
        "",
        f"Where a step goes ({sizes.gym_episodes} rows; CPU microseconds per step, medians of "
        "the same seeds; each layer replays the collected actions on a fresh env of the same "
        "seed, the Collector's and the iteration's rows are the timings above):",
        "",
        *table(["layer", "us per step", "added", "vs baseline"], breakdown),
    ]
    return Section(
        "9. A Gymnasium iteration vs Gymnasium's vector env",
        body,
        f"{ratio:.2f}x Gymnasium's stepping ({'met' if ratio <= TARGET else 'not met'})",
        {"ratio": ratio, "per_step_us": per_step},
    )
