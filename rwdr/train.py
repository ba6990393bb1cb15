"""``python -m rwdr.train task=pixelworld reducer=rwpca algo=reps seed=0``

Algorithm 1 of Parisi et al. (IROS 2017) on a TorchRL Trainer, in one run loop for ``trials=K``
seeds in lockstep, of which a single run is K = 1 (:func:`run_trials`): a Collector samples
the stochastic linear-Gaussian controllers on the batched task env, and each iteration
(:class:`rwdr.lockstep.LockstepIteration`) computes each trial's REPS/RWR weights, refits its
reducer on the complete features and its controller by weighted maximum likelihood on the
reduced ones, writes its row and its checkpoint. The PPO baseline runs in the same loop (K = 1),
DDPG in its own lockstep (:mod:`rwdr.baselines.ddpg`). Outputs go to the run's Hydra folder;
:mod:`rwdr.job` holds it and turns failures and signals into one line and an exit code.
"""

from __future__ import annotations

import contextlib
import math
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path

import hydra
import torch
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig
from threadpoolctl import threadpool_limits
from tqdm.std import tqdm

from rwdr.builders import (
    EVAL_SEED_OFFSET,
    Learner,
    build_learner,
    make_collector,
    make_iteration_hooks,
    make_trainer,
    seed_everything,
)
from rwdr.checkpoint import last_checkpoint_note
from rwdr.config import conf_dir, register_configs
from rwdr.errors import ERROR_FILE, report_config_errors
from rwdr.hooks import restore_or_evaluate_start, run_summary
from rwdr.job import Interrupted, interrupts_as_exceptions, run_job
from rwdr.lockstep import (
    EnvBlock,
    LockstepIteration,
    LockstepLog,
    LockstepPolicy,
    ProcessRandom,
    Trial,
    TrialFolder,
    TrialRandom,
    TrialsFailed,
    TrialStop,
    finished_summary,
    lockstep_policy,
    lockstep_seed,
    open_trials,
    resume_points,
)
from rwdr.recorder import open_run_outputs, progress_bar, write_summary
from rwdr.runfolder import accept_run, replace_file, settle_hydra_files
from rwdr.tasks import Task, make_task
from rwdr.validation import check_overrides_apply, command_line_overrides, validate

__all__ = ["Interrupted", "cli", "main", "run", "run_trials"]

register_configs()
# tqdm's default lock is a multiprocessing semaphore, which a run killed at the wrong moment
# leaves to the resource tracker's "leaked semaphore" warning; rwdr's bars share one process
tqdm.set_lock(threading.RLock())


def run(
    cfg: DictConfig,
    run_dir: Path,
    overrides: list[str] | None = None,
    on_learner: Callable[[Learner], None] | None = None,
) -> dict:
    """The job of ``cfg`` into ``run_dir``: a single run's summary, or for ``trials`` > 1 the
    overview ``{"trials": {seed: summary}, "wall_seconds": ...}``. ``overrides``: the job's
    command-line overrides (None: Hydra's, as :func:`main` runs it); ``on_learner`` is given
    each trial's learner once built (:func:`rwdr.api.fit` returns its controller; not called
    for baseline=ddpg)."""
    validate(cfg)
    overrides = command_line_overrides() if overrides is None else list(overrides)
    check_overrides_apply(cfg, overrides)
    start = time.perf_counter()
    torch.set_num_threads(cfg.threads)
    threadpool_limits(cfg.threads)  # numpy's BLAS too (the reducers' Gram matrix runs there)
    seed_everything(cfg.seed)
    task = make_task(cfg.task, torch.device(cfg.device))
    with contextlib.ExitStack() as held:
        pending = open_trials(cfg, run_dir, held)
        summaries = run_trials(cfg, run_dir, task, pending, overrides, on_learner, start)
    if cfg.trials == 1:
        return summaries[cfg.seed]
    return {"trials": summaries, "wall_seconds": time.perf_counter() - start}


def run_trials(
    cfg: DictConfig,
    run_dir: Path,
    task: Task,
    pending: list[TrialFolder],
    overrides: list[str],
    on_learner: Callable[[Learner], None] | None = None,
    start: float | None = None,
) -> dict[int, dict]:
    """The one run loop: ``pending`` trials in lockstep (K = 1: a single run), each writing its
    folder as a single run does; their summaries by seed. REPS, RWR and PPO trials are
    :class:`Refits`, DDPG's :class:`rwdr.baselines.ddpg_lockstep.DDPGLockstep`. A trial
    resumed already finished is left as it is; a trial that fails is marked in its folder
    (error.txt) while the others go on, and :class:`TrialsFailed` names it at the end."""
    start = time.perf_counter() if start is None else start
    summaries = {}
    if not pending:
        return summaries
    if cfg.baseline.name == "ddpg":
        from rwdr.baselines.ddpg_lockstep import DDPGLockstep

        if cfg.resume:  # its replay buffer (up to 1e6 frames) is not checkpointed
            print("rwdr: baseline=ddpg does not resume: starting over", file=sys.stderr)
        lockstep = DDPGLockstep(cfg, task, pending, overrides)
    else:
        checkpoints = resume_points(pending, cfg.resume)
        for trial in pending:
            summary = finished_summary(trial.folder, checkpoints[trial.seed], trial.config)
            if summary is not None:
                done = checkpoints[trial.seed]["iteration"]
                print(f"rwdr: {trial.folder} is finished (iteration {done}): nothing to do")
                summaries[trial.seed] = summary
        pending = [trial for trial in pending if trial.seed not in summaries]
        if not pending:
            settle_hydra_files(run_dir, keep_if_none=False)  # the finished run's record stays
            return summaries
        lockstep = Refits(cfg, task, pending, checkpoints, overrides, on_learner)

    collector = make_collector(lockstep.train_env, lockstep.policy, lockstep.frames)
    trainer = make_trainer(
        collector, lockstep.iteration, lockstep.loss, cfg.iterations - lockstep.done
    )
    progress = progress_bar(cfg, lockstep.label, lockstep.done)
    LockstepLog(lockstep, progress).register(trainer)
    try:
        with lockstep.running():
            lockstep.start()  # after the collector's first reset
            accept_run(run_dir)  # the job writes its trials' outputs: its Hydra record
            if not all(t.stopped for t in lockstep.trials):
                trainer.train()
    finally:
        progress.close()
        collector.shutdown(raise_on_error=False)  # the Trainer shuts it after training
        lockstep.close()
    outcomes = lockstep.summaries(time.perf_counter() - start)
    for trial in lockstep.trials:
        if trial.seed in outcomes:
            summaries[trial.seed] = outcomes[trial.seed]
            write_summary(trial.folder / "summary.json", outcomes[trial.seed], trial.config)
    failed = [t for t in lockstep.trials if t.failure is not None]
    if failed:
        names = "; ".join(f"seed={t.seed}: {t.failure}" for t in failed)
        raise TrialsFailed(
            f"{len(failed)} of {len(lockstep.trials)} trials failed ({names}); the other "
            "trials finished"
        )
    return summaries


def build_trial_learner(config: DictConfig, task: Task, fresh: bool) -> Learner:
    """A trial's learner: REPS/RWR's (:func:`rwdr.builders.build_learner`) or PPO's."""
    if config.baseline.name == "ppo":
        from rwdr.baselines.ppo import build_ppo_learner

        return build_ppo_learner(config, task)
    return build_learner(config, task, fresh=fresh)


class Refits:
    """REPS, RWR or PPO trials in lockstep as the run loop (:func:`run_trials`) takes them:
    each trial the single run of its seed (its learner, iteration log, checkpointer and
    outputs), one env of K row blocks, one :class:`rwdr.lockstep.LockstepIteration`."""

    def __init__(
        self, cfg, task: Task, pending: list[TrialFolder], checkpoints, overrides, on_learner=None
    ):
        self.cfg, self.task, self.checkpoints = cfg, task, checkpoints
        count = len(pending)
        self.trials = []
        for folder in pending:  # each trial set up as the single run of its seed
            seed_everything(folder.seed)
            learner = build_trial_learner(folder.config, task, checkpoints[folder.seed] is None)
            if on_learner is not None:
                on_learner(learner)
            random = ProcessRandom() if count == 1 else TrialRandom(cfg.device)
            self.trials.append(Trial(folder.seed, folder.config, folder.folder, learner, random))
        seeds = [t.seed for t in self.trials]
        self.train_env = task.make_env(count * task.episodes, lockstep_seed(seeds))
        # Evaluation trial by trial, each on its own env as in its single run: 1000 pixelworld
        # rows a step stay in the cache, K x 1000 would not (docs/method.md, "Trials in
        # lockstep").
        eval_envs = [task.make_env(cfg.eval.episodes, s + EVAL_SEED_OFFSET) for s in seeds]
        self.policy = lockstep_policy(self.trials)
        self.frames = count * task.episodes * task.horizon
        checkpoint = checkpoints[seeds[0]]
        self.done = checkpoint["iteration"] if checkpoint is not None else 0
        self.iteration = LockstepIteration(self.trials, self.fail, self.policy)
        self.loss = self.trials[0].stepper.algorithm
        for index, trial in enumerate(self.trials):
            checkpoint = checkpoints[trial.seed]
            trial.outputs = open_run_outputs(
                trial.folder,
                trial.config,
                list(task.success_keys),
                extra_columns=trial.learner.columns,
                resumed_at=checkpoint["modules"]["log"] if checkpoint else None,
                overrides=overrides,
            )
            envs = {
                "train": EnvBlock(self.train_env, index) if count > 1 else self.train_env,
                "eval": eval_envs[index],
            }
            trial.log, trial.checkpointer = make_iteration_hooks(
                trial.config,
                task,
                trial.learner,
                trial.folder,
                envs,
                trial.outputs,
                random_state=trial.random,
            )
            trial.log._trainer = TrialStop(trial)
            trial.log.time_share = 1 / count
        label = self.trials[0].learner.label or f"{cfg.reducer.name}/{cfg.algo.name}"
        self.label = f"{task.name} {label}" + (f" x {count} trials" if count > 1 else "")

    def fail(self, trial: Trial, message: str) -> None:
        trial.failure = f"{message}; {last_checkpoint_note(trial.folder)}"
        trial.stopped = True
        replace_file(trial.folder / ERROR_FILE, trial.failure + "\n")
        print(f"rwdr: trial seed={trial.seed} stopped: {trial.failure}", file=sys.stderr)

    def running(self):
        return contextlib.nullcontext()

    def start(self) -> None:
        """Each trial's checkpoint restored, or its start controller evaluated (row 0)."""
        for trial in self.trials:
            restore_or_evaluate_start(
                trial.checkpointer,
                self.checkpoints[trial.seed],
                trial.log,
                self.task.name,
                self.cfg.eval.at_start,
                trial.learner.dims,
            )
            trial.stopped = trial.log.converged or trial.log.iteration >= self.cfg.iterations
        if isinstance(self.policy, LockstepPolicy):
            self.policy.refresh()  # the restored controllers

    def postfix(self) -> dict:
        if len(self.trials) == 1:
            row = self.trials[0].log.last_row
            kl = row.get("kl")
            kl = math.nan if kl is None else kl
            return dict(
                ret=f"{row.get('train_return', math.nan):.1f}", dims=row.get("dims"), kl=f"{kl:.3g}"
            )
        live = [t for t in self.trials if t.failure is None]
        returns = [t.log.last_row.get("train_return", math.nan) for t in live]
        mean = sum(returns) / len(returns) if returns else math.nan
        failed = len(self.trials) - len(live)
        return dict(ret=f"{mean:.1f}", **({"failed": failed} if failed else {}))

    def close(self) -> None:
        for trial in self.trials:
            trial.outputs[0].close()

    def summaries(self, wall: float) -> dict[int, dict]:
        """The finished trials' summary.json numbers (a failed trial has none); each trial's
        ``wall_seconds`` is its share of the job's, as DDPG's trials."""
        summaries = {}
        for trial in self.trials:
            metrics, tensorboard = trial.outputs
            if trial.failure is None:
                summaries[trial.seed] = run_summary(
                    trial.log, trial.learner, self.task.success_keys, wall / len(self.trials)
                )
            if tensorboard is not None:
                tensorboard.close()
        return summaries


# an absolute path: the same folder whether this module runs as __main__ or is imported
CONF_DIR = str(conf_dir())


@hydra.main(version_base="1.3", config_path=CONF_DIR, config_name="config")
def main(cfg: DictConfig) -> float | None:
    return run_job(cfg, Path(HydraConfig.get().runtime.output_dir), run)


def cli() -> None:
    """``python -m rwdr.train``: config errors become one line on stderr and exit status 2;
    a signal before the job's function holds its folder (Hydra composing the config, making
    the folder and staging its record) is one line too, and the staged record is dropped."""
    with report_config_errors(), interrupts_as_exceptions():
        try:
            main()
        except Interrupted as interrupt:  # Hydra's staging is dropped by run_job
            print(
                f"rwdr: error: interrupted by {interrupt.name} while starting; no run began",
                file=sys.stderr,
            )
            sys.exit(128 + interrupt.signum)


if __name__ == "__main__":
    cli()
