"""A scripted intercepting planner: the demonstrations of tetherball's imitation start.

Given the starting state of a turn, :class:`InterceptPlanner`

1. predicts the ball's flight by simulating the turn with the paddle made non-colliding and the
   arm held still (the planner is an oracle: it uses the simulator's model);
2. picks the hit: among the predicted ball positions with azimuth in ``azimuth_window`` (every
   ``candidate_stride`` s), those the paddle reaches (inverse kinematics with the paddle's face
   normal along the ball's counter-clockwise tangent, tilted up by ``aim_up``) with joint speeds
   and a swing within the limits; of these the one nearest ``preferred_azimuth`` (plus
   ``speed_score`` x the joint speeds). Without any, the arm holds still (a miss);
3. plans the joint motion on the DMP's time grid: hold the start, move to a back-swing
   (min-jerk), accelerate through the hit point (the paddle at ``hit_speed`` along the face
   normal at the predicted time: quintic with zero acceleration at the hit), follow through,
   then move to the DMP's goal (start + ``goal_offset``) by the DMP's end;
4. adds the position servos' feed-forward: targets ``u = q + (tau + kv qd) / kp`` with ``tau``
   from MuJoCo's inverse dynamics of the arm, so that the servos track the plan.

:meth:`InterceptPlanner.plan` returns the targets ``[n_dmp_steps, 4]`` (the trajectory a DMP
imitates); :func:`demo_weights` fits the DMP weights (:meth:`rwdr.envs.tetherball.dmp.DMP.imitate`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import mujoco
import numpy as np

from rwdr.envs.tetherball.model import TetherballParams
from rwdr.envs.tetherball.sim import TetherballSimulator

__all__ = [
    "InterceptPlanner",
    "Plan",
    "PlannerParams",
    "demo_weights",
    "demonstrations",
    "min_jerk",
]


@dataclass(frozen=True)
class PlannerParams:
    """Constants of the scripted swing (s, m, rad)."""

    hit_speed: float = 3.5  # paddle speed at the hit, along the face normal
    aim_up: float = 0.15  # face normal tilted up by this angle
    swing_time: float = 0.25  # back-swing -> hit, and hit -> end of follow-through
    prepare_time: float = 0.35  # start -> back-swing (min-jerk), at most
    settle_margin: float = 0.05  # reach the DMP goal this long before the DMP's end
    earliest_hit: float = 0.45  # no hit planned before this time
    candidate_stride: float = 0.01  # spacing of the candidate hit times
    azimuth_window: tuple[float, float] = (-0.45, 0.45)  # candidate hit azimuths
    preferred_azimuth: float = 0.0
    normal_weight: float = 0.2  # weight (per m) of the face-normal error in the IK
    max_ik_error: float = 0.01  # m: a candidate with a larger IK residual is unreachable
    lead_time: float = 0.0  # plan the hit this much earlier than predicted
    velocity_cost: tuple[float, float, float, float] = (1.0, 3.0, 3.0, 3.0)  # per joint
    max_joint_speed: float = 8.0  # rad/s at the hit, any joint
    speed_score: float = 0.02  # score of a candidate: |azimuth - preferred| + this * sum |qd|
    posture: tuple[float, float, float, float] = (0.0, 0.3, -0.9, 0.0)  # IK's preferred q
    posture_weight: float = 0.01  # m / rad: pulls the IK towards ``posture``


@dataclass(frozen=True)
class Plan:
    targets: np.ndarray  # [n_dmp_steps, 4] servo targets on the DMP grid
    positions: np.ndarray  # [n_dmp_steps, 4] planned joint positions
    t_hit: float  # planned hit time (nan when no hit was found)
    hit_point: np.ndarray  # predicted ball centre at the hit [3]
    q_hit: np.ndarray  # joint positions at the hit [4]


def min_jerk(s: np.ndarray) -> np.ndarray:
    """The min-jerk blend 10 s^3 - 15 s^4 + 6 s^5 on [0, 1] (clipped outside)."""
    s = np.clip(s, 0.0, 1.0)
    return s**3 * (10.0 - 15.0 * s + 6.0 * s * s)


class InterceptPlanner:
    """Scripted swings through the predicted ball (see the module docstring)."""

    def __init__(
        self,
        params: TetherballParams | None = None,
        planner: PlannerParams | None = None,
    ) -> None:
        self.params = p = params or TetherballParams()
        self.cfg = planner or PlannerParams()
        self.sim = TetherballSimulator(p)
        self.predictor = TetherballSimulator(p)
        paddle = self.predictor.model.geom("paddle").id
        self.predictor.model.geom_contype[paddle] = 0
        self.predictor.model.geom_conaffinity[paddle] = 0
        self.dmp = self.sim.dmp
        self.model = self.sim.model
        self.tm = self.sim.tm
        self._data = mujoco.MjData(self.model)
        self._lo = np.array([r[0] for r in p.joint_range])
        self._hi = np.array([r[1] for r in p.joint_range])

    # ------------------------------------------------------------------------ kinematics
    def paddle_pose(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Paddle centre [3] and face normal [3] (the paddle's y axis) at joint positions q."""
        d = self._data
        d.qpos[self.tm.arm_qpos] = q
        mujoco.mj_kinematics(self.model, d)
        return d.site_xpos[self.tm.paddle_site].copy(), d.xmat[self.tm.paddle_body][1::3].copy()

    def inverse_kinematics(self, centre, normal, q0) -> tuple[np.ndarray, float]:
        """Joint positions that put the paddle at ``centre`` facing ``normal``; (q, residual m).

        Damped Gauss-Newton (Levenberg-Marquardt) on the centre error and ``normal_weight`` x
        the normal error, with a finite-difference Jacobian, clipped to the joint ranges.
        """
        w, eps = self.cfg.normal_weight, 1e-6
        wp, posture = self.cfg.posture_weight, np.asarray(self.cfg.posture)

        def residual(q):
            c, n = self.paddle_pose(q)
            return np.concatenate([c - centre, w * (n - normal), wp * (q - posture)])

        q = np.clip(np.asarray(q0, dtype=np.float64), self._lo, self._hi)
        r = residual(q)
        damping = 1e-3
        for _ in range(50):
            J = np.empty((10, 4))
            for j in range(4):
                dq = np.zeros(4)
                dq[j] = eps
                J[:, j] = (residual(q + dq) - r) / eps
            step = np.linalg.solve(J.T @ J + damping * np.eye(4), -J.T @ r)
            q_new = np.clip(q + step, self._lo, self._hi)
            r_new = residual(q_new)
            if r_new @ r_new < r @ r:
                q, r, damping = q_new, r_new, max(damping * 0.3, 1e-9)
                if np.abs(step).max() < 1e-9:
                    break
            else:
                damping *= 10.0
                if damping > 1e6:
                    break
        c, _ = self.paddle_pose(q)
        return q, float(np.linalg.norm(c - centre))

    def _joint_velocity(self, q, velocity) -> np.ndarray:
        """Joint velocity giving the paddle centre ``velocity``: the weighted least-norm one,
        ``argmin |W qd|`` subject to ``J qd = velocity`` (``velocity_cost`` on the diagonal of W:
        the swing comes mostly from the yaw joint)."""
        eps = 1e-6
        c0, _ = self.paddle_pose(q)
        J = np.empty((3, 4))
        for j in range(4):
            dq = np.zeros(4)
            dq[j] = eps
            J[:, j] = (self.paddle_pose(q + dq)[0] - c0) / eps
        Winv = np.diag(1.0 / np.asarray(self.cfg.velocity_cost) ** 2)
        return Winv @ J.T @ np.linalg.solve(J @ Winv @ J.T, velocity)

    # ------------------------------------------------------------------------ prediction
    def predict_ball(self, state: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Predicted ball positions and velocities [n_sim_steps, 3] with the arm held still."""
        q0 = state[1 + self.tm.arm_qpos]
        ctrl = np.broadcast_to(q0, (1, self.params.n_sim_steps, 4))
        _, info = self.predictor.simulate_controls(
            state[None], ctrl, np.zeros((1, self.dmp.n_steps, 4)), return_trajectory=True
        )
        s = info["sensors"][0]
        return s[:, self.tm.sensor["ball_pos"]], s[:, self.tm.sensor["ball_vel"]]

    def _hit_geometry(self, ball: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Face normal and paddle centre that send the ball counter-clockwise from ``ball``."""
        p, cfg = self.params, self.cfg
        tangent = np.array([-ball[1], ball[0], 0.0])
        tangent /= np.linalg.norm(tangent)
        normal = math.cos(cfg.aim_up) * tangent + np.array([0.0, 0.0, math.sin(cfg.aim_up)])
        centre = ball - normal * (p.ball_radius + 0.5 * p.paddle_size[1])
        return normal, centre

    # --------------------------------------------------------------------------- planning
    def plan(self, state: np.ndarray) -> Plan:
        """The planned swing for the turn starting at ``state`` [nstate]."""
        p, cfg = self.params, self.cfg
        state = np.asarray(state, dtype=np.float64)
        q0 = state[1 + self.tm.arm_qpos].copy()
        goal = q0 + np.asarray(p.goal_offset)
        ball, _ = self.predict_ball(state)
        azimuth = np.unwrap(np.arctan2(ball[:, 1], ball[:, 0]))
        dt = p.timestep
        stride = max(1, round(cfg.candidate_stride / dt))
        first = round(max(cfg.earliest_hit, cfg.swing_time + 0.05) / dt)
        last = round((p.dmp_execution_time - cfg.swing_time - cfg.settle_margin - 0.1) / dt)
        best = None
        posture = np.asarray(cfg.posture, dtype=np.float64)
        lo_az, hi_az = cfg.azimuth_window
        T = cfg.swing_time
        for k in range(first, min(last, len(ball)), stride):
            if not lo_az <= azimuth[k] <= hi_az:
                continue
            normal, centre = self._hit_geometry(ball[k])
            q_hit, err = self.inverse_kinematics(centre, normal, posture)
            if err > cfg.max_ik_error:
                continue
            qd_hit = self._joint_velocity(q_hit, cfg.hit_speed * normal)
            if np.any(np.abs(qd_hit) > cfg.max_joint_speed):
                continue
            q_back, q_follow = q_hit - 0.5 * T * qd_hit, q_hit + 0.5 * T * qd_hit
            if np.any(np.minimum(q_back, q_follow) < self._lo) or np.any(
                np.maximum(q_back, q_follow) > self._hi
            ):
                continue
            score = abs(azimuth[k] - cfg.preferred_azimuth) + cfg.speed_score * float(
                np.abs(qd_hit).sum()
            )
            if best is None or score < best[0]:
                best = (score, k, q_hit, qd_hit, normal)
        times = self.dmp.times
        if best is None:  # nothing reachable: hold, then go to the goal
            pos = q0 + (goal - q0) * min_jerk(times / (times[-1] - cfg.settle_margin))[:, None]
            return Plan(self._feedforward(pos), pos, math.nan, np.full(3, np.nan), q0)

        _, k, q_hit, qd_hit, normal = best
        t_hit = k * dt - cfg.lead_time
        q_back, q_follow = q_hit - 0.5 * T * qd_hit, q_hit + 0.5 * T * qd_hit
        pos = np.empty((len(times), 4))
        t_back = t_hit - T
        t_prep = max(0.0, t_back - cfg.prepare_time)
        t_follow = t_hit + T
        t_goal = times[-1] - cfg.settle_margin
        for i, t in enumerate(times):
            if t <= t_back:
                s = (t - t_prep) / max(t_back - t_prep, 1e-9)
                pos[i] = q0 + (q_back - q0) * min_jerk(s)
            elif t <= t_hit:  # quintic: rest at q_back -> (q_hit, qd_hit, zero acceleration)
                s = (t - t_back) / T
                pos[i] = q_back + T * qd_hit * (s**3 - 0.5 * s**4)
            elif t <= t_follow:  # mirror image: (q_hit, qd_hit) -> rest at q_follow
                s = (t_follow - t) / T
                pos[i] = q_follow - T * qd_hit * (s**3 - 0.5 * s**4)
            else:
                s = (t - t_follow) / max(t_goal - t_follow, 1e-9)
                pos[i] = q_follow + (goal - q_follow) * min_jerk(s)
        return Plan(self._feedforward(pos), pos, t_hit, ball[k], q_hit)

    def _feedforward(self, pos: np.ndarray) -> np.ndarray:
        """Servo targets that make the arm follow ``pos`` (inverse dynamics of the arm)."""
        p, tm, m, d = self.params, self.tm, self.model, self._data
        h = p.dmp_dt
        vel = np.gradient(pos, h, axis=0)
        acc = np.gradient(vel, h, axis=0)
        kp, kv = np.asarray(p.servo_kp), np.asarray(p.servo_kv)
        targets = np.empty_like(pos)
        mujoco.mj_resetData(m, d)
        for i in range(len(pos)):
            d.qpos[tm.arm_qpos] = pos[i]
            d.qvel[tm.arm_dof] = vel[i]
            d.qacc[:] = 0.0
            d.qacc[tm.arm_dof] = acc[i]
            mujoco.mj_inverse(m, d)
            tau = d.qfrc_inverse[tm.arm_dof]
            targets[i] = pos[i] + (tau + kv * vel[i]) / kp
        return targets

    # -------------------------------------------------------------------------- execute
    def execute(self, states: np.ndarray, plans: list[Plan], nthread: int = 1):
        """Simulate the plans' targets directly as servo targets: (rewards [B], info)."""
        targets = np.stack([pl.targets for pl in plans])
        vel = np.gradient(targets, self.params.dmp_dt, axis=1)
        return self.sim.simulate_controls(
            np.asarray(states), self.sim.controls(targets), vel, nthread
        )


def demo_weights(planner: InterceptPlanner, plan: Plan, state: np.ndarray) -> np.ndarray:
    """DMP weights [24] imitating a plan's targets, with the env's goal (start + goal_offset)."""
    q0 = np.asarray(state)[1 + planner.tm.arm_qpos]
    goal = q0 + np.asarray(planner.params.goal_offset)
    return planner.dmp.imitate(plan.targets, start=q0, goal=goal)


def demonstrations(
    planner: InterceptPlanner,
    rng: np.random.Generator,
    n: int = 20,
    only_returned: bool = True,
    max_draws: int = 1000,
) -> dict[str, np.ndarray]:
    """``n`` imitation demonstrations in random contexts (the paper's 20).

    Draws turns with :meth:`TetherballSimulator.reset_batch`, plans each, fits the DMP weights
    (:func:`demo_weights`) and, with ``only_returned``, keeps a demo only if the fitted DMP itself
    returns the ball in the simulator (contexts the planner cannot reach are skipped).

    Returns:
        ``contexts`` [n, 20], ``states`` [n, nstate], ``weights`` [n, 24], ``targets``
        [n, n_dmp_steps, 4] (the planned servo targets), ``draws`` (turns drawn).
    """
    keep: dict[str, list] = {"contexts": [], "states": [], "weights": [], "targets": []}
    draws = 0
    while len(keep["weights"]) < n:
        if draws >= max_draws:
            raise RuntimeError(f"only {len(keep['weights'])} demonstrations in {draws} draws")
        contexts, states, _ = planner.sim.reset_batch(rng, 1)
        draws += 1
        plan = planner.plan(states[0])
        if not np.isfinite(plan.t_hit):
            continue
        w = demo_weights(planner, plan, states[0])
        if only_returned:
            _, info = planner.sim.simulate(states, w[None])
            if not info["returned"][0]:
                continue
        for key, value in zip(keep, (contexts[0], states[0], w, plan.targets), strict=True):
            keep[key].append(value)
    out = {key: np.stack(value) for key, value in keep.items()}
    out["draws"] = np.asarray(draws)
    return out
