"""td3_rl: TD3 (Twin Delayed DDPG) as reusable TorchRL components.

Pieces are imported lazily so that ``import td3_rl`` stays cheap and a worker
process that only needs an env does not pay for the rest.
"""

from __future__ import annotations

import importlib
from typing import Any

__version__ = "0.1.0"

_EXPORTS = {
    "TD3Loss": "td3_rl.loss",
    "make_actor": "td3_rl.networks",
    "make_critic": "td3_rl.networks",
    "make_critic_ensemble": "td3_rl.networks",
    "AdditiveGaussianExploration": "td3_rl.exploration",
    "soft_update_": "td3_rl.target",
    "hard_update_": "td3_rl.target",
    "TargetUpdater": "td3_rl.target",
    "LeanAdam": "td3_rl.optim",
    "make_optimizers": "td3_rl.optim",
    "UniformBatchReader": "td3_rl.fast_sample",
    "tune_malloc": "td3_rl.allocator",
    "set_flush_denormal": "td3_rl.denormal",
    "DelayedUpdateHook": "td3_rl.hooks",
    "TD3Config": "td3_rl.config",
    "train": "td3_rl.training",
    "build_trainer": "td3_rl.training",
    "make_env": "td3_rl.envs",
    "TASKS": "td3_rl.envs",
}

__all__ = [*_EXPORTS, "__version__"]


def __getattr__(name: str) -> Any:
    if name in _EXPORTS:
        return getattr(importlib.import_module(_EXPORTS[name]), name)
    raise AttributeError(f"module 'td3_rl' has no attribute {name!r}")
