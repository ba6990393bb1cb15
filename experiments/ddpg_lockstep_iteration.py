"""One DDPG iteration per trial at K trials in lockstep (pixelworld, default DDPG config, one
thread): python experiments/ddpg_lockstep_iteration.py K [REFERENCE_UPDATES]"""

import json
import resource
import sys
import time
from pathlib import Path

import torch
from hydra import compose, initialize_config_dir
from torchrl.envs import InitTracker, TransformedEnv

from rwdr.baselines import ddpg
from rwdr.builders import make_collector
from rwdr.config import register_configs
from rwdr.refit import episode_batch
from rwdr.tasks import make_task

torch.set_num_threads(1)

register_configs()
K = int(sys.argv[1])
ref_updates = int(sys.argv[2]) if len(sys.argv) > 2 else 0
with initialize_config_dir(
    config_dir=str(Path(__file__).resolve().parents[1] / "conf"), version_base="1.3"
):
    cfg = compose("config", overrides=["baseline=ddpg"])
b = cfg.baseline
cpu = torch.device("cpu")
task = make_task(cfg.task, cpu)
seeds = list(range(K))
rows = task.episodes
env = TransformedEnv(task.make_env(K * rows, ddpg.lockstep_seed(seeds)), InitTracker())
learner = ddpg.make_lockstep_learner(b, seeds, task.n_features, env.action_spec_unbatched, cpu)
frames = rows * task.horizon
collector = make_collector(env, learner.exploration, K * frames)
compact = ddpg.compacts_observations(b, cfg.task, env.observation_spec["observation"])
buffers = [
    ddpg.make_replay_buffer(b, min(b.buffer_size, cfg.iterations * frames), cpu, s, compact)
    for s in seeds
]
t0 = time.perf_counter()
batch = next(iter(collector))
t1 = time.perf_counter()
blocks = batch.split(rows)
counts = []
for buffer, block in zip(buffers, blocks, strict=True):
    tr = episode_batch(block, task.success_keys, "first").samples.select(*ddpg.TRANSITION_KEYS)
    buffer.extend(tr)
    counts.append(round(b.updates_per_step * tr.numel()))
t2 = time.perf_counter()
learner.train(buffers, counts)
t3 = time.perf_counter()
with torch.no_grad():
    q = learner.q(batch.get("observation"), batch.get("action"))
checks = [ddpg.critic_check(qk, bk, b.gamma) for qk, bk in zip(q.split(rows), blocks, strict=True)]
t4 = time.perf_counter()
collector.shutdown()
out = {
    "K": K,
    "counts": counts,
    "collect_s": t1 - t0,
    "replay_s": t2 - t1,
    "updates_s": t3 - t2,
    "critic_check_s": t4 - t3,
    "iteration_s": t4 - t0,
    "iteration_per_trial_s": (t4 - t0) / K,
    "updates_per_trial_s": (t3 - t2) / K,
    "ms_per_update_per_trial": 1000 * (t3 - t2) / sum(counts),
    "max_rss_gb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1e6,
}
if ref_updates:  # a single run's learner (K = 1) on the same buffer, for reference
    single = ddpg.make_lockstep_learner(b, [0], task.n_features, env.action_spec_unbatched, cpu)
    t5 = time.perf_counter()
    single.train(buffers[:1], [ref_updates])
    out["single_learner_ms_per_update"] = 1000 * (time.perf_counter() - t5) / ref_updates
print(json.dumps(out), flush=True)
