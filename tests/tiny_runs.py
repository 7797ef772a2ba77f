"""Tiny Pendulum-v1 training runs for the trainer and CLI tests.

Each test module describes its run once, as the fields it sets on top of
:data:`PENDULUM`, and builds its configs with the factory :func:`config_factory`
returns::

    BASE = tiny_pendulum(total_steps=400, hidden_sizes=(16, 16))
    _cfg = config_factory(BASE)
    _restore_threads = restore_threads_fixture()

A config's ``threads`` sets torch's thread count for the whole process, so a module
that trains takes a fixture from :func:`restore_threads_fixture`, which puts the
count back afterwards.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest
import torch

from td3_rl.trainers.config import TD3Config

__all__ = ["PENDULUM", "config_factory", "restore_threads_fixture", "tiny_pendulum"]

# 100 random steps, then batches of 50 updates (Pendulum episodes are 200 steps).
# One thread: with tiny networks it is the fastest and spins least on a busy machine.
PENDULUM: dict[str, Any] = {
    "task": "Pendulum-v1",
    "init_random_steps": 100,
    "frames_per_batch": 50,
    "eval_episodes": 1,
    "progress": False,
    "threads": 1,
}


def tiny_pendulum(**fields: Any) -> dict[str, Any]:
    """:data:`PENDULUM` with ``fields`` added or replaced."""
    return {**PENDULUM, **fields}


def config_factory(base: dict[str, Any]) -> Callable[..., TD3Config]:
    """``cfg(run_dir, **changes)``: the config of ``base`` writing to ``run_dir``, with ``changes``."""

    def cfg(run_dir: str | Path, **changes: Any) -> TD3Config:
        return TD3Config(run_dir=str(run_dir), **{**base, **changes})

    return cfg


def restore_threads_fixture(scope: str = "function") -> Any:
    """An autouse fixture that puts torch's thread count back after each test (or module, by ``scope``).

    Assign it to a name in the test module (``_restore_threads = restore_threads_fixture()``)
    for pytest to find it there.
    """

    @pytest.fixture(scope=scope, autouse=True)
    def _restore_threads() -> Iterator[None]:
        threads = torch.get_num_threads()
        yield
        torch.set_num_threads(threads)

    return _restore_threads
