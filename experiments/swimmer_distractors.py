"""Swimmer-v5 with distractors over 10 seeds: why rwPCA's rules fall below `none` there
(docs/method.md, "Dimension rules", session 11).

    .venv/bin/python experiments/swimmer_distractors.py run [--methods M ...]  # resumable
    .venv/bin/python experiments/swimmer_distractors.py report   # table.md from the runs

The Gymnasium benchmark's protocol (experiments/gym_benchmark.yaml: 10 episodes an iteration,
50 iterations, 10 noise-free evaluation episodes every 5, 60 distractor features) on seeds 0-9
in two lockstep blocks, for `none`, rwPCA's default (`threshold`) and `union@0.95`, with the
default random-walk distractors, and `none` and `threshold` with white-noise ones (seeds 0-4);
session 12's two rules with walks on seeds 0-4.
Runs go to outputs/swimmer_distractors/<kind>/<method>/seeds=<a>-<b>/; each finished trial's
metrics, summary and kept axes (experiments/kept_axes.py, read from its final checkpoint, which
is not committed) are copied to docs/results/gym_distractors_union/swimmer/runs/.
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import yaml

from rwdr.report.metrics import iqm, probability_of_improvement

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
sys.path.insert(0, str(HERE))
from kept_axes import kept_axes  # noqa: E402

SPEC = yaml.safe_load((HERE / "gym_benchmark.yaml").read_text())
SWEEP = ROOT / "outputs" / "swimmer_distractors"
OUT = ROOT / "docs" / "results" / "gym_distractors_union" / "swimmer"
RUNS = OUT / "runs"
METHODS = {
    "none": ["+method=none"],
    "threshold": ["+method=rwpca"],
    "union": ["+method=rwpca", "reducer.dims_rule=union", "reducer.controller_share=0.95"],
    # session 12: the threshold plus what the actions move (reducer.response_significance),
    # and union_refit carrying little of the old controller and the episode-clustered refit
    "threshold+r1e-6": ["+method=rwpca", "reducer.response_significance=1e-6"],
    "union_refit@0.1:1.0:p1e-6:episode": [
        "+method=rwpca",
        "reducer.dims_rule=union_refit",
        "reducer.controller_share=0.1",
        "reducer.refit_share=1.0",
        "reducer.refit_significance=1e-6",
        "reducer.refit_significance_unit=episode",
    ],
}
# seeds 0-4 only
SESSION_12 = ("threshold+r1e-6", "union_refit@0.1:1.0:p1e-6:episode")
# (kind, method, first seed) of each block of 5 trials
BLOCKS = [
    *(
        ("random_walk", method, first)
        for method in METHODS
        for first in ((0,) if method in SESSION_12 else (5, 0))
    ),
    *(("white_noise", method, 0) for method in ("threshold", "none")),
]
BACKWARD = -5.0  # a final noise-free return below this: the learned gait swims backwards


def block_folder(kind: str, method: str, first: int) -> Path:
    return SWEEP / kind / method / f"seeds={first}-{first + 4}"


def run_block(kind: str, method: str, first: int) -> int:
    command = [
        sys.executable, "-m", "rwdr.train", "task=gym", "task.id=Swimmer-v5",
        *METHODS[method],
        f"task.episodes={SPEC['episodes']}", f"iterations={SPEC['iterations']}",
        f"eval.episodes={SPEC['eval_episodes']}", f"eval.every={SPEC['eval_every']}",
        *SPEC["settings"]["distractors"], f"task.distractors.kind={kind}",
        f"seed={first}", "trials=5", "threads=1", "skip_finished=true", "resume=true",
        "log.progress=false", "log.tensorboard=false",
        f"hydra.run.dir='{block_folder(kind, method, first)}'",
    ]  # fmt: skip
    return subprocess.run(command, cwd=ROOT).returncode


def copy_finished() -> None:
    for kind, method, first in BLOCKS:
        for summary in sorted(block_folder(kind, method, first).glob("seed=*/summary.json")):
            trial = summary.parent
            target = RUNS / kind / method / trial.name
            target.mkdir(parents=True, exist_ok=True)
            for name in ("metrics.csv", "summary.json"):
                shutil.copy(trial / name, target / name)
            checkpoint = trial / "checkpoint.pt"
            if checkpoint.exists():
                row = kept_axes(checkpoint)
                row["run"] = str(row["run"].relative_to(ROOT))
                (target / "kept_axes.json").write_text(json.dumps(row, indent=1) + "\n")


def trials(kind: str, method: str) -> list[dict]:
    found = []
    for summary in sorted(
        (RUNS / kind / method).glob("seed=*/summary.json"), key=lambda p: int(p.parent.name[5:])
    ):
        trial = json.loads(summary.read_text())
        kept = summary.parent / "kept_axes.json"
        trial["kept"] = json.loads(kept.read_text()) if kept.exists() else None
        trial["seed"] = int(summary.parent.name[5:])
        found.append(trial)
    return found


def report() -> str:
    lines = [
        "Swimmer-v5 with 60 distractor features, the Gymnasium benchmark's budget (50 iterations "
        "of 10 episodes). Final: the last noise-free evaluation (10 episodes). Backward: trials "
        f"ending below {BACKWARD:g} (the gait swims the wrong way). Real axes kept: the mean over "
        "the 8 real inputs of the squared norm each keeps in the reducer's final subspace (1 "
        "kept whole; experiments/kept_axes.py). Generated by `.venv/bin/python "
        "experiments/swimmer_distractors.py report`.",
        "",
        "| distractors | method | trials | final return by seed | IQM | P(> none) | backward | "
        "final dims | real axes kept (mean; by seed) |",
        "|---|---|---:|---|---:|---:|---:|---:|---|",
    ]
    for kind in ("random_walk", "white_noise"):
        reference = np.array([t["final_eval_return"] for t in trials(kind, "none")])
        for method in METHODS:
            found = trials(kind, method)
            if not found:
                continue
            scores = np.array([t["final_eval_return"] for t in found])
            compared = method != "none" and reference.size
            versus = f"{probability_of_improvement(scores, reference):.2f}" if compared else "-"
            kept = [t["kept"]["real_mean"] for t in found if t["kept"] and t["kept"]["reducer"]]
            kept_cell = (
                f"{np.mean(kept):.2f}; " + " ".join(f"{k:.2f}" for k in kept) if kept else "-"
            )
            by_seed = " ".join(f"{s:.1f}" for s in scores)
            lines.append(
                f"| {kind} | {method} | {len(found)} | {by_seed} | {iqm(scores):.1f} | {versus} | "
                f"{int((scores < BACKWARD).sum())} | "
                f"{np.mean([t['dims'] for t in found]):.1f} | {kept_cell} |"
            )
    return "\n".join(lines) + "\n"


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("command", choices=["run", "report"])
    parser.add_argument("--methods", nargs="+", choices=list(METHODS), default=list(METHODS))
    args = parser.parse_args()
    status = 0
    if args.command == "run":
        for block in (b for b in BLOCKS if b[1] in args.methods):
            status = run_block(*block) or status
            copy_finished()
    copy_finished()
    (OUT / "table.md").write_text(report())
    print((OUT / "table.md").read_text())
    return status


if __name__ == "__main__":
    raise SystemExit(main())
