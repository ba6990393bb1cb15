"""Seed 0, pixelworld: how saturated the actor is on iteration 1's states after that iteration's
updates: python experiments/ddpg_actor_saturation.py UPDATES_PER_STEP"""

import sys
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
with initialize_config_dir(
    config_dir=str(Path(__file__).resolve().parents[1] / "conf"), version_base="1.3"
):
    cfg = compose("config", overrides=["baseline=ddpg", f"baseline.updates_per_step={sys.argv[1]}"])
cpu = torch.device("cpu")
task = make_task(cfg.task, cpu)
b = cfg.baseline
env = TransformedEnv(task.make_env(25, 0), InitTracker())
L = ddpg.make_lockstep_learner(b, [0], 441, env.action_spec_unbatched, cpu)
col = make_collector(env, L.exploration, 25000)
buf = ddpg.make_replay_buffer(b, 50 * 25000, cpu, 0, True)
batch = next(iter(col))
tr = episode_batch(batch, task.success_keys, "first").samples.select(*ddpg.TRANSITION_KEYS)
buf.extend(tr)
L.train([buf], [round(b.updates_per_step * tr.numel())])
with torch.no_grad():
    action = L.actor.module(batch.get("observation").reshape(1, -1, 441))[0]
    unit = ddpg.ActionBox(env.action_spec_unbatched).to_unit(action)  # tanh of the last layer
print(
    sys.argv[1],
    "fraction |tanh| > 0.99 per action dim:",
    (unit.abs() > 0.99).float().mean(0).tolist(),
    "mean unit action:",
    unit.mean(0).tolist(),
    "std:",
    unit.std(0).tolist(),
)
col.shutdown()
