"""``python -m rwdr.train task=pixelworld reducer=rwpca algo=reps seed=0``

Algorithm 1 of Parisi et al. (IROS 2017) on a TorchRL Trainer: a Collector samples the
stochastic linear-Gaussian controller on the batched task env, and the refit hook computes
REPS/RWR weights, refits the reducer on the complete features and refits the controller by
weighted maximum likelihood on the reduced ones. Outputs go to the run's Hydra folder.
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path

import hydra
import torch
from hydra.core.hydra_config import HydraConfig
from hydra.types import RunMode
from omegaconf import DictConfig
from omegaconf.errors import InterpolationResolutionError
from threadpoolctl import threadpool_limits
from tqdm.std import tqdm

from rwdr.builders import (
    EVAL_SEED_OFFSET,
    Learner,
    build_learner,
    make_collector,
    make_iteration_hooks,
    make_trainer,
    seed_everything,
)
from rwdr.checkpoint import (
    CheckpointError,
    check_finished_run,
    check_same_run,
    last_checkpoint_note,
    latest_checkpoint,
    load_checkpoint,
)
from rwdr.config import (
    ConfigError,
    check_overrides_apply,
    command_line_overrides,
    conf_dir,
    register_configs,
    validate,
)
from rwdr.errors import (
    ERROR_FILE,
    EXIT_CONFIG_ERROR,
    EXIT_RUN_ERROR,
    RunFailed,
    UserPartError,
    exit_with,
    first_line,
    one_line,
    report_config_errors,
)
from rwdr.hooks import register_hooks, restore_or_evaluate_start, run_summary
from rwdr.lockstep import TrialsFailed, run_trials
from rwdr.recorder import MetricsFileError, open_run_outputs, write_summary
from rwdr.refit import NonFiniteBatchError
from rwdr.runfolder import (
    check_job_folder,
    finished_disagreement,
    last_metrics_row,
    replace_file,
    run_accepted,
    settle_hydra_files,
)
from rwdr.runlock import RunFolderBusy, RunFolderLock
from rwdr.tasks import make_task

register_configs()
# tqdm's default lock is a multiprocessing semaphore, which a run killed at the wrong moment
# leaves to the resource tracker's "leaked semaphore" warning; rwdr's bars share one process
tqdm.set_lock(threading.RLock())


def resume_point(cfg: DictConfig, run_dir: Path) -> dict | None:
    """The checkpoint to continue from (``resume=true``), checked to belong to this config."""
    path = latest_checkpoint(run_dir) if cfg.resume else None
    if path is None:
        if cfg.resume:
            print(f"rwdr: no checkpoint in {run_dir}: starting from iteration 1", file=sys.stderr)
        return None
    checkpoint = load_checkpoint(path)
    check_same_run(path, checkpoint["config"], cfg)
    print(f"rwdr: resuming {run_dir} after iteration {checkpoint['iteration']}", file=sys.stderr)
    return checkpoint


def finished_summary(run_dir: Path, checkpoint: dict | None, cfg: DictConfig) -> dict | None:
    """The summary of the finished run that ``resume=true`` found (its checkpoint at or past
    ``iterations``, or converged, with a summary.json that agrees with metrics.csv), which is
    left as it is; None where the run goes on."""
    if checkpoint is None or not (run_dir / "summary.json").is_file():
        return None
    try:
        summary = json.loads((run_dir / "summary.json").read_text())
    except (OSError, ValueError):
        return None
    if finished_disagreement(summary, last_metrics_row(run_dir / "metrics.csv")) is not None:
        return None
    if summary["iterations"] != checkpoint["iteration"]:
        return None
    if checkpoint["iteration"] < cfg.iterations and not summary.get("converged"):
        return None
    return summary


def run(
    cfg: DictConfig,
    run_dir: Path,
    overrides: list[str] | None = None,
    on_learner: Callable[[Learner], None] | None = None,
) -> dict:
    """One run of ``cfg`` into ``run_dir``; its summary. ``overrides``: the run's command-line
    overrides (None: Hydra's, as :func:`main` runs it); ``on_learner`` is given the REPS/RWR
    learner once built (:func:`rwdr.api.fit` returns its controller; not called for trials > 1
    or baseline=ddpg)."""
    validate(cfg)
    overrides = command_line_overrides() if overrides is None else list(overrides)
    check_overrides_apply(cfg, overrides)
    start = time.perf_counter()
    torch.set_num_threads(cfg.threads)
    threadpool_limits(cfg.threads)  # numpy's BLAS too (the reducers' Gram matrix runs there)
    seed_everything(cfg.seed)
    device = torch.device(cfg.device)
    task = make_task(cfg.task, device)
    if cfg.trials > 1:
        return run_trials(cfg, run_dir, task, overrides)
    if cfg.baseline.name == "ddpg":
        from rwdr.baselines.ddpg import run_ddpg

        if cfg.resume:  # its replay buffer (up to 1e6 frames) is not checkpointed
            print("rwdr: baseline=ddpg does not resume: starting over", file=sys.stderr)
        return run_ddpg(cfg, task, run_dir)
    if cfg.baseline.name == "ppo":
        from rwdr.baselines.ppo import run_ppo

        return run_ppo(cfg, task, run_dir, resume_point(cfg, run_dir), overrides)

    checkpoint = resume_point(cfg, run_dir)
    finished = finished_summary(run_dir, checkpoint, cfg)
    if finished is not None:
        settle_hydra_files(run_dir, keep_if_none=False)  # the finished run's record stays
        print(f"rwdr: {run_dir} is finished (iteration {checkpoint['iteration']}): nothing to do")
        return finished
    learner = build_learner(cfg, task, fresh=checkpoint is None)
    if on_learner is not None:
        on_learner(learner)
    reducer, policy, stepper = learner.reducer, learner.policy, learner.stepper
    train_env = task.make_env(task.episodes, cfg.seed)
    eval_env = task.make_env(cfg.eval.episodes, cfg.seed + EVAL_SEED_OFFSET)
    collector = make_collector(train_env, policy, task.episodes * task.horizon)
    done = checkpoint["iteration"] if checkpoint is not None else 0
    trainer = make_trainer(collector, stepper, stepper.algorithm, cfg.iterations - done)
    resumed_at = checkpoint["modules"]["log"] if checkpoint else None
    metrics, tensorboard, progress = open_run_outputs(
        run_dir,
        cfg,
        list(task.success_keys),
        f"{task.name} {cfg.reducer.name}/{cfg.algo.name}",
        resumed_at=resumed_at,
        overrides=overrides,
    )
    log, checkpointer = make_iteration_hooks(
        cfg,
        task,
        learner,
        run_dir,
        {"train": train_env, "eval": eval_env},
        (metrics, tensorboard),
        progress,
    )
    register_hooks(trainer, log, checkpointer)
    try:
        restore_or_evaluate_start(
            checkpointer, checkpoint, log, task.name, cfg.eval.at_start, reducer.n_components
        )
        if log.iteration < cfg.iterations and not log.converged:
            trainer.train()
    finally:
        progress.close()
        metrics.close()

    summary = run_summary(log, reducer.n_components, task.success_keys, time.perf_counter() - start)
    if tensorboard is not None:
        tensorboard.close()
    write_summary(run_dir / "summary.json", summary, cfg)
    return summary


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


# an absolute path: the same folder whether this module runs as __main__ or is imported
CONF_DIR = str(conf_dir())


@hydra.main(version_base="1.3", config_path=CONF_DIR, config_name="config")
def main(cfg: DictConfig) -> float | None:
    run_dir = Path(HydraConfig.get().runtime.output_dir)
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
            return run_in_folder(cfg, run_dir)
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


def run_in_folder(cfg: DictConfig, run_dir: Path) -> float | None:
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


def cli() -> None:
    """``python -m rwdr.train``: config errors become one line on stderr and exit status 2;
    a signal before the job's function holds its folder (Hydra composing the config, making
    the folder and staging its record) is one line too, and the staged record is dropped."""
    with report_config_errors(), interrupts_as_exceptions():
        try:
            main()
        except Interrupted as interrupt:  # Hydra's staging is dropped by main()
            print(
                f"rwdr: error: interrupted by {interrupt.name} while starting; no run began",
                file=sys.stderr,
            )
            sys.exit(128 + interrupt.signum)


if __name__ == "__main__":
    cli()
