"""Graceful stops: SIGINT and SIGTERM ask training to stop at the next batch boundary.

While :class:`GracefulStop` is active, the first SIGINT or SIGTERM only records the
request; training finishes the batch in flight, writes a checkpoint and returns. A
second signal raises ``KeyboardInterrupt`` at once. A background process (``cmd &``)
inherits SIGINT ignored: the handler here replaces that, as does :func:`restore_default_sigint`.

Example:
    >>> import os, signal
    >>> before = signal.getsignal(signal.SIGTERM)
    >>> with GracefulStop(announce=False) as stop:
    ...     os.kill(os.getpid(), signal.SIGTERM)
    ...     stop.requested, stop.name
    (True, 'SIGTERM')
    >>> signal.getsignal(signal.SIGTERM) == before
    True
"""

from __future__ import annotations

import contextlib
import signal
import sys
import threading
from collections.abc import Callable, Iterator, Mapping
from typing import Any

__all__ = ["GracefulStop", "restore_default_sigint", "exit_code", "signal_handlers"]

_SIGNALS = (signal.SIGINT, signal.SIGTERM)


def exit_code(signum: int | None) -> int:
    """The shell's exit status for a process stopped by ``signum`` (130 for SIGINT, 143 for SIGTERM)."""
    return 128 + int(signum if signum is not None else signal.SIGINT)


def restore_default_sigint() -> None:
    """Make Ctrl-C raise ``KeyboardInterrupt`` even when the parent ignored SIGINT (``cmd &``)."""
    if threading.current_thread() is threading.main_thread() and signal.getsignal(signal.SIGINT) == signal.SIG_IGN:
        signal.signal(signal.SIGINT, signal.default_int_handler)


@contextlib.contextmanager
def signal_handlers(handlers: Mapping[int, Callable[..., Any] | None]) -> Iterator[None]:
    """Set these signal handlers for the block (``None``: restore the current one after it),
    then restore them; outside the main thread, where none can be set, it does nothing.

    A handler installed from C (``signal.getsignal`` gives ``None``) cannot be put back from
    Python: whatever is set when the block ends stays.

    Example:
        >>> with signal_handlers({signal.SIGUSR1: signal.SIG_IGN}):
        ...     signal.getsignal(signal.SIGUSR1) == signal.SIG_IGN
        True
        >>> signal.getsignal(signal.SIGUSR1) == signal.SIG_IGN
        False
    """
    old = {signum: signal.getsignal(signum) for signum in handlers}
    try:
        for signum, handler in handlers.items():
            with contextlib.suppress(ValueError):  # only the main thread may set handlers
                if handler is not None:
                    signal.signal(signum, handler)
        yield
    finally:
        for signum, previous in old.items():
            with contextlib.suppress(ValueError, TypeError):  # TypeError: not set from Python
                signal.signal(signum, previous)


class GracefulStop:
    """Turn SIGINT/SIGTERM into a stop request (:attr:`requested`, :attr:`signum`); a second aborts.

    Inactive outside the main thread. ``announce`` prints one line to stderr on a request.
    """

    def __init__(self, announce: bool = True) -> None:
        self.announce = announce
        self.requested = False
        self.signum: int | None = None
        self._handlers = contextlib.ExitStack()

    @property
    def name(self) -> str | None:
        """``"SIGINT"`` or ``"SIGTERM"`` once requested."""
        return None if self.signum is None else signal.Signals(self.signum).name

    def _handle(self, signum: int, frame: Any) -> None:
        if self.requested:
            raise KeyboardInterrupt(f"second {signal.Signals(signum).name}: aborted at once")
        self.requested, self.signum = True, signum
        if self.announce:
            print(
                f"td3-rl: {self.name} received: stopping after the batch in flight and writing a checkpoint "
                "(send it again to abort at once, keeping the last checkpoint)",
                file=sys.stderr,
                flush=True,
            )

    def __enter__(self) -> GracefulStop:
        self._handlers.enter_context(signal_handlers(dict.fromkeys(_SIGNALS, self._handle)))
        return self

    def __exit__(self, *exc: Any) -> None:
        self._handlers.close()
        for sig in _SIGNALS:
            # Still this handler: the one before was installed from C and cannot be put back.
            if signal.getsignal(sig) == self._handle:
                signal.signal(sig, signal.SIG_DFL)
