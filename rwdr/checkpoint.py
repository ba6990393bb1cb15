"""Per-iteration checkpoints, so that a killed run continues exactly where it stopped.

A checkpoint holds everything the next iteration depends on: the controller head, the reducer,
the trainer hooks' counters and histories, and every random state (Python, NumPy, torch, and the
train and evaluation envs' own generators). It is written after the iteration's metrics row, to
``checkpoint.pt.tmp`` first and then renamed, so a kill never leaves half a file; the one before
it is kept as ``checkpoint.prev.pt``. Files hold only tensors and plain Python values, so they
load with ``torch.load(weights_only=True)``; rwdr never unpickles anything else.

A checkpoint that cannot be used (unreadable, or edited into another structure, key set, dtype
or shape than this run's) is a :class:`CheckpointError` whose one line says what is wrong and
what is safe to do: move ``checkpoint.prev.pt`` into place where it passes the same checks, or
start over with ``resume=false``.
"""

from __future__ import annotations

import contextlib
import json
import os
import pickle
import random
from pathlib import Path
from typing import Any

import numpy as np
import torch
from omegaconf import DictConfig, OmegaConf
from torchrl.trainers import TrainerHookBase

from rwdr.errors import first_line
from rwdr.recorder import flatten, strict_json, writing
from rwdr.runfolder import accept_run, finished_disagreement, last_metrics_row, open_new
from rwdr.runlock import verify_held

CHECKPOINT = "checkpoint.pt"
PREVIOUS = "checkpoint.prev.pt"
FORMAT = 1
# Keys a resumed run may change: they do not alter what the next iteration computes.
# ``trials``: a trial computes the same in lockstep as alone (docs/method.md, "Trials in lockstep").
RESUMABLE_CHANGES = ("resume", "skip_finished", "iterations", "threads", "trials", "log.")


class CheckpointError(RuntimeError):
    """A checkpoint that cannot be used; the message names the file and what to do."""


# ------------------------------------------------------------------------------ random states
def global_rng_state() -> dict[str, Any]:
    """Python, NumPy and torch (CPU and CUDA) generator states, as tensors and plain values."""
    version, internal, gauss = random.getstate()
    kind, keys, position, has_gauss, cached = np.random.get_state()
    return {
        "python": [version, torch.tensor(internal, dtype=torch.int64), gauss],
        "numpy": [kind, torch.from_numpy(keys.astype(np.int64)), position, has_gauss, cached],
        "torch": torch.get_rng_state(),
        "cuda": torch.cuda.get_rng_state_all() if torch.cuda.is_available() else [],
    }


def set_global_rng_state(state: dict[str, Any]) -> None:
    version, internal, gauss = state["python"]
    random.setstate((version, tuple(internal.tolist()), gauss))
    kind, keys, position, has_gauss, cached = state["numpy"]
    np.random.set_state((kind, keys.numpy().astype(np.uint32), position, has_gauss, cached))
    torch.set_rng_state(state["torch"])
    if state["cuda"] and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


def env_rng_state(env) -> list[torch.Tensor] | None:
    """The env's own generator states, or None for envs that do not expose them."""
    getter = getattr(env, "rng_state", None)
    return getter() if callable(getter) else None


def set_env_rng_state(env, state: list[torch.Tensor] | None) -> bool:
    """Restore what :func:`env_rng_state` returned; False where the env cannot."""
    setter = getattr(env, "set_rng_state", None)
    if state is None or not callable(setter):
        return False
    setter(state)
    return True


# ------------------------------------------------------------------------------ files
def save_checkpoint(run_dir: Path, state: dict[str, Any]) -> Path:
    """Write ``state`` atomically to ``run_dir/checkpoint.pt``; the old one becomes ``.prev``.
    The ``.tmp`` is created afresh (never written through a link) and removed when anything
    stops the write, a signal included."""
    verify_held(run_dir)  # the lock file, where it is the lock, still this run's
    path = run_dir / CHECKPOINT
    tmp = run_dir / f"{CHECKPOINT}.tmp"
    with writing(tmp, tmp):  # a full disk: the error names the file, no half .tmp stays
        try:
            with open_new(tmp) as file:
                torch.save({"format": FORMAT, **state}, file)
                file.flush()
                os.fsync(file.fileno())
            if path.exists():
                os.replace(path, run_dir / PREVIOUS)
            os.replace(tmp, path)
        except BaseException:
            with contextlib.suppress(OSError):
                os.unlink(tmp)
            raise
    return path


def latest_checkpoint(run_dir: Path) -> Path | None:
    """``checkpoint.pt``, else ``checkpoint.prev.pt`` (a kill between the two renames)."""
    for name in (CHECKPOINT, PREVIOUS):
        if (run_dir / name).exists():
            return run_dir / name
    return None


class Checkpoint(dict):
    """A loaded checkpoint's state, with the file it came from (``path``)."""

    def __init__(self, state: dict, path: Path):
        super().__init__(state)
        self.path = path


def _unreadable_reason(error: Exception) -> str:
    """Why ``torch.load(weights_only=True)`` refused the file, without PyTorch's hint to load
    it with ``weights_only=False`` (which runs whatever code a malicious file holds)."""
    text = str(error)
    if isinstance(error, pickle.UnpicklingError) or "weights_only" in text:
        return (
            "it holds Python objects other than tensors and plain values, which rwdr never "
            "loads: it was not written by rwdr, or was altered"
        )
    return first_line(error)


def _structure_problem(state: Any) -> str | None:
    """What is wrong with the parts of a checkpoint that a resume reads before restoring it,
    or None."""
    if not isinstance(state, dict) or state.get("format") != FORMAT:
        found = state.get("format") if isinstance(state, dict) else type(state).__name__
        return f"format {found!r}, expected {FORMAT}"
    missing = [key for key in ("iteration", "config", "modules", "rng") if key not in state]
    if missing:
        return f"it lacks {', '.join(missing)}"
    iteration = state["iteration"]
    if type(iteration) is not int or iteration < 0:
        return f"iteration is {iteration!r}, not a count"
    for key in ("config", "modules", "rng"):
        if not isinstance(state[key], dict):
            return f"{key} is a {type(state[key]).__name__}, not a dict"
    log = state["modules"].get("log")
    if log is not None:  # the metrics and TensorBoard outputs resume from its counters
        if not isinstance(log, dict):
            return f"modules.log is a {type(log).__name__}, not a dict"
        for key in ("iteration", "env_steps"):
            if type(log.get(key)) is not int or log[key] < 0:
                return f"modules.log.{key} is {log.get(key)!r}, not a count"
        if log["iteration"] != iteration:
            return f"modules.log.iteration {log['iteration']} differs from iteration {iteration}"
    return None


def _read(path: Path) -> Checkpoint:
    """The checkpoint at ``path``; a CheckpointError naming what is wrong (no advice)."""
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as error:  # truncated zip, not a torch file, unpickling refused, ...
        raise CheckpointError(
            f"{path} is not a valid rwdr checkpoint ({_unreadable_reason(error)})"
        ) from None
    problem = _structure_problem(state)
    if problem:
        raise CheckpointError(f"{path} is not a valid rwdr checkpoint ({problem})")
    return Checkpoint(state, path)


def recovery(path: Path, fits=None) -> str:
    """What is safe to do when the checkpoint at ``path`` cannot be used: resume from
    ``checkpoint.prev.pt`` where it passes the same checks (``fits``: the state -> what does
    not fit this run, or None), else start over."""
    over = "run with resume=false to start this run over (metrics.csv is kept as a .bak)"
    previous = path.with_name(PREVIOUS)
    if path.name != CHECKPOINT or not previous.exists():
        return over
    try:
        state = _read(previous)
        problem = fits(state) if fits is not None else None
    except CheckpointError:
        problem = "unreadable"
    if problem:
        return f"{previous} is not valid either: {over}"
    return (
        f"{previous} is valid (iteration {state['iteration']}): move it to {path} to resume "
        "one checkpoint earlier, or " + over
    )


def load_checkpoint(path: Path) -> Checkpoint:
    """Read a checkpoint with ``weights_only=True``; anything unreadable, or not shaped like
    an rwdr checkpoint, is a CheckpointError that says what is safe to do."""
    try:
        return _read(path)
    except CheckpointError as error:
        raise CheckpointError(f"{error}; {recovery(path)}") from None


def last_checkpoint_note(run_dir: Path) -> str:
    """``last good checkpoint kept: <file> (iteration k)``, or that there is none yet."""
    kept = latest_checkpoint(run_dir)
    if kept is None:
        return "no checkpoint yet"
    try:
        return f"last good checkpoint kept: {kept} (iteration {load_checkpoint(kept)['iteration']})"
    except CheckpointError:
        return f"{kept} is kept but not readable"


# ------------------------------------------------------------------------------ config check
def _comparable(flat: dict[str, Any], also: tuple[str, ...] = ()) -> dict[str, Any]:
    """The flattened config's keys that identify a run: all but ``RESUMABLE_CHANGES``, bar the
    keys in ``also``."""
    return {k: v for k, v in flat.items() if k in also or not k.startswith(RESUMABLE_CHANGES)}


def comparable_config(config: DictConfig, also: tuple[str, ...] = ()) -> dict[str, Any]:
    # strict_json: the form summary.json stores (NaN as null, tuples as lists)
    return _comparable(flatten(strict_json(OmegaConf.to_container(config, resolve=True))), also)


def _differences(before: dict[str, Any], now: dict[str, Any], keys) -> str:
    """``key=old (now new)`` for the first three keys that differ, and how many more; empty
    when none does."""
    changed = [k for k in sorted(keys) if before.get(k) != now.get(k)]
    shown = ", ".join(f"{k}={before.get(k)!r} (now {now.get(k)!r})" for k in changed[:3])
    more = f" and {len(changed) - 3} more" if len(changed) > 3 else ""
    return shown + more


# a key that the checkpoint's config lacks (added by a later version of rwdr) set to one of these
# leaves the run as it was: a new option is off (null or false) unless it is asked for
OFF_VALUES = (None, "None", False)
# options added since whose default is not null or false, with the value that does what rwdr did
# before they existed
AS_BEFORE = {
    "policy.step_split": "joint",
    "reducer.fall_patience": 1,
    "reducer.refit_significance_unit": "step",
    "reducer.response_lags": 5,
}


def check_same_run(path: Path, stored: dict[str, Any], config: DictConfig) -> None:
    """A checkpoint only continues the run that wrote it: the same config, bar the keys in
    ``RESUMABLE_CHANGES``, and bar keys that only the current config has with an off value
    (``OFF_VALUES``: an option added since, left off, so a run from before it resumes; or at
    its ``AS_BEFORE`` value)."""
    current = comparable_config(config)
    added_off = {
        k
        for k in set(current) - set(stored)
        if current[k] in OFF_VALUES or (k in AS_BEFORE and current[k] == AS_BEFORE[k])
    }
    differences = _differences(stored, current, (set(stored) | set(current)) - added_off)
    if differences:
        raise CheckpointError(
            f"{path} was written by another config: {differences}; resume with the same "
            "config, or use a new run folder"
        )


def check_finished_run(summary_path: Path, config: DictConfig) -> None:
    """``skip_finished``: the finished run in this folder must be the one asked for, the same
    config bar the keys in ``RESUMABLE_CHANGES`` and with the same ``iterations``; otherwise a
    skip would report another experiment under this one's name. Keys that only one side has
    (added or renamed by a later version of rwdr) are not compared, so a sweep resumed with
    newer code still skips what it finished."""
    try:
        summary = json.loads(summary_path.read_text())
    except (OSError, ValueError) as error:
        raise CheckpointError(f"{summary_path} is not a readable summary ({error})") from None
    problem = finished_disagreement(summary, last_metrics_row(summary_path.parent / "metrics.csv"))
    if problem:
        raise CheckpointError(
            f"skip_finished: {summary_path.parent} does not hold a finished run ({problem}); "
            "it is left as it is: skip_finished=false runs it again (its files kept as .bak), "
            "and with resume=true continues it from its checkpoint"
        )
    stored = summary["config"]
    before = _comparable(flatten(stored), also=("iterations",))
    now = comparable_config(config, also=("iterations",))
    differences = _differences(before, now, set(before) & set(now))
    if differences:
        raise CheckpointError(
            f"skip_finished: {summary_path.parent} holds a finished run of another config: "
            f"{differences}; use another run folder (or skip_finished=false to run it again)"
        )


# ------------------------------------------------------------------------------ structure check
def misfit(current: dict[str, Any], state: dict[str, Any]) -> str | None:
    """Where a checkpoint's ``state`` differs in structure from ``current`` (this run's own
    :meth:`Checkpointer.state`), or None. Keys, types, tensor dtypes and ranks are compared;
    lengths and shapes that change as a run goes (histories, the reducer's dimension) are left
    to the loads."""
    parts = ("iteration", "modules", "rng")
    return _misfit({k: current[k] for k in parts}, {k: state.get(k) for k in parts}, "")


def _misfit(expected: Any, found: Any, where: str) -> str | None:
    """The first place where ``found`` differs in structure from ``expected`` (this run's own
    state), or None. Empty dicts and lists, and None, stand for contents that vary."""
    name = where or "the state"
    if expected is None:
        return None
    if isinstance(expected, dict):
        if not isinstance(found, dict):
            return f"{name} is {_kind(found)}, not a dict"
        if not expected:
            return None
        missing = [k for k in expected if k not in found]
        unexpected = [k for k in found if k not in expected]
        if missing or unexpected:
            keys = [f"lacks {where}{'.' if where else ''}{k}" for k in missing[:2]]
            keys += [f"has an unknown {where}{'.' if where else ''}{k}" for k in unexpected[:2]]
            return ", ".join(keys)
        for key, value in expected.items():
            problem = _misfit(value, found[key], f"{where}.{key}" if where else str(key))
            if problem:
                return problem
        return None
    if isinstance(expected, torch.Tensor):
        if not isinstance(found, torch.Tensor):
            return f"{name} is {_kind(found)}, not a tensor"
        if found.dtype != expected.dtype or found.ndim != expected.ndim:
            return f"{name} is {_kind(found)}, this run's is {_kind(expected)}"
        return None
    if isinstance(expected, list | tuple):
        if not isinstance(found, list | tuple):
            return f"{name} is {_kind(found)}, not a list"
        if not expected:
            return None
        if len(found) != len(expected):
            return f"{name} has {len(found)} entries, this run's {len(expected)}"
        for i, (a, b) in enumerate(zip(expected, found, strict=True)):
            problem = _misfit(a, b, f"{name}[{i}]")
            if problem:
                return problem
        return None
    if isinstance(expected, bool):
        matches = isinstance(found, bool)
    elif isinstance(expected, int):
        matches = type(found) is int
    elif isinstance(expected, float):
        matches = type(found) in (int, float)
    elif isinstance(expected, str):
        matches = isinstance(found, str)
    else:
        return None
    return None if matches else f"{name} is {_kind(found)}, this run's is {_kind(expected)}"


def _kind(value: Any) -> str:
    if isinstance(value, torch.Tensor):
        return f"a {value.ndim}-d {str(value.dtype).removeprefix('torch.')} tensor"
    return "None" if value is None else f"a {type(value).__name__} ({str(value)[:20]})"


# ------------------------------------------------------------------------------ trainer hook
class Checkpointer(TrainerHookBase):
    """After each iteration's log row: save the run's modules, hooks and random states.

    ``modules`` are saved by ``state_dict()`` (torch modules and the trainer hooks alike);
    ``envs`` contribute their generator states where they expose them. ``random``: the run's
    own Python, NumPy and torch streams (a trial in lockstep, ``rwdr.lockstep.TrialRandom``)
    instead of the global ones, in the same form.
    """

    def __init__(
        self, run_dir: Path, config: DictConfig, modules: dict, envs: dict, log, random=None
    ):
        self.run_dir = run_dir
        self.config = comparable_config(config)
        self.modules = modules
        self.envs = envs
        self.log = log  # the IterationLog: its iteration counter names the checkpoint
        self.random = random

    def state(self) -> dict[str, Any]:
        return {
            "iteration": self.log.iteration,
            "config": self.config,
            "modules": {name: module.state_dict() for name, module in self.modules.items()},
            "rng": {
                "global": global_rng_state() if self.random is None else self.random.state(),
                "envs": {name: env_rng_state(env) for name, env in self.envs.items()},
            },
        }

    def __call__(self, batch=None) -> None:
        save_checkpoint(self.run_dir, self.state())

    def restore(self, state: dict[str, Any]) -> list[str]:
        """Load ``state`` into the modules and generators; returns the envs left unrestored.

        A state that does not fit this run (a hand-edited file: other keys, types, dtypes or
        shapes than this run writes) is a :class:`CheckpointError`, checked in three steps:
        its structure against this run's own state before the load, the loads themselves,
        and one noise-free pass of the restored reducer and controller head on zero
        observations."""
        path = getattr(state, "path", None)
        current = self.state()  # the reference: histories are still empty, so not compared
        problem = misfit(current, state)
        if problem is None:
            try:
                unrestored = self._load(state)
                self._check_controller()
            except (KeyError, TypeError, ValueError, RuntimeError, IndexError) as error:
                problem = first_line(error)
        if problem is None:
            accept_run(self.run_dir)  # the resumed run goes on (its .hydra/ record is installed)
            return unrestored
        advice = (
            recovery(path, lambda previous: misfit(current, previous))
            if path is not None
            else "resume=false starts the run over"
        )
        raise CheckpointError(
            f"{path or 'the checkpoint'} does not fit this run ({problem}); {advice}"
        ) from None

    def _load(self, state: dict[str, Any]) -> list[str]:
        for name, module in self.modules.items():
            module.load_state_dict(state["modules"][name])
        if self.random is None:
            set_global_rng_state(state["rng"]["global"])
        else:
            self.random.set_state(state["rng"]["global"])
        stored = state["rng"]["envs"]
        return [name for name, env in self.envs.items() if not set_env_rng_state(env, stored[name])]

    @torch.no_grad()
    def _check_controller(self) -> None:
        """The restored reducer and head map this task's observations to actions (a shape
        edited into one of them raises here, not in the first iteration)."""
        reducer, head, env = (
            self.modules.get("reducer"),
            self.modules.get("head"),
            self.envs.get("train"),
        )
        if reducer is None or head is None or env is None:
            return
        for key, value in head.state_dict().items():  # a NaN controller samples NaN actions
            if value.is_floating_point() and not bool(torch.isfinite(value).all()):
                raise ValueError(f"modules.head.{key} holds NaN or infinite values")
        observation = env.observation_spec["observation"].zero()
        loc, _ = head(reducer(observation.reshape(-1, observation.shape[-1])))
        if loc.shape[-1] != head.n_actions:
            raise ValueError(f"the controller gives {loc.shape[-1]} actions, not {head.n_actions}")
        if not bool(torch.isfinite(loc).all()):
            raise ValueError("the restored controller gives NaN or infinite actions")

    def register(self, trainer, name: str = "checkpointer") -> None:
        """At ``post_steps_log``, for a Trainer of its own; the run loop calls it from its
        iteration instead, after the row (rwdr.lockstep.LockstepIteration)."""
        trainer.register_op("post_steps_log", self)

    def state_dict(self) -> dict:
        return {}

    def load_state_dict(self, state_dict) -> None:
        pass
