"""The objects a run is built from, from its config: one place for train, the DDPG baseline and
the bench (the seed offsets, the controller head, the trust region, the collector, the reducer
with its pretraining, the imitation start and the algorithm's options)."""

from __future__ import annotations

import contextlib
import functools
import gc
import random
import sys
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch
from omegaconf import DictConfig, OmegaConf
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.collectors import Collector
from torchrl.envs.utils import set_exploration_type
from torchrl.trainers import OptimizationStepper, Trainer
from tqdm.auto import tqdm

from rwdr.checkpoint import Checkpointer
from rwdr.contextual import ContextualRefitStepper, EpisodeWindow
from rwdr.evaluate import evaluate
from rwdr.hooks import IterationLog
from rwdr.objectives import DualSolverOptions
from rwdr.policies import LinearGaussianHead, make_policy
from rwdr.recorder import TensorBoard
from rwdr.reducers import Identity, Standardized, make_reducer
from rwdr.refit import NonFiniteBatchError, RefitStepper, episode_mask
from rwdr.tasks import Task
from rwdr.trust_region import TrustRegion

EVAL_SEED_OFFSET = 1_000_003  # evaluation episodes never share a random stream with training
EPISODE_SEED_OFFSET = 3_000_017  # the TensorBoard episode: its own stream, the runs' unchanged
PRETRAIN_SEED_OFFSET = 2_000_003
DEMONSTRATION_SEED_OFFSET = 3_000_003
STANDARDIZE_SEED_OFFSET = 4_000_003


def seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)


def make_head(cfg: DictConfig, n_features: int, n_actions: int) -> LinearGaussianHead:
    return LinearGaussianHead(
        n_features,
        n_actions,
        covariance=cfg.policy.covariance,
        init_std=cfg.policy.init_std,
        ridge=cfg.policy.ridge,
        min_std=cfg.policy.min_std,
    )


def make_trust_region(cfg: DictConfig) -> TrustRegion | None:
    """The refit's trust region (``policy.trust_region``), or None for the paper's plain refit."""
    p = cfg.policy
    if not p.trust_region:
        return None
    return TrustRegion(p.kl_bound, p.max_entropy_drop, p.projection_ridge, p.step_split)


@contextlib.contextmanager
def _cyclic_gc_paused():
    """Python's cyclic garbage collector paused (restored on exit): a rollout's steps allocate
    thousands of short-lived tensors and tensordicts, all freed by reference counting, and the
    collector's periodic scans of them cost ~5% of a collected step (docs/benchmarks.md item 9)."""
    enabled = gc.isenabled()
    gc.disable()
    try:
        yield
    finally:
        if enabled:
            gc.enable()


class RolloutCollector(Collector):
    """TorchRL's Collector, with its rollout's per-step cost cut (docs/benchmarks.md, item 9).

    * The policy is held fixed while a rollout runs: a policy with a ``fixed()`` context
      (:class:`LinearGaussianPolicy`) reads its controller once per batch, not once per step.
      Nothing refits the policy during a rollout (the refit runs between batches).
    * Python's cyclic garbage collector is paused during the rollout.
    * When the collector is configured as rwdr builds it (no device casts, trajectory ids,
      replay buffer, random frames, interruptor, compiled policy or compacted observations;
      storage on the CPU), the rollout is TorchRL's loop without the branches those options
      take: policy, ``step_and_maybe_reset``, keep the step; then the same stack into the same
      buffer. Otherwise it is TorchRL's own. The batches are the same, entry for entry
      (``tests/test_gym.py``).
    """

    def rollout(self):
        fixed = getattr(self._wrapped_policy, "fixed", None)
        with fixed() if callable(fixed) else contextlib.nullcontext(), _cyclic_gc_paused():
            if self._takes_no_option():
                return self._plain_rollout()
            return super().rollout()

    def _takes_no_option(self) -> bool:
        """Whether every option the plain rollout leaves out is off (read from TorchRL 0.14's
        attributes; a TorchRL without one of them gets its own rollout)."""
        try:
            return self._options_off()
        except AttributeError:
            return False

    def _options_off(self) -> bool:
        storing = self.storing_device
        return (
            self._use_buffers
            and self.replay_buffer is None
            and not self.track_traj_ids
            and self.interruptor is None
            and not self._cast_to_policy_device
            and not self._cast_to_env_device
            and not self.compiled_policy
            and not self.cudagraphed_policy
            and not self._compact_next_keys
            and not self._carrier_has_no_device
            and not self._should_use_random_frames()
            and storing is not None
            and storing.type == "cpu"
        )

    @torch.no_grad()
    def _plain_rollout(self):
        """``Collector.rollout`` with every option of :meth:`_takes_no_option` off."""
        if self.pre_collect_hook is not None:
            self.pre_collect_hook()
        if self.reset_at_each_iter:
            self._carrier.update(self.env.reset())
        policy, step = self._wrapped_policy, self.env.step_and_maybe_reset
        storing = self.storing_device
        steps = []
        carrier = self._carrier
        with set_exploration_type(self.exploration_type):
            for _ in range(self.frames_per_batch):
                policy_output = policy(carrier)
                if policy_output is not carrier:
                    carrier.update(policy_output, keys_to_update=self._policy_output_keys)
                env_output, next_carrier = step(carrier)
                if env_output is not carrier:
                    carrier.set("next", env_output.get("next"))
                # Collector.rollout's .to(storing_device), which returns the carrier itself
                # when it is there already
                steps.append(carrier if carrier.device == storing else carrier.to(storing))
                carrier = next_carrier
        self._carrier = carrier
        out = self._final_rollout
        if not _stacked_leaf_by_leaf(steps, out, out.ndim - 1):
            try:
                torch.stack(steps, out.ndim - 1, out=out)
            except RuntimeError:  # as Collector.rollout: a locked buffer
                with out.unlock_():
                    torch.stack(steps, out.ndim - 1, out=out)
        return self._maybe_set_truncated(out)


def _stacked_leaf_by_leaf(steps: list, out: TensorDictBase, dim: int) -> bool:
    """``torch.stack(steps, dim, out=out)`` one leaf at a time, for the plain case: every step
    a ``TensorDict`` of tensors and one nested ``next`` of tensors, with exactly ``out``'s keys.
    The same values in the same buffers, in half the time of the tensordict stack (about 13 us
    of a 10-row Gymnasium step's, docs/benchmarks.md item 9). False, with nothing written,
    where the steps are anything else (the caller then stacks them as TorchRL does)."""
    if type(out) is not TensorDict:
        return False
    leaves, nested = {}, {}
    for key, value in out.items():
        if type(value) is torch.Tensor:
            leaves[key] = value
        elif key == "next" and type(value) is TensorDict:
            nested = {k: v for k, v in value.items() if type(v) is torch.Tensor}
            if len(nested) != len(value.keys()):
                return False
        else:
            return False
    root_keys = leaves.keys() | ({"next"} if nested else set())
    roots, nexts = [], []
    for step in steps:
        if type(step) is not TensorDict:
            return False
        entries = step._tensordict  # tensordict 0.14's own key -> value dict, not copied
        if entries.keys() != root_keys:
            return False
        if nested:
            inner = entries["next"]
            if type(inner) is not TensorDict or inner._tensordict.keys() != nested.keys():
                return False
            nexts.append(inner._tensordict)
        roots.append(entries)
    for key, buffer in leaves.items():
        torch.stack([entries[key] for entries in roots], dim, out=buffer)
    for key, buffer in nested.items():
        torch.stack([entries[key] for entries in nexts], dim, out=buffer)
    return True


def make_collector(
    env, policy, frames_per_batch: int, collector_class: type[Collector] = RolloutCollector
) -> Collector:
    """The Collector of one batch per iteration; each row starts a fresh episode every batch.

    The refit keeps the batch's complete episodes (or each row's first: ``task.refit_episodes``),
    so rows that end early go on with new episodes. ``device=env.device`` puts policy, env and
    storage on one device: left unset, the Collector copies its carrier tensordict to the env's
    device on every step (``.to(cpu)`` of ~20 entries, even on the CPU). ``return_same_td``
    yields the Collector's own buffer instead of a clone of it (one 60 MB copy per pixelworld
    batch): every consumer here (the refit, DDPG's replay buffer) copies the samples it keeps
    before the next batch overwrites the buffer. ``collector_class``: TorchRL's ``Collector``
    gives the same batches as the default :class:`RolloutCollector`, more slowly.
    """
    return collector_class(
        env,
        policy,
        frames_per_batch=frames_per_batch,
        total_frames=-1,
        device=env.device,
        reset_at_each_iter=True,
        track_traj_ids=False,
        return_same_td=True,
        auto_register_policy_transforms=False,
    )


def initial_controller_observations(
    cfg: DictConfig,
    task: Task,
    n_samples: int,
    seed_offset: int = PRETRAIN_SEED_OFFSET,
    purpose: str = "pre_pca samples",
):
    """Observations of the initial controller (zero mean, identity covariance), ``n_samples``
    rows in all, as an iterator of [n_i, m] chunks (one per collected batch: pre-PCA's 500,000
    pixel rows are never held at once), from the steps the refit would keep."""
    if task.initial_observations is not None:  # contexts: drawn without simulating
        yield task.initial_observations(n_samples, cfg.seed + seed_offset)
        return
    env = task.make_env(task.episodes, cfg.seed + seed_offset)
    head = make_head(cfg, task.n_features, task.n_actions)
    policy = make_policy(Identity(task.n_features), head, return_log_prob=False)
    collector = make_collector(env, policy, task.episodes * task.horizon)
    bar = tqdm(
        total=n_samples,
        desc=purpose,
        unit="obs",
        disable=not cfg.log.progress,
        file=sys.stderr,
    )
    remaining = n_samples
    try:
        for batch in collector:
            valid = episode_mask(batch.get(("next", "done")).squeeze(-1), task.refit_episodes)
            observations = batch.get("observation")[valid][:remaining]  # a copy
            remaining -= observations.shape[0]
            bar.update(observations.shape[0])
            yield observations
            if remaining <= 0:
                break
    finally:
        bar.close()
        collector.shutdown()


def build_reducer(cfg: DictConfig, task: Task, pretrain: bool = True) -> torch.nn.Module:
    """The configured reducer (each class takes the options of the flat config it knows).

    ``pretrain=False`` skips pre_pca's pretraining (a resumed run loads the fitted state).
    """
    options = OmegaConf.to_container(cfg.reducer)
    name = options.pop("name")
    pretrain_samples = options.pop("pretrain_samples")
    # dims_rule=controller: the kept subspace carries the controller within this KL
    options["controller_kl"] = options.pop("controller_kl_fraction") * cfg.policy.kl_bound
    reducer = make_reducer(name, task.n_features, strict=False, seed=cfg.seed, **options)
    if cfg.task.get("standardize", False) and pretrain:
        # standardised before any reducer, with the start controller's statistics, fixed for
        # the run (docs/method.md, "Contexts" and "Gymnasium tasks"); a resumed run loads them
        chunks = initial_controller_observations(
            cfg,
            task,
            cfg.task.standardize_samples or task.episodes * task.horizon,
            STANDARDIZE_SEED_OFFSET,
            "observation statistics",
        )
        sample = torch.cat(list(chunks))
        bad = int((~torch.isfinite(sample)).sum())
        if bad:
            raise NonFiniteBatchError(
                f"{bad} non-finite values in the start controller's observations that "
                "task.standardize takes its mean and std from; the run stopped before learning"
            )
        reducer = Standardized.from_sample(reducer, sample)
    elif cfg.task.get("standardize", False):  # resuming: the checkpoint holds loc and scale
        reducer = Standardized(reducer, torch.zeros(task.n_features), torch.ones(task.n_features))
    if name == "pre_pca" and pretrain:
        samples = pretrain_samples or task.episodes * task.horizon
        reducer.pretrain_streamed(initial_controller_observations(cfg, task, samples))
    return reducer


def imitation_start(cfg: DictConfig, task: Task, reducer, head: LinearGaussianHead) -> None:
    """Contextual tasks: pi(theta | s) regressed on demonstrations (paper Sec. IV-B).

    Weighted ML with uniform weights on the reduced contexts gives k, K and the residual Sigma
    (about 0 with 20 demos for 20+ features); Sigma is then widened by ``task.exploration`` times
    the demos' per-parameter standard deviation, squared, so that REPS has something to weigh.
    """
    contexts, actions = task.demonstrations(cfg.seed + DEMONSTRATION_SEED_OFFSET)
    features = reducer(contexts)
    uniform = torch.ones(actions.shape[0], device=actions.device)
    columns = task.start_columns
    if columns is not None and features.shape[1] == task.n_features:
        # a richer context basis (task.context_features): 20 demonstrations cannot determine
        # its hundreds of columns, so the start reads the linear block only (K = 0 elsewhere);
        # a reducer that already mixes the columns at the start (pre_pca) gets all of them
        linear = make_head(cfg, features[:, columns].shape[1], task.n_actions).to(features.device)
        linear.fit(features[:, columns], actions, uniform)
        K = torch.zeros_like(head.K, dtype=torch.float64)
        K[:, columns] = linear.K.to(torch.float64)
        head.set_parameters(linear.k.to(torch.float64), K, linear.covariance_matrix.double())
    else:
        head.fit(features, actions, uniform)
    spread = actions.std(0, correction=0) * cfg.task.exploration
    head.set_covariance(head.covariance_matrix + torch.diag(spread**2))


def make_components_drawer(task: Task, reducer, tensorboard: TensorBoard, shown: int):
    if task.image_shape is None or tensorboard is None:
        return None

    def draw(step: int) -> None:
        components = getattr(reducer, "components", None)  # [m, n] for the linear reducers
        pixels = task.image_shape[0] * task.image_shape[1]
        if components is not None and components.ndim == 2 and components.shape[0] == pixels:
            tensorboard.components(components[:, :shown], task.image_shape, step)

    return draw


def make_episode_drawer(cfg: DictConfig, task: Task, policy, tensorboard: TensorBoard):
    """Every ``log.video_every`` evaluations, one noise-free evaluation episode as a TensorBoard
    filmstrip (``log.video_frames`` frames); None when off or the task draws none. Where the
    task cannot draw (tetherball without OpenGL) it says so once and draws nothing more."""
    if task.render_episode is None or tensorboard is None or cfg.log.video_every <= 0:
        return None
    state = {"on": True}

    def draw(step: int) -> None:
        if not state["on"]:
            return
        try:
            frames = task.render_episode(
                policy, cfg.seed + EPISODE_SEED_OFFSET, cfg.log.video_frames
            )
        except Exception as error:  # noqa: BLE001 - a missing GL context, whatever raises it
            state["on"] = False
            reason = str(error).strip().splitlines()[0] if str(error).strip() else type(error)
            print(
                f"rwdr: evaluation episodes are not drawn ({reason}); on a headless machine "
                "set MUJOCO_GL=egl, or log.video_every=0",
                file=sys.stderr,
            )
            return
        tensorboard.episode(frames, step)

    return draw


def algorithm_options(cfg: DictConfig) -> dict:
    a = cfg.algo
    if a.name == "rwr":
        return dict(beta=a.beta)
    return dict(
        epsilon=a.epsilon,
        advantage=a.advantage,
        ridge=a.ridge,
        standardize=a.standardize,
        solver=DualSolverOptions(**a.solver),
    )


@dataclass
class Learner:
    """What a run (or one trial in lockstep) learns: Algorithm 1's reducer, controller head,
    policy and refit stepper, or a baseline's policy and optimisation step (no reducer and no
    head: ``n_features`` are its dims)."""

    reducer: torch.nn.Module | None
    head: LinearGaussianHead | None
    policy: TensorDictModuleBase
    stepper: OptimizationStepper
    n_features: int | None = None
    label: str | None = None  # the progress bar's, after the task (default: reducer/algo)
    columns: tuple[str, ...] = ()  # its metrics.csv columns after the common ones
    summary: Callable[[IterationLog], dict] | None = None  # its summary.json entries

    @property
    def dims(self) -> int:
        return self.reducer.n_components if self.reducer is not None else self.n_features


def build_learner(cfg: DictConfig, task: Task, fresh: bool) -> Learner:
    """The reducer (pretrained unless resuming: ``fresh=False``), the controller head, the
    stochastic policy, the REPS/RWR module and its refit stepper, and the imitation start of a
    task with demonstrations (fresh runs only). Draws from the global random streams exactly
    as a run of ``cfg.seed`` does after :func:`seed_everything`."""
    from rwdr.objectives import make_algorithm

    device = torch.device(cfg.device)
    reducer = build_reducer(cfg, task, pretrain=fresh).to(device)
    head = make_head(cfg, reducer.n_components, task.n_actions).to(device)
    policy = make_policy(reducer, head, return_log_prob=False)  # the refit needs no log-prob
    algorithm = make_algorithm(cfg.algo.name, **algorithm_options(cfg))
    stepper = make_stepper(cfg, task, algorithm, reducer, head)
    if task.demonstrations is not None and fresh:
        imitation_start(cfg, task, reducer, head)
    return Learner(reducer, head, policy, stepper)


def make_stepper(cfg: DictConfig, task: Task, algorithm, reducer, head) -> RefitStepper:
    """The refit of Algorithm 1 as the Trainer's optimisation step: the contextual one (with
    its episode window) for one-step tasks, the step-based one otherwise."""
    if task.keep_episodes is not None:  # contextual episodic: one step per episode
        return ContextualRefitStepper(
            algorithm,
            reducer,
            head,
            EpisodeWindow(task.keep_episodes),
            task.success_keys,
            task.exclude_key,
            trust_region=make_trust_region(cfg),
            min_window=cfg.task.min_window,
        )
    return RefitStepper(
        algorithm,
        reducer,
        head,
        task.horizon,
        task.success_keys,
        use_time_features=cfg.algo.time_features,
        trust_region=make_trust_region(cfg),
        episode_selection=task.refit_episodes,
    )


def make_trainer(
    collector: Collector, stepper: OptimizationStepper, loss_module, iterations_left: int
) -> Trainer:
    """The TorchRL Trainer of ``iterations_left`` batches: one optimisation step a batch, the
    refit (``stepper``), no optimiser, no logger of its own (the iteration log writes)."""
    return Trainer(
        collector=collector,
        total_frames=max(iterations_left, 0) * collector.requested_frames_per_batch,
        frame_skip=1,
        optim_steps_per_batch=1,
        loss_module=loss_module,
        optimizer=None,
        optimization_stepper=stepper,
        progress_bar=False,
        logger=None,
    )


def make_iteration_hooks(
    cfg: DictConfig,
    task: Task,
    learner: Learner,
    run_dir,
    envs: dict,
    outputs: tuple,
    random_state=None,
) -> tuple[IterationLog, Checkpointer]:
    """A run's :class:`IterationLog` (evaluating the learner's policy on ``envs["eval"]``)
    and its :class:`Checkpointer` of ``run_dir``; ``outputs`` = (metrics, tensorboard) of
    :func:`rwdr.recorder.open_run_outputs`, ``random_state`` a trial's own streams."""
    metrics, tensorboard = outputs
    log = IterationLog(
        learner.stepper,
        evaluator=functools.partial(
            evaluate,
            envs["eval"],
            learner.policy,
            task.horizon,
            task.success_keys,
            task.exclude_key,
        ),
        recorder=metrics,
        config=cfg,
        tensorboard=tensorboard,
        components=None
        if learner.reducer is None
        else make_components_drawer(task, learner.reducer, tensorboard, cfg.log.components_shown),
        episode=make_episode_drawer(cfg, task, learner.policy, tensorboard),
    )
    modules = {
        "reducer": learner.reducer,
        "head": learner.head,
        "stepper": learner.stepper,
        "log": log,
    }
    checkpointer = Checkpointer(
        run_dir,
        cfg,
        modules={name: module for name, module in modules.items() if module is not None},
        envs=envs,
        log=log,
        random=random_state,
    )
    return log, checkpointer
