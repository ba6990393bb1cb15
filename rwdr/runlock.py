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
# flock on a directory fails so where it is emulated by POSIX locks (NFS) or not provided
NO_FOLDER_LOCK = (errno.EBADF, errno.ENOLCK, errno.ENOSYS, errno.EINVAL, errno.EOPNOTSUPP)
_held: dict[Path, RunFolderLock] = {}  # the folders this process holds


def verify_held(folder: Path) -> None:
    """:meth:`RunFolderLock.verify` of the lock this process holds on ``folder``, if any."""
    lock = _held.get(Path(folder))
    if lock is not None:
        lock.verify()


class RunFolderBusy(RuntimeError):
    """Another process holds the run folder, or its lock cannot be taken (the message says)."""


class RunFolderLock:
    """Holds ``run_dir`` exclusively: ``with RunFolderLock(run_dir):``, or :meth:`acquire` and
    :meth:`release` where the refusal is handled apart from the body."""

    def __init__(self, run_dir: Path):
        self.folder = Path(run_dir)
        self.path = self.folder / LOCK_FILE
        self._fd: int | None = None
        self._inode: tuple[int, int] | None = None  # the lock file's, where it is the lock

    def __enter__(self) -> RunFolderLock:
        return self.acquire()

    def __exit__(self, *exc) -> None:
        self.release()

    def acquire(self) -> RunFolderLock:
        """Take the lock, or raise :class:`RunFolderBusy` naming the holder's pid."""
        self.folder.mkdir(parents=True, exist_ok=True)
        try:
            fd = self._locked(self.folder, os.O_RDONLY | os.O_DIRECTORY)
            self._inode = None
        except OSError as error:
            if error.errno not in NO_FOLDER_LOCK:
                raise self._unusable(self.folder, error) from None
            # NFS emulates flock with POSIX locks, which need a file open for writing: the
            # lock file's, whose inode every write then checks (verify)
            try:
                fd = self._locked(self.path, os.O_RDWR | os.O_CREAT | os.O_NOFOLLOW)
            except OSError as error:  # no flock at all (Lustre without -o flock)
                raise self._unusable(self.path, error) from None
            stat = os.fstat(fd)
            self._inode = (stat.st_dev, stat.st_ino)
        try:
            self._record_pid()
        except OSError as error:
            fcntl.flock(fd, fcntl.LOCK_UN)
            os.close(fd)
            raise self._unusable(self.path, error) from None
        self._fd = fd
        _held[self.folder] = self
        return self

    def _locked(self, path: Path, flags: int) -> int:
        """``path`` opened and flocked; RunFolderBusy where another process holds it."""
        try:
            fd = os.open(path, flags | os.O_CLOEXEC, 0o644)
        except OSError as error:
            raise self._unusable(path, error) from None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as error:
            os.close(fd)
            if error.errno in (errno.EWOULDBLOCK, errno.EAGAIN):
                raise RunFolderBusy(
                    f"{self.folder} is in use by another rwdr run (pid {self._holder()}); wait "
                    "for it to end, or give this run another folder"
                ) from None
            raise
        return fd

    def verify(self) -> None:
        """Where the lock is the lock file's (no lock on the folder itself): stop with
        :class:`RunFolderBusy` once that file was deleted or replaced, as a second run may then
        hold a new one."""
        if self._fd is None or self._inode is None:
            return
        try:
            stat = os.stat(self.path, follow_symlinks=False)
            same = (stat.st_dev, stat.st_ino) == self._inode
        except OSError:
            same = False
        if not same:
            raise RunFolderBusy(
                f"{self.path} was deleted or replaced while this run held it, so another run "
                "may write this folder: stopped before the next write"
            )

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
            _held.pop(self.folder, None)
            with contextlib.suppress(OSError):  # a record that went missing: nothing to clear
                fd = os.open(self.path, os.O_WRONLY | os.O_NOFOLLOW | os.O_CLOEXEC)
                os.ftruncate(fd, 0)
                os.close(fd)
            fcntl.flock(self._fd, fcntl.LOCK_UN)
            os.close(self._fd)
            self._fd = None
