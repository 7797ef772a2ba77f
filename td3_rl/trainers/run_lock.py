"""One writer per run folder: an exclusive ``fcntl.flock`` on ``<run_dir>/.lock``.

Training, resuming, evaluations that write into the folder and sweeps hold the
lock while they write; a second writer is refused at once with one line naming
the holder's PID. The kernel releases a flock when its holder dies (even by
``kill -9``), so a lock left by a killed process is simply taken over: there is
no stale-lock file to delete by hand.

The holder writes its PID into the lock file while it holds it and empties the
file before letting go, so a folder at rest is byte-identical before and after a
run that was refused or that released its lock.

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
from pathlib import Path
from typing import Any

try:
    import fcntl
except ImportError:  # pragma: no cover (Windows: no locking)
    fcntl = None

__all__ = ["LOCK_FILE", "RunLock", "RunLockedError", "lock_holder"]

LOCK_FILE = ".lock"


class RunLockedError(RuntimeError):
    """Another process (or another object of this one) holds the run folder's lock."""


def lock_holder(folder: str | Path) -> int | None:
    """The PID written in ``folder``'s lock file (``None``: none written or unreadable)."""
    try:
        text = (Path(folder) / LOCK_FILE).read_text().strip()
        return int(text) if text else None
    except (OSError, ValueError):
        return None


class RunLock:
    """An exclusive, non-blocking lock of one folder (a context manager).

    Args:
        folder: the folder to lock; it must exist when :meth:`acquire` is called.
        what: how the refusal names the folder ("run folder", "sweep folder").
    """

    def __init__(self, folder: str | Path, what: str = "run folder") -> None:
        self.folder = Path(folder)
        self.what = what
        self._file: Any = None

    @property
    def path(self) -> Path:
        """``<folder>/.lock``."""
        return self.folder / LOCK_FILE

    @property
    def held(self) -> bool:
        """Whether this object holds the lock."""
        return self._file is not None

    def acquire(self) -> RunLock:
        """Take the lock, or raise :class:`RunLockedError` naming its holder.

        Raises:
            RunLockedError: another open lock of the folder exists.
            OSError: the folder cannot hold the lock file (missing, read-only).
        """
        if self.held or fcntl is None:
            return self
        # "a+": opening must not truncate the holder's PID before we know we own it.
        f = open(self.path, "a+")
        try:
            fcntl.flock(f.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            f.close()
            pid = lock_holder(self.folder)
            who = "this process" if pid == os.getpid() else (f"process {pid}" if pid else "another process")
            raise RunLockedError(
                f"{self.what} {self.folder} is in use by {who} (it holds {self.path}); "
                "wait for it to finish or stop it (Ctrl-C saves a checkpoint), then run again"
            ) from None
        except BaseException:
            f.close()
            raise
        f.seek(0)
        f.truncate()
        f.write(f"{os.getpid()}\n")
        f.flush()
        self._file = f
        return self

    def release(self) -> None:
        """Empty the lock file and let go (a no-op when not held)."""
        f, self._file = self._file, None
        if f is None:
            return
        with contextlib.suppress(OSError):
            f.seek(0)
            f.truncate()
            f.flush()
        with contextlib.suppress(OSError):
            fcntl.flock(f.fileno(), fcntl.LOCK_UN)
        f.close()

    def __enter__(self) -> RunLock:
        return self.acquire()

    def __exit__(self, *exc: Any) -> None:
        self.release()

    def __del__(self) -> None:  # a trainer dropped without train(): let go
        with contextlib.suppress(Exception):
            self.release()
