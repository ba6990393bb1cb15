"""Item 6: one trial per Fig. 4 method and the projected time of the whole sweep."""

from __future__ import annotations

import csv
import json
import math
import statistics
import tempfile
from dataclasses import dataclass
from pathlib import Path

from rwdr.bench.common import (
    METHODS,
    ROOT,
    Section,
    Sizes,
    median,
    pixelworld_config,
    table,
    yes_no,
)
from rwdr.train import run


# ---------------------------------------------------------------------------- 6. the sweep
@dataclass
class TrialCost:
    """Seconds of one method's trial, from a short run's metrics.csv and summary.json."""

    setup: float  # before the first iteration (env, reducer pretraining, ...)
    first: float  # iteration 1 (no evaluation)
    typical: float  # median of the later iterations without evaluation
    evaluation: float  # what an evaluation adds to its iteration

    def projected(self, iterations: int, eval_every: int) -> float:
        evaluations = iterations // eval_every + (iterations % eval_every != 0)
        return (
            self.setup
            + self.first
            + (iterations - 1) * self.typical
            + evaluations * self.evaluation
        )


def measure_trial(sizes: Sizes, method: str, folder: Path) -> TrialCost:
    """Run ``method`` for ``trial_iterations`` iterations, evaluating only in the last."""
    k = sizes.trial_iterations
    cfg = pixelworld_config(sizes, f"+method={method}", f"iterations={k}", f"eval.every={k}")
    folder.mkdir(parents=True, exist_ok=True)
    summary = run(cfg, folder)
    with open(folder / "metrics.csv") as file:
        seconds = [float(row["seconds"]) for row in csv.DictReader(file)]
    later = seconds[1:-1] or seconds[:1]
    typical = median(later)
    return TrialCost(
        setup=max(summary["wall_seconds"] - sum(seconds), 0.0),
        first=seconds[0],
        typical=typical,
        evaluation=max(seconds[-1] - typical, 0.0) if k > 1 else 0.0,
    )


@dataclass
class RecordedTrials:
    """Finished sweep runs of one method under ``outputs/reproduce/pixelworld`` (not in git)."""

    seconds: float  # mean wall seconds, scaled linearly to the protocol's iterations
    runs: int
    iterations: int  # what they ran
    early: float  # median seconds of iterations 2-3 (as measured here)
    late: float  # median seconds of the iterations in the second half, evaluations aside


# Sweeps whose finished runs item 6 reports, newest code first: the full-protocol sweep of
# experiments/run_fig4_partial.sh (this code), then the reduced one of the code before.
RECORDED_SWEEPS = {
    "outputs/reproduce/pixelworld_full": "this code (composed map, re-whitened restarts)",
    "outputs/reproduce/pixelworld": "the code before the composed map",
}


def recorded_sweep() -> tuple[Path, str] | None:
    """The first sweep folder of :data:`RECORDED_SWEEPS` with a finished run, and its label."""
    for folder, label in RECORDED_SWEEPS.items():
        if any((ROOT / folder).glob("*/seed=*/summary.json")):
            return ROOT / folder, label
    return None


def recorded_trials(
    iterations: int, eval_every: int, folder: Path | None
) -> dict[str, RecordedTrials]:
    found: dict[str, list[tuple[float, int, list[float]]]] = {}
    paths = sorted(folder.glob("*/seed=*/summary.json")) if folder is not None else []
    for path in paths:
        try:
            summary = json.loads(path.read_text())
            with open(path.parent / "metrics.csv") as file:
                seconds = [float(row["seconds"]) for row in csv.DictReader(file)]
        except (OSError, ValueError, KeyError):
            continue
        method = path.parent.parent.name
        if method in METHODS and summary.get("iterations") and summary.get("wall_seconds"):
            found.setdefault(method, []).append(
                (summary["wall_seconds"], summary["iterations"], seconds)
            )
    recorded = {}
    for method, runs in found.items():
        plain = [  # iterations without an evaluation: (iteration, seconds)
            (i, t) for _, _, seconds in runs for i, t in enumerate(seconds, 1) if i % eval_every
        ]
        half = max(it for _, it, _ in runs) // 2
        recorded[method] = RecordedTrials(
            seconds=statistics.mean(s * iterations / it for s, it, _ in runs),
            runs=len(runs),
            iterations=max(it for _, it, _ in runs),
            early=median([t for i, t in plain if i in (2, 3)] or [math.nan]),
            late=median([t for i, t in plain if i > half] or [math.nan]),
        )
    return recorded


def item_sweep(sizes: Sizes) -> Section:
    iterations, every = sizes.sweep_iterations, sizes.sweep_eval_every
    costs: dict[str, TrialCost] = {}
    with tempfile.TemporaryDirectory() as tmp:
        for method in METHODS:
            costs[method] = measure_trial(sizes, method, Path(tmp) / method)
            cost = costs[method]
            print(
                f"  [6] {method}: setup {cost.setup:.1f} s, iteration 1 {cost.first:.2f} s, "
                f"typical {cost.typical:.2f} s, evaluation {cost.evaluation:.2f} s",
                flush=True,
            )
    sweep = recorded_sweep()
    recorded = recorded_trials(iterations, every, sweep[0] if sweep else None)
    rows = []
    for method, cost in costs.items():
        seen = recorded.get(method)
        rows.append(
            [
                method,
                f"{cost.setup:.1f}",
                f"{cost.first:.2f}",
                f"{cost.typical:.2f}",
                f"{cost.evaluation:.2f}",
                f"{cost.projected(iterations, every):.0f}",
                f"{seen.seconds:.0f} ({seen.runs} runs of {seen.iterations} it.)" if seen else "-",
                f"{seen.early:.1f} / {seen.late:.1f}" if seen else "-",
            ]
        )
    per_seed = sum(cost.projected(iterations, every) for cost in costs.values())
    sweep_hours = per_seed * sizes.sweep_seeds / sizes.sweep_jobs / 3600
    recorded_hours = None
    if set(recorded) == set(METHODS):  # the recorded runs already shared the cores
        recorded_seed = sum(trial.seconds for trial in recorded.values())
        recorded_hours = recorded_seed * sizes.sweep_seeds / sizes.sweep_jobs / 3600
    body = [
        f"Each method ran {sizes.trial_iterations} iterations of the default config "
        f"({sizes.episodes} episodes x {sizes.horizon} steps; evaluation of "
        f"{sizes.eval_episodes} episodes in the last iteration only) through `rwdr.train.run`, "
        "in this process. From its metrics.csv (seconds per iteration) and summary.json (wall "
        "time): setup = wall time before iteration 1 (pre_pca's pretraining is here), iteration 1"
        " (rwPCA, PCA and CMI still on the identity reducer), a typical iteration = median of "
        "the iterations between the first and the last, evaluation = the last iteration minus "
        f"a typical one. A {iterations}-iteration trial with evaluation every {every} iterations "
        f"= setup + iteration 1 + {iterations - 1} typical + {iterations // every} evaluations. "
        "**This is a lower bound for the REPS methods on raw or selected features**: their "
        "dual gets harder as the weights concentrate (compare the recorded iterations 2-3 "
        "with the second half of the recorded runs below), while rwPCA/PCA iterations get "
        "cheaper as the dimension falls. The sweep = 6 methods x "
        f"{sizes.sweep_seeds} seeds at {sizes.sweep_jobs} jobs in parallel (one per core, "
        "as `make reproduce-pixelworld` runs), assuming each job as fast as it is alone.",
        "",
        *table(
            [
                "method",
                "setup (s)",
                "iteration 1 (s)",
                "typical iteration (s)",
                "evaluation (s)",
                f"projected trial, {iterations} it. (s, lower bound)",
                f"recorded sweep runs, scaled to {iterations} it. (s)",
                "recorded: iterations 2-3 / second half (s)",
            ],
            rows,
        ),
        "",
        (
            f"Recorded = mean `wall_seconds` of the finished runs under "
            f"`{sweep[0].relative_to(ROOT)}` on this machine, scaled linearly to the "
            f"protocol's iterations; they ran with {sweep[1]}, two jobs sharing the cores."
            if sweep
            else "Recorded: no finished sweep runs on this machine."
        ),
        "",
        *table(
            ["item", "measured", "baseline", "ratio", "target", "met?"],
            [
                [
                    f"whole Fig. 4 sweep (6 methods x {sizes.sweep_seeds} seeds x {iterations} "
                    f"it., {sizes.sweep_jobs} cores)",
                    f"{sweep_hours:.2f} h (projected lower bound)"
                    + (
                        f"; {recorded_hours:.1f} h from the recorded runs"
                        if recorded_hours is not None
                        else ""
                    ),
                    "-",
                    "-",
                    "<= 1 h",
                    yes_no(sweep_hours <= 1),
                ]
            ],
        ),
    ]
    slowest = max(costs, key=lambda m: costs[m].projected(iterations, every))
    return Section(
        "6. One trial per method, and the whole Fig. 4 sweep",
        body,
        f"sweep {sweep_hours:.2f} h projected; slowest trial {slowest} "
        f"{costs[slowest].projected(iterations, every):.0f} s",
        {"hours": sweep_hours},
    )
