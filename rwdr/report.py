"""Sweep folder -> Fig. 4/5-style figure, a markdown table of final scores and final_scores.csv.

    python -m rwdr.report outputs/multirun/2026-12-12_17-00-00 --expected-seeds 20
    python -m rwdr.report outputs/reproduce/tetherball --expected-seeds 10 --success return_rate

A sweep folder holds one run folder per (method, seed), ``<sweep>/<method>/seed=<k>/`` (Hydra's
``method=<m>,seed=<k>`` sub-folders and plain run folders are recognised too). A run folder is
any folder with a ``metrics.csv``, a ``summary.json`` or a ``.hydra/`` folder; a run is finished
when it has ``summary.json``. Unfinished runs and, with ``--expected-seeds``, missing ones are
listed under the table, never dropped silently.

The report is task-generic: the success rates are the ``eval_<name>_rate`` columns found in the
runs' metrics.csv (and ``final_eval_<name>_rate`` in summary.json), e.g. pixelworld's
``delivery_rate, coin_rate`` and tetherball's ``return_rate, hit_rate, unstable_rate``. The table
has one "final <name> rate" column per rate; the figure plots the return, the reduced dimension
and the primary success rate (``--success``; default the first found of ``delivery_rate``,
``return_rate``, any other), whose IQM [95% CI] is a table column too. Where a task flags
unstable turns (``eval_unstable_rate`` / ``train_unstable_rate``), the runs with any are
counted under the table with the largest rate.

This module stands apart from the trainer: it reads files and imports neither torch nor any
other ``rwdr`` module. The metrics follow rliable (Agarwal et al., 2021): per-run final scores
as an array ``[runs x tasks]``, the interquartile mean (IQM) and a percentile stratified
bootstrap confidence interval. The metric functions are pure and separate from the plotting.

Definitions:
- final score of a run: its last noise-free evaluation (``summary.json``'s ``final_eval_*``,
  falling back to the last evaluated row of ``metrics.csv``);
- mean +- std over seeds: ``numpy.mean`` and ``numpy.std`` (ddof=0) over the finished runs with
  a finite value;
- IQM: the mean of the middle 50% of the scores, ``scipy.stats.trim_mean(x, 0.25)`` over all
  runs and tasks together (cut ``int(0.25 * n)`` scores on each side);
- CI: resample runs with replacement within each task (one task here: resample the seeds),
  ``reps`` times with a fixed seed, take the 2.5th and 97.5th percentiles of the statistic.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import re
import sys
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

# Fig. 4's methods in the paper's order; other methods follow alphabetically.
METHOD_ORDER = ("none", "pre_pca", "cmi", "pca", "rwpca", "ddpg")
# Stable colours (matplotlib's tab10), so a method keeps its colour across figures.
_PALETTE = (
    "#1f77b4",
    "#ff7f0e",
    "#2ca02c",
    "#d62728",
    "#9467bd",
    "#8c564b",
    "#e377c2",
    "#7f7f7f",
    "#bcbd22",
    "#17becf",
)
METHOD_COLORS = {
    "none": "#7f7f7f",
    "pre_pca": "#ff7f0e",
    "cmi": "#2ca02c",
    "pca": "#1f77b4",
    "rwpca": "#d62728",
    "ddpg": "#9467bd",
}
# Success rates in a stable order (pixelworld's, then tetherball's); others follow alphabetically.
RATE_ORDER = ("delivery_rate", "coin_rate", "return_rate", "hit_rate", "unstable_rate")
# The default primary success rate (figure panel, IQM column): the first of these found, else
# the first rate found.
PRIMARY_RATES = ("delivery_rate", "return_rate")
UNSTABLE_COLUMNS = ("eval_unstable_rate", "train_unstable_rate")
_EVAL_RATE = re.compile(r"^eval_(\w+_rate)$")
_FINAL_RATE = re.compile(r"^final_eval_(\w+_rate)$")


def final_score_columns(rates: Sequence[str]) -> tuple[str, ...]:
    """final_scores.csv's header: one ``final_eval_<rate>`` column per success rate."""
    return (
        "method",
        "seed",
        "final_eval_return",
        *(f"final_eval_{r}" for r in rates),
        "dims",
        "iterations",
        "env_steps",
        "wall_seconds",
    )


# final_scores.csv's header for a pixelworld sweep
FINAL_SCORE_COLUMNS = final_score_columns(("delivery_rate", "coin_rate"))
DEFAULT_REPS = 2000
DEFAULT_BOOTSTRAP_SEED = 0
_SEED_DIR = re.compile(r"^seed=(-?\d+)$")


class ReportError(Exception):
    """A problem with the input folder, reported on one line with exit status 2."""


# --------------------------------------------------------------------------- metrics (pure)


def trim_mean(values, proportiontocut: float, axis: int | None = 0) -> np.ndarray | float:
    """``scipy.stats.trim_mean``: sort, cut ``int(proportiontocut * n)`` values from each end,
    average the rest (``axis=None`` flattens first)."""
    a = np.asarray(values, dtype=float)
    if axis is None:
        a, axis = a.ravel(), 0
    n = a.shape[axis]
    if n == 0:
        return np.nan
    low = int(proportiontocut * n)
    high = n - low
    if low >= high:
        raise ValueError("proportiontocut too big")
    a = np.sort(a, axis=axis)
    return np.take(a, np.arange(low, high), axis=axis).mean(axis=axis)


def iqm(scores) -> float:
    """Interquartile mean over every run and task (rliable ``aggregate_iqm``)."""
    return float(trim_mean(scores, 0.25, axis=None))


def stratified_bootstrap_ci(
    scores,
    statistic: Callable[[np.ndarray], float] = iqm,
    reps: int = DEFAULT_REPS,
    size: float = 0.95,
    seed: int = DEFAULT_BOOTSTRAP_SEED,
) -> tuple[float, float]:
    """Percentile bootstrap CI of ``statistic`` over ``scores`` [runs] or [runs x tasks].

    Each replicate draws, for every task (column) separately, ``runs`` row indices with
    replacement (rliable's ``StratifiedBootstrap``, without task bootstrap); with one task this
    is plain resampling of the seeds. ``numpy.random.default_rng(seed)`` makes it reproducible.
    """
    x = np.asarray(scores, dtype=float)
    if x.ndim == 1:
        x = x[:, None]
    if x.ndim != 2 or x.shape[0] == 0:
        raise ValueError(f"scores must be [runs] or [runs x tasks] with runs > 0, got {x.shape}")
    runs, tasks = x.shape
    rng = np.random.default_rng(seed)
    rows = rng.integers(0, runs, size=(reps, runs, tasks))
    cols = np.arange(tasks)[None, None, :]
    samples = x[rows, cols]  # [reps, runs, tasks]
    stats = np.array([statistic(sample) for sample in samples], dtype=float)
    tail = 100.0 * (1.0 - size) / 2.0
    low, high = np.percentile(stats, [tail, 100.0 - tail])
    return float(low), float(high)


def mean_std(values) -> tuple[float, float, int]:
    """Mean and standard deviation (numpy, ddof=0) of the finite values, and their count."""
    x = np.asarray(values, dtype=float)
    x = x[np.isfinite(x)]
    if x.size == 0:
        return math.nan, math.nan, 0
    return float(np.mean(x)), float(np.std(x)), int(x.size)


@dataclass
class Curve:
    """Runs aligned by iteration: at each x, statistics over the runs with a finite value."""

    x: np.ndarray
    mean: np.ndarray
    std: np.ndarray
    n: np.ndarray

    @property
    def runs(self) -> int:
        return int(self.n.max()) if self.n.size else 0


def aggregate_curves(curves: Sequence[tuple[Sequence[float], Sequence[float]]]) -> Curve:
    """Align ``(x, y)`` curves (one per run) on the union of their x where y is finite.

    Non-finite y (an iteration without evaluation) is skipped, so each point's statistics use
    only the runs evaluated there; ``n`` counts them. Std is numpy's (ddof=0).
    """
    table: dict[float, list[float]] = {}
    for xs, ys in curves:
        xs = np.asarray(xs, dtype=float)
        ys = np.asarray(ys, dtype=float)
        if xs.shape != ys.shape:
            raise ValueError(f"x and y differ in shape: {xs.shape} vs {ys.shape}")
        for xv, yv in zip(xs, ys, strict=True):
            if np.isfinite(xv) and np.isfinite(yv):
                table.setdefault(float(xv), []).append(float(yv))
    grid = np.array(sorted(table), dtype=float)
    mean = np.array([np.mean(table[v]) for v in grid], dtype=float)
    std = np.array([np.std(table[v]) for v in grid], dtype=float)
    n = np.array([len(table[v]) for v in grid], dtype=int)
    return Curve(grid, mean, std, n)


def sort_methods(names) -> list[str]:
    """Fig. 4's order for the known methods, then the others alphabetically."""
    names = set(names)
    known = [m for m in METHOD_ORDER if m in names]
    return known + sorted(names - set(METHOD_ORDER))


def sort_rates(names) -> list[str]:
    """The known success rates in RATE_ORDER, then the others alphabetically."""
    names = set(names)
    return [r for r in RATE_ORDER if r in names] + sorted(names - set(RATE_ORDER))


def primary_rate(rates: Sequence[str]) -> str | None:
    """The first of PRIMARY_RATES in ``rates``, else the first rate, else None."""
    for name in PRIMARY_RATES:
        if name in rates:
            return name
    return rates[0] if rates else None


def rate_label(rate: str) -> str:
    """``delivery_rate`` -> ``delivery rate``."""
    return rate.replace("_", " ")


VARIANT_LINESTYLES = ("-", "--", ":", "-.")


def base_method(name: str) -> str | None:
    """The known method a ``<method>_<variant>`` name varies (``rwpca_plain`` -> ``rwpca``)."""
    for method in sorted(METHOD_COLORS, key=len, reverse=True):
        if name.startswith(f"{method}_"):
            return method
    return None


def method_colors(names) -> dict[str, str]:
    """Fixed colours for the known methods and their ``<method>_<variant>`` folders, the
    remaining palette for the others in order."""
    spare = [c for c in _PALETTE if c not in METHOD_COLORS.values()]
    colors = {m: METHOD_COLORS[m] for m in names if m in METHOD_COLORS}
    colors.update({m: METHOD_COLORS[base_method(m)] for m in names if base_method(m)})
    others = sorted(set(names) - set(colors))
    for i, m in enumerate(others):
        colors[m] = spare[i % len(spare)] if spare else _PALETTE[i % len(_PALETTE)]
    return colors


def method_linestyles(names) -> dict[str, str]:
    """Solid lines, except for variants of one method: one style each, in name order."""
    styles = {m: "-" for m in names}
    by_base: dict[str, list[str]] = {}
    for m in sorted(names):
        base = base_method(m)
        if base is not None:
            by_base.setdefault(base, []).append(m)
    for variants in by_base.values():
        for i, m in enumerate(variants):
            styles[m] = VARIANT_LINESTYLES[i % len(VARIANT_LINESTYLES)]
    return styles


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

    @property
    def finished(self) -> bool:
        return self.summary is not None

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
    if method is None and flat.get("baseline.name") not in (None, "none", "null", "None"):
        method = flat["baseline.name"]
    if method is None:
        method = flat.get("reducer.name")
    seed = flat.get("seed")
    return method, int(seed) if seed is not None and re.fullmatch(r"-?\d+", seed) else None


def _path_identity(run_dir: Path, root: Path) -> tuple[str | None, int | None]:
    """(method, seed) from ``<method>/seed=<k>`` or a Hydra ``method=<m>,seed=<k>`` folder."""
    parts = run_dir.relative_to(root).parts if run_dir != root else ()
    for i in range(len(parts) - 1, -1, -1):
        m = _SEED_DIR.match(parts[i])
        if m:
            method = parts[i - 1] if i > 0 else None
            if method is not None and "=" in method:
                method = method.split("=", 1)[1]
            return method, int(m.group(1))
    for part in reversed(parts):
        pairs = dict(p.split("=", 1) for p in part.split(",") if "=" in p)
        if "seed" in pairs or "method" in pairs:
            seed = pairs.get("seed")
            ok = seed is not None and re.fullmatch(r"-?\d+", seed)
            return pairs.get("method"), int(seed) if ok else None
    return None, None


def _is_run_dir(path: Path) -> bool:
    return any((path / name).exists() for name in ("metrics.csv", "summary.json", ".hydra"))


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
    return [load_run(path, root) for path in sorted(found)]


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
    return Run(run_dir, method, seed, metrics, summary, notes, name)


# --------------------------------------------------------------------------- sweep analysis


@dataclass
class MethodStats:
    """Final-score statistics of one method over its finished runs.

    ``rates`` maps each success rate to its (mean, std, n); ``success`` is the primary rate,
    with the IQM and bootstrap CI of its final values in ``success_iqm`` / ``success_ci``.
    """

    method: str
    finished: int
    expected: int | None
    final_return: tuple[float, float, int]
    rates: dict[str, tuple[float, float, int]]
    dims: tuple[float, float, int]
    iqm: float
    ci: tuple[float, float]
    success: str | None = None
    success_iqm: float = math.nan
    success_ci: tuple[float, float] = (math.nan, math.nan)

    @property
    def delivery_rate(self) -> tuple[float, float, int]:
        return self.rates.get("delivery_rate", (math.nan, math.nan, 0))

    @property
    def coin_rate(self) -> tuple[float, float, int]:
        return self.rates.get("coin_rate", (math.nan, math.nan, 0))


def _iqm_ci(values: np.ndarray, reps: int, seed: int) -> tuple[float, tuple[float, float]]:
    """IQM and its stratified bootstrap CI over the finite ``values`` (NaN when none)."""
    values = values[np.isfinite(values)]
    if not values.size:
        return math.nan, (math.nan, math.nan)
    return iqm(values), stratified_bootstrap_ci(values, iqm, reps=reps, seed=seed)


def method_stats(
    method: str,
    runs: Sequence[Run],
    expected: int | None = None,
    reps: int = DEFAULT_REPS,
    seed: int = DEFAULT_BOOTSTRAP_SEED,
    rates: Sequence[str] | None = None,
    success: str | None = None,
) -> MethodStats:
    """Statistics over ``runs``' finished runs; ``rates`` defaults to the ones they recorded,
    ``success`` to ``primary_rate(rates)``."""
    rates = detect_rates(runs) if rates is None else list(rates)
    success = primary_rate(rates) if success is None else success
    finals = [r.final_scores(rates) for r in runs if r.finished]
    columns = final_score_columns(rates)[2:]
    col = {k: np.array([f[k] for f in finals], dtype=float) for k in columns}
    score, ci = _iqm_ci(col["final_eval_return"], reps, seed)
    if success is not None:
        values = np.array(
            [r.final(f"final_eval_{success}", f"eval_{success}") for r in runs if r.finished],
            dtype=float,
        )
        success_iqm, success_ci = _iqm_ci(values, reps, seed)
    else:
        success_iqm, success_ci = math.nan, (math.nan, math.nan)
    return MethodStats(
        method=method,
        finished=len(finals),
        expected=expected,
        final_return=mean_std(col["final_eval_return"]),
        rates={r: mean_std(col[f"final_eval_{r}"]) for r in rates},
        dims=mean_std(col["dims"]),
        iqm=score,
        ci=ci,
        success=success,
        success_iqm=success_iqm,
        success_ci=success_ci,
    )


@dataclass
class Unstable:
    """Runs with unstable turns, per column (eval_/train_unstable_rate): counted, never hidden.

    ``runs``: how many runs recorded any unstable column; ``affected``: the (method, seed,
    name) of the runs where any of them is > 0 (summary.json's final rate included); ``worst``:
    column -> (max rate, method, seed, iteration), for the columns recorded.
    """

    runs: int
    affected: list[tuple[str, int | None, str]]
    worst: dict[str, tuple[float, str, int | None, int | None]]


def unstable_turns(runs: Sequence[Run]) -> Unstable | None:
    """Count the runs with unstable turns; None when no run records an unstable rate."""
    recorded = [
        r
        for r in runs
        if any(c in r.metrics for c in UNSTABLE_COLUMNS)
        or "final_eval_unstable_rate" in (r.summary or {})
    ]
    if not recorded:
        return None
    affected = []
    worst: dict[str, tuple[float, str, int | None, int | None]] = {}
    for run in recorded:
        hit = _number((run.summary or {}).get("final_eval_unstable_rate")) > 0
        for column in UNSTABLE_COLUMNS:
            if column not in run.metrics:
                continue
            values = run.metrics[column]
            finite = np.isfinite(values)
            if not finite.any():
                worst.setdefault(column, (math.nan, run.method, run.seed, None))
                continue
            i = int(np.nanargmax(values))
            it = run.metrics.get("iteration")
            at = int(it[i]) if it is not None and np.isfinite(it[i]) else None
            best = worst.get(column)
            if best is None or not math.isfinite(best[0]) or values[i] > best[0]:
                worst[column] = (float(values[i]), run.method, run.seed, at)
            hit = hit or bool(values[i] > 0)
        if hit:
            affected.append((run.method, run.seed, run.name or str(run.path)))
    return Unstable(len(recorded), affected, worst)


def problems(
    runs: Sequence[Run], methods: Sequence[str], expected_seeds: int | None
) -> list[tuple[str, int | None, str]]:
    """(method, seed, what) for unfinished, odd, duplicate and missing runs, in method order."""
    out = []
    seen: dict[tuple[str, int | None], list[Run]] = {}
    for run in runs:
        seen.setdefault((run.method, run.seed), []).append(run)
        where = f"`{run.name or run.path}`"
        if not run.finished:
            last = run.last_iteration
            at = f"last iteration {last}" if last is not None else "no iteration recorded"
            error = run.path / "error.txt"  # written by rwdr.train when a run stops on an error
            what = (
                f"failed ({error.read_text().strip()})"
                if error.exists()
                else "failed or incomplete (no summary.json)"
            )
            out.append((run.method, run.seed, f"{what}, {at}: {where}"))
        elif not math.isfinite(run.final("final_eval_return", "eval_return")):
            out.append((run.method, run.seed, f"finished without a finite final return: {where}"))
        for note in run.notes:
            out.append((run.method, run.seed, f"{note}: {where}"))
    for (method, seed), group in seen.items():
        if len(group) > 1:
            out.append((method, seed, f"{len(group)} folders for this seed (all kept)"))
    for method in methods:
        present = {s for (m, s) in seen if m == method}
        if expected_seeds is not None:
            for seed in range(expected_seeds):
                if seed not in present:
                    out.append((method, seed, "missing (no run folder)"))
        elif not present:
            out.append((method, None, "missing (no run folder)"))
    order = {m: i for i, m in enumerate(sort_methods({p[0] for p in out}))}
    return sorted(out, key=lambda p: (order[p[0]], -1 if p[1] is None else p[1], p[2]))


# --------------------------------------------------------------------------- outputs


def _pm(stat: tuple[float, float, int], digits: int) -> str:
    mean, std, n = stat
    return "n/a" if n == 0 else f"{mean:.{digits}f} ± {std:.{digits}f}"


def _num(value: float, digits: int) -> str:
    return "n/a" if not math.isfinite(value) else f"{value:.{digits}f}"


def _iqm_cell(value: float, ci: tuple[float, float], digits: int) -> str:
    if not math.isfinite(value):
        return "n/a"
    return f"{value:.{digits}f} [{_num(ci[0], digits)}, {_num(ci[1], digits)}]"


def markdown_table(
    stats: Sequence[MethodStats],
    issues: Sequence[tuple[str, int | None, str]],
    title: str | None = None,
    reps: int = DEFAULT_REPS,
    seed: int = DEFAULT_BOOTSTRAP_SEED,
    rates: Sequence[str] | None = None,
    success: str | None = None,
    unstable: Unstable | None = None,
) -> str:
    """The table: return, its IQM, one column per success rate, dims, then the IQM of the
    primary success rate. ``rates`` / ``success`` default to the first stats' own."""
    rates = list(stats[0].rates) if rates is None and stats else list(rates or ())
    if success is None and stats:
        success = stats[0].success
    lines = []
    if title:
        lines += [f"### {title}", ""]
    header = ["method", "finished runs", "final return", "IQM final return [95% CI]"]
    header += [f"final {rate_label(r)}" for r in rates] + ["final dims"]
    if success is not None:
        header.append(f"IQM final {rate_label(success)} [95% CI]")
    lines += ["| " + " | ".join(header) + " |", "|---|" + "---:|" * (len(header) - 1)]
    for s in stats:
        runs = f"{s.finished}" if s.expected is None else f"{s.finished}/{s.expected}"
        cells = [s.method, runs, _pm(s.final_return, 1), _iqm_cell(s.iqm, s.ci, 1)]
        cells += [_pm(s.rates.get(r, (math.nan, math.nan, 0)), 3) for r in rates]
        cells.append(_pm(s.dims, 1))
        if success is not None:
            same = s.success == success
            cells.append(_iqm_cell(s.success_iqm, s.success_ci, 3) if same else "n/a")
        lines.append("| " + " | ".join(cells) + " |")
    lines += [
        "",
        "Final = the last noise-free evaluation of each finished run; mean ± std over seeds "
        "(numpy std, ddof=0). IQM = mean of the middle 50% of the final returns "
        f"(trim 25% each side); 95% CI by percentile stratified bootstrap over seeds ({reps} "
        f"resamples, seed {seed}), as in rliable.",
    ]
    if success is not None:
        lines += [
            "",
            f"IQM final {rate_label(success)} (the primary success rate, `--success`): the "
            f"same IQM and bootstrap over the final {rate_label(success)}s.",
        ]
    if unstable is not None:
        lines += ["", *_unstable_lines(unstable)]
    lines += [
        "",
        "Failed, incomplete and missing runs:",
        "",
    ]
    if issues:
        for method, seed_, what in issues:
            who = f"{method} seed {seed_}" if seed_ is not None else f"{method}"
            lines.append(f"- {who}: {what}")
    else:
        lines.append("none")
    return "\n".join(lines) + "\n"


def _unstable_lines(u: Unstable) -> list[str]:
    """Notes on unstable turns (left out of fits and returns by the trainer, counted here)."""
    by_method: dict[str, int] = {}
    for method, _, _ in u.affected:
        by_method[method] = by_method.get(method, 0) + 1
    split = ", ".join(f"{m} {by_method[m]}" for m in sort_methods(by_method))
    lines = [
        "Unstable turns (counted, left out of the fits and returns by the trainer): "
        f"{len(u.affected)} of {u.runs} runs (finished or not) had any"
        + (f" ({split})." if split else ".")
    ]
    for column in UNSTABLE_COLUMNS:
        if column not in u.worst:
            continue
        rate, method, seed_, at = u.worst[column]
        if not math.isfinite(rate):
            lines.append(f"- max {column}: n/a (never recorded)")
            continue
        if rate <= 0:
            lines.append(f"- max {column}: {rate:.3f}")
            continue
        where = f"{method} seed {seed_}" if seed_ is not None else method
        where += f", iteration {at}" if at is not None else ""
        lines.append(f"- max {column}: {rate:.3f} ({where})")
    for method, seed_, name in u.affected:
        who = f"{method} seed {seed_}" if seed_ is not None else method
        lines.append(f"- unstable turns in {who}: `{name}`")
    return lines


def write_final_scores(path: Path, runs: Sequence[Run], rates: Sequence[str] | None = None) -> None:
    """One row per finished run; ``rates`` (default: every rate the runs recorded) give the
    ``final_eval_<rate>`` columns."""
    rates = detect_rates(runs) if rates is None else list(rates)
    with open(path, "w", newline="") as f:
        writer = csv.DictWriter(f, final_score_columns(rates))
        writer.writeheader()
        for run in runs:
            if run.finished:
                row = run.final_scores(rates)
                writer.writerow({k: _csv_value(v) for k, v in row.items()})


def _csv_value(value):
    if value is None:
        return ""
    if isinstance(value, float):
        if not math.isfinite(value):
            return ""
        return int(value) if value.is_integer() and abs(value) < 2**53 else repr(value)
    return value


def figure_panels(
    groups: dict[str, Sequence[Run]], success: str | None = None
) -> list[tuple[str, str]]:
    """(metrics column, axis label) of each panel: return, dims and, when some run recorded
    it, the primary success rate (``success``, default ``primary_rate`` of the runs' rates)."""
    runs = [r for g in groups.values() for r in g]
    if success is None:
        success = primary_rate(detect_rates(runs))
    panels = [("eval_return", "noise-free return"), ("dims", "reduced dimension")]
    column = f"eval_{success}"
    if success and any(np.isfinite(r.column(column)).any() for r in runs):
        panels.append((column, f"noise-free {rate_label(success)}"))
    return panels


def plot_curves(
    groups: dict[str, Sequence[Run]],
    out: Path,
    title: str | None = None,
    success: str | None = None,
) -> list[Path]:
    """Fig. 4/5: noise-free return, reduced dimension and the primary success rate (when
    recorded; ``success``, default ``primary_rate`` of the runs' rates) against iteration,
    mean ± std over runs, one line per method. Writes PNG and PDF."""
    from matplotlib.figure import Figure  # no pyplot: no global backend state (Agg by default)
    from matplotlib.ticker import MaxNLocator

    panels = figure_panels(groups, success)
    fig = Figure(figsize=(5.0 * len(panels), 3.8), layout="constrained")
    axes = fig.subplots(1, len(panels), squeeze=False, sharex=True)[0]
    colors, styles = method_colors(groups), method_linestyles(groups)
    for method in sort_methods(groups):
        runs = groups[method]
        for ax, (column, _) in zip(axes, panels, strict=True):
            curve = aggregate_curves([(r.column("iteration"), r.column(column)) for r in runs])
            if curve.x.size == 0:
                continue
            label = f"{method} (n={curve.runs})"
            sparse = curve.x.size <= 60 and column != "dims"
            ax.plot(
                curve.x,
                curve.mean,
                color=colors[method],
                ls=styles[method],
                label=label,
                lw=1.6,
                marker="o" if sparse else None,
                ms=3,
            )
            ax.fill_between(
                curve.x,
                curve.mean - curve.std,
                curve.mean + curve.std,
                color=colors[method],
                alpha=0.2,
                lw=0,
            )
    for ax, (column, label) in zip(axes, panels, strict=True):
        ax.set_xlabel("iteration")
        ax.set_ylabel(label)
        ax.xaxis.set_major_locator(MaxNLocator(integer=True))
        ax.grid(alpha=0.3)
        if column.endswith("_rate"):
            ax.set_ylim(-0.02, 1.02)
    if axes[0].get_legend_handles_labels()[0]:
        axes[0].legend(fontsize=8, frameon=False)
    else:
        axes[0].text(0.5, 0.5, "no evaluated runs", transform=axes[0].transAxes, ha="center")
    fig.suptitle(title or "mean ± std over seeds", fontsize=10)
    paths = [out / "fig_return.png", out / "fig_return.pdf"]
    fig.savefig(paths[0], dpi=150)
    fig.savefig(paths[1])
    return paths


def build_report(
    sweep: Path,
    out: Path | None = None,
    expected_seeds: int | None = None,
    methods: Sequence[str] | None = None,
    title: str | None = None,
    reps: int = DEFAULT_REPS,
    bootstrap_seed: int = DEFAULT_BOOTSTRAP_SEED,
    include_incomplete: bool = False,
    success: str | None = None,
) -> list[Path]:
    """Read ``sweep`` and write the figure, table.md and final_scores.csv into ``out``.

    ``success`` picks the primary success rate (``return_rate``, ``eval_return_rate`` or
    ``return``); default ``primary_rate`` of the rates the runs recorded."""
    sweep = Path(sweep)
    if not sweep.exists():
        raise ReportError(f"sweep folder {sweep} does not exist")
    if not sweep.is_dir():
        raise ReportError(f"{sweep} is not a folder")
    runs = discover_runs(sweep)
    if not runs:
        raise ReportError(
            f"no runs under {sweep} (no folder with metrics.csv, summary.json or .hydra/)"
        )
    rates = detect_rates(runs)
    if success is not None:
        wanted = normalise_rate(success)
        if wanted not in rates:
            found = ", ".join(rates) or "none"
            raise ReportError(
                f"--success {success}: no eval_{wanted} column in the runs (rates found: {found})"
            )
        success = wanted
    else:
        success = primary_rate(rates)
    out = Path(out) if out is not None else sweep
    out.mkdir(parents=True, exist_ok=True)
    names = sort_methods({r.method for r in runs} | set(methods or ()))
    by_method = {m: [r for r in runs if r.method == m] for m in names}
    stats = [
        method_stats(
            m,
            by_method[m],
            expected_seeds,
            reps=reps,
            seed=bootstrap_seed,
            rates=rates,
            success=success,
        )
        for m in names
    ]
    issues = problems(runs, names, expected_seeds)
    plotted = {
        m: [r for r in rs if r.finished or include_incomplete]
        for m, rs in by_method.items()
        if any(r.finished or include_incomplete for r in rs)
    }
    paths = plot_curves(plotted, out, title, success=success)
    table = out / "table.md"
    text = markdown_table(
        stats,
        issues,
        title,
        reps=reps,
        seed=bootstrap_seed,
        rates=rates,
        success=success,
        unstable=unstable_turns(runs),
    )
    table.write_text(text)
    scores = out / "final_scores.csv"
    ordered = [r for m in names for r in sorted(by_method[m], key=_seed_key)]
    write_final_scores(scores, ordered, rates)
    return [*paths, table, scores]


def normalise_rate(name: str) -> str:
    """``return``, ``return_rate``, ``eval_return_rate``, ``final_eval_return_rate`` ->
    ``return_rate``."""
    name = name.strip()
    for prefix in ("final_", "eval_"):
        name = name.removeprefix(prefix)
    return name if name.endswith("_rate") else f"{name}_rate"


def _seed_key(run: Run):
    return (run.seed is None, run.seed if run.seed is not None else 0, str(run.path))


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m rwdr.report",
        description="Sweep folder -> fig_return.png/.pdf, table.md and final_scores.csv.",
    )
    p.add_argument("sweep", type=Path, help="folder with <method>/seed=<k>/ run folders")
    p.add_argument("--out", type=Path, default=None, help="output folder (default: the sweep)")
    p.add_argument(
        "--expected-seeds", type=int, default=None, metavar="N", help="list seeds 0..N-1 missing"
    )
    p.add_argument(
        "--methods", type=str, default=None, help="comma-separated methods expected in the sweep"
    )
    p.add_argument("--title", type=str, default=None, help="figure and table title")
    p.add_argument("--bootstrap-reps", type=int, default=DEFAULT_REPS)
    p.add_argument("--bootstrap-seed", type=int, default=DEFAULT_BOOTSTRAP_SEED)
    p.add_argument(
        "--include-incomplete",
        action="store_true",
        help="also plot the curves of runs without summary.json",
    )
    p.add_argument(
        "--success",
        type=str,
        default=None,
        metavar="NAME",
        help="primary success rate for the figure and the IQM column, e.g. return_rate "
        "(default: the first found of delivery_rate, return_rate, any other)",
    )
    return p


def main(argv: Sequence[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    methods = [m.strip() for m in args.methods.split(",") if m.strip()] if args.methods else None
    try:
        if args.expected_seeds is not None and args.expected_seeds < 1:
            raise ReportError("--expected-seeds must be at least 1")
        if args.bootstrap_reps < 1:
            raise ReportError("--bootstrap-reps must be at least 1")
        paths = build_report(
            args.sweep,
            args.out,
            expected_seeds=args.expected_seeds,
            methods=methods,
            title=args.title,
            reps=args.bootstrap_reps,
            bootstrap_seed=args.bootstrap_seed,
            include_incomplete=args.include_incomplete,
            success=args.success,
        )
    except ReportError as error:
        print(f"rwdr.report: error: {error}", file=sys.stderr)
        return 2
    for path in paths:
        print(path)
    return 0


if __name__ == "__main__":
    sys.exit(main())
