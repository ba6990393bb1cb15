"""One writer per run folder: an advisory ``flock`` held for the life of the run.

The lock dies with its process (SIGKILL included), so a stale lock never blocks a resume; a
second run on the same folder, or a sweep whose sub-folder pattern maps two jobs to one
folder, gets one line naming the holder's pid instead of interleaving its files with it.
"""

from __future__ import annotations

import fcntl
import os
from pathlib import Path

LOCK_FILE = ".rwdr.lock"


class RunFolderBusy(RuntimeError):
    """Another process holds the run folder."""


class RunFolderLock:
    """Holds ``run_dir/.rwdr.lock`` exclusively: ``with RunFolderLock(run_dir):``, or
    :meth:`acquire` and :meth:`release` where the refusal is handled apart from the body."""

    def __init__(self, run_dir: Path):
        self.path = Path(run_dir) / LOCK_FILE
        self._fd: int | None = None

    def __enter__(self) -> RunFolderLock:
        return self.acquire()

    def __exit__(self, *exc) -> None:
        self.release()

    def acquire(self) -> RunFolderLock:
        """Take the lock, or raise :class:`RunFolderBusy` naming the holder's pid."""
        self.path.parent.mkdir(parents=True, exist_ok=True)
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.pread(fd, 32, 0).decode(errors="replace").strip() or "unknown"
            os.close(fd)
            raise RunFolderBusy(
                f"{self.path.parent} is in use by another rwdr run (pid {holder}); wait for it "
                "to end, or give this run another folder"
            ) from None
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
        self._fd = fd
        return self

    def release(self) -> None:
        if self._fd is not None:
            os.ftruncate(self._fd, 0)
            fcntl.flock(self._fd, fcntl.LOCK_UN)
            os.close(self._fd)
            self._fd = None
