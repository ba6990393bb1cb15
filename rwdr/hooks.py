"""What runs after each refit: :class:`IterationLog` (evaluation when due, the metrics.csv row,
TensorBoard and the convergence stop), called by the iteration
(:class:`rwdr.lockstep.LockstepIteration`) before the checkpoint, and :func:`run_summary`, the
summary.json of each trial of the run loop.
"""

from __future__ import annotations

import math
import sys
import time
from typing import TYPE_CHECKING

from tensordict import TensorDictBase
from torchrl.trainers import Trainer, TrainerHookBase

from rwdr.evaluate import evaluation_columns
from rwdr.recorder import namespaced_scalars

if TYPE_CHECKING:
    from rwdr.builders import Learner
    from rwdr.checkpoint import Checkpointer
    from rwdr.refit import RefitStepper


class IterationLog(TrainerHookBase):
    """After each refit: evaluate when due, write the row, stop on convergence."""

    def __init__(
        self,
        stepper: RefitStepper,
        evaluator,
        recorder,
        config,
        tensorboard=None,
        components=None,
        episode=None,
    ):
        self.stepper = stepper
        self.evaluator = evaluator  # () -> dict of eval metrics
        self.recorder = recorder  # MetricsCSV
        self.config = config
        self.tensorboard = tensorboard
        self.components = components  # (step) -> None, draws the reducer's components
        self.episode = episode  # (step) -> None, draws an evaluation episode
        self.iteration = 0
        self.env_steps = 0
        self.episodes = 0
        self.converged = False
        self.eval_history: list[float] = []
        self.last_row: dict = {}
        self.start_row: dict = {}  # row 0 (evaluate_start), when written
        # the share of the wall time a row's ``seconds`` counts: 1 / K for a trial of K in
        # lockstep, whose rows are K to an iteration (DDPG's trials count the same)
        self.time_share = 1.0
        self._clock = time.perf_counter()

    def __call__(self, batch: TensorDictBase | None = None):
        trainer: Trainer = self._trainer
        self.iteration += 1
        last = self.stepper.last
        self.env_steps += batch.numel()
        self.episodes += last["n_episodes"]
        kl = last.get("kl", math.nan)
        converged = (
            self.config.stop_on_convergence and math.isfinite(kl) and kl < self.config.kl_stop
        )
        final = converged or self.iteration >= self.config.iterations
        row = {
            "iteration": self.iteration,
            "env_steps": self.env_steps,
            "episodes": self.episodes,
            **last,
        }
        evaluated = self.iteration % self.config.eval.every == 0 or final
        if evaluated:
            row.update(self._evaluation())
            self.eval_history.append(row["eval_return"])
        row["seconds"] = (time.perf_counter() - self._clock) * self.time_share
        self._clock = time.perf_counter()
        self.recorder.write(row)
        self.last_row = row
        if self.tensorboard is not None:
            self._log_tensorboard(row, evaluated)
        if converged:
            self.converged = True
            trainer.request_stop(f"controller KL {kl:.3g} < {self.config.kl_stop}")
        elif self.iteration >= self.config.iterations:
            trainer.request_stop("iterations done")

    def evaluate_start(self, dims: int | None) -> dict:
        """Row 0: the controller before any refit, evaluated, so every curve shows its start."""
        row = {"iteration": 0, "env_steps": 0, "episodes": 0, "dims": dims}
        row.update(self._evaluation())
        row["seconds"] = (time.perf_counter() - self._clock) * self.time_share
        self._clock = time.perf_counter()
        self.recorder.write(row)
        self.start_row = row
        if self.tensorboard is not None:
            self.tensorboard.scalars(namespaced_scalars(row), 0)
            if self.components is not None:
                self.components(0)
        return row

    def _evaluation(self) -> dict:
        return evaluation_columns(self.evaluator())

    def _log_tensorboard(self, row: dict, evaluated: bool) -> None:
        step = row["env_steps"]
        self.tensorboard.scalars(namespaced_scalars(row), step)
        self.tensorboard.histograms(self.stepper.histograms(), step)
        every = self.config.log.components_every  # 0: at the evaluations only
        extra = every > 0 and self.iteration % every == 0
        if self.components is not None and (evaluated or extra or self.iteration == 1):
            self.components(step)
        video_every = self.config.log.video_every
        if self.episode is not None and evaluated and len(self.eval_history) % video_every == 0:
            self.episode(step)

    def register(self, trainer: Trainer, name: str = "iteration_log"):
        self._trainer = trainer
        trainer.register_op("post_steps_log", self)
        trainer.register_module(name, self)

    def state_dict(self):
        return {
            "iteration": self.iteration,
            "env_steps": self.env_steps,
            "episodes": self.episodes,
            "converged": self.converged,
            "eval_history": list(self.eval_history),
            "last_row": dict(self.last_row),
            "start_row": dict(self.start_row),
        }

    def load_state_dict(self, state_dict):
        for key, value in state_dict.items():
            setattr(self, key, value)


def summary_entries(
    start_row: dict,
    eval_history: list[float],
    last_row: dict,
    success_keys,
    **totals,
) -> dict:
    """summary.json's common numbers of a finished run, every run loop's (the config is added
    on writing): the start, final and best evaluations, then ``totals`` (dims, iterations,
    env_steps, converged, skipped, wall_seconds) and the final success rates."""
    return {
        "start_eval_return": start_row.get("eval_return"),
        "final_eval_return": eval_history[-1] if eval_history else None,
        "best_eval_return": max(eval_history) if eval_history else None,
        **totals,
        **{f"final_eval_{k}": last_row.get(f"eval_{k}") for k in success_keys},
    }


def run_summary(log: IterationLog, learner: Learner, success_keys, wall_seconds: float) -> dict:
    """A trial's summary.json numbers, with the learner's own entries after the common ones
    (PPO's updates)."""
    summary = summary_entries(
        log.start_row,
        log.eval_history,
        log.last_row,
        success_keys,
        dims=learner.dims,
        iterations=log.iteration,
        env_steps=log.env_steps,
        converged=log.converged,
        skipped=log.stepper.skipped_total,
        wall_seconds=wall_seconds,
    )
    if learner.summary is not None:
        summary.update(learner.summary(log))
    return summary


def restore_or_evaluate_start(
    checkpointer: Checkpointer, checkpoint, log: IterationLog, task_name: str, at_start: bool, dims
) -> None:
    """Before the first iteration: a resumed run restores its checkpoint (after the collector's
    first reset, which it discards), saying so where an env keeps no random state (the run is
    then not bit-identical to an uninterrupted one); a fresh run evaluates its start controller
    when ``eval.at_start`` asks for it, with ``dims`` features."""
    if checkpoint is not None:
        unrestored = checkpointer.restore(checkpoint)
        if unrestored:
            print(
                f"rwdr: the {' and '.join(unrestored)} env of task {task_name} keeps no "
                "random state: the resumed run is not bit-identical to an uninterrupted one",
                file=sys.stderr,
            )
    elif at_start:
        log.evaluate_start(dims)
