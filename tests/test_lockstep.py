"""Trials in lockstep (docs/method.md, "Trials in lockstep")."""

from __future__ import annotations

import json
import os
import shutil
import signal
import time
from pathlib import Path

import pytest
import torch

from rwdr.checkpoint import CHECKPOINT, PREVIOUS, load_checkpoint
from rwdr.envs.lqr import LQRParams, RedundantLQREnv
from rwdr.envs.pixelworld import PixelWorldEnv, PixelWorldParams
from rwdr.envs.specs import seed_blocks
from tests.support.cli import TINY_PIXELWORLD, read_metrics, rwdr_train_in_process
from tests.test_reliability import start_run

SEEDS = [3, 0, 11]


def _pixelworld(batch, seed, noise=0.0):
    return PixelWorldEnv(batch, PixelWorldParams(horizon=6, pixel_noise=noise), seed=seed)


def _lqr(batch, seed):
    params = LQRParams(horizon=6, irrelevant_dim=2, irrelevant_features=3)
    return RedundantLQREnv(batch, params, seed=seed)


def _tetherball(batch, seed):
    pytest.importorskip("mujoco")
    from rwdr.envs.tetherball.batched import TetherballBatchEnv

    return TetherballBatchEnv(batch, seed=seed)


def _rollout(env, actions: torch.Tensor, steps: int):
    """Reset, then ``steps`` steps of the given [B, steps, a] actions (resetting done rows)."""
    out = [env.reset()]
    td = out[0]
    for t in range(steps):
        td = td.set("action", actions[:, t])
        td, td_next = env.step_and_maybe_reset(td)
        out.append(td.get("next").exclude("observation", inplace=False))
        out.append(td_next.select("observation"))
        td = td_next
    return out


@pytest.mark.parametrize(
    ("make", "exact"),
    [
        (_pixelworld, True),
        (lambda b, s: _pixelworld(b, s, noise=0.1), True),
        (_lqr, False),
        (_tetherball, True),
    ],
    ids=["pixelworld", "pixelworld_noise", "lqr", "tetherball"],
)
def test_block_seeded_env_replays_each_seed_alone(make, exact):
    """Block k of an env seeded with K seeds is the env of seed k alone, twice over (a second
    reset draws the next episodes of each block's own streams): bit for bit, except the LQR's
    observation, whose mixing matmul rounds differently for another number of rows (1e-7)."""
    rows = 4
    together = make(rows * len(SEEDS), SEEDS)
    alone = [make(rows, s) for s in SEEDS]
    steps = 3 if together.batch_size[0] and "Tetherball" not in type(together).__name__ else 1
    n_actions = together.action_spec.shape[-1]
    scale = together.action_spec.high.max().item()
    for _ in range(2):
        actions = (torch.rand(rows * len(SEEDS), steps, n_actions) * 2 - 1) * scale
        joint = _rollout(together, actions, steps)
        single = [
            _rollout(env, actions[k * rows : (k + 1) * rows], steps) for k, env in enumerate(alone)
        ]
        for t, td in enumerate(joint):
            expected = torch.cat([single[k][t] for k in range(len(SEEDS))])
            for key in expected.keys(True, True):
                got, want = td.get(key), expected.get(key)
                if exact or not want.is_floating_point():
                    assert torch.equal(got, want), (t, key)
                else:
                    torch.testing.assert_close(got, want, rtol=1e-6, atol=1e-6)


def test_block_rng_state_round_trip():
    env = _pixelworld(6, [1, 2, 3], noise=0.1)
    state = env.rng_state()
    first = env.reset().get("observation")
    env.set_rng_state(state)
    assert torch.equal(env.reset().get("observation"), first)
    with pytest.raises(ValueError, match="generators"):
        env.set_rng_state(state[:-1])


def test_seed_blocks():
    assert seed_blocks(5, 10) == [(5, 10)]
    assert seed_blocks(None, 10) == [(None, 10)]
    assert seed_blocks([1, 2], 10) == [(1, 5), (2, 5)]
    with pytest.raises(ValueError, match="equal seed blocks"):
        seed_blocks([1, 2, 3], 10)


@pytest.mark.parametrize(
    "make",
    [_pixelworld, lambda b, s: _pixelworld(b, s, noise=0.1), _lqr, _tetherball],
    ids=["pixelworld", "pixelworld_noise", "lqr", "tetherball"],
)
def test_block_rng_state_is_the_single_envs(make):
    """A block's generator states are those of the env of its seed alone, and setting them
    moves only that block (what a trial's checkpoint keeps and restores)."""
    together, alone = make(6, [4, 5, 6]), make(2, 5)
    together.reset()
    alone.reset()
    assert _same(together.rng_state(1), alone.rng_state())
    others = [together.rng_state(0), together.rng_state(2)]
    replacement = make(6, [7, 8, 9]).rng_state(1)
    together.set_rng_state(replacement, block=1)
    assert _same(together.rng_state(1), replacement)
    assert not _same(replacement, alone.rng_state())
    assert _same([*together.rng_state(0), *together.rng_state(2)], [*others[0], *others[1]])


def _same(states: list, expected: list) -> bool:
    """Generator states (tensors, or JSON strings for NumPy's) equal one by one."""
    return len(states) == len(expected) and all(
        torch.equal(a, b) if isinstance(a, torch.Tensor) else a == b
        for a, b in zip(states, expected, strict=True)
    )


# -- runs ------------------------------------------------------------------------------------
LQR = ["task=lqr", "reducer=rwpca", "iterations=6", "eval.every=3", "eval.episodes=20"]
LQR += ["log.progress=false", "log.tensorboard=false"]
TINY = [*TINY_PIXELWORLD, "reducer=rwpca", "iterations=3", "log.tensorboard=false"]


def _comparable_metrics(folder: Path) -> list[dict]:
    return [{k: v for k, v in row.items() if k != "seconds"} for row in read_metrics(folder, True)]


def _comparable_summary(folder: Path) -> dict:
    summary = json.loads((folder / "summary.json").read_text())
    summary["config"].pop("trials")
    summary["config"]["log"].pop("progress")
    return {k: v for k, v in summary.items() if k != "wall_seconds"}


def _train(*overrides) -> str:
    code, stderr = rwdr_train_in_process(*overrides)
    assert code in (0, None), stderr[-3000:]
    return stderr


@pytest.fixture(scope="module")
def singles(tmp_path_factory):
    """Single runs of seeds 0, 1, 2 of the LQR and the tiny pixelworld configs."""
    root = tmp_path_factory.mktemp("singles")
    for name, overrides in (("lqr", LQR), ("pixelworld", TINY)):
        for seed in range(3):
            _train(*overrides, f"seed={seed}", f"hydra.run.dir={root / name / str(seed)}")
    return root


@pytest.mark.parametrize(("name", "overrides"), [("lqr", LQR), ("pixelworld", TINY)])
def test_trials_in_lockstep_are_bit_identical_to_single_runs(singles, tmp_path, name, overrides):
    """Each trial of ``trials=3`` writes its seed's single-run metrics and summary exactly (bar
    the wall time): the same env rows, the same noise draws, the same refits."""
    _train(*overrides, "seed=0", "trials=3", f"hydra.run.dir={tmp_path}")
    for seed in range(3):
        trial, single = tmp_path / f"seed={seed}", singles / name / str(seed)
        assert _comparable_metrics(trial) == _comparable_metrics(single)
        assert _comparable_summary(trial) == _comparable_summary(single)
        assert (trial / "checkpoint.pt").exists()


def test_a_trial_does_not_leak_into_the_others(singles, tmp_path):
    """Trials 0 and 1 are the same with or without trial 2 beside them, and with trial 2's seed
    shifted (seed=1 trials=2 runs seeds 1 and 2: seed 1 equals its single run)."""
    _train(*LQR, "seed=0", "trials=2", f"hydra.run.dir={tmp_path / 'two'}")
    _train(*LQR, "seed=1", "trials=2", f"hydra.run.dir={tmp_path / 'shifted'}")
    for seed in (0, 1):
        assert _comparable_metrics(tmp_path / "two" / f"seed={seed}") == _comparable_metrics(
            singles / "lqr" / str(seed)
        )
    assert _comparable_metrics(tmp_path / "shifted" / "seed=1") == _comparable_metrics(
        singles / "lqr" / "1"
    )


def test_resume_after_trials_stopped_at_different_iterations(singles, tmp_path):
    """A kill between two trials' checkpoints leaves trial 2 an iteration behind: resume
    continues every trial after the latest iteration they all have (the others' .prev)."""
    _train(*LQR, "seed=0", "trials=3", f"hydra.run.dir={tmp_path}", "iterations=4")
    behind = tmp_path / "seed=2"
    os.replace(behind / PREVIOUS, behind / CHECKPOINT)  # trial 2 still at iteration 3
    for folder in tmp_path.glob("seed=*"):
        (folder / "summary.json").unlink()
    stderr = _train(*LQR, "seed=0", "trials=3", "resume=true", f"hydra.run.dir={tmp_path}")
    assert "Traceback" not in stderr
    for seed in range(3):
        assert load_checkpoint(tmp_path / f"seed={seed}" / CHECKPOINT)["iteration"] == 6
        assert _comparable_metrics(tmp_path / f"seed={seed}") == _comparable_metrics(
            singles / "lqr" / str(seed)
        )


def test_a_failing_trial_stops_alone(singles, tmp_path, monkeypatch):
    """Trial 1's batch of iteration 2 is made non-finite: it stops with its error.txt and last
    good checkpoint, trials 0 and 2 finish as their single runs, and the job exits 3."""
    import rwdr.refit

    calls = {"n": 0}
    original = rwdr.refit.check_finite_batch

    def faulty(samples, iteration):
        calls["n"] += 1
        if calls["n"] == 5:  # iteration 2, the second trial
            samples.get(("next", "reward"))[0] = float("nan")
        original(samples, iteration)

    monkeypatch.setattr(rwdr.refit, "check_finite_batch", faulty)
    code, stderr = rwdr_train_in_process(*LQR, "seed=0", "trials=3", f"hydra.run.dir={tmp_path}")
    assert code == 3 and "Traceback" not in stderr
    assert "1 of 3 trials failed" in stderr.strip().splitlines()[-1]
    failed = tmp_path / "seed=1"
    assert "iteration 2" in (failed / "error.txt").read_text()
    assert not (failed / "summary.json").exists()
    assert load_checkpoint(failed / CHECKPOINT)["iteration"] == 1
    for seed in (0, 2):
        assert _comparable_metrics(tmp_path / f"seed={seed}") == _comparable_metrics(
            singles / "lqr" / str(seed)
        )


def test_skip_finished_runs_only_the_unfinished_trials(singles, tmp_path):
    """The rerun of a trials=3 job with one trial missing runs that trial alone (its single
    run, exactly) and leaves the finished ones untouched."""
    _train(*LQR, "seed=0", "trials=3", f"hydra.run.dir={tmp_path}")
    shutil.rmtree(tmp_path / "seed=1")
    before = (tmp_path / "seed=0" / "metrics.csv").stat().st_mtime_ns
    stderr = _train(*LQR, "seed=0", "trials=3", "skip_finished=true", f"hydra.run.dir={tmp_path}")
    assert stderr.count("skipped") == 2
    assert (tmp_path / "seed=0" / "metrics.csv").stat().st_mtime_ns == before
    assert _comparable_metrics(tmp_path / "seed=1") == _comparable_metrics(singles / "lqr" / "1")


def test_killed_trials_resume_to_the_metrics_of_an_uninterrupted_run(singles, tmp_path):
    """SIGKILL a trials=3 run (a separate process) once trial 2 has 3 rows, resume it: every
    trial's metrics equal its single run's."""
    overrides = [*LQR, "seed=0", "trials=3", f"hydra.run.dir={tmp_path}"]
    process = start_run(*overrides)
    deadline = time.monotonic() + 300
    while process.poll() is None and time.monotonic() < deadline:
        metrics = tmp_path / "seed=2" / "metrics.csv"
        if metrics.exists() and len(read_metrics(tmp_path / "seed=2")) >= 3:
            process.send_signal(signal.SIGKILL)
            break
        time.sleep(0.01)
    process.wait(timeout=60)
    assert process.returncode == -signal.SIGKILL, "the run ended before it could be killed"
    _train(*overrides, "resume=true")
    for seed in range(3):
        assert _comparable_metrics(tmp_path / f"seed={seed}") == _comparable_metrics(
            singles / "lqr" / str(seed)
        )


def test_a_trial_folder_held_by_another_run_is_refused(tmp_path):
    from rwdr.runlock import RunFolderLock

    with RunFolderLock(tmp_path / "seed=1"):
        code, stderr = rwdr_train_in_process(*LQR, "trials=3", f"hydra.run.dir={tmp_path}")
    assert code == 2 and "in use by another rwdr run" in stderr.strip().splitlines()[-1]
    assert not (tmp_path / "seed=0" / "metrics.csv").exists()


@pytest.mark.parametrize("covariance", ["diag", "full"])
def test_lockstep_policy_draws_what_each_single_policy_draws(covariance):
    """Trial k's rows get the loc, scale and action its own policy gives from the global stream
    seeded as trial k's generator: the same scale and noise draws bit for bit, the batched mean
    to float rounding (baddbmm and addmm may round differently at these small sizes; the runs'
    sizes round the same, as the bit-identity tests above show)."""
    from tensordict import TensorDict

    from rwdr.lockstep import LockstepPolicy
    from rwdr.policies import LinearGaussianHead, make_policy
    from rwdr.reducers import make_reducer

    trials, rows, features = 3, 5, 7
    policies = []
    for k in range(trials):
        reducer = make_reducer("pca", features, max_components=3)
        reducer.fit(torch.randn(40, features))
        head = LinearGaussianHead(3, 2, covariance=covariance)
        head.fit(reducer(torch.randn(40, features)), torch.randn(40, 2), torch.rand(40) + k)
        policies.append(make_policy(reducer, head, return_log_prob=False))
    observation = torch.randn(trials * rows, features)
    generators = [torch.Generator().manual_seed(10 + k) for k in range(trials)]
    together = LockstepPolicy(policies, generators)(
        TensorDict(observation=observation.clone(), batch_size=[trials * rows])
    )
    for k, policy in enumerate(policies):
        torch.manual_seed(10 + k)
        alone = policy(
            TensorDict(
                observation=observation[k * rows : (k + 1) * rows].clone(), batch_size=[rows]
            )
        )
        mine = together[k * rows : (k + 1) * rows]
        assert torch.equal(mine.get(policy.head.scale_key), alone.get(policy.head.scale_key))
        torch.testing.assert_close(mine.get("loc"), alone.get("loc"), rtol=1e-6, atol=1e-6)
        noise, expected = mine["action"] - mine["loc"], alone["action"] - alone["loc"]
        torch.testing.assert_close(noise, expected, rtol=1e-5, atol=1e-6)
        assert noise.abs().min() > 0


@pytest.mark.slow  # ~1 min: three tetherball runs (make test-slow)
def test_tetherball_trials_are_bit_identical_to_single_runs(tmp_path):
    """The contextual refit, the imitation start and the full-covariance controller in lockstep:
    each trial of trials=2 writes its seed's single-run metrics exactly."""
    pytest.importorskip("mujoco")
    overrides = ["task=tetherball", "reducer=rwpca", "iterations=3", "eval.every=3"]
    overrides += ["eval.episodes=10", "log.progress=false", "log.tensorboard=false"]
    _train(*overrides, "trials=2", f"hydra.run.dir={tmp_path / 'lockstep'}")
    for seed in (0, 1):
        _train(*overrides, f"seed={seed}", f"hydra.run.dir={tmp_path / str(seed)}")
        assert _comparable_metrics(tmp_path / "lockstep" / f"seed={seed}") == _comparable_metrics(
            tmp_path / str(seed)
        )
