"""Sweeps that survive a killed job: one process per job, and every job's folder checked first.

:class:`ProcessLauncher` (``hydra/launcher=parallel``, and ``serial``, the default multirun
launcher) forks one process per job from the launcher, which has already imported rwdr (a job
starts in milliseconds, not the seconds a fresh interpreter needs), and runs Hydra's own
``run_job`` there: every job keeps its ``.hydra/`` folder and the sweep its ``multirun.yaml``.
A job that dies without a result (SIGKILL from the out-of-memory killer, a segfault) is marked
failed with its reason in its folder's ``error.txt``, where ``rwdr.report`` reads it; the other
jobs run on and the queued ones start. After the last job, one line lists the failed jobs and
the sweep exits non-zero.

:class:`SweepChecks`, a Hydra callback, refuses before any job runs (whichever launcher) a sweep
whose sub-folder pattern puts two jobs in one folder, or a job outside ``hydra.sweep.dir``.
"""

from __future__ import annotations

import contextlib
import hashlib
import logging
import multiprocessing
import os
import pickle
import signal
import sys
import threading
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass
from multiprocessing.connection import Connection, wait
from pathlib import Path
from typing import Any

from hydra.core.global_hydra import GlobalHydra
from hydra.core.hydra_config import HydraConfig
from hydra.core.override_parser.overrides_parser import OverridesParser
from hydra.core.plugins import Plugins
from hydra.core.utils import (
    JobReturn,
    JobStatus,
    configure_log,
    filter_overrides,
    run_job,
    setup_globals,
)
from hydra.errors import HydraException
from hydra.experimental.callback import Callback
from hydra.plugins.launcher import Launcher
from hydra.types import HydraContext, TaskFunction
from omegaconf import DictConfig, OmegaConf, open_dict
from omegaconf.errors import OmegaConfBaseException

from rwdr.config import ConfigError
from rwdr.errors import EXIT_CONFIG_ERROR, EXIT_RUN_ERROR, RunFailed, exit_with
from rwdr.runfolder import replace_file

log = logging.getLogger(__name__)

ERROR_FILE = "error.txt"  # as rwdr.train.ERROR_FILE (not imported: rwdr.train runs as __main__)
# what most often sends each signal to a job nobody interrupted
_LIKELY_CAUSE = {
    signal.SIGKILL: "out of memory?",
    signal.SIGSEGV: "a crash in native code",
    signal.SIGBUS: "a crash in native code",
    signal.SIGABRT: "aborted by native code",
}


def death_reason(exitcode: int) -> str:
    """Why a job process ended without a result, from its exit code.

    Examples:
        >>> death_reason(-9)
        'killed by SIGKILL (signal 9): out of memory?'
        >>> death_reason(-15)
        'killed by SIGTERM (signal 15)'
        >>> death_reason(1)
        'exited with status 1 without a result'
    """
    if exitcode >= 0:
        return f"exited with status {exitcode} without a result"
    number = -exitcode
    try:
        sig = signal.Signals(number)
    except ValueError:
        return f"killed by signal {number}"
    cause = _LIKELY_CAUSE.get(sig)
    return f"killed by {sig.name} (signal {number})" + (f": {cause}" if cause else "")


def failure_reason(error: BaseException) -> str:
    """A failed job's reason in words: its message, or what ended it where it says nothing.

    Examples:
        >>> failure_reason(SystemExit(0)), failure_reason(KeyboardInterrupt())
        ('called sys.exit(0) without a result', 'KeyboardInterrupt')
    """
    if isinstance(error, SystemExit):
        return f"called sys.exit({error.code!r}) without a result"
    return str(error).strip() or type(error).__name__


def job_folder(config: DictConfig) -> Path:
    """A composed job's folder, ``hydra.sweep.dir/hydra.sweep.subdir``, resolved as ``run_job``
    resolves it (with the job's own Hydra config current, for ``${hydra:...}``)."""
    hydra = HydraConfig.instance()
    previous = hydra.cfg
    hydra.set_config(config)
    try:
        return Path(str(config.hydra.sweep.dir), str(config.hydra.sweep.subdir))
    finally:
        hydra.cfg = previous


def numbered_job(
    loader: Any, master: DictConfig, overrides: Sequence[str], index: int
) -> DictConfig:
    """Job ``index``'s config, numbered as Hydra's own launchers number it."""
    config = loader.load_sweep_config(master, list(overrides))
    with open_dict(config):
        config.hydra.job.id = index
        config.hydra.job.num = index
    return config


def check_job_folders(sweep_dir: Path, jobs: Sequence[tuple[Sequence[str], Path]]) -> None:
    """Refuse two jobs in one folder, or a job folder outside ``sweep_dir``, naming the jobs'
    overrides (``jobs``: each job's overrides and folder, in launch order)."""
    root = os.path.abspath(sweep_dir)
    seen: dict[str, Sequence[str]] = {}
    for overrides, folder in jobs:
        where = os.path.abspath(folder)
        shown = " ".join(filter_overrides(overrides))
        if os.path.commonpath([root, where]) != root or where == root:
            raise ConfigError(
                f"job [{shown}] would write into {where}, not a folder inside hydra.sweep.dir "
                f"{root}: change hydra.sweep.subdir or the values it names"
            )
        if where in seen:
            first, second = _differences(seen[where], overrides)
            raise ConfigError(
                f"two jobs in one folder {where}: the job with [{first}] and the job with "
                f"[{second}]; name every swept key in hydra.sweep.subdir (the default does)"
            )
        seen[where] = overrides


def _differences(first: Sequence[str], second: Sequence[str]) -> tuple[str, str]:
    """The overrides that tell two jobs apart (all of them where none do)."""
    a = [o for o in filter_overrides(first) if o not in second] or filter_overrides(first)
    b = [o for o in filter_overrides(second) if o not in first] or filter_overrides(second)
    return " ".join(a), " ".join(b)


class SweepChecks(Callback):
    """Registers :class:`ProcessLauncher` with Hydra, and refuses a sweep whose job folders
    collide or leave the sweep folder before any job runs (``hydra.callbacks`` in config.yaml).

    Hydra 1.3 finds launchers by scanning the ``hydra_plugins`` package, which misses an
    editable install's; registering it here, before the sweeper instantiates its launcher,
    works in both kinds of install.
    """

    def __init__(self) -> None:
        from hydra_plugins.rwdr_launcher import ProcessLauncher as Registered

        Plugins.instance().register(Registered)

    def on_multirun_start(self, config: DictConfig, **kwargs: Any) -> None:
        sweeper = str(OmegaConf.select(config, "hydra.sweeper._target_"))
        if not sweeper.endswith(".BasicSweeper"):  # other sweepers draw their jobs as they go
            return
        from hydra._internal.core_plugins.basic_sweeper import BasicSweeper

        loader = GlobalHydra.instance().config_loader()
        params = [f"{k}={v}" for k, v in (config.hydra.sweeper.params or {}).items()]
        arguments = params + list(OmegaConf.to_container(config.hydra.overrides.task))
        parsed = OverridesParser.create(config_loader=loader).parse_overrides(arguments)
        jobs = [job for batch in BasicSweeper.split_arguments(parsed, None) for job in batch]
        try:
            folders = [
                (job, job_folder(numbered_job(loader, config, job, index)))
                for index, job in enumerate(jobs)
            ]
        except (HydraException, OmegaConfBaseException):  # Hydra's sweeper names it next
            return
        # Hydra turns an exception in a callback into a warning and goes on: exit instead
        try:
            check_job_folders(Path(str(config.hydra.sweep.dir)), folders)
        except ConfigError as error:
            exit_with(str(error), EXIT_CONFIG_ERROR)


@dataclass
class _Job:
    """A started job: its process, the pipe its pickled JobReturn comes back on, its folder."""

    overrides: list[str]
    folder: Path
    process: Any
    results: Connection
    result: JobReturn | None = None
    sent: bool = True  # False once the pipe is closed without a result

    def read(self) -> None:
        try:
            self.result = pickle.loads(self.results.recv_bytes())
        except EOFError:  # it exited without sending: its exit code says how
            self.sent = False


class ProcessLauncher(Launcher):
    """Hydra launcher: each job in its own forked process, ``n_jobs`` at a time (None: one per
    core this process may use). A job's death fails that job only."""

    def __init__(self, n_jobs: int | None = None) -> None:
        super().__init__()
        self.n_jobs = n_jobs
        self.config: DictConfig | None = None
        self.hydra_context: HydraContext | None = None
        self.task_function: TaskFunction | None = None

    def setup(
        self, *, hydra_context: HydraContext, task_function: TaskFunction, config: DictConfig
    ) -> None:
        # checked here: Hydra wraps an error in __init__ in words of its own
        if self.n_jobs is not None and (isinstance(self.n_jobs, bool) or self.n_jobs < 1):
            raise ConfigError(
                f"launcher: hydra.launcher.n_jobs={self.n_jobs!r} is not allowed: a positive "
                "integer, or null for one job per core"
            )
        self.n_jobs = self.n_jobs or len(os.sched_getaffinity(0))
        self.config, self.hydra_context, self.task_function = config, hydra_context, task_function

    def launch(
        self, job_overrides: Sequence[Sequence[str]], initial_job_idx: int
    ) -> Sequence[JobReturn]:
        setup_globals()
        configure_log(self.config.hydra.hydra_logging, self.config.hydra.verbose)
        sweep_dir = Path(str(self.config.hydra.sweep.dir))
        sweep_dir.mkdir(parents=True, exist_ok=True)
        at_once = min(self.n_jobs, len(job_overrides))
        log.info(f"Launching {len(job_overrides)} jobs, {at_once} at a time, one process each")
        queued = deque(enumerate(job_overrides, start=initial_job_idx))
        running: dict[int, _Job] = {}
        ended: dict[int, _Job] = {}
        stopped_by: list[int] = []

        launcher = os.getpid()

        def on_signal(signum, frame):  # start no new job; SIGTERM is passed on to the jobs
            if os.getpid() != launcher:  # a job just forked, before it restored its handlers
                signal.signal(signum, signal.SIG_DFL)
                os.kill(os.getpid(), signum)
            stopped_by.append(signum)  # (a terminal's SIGINT reaches the jobs itself)
            if signum == signal.SIGTERM:
                for job in list(running.values()):
                    job.process.terminate()

        with _signals_handled_by(on_signal) as previous:
            while running or (queued and not stopped_by):
                while queued and not stopped_by and len(running) < self.n_jobs:
                    index, overrides = queued.popleft()
                    running[index] = job = self._start(index, list(overrides), previous)
                    if signal.SIGTERM in stopped_by:  # it came while this job was starting
                        job.process.terminate()
                self._wait(running, ended)
        results = [ended[i].result for i in sorted(ended)]
        failed = [ended[i] for i in sorted(ended) if ended[i].result.status is JobStatus.FAILED]
        if failed or stopped_by:
            raise _summary(failed, len(ended) + len(queued), len(queued), stopped_by, sweep_dir)
        return results

    def _start(self, index: int, overrides: list[str], handlers: dict) -> _Job:
        config = numbered_job(self.hydra_context.config_loader, self.config, overrides, index)
        log.info(f"\t#{index} : {' '.join(filter_overrides(overrides))}")
        folder = job_folder(config)
        receiver, sender = multiprocessing.Pipe(duplex=False)
        process = multiprocessing.get_context("fork").Process(
            target=self._run_in_child, args=(config, sender, handlers), name=f"rwdr-job-{index}"
        )
        process.start()
        sender.close()  # the child's copy is then the only writer: EOF once it exits
        return _Job(overrides, folder, process, receiver)

    def _run_in_child(self, config: DictConfig, sender: Connection, handlers: dict) -> None:
        for s, handler in handlers.items():  # the job's own, not the launcher's
            signal.signal(s, handler)
        try:
            ret = run_job(
                hydra_context=self.hydra_context,
                task_function=self.task_function,
                config=config,
                job_dir_key="hydra.sweep.dir",
                job_subdir_key="hydra.sweep.subdir",
            )
        except BaseException as error:  # SystemExit, KeyboardInterrupt: still this job's result
            ret = JobReturn(status=JobStatus.FAILED, _return_value=error)
        if ret.status is JobStatus.FAILED:
            with contextlib.suppress(Exception):  # a reason it cannot record: the line says it
                _record_failure(job_folder(config), ret._return_value)
        try:
            payload = pickle.dumps(ret)
            pickle.loads(payload)
        except Exception as error:  # a value that does not survive the pipe: say what it was
            value = ret._return_value
            ret._return_value = RuntimeError(f"{type(value).__name__}: {value} ({error})")
            ret.status = JobStatus.FAILED
            payload = pickle.dumps(ret)
        sender.send_bytes(payload)
        sender.close()

    def _wait(self, running: dict[int, _Job], ended: dict[int, _Job]) -> None:
        """Wait for a result or an exit; move every job whose process ended to ``ended``."""
        handles = {}
        for index, job in running.items():
            if job.result is None and job.sent:
                handles[job.results] = index
            handles[job.process.sentinel] = index
        for handle in wait(list(handles)):
            job = running[handles[handle]]
            if handle is job.results:
                job.read()
                continue
            if job.result is None and job.sent and job.results.poll():
                job.read()  # sent just before exiting
            job.process.join()
            job.results.close()
            if job.result is None:
                job.result = _died(job)
            ended[handles[handle]] = running.pop(handles[handle])


@contextlib.contextmanager
def _signals_handled_by(handler):
    """SIGINT and SIGTERM go to ``handler`` (in the main thread, where Python delivers them);
    yields the handlers they had, which the jobs get back."""
    watched = (signal.SIGINT, signal.SIGTERM)
    previous = {s: signal.getsignal(s) for s in watched}
    if threading.current_thread() is not threading.main_thread():
        yield previous
        return
    for s in watched:
        signal.signal(s, handler)
    try:
        yield previous
    finally:
        for s, h in previous.items():
            signal.signal(s, h)


def _record_failure(folder: Path, error: BaseException) -> None:
    """A failed job's reason into its folder's ``error.txt``, where rwdr.train left none (an
    exit that bypassed it); a reason already there is rwdr.train's own, and stays."""
    path = folder / ERROR_FILE
    with contextlib.suppress(OSError):
        if not os.path.lexists(path) and folder.is_dir():
            replace_file(path, failure_reason(error) + "\n")


def _died(job: _Job) -> JobReturn:
    """A job that ended without a result: its reason goes into its folder's error.txt."""
    reason = death_reason(job.process.exitcode)
    try:
        job.folder.mkdir(parents=True, exist_ok=True)
        replace_file(job.folder / ERROR_FILE, reason + "\n")
    except OSError as error:
        reason += f" ({job.folder / ERROR_FILE} not written: {error.strerror})"
    print(f"rwdr: error: {job.folder}: {reason}", file=sys.stderr)
    return JobReturn(
        overrides=job.overrides,
        status=JobStatus.FAILED,
        _return_value=RunFailed(reason, EXIT_RUN_ERROR),
    )


def _summary(
    failed: list[_Job], total: int, not_started: int, stopped_by: list[int], sweep_dir: Path
) -> RunFailed:
    """One line for the whole sweep: each failed job's folder and reason; the exit status is
    the jobs' common one (else 3), or 128 + the signal that stopped the sweep."""
    reasons = []
    for job in failed:
        text = failure_reason(job.result._return_value)
        reasons.append(f"{os.path.relpath(job.folder, sweep_dir)} ({text})")
    line = f"{len(failed)} of {total} jobs failed" + (": " + "; ".join(reasons) if reasons else "")
    codes = {getattr(job.result._return_value, "code", EXIT_RUN_ERROR) for job in failed}
    code = codes.pop() if len(codes) == 1 else EXIT_RUN_ERROR
    if stopped_by:
        name = signal.Signals(stopped_by[0]).name
        line = f"stopped by {name}, {not_started} jobs not started; {line}"
        code = 128 + stopped_by[0]
    return RunFailed(line, code, others_ran=not stopped_by)


# -- sweep-folder naming (the rwdr_job_subdir resolver of conf/config.yaml) ----------------
SUBDIR_MAX_CHARS = 100  # longer override lists are cut and told apart by a hash


def job_subdir(overrides: str, seed: Any, trials: Any = 1) -> str:
    """A sweep job's sub-folder: ``<overrides>/seed=<k>``, or ``seed=<k>`` without overrides;
    a job of ``trials=K`` trials in lockstep: ``<overrides>/seeds=<k>-<k+K-1>`` (its trials
    write ``seed=<s>/`` inside).

    ``/`` in a value becomes ``_``, so no value places a job outside the sweep folder; a long
    override list is cut and ended with a hash of the whole.

    Examples:
        >>> job_subdir("reducer=pca,algo.epsilon=0.5", 0)
        'reducer=pca,algo.epsilon=0.5/seed=0'
        >>> job_subdir("", 3)
        'seed=3'
        >>> job_subdir("task.id=../../x", 1)
        'task.id=.._.._x/seed=1'
        >>> job_subdir("reducer=pca", 0, 20)
        'reducer=pca/seeds=0-19'
    """
    folder = str(overrides).replace("/", "_").replace("\\", "_")
    if folder in (".", ".."):
        folder = folder.replace(".", "_")
    if len(folder) > SUBDIR_MAX_CHARS:
        digest = hashlib.sha1(folder.encode()).hexdigest()[:8]
        folder = f"{folder[: SUBDIR_MAX_CHARS - 9]}-{digest}"
    if int(trials) > 1:
        last = f"seeds={seed}-{int(seed) + int(trials) - 1}"
    else:
        last = f"seed={seed}"
    return f"{folder}/{last}" if folder else last
