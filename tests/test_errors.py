"""Every error td3_rl raises on purpose derives from ``TD3RLError`` and keeps its builtin base."""

from __future__ import annotations

import importlib
import inspect
import pkgutil

import td3_rl
from td3_rl import TD3RLError
from td3_rl.trainers.training import TrainingInterrupted

# Modules that import an optional package at import time.
_OPTIONAL = ("td3_rl.cli.__main__",)


def _project_exceptions() -> list[type[BaseException]]:
    found = []
    for info in pkgutil.walk_packages(td3_rl.__path__, "td3_rl."):
        if info.name in _OPTIONAL:
            continue
        module = importlib.import_module(info.name)
        for _, obj in inspect.getmembers(module, inspect.isclass):
            if issubclass(obj, BaseException) and obj.__module__ == info.name and not obj.__name__.startswith("_"):
                found.append(obj)
    return found


def test_every_public_exception_derives_from_the_base():
    classes = [c for c in _project_exceptions() if not issubclass(c, Warning)]
    assert len(classes) >= 12
    outside = [c.__name__ for c in classes if not issubclass(c, TD3RLError)]
    assert outside == ["TrainingInterrupted"]  # a KeyboardInterrupt: `except Exception` must not catch it
    assert not issubclass(TrainingInterrupted, Exception)


def test_builtin_bases_still_catch_them():
    from td3_rl.run_folder.state import RunFolderError
    from td3_rl.trainers.checkpoint import CheckpointWriteError
    from td3_rl.trainers.training import RunSetupError

    assert issubclass(RunSetupError, ValueError) and issubclass(RunFolderError, ValueError)
    assert issubclass(CheckpointWriteError, OSError)
