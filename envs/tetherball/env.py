"""The tetherball game as a Gymnasium env (one turn per episode)."""

from __future__ import annotations

import math
from typing import Any

import gymnasium as gym
import numpy as np

from rwdr.envs.tetherball.model import TetherballParams
from rwdr.envs.tetherball.opponent import OpponentState, opponent_names
from rwdr.envs.tetherball.sim import CONTEXT_NAMES, TetherballSimulator

__all__ = ["TetherballEnv"]


class TetherballEnv(gym.Env):
    """Robot tetherball (Parisi et al., IROS 2017, Sec. IV-B), simulated in MuJoCo.

    docs/method.md, "Tetherball".

    ## Description
    A ball hangs from a vertical pole (radius 0.05 m, 2 m high) by a rope of 16 capsule links
    (1.2 m) anchored on the pole's surface at 1.9 m; the rope collides with the pole only, so it
    winds around it and its free length shortens. A 4-joint position-controlled arm with a
    paddle (0.24 x 0.024 x 0.2 m) stands on the +x side, 1.5 m from the pole's axis. Seen from
    above the robot plays counter-clockwise (increasing azimuth ``atan2(y, x)``: the *robot's
    direction*), the opponent clockwise; the robot's half is ``|azimuth| < pi / 2``.

    An episode is one turn, a contextual episodic task with a single step: the turn starts just
    after the opponent's hit, with the ball in the opponent's half flying clockwise towards the
    robot. The robot observes the context, plans once (24 DMP weights) and the whole turn is
    simulated open loop. It returns the ball (``info["returned"]``) when the paddle hits it and
    sends it counter-clockwise into the opponent's half.

    ## Action Space
    ``Box(-1, 1, (24,), float32)``, normalised as Gymnasium recommends: the env multiplies the
    action (clipped to [-1, 1]) by ``max_weight`` (2e5, a numerical guard) to get the weights
    (:meth:`dmp_weights`; rwdr's trainer drives the simulator in weight units directly) of a
    discrete DMP (:class:`rwdr.envs.tetherball.dmp.DMP`,
    the formulation of ``movement_primitives``) with 6 basis functions per joint, joint-major
    (``action.reshape(4, 6)[j, b]``; joints yaw, shoulder, elbow, wrist). The DMP starts at the
    arm's joint positions at rest, its goal is the start plus ``goal_offset`` (default 0: the arm
    returns to its ready posture), its execution time is ``dmp_execution_time`` (1.2 s) on a
    grid of ``dmp_dt`` (0.01 s). Its positions, interpolated linearly to each MuJoCo step
    (0.002 s) and held after its end, are the targets of the joints' position servos. A NaN or
    wrongly shaped action raises ``ValueError``.

    ## Observation Space
    ``Box(low, high, (20,), float32)`` (loose bounds: joint ranges +- 0.5 rad, positions
    +- 4 m, velocities +- 50 m/s), the context of the turn (``CONTEXT_NAMES``, world frame,
    m and rad): joint positions (4), paddle centre (3), paddle orientation (unit quaternion
    ``w, x, y, z`` with ``w >= 0``, 4), ball centre (3), estimated ball velocity (the true one plus
    Gaussian noise of std ``velocity_noise`` = 0.02 m/s, 3), and the rope's pivot (3): the point
    where the rope leaves the pole, i.e. the last joint of the rope lying on the pole counted from
    the anchor (the anchor itself when nothing is wound). The paddle's pose follows from the
    joints, on purpose (paper). After the step the observation is the same context.
    ``context_distractors=K`` appends K opponent-state variables that never enter the turn
    (:mod:`rwdr.envs.tetherball.opponent`: smooth random processes over the turns, seeded by
    ``reset(seed=...)`` on a stream apart from the ball's; ``context_names`` names them).

    ## Rewards
    Let ``psi(t)`` be the ball's azimuth unwrapped over time (counter-clockwise positive),
    ``t_hit`` the first step with the paddle touching the ball (MuJoCo's signed paddle-ball
    distance < 0), ``t_end`` the turn's end (below) and ``hit = [t_hit <= t_end]``::

        r = w_wind * progress + w_hit * hit - (1 - hit) * (w_miss + w_miss_distance * d_min)
            - w_acc * acc - w_pole * pole

    * ``progress = clip((psi(t_end) - psi(t_hit)) / pi, -max_progress, max_progress)`` if hit,
      else 0: the ball's winding progress in the robot's direction after the hit, in half turns
      (``max_progress`` 2);
    * ``d_min``: the smallest paddle-ball distance (m, >= 0) up to ``t_end``;
    * ``acc``: the mean over the DMP's grid of ``sum_j qdd_j^2``, ``qdd`` the commanded (DMP)
      joint accelerations (finite differences of its velocities), (rad/s^2)^2;
    * ``pole``: 1 if the ball or the paddle touched the pole up to ``t_end`` (rope links touching
      it is the winding, not penalised).

    Defaults: ``w_wind = 1, w_hit = 1, w_miss = 1, w_miss_distance = 2 /m, w_acc = 1e-5,
    w_pole = 1``. Each term is in ``info`` (``r_wind, r_hit, r_miss, r_acc, r_pole``).
    Returned: ``hit`` and ``psi(t_hit) < pi / 2`` and ``max psi`` over ``[t_hit, t_end]``
    ``>= return_azimuth`` (``pi / 2``: into the opponent's half, in the robot's direction).

    A turn that goes numerically unstable before ``t_end`` (non-finite state, or simulated time
    not advancing by one step: MuJoCo resets the data after its bad-QACC warning) has
    ``info["unstable"] = True``, reward ``unstable_reward`` (default None: NaN, so that it cannot
    be used silently) and ``returned = False``; drop such turns and count them.

    ## Starting State
    The ball after the opponent's hit, in the opponent's half at azimuth ``U(start_azimuth)`` =
    U(1.75, 2.6) rad, flying clockwise. The rope has 0-5 links wound on the pole (either
    direction: a pair consistent with the rope leaving the pole between radially and
    tangentially, ``departure_window``, drawn uniformly among those possible; with the default
    geometry mostly 0, 4 or 5 links, so the pivot takes a few discrete positions), the free rope
    is straight at a polar angle drawn uniformly within ``start_polar`` = (0.45, 1.0) rad from the
    vertical such that the ball is ``start_radius`` = 0.65-0.95 m from the pivot horizontally,
    and rotates rigidly about the pivot's vertical at ``U(speed_factor)`` = U(0.9, 1.15) x the
    angular speed of a steady conical orbit (ball speed ~1.8-4.2 m/s), plus a vertical speed
    ``U(-0.3, 0.3)`` m/s. The arm is at rest at ``home_qpos + U(-0.1, 0.1)`` per joint, folded
    out of the ball's path. ``reset(options={"state": s})`` starts from a given MuJoCo
    full-physics state vector (``info["state"]`` of a reset).

    ## Episode End
    Always terminated after the one step. The turn ends (``t_end``) at the first of: the ball
    passing the robot (``psi < -pi / 2``), ``return_window`` (0.5 s) after the first hit, or the
    time limit ``horizon`` (2 s).

    ## Arguments
    ``TetherballEnv(render_mode=None, width=640, height=480, camera="side", nthread=1,
    context_distractors=0, **params)``: ``params`` are fields of
    :class:`rwdr.envs.tetherball.model.TetherballParams` (every constant of the game).
    ``render_mode="rgb_array"`` renders with MuJoCo's ``Renderer`` (set ``MUJOCO_GL=egl`` on a
    machine without a display): after ``reset`` the start, after ``step`` the end of the turn;
    :meth:`render_turn` gives frames along the turn. Many turns at once:
    :class:`rwdr.envs.tetherball.sim.TetherballSimulator` (``mujoco.rollout`` on threads), the
    code path this env calls with a batch of one.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 50}

    def __init__(
        self,
        render_mode: str | None = None,
        width: int = 640,
        height: int = 480,
        camera: str = "side",
        nthread: int = 1,
        context_distractors: int = 0,
        **params: Any,
    ) -> None:
        if render_mode not in (None, *self.metadata["render_modes"]):
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        self.params = TetherballParams.from_kwargs(**params)
        self.sim = TetherballSimulator(self.params)
        self.render_mode = render_mode
        self.width, self.height, self.camera = int(width), int(height), camera
        self.nthread = int(nthread)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (self.sim.action_dim,), np.float32)
        self.context_distractors = int(context_distractors)
        if self.context_distractors < 0:
            raise ValueError(f"context_distractors must be >= 0, got {context_distractors}")
        low, high = self.sim.context_bounds()
        if self.context_distractors:
            o_low, o_high = OpponentState(1, self.context_distractors, 0).bounds()
            low, high = np.r_[low, o_low], np.r_[high, o_high]
        self.observation_space = gym.spaces.Box(
            low.astype(np.float32), high.astype(np.float32), dtype=np.float32
        )
        self.context_names = CONTEXT_NAMES + opponent_names(self.context_distractors)
        self._opponent: OpponentState | None = None
        self._state: np.ndarray | None = None
        self._context: np.ndarray | None = None
        self._done = True
        self._trajectory: dict[str, np.ndarray] | None = None
        self._renderer = None

    # ----------------------------------------------------------------------------- gym API
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        options = options or {}
        unknown = set(options) - {"state"}
        if unknown:
            raise ValueError(f"unknown reset options {sorted(unknown)}; only 'state' is known")
        info: dict[str, Any] = {}
        if "state" in options:
            state = np.array(options["state"], dtype=np.float64)
            if state.shape != (self.sim.nstate,) or not np.isfinite(state).all():
                raise ValueError(
                    f"options['state'] must be a finite [{self.sim.nstate}] MuJoCo full-physics "
                    f"state, got shape {list(state.shape)}"
                )
            noise = self.np_random.normal(0.0, self.params.velocity_noise, 3)
            context = self.sim.context(state, None, noise)
        else:
            contexts, states, starts = self.sim.reset_batch(self.np_random, 1)
            context, state = contexts[0], states[0]
            s = starts[0]
            info.update(
                azimuth=s.azimuth,
                polar=s.polar,
                wound_links=s.wound_links,
                wind_sign=s.wind_sign,
                speed_factor=s.speed,
            )
        if self.context_distractors:  # the opponent's next turn, on its own stream
            if seed is not None or self._opponent is None:
                self._opponent = OpponentState(1, self.context_distractors, seed)
            else:
                self._opponent.advance()
            context = np.r_[context, self._opponent.values()[0]]
        self._state, self._context = state, context.astype(np.float32)
        self._done = False
        self._trajectory = None
        info["state"] = state.copy()
        return self._context.copy(), info

    def step(self, action):
        if self._state is None or self._done:
            raise RuntimeError("call reset() before step(): an episode is a single turn")
        a = np.asarray(action)
        if a.shape != (self.sim.action_dim,):
            raise ValueError(
                f"action must have shape ({self.sim.action_dim},) (4 joints x "
                f"{self.params.n_basis} DMP weights, joint-major), got {a.shape}"
            )
        rewards, info_b = self.sim.simulate(
            self._state[None],
            self.dmp_weights(a)[None],
            nthread=self.nthread,
            return_trajectory=self.render_mode is not None,
        )
        self._done = True
        if self.render_mode is not None:
            self._trajectory = {k: info_b.pop(k)[0] for k in ("states", "sensors", "length")}
        info = {}
        for key, value in info_b.items():
            v = value[0]
            info[key] = (
                bool(v)
                if value.dtype == bool
                else (int(v) if value.dtype.kind == "i" else float(v))
            )
        return self._context.copy(), float(rewards[0]), True, False, info

    def dmp_weights(self, action) -> np.ndarray:
        """The DMP weights of a normalised action: clipped to [-1, 1], times ``max_weight``."""
        a = np.asarray(action, dtype=np.float64)
        if not np.isfinite(a).all():
            raise ValueError(f"action must be finite, got {a.tolist()}")
        return np.clip(a, -1.0, 1.0) * self.params.max_weight

    # ----------------------------------------------------------------------------- render
    def _render_state(self, state: np.ndarray) -> np.ndarray:
        import mujoco

        if self._renderer is None:
            self._renderer = mujoco.Renderer(self.sim.model, self.height, self.width)
            self._render_data = mujoco.MjData(self.sim.model)
        d = self._render_data
        mujoco.mj_setState(self.sim.model, d, state, mujoco.mjtState.mjSTATE_FULLPHYSICS)
        mujoco.mj_forward(self.sim.model, d)
        self._renderer.update_scene(d, camera=self.camera)
        return self._renderer.render().copy()

    def render(self):
        if self.render_mode is None:
            gym.logger.warn("render() called with render_mode=None")
            return None
        if self._state is None:
            raise RuntimeError("call reset() before render()")
        if self._trajectory is None:
            return self._render_state(self._state)
        return self.render_turn(times=[self.last_turn_end])[0]

    @property
    def last_turn_end(self) -> float:
        """Time of the last simulated step of the last turn (s)."""
        if self._trajectory is None:
            return 0.0
        return (int(self._trajectory["length"]) - 1) * self.params.timestep

    @property
    def turn_seconds(self) -> float:
        """The simulated length of the last turn (s); 0 before a step with a render mode."""
        if self._trajectory is None:
            return 0.0
        return float(self._trajectory["length"]) * self.params.timestep

    def render_turn(self, times=None, fps: float | None = None) -> list[np.ndarray]:
        """Frames of the last turn at ``times`` (s; default every ``1 / fps`` s, fps 50)."""
        if self.render_mode is None or self._trajectory is None:
            raise RuntimeError("render_turn() needs render_mode='rgb_array' and a step()")
        dt = self.params.timestep
        length = int(self._trajectory["length"])
        if times is None:
            stride = 1.0 / (fps or self.metadata["render_fps"])
            times = np.arange(0.0, length * dt, stride)
        frames = []
        for t in times:
            k = int(np.clip(math.floor(t / dt + 1e-9), 0, length))
            state = self._state if k == 0 else self._trajectory["states"][k - 1]
            frames.append(self._render_state(state))
        return frames

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
        self.sim.close()
        super().close()
