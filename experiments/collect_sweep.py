"""Copy what a sweep's report needs out of the checkout that ran it, for committing here.

    python experiments/collect_sweep.py SRC_CHECKOUT SWEEP RESULTS

SWEEP (e.g. docs/results/fig4_lockstep/runs) and RESULTS (e.g. docs/results/fig4_lockstep)
are paths relative to both checkouts. From every run or trial folder under SRC_CHECKOUT/SWEEP
it copies metrics.csv, summary.json and error.txt, and every .hydra/*.yaml under SWEEP (not the
checkpoints, the TensorBoard logs or the metrics backups of a resume), plus multirun.yaml; and every
file of SRC_CHECKOUT/RESULTS. Existing copies are replaced; nothing else is deleted.
"""

from __future__ import annotations

import shutil
import sys
from pathlib import Path

RUN_FILES = ("metrics.csv", "summary.json", "error.txt")


def collect(source: Path, sweep: str, results: str, target: Path) -> int:
    copied = 0

    def copy(path: Path) -> None:
        nonlocal copied
        destination = target / path.relative_to(source)
        destination.parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(path, destination)
        copied += 1

    root = source / sweep
    if not root.is_dir():
        sys.exit(f"{root}: no such sweep folder")
    for metrics in sorted(root.rglob("metrics.csv")):
        for name in RUN_FILES:
            if (metrics.parent / name).is_file():
                copy(metrics.parent / name)
    for config in sorted(root.rglob(".hydra/*.yaml")):  # a job's, above its trials' folders
        copy(config)
    for multirun in root.glob("multirun.yaml"):
        copy(multirun)
    for path in sorted((source / results).glob("*")):
        if path.is_file():
            copy(path)
    return copied


if __name__ == "__main__":
    src, sweep_dir, results_dir = Path(sys.argv[1]), sys.argv[2], sys.argv[3]
    n = collect(src.resolve(), sweep_dir, results_dir, Path.cwd())
    print(f"copied {n} files from {src}")
