"""Training: the delayed-update hook, the run's config, ``train``/``build_trainer``,
checkpoints and evaluation."""

from td3_rl._lazy import lazy_exports

_EXPORTS = {
    "DelayedUpdateHook": ".hook",
    "NonFiniteLossError": ".hook",
    "TD3Config": ".config",
    "train": ".training",
    "build_trainer": ".training",
    "load_policy": ".checkpoint",
    "evaluate_policy": ".evaluate",
}
__all__ = list(_EXPORTS)
__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)
