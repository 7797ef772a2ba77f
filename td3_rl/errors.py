"""The base class of every error td3_rl raises on purpose.

Each error also keeps the builtin base that says what kind of mistake it is
(a ``ValueError`` for a bad setting, an ``OSError`` for a failed write, ...), so
``except ValueError`` still catches a bad config while ``except TD3RLError``
catches everything td3_rl reports, which is how the ``td3-rl`` command turns
them into one-line messages.

:class:`~td3_rl.trainers.training.TrainingInterrupted` is the one exception outside
this tree: it is a ``KeyboardInterrupt`` (a stop the user asked for, not an error),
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
