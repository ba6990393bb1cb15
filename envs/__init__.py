"""rwdr's environments. Importing this package registers ``rwdr/PixelWorld-v0`` with Gymnasium."""

import gymnasium as gym

from envs.pixelworld import (
    PixelWorldDynamics,
    PixelWorldEnv,
    PixelWorldGymEnv,
    PixelWorldParams,
    PixelWorldState,
)

if "rwdr/PixelWorld-v0" not in gym.registry:
    gym.register(
        id="rwdr/PixelWorld-v0",
        entry_point="envs.pixelworld:PixelWorldGymEnv",
        max_episode_steps=1000,
    )
if "rwdr/Tetherball-v0" not in gym.registry:  # MuJoCo is imported only by gym.make
    gym.register(id="rwdr/Tetherball-v0", entry_point="envs.tetherball.env:TetherballEnv")

__all__ = [
    "PixelWorldDynamics",
    "PixelWorldEnv",
    "PixelWorldGymEnv",
    "PixelWorldParams",
    "PixelWorldState",
]
