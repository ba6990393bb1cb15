"""The README's `make train` table, from that run's metrics.csv.

make train ARGS="hydra.run.dir=outputs/make_train"
.venv/bin/python docs/results/commands/make_train_table.py outputs/make_train
"""

import csv
import sys
from pathlib import Path

SHOWN = ("0", "1", "5", "10", "15", "20")
ROWS = (
    ("train return (stochastic)", "train_return", "{:.0f}"),
    ("eval return (noise-free)", "eval_return", "{:.0f}"),
    ("eval delivery rate", "eval_delivery_rate", "{:.2f}"),
    ("dims (rwPCA, 0.99 explained variance)", "dims", "{:.0f}"),
    ("controller KL (bound 1)", "kl", "{:.3f}"),
)

rows = {r["iteration"]: r for r in csv.DictReader(open(Path(sys.argv[1]) / "metrics.csv"))}
print("| iteration | " + " | ".join(SHOWN) + " |")
print("|---|" + "---:|" * len(SHOWN))
for label, key, fmt in ROWS:
    cells = [fmt.format(float(rows[i][key])) if rows[i][key] else "" for i in SHOWN]
    print(f"| {label} | " + " | ".join(cells) + " |")
