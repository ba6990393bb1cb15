"""Fill the README's generated tables from the committed results, or check that they match.

    .venv/bin/python docs/results/commands/readme_tables.py          # rewrite the blocks
    .venv/bin/python docs/results/commands/readme_tables.py --check  # exit 1 if one is stale

A block is the text between ``<!-- generated: NAME ARGS -->`` and ``<!-- end generated -->``
in README.md; NAME picks the generator below, ARGS are its arguments:

- ``make_train METRICS_CSV``: `make train`'s table from that run's metrics.csv (committed as
  docs/results/make_train/metrics.csv; `make train-table` reruns the run and this script).
- ``fig5 SWEEP``: the Fig. 5 table of one tetherball preset from its run folders
  (``SWEEP/<method>/seed=<k>/``): the start (row 0), the final return rate, its IQM with the
  stratified-bootstrap 95% CI (rwdr.report's), the worst evaluation after iteration 50, the
  largest controller KL, the final dims, and the paper's numbers.
- ``improvement DIR_A DIR_B [RATE]``: P(a run in DIR_A ends higher than one in DIR_B) on the
  final return and on the final RATE (default delivery_rate), with rwdr.report's 95% bootstrap
  CIs.
- ``scores CSV RATE... [return_digits=N] [dims_digits=N]``: per method (Fig. 4's order) of an
  rwdr.report final_scores.csv: the finished runs, the final return (mean ± std), its IQM with
  the 95% CI, each RATE's final value (mean ± std) and the final dims.
- ``stability ROWS_TSV``: one row per line of ROWS_TSV (``label<TAB>run folder``): the final
  delivery rate, the worst evaluation after iteration 25 (mean ± std over runs), the IQM of the
  final return with its 95% CI, the largest controller KL of any refit ("-" where no run refits
  a controller by weights: DDPG) and the final dims.
- ``include PATH``: the file verbatim (a table that rwdr.report wrote).
- ``first_table PATH``: the first markdown table of the file (``make bench``'s summary).
"""

from __future__ import annotations

import argparse
import csv
import math
import re
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[3]
sys.path.insert(0, str(ROOT))

from rwdr.report import (  # noqa: E402
    discover_runs,
    iqm,
    probability_of_improvement,
    probability_of_improvement_ci,
    stratified_bootstrap_ci,
)

README = ROOT / "README.md"
BLOCK = re.compile(
    r"(<!-- generated: (?P<spec>[^>]*?) -->\n)(?P<body>.*?)(<!-- end generated -->)", re.S
)

# ------------------------------------------------------------------------------ make train
MAKE_TRAIN_SHOWN = ("0", "1", "5", "10", "15", "20")
MAKE_TRAIN_ROWS = (
    ("train return (stochastic)", "train_return", "{:.0f}"),
    ("eval return (noise-free)", "eval_return", "{:.0f}"),
    ("eval delivery rate", "eval_delivery_rate", "{:.2f}"),
    ("dims (rwPCA, 0.99 explained variance)", "dims", "{:.0f}"),
    ("controller KL (bound 1)", "kl", "{:.3f}"),
)


def make_train(metrics_csv: str) -> str:
    with open(ROOT / metrics_csv) as file:
        rows = {r["iteration"]: r for r in csv.DictReader(file)}
    lines = ["| iteration | " + " | ".join(MAKE_TRAIN_SHOWN) + " |"]
    lines.append("|---|" + "---:|" * len(MAKE_TRAIN_SHOWN))
    for label, key, fmt in MAKE_TRAIN_ROWS:
        cells = [fmt.format(float(rows[i][key])) if rows[i][key] else "" for i in MAKE_TRAIN_SHOWN]
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


# ------------------------------------------------------------------------------------ Fig. 5
FIG5_ORDER = ("none", "pre_pca", "cmi", "pca", "rwpca")
FIG5_PAPER = {  # Parisi et al., Fig. 5 and Sec. IV-B
    "none": "-",
    "pre_pca": "fails, 18 dims",
    "cmi": "fails, 13 features",
    "pca": "0.75, 8 dims",
    "rwpca": "0.85, ~8 dims",
}
FIG5_RATE = "eval_return_rate"
FIG5_LATE = 50  # "worst after": the lowest evaluation after this iteration
BOOTSTRAP = dict(reps=2000, seed=0)  # rwdr.report's defaults


def _mean_std(values, digits: int = 2) -> str:
    values = np.asarray([v for v in values if math.isfinite(v)], dtype=float)
    if not values.size:
        return "-"
    return f"{values.mean():.{digits}f} ± {values.std():.{digits}f}"


def _dims(values) -> str:
    values = np.asarray(values, dtype=float)
    if values.std() < 0.05:
        return f"{values.mean():.3g}"
    return f"{values.mean():.1f} ± {values.std():.1f}"


@dataclass
class RunNumbers:
    """What the Fig. 5 and stability tables read from one finished run."""

    starts: list[float]  # the rate at row 0 (the start controller), where the run has one
    final: float  # the rate of the last evaluation after the start
    worst_late: float  # the lowest evaluated rate after the ``late`` iteration
    final_return: float
    max_kl: float  # the largest controller KL of any refit
    dims: float


def run_numbers(run, rate_column: str, late: int) -> RunNumbers:
    iteration, rate = run.column("iteration"), run.column(rate_column)
    evaluated = np.isfinite(rate)
    late_rates = rate[evaluated & (iteration > late)]
    kl = run.column("kl")
    return RunNumbers(
        starts=list(rate[(iteration == 0) & evaluated]),
        final=float(rate[evaluated & (iteration > 0)][-1]),
        worst_late=float(late_rates.min()) if late_rates.size else math.nan,
        final_return=run.final("final_eval_return", "eval_return"),
        max_kl=float(np.nanmax(kl)) if np.isfinite(kl).any() else math.nan,
        dims=run.final("dims", "dims"),
    )


def fig5(sweep: str) -> str:
    runs = [r for r in discover_runs(ROOT / sweep) if r.finished]
    lines = [
        "| method | trials | start (row 0) | final return rate | IQM [95% CI] | worst after "
        f"{FIG5_LATE} | max KL | dims | paper |",
        "|---|---:|---:|---:|---:|---:|---:|---:|---|",
    ]
    for method in FIG5_ORDER:
        mine = [r for r in runs if r.method == method]
        if not mine:
            continue
        numbers = [run_numbers(run, FIG5_RATE, FIG5_LATE) for run in mine]
        starts = [v for n in numbers for v in n.starts]
        finals = [n.final for n in numbers]
        worsts = [n.worst_late for n in numbers]
        kls = [n.max_kl for n in numbers]
        dims = [n.dims for n in numbers]
        finals_array = np.asarray(finals)
        low, high = stratified_bootstrap_ci(finals_array, iqm, **BOOTSTRAP)
        lines.append(
            f"| {method} | {len(mine)} | {_mean_std(starts)} | {_mean_std(finals)} "
            f"| {iqm(finals_array):.2f} [{low:.2f}, {high:.2f}] | {_mean_std(worsts)} "
            f"| {max(kls):.3g} | {_dims(dims)} | {FIG5_PAPER[method]} |"
        )
    return "\n".join(lines) + "\n"


# ------------------------------------------------------------------------------ improvement
def improvement(dir_a: str, dir_b: str, rate: str = "delivery_rate") -> str:
    def finals(folder: str, key: str, column: str):
        runs = [r for r in discover_runs(ROOT / folder) if r.finished]
        return np.array([r.final(key, column) for r in runs])

    lines = [
        f"| P(`{dir_a}` > `{dir_b}`) | runs | P(improvement) [95% CI] |",
        "|---|---:|---:|",
    ]
    for label, key, column in (
        ("final return", "final_eval_return", "eval_return"),
        (f"final {rate.replace('_', ' ')}", f"final_eval_{rate}", f"eval_{rate}"),
    ):
        a, b = finals(dir_a, key, column), finals(dir_b, key, column)
        p = probability_of_improvement(a, b)
        low, high = probability_of_improvement_ci(a, b, **BOOTSTRAP)
        lines.append(f"| {label} | {a.size} vs {b.size} | {p:.2f} [{low:.2f}, {high:.2f}] |")
    return "\n".join(lines) + "\n"


# ----------------------------------------------------------------------------------- scores
SCORES_ORDER = ("none", "pre_pca", "cmi", "pca", "rwpca", "ddpg")


def _spread(values: np.ndarray, digits: int) -> str:
    if values.size and values.std() < 0.5 * 10**-digits:
        return f"{values.mean():.{digits}f}"
    return f"{values.mean():.{digits}f} ± {values.std():.{digits}f}"


def scores(csv_path: str, *args: str) -> str:
    options = dict(a.split("=", 1) for a in args if "=" in a)
    rates = [a for a in args if "=" not in a]
    digits = int(options.get("return_digits", 0))
    dims_digits = int(options.get("dims_digits", 0))
    with open(ROOT / csv_path) as file:
        rows = list(csv.DictReader(file))
    header = ["method", "finished runs", "final return", "IQM final return [95% CI]"]
    header += [f"final {rate.replace('_', ' ')}" for rate in rates] + ["final dims"]
    lines = ["| " + " | ".join(header) + " |", "|---|" + "---:|" * (len(header) - 1)]
    methods = [m for m in SCORES_ORDER if any(r["method"] == m for r in rows)]
    methods += sorted({r["method"] for r in rows} - set(methods))
    for method in methods:
        mine = [r for r in rows if r["method"] == method]

        def column(name, mine=mine):
            return np.array([float(r[name]) for r in mine if r[name] not in ("", "nan")])

        returns = column("final_eval_return")
        low, high = stratified_bootstrap_ci(returns, iqm, **BOOTSTRAP)
        cells = [method, str(len(mine)), _spread(returns, digits)]
        cells.append(f"{iqm(returns):.{digits}f} [{low:.{digits}f}, {high:.{digits}f}]")
        cells += [_spread(column(f"final_eval_{rate}"), 2) for rate in rates]
        cells.append(_spread(column("dims"), dims_digits))
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


# -------------------------------------------------------------------------------- stability
STABILITY_LATE = 25


def stability(rows_tsv: str) -> str:
    lines = [
        f"| method | runs | final delivery | worst after {STABILITY_LATE} | IQM final return "
        "[95% CI] | max KL | final dims |",
        "|---|---:|---:|---:|---:|---:|---:|",
    ]
    for row in (ROOT / rows_tsv).read_text().splitlines():
        if not row.strip():
            continue
        label, folder = row.split("\t")
        runs = [r for r in discover_runs(ROOT / folder) if r.finished]
        numbers = [run_numbers(run, "eval_delivery_rate", STABILITY_LATE) for run in runs]
        finals = [n.final for n in numbers]
        worsts = [n.worst_late for n in numbers]
        returns = [n.final_return for n in numbers]
        kls = [n.max_kl for n in numbers]
        dims = [n.dims for n in numbers]
        returns = np.asarray(returns)
        low, high = stratified_bootstrap_ci(returns, iqm, **BOOTSTRAP)
        kl = float(np.nanmax(kls)) if np.isfinite(kls).any() else math.nan
        kl_cell = "-" if math.isnan(kl) else f"{kl:,.0f}" if kl >= 100 else f"{kl:.2g}"
        lines.append(
            f"| {label} | {len(runs)} | {_mean_std(finals)} | {_mean_std(worsts)} "
            f"| {iqm(returns):.0f} [{low:.0f}, {high:.0f}] "
            f"| {kl_cell} | {_spread(np.asarray(dims), 0)} |"
        )
    return "\n".join(lines) + "\n"


# ------------------------------------------------------------------------------------ include
def include(path: str) -> str:
    text = (ROOT / path).read_text()
    return text if text.endswith("\n") else text + "\n"


def first_table(path: str) -> str:
    lines, started = [], False
    for line in (ROOT / path).read_text().splitlines():
        if line.startswith("|"):
            started = True
            lines.append(line)
        elif started:
            break
    return "\n".join(lines) + "\n"


GENERATORS = {
    "make_train": make_train,
    "fig5": fig5,
    "improvement": improvement,
    "scores": scores,
    "stability": stability,
    "include": include,
    "first_table": first_table,
}


def render(text: str) -> str:
    def fill(match: re.Match) -> str:
        name, *args = match.group("spec").split()
        if name not in GENERATORS:
            raise SystemExit(f"README: unknown generator {name!r} (known: {sorted(GENERATORS)})")
        return match.group(1) + GENERATORS[name](*args) + match.group(4)

    return BLOCK.sub(fill, text)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--check", action="store_true", help="exit 1 if a block is stale")
    parser.add_argument("--readme", type=Path, default=README)
    args = parser.parse_args(argv)
    text = args.readme.read_text()
    filled = render(text)
    blocks = len(BLOCK.findall(text))
    if args.check:
        if filled != text:
            stale = [
                m.group("spec")
                for m, n in zip(BLOCK.finditer(text), BLOCK.finditer(filled), strict=True)
                if m.group("body") != n.group("body")
            ]
            print(f"{args.readme}: stale generated blocks: {', '.join(stale)}", file=sys.stderr)
            return 1
        print(f"{args.readme}: {blocks} generated blocks up to date")
        return 0
    args.readme.write_text(filled)
    print(f"{args.readme}: {blocks} generated blocks written")
    return 0


if __name__ == "__main__":
    sys.exit(main())
