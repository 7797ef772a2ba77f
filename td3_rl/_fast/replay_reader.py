"""Uniform replay batches read straight from a TorchRL storage.

For a plain uniform buffer in memory, ``TensorDictReplayBuffer.sample()`` comes down
to one ``torch.randint`` and a gather per stored tensor. :class:`UniformBatchReader`
does those itself, with ``RandomSampler``'s own draw, so it makes the same batch. Any
other buffer goes to ``buffer.sample()`` (checked at every call).

Example:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> from td3_rl.data.replay import make_replay_buffer
    >>> rb = make_replay_buffer(capacity=100, batch_size=4)
    >>> _ = rb.extend(TensorDict({"x": torch.arange(10.0), "next": {"y": torch.ones(10, 2)}}, [10]))
    >>> read = UniformBatchReader(rb)
    >>> read.is_direct()
    True
    >>> _ = torch.manual_seed(0); fast = read()
    >>> _ = torch.manual_seed(0); stock = rb.sample()
    >>> bool((fast == stock).all()), set(fast.keys(True, True)) == set(stock.keys(True, True))
    (True, True)
"""

from __future__ import annotations

from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import LazyTensorStorage, ReplayBuffer, TensorDictReplayBuffer
from torchrl.data.replay_buffers import RandomSampler
from torchrl.data.replay_buffers.storages import TensorStorage

__all__ = ["UniformBatchReader"]

# Exactly these types: a subclass may store or sample differently.
_BUFFERS = (ReplayBuffer, TensorDictReplayBuffer)
_STORAGES = (TensorStorage, LazyTensorStorage)


class UniformBatchReader:
    """``buffer.sample()`` for uniform in-memory buffers (:meth:`is_direct`), without the general machinery.

    ``batch_size`` defaults to the buffer's own.
    """

    def __init__(self, buffer: Any, batch_size: int | None = None) -> None:
        self.buffer = buffer
        self.batch_size = batch_size

    def is_direct(self) -> bool:
        """Whether the next call reads the storage directly (else ``buffer.sample()``)."""
        rb = self.buffer
        if type(rb) not in _BUFFERS or (getattr(rb, "_delayed_init", False) and not rb.initialized):
            return False
        storage = rb._storage
        return (
            type(storage) in _STORAGES
            and type(rb._sampler) is RandomSampler
            and storage.initialized
            and storage.ndim == 1
            and type(storage._storage) is TensorDict
            and not storage._storage.is_memmap()
            and _plain_tensors(storage._storage)
            and (rb._transform is None or len(rb._transform) == 0)
            and not rb._prefetch
            and not getattr(rb, "_pin_memory", False)
            and not getattr(rb, "_service_shutdown", False)
            and getattr(rb, "_sample_unit", None) is None
            and not getattr(rb._writer, "tracks_generations", False)
            and (self.batch_size or rb._batch_size) is not None
        )

    def __call__(self) -> TensorDictBase:
        return self.sample()

    def sample(self) -> TensorDictBase:
        """One batch: the direct read when :meth:`is_direct`, else ``buffer.sample()``."""
        if not self.is_direct():
            return self.buffer.sample(self.batch_size)
        rb = self.buffer
        storage = rb._storage
        n = self.batch_size or rb._batch_size
        if len(storage) == 0:
            return rb.sample(n)  # the buffer's own "empty storage" error
        source = storage._storage
        # RandomSampler's draw, argument for argument: the same indices for the same RNG state.
        index = torch.randint(0, len(storage), (n,), generator=storage._rng, device=getattr(storage, "device", None))
        tree = _gather(source, index)
        if type(rb) is TensorDictReplayBuffer:  # a plain ReplayBuffer's sample() has no "index"
            tree["index"] = index
        return TensorDict(tree, batch_size=[n], device=source.device)


def _plain_tensors(td: TensorDictBase) -> bool:
    """Whether every leaf of ``td`` is a plain tensor (no non-tensor data, no subclasses)."""
    return all(type(v) is torch.Tensor or (type(v) is TensorDict and _plain_tensors(v)) for v in td.values())


def _gather(td: TensorDictBase, index: torch.Tensor) -> dict[str, Any]:
    """``td[index]`` as nested dicts of tensors (``td`` holds only plain tensors)."""
    # Walked at every call (a few microseconds): a buffer's load_state_dict may replace the tensors.
    return {
        key: _gather(value, index) if type(value) is TensorDict else value.index_select(0, index.to(value.device))
        for key, value in td.items()
    }
