"""Sweeps: a killed job fails alone and is rerun from its checkpoint, job folders are checked
before any job runs, the submitit_local preset runs jobs, and finished runs are skipped."""

import json
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

import rwdr.launcher
import rwdr.train
from tests.support import zygote
from tests.support.cli import read_metrics, rwdr_train_in_process, train_environment

ROOT = Path(__file__).resolve().parents[1]
TINY = [
    "task=lqr",
    "task.episodes=3",
    "task.horizon=10",
    "iterations=2",
    "eval.episodes=3",
    "log.progress=false",
    "log.tensorboard=false",
]


# A gym task whose job with task.kwargs.die_after_steps=15 SIGKILLs itself during iteration 2
# (its 3 episodes of 10 steps run in one instance each), after iteration 1's checkpoint.
DYING = ["task=gym", "task.id=tests.support.dying_env:rwdr_tests/Dying-v0", "reducer=pca"]
DYING += ["task.horizon=10", "task.episodes=3", "eval.episodes=2", "iterations=3"]
DYING += ["log.progress=false", "log.tensorboard=false"]
KILLED = "killed by SIGKILL (signal 9): out of memory?"


def multirun_command(*overrides, task=TINY):
    return [sys.executable, "-m", "rwdr.train", "-m", *task, *overrides]


def multirun(*overrides, task=TINY, env=None):
    return zygote.run(
        multirun_command(*overrides, task=task),
        capture_output=True,
        text=True,
        cwd=ROOT,
        env=train_environment(env),
        timeout=600,
    )


def dying_sweep(folder: Path, *overrides, env=None):
    """Four jobs, two at a time; job2 dies (with RWDR_TESTS_DIE=1) during iteration 2."""
    return multirun(
        "hydra/launcher=parallel",
        "hydra.launcher.n_jobs=2",
        "+task.kwargs.die_after_steps=0,0,15,0",
        f"hydra.sweep.dir={folder}",
        "hydra.sweep.subdir=job${hydra.job.num}",
        *overrides,
        task=DYING,
        env=env,
    )


@pytest.fixture(scope="module")
def killed_sweep(tmp_path_factory):
    folder = tmp_path_factory.mktemp("killed")
    return folder, dying_sweep(folder, env={"RWDR_TESTS_DIE": "1"})


def test_a_sigkilled_job_fails_alone_with_its_reason_where_the_report_reads_it(
    killed_sweep, tmp_path
):
    from rwdr.report import build_report

    folder, result = killed_sweep
    assert result.returncode == 3, result.stderr[-2000:]
    assert result.stderr.strip().splitlines()[-1] == (
        f"rwdr: error: 1 of 4 jobs failed: job2 ({KILLED}) (the sweep's other jobs ran)"
    )
    for job in ("job0", "job1", "job3"):  # its sibling and the queued ones ran to the end
        assert json.loads((folder / job / "summary.json").read_text())["iterations"] == 3
    killed = folder / "job2"
    assert (killed / "error.txt").read_text() == KILLED + "\n"
    assert rwdr.launcher.ERROR_FILE == rwdr.train.ERROR_FILE == "error.txt"  # what the report reads
    assert not (killed / "summary.json").exists()
    assert torch.load(killed / "checkpoint.pt", weights_only=True)["iteration"] == 1
    assert (killed / ".hydra" / "overrides.yaml").exists() and (folder / "multirun.yaml").exists()

    build_report(folder, out=tmp_path, reps=200)  # (fewer bootstrap draws: only the list)
    table = (tmp_path / "table.md").read_text()
    assert f"failed ({KILLED}), last iteration 1: `job2`" in table, table


def test_the_rerun_skips_the_finished_jobs_and_resumes_the_killed_one(killed_sweep, tmp_path):
    """What `make reproduce-*` does after a killed job: skip_finished=true resume=true."""
    folder = tmp_path / "sweep"
    shutil.copytree(killed_sweep[0], folder)
    finished = {job: (folder / job / "metrics.csv").read_text() for job in ("job0", "job1", "job3")}
    result = dying_sweep(folder, "skip_finished=true", "resume=true")
    assert result.returncode == 0, result.stderr[-2000:]
    for job, metrics in finished.items():
        assert f"{folder / job} is finished (summary.json exists): skipped" in result.stdout
        assert (folder / job / "metrics.csv").read_text() == metrics
    assert f"resuming {folder / 'job2'} after iteration 1" in result.stderr
    assert not (folder / "job2" / "error.txt").exists()  # the stale reason is gone
    assert json.loads((folder / "job2" / "summary.json").read_text())["iterations"] == 3
    assert [int(row["iteration"]) for row in read_metrics(folder / "job2")] == [1, 2, 3]


@pytest.mark.parametrize("launcher", ["serial", "parallel", "basic", "joblib"])
def test_two_jobs_mapped_to_one_folder_are_refused_before_any_job_runs(tmp_path, launcher):
    """The issue's example, with every local launcher (the check is a Hydra callback)."""
    sweep_dir = tmp_path / "sweep"
    code, stderr = rwdr_train_in_process(
        "-m",
        *TINY,
        f"hydra/launcher={launcher}",
        "+method=pca",
        "seed=0",
        "algo.epsilon=0.5,1.0",
        f"hydra.sweep.dir={sweep_dir}",
        'hydra.sweep.subdir="${method}/seed=${seed}"',
    )
    lines = stderr.strip().splitlines()
    assert code == 2 and len(lines) == 1, stderr
    assert f"one folder {sweep_dir / 'pca' / 'seed=0'}:" in lines[0]
    assert "[algo.epsilon=0.5] and the job with [algo.epsilon=1.0]" in lines[0]
    assert not tmp_path.joinpath("sweep").exists()  # no multirun.yaml, no job folder


def test_the_launcher_refuses_a_job_count_below_one(tmp_path):
    code, stderr = rwdr_train_in_process(
        "-m",
        *TINY,
        "hydra/launcher=parallel",
        "hydra.launcher.n_jobs=0",
        f"hydra.sweep.dir={tmp_path}",
    )
    assert code == 2 and "hydra.launcher.n_jobs=0 is not allowed" in stderr, stderr
    assert not list(tmp_path.glob("*/summary.json"))


def test_a_job_folder_outside_the_sweep_folder_is_refused(tmp_path):
    sweep_dir = tmp_path / "sweep"
    code, stderr = rwdr_train_in_process(
        "-m",
        *TINY,
        "seed=0,1",
        f"hydra.sweep.dir={sweep_dir}",
        'hydra.sweep.subdir="../escaped/seed=${seed}"',
    )
    assert code == 2 and "not a folder inside hydra.sweep.dir" in stderr, stderr
    assert f"{tmp_path / 'escaped' / 'seed=0'}" in stderr
    assert not any(tmp_path.iterdir())


def test_sigterm_stops_the_sweep_with_one_line_and_passes_it_on_to_the_running_job(tmp_path):
    layout = [f"hydra.sweep.dir={tmp_path}", 'hydra.sweep.subdir="seed=${seed}"']
    sweep = zygote.Popen(
        multirun_command("seed=0,1,2", "iterations=100000", *layout),
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
        cwd=ROOT,
        env=train_environment(),
    )
    deadline = time.monotonic() + 120
    while not (tmp_path / "seed=0" / "checkpoint.pt").exists():  # job 0 is past iteration 1
        assert sweep.poll() is None and time.monotonic() < deadline, sweep.communicate()[1]
        time.sleep(0.1)
    sweep.send_signal(signal.SIGTERM)
    _, stderr = sweep.communicate(timeout=120)
    assert sweep.returncode == 143, stderr[-2000:]
    last = stderr.strip().splitlines()[-1]
    assert last.startswith("rwdr: error: stopped by SIGTERM, 2 jobs not started; 1 of 3 jobs ")
    assert "seed=0 (interrupted by SIGTERM after iteration " in last
    assert not (tmp_path / "seed=1").exists()
    assert (tmp_path / "seed=0" / "checkpoint.pt").exists()


@pytest.mark.slow  # 20 s: two fresh interpreters a job (the cluster preset; `make test-slow`)
def test_two_job_sweep_through_submitit_local_then_skipped_on_rerun(tmp_path):
    layout = ["seed=0,1", f"hydra.sweep.dir={tmp_path}", 'hydra.sweep.subdir="seed=${seed}"']
    first = multirun("hydra/launcher=local", *layout, "skip_finished=true")
    assert first.returncode == 0, first.stderr[-2000:]
    for seed in (0, 1):
        summary = json.loads((tmp_path / f"seed={seed}" / "summary.json").read_text())
        assert summary["iterations"] == 2 and summary["config"]["seed"] == seed
    assert list(tmp_path.glob(".submitit/*/*_log.out"))  # the jobs ran through submitit

    (tmp_path / "seed=1" / "summary.json").unlink()  # as if seed 1 had been killed
    before = (tmp_path / "seed=0" / "metrics.csv").read_text()
    again = multirun(*layout, "skip_finished=true")
    assert again.returncode == 0, again.stderr[-2000:]
    assert "seed=0 is finished (summary.json exists): skipped" in again.stdout
    assert (tmp_path / "seed=0" / "metrics.csv").read_text() == before
    assert (tmp_path / "seed=1" / "summary.json").exists()
    assert list((tmp_path / "seed=1").glob("metrics.*.csv.bak"))  # the killed attempt is kept


@pytest.mark.parametrize(
    "swept",
    # the same grouping either way: the plain group override in make test-slow
    [pytest.param(["reducer=pca,rwpca"], marks=pytest.mark.slow), ["+method=pca,rwpca"]],
    ids=["reducer-swept", "method-preset"],
)
def test_report_groups_a_plain_multirun_by_its_swept_override(tmp_path, swept):
    """The multirun example (docs/results/multirun_example/) with the default sub-folders: one
    row per swept value, every run finished, no folder or config problem."""
    from rwdr.report import build_report

    code, stderr = rwdr_train_in_process(
        "-m", *TINY, *swept, "seed=0,1", f"hydra.sweep.dir={tmp_path}"
    )
    assert code == 0, stderr[-2000:]
    key = swept[0].split("=")[0].lstrip("+")
    folders = sorted(p.relative_to(tmp_path).as_posix() for p in tmp_path.glob("*/seed=*"))
    assert len(folders) == 4 and all(f"{key}=" in f for f in folders), folders
    build_report(tmp_path, out=tmp_path / "report")
    table = (tmp_path / "report" / "table.md").read_text()
    rows = [
        line
        for line in table.splitlines()
        if line.startswith("| pca") or line.startswith("| rwpca")
    ]
    assert [row.split("|")[1].strip() for row in rows] == ["pca", "rwpca"], table
    assert all(row.split("|")[2].strip() == "2" for row in rows), table  # both seeds finished
    assert table.rstrip().endswith("none"), table  # "Failed, incomplete and missing runs: none"


def test_a_job_killed_before_it_wrote_anything_is_listed_failed_not_missing(tmp_path):
    from rwdr.report.analysis import problems
    from rwdr.report.runs import discover_runs

    (tmp_path / "pca" / "seed=0").mkdir(parents=True)
    (tmp_path / "pca" / "seed=0" / "error.txt").write_text(KILLED + "\n")  # all the launcher left
    runs = discover_runs(tmp_path)
    assert [(run.method, run.seed, run.finished) for run in runs] == [("pca", 0, False)]
    assert [what for _, _, what in problems(runs, ["pca"], expected_seeds=1)] == [
        f"failed ({KILLED}), no iteration recorded: `pca/seed=0`"
    ]
