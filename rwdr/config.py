"""Structured configs: the types Hydra checks, and the value checks it cannot express.

The values live in ``conf/`` (YAML); these dataclasses only declare each key and its type, so a
key that is misspelt or a value of the wrong type fails when Hydra composes the config. What
each key's value may be is declared once, in :data:`RANGES`; :func:`validate` checks every key
against it and then the relations between keys, with one line naming the key.
"""

from __future__ import annotations

import dataclasses
import hashlib
import inspect
import math
import os
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from hydra.core.config_store import ConfigStore
from omegaconf import MISSING, DictConfig, ListConfig, OmegaConf

from rwdr.envs.distractors import CHOICES as DISTRACTOR_KINDS
from rwdr.envs.lqr import LQRParams
from rwdr.envs.pixelworld import PixelWorldParams
from rwdr.objectives import ADVANTAGES, DualSolverOptions
from rwdr.objectives import ALGORITHMS as ALGORITHM_CLASSES
from rwdr.policies import COVARIANCE_TYPES
from rwdr.reducers import CONTROLLER_DIMS_RULES, DIMS_RULES, WEIGHTINGS
from rwdr.reducers import REDUCERS as REDUCER_CLASSES
from rwdr.refit import EPISODE_SELECTIONS

# The choices each group or key allows: the modules that implement them own the lists.
TASKS = ("pixelworld", "gym", "lqr", "tetherball")  # rwdr.tasks.make_task
REDUCERS = tuple(REDUCER_CLASSES)
ALGORITHMS = tuple(ALGORITHM_CLASSES)
BASELINES = ("none", "ddpg")


def conf_dir() -> Path:
    """The Hydra config folder: ``rwdr/conf`` in an installed package (``conf/`` is mapped
    there), the repository's ``conf/`` in a checkout."""
    installed = Path(__file__).resolve().parent / "conf"
    return installed if installed.is_dir() else Path(__file__).resolve().parents[1] / "conf"


class ConfigError(ValueError):
    """A config value outside what is allowed; the message names the key."""


# -- what each key allows ---------------------------------------------------------------------
# One declaration per key of every schema (the RANGES table below): validate() checks a value
# against it, and tests/test_config_catalogue.py derives out-of-range values from it.
def _number_text(x: float) -> str:
    return str(int(x)) if float(x).is_integer() else repr(x)


@dataclass(frozen=True)
class Number:
    """A finite number (an integer where ``integer``) in [low, high], an end open where said;
    None too where ``none`` says what None means. ``why``: the reason, told in the message.

    Examples:
        >>> bins = Number(low=2, integer=True, why="one bin carries no information")
        >>> bins.allows(8), bins.allows(1), bins.describe()
        (True, False, 'an integer >= 2 (one bin carries no information)')
        >>> Number(low=0, high=1, low_open=True).describe()
        'a number in (0, 1]'
        >>> Number(low=0, low_open=True, none="off").allows(float("nan"))
        False
    """

    low: float = -math.inf
    high: float = math.inf
    low_open: bool = False
    high_open: bool = False
    integer: bool = False
    none: str | None = None
    why: str = ""

    def allows(self, value: Any) -> bool:
        if value is None:
            return self.none is not None
        if isinstance(value, bool) or not isinstance(value, int if self.integer else int | float):
            return False
        if not math.isfinite(value):
            return False
        above = value > self.low if self.low_open else value >= self.low
        below = value < self.high if self.high_open else value <= self.high
        return above and below

    def describe(self) -> str:
        kind, article = ("integer", "an") if self.integer else ("number", "a")
        low, high = _number_text(self.low), _number_text(self.high)
        lowest = (self.low, self.low_open)
        if self.high < math.inf:
            left, right = "(" if self.low_open else "[", ")" if self.high_open else "]"
            text = f"{article} {kind} in {left}{low}, {high}{right}"
        elif self.low == -math.inf:
            text = f"a finite {kind}"
        elif lowest == (0, True) or (self.integer and lowest == (1, False)):
            text = "a positive integer" if self.integer else "a positive finite number"
        else:
            sign = ">" if self.low_open else ">="
            text = f"{article} {'' if self.integer else 'finite '}{kind} {sign} {low}"
        if self.none is not None:
            text += f", or null ({self.none})"
        return f"{text} ({self.why})" if self.why else text


@dataclass(frozen=True)
class Items:
    """A list of ``length`` entries (any length but 0 when None), each allowed by ``item``."""

    item: Number
    length: int | None = None
    why: str = ""

    def allows(self, value: Any) -> bool:
        if not isinstance(value, ListConfig | list | tuple):
            return False
        size_ok = len(value) == self.length if self.length is not None else len(value) > 0
        return size_ok and all(self.item.allows(v) for v in value)

    def describe(self) -> str:
        size = f"a list of {self.length} entries" if self.length is not None else "a non-empty list"
        text = f"{size}, each {self.item.describe()}"
        return f"{text} ({self.why})" if self.why else text


@dataclass(frozen=True)
class OneOf:
    """One of ``options`` (compared in lower case where ``any_case``: a bool override of a str
    key arrives as "True")."""

    options: tuple[str, ...]
    any_case: bool = False

    def allows(self, value: Any) -> bool:
        return (str(value).lower() if self.any_case else value) in self.options

    def describe(self) -> str:
        return f"one of {', '.join(self.options)}"


@dataclass(frozen=True)
class Unranged:
    """A key any value of its type is valid for (Hydra checks the type), and why."""

    reason: str

    def allows(self, value: Any) -> bool:
        return True

    def describe(self) -> str:
        return f"any value ({self.reason})"


@dataclass
class DistractorConf:
    """``task.distractors``: the fields of ``rwdr.envs.distractors.DistractorParams``, valued
    in conf/task/distractors/default.yaml."""

    dims: int = MISSING  # K irrelevant features appended to the observation; 0: off
    kind: str = MISSING  # random_walk | white_noise | oscillation | mix
    scale: float = MISSING
    rotate: bool = MISSING  # one fixed orthogonal rotation of [observation, distractors]
    rotation_seed: int = MISSING  # the rotation and mix's assignment, for every run seed
    min_period: float = MISSING  # oscillation periods (steps)
    max_period: float = MISSING


@dataclass
class TaskConf:
    name: str = MISSING
    episodes: int = MISSING  # episodes per iteration
    horizon: int | None = MISSING  # steps per episode (learning and evaluation); gym: None ok
    # irrelevant features appended to the observation (step-based tasks; rwdr.envs.distractors)
    distractors: DistractorConf = field(default_factory=DistractorConf)
    refit_episodes: str = MISSING  # complete | first: which of a batch's episodes are refitted


@dataclass
class GymTaskConf(TaskConf):
    id: str = MISSING  # a Gymnasium id, "module:Id" allowed
    kwargs: dict[str, Any] = field(default_factory=dict)  # passed to gymnasium.make
    standardize: bool = MISSING  # observations standardised (start controller's statistics)
    standardize_samples: int = MISSING  # start observations they come from (0: one batch's)


def _importable(schema: type) -> type:
    """Name the generated class after this module: sweep workers unpickle the config by
    reference, and a class pickled by value is another type to OmegaConf's merge checks."""
    schema.__module__ = __name__
    return schema


def task_schema(name: str, params: type) -> type:
    """A :class:`TaskConf` with one required field per constant of the env's ``params``
    dataclass (its type; tuples as lists), so that a task's constants are declared where the
    env defines them and valued in its YAML (a test checks the YAML against the defaults)."""
    hints = typing.get_type_hints(params)
    own = {f.name for f in dataclasses.fields(TaskConf)}
    schema_fields = []
    for constant in dataclasses.fields(params):
        if constant.name in own:
            continue
        kind = hints[constant.name]
        if typing.get_origin(kind) is tuple:
            kind = list[typing.get_args(kind)[0]]
        schema_fields.append((constant.name, kind, field(default=MISSING)))
    return _importable(dataclasses.make_dataclass(name, schema_fields, bases=(TaskConf,)))


PixelWorldTaskConf = task_schema("PixelWorldTaskConf", PixelWorldParams)
LQRTaskConf = task_schema("LQRTaskConf", LQRParams)


@dataclass
class TetherballTaskConf(TaskConf):
    keep_episodes: int = MISSING  # contextual REPS fits on the last this many episodes
    demonstrations: int = MISSING  # imitation start: scripted demos in random contexts
    exploration: float = MISSING  # initial policy std, as a fraction of the demos' weight std
    nthread: int = MISSING  # mujoco.rollout threads
    standardize: bool = True  # contexts standardised before the reducers
    standardize_samples: int = 2000  # start contexts their mean and std come from
    min_window: int = MISSING  # the first refit waits until the window holds this many turns
    params: dict[str, Any] = field(default_factory=dict)  # TetherballParams overrides


@dataclass
class ReducerConf:
    name: str = MISSING
    explained_variance: float = MISSING
    dims_rule: str = MISSING  # one of DIMS_RULES (docs/method.md, "Dimension rules")
    controller_kl_fraction: float = 0.1  # controller rule: kept subspace within this x kl_bound
    controller_share: float = 0.95  # share, union: of the controller's whitened mean variance kept
    dims_patience: int = 3  # hysteresis: refits in a row asking for fewer dims before n falls
    weighting: str = "rows"  # rwpca: rows (the paper's Cov(D Phi)) | cov
    max_components: int | None = None
    landmarks: int = 1000  # kpca
    bandwidth: float | None = None  # kpca; None = median heuristic
    pretrain_samples: int = 0  # pre_pca: samples of the initial controller
    k: int | None = None  # cmi: features kept; None = the dimension PCA finds on the first batch
    bins: int = 8  # cmi: discretisation of features and return


def options_schema(name: str, options: type) -> type:
    """A mutable schema with the fields, types and defaults of a frozen options dataclass, so
    that Hydra can override each field while the dataclass stays their one home."""
    hints = typing.get_type_hints(options)
    schema = dataclasses.make_dataclass(
        name,
        [(f.name, hints[f.name], field(default=f.default)) for f in dataclasses.fields(options)],
    )
    return _importable(schema)


DualSolverConf = options_schema("DualSolverConf", DualSolverOptions)


@dataclass
class AlgoConf:
    name: str = MISSING
    epsilon: float = MISSING  # KL bound (REPS)
    advantage: str = "return_to_go"  # return_to_go | bellman (REPS step-based)
    ridge: float = 1e-3  # on v, standardised features (docs/method.md, "Hazards")
    standardize: bool = True  # psi standardised, returns scaled in the dual (method.md "Hazards")
    time_features: bool = True  # t/T, (t/T)^2, (t/T)^3 in psi (docs/method.md, "Hazards")
    beta: float = 10.0  # RWR temperature
    solver: DualSolverConf = field(default_factory=DualSolverConf)  # how the dual is minimised


@dataclass
class PolicyConf:
    covariance: str = "diag"  # diag | full
    init_std: float = 1.0  # paper: identity covariance
    ridge: float = 1e-8  # weighted least squares, relative
    min_std: float = 1e-6
    trust_region: bool = True  # project the refit onto KL(new || old) <= kl_bound
    kl_bound: float = MISSING  # conf/config.yaml: ${algo.epsilon}
    max_entropy_drop: float | None = None  # nats per iteration (MORE's entropy bound); None: off
    projection_ridge: float = 1e-10  # old controller -> new features least squares, relative


@dataclass
class EvalConf:
    episodes: int = 1000  # noise-free evaluation episodes (paper)
    every: int = 5  # iterations between evaluations; the last iteration is always evaluated
    at_start: bool = True  # also evaluate the start controller (row 0 of metrics.csv)


@dataclass
class LogConf:
    tensorboard: bool = True
    components_every: int = 5  # component images also every this many iterations (0: at evals)
    components_shown: int = 8
    video_every: int = 2  # evaluations between filmstrips of an evaluation episode (0: off)
    video_frames: int = 16
    progress: bool = True


@dataclass
class BaselineConf:
    """``none`` (the REPS learner) or ``ddpg`` (TorchRL DDPG on the raw features;
    docs/method.md, "Baselines")."""

    name: str = "none"
    actor_lr: float = 1e-4
    critic_lr: float = 1e-3
    critic_weight_decay: float = 1e-2
    gamma: float = 0.99
    tau: float = 0.001
    batch_size: int = 64
    buffer_size: int = 1_000_000
    hidden: list[int] = field(default_factory=lambda: [400, 300])
    ou_theta: float = 0.15
    ou_sigma: float = 0.2
    updates_per_step: float = 1.0  # update-to-data ratio (Lillicrap et al.: 1)
    warmup_steps: int = 0  # steps collected before the first update
    compact_observations: str = "auto"  # auto, true or false: int8 observations in the replay
    fused_adam: bool = True  # torch's fused CPU/GPU Adam kernel (the same update, fewer passes)
    flush_denormal: bool = True  # subnormal floats as 0 during a DDPG run (x86 CPUs)


@dataclass
class Config:
    task: TaskConf = MISSING
    reducer: ReducerConf = MISSING
    algo: AlgoConf = MISSING
    baseline: BaselineConf = MISSING
    policy: PolicyConf = field(default_factory=PolicyConf)
    eval: EvalConf = field(default_factory=EvalConf)
    log: LogConf = field(default_factory=LogConf)
    seed: int = 0
    trials: int = 1  # seeds seed .. seed+trials-1 in lockstep in one process (rwdr.lockstep)
    device: str = "cpu"
    threads: int = 1  # torch CPU threads (see conf/config.yaml)
    iterations: int = 50  # at most; see stop_on_convergence
    kl_stop: float = 0.1  # docs/method.md, Algorithm 1 step 7
    stop_on_convergence: bool = False
    method: str = "custom"  # a Fig. 4 method name when set through the method group
    skip_finished: bool = False  # a run folder with summary.json is not run again (sweeps)
    resume: bool = False  # continue the run folder's last checkpoint.pt (if any)


POSITIVE_INTEGER = Number(low=1, integer=True)
COUNT = Number(low=0, integer=True)
POSITIVE = Number(low=0, low_open=True)
NON_NEGATIVE = Number(low=0)
FINITE = Number()
FRACTION = Number(low=0, high=1, low_open=True)
UNIT = Number(low=0, high=1)  # a coordinate of the unit square
SEED = Number(low=0, high=2**32, high_open=True, integer=True, why="NumPy's seed range")
# at least 2: the defaults (tetherball's task.nthread=2) must run on a one-CPU machine too
CPUS = max(os.cpu_count() or 1, 2)
THREADS = Number(low=1, high=CPUS, integer=True, why="the CPUs here; more would only contend")
BOOL = Unranged("true or false: Hydra checks the type")
PERIOD = Number(low=2, why="steps; a sinusoid sampled once a step needs 2 or more")
NO_UPDATE = "NaN or inf would skip every update"
LQR_OVERFLOW = "larger overflows the float32 features within an episode"

# What each key of each schema allows: validate() checks it, and the catalogue test derives an
# invalid value of every key from it. A key any value is valid for says why (Unranged), so that
# a new key without an entry fails that test. A subclass's entry wins over its base's.
RANGES: dict[type, dict[str, Number | Items | OneOf | Unranged]] = {
    Config: {
        "seed": SEED,
        "device": Unranged("cpu or cuda[:N], checked with the CUDA devices present"),
        "threads": THREADS,
        "trials": POSITIVE_INTEGER,
        "iterations": POSITIVE_INTEGER,
        "kl_stop": POSITIVE,
        "stop_on_convergence": BOOL,
        "method": Unranged(
            "set by +method=<preset> (Hydra refuses another); checked against "
            "reducer= and baseline= by check_overrides_apply"
        ),
        "skip_finished": BOOL,
        "resume": BOOL,
    },
    TaskConf: {
        "name": OneOf(TASKS),
        "episodes": POSITIVE_INTEGER,
        "horizon": POSITIVE_INTEGER,
        "refit_episodes": OneOf(EPISODE_SELECTIONS),
    },
    DistractorConf: {
        "dims": COUNT,
        "kind": OneOf(DISTRACTOR_KINDS),
        "scale": POSITIVE,
        "rotate": BOOL,
        "rotation_seed": SEED,
        "min_period": PERIOD,
        "max_period": PERIOD,
    },
    GymTaskConf: {
        "horizon": Number(low=1, integer=True, none="the env's max_episode_steps"),
        "id": Unranged("a Gymnasium id, checked when Gymnasium makes it"),
        "kwargs": Unranged("passed to gymnasium.make, which checks them"),
        "standardize": BOOL,
        "standardize_samples": Number(low=0, integer=True, why="0: one batch's steps"),
    },
    PixelWorldTaskConf: {
        "coin": Items(UNIT, length=2, why="an (x, y) point of the unit square"),
        "goal": Items(UNIT, length=2, why="an (x, y) point of the unit square"),
        "reach_radius": POSITIVE,
        "wall_y": Number(low=0, high=1, low_open=True, high_open=True),
        "hole_width": Number(low=0, high=1, low_open=True),
        "hole_speed": FINITE,
        "max_speed": POSITIVE,
        "start_margin": Number(low=0, high=0.5, high_open=True, why="the start band's half-width"),
        "cell_size": POSITIVE,
        "grid_size": POSITIVE_INTEGER,
        "pickup_reward": FINITE,
        "delivery_reward": FINITE,
        "penalty": FINITE,
        "background_value": FINITE,
        "wall_value": FINITE,
        "agent_value": FINITE,
        "goal_value": FINITE,
        "coin_value": FINITE,
        "pixel_noise": NON_NEGATIVE,
    },
    LQRTaskConf: {
        "state_dim": POSITIVE_INTEGER,
        "action_dim": POSITIVE_INTEGER,
        "redundant_features": COUNT,
        "feature_noise": Number(low=0, high=1e6, why=LQR_OVERFLOW),
        "action_cost": NON_NEGATIVE,
        "init_range": POSITIVE,
        "max_action": POSITIVE,
        "dt": Number(low=0, high=1e6, low_open=True, why=LQR_OVERFLOW),
        "mixing_seed": SEED,
        "irrelevant_dim": COUNT,
        "irrelevant_features": COUNT,
        "walk_std": NON_NEGATIVE,
    },
    TetherballTaskConf: {
        "keep_episodes": POSITIVE_INTEGER,
        "demonstrations": POSITIVE_INTEGER,
        "exploration": POSITIVE,
        "nthread": THREADS,
        "standardize": BOOL,
        "standardize_samples": POSITIVE_INTEGER,
        "min_window": POSITIVE_INTEGER,
        "params": Unranged("TetherballParams fields, checked by TetherballParams.from_kwargs"),
    },
    ReducerConf: {
        "name": OneOf(REDUCERS),
        "explained_variance": FRACTION,
        "dims_rule": OneOf(DIMS_RULES),
        "controller_kl_fraction": POSITIVE,
        "controller_share": FRACTION,
        "dims_patience": POSITIVE_INTEGER,
        "weighting": OneOf(WEIGHTINGS),
        "max_components": Number(low=1, integer=True, none="no cap"),
        "landmarks": POSITIVE_INTEGER,
        "bandwidth": Number(low=0, low_open=True, none="the median heuristic"),
        "pretrain_samples": Number(low=0, integer=True, why="0: one batch's steps"),
        "k": Number(low=1, integer=True, none="the dimension PCA finds on the first batch"),
        "bins": Number(low=2, integer=True, why="one bin carries no information"),
    },
    AlgoConf: {
        "name": OneOf(ALGORITHMS),
        "epsilon": POSITIVE,  # reps: also below log N, see validate()
        "advantage": OneOf(ADVANTAGES),
        "ridge": Number(low=0, why=NO_UPDATE),
        "standardize": BOOL,
        "time_features": BOOL,
        "beta": POSITIVE,
    },
    DualSolverConf: {  # as DualSolverOptions checks them (eta_min < eta_max: validate())
        "max_iter": POSITIVE_INTEGER,
        "max_restarts": COUNT,
        "tolerance_grad": NON_NEGATIVE,
        "tolerance_change": NON_NEGATIVE,
        "history_size": POSITIVE_INTEGER,
        "eta_min": POSITIVE,
        "eta_max": POSITIVE,
        "precondition": BOOL,
        "recondition": BOOL,
        "convergence_tol": NON_NEGATIVE,
        "max_kl_violation": NON_NEGATIVE,
    },
    PolicyConf: {
        "covariance": OneOf(COVARIANCE_TYPES),
        "init_std": POSITIVE,
        "ridge": Number(low=0, why=NO_UPDATE),
        # 0: a refit that interpolates its samples (as many as coefficients: tetherball's 20
        # demonstrations for 21) leaves a zero residual std, so Sigma is singular
        "min_std": Number(
            low=0,
            low_open=True,
            why="the std floor: 0 lets Sigma turn singular, NaN skips every update",
        ),
        "trust_region": BOOL,
        "kl_bound": POSITIVE,
        "max_entropy_drop": Number(low=0, low_open=True, none="off"),
        "projection_ridge": NON_NEGATIVE,
    },
    EvalConf: {
        "episodes": POSITIVE_INTEGER,
        "every": POSITIVE_INTEGER,
        "at_start": BOOL,
    },
    LogConf: {
        "tensorboard": BOOL,
        "components_every": Number(low=0, integer=True, why="0: at the evaluations only"),
        "components_shown": POSITIVE_INTEGER,
        "video_every": Number(low=0, integer=True, why="0: off"),
        "video_frames": POSITIVE_INTEGER,
        "progress": BOOL,
    },
    BaselineConf: {
        "name": OneOf(BASELINES),
        "actor_lr": POSITIVE,
        "critic_lr": POSITIVE,
        "critic_weight_decay": NON_NEGATIVE,
        "gamma": Number(low=0, high=1, why="a discount"),
        "tau": Number(low=0, high=1, low_open=True, why="0: the target networks never move"),
        "batch_size": POSITIVE_INTEGER,
        "buffer_size": POSITIVE_INTEGER,
        "hidden": Items(POSITIVE_INTEGER, why="the hidden layers' widths"),
        "ou_theta": NON_NEGATIVE,
        "ou_sigma": NON_NEGATIVE,
        "updates_per_step": Number(low=0, low_open=True, why="0: no update ever runs"),
        "warmup_steps": COUNT,
        "compact_observations": OneOf(("auto", "true", "false"), any_case=True),
        "fused_adam": BOOL,
        "flush_denormal": BOOL,
    },
}


def range_of(schema: type, key: str) -> Number | Items | OneOf | Unranged:
    """What ``key`` of ``schema`` allows (its own entry, else its nearest base's)."""
    for cls in schema.__mro__:
        if key in RANGES.get(cls, {}):
            return RANGES[cls][key]
    raise KeyError(f"{schema.__name__}.{key} has no entry in rwdr.config.RANGES")


SUBDIR_MAX_CHARS = 100  # longer override lists are cut and told apart by a hash


def job_subdir(overrides: str, seed: Any, trials: Any = 1) -> str:
    """A sweep job's sub-folder: ``<overrides>/seed=<k>``, or ``seed=<k>`` without overrides;
    a job of ``trials=K`` trials in lockstep: ``<overrides>/seeds=<k>-<k+K-1>`` (its trials
    write ``seed=<s>/`` inside).

    ``/`` in a value becomes ``_``, so no value places a job outside the sweep folder; a long
    override list is cut and ended with a hash of the whole.

    Examples:
        >>> job_subdir("reducer=pca,algo.epsilon=0.5", 0)
        'reducer=pca,algo.epsilon=0.5/seed=0'
        >>> job_subdir("", 3)
        'seed=3'
        >>> job_subdir("task.id=../../x", 1)
        'task.id=.._.._x/seed=1'
        >>> job_subdir("reducer=pca", 0, 20)
        'reducer=pca/seeds=0-19'
    """
    folder = str(overrides).replace("/", "_").replace("\\", "_")
    if folder in (".", ".."):
        folder = folder.replace(".", "_")
    if len(folder) > SUBDIR_MAX_CHARS:
        digest = hashlib.sha1(folder.encode()).hexdigest()[:8]
        folder = f"{folder[: SUBDIR_MAX_CHARS - 9]}-{digest}"
    if int(trials) > 1:
        last = f"seeds={seed}-{int(seed) + int(trials) - 1}"
    else:
        last = f"seed={seed}"
    return f"{folder}/{last}" if folder else last


def register_configs() -> None:
    if not OmegaConf.has_resolver("rwdr_job_subdir"):
        OmegaConf.register_new_resolver("rwdr_job_subdir", job_subdir)
    store = ConfigStore.instance()
    store.store(name="base_config", node=Config)
    store.store(group="task", name="base_pixelworld", node=PixelWorldTaskConf)
    store.store(group="task", name="base_gym", node=GymTaskConf)
    store.store(group="task", name="base_lqr", node=LQRTaskConf)
    store.store(group="task", name="base_tetherball", node=TetherballTaskConf)
    store.store(group="reducer", name="base_reducer", node=ReducerConf)
    store.store(group="algo", name="base_algo", node=AlgoConf)
    store.store(group="baseline", name="base_baseline", node=BaselineConf)
    store.store(group="baseline", name="none", node=BaselineConf(name="none"))


def _require(condition: bool, key: str, allowed: str, value: Any) -> None:
    """One line naming the key, what it must be and what it was."""
    if not condition:
        raise ConfigError(f"{key} must be {allowed}, got {value!r}")


# The keys of each group that an option uses; the schema is shared (one flat node per group),
# so without this check a key of another option would be accepted and ignored.
ALGORITHM_KEYS = {
    "reps": {"name", "epsilon", "advantage", "ridge", "standardize", "time_features", "solver"},
    "rwr": {"name", "epsilon", "beta"},  # epsilon: the trust region's default bound
}
BASELINE_KEYS = {
    "none": {"name"},
    "ddpg": {f.name for f in dataclasses.fields(BaselineConf)},
}


def reducer_keys(name: str) -> set[str]:
    """The ``reducer.*`` keys reducer ``name`` uses: its constructor's options, plus the ones
    the builder turns into them (``controller_kl_fraction``; pre_pca's ``pretrain_samples``)."""
    accepted = set(inspect.signature(REDUCER_CLASSES[name].__init__).parameters)
    keys = {"name"} | {f.name for f in dataclasses.fields(ReducerConf) if f.name in accepted}
    if "controller_kl" in accepted:
        keys.add("controller_kl_fraction")
    if name == "pre_pca":
        keys.add("pretrain_samples")
    return keys


def option_keys(group: str, name: str) -> set[str] | None:
    """The keys of ``group`` (reducer, algo, baseline) that its option ``name`` uses; None for
    the other groups, whose every key is used."""
    if group == "reducer":
        return reducer_keys(name)
    if group == "algo":
        return ALGORITHM_KEYS[name]
    if group == "baseline":
        return BASELINE_KEYS[name]
    return None


def inapplicable_overrides(cfg: DictConfig, overrides: list[str]) -> dict[str, str]:
    """{override: why} for each ``reducer.*``, ``algo.*`` or ``baseline.*`` override that the
    option ``cfg`` chose does not use."""
    ddpg = cfg.baseline.name == "ddpg"
    found = {}
    for override in overrides:
        key = override.split("=", 1)[0].lstrip("+~")
        group, _, rest = key.partition(".")
        if not rest or group not in ("reducer", "algo", "baseline"):
            continue
        name = cfg[group].name
        if ddpg and group in ("reducer", "algo"):
            found[override] = (
                f"{key} does not apply with baseline=ddpg (DDPG learns on the raw features)"
            )
            continue
        allowed = option_keys(group, name)
        if rest.split(".")[0] not in allowed:
            used = ", ".join(sorted(allowed - {"name"})) or "none"
            found[override] = f"{key} does not apply to {group}={name} (its keys: {used})"
    return found


def command_line_overrides() -> list[str]:
    """This job's command-line overrides (``key=value``), or none outside a Hydra run."""
    from hydra.core.hydra_config import HydraConfig

    return list(HydraConfig.get().overrides.task) if HydraConfig.initialized() else []


# keys under which `+key=value` may add what the schema leaves open (free-form dicts)
ADDABLE_PREFIXES = ("task.kwargs.", "task.params.")


def check_overrides_apply(cfg: DictConfig, overrides: list[str]) -> None:
    """Refuse a command-line ``reducer.*``, ``algo.*`` or ``baseline.*`` key that the chosen
    option does not use (``reducer=pca reducer.landmarks=5``), with one line naming it. Only
    the command line is checked: presets (a task's YAML) may set keys for several options, and
    a sweep over options sets an option's own key in its YAML (conf/reducer/<name>.yaml)."""
    for override in overrides:
        key = override.split("=", 1)[0]
        if key.startswith("+") and not key.startswith("++"):
            name = key.lstrip("+")
            if name != "method" and not name.startswith(ADDABLE_PREFIXES):
                # `+` is Hydra's "add a key that is not there": it bypasses struct mode by
                # design, so a misspelt key would be added and never read
                raise ConfigError(
                    f"{key}: `+` adds a key the config does not have, and rwdr would ignore it; "
                    f"drop the + (a known key) or check the spelling of {name!r}"
                )
    found = inapplicable_overrides(cfg, overrides)
    if found:
        raise ConfigError(next(iter(found.values())))
    method = cfg.get("method", "custom")
    if method != "custom":
        chosen = "ddpg" if cfg.baseline.name == "ddpg" else cfg.reducer.name
        if chosen != method:
            contradiction = "baseline=ddpg" if chosen == "ddpg" else f"reducer={chosen}"
            raise ConfigError(
                f"+method={method} with {contradiction} would run {chosen} and report it as "
                f"{method}: drop one of the two"
            )


def check_node(node: DictConfig, prefix: str = "") -> None:
    """Check each key of ``node`` that its option uses against :data:`RANGES`, in schema order
    (``algo`` before ``policy``, whose ``kl_bound`` it sets), nested schemas in turn."""
    schema = OmegaConf.get_type(node)
    names = [f.name for f in dataclasses.fields(schema)]
    used = None
    if "name" in names:  # an option of a group: its name first, then the keys it uses
        _check_value(schema, "name", node.name, prefix)
        used = option_keys(prefix.rstrip("."), node.name)
    for name in names:
        if used is not None and name not in used:
            continue
        value = node[name]
        if isinstance(value, DictConfig) and dataclasses.is_dataclass(OmegaConf.get_type(value)):
            check_node(value, f"{prefix}{name}.")
        else:
            _check_value(schema, name, value, prefix)


def _check_value(schema: type, name: str, value: Any, prefix: str) -> None:
    allowed = range_of(schema, name)
    if not allowed.allows(value):
        raise ConfigError(f"{prefix}{name} must be {allowed.describe()}, got {value!r}")


def reps_samples(cfg: DictConfig) -> tuple[int, str] | None:
    """The most samples one REPS dual sees and where that number comes from; None where it is
    known only once the env is made (a Gymnasium task's own horizon)."""
    if cfg.task.name == "tetherball":
        return cfg.task.keep_episodes, "task.keep_episodes turns"
    if cfg.task.horizon is None:
        return None
    return cfg.task.episodes * cfg.task.horizon, "task.episodes x task.horizon steps"


def check_relations(cfg: DictConfig) -> None:
    """The checks that involve more than one key (each key's own range is checked before)."""
    task, reducer, algo, baseline = cfg.task, cfg.reducer, cfg.algo, cfg.baseline
    last_seed = cfg.seed + cfg.trials - 1
    _require(
        last_seed < 2**32, "trials", f"at most {2**32 - cfg.seed} from seed={cfg.seed}", cfg.trials
    )
    if reducer.dims_rule in CONTROLLER_DIMS_RULES:
        _require(
            reducer.name != "kpca",
            "reducer.dims_rule",
            "threshold, monotone, hysteresis or gradual with reducer=kpca (its eigenproblem's "
            "rows are landmarks)",
            reducer.dims_rule,
        )
    try:
        DualSolverOptions(**algo.solver)
    except ValueError as error:  # eta_min < eta_max; "<field> must be ...": its checks live there
        raise ConfigError(f"algo.solver.{error}") from None
    samples = reps_samples(cfg)
    if algo.name == "reps" and baseline.name == "none" and samples is not None:
        # KL(weights || uniform) <= log N, with equality for all weight on one sample: a bound
        # of log N or more never binds, and the weights are the one best sample's, whose refit
        # is skipped or fits one sample (docs/method.md, "The dual's numerics")
        n, source = samples
        _require(
            algo.epsilon < math.log(n),
            "algo.epsilon",
            f"below log(N) = {math.log(n):.3g} for the N = {n} samples of a REPS dual ({source}):"
            " a larger KL bound admits all weight on one sample",
            algo.epsilon,
        )
    distractors = task.distractors
    _require(
        distractors.min_period <= distractors.max_period,
        "task.distractors.min_period",
        f"at most task.distractors.max_period={distractors.max_period}",
        distractors.min_period,
    )
    if task.name == "tetherball":
        _require(
            distractors.dims == 0,
            "task.distractors.dims",
            "0 with task=tetherball (one step per turn: the distractors are processes over the "
            "steps of an episode, and contexts need their own)",
            distractors.dims,
        )
        _require(
            task.min_window <= task.keep_episodes,
            "task.min_window",
            f"at most task.keep_episodes={task.keep_episodes} (the window never holds more)",
            task.min_window,
        )
        _require(task.horizon == 1, "task.horizon", "1 (one step per turn)", task.horizon)
        _require(
            baseline.name == "none",
            "baseline",
            "none with task=tetherball (DDPG explores per step; a turn is one episodic action)",
            baseline.name,
        )
    if task.name == "lqr":
        _require(
            task.action_dim == task.state_dim,
            "task.action_dim",
            f"task.state_dim={task.state_dim} (x' = x + dt u)",
            task.action_dim,
        )
        _require(
            task.irrelevant_dim > 0 or task.irrelevant_features == 0,
            "task.irrelevant_features",
            "0 with task.irrelevant_dim=0 (no walk for them to show)",
            task.irrelevant_features,
        )
    if task.name == "pixelworld":
        room = min(task.wall_y, 1 - task.wall_y)
        _require(
            task.start_margin <= room,
            "task.start_margin",
            f"at most {room:.3g}, the wall's distance to the nearer edge (the band of no start "
            "|y - task.wall_y| < task.start_margin must lie in the square)",
            task.start_margin,
        )
    if baseline.name == "ddpg":
        for key in ("batch_size", "warmup_steps"):  # updates wait until the buffer holds both
            _require(
                baseline[key] <= baseline.buffer_size,
                f"baseline.{key}",
                f"at most baseline.buffer_size={baseline.buffer_size} (the replay never holds "
                "more, so no update would run)",
                baseline[key],
            )
    device = cfg.device
    _require(device == "cpu" or device.startswith("cuda"), "device", "cpu or cuda[:N]", device)
    if device.startswith("cuda"):
        import torch

        _require(torch.cuda.is_available(), "device", "cpu here (no CUDA device)", device)


def validate(cfg: DictConfig) -> DictConfig:
    """Every key against its range (:data:`RANGES`), then the checks between keys; raises
    :class:`ConfigError` with one line naming the key."""
    check_node(cfg)
    check_relations(cfg)
    return cfg
