"""Structured configs: the types Hydra checks, and the task registry.

The values live in ``conf/`` (YAML), each with its reason; these dataclasses declare each key,
its type and its range, and hold a default only for a key no YAML sets (one place per value),
so a key that is misspelt or a value of the wrong type fails when Hydra composes the config. What
each key's value may be is declared once, on its field (:func:`rwdr.ranges.ranged`; a task's
constants on the env's params); :func:`rwdr.validation.validate` checks every key against it and
then the relations between keys, with one line naming the key.
"""

from __future__ import annotations

import dataclasses
import os
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from hydra.core.config_store import ConfigStore
from omegaconf import MISSING, OmegaConf

from rwdr.envs.context_features import CONTEXT_FEATURES
from rwdr.envs.distractors import CHOICES as DISTRACTOR_KINDS
from rwdr.envs.lqr import LQRParams
from rwdr.envs.pixelworld import PixelWorldParams
from rwdr.objectives import ALGORITHMS as ALGORITHM_CLASSES
from rwdr.objectives import DualSolverOptions
from rwdr.objectives.losses import ADVANTAGE, BETA, EPSILON, RIDGE
from rwdr.policies import COVARIANCE_TYPES
from rwdr.ranges import (
    BOOL,
    COUNT,
    NO_UPDATE,
    NON_NEGATIVE,
    POSITIVE,
    POSITIVE_INTEGER,
    SEED,
    Items,
    Number,
    OneOf,
    Unranged,
    range_of,  # noqa: F401  (rwdr.config.range_of: the catalogue test reads ranges here)
    ranged,
)
from rwdr.reducers import REDUCERS as REDUCER_CLASSES
from rwdr.reducers.base import (
    BANDWIDTH,
    BINS,
    CONTROLLER_SHARE,
    DIMS_PATIENCE,
    DIMS_RULE,
    EXPLAINED_VARIANCE,
    FEATURES_KEPT,
    LANDMARKS,
    LEADING_SHARE,
    MAX_COMPONENTS,
    REFIT_READS_AT_MOST,
    REFIT_SHARE,
    REFIT_SIGNIFICANCE,
    REFIT_WHILE_BELOW,
    RESPONSE_LAGS,
    RESPONSE_SIGNIFICANCE,
    SIGNIFICANCE_UNIT,
    WEIGHTING,
)
from rwdr.refit import EPISODE_SELECTIONS
from rwdr.trust_region import STEP_SPLITS

# The choices each group or key allows: the modules that implement them own the lists.
# the task registry: {name: TaskKind}, filled once the task schemas are declared (below)
TASKS: dict[str, TaskKind] = {}
REDUCERS = tuple(REDUCER_CLASSES)
ALGORITHMS = tuple(ALGORITHM_CLASSES)
BASELINES = ("none", "ddpg", "ppo")


def conf_dir() -> Path:
    """The Hydra config folder: ``rwdr/conf`` in an installed package (``conf/`` is mapped
    there), the repository's ``conf/`` in a checkout."""
    installed = Path(__file__).resolve().parent / "conf"
    return installed if installed.is_dir() else Path(__file__).resolve().parents[1] / "conf"


class ConfigError(ValueError):
    """A config value outside what is allowed; the message names the key."""


# -- what each key allows: declared on its field (rwdr.ranges.ranged) ----------------------
# A key any value is valid for says why (Unranged), so that a new key without a declaration
# fails tests/test_config_catalogue.py.
# at least 2: the defaults (tetherball's task.nthread=2) must run on a one-CPU machine too
CPUS = max(os.cpu_count() or 1, 2)
THREADS = Number(low=1, high=CPUS, integer=True, why="the CPUs here; more would only contend")
PERIOD = Number(low=2, why="steps; a sinusoid sampled once a step needs 2 or more")


@dataclass
class DistractorConf:
    """``task.distractors``: the fields of ``rwdr.envs.distractors.DistractorParams``, valued
    in conf/task/distractors/default.yaml."""

    dims: int = ranged(COUNT, MISSING)  # K irrelevant features appended to the observation; 0: off
    # random_walk | white_noise | oscillation | mix
    kind: str = ranged(OneOf(DISTRACTOR_KINDS), MISSING)
    scale: float = ranged(POSITIVE, MISSING)
    # one fixed orthogonal rotation of [observation, distractors]
    rotate: bool = ranged(BOOL, MISSING)
    # the rotation and mix's assignment, for every run seed
    rotation_seed: int = ranged(SEED, MISSING)
    min_period: float = ranged(PERIOD, MISSING)  # oscillation periods (steps)
    max_period: float = ranged(PERIOD, MISSING)


@dataclass
class TaskConf:
    name: str = ranged(OneOf(TASKS), MISSING)
    episodes: int = ranged(POSITIVE_INTEGER, MISSING)  # episodes per iteration
    # steps per episode (learning and evaluation); gym: None ok
    horizon: int | None = ranged(POSITIVE_INTEGER, MISSING)
    # irrelevant features appended to the observation (step-based tasks; rwdr.envs.distractors)
    distractors: DistractorConf = field(default_factory=DistractorConf)
    # complete | first: which of a batch's episodes are refitted
    refit_episodes: str = ranged(OneOf(EPISODE_SELECTIONS), MISSING)


@dataclass
class GymTaskConf(TaskConf):
    horizon: int | None = ranged(  # gym: None, the env's own
        Number(low=1, integer=True, none="the env's max_episode_steps"), MISSING
    )
    # a Gymnasium id, "module:Id" allowed
    id: str = ranged(Unranged("a Gymnasium id, checked when Gymnasium makes it"), MISSING)
    # passed to gymnasium.make
    kwargs: dict[str, Any] = ranged(
        Unranged("passed to gymnasium.make, which checks them"), default_factory=dict
    )
    # observations standardised (start controller's statistics)
    standardize: bool = ranged(BOOL, MISSING)
    # start observations they come from (0: one batch's)
    standardize_samples: int = ranged(
        Number(low=0, integer=True, why="0: one batch's steps"), MISSING
    )


def _importable(schema: type) -> type:
    """Name the generated class after this module: sweep workers unpickle the config by
    reference, and a class pickled by value is another type to OmegaConf's merge checks."""
    schema.__module__ = __name__
    return schema


def task_schema(name: str, params: type) -> type:
    """A :class:`TaskConf` with one required field per constant of the env's ``params``
    dataclass (its type, tuples as lists, and its range), so that a task's constants are
    declared where the env defines them and valued in its YAML (a test checks the YAML against
    the defaults)."""
    hints = typing.get_type_hints(params)
    own = {f.name for f in dataclasses.fields(TaskConf)}
    schema_fields = []
    for constant in dataclasses.fields(params):
        if constant.name in own:
            continue
        kind = hints[constant.name]
        if typing.get_origin(kind) is tuple:
            kind = list[typing.get_args(kind)[0]]
        # the range declared on the env's constant is the key's
        schema_fields.append(
            (constant.name, kind, field(default=MISSING, metadata=constant.metadata))
        )
    return _importable(dataclasses.make_dataclass(name, schema_fields, bases=(TaskConf,)))


PixelWorldTaskConf = task_schema("PixelWorldTaskConf", PixelWorldParams)
LQRTaskConf = task_schema("LQRTaskConf", LQRParams)


@dataclass
class TetherballTaskConf(TaskConf):
    # contextual REPS fits on the last this many episodes
    keep_episodes: int = ranged(POSITIVE_INTEGER, MISSING)
    # imitation start: scripted demos in random contexts
    demonstrations: int = ranged(POSITIVE_INTEGER, MISSING)
    # initial policy std, as a fraction of the demos' weight std
    exploration: float = ranged(POSITIVE, MISSING)
    nthread: int = ranged(THREADS, MISSING)  # mujoco.rollout threads
    standardize: bool = ranged(BOOL, MISSING)  # contexts standardised before the reducers
    # start contexts their mean and std come from
    standardize_samples: int = ranged(POSITIVE_INTEGER, MISSING)
    # the first refit waits until the window holds this many turns
    min_window: int = ranged(POSITIVE_INTEGER, MISSING)
    # the controller's context basis (rwdr.envs.context_features)
    context_features: str = ranged(OneOf(CONTEXT_FEATURES), MISSING)
    # K opponent-state distractors appended to the context (rwdr.envs.tetherball.opponent)
    context_distractors: int = ranged(COUNT, MISSING)
    # N > 0: an N x N grey render of the turn's start from the robot appended to the context
    # (rwdr.envs.tetherball.vision; needs MuJoCo's offscreen renderer); 0: none
    context_image: int = ranged(COUNT, MISSING)
    # TetherballParams overrides
    params: dict[str, Any] = ranged(
        Unranged("TetherballParams fields, checked by TetherballParams.from_kwargs"),
        default_factory=dict,
    )


@dataclass
class TaskKind:
    """One task of the registry :data:`TASKS`: its schema (stored as ``task/base_<name>``), the
    env params whose relations :func:`check_relations` asks the env to check, and its maker,
    which :mod:`rwdr.tasks` registers (``make(cfg.task, device) -> Task``)."""

    schema: type
    params: type | None = None
    make: Any = None


TASKS.update(
    pixelworld=TaskKind(PixelWorldTaskConf, PixelWorldParams),
    gym=TaskKind(GymTaskConf),
    lqr=TaskKind(LQRTaskConf, LQRParams),
    tetherball=TaskKind(TetherballTaskConf),
)


@dataclass
class ReducerConf:
    """``reducer``: valued in conf/reducer/base_values.yaml (every option's starting values) and
    conf/reducer/<name>.yaml (what the option sets itself)."""

    name: str = ranged(OneOf(REDUCERS), MISSING)
    # the ranges of the constructors' options are declared in rwdr.reducers.base (read there too)
    explained_variance: float = ranged(EXPLAINED_VARIANCE, MISSING)
    # one of DIMS_RULES (docs/method.md, "Dimension rules")
    dims_rule: str = ranged(DIMS_RULE, MISSING)
    # controller rule: kept subspace within this x kl_bound
    controller_kl_fraction: float = ranged(POSITIVE, MISSING)
    # share, union: of the controller's whitened mean variance kept
    controller_share: float = ranged(CONTROLLER_SHARE, MISSING)
    # union_refit: of the new refit's whitened mean variance kept; None: controller_share
    refit_share: float | None = ranged(REFIT_SHARE, MISSING)
    # union_refit: the refit's directions significant at this level; None: all
    refit_significance: float | None = ranged(REFIT_SIGNIFICANCE, MISSING)
    # union_refit: the significance test's independent unit, step | episode
    refit_significance_unit: str = ranged(SIGNIFICANCE_UNIT, MISSING)
    # hysteresis: refits in a row asking for fewer dims before n falls
    dims_patience: int = ranged(DIMS_PATIENCE, MISSING)
    # union, union_refit: refits in a row asking for fewer dims before the threshold's n falls
    fall_patience: int = ranged(DIMS_PATIENCE, MISSING)
    # union, union_refit: n never below the fewest leading components carrying this share
    leading_share: float | None = ranged(LEADING_SHARE, MISSING)
    # union_refit with leading_share: the refit's directions only where the threshold cut them
    refit_gate: bool = ranged(BOOL, MISSING)
    # union_refit: the refit's directions only while the old controller reads less than this
    refit_while_below: float | None = ranged(REFIT_WHILE_BELOW, MISSING)
    refit_reads_at_most: float | None = ranged(REFIT_READS_AT_MOST, MISSING)
    # pca, rwpca: also the directions the actions move, at this significance; None: off
    response_significance: float | None = ranged(RESPONSE_SIGNIFICANCE, MISSING)
    response_lags: int = ranged(RESPONSE_LAGS, MISSING)  # the steps ahead it sums
    # controller rules: keep every direction while the old controller reads no feature
    full_until_controller: bool = ranged(BOOL, MISSING)
    # rwpca: rows (the paper's Cov(D Phi)) | cov
    weighting: str = ranged(WEIGHTING, MISSING)
    max_components: int | None = ranged(MAX_COMPONENTS, MISSING)
    landmarks: int = ranged(LANDMARKS, MISSING)  # kpca
    bandwidth: float | None = ranged(BANDWIDTH, MISSING)  # kpca; None = median heuristic
    # pre_pca: samples of the initial controller
    pretrain_samples: int = ranged(Number(low=0, integer=True, why="0: one batch's steps"), MISSING)
    # cmi: features kept; None = the dimension PCA finds on the first batch
    k: int | None = ranged(FEATURES_KEPT, MISSING)
    bins: int = ranged(BINS, MISSING)  # cmi: discretisation of features and return


def options_schema(name: str, options: type) -> type:
    """A mutable schema with the fields, types, ranges and defaults of a frozen options
    dataclass, so that Hydra can override each field while the dataclass stays their one home."""
    hints = typing.get_type_hints(options)
    schema = dataclasses.make_dataclass(
        name,
        [
            (f.name, hints[f.name], field(default=f.default, metadata=f.metadata))
            for f in dataclasses.fields(options)
        ],
    )
    return _importable(schema)


DualSolverConf = options_schema("DualSolverConf", DualSolverOptions)


@dataclass
class AlgoConf:
    """``algo``: valued in conf/algo/base_values.yaml and conf/algo/<name>.yaml; ``solver`` holds
    :class:`rwdr.objectives.DualSolverOptions`' own defaults (the Python API's too)."""

    name: str = ranged(OneOf(ALGORITHMS), MISSING)
    # the ranges of REPS's and RWR's options are declared in rwdr.objectives.losses (read there too)
    epsilon: float = ranged(EPSILON, MISSING)  # KL bound (REPS; reps: below log N, validate())
    # return_to_go | bellman (REPS step-based)
    advantage: str = ranged(ADVANTAGE, MISSING)
    # on v, standardised features (docs/method.md, "Hazards")
    ridge: float = ranged(RIDGE, MISSING)
    # psi standardised, returns scaled in the dual (method.md "Hazards")
    standardize: bool = ranged(BOOL, MISSING)
    # t/T, (t/T)^2, (t/T)^3 in psi (docs/method.md, "Hazards")
    time_features: bool = ranged(BOOL, MISSING)
    beta: float = ranged(BETA, MISSING)  # RWR temperature
    solver: DualSolverConf = field(default_factory=DualSolverConf)  # how the dual is minimised


@dataclass
class PolicyConf:
    covariance: str = ranged(OneOf(COVARIANCE_TYPES), MISSING)  # diag | full
    init_std: float = ranged(POSITIVE, MISSING)  # paper: identity covariance
    ridge: float = ranged(Number(low=0, why=NO_UPDATE), MISSING)  # weighted least squares, relative
    # 0: a refit that interpolates its samples (as many as coefficients: tetherball's 20
    # demonstrations for 21) leaves a zero residual std, so Sigma is singular
    min_std: float = ranged(
        Number(
            low=0,
            low_open=True,
            why="the std floor: 0 lets Sigma turn singular, NaN skips every update",
        ),
        MISSING,
    )
    trust_region: bool = ranged(BOOL, MISSING)  # project the refit onto KL(new || old) <= kl_bound
    kl_bound: float = ranged(POSITIVE, MISSING)  # conf/config.yaml: ${algo.epsilon}
    # nats per iteration (MORE's entropy bound); None: off
    max_entropy_drop: float | None = ranged(Number(low=0, low_open=True, none="off"), MISSING)
    # old controller -> new features least squares, relative
    projection_ridge: float = ranged(NON_NEGATIVE, MISSING)
    # one step for the mean and Sigma, or the mean's first (rwdr.trust_region.STEP_SPLITS)
    step_split: str = ranged(OneOf(STEP_SPLITS), MISSING)


@dataclass
class EvalConf:
    episodes: int = ranged(POSITIVE_INTEGER, MISSING)  # noise-free evaluation episodes (paper)
    # iterations between evaluations; the last iteration is always evaluated
    every: int = ranged(POSITIVE_INTEGER, MISSING)
    # also evaluate the start controller (row 0 of metrics.csv)
    at_start: bool = ranged(BOOL, MISSING)


@dataclass
class LogConf:
    tensorboard: bool = ranged(BOOL, MISSING)
    # component images also every this many iterations (0: at evals)
    components_every: int = ranged(
        Number(low=0, integer=True, why="0: at the evaluations only"), MISSING
    )
    components_shown: int = ranged(POSITIVE_INTEGER, MISSING)
    # evaluations between filmstrips of an evaluation episode (0: off)
    video_every: int = ranged(Number(low=0, integer=True, why="0: off"), MISSING)
    video_frames: int = ranged(POSITIVE_INTEGER, MISSING)
    progress: bool = ranged(BOOL, MISSING)


@dataclass
class BaselineConf:
    """``none`` (the REPS learner), ``ddpg`` or ``ppo`` (TorchRL DDPG / PPO on the raw
    features; docs/method.md, "Baselines"); their values are in conf/baseline/<name>.yaml
    (:data:`BASELINE_KEYS`: which keys each uses), and ``none`` uses none of them."""

    name: str = ranged(OneOf(BASELINES), MISSING)
    actor_lr: float = ranged(POSITIVE, MISSING)
    critic_lr: float = ranged(POSITIVE, MISSING)
    critic_weight_decay: float = ranged(NON_NEGATIVE, MISSING)
    gamma: float = ranged(Number(low=0, high=1, why="a discount"), MISSING)
    tau: float = ranged(
        Number(low=0, high=1, low_open=True, why="0: the target networks never move"), MISSING
    )
    batch_size: int = ranged(POSITIVE_INTEGER, MISSING)
    buffer_size: int = ranged(POSITIVE_INTEGER, MISSING)
    hidden: list[int] = ranged(Items(POSITIVE_INTEGER, why="the hidden layers' widths"), MISSING)
    ou_theta: float = ranged(NON_NEGATIVE, MISSING)
    ou_sigma: float = ranged(NON_NEGATIVE, MISSING)
    # update-to-data ratio (conf/baseline/ddpg.yaml: why not Lillicrap et al.'s 1)
    updates_per_step: float = ranged(
        Number(low=0, low_open=True, why="0: no update ever runs"), MISSING
    )
    warmup_steps: int = ranged(COUNT, MISSING)  # steps collected before the first update
    # auto, true or false: int8 observations in the replay
    compact_observations: str = ranged(OneOf(("auto", "true", "false"), any_case=True), MISSING)
    # torch's fused CPU/GPU Adam kernel (the same update, fewer passes)
    fused_adam: bool = ranged(BOOL, MISSING)
    # subnormal floats as 0 during a DDPG run (x86 CPUs)
    flush_denormal: bool = ranged(BOOL, MISSING)
    # PPO (conf/baseline/ppo.yaml); gamma and hidden above are shared with DDPG
    lr: float = ranged(POSITIVE, MISSING)  # Adam's step size, actor and critic
    adam_eps: float = ranged(POSITIVE, MISSING)
    gae_lambda: float = ranged(Number(low=0, high=1, why="GAE's lambda"), MISSING)
    clip_epsilon: float = ranged(
        Number(low=0, low_open=True, why="0: the ratio is clipped to 1 and nothing moves"),
        MISSING,
    )
    epochs: int = ranged(POSITIVE_INTEGER, MISSING)  # passes over each batch
    minibatch_size: int = ranged(POSITIVE_INTEGER, MISSING)  # frames per Adam step
    critic_coef: float = ranged(POSITIVE, MISSING)  # weight of the critic's loss
    entropy_coef: float = ranged(NON_NEGATIVE, MISSING)  # 0: no entropy term


@dataclass
class Config:
    task: TaskConf = MISSING
    reducer: ReducerConf = MISSING
    algo: AlgoConf = MISSING
    baseline: BaselineConf = MISSING
    policy: PolicyConf = field(default_factory=PolicyConf)
    eval: EvalConf = field(default_factory=EvalConf)
    log: LogConf = field(default_factory=LogConf)
    seed: int = ranged(SEED, MISSING)
    # seeds seed .. seed+trials-1 in lockstep in one process (rwdr.lockstep)
    trials: int = ranged(POSITIVE_INTEGER, MISSING)
    device: str = ranged(
        Unranged("cpu or cuda[:N], checked with the CUDA devices present"), MISSING
    )
    threads: int = ranged(THREADS, MISSING)  # torch CPU threads (see conf/config.yaml)
    iterations: int = ranged(POSITIVE_INTEGER, MISSING)  # at most; see stop_on_convergence
    kl_stop: float = ranged(POSITIVE, MISSING)  # docs/method.md, Algorithm 1 step 7
    stop_on_convergence: bool = ranged(BOOL, MISSING)
    method: str = ranged(
        Unranged(
            "set by +method=<preset> (Hydra refuses another); checked against "
            "reducer= and baseline= by check_overrides_apply"
        ),
        "custom",
    )  # a Fig. 4 method name when set through the method group
    # a run folder with summary.json is not run again (sweeps)
    skip_finished: bool = ranged(BOOL, MISSING)
    resume: bool = ranged(BOOL, MISSING)  # continue the run folder's last checkpoint.pt (if any)


def register_configs() -> None:
    from rwdr.launcher import job_subdir  # not at the top: rwdr.launcher imports this module

    if not OmegaConf.has_resolver("rwdr_job_subdir"):
        OmegaConf.register_new_resolver("rwdr_job_subdir", job_subdir)
    store = ConfigStore.instance()
    store.store(name="base_config", node=Config)
    for name, kind in TASKS.items():
        store.store(group="task", name=f"base_{name}", node=kind.schema)
    store.store(group="reducer", name="base_reducer", node=ReducerConf)
    store.store(group="algo", name="base_algo", node=AlgoConf)
    store.store(group="baseline", name="base_baseline", node=BaselineConf)
    store.store(group="baseline", name="none", node=BaselineConf(name="none"))


# The checks live in rwdr.validation, which imports this module's schemas; its public names
# stay importable from here, resolved on first use so that neither import order is a cycle.
VALIDATION_NAMES = (
    "ADDABLE_PREFIXES",
    "check_overrides_apply",
    "command_line_overrides",
    "inapplicable_overrides",
    "option_keys",
    "validate",
)


def __getattr__(name: str) -> Any:
    if name in VALIDATION_NAMES:
        from rwdr import validation

        return getattr(validation, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
