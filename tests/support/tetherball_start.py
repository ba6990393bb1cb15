"""The imitation start of ``task=tetherball`` with ``reducer=none``, as ``python -m rwdr.train``
builds it (seed 0), and its noise-free return rate on fixed turns."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch


def imitation_start(turns: int, *overrides: str):
    """(the start's head, its noise-free return rate on ``turns`` fixed turns) for
    ``task=tetherball reducer=none task.nthread=1 seed=0`` plus ``overrides``."""
    from hydra import compose, initialize_config_dir

    from rwdr.builders import build_learner, seed_everything
    from rwdr.config import register_configs
    from rwdr.tasks import make_task

    register_configs()
    conf = Path(__file__).resolve().parents[2] / "conf"
    with initialize_config_dir(config_dir=str(conf), version_base="1.3"):
        cfg = compose(
            "config",
            overrides=["task=tetherball", "reducer=none", *overrides]
            + ["task.nthread=1", "seed=0"],
        )
    task = make_task(cfg.task, torch.device("cpu"))
    seed_everything(cfg.seed)
    learner = build_learner(cfg, task, fresh=True)
    env = task.make_env(turns, 4242)
    observation = env.reset()["observation"]
    with torch.no_grad():
        mean = learner.head(learner.reducer(observation))[0]
    _, info = env.simulator.simulate(env._states, mean.double().numpy())
    return learner.head, float(np.mean(info["returned"]))
