"""How far pixelworld's 20 seeds tell the dimension rules apart (docs/method.md, "Dimension
rules", session 10): for each rule's runs at 50 iterations, the mean final noise-free delivery
with a 95% bootstrap interval over seeds, and its difference from a reference rule paired by
seed (10,000 resamples, fixed generator).

    .venv/bin/python experiments/dims_rules_ci.py --out docs/results/dims_rules/pixelworld_ci.md
"""

from __future__ import annotations

import argparse
import csv
import sys
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
from dims_rules_table import pixelworld_trials, seed_of  # noqa: E402

RUNS = Path("docs/results/dims_rules/runs")  # from the repository's root, as the tables
REFERENCE = "union@0.95"
RESAMPLES = 10_000
ITERATION = "50"


def final_deliveries(trials: list[Path]) -> dict[int, float]:
    """{seed: the noise-free delivery rate at ITERATION} of the ``trials`` that reached it."""
    finals = {}
    for trial in trials:
        with open(trial / "metrics.csv") as file:
            rows = [row for row in csv.DictReader(file) if row["eval_delivery_rate"]]
        if rows and rows[-1]["iteration"] == ITERATION:
            finals[seed_of(trial)] = float(rows[-1]["eval_delivery_rate"])
    return finals


def interval(values: np.ndarray, draws: np.ndarray, sign: str = "") -> str:
    means = values[draws].mean(1)
    low, high = np.quantile(means, [0.025, 0.975])
    return f"{values.mean():{sign}.3f} [{low:{sign}.3f}, {high:{sign}.3f}]"


def table() -> str:
    # the threshold rule is the Fig. 4 run (same seeds and protocol, not rerun)
    rules = pixelworld_trials(RUNS, "threshold")
    reference = final_deliveries(rules[REFERENCE])
    generator = np.random.default_rng(0)
    lines = [
        f"Final noise-free delivery at iteration {ITERATION} on pixelworld, mean [95% bootstrap "
        f"interval over seeds], and the difference from `{REFERENCE}` paired by seed "
        f"({RESAMPLES:,} resamples; rules with all 20 seeds of the reference; made by "
        "`experiments/dims_rules_ci.py`).",
        "",
        f"| rule | seeds | final delivery | minus `{REFERENCE}` |",
        "|---|---:|---|---|",
    ]
    for rule, trials in rules.items():
        finals = final_deliveries(trials)
        seeds = sorted(set(finals) & set(reference))
        if len(seeds) < len(reference):
            continue
        values = np.array([finals[s] for s in seeds])
        differences = values - np.array([reference[s] for s in seeds])
        draws = generator.integers(0, len(seeds), (RESAMPLES, len(seeds)))
        paired = "-" if rule == REFERENCE else interval(differences, draws, "+")
        lines.append(f"| {rule} | {len(seeds)} | {interval(values, draws)} | {paired} |")
    return "\n".join(lines) + "\n"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=None)
    args = parser.parse_args()
    text = table()
    if args.out is None:
        print(text, end="")
    else:
        args.out.write_text(text)


if __name__ == "__main__":
    main()
