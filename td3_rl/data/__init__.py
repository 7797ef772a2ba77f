"""Replay buffers built on TorchRL's TensorDict storages."""

from td3_rl._lazy import lazy_exports

_EXPORTS = {"make_replay_buffer": ".replay", "prioritized_available": ".replay"}
__all__ = list(_EXPORTS)
__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)
