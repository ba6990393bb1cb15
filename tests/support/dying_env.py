"""A Gymnasium env whose process dies on purpose, for the sweep tests.

Importing this module registers ``rwdr_tests/Dying-v0``: a 1-D point pushed towards 0. An instance
that has taken ``die_after_steps`` steps (across episodes; 0: never) sends its own process
SIGKILL, as the out-of-memory killer would, but only while the environment variable
``RWDR_TESTS_DIE`` is ``1``: a rerun of the same config without it runs to the end. Used as
``task=gym task.id=tests.support.dying_env:rwdr_tests/Dying-v0``.
"""

from __future__ import annotations

import os
import signal

import gymnasium as gym
import numpy as np

ENABLE = "RWDR_TESTS_DIE"


class DyingEnv(gym.Env):
    def __init__(self, die_after_steps: int = 0):
        self.observation_space = gym.spaces.Box(-10.0, 10.0, shape=(2,), dtype=np.float32)
        self.action_space = gym.spaces.Box(-1.0, 1.0, shape=(1,), dtype=np.float32)
        self.die_after_steps = die_after_steps
        self.steps = 0
        self.x = 0.0

    def _observation(self):
        return np.array([self.x, 1.0], dtype=np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.x = float(self.np_random.uniform(-1, 1))
        return self._observation(), {}

    def step(self, action):
        self.steps += 1
        if self.die_after_steps and self.steps > self.die_after_steps:
            if os.environ.get(ENABLE) == "1":
                os.kill(os.getpid(), signal.SIGKILL)
        self.x = float(np.clip(self.x + 0.1 * float(action[0]), -10, 10))
        return self._observation(), -(self.x**2), False, False, {}


gym.register("rwdr_tests/Dying-v0", entry_point=DyingEnv)
