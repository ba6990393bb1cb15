"""The PPO baseline (docs/method.md "Baselines"): its update is TorchRL's ClipPPOLoss, GAE and
Adam; a short LQR run end to end; determinism; resume; trials refused; learning (slow)."""

import copy
import json
import signal
from pathlib import Path

import pytest
import torch
from hydra import compose, initialize_config_dir
from torchrl.objectives import ClipPPOLoss
from torchrl.objectives.value import GAE

from rwdr.baselines.ppo import LOSS_COLUMNS, PPO_COLUMNS, make_stepper
from rwdr.builders import EVAL_SEED_OFFSET, make_collector, seed_everything
from rwdr.config import register_configs
from rwdr.envs.lqr import LQRParams, optimal_return
from rwdr.recorder import BASE_COLUMNS
from rwdr.tasks import make_task
from tests.support import zygote
from tests.support.cli import read_metrics, rwdr_train, rwdr_train_in_process, train_command

ROOT = Path(__file__).resolve().parents[1]
CONF = str(ROOT / "conf")
CPU = torch.device("cpu")
WALL_TIME = {"seconds", "wall_seconds"}
# 3 iterations of 5 x 50 frames (10 epochs x 4 minibatches: 40 Adam steps): ~0.3 s each
LQR = ["task=lqr", "baseline=ppo", "task.episodes=5", "iterations=3", "eval.every=1"]
LQR += ["eval.episodes=10"]
LQR += ["log.progress=false", "log.tensorboard=false"]
register_configs()


@pytest.fixture(autouse=True)
def one_thread():
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def ppo_config(*overrides):
    with initialize_config_dir(config_dir=CONF, version_base="1.3"):
        return compose("config", overrides=["task=lqr", "baseline=ppo", *overrides])


def collected_batch(cfg):
    """A stepper of ``cfg`` (seed 0) and one collector batch [25, 50] of its actor."""
    seed_everything(cfg.seed)
    task = make_task(cfg.task, CPU)
    env = task.make_env(task.episodes, cfg.seed)
    stepper = make_stepper(cfg, task, env.action_spec_unbatched)
    collector = make_collector(env, stepper.actor, task.episodes * task.horizon)
    batch = next(iter(collector)).clone()
    collector.shutdown()
    return stepper, batch


def metrics_without_wall_time(folder: Path) -> list[dict]:
    return [{k: v for k, v in row.items() if k not in WALL_TIME} for row in read_metrics(folder)]


def summary_without_wall_time(folder: Path) -> dict:
    summary = json.loads((folder / "summary.json").read_text())
    return {k: v for k, v in summary.items() if k not in WALL_TIME | {"config"}}


# -- the update is TorchRL's -------------------------------------------------------------------
def test_loss_and_advantages_are_torchrls_clip_ppo_loss_and_gae():
    """For a collected batch and the stepper's parameters: its GAE advantages and its loss
    values (objective, critic, entropy) are those of a ClipPPOLoss and a GAE built here
    directly from TorchRL with the documented settings, bit for bit."""
    cfg = ppo_config("baseline.entropy_coef=0.01")  # so that the entropy term is computed too
    stepper, batch = collected_batch(cfg)
    b = cfg.baseline
    reference_gae = GAE(gamma=0.99, lmbda=0.95, value_network=stepper.critic, time_dim=1)
    reference_loss = ClipPPOLoss(
        stepper.actor,
        stepper.critic,
        clip_epsilon=0.2,
        entropy_coeff=0.01,
        critic_coeff=0.25,
        loss_critic_type="l2",
        normalize_advantage=True,
    )
    assert (b.gamma, b.gae_lambda, b.clip_epsilon, b.critic_coef) == (0.99, 0.95, 0.2, 0.25)

    ours = stepper.advantages(batch.clone())
    with torch.no_grad():
        theirs = reference_gae(batch.clone())
    for key in ("advantage", "value_target", "state_value"):
        assert torch.equal(ours.get(key), theirs.get(key)), key
    assert ours.get("advantage").abs().sum() > 0

    minibatch = ours.reshape(-1)[torch.randperm(ours.numel())[:64]]
    torch.manual_seed(5)  # the entropy of a TanhNormal is a Monte-Carlo estimate
    mine = stepper.loss(minibatch)
    torch.manual_seed(5)
    expected = reference_loss(minibatch)
    for key in ("loss_objective", "loss_critic", "loss_entropy", "entropy", "kl_approx"):
        assert torch.equal(mine.get(key), expected.get(key)), key
    assert set(LOSS_COLUMNS) <= set(expected.keys())


def test_an_iteration_is_torchrls_loop_of_gae_clip_ppo_loss_and_adam():
    """stepper.update on a batch moves the networks exactly as a loop written here with
    TorchRL's GAE and ClipPPOLoss and torch's Adam (TorchRL's ppo_mujoco.py recipe): 2 epochs,
    GAE before each, a random permutation split into minibatches of 64 (the last the rest)."""
    cfg = ppo_config("baseline.epochs=2")
    stepper, batch = collected_batch(cfg)
    actor, critic = copy.deepcopy(stepper.actor), copy.deepcopy(stepper.critic)
    gae = GAE(gamma=0.99, lmbda=0.95, value_network=critic, time_dim=1)
    loss = ClipPPOLoss(
        actor, critic, clip_epsilon=0.2, entropy_bonus=False, critic_coeff=0.25,
        loss_critic_type="l2", normalize_advantage=True,
    )  # fmt: skip
    params = [*actor.parameters(), *critic.parameters()]
    start = params[0].detach().clone()
    adam = torch.optim.Adam(params, lr=3e-4, eps=1e-5)

    torch.manual_seed(11)
    stats = stepper.update(batch)
    torch.manual_seed(11)
    data = batch.select(*stepper_keys(stepper)).clone()
    steps = 0
    for _ in range(2):
        with torch.no_grad():
            flat = gae(data).reshape(-1)
        for index in torch.randperm(flat.numel()).split(64):
            out = loss(flat[index])
            adam.zero_grad()
            (out["loss_objective"] + out["loss_critic"]).backward()
            adam.step()
            steps += 1
    assert stats["updates"] == steps == 2 * 20  # 1,250 frames: 19 minibatches of 64 and one of 34
    mine = [*stepper.actor.parameters(), *stepper.critic.parameters()]
    assert all(torch.equal(a, b) for a, b in zip(mine, params, strict=True))
    assert not torch.equal(mine[0], start)  # it moved


def stepper_keys(stepper):
    from rwdr.baselines.ppo import BATCH_KEYS

    return (*BATCH_KEYS, stepper.loss.tensor_keys.sample_log_prob)


# -- runs --------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def whole(tmp_path_factory):
    """The short LQR run, uninterrupted, in this interpreter."""
    folder = tmp_path_factory.mktemp("ppo") / "whole"
    code, stderr = rwdr_train_in_process(*LQR, f"hydra.run.dir={folder}")
    assert code == 0, stderr[-2000:]
    return folder


def test_a_short_lqr_run_writes_its_rows_and_summary(whole):
    rows = read_metrics(whole, include_start=True)
    assert [r["iteration"] for r in rows] == ["0", "1", "2", "3"]
    assert list(rows[0])[: len(BASE_COLUMNS)] == list(BASE_COLUMNS)
    assert list(rows[0])[-len(PPO_COLUMNS) :] == list(PPO_COLUMNS)
    for i, row in enumerate(rows[1:], start=1):
        assert int(row["env_steps"]) == i * 5 * 50 and int(row["episodes"]) == i * 5
        assert int(row["updates"]) == 10 * 4  # 10 epochs of ceil(250 / 64) minibatches
        assert row["eval_return"] and row["train_return"] and row["loss_critic"]
        assert row["eta"] == "" and row["kl"] == ""  # REPS's columns: not PPO's
    summary = json.loads((whole / "summary.json").read_text())
    assert summary["iterations"] == 3 and summary["env_steps"] == 750
    assert summary["updates"] == 120 and summary["config"]["baseline"]["name"] == "ppo"
    assert summary["final_eval_return"] == pytest.approx(float(rows[-1]["eval_return"]), rel=1e-5)
    assert (whole / "checkpoint.pt").exists()


@pytest.mark.slow  # the killed run's separate-process resume equals the in-process one already
def test_the_same_seed_in_a_separate_process_gives_identical_metrics(whole, tmp_path):
    """A separate process, 2 iterations: the in-process run's first rows."""
    rwdr_train(*LQR, "iterations=2", f"hydra.run.dir={tmp_path}")
    assert metrics_without_wall_time(tmp_path) == metrics_without_wall_time(whole)[:2]


def test_a_run_continued_from_its_checkpoint_equals_an_uninterrupted_one(whole, tmp_path):
    """2 iterations, then resume=true to 3: the checkpoint (actor, critic, Adam, the global and
    env random states) continues it to the uninterrupted run's rows and summary."""
    parts = f"hydra.run.dir={tmp_path}"
    code, stderr = rwdr_train_in_process(*LQR, "iterations=2", parts)
    assert code == 0, stderr[-2000:]
    code, stderr = rwdr_train_in_process(*LQR, "resume=true", parts)
    assert code == 0 and "resuming" in stderr, stderr[-2000:]
    expected = metrics_without_wall_time(whole)
    assert len(expected) == 3 and metrics_without_wall_time(tmp_path) == expected
    assert summary_without_wall_time(tmp_path) == summary_without_wall_time(whole)


@pytest.mark.slow
def test_a_killed_run_resumes_to_the_metrics_of_an_uninterrupted_run(tmp_path):
    """SIGKILL after 3 of 6 rows, then resume=true (three separate processes)."""
    import subprocess
    import time

    overrides = [*LQR, "iterations=6"]
    rwdr_train(*overrides, f"hydra.run.dir={tmp_path / 'whole'}")
    folder = tmp_path / "killed"
    process = zygote.Popen(
        [*train_command(*overrides, f"hydra.run.dir={folder}")],
        cwd=ROOT,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    while process.poll() is None:
        if (folder / "metrics.csv").exists() and len(read_metrics(folder)) >= 3:
            process.send_signal(signal.SIGKILL)
            break
        time.sleep(0.01)
    assert process.wait(timeout=60) == -signal.SIGKILL
    assert not (folder / "summary.json").exists()
    resumed = rwdr_train(*overrides, "resume=true", f"hydra.run.dir={folder}")
    assert "resuming" in resumed.stderr
    whole = metrics_without_wall_time(tmp_path / "whole")
    assert len(whole) == 6 and metrics_without_wall_time(folder) == whole


def test_trials_are_refused_with_one_line(tmp_path):
    code, stderr = rwdr_train_in_process(*LQR, "trials=3", f"hydra.run.dir={tmp_path}")
    lines = [line for line in stderr.splitlines() if line.strip()]
    assert code == 2 and len(lines) == 1 and "Traceback" not in stderr, stderr
    assert "trials must be 1 with baseline=ppo" in lines[0]


def test_reducer_keys_do_not_apply_to_ppo(tmp_path):
    code, stderr = rwdr_train_in_process(*LQR, "algo.epsilon=0.5", f"hydra.run.dir={tmp_path}")
    assert code == 2 and "algo.epsilon does not apply with baseline=ppo" in stderr, stderr


# -- learning ----------------------------------------------------------------------------------
@pytest.mark.slow
def test_ppo_learns_the_lqr(tmp_path):
    """20 iterations (25,000 frames; 40-100 s on one thread of the shared 2 cores). Measured,
    seed 0, 200 evaluation episodes: the start controller -28.67, PPO's final -3.11, the
    finite-horizon LQR controller -2.98 on the same start states (1.045x its cost; 40
    iterations: -2.87). The bound, 1.5x the optimum's cost, leaves margin."""
    code, stderr = rwdr_train_in_process(
        "task=lqr", "baseline=ppo", "iterations=20", "eval.every=20", "eval.episodes=200",
        "log.progress=false", "log.tensorboard=false", f"hydra.run.dir={tmp_path}",
    )  # fmt: skip
    assert code == 0, stderr[-2000:]
    summary = json.loads((tmp_path / "summary.json").read_text())
    cfg = ppo_config()
    oracle = optimal_return(LQRParams.from_mapping(cfg.task), 200, EVAL_SEED_OFFSET, 2)
    assert summary["start_eval_return"] < 5 * oracle
    assert summary["final_eval_return"] >= 1.5 * oracle, (summary["final_eval_return"], oracle)
