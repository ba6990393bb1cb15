"""A Gymnasium env that misbehaves in one way per ``mode``, for the reliability tests.

Importing this module registers ``rwdr_tests/Hostile-v0``: the faulty env's 1-D point
(tests/support/faulty_env.py) whose ``step`` misbehaves once an instance has taken
``after_steps`` steps (across episodes), as ``mode`` says: ``sys_exit`` (``sys.exit(code)``),
``keyboard_interrupt``, ``wrong_shape`` (an observation of 3 values, the space has 2),
``string_observation``, ``string_reward``, ``huge_reward`` (1e308: finite in float64, not in the
float32 the batch holds), ``os_exit`` (``os._exit(code)``: cannot be caught). Used as
``task=gym task.id=tests.support.hostile_env:rwdr_tests/Hostile-v0 +task.kwargs.mode=...``.
"""

from __future__ import annotations

import os
import sys

import gymnasium as gym
import numpy as np

from tests.support.faulty_env import NaNRewardEnv

MODES = (
    "sys_exit",
    "keyboard_interrupt",
    "wrong_shape",
    "string_observation",
    "string_reward",
    "huge_reward",
    "os_exit",
)


class HostileEnv(NaNRewardEnv):
    def __init__(self, mode: str = "sys_exit", after_steps: int = 0, code: int = 0):
        super().__init__(nan_after_steps=10**9)
        if mode not in MODES:
            raise ValueError(f"mode {mode!r} is not one of {MODES}")
        self.mode, self.after_steps, self.code = mode, after_steps, code

    def step(self, action):
        observation, reward, terminated, truncated, info = super().step(action)
        if self.steps <= self.after_steps:
            return observation, reward, terminated, truncated, info
        if self.mode == "sys_exit":
            sys.exit(self.code)
        if self.mode == "keyboard_interrupt":
            raise KeyboardInterrupt
        if self.mode == "os_exit":
            os._exit(self.code)
        if self.mode == "wrong_shape":
            observation = np.zeros(3, dtype=np.float32)
        elif self.mode == "string_observation":
            observation = np.array(["a", "b"])
        elif self.mode == "string_reward":
            reward = "high"
        elif self.mode == "huge_reward":
            reward = 1e308
        return observation, reward, terminated, truncated, info


gym.register("rwdr_tests/Hostile-v0", entry_point=HostileEnv)
