"""Trials in lockstep: ``trials=K`` runs seeds S .. S+K-1 of one config in one process
(docs/method.md, "Trials in lockstep").

Each trial is the single run of its seed: its own reducer, controller, REPS module, refit
stepper, iteration log, checkpoint and output folder (``<run dir>/seed=<s>/``), built from the
config with ``seed=s``. What the trials share is the simulation: one env of K x episodes rows,
block k seeded as the env of seed s_k alone (:func:`rwdr.envs.specs.seed_blocks`), sampled by
one Collector through :class:`LockstepPolicy` (one batched [K, m, a] matmul a step, each
trial's noise from its own generator). The refits and the evaluations loop over the trials,
each refit inside its trial's own random streams (:class:`TrialRandom`).
"""

from __future__ import annotations

import contextlib
import json
import math
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import torch
from omegaconf import DictConfig, OmegaConf
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import InteractionType, TensorDictModuleBase
from tensordict.nn.probabilistic import interaction_type
from torchrl.trainers import OptimizationStepper, Trainer, TrainerHookBase
from tqdm.auto import tqdm

from rwdr.builders import (
    EVAL_SEED_OFFSET,
    Learner,
    build_learner,
    make_collector,
    make_iteration_hooks,
    make_trainer,
    seed_everything,
)
from rwdr.checkpoint import (
    PREVIOUS,
    CheckpointError,
    check_finished_run,
    check_same_run,
    global_rng_state,
    last_checkpoint_note,
    latest_checkpoint,
    load_checkpoint,
    set_global_rng_state,
)
from rwdr.config import ConfigError
from rwdr.errors import ERROR_FILE
from rwdr.hooks import run_summary
from rwdr.policies import LinearGaussianPolicy
from rwdr.recorder import open_run_outputs, write_summary
from rwdr.refit import NonFiniteBatchError
from rwdr.runfolder import accept_run, finished_disagreement, last_metrics_row, replace_file
from rwdr.runlock import RunFolderBusy, RunFolderLock

TRIAL_FOLDER = "seed={seed}"


def trial_seeds(cfg: DictConfig) -> list[int]:
    return [cfg.seed + k for k in range(cfg.trials)]


def trial_config(cfg: DictConfig, seed: int) -> DictConfig:
    """The config of the trial of ``seed``: the single run's (``trials`` is kept as a record;
    it does not change what a trial computes, so a checkpoint of either resumes in the other)."""
    trial = OmegaConf.create(OmegaConf.to_container(cfg, resolve=True))
    trial.seed = seed
    trial.log.progress = False  # one bar for the K trials
    return trial


def trial_folder(run_dir: Path, seed: int) -> Path:
    return run_dir / TRIAL_FOLDER.format(seed=seed)


class TrialsFailed(RuntimeError):
    """Some trials stopped (a non-finite batch); the others finished."""


class TrialRandom:
    """One trial's Python, NumPy and torch random streams, apart from the other trials'.

    Taken from the global streams once the trial is set up (``seed_everything(s)`` and its
    modules built), so that the trial goes on drawing what the single run of its seed draws:
    the lockstep policy samples its noise from :attr:`generator`, and :meth:`active` makes the
    three the global streams for the trial's refit (a reducer's or the dual's own draws).
    """

    def __init__(self, device: torch.device | str = "cpu"):
        state = global_rng_state()
        self._device = torch.device(device)
        self.generator = torch.Generator(device=self._device)
        self.set_state(state)

    def state(self) -> dict:
        """In :func:`rwdr.checkpoint.global_rng_state`'s form (what a checkpoint keeps)."""
        state = dict(self._others)
        if self._device.type == "cuda":
            index = self._device.index or 0
            cuda = list(state["cuda"])
            cuda[index] = self.generator.get_state()
            state["cuda"] = cuda
        else:
            state["torch"] = self.generator.get_state()
        return state

    def set_state(self, state: dict) -> None:
        self._others = dict(state)
        if self._device.type == "cuda":
            self.generator.set_state(state["cuda"][self._device.index or 0])
        else:
            self.generator.set_state(state["torch"])

    @contextlib.contextmanager
    def active(self):
        """The trial's streams as the global ones, for the duration of the block."""
        saved = global_rng_state()
        set_global_rng_state(self.state())
        try:
            yield
        finally:
            self.set_state(global_rng_state())
            set_global_rng_state(saved)


class LockstepPolicy(TensorDictModuleBase):
    """K :class:`LinearGaussianPolicy` controllers on the K row blocks of one batch.

    Where every reducer is affine the means are one batched product ``phi_k @ M_k + c_k``
    ([K, E, m] x [K, m, a]); otherwise each trial's policy maps its block. Under RANDOM
    exploration trial k's noise is drawn from ``generators[k]``, as many normals in the same
    order as its single run draws from the global stream, and scaled for all trials at once.

    The stacked maps and scales are a snapshot of the trials' controllers: :meth:`refresh`
    takes a new one, and must follow every change of a reducer or head (the lockstep refit
    and a checkpoint's restore call it). Checking K controllers for changes on every step
    cost ~0.6 ms a step at K = 10.
    """

    def __init__(self, policies: list[LinearGaussianPolicy], generators: list[torch.Generator]):
        super().__init__()
        first = policies[0]
        if first.log_prob_key is not None:
            raise ValueError("LockstepPolicy samples without log-probabilities")
        if len({p.head.is_diagonal for p in policies}) != 1:
            raise ValueError("LockstepPolicy needs one covariance type for all trials")
        self.policies = torch.nn.ModuleList(policies)
        self.generators = generators
        self.observation_key, self.action_key = first.observation_key, first.action_key
        self.scale_key = first.head.scale_key
        self.diagonal = first.head.is_diagonal
        self.in_keys = list(first.in_keys)
        self.out_keys = list(first.out_keys)
        self._snapshot: tuple | None = None

    def refresh(self) -> None:
        """Snapshot the K controllers: (M [K, m, a], c [K, 1, a]) where every reducer is affine
        (else None), and the scales ([K, 1, a] stds, or [K, 1, a, a] Cholesky factors)."""
        maps = [policy._mean_map() for policy in self.policies]
        stacked = None
        if all(m is not None for m in maps) and len({m[0].shape for m in maps}) == 1:
            stacked = (
                torch.stack([m[0] for m in maps]),
                torch.stack([m[1] for m in maps])[:, None],
            )
        factors = [policy.head.scale_tril for policy in self.policies]
        scale = torch.stack([f.diagonal() if self.diagonal else f for f in factors])[:, None]
        self._snapshot = (stacked, scale)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        if self._snapshot is None:
            self.refresh()
        stacked, scale = self._snapshot
        observation = tensordict.get(self.observation_key)
        trials = len(self.policies)
        blocks = observation.reshape(trials, -1, observation.shape[-1])
        if (
            stacked is not None
            and observation.is_floating_point()
            and stacked[0].shape[1] == observation.shape[-1]
        ):
            M, c = stacked
            loc = torch.baddbmm(c, blocks.to(M.dtype), M)
        else:  # the modules in turn (their errors name a wrong width)
            loc = torch.stack(
                [
                    policy._loc_and_scale(block)[0]
                    for policy, block in zip(self.policies, blocks, strict=True)
                ]
            )
        rows, actions = observation.shape[:-1], loc.shape[-1]
        if interaction_type() in (None, InteractionType.RANDOM):
            noise = torch.empty_like(loc)
            for block, generator in zip(noise, self.generators, strict=True):
                block.normal_(generator=generator)  # the single run's draw, from its stream
            if self.diagonal:  # LinearGaussianPolicy's loc + noise * std
                action = loc + noise * scale
            else:  # MultivariateNormal.rsample's loc + L @ eps
                action = loc + torch.matmul(scale, noise.unsqueeze(-1)).squeeze(-1)
        else:
            action = loc
        shape = (*loc.shape, *scale.shape[3:])
        tensordict.set("loc", loc.reshape(*rows, actions))
        tensordict.set(self.scale_key, scale.expand(shape).reshape(*rows, *shape[2:]))
        tensordict.set(self.action_key, action.reshape(*rows, actions))
        return tensordict


class EnvBlock:
    """Block ``block`` of a block-seeded env, as a checkpoint sees an env: its generator states
    are those of the env of the block's seed alone."""

    def __init__(self, env, block: int):
        self.env, self.block = env, block

    def rng_state(self):
        return self.env.rng_state(block=self.block)

    def set_rng_state(self, states) -> None:
        self.env.set_rng_state(states, block=self.block)

    def __getattr__(self, name: str):  # specs and the rest: the env's
        return getattr(self.env, name)


@dataclass
class Trial:
    """One seed's run inside the lockstep: the single run's objects and its folder."""

    seed: int
    config: DictConfig
    folder: Path
    learner: Learner  # reducer, head, policy, refit stepper
    random: TrialRandom
    log: object = None  # IterationLog
    checkpointer: object = None
    outputs: tuple = ()  # (metrics, tensorboard)
    failure: str | None = None  # why it stopped early (error.txt)
    stopped: bool = False  # converged or failed: no more refits, rows or checkpoints
    summary: dict = field(default_factory=dict)
    finished: bool = False  # resumed already finished, with its summary.json: left as it is

    @property
    def reducer(self):
        return self.learner.reducer

    @property
    def head(self):
        return self.learner.head

    @property
    def policy(self) -> LinearGaussianPolicy:
        return self.learner.policy

    @property
    def stepper(self):
        return self.learner.stepper


class TrialStop:
    """What a trial's IterationLog sees as its trainer: a stop ends that trial only."""

    def __init__(self, trial: Trial):
        self.trial = trial

    def request_stop(self, reason: str | None = None) -> None:
        self.trial.stopped = True


def trial_blocks(batch: TensorDictBase, trials: int) -> TensorDictBase:
    """The collector's [K * E, T] batch as [K, E, T]: block k is trial k's rows."""
    return batch.reshape(trials, batch.shape[0] // trials, *batch.shape[1:])


class LockstepStepper(OptimizationStepper):
    """Each live trial's refit on its block, inside its own random streams. A trial whose
    batch is not finite stops (``on_failure``); the others go on."""

    def __init__(self, trials: list[Trial], on_failure, policy: LockstepPolicy):
        self.trials = trials
        self.on_failure = on_failure  # (trial, message) -> None
        self.policy = policy

    def step(self, trainer: Trainer, batch: TensorDictBase) -> TensorDictBase:
        blocks = trial_blocks(batch, len(self.trials))
        kls = []
        for trial, block in zip(self.trials, blocks, strict=True):
            if trial.stopped:
                continue
            with trial.random.active():
                try:
                    result = trial.stepper.step(trainer, block)
                except NonFiniteBatchError as error:
                    self.on_failure(trial, str(error))
                    continue
            kls.append(result.get("kl"))
        self.policy.refresh()  # the next batch samples the refitted controllers
        kl = torch.stack(kls).nanmean() if kls else torch.tensor(math.nan)
        return TensorDict(kl=kl)


class LockstepLog(TrainerHookBase):
    """After each refit, at ``post_steps_log``: each live trial's row, then its checkpoint
    (the single run's order), one progress bar; the run stops when every trial has."""

    def __init__(self, trials: list[Trial], progress):
        self.trials = trials
        self.progress = progress

    def __call__(self, batch: TensorDictBase | None = None):
        blocks = trial_blocks(batch, len(self.trials))
        for trial, block in zip(self.trials, blocks, strict=True):
            if trial.stopped:
                continue
            trial.log(block)
            trial.checkpointer()
        live = [t for t in self.trials if t.failure is None]
        if self.progress is not None:
            self.progress.update(1)
            returns = [t.log.last_row.get("train_return", math.nan) for t in live]
            mean = sum(returns) / len(returns) if returns else math.nan
            failed = len(self.trials) - len(live)
            self.progress.set_postfix(
                ret=f"{mean:.1f}", **({"failed": failed} if failed else {}), refresh=False
            )
        if all(t.stopped for t in self.trials):
            self._trainer.request_stop("every trial stopped")

    def register(self, trainer: Trainer, name: str = "lockstep_log"):
        self._trainer = trainer
        trainer.register_op("post_steps_log", self)

    def state_dict(self):
        return {}

    def load_state_dict(self, state_dict):
        pass


# ------------------------------------------------------------------------------ the run
def resume_points(trials: list[tuple[int, DictConfig, Path]]) -> dict[int, dict | None]:
    """Each trial's checkpoint to continue from, all of one iteration (``resume=true``).

    The trials checkpoint one after the other after each iteration, so a kill leaves some at
    iteration n and the rest at n - 1, whose ``checkpoint.prev.pt`` is then of n - 1 too: the
    run continues after the latest iteration every trial has.
    """
    latest = {}
    for seed, _, folder in trials:
        path = latest_checkpoint(folder)
        latest[seed] = (path, load_checkpoint(path)) if path is not None else None
    if all(v is None for v in latest.values()):
        return dict.fromkeys(latest)
    common = min(v[1]["iteration"] if v is not None else 0 for v in latest.values())
    points = {}
    for seed, config, folder in trials:
        if common == 0:
            points[seed] = None
            continue
        path, state = latest[seed]
        if state["iteration"] != common:
            path = folder / PREVIOUS
            state = load_checkpoint(path) if path.exists() else None
            if state is None or state["iteration"] != common:
                raise CheckpointError(
                    f"{folder} has no checkpoint of iteration {common}, where the other trials "
                    "stand: resume=false starts these trials over"
                )
        check_same_run(path, state["config"], config)
        points[seed] = state
    return points


def _finished_summary(folder: Path, iteration: int) -> dict | None:
    """The trial's summary.json where it is the finished run of ``iteration``, else None."""
    try:
        summary = json.loads((folder / "summary.json").read_text())
    except (OSError, ValueError):
        return None
    if finished_disagreement(summary, last_metrics_row(folder / "metrics.csv")) is not None:
        return None
    return summary if summary["iterations"] == iteration else None


def run_trials(cfg: DictConfig, run_dir: Path, task, overrides: list[str]) -> dict:
    """``cfg.trials`` trials in lockstep; each writes its folder as a single run writes its
    own, holding it (``rwdr.runlock``) as a single run does. Finished trials are skipped with
    ``skip_finished``; a trial that fails is marked in its folder (error.txt) while the others
    go on, and :class:`TrialsFailed` names it at the end. Returns the job's overview: the
    trials' summaries by seed."""
    with contextlib.ExitStack() as held:

        def hold(folder: Path) -> None:
            try:
                held.enter_context(RunFolderLock(folder))
            except RunFolderBusy as error:  # a single run of this seed writes there
                raise ConfigError(str(error)) from None

        return _run_trials(cfg, run_dir, task, overrides, hold)


def _run_trials(cfg: DictConfig, run_dir: Path, task, overrides: list[str], hold) -> dict:
    start = time.perf_counter()
    device = torch.device(cfg.device)
    pending = []
    for seed in trial_seeds(cfg):
        config, folder = trial_config(cfg, seed), trial_folder(run_dir, seed)
        hold(folder)
        if cfg.skip_finished and (folder / "summary.json").exists():
            check_finished_run(folder / "summary.json", config)
            print(f"rwdr: {folder} is finished (summary.json exists): skipped", file=sys.stderr)
            continue
        folder.mkdir(parents=True, exist_ok=True)
        (folder / ERROR_FILE).unlink(missing_ok=True)
        pending.append((seed, config, folder))
    if not pending:
        return {"trials": {}, "wall_seconds": time.perf_counter() - start}
    if cfg.baseline.name == "ddpg":
        from rwdr.baselines.ddpg import run_ddpg_trials

        summaries = run_ddpg_trials(cfg, task, [(seed, folder) for seed, _, folder in pending])
        return {
            "trials": dict(zip([s for s, _, _ in pending], summaries, strict=True)),
            "wall_seconds": time.perf_counter() - start,
        }

    checkpoints = resume_points(pending) if cfg.resume else {s: None for s, _, _ in pending}
    trials = []
    for seed, config, folder in pending:  # each trial set up as the single run of its seed
        seed_everything(seed)
        learner = build_learner(config, task, fresh=checkpoints[seed] is None)
        random = TrialRandom(device)
        trials.append(Trial(seed, config, folder, learner, random))
    seeds = [t.seed for t in trials]
    count = len(trials)
    train_env = task.make_env(count * task.episodes, seeds)
    # Evaluation trial by trial, each on its own env as in its single run: 1000 pixelworld rows
    # a step stay in the cache, K x 1000 would not (docs/method.md, "Trials in lockstep").
    eval_envs = [task.make_env(cfg.eval.episodes, s + EVAL_SEED_OFFSET) for s in seeds]
    policy = LockstepPolicy([t.policy for t in trials], [t.random.generator for t in trials])
    collector = make_collector(train_env, policy, count * task.episodes * task.horizon)
    any_checkpoint = next((c for c in checkpoints.values() if c is not None), None)
    done = any_checkpoint["iteration"] if any_checkpoint is not None else 0

    def fail(trial: Trial, message: str) -> None:
        trial.failure = f"{message}; {last_checkpoint_note(trial.folder)}"
        trial.stopped = True
        replace_file(trial.folder / ERROR_FILE, trial.failure + "\n")
        print(f"rwdr: trial seed={trial.seed} stopped: {trial.failure}", file=sys.stderr)

    stepper = LockstepStepper(trials, fail, policy)
    trainer = make_trainer(collector, stepper, trials[0].stepper.algorithm, cfg.iterations - done)
    for index, trial in enumerate(trials):
        checkpoint = checkpoints[trial.seed]
        metrics, tensorboard, bar = open_run_outputs(
            trial.folder,
            trial.config,
            list(task.success_keys),
            "",
            resumed_at=checkpoint["modules"]["log"] if checkpoint else None,
            overrides=overrides,
        )
        bar.close()
        trial.outputs = (metrics, tensorboard)
        trial.log, trial.checkpointer = make_iteration_hooks(
            trial.config,
            task,
            trial.learner,
            trial.folder,
            {"train": EnvBlock(train_env, index), "eval": eval_envs[index]},
            trial.outputs,
            random_state=trial.random,
        )
        trial.log._trainer = TrialStop(trial)
        trial.log.time_share = 1 / count
    accept_run(run_dir)  # the job writes its trials' outputs: its Hydra record is installed
    progress = tqdm(
        total=cfg.iterations,
        initial=done,
        desc=f"{task.name} {cfg.reducer.name}/{cfg.algo.name} x {count} trials",
        unit="it",
        disable=not cfg.log.progress,
        file=sys.stderr,
    )
    LockstepLog(trials, progress).register(trainer)
    try:
        for trial in trials:
            checkpoint = checkpoints[trial.seed]
            if checkpoint is not None:  # after the collector's first reset, as a single run
                trial.checkpointer.restore(checkpoint)
                trial.stopped = trial.log.converged or trial.log.iteration >= cfg.iterations
                summary = _finished_summary(trial.folder, trial.log.iteration)
                if trial.stopped and summary is not None:
                    trial.finished, trial.summary = True, summary
        policy.refresh()  # the restored controllers
        if done == 0 and cfg.eval.at_start:
            for trial in trials:
                trial.log.evaluate_start(trial.reducer.n_components)
        if not all(t.stopped for t in trials):
            trainer.train()
    finally:
        progress.close()
        for trial in trials:
            trial.outputs[0].close()

    wall = time.perf_counter() - start
    for trial in trials:
        metrics, tensorboard = trial.outputs
        if trial.failure is None and not trial.finished:
            share = wall / count  # the trial's share of the job's wall time, as DDPG's trials
            trial.summary = run_summary(
                trial.log, trial.reducer.n_components, task.success_keys, share
            )
            write_summary(trial.folder / "summary.json", trial.summary, trial.config)
        if tensorboard is not None:
            tensorboard.close()
    failed = [t for t in trials if t.failure is not None]
    if failed:
        names = "; ".join(f"seed={t.seed}: {t.failure}" for t in failed)
        raise TrialsFailed(
            f"{len(failed)} of {count} trials failed ({names}); the other trials finished"
        )
    return {"trials": {t.seed: t.summary for t in trials}, "wall_seconds": wall}
