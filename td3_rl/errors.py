"""The base class of every error td3_rl raises on purpose.

Each error also keeps the builtin base that says what kind of mistake it is
(``ValueError``, ``OSError``, ...); the ``td3-rl`` command turns every ``TD3RLError``
into a one-line message. ``TrainingInterrupted`` stays outside: a ``KeyboardInterrupt``,
so that ``except Exception`` never swallows it.

Example:
    >>> from td3_rl.run_folder.state import RunFolderError
    >>> issubclass(RunFolderError, TD3RLError), issubclass(RunFolderError, ValueError)
    (True, True)
    >>> first_line(RuntimeError("CUDA error\\nmore detail")), first_line(MemoryError())
    ('CUDA error', 'MemoryError')
"""

from __future__ import annotations

__all__ = ["TD3RLError", "first_line"]


class TD3RLError(Exception):
    """An error td3_rl raises on purpose; its message says what to do."""


def first_line(err: BaseException) -> str:
    """The first line of ``err``'s message, for a one-line report; its type's name if it has none."""
    lines = str(err).strip().splitlines()
    return lines[0] if lines else type(err).__name__
