"""Linear-Gaussian REPS on Gymnasium's continuous control, with and without distractors.

    python experiments/gym_benchmark.py run      # resumable: reruns what is unfinished
    python experiments/gym_benchmark.py run --deep   # PPO's runs instead (one job a seed)
    python experiments/gym_benchmark.py report   # tables and figure from the runs
    (make reproduce-gym does both)

The envs, methods, budget and references are in gym_benchmark.yaml beside this file. One Hydra
multirun a setting (clean, distractors): every env x method is a job of the seeds in lockstep
(``trials=``), jobs one per core (``hydra/launcher=parallel``), finished trials skipped and
interrupted ones resumed; ``run --deep`` runs the deep baselines (PPO) instead, one job per
seed, on the same env steps, with their own attempts ledger and timing_deep.json. Runs land in
docs/results/gym_benchmark/runs/<setting>/<env>/<method>/seeds=0-4/seed=<k>/ (a deep
baseline's in .../<method>/seed=<k>/); ``report`` writes
docs/results/gym_benchmark/: per setting and env rwdr.report's table.md, final_scores.csv and
figure, then table.md, table.tsv (the README's block) and
fig_gym.png over all of them, and timing.json from the attempts ledger (wall time summed over
attempts, marked partial while trials are missing).
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import yaml

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
sys.path.insert(0, str(HERE))
import sweep_attempts  # noqa: E402

SPEC = yaml.safe_load((HERE / "gym_benchmark.yaml").read_text())
OUT = ROOT / "docs" / "results" / "gym_benchmark"
RUNS = OUT / "runs"  # committed: metrics, summaries and configs (.gitignore drops the rest)
LEDGER = OUT / "attempts.json"


def sweep_command(setting: str, envs: list[str], deep: bool = False) -> list[str]:
    """The multirun of one setting: the REPS methods with their seeds in lockstep, or with
    ``deep`` the deep baselines, one job per seed (the same seeds, episodes and iterations)."""
    s = SPEC
    seeds = s["seeds"]
    methods = s["deep_methods"] if deep else s["methods"]
    trials = [f"seed=range(0,{seeds})", "trials=1"] if deep else ["seed=0", f"trials={seeds}"]
    return [
        sys.executable,
        "-m",
        "rwdr.train",
        "-m",
        "hydra/launcher=parallel",
        "task=gym",
        "task.id=" + ",".join(envs),
        "+method=" + ",".join(methods),
        f"task.episodes={s['episodes']}",
        f"iterations={s['iterations']}",
        f"eval.episodes={s['eval_episodes']}",
        f"eval.every={s['eval_every']}",
        *trials,
        *s["settings"][setting],
        "skip_finished=true",
        "resume=true",
        "log.progress=false",
        "log.tensorboard=false",
        f"hydra.sweep.dir={RUNS / setting}",
        'hydra.sweep.subdir="${task.id}/${rwdr_job_subdir:${method},${seed},${trials}}"',
    ]


def expected_trials(envs: list[str], deep: bool = False) -> int:
    methods = SPEC["deep_methods"] if deep else SPEC["methods"]
    return len(SPEC["settings"]) * len(envs) * len(methods) * SPEC["seeds"]


def finished_trials(deep: bool = False) -> int:
    # REPS trials: <setting>/<env>/<method>/seeds=a-b/seed=k; deep ones: .../<method>/seed=k
    if deep:
        return sum(
            len(list(RUNS.glob(f"*/*/{method}/seed=*/summary.json")))
            for method in SPEC["deep_methods"]
        )
    return len(list(RUNS.glob("*/*/*/seeds=*/seed=*/summary.json")))


def ledger(deep: bool) -> Path:
    """The attempts ledger: the deep baselines keep their own, so that the REPS benchmark's
    wall time stays its own."""
    return OUT / "attempts_deep.json" if deep else LEDGER


def run(envs: list[str], deep: bool = False) -> int:
    OUT.mkdir(parents=True, exist_ok=True)
    RUNS.mkdir(parents=True, exist_ok=True)
    sweep_attempts.start(ledger(deep), RUNS)
    status = 0
    for setting in SPEC["settings"]:
        print(f"gym benchmark: setting {setting}, {len(envs)} envs", flush=True)
        command = sweep_command(setting, envs, deep)
        status = subprocess.run(command, cwd=ROOT).returncode or status
    attempts = sweep_attempts._under_way(ledger(deep))
    attempts[-1]["end"] = sweep_attempts._now()
    attempts[-1]["exit_status"] = status
    sweep_attempts._save(ledger(deep), attempts)
    write_timing(envs, deep)
    return status


def deep_runs_exist() -> bool:
    return finished_trials(deep=True) > 0


def write_timing(envs: list[str], deep: bool = False) -> dict:
    path = ledger(deep)
    attempts = json.loads(path.read_text()) if path.exists() else []
    # an attempt still running (or killed with its session) counts to the runs' last write
    last = sweep_attempts._last_write(RUNS, sweep_attempts._now()) if RUNS.exists() else None
    seconds = [
        (a["end"] if a.get("end") is not None else max(last or a["start"], a["start"])) - a["start"]
        for a in attempts
    ]
    finished, expected = finished_trials(deep), expected_trials(envs, deep)
    timing = {
        "command": (
            "make reproduce-gym GYM_ARGS=--deep (experiments/gym_benchmark.py run --deep)"
            if deep
            else "make reproduce-gym (experiments/gym_benchmark.py run)"
        ),
        "commits": sorted({a["commit"] for a in attempts}),
        "seconds": round(sum(seconds), 1),
        "attempts": [round(x, 1) for x in seconds],
        "open_attempts": sum(a.get("end") is None for a in attempts),
        "finished_trials": finished,
        "expected_trials": expected,
        "partial": finished < expected,
    }
    (OUT / ("timing_deep.json" if deep else "timing.json")).write_text(
        json.dumps(timing, indent=2) + "\n"
    )
    return timing


# ------------------------------------------------------------------------------------ report
def read_final_scores(path: Path) -> dict[str, dict[int, float]]:
    """method -> seed -> final noise-free return."""
    scores: dict[str, dict[int, float]] = {}
    if not path.exists():
        return scores
    with open(path) as f:
        for row in csv.DictReader(f):
            if row["final_eval_return"]:
                scores.setdefault(row["method"], {})[int(row["seed"])] = float(
                    row["final_eval_return"]
                )
    return scores


def start_returns(folder: Path) -> list[float]:
    """Every finished REPS trial's start-controller evaluation (row 0 of metrics.csv; the deep
    baselines start from their own networks)."""
    values = []
    for summary in folder.glob("*/seeds=*/seed=*/summary.json"):
        with open(summary.parent / "metrics.csv") as f:
            first = next(csv.DictReader(f))
        if first["iteration"] == "0" and first["eval_return"]:
            values.append(float(first["eval_return"]))
    return values


def reward_threshold(env_id: str) -> float | None:
    import gymnasium as gym

    return gym.spec(env_id).reward_threshold


def report(envs: list[str]) -> None:
    from rwdr.report import build_report
    from rwdr.report.common import ReportError
    from rwdr.report.metrics import (
        iqm,
        probability_of_improvement,
        probability_of_improvement_ci,
        stratified_bootstrap_ci,
    )

    deep = deep_runs_exist()
    methods, rivals = report_methods(deep)
    rows, curves = [], {}
    for setting in SPEC["settings"]:
        for env in envs:
            folder, out = RUNS / setting / env, OUT / setting / env
            try:
                build_report(folder, out, expected_seeds=SPEC["seeds"], title=f"{env} ({setting})")
            except ReportError as error:
                print(f"{env} ({setting}): {error}", file=sys.stderr)
                continue
            scores = read_final_scores(out / "final_scores.csv")
            curves[(setting, env)] = out
            starts = start_returns(folder)
            row = {"setting": setting, "env": env, "start": np.mean(starts) if starts else math.nan}
            for method in methods:
                values = np.array(list(scores.get(method, {}).values()))
                row[method] = (
                    (iqm(values), stratified_bootstrap_ci(values), values.size)
                    if values.size
                    else None
                )
            for other in rivals:
                mine = np.array(list(scores.get("rwpca", {}).values()))
                theirs = np.array(list(scores.get(other, {}).values()))
                row[f"p_{other}"] = (
                    (
                        probability_of_improvement(mine, theirs),
                        probability_of_improvement_ci(mine, theirs),
                    )
                    if mine.size and theirs.size
                    else None
                )
            rows.append(row)
    timing = write_timing(envs)
    deep_timing = write_timing(envs, deep=True) if deep else None
    write_tables(rows, methods, rivals, timing, deep_timing)
    plot(rows, methods)


def report_methods(deep: bool) -> tuple[list[str], list[str]]:
    """The table's methods (with ``deep``, once any of their runs exists, the deep baselines
    too) and those that rwpca's probability of improvement is given against."""
    extra = SPEC["deep_methods"] if deep else []
    return SPEC["methods"] + extra, ["none", "pca", *extra]


def _cell(stat) -> str:
    if stat is None:
        return "-"
    value, (low, high), n = stat
    partial = "" if n >= SPEC["seeds"] else f" ({n} seeds)"
    return f"{value:.4g} [{low:.4g}, {high:.4g}]{partial}"


def _p(stat) -> str:
    if stat is None:
        return "-"
    p, (low, high) = stat
    return f"{p:.2f} [{low:.2f}, {high:.2f}]"


def _reference(env: str) -> str:
    ref = SPEC["references"].get(env, {})
    threshold = reward_threshold(env)
    parts = [f"Gymnasium threshold {threshold:g}"] if threshold is not None else []
    if ref:
        parts.append(f"ARS threshold {ref['ars_threshold']}, best {ref['ars_max']}")
    return "; ".join(parts) or "-"


def write_tables(
    rows: list[dict],
    methods: list[str],
    rivals: list[str],
    timing: dict,
    deep_timing: dict | None = None,
) -> None:
    head = [
        "setting",
        "env",
        "start",
        *methods,
        *(f"P(rwpca > {other})" for other in rivals),
        "reference",
    ]
    header = [
        "# Linear-Gaussian REPS on Gymnasium's continuous control",
        "",
        f"IQM of the final noise-free return over {SPEC['seeds']} seeds [95% bootstrap CI], "
        f"after {SPEC['iterations']} iterations of {SPEC['episodes']} episodes (the env's own "
        f"horizon); `distractors`: {' '.join(SPEC['settings']['distractors'])}. "
        "`start`: the start controller's mean return. "
        + (
            f"{', '.join(SPEC['deep_methods'])}: one job a seed, the same env steps, "
            "its own network start (`run --deep`). "
            if deep_timing is not None
            else ""
        )
        + "Generated by `python experiments/gym_benchmark.py report`.",
        "",
    ]
    lines = []  # the README's generated block: the partial mark, the table, the wall time
    if timing["partial"]:
        lines += [
            f"**Partial**: {timing['finished_trials']} of {timing['expected_trials']} trials "
            "finished; rerun `make reproduce-gym` to resume.",
            "",
        ]
    lines += [
        "| " + " | ".join(head) + " |",
        "|" + "---|" * len(head),
    ]
    tsv = ["\t".join(head)]
    for r in rows:
        cells = [
            r["setting"],
            r["env"],
            f"{r['start']:.4g}",
            *(_cell(r[m]) for m in methods),
            *(_p(r[f"p_{other}"]) for other in rivals),
            _reference(r["env"]),
        ]
        lines.append("| " + " | ".join(cells) + " |")
        tsv.append("\t".join(cells))
    still = f", {timing['open_attempts']} still open" if timing["open_attempts"] else ""
    lines += [
        "",
        f"Wall time{' so far' if timing['partial'] else ''}: {timing['seconds']:.0f} s in "
        f"{len(timing['attempts'])} attempt(s){still} (an open attempt counts to the runs' "
        "last write).",
    ]
    if deep_timing is not None:
        state = (
            f"partial: {deep_timing['finished_trials']} of {deep_timing['expected_trials']} trials"
            if deep_timing["partial"]
            else "complete"
        )
        lines.append(
            f"{', '.join(SPEC['deep_methods'])} ({state}; `make reproduce-gym GYM_ARGS=--deep`): "
            f"{deep_timing['seconds']:.0f} s in {len(deep_timing['attempts'])} attempt(s), "
            "not counted above."
        )
    (OUT / "table.md").write_text("\n".join(header + lines) + "\n")
    (OUT / "summary.md").write_text("\n".join(lines) + "\n")
    (OUT / "table.tsv").write_text("\n".join(tsv) + "\n")


def plot(rows: list[dict], methods: list[str]) -> None:
    """One panel an env: each method's IQM and CI, clean and with distractors side by side."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from rwdr.report.common import method_colors

    envs = list(dict.fromkeys(r["env"] for r in rows))
    if not envs:
        return
    colors = method_colors(methods)
    columns = 4
    fig, axes = plt.subplots(
        math.ceil(len(envs) / columns),
        columns,
        figsize=(3.2 * columns, 2.6 * math.ceil(len(envs) / columns)),
        squeeze=False,
    )
    settings = list(SPEC["settings"])
    for ax, env in zip(axes.flat, envs, strict=False):
        for s, setting in enumerate(settings):
            row = next((r for r in rows if r["env"] == env and r["setting"] == setting), None)
            if row is None:
                continue
            for m, method in enumerate(methods):
                if row[method] is None:
                    continue
                value, (low, high), _ = row[method]
                x = s * (len(methods) + 1) + m
                ax.bar(x, value, color=colors[method], label=method if s == 0 else None)
                ax.errorbar(x, value, yerr=[[value - low], [high - value]], color="black", lw=1)
            ax.axhline(row["start"], color="gray", lw=0.8, ls=":")
        ax.set_xticks(
            [s * (len(methods) + 1) + (len(methods) - 1) / 2 for s in range(len(settings))]
        )
        ax.set_xticklabels(settings)
        ax.set_title(env, fontsize=9)
    for ax in axes.flat[len(envs) :]:
        ax.axis("off")
    axes.flat[0].legend(fontsize=7)
    fig.suptitle("Linear-Gaussian REPS: final noise-free return (IQM, 95% CI; dotted: start)")
    fig.tight_layout()
    fig.savefig(OUT / "fig_gym.png", dpi=110)
    plt.close(fig)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("command", choices=["run", "report"])
    parser.add_argument("--envs", default=",".join(SPEC["envs"]), help="comma-separated subset")
    parser.add_argument(
        "--deep", action="store_true", help="run: the deep baselines (PPO) instead, one job a seed"
    )
    args = parser.parse_args()
    envs = [e for e in args.envs.split(",") if e]
    if args.command == "run":
        return run(envs, args.deep)
    report(envs)
    return 0


if __name__ == "__main__":
    sys.exit(main())
