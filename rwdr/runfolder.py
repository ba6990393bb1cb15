"""Where a job writes: a folder that is neither the current directory by accident nor outside
its sweep, and Hydra's record of the job (``.hydra/``) replaced only once the run is accepted.

Hydra writes ``config.yaml``, ``hydra.yaml`` and ``overrides.yaml`` before the job's function
runs, so a run refused at start (a busy folder, another config's checkpoint or summary, a config
error) would leave them describing the refused config. ``hydra.output_subdir``
(conf/config.yaml) stages them in ``.hydra.staged/``; :func:`accept_run` moves them to
``.hydra/`` when the run begins writing its outputs, and :func:`settle_hydra_files` drops what a
refused run staged, so the folder keeps the record of the run that wrote it.
"""

from __future__ import annotations

import contextlib
import csv
import os
import shutil
import time
from collections.abc import Callable
from pathlib import Path
from typing import IO, Any

from hydra.core.hydra_config import HydraConfig
from hydra.types import RunMode

from rwdr.config import ConfigError
from rwdr.report.runs import finished_disagreement  # noqa: F401  (shared with rwdr.report)

HYDRA_FILES = ("config.yaml", "hydra.yaml", "overrides.yaml")  # what Hydra writes per job
# A finished run's files, in the order a fresh start moves them aside: summary.json first, so
# that no moment of the move leaves a folder that claims a run it does not hold
FINISHED_FILES = ("summary.json", "checkpoint.pt", "checkpoint.prev.pt")
STAGED_SUFFIX = ".staged"  # hydra.output_subdir=<name>.staged: moved to <name> on acceptance
_accepted: set[Path] = set()  # run folders of this process whose run began writing outputs


def check_job_folder(run_dir: Path) -> None:
    """Refuse (:class:`ConfigError`) a run folder that is the current directory only because
    ``hydra.run.dir`` is empty, or a sweep job's folder that its ``hydra.sweep.subdir`` places
    outside ``hydra.sweep.dir`` (a value with ``../`` in Hydra's ``override_dirname``, or an
    absolute sub-folder)."""
    hydra = HydraConfig.get()
    if hydra.mode == RunMode.MULTIRUN:
        if not str(hydra.sweep.dir).strip():
            raise ConfigError(
                "hydra.sweep.dir is empty: the sweep's jobs would write into the current "
                f"directory {Path.cwd()}; give the sweep a folder (hydra.sweep.dir=...)"
            )
        # Hydra joins the two and normalises the path as text (os.path.abspath): so does this
        subdir = str(hydra.sweep.subdir)
        relative = os.path.normpath(subdir)
        if os.path.isabs(subdir) or relative == ".." or relative.startswith(f"..{os.sep}"):
            raise ConfigError(
                f"the job folder {run_dir} is outside hydra.sweep.dir: hydra.sweep.subdir "
                f"resolves to {subdir!r}; use a sub-folder pattern whose values cannot hold "
                "'../' (the default, rwdr_job_subdir, replaces '/' in values)"
            )
    elif not str(hydra.run.dir).strip():
        raise ConfigError(
            "hydra.run.dir is empty: the run would write into the current directory "
            f"{Path.cwd()}; give it a folder (hydra.run.dir=outputs/runs/<name>)"
        )


def _staging(run_dir: Path) -> tuple[Path, Path] | None:
    """(the staged folder, the folder it becomes), or None where Hydra writes in place."""
    if not HydraConfig.initialized():
        return None
    subdir = HydraConfig.get().output_subdir
    if subdir is None or not str(subdir).endswith(STAGED_SUFFIX):
        return None
    staged = Path(run_dir) / str(subdir)
    return staged, staged.with_name(staged.name.removesuffix(STAGED_SUFFIX))


def _install(staged: Path, final: Path) -> None:
    """``staged`` becomes ``final`` whole or not at all: the old record is renamed aside, the
    staged folder renamed into place, and the old one removed only then (a failed rename puts
    it back)."""
    if not final.exists():
        os.replace(staged, final)
        return
    old = final.with_name(f"{final.name}.old")
    if old.exists():  # an earlier install cut short between its renames
        shutil.rmtree(old, ignore_errors=True)
    os.replace(final, old)
    try:
        os.replace(staged, final)
    except BaseException:
        os.replace(old, final)
        raise
    shutil.rmtree(old, ignore_errors=True)


def _drop(staged: Path) -> None:
    for name in HYDRA_FILES:
        (staged / name).unlink(missing_ok=True)
    _remove_if_empty(staged)


def _remove_if_empty(folder: Path) -> None:
    try:
        folder.rmdir()
    except OSError:  # absent, or holding files that are not Hydra's: left as they are
        pass


def accept_run(run_dir: Path) -> None:
    """The run begins writing its outputs: Hydra's staged record of it replaces the folder's."""
    run_dir = Path(run_dir)
    staging = _staging(run_dir)
    if staging is not None and staging[0].exists():
        _install(*staging)
    _accepted.add(run_dir)


def run_accepted(run_dir: Path) -> bool:
    """Whether this job's run began writing its outputs (``accept_run``)."""
    return Path(run_dir) in _accepted


def settle_hydra_files(run_dir: Path, keep_if_none: bool = True) -> None:
    """The job ends: what Hydra staged for a run that was not accepted is dropped, except in
    a folder with no record yet when ``keep_if_none`` (a sweep job refused for its config is
    still listed by rwdr.report, with its overrides)."""
    run_dir = Path(run_dir)
    _accepted.discard(run_dir)
    staging = _staging(run_dir)
    if staging is None or not staging[0].exists():
        return
    staged, final = staging
    if keep_if_none and not final.exists():
        _install(staged, final)
    else:
        _drop(staged)


# ------------------------------------------------------------------------------ safe writes
def open_new(path: Path, text: bool = False, append: bool = False) -> IO[Any]:
    """``path`` opened for writing as a file this process creates (``O_CREAT | O_EXCL``), never
    through a link: whatever is at ``path`` (a stale file, a planted symbolic link) is unlinked
    first, which removes a link and leaves what it points to alone. ``append``: the existing
    regular file at ``path`` opened to append, refused where it is a link (``O_NOFOLLOW``)."""
    flags = os.O_WRONLY | os.O_NOFOLLOW | os.O_CLOEXEC
    if append:
        flags |= os.O_APPEND
    else:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(path)
        flags |= os.O_CREAT | os.O_EXCL
    fd = os.open(path, flags, 0o644)
    if text:
        return os.fdopen(fd, "a" if append else "w", newline="")
    return os.fdopen(fd, "ab" if append else "wb")


def replace_file(path: Path, write: Callable[[IO[Any]], None] | str, text: bool = True) -> None:
    """Write ``path`` whole or not at all: ``write`` (a callable given the open file, or the
    text itself) fills ``<path>.tmp``, created by :func:`open_new`, which is synced and renamed
    over ``path`` (a rename replaces a link at ``path``, it never writes through it). The
    ``.tmp`` is removed when anything stops the write, a signal included."""
    path = Path(path)
    tmp = path.with_name(f"{path.name}.tmp")
    try:
        with open_new(tmp, text=text) as file:
            if callable(write):
                write(file)
            else:
                file.write(write)
            file.flush()
            os.fsync(file.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise


def backup_name(path: Path) -> Path:
    """``<stem>.<time>.<ext>.bak`` beside ``path`` (``metrics.20260101-120000.csv.bak``)."""
    stamp = time.strftime("%Y%m%d-%H%M%S")
    stem, dot, ext = path.name.partition(".")
    candidate = path.with_name(f"{stem}.{stamp}.{ext}.bak" if dot else f"{stem}.{stamp}.bak")
    for n in range(2, 1000):  # two fresh starts within a second keep both
        if not os.path.lexists(candidate):
            break
        candidate = path.with_name(f"{stem}.{stamp}-{n}.{ext}.bak")
    return candidate


def set_aside_finished(run_dir: Path) -> None:
    """A fresh start in a folder that holds an earlier run: its summary.json and checkpoints
    are renamed to ``.bak`` (each rename atomic, summary.json first) before the new run writes
    its first row, so the folder never pairs the old summary with the new metrics."""
    for name in FINISHED_FILES:
        path = Path(run_dir) / name
        if os.path.lexists(path):
            os.replace(path, backup_name(path))


def copy_aside(path: Path) -> None:
    """A copy of ``path`` as its ``.bak`` (the original stays, as a resume continues it)."""
    shutil.copy2(path, backup_name(path), follow_symlinks=False)


# ------------------------------------------------------------------------------ finished runs
def last_metrics_row(path: Path) -> dict[str, str] | None:
    """metrics.csv's last complete row, or None (no file, no rows); rows cut short skipped."""
    try:
        with open(path, newline="") as file:
            rows = [r for r in csv.DictReader(file) if None not in r.values() and None not in r]
    except (OSError, UnicodeDecodeError, csv.Error):
        return None
    return rows[-1] if rows else None
