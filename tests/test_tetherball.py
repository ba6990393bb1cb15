"""Tetherball (docs/method.md "Tetherball"): env checker, determinism, batch == single, winding,
hand-checked rewards,
instability flag, malformed actions, the scripted planner and rendering."""

from __future__ import annotations

import math

import gymnasium as gym
import mujoco
import mujoco.rollout
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import rwdr.envs  # noqa: F401  (registers rwdr/Tetherball-v0)
from rwdr.envs.tetherball import CONTEXT_NAMES, TetherballEnv, TetherballParams, TetherballSimulator
from rwdr.envs.tetherball.planner import InterceptPlanner, demo_weights, demonstrations
from rwdr.envs.tetherball.sim import StartState

FULL = mujoco.mjtState.mjSTATE_FULLPHYSICS


@pytest.fixture(scope="module")
def sim() -> TetherballSimulator:
    return TetherballSimulator()


@pytest.fixture(scope="module")
def planner() -> InterceptPlanner:
    return InterceptPlanner()


def batch(sim, seed, n):
    return sim.reset_batch(np.random.default_rng(seed), n)


def unwrapped_azimuth(points: np.ndarray) -> np.ndarray:
    return np.unwrap(np.arctan2(points[..., 1], points[..., 0]), axis=-1)


# -------------------------------------------------------------------------------- checkers
def test_gymnasium_check_env_and_spaces():
    env = gym.make("rwdr/Tetherball-v0").unwrapped
    check_env(env, skip_render_check=True)
    assert env.observation_space.shape == (20,) and env.observation_space.dtype == np.float32
    assert env.action_space.shape == (24,) and env.action_space.dtype == np.float32
    assert (env.action_space.low == -1).all() and (env.action_space.high == 1).all()
    np.testing.assert_array_equal(env.dmp_weights(np.full(24, 2.0)), np.full(24, 2e5))
    assert len(CONTEXT_NAMES) == 20 and len(set(CONTEXT_NAMES)) == 20
    obs, _ = env.reset(seed=0)
    assert env.observation_space.contains(obs)
    _, _, terminated, truncated, _ = env.step(np.zeros(24, np.float32))
    assert terminated and not truncated
    with pytest.raises(RuntimeError, match="reset"):
        env.step(np.zeros(24, np.float32))  # one turn per episode


def test_params_reach_the_model_and_unknown_params_raise():
    env = gym.make("rwdr/Tetherball-v0", timestep=0.001, ball_mass=0.3).unwrapped
    assert env.sim.model.opt.timestep == 0.001
    assert env.sim.model.body("ball").mass[0] == pytest.approx(0.3)
    with pytest.raises(TypeError, match="unknown"):
        TetherballEnv(no_such_constant=1.0)
    with pytest.raises(ValueError, match="multiple"):
        TetherballParams(dmp_dt=0.003)


def test_model_is_the_specified_one(sim):
    m, p = sim.model, sim.params
    assert m.opt.timestep == 0.002 and p.n_links == 16
    rope = [m.geom(f"link{i}").id for i in range(16)]
    assert (m.geom_contype[rope] == 2).all() and (m.geom_conaffinity[rope] == 0).all()
    pole = m.geom("pole").id
    assert m.geom_contype[pole] == 1 and m.geom_conaffinity[pole] == 3
    hinges = [m.joint(f"rope{i}{a}").id for i in range(16) for a in "xy"]
    assert (m.jnt_type[hinges] == mujoco.mjtJoint.mjJNT_HINGE).all()
    assert np.allclose(m.dof_damping[sim.tm.rope_dof], 0.002)
    assert np.allclose(m.dof_armature[sim.tm.rope_dof], 1e-4)
    # the anchor lies on the pole's surface (within a link radius plus the polygon's offset)
    assert np.linalg.norm(sim.tm.anchor[:2]) - p.pole_radius < 0.02
    assert m.nu == 4 and all(m.body_gravcomp[m.body(b).id] == 1 for b in ("upper_arm", "paddle"))
    assert np.allclose(2 * m.geom_size[m.geom("paddle").id], p.paddle_size)


# ----------------------------------------------------------------------- starting states
def test_reset_draws_incoming_balls_consistent_with_the_rope(sim):
    contexts, states, starts = batch(sim, 0, 30)
    d = mujoco.MjData(sim.model)
    for context, state, start in zip(contexts, states, starts, strict=True):
        mujoco.mj_setState(sim.model, d, state, FULL)
        mujoco.mj_forward(sim.model, d)
        pts = sim.tm.rope_points(d)
        assert np.abs(pts - sim.rope_points_for(start)[0]).max() < 1e-8
        assert sim.tm.pivot_index(pts) == start.wound_links
        np.testing.assert_allclose(context[17:20], pts[start.wound_links])
        ball = d.site_xpos[sim.tm.ball_site]
        azimuth = math.atan2(ball[1], ball[0])
        assert math.pi / 2 < azimuth < math.pi  # the opponent's half
        vel = d.sensordata[sim.tm.sensor["ball_vel"]]
        assert np.cross(ball, vel)[2] < 0  # clockwise: towards the robot
        assert 1.5 < np.linalg.norm(vel) < 4.5
        assert d.ncon == 0  # nothing touches at the start
        assert np.allclose(d.qvel[sim.tm.arm_dof], 0.0)
        np.testing.assert_allclose(context[:4], d.qpos[sim.tm.arm_qpos])
        np.testing.assert_allclose(context[4:7], d.site_xpos[sim.tm.paddle_site])
        np.testing.assert_allclose(np.linalg.norm(context[7:11]), 1.0)
        np.testing.assert_allclose(context[11:14], ball)
        assert np.abs(context[14:17] - vel).max() < 0.1  # estimated = true + small noise
    assert len({s.wound_links for s in starts}) > 2 and {s.wind_sign for s in starts} == {-1, 1}


# ------------------------------------------------------------------ determinism, batch == loop
def test_same_seed_same_result():
    def turn(seed, action):
        env = TetherballEnv()
        obs, info = env.reset(seed=seed)
        return obs, info["state"], env.step(action)

    action = np.random.default_rng(1).normal(0.0, 300.0 / 2e5, 24).astype(np.float32)
    a, b = turn(5, action), turn(5, action)
    np.testing.assert_array_equal(a[0], b[0])
    np.testing.assert_array_equal(a[1], b[1])
    assert a[2][1] == b[2][1] and a[2][4] == b[2][4]
    c = turn(6, action)
    assert not np.array_equal(a[0], c[0])


def test_batch_equals_single_env(sim, planner):
    contexts, states, _ = batch(sim, 11, 4)
    env = TetherballEnv()
    obs, info = env.reset(seed=11)  # the env draws through the same code path
    np.testing.assert_array_equal(obs, contexts[0].astype(np.float32))
    np.testing.assert_array_equal(info["state"], states[0])
    actions = np.stack(
        [
            demo_weights(planner, planner.plan(states[0]), states[0]),  # a hit
            np.zeros(24),  # a still arm: a miss
            np.random.default_rng(0).normal(0.0, 500.0, 24),
            demo_weights(planner, planner.plan(states[3]), states[3]),
        ]
    )
    normalised = actions / env.params.max_weight  # the Gymnasium env's action space
    actions = np.stack([env.dmp_weights(a) for a in normalised])
    rewards, infos = sim.simulate(states, actions, nthread=2)
    assert infos["hit"][0] and not infos["hit"][1]
    for i in range(len(states)):
        env.reset(options={"state": states[i]})
        _, r, terminated, _, info = env.step(normalised[i])
        assert terminated
        assert r == rewards[i]
        for key, value in infos.items():
            assert info[key] == value[i], key
    r1, _ = sim.simulate(states, actions, nthread=1)
    np.testing.assert_array_equal(r1, rewards)


# ------------------------------------------------------------------------------- physics
def test_rope_winds_around_the_pole_when_the_ball_circles(sim):
    """Unwound rope, ball pushed tangentially: the rope winds and its free length shortens."""
    start = StartState(azimuth=2.2, polar=0.8, wound_links=0, wind_sign=1, speed=1.0)
    state = sim.start_state(start)
    n = 1000  # 2 s; the arm stays at home, out of the ball's path
    ctrl = np.broadcast_to(state[1 + sim.tm.arm_qpos], (1, n, 4))
    states, _ = mujoco.rollout.rollout(sim.model, mujoco.MjData(sim.model), state[None], ctrl)
    d = mujoco.MjData(sim.model)
    pivots, free, azimuth = [], [], []
    for s in states[0, ::50]:
        mujoco.mj_setState(sim.model, d, s, FULL)
        mujoco.mj_kinematics(sim.model, d)
        pts = sim.tm.rope_points(d)
        k = sim.tm.pivot_index(pts)
        ball = d.site_xpos[sim.tm.ball_site].copy()
        pivots.append(k)
        free.append(np.linalg.norm(ball - pts[k]))
        azimuth.append(ball)
    turns = unwrapped_azimuth(np.array(azimuth))[0] - unwrapped_azimuth(np.array(azimuth))[-1]
    assert turns > 2 * math.pi  # more than a full turn clockwise in 2 s
    assert pivots[0] == 0 and pivots[-1] >= 4  # links wound on the pole
    assert free[-1] < free[0] - 0.25  # the free rope shortened
    assert np.isfinite(states).all()


def test_paddle_hit_sends_the_ball_off_faster(sim, planner):
    _, states, _ = batch(sim, 2, 1)
    plan = planner.plan(states[0])
    _, info = sim.simulate_controls(
        states, sim.controls(plan.targets[None]), None, return_trajectory=True
    )
    k = round(info["t_hit"][0] / sim.params.timestep)
    vel = info["sensors"][0][:, sim.tm.sensor["ball_vel"]]
    before, after = np.linalg.norm(vel[k - 2]), np.linalg.norm(vel[k + 10])
    assert info["hit"][0] and info["returned"][0]
    assert 3.5 < np.linalg.norm(vel[k + 10]) < 7.0 and after > before


# ------------------------------------------------------------------------------- rewards
def test_still_arm_reward_by_hand():
    """Zero weights and goal = start: the arm stays still, the ball passes by.

    By the docstring: no hit, so r = -(w_miss + w_miss_distance * d_min) with the commanded
    accelerations 0; d_min recomputed here by stepping MuJoCo by hand (mj_step, mj_geomDistance)
    until the ball's unwrapped azimuth drops below -pi/2.
    """
    params = dict(w_miss=0.5, w_miss_distance=3.0, w_acc=1.0)
    env = TetherballEnv(**params)
    _, info = env.reset(seed=4)
    _, reward, _, _, out = env.step(np.zeros(24))

    m = env.sim.model
    d = mujoco.MjData(m)
    mujoco.mj_setState(m, d, info["state"], FULL)
    d.ctrl[:] = info["state"][1 + env.sim.tm.arm_qpos]
    paddle, ball = m.geom("paddle").id, m.geom("ball").id
    d_min, prev, unwrapped, steps = np.inf, None, 0.0, 0
    fromto = np.zeros(6)
    while True:
        mujoco.mj_forward(m, d)
        x, y = d.site_xpos[env.sim.tm.ball_site][:2]
        a = math.atan2(y, x)
        unwrapped = (
            a if prev is None else unwrapped + (a - prev + math.pi) % (2 * math.pi) - math.pi
        )
        prev = a
        d_min = min(d_min, mujoco.mj_geomDistance(m, d, paddle, ball, 2.0, fromto))
        if unwrapped < -math.pi / 2:
            break
        mujoco.mj_step(m, d)
        steps += 1
    expected = -(0.5 + 3.0 * d_min)
    assert not out["hit"] and not out["returned"] and out["passed"] and not out["unstable"]
    assert out["mean_sq_acc"] == 0.0 and out["progress"] == 0.0 and out["r_pole"] == 0.0
    assert out["t_end"] == pytest.approx(steps * m.opt.timestep)
    assert out["min_distance"] == pytest.approx(d_min, abs=1e-6)
    assert reward == pytest.approx(expected, abs=1e-5)


def test_hit_reward_terms_by_hand(sim, planner):
    """A returned demo: r = w_wind * progress + w_hit - w_acc * acc, each recomputed here."""
    _, states, _ = batch(sim, 7, 1)
    w = demo_weights(planner, planner.plan(states[0]), states[0])
    rewards, info = sim.simulate(states, w[None], return_trajectory=True)
    p = sim.params
    assert info["hit"][0] and info["returned"][0] and not info["pole_hit"][0]
    ball = info["sensors"][0][:, sim.tm.sensor["ball_pos"]]
    psi = unwrapped_azimuth(ball)
    k_hit, k_end = round(info["t_hit"][0] / p.timestep), round(info["t_end"][0] / p.timestep)
    assert k_end == k_hit + round(p.return_window / p.timestep)  # ended by the return window
    assert psi[k_hit] < math.pi / 2 <= psi[k_hit : k_end + 1].max()
    progress = (psi[k_end] - psi[k_hit]) / math.pi
    q0 = states[0, 1 + sim.tm.arm_qpos]
    _, vel = sim.dmp.rollout(w, q0, q0)
    acc = ((np.diff(vel, axis=0) / p.dmp_dt) ** 2).sum(-1).mean()
    expected = p.w_wind * progress + p.w_hit - p.w_acc * acc
    assert rewards[0] == pytest.approx(expected, rel=1e-9)
    terms = sum(info[k][0] for k in ("r_wind", "r_hit", "r_miss", "r_acc", "r_pole"))
    assert rewards[0] == pytest.approx(terms, rel=1e-12)


# --------------------------------------------------------------------------- instability
def test_unstable_turns_are_flagged(sim):
    _, states, _ = batch(sim, 0, 6)
    rewards, info = sim.simulate(states, np.zeros((6, 24)))
    assert not info["unstable"].any() and np.isfinite(rewards).all()

    wild = states.copy()
    wild[:3, 1 + sim.model.nq + sim.tm.rope_dof] = 1e4  # rope joints spinning at 1e4 rad/s
    rewards, info = sim.simulate(wild, np.zeros((6, 24)))
    np.testing.assert_array_equal(info["unstable"], [True] * 3 + [False] * 3)
    assert np.isnan(rewards[:3]).all() and np.isfinite(rewards[3:]).all()
    assert not info["returned"][:3].any() and (info["unstable_time"][:3] > 0).all()

    coarse = TetherballSimulator(TetherballParams(timestep=0.05, dmp_dt=0.05))
    _, states, _ = batch(coarse, 0, 20)
    rewards, info = coarse.simulate(states, np.zeros((20, 24)))
    assert 0 < info["unstable"].sum() < 20
    np.testing.assert_array_equal(np.isnan(rewards), info["unstable"])

    env = TetherballEnv(unstable_reward=-100.0)
    env.reset(options={"state": wild[0]})
    _, reward, _, _, out = env.step(np.zeros(24))
    assert out["unstable"] and not out["returned"] and reward == -100.0


def test_malformed_actions_raise():
    env = TetherballEnv()
    env.reset(seed=0)
    with pytest.raises(ValueError, match="shape"):
        env.step(np.zeros(23))
    with pytest.raises(ValueError, match="shape"):
        env.step(np.zeros((4, 6)))
    bad = np.zeros(24)
    bad[3] = np.nan
    with pytest.raises(ValueError, match="finite"):
        env.step(bad)
    bad[3] = np.inf
    with pytest.raises(ValueError, match="finite"):
        env.step(bad)
    _, r, terminated, _, _ = env.step(np.zeros(24))  # still usable after the errors
    assert terminated and np.isfinite(r)
    with pytest.raises(ValueError, match="shape"):
        env.sim.simulate(np.zeros((2, env.sim.nstate)), np.zeros((3, 24)))
    with pytest.raises(ValueError, match="state"):
        env.reset(options={"state": np.zeros(5)})


def test_actions_are_clipped_to_the_box(sim):
    _, states, _ = batch(sim, 3, 2)
    m = sim.params.max_weight
    big = np.random.default_rng(0).normal(0.0, 10 * m, (2, 24))
    r_big, _ = sim.simulate(states, big)
    r_clipped, _ = sim.simulate(states, np.clip(big, -m, m))
    np.testing.assert_array_equal(r_big, r_clipped)


# ------------------------------------------------------------------------------- planner
def test_planner_returns_most_balls(sim, planner):
    """Measured: 189/200 returned directly, 184/200 through DMP imitation (seed 0, 200 turns)."""
    _, states, _ = batch(sim, 123, 16)
    plans = [planner.plan(s) for s in states]
    assert all(pl.targets.shape == (sim.dmp.n_steps, 4) for pl in plans)
    _, direct = planner.execute(states, plans, nthread=2)
    assert direct["returned"].mean() >= 0.85
    weights = np.stack([demo_weights(planner, pl, s) for pl, s in zip(plans, states, strict=True)])
    assert weights.shape == (16, 24) and np.abs(weights).max() < sim.params.max_weight
    _, imitated = sim.simulate(states, weights, nthread=2)
    assert imitated["returned"].mean() >= 0.75
    assert not direct["unstable"].any() and not imitated["unstable"].any()
    # a still arm returns none of them
    _, still = sim.simulate(states, np.zeros((16, 24)))
    assert not still["hit"].any()


def test_demonstrations_are_returning_dmp_weights(sim, planner):
    demos = demonstrations(planner, np.random.default_rng(5), 3)
    assert demos["contexts"].shape == (3, 20) and demos["weights"].shape == (3, 24)
    assert demos["targets"].shape == (3, sim.dmp.n_steps, 4) and demos["draws"] >= 3
    _, info = sim.simulate(demos["states"], demos["weights"])
    assert info["returned"].all()
    for c, s in zip(demos["contexts"], demos["states"], strict=True):
        np.testing.assert_allclose(c[:14], sim.context(s)[:14])  # the contexts of the states


# ------------------------------------------------------------------------------ rendering
def _gl_available() -> str | None:
    try:
        r = mujoco.Renderer(TetherballSimulator().model, 32, 32)
        r.close()
    except Exception as exc:  # noqa: BLE001 - any GL failure means: skip
        return f"no OpenGL context for MuJoCo (headless: run with MUJOCO_GL=egl): {exc}"
    return None


def test_rgb_array_rendering(planner):
    reason = _gl_available()
    if reason:
        pytest.skip(reason)
    env = TetherballEnv(render_mode="rgb_array", width=160, height=120)
    _, info = env.reset(seed=2)
    frame = env.render()
    assert frame.shape == (120, 160, 3) and frame.dtype == np.uint8 and frame.std() > 5
    w = demo_weights(planner, planner.plan(info["state"]), info["state"])
    _, _, _, _, out = env.step(w / env.params.max_weight)  # the normalised action space
    frames = env.render_turn(times=[0.0, out["t_hit"]])
    assert np.array_equal(frames[0], frame) and not np.array_equal(frames[1], frame)
    assert env.render().shape == (120, 160, 3)
    env.close()
