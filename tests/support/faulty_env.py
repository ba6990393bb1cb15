"""A Gymnasium env that turns bad on purpose, for the reliability tests.

Importing this module registers ``rwdr_tests/NaNReward-v0``: a 1-D point pushed towards 0 whose
rewards become NaN once an instance has taken ``nan_after_steps`` steps (across episodes). Used as
``task=gym task.id=tests.support.faulty_env:rwdr_tests/NaNReward-v0``. ``rwdr_tests/RaisingStep-v0``
is the same point whose ``step`` raises once an instance has taken ``raise_after_steps`` steps (a
user's env with a bug); ``rwdr_tests/BrokenEntryPoint-v0`` names a module that does not exist.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np


class NaNRewardEnv(gym.Env):
    def __init__(self, nan_after_steps: int = 20):
        self.observation_space = gym.spaces.Box(-10.0, 10.0, shape=(2,), dtype=np.float32)
        self.action_space = gym.spaces.Box(-1.0, 1.0, shape=(1,), dtype=np.float32)
        self.nan_after_steps = nan_after_steps
        self.steps = 0
        self.x = 0.0

    def _observation(self):
        return np.array([self.x, 1.0], dtype=np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.x = float(self.np_random.uniform(-1, 1))
        return self._observation(), {}

    def step(self, action):
        self.x = float(np.clip(self.x + 0.1 * float(action[0]), -10, 10))
        reward = -(self.x**2)
        self.steps += 1
        if self.steps > self.nan_after_steps:
            reward = float("nan")
        return self._observation(), reward, False, False, {}


gym.register("rwdr_tests/NaNReward-v0", entry_point=NaNRewardEnv)


class RaisingStepEnv(NaNRewardEnv):
    def __init__(self, raise_after_steps: int = 20):
        super().__init__(nan_after_steps=10**9)
        self.raise_after_steps = raise_after_steps

    def step(self, action):
        if self.steps >= self.raise_after_steps:
            raise ZeroDivisionError("the env's own bug")
        return super().step(action)


gym.register("rwdr_tests/RaisingStep-v0", entry_point=RaisingStepEnv)
# an id whose entry point cannot be imported (a registration that went stale)
gym.register("rwdr_tests/BrokenEntryPoint-v0", entry_point="rwdr_no_such_module:Env")
