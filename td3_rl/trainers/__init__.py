"""Training: the delayed-update hook, the run's config, ``train``/``build_trainer``,
checkpoints, evaluation, and the trained policy (``load_policy``, ``export_policy``)."""

from td3_rl._lazy import lazy_exports

_EXPORTS = {
    "DelayedUpdateHook": ".hook",
    "NonFiniteLossError": ".hook",
    "TD3Config": ".config",
    "train": ".training",
    "build_trainer": ".training",
    "load_policy": ".policy",
    "Policy": ".policy",
    "export_policy": ".export",
    "evaluate_policy": ".evaluate",
}
__all__ = list(_EXPORTS)
__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)
