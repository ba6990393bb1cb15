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
import math
import sys
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from .analysis import MethodStats, Unstable, method_stats, problems, unstable_turns
from .common import (
    DEFAULT_BOOTSTRAP_SEED,
    DEFAULT_REPS,
    FINAL_SCORE_COLUMNS,
    METHOD_COLORS,
    METHOD_ORDER,
    ReportError,
    final_score_columns,
    method_colors,
    method_linestyles,
    primary_rate,
    rate_label,
    sort_methods,
    sort_rates,
)
from .metrics import (
    Curve,
    aggregate_curves,
    iqm,
    mean_std,
    probability_of_improvement,
    probability_of_improvement_ci,
    stratified_bootstrap_ci,
    trim_mean,
)
from .plots import figure_panels, plot_curves
from .runs import Run, detect_rates, discover_runs, load_run, read_metrics, read_summary
from .tables import markdown_table, write_final_scores

__all__ = [
    "DEFAULT_BOOTSTRAP_SEED",
    "DEFAULT_REPS",
    "FINAL_SCORE_COLUMNS",
    "METHOD_COLORS",
    "METHOD_ORDER",
    "Curve",
    "MethodStats",
    "ReportError",
    "Run",
    "Unstable",
    "aggregate_curves",
    "build_report",
    "detect_rates",
    "discover_runs",
    "figure_panels",
    "final_score_columns",
    "iqm",
    "load_run",
    "main",
    "markdown_table",
    "mean_std",
    "method_colors",
    "method_linestyles",
    "method_stats",
    "normalise_rate",
    "plot_curves",
    "primary_rate",
    "problems",
    "rate_label",
    "read_metrics",
    "read_summary",
    "sort_methods",
    "sort_rates",
    "probability_of_improvement",
    "probability_of_improvement_ci",
    "stratified_bootstrap_ci",
    "trim_mean",
    "unstable_turns",
    "write_final_scores",
]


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
    improvement_of: str = "rwpca",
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
    improvements = probabilities_of_improvement(
        by_method, improvement_of, reps=reps, seed=bootstrap_seed
    )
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
        improvements=improvements,
    )
    table.write_text(text)
    scores = out / "final_scores.csv"
    ordered = [r for m in names for r in sorted(by_method[m], key=_seed_key)]
    write_final_scores(scores, ordered, rates)
    return [*paths, table, scores]


def probabilities_of_improvement(
    by_method: dict[str, list[Run]], of: str, reps: int, seed: int
) -> list[tuple[str, str, float, tuple[float, float]]]:
    """(of, other, P(of > other), 95% CI) on the finished runs' final returns, for every other
    method with finished runs; none when ``of`` has no finished run."""

    def finals(runs):
        values = [r.final("final_eval_return", "eval_return") for r in runs if r.finished]
        return np.array([v for v in values if math.isfinite(v)])

    mine = finals(by_method.get(of, []))
    if not mine.size:
        return []
    out = []
    for method, runs in by_method.items():
        theirs = finals(runs)
        if method == of or not theirs.size:
            continue
        p = probability_of_improvement(mine, theirs)
        ci = probability_of_improvement_ci(mine, theirs, reps=reps, seed=seed)
        out.append((of, method, p, ci))
    return out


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
    p.add_argument(
        "--improvement-of",
        type=str,
        default="rwpca",
        metavar="METHOD",
        help="the table's P(METHOD > other) on the final return, for every other method",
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
            improvement_of=args.improvement_of,
        )
    except ReportError as error:
        print(f"rwdr.report: error: {error}", file=sys.stderr)
        return 2
    for path in paths:
        print(path)
    return 0


if __name__ == "__main__":
    sys.exit(main())
