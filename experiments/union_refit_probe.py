"""What union_refit's two sets of controller means look like refit by refit (docs/method.md,
"Dimension rules", session 10): one run of ``union_refit@0.95:1.0:p1e-6`` (or the overrides
given), printing one JSON line per refit with the threshold's n, the directions union added,
the whitened mean variance of the old controller (v_old), of the filtered complete-feature
refit (v_refit) and of their difference, the share of each that the n leading components
carry, and the fewest leading components that carry 0.5, 0.7 and 0.9 of each.

    .venv/bin/python experiments/union_refit_probe.py pixelworld 10 50 eval.every=5
    .venv/bin/python experiments/union_refit_probe.py InvertedPendulum-v5 0 50 task.episodes=10 \\
        eval.episodes=10 eval.every=5 task.distractors.dims=60
"""

from __future__ import annotations

import json
import sys

import rwdr
from rwdr.reducers import base
from rwdr.reducers.dims_rules import carried_shares, mean_spread, split_controller_means

RULE = [
    "reducer.dims_rule=union_refit",
    "reducer.controller_share=0.95",
    "reducer.refit_share=1.0",
    "reducer.refit_significance=1e-6",
]
SHARES = (0.5, 0.7, 0.9)
_union_directions = base._EigenReducer._union_directions


def recorded(self, rows, eigenvectors, n, controller_means, **options):
    extra = _union_directions(self, rows, eigenvectors, n, controller_means, **options)
    old, refit = split_controller_means(controller_means)
    record = {"n": n, "extra": extra.shape[1]}
    record.update(v_old=mean_spread(old), v_refit=mean_spread(refit))
    record["v_difference"] = mean_spread(refit - old)
    for name, means in (("old", old), ("refit", refit)):
        shares = carried_shares(rows, eigenvectors.to(rows), means.to(rows))
        record[f"carried_{name}"] = float(shares[n - 1])
        for share in SHARES:
            reached = (shares >= share).nonzero()
            record[f"n_{name}@{share}"] = int(reached[0]) + 1 if reached.numel() else len(shares)
    print(json.dumps(record), flush=True)
    return extra


def main(task: str, seed: int, iterations: int, *overrides: str) -> None:
    base._EigenReducer._union_directions = recorded
    result = rwdr.fit(
        task,
        reducer="rwpca",
        iterations=iterations,
        seed=seed,
        overrides=[*RULE, "threads=1", "log.progress=false", *overrides],
    )
    for row in result.metrics:
        if row.get("eval_return") is not None:
            print(json.dumps({"iteration": row["iteration"], "eval_return": row["eval_return"]}))


if __name__ == "__main__":
    main(sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), *sys.argv[4:])
