"""rwdr's environments, installed as ``rwdr.envs`` (this folder is mapped there). Importing it,
which ``import rwdr`` does, registers ``rwdr/PixelWorld-v0`` and ``rwdr/Tetherball-v0``."""

import gymnasium as gym

from rwdr.envs.pixelworld import (
    PixelWorldDynamics,
    PixelWorldEnv,
    PixelWorldGymEnv,
    PixelWorldParams,
    PixelWorldState,
)

if "rwdr/PixelWorld-v0" not in gym.registry:
    gym.register(
        id="rwdr/PixelWorld-v0",
        entry_point="rwdr.envs.pixelworld:PixelWorldGymEnv",
        max_episode_steps=1000,
    )
if "rwdr/Tetherball-v0" not in gym.registry:  # MuJoCo is imported only by gym.make
    gym.register(id="rwdr/Tetherball-v0", entry_point="rwdr.envs.tetherball.env:TetherballEnv")

__all__ = [
    "PixelWorldDynamics",
    "PixelWorldEnv",
    "PixelWorldGymEnv",
    "PixelWorldParams",
    "PixelWorldState",
]
