"""Fill the generated tables of README.md and docs/ from the committed results, or check them.

    .venv/bin/python experiments/readme_tables.py          # rewrite the blocks
    .venv/bin/python experiments/readme_tables.py --check  # exit 1 if one is stale

A block is the text between ``<!-- generated: NAME ARGS -->`` and ``<!-- end generated -->``
in README.md or a page under docs/ (PAGES); NAME picks the generator below, ARGS are its
arguments (paths relative to the repository root):

- ``make_train METRICS_CSV [SEEDS_DIR]``: `make train`'s table from that run's metrics.csv
  (committed as docs/results/make_train/metrics.csv; `make make-train-results` reruns the runs
  and this script), with SEEDS_DIR (``SEEDS_DIR/seed=<k>/metrics.csv``, the same run for seeds
  0-4 in lockstep) a second row per quantity: the seeds' median [min, max]. Seed 0's noise-free
  evaluations after iteration MAKE_TRAIN_PREFIX are marked as bound to the machine that ran it.
- ``make_train_bands SEEDS_DIR``: the bands that `make test-slow` holds a fresh seed-0 run to
  after its first flip of n, derived from the committed seeds.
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

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from rwdr.report import (  # noqa: E402
    discover_runs,
    iqm,
    probability_of_improvement,
    probability_of_improvement_ci,
    stratified_bootstrap_ci,
)

README = ROOT / "README.md"


def pages() -> list[Path]:
    """README.md and every markdown page under docs/ that holds a generated block (the run
    folders' files are data, not pages)."""
    found = [README]
    for path in sorted((ROOT / "docs").rglob("*.md")):
        if "runs" not in path.relative_to(ROOT).parts and "<!-- generated: " in path.read_text():
            found.append(path)
    return found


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
WALL_TIME = "seconds"
# The noise-free evaluation's columns: a deterministic policy on 1000 episodes, which turns a
# controller difference in the 5th digit into one in the 3rd (docs/method.md, "Reproducibility
# across machines").
NOISE_FREE = ("eval_return", "eval_return_std", "eval_coin_rate", "eval_delivery_rate")
# What every CPU must reproduce of `make train`'s committed run (tests/test_readme.py): its
# rows up to the first iteration whose dims differ, which must come after MAKE_TRAIN_PREFIX,
# every numeric column but the wall time within PREFIX_RTOL, the noise-free evaluation's within
# PREFIX_EVAL_RTOL (returns) and PREFIX_EVAL_ATOL (rates).
MAKE_TRAIN_PREFIX = 3
PREFIX_RTOL, PREFIX_ATOL = 1e-4, 1e-9
PREFIX_EVAL_RTOL, PREFIX_EVAL_ATOL = 2e-2, 0.02
MACHINE_BOUND = "†"  # seed 0's noise-free evaluations after MAKE_TRAIN_PREFIX


def read_metrics(path) -> list[dict[str, str]]:
    with open(ROOT / path) as file:
        return list(csv.DictReader(file))


def seed_runs(seeds_dir) -> dict[int, list[dict[str, str]]]:
    """``SEEDS_DIR/seed=<k>/metrics.csv`` of the lockstep run, by seed."""
    runs = {int(d.name.split("=", 1)[1]): d for d in (ROOT / seeds_dir).glob("seed=*")}
    return {k: read_metrics(runs[k] / "metrics.csv") for k in sorted(runs)}


def _value(row: dict[str, str], key: str) -> float:
    return float(row[key]) if row.get(key) not in (None, "") else math.nan


def first_flip(rows, reference) -> int | None:
    """The first iteration at which ``rows`` keep another rwPCA dimension than ``reference``
    (None: none within the shorter of the two)."""
    for row, ref in zip(rows, reference, strict=False):
        if row["dims"] != ref["dims"]:
            return int(row["iteration"])
    return None


def prefix_mismatches(rows, reference, end: int | None) -> list[str]:
    """Each cell of the rows before iteration ``end`` (all, if None) that is not ``reference``'s
    within the prefix tolerances, as 'iteration column: value vs reference'."""
    found = []
    if len(rows) != len(reference):
        found.append(f"{len(rows)} rows against {len(reference)}")
    for row, ref in zip(rows, reference, strict=False):
        if end is not None and int(ref["iteration"]) >= end:
            break
        for key in ref:
            if key == WALL_TIME:
                continue
            a, b = row.get(key, ""), ref[key]
            if (a == "") != (b == ""):
                found.append(f"{ref['iteration']} {key}: {a!r} vs {b!r}")
                continue
            if a == "":
                continue
            x, y = float(a), float(b)
            if key in NOISE_FREE:
                rtol, atol = (0.0, PREFIX_EVAL_ATOL) if "rate" in key else (PREFIX_EVAL_RTOL, 0.0)
            else:
                rtol, atol = PREFIX_RTOL, PREFIX_ATOL
            if not math.isclose(x, y, rel_tol=rtol, abs_tol=atol):
                found.append(f"{ref['iteration']} {key}: {a} vs {b}")
    return found


@dataclass(frozen=True)
class Band:
    """A statistic of one run that a fresh seed 0 must land in on any CPU: the committed seeds'
    [min, max] widened on each side by ``relative`` x |their median| + ``absolute``, clipped to
    ``clip``."""

    label: str
    statistic: str  # a key of STATISTICS
    relative: float
    absolute: float
    digits: int
    clip: tuple[float, float] = (-math.inf, math.inf)

    def margin(self) -> str:
        if self.relative and self.absolute:
            return f"{self.relative:.0%} of the median + {self.absolute:g}"
        if self.relative:
            return f"{self.relative:.0%} of the median"
        return f"{self.absolute:.{self.digits}f}"


def _late(rows, key, first=10, last=20):
    values = [_value(r, key) for r in rows if first <= int(r["iteration"]) <= last]
    return float(np.nanmean(values))


STATISTICS = {
    "late_delivery": lambda rows: _late(rows, "eval_delivery_rate"),
    "late_train_return": lambda rows: _late(rows, "train_return"),
    "late_dims": lambda rows: _late(rows, "dims"),
}
# Margins stated in the units of the statistic, not in the seeds' range: five seeds' range
# understates the spread. When they were set (seeds run on an AMD EPYC), the seed 0 committed
# before, made on another CPU, had a mean train return over iterations 10-20 of -92 against the
# seeds' -84 to -77. Stochastic training returns average over the exploration noise of 25
# episodes an iteration: 20% of the level. One noise-free evaluation of a sharp policy swings
# between seeds (then at iteration 20 from 0.32 to 1.00, seed 1 falling from 1.00 at 15), so no
# single one is banded (a band from four of the seeds failed the fifth); the mean of the
# evaluations at 10, 15 and 20 gets 0.25, and all three bands held the other CPU's seed 0.
MAKE_TRAIN_BANDS = (
    Band(
        "noise-free delivery rate, mean of iterations 10, 15, 20",
        "late_delivery",
        0.0,
        0.25,
        2,
        (0.0, 1.0),
    ),
    Band("train return (stochastic), mean of iterations 10-20", "late_train_return", 0.20, 0.0, 0),
    Band("dims, mean of iterations 10-20", "late_dims", 0.15, 0.0, 0),
)


def band_limits(band: Band, values) -> tuple[float, float]:
    values = np.asarray(values, dtype=float)
    margin = band.relative * abs(float(np.median(values))) + band.absolute
    return (
        max(float(values.min()) - margin, band.clip[0]),
        min(float(values.max()) + margin, band.clip[1]),
    )


def make_train_band_limits(seeds_dir) -> dict[str, tuple[float, float, list[float]]]:
    """Per band's statistic: (low, high, the committed seeds' values)."""
    runs = seed_runs(seeds_dir)
    out = {}
    for band in MAKE_TRAIN_BANDS:
        values = [STATISTICS[band.statistic](rows) for rows in runs.values()]
        out[band.statistic] = (*band_limits(band, values), values)
    return out


def _spread_cell(values, fmt: str) -> str:
    values = [v for v in values if math.isfinite(v)]
    if not values:
        return ""
    median = fmt.format(float(np.median(values)))
    return f"{median} [{fmt.format(min(values))}, {fmt.format(max(values))}]"


def make_train(metrics_csv: str, seeds_dir: str | None = None) -> str:
    """Seed 0's row per quantity, and with ``seeds_dir`` the median [min, max] of the seeds'."""
    rows = {r["iteration"]: r for r in read_metrics(metrics_csv)}
    seeds = (
        [{r["iteration"]: r for r in run} for run in seed_runs(seeds_dir).values()]
        if (seeds_dir)
        else []
    )
    lines = ["| iteration | " + " | ".join(MAKE_TRAIN_SHOWN) + " |"]
    lines.append("|---|" + "---:|" * len(MAKE_TRAIN_SHOWN))
    for label, key, fmt in MAKE_TRAIN_ROWS:
        cells = []
        for i in MAKE_TRAIN_SHOWN:
            cell = fmt.format(float(rows[i][key])) if rows[i][key] else ""
            if cell and seeds and key in NOISE_FREE and int(i) > MAKE_TRAIN_PREFIX:
                cell += MACHINE_BOUND
            cells.append(cell)
        name = f"{label}, seed 0" if seeds else label
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
        if seeds:
            spread = [
                _spread_cell([_value(s[i], key) for s in seeds], fmt) for i in MAKE_TRAIN_SHOWN
            ]
            lines.append(
                f"| median [min, max], seeds 0-{len(seeds) - 1} | " + " | ".join(spread) + " |"
            )
    return "\n".join(lines) + "\n"


def make_train_bands(seeds_dir: str) -> str:
    """The bands that the slow test holds a fresh seed 0 to after its first flip of n."""
    limits = make_train_band_limits(seeds_dir)
    runs = len(seed_runs(seeds_dir))
    lines = [
        f"| statistic | seeds 0-{runs - 1} | widened on each side by | band |",
        "|---|---:|---:|---:|",
    ]
    for band in MAKE_TRAIN_BANDS:
        low, high, values = limits[band.statistic]
        fmt = f"{{:.{band.digits}f}}"
        lines.append(
            f"| {band.label} | {', '.join(fmt.format(v) for v in values)} "
            f"| {band.margin()} | [{fmt.format(low)}, {fmt.format(high)}] |"
        )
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
    "make_train_bands": make_train_bands,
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
            raise SystemExit(f"unknown generator {name!r} (known: {sorted(GENERATORS)})")
        return match.group(1) + GENERATORS[name](*args) + match.group(4)

    return BLOCK.sub(fill, text)


def check_or_write(page: Path, check: bool) -> int:
    text = page.read_text()
    filled = render(text)
    blocks = len(BLOCK.findall(text))
    name = page.relative_to(ROOT) if page.is_relative_to(ROOT) else page
    if check:
        if filled != text:
            stale = [
                m.group("spec")
                for m, n in zip(BLOCK.finditer(text), BLOCK.finditer(filled), strict=True)
                if m.group("body") != n.group("body")
            ]
            print(f"{name}: stale generated blocks: {', '.join(stale)}", file=sys.stderr)
            return 1
        print(f"{name}: {blocks} generated blocks up to date")
        return 0
    page.write_text(filled)
    print(f"{name}: {blocks} generated blocks written")
    return 0


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--check", action="store_true", help="exit 1 if a block is stale")
    parser.add_argument(
        "--readme", type=Path, action="append", help="this page only (default: PAGES)"
    )
    args = parser.parse_args(argv)
    status = 0
    for page in args.readme or pages():
        status = check_or_write(page, args.check) or status
    return status


if __name__ == "__main__":
    sys.exit(main())
