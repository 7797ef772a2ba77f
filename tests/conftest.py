"""Shared test configuration.

Tests marked ``needs_per`` use prioritized replay, which needs torchrl's compiled
segment trees; they are skipped (not failed) on a torch they do not load against,
such as the small ``make test TORCH=torch==2.13.0 VENV=.venv-small`` install of the
README.
"""

from __future__ import annotations

import pytest


def pytest_configure(config: pytest.Config) -> None:
    config.addinivalue_line("markers", "needs_per: uses prioritized replay (torchrl's compiled extension)")


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    from td3_rl.data.replay import prioritized_available

    if prioritized_available():
        return
    skip = pytest.mark.skip(reason="torchrl's compiled segment trees do not load with this torch (README: Which torch)")
    for item in items:
        if "needs_per" in item.keywords:
            item.add_marker(skip)


@pytest.fixture(autouse=True)
def _seeded_rng():
    """Every test starts from the same global RNG state, whatever ran before it.

    Without this a test that draws from torch's global generator sees a state that
    depends on the test order and on which tests were selected, so it can pass alone
    and fail in the suite (or the other way round).
    """
    import random

    import numpy as np
    import torch

    random.seed(0)
    np.random.seed(0)
    torch.manual_seed(0)
