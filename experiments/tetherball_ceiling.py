"""The ceiling of tetherball's learners : the planner and linear imitators.

    .venv/bin/python experiments/tetherball_ceiling.py            # ~10 min of one core
    .venv/bin/python experiments/tetherball_ceiling.py --quick    # a smoke run (seconds)

On one fixed set of held-out turns (``--eval-contexts`` 1000 drawn with ``--eval-seed``, the
contexts as the learners see them, velocity noise included), the return rate with its 95% Wilson
interval of

* the scripted planner (envs/tetherball/planner.py): its servo targets executed directly, and
  through the DMP it is imitated by (:func:`demo_weights`, one fit per turn: the best the 24
  weights do per context, a controller *nonlinear* in the context);
* the linear-in-context controllers ``theta = k + K phi(s)`` regressed by least squares on the
  planner's demonstrations (:func:`demonstrations`, the ones the imitation start uses: kept only
  where the fitted DMP returns the ball) over the first N of one demonstration stream, for
  ``--demos`` (default 4, 20, 100, 1000; 4 and 20 are the two presets' starts), with
  ``phi`` the raw 20 context variables, the standardised ones (mean and std of 2000 start
  contexts, as ``task.standardize`` does), or a richer basis of ``task.context_features``
  (envs/context_features.py: ``quadratic``, 230 features; ``rbf``, 120), each with the
  relative ridge ``--ridges`` of :func:`regress_policy` (1e-3: the trainer's ``policy.ridge``
  on tetherball; 1e-8: plain least squares). The controllers are evaluated noise-free (their
  mean).

Next to them, the learners' final noise-free return rates of the committed Fig. 5 runs
(docs/results/fig5/final_scores.csv and docs/results/fig5_hard/final_scores.csv; 200 turns per
trial, other contexts). Both presets play the same game; they differ in the start only, so one
ceiling serves both.

Writes ``--out``/ceiling.csv (one row per controller) and ``--out``/table.md (the page's table,
included by docs/results/tetherball_ceiling/README.md through experiments/readme_tables.py).
"""

from __future__ import annotations

import argparse
import csv
import math
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from rwdr.envs.context_features import ContextBasis  # noqa: E402
from rwdr.envs.tetherball.imitation import regress_policy  # noqa: E402
from rwdr.envs.tetherball.planner import (  # noqa: E402
    InterceptPlanner,
    demo_weights,
    demonstrations,
)

STANDARDIZE_SAMPLES = 2000  # task.standardize_samples of conf/task/tetherball.yaml
STANDARDIZE_SEED = 7  # the start contexts the standardisation takes its mean and std from
STANDARDIZE_MIN_STD = 1e-6  # rwdr.reducers' rule: a context with no spread keeps scale 1
LEARNERS = (
    ("tetherball", ROOT / "docs/results/fig5/final_scores.csv"),
    ("tetherball_hard", ROOT / "docs/results/fig5_hard/final_scores.csv"),
)
PAPER = 0.85  # the paper's rwPCA return rate on tetherball (Fig. 5)


def wilson(successes: int, n: int, z: float = 1.959964) -> tuple[float, float]:
    """The 95% Wilson score interval of a binomial proportion."""
    if n == 0:
        return math.nan, math.nan
    p = successes / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return max(0.0, centre - half), min(1.0, centre + half)


def standardiser(planner: InterceptPlanner):
    contexts, _, _ = planner.sim.reset_batch(
        np.random.default_rng(STANDARDIZE_SEED), STANDARDIZE_SAMPLES
    )
    loc, std = contexts.mean(0), contexts.std(0)
    scale = np.where(std > STANDARDIZE_MIN_STD * std.max(), std, 1.0)
    return lambda s: (s - loc) / scale


def outcome(label: str, rewards, info, **extra) -> dict:
    returned = np.asarray(info["returned"], bool)
    unstable = np.asarray(info["unstable"], bool)
    n, k = len(returned), int(returned.sum())
    lo, hi = wilson(k, n)
    finite = np.isfinite(rewards)
    return {
        "controller": label,
        **extra,
        "turns": n,
        "returned": k,
        "return_rate": k / n,
        "ci_low": lo,
        "ci_high": hi,
        "hit_rate": float(np.mean(info["hit"])),
        "unstable": int(unstable.sum()),
        "mean_return": float(np.mean(rewards[finite])) if finite.any() else math.nan,
    }


def learners() -> list[dict]:
    rows = []
    for preset, path in LEARNERS:
        by_method: dict[str, list[float]] = {}
        with open(path) as f:
            for row in csv.DictReader(f):
                by_method.setdefault(row["method"], []).append(float(row["final_eval_return_rate"]))
        for method, rates in by_method.items():
            rows.append(
                {
                    "preset": preset,
                    "method": method,
                    "trials": len(rates),
                    "mean": float(np.mean(rates)),
                    "std": float(np.std(rates)),
                    "max": float(np.max(rates)),
                }
            )
    return rows


def table(rows: list[dict], learner_rows: list[dict], args) -> str:
    lines = [
        f"Held-out turns: {rows[0]['turns']} (seed {args.eval_seed}), the same for every "
        "controller; demonstrations: one stream (seed "
        f"{args.demo_seed}), its first N. 95% Wilson intervals.",
        "",
        "| controller | features | N demos | ridge | return rate [95% CI] | hit rate | "
        "unstable | mean return |",
        "|---|---|---:|---:|---:|---:|---:|---:|",
    ]
    for r in rows:
        lines.append(
            f"| {r['controller']} | {r.get('features', '-')} | {r.get('demos', '-')} | "
            f"{r.get('ridge', '-')} | {r['return_rate']:.3f} [{r['ci_low']:.3f}, "
            f"{r['ci_high']:.3f}] | {r['hit_rate']:.3f} | {r['unstable']} | "
            f"{r['mean_return']:.2f} |"
        )
    lines += [
        "",
        "The learners' final noise-free return rates (committed Fig. 5 runs, 100 iterations, "
        "200 turns per trial): mean ± std over trials, and the best trial.",
        "",
        "| preset | method | trials | final return rate | best trial |",
        "|---|---|---:|---:|---:|",
    ]
    for r in learner_rows:
        lines.append(
            f"| `{r['preset']}` | {r['method']} | {r['trials']} | "
            f"{r['mean']:.3f} ± {r['std']:.3f} | {r['max']:.3f} |"
        )
    lines.append("")
    for label, kinds in (
        ("linear controller", ("raw", "standardised")),
        ("controller on a richer basis", ("quadratic", "rbf")),
    ):
        linear = [r for r in rows if r["controller"] == "linear" and r["features"] in kinds]
        if not linear:
            continue
        best = max(linear, key=lambda r: r["return_rate"])
        verdict = (
            "below" if best["ci_high"] < PAPER else ("above" if best["ci_low"] > PAPER else "at")
        )
        lines.append(
            f"Best {label}: {best['return_rate']:.3f} [{best['ci_low']:.3f}, "
            f"{best['ci_high']:.3f}] ({best['features']} contexts, N = {best['demos']}, ridge "
            f"{best['ridge']}): {verdict} the paper's {PAPER}."
        )
    return "\n".join(lines) + "\n"


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--eval-contexts", type=int, default=1000)
    ap.add_argument("--eval-seed", type=int, default=20260)
    ap.add_argument("--demo-seed", type=int, default=0)
    ap.add_argument("--demos", default="4,20,100,1000")
    ap.add_argument("--ridges", default="1e-3,1e-8")
    ap.add_argument(
        "--features",
        default="raw,standardised,quadratic,rbf",
        help="the controller's bases: raw, standardised, or a task.context_features basis",
    )
    ap.add_argument("--out", type=Path, default=ROOT / "docs/results/tetherball_ceiling")
    ap.add_argument("--quick", action="store_true", help="20 turns, N = 4, 20: a smoke run")
    args = ap.parse_args(argv)
    if args.quick:
        args.eval_contexts, args.demos = 20, "4,20"
    ns = sorted(int(n) for n in args.demos.split(","))
    ridges = [float(r) for r in args.ridges.split(",")]

    planner = InterceptPlanner()
    sim = planner.sim
    start = time.time()
    log = lambda msg: print(f"[{time.time() - start:6.0f}s] {msg}", flush=True)  # noqa: E731
    contexts, states, _ = sim.reset_batch(np.random.default_rng(args.eval_seed), args.eval_contexts)
    rows = []

    plans = [planner.plan(s) for s in states]
    rewards, info = planner.execute(states, plans)
    rows.append(outcome("planner (servo targets)", rewards, info))
    log(f"planner: {rows[-1]['return_rate']:.3f}")
    per_turn = np.stack([demo_weights(planner, p, s) for p, s in zip(plans, states, strict=True)])
    rewards, info = sim.simulate(states, per_turn)
    rows.append(outcome("planner through its DMP fit (per turn)", rewards, info))
    log(f"planner's DMP: {rows[-1]['return_rate']:.3f}")

    demos = demonstrations(
        planner, np.random.default_rng(args.demo_seed), ns[-1], max_draws=3 * ns[-1] + 100
    )
    log(f"{ns[-1]} demonstrations in {int(demos['draws'])} draws")
    bases = {"raw": lambda s: s, "standardised": standardiser(planner)}
    for kind in ("quadratic", "rbf"):
        bases[kind] = ContextBasis.for_simulator(kind, sim)
    for features in args.features.split(","):
        if features not in bases:
            ap.error(f"--features: {features!r} is not one of {', '.join(bases)}")
        phi = bases[features]
        for n in ns:
            for ridge in ridges:
                k, K, _ = regress_policy(phi(demos["contexts"][:n]), demos["weights"][:n], ridge)
                rewards, info = sim.simulate(states, k + phi(contexts) @ K.T)
                rows.append(
                    outcome("linear", rewards, info, features=features, demos=n, ridge=ridge)
                )
                log(f"linear {features} N={n} ridge={ridge}: {rows[-1]['return_rate']:.3f}")

    args.out.mkdir(parents=True, exist_ok=True)
    fields = ["controller", "features", "demos", "ridge", "turns", "returned", "return_rate"]
    fields += ["ci_low", "ci_high", "hit_rate", "unstable", "mean_return"]
    with open(args.out / "ceiling.csv", "w", newline="") as f:
        writer = csv.DictWriter(f, fields, restval="")
        writer.writeheader()
        writer.writerows(rows)
    (args.out / "table.md").write_text(table(rows, learners(), args))
    log(f"wrote {args.out / 'ceiling.csv'} and {args.out / 'table.md'}")


if __name__ == "__main__":
    main()
