"""Issue 25 item 2: DDPG's budget on pixelworld, ``baseline.updates_per_step`` against return.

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

from rwdr import train  # noqa: E402
from rwdr.baselines import ddpg  # noqa: E402
from rwdr.builders import EVAL_SEED_OFFSET  # noqa: E402
from rwdr.evaluate import evaluate_trials  # noqa: E402
from rwdr.tasks import make_task  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
OUT = ROOT / "docs/results/ddpg_budget"
SEEDS = [0, 1, 2, 3, 4]
# Every setting starts from the same actors (seeded as the single runs), so the untrained
# actors' 1000-episode evaluation (row 0) is made once, in this setting's run, and shared.
START_EVAL_IN = "0.03"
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
    build, batch_of = ddpg.make_lockstep_learner, ddpg.episode_batch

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

    ddpg.make_lockstep_learner = make_lockstep_learner
    ddpg.episode_batch = episode_batch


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


def read(path: Path) -> list[dict]:
    return list(csv.DictReader(path.open())) if path.exists() else []


def num(x):
    return float(x) if x not in ("", None) else math.nan


def report() -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    row0 = {
        s: read(OUT / "runs" / f"ups_{START_EVAL_IN}" / f"seed={s}" / "metrics.csv")[0]
        for s in SEEDS
    }
    start = {s: num(r["eval_return"]) for s, r in row0.items()}
    start_coin = {s: num(r["eval_coin_rate"]) for s, r in row0.items()}
    settings = sorted((p for p in (OUT / "runs").glob("ups_*")), key=lambda p: float(p.name[4:]))
    fig, axes = plt.subplots(2, 2, figsize=(11, 7.5))
    (ax_it, ax_wall), (ax_coin, ax_sat) = axes
    lines = [
        "| updates a step | updates an iteration (a trial) | iterations | finished | "
        "start eval | final eval (1000 ep.) mean ± std | IQM | min / max | best eval mean ± std "
        "| final delivery | final coin | s an iteration (5 trials) | ms an update a trial "
        "| saturation (last) | action std across states | dQ/da sign agreement "
        "| Q / MC return |",
        "|" + "---|" * 17,
    ]
    for color, run_dir in zip(
        plt.rcParams["axes.prop_cycle"].by_key()["color"], settings, strict=False
    ):
        ups = run_dir.name[4:]
        metrics = {s: read(run_dir / f"seed={s}" / "metrics.csv") for s in SEEDS}
        probes = read(run_dir / "probes.csv")
        done = sum((run_dir / f"seed={s}" / "summary.json").exists() for s in SEEDS)
        n_it = min(max((int(r["iteration"]) for r in m), default=0) for m in metrics.values())
        if n_it == 0:
            continue
        probe_s = {int(r["iteration"]): num(r["probe_seconds"]) for r in probes}
        # lockstep wall time of each iteration: K trials' shares, the probes taken out
        it_s = [
            len(SEEDS) * num(r["seconds"]) - probe_s.get(int(r["iteration"]), 0.0)
            for r in metrics[SEEDS[0]]
            if 1 <= int(r["iteration"]) <= n_it
        ]
        wall = np.concatenate([[0.0], np.cumsum(it_s)]) / 60
        p_ret = np.full((len(SEEDS), n_it + 1), np.nan)
        p_coin, p_sat = p_ret.copy(), p_ret.copy()
        evals = {}  # iteration -> [5] 1000-episode eval returns
        last = {}
        for j, s in enumerate(SEEDS):
            for r in metrics[s]:
                i = int(r["iteration"])
                if 1 <= i <= n_it and r["eval_return"] != "":
                    evals.setdefault(i, [None] * len(SEEDS))[j] = num(r["eval_return"])
                if i == n_it:
                    last[s] = r
            # row 0, the untrained actors (1000 episodes), shared by the settings
            evals.setdefault(0, [None] * len(SEEDS))[j] = start[s]
            p_ret[j, 0], p_coin[j, 0] = start[s], start_coin[s]
        for r in probes:
            i, j = int(r["iteration"]), SEEDS.index(int(r["seed"]))
            if i <= n_it:
                p_ret[j, i], p_coin[j, i] = num(r["eval50_return"]), num(r["eval50_coin_rate"])
                p_sat[j, i] = num(r["saturation"])
        its = np.arange(n_it + 1)
        label = f"{ups} updates a step"
        for ax, x, y in ((ax_it, its, p_ret), (ax_wall, wall, p_ret), (ax_coin, its, p_coin)):
            ax.plot(x, y.T, color=color, lw=0.5, alpha=0.5)
            ax.plot(x, np.nanmean(y, 0), color=color, lw=2, label=label)
        ax_sat.plot(its[1:], p_sat[:, 1:].T, color=color, lw=0.5, alpha=0.5)
        ax_sat.plot(its[1:], np.nanmean(p_sat[:, 1:], 0), color=color, lw=2, label=label)
        ev_its = sorted(i for i, v in evals.items() if None not in v)
        for ax, x in ((ax_it, its), (ax_wall, wall)):
            ax.plot(
                [x[i] for i in ev_its], [np.mean(evals[i]) for i in ev_its], "o", color=color, ms=6
            )
        final = np.array(evals[ev_its[-1]]) if ev_its and ev_its[-1] == n_it else None
        best = np.max([evals[i] for i in ev_its if i > 0], 0) if len(ev_its) > 1 else None
        pr_last = [r for r in probes if int(r["iteration"]) == n_it]

        def pmean(key, rows=pr_last):
            return np.mean([num(r[key]) for r in rows]) if rows else math.nan

        updates = np.mean([num(r["updates"]) for m in metrics.values() for r in m[1 : n_it + 1]])
        upd_s = [num(r["update_seconds"]) for r in metrics[SEEDS[0]][1 : n_it + 1]]
        ms_update = 1000 * (np.sum(upd_s) - np.sum(list(probe_s.values())[:n_it]) / len(SEEDS))
        ms_update /= updates * n_it
        fin = (
            f"{final.mean():.0f} ± {final.std():.0f} | {iqm(final.tolist()):.0f} "
            f"| {final.min():.0f} / {final.max():.0f}"
            if final is not None
            else "n/a | n/a | n/a"
        )
        lines.append(
            f"| {ups} | {updates:.0f} | {n_it} | {done}/{len(SEEDS)} "
            f"| {np.mean(evals[0]):.0f} | {fin} "
            f"| {best.mean():.0f} ± {best.std():.0f} "
            f"| {np.mean([num(r['eval_delivery_rate']) for r in last.values()]):.2f} "
            f"| {np.mean([num(r['eval_coin_rate']) for r in last.values()]):.2f} "
            f"| {np.mean(it_s):.0f} | {ms_update:.1f} "
            f"| {pmean('saturation'):.2f} | {pmean('unit_std'):.3f} | {pmean('dqda_sign'):.2f} "
            f"| {np.mean([num(r['q_pred']) for r in last.values()]):.1f} / "
            f"{np.mean([num(r['discounted_return']) for r in last.values()]):.1f} |"
        )
    for ax in (ax_it, ax_wall):
        ax.axhline(START_RETURN, color="gray", ls=":", lw=1)
        ax.set(ylabel="noise-free return (lines: 50 ep., dots: 1000 ep. mean)")
    ax_it.set(xlabel="iteration (25,000 env steps a trial)")
    ax_wall.set(xlabel="wall time of the 5-trial lockstep run (min, one core, shared machine)")
    ax_coin.set(xlabel="iteration", ylabel="coin rate (50 ep.)", ylim=(-0.02, 1.02))
    ax_sat.set(
        xlabel="iteration", ylabel="actor saturation (|unit action| > 0.99)", ylim=(-0.02, 1.02)
    )
    ax_it.legend(fontsize=8)
    fig.suptitle("DDPG on pixelworld, 5 seeds in lockstep: thin = seed, thick = mean", fontsize=10)
    fig.tight_layout()
    fig.savefig(OUT / "curves.png", dpi=110)
    (OUT / "table.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    if sys.argv[1] == "run":
        run(sys.argv[2], int(sys.argv[3]))
    else:
        report()
