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

from tests.support.faulty_env import NaNRewardEnv

ENABLE = "RWDR_TESTS_DIE"


class DyingEnv(NaNRewardEnv):
    """The faulty env's point (rewards never NaN) whose process dies on its step."""

    def __init__(self, die_after_steps: int = 0):
        super().__init__(nan_after_steps=10**9)
        self.die_after_steps = die_after_steps

    def step(self, action):
        if self.die_after_steps and self.steps >= self.die_after_steps:
            if os.environ.get(ENABLE) == "1":
                os.kill(os.getpid(), signal.SIGKILL)
        return super().step(action)


gym.register("rwdr_tests/Dying-v0", entry_point=DyingEnv)
