"""The algorithm: TD3's loss and the target-network updates."""

from td3_rl._lazy import lazy_exports

_EXPORTS = {"TD3Loss": ".td3", **dict.fromkeys(["soft_update_", "hard_update_", "TargetUpdater"], ".target_update")}
__all__ = list(_EXPORTS)
__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)
