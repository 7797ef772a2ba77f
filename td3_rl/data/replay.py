"""Replay-buffer factory: flat transitions in a TorchRL ``TensorDictReplayBuffer``.

Storage in memory or memory-mapped under the run folder; sampling uniform or
prioritized by the critics' TD error (``"td_error"``). Samplers draw from torch's
global generator, so ``torch.manual_seed`` makes the sampled indices reproducible.

Example:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> from td3_rl.data.replay import make_replay_buffer
    >>> rb = make_replay_buffer(capacity=100, batch_size=4)
    >>> _ = rb.extend(TensorDict({"x": torch.arange(10.0)}, [10]))
    >>> _ = torch.manual_seed(0); a = rb.sample()["x"]
    >>> _ = torch.manual_seed(0); b = rb.sample()["x"]
    >>> bool(torch.equal(a, b)), len(rb)
    (True, 10)
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import torch
from torchrl.data import LazyMemmapStorage, LazyTensorStorage, TensorDictReplayBuffer
from torchrl.data.replay_buffers import PrioritizedSampler, RandomSampler

__all__ = ["make_replay_buffer", "prioritized_available", "TorchSeededPrioritizedSampler", "PRIORITY_KEY", "DEFAULTS"]

PRIORITY_KEY = "td_error"


def prioritized_available() -> bool:
    """Whether torchrl's compiled segment trees (needed by PrioritizedSampler) load."""
    try:
        from torchrl._torchrl import MinSegmentTreeFp32, SumSegmentTreeFp32  # noqa: F401
    except ImportError:
        return False
    return True


class TorchSeededPrioritizedSampler(PrioritizedSampler):
    """A ``PrioritizedSampler`` whose CPU draws come from torch's global generator, not numpy's.

    Resolved at every draw: ``ReplayBuffer.set_rng`` would not survive the buffer's
    ``load_state_dict``. An explicit generator still wins.
    """

    _explicit_rng: torch.Generator | None = None

    @property
    def _rng(self) -> torch.Generator | None:  # type: ignore[override]
        if self._explicit_rng is not None:
            return self._explicit_rng
        # CUDA trees draw with torch.rand on their device: already torch-seeded.
        return torch.default_generator if self.device.type == "cpu" else None

    @_rng.setter
    def _rng(self, value: torch.Generator | None) -> None:
        self._explicit_rng = value


# The config fields a config-like first argument of make_replay_buffer is read from.
_CONFIG_FIELDS = {
    "capacity": "buffer_size",
    "batch_size": "batch_size",
    "storage": "buffer_storage",
    "prioritized": "prioritized",
    "alpha": "priority_alpha",
    "beta": "priority_beta",
    "device": "device",
}
# Without a config: TD3Config's defaults (tests/data/test_replay.py keeps the two equal).
DEFAULTS = {
    "capacity": 1_000_000,
    "batch_size": 100,
    "storage": "memory",
    "prioritized": False,
    "alpha": 0.6,
    "beta": 0.4,
    "device": "cpu",
}


def make_replay_buffer(
    config: Any = None,
    *,
    capacity: int | None = None,
    batch_size: int | None = None,
    storage: str | None = None,
    prioritized: bool | None = None,
    alpha: float | None = None,
    beta: float | None = None,
    scratch_dir: str | Path | None = None,
    device: str | torch.device | None = None,
) -> TensorDictReplayBuffer:
    """A replay buffer for flat ``[N]`` transitions; ``sample()`` adds ``"index"`` (and ``"priority_weight"``).

    Every keyword overrides the matching field of ``config`` (a ``TD3Config`` or any object
    with its replay fields); without one, :data:`DEFAULTS` apply.

    Args:
        capacity, batch_size: maximum number of transitions, transitions per ``sample()``.
        storage: ``"memory"`` (``LazyTensorStorage`` on ``device``) or ``"memmap"``
            (``LazyMemmapStorage`` in ``scratch_dir``, default ``<resolved_run_dir>/replay``).
        prioritized, alpha, beta: prioritized replay and its two exponents.

    Raises:
        ValueError: an out-of-range size or exponent, an unknown storage, memmap without a folder.
        RuntimeError: prioritized replay without torchrl's compiled extension.
    """
    given = dict(capacity=capacity, batch_size=batch_size, storage=storage, device=device)
    given.update(prioritized=prioritized, alpha=alpha, beta=beta)
    base = DEFAULTS if config is None else {name: getattr(config, f) for name, f in _CONFIG_FIELDS.items()}
    values = {name: base[name] if value is None else value for name, value in given.items()}
    capacity, batch_size = int(values["capacity"]), int(values["batch_size"])
    if capacity < 1:
        raise ValueError(f"replay capacity must be >= 1, got {capacity}")
    if not 1 <= batch_size <= capacity:
        raise ValueError(f"batch_size must lie in [1, capacity={capacity}], got {batch_size}")
    if scratch_dir is None and values["storage"] == "memmap" and config is not None:
        scratch_dir = Path(config.resolved_run_dir) / "replay"
    store = _storage(values["storage"], capacity, values["device"], scratch_dir)
    if values["prioritized"]:
        if not prioritized_available():
            raise RuntimeError(
                "prioritized replay needs torchrl's compiled extension (segment trees), which "
                f"does not load against torch {torch.__version__}; install the torch build "
                "torchrl was compiled for (see the Makefile: torch==2.14.1) or set prioritized=False"
            )
        for name in ("alpha", "beta"):
            if not 0 <= float(values[name]) < math.inf:  # NaN fails too: it would make every weight 1
                raise ValueError(f"prioritized replay's {name} must be a finite number >= 0, got {values[name]}")
        sampler = TorchSeededPrioritizedSampler(capacity, alpha=float(values["alpha"]), beta=float(values["beta"]))
    else:
        sampler = RandomSampler()
    return TensorDictReplayBuffer(storage=store, sampler=sampler, batch_size=batch_size, priority_key=PRIORITY_KEY)


def _storage(kind: str, capacity: int, device: Any, scratch_dir: str | Path | None) -> Any:
    """A ``LazyTensorStorage`` on ``device`` (``"memory"``) or a ``LazyMemmapStorage`` in ``scratch_dir``."""
    if kind == "memory":
        return LazyTensorStorage(capacity, device=device)
    if kind != "memmap":
        raise ValueError(f"storage must be 'memory' or 'memmap', got {kind!r}")
    if scratch_dir is None:
        raise ValueError("memmap storage needs a scratch_dir (the folder of its files)")
    folder = Path(scratch_dir)
    folder.mkdir(parents=True, exist_ok=True)
    # existsok: a resumed run reopens the same scratch folder.
    return LazyMemmapStorage(capacity, scratch_dir=str(folder), existsok=True)
