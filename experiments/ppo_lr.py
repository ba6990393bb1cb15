"""PPO's one stated sweep: the Adam step size on pixelworld (issue 25, item 3).

Everything else is conf/baseline/ppo.yaml (Schulman et al. 2017's MuJoCo setting, as TorchRL's
sota-implementations/ppo builds it): one job per step size, seed 0, ITERATIONS iterations of
Fig. 4's batches (25 episodes x 1000 steps), the 1000-episode noise-free evaluation every 5
iterations and at the last, one job at a time (one core):

    nice -n 5 .venv/bin/python experiments/ppo_lr.py run [ITERATIONS]   # runs/lr_<lr>/ (50)
    .venv/bin/python experiments/ppo_lr.py report                        # table.md, curves.png

``run`` is the multirun ``python -m rwdr.train -m +method=ppo 'baseline.lr=...' ...`` into
docs/results/ppo_lr/runs/ (finished runs are skipped, interrupted ones resume from their
checkpoints; checkpoints and TensorBoard logs stay out of git). ``run 50`` makes the committed
runs from scratch. A run that ``run 20`` finished is not continued by ``run 50`` (skip_finished
refuses a finished run of other ``iterations``); the committed ones were continued with
``python -m rwdr.train task=pixelworld +method=ppo baseline.lr=LR seed=0 iterations=50
eval.every=5 resume=true hydra.run.dir=RUN_DIR``, which gives the uninterrupted run's rows.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

from results_files import number, read_rows, write_table_and_figure

ROOT = Path(__file__).resolve().parents[1]
OUT = ROOT / "docs/results/ppo_lr"
LEARNING_RATES = ("1e-4", "3e-4", "1e-3")  # TorchRL's and Schulman et al.'s 3e-4, and x/3, x3
SEED = 0
START_RETURN = -637.0  # REPS's zero-mean start controller, Fig. 4 (docs/results/fig4_lockstep)


def run(iterations: int) -> int:
    command = [
        sys.executable, "-m", "rwdr.train", "-m", "hydra/launcher=parallel",
        "hydra.launcher.n_jobs=1", "task=pixelworld", "+method=ppo",
        f"baseline.lr={','.join(LEARNING_RATES)}", f"seed={SEED}", f"iterations={iterations}",
        "eval.every=5", "skip_finished=true", "resume=true", "log.progress=false",
        f"hydra.sweep.dir={OUT / 'runs'}", "hydra.sweep.subdir=lr_${baseline.lr}",
    ]  # fmt: skip
    return subprocess.call(command, cwd=ROOT)


def report() -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    lines = [
        f"Seed {SEED}; noise-free return of the 1000-episode evaluations (the zero-mean REPS "
        f"start: {START_RETURN:.0f}).",
        "",
        "| lr | iterations | eval return by iteration | final eval return | final delivery "
        "| final coin | best eval return | train return, last 5 iterations | action std | "
        "clip fraction | approx. KL | max approx. KL (iteration) | s an iteration |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.6))
    for folder in sorted((OUT / "runs").glob("lr_*"), key=lambda p: float(p.name[3:])):
        rows = [r for r in read_rows(folder / "metrics.csv") if int(r["iteration"]) >= 0]
        if not rows:
            continue
        evals = [(int(r["iteration"]), number(r["eval_return"])) for r in rows if r["eval_return"]]
        trained = [r for r in rows if int(r["iteration"]) >= 1]
        last = trained[-1]
        final_eval = [r for r in rows if r["eval_return"]][-1]
        late = [number(r["train_return"]) for r in trained[-5:]]
        finished = (folder / "summary.json").exists()
        peak = max(trained, key=lambda r: number(r["kl_approx"]))
        lines.append(
            f"| {folder.name[3:]} | {last['iteration']}{'' if finished else ' (running)'} "
            f"| {', '.join(f'{i}: {v:.0f}' for i, v in evals)} "
            f"| {number(final_eval['eval_return']):.0f} "
            f"| {number(final_eval['eval_delivery_rate']):.3f} "
            f"| {number(final_eval['eval_coin_rate']):.3f} "
            f"| {max(v for _, v in evals):.0f} | {sum(late) / len(late):.0f} "
            f"| {number(last['action_std']):.3f} | {number(last['clip_fraction']):.3f} "
            f"| {number(last['kl_approx']):.4f} "
            f"| {number(peak['kl_approx']):.3g} ({peak['iteration']}) "
            f"| {sum(number(r['seconds']) for r in trained) / len(trained):.0f} |"
        )
        label = f"lr {folder.name[3:]}"
        axes[0].plot(*zip(*evals, strict=True), marker="o", label=label)
        axes[1].plot(
            [int(r["iteration"]) for r in trained], [number(r["train_return"]) for r in trained],
            label=label,
        )  # fmt: skip
    for ax, what in zip(axes, ("eval return (noise-free, 1000 ep.)", "train return"), strict=True):
        ax.axhline(START_RETURN, color="gray", ls=":", lw=1)
        ax.set(xlabel="iteration", ylabel=what)
    axes[0].legend(fontsize=8)
    write_table_and_figure(OUT, lines, fig)


if __name__ == "__main__":
    if sys.argv[1] == "run":
        sys.exit(run(int(sys.argv[2]) if len(sys.argv) > 2 else 50))
    report()
