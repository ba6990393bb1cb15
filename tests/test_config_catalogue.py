"""The config catalogue, generated from the schema: every key of every option of every config
group has a range declared on its field (``rwdr.ranges.ranged``) or says why any value is valid,
and ``validate`` refuses a value outside that range with one line naming the key. The keys come
from the structured-config schemas in Hydra's ConfigStore and the options from ``conf/``, so a
new key or option without a decision fails here. In-process (compose, then validate); a few
cases go through ``python -m rwdr.train`` for the exit status, stderr and the files left behind."""

from __future__ import annotations

import copy
import dataclasses
import functools
import math
import typing
from pathlib import Path

import pytest
import torch
from hydra import compose, initialize_config_dir
from hydra.core.config_store import ConfigStore
from omegaconf import DictConfig, OmegaConf

from rwdr import config
from rwdr.config import ConfigError, Items, Number, OneOf, Unranged, range_of, validate
from rwdr.errors import one_line
from rwdr.objectives import REPS
from rwdr.ranges import RANGE
from tests.support.cli import ROOT, TINY_PIXELWORLD, rwdr_train

CONF = ROOT / "conf"
GROUPS = ("task", "reducer", "algo", "baseline")  # the groups whose options are schema nodes


@functools.cache
def composed(*overrides: str) -> DictConfig:
    config.register_configs()
    with initialize_config_dir(config_dir=str(CONF), version_base="1.3"):
        return compose("config", overrides=list(overrides))


def fresh(*overrides: str) -> DictConfig:
    return copy.deepcopy(composed(*overrides))


# -- the schema: every key of every structured config ---------------------------------------
def stored_schemas() -> set[type]:
    """The dataclasses behind every node rwdr puts in Hydra's ConfigStore, nested ones too."""
    config.register_configs()
    found, todo = set(), []

    def walk(tree: dict) -> None:
        for entry in tree.values():
            if isinstance(entry, dict):
                walk(entry)
            elif dataclasses.is_dataclass(OmegaConf.get_type(entry.node)):
                todo.append(OmegaConf.get_type(entry.node))

    walk(ConfigStore.instance().repo)
    while todo:
        schema = todo.pop()
        if schema in found or schema.__module__ != "rwdr.config":
            continue
        found.add(schema)
        todo += [t for t in typing.get_type_hints(schema).values() if dataclasses.is_dataclass(t)]
    return found


def leaf_fields(schema: type) -> dict[str, type]:
    """{name: type} of the fields that hold values (not nested schemas)."""
    hints = typing.get_type_hints(schema)
    return {
        f.name: hints[f.name]
        for f in dataclasses.fields(schema)
        if not dataclasses.is_dataclass(hints[f.name])
    }


def without_none(kind) -> tuple[type, bool]:
    """(the type, whether None is allowed by it)."""
    args = typing.get_args(kind)
    if type(None) in args:
        (inner,) = [a for a in args if a is not type(None)]
        return inner, True
    return kind, False


def test_the_schemas_are_the_ones_expected():
    names = {s.__name__ for s in stored_schemas()}
    assert {"Config", "PolicyConf", "EvalConf", "LogConf", "DualSolverConf"} <= names
    assert {"PixelWorldTaskConf", "LQRTaskConf", "GymTaskConf", "TetherballTaskConf"} <= names
    assert {"ReducerConf", "AlgoConf", "BaselineConf"} <= names


def test_every_key_of_every_schema_has_a_decided_range():
    """A new key fails here until its field says what it allows (or why anything goes); a number
    or list is never left unranged, a choice is a str."""
    undecided, wrong = [], []
    for schema in stored_schemas():
        for name, kind in leaf_fields(schema).items():
            try:
                allowed = range_of(schema, name)
            except KeyError:
                undecided.append(f"{schema.__name__}.{name}")
                continue
            kind, _ = without_none(kind)
            numeric = kind in (int, float) or typing.get_origin(kind) is list
            if isinstance(allowed, Number | Items) != numeric:
                wrong.append(f"{schema.__name__}.{name}: {kind} with {type(allowed).__name__}")
            if isinstance(allowed, OneOf) and kind is not str:
                wrong.append(f"{schema.__name__}.{name}: a choice of a {kind}")
            if isinstance(allowed, Unranged) and not allowed.reason:
                wrong.append(f"{schema.__name__}.{name}: unranged without a reason")
    assert not undecided, f"keys that declare no range (rwdr.ranges.ranged): {sorted(undecided)}"
    assert not wrong, wrong


def test_no_range_is_declared_on_a_nested_schema():
    for schema in stored_schemas():
        hints = typing.get_type_hints(schema)
        for f in dataclasses.fields(schema):
            if dataclasses.is_dataclass(hints[f.name]):
                assert RANGE not in f.metadata, f"{schema.__name__}.{f.name}"


# -- every option of every group: the defaults pass, every value outside a range fails --------
def option_overrides() -> list[tuple[str, ...]]:
    """The default config, and each option of each group in turn: its conf/<group>/*.yaml and
    the options stored in code (baseline=none), not the base_* schemas."""
    config.register_configs()
    cases = [()]
    for group in GROUPS:
        stored = {Path(name).stem for name in ConfigStore.instance().repo.get(group, {})}
        names = {path.stem for path in (CONF / group).glob("*.yaml")} | stored
        cases += [(f"{group}={name}",) for name in sorted(names) if not name.startswith("base_")]
    return cases


def keys_of(node: DictConfig, prefix: str = "") -> list[tuple[str, type, str, type]]:
    """(full key, schema, name, type) of each value key of ``node`` that its option uses."""
    schema = OmegaConf.get_type(node)
    assert dataclasses.is_dataclass(schema), f"{prefix or 'the config'} is an untyped node"
    used = config.option_keys(prefix.rstrip("."), node.name) if "name" in node else None
    hints = typing.get_type_hints(schema)
    found = []
    for f in dataclasses.fields(schema):
        if used is not None and f.name not in used:
            continue
        if dataclasses.is_dataclass(hints[f.name]):
            found += keys_of(node[f.name], f"{prefix}{f.name}.")
        else:
            found.append((prefix + f.name, schema, f.name, hints[f.name]))
    return found


def valid_entry(allowed: Number) -> float:
    if allowed.low > -math.inf:
        return allowed.low + (1 if allowed.low_open else 0)
    return 0


def outside(allowed, kind) -> list:
    """Values of ``kind`` that ``allowed`` refuses, derived from its declaration alone: past
    each finite end (the end itself where it is open), NaN and inf for a float, None where the
    type allows it but the range does not; for a list, a wrong length and a bad entry."""
    kind, nullable = without_none(kind)
    values = []
    if isinstance(allowed, Number):
        if allowed.low > -math.inf:
            values.append(allowed.low if allowed.low_open else allowed.low - 1)
        if allowed.high < math.inf:
            values.append(allowed.high if allowed.high_open else allowed.high + 1)
        if not allowed.integer:
            values += [math.nan, math.inf, -math.inf]
        values = [int(v) if allowed.integer else float(v) for v in values]
        if nullable and allowed.none is None:
            values.append(None)
    elif isinstance(allowed, Items):
        good = valid_entry(allowed.item)
        bad = outside(allowed.item, typing.get_args(kind)[0])[0]
        if allowed.length is None:
            values += [[], [bad]]
        else:
            values += [[good] * (allowed.length - 1), [good] * (allowed.length + 1)]
            values.append([bad] + [good] * (allowed.length - 1))
    elif isinstance(allowed, OneOf):
        values.append("no-such-option")
    return values


def catalogue(overrides: tuple[str, ...]) -> list[tuple[str, object]]:
    """(full key, invalid value) for each key of the composition ``overrides`` covers: its
    group's keys for an option, every key for the defaults."""
    group = overrides[0].split("=")[0] if overrides else None
    return [
        (key, value)
        for key, schema, name, kind in keys_of(composed(*overrides))
        if group is None or key.startswith(f"{group}.")
        for value in outside(range_of(schema, name), kind)
    ]


@pytest.mark.parametrize("overrides", option_overrides(), ids=lambda o: " ".join(o) or "defaults")
def test_every_value_outside_a_declared_range_is_one_line_naming_the_key(overrides):
    cfg = fresh(*overrides)
    assert validate(cfg) is cfg  # the option's own values pass
    cases, failures = catalogue(overrides), []
    for key, value in cases:
        case = fresh(*overrides)
        OmegaConf.update(case, key, value, merge=False)
        try:
            validate(case)
        except ConfigError as error:
            message = one_line(error)
            if not message.startswith(f"{key} must be ") or "\n" in str(error):
                failures.append(f"{key}={value!r}: {message!r}")
        else:
            failures.append(f"{key}={value!r} was accepted")
    assert cases and not failures, failures


def test_the_catalogue_has_over_90_keys_and_400_invalid_values():
    """The size the README quotes (96 keys, 483 values when written)."""
    cases = [case for overrides in option_overrides() for case in catalogue(overrides)]
    assert len({key for key, _ in cases}) >= 90 and len(cases) >= 400


# -- the examples and the checks between keys ---------------------------------------
EXAMPLES = [
    (["seed=-1"], "seed"),
    (["seed=4294967296"], "seed"),  # 2**32
    (["policy.min_std=0"], "policy.min_std"),
    (["policy.min_std=nan"], "policy.min_std"),
    (["policy.ridge=nan"], "policy.ridge"),
    (["algo.ridge=inf"], "algo.ridge"),
    (["algo.epsilon=1e308"], "algo.epsilon"),
    (["reducer=cmi", "reducer.bins=0"], "reducer.bins"),
    (["reducer=cmi", "reducer.bins=1"], "reducer.bins"),
    (["reducer=kpca", "reducer.landmarks=0"], "reducer.landmarks"),
    (["reducer=kpca", "reducer.bandwidth=-1"], "reducer.bandwidth"),
    (["task.grid_size=0"], "task.grid_size"),
    (["task.coin=[0.1]"], "task.coin"),
    (["task.coin=[0.1,1.5]"], "task.coin"),
    (["baseline=ddpg", "baseline.batch_size=0"], "baseline.batch_size"),
    (["baseline=ddpg", "baseline.hidden=[]"], "baseline.hidden"),
    (["baseline=ddpg", "baseline.buffer_size=0"], "baseline.buffer_size"),
    (["baseline=ddpg", "baseline.gamma=nan"], "baseline.gamma"),
    (["baseline=ddpg", "baseline.updates_per_step=0"], "baseline.updates_per_step"),
    (["threads=100000"], "threads"),
    (["log.components_shown=0"], "log.components_shown"),  # ZeroDivisionError in the grid
    # between keys
    (["baseline=ddpg", "baseline.buffer_size=32"], "baseline.batch_size"),
    (["baseline=ddpg", "baseline.warmup_steps=2000000"], "baseline.warmup_steps"),
    (["task=lqr", "task.action_dim=3"], "task.action_dim"),
    (["task=lqr", "task.irrelevant_features=4"], "task.irrelevant_features"),
    (["task.wall_y=0.05"], "task.start_margin"),
    (["algo.solver.eta_min=1e11"], "algo.solver.eta_min"),
    # moved from tests/test_reliability.py
    (["policy.kl_bound=0"], "policy.kl_bound"),
    (["policy.kl_bound=nan"], "policy.kl_bound"),
    (["policy.max_entropy_drop=-1"], "policy.max_entropy_drop"),
    (["policy.projection_ridge=-1"], "policy.projection_ridge"),
    (["policy.step_split=mean"], "policy.step_split"),
    (["reducer.controller_kl_fraction=0"], "reducer.controller_kl_fraction"),
    (["reducer=rwpca", "reducer.refit_significance=1"], "reducer.refit_significance"),
    (["reducer=kpca", "reducer.dims_rule=controller"], "reducer.dims_rule"),
    (["task=tetherball", "task.min_window=0"], "task.min_window"),
    (["task=tetherball", "task.min_window=451"], "task.min_window"),
    (["task=tetherball", "task.standardize_samples=0"], "task.standardize_samples"),
]


def case_id(value) -> str:
    return " ".join(value) if isinstance(value, list) else value


@pytest.mark.parametrize(("overrides", "key"), EXAMPLES, ids=case_id)
def test_example_is_a_one_line_config_error_naming_the_key(overrides, key):
    """Through Hydra's parsing of the command-line override, as a user types it."""
    with pytest.raises(ConfigError) as error:
        validate(fresh(*overrides))
    assert str(error.value).startswith(f"{key} "), str(error.value)
    assert "\n" not in str(error.value)


def test_threads_are_at_most_the_cpus():
    cpus = config.CPUS
    validate(fresh(f"threads={cpus}"))
    with pytest.raises(ConfigError, match=rf"threads must be an integer in \[1, {cpus}\]"):
        validate(fresh(f"threads={cpus + 1}"))


def test_a_kl_bound_of_log_n_or_more_puts_all_weight_on_one_sample():
    """Why algo.epsilon < log N: KL(weights || uniform) <= log N, with equality only for all
    weight on one sample, so from log N on the bound never binds and REPS's weights are the
    best sample's alone (ESS 1; the refit then skips or fits one sample)."""
    returns = torch.randn(100, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    log_n = math.log(100)
    for epsilon in (log_n, 10.0, 1e308):
        out = REPS(epsilon=epsilon).solve(returns)
        assert out["ess"].item() == pytest.approx(1.0, abs=1e-9)
        assert out["kl"].item() == pytest.approx(log_n)
    assert REPS(epsilon=log_n - 1).solve(returns)["ess"].item() > 1.5


@pytest.mark.parametrize(
    ("overrides", "samples"),
    [
        (TINY_PIXELWORLD, 4 * 30),  # task.episodes x task.horizon steps
        (["task=lqr"], 25 * 50),
        (["task=tetherball"], 450),  # task.keep_episodes turns
    ],
    ids=["pixelworld", "lqr", "tetherball"],
)
def test_reps_epsilon_is_below_log_n_and_rwr_and_ddpg_are_not_bound(overrides, samples):
    below, above = math.log(samples) * 0.99, math.log(samples) * 1.01
    validate(fresh(*overrides, f"algo.epsilon={below}"))
    with pytest.raises(ConfigError, match=rf"algo.epsilon must be below log\(N\).* N = {samples} "):
        validate(fresh(*overrides, f"algo.epsilon={above}"))
    if "task=tetherball" not in overrides:  # no DDPG there
        validate(fresh(*overrides, "algo=rwr", f"algo.epsilon={above}"))  # its trust region's
        validate(fresh(*overrides, "baseline=ddpg", f"algo.epsilon={above}"))


def test_a_gym_task_without_a_horizon_is_not_bound_before_the_env_is_made():
    validate(fresh("task=gym", "task.horizon=null", "algo.epsilon=50"))


def test_a_bool_override_of_compact_observations_is_accepted_in_any_case():
    validate(fresh("baseline=ddpg", "baseline.compact_observations=True"))


# -- from the shell: exit status 2, one line, no run outputs ---------------------------------
SHELL = [  # one separate process each: one in the default suite, the rest in make test-slow
    (["threads=100000"], "threads"),  # used to fail after metrics.csv was created
    pytest.param(["seed=-1"], "seed", marks=pytest.mark.slow),
    pytest.param(
        ["baseline=ddpg", "baseline.hidden=[]"], "baseline.hidden", marks=pytest.mark.slow
    ),
]
LEFT_AT_START = {".hydra", ".rwdr.lock", "error.txt"}  # Hydra's, the lock, the reason


@pytest.mark.parametrize(("overrides", "key"), SHELL, ids=case_id)
def test_from_the_shell_exit_2_one_line_and_no_outputs(tmp_path, overrides, key):
    result = rwdr_train(*overrides, f"hydra.run.dir={tmp_path}", check=False)
    lines = result.stderr.strip().splitlines()
    assert result.returncode == 2, result.stderr[-2000:]
    assert len(lines) == 1 and lines[0].startswith(f"rwdr: error: {key} must be "), lines
    assert not (tmp_path / "metrics.csv").exists()
    assert {p.name for p in tmp_path.iterdir()} <= LEFT_AT_START
    assert key in (tmp_path / "error.txt").read_text()


# -- the user's input that could end in a traceback: one line, exit 2, no "internal error" ------
USER_INPUT = [
    (["seed=${oc.env:HOME}"], "seed: While dereferencing interpolation '${oc.env:HOME}'"),
    (["seed=${oc.env:RWDR_TESTS_UNSET}"], "Environment variable 'RWDR_TESTS_UNSET' not found"),
    (["seed=${seed}"], "seed: Recursive interpolation detected"),
    (["task=lqr", "eval.episodes=1000000000000"], "out of memory"),
    (["task=lqr", "task.feature_noise=1e308"], "task.feature_noise must be a number in [0, "),
    (["task=lqr", "task.dt=1e308"], "task.dt must be a number in (0, "),
    (["task=lqr", "+task.kwargs.x=1"], "task.kwargs is passed to gymnasium.make"),
    (["task=lqr", "reducer.refit_gate=true"], "reducer.refit_gate must be false unless"),
    (
        ["task=lqr", "reducer.refit_reads_at_most=10"],
        "reducer.refit_reads_at_most must be null unless",
    ),
    (
        ["task=lqr", "reducer=cmi", "reducer.response_significance=1e-6"],
        "reducer.response_significance must be null unless reducer=pca or reducer=rwpca",
    ),
    (["task=lqr", "reducer.response_lags=0"], "reducer.response_lags must be"),
]


@pytest.mark.parametrize(("overrides", "says"), USER_INPUT, ids=case_id)
def test_user_input_that_used_to_be_a_traceback_is_one_line_and_exit_2(tmp_path, overrides, says):
    from tests.support.cli import rwdr_train_in_process

    code, stderr = rwdr_train_in_process(
        *overrides, "iterations=1", "log.progress=false", f"hydra.run.dir={tmp_path}"
    )
    lines = stderr.strip().splitlines()
    assert code == 2 and len(lines) == 1 and "Traceback" not in stderr, lines
    assert lines[0].startswith("rwdr: error: ") and says in lines[0], lines
    recorded = tmp_path / "error.txt"
    assert not recorded.exists() or "internal error" not in recorded.read_text()


# -- checkpoints from before an option resume ----------------------------------------------------

KNOWN_KEYS = Path(__file__).parent / "support" / "checkpoint_config_keys.txt"
CONFIGS_OF_EVERY_KIND = [
    ("task=lqr", "reducer=rwpca"),
    ("task=pixelworld",),
    ("task=tetherball",),
    ("task=gym",),
    ("task=pixelworld", "+method=ppo"),
    ("task=pixelworld", "+method=ddpg"),
    ("task=tetherball_hard", "reducer=cmi"),
]


def test_a_key_added_since_the_known_checkpoints_defaults_to_what_rwdr_did_before():
    """A key that checkpoints written before it lack blocks their resume unless its default is
    off (null or false) or listed in AS_BEFORE at that value (rwdr.checkpoint.check_same_run);
    reducer.fall_patience=1 once stopped a running sweep's resumes this way."""
    from rwdr.bench.common import run_config
    from rwdr.checkpoint import AS_BEFORE, OFF_VALUES, comparable_config

    known = {
        line.strip()
        for line in KNOWN_KEYS.read_text().splitlines()
        if line.strip() and not line.startswith("#")
    }
    defaults: dict = {}
    for overrides in CONFIGS_OF_EVERY_KIND:
        defaults.update(comparable_config(run_config(*overrides)))
    added = {k: v for k, v in defaults.items() if k not in known}
    blocking = {
        k: v for k, v in added.items() if v not in OFF_VALUES and AS_BEFORE.get(k, object()) != v
    }
    assert not blocking, f"new keys that would stop every older run's resume: {blocking}"
    assert set(AS_BEFORE) <= set(defaults), "AS_BEFORE names a key the config no longer has"
