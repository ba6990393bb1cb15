"""Where tetherball_hard's learners stop, and whether a longer run or an entropy bound moves them
(issue 26, items 1 and 4: every Fig. 5 method ends at 0.72-0.77 returned, a linear controller
reaches 0.98).

    .venv/bin/python experiments/tetherball_long.py run CONDITION   # resumable
    .venv/bin/python experiments/tetherball_long.py report          # table.md, curves.png

Conditions (rwPCA, the preset's defaults otherwise; ``CONDITIONS`` below): ``long``, 3 trials
of 300 iterations; ``entropy_0.1`` and ``entropy_0.3``, 5 trials of Fig. 5's 100 iterations with
``policy.max_entropy_drop`` (MORE's entropy bound, nats per iteration; off by default);
``entropy_0.1_long``, ``entropy_0.1`` for 300 iterations; ``split_entropy_0.1`` and ``split``,
5 trials of 100 with ``policy.step_split=mean_first`` (the mean's own trust-region step), with
and without the 0.1 entropy bound. Runs
land in docs/results/tetherball_long/runs/<condition>/seed=<k>/; the report compares them with
Fig. 5's committed ``tetherball_hard`` rwpca runs of the same seeds (docs/results/fig5/), by
blocks of iterations: the noise-free return rate and mean return of the evaluations, the
training batches' return and hit rates, and log det Sigma of the controller.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
sys.path.insert(0, str(HERE))
from results_files import number, read_rows, write_table_and_figure  # noqa: E402

OUT = ROOT / "docs" / "results" / "tetherball_long"
RUNS = OUT / "runs"
FIG5 = ROOT / "docs" / "results" / "fig5" / "runs" / "tetherball_hard" / "rwpca"
BASE = ["task=tetherball_hard", "task.nthread=1", "+method=rwpca", "seed=0"]
CONDITIONS = {  # name -> (trials, iterations, extra overrides)
    "long": (3, 300, ["eval.every=25"]),
    "entropy_0.1": (5, 100, ["policy.max_entropy_drop=0.1", "eval.every=10"]),
    "entropy_0.3": (5, 100, ["policy.max_entropy_drop=0.3", "eval.every=10"]),
    "entropy_0.1_long": (5, 300, ["policy.max_entropy_drop=0.1", "eval.every=10"]),
    "split_entropy_0.1": (
        5,
        100,
        ["policy.max_entropy_drop=0.1", "policy.step_split=mean_first", "eval.every=10"],
    ),
    "split": (5, 100, ["policy.step_split=mean_first", "eval.every=10"]),
}
BLOCK = 25  # iterations per block of the table


def run(condition: str) -> int:
    trials, iterations, extra = CONDITIONS[condition]
    command = [
        sys.executable,
        "-m",
        "rwdr.train",
        *BASE,
        f"trials={trials}",
        f"iterations={iterations}",
        *extra,
        "resume=true",
        "skip_finished=true",
        "log.progress=false",
        f"hydra.run.dir={RUNS / condition}",
    ]
    return subprocess.run(command, cwd=ROOT).returncode


def trial_rows(folder: Path, seeds: int | None = None) -> dict[int, list[dict]]:
    rows = {}
    for metrics in sorted(folder.glob("seed=*/metrics.csv")):
        seed = int(metrics.parent.name.split("=")[1])
        if seeds is None or seed < seeds:
            rows[seed] = read_rows(metrics)
    return rows


def block_means(trials: dict[int, list[dict]], key: str, evaluations: bool) -> dict[str, float]:
    """Per block of ``BLOCK`` iterations, by its label (first "start", the start's row alone,
    where ``evaluations``), the mean over trials of each trial's mean of ``key`` in the block."""
    last = max((int(r["iteration"]) for rows in trials.values() for r in rows), default=0)
    edges = {"start": (0, 0)} if evaluations else {}
    edges |= {f"{b + 1}-{b + BLOCK}": (b + 1, b + BLOCK) for b in range(0, last, BLOCK)}
    means = {}
    for label, (low, high) in edges.items():
        per_trial = []
        for rows in trials.values():
            values = [number(r[key]) for r in rows if low <= int(r["iteration"]) <= high]
            values = [v for v in values if not np.isnan(v)]
            if values:
                per_trial.append(np.mean(values))
        means[label] = float(np.mean(per_trial)) if per_trial else float("nan")
    return means


def final_table(sets: dict[str, dict[int, list[dict]]]) -> list[str]:
    """Each condition at its last evaluation: the return rate (mean and per trial), the dims
    kept, and the trust region's median step and KL over the refits."""
    lines = [
        "**at the last evaluation**",
        "",
        "| condition | trials | iteration | return rate (mean) | per trial | dims | "
        "median step | median KL | max KL |",
        "|---|---:|---:|---:|---|---:|---:|---:|---:|",
    ]
    for name, trials in sets.items():
        finals, dims, steps, kls, last = [], [], [], [], []
        for rows in trials.values():
            evaluated = [r for r in rows if not np.isnan(number(r["eval_return_rate"]))]
            finals.append(number(evaluated[-1]["eval_return_rate"]))
            last.append(int(evaluated[-1]["iteration"]))
            dims.append(number(rows[-1]["dims"]))
            steps += [number(r.get("tr_step", "")) for r in rows]
            kls += [number(r.get("kl", "")) for r in rows]
        steps = [v for v in steps if not np.isnan(v)]
        kls = [v for v in kls if not np.isnan(v)]
        cells = [
            f"{min(last)}" if min(last) == max(last) else f"{min(last)}-{max(last)}",
            f"{np.mean(finals):.3f}",
            ", ".join(f"{v:.3g}" for v in finals),
            f"{np.mean(dims):.3g}",
            f"{np.median(steps):.3g}" if steps else "",
            f"{np.median(kls):.3g}" if kls else "",
            f"{np.max(kls):.3g}" if kls else "",
        ]
        lines.append(f"| {name} | {len(trials)} | " + " | ".join(cells) + " |")
    return [*lines, ""]


def report() -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    sets = {}
    for name in CONDITIONS:
        trials = trial_rows(RUNS / name) if (RUNS / name).is_dir() else {}
        if not trials:
            continue
        finished = all((RUNS / name / f"seed={k}" / "summary.json").is_file() for k in trials)
        if not finished:  # a run in progress is shown as far as every trial has got
            reached = min(int(rows[-1]["iteration"]) for rows in trials.values() if rows)
            name = f"{name} (partial: to iteration {reached})"
        sets[name] = trials
    widest = max((len(t) for t in sets.values()), default=0)
    sets = {"fig5 (default, 100 it.)": trial_rows(FIG5, seeds=max(widest, 1)), **sets}
    lines = [
        "tetherball_hard, rwPCA; per block of iterations, the mean over trials of each trial's "
        "block mean (evaluations: 200 noise-free turns each, at the start and every 10 or 25 "
        "iterations; training: the iteration's 50 turns with exploration). "
        "Generated by `.venv/bin/python experiments/tetherball_long.py report`.",
        "",
    ]
    lines += final_table(sets)
    columns = [
        ("eval_return_rate", True, "noise-free return rate"),
        ("eval_return", True, "noise-free mean return"),
        ("train_return_rate", False, "training return rate"),
        ("train_hit_rate", False, "training hit rate"),
        ("log_det_sigma", False, "log det Sigma"),
    ]
    fig, axes = plt.subplots(1, len(columns), figsize=(4 * len(columns), 3.2))
    for (key, evaluations, label), ax in zip(columns, axes, strict=True):
        means = {name: block_means(t, key, evaluations) for name, t in sets.items() if t}
        header = list(max(means.values(), key=len))
        for name, blocks in means.items():
            ax.plot(
                range(len(blocks)),
                list(blocks.values()),
                marker=".",
                label=f"{name} ({len(sets[name])} trials)",
            )
        ax.set_title(label, fontsize=9)
        ax.set_xticks(range(len(header)))
        ax.set_xticklabels(header, rotation=60, fontsize=6)
        lines += [f"**{label}**", "", "| condition | trials | " + " | ".join(header) + " |"]
        lines.append("|---|---:|" + "---:|" * len(header))
        for name, blocks in means.items():
            cells = [f"{blocks[b]:.3g}" if b in blocks else "" for b in header]
            lines.append(f"| {name} | {len(sets[name])} | " + " | ".join(cells) + " |")
        lines.append("")
    axes[0].legend(fontsize=6)
    write_table_and_figure(OUT, lines, fig)
    plt.close(fig)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("command", choices=["run", "report"])
    parser.add_argument("condition", nargs="?", choices=list(CONDITIONS))
    args = parser.parse_args()
    if args.command == "run":
        if args.condition is None:
            parser.error("run needs a condition")
        return run(args.condition)
    report()
    return 0


if __name__ == "__main__":
    sys.exit(main())
