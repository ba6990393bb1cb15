"""DDPG trials in the run loop (rwdr.train.run_trials; docs/method.md, "Baselines"): K seeds of
``baseline=ddpg`` in lockstep, a single run the K = 1 case. :class:`DDPGLockstep` sets them up
(one env of K row blocks, one :class:`rwdr.baselines.ddpg.LockstepDDPG`, a replay buffer and the
outputs per trial), :class:`DDPGIteration` is the iteration, the TorchRL Trainer's optimisation
step: replay, updates, critic check, evaluation when due, each trial's row.
"""

from __future__ import annotations

import time
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

import torch
from omegaconf import DictConfig
from tensordict import TensorDict, TensorDictBase
from torchrl.envs import InitTracker, TransformedEnv
from torchrl.trainers import OptimizationStepper

from rwdr.baselines import TRANSITION_KEYS
from rwdr.baselines.ddpg import (
    DDPG_COLUMNS,
    _tensorboard_scalars,
    compacts_observations,
    critic_check,
    make_lockstep_learner,
    make_replay_buffer,
)
from rwdr.builders import EVAL_SEED_OFFSET
from rwdr.evaluate import evaluate_trials, evaluation_columns
from rwdr.hooks import summary_entries
from rwdr.lockstep import lockstep_seed
from rwdr.recorder import open_run_outputs
from rwdr.refit import episode_batch
from rwdr.tasks import Task


@dataclass
class DDPGTrial:
    """One trial's folder (metrics.csv, TensorBoard, summary) and running totals."""

    seed: int
    folder: Path
    config: DictConfig
    metrics: object
    tensorboard: object
    env_steps: int = 0
    episodes: int = 0
    updates: int = 0
    update_seconds: float = 0.0
    eval_history: list = field(default_factory=list)
    start_row: dict = field(default_factory=dict)
    row: dict = field(default_factory=dict)
    stopped: bool = False
    failure: str | None = None  # DDPG has no per-trial failure path (docs/method.md)

    def write(self, row: dict, success_names: list[str]) -> None:
        self.row = row
        self.metrics.write(row)
        if self.tensorboard is not None:
            self.tensorboard.scalars(_tensorboard_scalars(row, success_names), row["env_steps"])


class DDPGLockstep:
    """K DDPG runs in lockstep as the run loop (:func:`rwdr.train.run_trials`) takes them.

    One env of K * ``task.episodes`` rows (block k seeded as trial k's env alone), one
    :class:`LockstepDDPG` (trial k's init and OU noise those of its single run), one replay
    buffer per trial (its own sampling generator), one evaluation of all K per evaluation
    point. Each trial writes what a single run writes, to its folder: trial k's numbers are
    those of the single run of its seed to float32 rounding (the same seeds twice: the same
    bits). The columns ``seconds`` and ``update_seconds`` and the summary's ``wall_seconds``
    hold a trial's share of the lockstep's time (1/K of it).
    """

    done = 0  # no resume: the replay buffer is not checkpointed

    def __init__(self, cfg: DictConfig, task: Task, pending: list, overrides: list[str]):
        b = self.baseline = cfg.baseline
        self.cfg, self.task = cfg, task
        device = torch.device(cfg.device)
        seeds = [trial.seed for trial in pending]
        self.count, self.rows = len(pending), task.episodes
        train_seed = lockstep_seed(seeds)
        self.train_env = TransformedEnv(
            task.make_env(self.count * self.rows, train_seed), InitTracker()
        )
        eval_seeds = [seed + EVAL_SEED_OFFSET for seed in seeds]
        self.eval_env = task.make_env(self.count * cfg.eval.episodes, lockstep_seed(eval_seeds))
        spec = self.train_env.action_spec_unbatched
        self.learner = make_lockstep_learner(b, seeds, task.n_features, spec, device)
        self.policy, self.loss = self.learner.exploration, self.learner.loss
        frames = self.rows * task.horizon
        self.frames = self.count * frames
        capacity = min(b.buffer_size, cfg.iterations * frames)
        compact = compacts_observations(b, cfg.task, self.train_env.observation_spec["observation"])
        self.buffers = [make_replay_buffer(b, capacity, device, s, compact) for s in seeds]
        self.warmup = max(b.batch_size, b.warmup_steps)
        self.success_names = list(task.success_keys)
        self.trials = []
        for trial in pending:
            files = open_run_outputs(
                trial.folder, trial.config, self.success_names, DDPG_COLUMNS, overrides=overrides
            )
            self.trials.append(DDPGTrial(trial.seed, trial.folder, trial.config, *files))
        self.iteration = DDPGIteration(self)
        self.label = f"{task.name} ddpg" + (f" x {self.count} trials" if self.count > 1 else "")
        self.clock = time.perf_counter()

    @contextmanager
    def running(self):
        """Subnormal floats flushed to 0 while it runs when ``baseline.flush_denormal`` (Adam's
        decaying moments otherwise slow every update several times over on x86 CPUs; the flag
        is process-wide, so it is switched back off after)."""
        flush = bool(self.baseline.flush_denormal)
        if flush:
            torch.set_flush_denormal(True)
        try:
            yield
        finally:
            if flush:
                torch.set_flush_denormal(False)

    def evaluate(self) -> list[dict]:
        evaluations = evaluate_trials(
            self.eval_env,
            self.learner.policy,
            self.task.horizon,
            self.count,
            self.task.success_keys,
        )
        return [evaluation_columns(evaluation) for evaluation in evaluations]

    def start(self) -> None:
        """Row 0 when ``eval.at_start``: the untrained actors, as for the REPS learner."""
        self.clock = time.perf_counter()
        if self.cfg.eval.at_start:
            evaluations = self.evaluate()
            seconds = (time.perf_counter() - self.clock) / self.count
            for trial, evaluation in zip(self.trials, evaluations, strict=True):
                trial.start_row = {"iteration": 0, "env_steps": 0, "episodes": 0}
                trial.start_row.update(dims=self.task.n_features, **evaluation, seconds=seconds)
                trial.metrics.write(trial.start_row)
            self.clock = time.perf_counter()

    def postfix(self) -> dict:
        returns = [trial.row["train_return"] for trial in self.trials]
        if self.count == 1:
            return dict(ret=f"{returns[0]:.1f}", q=f"{self.trials[0].row['q_initial']:.1f}")
        return dict(ret=f"{sum(returns) / len(returns):.1f}")

    def close(self) -> None:
        for trial in self.trials:
            trial.metrics.close()

    def summaries(self, wall: float) -> dict[int, dict]:
        """Each trial's summary.json numbers; the TensorBoard files closed."""
        summaries = {}
        for trial, buffer in zip(self.trials, self.buffers, strict=True):
            row = trial.row
            summaries[trial.seed] = {
                **summary_entries(
                    trial.start_row,
                    trial.eval_history,
                    row,
                    self.success_names,
                    dims=self.task.n_features,
                    iterations=row.get("iteration", 0),
                    env_steps=trial.env_steps,
                    converged=False,
                    skipped=0,
                    wall_seconds=wall / self.count,
                ),
                "updates": trial.updates,
                "seconds_per_update": trial.update_seconds / trial.updates
                if trial.updates
                else None,
                "buffer_transitions": len(buffer),
                "final_train_return": row.get("train_return"),
                **{
                    f"final_{k}": row.get(k)
                    for k in (
                        "q_pred",
                        "discounted_return",
                        "q_initial",
                        "discounted_return_initial",
                    )
                },
            }
            if trial.tensorboard is not None:
                trial.tensorboard.close()
        return summaries


class DDPGIteration(OptimizationStepper):
    """One DDPG iteration of every trial, as the TorchRL Trainer's optimisation step: each
    trial's first episodes of the batch into its replay buffer, ``round(updates_per_step *
    transitions)`` updates in lockstep, the critic check and, when due, the evaluation, then
    each trial's row."""

    def __init__(self, lockstep: DDPGLockstep):
        self.lockstep = lockstep
        self.iterations_done = 0

    def step(self, trainer, batch: TensorDictBase) -> TensorDictBase:
        run, task, b = self.lockstep, self.lockstep.task, self.lockstep.baseline
        cfg = run.cfg
        self.iterations_done += 1
        iteration = self.iterations_done
        blocks = batch.split(run.rows)
        episodes = [
            episode_batch(block, task.success_keys, task.refit_episodes) for block in blocks
        ]
        counts = []
        for trial, buffer, block, taken in zip(
            run.trials, run.buffers, blocks, episodes, strict=True
        ):
            transitions = taken.samples.select(*TRANSITION_KEYS)
            buffer.extend(transitions)
            trial.env_steps += block.numel()
            trial.episodes += taken.episode_returns.numel()
            n_updates = round(b.updates_per_step * transitions.numel())
            counts.append(0 if len(buffer) < run.warmup else n_updates)
        tick = time.perf_counter()
        stats = run.learner.train(run.buffers, counts)
        update_seconds = (time.perf_counter() - tick) / run.count
        with torch.no_grad():
            q = run.learner.q(batch.get("observation"), batch.get("action"))
        final = iteration >= cfg.iterations
        evaluations = None
        if iteration % cfg.eval.every == 0 or final:
            evaluations = run.evaluate()
        seconds = (time.perf_counter() - run.clock) / run.count
        run.clock = time.perf_counter()
        for k, trial in enumerate(run.trials):
            trial.updates += counts[k]
            trial.update_seconds += update_seconds
            row = {
                "iteration": iteration,
                "env_steps": trial.env_steps,
                "episodes": trial.episodes,
                "train_return": episodes[k].episode_returns.mean().item(),
                "dims": task.n_features,
                "eta": None,
                "kl": None,
                "skipped": 0,
                **{f"train_{name}": v for name, v in episodes[k].successes.items()},
                "updates": counts[k],
                "buffer": len(run.buffers[k]),
                "update_seconds": update_seconds,
                **critic_check(q.split(run.rows)[k], blocks[k], b.gamma),
                **stats[k],
            }
            if evaluations is not None:
                row.update(evaluations[k])
                trial.eval_history.append(row["eval_return"])
            row["seconds"] = seconds
            trial.write(row, run.success_names)
            trial.stopped = final
        return TensorDict()
