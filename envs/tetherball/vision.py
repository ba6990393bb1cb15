"""A low-resolution view of the ball from the robot as extra context (``task.context_image=N``,
the paper's conclusion: "vision data can be easily added to the context").

:class:`BallView` renders the start of each turn (the state the context is read from) with
MuJoCo's offscreen ``Renderer`` at N x N pixels, from a free camera at the robot's base looking
at the pole, and returns the grey levels in [0, 1], row-major: N^2 context variables. The image
is a function of the start state only (no random draw): the turns and the other context
variables are those of ``context_image=0``. Shadows and reflections are off. About 33 ms a
render on one core with EGL's software rasteriser here, so standardising on 2,000 start
contexts takes about a minute.

It needs an OpenGL context (headless: ``MUJOCO_GL=egl`` before anything imports MuJoCo); where
there is none, :class:`BallView` raises :class:`NoRenderer` with one line saying so.
"""

from __future__ import annotations

import mujoco
import numpy as np

__all__ = ["BallView", "NoRenderer"]

# a free camera behind the robot's base (+x), looking at the pole's upper part (world frame)
LOOKAT = (0.0, 0.0, 1.1)
DISTANCE = 2.4  # m from LOOKAT: x = 2.4, behind the arm's base at 1.5 m
AZIMUTH = 180.0  # degrees: looking along -x, towards the pole
ELEVATION = -5.0
_FAILED: str | None = None  # the first failure's message: MuJoCo is not asked twice


class NoRenderer(RuntimeError):
    """MuJoCo's offscreen renderer is not available (no OpenGL context)."""


class BallView:
    """``size`` x ``size`` grey renders of tetherball states.

    Example (needs an OpenGL context):
        >>> from rwdr.envs.tetherball.sim import TetherballSimulator
        >>> sim = TetherballSimulator()
        >>> _, states, _ = sim.reset_batch(np.random.default_rng(0), 2)
        >>> BallView(sim.model, 16)(states).shape  # doctest: +SKIP
        (2, 256)
    """

    def __init__(self, model: mujoco.MjModel, size: int):
        global _FAILED
        self.model, self.size = model, int(size)
        if _FAILED is not None:  # a second try after a failed one aborts the process (GLFW)
            raise NoRenderer(_FAILED)
        try:
            self._renderer = mujoco.Renderer(model, self.size, self.size)
        except Exception as error:  # noqa: BLE001 - any GL failure means: no renderer
            first = str(error).strip().splitlines()[0] if str(error).strip() else type(error)
            _FAILED = (
                f"task.context_image needs MuJoCo's offscreen renderer, and there is no OpenGL "
                f"context here ({first}); on a headless machine set MUJOCO_GL=egl, or "
                "task.context_image=0"
            )
            raise NoRenderer(_FAILED) from None
        self._data = mujoco.MjData(model)
        self.camera = mujoco.MjvCamera()
        self.camera.type = mujoco.mjtCamera.mjCAMERA_FREE
        self.camera.lookat[:] = LOOKAT
        self.camera.distance, self.camera.azimuth, self.camera.elevation = (
            DISTANCE,
            AZIMUTH,
            ELEVATION,
        )

    @property
    def dim(self) -> int:
        return self.size * self.size

    def __call__(self, states: np.ndarray) -> np.ndarray:
        """[B, size^2] grey levels in [0, 1] of the MuJoCo full-physics ``states`` [B, nstate]."""
        out = np.empty((len(states), self.dim))
        spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
        for b, state in enumerate(np.asarray(states, dtype=np.float64)):
            mujoco.mj_setState(self.model, self._data, state, spec)
            mujoco.mj_forward(self.model, self._data)
            self._renderer.update_scene(self._data, camera=self.camera)
            flags = self._renderer.scene.flags  # the ball, not its shadow: half the time
            for flag in (mujoco.mjtRndFlag.mjRND_SHADOW, mujoco.mjtRndFlag.mjRND_REFLECTION):
                flags[flag] = 0
            out[b] = self._renderer.render().mean(-1).reshape(-1) / 255.0
        return out

    def close(self) -> None:
        self._renderer.close()
