"""Batched tetherball turns: starting states, contexts, DMP targets and ``mujoco.rollout``.

:class:`TetherballSimulator` holds the only implementation of the game's rules. The Gymnasium
env (:mod:`rwdr.envs.tetherball.env`) calls it with a batch of one, so a batch equals a loop of
single episodes (tested). See :class:`rwdr.envs.tetherball.env.TetherballEnv` for the rules in
words.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import mujoco
import mujoco.rollout
import numpy as np

from rwdr.envs.tetherball.dmp import DMP
from rwdr.envs.tetherball.model import TetherballModel, TetherballParams

__all__ = ["CONTEXT_NAMES", "StartState", "TetherballSimulator"]

CONTEXT_NAMES = (
    *(f"joint_{j}" for j in ("yaw", "shoulder", "elbow", "wrist")),
    *(f"paddle_pos_{a}" for a in "xyz"),
    *(f"paddle_quat_{a}" for a in "wxyz"),
    *(f"ball_pos_{a}" for a in "xyz"),
    *(f"ball_vel_{a}" for a in "xyz"),
    *(f"pivot_{a}" for a in "xyz"),
)
_STATE_SPEC = mujoco.mjtState.mjSTATE_FULLPHYSICS
_GRAVITY = 9.81


@dataclass(frozen=True)
class StartState:
    """How a starting state was drawn (kept for diagnostics and the planner)."""

    azimuth: float  # ball's azimuth around the pole
    polar: float  # free rope's angle from the vertical
    wound_links: int  # links lying on the pole
    wind_sign: int  # +1: wound counter-clockwise (the robot's direction) from the anchor
    speed: float  # ball's speed around the pivot's vertical (clockwise)


def _rot_x(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def _rot_y(b: float) -> np.ndarray:
    c, s = math.cos(b), math.sin(b)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


class TetherballSimulator:
    """Draws turns and simulates many of them at once.

    Args:
        params: the game's constants (default :class:`TetherballParams`).

    The state of a turn is MuJoCo's ``mjSTATE_FULLPHYSICS`` vector (time, qpos, qvel):
    ``[nstate]``, or ``[B, nstate]`` for a batch.
    """

    def __init__(self, params: TetherballParams | None = None) -> None:
        self.params = p = params or TetherballParams()
        self.tm = TetherballModel(p)
        self.model = self.tm.model
        self.dmp = DMP(
            n_joints=4, n_basis=p.n_basis, execution_time=p.dmp_execution_time, dt=p.dmp_dt
        )
        self.action_dim = self.dmp.n_params
        self.context_dim = len(CONTEXT_NAMES)
        self.nstate = self.tm.nstate
        self._scratch = mujoco.MjData(self.model)
        self._datas: list[mujoco.MjData] = []
        self._pools: dict[int, mujoco.rollout.Rollout] = {}
        self.goal_offset = np.asarray(p.goal_offset, dtype=np.float64)

    def context_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Loose bounds (low, high) [20] of the context: the observation box."""
        p = self.params
        joints = np.asarray(p.joint_range, dtype=np.float64)
        size = np.r_[
            np.full(3, 4.0), np.ones(4), np.full(3, 4.0), np.full(3, 50.0), np.full(3, 4.0)
        ]
        return np.r_[joints[:, 0] - 0.5, -size], np.r_[joints[:, 1] + 0.5, size]

    def close(self) -> None:
        for pool in self._pools.values():
            pool.close()
        self._pools.clear()

    # ----------------------------------------------------------------------- starting states
    def _draw(self, rng: np.random.Generator) -> tuple[StartState, float, np.ndarray]:
        """One start: (how it was drawn, the ball's vertical speed, the arm's offsets [4])."""
        p = self.params
        lo, hi = p.departure_window
        while True:  # the azimuth, a (wound links, direction) pair consistent with it, the angle
            azimuth = float(rng.uniform(*p.start_azimuth))
            candidates = []
            for sign in (1, -1):
                for k in range(p.max_wound_links + 1):
                    if k == 0 and sign == -1 and (0, 1) in candidates:
                        continue
                    psi = p.anchor_azimuth + sign * k * p.wound_step
                    gamma = (sign * (azimuth - psi)) % (2.0 * math.pi)
                    if lo <= gamma <= hi:
                        candidates.append((k, sign))
            if not candidates:
                continue
            k, sign = candidates[int(rng.integers(len(candidates)))]
            # polar angle: within start_polar, with the ball's horizontal distance from the
            # pivot within start_radius
            free = (p.n_links - k) * p.link_length + p.ball_radius
            r_lo, r_hi = (min(r / free, 1.0) for r in p.start_radius)
            polar_lo = max(p.start_polar[0], math.asin(r_lo))
            polar_hi = min(p.start_polar[1], math.asin(r_hi))
            if polar_lo <= polar_hi:
                break
        polar = float(rng.uniform(polar_lo, polar_hi))
        factor = float(rng.uniform(*p.speed_factor))
        v_vertical = float(rng.uniform(-p.vertical_speed, p.vertical_speed))
        q_noise = rng.uniform(-p.start_qpos_noise, p.start_qpos_noise, 4)
        return StartState(azimuth, polar, k, sign, factor), v_vertical, q_noise

    def rope_points_for(self, start: StartState) -> tuple[np.ndarray, np.ndarray]:
        """Rope points [N + 1, 3] (anchor, link ends) and the free rope's unit direction."""
        p, n = self.params, self.params.n_links
        pts = np.empty((n + 1, 3))
        for i in range(start.wound_links + 1):
            psi = p.anchor_azimuth + start.wind_sign * i * p.wound_step
            pts[i] = (
                p.vertex_radius * math.cos(psi),
                p.vertex_radius * math.sin(psi),
                p.anchor_height - i * p.wound_pitch,
            )
        pivot = pts[start.wound_links]
        free = (n - start.wound_links) * p.link_length + p.ball_radius
        reach = free * math.sin(start.polar)
        e = np.array([math.cos(start.azimuth), math.sin(start.azimuth)])
        ph = pivot[:2]
        ep = float(e @ ph)
        rho = ep + math.sqrt(max(ep * ep - float(ph @ ph) + reach * reach, 0.0))
        u = (rho * e - ph) / reach
        d = np.array(
            [math.sin(start.polar) * u[0], math.sin(start.polar) * u[1], -math.cos(start.polar)]
        )
        for i in range(start.wound_links + 1, n + 1):
            pts[i] = pivot + (i - start.wound_links) * p.link_length * d
        return pts, d

    def _rope_qpos(self, pts: np.ndarray) -> np.ndarray:
        """Hinge angles (x then y per link) that put the link ends at ``pts``."""
        n = self.params.n_links
        q = np.empty(2 * n)
        R = np.eye(3)
        for i in range(n):
            seg = pts[i + 1] - pts[i]
            local = R.T @ (seg / np.linalg.norm(seg))
            b = -math.asin(float(np.clip(local[0], -1.0, 1.0)))
            a = math.atan2(local[1], -local[2])
            q[2 * i], q[2 * i + 1] = a, b
            R = R @ _rot_x(a) @ _rot_y(b)
        return q

    def start_state(
        self, start: StartState, v_vertical: float = 0.0, q_arm: np.ndarray | None = None
    ) -> np.ndarray:
        """The full physics state [nstate] of a drawn start (arm at rest at ``q_arm``)."""
        p, tm, m, d = self.params, self.tm, self.model, self._scratch
        mujoco.mj_resetData(m, d)
        pts, direction = self.rope_points_for(start)
        d.qpos[tm.rope_qpos] = self._rope_qpos(pts)
        d.qpos[tm.arm_qpos] = p.home_qpos if q_arm is None else q_arm
        mujoco.mj_kinematics(m, d)
        mujoco.mj_comPos(m, d)
        # Rigid rotation of the free rope about the pivot: clockwise about the vertical, plus a
        # swing in the rope's vertical plane for the vertical speed.
        k = start.wound_links
        pivot = pts[k]
        u = direction[:2] / np.linalg.norm(direction[:2])
        free = (p.n_links - k) * p.link_length + p.ball_radius
        reach = free * math.sin(start.polar)
        omega = start.speed * math.sqrt(_GRAVITY * math.tan(start.polar) / reach)
        swing = -v_vertical / reach
        Omega = np.array([-u[1] * swing, u[0] * swing, -omega])
        rows, targets = [], []
        jac = np.zeros((3, m.nv))
        for i, site in enumerate([*tm.link_end_site, tm.ball_site]):
            mujoco.mj_jacSite(m, d, jac, None, int(site))
            rows.append(jac[:, tm.rope_dof].copy())
            point = d.site_xpos[site]
            moving = i + 1 > k
            targets.append(np.cross(Omega, point - pivot) if moving else np.zeros(3))
        qvel, *_ = np.linalg.lstsq(np.concatenate(rows), np.concatenate(targets), rcond=None)
        d.qvel[tm.rope_dof] = qvel
        state = np.empty(self.nstate)
        mujoco.mj_getState(m, d, state, _STATE_SPEC)
        return state

    def reset_batch(
        self, rng: np.random.Generator, batch: int
    ) -> tuple[np.ndarray, np.ndarray, list[StartState]]:
        """``batch`` fresh turns: (contexts [B, 20], states [B, nstate], how each was drawn)."""
        p = self.params
        contexts = np.empty((batch, self.context_dim))
        states = np.empty((batch, self.nstate))
        starts = []
        for b in range(batch):
            start, v_vertical, q_noise = self._draw(rng)
            q_arm = np.asarray(p.home_qpos) + q_noise
            states[b] = self.start_state(start, v_vertical, q_arm)
            noise = rng.normal(0.0, p.velocity_noise, 3)
            contexts[b] = self.context(states[b], start.wound_links, noise)
            starts.append(start)
        return contexts, states, starts

    # ------------------------------------------------------------------------------ context
    def context(
        self, state: np.ndarray, pivot_index: int | None = None, velocity_noise=None
    ) -> np.ndarray:
        """The 20 context variables of a state (see ``CONTEXT_NAMES``).

        ``pivot_index`` (the rope point where the rope leaves the pole) defaults to
        :meth:`TetherballModel.pivot_index`; ``velocity_noise`` [3] is added to the ball's
        velocity (the *estimated* velocity).
        """
        tm, m, d = self.tm, self.model, self._scratch
        mujoco.mj_setState(m, d, np.asarray(state, dtype=np.float64), _STATE_SPEC)
        mujoco.mj_forward(m, d)
        pts = tm.rope_points(d)
        k = tm.pivot_index(pts) if pivot_index is None else pivot_index
        quat = d.xquat[tm.paddle_body].copy()
        if quat[0] < 0:
            quat = -quat
        vel = d.sensordata[tm.sensor["ball_vel"]].copy()
        if velocity_noise is not None:
            vel = vel + velocity_noise
        return np.concatenate(
            [
                d.qpos[tm.arm_qpos],
                d.site_xpos[tm.paddle_site],
                quat,
                d.sensordata[tm.sensor["ball_pos"]],
                vel,
                pts[k],
            ]
        )

    # ------------------------------------------------------------------------------ actions
    def check_actions(self, actions, batch: int | None = None) -> np.ndarray:
        """``actions`` as a float64 [B, 24] array, clipped to the action box.

        Raises:
            ValueError: wrong shape or non-finite entries.
        """
        a = np.asarray(actions, dtype=np.float64)
        if a.ndim != 2 or a.shape[1] != self.action_dim or (batch is not None and len(a) != batch):
            want = f"[{batch if batch is not None else 'B'}, {self.action_dim}]"
            raise ValueError(
                f"actions must have shape {want} (4 joints x {self.params.n_basis} DMP weights, "
                f"joint-major), got {list(a.shape)}"
            )
        if not np.isfinite(a).all():
            raise ValueError("actions must be finite (got NaN or inf DMP weights)")
        return np.clip(a, -self.params.max_weight, self.params.max_weight)

    def joint_targets(self, states: np.ndarray, actions: np.ndarray):
        """DMP rollout of each turn: (positions, velocities) [B, n_dmp_steps, 4], goal [B, 4].

        Start: the arm's joint positions in ``states``; goal: start + ``goal_offset``.
        """
        start = states[:, 1 + self.tm.arm_qpos]
        goal = start + self.goal_offset
        pos, vel = self.dmp.rollout(actions, start, goal)
        return pos, vel, goal

    def controls(self, positions: np.ndarray) -> np.ndarray:
        """Servo targets [B, n_sim_steps, 4] from DMP positions [B, n_dmp, 4].

        Step k (time k * timestep) gets the DMP positions interpolated linearly at its time;
        after the DMP's end its last position is held.
        """
        p = self.params
        n, fs = p.n_sim_steps, p.frame_skip
        k = np.arange(n)
        i = np.minimum(k // fs, positions.shape[1] - 1)
        j = np.minimum(i + 1, positions.shape[1] - 1)
        frac = ((k % fs) / fs)[None, :, None]
        return positions[:, i] * (1.0 - frac) + positions[:, j] * frac

    # ---------------------------------------------------------------------------- simulate
    def _rollout(self, states: np.ndarray, ctrl: np.ndarray, nthread: int):
        nthread = max(1, int(nthread))
        while len(self._datas) < nthread:
            self._datas.append(mujoco.MjData(self.model))
        datas = self._datas[:nthread]
        warm = np.zeros((len(states), self.model.nv))
        if nthread == 1:
            return mujoco.rollout.rollout(
                self.model, datas[0], states, ctrl, initial_warmstart=warm
            )
        pool = self._pools.get(nthread)
        if pool is None:
            pool = self._pools[nthread] = mujoco.rollout.Rollout(nthread=nthread)
        return pool.rollout(self.model, datas, states, ctrl, initial_warmstart=warm)

    def simulate(
        self,
        states,
        actions,
        nthread: int = 1,
        return_trajectory: bool = False,
    ) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        """Simulate B turns: (rewards [B], info of [B] arrays).

        Args:
            states: [B, nstate] starting states (from :meth:`reset_batch`).
            actions: [B, 24] DMP weights, joint-major ``[4, 6]``; clipped to ``max_weight``.
            nthread: threads of ``mujoco.rollout``.
            return_trajectory: also return ``info["states"]`` [B, T, nstate] (state after each
                step), ``info["sensors"]`` [B, T, nsensor] (sensors before each step) and
                ``info["length"]`` [B] (simulated steps; later rows repeat the last one).

        Returns:
            rewards [B] (``unstable_reward``, NaN by default (None), for unstable turns) and info of
            [B] arrays: ``returned``, ``hit``, ``unstable``, ``passed`` (ball went past the
            robot), ``pole_hit`` (bool); ``progress`` (half turns after the hit), ``reached``
            (largest unwrapped azimuth after the hit, -inf without), ``min_distance`` (m),
            ``mean_sq_acc`` ((rad/s^2)^2), ``t_hit`` (-1 without), ``t_end``,
            ``unstable_time`` (-1 when stable) (s), ``sim_steps`` (int) and the reward's terms
            ``r_wind, r_hit, r_miss, r_acc, r_pole`` (they sum to the reward).
        """
        S = np.asarray(states, dtype=np.float64)
        if S.ndim != 2 or S.shape[1] != self.nstate:
            raise ValueError(f"states must have shape [B, {self.nstate}], got {list(S.shape)}")
        A = self.check_actions(actions, len(S))
        pos, vel, _ = self.joint_targets(S, A)
        return self.simulate_controls(S, self.controls(pos), vel, nthread, return_trajectory)

    def simulate_controls(
        self,
        states: np.ndarray,
        ctrl: np.ndarray,
        dmp_velocities: np.ndarray | None = None,
        nthread: int = 1,
        return_trajectory: bool = False,
    ) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        """Like :meth:`simulate` with servo targets ``ctrl`` [B, n_sim_steps, 4] given directly.

        ``dmp_velocities`` [B, n_dmp, 4] give the joint-acceleration penalty; without them it is
        computed from ``ctrl`` by finite differences on the DMP grid.
        """
        p = self.params
        ctrl = np.ascontiguousarray(ctrl, dtype=np.float64)
        if ctrl.shape != (len(states), p.n_sim_steps, 4):
            raise ValueError(
                f"ctrl must have shape [{len(states)}, {p.n_sim_steps}, 4], got {list(ctrl.shape)}"
            )
        if dmp_velocities is None:
            grid = ctrl[:, :: p.frame_skip][:, : self.dmp.n_steps]
            dmp_velocities = np.gradient(grid, p.dmp_dt, axis=1)
        traj = self._rollout_turns(np.ascontiguousarray(states), ctrl, nthread, return_trajectory)
        acc = np.diff(dmp_velocities, axis=1) / p.dmp_dt
        mean_sq_acc = (acc**2).sum(-1).mean(-1)
        rewards, info = self.evaluate(states, traj, mean_sq_acc)
        if return_trajectory:
            info.update(states=traj["states"], sensors=traj["sensors"], length=traj["length"])
        return rewards, info

    def _rollout_turns(
        self, states: np.ndarray, ctrl: np.ndarray, nthread: int, keep_states: bool = False
    ) -> dict[str, np.ndarray]:
        """Roll out in chunks of ``chunk_time``, dropping turns once decided or unstable.

        Returns ``sensors`` [B, T, nsensor] (before each step), ``times`` [B, T] and ``finite``
        [B, T] (of the state after each step), ``length`` [B] (simulated steps) and, with
        ``keep_states``, ``states`` [B, T, nstate] (after each step). Rows past a turn's length
        repeat its last simulated row. Chunk boundaries are fixed times, so a turn's result
        does not depend on the other turns of the batch.
        """
        p = self.params
        n, B = p.n_sim_steps, len(states)
        chunk = max(1, round(p.chunk_time / p.timestep))
        out = {
            "sensors": np.empty((B, n, self.model.nsensordata)),
            "times": np.empty((B, n)),
            "finite": np.empty((B, n), dtype=bool),
            "length": np.zeros(B, dtype=np.int64),
        }
        if keep_states:
            out["states"] = np.empty((B, n, self.nstate))
        current = states.copy()
        active = np.arange(B)
        for c0 in range(0, n, chunk):
            if active.size == 0:
                break
            c1 = min(c0 + chunk, n)
            s_out, sens = self._rollout(current[active], ctrl[active, c0:c1], nthread)
            out["sensors"][active, c0:c1] = sens
            out["times"][active, c0:c1] = s_out[..., 0]
            out["finite"][active, c0:c1] = np.isfinite(s_out).all(-1)
            if keep_states:
                out["states"][active, c0:c1] = s_out
            out["length"][active] = c1
            current[active] = s_out[:, -1]
            part = {k: v[active, :c1] for k, v in out.items() if k != "length"}
            steps = self._turn_steps(states[active], part, np.full(active.size, c1))
            decided = (steps["first_bad"] < c1) | (steps["k_end"] < c1)
            active = active[~decided]
        for b in np.flatnonzero(out["length"] < n):
            k = out["length"][b]
            for key, value in out.items():
                if key != "length":
                    value[b, k:] = value[b, k - 1]
        return out

    def _turn_steps(self, states, traj, length) -> dict[str, np.ndarray]:
        """Key steps of turns simulated for ``length`` [B] steps.

        ``first_bad``: first step whose state is non-finite or whose time did not advance by
        one timestep (MuJoCo resets the data after a bad-QACC warning); ``k_hit``: first
        paddle-ball contact; ``k_pass``: first step with the ball past the robot (unwrapped
        azimuth < -pi / 2); ``k_end``: the turn's last step (final once ``< length``). Missing
        events are ``T`` (the number of columns).
        """
        p, tm = self.params, self.tm
        sensors = traj["sensors"]
        B, n = sensors.shape[:2]
        steps = np.arange(n)[None]
        valid = steps < length[:, None]
        expected = states[:, :1] + p.timestep * np.arange(1, n + 1)[None]
        finite = traj["finite"] & np.isfinite(sensors).all(-1)
        on_time = np.abs(traj["times"] - expected) < 0.5 * p.timestep
        good = (finite & on_time) | ~valid
        ball = np.where(finite[..., None], sensors[..., tm.sensor["ball_pos"]], 1.0)
        azimuth = np.unwrap(np.arctan2(ball[..., 1], ball[..., 0]), axis=1)
        gap = np.where(finite, sensors[..., tm.sensor["paddle_ball"]][..., 0], np.inf)

        def first(mask: np.ndarray) -> np.ndarray:
            mask = mask & valid
            return np.where(mask.any(-1), mask.argmax(-1), n)

        k_pass = first(azimuth < -0.5 * math.pi)
        k_hit = first(gap < 0.0)
        window = round(p.return_window / p.timestep)
        k_end = np.minimum(np.minimum(k_pass, k_hit + window), p.n_sim_steps - 1)
        return {
            "first_bad": first(~good),
            "k_pass": k_pass,
            "k_hit": k_hit,
            "k_end": k_end,
            "azimuth": azimuth,
            "gap": gap,
        }

    # ---------------------------------------------------------------------------- outcome
    def evaluate(
        self, states: np.ndarray, traj: dict[str, np.ndarray], mean_sq_acc: np.ndarray
    ) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        """Rewards and outcome of rolled-out turns (the rules of the env's docstring)."""
        p, tm = self.params, self.tm
        sensors, length = traj["sensors"], traj["length"]
        B, n = sensors.shape[:2]
        dt = p.timestep
        st = self._turn_steps(states, traj, length)
        k_hit, k_pass, k_end, first_bad = st["k_hit"], st["k_pass"], st["k_end"], st["first_bad"]
        azimuth, gap = st["azimuth"], st["gap"]
        # The turn is unstable when the simulation broke down before its outcome was decided.
        unstable = first_bad <= k_end
        hit = k_hit <= k_end
        pole_gap = np.minimum(
            sensors[..., tm.sensor["paddle_pole"]][..., 0],
            sensors[..., tm.sensor["ball_pole"]][..., 0],
        )
        steps = np.arange(n)[None]
        rows = np.arange(B)
        k_h = np.minimum(k_hit, n - 1)
        in_turn = steps <= k_end[:, None]
        after_hit = in_turn & (steps >= k_h[:, None])
        az_hit = azimuth[rows, k_h]
        reached = np.where(after_hit, azimuth, -np.inf).max(-1)
        returned = hit & (az_hit < 0.5 * math.pi) & (reached >= p.return_azimuth) & ~unstable
        progress = np.where(
            hit,
            np.clip((azimuth[rows, k_end] - az_hit) / math.pi, -p.max_progress, p.max_progress),
            0.0,
        )
        min_distance = np.maximum(np.where(in_turn, gap, np.inf).min(-1), 0.0)
        pole_hit = (in_turn & (pole_gap < 0.0)).any(-1)

        r_wind = p.w_wind * progress
        r_hit = p.w_hit * hit
        r_miss = -np.where(hit, 0.0, p.w_miss + p.w_miss_distance * min_distance)
        r_acc = -p.w_acc * mean_sq_acc
        r_pole = -p.w_pole * pole_hit
        rewards = r_wind + r_hit + r_miss + r_acc + r_pole
        bad_reward = math.nan if p.unstable_reward is None else p.unstable_reward
        rewards = np.where(unstable, bad_reward, rewards)
        info = {
            "returned": returned,
            "hit": hit & ~unstable,
            "unstable": unstable,
            "unstable_time": np.where(unstable, first_bad * dt, -1.0),
            "passed": (k_pass <= k_end) & ~unstable,
            "progress": progress,
            "reached": np.where(hit, reached, -np.inf),
            "min_distance": min_distance,
            "pole_hit": pole_hit,
            "mean_sq_acc": mean_sq_acc,
            "t_hit": np.where(hit, k_hit * dt, -1.0),
            "t_end": k_end * dt,
            "sim_steps": length,
            "r_wind": r_wind,
            "r_hit": r_hit.astype(np.float64),
            "r_miss": r_miss,
            "r_acc": r_acc,
            "r_pole": r_pole.astype(np.float64),
        }
        return rewards, info
