"""Pure metrics as rliable computes them: trimmed mean, IQM, stratified bootstrap, curves."""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from .common import DEFAULT_BOOTSTRAP_SEED, DEFAULT_REPS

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


def probability_of_improvement(x, y) -> float:
    """P(X > Y) + P(X = Y) / 2 for a run X of one method and a run Y of another, over all pairs
    of their scores [runs] (the Mann-Whitney U statistic over n_x n_y; rliable
    ``probability_of_improvement`` for one task)."""
    x, y = np.asarray(x, dtype=float).ravel(), np.asarray(y, dtype=float).ravel()
    if not (x.size and y.size):
        return math.nan
    greater = (x[:, None] > y[None, :]).mean()
    equal = (x[:, None] == y[None, :]).mean()
    return float(greater + 0.5 * equal)


def probability_of_improvement_ci(
    x, y, reps: int = DEFAULT_REPS, size: float = 0.95, seed: int = DEFAULT_BOOTSTRAP_SEED
) -> tuple[float, float]:
    """Percentile bootstrap CI of :func:`probability_of_improvement`, resampling each method's
    runs separately (rliable's stratified bootstrap of the pair, one task)."""
    x, y = np.asarray(x, dtype=float).ravel(), np.asarray(y, dtype=float).ravel()
    rng = np.random.default_rng(seed)
    stats = np.array(
        [
            probability_of_improvement(
                x[rng.integers(0, x.size, x.size)], y[rng.integers(0, y.size, y.size)]
            )
            for _ in range(reps)
        ]
    )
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
