"""Trials in lockstep: ``trials=K`` runs seeds S .. S+K-1 of one config in one process, and a
single run is its K = 1 case (docs/method.md, "Trials in lockstep").

Each trial is the single run of its seed: its own reducer, controller, REPS module, refit
stepper, iteration log, checkpoint and output folder (``<run dir>/seed=<s>/``; a single run's is
the job's), built from the config with ``seed=s``. What the trials share is the simulation: one
env of K x episodes rows, block k seeded as the env of seed s_k alone
(:func:`rwdr.envs.specs.seed_blocks`), sampled by one Collector through :class:`LockstepPolicy`
(one batched [K, m, a] matmul a step, each trial's noise from its own generator). The
iteration (:class:`LockstepIteration`) loops over the trials, each refit inside its trial's
own random streams (:class:`TrialRandom`; a lone trial's are the process's own).
"""

from __future__ import annotations

import contextlib
import json
import math
import sys
from dataclasses import dataclass
from pathlib import Path

import torch
from omegaconf import DictConfig, OmegaConf
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import InteractionType, TensorDictModuleBase
from tensordict.nn.probabilistic import interaction_type
from torchrl.trainers import OptimizationStepper, Trainer, TrainerHookBase

from rwdr.builders import Learner
from rwdr.checkpoint import (
    PREVIOUS,
    CheckpointError,
    check_finished_run,
    check_same_run,
    global_rng_state,
    latest_checkpoint,
    load_checkpoint,
    set_global_rng_state,
)
from rwdr.config import ConfigError
from rwdr.errors import ERROR_FILE
from rwdr.policies import LinearGaussianPolicy
from rwdr.refit import NonFiniteBatchError
from rwdr.runfolder import finished_disagreement, last_metrics_row
from rwdr.runlock import RunFolderBusy, RunFolderLock

TRIAL_FOLDER = "seed={seed}"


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


class ProcessRandom:
    """A lone trial's random streams (a single run): the process's global ones, used in place,
    in :class:`TrialRandom`'s interface (its noise is drawn from the global stream)."""

    generator = None

    def state(self) -> dict:
        return global_rng_state()

    def set_state(self, state: dict) -> None:
        set_global_rng_state(state)

    @contextlib.contextmanager
    def active(self):
        yield


@dataclass
class Trial:
    """One seed's run inside the lockstep: the single run's objects and its folder."""

    seed: int
    config: DictConfig
    folder: Path
    learner: Learner  # reducer, head, policy, refit stepper
    random: TrialRandom | ProcessRandom
    log: object = None  # IterationLog
    checkpointer: object = None
    outputs: tuple = ()  # (metrics, tensorboard)
    failure: str | None = None  # why it stopped early (error.txt)
    stopped: bool = False  # converged or failed: no more refits, rows or checkpoints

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


def lockstep_policy(trials: list[Trial]):
    """What the Collector samples: a lone trial's own policy, else :class:`LockstepPolicy`."""
    if len(trials) == 1:
        return trials[0].policy
    return LockstepPolicy([t.policy for t in trials], [t.random.generator for t in trials])


class LockstepIteration(OptimizationStepper):
    """One iteration of Algorithm 1 (docs/method.md) for every live trial, as the TorchRL
    Trainer's optimisation step, after the Collector sampled the batch (step 1).

    A trial whose batch is not finite stops (``on_failure``: its error.txt) while the others go
    on; a single run's stops the run.
    """

    def __init__(self, trials: list[Trial], on_failure, policy):
        self.trials = trials
        self.on_failure = on_failure  # (trial, message) -> None
        self.policy = policy

    def step(self, trainer: Trainer, batch: TensorDictBase) -> TensorDictBase:
        results = []
        for trial, block in zip(self.trials, trial_blocks(batch, len(self.trials)), strict=True):
            if trial.stopped:
                continue
            try:
                with trial.random.active():  # steps 2-6, rwdr.refit: the REPS/RWR weights,
                    # the reducer on the weighted samples, the controller refit on the reduced
                    # features, projected into the trust region
                    results.append(trial.stepper.step(trainer, block))
            except NonFiniteBatchError as error:
                if len(self.trials) == 1:
                    raise
                self.on_failure(trial, str(error))
                continue
            trial.log(block)  # step 7 and the row: evaluation when due, metrics.csv, the stop
            trial.checkpointer()  # after the row: a resume writes each row once
        if isinstance(self.policy, LockstepPolicy):
            self.policy.refresh()  # the next batch samples the refitted controllers
        if len(self.trials) == 1:
            return results[0]
        kls = [result.get("kl") for result in results]
        return TensorDict(kl=torch.stack(kls).nanmean() if kls else torch.tensor(math.nan))


class LockstepLog(TrainerHookBase):
    """After each iteration, at ``post_steps_log``: the job's progress bar (the run loop's
    ``postfix``); the run stops when every trial has."""

    def __init__(self, lockstep, progress):
        self.lockstep = lockstep  # rwdr.train.Refits or rwdr.baselines.ddpg_lockstep.DDPGLockstep
        self.progress = progress

    def __call__(self, batch: TensorDictBase | None = None):
        if self.progress is not None:
            self.progress.update(1)
            self.progress.set_postfix(**self.lockstep.postfix(), refresh=False)
        if all(t.stopped for t in self.lockstep.trials):
            self._trainer.request_stop("every trial stopped")

    def register(self, trainer: Trainer, name: str = "lockstep_log"):
        self._trainer = trainer
        trainer.register_op("post_steps_log", self)

    def state_dict(self):
        return {}

    def load_state_dict(self, state_dict):
        pass


# ------------------------------------------------------------------------------ the job's trials
def trial_seeds(cfg: DictConfig) -> list[int]:
    return [cfg.seed + k for k in range(cfg.trials)]


def trial_folder(run_dir: Path, seed: int, trials: int = 2) -> Path:
    """A trial's folder: the job's own for a single run, ``<run dir>/seed=<s>/`` in lockstep."""
    return run_dir if trials == 1 else run_dir / TRIAL_FOLDER.format(seed=seed)


def trial_config(cfg: DictConfig, seed: int) -> DictConfig:
    """The config of the trial of ``seed``: the single run's, resolved (``trials`` is kept as
    a record; it does not change what a trial computes, so a checkpoint of either resumes in
    the other)."""
    trial = OmegaConf.create(OmegaConf.to_container(cfg, resolve=True))
    trial.seed = seed
    return trial


def lockstep_seed(seeds: list[int]) -> int | list[int]:
    """An env's seed for these trials: one trial's seed as is (every task's env takes it), K
    seeds as the list of K row blocks (rwdr.envs.specs.seed_blocks)."""
    return seeds[0] if len(seeds) == 1 else list(seeds)


def open_trials(cfg: DictConfig, run_dir: Path, held: contextlib.ExitStack) -> list[TrialFolder]:
    """The job's trials that are to run, their folders held for the job (``held``); a trial
    finished under ``skip_finished`` is left out. A single run's folder is the job's, which
    its caller holds and skips (:func:`rwdr.job.run_in_folder`, rwdr.api)."""
    seeds = trial_seeds(cfg)
    pending = []
    for seed in seeds:
        config, folder = trial_config(cfg, seed), trial_folder(run_dir, seed, len(seeds))
        if len(seeds) > 1:
            try:
                held.enter_context(RunFolderLock(folder))
            except RunFolderBusy as error:  # a single run of this seed writes there
                raise ConfigError(str(error)) from None
        if len(seeds) > 1 and cfg.skip_finished and (folder / "summary.json").exists():
            check_finished_run(folder / "summary.json", config)
            print(f"rwdr: {folder} is finished (summary.json exists): skipped", file=sys.stderr)
            continue
        folder.mkdir(parents=True, exist_ok=True)
        (folder / ERROR_FILE).unlink(missing_ok=True)
        pending.append(TrialFolder(seed, config, folder))
    return pending


@dataclass
class TrialFolder:
    """A trial to run: its seed, its config (the single run's) and its output folder."""

    seed: int
    config: DictConfig
    folder: Path


def resume_points(trials: list[TrialFolder], resume: bool) -> dict[int, dict | None]:
    """Each trial's checkpoint to continue from, all of one iteration (``resume=true``).

    The trials checkpoint one after the other after each iteration, so a kill leaves some at
    iteration n and the rest at n - 1, whose ``checkpoint.prev.pt`` is then of n - 1 too: the
    run continues after the latest iteration every trial has.
    """
    latest = {}
    for trial in trials if resume else ():
        path = latest_checkpoint(trial.folder)
        latest[trial.seed] = (path, load_checkpoint(path)) if path is not None else None
    common = min((v[1]["iteration"] if v is not None else 0 for v in latest.values()), default=0)
    where = trials[0].folder if len(trials) == 1 else trials[0].folder.parent
    if common == 0:
        if resume:
            print(f"rwdr: no checkpoint in {where}: starting from iteration 1", file=sys.stderr)
        return {trial.seed: None for trial in trials}
    points = {}
    for trial in trials:
        path, state = latest[trial.seed]
        if state["iteration"] != common:
            path = trial.folder / PREVIOUS
            state = load_checkpoint(path) if path.exists() else None
            if state is None or state["iteration"] != common:
                raise CheckpointError(
                    f"{trial.folder} has no checkpoint of iteration {common}, where the other "
                    "trials stand: resume=false starts these trials over"
                )
        check_same_run(path, state["config"], trial.config)
        points[trial.seed] = state
    print(f"rwdr: resuming {where} after iteration {common}", file=sys.stderr)
    return points


def finished_summary(folder: Path, checkpoint: dict | None, config: DictConfig) -> dict | None:
    """The summary of the finished run that ``resume=true`` found in ``folder`` (its checkpoint
    at or past ``iterations``, or converged, with a summary.json that agrees with metrics.csv),
    which is left as it is; None where the run goes on."""
    if checkpoint is None or not (folder / "summary.json").is_file():
        return None
    try:
        summary = json.loads((folder / "summary.json").read_text())
    except (OSError, ValueError):
        return None
    if finished_disagreement(summary, last_metrics_row(folder / "metrics.csv")) is not None:
        return None
    if summary["iterations"] != checkpoint["iteration"]:
        return None
    if checkpoint["iteration"] < config.iterations and not summary.get("converged"):
        return None
    return summary
