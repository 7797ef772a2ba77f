"""Progress of a run whose output is not a terminal: one plain line at an interval.

Sent to a file (a batch job, ``nohup``, CI), the Trainer's tqdm bar cannot redraw itself;
:class:`ProgressLog` replaces it with one line every :data:`PROGRESS_LOG_EVERY` seconds,
plus the first and the last batch::

    step 12000/1000000 (1.2%), 151 steps/s, eval return 917.2 (step 10000), about 1h49m left

Example:
    >>> import io
    >>> is_terminal(io.StringIO())
    False
"""

from __future__ import annotations

import sys
import time
from typing import IO, Any

__all__ = ["PROGRESS_LOG_EVERY", "ProgressLog", "is_terminal", "format_duration"]

PROGRESS_LOG_EVERY = 60.0  # seconds between two lines


def is_terminal(stream: IO[str] | None) -> bool:
    """Whether ``stream`` is an interactive terminal (where a progress bar can redraw)."""
    isatty = getattr(stream, "isatty", None)
    try:
        return bool(isatty and isatty())
    except (ValueError, OSError):  # a closed or detached stream
        return False


def format_duration(seconds: float) -> str:
    """``3h05m``, ``4m10s`` or ``12s``.

    Example:
        >>> format_duration(11100), format_duration(250), format_duration(12.4)
        ('3h05m', '4m10s', '12s')
    """
    s = max(0, round(seconds))
    if s >= 3600:
        return f"{s // 3600}h{s % 3600 // 60:02d}m"
    if s >= 60:
        return f"{s // 60}m{s % 60:02d}s"
    return f"{s}s"


class ProgressLog:
    """``post_steps`` hook of a Trainer: a progress line every ``every`` seconds.

    ``run`` is the run's :class:`~td3_rl.trainers.run.TD3Run` (its last evaluation);
    ``stream`` defaults to ``sys.stderr``, where the bar would be; ``clock`` gives seconds.
    """

    def __init__(
        self, trainer: Any, run: Any, *, every: float = PROGRESS_LOG_EVERY, stream: IO[str] | None = None, clock=None
    ) -> None:
        self.trainer, self.run, self.every = trainer, run, float(every)
        self.stream = stream
        self.clock = clock or time.monotonic
        self._start: tuple[float, int] | None = None  # (time, step) of the first batch seen
        self._last_line = -float("inf")

    def __call__(self) -> None:
        now, step = self.clock(), int(self.trainer.collected_frames)
        total = int(self.trainer.total_frames)
        if self._start is None:
            self._start = (now, step)
        elif step < total and now - self._last_line < self.every:
            return
        self._last_line = now
        stream = self.stream or sys.stderr  # looked up per line: pytest and callers may swap sys.stderr
        stream.write(self.line(now, step, total) + "\n")
        stream.flush()

    def line(self, now: float, step: int, total: int) -> str:
        """The progress line at time ``now`` and env step ``step``."""
        text = f"step {step}/{total} ({100 * step / max(total, 1):.1f}%)"
        start_time, start_step = self._start or (now, step)
        rate = (step - start_step) / (now - start_time) if now > start_time else 0.0
        if rate > 0:
            text += f", {rate:.0f} steps/s"
        if self.run.last_eval is not None:
            text += f", eval return {self.run.last_eval['mean']:.1f} (step {self.run.last_eval_step})"
        if rate > 0 and step < total:
            text += f", about {format_duration((total - step) / rate)} left"
        return text
