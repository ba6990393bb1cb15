"""One writer per run folder: an advisory ``flock`` on the folder itself, held for the life of
the run (docs/reliability.md, "One writer per folder").

The lock is taken on a descriptor of the run directory, not on a file in it, so deleting or
replacing ``.rwdr.lock`` does not let a second run in; ``.rwdr.lock`` only records the holder's
pid for the refusal's message, and is never written through a link. The lock dies with its
process (SIGKILL included), so a stale lock never blocks a resume; a second run on the same
folder, or a sweep whose sub-folder pattern maps two jobs to one folder, gets one line naming
the holder's pid instead of interleaving its files with it.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import os
from pathlib import Path

LOCK_FILE = ".rwdr.lock"


class RunFolderBusy(RuntimeError):
    """Another process holds the run folder, or its lock cannot be taken (the message says)."""


class RunFolderLock:
    """Holds ``run_dir`` exclusively: ``with RunFolderLock(run_dir):``, or :meth:`acquire` and
    :meth:`release` where the refusal is handled apart from the body."""

    def __init__(self, run_dir: Path):
        self.folder = Path(run_dir)
        self.path = self.folder / LOCK_FILE
        self._fd: int | None = None

    def __enter__(self) -> RunFolderLock:
        return self.acquire()

    def __exit__(self, *exc) -> None:
        self.release()

    def acquire(self) -> RunFolderLock:
        """Take the lock, or raise :class:`RunFolderBusy` naming the holder's pid."""
        self.folder.mkdir(parents=True, exist_ok=True)
        try:
            fd = os.open(self.folder, os.O_RDONLY | os.O_DIRECTORY | os.O_CLOEXEC)
        except OSError as error:
            raise self._unusable(self.folder, error) from None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as error:
            os.close(fd)
            if error.errno in (errno.EWOULDBLOCK, errno.EAGAIN):
                raise RunFolderBusy(
                    f"{self.folder} is in use by another rwdr run (pid {self._holder()}); wait "
                    "for it to end, or give this run another folder"
                ) from None
            raise self._unusable(self.folder, error) from None
        try:
            self._record_pid()
        except OSError as error:
            fcntl.flock(fd, fcntl.LOCK_UN)
            os.close(fd)
            raise self._unusable(self.path, error) from None
        self._fd = fd
        return self

    def _record_pid(self) -> None:
        """The pid into ``.rwdr.lock`` (a regular file: a link there is refused, not followed)."""
        if os.path.islink(self.path) or (self.path.exists() and not self.path.is_file()):
            raise OSError(errno.ELOOP, "not a regular file (rwdr writes no link or folder)")
        fd = os.open(self.path, os.O_WRONLY | os.O_CREAT | os.O_NOFOLLOW | os.O_CLOEXEC, 0o644)
        try:
            os.ftruncate(fd, 0)
            os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
        finally:
            os.close(fd)

    def _holder(self) -> str:
        with contextlib.suppress(OSError):
            fd = os.open(self.path, os.O_RDONLY | os.O_NOFOLLOW | os.O_CLOEXEC)
            try:
                return os.pread(fd, 32, 0).decode(errors="replace").strip() or "unknown"
            finally:
                os.close(fd)
        return "unknown"

    @staticmethod
    def _unusable(path: Path, error: OSError) -> RunFolderBusy:
        return RunFolderBusy(
            f"cannot lock the run folder: {path} {error.strerror or error}; remove it or give "
            "this run another folder"
        )

    def release(self) -> None:
        if self._fd is not None:
            with contextlib.suppress(OSError):  # a record that went missing: nothing to clear
                fd = os.open(self.path, os.O_WRONLY | os.O_NOFOLLOW | os.O_CLOEXEC)
                os.ftruncate(fd, 0)
                os.close(fd)
            fcntl.flock(self._fd, fcntl.LOCK_UN)
            os.close(self._fd)
            self._fd = None
