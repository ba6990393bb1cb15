"""The DDPG baseline (docs/method.md "Baselines"): outputs of a tiny run, the architecture, the
optimisers, the soft target update, the TD(0) target, OU exploration, learning on a contextual
bandit, the replay storage, and trials in lockstep (the learner IS TorchRL's DDPGLoss, per
trial, on stacked parameters; lockstep runs against single runs)."""

import csv
import json
import math
from pathlib import Path

import pytest
import torch
from hydra import compose, initialize_config_dir
from tensordict import TensorDict
from torchrl.data import Bounded
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.modules import Actor, OrnsteinUhlenbeckProcessModule, ValueOperator
from torchrl.objectives import DDPGLoss, SoftUpdate, ValueEstimators

from rwdr.baselines.ddpg import (
    FINAL_LAYER_INIT,
    LOSS_KEYS,
    TRANSITION_KEYS,
    TrialNoise,
    bytes_per_transition,
    compacts_observations,
    continued_generator,
    discounted_returns_to_go,
    make_lockstep_learner,
    make_networks,
    make_replay_buffer,
    run_ddpg,
    run_ddpg_trials,
)
from rwdr.builders import seed_everything
from rwdr.config import ConfigError, register_configs
from rwdr.recorder import BASE_COLUMNS
from rwdr.tasks import make_task
from tests.support.cli import rwdr_train_in_process

ROOT = Path(__file__).resolve().parents[1]
CONF = str(ROOT / "conf")
CPU = torch.device("cpu")
register_configs()


@pytest.fixture(autouse=True)
def one_thread():
    """Measured here: with the 2 shared cores busy, a DDPG update takes 10-13 ms on one thread
    and 75-570 ms on two (the threads wait for each other)."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def ddpg_config(*overrides):
    with initialize_config_dir(config_dir=CONF, version_base="1.3"):
        return compose("config", overrides=["baseline=ddpg", *overrides])


def pixelworld_learner(*overrides, seeds=(0,)):
    """The config, the task and the run's learner of ``seeds`` (one trial: a single run)."""
    cfg = ddpg_config(*overrides)
    task = make_task(cfg.task, CPU)
    spec = task.make_env(1, 0).action_spec_unbatched
    return cfg, task, make_lockstep_learner(cfg.baseline, list(seeds), task.n_features, spec, CPU)


def trial(td: TensorDict, k: int = 0) -> dict:
    """Trial k's slice of a stacked parameter tensordict, flat names without the Ensemble's
    ``params.`` level."""
    return {name.replace("params.", ""): v[k] for name, v in td.flatten_keys(".").items()}


def random_transitions(n: int, n_features: int, spec: Bounded, terminated: bool = False):
    flag = torch.full((n, 1), terminated)
    return TensorDict(
        observation=torch.randn(n, n_features),
        action=spec.rand((n,)),
        next=TensorDict(
            observation=torch.randn(n, n_features),
            reward=torch.randn(n, 1),
            done=flag.clone(),
            terminated=flag.clone(),
            batch_size=[n],
        ),
        batch_size=[n],
    )


def one_trial(batch: TensorDict) -> TensorDict:
    """A minibatch of one trial as the learner takes it: [1, N]."""
    return batch.select(*LOSS_KEYS).unsqueeze(0)


# -- end to end --------------------------------------------------------------------------------
def test_tiny_run_writes_metrics_summary_and_tensorboard(tmp_path):
    code, stderr = rwdr_train_in_process(
        "baseline=ddpg",
        "task.episodes=4",
        "task.horizon=30",
        "iterations=2",
        "eval.every=1",
        "eval.episodes=6",
        "baseline.updates_per_step=0.5",
        "log.progress=false",
        f"hydra.run.dir={tmp_path}",
    )
    assert code == 0, stderr[-3000:]

    with open(tmp_path / "metrics.csv") as file:
        start, *rows = list(csv.DictReader(file))
    assert start["iteration"] == "0" and start["eval_return"] != "" and start["train_return"] == ""
    assert [int(r["iteration"]) for r in rows] == [1, 2]
    assert list(rows[0])[: len(BASE_COLUMNS)] == list(BASE_COLUMNS)
    assert [int(r["env_steps"]) for r in rows] == [120, 240]
    assert [int(r["episodes"]) for r in rows] == [4, 8]
    for row in rows:
        assert row["eval_return"] != "" and float(row["eval_return"]) <= 2.0
        assert row["eval_return_std"] != "" and float(row["eval_return_std"]) >= 0
        assert row["dims"] == "441" and row["eta"] == "" and row["kl"] == ""
        assert 0 <= float(row["eval_delivery_rate"]) <= float(row["eval_coin_rate"]) <= 1
        assert 0 <= float(row["train_delivery_rate"]) <= float(row["train_coin_rate"]) <= 1
        assert math.isfinite(float(row["train_return"])) and float(row["seconds"]) > 0

    summary = json.loads((tmp_path / "summary.json").read_text())
    for key in (
        "final_eval_return",
        "best_eval_return",
        "dims",
        "iterations",
        "env_steps",
        "converged",
        "skipped",
        "wall_seconds",
        "final_eval_coin_rate",
        "final_eval_delivery_rate",
        "updates",
        "seconds_per_update",
        "final_q_pred",
        "final_discounted_return",
        "final_q_initial",
        "final_discounted_return_initial",
        "final_train_return",
    ):
        assert key in summary, key
    assert summary["config"]["baseline"]["name"] == "ddpg"
    assert summary["iterations"] == 2 and summary["env_steps"] == 240 and summary["dims"] == 441
    assert summary["converged"] is False and summary["skipped"] == 0
    # 120 first-episode steps per batch at most; the first batch already fills a minibatch.
    assert 0 < summary["updates"] <= 120 and summary["seconds_per_update"] > 0
    assert summary["final_eval_return"] == pytest.approx(float(rows[-1]["eval_return"]), rel=1e-5)
    assert summary["best_eval_return"] == pytest.approx(
        max(float(r["eval_return"]) for r in rows), rel=1e-5
    )

    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    events = EventAccumulator(str(tmp_path / "tensorboard"))
    events.Reload()
    scalars = set(events.Tags()["scalars"])
    assert {
        "train/return",
        "ddpg/critic_loss",
        "ddpg/q_initial",
        "eval/return",
        "eval/delivery_rate",
        "time/iteration_seconds",
        "time/seconds_per_update",
    } <= scalars
    assert [e.step for e in events.Scalars("train/return")] == [120, 240]


LQR_RUN = (
    "task=lqr",
    "task.episodes=3",
    "task.horizon=10",
    "iterations=2",
    "eval.episodes=3",
    "baseline.updates_per_step=0.5",
    "baseline.batch_size=8",
    "log.progress=false",
    "log.tensorboard=false",
    "threads=1",
)


def test_lqr_runs_in_process_twice_the_same_and_does_not_resume(tmp_path, capsys):
    """``baseline=ddpg`` on the LQR through rwdr.train.run (a few seconds): a finished run's
    summary, the same seed twice gives the same rows and summary bit for bit (timings
    aside), ``resume=true`` starts over (no checkpoint: the replay buffer is not saved) and
    trials in lockstep skip a finished trial under ``skip_finished``."""
    from rwdr.train import run

    summaries = [run(ddpg_config(*LQR_RUN), tmp_path / name, overrides=[]) for name in "ab"]
    assert summaries[0]["iterations"] == 2 and summaries[0]["updates"] == 30
    assert math.isfinite(summaries[0]["final_eval_return"])
    assert read_run(tmp_path / "a") == read_run(tmp_path / "b")

    run(ddpg_config(*LQR_RUN, "resume=true"), tmp_path / "a", overrides=["resume=true"])
    assert "baseline=ddpg does not resume: starting over" in capsys.readouterr().err
    (rows, summary), (their_rows, their_summary) = (
        read_run(tmp_path / "a"),
        read_run(tmp_path / "b"),
    )
    assert summary.pop("config")["resume"] and not their_summary.pop("config")["resume"]
    assert (rows, summary) == (their_rows, their_summary)
    assert not list((tmp_path / "a").glob("checkpoint*"))

    cfg = ddpg_config(*LQR_RUN, "trials=2", "skip_finished=true")
    run(cfg, tmp_path / "trials", overrides=["trials=2", "skip_finished=true"])
    finished = sorted(p.parent.name for p in (tmp_path / "trials").rglob("summary.json"))
    assert len(finished) == 2
    run(cfg, tmp_path / "trials", overrides=["trials=2", "skip_finished=true"])
    assert capsys.readouterr().err.count("is finished (summary.json exists): skipped") == 2


# -- architecture and optimisers ---------------------------------------------------------------
def linear_shapes(module):
    return [
        (m.in_features, m.out_features) for m in module.modules() if isinstance(m, torch.nn.Linear)
    ]


def test_architecture_init_and_tanh_output_in_the_box():
    cfg, task, learner = pixelworld_learner()
    spec = task.make_env(1, 0).action_spec_unbatched
    assert list(cfg.baseline.hidden) == [400, 300]
    seed_everything(0)
    actor, critic = make_networks(cfg.baseline, task.n_features, spec, CPU)
    assert linear_shapes(actor) == [(441, 400), (400, 300), (300, 2)]
    # The action joins the critic at its second layer: 400 + 2 inputs.
    assert linear_shapes(critic) == [(441, 400), (402, 300), (300, 1)]
    assert not any(isinstance(m, torch.nn.Dropout) for m in actor.modules())
    assert not any(isinstance(m, torch.nn.Dropout) for m in critic.modules())
    for net in (actor, critic):
        linears = [m for m in net.modules() if isinstance(m, torch.nn.Linear)]
        for layer in linears[:-1]:
            bound = 1 / math.sqrt(layer.in_features)
            assert layer.weight.abs().max() <= bound and layer.weight.abs().max() > 0.9 * bound
        assert linears[-1].weight.abs().max() <= FINAL_LAYER_INIT
        assert linears[-1].bias.abs().max() <= FINAL_LAYER_INIT
    # the learner of seed 0 starts from these very networks, stacked (K = 1)
    stacked = trial(learner.loss.actor_network_params)
    for name, p in actor.state_dict().items():
        assert torch.equal(stacked[f"module.{name}"], p), name

    box = cfg.task.max_speed
    with torch.no_grad():
        for scale in (1.0, 1e4):
            td = TensorDict(observation=scale * torch.randn(256, 441), batch_size=[256])
            action = learner.policy(td)["action"]
            assert action.shape == (256, 2) and action.abs().max() <= box
        assert action.abs().max() > 0.99 * box  # tanh saturates at the box, not inside it
        q = learner.q(td["observation"], action)
        assert q.shape == (256,)


def test_optimisers_weight_decay_on_the_critic_only():
    cfg, _, learner = pixelworld_learner()
    b = cfg.baseline
    assert isinstance(learner.critic_optimizer, torch.optim.Adam)
    (critic_group,) = learner.critic_optimizer.param_groups
    (actor_group,) = learner.actor_optimizer.param_groups
    assert critic_group["weight_decay"] == b.critic_weight_decay == 1e-2
    assert actor_group["weight_decay"] == 0
    assert critic_group["lr"] == b.critic_lr == 1e-3 and actor_group["lr"] == b.actor_lr == 1e-4
    assert critic_group["fused"] is actor_group["fused"] is True  # baseline.fused_adam
    critic_ids = {id(p) for p in critic_group["params"]}
    actor_ids = {id(p) for p in actor_group["params"]}
    assert critic_ids == {id(p) for p in learner.critic.parameters()}
    # the collector's actor learns: the policy reads the very Parameters the Adam steps
    assert actor_ids == {id(p) for p in learner.policy.parameters()}
    for params, ids in (
        (learner.loss.value_network_params, critic_ids),
        (learner.loss.actor_network_params, actor_ids),
    ):
        learnable = [v for v in params.flatten_keys().values() if v.requires_grad]
        assert {id(v) for v in learnable} == ids  # the loss trains these very tensors
    assert learner.noise.ou.theta == b.ou_theta


def test_soft_update_moves_the_targets_by_tau():
    cfg, task, learner = pixelworld_learner()
    tau = cfg.baseline.tau
    loss = learner.loss
    spec = task.make_env(1, 0).action_spec_unbatched
    batch = random_transitions(cfg.baseline.batch_size, task.n_features, spec)
    targets_before = {
        "actor": loss.target_actor_network_params.detach().clone(),
        "value": loss.target_value_network_params.detach().clone(),
    }
    online_before = loss.actor_network_params.detach().clone()
    # The targets start equal to the online nets.
    assert (targets_before["actor"] == online_before).all()
    learner.update(one_trial(batch), [True])
    for name, online in (
        ("actor", loss.actor_network_params),
        ("value", loss.value_network_params),
    ):
        target = getattr(loss, f"target_{name}_network_params")
        moved = 0
        for key, before in targets_before[name].flatten_keys().items():
            expected = (1 - tau) * before + tau * online.flatten_keys()[key].detach()
            torch.testing.assert_close(target.flatten_keys()[key].detach(), expected)
            moved += (target.flatten_keys()[key] != before).sum().item()
        assert moved > 0, name
    assert not (loss.actor_network_params.detach() == online_before).all()


def test_td0_target_bootstraps_with_gamma_unless_terminated():
    cfg, task, learner = pixelworld_learner()
    spec = task.make_env(1, 0).action_spec_unbatched
    batch = random_transitions(8, task.n_features, spec)
    batch["next", "terminated"][:4] = True
    batch["next", "done"][:4] = True
    loss = learner.loss
    with torch.no_grad():
        out = loss(one_trial(batch))
        nxt = one_trial(batch)["next"]
        with loss.target_actor_network_params.to_module(loss.actor_network):
            nxt = loss.actor_network(nxt)
        with loss.target_value_network_params.to_module(loss.value_network):
            q_next = loss.value_network(nxt)["state_action_value"].squeeze(-1)
    reward = batch["next", "reward"].squeeze(-1)
    alive = ~batch["next", "terminated"].squeeze(-1)
    expected = reward + cfg.baseline.gamma * alive * q_next[0]
    torch.testing.assert_close(out["target_value"][0], expected)


def test_ou_noise_full_strength_in_box_units_and_off_when_deterministic():
    cfg, task, learner = pixelworld_learner()
    env = task.make_env(16, 0)
    from torchrl.envs import InitTracker, TransformedEnv

    env = TransformedEnv(env, InitTracker())
    with torch.no_grad():
        rollout = env.rollout(200, learner.exploration, break_when_any_done=False)
        with set_exploration_type(ExplorationType.DETERMINISTIC):
            td = rollout[:, 0].exclude("action")
            torch.testing.assert_close(
                learner.exploration(td.clone())["action"], learner.policy(td.clone())["action"]
            )
        mean = learner.policy(rollout.select("observation").clone())["action"]
    noise = rollout["action"] - mean
    assert learner.noise.eps.item() == learner.noise.eps_init.item()  # never annealed
    # Autocorrelated: the OU state is carried from step to step, reset at each episode start.
    lagged = torch.corrcoef(torch.stack([noise[:, 1:-1].flatten(), noise[:, 2:].flatten()]))
    assert lagged[0, 1] > 0.9
    # Sigma relative to the box half-width (0.05): at step 200 the OU std (dt 0.01) is about
    # sigma sqrt(dt) sqrt((1 - a^(2t)) / (1 - a^2)) half-widths, a = 1 - theta dt: ~0.25 * 0.05.
    late = noise[:, -1].std().item()
    assert 0.02 * cfg.task.max_speed < late < 0.5 * cfg.task.max_speed


def test_discounted_returns_to_go_by_hand():
    reward = torch.tensor([[1.0, 1.0, 1.0, 5.0], [1.0, 2.0, 3.0, 4.0]])
    valid = torch.tensor([[True, True, True, False], [True, True, True, True]])
    out = discounted_returns_to_go(reward, valid, 0.5)
    torch.testing.assert_close(out[0], torch.tensor([1.75, 1.5, 1.0, 0.0]))
    torch.testing.assert_close(out[1], torch.tensor([3.25, 4.5, 5.0, 4.0]))


# -- learning ----------------------------------------------------------------------------------
@pytest.mark.slow  # a learning run
def test_learns_a_contextual_bandit():
    """One-step episodes, r = -|a - clip(K s)|^2 (terminated): with the paper's learning rates,
    1000 updates cut the critic's TD error on held-out pairs and the actor's regret by > 5x."""
    cfg = ddpg_config("baseline.hidden=[64,64]")
    n_features, n_actions = 4, 2
    spec = Bounded(-1.0, 1.0, shape=(n_actions,))
    gain = torch.tensor([[0.8, -0.5, 0.0, 0.3], [0.0, 0.6, -0.7, 0.2]])

    def best(states):
        return (states @ gain.T).clamp(-1, 1)

    def bandit(n):
        data = random_transitions(n, n_features, spec, terminated=True)
        data["observation"] = torch.rand(n, n_features) * 2 - 1
        regret = (data["action"] - best(data["observation"])).pow(2).sum(-1, keepdim=True)
        data["next", "reward"] = -regret
        return data

    learner = make_lockstep_learner(cfg.baseline, [0], n_features, spec, CPU)
    buffer = make_replay_buffer(cfg.baseline, 10_000, CPU, seed=0)
    buffer.extend(bandit(10_000))
    held_out = bandit(2000)

    @torch.no_grad()
    def scores():
        q = learner.q(held_out["observation"], held_out["action"])
        td_error = (q - held_out["next", "reward"].squeeze(-1)).pow(2).mean().item()
        action = learner.policy(held_out.select("observation").clone())["action"]
        regret = (action - best(held_out["observation"])).pow(2).sum(-1).mean().item()
        return td_error, regret

    td_before, regret_before = scores()
    learner.train([buffer], [1000])
    td_after, regret_after = scores()
    assert td_after < 0.2 * td_before, (td_before, td_after)
    assert regret_after < 0.2 * regret_before, (regret_before, regret_after)


# -- replay storage ----------------------------------------------------------------------------
OBSERVATIONS = ("observation", ("next", "observation"))


def pixelworld_transitions(*overrides, steps: int = 40):
    """The config, the run's compaction decision and ``steps`` real flat pixelworld transitions."""
    cfg = ddpg_config(*overrides)
    env = make_task(cfg.task, CPU).make_env(2, 0)
    transitions = env.rollout(steps // 2).reshape(-1).select(*TRANSITION_KEYS)
    compact = compacts_observations(cfg.baseline, cfg.task, env.observation_spec["observation"])
    return cfg, compact, transitions


def test_compact_storage_holds_int8_and_samples_the_float_originals():
    cfg, compact, transitions = pixelworld_transitions()
    assert cfg.baseline.compact_observations == "auto" and compact  # pixel_noise 0: image codes
    buffer = make_replay_buffer(cfg.baseline, transitions.numel(), CPU, seed=0, compact=True)
    buffer.extend(transitions)
    assert transitions["observation"].dtype == torch.float32  # the caller's batch is untouched
    stored = buffer.storage[:]
    for key in OBSERVATIONS:
        assert stored[key].dtype == torch.int8, key
        torch.testing.assert_close(stored[key].float(), transitions[key], rtol=0, atol=0)
    assert stored["observation"].unique().tolist() == [-10, -5, 0, 10, 20]  # the image codes
    batch = buffer.sample()
    for key in OBSERVATIONS:
        original = transitions[key][batch["index"]]
        assert batch[key].dtype == torch.float32
        assert torch.equal(batch[key].view(torch.int32), original.view(torch.int32)), key

    # the very batches (indices and values) of a float32 buffer with the same seed
    plain = make_replay_buffer(cfg.baseline, transitions.numel(), CPU, seed=0, compact=False)
    plain.extend(transitions)
    twin = make_replay_buffer(cfg.baseline, transitions.numel(), CPU, seed=0, compact=True)
    twin.extend(transitions)
    for _ in range(3):
        a, b = plain.sample(), twin.sample()
        assert sorted(a.keys(True, True), key=str) == sorted(b.keys(True, True), key=str)
        for key, value in a.items(True, True):
            assert value.dtype == b[key].dtype and torch.equal(value, b[key]), key


@pytest.mark.parametrize("bad", [0.5, float("nan"), -0.0, 200.0])
def test_forced_compaction_of_non_integer_observations_raises_one_line(bad):
    cfg = ddpg_config("baseline.compact_observations=true")
    assert compacts_observations(cfg.baseline, cfg.task, None)
    spec = Bounded(-1.0, 1.0, shape=(2,))
    data = random_transitions(8, 441, spec)
    for key in OBSERVATIONS:
        data[key] = torch.randint(-128, 128, (8, 441), generator=torch.Generator().manual_seed(0))
        data[key] = data[key].float()
    make_replay_buffer(cfg.baseline, 8, CPU, seed=0, compact=True).extend(data)  # exact: stored
    data["next", "observation"][3, 7] = bad  # one value int8 cannot hold exactly
    buffer = make_replay_buffer(cfg.baseline, 8, CPU, seed=0, compact=True)
    with pytest.raises(ConfigError) as error:
        buffer.extend(data)
    message = str(error.value)
    assert "\n" not in message
    assert message.startswith("baseline.compact_observations:")
    assert "set baseline.compact_observations=false" in message
    assert f"(e.g. {bad:g})" in message  # the offending value
    assert len(buffer) == 0  # nothing was stored


@pytest.mark.parametrize(
    "overrides, expected",
    [
        (("task.pixel_noise=0.1",), False),  # arbitrary floats
        (("task.goal_value=10.5",), False),  # a non-integer code
        (("task.coin_value=200",), False),  # outside int8
        # bounded oscillations within int8: floats all the same
        (("task.distractors.dims=3", "task.distractors.kind=oscillation"), False),
        (("baseline.compact_observations=false",), False),
        ((), True),
    ],
)
def test_auto_compacts_integer_codes_only(overrides, expected):
    cfg, compact, transitions = pixelworld_transitions(*overrides, steps=4)
    assert compact is expected
    buffer = make_replay_buffer(cfg.baseline, transitions.numel(), CPU, seed=0, compact=compact)
    buffer.extend(transitions)
    dtype = torch.int8 if expected else torch.float32
    for key in OBSERVATIONS:
        assert buffer.storage[:][key].dtype == dtype, key
    if not expected:
        torch.testing.assert_close(buffer.storage[:]["observation"], transitions["observation"])


def test_auto_keeps_float32_off_pixelworld():
    cfg = ddpg_config("task=lqr")
    env = make_task(cfg.task, CPU).make_env(1, 0)
    assert not compacts_observations(cfg.baseline, cfg.task, env.observation_spec["observation"])


def test_bytes_per_transition_fit_a_million_in_under_a_gigabyte():
    from rwdr.bench.common import FULL
    from rwdr.bench.memory import ddpg_buffer_gb

    cfg, _, transitions = pixelworld_transitions(steps=4)
    sizes = {}
    for on in (True, False):
        buffer = make_replay_buffer(cfg.baseline, transitions.numel(), CPU, seed=0, compact=on)
        buffer.extend(transitions)
        sizes[on] = bytes_per_transition(buffer)
    # 2 x 441 int8 pixels, 2 float32 actions, float32 reward, 2 bool flags, the writer's int64 index
    assert sizes[True] == 2 * 441 + 2 * 4 + 4 + 2 + 8 == 904
    assert sizes[False] == sizes[True] + 2 * 441 * 3
    assert cfg.baseline.buffer_size * sizes[True] < 1.0e9 < cfg.baseline.buffer_size * sizes[False]
    # the bench computes the full protocol's storage from the same buffer
    assert ddpg_buffer_gb(FULL) == pytest.approx(1e6 * 904 / 1024**3)
    assert ddpg_buffer_gb(FULL) <= FULL.memory_limit_gb


# -- trials in lockstep ------------------------------------------------------------------------
LOCKSTEP_SEEDS = [3, 0, 11]


def learners(cfg, task, *seed_lists):
    spec = task.make_env(1, 0).action_spec_unbatched
    return [
        make_lockstep_learner(cfg.baseline, list(seeds), task.n_features, spec, CPU)
        for seeds in seed_lists
    ]


def stacked_state(learner) -> dict:
    """Every stacked tensor of the learner: online and target networks, Adam moments."""
    loss = learner.loss
    state = {
        f"{part}.{name}": v
        for part in ("actor", "value", "target_actor", "target_value")
        for name, v in getattr(loss, f"{part}_network_params").flatten_keys(".").items()
    }
    for part in ("actor", "critic"):
        optimizer = getattr(learner, f"{part}_optimizer")
        for i, p in enumerate(optimizer.param_groups[0]["params"]):
            for key in ("exp_avg", "exp_avg_sq"):
                if p in optimizer.state:
                    state[f"{part}_adam.{i}.{key}"] = optimizer.state[p][key]
    return state


def max_trial_difference(learner, k, single) -> float:
    """The largest |difference| between trial k's slice of ``learner`` and the K = 1
    ``single``, over every parameter, target and Adam moment (0 where ``single`` has taken
    no step)."""
    ours, theirs = stacked_state(learner), stacked_state(single)
    assert theirs.keys() <= ours.keys()
    return max(
        (ours[name][k] - theirs.get(name, torch.zeros_like(ours[name]))[0]).abs().max().item()
        for name in ours
    )


def reference_loss(cfg, task, seed):
    """TorchRL's DDPG loss of one trial, built as DDPGLoss's docs do, on the networks of
    ``seed``'s single run."""
    spec = task.make_env(1, 0).action_spec_unbatched
    seed_everything(seed)
    actor, critic = make_networks(cfg.baseline, task.n_features, spec, CPU)
    loss = DDPGLoss(
        Actor(actor, spec=spec),
        ValueOperator(critic, in_keys=["observation", "action"], out_keys=["state_action_value"]),
        delay_actor=True,
        delay_value=True,
    )
    loss.make_value_estimator(ValueEstimators.TD0, gamma=cfg.baseline.gamma)
    SoftUpdate(loss, tau=cfg.baseline.tau)
    return loss


def test_the_loss_is_torchrl_ddpgloss_per_trial():
    """K = 2 stacked trials on a [2, 64] batch: each trial's critic loss, actor loss, TD(0)
    targets and gradients are those of TorchRL's DDPGLoss on that trial's networks and
    minibatch alone (within float32 rounding of the vmapped matmuls)."""
    cfg = ddpg_config()
    task = make_task(cfg.task, CPU)
    spec = task.make_env(1, 0).action_spec_unbatched
    seeds = [3, 11]
    (learner,) = learners(cfg, task, seeds)
    batches = [random_transitions(64, task.n_features, spec) for _ in seeds]
    batches[0]["next", "terminated"][::3] = True  # TD(0) stops at terminal steps
    batch = torch.stack(batches).select(*LOSS_KEYS)
    stats = learner.loss(batch.clone())
    (stats["loss_actor"].mean(-1) + stats["loss_value"].mean(-1)).sum().backward()
    for k, seed in enumerate(seeds):
        reference = reference_loss(cfg, task, seed)
        theirs = reference(batches[k].select(*LOSS_KEYS).clone())
        (theirs["loss_actor"] + theirs["loss_value"]).backward()
        close = {"rtol": 1e-5, "atol": 1e-7}
        torch.testing.assert_close(stats["loss_value"][k].mean(), theirs["loss_value"], **close)
        torch.testing.assert_close(stats["loss_actor"][k].mean(), theirs["loss_actor"], **close)
        torch.testing.assert_close(stats["target_value"][k], theirs["target_value"], **close)
        for part in ("actor", "value"):
            ours = trial(getattr(learner.loss, f"{part}_network_params"), k)
            params = getattr(reference, f"{part}_network_params").flatten_keys(".")
            for name, p in params.items():
                if p.requires_grad:
                    grad = getattr(learner.loss, f"{part}_network_params").flatten_keys(".")
                    grad = grad[name.replace("module.", "module.params.", 1)].grad[k]
                    torch.testing.assert_close(grad, p.grad, rtol=1e-4, atol=1e-8)
                    assert torch.equal(ours[name], p.detach()), name  # the same init


def test_lockstep_updates_track_single_runs():
    """K = 3 trials against the K = 1 learners of their seeds, on the same minibatches: 10
    updates later every parameter, target and Adam moment agrees to float32 rounding of the
    vmapped matmuls (docs/method.md, "Baselines", gives the measured difference), and the
    trials learn apart."""
    cfg = ddpg_config()
    task = make_task(cfg.task, CPU)
    spec = task.make_env(1, 0).action_spec_unbatched
    lockstep, *singles = learners(cfg, task, LOCKSTEP_SEEDS, *[[s] for s in LOCKSTEP_SEEDS])
    for _ in range(10):
        batches = [random_transitions(64, task.n_features, spec) for _ in LOCKSTEP_SEEDS]
        for batch in batches[:2]:
            batch["next", "terminated"][::3] = True
        stats = lockstep.update(torch.stack(batches).select(*LOSS_KEYS), [True] * 3)
        for k, (single, batch) in enumerate(zip(singles, batches, strict=True)):
            expected = single.update(one_trial(batch), [True])
            torch.testing.assert_close(stats[k], expected[0], rtol=1e-5, atol=1e-6)
    for k, single in enumerate(singles):
        assert max_trial_difference(lockstep, k, single) < 1e-6
    assert lockstep.actor_optimizer.state  # the moments exist and were compared
    weights = lockstep.loss.actor_network_params.flatten_keys(".")["module.params.body.0.weight"]
    assert not torch.equal(weights[0], weights[1])  # the trials learn apart


def test_same_seeds_give_identical_updates():
    cfg = ddpg_config()
    task = make_task(cfg.task, CPU)
    spec = task.make_env(1, 0).action_spec_unbatched
    first, second = learners(cfg, task, [3, 0], [3, 0])
    for _ in range(3):
        batch = torch.stack([random_transitions(64, task.n_features, spec) for _ in range(2)])
        assert torch.equal(
            first.update(batch.select(*LOSS_KEYS), [True, False]),
            second.update(batch.select(*LOSS_KEYS), [True, False]),
        )
    ours, theirs = stacked_state(first), stacked_state(second)
    assert all(torch.equal(ours[name], theirs[name]) for name in ours)


def test_a_trial_with_fewer_updates_sits_the_last_steps_out():
    """``train`` with 6, 2 and 0 updates (trials' counts differ with their first episodes'
    lengths), each trial sampling its own seeded buffer: each trial ends where its own K = 1
    learner does after that many updates, and the one without updates exactly where it
    started (networks, targets; its Adam moments 0)."""
    cfg = ddpg_config()
    task = make_task(cfg.task, CPU)
    spec = task.make_env(1, 0).action_spec_unbatched
    counts = [6, 2, 0]
    data = [random_transitions(200, task.n_features, spec) for _ in LOCKSTEP_SEEDS]

    def buffers():
        out = [make_replay_buffer(cfg.baseline, 200, CPU, seed) for seed in LOCKSTEP_SEEDS]
        for buffer, transitions in zip(out, data, strict=True):
            buffer.extend(transitions)
        return out

    lockstep, *singles = learners(cfg, task, LOCKSTEP_SEEDS, *[[s] for s in LOCKSTEP_SEEDS])
    start = {name: v.detach().clone() for name, v in stacked_state(lockstep).items()}
    means = lockstep.train(buffers(), counts)
    for k, (single, buffer, n) in enumerate(zip(singles, buffers(), counts, strict=True)):
        expected = single.train([buffer], [n])[0]
        assert max_trial_difference(lockstep, k, single) < 1e-6, k
        assert means[k].keys() == expected.keys()
        for key in expected:
            assert means[k][key] == pytest.approx(expected[key], rel=1e-5, abs=1e-6), key
    assert means[2] == {}
    for name, value in stacked_state(lockstep).items():
        if "adam" in name:
            assert not value[2].any(), name
        else:
            assert torch.equal(value[2], start[name][2]), name


def test_trial_noise_is_torchrl_ou_noise_per_block():
    """TorchRL's OU module on 2 row blocks, block k drawing from a copy of the global
    generator seeded with seed k, against the module on each block alone from that global
    state: the same actions, noise and step counts, bit for bit, through an episode reset of
    some rows and actions clipped at the box; the global generator is left as it was."""
    cfg, task, learner = pixelworld_learner()
    rows, n_actions = 3, 2
    seeds = [5, 6]
    generators = []
    for seed in seeds:
        torch.manual_seed(seed)
        generators.append(continued_generator(seed, CPU))
    assert isinstance(learner.noise, OrnsteinUhlenbeckProcessModule)
    noise = TrialNoise(learner.noise, generators)
    observations = torch.randn(8, rows * len(seeds), n_actions) * 0.04

    def steps(module, actions, is_init):
        td = TensorDict(batch_size=[actions.shape[1]])
        out = []
        for t in range(actions.shape[0]):
            td.set("action", actions[t].clone())
            td.set("is_init", is_init[t].unsqueeze(-1))
            td = module(td)
            out.append(td.select("action", "_ou_prev_noise", "_ou_steps").clone())
        return torch.stack(out)

    is_init = torch.zeros(8, rows * len(seeds), dtype=torch.bool)
    is_init[0] = True
    is_init[4, ::2] = True  # some rows start a new episode
    observations[5, 0] = 1.0  # far outside the box: clipped
    torch.manual_seed(99)
    global_state = torch.get_rng_state()
    joint = steps(noise, observations, is_init)
    assert torch.equal(torch.get_rng_state(), global_state)
    for k, seed in enumerate(seeds):
        torch.manual_seed(seed)
        block = slice(k * rows, (k + 1) * rows)
        alone = steps(learner.noise, observations[:, block], is_init[:, block])
        for key in ("action", "_ou_prev_noise", "_ou_steps"):
            assert torch.equal(joint[key][:, block], alone[key]), key
    assert joint["action"].abs().max() <= cfg.task.max_speed
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        td = TensorDict(action=observations[0].clone(), batch_size=[6])
        assert torch.equal(noise(td)["action"], observations[0])


LOCKSTEP_RUN = (
    "task.episodes=4",
    "task.horizon=20",
    "iterations=2",
    "eval.every=1",
    "eval.episodes=4",
    "baseline.updates_per_step=0.25",
    "log.progress=false",
)
TIMING_COLUMNS = {"seconds", "update_seconds"}
TIMING_SUMMARY = {"wall_seconds", "seconds_per_update"}


def read_run(run_dir: Path):
    with open(run_dir / "metrics.csv") as file:
        rows = list(csv.DictReader(file))
    rows = [{k: v for k, v in r.items() if k not in TIMING_COLUMNS} for r in rows]
    summary = json.loads((run_dir / "summary.json").read_text())
    return rows, {k: v for k, v in summary.items() if k not in TIMING_SUMMARY}


@pytest.fixture(scope="module")
def lockstep_runs(tmp_path_factory):
    """Short pixelworld DDPG runs: seeds [3, 0, 11] and [3, 0, 12] in lockstep (tensorboard
    on for the first), and single runs of seeds 3 (twice) and 11."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    root = tmp_path_factory.mktemp("lockstep")
    task = make_task(ddpg_config(*LOCKSTEP_RUN).task, CPU)
    runs = {}
    for name, seeds, board in (("a", [3, 0, 11], True), ("b", [3, 0, 12], False)):
        cfg = ddpg_config(*LOCKSTEP_RUN, f"log.tensorboard={board}", "log.video_every=0")
        trials = [(seed, root / name / f"seed={seed}") for seed in seeds]
        summaries = run_ddpg_trials(cfg, task, trials)
        runs[name] = {seed: run_dir for seed, run_dir in trials}
        assert [s["iterations"] for s in summaries] == [2, 2, 2]
    for seed, folder in ((3, "seed=3"), (11, "seed=11"), (3, "seed=3-again")):
        cfg = ddpg_config(
            *LOCKSTEP_RUN, "log.tensorboard=true", "log.video_every=0", f"seed={seed}"
        )
        run_ddpg(cfg, task, root / "single" / folder)
    torch.set_num_threads(threads)
    return runs, root / "single"


def assert_close_runs(ours, theirs, rel=1e-4):
    """Two runs' metrics rows and summaries: the same keys, the same integers and strings,
    floats within ``rel`` (float32 rounding of the vmapped matmuls at K > 1)."""

    def close(a, b):
        if isinstance(a, dict):
            return a.keys() == b.keys() and all(close(a[k], b[k]) for k in a)
        try:
            x, y = float(a), float(b)
        except (TypeError, ValueError):
            return a == b
        return x == pytest.approx(y, rel=rel, abs=1e-6)

    (rows, summary), (their_rows, their_summary) = ours, theirs
    assert len(rows) == len(their_rows)
    for row, their_row in zip(rows, their_rows, strict=True):
        assert row["updates"] == their_row["updates"] and row["episodes"] == their_row["episodes"]
        assert close(row, their_row), (row, their_row)
    assert close(summary, their_summary), (summary, their_summary)


def test_lockstep_trials_are_their_single_runs(lockstep_runs):
    """Trials 0 and 2 of a K = 3 lockstep run write the metrics and summaries of the single
    runs of their seeds (all but the timings): the same first batch, replay, update counts,
    critic check and evaluations, the floats within float32 rounding of the vmapped matmuls
    (docs/method.md, "Baselines"); its config is the single run's, the trial's seed."""
    runs, single = lockstep_runs
    for seed in (3, 11):
        rows, summary = read_run(runs["a"][seed])
        single_rows, single_summary = read_run(single / f"seed={seed}")
        assert_close_runs((rows, summary), (single_rows, single_summary))
        assert summary["config"] == single_summary["config"]
        assert summary["config"]["seed"] == seed
        assert [r["iteration"] for r in rows] == ["0", "1", "2"]
        assert all(r["updates"] == "20" and r["critic_loss"] != "" for r in rows[1:])


def test_the_same_seed_twice_gives_identical_runs(lockstep_runs):
    """Two single runs of seed 3 write the same metrics and summary, bit for bit (all but the
    timings)."""
    _, single = lockstep_runs
    assert read_run(single / "seed=3") == read_run(single / "seed=3-again")


def test_lockstep_trials_do_not_leak_into_each_other(lockstep_runs):
    """Changing trial 2's seed (11 -> 12) leaves trials 0 and 1 unchanged, to the bit."""
    runs, _ = lockstep_runs
    for seed in (3, 0):
        (rows_a, summary_a), (rows_b, summary_b) = (
            read_run(runs["a"][seed]),
            read_run(runs["b"][seed]),
        )
        assert rows_a == rows_b
        summary_a.pop("config"), summary_b.pop("config")  # log.tensorboard differs
        assert summary_a == summary_b
    rows_11, _ = read_run(runs["a"][11])
    rows_12, _ = read_run(runs["b"][12])
    assert rows_11[1]["train_return"] != rows_12[1]["train_return"]
    assert rows_11[1]["q_pred"] != rows_12[1]["q_pred"]


def test_each_trial_folder_holds_what_a_single_run_writes(lockstep_runs):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    runs, single = lockstep_runs

    def files(run_dir):
        return sorted(
            str(p.relative_to(run_dir).parent / ("<events>" if "tfevents" in p.name else p.name))
            for p in run_dir.rglob("*")
            if p.is_file()
        )

    def scalars(run_dir):
        events = EventAccumulator(str(run_dir / "tensorboard"))
        events.Reload()
        tags = sorted(events.Tags()["scalars"])
        return {tag: [(e.step, e.value) for e in events.Scalars(tag)] for tag in tags}

    lockstep, alone = runs["a"][11], single / "seed=11"
    assert (
        files(lockstep)
        == files(alone)
        == [
            "metrics.csv",
            "summary.json",
            "tensorboard/<events>",
        ]
    )
    ours, theirs = scalars(lockstep), scalars(alone)
    assert ours.keys() == theirs.keys() and "ddpg/critic_loss" in ours
    for tag in ours:
        if not tag.startswith("time/"):
            assert [step for step, _ in ours[tag]] == [step for step, _ in theirs[tag]], tag
            values = [value for _, value in theirs[tag]]
            assert [value for _, value in ours[tag]] == pytest.approx(values, rel=1e-4), tag
