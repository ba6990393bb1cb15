"""A sweep's statistics per method, unstable turns, and the problems listed under the table."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from .common import (
    DEFAULT_BOOTSTRAP_SEED,
    DEFAULT_REPS,
    UNSTABLE_COLUMNS,
    final_score_columns,
    primary_rate,
    sort_methods,
)
from .metrics import iqm, mean_std, stratified_bootstrap_ci
from .runs import Run, _number, detect_rates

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
            if not error.exists() and (run.path.parent / ".hydra").is_dir():
                error = run.path.parent / "error.txt"  # a trial of a trials=K job: the job's
            what = (
                f"failed ({error.read_text().strip()})"
                if error.exists()
                else f"incomplete ({run.incomplete})"
                if run.incomplete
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
