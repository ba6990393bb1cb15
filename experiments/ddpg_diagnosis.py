"""Why DDPG's actor saturates at a corner of pixelworld's action box.

A short diagnosis (5 seeds in lockstep, a few iterations), not Fig. 4. Each candidate changes one
thing against the default ``baseline=ddpg`` on ``task=pixelworld`` (conf/baseline/ddpg.yaml,
rwdr/baselines/ddpg.py: TorchRL's DDPGLoss / SoftUpdate / OU module, K trials vmapped):

    OMP_NUM_THREADS=1 .venv/bin/python experiments/ddpg_diagnosis.py run CANDIDATE [ITERATIONS]
    .venv/bin/python experiments/ddpg_diagnosis.py report      # table.md + curves.png

Each iteration is the training loop of ``rwdr.baselines.ddpg_lockstep`` (``DDPGIteration``) (collect
25 x 1000 steps a trial with OU noise, each row's first episode into the replay buffer,
``round(updates_per_step * transitions)`` updates), followed by diagnostics on that iteration's
states (a fixed 2,000-state subsample of each trial's batch) with the updated networks:

* ``saturation``: fraction of (state, action dim) with |unit action| > 0.99 (unit: the box's
  normalised coordinates, tanh's output);
* ``pretanh``: mean |pre-tanh actor output|; ``unit_std``: std of the unit action across the
  states (mean over dims; 0: the same action in every state; not in the runs made before it);
* ``dqda_mean`` / ``dqda_sign``: the critic's dQ/da (unit coordinates) at the actor's action,
  its mean over states and action dims, and the fraction of (state, dim) whose sign equals the
  sign of that dim's mean over states (1: every state pushes the same way, i.e. to a corner);
* ``q_pred`` / ``mc_return``: the critic's Q of the taken actions against the discounted
  Monte-Carlo return (first-episode steps; ``rwdr.baselines.ddpg.critic_check``);
* ``eval_return``: the noise-free actor on ``EVAL_EPISODES`` episodes a trial (seeded as the
  runs' evaluation; fewer than the 1000 of a run, so noisier), ``train_return`` the noisy
  first episodes of the iteration.

Results go to docs/results/ddpg_diagnosis/runs/CANDIDATE.csv (one row per seed and iteration).
"""

from __future__ import annotations

import csv
import sys
import time
from pathlib import Path

import torch

torch.set_num_threads(1)
from hydra import compose, initialize_config_dir  # noqa: E402
from results_files import read_rows, write_table_and_figure  # noqa: E402
from torchrl.envs import InitTracker, TransformedEnv  # noqa: E402

from rwdr.baselines import ddpg  # noqa: E402
from rwdr.builders import EVAL_SEED_OFFSET, make_collector  # noqa: E402
from rwdr.config import register_configs  # noqa: E402
from rwdr.evaluate import evaluate_trials  # noqa: E402
from rwdr.refit import episode_batch  # noqa: E402
from rwdr.tasks import make_task  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
OUT = ROOT / "docs/results/ddpg_diagnosis"
SEEDS = [0, 1, 2, 3, 4]
EVAL_EPISODES = 50
PROBE_STATES = 2000
COMPARE_AT = 4  # the table's iteration
PIXEL_SCALE = 20.0  # pixelworld's largest |image code| (coin_value)


class InvertGradients(torch.autograd.Function):
    """Hausknecht & Stone (2016), Sec. 4.3.3, on the unit action p in [-1, 1]: the actor's
    action gradient is scaled by (1 - p) / 2 where it would increase p and by (p + 1) / 2 where
    it would decrease it (and reversed outside the box). Identity forward."""

    generate_vmap_rule = True

    @staticmethod
    def forward(p):
        return p.clone()

    @staticmethod
    def setup_context(ctx, inputs, output):
        ctx.save_for_backward(inputs[0])

    @staticmethod
    def backward(ctx, g):
        (p,) = ctx.saved_tensors
        up = g < 0  # gradient descent on the loss -Q moves p along -g
        return torch.where(up, g * (1 - p) / 2, g * (p + 1) / 2)


def patch_pixel_scale():
    """Input scaling: both networks read observation / PIXEL_SCALE (codes in [-0.5, 1])."""
    actor_forward, critic_forward = ddpg.ActorNet.forward, ddpg.CriticNet.forward
    ddpg.ActorNet.forward = lambda self, o: actor_forward(self, o / PIXEL_SCALE)
    ddpg.CriticNet.forward = lambda self, o, a: critic_forward(self, o / PIXEL_SCALE, a)


class InputNorm:
    """Per-feature standardisation of the state input in both networks, with the mean and
    variance of every observation collected so far (updated after each collection, before the
    updates, and fixed during them): batch normalisation of the state input (Lillicrap et al.,
    Sec. 7, low-dimensional case) in its evaluation-mode form, without its learned affine
    (the first layer's weights and bias can take that role). A feature of variance below
    ``MIN_VARIANCE`` (never seen to change) is only centred; values are clipped to
    +-``CLIP`` (Stable-Baselines3's VecNormalize default), since a pixel lit once in 25,000
    frames would otherwise be hundreds of standard deviations out. The statistics pool the 5
    trials' batches (their states come from the same start distribution)."""

    MIN_VARIANCE = 1e-6
    CLIP = 10.0
    count = 0
    mean: torch.Tensor | float = 0.0
    std: torch.Tensor | float = 1.0
    total: torch.Tensor | float = 0.0  # per-feature sums over every state seen, float64
    total_sq: torch.Tensor | float = 0.0

    @classmethod
    def update(cls, observation: torch.Tensor) -> None:
        x = observation.reshape(-1, observation.shape[-1]).double()
        cls.count += x.shape[0]
        cls.total = cls.total + x.sum(0)
        cls.total_sq = cls.total_sq + (x * x).sum(0)
        mean = cls.total / cls.count
        var = (cls.total_sq / cls.count - mean * mean).clamp_min(0)
        cls.mean = mean.float()
        cls.std = torch.where(var > cls.MIN_VARIANCE, var.sqrt(), torch.ones_like(var)).float()

    @classmethod
    def apply(cls, observation: torch.Tensor) -> torch.Tensor:
        return ((observation - cls.mean) / cls.std).clamp(-cls.CLIP, cls.CLIP)


def patch_input_norm():
    """Both networks read ``InputNorm.apply(observation)``; identity until the first batch."""
    actor_forward, critic_forward = ddpg.ActorNet.forward, ddpg.CriticNet.forward
    ddpg.ActorNet.forward = lambda self, o: actor_forward(self, InputNorm.apply(o))
    ddpg.CriticNet.forward = lambda self, o, a: critic_forward(self, InputNorm.apply(o), a)


def patch_invert_gradients():
    """Linear actor output (no tanh) with inverting gradients; the env gets it clamped to the
    box (the OU module projects onto the spec as well)."""

    def forward(self, observation):
        z = self.body(observation)
        unit = InvertGradients.apply(z) if torch.is_grad_enabled() else z.clamp(-1, 1)
        return self.box.to_box(unit)

    ddpg.ActorNet.forward = forward


# name: (config overrides, patch or None, what it changes)
CANDIDATES = {
    "default": ([], None, "conf/baseline/ddpg.yaml as is"),
    "no_weight_decay": (["baseline.critic_weight_decay=0"], None, "critic L2 weight decay 0"),
    "pixel_scale": ([], patch_pixel_scale, "observations / 20 in actor and critic"),
    "tau_0.01": (["baseline.tau=0.01"], None, "soft target update tau 0.01"),
    "invert_gradients": ([], patch_invert_gradients, "linear actor output, inverting gradients"),
    "ou_sigma_0.1": (["baseline.ou_sigma=0.1"], None, "OU sigma 0.1 of the half-width"),
    "replay_all": ([], None, "every collected transition into the replay, not first episodes"),
    "input_norm": ([], patch_input_norm, "state input standardised by its running statistics"),
    # the way back from the box's edge kept open (inverting gradients) and the critic given 10x
    # the updates to learn a state-dependent slope before the actor has followed a constant one
    "invert_gradients_ups_0.3": (
        ["baseline.updates_per_step=0.3"],
        patch_invert_gradients,
        "inverting gradients, 0.3 updates a step",
    ),
    # the budget (experiments/ddpg_budget.py), here only for the probes: 2,500 updates an iteration
    "ups_0.1": (["baseline.updates_per_step=0.1"], None, "0.1 updates a step instead of 0.03"),
}


def config(overrides):
    register_configs()
    with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base="1.3"):
        return compose("config", overrides=["task=pixelworld", "baseline=ddpg", *overrides])


def probe(learner, observation):
    """[K, S, 441] states -> saturation, |pre-tanh|, dQ/da statistics per trial."""
    actors, critics = learner.actor.module, learner.critic.module
    box = ddpg.ActionBox(learner.actor.spec["action"]).to(observation.device)

    def pre_tanh(params, obs):
        with params.to_module(actors.base):
            return actors.base.body(obs)

    with torch.no_grad():
        z = torch.vmap(pre_tanh)(actors.params, observation)
        unit = box.to_unit(actors(observation)).clamp(-1, 1)
    unit = unit.detach().requires_grad_(True)
    q = critics(observation, box.to_box(unit))
    (dqda,) = torch.autograd.grad(q.sum(), unit)  # [K, S, a]: states are independent
    mean_sign = torch.sign(dqda.mean(1, keepdim=True))
    return {
        "saturation": (unit.abs() > 0.99).float().mean((1, 2)),
        "pretanh": z.abs().mean((1, 2)),
        "unit_mean_0": unit.detach()[..., 0].mean(1),
        "unit_mean_1": unit.detach()[..., 1].mean(1),
        "unit_std": unit.detach().std(1).mean(-1),  # across states: 0 = one action everywhere
        "dqda_mean_0": dqda[..., 0].mean(1),
        "dqda_mean_1": dqda[..., 1].mean(1),
        "dqda_abs": dqda.abs().mean((1, 2)),
        "dqda_sign": (torch.sign(dqda) == mean_sign).float().mean((1, 2)),
    }


def run(name: str, iterations: int) -> None:
    overrides, patch, _ = CANDIDATES[name]
    if patch is not None:
        patch()
    cfg = config(overrides)
    b = cfg.baseline
    cpu = torch.device("cpu")
    task = make_task(cfg.task, cpu)
    k, rows = len(SEEDS), task.episodes
    if b.flush_denormal:
        torch.set_flush_denormal(True)
    train_env = TransformedEnv(task.make_env(k * rows, list(SEEDS)), InitTracker())
    eval_env = task.make_env(k * EVAL_EPISODES, [s + EVAL_SEED_OFFSET for s in SEEDS])
    learner = ddpg.make_lockstep_learner(
        b, SEEDS, task.n_features, train_env.action_spec_unbatched, cpu
    )
    frames = rows * task.horizon
    collector = make_collector(train_env, learner.exploration, k * frames)
    capacity = min(b.buffer_size, iterations * frames)
    compact = ddpg.compacts_observations(b, cfg.task, train_env.observation_spec["observation"])
    buffers = [ddpg.make_replay_buffer(b, capacity, cpu, s, compact) for s in SEEDS]
    warmup = max(b.batch_size, b.warmup_steps)
    probe_index = torch.randperm(frames, generator=torch.Generator().manual_seed(0))[:PROBE_STATES]
    OUT.joinpath("runs").mkdir(parents=True, exist_ok=True)
    path = OUT / "runs" / f"{name}.csv"
    writer = None
    with path.open("w", newline="") as f:
        start = evaluate_trials(eval_env, learner.policy, task.horizon, k, task.success_keys)
        for seed, ev in zip(SEEDS, start, strict=True):
            print(name, seed, 0, "eval", round(ev["return"], 1), flush=True)
        for iteration, batch in enumerate(collector, start=1):
            tick = time.perf_counter()
            blocks = batch.split(rows)
            if name == "input_norm":  # the collected states' statistics, as BN's running ones
                InputNorm.update(batch.get("observation"))
            episodes = [episode_batch(bl, task.success_keys, task.refit_episodes) for bl in blocks]
            counts = []
            for buffer, block, trial in zip(buffers, blocks, episodes, strict=True):
                if name == "replay_all":
                    transitions = block.reshape(-1).select(*ddpg.TRANSITION_KEYS)
                else:
                    transitions = trial.samples.select(*ddpg.TRANSITION_KEYS)
                buffer.extend(transitions)
                # the same number of updates as the default (first-episode transitions)
                n = round(b.updates_per_step * trial.samples.numel())
                counts.append(0 if len(buffer) < warmup else n)
            stats = learner.train(buffers, counts)
            update_s = time.perf_counter() - tick
            obs = batch.get("observation").reshape(k, frames, -1)[:, probe_index]
            probes = probe(learner, obs)
            with torch.no_grad():
                q = learner.q(batch.get("observation"), batch.get("action"))
            evals = evaluate_trials(eval_env, learner.policy, task.horizon, k, task.success_keys)
            seconds = time.perf_counter() - tick
            for j, seed in enumerate(SEEDS):
                check = ddpg.critic_check(q.split(rows)[j], blocks[j], b.gamma)
                row = {
                    "candidate": name,
                    "seed": seed,
                    "iteration": iteration,
                    "start_eval_return": start[j]["return"],
                    "eval_return": evals[j]["return"],
                    **{f"eval_{m}": v for m, v in evals[j].items() if m != "return"},
                    "train_return": episodes[j].episode_returns.mean().item(),
                    **{key: v[j].item() for key, v in probes.items()},
                    "q_pred": check["q_pred"],
                    "mc_return": check["discounted_return"],
                    "critic_loss": stats[j].get("critic_loss"),
                    "updates": counts[j],
                    "update_seconds": update_s,
                    "iteration_seconds": seconds,
                }
                if writer is None:
                    writer = csv.DictWriter(f, fieldnames=list(row))
                    writer.writeheader()
                writer.writerow(row)
                print(
                    name, seed, iteration, f"eval {row['eval_return']:.1f}",
                    f"sat {row['saturation']:.2f} |z| {row['pretanh']:.2f}",
                    f"dqda {row['dqda_mean_0']:.3g},{row['dqda_mean_1']:.3g}",
                    f"sign {row['dqda_sign']:.2f}",
                    f"q {row['q_pred']:.1f}/{row['mc_return']:.1f} {seconds:.0f}s",
                    flush=True,
                )  # fmt: skip
            f.flush()
            if iteration >= iterations:
                break
    collector.shutdown()


def iqm(values):
    v = sorted(values)
    n = len(v)
    lo, hi = n // 4, n - n // 4
    return sum(v[lo:hi]) / (hi - lo)


def report() -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    runs = {}
    for name in CANDIDATES:
        path = OUT / "runs" / f"{name}.csv"
        if path.exists():
            runs[name] = read_rows(path)
    lines = [
        f"Each candidate at iteration {COMPARE_AT} (or its last, if fewer); seeds 0-4.",
        "",
        "| candidate | change | iteration | start eval | eval mean | eval IQM "
        "| eval mean per iteration "
        "| saturation | mean pre-tanh | action std across states "
        "| dQ/da sign agreement | Q / MC return |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.6))
    for name, rows in runs.items():
        what = CANDIDATES[name][2]
        at = min(COMPARE_AT, max(int(r["iteration"]) for r in rows))
        final = [r for r in rows if int(r["iteration"]) == at]

        def col(key, rs=final):
            return [float(r[key]) for r in rs]

        def mean(xs):
            return sum(xs) / len(xs)

        its = sorted({int(r["iteration"]) for r in rows})
        start = mean(col("start_eval_return"))
        ret = [start] + [
            mean(col("eval_return", [r for r in rows if int(r["iteration"]) == i])) for i in its
        ]
        sat = [mean(col("saturation", [r for r in rows if int(r["iteration"]) == i])) for i in its]
        std = f"{mean(col('unit_std')):.3f}" if final[0].get("unit_std") else "n/m"
        lines.append(
            f"| {name} | {what} | {at} | {start:.0f} "
            f"| {mean(col('eval_return')):.0f} | {iqm(col('eval_return')):.0f} "
            f"| {', '.join(f'{x:.0f}' for x in ret[1:])} "
            f"| {mean(col('saturation')):.2f} | {mean(col('pretanh')):.2f} "
            f"| {std} "
            f"| {mean(col('dqda_sign')):.2f} "
            f"| {mean(col('q_pred')):.1f} / {mean(col('mc_return')):.1f} |"
        )
        axes[0].plot([0, *its], ret, marker=".", label=name)
        axes[1].plot(its, sat, marker=".", label=name)
    axes[0].axhline(-637, color="gray", ls=":", lw=1)
    axes[0].set(xlabel="iteration", ylabel=f"eval return (mean of 5 seeds, {EVAL_EPISODES} ep.)")
    axes[1].set(xlabel="iteration", ylabel="saturation (|unit action| > 0.99)", ylim=(-0.02, 1.02))
    axes[1].legend(fontsize=7)
    write_table_and_figure(OUT, lines, fig)


if __name__ == "__main__":
    if sys.argv[1] == "run":
        run(sys.argv[2], int(sys.argv[3]) if len(sys.argv) > 3 else 8)
    else:
        report()
