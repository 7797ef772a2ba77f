"""td3_rl: TD3 (Twin Delayed DDPG) as reusable TorchRL components.

The tiers, each a subpackage:

* :mod:`td3_rl.objectives` - the algorithm: :class:`TD3Loss`, soft/hard target updates;
* :mod:`td3_rl.modules` - actor, critic and critic-ensemble builders, exploration noise;
* :mod:`td3_rl.trainers` - :class:`DelayedUpdateHook`, :class:`TD3Config`, :func:`train`, :func:`load_policy`,
  checkpoints, evaluation (:func:`evaluate_policy`);
* :mod:`td3_rl.envs` - the task table and :func:`make_env`;
* :mod:`td3_rl.data` - replay buffers;
* :mod:`td3_rl.cli` - the ``td3-rl`` command, sweeps, tables and plots;
* ``td3_rl._fast`` - private pieces that exist only for speed.

Names are imported lazily, so ``import td3_rl`` stays cheap.
"""

from __future__ import annotations

import importlib
import warnings
from typing import Any

from td3_rl._lazy import lazy_exports

__version__ = "0.1.0"

_EXPORTS = {
    "TD3Loss": "td3_rl.objectives.td3",
    **dict.fromkeys(["soft_update_", "hard_update_", "TargetUpdater"], "td3_rl.objectives.target_update"),
    **dict.fromkeys(["make_actor", "make_critic", "make_critic_ensemble"], "td3_rl.modules.networks"),
    "AdditiveGaussianExploration": "td3_rl.modules.exploration",
    "DelayedUpdateHook": "td3_rl.trainers.hook",
    "TD3Config": "td3_rl.trainers.config",
    **dict.fromkeys(["train", "build_trainer"], "td3_rl.trainers.training"),
    **dict.fromkeys(["load_policy", "Policy"], "td3_rl.trainers.policy"),
    "export_policy": "td3_rl.trainers.export",
    "evaluate_policy": "td3_rl.trainers.evaluate",
    **dict.fromkeys(["make_env", "TASKS"], "td3_rl.envs.tasks"),
    "make_replay_buffer": "td3_rl.data.replay",
    "TD3RLError": "td3_rl.errors",
}

# Speed internals: importable from here too, with a warning, since they are private
# (td3_rl._fast) and may change without notice.
_INTERNALS = {
    **dict.fromkeys(["LeanAdam", "make_optimizers"], "td3_rl._fast.optim"),
    "UniformBatchReader": "td3_rl._fast.replay_reader",
    "set_flush_denormal": "td3_rl._fast.denormal",
}

__all__ = [*_EXPORTS, "__version__"]
_public_getattr, __dir__ = lazy_exports(__name__, _EXPORTS)


def __getattr__(name: str) -> Any:
    if name in _INTERNALS:
        warnings.warn(
            f"td3_rl.{name} is a private speed internal; import it from {_INTERNALS[name]} "
            "(it may change without notice)",
            DeprecationWarning,
            stacklevel=2,
        )
        return getattr(importlib.import_module(_INTERNALS[name]), name)
    return _public_getattr(name)
