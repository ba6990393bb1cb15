"""Reliability, round 3 (docs/reliability.md): a run folder never claims a run it does not hold,
nothing outside it is written, the lock cannot be deleted from under a run, and every way a
user's env or input can fail is one line. LQR runs of a few iterations, in this interpreter
(the slow suite has the ones that need processes of their own)."""

from __future__ import annotations

import json
import os
import re
import shutil
import signal
import subprocess
import time
from pathlib import Path

import pytest

from rwdr.checkpoint import CHECKPOINT, PREVIOUS
from rwdr.errors import ERROR_FILE
from rwdr.runlock import LOCK_FILE, RunFolderLock
from tests.support.cli import ROOT, rwdr_train, rwdr_train_in_process, train_command
from tests.support.cli import train_environment as environment

LQR = ["task=lqr", "reducer=rwpca", "eval.every=2", "eval.episodes=10", "log.progress=false"]
LQR += ["log.tensorboard=false", "task.episodes=10"]
HOSTILE = ["task=gym", "task.id=tests.support.hostile_env:rwdr_tests/Hostile-v0"]
HOSTILE += ["task.horizon=10", "task.episodes=3", "eval.episodes=2", "reducer=pca"]
HOSTILE += ["log.progress=false", "log.tensorboard=false", "iterations=3"]


@pytest.fixture(scope="module")
def finished(tmp_path_factory) -> Path:
    """A finished 3-iteration LQR run (in this interpreter)."""
    folder = tmp_path_factory.mktemp("finished") / "run"
    code, stderr = rwdr_train_in_process(*LQR, "iterations=3", f"hydra.run.dir={folder}")
    assert code == 0, stderr[-2000:]
    return folder


def copy_of(finished: Path, tmp_path: Path) -> Path:
    return Path(shutil.copytree(finished, tmp_path / "run"))


def files(folder: Path) -> dict[str, bytes]:
    return {
        p.relative_to(folder).as_posix(): p.read_bytes()
        for p in sorted(folder.rglob("*"))
        if p.is_file() and not p.is_symlink()
    }


def one_error_line(stderr: str) -> str:
    lines = [line for line in stderr.strip().splitlines() if not line.startswith("rwdr: resum")]
    assert len(lines) == 1 and "Traceback" not in stderr, lines
    assert lines[0].startswith("rwdr: error: "), lines
    return lines[0].removeprefix("rwdr: error: ")


# -- 1. a folder is finished, resumable or being written -------------------------------------
def test_a_fresh_start_moves_a_finished_runs_summary_and_checkpoints_aside_before_its_first_row(
    finished, tmp_path, monkeypatch
):
    """The state at the new run's first metrics row is what a SIGKILL then would leave."""
    from rwdr.recorder import MetricsCSV

    folder = copy_of(finished, tmp_path)
    old = {name: (folder / name).read_bytes() for name in ("summary.json", CHECKPOINT, PREVIOUS)}
    at_first_row, write = [], MetricsCSV.write

    def watched(self, row):
        if not at_first_row:
            at_first_row.append(sorted(p.name for p in folder.iterdir()))
        write(self, row)

    monkeypatch.setattr(MetricsCSV, "write", watched)
    code, stderr = rwdr_train_in_process(*LQR, "iterations=3", f"hydra.run.dir={folder}")
    assert code == 0, stderr[-2000:]
    (names,) = at_first_row
    assert not {"summary.json", CHECKPOINT, PREVIOUS} & set(names), names
    for name, data in old.items():  # each kept as <stem>.<time>.<ext>.bak
        stem, ext = name.split(".", 1)
        pattern = rf"{stem}\.\d{{8}}-\d{{6}}\.{re.escape(ext)}\.bak"
        (backup,) = [p for p in folder.glob("*.bak") if re.fullmatch(pattern, p.name)]
        assert backup.read_bytes() == data


SKIP_DAMAGE = {  # what is done to a finished folder -> what the line names
    "a summary with an empty config": (
        lambda f: (f / "summary.json").write_text('{"config": {}}'),
        "summary.json holds no config",
    ),
    "metrics of a rerun killed after row 0": (
        lambda f: (f / "metrics.csv").write_text(
            "".join((f / "metrics.csv").read_text().splitlines(keepends=True)[:2])
        ),
        "summary.json says iterations=3, metrics.csv's last row has iteration=0",
    ),
}


@pytest.mark.parametrize("damage", SKIP_DAMAGE)
def test_skip_finished_takes_a_run_as_finished_only_when_summary_metrics_and_config_agree(
    finished, tmp_path, damage
):
    folder = copy_of(finished, tmp_path)
    change, names = SKIP_DAMAGE[damage]
    change(folder)
    before = files(folder)
    code, stderr = rwdr_train_in_process(
        *LQR, "iterations=3", "skip_finished=true", f"hydra.run.dir={folder}"
    )
    line = one_error_line(stderr)
    assert code == 2 and "does not hold a finished run" in line and names in line, line
    assert files(folder) == before  # left byte for byte


def test_the_report_lists_a_folder_whose_summary_disagrees_with_its_metrics_as_incomplete(
    finished, tmp_path
):
    from rwdr.report import problems
    from rwdr.report.runs import discover_runs

    folder = copy_of(finished, tmp_path)
    SKIP_DAMAGE["metrics of a rerun killed after row 0"][0](folder)
    (run,) = discover_runs(tmp_path)
    assert not run.finished
    (found,) = [p for p in problems([run], [run.method], None) if "incomplete" in p[2]]
    assert "incomplete (summary.json says iterations=3, metrics.csv's last row" in found[2]


# -- 2. nothing outside the folder is written ------------------------------------------------
LINKS = [".rwdr.lock", f"{CHECKPOINT}.tmp", "summary.json.tmp", "metrics.csv.tmp"]


@pytest.mark.parametrize("name", LINKS)
def test_a_planted_link_is_never_written_through(finished, tmp_path, name):
    """A resume that extends the run writes every file; the link points outside the folder."""
    folder = copy_of(finished, tmp_path)
    outside = tmp_path / "precious.txt"
    outside.write_text("the user's own file\n")
    (folder / name).unlink(missing_ok=True)
    (folder / name).symlink_to(outside)
    code, stderr = rwdr_train_in_process(
        *LQR, "iterations=4", "resume=true", f"hydra.run.dir={folder}"
    )
    assert outside.read_text() == "the user's own file\n"
    if name == LOCK_FILE:  # the lock's record is refused, not replaced: one line, exit 2
        assert code == 2 and f"{folder / LOCK_FILE} not a regular file" in one_error_line(stderr)
        return
    assert code == 0, stderr[-2000:]
    assert not (folder / "summary.json").is_symlink()
    assert json.loads((folder / "summary.json").read_text())["iterations"] == 4


# -- 3. the lock cannot be deleted from under a run ------------------------------------------
def test_deleting_the_lock_file_does_not_let_a_second_run_in(tmp_path):
    """The holder is this process (a flock is per open descriptor, so it refuses this process's
    second run as it would another's)."""
    with RunFolderLock(tmp_path):
        (tmp_path / LOCK_FILE).unlink()
        code, stderr = rwdr_train_in_process(*LQR, "iterations=1", f"hydra.run.dir={tmp_path}")
    line = one_error_line(stderr)
    assert code == 2 and f"{tmp_path} is in use by another rwdr run" in line, line
    assert not (tmp_path / "metrics.csv").exists()


def test_where_the_folder_cannot_be_locked_a_deleted_lock_file_stops_the_run(tmp_path, monkeypatch):
    """NFS: flock on a directory fails (EBADF), so the lock is the lock file's, and each
    checkpoint write checks that file's inode first."""
    import errno

    from rwdr.recorder import MetricsCSV

    def no_folder_lock(self, path, flags):
        if path == self.folder:
            raise OSError(errno.EBADF, os.strerror(errno.EBADF))
        return locked(self, path, flags)

    locked, write = RunFolderLock._locked, MetricsCSV.write

    def delete_the_lock_after_row_2(self, row):
        write(self, row)
        if row.get("iteration") == 2:
            (tmp_path / LOCK_FILE).unlink()

    monkeypatch.setattr(RunFolderLock, "_locked", no_folder_lock)
    monkeypatch.setattr(MetricsCSV, "write", delete_the_lock_after_row_2)
    code, stderr = rwdr_train_in_process(*LQR, "iterations=4", f"hydra.run.dir={tmp_path}")
    line = one_error_line(stderr)
    assert code == 3 and f"{tmp_path / LOCK_FILE} was deleted or replaced" in line, line
    assert f"last good checkpoint kept: {tmp_path / CHECKPOINT} (iteration 1)" in line


# -- 4. every way a user's env can end the process is a failure of the run --------------------
ENV_FAILURES = {  # mode -> what the line says the env did
    "sys_exit": "its step called sys.exit(0)",
    "keyboard_interrupt": "its step raised KeyboardInterrupt",
    "string_observation": "its step raised TypeError: it returned an observation of dtype <U1",
    "huge_reward": "its step raised OverflowError: its reward 1e+308 does not fit the float32",
}


@pytest.mark.parametrize("mode", ENV_FAILURES)
def test_an_env_that_exits_or_misbehaves_is_one_line_exit_3_and_error_txt(tmp_path, mode):
    code, stderr = rwdr_train_in_process(
        *HOSTILE, f"+task.kwargs.mode={mode}", "+task.kwargs.after_steps=25",
        f"hydra.run.dir={tmp_path}",
    )  # fmt: skip
    line = one_error_line(stderr)
    assert code == 3, stderr[-2000:]
    assert line.startswith("task.id 'tests.support.hostile_env:rwdr_tests/Hostile-v0': ")
    assert ENV_FAILURES[mode] in line and "last good checkpoint kept" in line, line
    assert (tmp_path / ERROR_FILE).read_text().strip() == line


@pytest.mark.slow  # ~25 s: a sweep of three jobs, each in its own process
def test_under_the_parallel_launcher_each_env_exit_fails_its_job_with_error_txt(tmp_path):
    sweep = tmp_path / "sweep"
    result = rwdr_train(
        "-m", "hydra/launcher=parallel", *HOSTILE, "+task.kwargs.after_steps=25",
        "+task.kwargs.mode=sys_exit,keyboard_interrupt,os_exit", f"hydra.sweep.dir={sweep}",
        check=False,
    )  # fmt: skip
    assert result.returncode == 3, result.stderr[-3000:]
    reasons = {
        re.search(r"mode=(\w+)", str(p)).group(1): p.read_text().strip()
        for p in sweep.rglob(ERROR_FILE)
    }
    assert "its step called sys.exit(0)" in reasons["sys_exit"]
    assert "its step raised KeyboardInterrupt" in reasons["keyboard_interrupt"]
    # os._exit cannot be caught: the launcher sees the process end without a result
    assert reasons["os_exit"] == "exited with status 0 without a result"
    assert "3 of 3 jobs failed" in result.stderr.strip().splitlines()[-1]


# -- 5. user input: one line, exit 2 before a run ---------------------------------------------
def test_a_folder_where_error_txt_or_the_lock_record_goes_is_one_line(tmp_path):
    for name in (ERROR_FILE, LOCK_FILE):
        folder = tmp_path / name.strip(".")
        (folder / name).mkdir(parents=True)
        code, stderr = rwdr_train_in_process(*LQR, "iterations=1", f"hydra.run.dir={folder}")
        line = one_error_line(stderr)
        assert code == 2 and str(folder / name) in line, line
        assert not (folder / "metrics.csv").exists()


def test_a_signal_before_the_job_holds_its_folder_is_one_line_and_drops_hydras_staging(
    tmp_path, monkeypatch
):
    """SIGINT just after Hydra made the folder and staged its record (.hydra.staged/)."""
    import rwdr.job

    def interrupted(run_dir):
        raise rwdr.job.Interrupted(signal.SIGINT)

    monkeypatch.setattr(rwdr.job, "check_job_folder", interrupted)
    code, stderr = rwdr_train_in_process(*LQR, f"hydra.run.dir={tmp_path}")
    assert code == 130 and "interrupted by SIGINT while starting" in one_error_line(stderr)
    assert not (tmp_path / ".hydra.staged").exists()


@pytest.mark.slow  # ~5 s: one interpreter, interrupted while it imports torch
def test_sigint_during_the_start_up_imports_is_one_line(tmp_path):
    process = subprocess.Popen(
        [*train_command(*LQR, f"hydra.run.dir={tmp_path}")],
        cwd=ROOT,
        env=environment(),
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
    )
    time.sleep(0.5)  # the interpreter is up and importing rwdr's dependencies
    process.send_signal(signal.SIGINT)
    _, stderr = process.communicate(timeout=120)
    assert process.returncode == 130, stderr[-2000:]
    assert "interrupted by SIGINT while starting" in one_error_line(stderr)
    assert not tmp_path.exists() or not any(tmp_path.iterdir())


# -- 6. the smaller breaks --------------------------------------------------------------------
def test_a_signal_in_a_trials_checkpoint_write_leaves_no_tmp_and_names_the_checkpointed_iteration(
    tmp_path, monkeypatch
):
    """trials=2: the third checkpoint write (seed 0's of iteration 2) is cut by SIGTERM."""
    import torch

    import rwdr.train

    real_save, calls = torch.save, []

    def save_then_sigterm(obj, file, *args, **kwargs):
        calls.append(1)
        real_save(obj, file, *args, **kwargs)
        if len(calls) == 3:
            raise rwdr.train.Interrupted(signal.SIGTERM)

    monkeypatch.setattr(torch, "save", save_then_sigterm)
    code, stderr = rwdr_train_in_process(
        *LQR, "trials=2", "iterations=4", f"hydra.run.dir={tmp_path}"
    )
    line = one_error_line(stderr)
    assert code == 143 and "interrupted by SIGTERM after iteration 1;" in line, line
    assert not list(tmp_path.rglob("*.tmp"))


def test_resume_and_skip_of_a_finished_run_leave_its_summary_as_it_is(finished, tmp_path):
    folder = copy_of(finished, tmp_path)
    before = files(folder)
    for overrides in (["resume=true"], ["resume=true", "iterations=2"], ["skip_finished=true"]):
        iterations = [] if "iterations=2" in overrides else ["iterations=3"]
        code, stderr = rwdr_train_in_process(
            *LQR, *iterations, *overrides, f"hydra.run.dir={folder}"
        )
        assert code == 0, (overrides, stderr[-2000:])
        assert files(folder) == before, overrides


def test_hydra_record_is_replaced_whole_or_not_at_all(tmp_path, monkeypatch):
    """The staged record's move fails half-way (a rename refused): the old record stays whole."""
    from rwdr import runfolder

    staged, final = tmp_path / ".hydra.staged", tmp_path / ".hydra"
    for folder, text in ((staged, "new"), (final, "old")):
        folder.mkdir()
        for name in runfolder.HYDRA_FILES:
            (folder / name).write_text(text)
    real_replace, calls = os.replace, []

    def refused_second(source, target):
        calls.append(source)
        if len(calls) == 2:
            raise PermissionError(13, "refused", str(source))
        real_replace(source, target)

    monkeypatch.setattr(runfolder.os, "replace", refused_second)
    with pytest.raises(PermissionError):
        runfolder._install(staged, final)
    monkeypatch.setattr(runfolder.os, "replace", real_replace)
    record = {p.name: p.read_text() for p in final.iterdir()}
    assert record == dict.fromkeys(runfolder.HYDRA_FILES, "old")


def test_the_report_labels_a_sweep_job_without_hydra_from_multirun_yaml(tmp_path):
    from rwdr.report.runs import discover_runs

    (tmp_path / "multirun.yaml").write_text(
        "hydra:\n  overrides:\n    hydra:\n    - hydra.mode=MULTIRUN\n    task:\n"
        "    - reducer=pca,rwpca,none\n    - seed=0\n    - log.progress=false\n"
    )
    for reducer in ("pca", "rwpca"):
        hydra = tmp_path / f"reducer={reducer}" / "seed=0" / ".hydra"
        hydra.mkdir(parents=True)
        (hydra / "overrides.yaml").write_text(
            f"- reducer={reducer}\n- seed=0\n- log.progress=false\n"
        )
        (hydra.parent / ERROR_FILE).write_text("failed\n")
    dead = tmp_path / "reducer=none" / "seed=0"  # killed before Hydra wrote its record
    dead.mkdir(parents=True)
    (dead / ERROR_FILE).write_text("killed by SIGKILL (signal 9): out of memory?\n")
    labels = {run.name: (run.method, run.seed) for run in discover_runs(tmp_path)}
    assert labels == {
        "reducer=none/seed=0": ("none", 0),
        "reducer=pca/seed=0": ("pca", 0),
        "reducer=rwpca/seed=0": ("rwpca", 0),
    }


def test_a_sweep_stopped_by_sigterm_does_not_say_its_other_jobs_ran(capsys):
    from rwdr.errors import RunFailed, _condensing_run_and_report
    from rwdr.launcher import _summary

    def stopped():
        raise _summary([], 2, 1, [signal.SIGTERM], Path("."))

    with pytest.raises(SystemExit) as exit_:
        _condensing_run_and_report(stopped)
    assert exit_.value.code == 143
    assert "other jobs ran" not in capsys.readouterr().err
    with pytest.raises(SystemExit):
        _condensing_run_and_report(lambda: (_ for _ in ()).throw(RunFailed("a job failed")))
    assert "(the sweep's other jobs ran)" in capsys.readouterr().err


def test_every_test_docs_reliability_cites_exists():
    """docs/reliability.md names the test of each guarantee: each name is a test function."""
    text = (ROOT / "docs" / "reliability.md").read_text()
    cited = set(re.findall(r"`(?:tests/\w+\.py::)?(test_\w+)(?:\[[^\]]*\])?`", text))
    defined = {
        name
        for path in (ROOT / "tests").glob("test_*.py")
        for name in re.findall(r"^def (test_\w+)", path.read_text(), re.MULTILINE)
    }
    assert len(cited) >= 30 and cited <= defined, sorted(cited - defined)


def test_a_resume_refused_for_a_write_at_start_exits_2_and_keeps_hydras_record(finished, tmp_path):
    """A folder where metrics.csv's temporary file should go: the resume cannot rewrite
    metrics.csv, before the run began."""
    folder = copy_of(finished, tmp_path)
    (folder / "metrics.csv.tmp").mkdir()
    record = files(folder / ".hydra")
    code, stderr = rwdr_train_in_process(
        *LQR, "iterations=4", "resume=true", f"hydra.run.dir={folder}"
    )
    line = one_error_line(stderr)
    assert code == 2 and str(folder / "metrics.csv.tmp") in line, line
    assert files(folder / ".hydra") == record


def test_progress_bars_take_no_multiprocessing_semaphore():
    """tqdm's default lock is a multiprocessing RLock, whose semaphore a killed run leaves to
    the resource tracker's "leaked semaphore" warning."""
    import multiprocessing.synchronize

    from tqdm.auto import tqdm

    import rwdr.train  # noqa: F401  (sets the bars' lock)

    assert not isinstance(tqdm.get_lock(), multiprocessing.synchronize.RLock)
    assert not any(
        isinstance(lock, multiprocessing.synchronize.RLock)
        for lock in getattr(tqdm.get_lock(), "locks", [])
    )
