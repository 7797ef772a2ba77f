"""One writer per folder: an exclusive lock on a file in it, taken with ``filelock``.

Whatever writes into a run or sweep folder holds ``<folder>/.lock``; a second writer
is refused with one line naming the holder's PID, or waits up to a timeout. The lock
is the operating system's (``flock``, ``LockFileEx``), which the kernel releases when
its holder dies, so there is no stale lock to delete by hand. The holder writes its PID
into the file and empties it before letting go. :meth:`RunLock.hand_over` passes the
lock to a child process; filelock's ``FileLock`` class would release the child's too.

Example:
    >>> import tempfile
    >>> folder = tempfile.mkdtemp()
    >>> with RunLock(folder) as lock:
    ...     try:
    ...         RunLock(folder).acquire()
    ...     except RunLockedError as err:
    ...         print("in use by this process" in str(err))
    True
    >>> lock.held
    False
"""

from __future__ import annotations

import contextlib
import os
import time
from pathlib import Path
from typing import Any

import filelock

from td3_rl.errors import TD3RLError

__all__ = ["LOCK_FILE", "RunLock", "RunLockedError", "lock_holder"]

LOCK_FILE = ".lock"
_POLL_S = 0.2  # between attempts while waiting for a lock


class RunLockedError(TD3RLError, RuntimeError):
    """Another process (or another object of this one) holds the folder's lock."""


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)  # no signal sent: only whether the process exists
    except ProcessLookupError:
        return False
    except (PermissionError, OverflowError, ValueError):
        return pid > 0  # another user's process; or a number no process has
    return True


def lock_holder(folder: str | Path, name: str = LOCK_FILE) -> int | None:
    """The PID of the live process written in ``folder``'s lock file (``None``: none, unreadable or dead)."""
    try:
        text = (Path(folder) / name).read_text().strip()
        pid = int(text) if text else None
    except (OSError, ValueError):
        return None
    return pid if pid is not None and _alive(pid) else None


class RunLock:
    """An exclusive lock of an existing ``folder`` (a context manager); ``what`` names it in the refusal."""

    def __init__(self, folder: str | Path, what: str = "run folder", name: str = LOCK_FILE) -> None:
        self.folder = Path(folder)
        self.what = what
        self.name = name
        self._fd: int | None = None

    @property
    def path(self) -> Path:
        """``<folder>/<name>``."""
        return self.folder / self.name

    @property
    def held(self) -> bool:
        """Whether this object holds the lock."""
        return self._fd is not None

    @property
    def fd(self) -> int | None:
        """The lock file's descriptor while held (what :meth:`hand_over` passes to a child)."""
        return self._fd

    def acquire(self, timeout_s: float = 0.0) -> RunLock:
        """Take the lock, waiting up to ``timeout_s``, or raise :class:`RunLockedError` naming its holder
        (``OSError`` when the folder cannot hold the lock file)."""
        if self.held:
            return self
        # No O_TRUNC: opening must not erase the holder's PID before we know we own it.
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        deadline = time.monotonic() + timeout_s
        try:
            while not filelock.lock_descriptor(fd, blocking=False):
                if time.monotonic() >= deadline:
                    raise self._refusal(timeout_s)
                time.sleep(_POLL_S)
            os.ftruncate(fd, 0)
            os.write(fd, f"{os.getpid()}\n".encode())
        except BaseException:
            os.close(fd)
            raise
        self._fd = fd
        return self

    def _refusal(self, timeout_s: float) -> RunLockedError:
        pid = lock_holder(self.folder, self.name)
        who = "this process" if pid == os.getpid() else (f"process {pid}" if pid else "another process")
        waited = f" after waiting {timeout_s:.0f} s" if timeout_s > 0 else ""
        return RunLockedError(
            f"{self.what} {self.folder} is in use by {who} (it holds {self.path}){waited}; "
            "wait for it to finish or stop it (Ctrl-C saves a checkpoint), then run again"
        )

    def release(self) -> None:
        """Empty the lock file and let go (a no-op when not held)."""
        self._let_go(unlock=True)

    def hand_over(self) -> None:
        """Let go of this process's copy only: a child started with :attr:`fd` keeps the lock (no PID written)."""
        self._let_go(unlock=False)

    def _let_go(self, unlock: bool) -> None:
        fd, self._fd = self._fd, None
        if fd is None:
            return
        with contextlib.suppress(OSError):
            os.ftruncate(fd, 0)
        if unlock:
            with contextlib.suppress(OSError):
                filelock.unlock_descriptor(fd)
        os.close(fd)

    def __enter__(self) -> RunLock:
        return self.acquire()

    def __exit__(self, *exc: Any) -> None:
        self.release()

    def __del__(self) -> None:  # dropped while held (a trainer never trained): let go
        with contextlib.suppress(Exception):
            self.release()
