"""task=gym on Gymnasium's own envs and on an env that ends its episodes at known steps
(docs/method.md, "Gymnasium tasks")."""

from __future__ import annotations

import re

import gymnasium as gym
import numpy as np
import pytest
import torch
from torchrl.envs.utils import check_env_specs

import tests.support.countdown  # noqa: F401  (registers rwdr_tests/Countdown-v0)
from rwdr.builders import RolloutCollector, make_collector
from rwdr.envs.gym_batch import GymBatchEnv
from rwdr.evaluate import evaluate
from rwdr.policies import LinearGaussianHead, make_policy
from rwdr.reducers import Identity, Standardized
from rwdr.refit import episode_batch
from tests.support.cli import read_metrics, rwdr_train_in_process
from tests.test_reliability import error_lines, metrics_without_wall_time

COUNTDOWN = "tests.support.countdown:rwdr_tests/Countdown-v0"


def countdown_env(batch: int, seed=0, horizon: int = 100, **kwargs) -> GymBatchEnv:
    return GymBatchEnv(
        lambda: gym.make("rwdr_tests/Countdown-v0", max_episode_steps=horizon, **kwargs),
        batch,
        seed=seed,
    )


def zero_policy(n_features: int = 3, n_actions: int = 2):
    head = LinearGaussianHead(n_features, n_actions, init_std=1.0)
    return make_policy(Identity(n_features), head, return_log_prob=False)


def test_batched_env_passes_torchrl_check_env_specs():
    check_env_specs(countdown_env(3))
    pytest.importorskip("mujoco")
    check_env_specs(GymBatchEnv(lambda: gym.make("InvertedPendulum-v5"), 2, seed=0))


def test_ended_rows_are_absorbing_until_reset():
    """Stepped past its end, a row repeats its last observation with reward 0 and done set;
    its env is never stepped again (Gymnasium would refuse), and a reset starts it afresh."""
    env = countdown_env(5, seed=1)
    td = env.reset()
    lengths = td["observation"][:, 0].long()
    assert len(set(lengths.tolist())) > 1  # rows end at different steps
    for t in range(1, 9):
        td = env.step(td.set("action", torch.zeros(5, 2)))
        nxt = td["next"]
        alive = t <= lengths
        assert nxt["reward"].squeeze(-1).tolist() == alive.float().tolist()
        assert nxt["done"].squeeze(-1).tolist() == (t >= lengths).tolist()
        assert nxt["terminated"].squeeze(-1).tolist() == (t >= lengths).tolist()
        assert nxt["observation"][:, 1].tolist() == torch.minimum(lengths, torch.tensor(t)).tolist()
        td = nxt.exclude("reward")
    td["_reset"] = torch.tensor([True, False, False, False, False]).reshape(5, 1)
    again = env.reset(td)
    assert again["observation"][0, 1] == 0 and again["observation"][1, 1] == lengths[1]


def linear_policy(n_features: int = 3, n_actions: int = 2):
    """A controller whose mean reads every feature, through an affine reducer, with log-probs."""
    generator = torch.Generator().manual_seed(5)
    head = LinearGaussianHead(n_features, n_actions, init_std=0.3)
    head.K.copy_(torch.randn(n_actions, n_features, generator=generator))
    head.k.copy_(torch.randn(n_actions, generator=generator))
    reducer = Standardized(Identity(n_features), torch.full((n_features,), 2.0), torch.ones(3))
    return make_policy(reducer, head, return_log_prob=True)


def test_collected_batches_equal_torchrl_s_collector_and_generic_step_and_reset(monkeypatch):
    """rwdr's collection cuts TorchRL's per-step cost (docs/benchmarks.md, item 9):
    RolloutCollector's plain loop with the policy fixed for a batch, and GymBatchEnv's own
    step, next root and reset of ended rows. Its batches, of rows ending at different steps,
    must be those of TorchRL's own Collector over EnvBase's generic step_and_maybe_reset and
    maybe_reset, entry for entry; also after the controller changes between batches (a
    refit), which the fixed policy must see."""
    from torchrl.collectors import Collector
    from torchrl.envs import EnvBase

    from rwdr import builders

    stacked = []  # what the plain loop's leaf-by-leaf stack returned: it must be what is compared
    leaf_by_leaf = builders._stacked_leaf_by_leaf
    monkeypatch.setattr(
        builders,
        "_stacked_leaf_by_leaf",
        lambda *args: stacked.append(leaf_by_leaf(*args)) or stacked[-1],
    )
    batches = []
    for generic in (False, True):
        env = countdown_env(4, seed=3)
        policy = linear_policy()
        if generic:
            env._step_and_maybe_reset = lambda td, env=env: EnvBase._step_and_maybe_reset(env, td)
            env.maybe_reset = lambda td, env=env: EnvBase.maybe_reset(env, td)
        torch.manual_seed(0)
        collector = make_collector(env, policy, 4 * 20, Collector if generic else RolloutCollector)
        assert type(collector) is (Collector if generic else RolloutCollector)
        assert generic or collector._takes_no_option()  # the plain loop is what is compared
        found = []
        for batch, index in zip(collector, range(3), strict=False):
            found.append(batch.clone())
            if index == 1:  # a refit in place between batches
                policy.head.K.mul_(-0.5)
                policy.head.scale_tril.mul_(2.0)
        batches.append(found)
        collector.shutdown()
    for ours, generic in zip(*batches, strict=True):
        assert int(ours["next", "done"].sum()) > 8  # many partial resets
        assert set(ours.keys(True, True)) == set(generic.keys(True, True))
        for key in generic.keys(True, True):
            assert torch.equal(ours[key], generic[key]), key
        assert ours.device == generic.device == torch.device("cpu")
    assert not torch.equal(batches[0][2]["scale"], batches[0][1]["scale"])  # the refit shows
    assert len(stacked) >= 3 and all(stacked)  # zip draws one batch more than it keeps


def test_actions_reach_the_env_clipped_and_the_batch_keeps_the_sample():
    env = countdown_env(2)
    td = env.reset().set("action", torch.tensor([[3.0, -0.2], [-7.0, 0.4]]))
    td = env.step(td)
    received = np.stack([e.unwrapped.last_action for e in env._envs])
    np.testing.assert_allclose(received, [[0.5, -0.2], [-0.5, 0.4]], rtol=1e-6)
    assert torch.equal(td["action"], torch.tensor([[3.0, -0.2], [-7.0, 0.4]]))


def test_the_refit_gets_every_complete_episode_and_nothing_after_an_end():
    """Rows of 12 steps hold several Countdown episodes: every one that ended is kept, with
    return L (its length, shown in its first observation) and return to go L - t; a row's
    unfinished last episode is not. ``first`` keeps one episode a row."""
    rows, steps = 4, 12
    env = countdown_env(rows, seed=3)
    collector = make_collector(env, zero_policy(), rows * steps)
    batch = next(iter(collector)).clone()
    collector.shutdown()
    done = batch["next", "done"].squeeze(-1)
    episodes = episode_batch(batch, {}, "complete")
    samples = episodes.samples
    observation = samples["observation"]
    lengths, t = observation[:, 0], observation[:, 1]
    starts = t == 0
    assert episodes.episode_returns.numel() == int(done.sum()) == int(starts.sum())
    assert episodes.episode_returns.tolist() == lengths[starts].tolist()
    assert samples["return_to_go"].squeeze(-1).tolist() == (lengths - t).tolist()
    assert samples.numel() == int(lengths[starts].sum())  # every step of each, nothing else
    assert samples.numel() < rows * steps  # the unfinished tails are left out
    first = episode_batch(batch, {}, "first")
    assert first.episode_returns.numel() == rows
    assert first.episode_returns.tolist() == batch["observation"][:, 0, 0].tolist()


def test_success_rates_are_per_episode():
    """A flag set on the last step of even-length episodes: its rate is the fraction of the
    complete episodes that are even, not of rows."""
    env = countdown_env(4, seed=5)
    collector = make_collector(env, zero_policy(), 4 * 15)
    batch = next(iter(collector)).clone()
    collector.shutdown()
    lengths = batch["observation"][..., 0]
    flag = batch["next", "done"] & (lengths.unsqueeze(-1) % 2 == 0)
    batch.set(("next", "even"), flag)
    episodes = episode_batch(batch, {"even_rate": "even"}, "complete")
    returns = episodes.episode_returns
    assert episodes.successes["even_rate"] == pytest.approx((returns % 2 == 0).float().mean())


def test_evaluation_runs_each_row_to_its_own_end():
    """The noise-free evaluation of rows that end at different steps (one truncated by the
    horizon): each row's return is its first episode's, min(L, horizon)."""
    horizon = 4
    lengths = countdown_env(6, seed=9, horizon=horizon).reset()["observation"][:, 0]
    result = evaluate(countdown_env(6, seed=9, horizon=horizon), zero_policy(), horizon)
    expected = torch.clamp(lengths, max=horizon)
    assert (lengths > horizon).any() and (lengths < horizon).any()
    assert result["return"] == pytest.approx(expected.mean().item())


def _train(tmp_path, *overrides):
    code, stderr = rwdr_train_in_process(
        *overrides, "log.progress=false", "log.tensorboard=false", f"hydra.run.dir={tmp_path}"
    )
    assert code in (0, None), stderr[-3000:]
    single = (tmp_path / "metrics.csv").exists()
    return read_metrics(tmp_path, include_start=True) if single else None


def test_start_statistics_come_from_complete_episodes(tmp_path):
    """task.standardize: loc and scale are the mean and std of the start controller's
    observations of complete episodes (Countdown's third feature is constant: scale 1)."""
    from omegaconf import OmegaConf

    from rwdr.builders import (
        STANDARDIZE_SEED_OFFSET,
        build_reducer,
        initial_controller_observations,
    )
    from rwdr.tasks import make_task
    from tests.test_train import quiet_config

    cfg = quiet_config("task=gym", f"task.id={COUNTDOWN}", "task.horizon=10", "task.episodes=3")
    OmegaConf.set_struct(cfg, False)
    task = make_task(cfg.task, torch.device("cpu"))
    reducer = build_reducer(cfg, task)
    sample = torch.cat(
        list(initial_controller_observations(cfg, task, 30, STANDARDIZE_SEED_OFFSET))
    )
    lengths, t = sample[:, 0], sample[:, 1]
    assert bool((t < lengths).all())  # no step after an end
    assert reducer.loc.tolist() == pytest.approx(sample.mean(0).tolist())
    assert reducer.scale[2] == 1.0


def test_a_terminating_env_trains_and_counts_its_episodes(tmp_path):
    rows = _train(
        tmp_path,
        "task=gym",
        f"task.id={COUNTDOWN}",
        "task.horizon=10",
        "task.episodes=3",
        "iterations=2",
        "eval.episodes=4",
        "eval.every=1",
        "reducer=pca",
    )
    assert [int(r["env_steps"]) for r in rows] == [0, 30, 60]
    per_iteration = np.diff([0] + [int(r["episodes"]) for r in rows[1:]])
    assert all(n >= 3 * 10 // 6 for n in per_iteration)  # rows go on after an early end
    assert all(2 <= float(r["train_return"]) <= 6 for r in rows[1:])  # returns are L
    assert all(2 <= float(r["eval_return"]) <= 6 for r in rows)


MUJOCO_IDS = ["InvertedPendulum-v5", "InvertedDoublePendulum-v5", "Reacher-v5", "Swimmer-v5"]
MUJOCO_IDS += ["HalfCheetah-v5", "Hopper-v5"]


@pytest.mark.parametrize(
    "env_id", ["Pendulum-v1", "MountainCarContinuous-v0", *MUJOCO_IDS], ids=lambda i: i
)
def test_gymnasium_envs_run_two_iterations(tmp_path, env_id):
    if env_id in MUJOCO_IDS:
        pytest.importorskip("mujoco")
    horizon = 200
    rows = _train(
        tmp_path,
        "task=gym",
        f"task.id={env_id}",
        f"task.horizon={horizon}",
        "task.episodes=2",
        "iterations=2",
        "eval.episodes=3",
        "eval.every=1",
        "reducer=rwpca",
    )
    assert [int(r["env_steps"]) for r in rows] == [0, 2 * horizon, 4 * horizon]
    assert all(np.isfinite(float(r["eval_return"])) for r in rows)
    assert all(np.isfinite(float(r["train_return"])) for r in rows[1:])


def test_trials_in_lockstep_equal_single_runs(tmp_path):
    common = ["task=gym", f"task.id={COUNTDOWN}", "task.horizon=10", "task.episodes=3"]
    common += ["iterations=3", "eval.episodes=4", "eval.every=1", "reducer=rwpca"]
    singles = [_train(tmp_path / str(seed), *common, f"seed={seed}") for seed in (0, 1)]
    _train(tmp_path / "lockstep", *common, "seed=0", "trials=2")
    for seed, single in enumerate(singles):
        trial = metrics_without_wall_time(tmp_path / "lockstep" / f"seed={seed}")
        assert trial == metrics_without_wall_time(tmp_path / str(seed))
        assert len(trial) == len(single) - 1 == 3


def test_resumed_gym_run_equals_an_uninterrupted_one(tmp_path):
    common = ["task=gym", f"task.id={COUNTDOWN}", "task.horizon=10", "task.episodes=3"]
    common += ["eval.episodes=4", "eval.every=1", "reducer=rwpca"]
    _train(tmp_path / "whole", *common, "iterations=4")
    _train(tmp_path / "parts", *common, "iterations=2")
    _train(tmp_path / "parts", *common, "iterations=4", "resume=true")
    whole = metrics_without_wall_time(tmp_path / "whole")
    assert len(whole) == 4 and metrics_without_wall_time(tmp_path / "parts") == whole


@pytest.mark.parametrize(
    ("env", "says"),
    [
        (
            "rwdr_tests/WrongShape-v0",
            "its step raised ValueError: it returned an observation of "
            "shape (2,); its observation_space has shape (3,)",
        ),
        ("rwdr_tests/TextReward-v0", "its step raised TypeError: its reward must be a number"),
    ],
)
def test_a_user_env_that_returns_the_wrong_thing_is_one_line(tmp_path, env, says):
    """Met at start (the observation statistics step it first): exit 2, one line."""
    code, stderr = rwdr_train_in_process(
        "task=gym",
        f"task.id=tests.support.countdown:{env}",
        "task.episodes=2",
        "log.progress=false",
        f"hydra.run.dir={tmp_path}",
    )
    lines = error_lines(stderr)
    assert code == 2 and len(lines) == 1 and "Traceback" not in stderr, lines
    assert f"{env}': {says}" in lines[0]


def _final_return(tmp_path, name: str, *overrides: str) -> float:
    common = ["task=gym", "task.id=InvertedPendulum-v5", "task.episodes=10", "iterations=30"]
    common += ["eval.episodes=20", "eval.every=10", "seed=0"]
    rows = _train(tmp_path / name, *common, *overrides)
    return float(rows[-1]["eval_return"])


@pytest.mark.slow  # three runs of 30 iterations, 300,000 env steps each: ~3-5 minutes
@pytest.mark.xfail(
    strict=True,
    reason="rwPCA's default (dims_rule=threshold) keeps the 60 random walks, whose variance "
    "dominates, and cuts 6 directions at its first refit: at 15 iterations rwpca 26 against "
    "none 65 and clean rwpca 351 (docs/method.md, 'Dimension rules'); no rule measured so far "
    "does better than none there",
)
def test_rwpca_learns_inverted_pendulum_through_60_distractors(tmp_path):
    """Budget 30 iterations x 10 episodes: rwpca with 60 distractor features reaches a third of
    what it reaches on the clean env, and reducer=none does no better."""
    pytest.importorskip("mujoco")
    clean = _final_return(tmp_path, "clean", "reducer=rwpca")
    distracted = ["task.distractors.dims=60"]
    rwpca = _final_return(tmp_path, "rwpca", "reducer=rwpca", *distracted)
    none = _final_return(tmp_path, "none", "reducer=none", *distracted)
    assert rwpca >= clean / 3, (rwpca, clean)
    assert none <= rwpca, (none, rwpca)


class _RewardOf(gym.Env):
    """One-dim env whose step returns the reward it was given, and raises what it was given."""

    observation_space = gym.spaces.Box(-1.0, 1.0, (1,), np.float32)
    action_space = gym.spaces.Box(-1.0, 1.0, (1,), np.float32)

    def __init__(self, reward=0.0, error=None):
        self.reward, self.error = reward, error

    def reset(self, *, seed=None, options=None):
        return np.zeros(1, np.float32), {}

    def step(self, action):
        if self.error is not None:
            raise self.error
        return np.zeros(1, np.float32), self.reward, False, False, {}


@pytest.mark.parametrize(
    "reward, expected",
    [(1, 1.0), (-3, -3.0), (True, 1.0), (np.float32(0.5), 0.5), (np.int64(7), 7.0), (2.5, 2.5)],
)
def test_a_user_env_s_numeric_rewards_come_back_as_floats(reward, expected):
    """The relay's fast path (a Python int or float, InvertedPendulum's int among them) and its
    general check give the same float; the env's own exceptions come back naming the env."""
    from rwdr.tasks import _UserEnv

    env = _UserEnv(_RewardOf(reward), "task.id 'x'")
    env.reset()
    value = env.step(np.zeros(1, np.float32))[1]
    assert type(value) is float and value == expected


@pytest.mark.parametrize(
    "reward, error, says",
    [
        (10**40, None, "its reward 1e+40 does not fit the float32"),
        ("1", None, "its reward must be a number"),
        (0.0, ValueError("boom"), "task.id 'x': its step raised ValueError: boom"),
    ],
)
def test_a_user_env_s_bad_reward_or_error_is_named(reward, error, says):
    from rwdr.errors import UserPartError
    from rwdr.tasks import _UserEnv

    env = _UserEnv(_RewardOf(reward, error), "task.id 'x'")
    env.reset()
    with pytest.raises(UserPartError, match=re.escape(says)) as raised:
        env.step(np.zeros(1, np.float32))
    assert error is None or raised.value.__cause__ is error
