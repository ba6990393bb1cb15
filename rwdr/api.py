"""``rwdr.fit``: the command line's run, called from Python.

:func:`fit` turns its arguments into the overrides one would type after ``python -m rwdr.train``
(:func:`to_overrides`), composes the config from ``conf/`` with Hydra's compose API, validates
it and calls :func:`rwdr.train.run`, the function the command line calls: the same seed and
overrides give the same metrics.csv either way (tests/test_api.py runs both). What it adds is
what a Python caller needs: an env class or function registered with Gymnasium, a run folder
when none is given, errors raised instead of printed, and the trained controller returned.

Example (the README's "From Python" has a longer one; tests/test_api.py runs both ways)::

    import rwdr
    result = rwdr.fit("lqr", iterations=5, task={"episodes": 10}, eval={"episodes": 20})
    result.final_return, result.dims, result.run_dir
    result.command  # 'python -m rwdr.train task=lqr iterations=5 seed=0 task.episodes=10 ...'
"""

from __future__ import annotations

import contextlib
import csv
import itertools
import re
import tempfile
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import gymnasium as gym
import torch
from hydra import compose, initialize_config_dir
from hydra.errors import HydraException
from omegaconf import DictConfig, OmegaConf
from omegaconf.errors import OmegaConfBaseException
from threadpoolctl import threadpool_limits

from rwdr.config import ConfigError, conf_dir, register_configs
from rwdr.errors import ERROR_FILE, one_line
from rwdr.runfolder import run_accepted, settle_hydra_files
from rwdr.runlock import RunFolderLock
from rwdr.validation import ADDABLE_PREFIXES, check_overrides_apply, validate

# config groups whose value, given as a string, picks an option (a dict sets its keys)
GROUPS = ("task", "reducer", "algo", "baseline")
# groups outside the defaults list: picked with ``+group=option``
ADDED_GROUPS = ("method",)
GYM_NAMESPACE = "rwdr-fit"  # the generated Gymnasium ids of env classes and functions
_KEYWORDS = {"true", "false", "null", "none", "inf", "+inf", "-inf", "nan"}


def task_names() -> list[str]:
    """The rwdr tasks ``env_or_id`` can name: the presets of ``conf/task/``."""
    return sorted(path.stem for path in (conf_dir() / "task").glob("*.yaml"))


@dataclass
class FitResult:
    """What :func:`fit` trained, and where it wrote.

    ``policy``: the stochastic controller as a TensorDict module (observation -> reducer ->
    linear-Gaussian head -> ``"action"``; the mean ``"loc"`` is the action under
    ``set_exploration_type(ExplorationType.DETERMINISTIC)``). ``reducer``: the fitted reducer.
    ``head``: the controller on the reduced features. ``metrics``: one dict per metrics.csv row,
    its columns, numbers parsed (an empty cell is None; row 0 is the start's evaluation).
    ``summary``: summary.json's numbers (without its config). ``config``: the composed config.
    ``overrides``: what :func:`fit` passed to Hydra, the command line's arguments.
    """

    policy: torch.nn.Module
    reducer: torch.nn.Module
    head: torch.nn.Module
    metrics: list[dict[str, Any]]
    summary: dict[str, Any]
    run_dir: Path
    config: DictConfig = field(repr=False)
    overrides: list[str] = field(default_factory=list)

    @property
    def final_return(self) -> float | None:
        """The last evaluation's mean noise-free return (summary.json's final_eval_return)."""
        return self.summary.get("final_eval_return")

    @property
    def start_return(self) -> float | None:
        """The start controller's evaluation return (None with ``eval.at_start=false``)."""
        return self.summary.get("start_eval_return")

    @property
    def dims(self) -> int:
        """The reducer's dimension after the last refit."""
        return self.summary["dims"]

    @property
    def command(self) -> str:
        """The same run from the command line (an env class or function has no such id)."""
        import shlex

        return " ".join(["python -m rwdr.train", *map(shlex.quote, self.overrides)])


# -- Python values -> Hydra overrides ----------------------------------------------------------
def hydra_value(value: Any) -> str:
    """A Python value as Hydra's override grammar reads it back: ``True`` -> ``true``, ``None``
    -> ``null``, lists as ``[a,b]``, a string unquoted where it cannot be read as anything else
    (``Pendulum-v1``, ``mymod:Env-v0``) and quoted otherwise (``'5'``, ``'true'``).

    Examples:
        >>> [hydra_value(v) for v in (True, None, 3, 0.5, 1e-8, "pca", "5", [1, "a b"])]
        ['true', 'null', '3', '0.5', '1e-08', 'pca', "'5'", "[1,'a b']"]
    """
    if value is None:
        return "null"
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int | float):
        return repr(value) if isinstance(value, float) else str(int(value))
    if isinstance(value, list | tuple):
        return "[" + ",".join(hydra_value(v) for v in value) + "]"
    if isinstance(value, Mapping):
        return "{" + ",".join(f"{k}:{hydra_value(v)}" for k, v in value.items()) + "}"
    if isinstance(value, str | Path):
        text = str(value)
        if re.fullmatch(r"[A-Za-z_/][\w\-./:]*", text) and text.lower() not in _KEYWORDS:
            return text
        # quoted: a run of backslashes before a quote, or before the closing one, is doubled
        text = re.sub(r"(\\*)'", lambda m: m.group(1) * 2 + "\\'", text)
        text = re.sub(r"(\\+)$", lambda m: m.group(1) * 2, text)
        return f"'{text}'"
    raise TypeError(f"{value!r} ({type(value).__name__}) has no form in a Hydra override")


def to_overrides(keys: Mapping[str, Any] | Sequence[str] = ()) -> list[str]:
    """Hydra's override strings of ``keys``: already strings (``["algo.epsilon=0.5"]``) as
    they are, or a mapping whose keys are dotted (``{"algo.epsilon": 0.5}``) or nested
    (``{"algo": {"epsilon": 0.5}}``). A string value of a config group picks its option
    (``{"reducer": "pca"}``; ``method`` is added: ``+method=rwpca``); the free-form dicts
    (``task.kwargs``) get ``++`` (add, or replace).

    Examples:
        >>> to_overrides({"reducer": "pca", "task": {"episodes": 5, "kwargs": {"g": 9.8}}})
        ['reducer=pca', 'task.episodes=5', '++task.kwargs.g=9.8']
        >>> to_overrides({"method": "rwpca", "algo.epsilon": 0.5})
        ['+method=rwpca', 'algo.epsilon=0.5']
    """
    if isinstance(keys, str):
        raise TypeError(f"overrides must be a list of strings or a mapping, got {keys!r}")
    if not isinstance(keys, Mapping):
        for item in keys:
            if not isinstance(item, str):
                raise TypeError(f"an override is a string 'key=value', got {item!r}")
        return list(keys)
    out: list[str] = []

    def add(key: str, value: Any) -> None:
        if isinstance(value, Mapping):
            for inner, item in value.items():
                add(f"{key}.{inner}", item)
            return
        if key in ADDED_GROUPS:
            out.append(f"+{key}={hydra_value(value)}")
        elif key.startswith(ADDABLE_PREFIXES):
            out.append(f"++{key}={hydra_value(value)}")
        else:
            out.append(f"{key}={hydra_value(value)}")

    for key, value in keys.items():
        add(str(key), value)
    return out


def _key(override: str) -> str:
    return override.split("=", 1)[0].lstrip("+~")


# -- env_or_id -> the task's overrides ---------------------------------------------------------
def register_env(maker: Callable[..., gym.Env]) -> str:
    """Register an env class or function with Gymnasium under a generated id (the same one for
    the same callable in one process), after checking that it makes a gymnasium.Env with flat
    Box observation and action spaces (:class:`~rwdr.config.ConfigError` otherwise). The id
    keeps the made env's ``max_episode_steps`` where it has one (a function returning
    ``gym.make(...)``); an env class has none, and its run needs ``task.horizon``."""
    name = getattr(maker, "__qualname__", None) or type(maker).__name__
    env = maker()
    try:
        if not isinstance(env, gym.Env):
            raise TypeError(f"env_or_id {name} returned {type(env).__name__}, not a gymnasium.Env")
        spaces = (("observation", env.observation_space), ("action", env.action_space))
        for what, space in spaces:
            if not isinstance(space, gym.spaces.Box) or len(space.shape) != 1:
                raise ConfigError(
                    f"env_or_id {name} makes an env with a {space} {what} space; rwdr needs "
                    "flat Box observations and actions (gymnasium.spaces.Box of one dimension)"
                )
        # a function returning gym.make(...) keeps that env's limit (task.horizon: null)
        limit = env.spec.max_episode_steps if env.spec is not None else None
    finally:
        with contextlib.suppress(Exception):
            env.close()
    stem = re.sub(r"[^\w.]+", "_", name).strip("_.") or "env"
    # another callable of the same name: Drift_2, Drift_3, ... (not a version: Gymnasium would
    # call the first one out of date)
    for k in itertools.count(1):
        env_id = f"{GYM_NAMESPACE}/{stem if k == 1 else f'{stem}_{k}'}-v0"
        known = gym.envs.registry.get(env_id)
        if known is None:
            gym.register(env_id, entry_point=maker, max_episode_steps=limit)
            return env_id
        if known.entry_point is maker:
            return env_id
    raise AssertionError("unreachable")


def task_overrides(env_or_id: str | Callable[..., gym.Env]) -> list[str]:
    """``task=<name>`` for an rwdr task, ``task=gym task.id=<id>`` for a Gymnasium id or a
    registered env class or function."""
    if isinstance(env_or_id, gym.Env):
        raise TypeError(
            f"env_or_id is a gymnasium.Env instance ({env_or_id}); pass its class or a function "
            "that returns a new one (rwdr makes one env per batch row)"
        )
    if callable(env_or_id) and not isinstance(env_or_id, str):
        return ["task=gym", f"task.id={hydra_value(register_env(env_or_id))}"]
    if not isinstance(env_or_id, str):
        raise TypeError(
            "env_or_id is an rwdr task name, a Gymnasium id, or a class or function returning "
            f"a gymnasium.Env; got {env_or_id!r}"
        )
    if env_or_id in task_names():
        return [f"task={env_or_id}"]
    if ":" not in env_or_id:  # "module:Id" is Gymnasium's to import; anything else must exist
        try:
            gym.spec(env_or_id)
        except gym.error.Error as error:
            reason = str(error).strip().splitlines()[0] if str(error).strip() else "unknown"
            raise ConfigError(
                f"{env_or_id!r} is neither an rwdr task ({', '.join(task_names())}) nor a "
                f"Gymnasium id ({reason})"
            ) from None
    return ["task=gym", f"task.id={hydra_value(env_or_id)}"]


# -- the run -----------------------------------------------------------------------------------
def compose_config(overrides: list[str]) -> DictConfig:
    """The config the command line composes from ``overrides`` (Hydra's compose API on
    ``conf/``); Hydra's and OmegaConf's errors as :class:`ConfigError` with the command line's
    one line."""
    register_configs()  # the schemas conf/ builds on (what importing rwdr.train does)
    try:
        with initialize_config_dir(config_dir=str(conf_dir()), version_base="1.3"):
            return compose("config", overrides=overrides)
    except (HydraException, OmegaConfBaseException) as error:
        raise ConfigError(one_line(error)) from error


@contextlib.contextmanager
def _threads_kept() -> Iterator[None]:
    """torch's and the BLAS libraries' thread counts as they were (a run sets ``threads``)."""
    threads = torch.get_num_threads()
    with threadpool_limits(limits=None):
        try:
            yield
        finally:
            torch.set_num_threads(threads)


def _write_hydra_record(run_dir: Path, cfg: DictConfig, overrides: list[str]) -> None:
    """``.hydra/config.yaml`` and ``overrides.yaml``, as Hydra writes them for a job (read by
    rwdr.report): replaced once the run began writing, else kept if the folder has one."""
    record = run_dir / ".hydra"
    if record.exists() and not run_accepted(run_dir):
        return
    record.mkdir(parents=True, exist_ok=True)
    OmegaConf.save(cfg, record / "config.yaml")
    OmegaConf.save(OmegaConf.create(list(overrides)), record / "overrides.yaml")


def read_metrics(path: Path) -> list[dict[str, Any]]:
    """metrics.csv's rows with their numbers parsed (int, float; an empty cell is None)."""

    def number(text: str):
        if text == "":
            return None
        try:
            return int(text)
        except ValueError:
            try:
                return float(text)
            except ValueError:
                return text

    with open(path, newline="") as file:
        return [{k: number(v) for k, v in row.items()} for row in csv.DictReader(file)]


def fit(
    env_or_id: str | Callable[..., gym.Env],
    reducer: str | None = None,
    iterations: int | None = None,
    seed: int = 0,
    run_dir: str | Path | None = None,
    overrides: Mapping[str, Any] | Sequence[str] = (),
    **keys: Any,
) -> FitResult:
    """Train REPS/RWR with a linear-Gaussian controller and a reducer on ``env_or_id``: the run
    of ``python -m rwdr.train`` with the same overrides.

    Args:
        env_or_id: an rwdr task (``"pixelworld"``, ``"lqr"``, ...: :func:`task_names`), a
            Gymnasium id (``"InvertedPendulum-v5"``, ``"module:Id"``: ``task=gym task.id=<id>``)
            or a class or function returning a new ``gymnasium.Env`` with flat Box spaces
            (registered by :func:`register_env`; set ``task={"horizon": T}`` unless the env
            has ``max_episode_steps``).
        reducer: ``reducer=<name>`` (None: the config's, rwpca, or the ``method`` preset's).
        iterations: ``iterations=<n>`` (None: the config's, 50).
        seed: ``seed=<seed>``.
        run_dir: the run folder; None: a new temporary folder ``rwdr-<task>-<random>`` that is
            kept (``result.run_dir``). An existing run's folder is started over unless
            ``resume=True``, as on the command line.
        overrides: more overrides, as strings (``["algo.epsilon=0.5"]``) or a mapping with
            dotted or nested keys (:func:`to_overrides`); they come after ``keys``.
        keys: config keys in Python form: ``task={"episodes": 10}``, ``eval={"episodes": 20}``,
            ``algo="rwr"``, ``method="pca"`` (``+method=pca``), ``threads=2``, ...

    TensorBoard is off unless ``log={"tensorboard": True}``; the progress bar follows
    ``log.progress``. Python's, NumPy's and torch's global generators are seeded as in a run;
    torch's and BLAS's thread counts are restored afterwards.

    Raises:
        ConfigError: a wrong key or value (the one line the command line prints), or an env
            whose spaces are not flat Boxes. What the run raises (a checkpoint that does not fit,
            an error in the env's code, non-finite data) is raised as it is; the run folder
            keeps what was written.
    """
    if "task" in keys and not isinstance(keys["task"], Mapping):
        raise TypeError("the task is env_or_id; task=... takes a dict of its keys")
    arguments = task_overrides(env_or_id)
    if reducer is not None:
        arguments.append(f"reducer={hydra_value(reducer)}")
    if iterations is not None:
        arguments.append(f"iterations={hydra_value(iterations)}")
    arguments.append(f"seed={hydra_value(seed)}")
    arguments += to_overrides(keys) + to_overrides(overrides)
    if not any(_key(o) == "log.tensorboard" for o in arguments):
        arguments.append("log.tensorboard=false")

    cfg = compose_config(arguments)
    try:
        validate(cfg)
        check_overrides_apply(cfg, arguments)
    except ConfigError as error:
        raise ConfigError(one_line(error)) from error
    refused = [
        what
        for what, applies in (
            (f"trials={cfg.trials}", cfg.trials > 1),
            (f"baseline={cfg.baseline.name}", cfg.baseline.name != "none"),
            ("skip_finished=true", cfg.skip_finished),
        )
        if applies
    ]
    if refused:
        raise ConfigError(
            f"{refused[0]} runs from the command line only: rwdr.fit trains one REPS/RWR "
            "controller and returns it (call it once per seed; resume=true continues a folder)"
        )

    if run_dir is None:
        label = re.sub(r"[^\w.-]+", "_", str(cfg.task.get("id") or cfg.task.name))
        run_dir = Path(tempfile.mkdtemp(prefix=f"rwdr-{label}-"))
    run_dir = Path(run_dir)
    # here, not at the top: `import rwdr` imports this module, and `python -m rwdr.train` warns
    # when the package's import has already imported the module it runs
    from rwdr.train import run

    learners = []
    with RunFolderLock(run_dir), _threads_kept():
        try:
            (run_dir / ERROR_FILE).unlink(missing_ok=True)
            try:
                summary = run(cfg, run_dir, overrides=arguments, on_learner=learners.append)
            except ConfigError as error:
                raise ConfigError(one_line(error)) from error
        finally:
            _write_hydra_record(run_dir, cfg, arguments)
            settle_hydra_files(run_dir)
    learner = learners[-1]
    return FitResult(
        policy=learner.policy,
        reducer=learner.reducer,
        head=learner.head,
        metrics=read_metrics(run_dir / "metrics.csv"),
        summary=summary,
        run_dir=run_dir,
        config=cfg,
        overrides=arguments,
    )
