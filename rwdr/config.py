"""Structured configs: the types Hydra checks, and the value checks it cannot express.

The values live in ``conf/`` (YAML); these dataclasses only declare each key and its type, so a
key that is misspelt or a value of the wrong type fails when Hydra composes the config. Checks
of ranges and choices are in :func:`validate`, which names the key and what is allowed.
"""

from __future__ import annotations

import dataclasses
import hashlib
import inspect
import math
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from hydra.core.config_store import ConfigStore
from omegaconf import MISSING, DictConfig, OmegaConf

from rwdr.envs.lqr import LQRParams
from rwdr.envs.pixelworld import PixelWorldParams
from rwdr.objectives import ADVANTAGES, DualSolverOptions
from rwdr.objectives import ALGORITHMS as ALGORITHM_CLASSES
from rwdr.policies import COVARIANCE_TYPES
from rwdr.reducers import DIMS_RULES, WEIGHTINGS
from rwdr.reducers import REDUCERS as REDUCER_CLASSES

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


@dataclass
class TaskConf:
    name: str = MISSING
    episodes: int = MISSING  # episodes per iteration
    horizon: int | None = MISSING  # steps per episode (learning and evaluation); gym: None ok


@dataclass
class GymTaskConf(TaskConf):
    id: str = MISSING  # a Gymnasium id, "module:Id" allowed
    kwargs: dict[str, Any] = field(default_factory=dict)  # passed to gymnasium.make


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
    dims_rule: str = MISSING  # threshold | monotone | controller
    controller_kl_fraction: float = 0.1  # controller rule: kept subspace within this x kl_bound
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
    if not condition:
        raise ConfigError(f"{key}={value!r} is not allowed: {allowed}")


def _choice(cfg: DictConfig, key: str, choices: tuple[str, ...]) -> None:
    value = OmegaConf.select(cfg, key)
    _require(value in choices, key, f"one of {', '.join(choices)}", value)


def _positive(cfg: DictConfig, key: str, integer: bool = False) -> None:
    value = OmegaConf.select(cfg, key)
    ok = value is not None and math.isfinite(value) and value > 0
    _require(ok, key, "a positive " + ("integer" if integer else "number"), value)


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
        if group == "reducer":
            allowed = reducer_keys(name)
        elif group == "algo":
            allowed = ALGORITHM_KEYS[name]
        else:
            allowed = BASELINE_KEYS[name]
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
        _require(
            chosen == method,
            "method",
            f"a preset that the command line does not contradict (+method={method} with "
            f"{'baseline=ddpg' if chosen == 'ddpg' else f'reducer={chosen}'} would run "
            f"{chosen} and report it as {method}); drop one of the two",
            method,
        )


def validate(cfg: DictConfig) -> DictConfig:
    """Range and choice checks the types cannot express; raises :class:`ConfigError`."""
    _choice(cfg, "task.name", TASKS)
    _choice(cfg, "reducer.name", REDUCERS)
    _choice(cfg, "algo.name", ALGORITHMS)
    _choice(cfg, "baseline.name", BASELINES)
    _choice(cfg, "reducer.dims_rule", DIMS_RULES)
    if cfg.reducer.dims_rule == "controller":
        _require(
            cfg.reducer.name != "kpca",
            "reducer.dims_rule",
            "threshold or monotone with reducer=kpca (its eigenproblem's rows are landmarks)",
            "controller",
        )
    _choice(cfg, "reducer.weighting", WEIGHTINGS)
    _choice(cfg, "algo.advantage", ADVANTAGES)
    _choice(cfg, "policy.covariance", COVARIANCE_TYPES)
    compact = cfg.baseline.compact_observations  # a bool override arrives as "True" / "False"
    _require(
        str(compact).lower() in ("auto", "true", "false"),
        "baseline.compact_observations",
        "auto, true or false",
        compact,
    )
    if not (cfg.task.name == "gym" and cfg.task.horizon is None):  # gym: its max_episode_steps
        _positive(cfg, "task.horizon", integer=True)
    for key in (
        "task.episodes",
        "iterations",
        "eval.episodes",
        "eval.every",
        "threads",
        "trials",
    ):
        _positive(cfg, key, integer=True)
    for key in ("algo.epsilon", "algo.beta", "policy.init_std", "kl_stop", "policy.kl_bound"):
        _positive(cfg, key)
    if cfg.policy.max_entropy_drop is not None:
        _positive(cfg, "policy.max_entropy_drop")
    _require(
        cfg.policy.projection_ridge >= 0,
        "policy.projection_ridge",
        "a number >= 0",
        cfg.policy.projection_ridge,
    )
    _positive(cfg, "reducer.controller_kl_fraction")
    _positive(cfg, "log.video_frames", integer=True)
    for key in ("log.video_every", "log.components_every", "log.components_shown"):
        value = OmegaConf.select(cfg, key)
        _require(value >= 0, key, "an integer >= 0 (0: off)", value)
    ev = cfg.reducer.explained_variance
    _require(0 < ev <= 1, "reducer.explained_variance", "a fraction in (0, 1]", ev)
    _require(cfg.algo.ridge >= 0, "algo.ridge", "a number >= 0", cfg.algo.ridge)
    try:
        DualSolverOptions(**cfg.algo.solver)
    except ValueError as error:  # "<field> must be ...": the field's checks live there
        raise ConfigError(f"algo.solver.{error}") from None
    if cfg.task.name == "tetherball":
        for key in (
            "task.keep_episodes",
            "task.demonstrations",
            "task.nthread",
            "task.standardize_samples",
            "task.min_window",
        ):
            _positive(cfg, key, integer=True)
        _positive(cfg, "task.exploration")
        _require(
            cfg.task.min_window <= cfg.task.keep_episodes,
            "task.min_window",
            f"at most task.keep_episodes={cfg.task.keep_episodes} (the window never holds more)",
            cfg.task.min_window,
        )
        _require(cfg.task.horizon == 1, "task.horizon", "1 (one step per turn)", cfg.task.horizon)
        _require(
            cfg.baseline.name == "none",
            "baseline",
            "none with task=tetherball (DDPG explores per step; a turn is one episodic action)",
            cfg.baseline.name,
        )
    if cfg.reducer.k is not None:
        _positive(cfg, "reducer.k", integer=True)
    if cfg.reducer.max_components is not None:
        _positive(cfg, "reducer.max_components", integer=True)
    device = cfg.device
    _require(device == "cpu" or device.startswith("cuda"), "device", "cpu or cuda[:N]", device)
    if device.startswith("cuda"):
        import torch

        _require(torch.cuda.is_available(), "device", "cpu here (no CUDA device)", device)
    return cfg
