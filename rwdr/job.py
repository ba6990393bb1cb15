"""The job around a run: its folder checked and held, skip and interrupts, and how it ends.

``python -m rwdr.train`` runs :func:`run_job`: the folder must be the job's own
(:func:`rwdr.runfolder.check_job_folder`) and is held for the job (:mod:`rwdr.runlock`); a
finished run is skipped under ``skip_finished``; SIGINT and SIGTERM become one line that says
how to resume; and every failure becomes one line, ``error.txt`` and an exit code
(docs/reliability.md). Resume itself (which checkpoint, which run is finished) is
:func:`rwdr.lockstep.resume_points` and :func:`rwdr.lockstep.finished_summary`.
"""

from __future__ import annotations

import contextlib
import os
import signal
import sys
import threading
from collections.abc import Callable
from pathlib import Path

import torch
from hydra.core.hydra_config import HydraConfig
from hydra.types import RunMode
from omegaconf import DictConfig
from omegaconf.errors import InterpolationResolutionError

from rwdr.checkpoint import (
    CheckpointError,
    check_finished_run,
    last_checkpoint_note,
    latest_checkpoint,
    load_checkpoint,
)
from rwdr.config import ConfigError
from rwdr.errors import (
    ERROR_FILE,
    EXIT_CONFIG_ERROR,
    EXIT_RUN_ERROR,
    RunFailed,
    UserPartError,
    exit_with,
    first_line,
    one_line,
)
from rwdr.lockstep import TrialsFailed
from rwdr.recorder import MetricsFileError
from rwdr.refit import NonFiniteBatchError
from rwdr.runfolder import check_job_folder, replace_file, run_accepted, settle_hydra_files
from rwdr.runlock import RunFolderBusy, RunFolderLock


def run_job(cfg: DictConfig, run_dir: Path, run: Callable[[DictConfig, Path], dict]):
    """The job of ``python -m rwdr.train``: ``run(cfg, run_dir)`` with its folder checked and
    held, SIGINT and SIGTERM as one line (exit 128 + the signal) that says how to resume, and
    every failure as :func:`run_in_folder` reports it; the job's final eval return."""
    try:
        check_job_folder(run_dir)
        lock = RunFolderLock(run_dir)
        lock.acquire()
    except (ConfigError, RunFolderBusy) as error:  # not this job's folder, or another run's
        settle_hydra_files(run_dir, keep_if_none=False)  # write nothing there, not even .hydra
        stop(str(error), EXIT_CONFIG_ERROR)
    except Interrupted:  # before the run began: nothing of it stays (cli says so)
        settle_hydra_files(run_dir, keep_if_none=False)
        raise
    try:
        with interrupts_as_exceptions():
            return run_in_folder(cfg, run_dir, run)
    except Interrupted as interrupt:
        for leftover in [*run_dir.glob("*.tmp"), *run_dir.glob("seed=*/*.tmp")]:
            leftover.unlink(missing_ok=True)  # a write the signal cut short
        done = checkpointed_iteration(run_dir)
        stop(
            f"interrupted by {interrupt.name} after iteration {done}; continue with the same "
            f"overrides and resume=true hydra.run.dir={run_dir}",
            128 + interrupt.signum,
        )
    finally:
        lock.release()


def checkpointed_iteration(run_dir: Path) -> int:
    """The iteration a resume continues after: the run's checkpoint's, or for trials in
    lockstep the latest one every trial has (:func:`rwdr.lockstep.resume_points`)."""
    trials = sorted(run_dir.glob("seed=*/"))
    folders = trials if trials and latest_checkpoint(run_dir) is None else [run_dir]
    done = []
    for folder in folders:
        kept = latest_checkpoint(folder)
        try:
            done.append(load_checkpoint(kept)["iteration"] if kept else 0)
        except CheckpointError:
            done.append(0)
    return min(done, default=0)


class Interrupted(BaseException):
    """SIGINT or SIGTERM reached the job (a BaseException, like KeyboardInterrupt, so that no
    ``except Exception`` on the way swallows it)."""

    def __init__(self, signum: int):
        super().__init__(signal.Signals(signum).name)
        self.signum, self.name = signum, signal.Signals(signum).name


@contextlib.contextmanager
def interrupts_as_exceptions():
    """SIGINT and SIGTERM raise :class:`Interrupted` (one line and exit 130 / 143 instead of a
    traceback or a silent -15); the checkpoint and summary writes are atomic renames, so the
    run folder stays resumable. Only in the main thread, where Python delivers signals."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def handler(signum, frame):
        raise Interrupted(signum)

    previous = {s: signal.signal(s, handler) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        for s, h in previous.items():
            signal.signal(s, h)


def stop(message: str, code: int) -> None:
    """Stop this job with one line (and write nothing into its folder).

    In a multirun the job raises instead of exiting: Hydra marks it failed and the other jobs
    of the sweep finish (a ``sys.exit`` inside a joblib worker would end them all).
    """
    if HydraConfig.get().mode == RunMode.MULTIRUN:
        print(f"rwdr: error: {message}", file=sys.stderr)
        raise RunFailed(message, code)
    exit_with(message, code)


def run_in_folder(cfg: DictConfig, run_dir: Path, run) -> float | None:
    """The job, with the run folder held: skip it when finished, else run it. A run refused at
    start leaves the folder's ``.hydra/`` as it was (:mod:`rwdr.runfolder`).

    Failures become one line and ``error.txt``: config errors, an unusable checkpoint or
    metrics.csv (exit 2); an error raised by a part the user supplied (:class:`UserPartError`;
    exit 2 before the run writes its outputs, 3 after); non-finite data and OSErrors while
    writing (exit 3). Any other exception is a bug in rwdr and keeps its traceback.
    """
    try:
        if cfg.skip_finished and (run_dir / "summary.json").exists():
            settle_hydra_files(run_dir, keep_if_none=False)  # the finished run's record stays
            try:
                check_finished_run(run_dir / "summary.json", cfg)
            except CheckpointError as error:  # not fail(): the finished run's folder stays
                stop(str(error), EXIT_CONFIG_ERROR)
            print(f"rwdr: {run_dir} is finished (summary.json exists): skipped")
            return None
        try:
            (run_dir / ERROR_FILE).unlink(missing_ok=True)
        except OSError as error:  # a folder named error.txt: rwdr.report would read it
            stop(f"cannot clear {run_dir / ERROR_FILE}: {error.strerror}; remove it", 2)
        try:
            summary = run(cfg, run_dir)
        except (ConfigError, CheckpointError, MetricsFileError) as error:  # Hydra adds lines
            fail(run_dir, one_line(error), EXIT_CONFIG_ERROR, error)
        except InterpolationResolutionError as error:  # ${oc.env:...}, a loop, an unset key
            fail(run_dir, f"{error.full_key}: {one_line(error)}", EXIT_CONFIG_ERROR, error)
        except UserPartError as error:
            if run_accepted(run_dir):
                fail(run_dir, f"{error}; {last_checkpoint_note(run_dir)}", EXIT_RUN_ERROR, error)
            fail(run_dir, str(error), EXIT_CONFIG_ERROR, error)
        except NonFiniteBatchError as error:
            fail(run_dir, f"{error}; {last_checkpoint_note(run_dir)}", EXIT_RUN_ERROR, error)
        except TrialsFailed as error:  # each failed trial's folder has its error.txt
            fail(run_dir, str(error), EXIT_RUN_ERROR, error)
        except RunFolderBusy as error:  # its lock file went (rwdr.runlock.RunFolderLock.verify)
            fail(run_dir, f"{error}; {last_checkpoint_note(run_dir)}", EXIT_RUN_ERROR, error)
        except OSError as error:  # a full disk, a folder made read-only, ...
            what = f"cannot write {error.filename}: {error.strerror}" if error.filename else error
            if not run_accepted(run_dir):  # refused before the run wrote anything
                fail(run_dir, str(what), EXIT_CONFIG_ERROR, error)
            fail(run_dir, f"{what}; {last_checkpoint_note(run_dir)}", EXIT_RUN_ERROR, error)
        except Exception as error:  # a bug: its traceback follows; rwdr.report lists the reason
            if out_of_memory(error):  # a size the config asked for, not a bug
                code = EXIT_RUN_ERROR if run_accepted(run_dir) else EXIT_CONFIG_ERROR
                why = (
                    f"out of memory ({first_line(error)[:160]}): the batch (task.episodes x "
                    "task.horizon steps) or the evaluation (eval.episodes) is too large for "
                    f"this machine; {last_checkpoint_note(run_dir)}"
                )
                fail(run_dir, why, code, error)
            with contextlib.suppress(OSError):
                replace_file(run_dir / ERROR_FILE, f"internal error: {first_line(error)}\n")
            raise
    finally:
        settle_hydra_files(run_dir)
    if "trials" in summary:  # trials in lockstep: each trial's folder has its outputs
        returns = [t.get("final_eval_return") for t in summary["trials"].values()]
        print(
            f"rwdr: {len(returns)} trials done in {summary['wall_seconds']:.0f} s, final eval "
            f"returns {returns}\n  trials:      {run_dir}/seed=*/ (metrics.csv, summary.json, "
            f"tensorboard/)\n  tensorboard: tensorboard --logdir {run_dir}"
        )
        returns = [r for r in returns if r is not None]
        return sum(returns) / len(returns) if returns else None
    print(
        f"rwdr: done in {summary['wall_seconds']:.0f} s, final eval return "
        f"{summary['final_eval_return']}, dims {summary['dims']}\n"
        f"  metrics:     {run_dir / 'metrics.csv'}\n"
        f"  summary:     {run_dir / 'summary.json'}\n"
        f"  tensorboard: tensorboard --logdir {run_dir / 'tensorboard'}"
    )
    return summary["final_eval_return"]


def out_of_memory(error: BaseException) -> bool:
    """Whether ``error`` is an allocation that failed (Python's or torch's allocator)."""
    if isinstance(error, MemoryError | torch.OutOfMemoryError):
        return True
    return isinstance(error, RuntimeError) and "can't allocate memory" in str(error)


def fail(run_dir: Path, message: str, code: int, error: BaseException | None = None) -> None:
    """:func:`stop`, with the line written to ``error.txt`` too where it can be (on a full
    disk the line says it could not); the run's outputs stay. ``HYDRA_FULL_ERROR=1`` raises
    ``error`` instead, for its traceback."""
    try:
        replace_file(run_dir / ERROR_FILE, message + "\n")
    except OSError as write_error:  # a full disk, or error.txt is a folder: the line says so
        message += f" (error.txt not written: {write_error.strerror or write_error})"
    if error is not None and os.environ.get("HYDRA_FULL_ERROR") == "1":
        raise error
    stop(message, code)
