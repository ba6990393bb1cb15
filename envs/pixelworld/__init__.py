"""Pixelworld (paper Sec. IV-A, Fig. 3): ``rwdr/PixelWorld-v0``.

* :mod:`rwdr.envs.pixelworld.dynamics`: :class:`PixelWorldParams` (every constant) and
  :class:`PixelWorldDynamics`, the only implementation of the rules, on batched torch tensors
  (its docstring states them);
* :mod:`rwdr.envs.pixelworld.batched`: :class:`PixelWorldEnv`, the batched TorchRL env;
* :mod:`rwdr.envs.pixelworld.env`: :class:`PixelWorldGymEnv`, the Gymnasium env, and the
  rendering (:func:`image_to_rgb`).
"""

from rwdr.envs.pixelworld.batched import PixelWorldEnv
from rwdr.envs.pixelworld.dynamics import (
    PixelWorldDynamics,
    PixelWorldParams,
    PixelWorldState,
    StepResult,
    block_normal,
    row_seeds,
)
from rwdr.envs.pixelworld.env import PixelWorldGymEnv, image_to_rgb

__all__ = [  # by module: batched, dynamics, env
    "PixelWorldEnv",
    "PixelWorldDynamics",
    "PixelWorldParams",
    "PixelWorldState",
    "StepResult",
    "block_normal",
    "row_seeds",
    "PixelWorldGymEnv",
    "image_to_rgb",
]
