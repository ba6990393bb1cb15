"""DDPG's budget on pixelworld, ``baseline.updates_per_step`` against return.

Each setting is one lockstep run of seeds 0-4 (``trials=5``) through ``rwdr.train.run`` at Fig.
4's protocol otherwise (``+method=ddpg``, 1000-episode noise-free evaluation every 5 iterations
and at the last, ``threads=1``), into docs/results/ddpg_budget/runs/ups_<UPS>/seed=<k>/
(metrics.csv, summary.json: what ``python -m rwdr.train`` writes):

    nice -n 10 .venv/bin/python experiments/ddpg_budget.py run UPS ITERATIONS
    .venv/bin/python experiments/ddpg_budget.py report       # table.md, curves.png

A finished setting is skipped (``skip_finished=true``); DDPG does not resume inside a run (its
replay buffer is not checkpointed), so a killed setting starts over. After every iteration's
updates the script also probes each trial's actor as experiments/ddpg_diagnosis.py does
(saturation, |pre-tanh|, action std across states, dQ/da sign agreement, on 2,000 of the
iteration's states) and evaluates it noise-free on that script's 50 episodes, into
``probes.csv``; the probes' time is recorded (``probe_seconds``) and taken out of the wall
times the report gives. The learner, its numbers and metrics.csv are those of a run without
the probes (the probes only read the networks; their env is their own).
"""

from __future__ import annotations

import csv
import math
import sys
import time
from pathlib import Path

import torch

torch.set_num_threads(1)
from ddpg_diagnosis import EVAL_EPISODES, PROBE_STATES, config, iqm, probe  # noqa: E402
from results_files import number, read_rows, write_table_and_figure  # noqa: E402

from rwdr import train  # noqa: E402
from rwdr.baselines import ddpg_lockstep  # noqa: E402
from rwdr.builders import EVAL_SEED_OFFSET  # noqa: E402
from rwdr.evaluate import evaluate_trials  # noqa: E402
from rwdr.tasks import make_task  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
OUT = ROOT / "docs/results/ddpg_budget"
SEEDS = [0, 1, 2, 3, 4]
# Every setting starts from the same actors (seeded as the single runs), so the untrained
# actors' 1000-episode evaluation (row 0) is made once, in this setting's run, and shared.
START_EVAL_IN = "0.03"
FIG4 = ROOT / "docs/results/fig4_lockstep/runs/ddpg/seeds=0-4"  # 0.03, 50 iterations
START_RETURN = -637.0  # REPS's zero-mean start controller, Fig. 4 (docs/results/fig4_lockstep)


def overrides(ups: str, iterations: int) -> list[str]:
    return [
        "+method=ddpg",
        f"baseline.updates_per_step={ups}",
        f"iterations={iterations}",
        "eval.every=5",
        f"eval.at_start={str(ups == START_EVAL_IN).lower()}",
        f"trials={len(SEEDS)}",
        f"seed={SEEDS[0]}",
        "threads=1",
        "resume=true",
        "skip_finished=true",
        "log.progress=false",
        "log.tensorboard=false",
    ]


def install_probes(cfg, path: Path) -> None:
    """Wrap the learner that run_ddpg_trials builds so that each train() call is followed by
    the probes on the iteration's states (gathered from its episode_batch calls)."""
    task = make_task(cfg.task, torch.device("cpu"))
    k, frames = len(SEEDS), task.episodes * task.horizon
    eval_env = task.make_env(k * EVAL_EPISODES, [s + EVAL_SEED_OFFSET for s in SEEDS])
    index = torch.randperm(frames, generator=torch.Generator().manual_seed(0))[:PROBE_STATES]
    blocks, state = [], {"iteration": 0, "clock": None, "writer": None}
    f = path.open("w", newline="")
    build, batch_of = ddpg_lockstep.make_lockstep_learner, ddpg_lockstep.episode_batch

    def episode_batch(block, *args, **kwargs):
        blocks.append(block.get("observation").reshape(frames, -1)[index])
        return batch_of(block, *args, **kwargs)

    def make_lockstep_learner(*args, **kwargs):
        learner = build(*args, **kwargs)
        train_trials = learner.train

        def trained(buffers, counts):
            if state["clock"] is None:
                state["clock"] = time.perf_counter()
            stats = train_trials(buffers, counts)
            tick = time.perf_counter()
            state["iteration"] += 1
            obs = torch.stack(blocks[-k:])
            blocks.clear()
            probes = probe(learner, obs)
            evals = evaluate_trials(eval_env, learner.policy, task.horizon, k, task.success_keys)
            seconds = time.perf_counter() - tick
            for j, seed in enumerate(SEEDS):
                row = {
                    "seed": seed,
                    "iteration": state["iteration"],
                    "eval50_return": evals[j]["return"],
                    **{f"eval50_{m}": v for m, v in evals[j].items() if m != "return"},
                    **{key: v[j].item() for key, v in probes.items()},
                    "probe_seconds": seconds,
                }
                if state["writer"] is None:
                    state["writer"] = csv.DictWriter(f, fieldnames=list(row))
                    state["writer"].writeheader()
                state["writer"].writerow(row)
            f.flush()
            print(
                f"ups {cfg.baseline.updates_per_step} iteration {state['iteration']}",
                "eval50", [round(e["return"]) for e in evals],
                "sat", [round(v, 2) for v in probes["saturation"].tolist()],
                f"probe {seconds:.0f}s wall {time.perf_counter() - state['clock']:.0f}s",
                flush=True,
            )  # fmt: skip
            return stats

        learner.train = trained
        return learner

    # the names the DDPG lockstep loop calls (rwdr.baselines.ddpg_lockstep)
    ddpg_lockstep.make_lockstep_learner = make_lockstep_learner
    ddpg_lockstep.episode_batch = episode_batch


def run(ups: str, iterations: int) -> None:
    args = overrides(ups, iterations)
    cfg = config(args)
    run_dir = OUT / "runs" / f"ups_{ups}"
    if all((run_dir / f"seed={s}" / "summary.json").exists() for s in SEEDS):
        print(f"{run_dir} is finished: skipped")
        return
    run_dir.mkdir(parents=True, exist_ok=True)
    install_probes(cfg, run_dir / "probes.csv")
    train.run(cfg, run_dir, overrides=args)


def setting(run_dir: Path, start: dict[int, dict]) -> dict | None:
    """One setting's curves: per seed and iteration the noise-free return and coin rate (50
    episodes from probes.csv; row 0 the shared 1000-episode start), saturation, the
    1000-episode evaluations, lockstep wall time (probes out) and the last metrics rows."""
    import numpy as np

    metrics = {s: read_rows(run_dir / f"seed={s}" / "metrics.csv") for s in SEEDS}
    n_it = min(max((int(r["iteration"]) for r in m), default=0) for m in metrics.values())
    if n_it == 0:
        return None
    probes = read_rows(run_dir / "probes.csv")
    probe_s = {int(r["iteration"]): number(r["probe_seconds"]) for r in probes}
    shape = (len(SEEDS), n_it + 1)
    out = {
        "n_it": n_it,
        "done": sum((run_dir / f"seed={s}" / "summary.json").exists() for s in SEEDS),
        "ret": np.full(shape, np.nan),
        "coin": np.full(shape, np.nan),
        "sat": np.full(shape, np.nan),
        "evals": {0: [number(start[s]["eval_return"]) for s in SEEDS]},
        "last": {},
        "probes": [r for r in probes if int(r["iteration"]) == n_it],
    }
    for j, s in enumerate(SEEDS):
        out["ret"][j, 0] = number(start[s]["eval_return"])
        out["coin"][j, 0] = number(start[s]["eval_coin_rate"])
        for r in metrics[s]:
            i = int(r["iteration"])
            if 1 <= i <= n_it and r["eval_return"] != "":
                out["evals"].setdefault(i, [math.nan] * len(SEEDS))[j] = number(r["eval_return"])
            if i == n_it:
                out["last"][s] = r
    for r in probes:
        i, j = int(r["iteration"]), SEEDS.index(int(r["seed"]))
        if i <= n_it:
            out["ret"][j, i], out["coin"][j, i] = (
                number(r["eval50_return"]),
                number(r["eval50_coin_rate"]),
            )
            out["sat"][j, i] = number(r["saturation"])
    rows = [r for r in metrics[SEEDS[0]] if 1 <= int(r["iteration"]) <= n_it]
    # a trial's columns hold 1/K of the lockstep's time; the probes (inside it) taken out
    out["it_s"] = [
        len(SEEDS) * number(r["seconds"]) - probe_s.get(int(r["iteration"]), 0) for r in rows
    ]
    out["wall"] = np.concatenate([[0.0], np.cumsum(out["it_s"])])
    out["updates"] = np.mean(
        [number(r["updates"]) for m in metrics.values() for r in m[1 : n_it + 1]]
    )
    update_s = sum(number(r["update_seconds"]) for r in rows) * len(SEEDS)
    update_s -= sum(probe_s.get(int(r["iteration"]), 0) for r in rows)
    out["ms_update"] = 1000 * update_s / len(SEEDS) / (out["updates"] * n_it)
    return out


def mean_std(x) -> str:
    import numpy as np

    x = np.asarray(x, float)
    return f"{x.mean():.0f} ± {x.std():.0f}"


def report() -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    start_dir = OUT / "runs" / f"ups_{START_EVAL_IN}"
    start = {s: read_rows(start_dir / f"seed={s}" / "metrics.csv")[0] for s in SEEDS}
    runs = {}
    for run_dir in sorted((OUT / "runs").glob("ups_*/"), key=lambda p: float(p.name[4:])):
        curves = setting(run_dir, start)
        if curves is not None:
            runs[run_dir.name[4:]] = curves
    fig4 = {s: read_rows(FIG4 / f"seed={s}" / "metrics.csv") for s in SEEDS}
    common = min(c["n_it"] for c in runs.values())
    fig, axes = plt.subplots(2, 2, figsize=(11, 7.5))
    (ax_it, ax_wall), (ax_coin, ax_sat) = axes
    lines = [
        f"| updates a step | updates an iteration (a trial) | iterations | finished "
        f"| eval (50 ep.) at iteration {common} | final eval (1000 ep.): iteration, mean ± std "
        "| IQM | min / max | best eval (50 ep.), iterations 1-n | best eval (1000 ep.) "
        "| final delivery | final coin | s an iteration (5 trials) "
        "| ms an update a trial | saturation | action std across states "
        "| dQ/da sign agreement | Q / MC return |",
        "|" + "---|" * 18,
    ]
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for color, (ups, c) in zip(colors, runs.items(), strict=False):
        n_it, its = c["n_it"], np.arange(c["n_it"] + 1)
        label = f"{ups} updates a step"
        wall = c["wall"] / 60
        for ax, x, y in (
            (ax_it, its, c["ret"]),
            (ax_wall, wall, c["ret"]),
            (ax_coin, its, c["coin"]),
            (ax_sat, its, c["sat"]),
        ):
            x, y = (x[1:], y[:, 1:]) if ax is ax_sat else (x, y)
            ax.plot(x, y.T, color=color, lw=0.5, alpha=0.5)
            ax.plot(x, np.nanmean(y, 0), color=color, lw=2, label=label)
        ev = sorted(c["evals"])
        for ax, x in ((ax_it, its), (ax_wall, wall)):
            ax.plot([x[i] for i in ev], [np.mean(c["evals"][i]) for i in ev], "o", color=color)
        final = np.array(c["evals"][ev[-1]]) if ev[-1] == n_it else None
        last, pr = c["last"], c["probes"]

        def pmean(key, rows=pr):
            return np.mean([number(r[key]) for r in rows]) if rows else math.nan

        def lmean(key, rows=last):
            return np.mean([number(r[key]) for r in rows.values()])

        fin = (
            f"{n_it}: {mean_std(final)} | {iqm(final.tolist()):.0f} "
            f"| {final.min():.0f} / {final.max():.0f} "
            f"| {mean_std(np.nanmax(c['ret'][:, 1:], 1))} "
            f"| {mean_std(np.max([c['evals'][i] for i in ev if i > 0], 0))} "
            f"| {lmean('eval_delivery_rate'):.2f} | {lmean('eval_coin_rate'):.2f}"
            if final is not None
            else f"none (partial) | | | {mean_std(np.nanmax(c['ret'][:, 1:], 1))} | | | "
        )
        lines.append(
            f"| {ups} | {c['updates']:.0f} | {n_it} | {c['done']}/{len(SEEDS)} "
            f"| {mean_std(c['ret'][:, common])} | {fin} "
            f"| {np.mean(c['it_s']):.0f} | {c['ms_update']:.1f} "
            f"| {pmean('saturation'):.2f} | {pmean('unit_std'):.3f} | {pmean('dqda_sign'):.2f} "
            f"| {lmean('q_pred'):.1f} / {lmean('discounted_return'):.1f} |"
        )
    # Fig. 4's DDPG run of seeds 0-4 (the same trials at 0.03, to float32 rounding): 50 iterations
    ev = [int(r["iteration"]) for r in fig4[SEEDS[0]] if r["eval_return"] != ""]
    f4 = np.array(
        [[number(r["eval_return"]) for r in fig4[s] if r["eval_return"] != ""] for s in SEEDS]
    )
    f4_coin = [
        [number(r["eval_coin_rate"]) for r in fig4[s] if r["eval_return"] != ""] for s in SEEDS
    ]
    f4_s = [len(SEEDS) * number(r["seconds"]) for r in fig4[SEEDS[0]][1:]]
    f4_wall = np.concatenate([[0.0], np.cumsum(f4_s)])[ev] / 60
    label = "0.03, Fig. 4's run of seeds 0-4 (1000 ep.)"
    for ax, x, y in ((ax_it, ev, f4), (ax_wall, f4_wall, f4), (ax_coin, ev, np.array(f4_coin))):
        ax.plot(x, y.T, color="k", lw=0.5, alpha=0.4, ls="--")
        ax.plot(x, y.mean(0), color="k", lw=1.5, ls="--", marker="o", ms=3, label=label)
    f4_last = {s: fig4[s][-1] for s in SEEDS}
    f4_updates = np.mean([number(r["updates"]) for m in fig4.values() for r in m[1:]])
    f4_ms = 1000 * sum(number(r["update_seconds"]) for r in fig4[SEEDS[0]][1:])
    f4_ms /= f4_updates * (len(fig4[SEEDS[0]]) - 1)

    def f4_mean(key):
        return np.mean([number(r[key]) for r in f4_last.values()])

    lines.append(
        f"| 0.03 (Fig. 4's run of seeds 0-4) | {f4_updates:.0f} | {ev[-1]} | 5/5 | "
        f"| {ev[-1]}: {mean_std(f4[:, -1])} | {iqm(f4[:, -1].tolist()):.0f} "
        f"| {f4[:, -1].min():.0f} / {f4[:, -1].max():.0f} | | {mean_std(f4[:, 1:].max(1))} "
        f"| {f4_mean('eval_delivery_rate'):.2f} | {f4_mean('eval_coin_rate'):.2f} "
        f"| {np.mean(f4_s):.0f} | {f4_ms:.1f} | | | "
        f"| {f4_mean('q_pred'):.1f} / {f4_mean('discounted_return'):.1f} |"
    )
    for ax in (ax_it, ax_wall):
        ax.axhline(START_RETURN, color="gray", ls=":", lw=1)
        ax.set(ylabel="noise-free return (lines: 50 ep.; dots: 1000 ep.)")
    ax_it.set(xlabel="iteration (25,000 env steps a trial)", xlim=(-0.3, 10.3))
    ax_wall.set(xlabel="wall time of the 5-trial lockstep run (min; machine load differs by run)")
    ax_coin.set(xlabel="iteration", ylabel="coin rate", ylim=(-0.02, 1.02), xlim=(-0.3, 10.3))
    ax_sat.set(
        xlabel="iteration",
        ylabel="actor saturation (|unit action| > 0.99)",
        ylim=(-0.02, 1.02),
        xlim=(-0.3, 10.3),
    )
    ax_it.legend(fontsize=7, loc="lower right")
    fig.suptitle(
        "DDPG on pixelworld, seeds 0-4 in lockstep: thin = seed, thick = mean; "
        f"dotted: the REPS start's {START_RETURN:.0f}",
        fontsize=10,
    )
    write_table_and_figure(OUT, lines, fig)


if __name__ == "__main__":
    if sys.argv[1] == "run":
        run(sys.argv[2], int(sys.argv[3]))
    else:
        report()
