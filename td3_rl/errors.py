"""The base class of every error td3_rl raises on purpose.

Each error also keeps the builtin base that says what kind of mistake it is
(``ValueError``, ``OSError``, ...); the ``td3-rl`` command turns every ``TD3RLError``
into a one-line message. ``TrainingInterrupted`` stays outside: a ``KeyboardInterrupt``,
so that ``except Exception`` never swallows it.

Example:
    >>> from td3_rl.run_folder.state import RunFolderError
    >>> issubclass(RunFolderError, TD3RLError), issubclass(RunFolderError, ValueError)
    (True, True)
"""

from __future__ import annotations

__all__ = ["TD3RLError"]


class TD3RLError(Exception):
    """An error td3_rl raises on purpose; its message says what to do."""
