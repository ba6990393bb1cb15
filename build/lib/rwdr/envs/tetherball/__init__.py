"""Robot tetherball (paper Sec. IV-B; docs/method.md) in MuJoCo: ``rwdr/Tetherball-v0``.

* :mod:`rwdr.envs.tetherball.model`: :class:`TetherballParams` (every constant) and the MJCF;
* :mod:`rwdr.envs.tetherball.sim`: :class:`TetherballSimulator`, many turns at once through
  ``mujoco.rollout`` (the only implementation of the rules);
* :mod:`rwdr.envs.tetherball.env`: :class:`TetherballEnv`, the Gymnasium env (one turn per episode);
* :mod:`rwdr.envs.tetherball.planner`: the scripted intercepting planner of the demonstrations;
* :mod:`rwdr.envs.tetherball.dmp`, :mod:`rwdr.envs.tetherball.imitation`: DMPs and the imitation start.

Importing this package registers ``rwdr/Tetherball-v0``. Rendering needs an OpenGL context:
on a machine without a display set ``MUJOCO_GL=egl`` before anything imports MuJoCo (torchrl
does, so before ``import rwdr``).
"""

import gymnasium as gym

from rwdr.envs.tetherball.env import TetherballEnv
from rwdr.envs.tetherball.model import TetherballParams
from rwdr.envs.tetherball.sim import CONTEXT_NAMES, TetherballSimulator

if "rwdr/Tetherball-v0" not in gym.registry:
    gym.register(
        id="rwdr/Tetherball-v0",
        entry_point="rwdr.envs.tetherball.env:TetherballEnv",
    )

__all__ = ["CONTEXT_NAMES", "TetherballEnv", "TetherballParams", "TetherballSimulator"]
