"""The trust-region sweeps' stability table: per condition and method, over the runs of a sweep root
<root>/<condition>/<method>/seed=<k>/metrics.csv.

    .venv/bin/python experiments/stability_table.py docs/results/pixelworld_trust_region/runs \
        [--rate eval_delivery_rate] [--late 25]

Columns: finished runs (with summary.json), the start's rate (row 0, where the runs have
one), the final rate, the mean
and the worst of the evaluations after iteration ``--late`` (a collapse shows in the worst),
the largest controller KL of any refit, refits where the trust region was infeasible, and the
final dims. Mean +- std over runs.
"""

import argparse
import csv
import math
from pathlib import Path

import numpy as np


def read(path: Path) -> tuple[dict | None, list[dict]]:
    """(row 0, the start's evaluation, or None where the run has none; the iterations' rows)."""
    with open(path) as file:
        rows = list(csv.DictReader(file))
    start = rows[0] if rows and rows[0]["iteration"] == "0" else None
    return start, [r for r in rows if r["iteration"] != "0"]


def number(value: str) -> float:
    return float(value) if value not in ("", None) else math.nan


def mean_std(values, digits=2) -> str:
    values = np.asarray([v for v in values if math.isfinite(v)], dtype=float)
    if not values.size:
        return "-"
    return f"{values.mean():.{digits}f} ± {values.std():.{digits}f}"


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("root", type=Path)
    parser.add_argument("--rate", default="eval_delivery_rate")
    parser.add_argument("--late", type=int, default=25)
    args = parser.parse_args()
    print(
        f"| condition | method | finished runs | start | final {args.rate} "
        f"| mean after {args.late} | worst after {args.late} "
        "| max controller KL | infeasible refits | final dims |"
    )
    print("|---|---|---:|---:|---:|---:|---:|---:|---:|---:|")
    for condition in sorted(p for p in args.root.iterdir() if p.is_dir()):
        for method in sorted(p for p in condition.iterdir() if p.is_dir()):
            runs = [
                read(seed / "metrics.csv")
                for seed in sorted(method.glob("seed=*"))
                if (seed / "summary.json").exists()
            ]
            if not runs:
                continue
            finals, means, worsts, kls, infeasible, dims = [], [], [], [], [], []
            starts = [number(start[args.rate]) for start, _ in runs if start is not None]
            for _, rows in runs:
                evaluated = [r for r in rows if r[args.rate] != ""]
                late = [number(r[args.rate]) for r in evaluated if int(r["iteration"]) > args.late]
                finals.append(number(evaluated[-1][args.rate]))
                means.append(float(np.mean(late)) if late else math.nan)
                worsts.append(min(late) if late else math.nan)
                kls.append(max((number(r["kl"]) for r in rows if r["kl"] != ""), default=math.nan))
                infeasible.append(sum(int(number(r.get("tr_infeasible") or "0")) for r in rows))
                dims.append(number(rows[-1]["dims"]))
            print(
                f"| {condition.name} | {method.name} | {len(runs)} | {mean_std(starts)} "
                f"| {mean_std(finals)} "
                f"| {mean_std(means)} | {mean_std(worsts)} | {max(kls):.3g} "
                f"| {sum(infeasible)} | {mean_std(dims, 0)} |"
            )


if __name__ == "__main__":
    main()
