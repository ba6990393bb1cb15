"""Pixelworld: env checkers, determinism, batched == single, hand-computed rewards, rendering."""

import math
from dataclasses import asdict
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch
import yaml
from gymnasium.utils.env_checker import check_env
from tensordict import TensorDict
from torchrl.envs.utils import check_env_specs

import rwdr.envs
from rwdr.envs.pixelworld import PixelWorldEnv, PixelWorldGymEnv, PixelWorldParams, row_seeds

ROOT = Path(__file__).resolve().parents[1]
COIN, GOAL = np.array([0.2, 0.1]), np.array([0.9, 0.8])


def placed(agent, hole=0.5, has_coin=False, **params):
    env = PixelWorldGymEnv(render_mode="rgb_array", **params)
    env.reset(seed=0, options={"agent": agent, "hole": hole, "has_coin": has_coin})
    return env


def step(env, action):
    obs, reward, terminated, truncated, info = env.step(np.asarray(action, dtype=np.float32))
    return reward, terminated, truncated, info


# -- checkers -------------------------------------------------------------------------------
def test_gymnasium_check_env():
    check_env(gym.make("rwdr/PixelWorld-v0").unwrapped, skip_render_check=False)


def test_registered_with_time_limit():
    env = gym.make("rwdr/PixelWorld-v0")
    assert env.spec.max_episode_steps == 1000
    assert env.observation_space.shape == (441,) and env.observation_space.dtype == np.float32
    assert env.action_space == gym.spaces.Box(-0.05, 0.05, (2,), np.float32)


def test_torchrl_check_env_specs():
    check_env_specs(PixelWorldEnv(batch_size=5, seed=0))


def test_yaml_carries_every_constant_with_the_spec_default():
    task = yaml.safe_load((ROOT / "conf/task/pixelworld.yaml").read_text())
    for name, default in asdict(PixelWorldParams()).items():
        assert name in task, name
        value = tuple(task[name]) if isinstance(default, tuple) else task[name]
        assert value == default, name


# -- determinism and batched == single ---------------------------------------------------------
def rollout_gym(seed, actions):
    env = gym.make("rwdr/PixelWorld-v0")
    obs, _ = env.reset(seed=seed)
    out = [obs]
    for a in actions:
        obs, r, term, trunc, _ = env.step(a)
        out.append(obs)
        out.append(np.array([r, term, trunc]))
        if term or trunc:
            break
    return out


def test_same_seed_same_rollout():
    actions = np.random.default_rng(0).uniform(-0.05, 0.05, (50, 2)).astype(np.float32)
    a, b = rollout_gym(3, actions), rollout_gym(3, actions)
    assert all(np.array_equal(x, y) for x, y in zip(a, b, strict=True))
    c = rollout_gym(4, actions)
    assert not np.array_equal(a[0], c[0])

    env_a, env_b = PixelWorldEnv(batch_size=3, seed=7), PixelWorldEnv(batch_size=3, seed=7)
    torch.manual_seed(0)
    ra = env_a.rollout(30, break_when_any_done=False)
    torch.manual_seed(0)
    rb = env_b.rollout(30, break_when_any_done=False)
    assert (ra == rb).all()


def test_batched_equals_single_envs_for_a_whole_episode():
    batch, seed, horizon = 3, 11, 1000
    rng = np.random.default_rng(0)
    # Bias the actions towards the coin so that some rows pick it up within the episode.
    actions = rng.uniform(-0.08, 0.08, (horizon, batch, 2)).astype(np.float32)
    batched = PixelWorldEnv(batch_size=batch, seed=seed)
    td = batched.reset()
    singles = [gym.make("rwdr/PixelWorld-v0") for _ in range(batch)]
    first = [env.reset(seed=s)[0] for env, s in zip(singles, row_seeds(seed, batch), strict=True)]
    np.testing.assert_array_equal(td["observation"].numpy(), np.stack(first))
    alive = [True] * batch
    for t in range(horizon):
        td["action"] = torch.from_numpy(actions[t])
        td = batched.step(td)
        nxt = td["next"]
        for i, env in enumerate(singles):
            if not alive[i]:
                continue
            obs, r, term, trunc, info = env.step(actions[t, i])
            np.testing.assert_array_equal(nxt["observation"][i].numpy(), obs)
            assert nxt["reward"][i, 0].item() == pytest.approx(r, abs=0)
            assert nxt["terminated"][i, 0].item() == term
            assert nxt["truncated"][i, 0].item() == trunc
            assert nxt["coin_collected"][i, 0].item() == info["coin_collected"]
            np.testing.assert_allclose(nxt["state"][i].numpy(), info["state"], rtol=0, atol=1e-7)
            alive[i] = not (term or trunc)
        td = td["next"].exclude("reward", "done", "terminated", "truncated")
        if not any(alive):
            break
    assert t == horizon - 1  # a whole episode: truncated at the horizon


def test_nearby_seeds_share_no_row_stream():
    seeds = [set(row_seeds(seed, 1000)) for seed in (0, 1, 2, 1_000_003)]
    assert all(len(s) == 1000 for s in seeds)
    assert all(not (a & b) for i, a in enumerate(seeds) for b in seeds[i + 1 :])
    starts = [PixelWorldEnv(batch_size=25, seed=seed).reset()["state"] for seed in (0, 1)]
    assert not (starts[0][1:] == starts[1][:-1]).all(-1).any()  # no row shifted by one
    assert row_seeds(7, 3) == row_seeds(7, 5)[:3]


def test_partial_reset_resets_only_masked_rows():
    env = PixelWorldEnv(batch_size=4, seed=0)
    td = env.reset()
    td["action"] = torch.full((4, 2), 0.03)
    td = env.step(td)["next"]
    before = td["state"].clone()
    td["_reset"] = torch.tensor([[True], [False], [True], [False]])
    after = env.reset(td)
    assert torch.equal(after["state"][[1, 3]], before[[1, 3]])
    assert not torch.equal(after["state"][[0, 2]], before[[0, 2]])
    assert after["step_count"][[0, 2]].eq(0).all() and after["step_count"][[1, 3]].eq(1).all()


def test_start_avoids_the_wall_band():
    env = PixelWorldEnv(batch_size=2000, seed=1)
    state = env.reset()["state"]
    assert ((state[:, 1] - 0.5).abs() >= 0.1 - 1e-6).all()
    assert state[:, 1].min() < 0.05 and state[:, 1].max() > 0.95
    assert (state[:, 3] == 0).all() and 0 <= state[:, 2].min() and state[:, 2].max() < 1


def test_horizon_truncates():
    env = placed((0.5, 0.3), horizon=3)
    flags = [step(env, (0, 0))[1:3] for _ in range(3)]
    assert flags == [(False, False), (False, False), (False, True)]


# -- hand-computed rewards ---------------------------------------------------------------------
def test_plain_distance_penalty_before_pickup():
    reward, term, _, info = step(placed((0.5, 0.3)), (0.01, 0.0))
    assert reward == pytest.approx(-math.hypot(0.3, 0.2), abs=1e-6)
    assert not term and not info["bumped"] and not info["coin_collected"]
    np.testing.assert_allclose(info["state"][:2], [0.51, 0.3], atol=1e-6)


def test_plain_distance_penalty_after_pickup():
    reward, *_ = step(placed((0.5, 0.3), has_coin=True), (0.0, 0.0))
    assert reward == pytest.approx(-math.hypot(0.4, 0.5), abs=1e-6)


def test_pickup_step_earns_one():
    env = placed((0.2, 0.22))
    reward, term, _, info = step(env, (0.0, -0.05))
    assert reward == pytest.approx(1.0) and info["coin_collected"] and not term
    assert info["state"][3] == 1.0
    reward, *_ = step(env, (0.0, 0.0))  # next step: distance to the goal from (0.2, 0.17)
    assert reward == pytest.approx(-math.hypot(0.7, 0.63), abs=1e-6)


def test_delivery_earns_one_and_ends_the_episode():
    reward, term, trunc, info = step(placed((0.9, 0.72), has_coin=True), (0.0, 0.05))
    assert reward == pytest.approx(1.0) and term and not trunc and info["delivered"]


def test_goal_without_coin_is_not_a_delivery():
    reward, term, _, info = step(placed((0.9, 0.72)), (0.0, 0.05))
    assert not term and not info["delivered"]
    assert reward == pytest.approx(-math.hypot(0.7, 0.62), abs=1e-6)


def test_blocked_crossing_keeps_the_agent_and_costs_one():
    env = placed((0.2, 0.48), hole=0.7)
    reward, _, _, info = step(env, (0.0, 0.05))
    assert info["bumped"]
    np.testing.assert_allclose(info["state"][:2], [0.2, 0.48], atol=1e-6)
    assert reward == pytest.approx(-0.38 - 1.0, abs=1e-6)


def test_crossing_through_the_hole_is_free():
    env = placed((0.7, 0.48), hole=0.7)
    reward, _, _, info = step(env, (0.0, 0.05))
    assert not info["bumped"]
    np.testing.assert_allclose(info["state"][:2], [0.7, 0.53], atol=1e-6)
    assert reward == pytest.approx(-math.hypot(0.5, 0.38), abs=1e-6)


def test_leaving_the_square_is_clipped_and_costs_one():
    env = placed((0.02, 0.3))
    reward, _, _, info = step(env, (-0.05, 0.0))
    np.testing.assert_allclose(info["state"][:2], [0.0, 0.3], atol=1e-7)
    assert info["bumped"]
    assert reward == pytest.approx(-math.hypot(0.18, 0.2) - 1.0, abs=1e-6)


def test_actions_outside_the_box_are_clipped():
    env = placed((0.5, 0.3))
    _, _, _, info = step(env, (1.0, -3.0))
    np.testing.assert_allclose(info["state"][:2], [0.55, 0.25], atol=1e-6)


def test_hole_moves_and_wraps_around():
    env = placed((0.5, 0.3), hole=0.99)
    _, _, _, info = step(env, (0.0, 0.0))
    assert info["state"][2] == pytest.approx(0.015, abs=1e-6)
    _, _, _, info = step(env, (0.0, 0.0))
    assert info["state"][2] == pytest.approx(0.04, abs=1e-6)


@pytest.mark.parametrize("bad", [[np.nan, 0.0], [0.0, 0.0, 0.0], [[0.0, 0.0]]])
def test_malformed_actions_raise(bad):
    env = placed((0.5, 0.3))
    with pytest.raises(ValueError, match="action"):
        env.step(np.asarray(bad, dtype=np.float32))
    batched = PixelWorldEnv(batch_size=2, seed=0)
    td = batched.reset()
    td["action"] = torch.tensor([[float("nan"), 0.0], [0.0, 0.0]])
    with pytest.raises(ValueError, match="NaN"):
        batched.step(td)
    with pytest.raises(ValueError, match="shape"):
        batched._step(TensorDict(action=torch.zeros(2, 3), batch_size=[2]))


def test_bad_reset_options_raise():
    env = PixelWorldGymEnv()
    with pytest.raises(ValueError, match="unknown reset option"):
        env.reset(seed=0, options={"agnet": (0.1, 0.1)})
    with pytest.raises(ValueError, match="agent"):
        env.reset(seed=0, options={"agent": (1.5, 0.1)})


# -- rendering ---------------------------------------------------------------------------------
def codes(env):
    return env.unwrapped.codes()  # rows = y cells, columns = x cells


def test_render_agent_cross_goal_coin_and_wall_with_hole():
    image = codes(placed((0.52, 0.27), hole=0.5))
    expected = np.zeros((21, 21))
    expected[10, :] = -10
    expected[10, 6:15] = 0  # hole cells ceil(0.3/0.05)=6 .. floor(0.7/0.05)=14
    expected[16, 18] = 10  # goal (0.9, 0.8)
    expected[2, 4] = 20  # coin (0.2, 0.1)
    for row, col in [(5, 10), (4, 10), (6, 10), (5, 9), (5, 11)]:  # agent cell (10, 5)
        expected[row, col] = -5
    np.testing.assert_array_equal(image, expected)


def test_render_hole_is_clipped_at_the_border():
    image = codes(placed((0.5, 0.2), hole=0.05))
    np.testing.assert_array_equal(image[10, :6], 0)  # ceil(-0.15/0.05)=-3 -> 0 .. floor(5)=5
    np.testing.assert_array_equal(image[10, 6:], -10)


def test_coin_is_gone_after_pickup():
    env = placed((0.2, 0.22))
    assert codes(env)[2, 4] == 20
    step(env, (0.0, -0.05))
    image = codes(env)
    assert 20 not in image
    assert image[3, 4] == -5  # the agent now sits at cell (4, 3)


def test_wall_is_drawn_over_the_agent():
    image = codes(placed((0.1, 0.52), hole=0.8))  # agent cell (2, 10), on the wall row
    np.testing.assert_array_equal(image[10, :], np.where((np.arange(21) >= 12), 0, -10))
    assert image[11, 2] == -5 and image[9, 2] == -5  # the cross above and below the wall


def test_cross_is_clipped_at_the_border():
    image = codes(placed((0.0, 0.0)))
    assert image[0, 0] == -5 and image[1, 0] == -5 and image[0, 1] == -5
    assert (image == -5).sum() == 3


def test_rgb_render_matches_the_cells():
    env = placed((0.52, 0.27), hole=0.5)
    frame = env.render()
    scale = env.unwrapped.render_scale
    assert frame.shape == (21 * scale, 21 * scale, 3) and frame.dtype == np.uint8

    def colour(row, col):  # y up: cell row r is image row 20 - r
        return tuple(frame[(20 - row) * scale + scale // 2, col * scale + scale // 2])

    assert colour(5, 10) == (0, 0, 255)  # agent blue
    assert colour(2, 4) == (255, 215, 0)  # coin yellow
    assert colour(16, 18) == (0, 200, 0)  # goal green
    assert colour(10, 0) == (0, 0, 0)  # wall black
    assert colour(10, 10) == (255, 255, 255)  # hole
    assert env.unwrapped.render() is not None
    assert PixelWorldGymEnv().render() is None


def test_pixel_noise_is_seeded_and_flagged_in_the_spaces():
    env = PixelWorldGymEnv(pixel_noise=0.5)
    a, _ = env.reset(seed=5)
    b, _ = env.reset(seed=5)
    np.testing.assert_array_equal(a, b)
    assert np.isinf(env.observation_space.high).all()
    assert not np.array_equal(a, PixelWorldGymEnv().reset(seed=5)[0])


def test_info_and_keys_carry_state_and_events():
    _, info = PixelWorldGymEnv().reset(seed=0, options={"agent": (0.3, 0.3), "hole": 0.4})
    assert set(info) == {"state", "coin_collected", "delivered", "bumped"}
    np.testing.assert_allclose(info["state"], [0.3, 0.3, 0.4, 0.0], atol=1e-7)
    td = PixelWorldEnv(batch_size=2, seed=0).rollout(2)
    for key in ("state", "coin_collected", "delivered", "bumped", "step_count"):
        assert ("next", key) in td.keys(True)
    assert rwdr.envs.PixelWorldEnv is PixelWorldEnv
