"""Finding and reading run folders: metrics.csv, summary.json, the Hydra config, the identity."""

from __future__ import annotations

import csv
import json
import math
import re
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .common import _EVAL_RATE, _FINAL_RATE, _SEED_DIR, _SEEDS_DIR, DEFAULT_METHOD, sort_rates

# --------------------------------------------------------------------------- reading runs


@dataclass
class Run:
    """One run folder and what it left behind."""

    path: Path
    method: str
    seed: int | None
    metrics: dict[str, np.ndarray] = field(default_factory=dict)
    summary: dict | None = None
    notes: list[str] = field(default_factory=list)
    name: str = ""  # the folder relative to the sweep, as listed in table.md
    overrides: dict[str, str] | None = None  # the job's command line (.hydra/overrides.yaml)
    labelled_by_folder: bool = False  # a ``<method>/seed=<k>`` folder named the method
    incomplete: str | None = None  # why its summary.json is not its finished run

    @property
    def finished(self) -> bool:
        """A summary.json that agrees with metrics.csv and holds a config
        (:func:`rwdr.runfolder.finished_disagreement`)."""
        return self.summary is not None and self.incomplete is None

    @property
    def last_iteration(self) -> int | None:
        it = self.metrics.get("iteration")
        if it is None or it.size == 0 or not np.isfinite(it).any():
            return None
        return int(np.nanmax(it))

    def column(self, name: str) -> np.ndarray:
        rows = len(self.metrics.get("iteration", ()))
        return self.metrics.get(name, np.full(rows, np.nan))

    def last_finite(self, name: str) -> float:
        values = self.column(name)
        finite = values[np.isfinite(values)]
        return float(finite[-1]) if finite.size else math.nan

    def final(self, key: str, column: str | None = None) -> float:
        """``summary[key]`` when it is a number, else the last finite value of ``column``."""
        value = _number((self.summary or {}).get(key))
        if math.isnan(value) and column is not None:
            value = self.last_finite(column)
        return value

    @property
    def rates(self) -> list[str]:
        """The success rates this run recorded (metrics.csv or summary.json), sorted."""
        found = {m.group(1) for k in self.metrics if (m := _EVAL_RATE.match(k))}
        found |= {m.group(1) for k in (self.summary or {}) if (m := _FINAL_RATE.match(k))}
        return sort_rates(found)

    def final_scores(
        self, rates: Sequence[str] | None = None
    ) -> dict[str, float | int | str | None]:
        """The run's final scores, one ``final_eval_<rate>`` per rate (default: its own)."""
        s = self.summary or {}
        rates = self.rates if rates is None else rates
        return {
            "method": self.method,
            "seed": self.seed,
            "final_eval_return": self.final("final_eval_return", "eval_return"),
            **{f"final_eval_{r}": self.final(f"final_eval_{r}", f"eval_{r}") for r in rates},
            "dims": self.final("dims", "dims"),
            "iterations": self.final("iterations", "iteration"),
            "env_steps": self.final("env_steps", "env_steps"),
            "wall_seconds": _number(s.get("wall_seconds")),
        }


def detect_rates(runs: Sequence[Run]) -> list[str]:
    """Every success rate (``eval_<name>_rate``) recorded by any of ``runs``, sorted."""
    return sort_rates({r for run in runs for r in run.rates})


def _number(value) -> float:
    if value is None or isinstance(value, bool):
        return math.nan if value is None else float(value)
    try:
        return float(value)
    except (TypeError, ValueError):
        return math.nan


def read_metrics(path: Path) -> dict[str, np.ndarray]:
    """metrics.csv -> {column: float array}; empty cells are NaN.

    A row cut short (a run killed while writing it) or with an unreadable iteration is skipped.
    """
    with open(path, newline="") as f:
        reader = csv.reader(f)
        header = next(reader, None)
        if not header:
            return {}
        header = [h.strip() for h in header]
        key = header.index("iteration") if "iteration" in header else None
        rows = []
        for row in reader:
            if len(row) != len(header):
                continue
            values = [_cell(v) for v in row]
            if key is not None and not math.isfinite(values[key]):
                continue
            rows.append(values)
    data = np.array(rows, dtype=float).reshape(len(rows), len(header))
    return {name: data[:, i] for i, name in enumerate(header)}


def _cell(text: str) -> float:
    text = text.strip()
    if not text:
        return math.nan
    try:
        return float(text)
    except ValueError:
        return math.nan


def read_summary(path: Path) -> dict:
    with open(path) as f:
        summary = json.load(f)
    if not isinstance(summary, dict):
        raise ValueError("summary.json is not a JSON object")
    return summary


def _hydra_config(run_dir: Path) -> dict:
    """Top-level scalars and ``group.name`` of ``.hydra/config.yaml``, without a YAML library."""
    path = run_dir / ".hydra" / "config.yaml"
    out: dict[str, str] = {}
    if not path.is_file():
        return out
    group = None
    for line in path.read_text(errors="replace").splitlines():
        if not line.strip() or line.lstrip().startswith("#"):
            continue
        m = re.match(r"^(\w+):\s*(.*?)\s*$", line)
        if m:
            group = m.group(1)
            if m.group(2):
                out[group] = m.group(2).strip("'\"")
            continue
        m = re.match(r"^  name:\s*(.+?)\s*$", line)
        if m and group:
            out[f"{group}.name"] = m.group(1).strip("'\"")
    return out


def _config_identity(run_dir: Path, summary: dict | None) -> tuple[str | None, int | None]:
    """(method, seed) from summary.json's config, else from .hydra/config.yaml."""
    config = (summary or {}).get("config")
    flat: dict[str, str] = {}
    if isinstance(config, dict):
        for key in ("method", "seed"):
            if key in config:
                flat[key] = str(config[key])
        for group in ("reducer", "baseline"):
            if isinstance(config.get(group), dict) and "name" in config[group]:
                flat[f"{group}.name"] = str(config[group]["name"])
    else:
        flat = _hydra_config(run_dir)
    method = flat.get("method")
    if method == DEFAULT_METHOD:  # not a Fig. 4 preset: the baseline or reducer names the run
        method = None
    if method is None and flat.get("baseline.name") not in (None, "none", "null", "None"):
        method = flat["baseline.name"]
    if method is None:
        method = flat.get("reducer.name")
    seed = flat.get("seed")
    return method, int(seed) if seed is not None and re.fullmatch(r"-?\d+", seed) else None


def _path_identity(run_dir: Path, root: Path) -> tuple[str | None, int | None]:
    """(method, seed) from ``<method>/seed=<k>`` or a Hydra ``method=<m>,seed=<k>`` folder.

    A ``key=value[,key=value]`` folder above ``seed=<k>`` (rwdr's default sweep sub-folder)
    names no method: the swept overrides do (:func:`label_by_overrides`), unless its only key
    is the method."""
    parts = run_dir.relative_to(root).parts if run_dir != root else ()
    for i in range(len(parts) - 1, -1, -1):
        m = _SEED_DIR.match(parts[i])
        if m:
            above = [p for p in parts[:i] if not _SEEDS_DIR.match(p)]  # a trials=K job's
            method = above[-1] if above else None
            if method is not None and "=" in method:
                pairs = _pairs(method)
                method = pairs.get("method") if len(pairs) == 1 else None
            return method, int(m.group(1))
    for part in reversed(parts):
        pairs = _pairs(part)
        if "seed" in pairs or "method" in pairs:
            seed = pairs.get("seed")
            ok = seed is not None and re.fullmatch(r"-?\d+", seed)
            return pairs.get("method"), int(seed) if ok else None
    return None, None


def _pairs(folder_name: str) -> dict[str, str]:
    """``+method=pca,seed=0`` -> {"method": "pca", "seed": "0"}."""
    pairs = (p.split("=", 1) for p in folder_name.split(",") if "=" in p)
    return {key.lstrip("+~"): value for key, value in pairs}


def read_overrides(run_dir: Path) -> dict[str, str] | None:
    """The job's command-line overrides (``.hydra/overrides.yaml``, a YAML list of
    ``key=value`` strings) as {key: value}, ``+``/``~`` stripped; None without the file."""
    path = run_dir / ".hydra" / "overrides.yaml"
    if not path.is_file():
        return None
    out = {}
    for line in path.read_text(errors="replace").splitlines():
        item = line.strip()
        if not item.startswith("- "):
            continue
        item = item[2:].strip()
        if len(item) >= 2 and item[0] == item[-1] and item[0] in "'\"":
            item = item[1:-1]
        if "=" in item:
            key, value = item.split("=", 1)
            out[key.strip().lstrip("+~")] = value.strip()
    return out


# the keys that name a method by their value alone, in the order labels list them
_NAMING_KEYS = ("method", "reducer", "baseline", "algo", "task")
# never part of a method's label: the seed is the trial, the rest say how a job ran
_NOT_LABELS = {"seed", "resume", "skip_finished", "device", "threads", "log.progress"}


def swept_keys(runs: Sequence[Run]) -> list[str]:
    """The override keys whose values differ between the runs (the seed and the keys that only
    say how a job ran left out), naming keys first, then alphabetically."""
    values: dict[str, set[str | None]] = {}
    with_overrides = [r for r in runs if r.overrides is not None]
    for run in with_overrides:
        for key in run.overrides:
            values.setdefault(key, set())
    for key in values:
        values[key] = {run.overrides.get(key) for run in with_overrides}
    keys = [k for k, v in values.items() if len(v) > 1 and k not in _NOT_LABELS]
    keys = [k for k in keys if not k.startswith("hydra.")]
    rank = {k: i for i, k in enumerate(_NAMING_KEYS)}
    return sorted(keys, key=lambda k: (rank.get(k, len(rank)), k))


def label_by_overrides(runs: Sequence[Run]) -> None:
    """Name each run that its folder does not name after the overrides swept across ``runs``:
    ``pca`` when only ``reducer`` (or ``method``, ``baseline``, ``algo``, ``task``) varies,
    ``reducer=pca,algo.epsilon=0.5`` when several keys do. Runs without overrides.yaml, and
    sweeps where only the seed varies, keep the name their config gives."""
    unnamed = [r for r in runs if not r.labelled_by_folder and r.overrides is not None]
    keys = swept_keys(unnamed)
    if not keys:
        return
    for run in unnamed:
        values = [(k, run.overrides.get(k, "default")) for k in keys]
        if len(values) == 1 and values[0][0] in _NAMING_KEYS:
            run.method = values[0][1]
        else:
            run.method = ",".join(f"{k}={v}" for k, v in values)


# error.txt alone: a job the launcher saw killed before it wrote anything (rwdr.launcher)
_RUN_FILES = ("metrics.csv", "summary.json", ".hydra", "error.txt")


def _is_run_dir(path: Path) -> bool:
    if any((path / name).exists() for name in _RUN_FILES[:2]):
        return True
    return not _is_lockstep_job(path) and any((path / name).exists() for name in _RUN_FILES[2:])


def _is_lockstep_job(path: Path) -> bool:
    """A ``trials=K`` job folder: its runs are its ``seed=<k>`` sub-folders."""
    try:
        return any(_SEED_DIR.match(c.name) and c.is_dir() for c in path.iterdir())
    except OSError:
        return False


def discover_runs(root: Path) -> list[Run]:
    """Every run folder under ``root`` (``root`` itself included); not searched inside a run."""
    root = Path(root)
    found: list[Path] = []
    stack = [root]
    while stack:
        folder = stack.pop()
        if _is_run_dir(folder):
            found.append(folder)
            continue
        try:
            children = sorted(p for p in folder.iterdir() if p.is_dir())
        except OSError:
            continue
        stack.extend(reversed([c for c in children if not c.name.startswith(".")]))
    runs = [load_run(path, root) for path in sorted(found)]
    label_by_overrides(runs)
    return runs


def load_run(run_dir: Path, root: Path) -> Run:
    """Read one run folder; problems become notes on the run, never exceptions."""
    notes = []
    summary = None
    if (run_dir / "summary.json").is_file():
        try:
            summary = read_summary(run_dir / "summary.json")
        except (OSError, ValueError) as error:
            notes.append(f"unreadable summary.json ({error})")
    metrics: dict[str, np.ndarray] = {}
    if (run_dir / "metrics.csv").is_file():
        try:
            metrics = read_metrics(run_dir / "metrics.csv")
        except (OSError, ValueError, csv.Error) as error:
            notes.append(f"unreadable metrics.csv ({error})")
    path_method, path_seed = _path_identity(run_dir, root)
    config_method, config_seed = _config_identity(run_dir, summary)
    variant = bool(path_method and config_method) and path_method.startswith(f"{config_method}_")
    if path_method and config_method and path_method != config_method and not variant:
        notes.append(f"folder says method {path_method}, config says {config_method}")
    if path_seed is not None and config_seed is not None and path_seed != config_seed:
        notes.append(f"folder says seed {path_seed}, config says {config_seed}")
    method = path_method or config_method or run_dir.name
    seed = path_seed if path_seed is not None else config_seed
    name = run_dir.relative_to(root).as_posix() if run_dir != root else "."
    overrides = read_overrides(run_dir)
    if overrides is None and _SEED_DIR.match(run_dir.name) and _is_lockstep_job(run_dir.parent):
        overrides = read_overrides(run_dir.parent)  # a trial of a trials=K job: the job's
    if overrides is None:
        overrides = sweep_overrides(run_dir, root)
    incomplete = None
    if summary is not None:
        incomplete = finished_disagreement(summary, _last_row(metrics))
    return Run(
        run_dir,
        method,
        seed,
        metrics,
        summary,
        notes,
        name,
        overrides,
        path_method is not None,
        incomplete,
    )


def finished_disagreement(summary: Any, last_row: dict[str, Any] | None) -> str | None:
    """What keeps a folder's summary.json from being its finished run, or None: it must be an
    object with a config, and its ``iterations`` and ``env_steps`` must be those of metrics.csv's
    last row (``last_row``; None where there is no row), as a finished run leaves them."""
    if not isinstance(summary, dict):
        return "summary.json is not a JSON object"
    config = summary.get("config")
    if not isinstance(config, dict) or not config:
        return "summary.json holds no config"
    if last_row is None:
        return f"summary.json says {summary.get('iterations')!r} iterations, metrics.csv has no row"
    for key, column in (("iterations", "iteration"), ("env_steps", "env_steps")):
        said, found = summary.get(key), _float_or_none(last_row.get(column))
        if said is not None and found is not None and _float_or_none(said) != found:
            return (
                f"summary.json says {key}={said!r}, metrics.csv's last row has {column}={found:g}"
            )
        if said is None and key == "iterations":
            return "summary.json says no iterations"
    return None


def _float_or_none(value) -> float | None:
    """A number, or None for what is none (an empty cell, NaN, text)."""
    try:
        number = float(value)
    except (TypeError, ValueError):
        return None
    return number if math.isfinite(number) else None


def _last_row(metrics: dict[str, np.ndarray]) -> dict[str, float] | None:
    iteration = metrics.get("iteration")
    if iteration is None or iteration.size == 0:
        return None
    return {name: float(values[-1]) for name, values in metrics.items()}


def _sweep_task_overrides(path: Path) -> list[str]:
    """The ``hydra.overrides.task`` list of a sweep's ``multirun.yaml`` (its command line)."""
    lines = path.read_text(errors="replace").splitlines()
    out, inside = [], False
    for line in lines:
        if line.rstrip() == "    task:":
            inside = True
            continue
        if inside:
            if not line.startswith("    - "):
                break
            item = line[6:].strip()
            if len(item) >= 2 and item[0] == item[-1] and item[0] in "'\"":
                item = item[1:-1]
            out.append(item)
    return out


def sweep_overrides(run_dir: Path, root: Path) -> dict[str, str] | None:
    """A sweep job's overrides where its ``.hydra/`` is missing (a job that died before Hydra
    wrote it): the sweep's command line from its ``multirun.yaml``, each swept key's value
    read from the job's folder (``key=value,...``, rwdr's default sub-folder); None outside a
    sweep."""
    sweep = next((f for f in [run_dir, *run_dir.parents] if (f / "multirun.yaml").is_file()), None)
    if sweep is None or (sweep != root and root not in sweep.parents and sweep not in root.parents):
        return None
    try:
        command = _sweep_task_overrides(sweep / "multirun.yaml")
    except OSError:
        return None
    found: dict[str, str] = {}
    for part in run_dir.relative_to(sweep).parts:
        found.update(_pairs(part))
    out = {}
    for item in command:
        if "=" not in item:
            continue
        key, value = item.split("=", 1)
        key = key.strip().lstrip("+~")
        out[key] = found.get(key, value.strip())
    return out or None
