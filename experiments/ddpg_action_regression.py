"""DDPG's collapse: which way does the data say the action helps? Iteration 1's batch of seeds
0-4 (the untrained actor plus OU noise, as in ddpg_diagnosis.py's runs), each seed's ridge
regression (1e-3) of the one-step reward and of the (undiscounted) return to go on
(observation / 20, unit action, 1), first-episode steps; prints the two action coefficients.

    OMP_NUM_THREADS=1 .venv/bin/python experiments/ddpg_action_regression.py
"""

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

cfg = diag.config([])
cpu = torch.device("cpu")
task = make_task(cfg.task, cpu)
seeds = diag.SEEDS
env = TransformedEnv(task.make_env(25 * len(seeds), seeds), InitTracker())
learner = ddpg.make_lockstep_learner(cfg.baseline, seeds, 441, env.action_spec_unbatched, cpu)
collector = make_collector(env, learner.exploration, 25000 * len(seeds))
batch = next(iter(collector))
collector.shutdown()
box = ddpg.ActionBox(env.action_spec_unbatched)
for seed, block in zip(seeds, batch.split(25), strict=True):
    steps = episode_batch(block, task.success_keys, "first").samples
    unit = box.to_unit(steps["action"])
    x = torch.cat([steps["observation"] / diag.PIXEL_SCALE, unit, torch.ones(len(unit), 1)], 1)
    x = x.double()
    gram = x.T @ x + 1e-3 * torch.eye(x.shape[1], dtype=x.dtype)
    for name, y in (("reward", steps["next", "reward"]), ("return_to_go", steps["return_to_go"])):
        beta = torch.linalg.solve(gram, x.T @ y.squeeze(-1).double())
        coefficients = [round(v, 3) for v in beta[441:443].tolist()]
        print(f"seed {seed} {name}: action coefficients {coefficients}")
