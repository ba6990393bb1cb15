"""One pixelworld as a Gymnasium env (``rwdr/PixelWorld-v0``), and its rendering."""

from __future__ import annotations

from dataclasses import replace

import gymnasium as gym
import numpy as np
import torch

from rwdr.envs.pixelworld.dynamics import (
    PixelWorldDynamics,
    PixelWorldParams,
    PixelWorldState,
    _stream,
)

_RGB = {  # Fig. 3 colours
    "background": (255, 255, 255),
    "wall": (0, 0, 0),
    "agent": (0, 0, 255),
    "goal": (0, 200, 0),
    "coin": (255, 215, 0),
}


def image_to_rgb(codes: np.ndarray, params: PixelWorldParams, scale: int = 16) -> np.ndarray:
    """Colour a [grid, grid] code image (rows = y) with y pointing up, upscaled ``scale`` times."""
    rgb = np.empty((*codes.shape, 3), dtype=np.uint8)
    rgb[:] = _RGB["background"]
    for name in ("wall", "agent", "goal", "coin"):
        rgb[np.isclose(codes, getattr(params, f"{name}_value"))] = _RGB[name]
    rgb = rgb[::-1]  # row 0 (y = 0) at the bottom
    return np.ascontiguousarray(rgb.repeat(scale, 0).repeat(scale, 1))


class PixelWorldGymEnv(gym.Env):
    """One pixelworld as a Gymnasium env; keyword arguments override :class:`PixelWorldParams`.

    Example:
        >>> import gymnasium as gym, envs
        >>> env = gym.make("rwdr/PixelWorld-v0")
        >>> obs, info = env.reset(seed=0, options={"agent": (0.2, 0.2), "hole": 0.5})
        >>> obs.shape, info["state"].tolist()
        ((441,), [0.20000000298023224, 0.20000000298023224, 0.5, 0.0])
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 30}

    def __init__(self, render_mode: str | None = None, render_scale: int = 16, **params):
        if render_mode not in (None, *self.metadata["render_modes"]):
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        self.dynamics = PixelWorldDynamics(replace(PixelWorldParams(), **params))
        p = self.dynamics.params
        low, high = self.dynamics.observation_bounds()
        self.observation_space = gym.spaces.Box(low, high, (p.n_features,), np.float32)
        self.action_space = gym.spaces.Box(-p.max_speed, p.max_speed, (2,), np.float32)
        self.render_mode = render_mode
        self.render_scale = render_scale
        self._generator: torch.Generator | None = None
        self._noise: torch.Generator | None = None
        self._state: PixelWorldState | None = None

    @property
    def params(self) -> PixelWorldParams:
        return self.dynamics.params

    def _info(self, state, events=None) -> dict:
        events = events or {}
        return {
            "state": state.as_vector()[0].numpy().astype(np.float64),
            "coin_collected": bool(events.get("coin_collected", torch.zeros(1, dtype=bool))[0]),
            "delivered": bool(events.get("delivered", torch.zeros(1, dtype=bool))[0]),
            "bumped": bool(events.get("bumped", torch.zeros(1, dtype=bool))[0]),
        }

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        if seed is not None or self._generator is None:
            start = seed if seed is not None else int(self.np_random.integers(2**62))
            self._generator = _stream(start)
            if self.params.pixel_noise > 0:
                self._noise = torch.Generator().manual_seed(
                    int(torch.randint(0, 2**62, (1,), generator=self._generator).item())
                )
        options = dict(options or {})
        unknown = set(options) - {"agent", "hole", "has_coin"}
        if unknown:
            raise ValueError(
                f"unknown reset option(s) {sorted(unknown)}; allowed: agent, hole, has_coin"
            )
        state = self.dynamics.sample_initial([self._generator])
        self._state = self.dynamics.place(state, **options)
        return self._observe(), self._info(self._state)

    def _observe(self) -> np.ndarray:
        return self.dynamics.observe(self._state, self._noise)[0].numpy()

    def step(self, action):
        if self._state is None:
            raise RuntimeError("call reset() before step()")
        array = np.asarray(action, dtype=np.float32)
        if array.shape != (2,):
            raise ValueError(f"pixelworld action must have shape (2,), got {array.shape}")
        result = self.dynamics.step(self._state, torch.from_numpy(array.copy())[None])
        self._state = result.state
        events = dict(
            coin_collected=result.coin_collected, delivered=result.delivered, bumped=result.bumped
        )
        return (
            self._observe(),
            float(result.reward[0]),
            bool(result.terminated[0]),
            bool(result.truncated[0]),
            self._info(result.state, events),
        )

    def codes(self) -> np.ndarray:
        """The current noise-free [grid, grid] code image (rows = y cells)."""
        return self.dynamics.render(self._state)[0].numpy()

    def render(self):
        if self.render_mode != "rgb_array":
            return None
        if self._state is None:
            raise RuntimeError("call reset() before render()")
        return image_to_rgb(self.codes(), self.params, self.render_scale)
