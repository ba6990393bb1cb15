"""Item 9: one task=gym iteration against Gymnasium's own vector env stepping the same actions."""

from __future__ import annotations

import dataclasses
import time

import numpy as np
import torch

from rwdr.bench.common import Section, Sizes, median, run_config, spread, table, yes_no

GYM_ENV = "InvertedPendulum-v5"  # ends its episodes early: the collector resets rows often
TARGET = 1.5


def gym_config(sizes: Sizes):
    return run_config(
        "task=gym",
        f"task.id={GYM_ENV}",
        f"task.episodes={sizes.gym_episodes}",
        f"task.horizon={sizes.gym_horizon}",
    )


def _first_iteration(cfg, seed: int) -> tuple[float, float, np.ndarray, int]:
    """(collect seconds, refit seconds, the actions taken [B, T, a], samples refitted) of a
    fresh run's first iteration, through the objects ``python -m rwdr.train`` builds."""
    from rwdr.builders import build_learner, make_collector, seed_everything
    from rwdr.tasks import make_task

    seed_everything(seed)
    task = make_task(cfg.task, torch.device("cpu"))
    learner = build_learner(cfg, task, fresh=True)
    env = task.make_env(task.episodes, seed)
    collector = make_collector(env, learner.policy, task.episodes * task.horizon)
    try:
        start = time.perf_counter()
        batch = next(iter(collector))
        collected = time.perf_counter()
        with torch.no_grad():
            learner.stepper._refit(batch)
        refitted = time.perf_counter()
        actions = batch.get("action").numpy().copy()
    finally:
        collector.shutdown()
    return collected - start, refitted - collected, actions, learner.stepper.last["samples"]


def _gymnasium_steps(actions: np.ndarray, horizon: int, seed: int) -> float:
    """Seconds Gymnasium's SyncVectorEnv takes to step ``actions`` (clipped to the box, rows
    reset by Gymnasium itself as they end)."""
    import gymnasium as gym

    rows = actions.shape[0]
    vector = gym.vector.SyncVectorEnv(
        [lambda: gym.make(GYM_ENV, max_episode_steps=horizon)] * rows,
        autoreset_mode=gym.vector.AutoresetMode.SAME_STEP,
    )
    low, high = vector.single_action_space.low, vector.single_action_space.high
    clipped = np.clip(actions, low, high)
    vector.reset(seed=seed)
    start = time.perf_counter()
    for t in range(actions.shape[1]):
        vector.step(clipped[:, t])
    seconds = time.perf_counter() - start
    vector.close()
    return seconds


def _side_by_side(cfg, horizon: int, repeats: int):
    """(ours, collect, refit, theirs) seconds of ``repeats`` seeds, and the samples refitted."""
    ours, collect, refit, theirs, samples = [], [], [], [], 0
    for repeat in range(repeats):
        c, r, actions, samples = _first_iteration(cfg, repeat)
        collect.append(c)
        refit.append(r)
        ours.append(c + r)
        theirs.append(_gymnasium_steps(actions, horizon, repeat))
    return ours, collect, refit, theirs, samples


def item_gym(sizes: Sizes, repeats: int) -> Section:
    ours, collect, refit, theirs, samples = _side_by_side(
        gym_config(sizes), sizes.gym_horizon, repeats
    )
    ratio = median(ours) / median(theirs)
    more_rows = []
    for rows in sizes.gym_more_rows:
        cfg = gym_config(dataclasses.replace(sizes, gym_episodes=rows))
        o, _, _, t, _ = _side_by_side(cfg, sizes.gym_horizon, repeats)
        more_rows.append(
            [
                f"  the same with {rows} episodes (rows), s",
                f"{median(o):.3g} ({spread(o)})",
                f"{median(t):.3g} ({spread(t)})",
                f"{median(o) / median(t):.2f}x",
            ]
            + [""] * 2
        )
    rows = [
        [
            f"one iteration (collect + refit), s; {samples} samples refitted",
            f"{median(ours):.3g} ({spread(ours)})",
            f"{median(theirs):.3g} ({spread(theirs)})",
            f"{ratio:.2f}x",
            f"<= {TARGET}x",
            yes_no(ratio <= TARGET),
        ],
        ["  of which collection (TorchRL Collector, GymBatchEnv), s", f"{median(collect):.3g}"]
        + [""] * 4,
        ["  of which the refit (dual, reducer, controller), s", f"{median(refit):.3g}"] + [""] * 4,
        *more_rows,
    ]
    body = [
        f"{GYM_ENV}, {sizes.gym_episodes} episodes x {sizes.gym_horizon} steps, the start "
        "controller's first iteration, no evaluation, built as `python -m rwdr.train task=gym` "
        "builds it. Baseline: Gymnasium's `SyncVectorEnv` (autoreset `SAME_STEP`) stepping the "
        "same actions, clipped. The start controller's episodes last a few steps, so rows "
        "end and are reset at most collector steps; `GymBatchEnv` steps and resets them "
        "without `EnvBase`'s generic checks (the batches are TorchRL's own, entry for entry: "
        "`tests/test_gym.py`). What the ratio still measures is a cost per Collector step, "
        "not per row: the policy's TensorDict call, `step_mdp` and the Collector's storing, "
        "about as long as Gymnasium's stepping of 10 MuJoCo rows, so the ratio falls as rows "
        f'are added (docs/method.md, "Gymnasium tasks"). Medians of {repeats} seeds.',
        "",
        *table(["item", "measured", "baseline", "ratio", "target", "met?"], rows),
    ]
    return Section(
        "9. A Gymnasium iteration vs Gymnasium's vector env",
        body,
        f"{ratio:.2f}x Gymnasium's stepping ({'met' if ratio <= TARGET else 'not met'})",
        {"ratio": ratio},
    )
