"""rwPCA with the controller dimension rules (``reducer.dims_rule=union``, with and without
``reducer.full_until_controller``) on the Gymnasium benchmark's distractor setting, against the
benchmark's own none / rwpca (threshold) runs of that setting.

    .venv/bin/python experiments/gym_distractors_union.py run [--rule R] [--envs E ...]  # resumable
    .venv/bin/python experiments/gym_distractors_union.py report   # table.md from the runs

The protocol is experiments/gym_benchmark.yaml's (10 episodes an iteration, 50 iterations, 10
noise-free evaluation episodes every 5, seeds 0-4 in lockstep, 60 distractor features of the
default kind), with the overrides of ``RULES[R]``. Runs land in
docs/results/gym_distractors_union/runs/<rule>/<env>/seed=<k>/; the table compares their final
noise-free returns with docs/results/gym_benchmark/distractors/<env>/final_scores.csv
(docs/method.md, "Dimension rules").
"""

from __future__ import annotations

import argparse
import csv
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import yaml

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
sys.path.insert(0, str(HERE))
from gym_benchmark import read_final_scores  # noqa: E402

SPEC = yaml.safe_load((HERE / "gym_benchmark.yaml").read_text())
OUT = ROOT / "docs" / "results" / "gym_distractors_union"
RUNS = OUT / "runs"
BENCHMARK = ROOT / "docs" / "results" / "gym_benchmark" / "distractors"
BENCHMARK_RUNS = ROOT / "docs" / "results" / "gym_benchmark" / "runs" / "distractors"
AFTER = 10  # the fall is measured on the batches after this iteration
UNION = ["reducer=rwpca", "reducer.dims_rule=union", "reducer.controller_share=0.95"]
# session 10's rules: the old controller to 0.95, the refit in its significant directions, n
# never below the fewest leading components carrying 0.5 of both, and the refit's gates
SPLIT = [
    "reducer=rwpca",
    "reducer.dims_rule=union_refit",
    "reducer.controller_share=0.95",
    "reducer.refit_significance=1e-6",
]
FLOOR = ["reducer.leading_share=0.5"]
GATE, EARLY = "reducer.refit_gate=true", "reducer.refit_while_below=0.8"
AT_MOST = "reducer.refit_reads_at_most=10"  # session 11: a wild refit opens neither gate
RULES = {  # name -> overrides; the table's columns in this order
    "union": UNION,
    "union+full": [*UNION, "reducer.full_until_controller=true"],
    # the controller carried in full (share 1: at most a added directions), with and without
    # the new refit's directions (docs/method.md, "Dimension rules")
    "union@1.0": ["reducer=rwpca", "reducer.dims_rule=union", "reducer.controller_share=1.0"],
    "union_refit@1.0": [
        "reducer=rwpca",
        "reducer.dims_rule=union_refit",
        "reducer.controller_share=1.0",
    ],
    # the old controller in full, the new refit's directions to 0.95 of what it reads
    "union_refit@1.0:0.95": [
        "reducer=rwpca",
        "reducer.dims_rule=union_refit",
        "reducer.controller_share=1.0",
        "reducer.refit_share=0.95",
    ],
    # the old controller in full, the new refit in its significant directions only
    "union_refit@1.0:p1e-6": [
        "reducer=rwpca",
        "reducer.dims_rule=union_refit",
        "reducer.controller_share=1.0",
        "reducer.refit_significance=1e-6",
    ],
    # the old controller to 0.95 first, then the new refit's significant directions in full
    "union_refit@0.95:1.0:p1e-6": [
        "reducer=rwpca",
        "reducer.dims_rule=union_refit",
        "reducer.controller_share=0.95",
        "reducer.refit_share=1.0",
        "reducer.refit_significance=1e-6",
    ],
    # union@0.95, with n never below the fewest leading components that carry 0.5 of what the
    # old controller and the new refit (significant directions only) read; the refit adds
    # no directions itself (refit_share 0)
    "union_refit@0.95:0:p1e-6:f0.5": [*SPLIT, "reducer.refit_share=0", *FLOOR],
    # the same floor on union_refit@0.95:1.0:p1e-6 (the refit's directions added too)
    "union_refit@0.95:1.0:p1e-6:f0.5": [*SPLIT, "reducer.refit_share=1.0", *FLOOR],
    # the refit's directions only at refits where the threshold's n carry < 0.5 of it
    "union_refit@0.95:1.0:p1e-6:f0.5:gate": [*SPLIT, "reducer.refit_share=1.0", *FLOOR, GATE],
    # the refit's directions only while the old controller's whitened means vary less than
    # 0.8 of the refit's (the K = 0 start and the refits after it), with the floor
    "union_refit@0.95:1.0:p1e-6:f0.5:w0.8": [*SPLIT, "reducer.refit_share=1.0", *FLOOR, EARLY],
    # both gates: the refit's directions early on, and where the threshold's n cut it
    "union_refit@0.95:1.0:p1e-6:f0.5:gate:w0.8": [
        *SPLIT,
        "reducer.refit_share=1.0",
        *FLOOR,
        GATE,
        EARLY,
    ],
    "union_refit@0.95:1.0:p1e-6:f0.5:gate:w0.8:m10": [
        *SPLIT,
        "reducer.refit_share=1.0",
        *FLOOR,
        GATE,
        EARLY,
        AT_MOST,
    ],
}


def run(rule: str, envs: list[str]) -> int:
    status = 0
    for env in envs:
        print(f"{rule} on {env} with distractors", flush=True)
        command = [
            sys.executable,
            "-m",
            "rwdr.train",
            "task=gym",
            f"task.id={env}",
            *RULES[rule],
            f"task.episodes={SPEC['episodes']}",
            f"iterations={SPEC['iterations']}",
            f"eval.episodes={SPEC['eval_episodes']}",
            f"eval.every={SPEC['eval_every']}",
            "seed=0",
            f"trials={SPEC['seeds']}",
            *SPEC["settings"]["distractors"],
            "threads=1",
            "skip_finished=true",
            "resume=true",
            "log.progress=false",
            "log.tensorboard=false",
            f"hydra.run.dir={RUNS / rule / env}",
        ]
        status = subprocess.run(command, cwd=ROOT).returncode or status
    return status


def rule_scores(rule: str, env: str) -> dict[int, float]:
    scores = {}
    for summary in sorted((RUNS / rule / env).glob("seed=*/summary.json")):
        data = json.loads(summary.read_text())
        scores[int(summary.parent.name.split("=")[1])] = float(data["final_eval_return"])
    return scores


def worst_fall(folders: list[Path]) -> float:
    """The largest fall of a batch's training return after iteration ``AFTER`` below the best
    batch before it, as a fraction of the run's gain (its best batch over its first; 1: a fall
    as large as all it gained), the worst of the trials in ``folders``."""
    falls = []
    for folder in folders:
        with open(folder / "metrics.csv") as f:
            train = [float(r["train_return"]) for r in csv.DictReader(f) if r["iteration"] != "0"]
        gain = max(train) - train[0]
        if gain > 0:
            falls += [(max(train[:i]) - train[i]) / gain for i in range(AFTER, len(train))]
    return max(falls, default=float("nan"))


def trial_folders(method: str, env: str) -> list[Path]:
    """The finished trials of a benchmark method (none, rwpca) or of one of ``RULES``."""
    root = RUNS / method / env if method in RULES else BENCHMARK_RUNS / env / method / "seeds=0-4"
    return sorted(summary.parent for summary in root.glob("seed=*/summary.json"))


def report() -> str:
    from rwdr.report.metrics import iqm, probability_of_improvement

    rules = [rule for rule in RULES if (RUNS / rule).is_dir()]
    described = "; ".join(f"`rwpca ({rule})` is `{' '.join(RULES[rule][1:])}`" for rule in rules)
    lines = [
        "IQM of the final noise-free return over 5 seeds with distractors ("
        "task.distractors.dims=60), 50 iterations of 10 episodes. `none` and `rwpca (threshold)` "
        f"are the Gymnasium benchmark's runs (docs/results/gym_benchmark/); {described}. "
        "P(x > none): the probability that a seed of x beats a seed of none. Generated by "
        "`.venv/bin/python experiments/gym_distractors_union.py report`.",
        "",
        "| env | none | rwpca (threshold) | "
        + " | ".join(f"rwpca ({rule}) | P({rule} > none) | {rule} >= none?" for rule in rules)
        + " |",
        "|---|---|---|" + "---|---|---|" * len(rules),
    ]
    for env in SPEC["envs"]:
        benchmark = read_final_scores(BENCHMARK / env / "final_scores.csv")
        none = np.array(list(benchmark.get("none", {}).values()))
        threshold = np.array(list(benchmark.get("rwpca", {}).values()))
        cells = [env, f"{iqm(none):.4g}" if none.size else "-"]
        cells.append(f"{iqm(threshold):.4g}" if threshold.size else "-")
        for rule in rules:
            scores = np.array(list(rule_scores(rule, env).values()))
            if not (none.size and scores.size):
                cells += ["(runs missing)", "", ""]
                continue
            partial = " (partial)" if scores.size < SPEC["seeds"] else ""
            at_least = "yes" if iqm(scores) >= iqm(none) else "no"
            cells += [
                f"{iqm(scores):.4g}{partial}",
                f"{probability_of_improvement(scores, none):.2f}",
                at_least,
            ]
        lines.append("| " + " | ".join(cells) + " |")
    methods = {"none": "none", "rwpca (threshold)": "rwpca"} | {f"rwpca ({r})": r for r in rules}
    lines += [
        "",
        f"Worst fall: the largest fall of a training batch's return after iteration {AFTER} "
        "below the best batch before it, as a fraction of the run's gain (its best batch over "
        "its first; 1 = a fall as large as all it gained), worst of the 5 seeds. Batches are "
        "10 noisy episodes, so where a run gains little this is mostly noise.",
        "",
        "| env | " + " | ".join(methods) + " |",
        "|---|" + "---|" * len(methods),
    ]
    for env in SPEC["envs"]:
        falls = [worst_fall(trial_folders(method, env)) for method in methods.values()]
        lines.append(f"| {env} | " + " | ".join(f"{fall:.2f}" for fall in falls) + " |")
    text = "\n".join(lines) + "\n"
    (OUT / "table.md").write_text(text)
    return text


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("command", choices=["run", "report"])
    parser.add_argument("--rule", choices=list(RULES), default="union")
    parser.add_argument("--envs", nargs="+", choices=SPEC["envs"], default=SPEC["envs"])
    args = parser.parse_args()
    OUT.mkdir(parents=True, exist_ok=True)
    if args.command == "run":
        return run(args.rule, args.envs)
    print(report(), end="")
    return 0


if __name__ == "__main__":
    sys.exit(main())
