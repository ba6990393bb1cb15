"""Reliability: exact resume after SIGKILL, determinism, safe checkpoints, a NaN batch, a failing
sweep job, and a catalogue of invalid invocations that each get one line (every key's range:
tests/test_config_catalogue.py)."""

import contextlib
import errno
import json
import math
import os
import shutil
import signal
import subprocess
import threading
import time
from pathlib import Path

import pytest
import torch

from rwdr.checkpoint import CHECKPOINT, PREVIOUS, load_checkpoint
from rwdr.errors import UserPartError
from rwdr.recorder import MetricsCSV
from tests.support import zygote
from tests.support.cli import (
    ROOT,
    TINY_PIXELWORLD,
    read_metrics,
    rwdr_train,
    rwdr_train_in_process,
    train_command,
    train_environment,
)

LQR = [
    "task=lqr",
    "reducer=rwpca",
    "iterations=15",
    "eval.every=3",
    "eval.episodes=50",
    "log.progress=false",
]
PIXELWORLD = [*TINY_PIXELWORLD, "reducer=pre_pca", "reducer.pretrain_samples=100"]
PIXELWORLD += ["iterations=16", "eval.every=4"]
WALL_TIME = {"seconds", "wall_seconds"}
NAN_ENV = ["task=gym", "task.id=tests.support.faulty_env:rwdr_tests/NaNReward-v0"]
NAN_ENV += ["task.horizon=10", "task.episodes=3", "eval.episodes=2", "reducer=pca"]
NAN_ENV += ["log.progress=false", "log.tensorboard=false"]


def metrics_without_wall_time(folder: Path) -> list[dict]:
    return [{k: v for k, v in row.items() if k not in WALL_TIME} for row in read_metrics(folder)]


def summary_without_wall_time(folder: Path) -> dict:
    summary = json.loads((folder / "summary.json").read_text())
    return {k: v for k, v in summary.items() if k not in WALL_TIME | {"config"}}


def start_run(*overrides: str, stderr=subprocess.DEVNULL) -> subprocess.Popen:
    """``python -m rwdr.train`` in the background, in a separate process (forked from the
    worker's pre-imported zygote)."""
    return zygote.Popen(
        train_command(*overrides),
        cwd=ROOT,
        env=train_environment(),
        stdout=subprocess.DEVNULL,
        stderr=stderr,
        text=True,
    )


def wait_for(path: Path, seconds: float = 120) -> None:
    deadline = time.monotonic() + seconds
    while not path.exists() and time.monotonic() < deadline:
        time.sleep(0.05)


def kill_when_rows(overrides: list[str], folder: Path, rows: int) -> int:
    """Start a run, SIGKILL it once metrics.csv has ``rows`` rows; the rows it had."""
    process = start_run(*overrides, f"hydra.run.dir={folder}")
    deadline = time.monotonic() + 300
    written = 0
    while process.poll() is None and time.monotonic() < deadline:
        if (folder / "metrics.csv").exists():
            written = len(read_metrics(folder))
            if written >= rows:
                process.send_signal(signal.SIGKILL)
                break
        time.sleep(0.01)
    process.wait(timeout=60)
    assert process.returncode == -signal.SIGKILL, "the run ended before it could be killed"
    assert not (folder / "summary.json").exists()
    return written


# -- resume and determinism ------------------------------------------------------------------
@pytest.mark.parametrize(
    "overrides",
    [[*LQR, "iterations=9"], pytest.param(PIXELWORLD, marks=pytest.mark.slow)],  # pixelworld: 16 s
    ids=["lqr-rwpca", "pixelworld-pre_pca"],
)
def test_killed_run_resumes_to_the_metrics_of_an_uninterrupted_run(tmp_path, overrides):
    """The uninterrupted run in this interpreter, the killed and resumed one in fresh ones."""
    code, stderr = rwdr_train_in_process(*overrides, f"hydra.run.dir={tmp_path / 'whole'}")
    assert code == 0, stderr[-2000:]
    at_kill = kill_when_rows(overrides, tmp_path / "killed", rows=5)
    iterations = int(next(o for o in overrides[::-1] if o.startswith("iterations=")).split("=")[1])
    assert 5 <= at_kill < iterations

    resumed = rwdr_train(*overrides, "resume=true", f"hydra.run.dir={tmp_path / 'killed'}")
    assert "resuming" in resumed.stderr
    whole = metrics_without_wall_time(tmp_path / "whole")
    assert len(whole) == iterations
    assert metrics_without_wall_time(tmp_path / "killed") == whole
    assert summary_without_wall_time(tmp_path / "killed") == summary_without_wall_time(
        tmp_path / "whole"
    )


def test_same_seed_twice_gives_identical_metrics_and_another_seed_does_not(tmp_path):
    """Run a in a separate process (forked from the zygote: another hash seed than this
    interpreter's), b and c in this one (after whatever ran here before)."""
    short = [*LQR, "iterations=6"]
    rwdr_train(*short, "seed=0", f"hydra.run.dir={tmp_path / 'a'}")
    for name, seed in (("b", 0), ("c", 1)):
        code, stderr = rwdr_train_in_process(
            *short, f"seed={seed}", f"hydra.run.dir={tmp_path / name}"
        )
        assert code == 0, stderr[-2000:]
    a, b, c = (metrics_without_wall_time(tmp_path / n) for n in "abc")
    assert a == b
    assert a != c


# -- checkpoints -----------------------------------------------------------------------------
@pytest.fixture(scope="module")
def finished_run(tmp_path_factory) -> Path:
    folder = tmp_path_factory.mktemp("finished")
    rwdr_train(*LQR, "iterations=4", f"hydra.run.dir={folder}")
    return folder


def test_checkpoints_hold_the_run_and_load_with_weights_only(finished_run):
    state = torch.load(finished_run / CHECKPOINT, weights_only=True)
    previous = torch.load(finished_run / PREVIOUS, weights_only=True)
    assert state["iteration"] == 4 and previous["iteration"] == 3
    assert set(state["modules"]) == {"reducer", "head", "stepper", "log"}
    assert state["modules"]["head"]["K"].shape[1] == int(read_metrics(finished_run)[-1]["dims"])
    assert {"python", "numpy", "torch", "cuda"} <= set(state["rng"]["global"])
    assert len(state["rng"]["envs"]["train"]) == 1  # the LQR env's generator
    assert state["config"]["algo.epsilon"] == 1.0
    assert not list(finished_run.glob("*.tmp"))


def copy_run(source: Path, target: Path) -> Path:
    shutil.copytree(source, target)
    return target


def test_truncated_checkpoint_is_one_clear_line_and_the_previous_one_is_kept(
    finished_run, tmp_path
):
    folder = copy_run(finished_run, tmp_path / "run")
    data = (folder / CHECKPOINT).read_bytes()
    (folder / CHECKPOINT).write_bytes(data[: len(data) // 2])
    previous, metrics = (folder / PREVIOUS).read_bytes(), (folder / "metrics.csv").read_text()

    code, stderr = rwdr_train_in_process(
        *LQR, "iterations=6", "resume=true", f"hydra.run.dir={folder}"
    )
    lines = stderr.strip().splitlines()
    assert code == 2 and len(lines) == 1 and "Traceback" not in stderr
    assert f"{folder / CHECKPOINT} is not a valid rwdr checkpoint" in lines[0]
    assert (
        f"{folder / PREVIOUS} is valid (iteration 3): move it to {folder / CHECKPOINT}" in lines[0]
    )
    assert "weights_only" not in lines[0]
    assert (folder / PREVIOUS).read_bytes() == previous
    assert (folder / "metrics.csv").read_text() == metrics

    (folder / PREVIOUS).replace(folder / CHECKPOINT)  # what the message says to do
    code, stderr = rwdr_train_in_process(
        *LQR, "iterations=6", "resume=true", f"hydra.run.dir={folder}"
    )
    assert code == 0, stderr[-2000:]
    assert [int(r["iteration"]) for r in read_metrics(folder)] == [1, 2, 3, 4, 5, 6]


def test_checkpoint_of_another_config_is_refused(finished_run, tmp_path):
    folder = copy_run(finished_run, tmp_path / "run")
    code, stderr = rwdr_train_in_process(
        *LQR, "algo.epsilon=0.5", "resume=true", f"hydra.run.dir={folder}"
    )
    assert code == 2
    assert "algo.epsilon=1.0 (now 0.5)" in stderr.strip()


def test_resume_may_extend_the_iterations(finished_run, tmp_path):
    folder = copy_run(finished_run, tmp_path / "run")
    code, stderr = rwdr_train_in_process(
        *LQR, "iterations=7", "resume=true", f"hydra.run.dir={folder}"
    )
    assert code == 0, stderr[-2000:]
    rows = read_metrics(folder)
    assert [int(r["iteration"]) for r in rows] == list(range(1, 8))
    assert json.loads((folder / "summary.json").read_text())["iterations"] == 7


def test_metrics_rows_past_the_checkpoint_are_dropped_and_backed_up(tmp_path):
    path = tmp_path / "metrics.csv"
    first = MetricsCSV(path, ["coin_rate"])
    for i in (1, 2, 3):
        first.write({"iteration": i, "train_return": -i})
    first.close()
    resumed = MetricsCSV(path, ["coin_rate"], resume_after=2)
    resumed.write({"iteration": 3, "train_return": -30})
    resumed.close()
    assert [(r["iteration"], r["train_return"]) for r in read_metrics(tmp_path)] == [
        ("1", "-1"),
        ("2", "-2"),
        ("3", "-30"),
    ]
    (backup,) = tmp_path.glob("metrics.*.csv.bak")
    assert backup.read_text().count("\n") == 4  # header and the three original rows


def test_loading_a_file_that_is_no_checkpoint_names_it(tmp_path):
    path = tmp_path / CHECKPOINT
    torch.save({"hello": torch.zeros(2)}, path)
    with pytest.raises(RuntimeError, match="format None"):
        load_checkpoint(path)


# -- non-finite data and failing sweep jobs --------------------------------------------------
def test_nan_reward_stops_the_run_with_one_line_and_keeps_the_last_good_checkpoint(tmp_path):
    result = rwdr_train(*NAN_ENV, "iterations=6", f"hydra.run.dir={tmp_path}", check=False)
    lines = result.stderr.strip().splitlines()
    assert result.returncode == 3 and "Traceback" not in result.stderr
    assert "iteration 3" in lines[-1] and "next/reward" in lines[-1] and CHECKPOINT in lines[-1]
    assert (tmp_path / "error.txt").read_text().strip() in lines[-1]
    assert torch.load(tmp_path / CHECKPOINT, weights_only=True)["iteration"] == 2
    assert [int(r["iteration"]) for r in read_metrics(tmp_path)] == [1, 2]
    assert not (tmp_path / "summary.json").exists()


@pytest.mark.slow  # 3 jobs, fresh interpreters; test_sweep's SIGKILLed job covers failing alone
def test_a_failing_sweep_job_leaves_the_others_finished_and_is_reported(tmp_path):
    result = rwdr_train(
        "-m",
        "hydra/launcher=parallel",
        *NAN_ENV,
        "iterations=3",
        "+task.kwargs.nan_after_steps=1000,10,1000",
        f"hydra.sweep.dir={tmp_path}",
        "hydra.sweep.subdir=job${hydra.job.num}",
        "hydra.launcher.n_jobs=2",
        check=False,
    )
    assert result.returncode == 3, result.stderr[-2000:]
    assert "the sweep's other jobs ran" in result.stderr
    assert (tmp_path / "job0" / "summary.json").exists()
    assert (tmp_path / "job2" / "summary.json").exists()
    assert "non-finite" in (tmp_path / "job1" / "error.txt").read_text()

    report = zygote.run(
        [*train_command()[:2], "rwdr.report", str(tmp_path)],
        capture_output=True,
        text=True,
        cwd=ROOT,
    )
    assert report.returncode == 0, report.stderr
    table = (tmp_path / "table.md").read_text()
    assert "failed (iteration 2: " in table and "`job1`" in table


# -- a catalogue of invalid invocations ------------------------------------------------------
CATALOGUE = [
    (["algo.foo=1"], "algo.foo"),  # unknown key
    (["algo.epsilon=abc"], "algo.epsilon"),  # wrong type
    (["iterations=2.5"], "iterations"),
    (["seed=abc"], "seed"),
    (["reducer=foo"], "reducer/foo"),  # unknown group option
    (["algo=ppo"], "algo/ppo"),
    (["task=foo"], "task/foo"),
    (["baseline=sac"], "baseline/sac"),
    (["+method=foo"], "method/foo"),
    (["algo.epsilon=0"], "algo.epsilon"),  # epsilon <= 0
    (["algo.epsilon=-1"], "algo.epsilon"),
    (["reducer.explained_variance=1.5"], "reducer.explained_variance"),  # outside (0, 1]
    (["reducer.explained_variance=0"], "reducer.explained_variance"),
    (["task.episodes=0"], "task.episodes"),  # episodes <= 0
    (["task.horizon=-5"], "task.horizon"),
    (["iterations=0"], "iterations"),
    (["eval.episodes=0"], "eval.episodes"),
    (["eval.every=0"], "eval.every"),
    (["threads=0"], "threads"),
    (["algo.ridge=-1"], "algo.ridge"),
    (["algo.solver.max_iter=0"], "algo.solver.max_iter"),  # DualSolverOptions' own checks
    (["algo.solver.eta_min=0"], "algo.solver.eta_min"),
    (["algo.solver.tolerance_grad=nan"], "algo.solver.tolerance_grad"),
    (["algo.solver.maxiter=5"], "algo.solver.maxiter"),  # misspelt solver key
    (["log.video_every=-1"], "log.video_every"),
    (["log.video_frames=0"], "log.video_frames"),
    (["+algo.epsilom=0.5"], "algo.epsilom"),  # `+` adds a misspelt key
    (["+policy.ridge2=1"], "policy.ridge2"),
    (["+method=rwpca", "reducer=pca"], "method"),  # the preset contradicted
    (["+method=ddpg", "baseline=none"], "method"),
    (["reducer=pca", "reducer.landmarks=5"], "reducer.landmarks"),  # another option's key
    (["reducer=none", "reducer.weighting=cov"], "reducer.weighting"),
    (["reducer=cmi", "reducer.dims_rule=controller"], "reducer.dims_rule"),
    (["algo=rwr", "algo.solver.max_iter=5"], "algo.solver.max_iter"),
    (["algo=reps", "algo.beta=3"], "algo.beta"),
    (["baseline.batch_size=32"], "baseline.batch_size"),  # a DDPG key without DDPG
    (["baseline=ddpg", "reducer.k=3"], "reducer.k"),
    (["reducer.dims_rule=sometimes"], "reducer.dims_rule"),
    (["reducer.weighting=diag"], "reducer.weighting"),
    (["algo.advantage=td"], "algo.advantage"),
    (["policy.covariance=spherical"], "policy.covariance"),
    (["device=tpu"], "device"),
    (["task=gym", "task.id=NoSuchEnv-v0"], "task.id"),  # an unknown Gymnasium id
    (["task=gym", "task.id=CartPole-v1"], "Discrete"),  # a non-Box task
    (  # the user's module cannot be imported
        ["task=gym", "task.id=rwdr_no_such_module:Env"],
        "task.id 'rwdr_no_such_module:Env': importing rwdr_no_such_module raised "
        "ModuleNotFoundError",
    ),
    (  # a registered id whose entry point cannot be imported
        ["task=gym", "task.id=tests.support.faulty_env:rwdr_tests/BrokenEntryPoint-v0"],
        "BrokenEntryPoint-v0': making the env raised ModuleNotFoundError",
    ),
    (  # a kwarg the env's constructor does not take, found from its signature
        ["task=gym", "task.id=Pendulum-v1", "+task.kwargs.no_such_option=1"],
        "task.kwargs.no_such_option: the constructor of task.id 'Pendulum-v1' takes no "
        "argument 'no_such_option'; it takes g, render_mode",
    ),
    (["hydra.run.dir=/dev/null/run"], "/dev/null/run"),  # an unwritable output folder
    (["task=tetherball", "baseline=ddpg"], "baseline"),  # DDPG does not apply to tetherball
]
if not torch.cuda.is_available():
    CATALOGUE.append((["device=cuda"], "device"))


def with_run_dir(overrides, folder) -> list[str]:
    if any(o.startswith("hydra.run.dir") for o in overrides):
        return list(overrides)
    return [*overrides, f"hydra.run.dir={folder}"]


@pytest.mark.parametrize(("overrides", "names"), CATALOGUE, ids=lambda v: " ".join(v))
def test_bad_invocation_fails_with_one_line_naming_it(tmp_path, overrides, names):
    code, stderr = rwdr_train_in_process(*with_run_dir(overrides, tmp_path))
    lines = stderr.strip().splitlines()
    assert code == 2
    assert len(lines) == 1 and lines[0].startswith("rwdr: error:") and names in lines[0], lines
    assert "Traceback" not in stderr
    assert not (tmp_path / "metrics.csv").exists()


SHELL_CASES = [  # an unknown key (Hydra's error), a range check (ours), an unwritable folder;
    # one separate process each: the unknown key by default, the rest in make test-slow
    case if case[0][0] == "algo.foo=1" else pytest.param(*case, marks=pytest.mark.slow)
    for case in CATALOGUE
    if case[0][0] in ("algo.foo=1", "algo.epsilon=0") or "/dev/null" in case[1]
]


@pytest.mark.parametrize(("overrides", "names"), SHELL_CASES, ids=lambda v: " ".join(v))
def test_bad_invocation_from_the_shell_exits_2_with_one_line(tmp_path, overrides, names):
    """A few catalogue cases in a separate process: the real exit status and stderr."""
    result = rwdr_train(*with_run_dir(overrides, tmp_path), check=False)
    lines = result.stderr.strip().splitlines()
    assert result.returncode == 2 and len(lines) == 1 and names in lines[0], lines
    assert "Traceback" not in result.stderr


def test_catalogue_is_at_least_twenty_cases():
    assert len(CATALOGUE) >= 20 and len(SHELL_CASES) == 3


def test_corrupt_checkpoint_is_one_line(tmp_path):
    (tmp_path / CHECKPOINT).write_bytes(b"not a checkpoint at all")
    code, stderr = rwdr_train_in_process(*LQR, "resume=true", f"hydra.run.dir={tmp_path}")
    lines = stderr.strip().splitlines()
    assert code == 2 and len(lines) == 1 and "Traceback" not in stderr
    assert str(tmp_path / CHECKPOINT) in lines[0] and "resume=false" in lines[0]
    assert (tmp_path / CHECKPOINT).read_bytes() == b"not a checkpoint at all"


@pytest.mark.slow  # a separate process for Hydra's own switch
def test_full_hydra_error_is_available(tmp_path):
    result = rwdr_train(
        "algo.foo=1", f"hydra.run.dir={tmp_path}", check=False, env={"HYDRA_FULL_ERROR": "1"}
    )
    assert result.returncode != 0 and "Traceback" in result.stderr


def test_skip_finished_refuses_a_finished_run_of_another_config(finished_run, tmp_path):
    folder = copy_run(finished_run, tmp_path / "run")
    before = {p.name: p.read_bytes() for p in folder.iterdir() if p.is_file()}
    code, stderr = rwdr_train_in_process(
        *LQR, "iterations=4", "skip_finished=true", f"hydra.run.dir={folder}"
    )
    assert code == 0 and "skipped" not in stderr  # the same run: skipped (said on stdout)
    code, stderr = rwdr_train_in_process(
        *LQR, "iterations=4", "skip_finished=true", "algo.epsilon=0.5", f"hydra.run.dir={folder}"
    )
    lines = stderr.strip().splitlines()
    assert code == 2 and len(lines) == 1 and "algo.epsilon=1.0 (now 0.5)" in lines[0], lines
    code, stderr = rwdr_train_in_process(
        *LQR, "iterations=9", "skip_finished=true", f"hydra.run.dir={folder}"
    )
    assert code == 2 and "iterations=4 (now 9)" in stderr
    assert {p.name: p.read_bytes() for p in folder.iterdir() if p.is_file()} == before
    assert not (folder / "error.txt").exists()


def test_a_second_writer_is_refused_and_a_killed_holder_does_not_block_a_resume(tmp_path):
    overrides = [*LQR, "iterations=400", f"hydra.run.dir={tmp_path}"]
    holder = start_run(*overrides)
    try:
        wait_for(tmp_path / "metrics.csv")
        assert holder.poll() is None, "the first run ended before the second started"
        metrics = (tmp_path / "metrics.csv").read_bytes()
        code, stderr = rwdr_train_in_process(*overrides)
        lines = stderr.strip().splitlines()
        assert code == 2 and len(lines) == 1 and f"pid {holder.pid}" in lines[0], lines
        assert (tmp_path / "metrics.csv").read_bytes().startswith(metrics)  # untouched
        assert not (tmp_path / "error.txt").exists()
    finally:
        holder.kill()
        holder.wait(timeout=60)
    from rwdr.runlock import RunFolderLock

    with RunFolderLock(tmp_path):  # the flock died with its SIGKILLed holder: a resume may run
        pass


@pytest.mark.parametrize(  # SIGINT (Ctrl-C) by default; SIGTERM's path is the same handler
    "signum",
    [pytest.param(signal.SIGTERM, marks=pytest.mark.slow), signal.SIGINT],
    ids=["SIGTERM", "SIGINT"],
)
def test_a_signal_stops_the_run_with_one_line_and_it_resumes(tmp_path, signum):
    process = start_run(*LQR, "iterations=400", f"hydra.run.dir={tmp_path}", stderr=subprocess.PIPE)
    wait_for(tmp_path / CHECKPOINT)
    process.send_signal(signum)
    _, stderr = process.communicate(timeout=120)
    lines = stderr.strip().splitlines()
    assert process.returncode == 128 + signum, stderr[-2000:]
    assert len(lines) == 1 and signal.Signals(signum).name in lines[0], lines
    assert "resume=true" in lines[0] and "Traceback" not in stderr
    assert not list(tmp_path.glob("*.tmp"))
    done = torch.load(tmp_path / CHECKPOINT, weights_only=True)["iteration"]
    code, stderr = rwdr_train_in_process(
        *LQR, f"iterations={done + 2}", "resume=true", f"hydra.run.dir={tmp_path}"
    )
    assert code == 0 and "resuming" in stderr, stderr[-2000:]
    assert int(read_metrics(tmp_path)[-1]["iteration"]) == done + 2


# -- one line for what the user supplied, and for a full disk --------------------------------
GYM = ["task=gym", "task.horizon=10", "task.episodes=3", "eval.episodes=2", "reducer=pca"]
GYM += ["log.progress=false", "log.tensorboard=false"]


def error_lines(stderr: str) -> list[str]:
    """stderr's lines but the resume notice."""
    return [line for line in stderr.strip().splitlines() if not line.startswith("rwdr: resuming")]


def hydra_record(folder: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted((folder / ".hydra").iterdir())}


def test_env_module_that_raises_on_import_is_one_line_naming_it(tmp_path, monkeypatch):
    modules = tmp_path / "modules"
    modules.mkdir()
    (modules / "rwdr_tests_badmod.py").write_text('raise ValueError("boom")\n')
    monkeypatch.syspath_prepend(str(modules))
    folder = tmp_path / "run"
    overrides = [*GYM, "task.id=rwdr_tests_badmod:Env", f"hydra.run.dir={folder}"]
    code, stderr = rwdr_train_in_process(*overrides)
    reason = "task.id 'rwdr_tests_badmod:Env': importing rwdr_tests_badmod raised ValueError: boom"
    assert code == 2 and stderr.strip().splitlines() == [f"rwdr: error: {reason}"], stderr
    assert (folder / "error.txt").read_text() == reason + "\n"
    assert not (folder / "metrics.csv").exists()

    monkeypatch.setenv("HYDRA_FULL_ERROR", "1")  # the traceback, the module's error its cause
    with pytest.raises(UserPartError) as raised:
        rwdr_train_in_process(*overrides)
    assert isinstance(raised.value.__cause__, ValueError)


def test_env_that_raises_during_the_run_stops_it_with_one_line_and_exit_3(tmp_path):
    env = "task.id=tests.support.faulty_env:rwdr_tests/RaisingStep-v0"
    code, stderr = rwdr_train_in_process(
        *GYM, env, "+task.kwargs.raise_after_steps=25", "iterations=6", f"hydra.run.dir={tmp_path}"
    )
    lines = error_lines(stderr)
    assert code == 3 and len(lines) == 1 and "Traceback" not in stderr, lines
    assert "RaisingStep-v0': its step raised ZeroDivisionError: the env's own bug" in lines[0]
    assert f"last good checkpoint kept: {tmp_path / CHECKPOINT} (iteration 2)" in lines[0]
    assert (tmp_path / "error.txt").read_text().strip() in lines[0]
    assert [int(r["iteration"]) for r in read_metrics(tmp_path)] == [1, 2]  # iteration 3 raised


def test_an_internal_error_keeps_its_traceback_and_is_recorded(tmp_path, monkeypatch):
    """Only parts the user supplied become one line: an exception from rwdr's own code is a bug
    and reaches the caller (Python prints its traceback); error.txt names it for rwdr.report."""
    import rwdr.train

    def broken(*args, **kwargs):
        raise ZeroDivisionError("a bug in rwdr")

    monkeypatch.setattr(rwdr.train, "build_learner", broken)
    with pytest.raises(ZeroDivisionError, match="a bug in rwdr"):
        rwdr_train_in_process(*LQR, f"hydra.run.dir={tmp_path}")
    assert (
        tmp_path / "error.txt"
    ).read_text() == "internal error: ZeroDivisionError: a bug in rwdr\n"


def test_nan_in_evaluation_rewards_stops_the_run_like_a_nan_batch(tmp_path):
    """The eval env's instances step 10 times per evaluation: at the start (steps 1-10), after
    iteration 1 (11-20) and after iteration 2 (21-30, NaN from step 26); the train env's
    instances reach step 21 only in iteration 3."""
    code, stderr = rwdr_train_in_process(
        *NAN_ENV,
        "iterations=6",
        "eval.every=1",
        "+task.kwargs.nan_after_steps=25",
        f"hydra.run.dir={tmp_path}",
    )
    lines = error_lines(stderr)
    assert code == 3 and len(lines) == 1 and "Traceback" not in stderr, lines
    assert "evaluation: 2 of 2 episodes have a non-finite return" in lines[0]
    assert f"last good checkpoint kept: {tmp_path / CHECKPOINT} (iteration 1)" in lines[0]
    assert (tmp_path / "error.txt").read_text().strip() in lines[0]
    assert [int(r["iteration"]) for r in read_metrics(tmp_path, include_start=True)] == [0, 1]
    assert torch.load(tmp_path / CHECKPOINT, weights_only=True)["iteration"] == 1
    assert not (tmp_path / "summary.json").exists()


def metrics_damaged(text: bytes, damage: str) -> bytes:
    return {
        "empty": b"",
        "binary": bytes(range(128, 256)),
        "other columns": b"garbage,,\n1,2\n",
        "a row that is no iteration": text.replace(b"\n1,", b"\nx,", 1),
        "the checkpoint's row missing": text[: text.rindex(b"\n", 0, len(text) - 1) + 1],
    }[damage]


METRICS_DAMAGE = {
    "empty": "is empty",
    "binary": "is not text",
    "other columns": "has other columns than this run (lacks 'iteration'",
    "a row that is no iteration": "line 3 is not an iteration's row",
    "the checkpoint's row missing": "lacks the row of iteration 4 (the checkpoint's)",
}


@pytest.mark.parametrize("damage", METRICS_DAMAGE)
def test_unusable_metrics_csv_before_resume_is_one_line_and_left_as_it_is(
    finished_run, tmp_path, damage
):
    folder = copy_run(finished_run, tmp_path / "run")
    damaged = metrics_damaged((folder / "metrics.csv").read_bytes(), damage)
    (folder / "metrics.csv").write_bytes(damaged)
    record = hydra_record(folder)
    code, stderr = rwdr_train_in_process(
        *LQR, "iterations=6", "resume=true", f"hydra.run.dir={folder}"
    )
    lines = error_lines(stderr)
    assert code == 2 and len(lines) == 1 and "Traceback" not in stderr, lines
    assert f"{folder / 'metrics.csv'} {METRICS_DAMAGE[damage]}" in lines[0]
    assert "it is left as it is: move it aside" in lines[0] and "resume=false" in lines[0]
    assert (folder / "metrics.csv").read_bytes() == damaged
    assert not list(folder.glob("*.bak"))
    assert hydra_record(folder) == record and not (folder / ".hydra.staged").exists()


def test_a_row_cut_short_past_the_checkpoint_is_dropped_and_backed_up(tmp_path):
    path = tmp_path / "metrics.csv"
    first = MetricsCSV(path, [])
    for i in (1, 2, 3):
        first.write({"iteration": i, "train_return": -i})
    first.close()
    torn = path.read_bytes()[:-4]  # row 3 cut short (a full disk, a kill)
    path.write_bytes(torn)
    MetricsCSV(path, [], resume_after=2).close()
    assert [r["iteration"] for r in read_metrics(tmp_path)] == ["1", "2"]
    (backup,) = tmp_path.glob("metrics.*.csv.bak")
    assert backup.read_bytes() == torn


def _widen_head(state):
    K = state["modules"]["head"]["K"]
    state["modules"]["head"]["K"] = torch.zeros(K.shape[0], K.shape[1] + 3)


def _add_head_row(state):
    K = state["modules"]["head"]["K"]
    state["modules"]["head"]["K"] = torch.zeros(K.shape[0] + 1, K.shape[1])


def _drop_head_key(state):
    del state["modules"]["head"]["k"]


def _double_head(state):
    state["modules"]["head"]["K"] = state["modules"]["head"]["K"].double()


def _float_rng(state):
    state["rng"]["global"]["torch"] = torch.zeros(3)


def _word_iteration(state):
    state["iteration"] = "four"


def _nan_head(state):
    state["modules"]["head"]["K"] = torch.full_like(state["modules"]["head"]["K"], math.nan)


HAND_EDITS = {  # edit -> what the line says
    "head K wider than the reducer": (_widen_head, "does not fit this run (ValueError: expected"),
    "head K with another row count": (_add_head_row, "size mismatch for K"),
    "a missing key": (_drop_head_key, "does not fit this run (lacks modules.head.k)"),
    "another dtype": (_double_head, "modules.head.K is a 2-d float64 tensor, this run's"),
    "an rng state of another dtype": (_float_rng, "rng.global.torch is a 1-d float32 tensor"),
    "an iteration that is no count": (_word_iteration, "iteration is 'four', not a count"),
    "a NaN controller": (_nan_head, "(ValueError: modules.head.K holds NaN or infinite values)"),
}


@pytest.mark.parametrize("edit", HAND_EDITS)
def test_hand_edited_checkpoint_is_one_line_at_resume(finished_run, tmp_path, edit):
    folder = copy_run(finished_run, tmp_path / "run")
    change, says = HAND_EDITS[edit]
    state = torch.load(folder / CHECKPOINT, weights_only=True)
    change(state)
    torch.save(state, folder / CHECKPOINT)  # a valid torch file of another structure
    record = hydra_record(folder)
    code, stderr = rwdr_train_in_process(
        *LQR, "iterations=6", "resume=true", f"hydra.run.dir={folder}"
    )
    lines = error_lines(stderr)
    assert code == 2 and len(lines) == 1 and "Traceback" not in stderr, lines
    assert lines[0].startswith(f"rwdr: error: {folder / CHECKPOINT} ") and says in lines[0]
    assert (
        f"{folder / PREVIOUS} is valid (iteration 3): move it to {folder / CHECKPOINT}" in lines[0]
    )
    assert hydra_record(folder) == record  # a refused resume: Hydra's record stays as it was


class Payload:
    """An object that ``torch.load(weights_only=True)`` refuses to unpickle (a malicious file's
    payload would run here)."""


def test_checkpoint_with_python_objects_is_refused_without_the_weights_only_hint(
    finished_run, tmp_path
):
    folder = copy_run(finished_run, tmp_path / "run")
    torch.save({"format": 1, "payload": Payload()}, folder / CHECKPOINT)
    (folder / PREVIOUS).write_bytes(b"not a checkpoint either")
    code, stderr = rwdr_train_in_process(
        *LQR, "iterations=6", "resume=true", f"hydra.run.dir={folder}"
    )
    lines = error_lines(stderr)
    assert code == 2 and len(lines) == 1, lines
    assert (
        f"{folder / CHECKPOINT} is not a valid rwdr checkpoint (it holds Python objects" in lines[0]
    )
    assert "weights_only" not in lines[0] and "succeed" not in lines[0]
    assert f"{folder / PREVIOUS} is not valid either: run with resume=false" in lines[0]
    assert "move it" not in lines[0]


def test_a_full_disk_names_the_file_exits_3_and_the_run_resumes(tmp_path, monkeypatch):
    """The third checkpoint write fails half-way with ENOSPC (torch.save, patched)."""
    real_save, calls = torch.save, []

    def save_on_a_full_disk(obj, file, *args, **kwargs):
        calls.append(obj)
        if len(calls) == 3:
            file.write(b"half a checkpoint")
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        real_save(obj, file, *args, **kwargs)

    monkeypatch.setattr(torch, "save", save_on_a_full_disk)
    code, stderr = rwdr_train_in_process(*LQR, "iterations=6", f"hydra.run.dir={tmp_path}")
    lines = error_lines(stderr)
    assert code == 3 and len(lines) == 1 and "Traceback" not in stderr, lines
    tmp = tmp_path / f"{CHECKPOINT}.tmp"
    assert f"cannot write {tmp}: No space left on device" in lines[0]
    assert f"last good checkpoint kept: {tmp_path / CHECKPOINT} (iteration 2)" in lines[0]
    assert (tmp_path / "error.txt").read_text().strip() == lines[0].removeprefix("rwdr: error: ")
    assert not list(tmp_path.glob("*.tmp"))
    assert [int(r["iteration"]) for r in read_metrics(tmp_path)] == [1, 2, 3]

    monkeypatch.setattr(torch, "save", real_save)  # space again
    code, stderr = rwdr_train_in_process(
        *LQR, "iterations=6", "resume=true", f"hydra.run.dir={tmp_path}"
    )
    assert code == 0, stderr[-2000:]
    assert [int(r["iteration"]) for r in read_metrics(tmp_path)] == [1, 2, 3, 4, 5, 6]


@pytest.fixture
def small_disk(tmp_path):
    """A 4 MiB tmpfs (root only; skipped where it cannot be mounted)."""
    disk = tmp_path / "disk"
    disk.mkdir()
    if shutil.which("mount") is None:
        pytest.skip("no mount command to make a small tmpfs")
    mounted = subprocess.run(
        ["mount", "-t", "tmpfs", "-o", "size=4m", "tmpfs", str(disk)],
        capture_output=True,
        text=True,
    )
    if mounted.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {mounted.stderr.strip() or mounted.returncode}")
    try:
        yield disk
    finally:
        subprocess.run(["umount", "-l", str(disk)], check=False)


def test_a_full_real_disk_stops_the_run_with_one_line_and_it_resumes(small_disk):
    """A thread fills the disk once the run has a checkpoint; the run is in this interpreter."""
    folder, filler = small_disk / "run", small_disk / "filler"
    overrides = [*LQR, "log.tensorboard=false", f"hydra.run.dir={folder}"]

    def fill_the_disk_after_a_checkpoint():
        wait_for(folder / CHECKPOINT, seconds=60)
        with contextlib.suppress(OSError), open(filler, "wb") as file:
            while True:
                file.write(b"\0" * 65536)
                file.flush()

    filling = threading.Thread(target=fill_the_disk_after_a_checkpoint, daemon=True)
    filling.start()
    code, stderr = rwdr_train_in_process(*overrides, "iterations=2000")
    filling.join(timeout=60)
    lines = stderr.strip().splitlines()
    assert code == 3, stderr[-2000:]
    assert len(lines) == 1 and "Traceback" not in stderr, lines
    assert f"cannot write {folder}" in lines[0] and "No space left on device" in lines[0]
    recorded = (folder / "error.txt").exists()  # where the space a failed write freed allows
    assert recorded or "error.txt not written: No space left on device" in lines[0]
    assert not list(folder.glob("*.tmp"))

    filler.unlink()
    done = torch.load(folder / CHECKPOINT, weights_only=True)["iteration"]
    code, stderr = rwdr_train_in_process(*overrides, f"iterations={done + 2}", "resume=true")
    assert code == 0, stderr[-2000:]
    assert int(read_metrics(folder)[-1]["iteration"]) == done + 2


def test_a_refused_run_leaves_the_folders_hydra_record_as_it_was(finished_run, tmp_path):
    """Hydra writes .hydra/ before the job runs: rwdr stages it and moves it into place only
    once the run starts, so a resume, skip or start that is refused changes nothing there."""
    folder = copy_run(finished_run, tmp_path / "run")
    record = hydra_record(folder)
    refused = [
        ["iterations=6", "algo.epsilon=0.5", "resume=true"],  # another config's checkpoint
        ["iterations=4", "algo.epsilon=0.5", "skip_finished=true"],  # another config's summary
        ["iterations=6", "policy.kl_bound=0"],  # a config error found by validate()
    ]
    for overrides in refused:
        code, stderr = rwdr_train_in_process(*LQR, *overrides, f"hydra.run.dir={folder}")
        assert code == 2, (overrides, stderr)
        assert hydra_record(folder) == record, overrides
        assert not (folder / ".hydra.staged").exists()
    code, stderr = rwdr_train_in_process(
        *LQR, "iterations=6", "resume=true", f"hydra.run.dir={folder}"
    )
    assert code == 0, stderr[-2000:]
    assert b"- iterations=6" in hydra_record(folder)["overrides.yaml"]  # the accepted run's
    assert not (folder / ".hydra.staged").exists()


def test_an_empty_run_dir_is_refused_and_nothing_is_written(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    code, stderr = rwdr_train_in_process(*LQR, "hydra.run.dir=")
    lines = stderr.strip().splitlines()
    assert code == 2 and len(lines) == 1 and "hydra.run.dir is empty" in lines[0], lines
    assert str(tmp_path) in lines[0]
    assert list(tmp_path.iterdir()) == []


def test_a_sweep_job_folder_outside_the_sweep_dir_is_refused(tmp_path):
    """Hydra's own override_dirname keeps '/' in values: ``task.id=../../../x,task=gym`` puts
    the job in the sweep's parent folder. The sweep's check (rwdr.launcher.SweepChecks) refuses
    it before any job runs; the job's own check (rwdr.runfolder) is the second line."""
    sweep = tmp_path / "a" / "b" / "sweep"
    code, stderr = rwdr_train_in_process(
        "-m",
        "task=gym",
        "task.id=../../../x",
        f"hydra.sweep.dir={sweep}",
        "hydra.sweep.subdir=${hydra.job.override_dirname}",
    )
    assert code == 2, stderr[-2000:]
    line = stderr.strip().splitlines()[-1]
    assert f"would write into {sweep.parent / 'x,task=gym'}" in line, line
    assert "not a folder inside hydra.sweep.dir" in line
    assert "Traceback" not in stderr
    written = sorted(p.relative_to(tmp_path) for p in tmp_path.rglob("*") if p.is_file())
    assert written == []  # refused before Hydra writes multirun.yaml


def test_a_checkpoint_from_before_a_new_option_resumes_while_the_option_is_off(tmp_path):
    """A key the checkpoint's config lacks (added by a later rwdr, like reducer.refit_share) does
    not block a resume while it is off (null or false), and does once it is set: a resumed run
    then continues the run it was, never another one."""
    from rwdr.bench.common import run_config
    from rwdr.checkpoint import CheckpointError, check_same_run, comparable_config

    path = tmp_path / CHECKPOINT
    config = run_config("task=lqr", "reducer=rwpca")
    stored = comparable_config(config)
    assert stored["reducer.refit_share"] == "None"  # null, flattened
    older = {k: v for k, v in stored.items() if k != "reducer.refit_share"}
    check_same_run(path, older, config)  # no error: the option was off
    set_now = run_config("task=lqr", "reducer=rwpca", "reducer.refit_share=0.9")
    with pytest.raises(CheckpointError, match=r"reducer\.refit_share=None \(now 0\.9\)"):
        check_same_run(path, older, set_now)
    with pytest.raises(CheckpointError, match="algo.epsilon"):  # a changed key still stops it
        check_same_run(path, stored, run_config("task=lqr", "reducer=rwpca", "algo.epsilon=0.5"))
    # an option whose default is what rwdr did before it (policy.step_split=joint) likewise
    older = {k: v for k, v in stored.items() if k != "policy.step_split"}
    check_same_run(path, older, config)
    split = run_config("task=lqr", "reducer=rwpca", "policy.step_split=mean_first")
    with pytest.raises(CheckpointError, match=r"policy\.step_split=None \(now 'mean_first'\)"):
        check_same_run(path, older, split)
    # and reducer.fall_patience=1 (n falls at once)
    older = {k: v for k, v in stored.items() if k != "reducer.fall_patience"}
    check_same_run(path, older, config)
    patient = run_config("task=lqr", "reducer=rwpca", "reducer.fall_patience=3")
    with pytest.raises(CheckpointError, match=r"reducer\.fall_patience=None \(now 3\)"):
        check_same_run(path, older, patient)
