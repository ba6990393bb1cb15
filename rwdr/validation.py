"""The config's value checks: each key against the range on its field, the keys an option
uses, and the relations between keys (what Hydra's types cannot express).

The schemas they check are :mod:`rwdr.config`'s; every failure is one
:class:`~rwdr.config.ConfigError` line naming the key.
"""

from __future__ import annotations

import dataclasses
import inspect
import math
from typing import Any

from omegaconf import DictConfig, OmegaConf

from rwdr.config import TASKS, BaselineConf, ConfigError, ReducerConf
from rwdr.objectives import DualSolverOptions
from rwdr.ranges import range_of
from rwdr.reducers import CONTROLLER_DIMS_RULES
from rwdr.reducers import REDUCERS as REDUCER_CLASSES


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
PPO_KEYS = {"name", "gamma", "hidden", "lr", "adam_eps", "gae_lambda", "clip_epsilon"}
PPO_KEYS |= {"epochs", "minibatch_size", "critic_coef", "entropy_coef"}
BASELINE_KEYS = {
    "none": {"name"},
    # every key but PPO's own
    "ddpg": {f.name for f in dataclasses.fields(BaselineConf)} - (PPO_KEYS - {"gamma", "hidden"}),
    "ppo": PPO_KEYS,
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
    deep = cfg.baseline.name != "none"
    found = {}
    for override in overrides:
        key = override.split("=", 1)[0].lstrip("+~")
        group, _, rest = key.partition(".")
        if not rest or group not in ("reducer", "algo", "baseline"):
            continue
        name = cfg[group].name
        if deep and group in ("reducer", "algo"):
            found[override] = (
                f"{key} does not apply with baseline={cfg.baseline.name} "
                f"({cfg.baseline.name.upper()} learns on the raw features)"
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
        deep = cfg.baseline.name != "none"
        chosen = cfg.baseline.name if deep else cfg.reducer.name
        if chosen != method:
            contradiction = f"baseline={chosen}" if deep else f"reducer={chosen}"
            raise ConfigError(
                f"+method={method} with {contradiction} would run {chosen} and report it as "
                f"{method}: drop one of the two"
            )


def check_node(node: DictConfig, prefix: str = "") -> None:
    """Check each key of ``node`` that its option uses against its field's range, in schema order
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
    if reducer.get("refit_gate", False):
        _require(
            reducer.get("leading_share") is not None,
            "reducer.refit_gate",
            "false unless reducer.leading_share is set (the share its gate compares)",
            reducer.refit_gate,
        )
    if reducer.get("response_significance") is not None:
        _require(
            reducer.name in ("pca", "rwpca"),
            "reducer.response_significance",
            "null unless reducer=pca or reducer=rwpca (the reducers whose eigenbasis it tests)",
            reducer.response_significance,
        )
    if reducer.get("refit_reads_at_most") is not None:
        _require(
            reducer.get("refit_gate", False) or reducer.get("refit_while_below") is not None,
            "reducer.refit_reads_at_most",
            "null unless reducer.refit_gate or reducer.refit_while_below is set (the gates it "
            "shuts)",
            reducer.refit_reads_at_most,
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
            "none with task=tetherball (DDPG and PPO explore per step; a turn is one episodic "
            "action)",
            baseline.name,
        )
    env_params = TASKS[task.name].params
    if env_params is not None:  # the env's own relations between its constants
        try:
            env_params.from_mapping(OmegaConf.to_container(task)).check_relations("task.")
        except ValueError as error:
            raise ConfigError(str(error)) from None
    _require(
        baseline.name != "ppo" or cfg.trials == 1,
        "trials",
        "1 with baseline=ppo (one job per seed: run seeds as a sweep, -m seed=0,1,2)",
        cfg.trials,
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
    """Every key against its range (declared on its field), then the checks between keys; raises
    :class:`ConfigError` with one line naming the key."""
    check_node(cfg)
    check_relations(cfg)
    return cfg
