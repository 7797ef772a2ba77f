"""Buffers that an update reuses from one call to the next, so that it allocates less.

A TD3 update on CPU makes the same hidden-layer activations and gradients every call
(``[B, 400]``, ``[N, B, 300]``, ...). Allocating them afresh each time means that glibc's
``malloc`` may give the freed MiB back to the OS at the end of an update and fault every
4 KiB page in again on the next (docs/benchmarks.md, "Page faults").
A :class:`Workspace` keeps one buffer per *slot* instead and the linear layers write
into it with ``out=``: the memory stays with the process and stays warm in cache.

Only intermediates go into a workspace: a network's output, the gradients that
become ``.grad`` and everything returned to a caller are fresh tensors. A buffer is
valid until the same slot is written again, i.e. until the next call that uses the
same workspace, so a workspace belongs to one call site and one thread.
:class:`~td3_rl.objectives.td3.TD3Loss` keeps one per network pass of its hand-written update.

Example:
    >>> import torch
    >>> ws = Workspace()
    >>> h, w, b = torch.randn(4, 3), torch.randn(5, 3), torch.randn(5)
    >>> y = ws.linear(0, h, w, b)
    >>> torch.allclose(y, torch.nn.functional.linear(h, w, b))
    True
    >>> ws.linear(0, h, w, b).data_ptr() == y.data_ptr()  # the same memory, overwritten
    True
"""

from __future__ import annotations

from collections.abc import Hashable

import torch
import torch.nn.functional as F

from td3_rl.modules.networks import ensemble_linear

__all__ = ["Workspace", "eager_only"]


def eager_only(workspace: Workspace | None) -> Workspace | None:
    """``workspace``, or None while ``torch.compile`` traces: ``out=`` into buffers that
    Python holds has no place in a traced graph (the fresh-tensor path is traced instead)."""
    return None if workspace is None or torch.compiler.is_compiling() else workspace


class Workspace:
    """One reusable buffer per slot; a slot's buffer is replaced when its shape, dtype or device changes."""

    def __init__(self) -> None:
        self._buffers: dict[Hashable, torch.Tensor] = {}

    def buffer(self, slot: Hashable, shape: tuple[int, ...], like: torch.Tensor) -> torch.Tensor:
        """The slot's buffer of ``shape`` with ``like``'s dtype and device (contents undefined)."""
        buf = self._buffers.get(slot)
        if buf is None or buf.shape != shape or buf.dtype != like.dtype or buf.device != like.device:
            buf = torch.empty(shape, dtype=like.dtype, device=like.device)
            self._buffers[slot] = buf
        return buf

    def clear(self) -> None:
        """Drop every buffer (they are made again on the next use)."""
        self._buffers.clear()

    def nbytes(self) -> int:
        """Memory held, in bytes."""
        return sum(b.numel() * b.element_size() for b in self._buffers.values())

    def linear(
        self, slot: Hashable, h: torch.Tensor, w: torch.Tensor, b: torch.Tensor | None, ensemble: bool = False
    ) -> torch.Tensor:
        """``F.linear`` (or, with ``ensemble``, :func:`~td3_rl.modules.networks.ensemble_linear`) into the slot's buffer.

        No autograd: call it on tensors that need no graph. Inputs of other ranks than
        a ``[B, in]`` batch (or ``[N, B, in]`` for an ensemble) get a fresh result.
        """
        if not ensemble:
            if h.dim() != 2:
                return F.linear(h, w, b)
            out = self.buffer(slot, (h.shape[0], w.shape[0]), h)
            return torch.mm(h, w.t(), out=out) if b is None else torch.addmm(b, h, w.t(), out=out)
        n, out_f, _ = w.shape
        if h.dim() == 2:  # shared input: ensemble_linear's one wide GEMM, [B, N * out]
            shape = (h.shape[0], n * out_f)
        elif h.dim() == 3:
            shape = (n, h.shape[1], out_f)
        else:
            raise ValueError(f"an ensemble layer's input must be [B, in] or [N, B, in], got {tuple(h.shape)}")
        return ensemble_linear(h, w, b, out=self.buffer(slot, shape, h))

    def matmul(self, slot: Hashable, a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
        """``a @ b`` into the slot's buffer for 2-D (``mm``) or 3-D (``bmm``) operands; fresh otherwise."""
        if a.dim() == 2 and b.dim() == 2:
            return torch.mm(a, b, out=self.buffer(slot, (a.shape[0], b.shape[1]), a))
        if a.dim() == 3 and b.dim() == 3:
            return torch.bmm(a, b, out=self.buffer(slot, (a.shape[0], a.shape[1], b.shape[2]), a))
        return a @ b
