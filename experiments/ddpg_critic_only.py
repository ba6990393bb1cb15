"""DDPG's collapse: the critic alone (actor frozen at its init) on iteration 1's replay, seeds 0-4
in lockstep: does its dQ/da become state-dependent with more updates?

    OMP_NUM_THREADS=1 .venv/bin/python experiments/ddpg_critic_only.py WEIGHT_DECAY UPDATES [TAU]

Prints, every UPDATES / 4 updates, the critic's dQ/da (unit action coordinates) at the actor's
action, averaged over 2,000 of the batch's states and the 5 seeds, the fraction of (state, dim)
whose sign is that dim's mean sign (1: the same push on every state), and the mean Q of the
taken actions against the discounted Monte-Carlo return (the actor learns at lr 1e-30)."""

import sys

import torch

torch.set_num_threads(1)
from torchrl.envs import InitTracker, TransformedEnv  # noqa: E402

sys.path.insert(0, __file__.rsplit("/", 1)[0])
import ddpg_diagnosis as diag  # noqa: E402

from rwdr.baselines import ddpg  # noqa: E402
from rwdr.builders import make_collector  # noqa: E402
from rwdr.refit import episode_batch  # noqa: E402
from rwdr.tasks import make_task  # noqa: E402

torch.set_flush_denormal(True)
wd, updates = sys.argv[1], int(sys.argv[2])
tau = sys.argv[3] if len(sys.argv) > 3 else "0.001"
cfg = diag.config(
    [f"baseline.critic_weight_decay={wd}", "baseline.actor_lr=1e-30", f"baseline.tau={tau}"]
)
cpu = torch.device("cpu")
task = make_task(cfg.task, cpu)
b, seeds = cfg.baseline, diag.SEEDS
env = TransformedEnv(task.make_env(25 * len(seeds), seeds), InitTracker())
learner = ddpg.make_lockstep_learner(b, seeds, 441, env.action_spec_unbatched, cpu)
collector = make_collector(env, learner.exploration, 25000 * len(seeds))
batch = next(iter(collector))
collector.shutdown()
buffers = [ddpg.make_replay_buffer(b, 25000, cpu, s, True) for s in seeds]
for buffer, block in zip(buffers, batch.split(25), strict=True):
    samples = episode_batch(block, task.success_keys, "first").samples
    buffer.extend(samples.select(*ddpg.TRANSITION_KEYS))
obs = batch["observation"].reshape(len(seeds), 25000, 441)[:, : diag.PROBE_STATES]
for step in range(5):
    p = diag.probe(learner, obs)
    with torch.no_grad():
        q = learner.q(batch.get("observation"), batch.get("action"))
    checks = [
        ddpg.critic_check(qk, bk, b.gamma)
        for qk, bk in zip(q.split(25), batch.split(25), strict=True)
    ]
    print(
        f"wd {wd} tau {tau} updates {step * updates // 4}",
        f"dQ/da {p['dqda_mean_0'].mean():.4f},{p['dqda_mean_1'].mean():.4f}",
        f"|dQ/da| {p['dqda_abs'].mean():.4f} sign agreement {p['dqda_sign'].mean():.3f}",
        f"(per seed {[round(x, 3) for x in p['dqda_sign'].tolist()]})",
        f"Q {sum(c['q_pred'] for c in checks) / 5:.1f}",
        f"MC {sum(c['discounted_return'] for c in checks) / 5:.1f}",
        flush=True,
    )
    if step < 4:
        learner.train(buffers, [updates // 4] * len(seeds))
