"""One run per directory: :class:`RunDirectory` claims a run directory for the whole run.

Claiming creates the directory if needed, checks that it is writable and takes an exclusive ``fcntl.flock`` on its
``run.lock`` file. A second command on the same directory stops with ``run_dir <path> is in use by pid <n>``. The
kernel drops a flock with its process, so a lock left by a killed run is simply taken by the next one. Until the run
calls :meth:`RunDirectory.start`, nothing in the directory has changed: a command that fails before (a bad
checkpoint, say) removes the lock file and the directories it created itself.
"""

from __future__ import annotations

import errno
import fcntl
import os
from pathlib import Path

from tb3nav.platform.cli import UserError

__all__ = ["RunDirError", "RunDirectory", "LOCK_NAME"]

#: The lock file of a run directory (empty: who holds it is read from the kernel's lock table).
LOCK_NAME = "run.lock"


class RunDirError(UserError):
    """A run directory that cannot be used: not creatable, not writable, or in use by another run."""


def _create_dirs(path: Path) -> list[Path]:
    """``mkdir -p path``; returns the directories it created, deepest first."""
    missing = []
    current = path
    while not current.exists():
        missing.append(current)
        current = current.parent
    for directory in reversed(missing):
        try:
            directory.mkdir()
        except FileExistsError:  # another command created it in between
            pass
        except OSError as error:
            raise RunDirError(f"run_dir {path}: cannot create {directory} ({error.strerror}); give a writable "
                              "runs_root or run_dir") from None
    return missing


def _lock_holder(fd: int) -> str:
    """The pid holding the flock on ``fd``'s file, from ``/proc/locks`` (Linux); ``unknown`` elsewhere."""
    info = os.fstat(fd)
    inode = f"{os.major(info.st_dev):02x}:{os.minor(info.st_dev):02x}:{info.st_ino}"
    try:
        lines = Path("/proc/locks").read_text().splitlines()
    except OSError:
        return "unknown"
    for line in lines:
        parts = line.split()
        if "FLOCK" in parts and inode in parts:
            return parts[parts.index(inode) - 1]
    return "unknown"


class RunDirectory:
    """A claimed run directory (a context manager; the claim and the lock end with the ``with`` block)."""

    def __init__(self, path: str | os.PathLike):
        self.path = Path(path)
        self.lock_path = self.path / LOCK_NAME
        self._fd: int | None = None
        self._created: list[Path] = []
        self._created_lock = False
        self.started = False

    def __enter__(self) -> "RunDirectory":
        if self.path.exists() and not self.path.is_dir():
            raise RunDirError(f"run_dir {self.path}: is a file, not a directory; give another run_dir")
        self._created = _create_dirs(self.path)
        try:
            self._lock()
        except BaseException:
            self._undo()
            raise
        return self

    def _lock(self) -> None:
        if not os.access(self.path, os.W_OK | os.X_OK):
            raise RunDirError(f"run_dir {self.path}: not writable; make it writable (chmod u+w, chattr -i) or give "
                              "another run_dir")
        self._created_lock = not self.lock_path.exists()
        try:
            self._fd = os.open(self.lock_path, os.O_RDWR | os.O_CREAT, 0o644)
        except OSError as error:
            raise RunDirError(f"run_dir {self.path}: cannot create {LOCK_NAME} ({error.strerror}); make the "
                              "directory writable or give another run_dir") from None
        try:
            fcntl.flock(self._fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as error:
            if error.errno not in (errno.EWOULDBLOCK, errno.EAGAIN):
                raise
            holder = _lock_holder(self._fd)
            self._created_lock = False  # the other run's lock file
            raise RunDirError(f"run_dir {self.path} is in use by pid {holder}; wait for that run to end, or give "
                              "another run_dir") from None

    def start(self) -> None:
        """From here on the run writes into the directory, and a failure no longer undoes the claim."""
        self.started = True

    def _undo(self) -> None:
        if self._created_lock:
            self.lock_path.unlink(missing_ok=True)
        if self._fd is not None:
            os.close(self._fd)  # closing the last descriptor releases the flock
            self._fd = None
        for directory in self._created:  # deepest first; only what this command created, and only if empty
            try:
                directory.rmdir()
            except OSError:
                break

    def __exit__(self, *exc_info) -> None:
        if not self.started:
            self._undo()
        elif self._fd is not None:
            os.close(self._fd)
            self._fd = None
