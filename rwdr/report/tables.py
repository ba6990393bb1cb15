"""The markdown table and final_scores.csv."""

from __future__ import annotations

import csv
import math
from collections.abc import Sequence
from pathlib import Path

from .analysis import MethodStats, Unstable
from .common import (
    DEFAULT_BOOTSTRAP_SEED,
    DEFAULT_REPS,
    UNSTABLE_COLUMNS,
    final_score_columns,
    rate_label,
    sort_methods,
)
from .runs import Run, detect_rates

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
    improvements: Sequence[tuple[str, str, float, tuple[float, float]]] = (),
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
    if improvements:
        lines += [
            "",
            "Probability of improvement on the final return: P(a run of the first method ends "
            "higher than a run of the second), ties counting half (rliable's, one task), with "
            f"its 95% percentile bootstrap CI (each method's seeds resampled; {reps} "
            "resamples). An interval that holds 0.5 does not tell the two apart.",
            "",
            "| comparison | P(improvement) [95% CI] |",
            "|---|---:|",
        ]
        for a, b, p, ci in improvements:
            lines.append(f"| P({a} > {b}) | {_iqm_cell(p, ci, 2)} |")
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
