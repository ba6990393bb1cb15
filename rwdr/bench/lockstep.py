"""Item 8: trials in lockstep: collection and one full iteration per trial at K trials, side by
side, and the measured wall time of the whole Fig. 4 sweep."""

from __future__ import annotations

import contextlib
import csv
import functools
import json
import statistics
import tempfile
import time
from pathlib import Path

import torch

import rwdr.evaluate
from rwdr.bench.common import (
    ROOT,
    Section,
    Sizes,
    fitted_rwpca,
    median,
    pixelworld_config,
    section_span,
    side_by_side,
    spread,
    table,
    table_row,
    yes_no,
)
from rwdr.builders import make_collector
from rwdr.checkpoint import Checkpointer
from rwdr.envs.pixelworld import PixelWorldEnv
from rwdr.hooks import IterationLog
from rwdr.lockstep import LockstepLog, LockstepPolicy
from rwdr.objectives import REPS
from rwdr.policies import LinearGaussianHead, make_policy
from rwdr.refit import RefitStepper
from rwdr.train import run

# The full-protocol sweep's timing, written by experiments/run_fig4_lockstep.sh.
SWEEP_TIMING = ROOT / "docs" / "results" / "fig4_lockstep" / "timing.json"


def collection_seconds(samples, trials: int, sizes: Sizes, repeats: int) -> list[float]:
    """Seconds per batch of ``trials`` trials' rows (rwPCA features fitted on a first batch,
    each trial its own controller and noise stream), one warm-up batch first."""
    reducer = fitted_rwpca(samples)
    policies = [
        make_policy(reducer, LinearGaussianHead(reducer.n_components, 2), return_log_prob=False)
        for _ in range(trials)
    ]
    generators = [torch.Generator().manual_seed(k) for k in range(trials)]
    env = PixelWorldEnv(trials * sizes.episodes, seed=list(range(trials)))
    policy = LockstepPolicy(policies, generators)
    collector = make_collector(env, policy, trials * sizes.episodes * sizes.horizon)
    times = []
    try:
        batches = iter(collector)
        next(batches)
        for _ in range(repeats):
            tick = time.perf_counter()
            next(batches)
            times.append(time.perf_counter() - tick)
    finally:
        collector.shutdown()
    return times


# The parts of one lockstep iteration that the breakdown times: (owner, function name).
# IterationLog.__call__ includes the evaluation and RefitStepper._refit the dual and the
# controller refit: the breakdown reports what each holds beyond the others.
_TIMED = {
    "dual": (REPS, "forward"),
    "refit": (RefitStepper, "_refit_controller"),
    "stepper": (RefitStepper, "_refit"),
    "evaluation": (rwdr.evaluate, "evaluate_trials"),
    "log": (IterationLog, "__call__"),
    "checkpoint": (Checkpointer, "__call__"),
}


class PhaseClock:
    """Seconds spent in the functions of ``_TIMED`` while it is entered (each patched with a
    timer), with the cumulative totals and the clock after each lockstep iteration."""

    def __init__(self):
        self.totals = dict.fromkeys(_TIMED, 0.0)
        self.snapshots: list[tuple[float, dict[str, float]]] = []

    def _timed(self, name, fn):
        @functools.wraps(fn)
        def wrapper(*args, **kwargs):
            tick = time.perf_counter()
            try:
                return fn(*args, **kwargs)
            finally:
                self.totals[name] += time.perf_counter() - tick

        return wrapper

    @contextlib.contextmanager
    def running(self):
        with contextlib.ExitStack() as stack:
            for name, (owner, attr) in _TIMED.items():
                original = getattr(owner, attr)
                stack.callback(setattr, owner, attr, original)
                setattr(owner, attr, self._timed(name, original))
            log = LockstepLog.__call__
            stack.callback(setattr, LockstepLog, "__call__", log)

            def snapshot(hook, *args, **kwargs):
                out = log(hook, *args, **kwargs)
                self.snapshots.append((time.perf_counter(), dict(self.totals)))
                return out

            LockstepLog.__call__ = snapshot
            self.snapshots.append((time.perf_counter(), dict(self.totals)))
            yield self

    def iterations(self) -> list[dict[str, float]]:
        """Each iteration's seconds by part (the whole block of trials)."""
        out = []
        for (t0, a), (t1, b) in zip(self.snapshots, self.snapshots[1:], strict=False):
            d = {name: b[name] - a[name] for name in _TIMED}
            out.append(
                {
                    "REPS dual (features scaled, L-BFGS)": d["dual"],
                    "reducer + controller refit, trust region": d["refit"],
                    "refit, the rest (episode returns, features)": d["stepper"]
                    - d["dual"]
                    - d["refit"],
                    "evaluation": d["evaluation"],
                    "metrics row, tensorboard": d["log"] - d["evaluation"],
                    "checkpoint": d["checkpoint"],
                    "collection, the rest": (t1 - t0) - d["stepper"] - d["log"] - d["checkpoint"],
                    "iteration": t1 - t0,
                }
            )
        return out


def iteration_seconds(
    sizes: Sizes, trials: int, folder: Path, clock: PhaseClock | None = None
) -> list[float]:
    """Seconds per trial of each iteration of a ``trials=K`` rwPCA run (evaluation aside: only
    the last iteration evaluates, and it is left out), from the first trial's metrics.csv, whose
    ``seconds`` are the trial's 1 / K share of the job's time."""
    k = sizes.lockstep_iterations
    cfg = pixelworld_config(
        sizes, f"trials={trials}", f"iterations={k}", f"eval.every={k}", "eval.at_start=false"
    )
    folder.mkdir(parents=True, exist_ok=True)
    with clock.running() if clock is not None else contextlib.nullcontext():
        run(cfg, folder)
    first = folder / "seed=0" if trials > 1 else folder
    with open(first / "metrics.csv") as file:
        seconds = [float(row["seconds"]) for row in csv.DictReader(file)]
    return seconds[1:-1] or seconds[:1]  # iteration 1 has the identity reducer


def fit_batching(trials: int, samples: int, features: int, repeats: int) -> list[list[str]]:
    """The fits' two big linear-algebra steps, batched over the trials against the loop the
    lockstep refit runs: rwPCA's eigendecomposition ([K, m, m]) and its Gram matrix ([K, N, m]),
    median seconds for all K trials."""
    from rwdr.linalg import gram_matrix, symmetric_eigh

    generator = torch.Generator().manual_seed(0)
    rows = torch.randn(trials, samples, features, dtype=torch.float64, generator=generator)
    covariances = rows.transpose(1, 2) @ rows / samples
    candidates = {
        "eigh": (
            lambda: torch.linalg.eigh(covariances),
            lambda: [symmetric_eigh(c) for c in covariances],
        ),
        "Gram matrix": (
            lambda: rows.transpose(1, 2) @ rows,
            lambda: [gram_matrix(r) for r in rows],
        ),
    }
    out = []
    for name, (batched, looped) in candidates.items():
        times = side_by_side({"batched": batched, "loop": looped}, repeats)
        b, loop = median(times["batched"]), median(times["loop"])
        out.append([name, f"{b:.3f}", f"{loop:.3f}", f"{b / loop:.2f}"])
    return out


def phase_rows(
    iterations: list[dict[str, float]], trials: int, eval_every: int, episodes: int
) -> list:
    """The breakdown table: each part's median per-trial seconds over the middle iterations,
    the evaluation (of the last) per evaluation and amortised, and the protocol's iteration."""
    if len(iterations) < 2:
        return [["(too few iterations timed)", "-", "-"]]
    middle = iterations[1:-1] or iterations[:1]
    parts = {k: statistics.median(it[k] for it in middle) / trials for k in middle[0]}
    evaluation = iterations[-1]["evaluation"] / trials
    whole = parts.pop("iteration")
    parts.pop("evaluation")
    protocol = whole + evaluation / eval_every
    rows = [[name, f"{sec:.3f}", f"{sec / protocol:.0%}"] for name, sec in parts.items()]
    rows += [
        ["iteration without evaluation", f"{whole:.3f}", f"{whole / protocol:.0%}"],
        [f"evaluation ({episodes} episodes), when due", f"{evaluation:.3f}", "-"],
        [
            f"evaluation, amortised (1 in {eval_every})",
            f"{evaluation / eval_every:.3f}",
            f"{evaluation / eval_every / protocol:.0%}",
        ],
        [f"iteration at the protocol (evaluation every {eval_every})", f"{protocol:.3f}", "100%"],
    ]
    return rows


def recorded_sweep() -> dict | None:
    try:
        return json.loads(SWEEP_TIMING.read_text())
    except (OSError, ValueError):
        return None


def sweep_row(sweep: dict | None) -> list[str]:
    """Item 8's target row for the whole Fig. 4 sweep, from its recorded timing.json."""
    if not sweep:
        return ["whole Fig. 4 sweep", "not measured yet", "-", "-", "<= 45 min", "-"]
    return [
        f"whole Fig. 4 sweep ({sweep['methods']} methods x {sweep['seeds']} seeds x "
        f"{sweep['iterations']} it., 2 cores)",
        f"{sweep['seconds'] / 60:.1f} min (measured, {sweep['date']}"
        + (f", partial: {sweep['finished_trials']} of 120 trials" if sweep.get("partial") else "")
        + ")",
        "-",
        "-",
        "<= 45 min",
        yes_no(sweep["seconds"] <= 45 * 60 and not sweep.get("partial")),
    ]


def sweep_note(sweep: dict) -> str:
    """The paragraph under item 8's table: how the sweep's wall time was measured."""
    commits = ", ".join(sweep.get("commits") or [sweep.get("commit", "?")])
    resumed = (
        f", added up over {len(sweep['attempts'])} attempts (resumed; "
        f"{sweep.get('reconstructed_ends', 0)} ended with their session and end at the "
        "sweep's last write"
        + (
            f"; {sweep['paused_seconds'] / 60:.0f} min paused for other measurements left out"
            if sweep.get("paused_seconds")
            else ""
        )
        + ")"
        if sweep.get("resumed")
        else ""
    )
    return (
        f"The sweep: `{sweep['command']}` on this machine, {sweep['date']}, code {commits}; its "
        f"wall time from start to the report{resumed}."
    )


_SWEEP_ROW = "| whole Fig. 4 sweep"
_SWEEP_NOTE = "The sweep: `"


def refresh_sweep(report: str, sweep: dict | None) -> str:
    """``report`` (docs/benchmarks.md) with item 8's sweep row and note rewritten from
    ``sweep``, the rest untouched: the sweep finishes long after item 8 was measured."""
    lines = report.splitlines()
    span = section_span(lines, "8")
    if span is None:
        raise SystemExit("docs/benchmarks.md has no item 8: run `make bench` first")
    start, end = span
    section = lines[start:end]
    row = next((i for i, line in enumerate(section) if line.startswith(_SWEEP_ROW)), None)
    if row is None:
        raise SystemExit("item 8 of docs/benchmarks.md has no sweep row: run `make bench`")
    section[row] = table_row(sweep_row(sweep))
    section = [line for line in section if not line.startswith(_SWEEP_NOTE)]
    while section and not section[-1].strip():
        section.pop()
    if sweep:
        section += ["", sweep_note(sweep)]
    section.append("")
    lines[start:end] = section
    return "\n".join(lines).rstrip("\n") + "\n"


def item_lockstep(samples, sizes: Sizes, repeats: int) -> Section:
    rows, per_trial = [], {}
    clock = PhaseClock()
    most = max(sizes.lockstep_trials)
    with tempfile.TemporaryDirectory() as tmp:
        for trials in sizes.lockstep_trials:
            collect = collection_seconds(samples, trials, sizes, repeats)
            timed = clock if trials == most and trials > 1 else None
            iterate = iteration_seconds(sizes, trials, Path(tmp) / f"k{trials}", timed)
            per_trial[trials] = (median(collect) / trials, median(iterate))
            print(
                f"  [8] K={trials}: collection {per_trial[trials][0]:.3f} s a trial, "
                f"iteration {per_trial[trials][1]:.3f} s a trial",
                flush=True,
            )
            rows.append(
                [
                    trials,
                    f"{median(collect):.2f} ({spread(collect)})",
                    f"{per_trial[trials][0]:.3f}",
                    f"{median(iterate) * trials:.2f} ({spread([t * trials for t in iterate])})",
                    f"{per_trial[trials][1]:.3f}",
                ]
            )
    one = min(per_trial)
    breakdown = phase_rows(clock.iterations(), most, sizes.sweep_eval_every, sizes.eval_episodes)
    batching = fit_batching(most, sizes.episodes * sizes.horizon, 441, repeats)
    speedup = per_trial[one][0] / per_trial[most][0]
    sweep = recorded_sweep()
    body = [
        f"K trials of rwPCA + REPS in one process (`trials=K`), each {sizes.episodes} episodes x "
        f"{sizes.horizon} steps a batch. Collection: one batch of all K trials' rows by the "
        "Collector over the block-seeded env and `LockstepPolicy` (rwPCA features fitted on a "
        f"first batch), median of {repeats} batches after a warm-up. Iteration: a "
        f"{sizes.lockstep_iterations}-iteration `trials=K` run through `rwdr.train.run`; the "
        "median of its iterations 2 .. n-1 (iteration 1 has the identity reducer; the last "
        "evaluates). Per trial = the batch's or iteration's seconds / K.",
        "",
        *table(
            [
                "K",
                "collection (s, range)",
                "collection per trial (s)",
                "iteration (s, range)",
                "iteration per trial (s)",
            ],
            rows,
        ),
        "",
        f"The fits batched over K = {most} trials or looped (as `rwdr.lockstep` runs them): "
        f"rwPCA's two big steps on {sizes.episodes * sizes.horizon} x 441 float64 rows per "
        f"trial, seconds for all trials (median of {repeats}); a ratio near or above 1 is why "
        "the refits loop:",
        "",
        *table(["step", "batched (s)", "loop (s)", "batched / loop"], batching),
        "",
        f"Where one iteration's time goes at K = {most} (the same run; seconds per trial, the "
        "median over iterations 2 .. n-1, whose medians need not add up to the iteration's; "
        "the evaluation is the last iteration's, and amortised at the protocol's one "
        f"evaluation every {sizes.sweep_eval_every} iterations):",
        "",
        *table(["part", "per trial (s)", "share of the iteration"], breakdown),
        "",
        *table(
            ["item", "measured", "baseline", "ratio", "target", "met?"],
            [
                [
                    f"collection per trial, K = {most} vs K = {one}",
                    f"{per_trial[most][0]:.3f} s",
                    f"{per_trial[one][0]:.3f} s",
                    f"{speedup:.1f}x faster",
                    ">= 5x faster",
                    yes_no(speedup >= 5),
                ],
                [
                    f"one full iteration per trial at K = {most}",
                    f"{per_trial[most][1]:.3f} s",
                    f"{per_trial[one][1]:.3f} s (K = {one})",
                    f"{per_trial[one][1] / per_trial[most][1]:.1f}x faster",
                    "<= 0.35 s",
                    yes_no(per_trial[most][1] <= 0.35),
                ],
                sweep_row(sweep),
            ],
        ),
    ]
    if sweep:
        body += ["", sweep_note(sweep)]
    return Section(
        "8. Trials in lockstep",
        body,
        f"collection {speedup:.1f}x faster a trial at K={most}; iteration "
        f"{per_trial[most][1]:.3f} s a trial",
        {"per_trial": per_trial},
    )
