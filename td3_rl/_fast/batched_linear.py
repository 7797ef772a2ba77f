"""The critic ensemble's linear layers: one wide GEMM on a shared input, batched GEMMs after it.

Its autograd Function makes the weight gradient in the weights' own ``[N, out, in]`` layout.

Example:
    >>> import torch
    >>> h, w, b = torch.randn(5, 3), torch.randn(2, 4, 3), torch.randn(2, 4)
    >>> out = ensemble_linear(h, w, b)
    >>> out.shape, torch.allclose(out[1], h @ w[1].t() + b[1])
    (torch.Size([2, 5, 4]), True)
"""

from __future__ import annotations

import torch

__all__ = ["BatchedLinear", "BatchedLinearVmap", "batched_linear", "ensemble_linear"]


def ensemble_linear(h: torch.Tensor, w: torch.Tensor, b: torch.Tensor | None) -> torch.Tensor:
    """One linear layer of ``N`` stacked networks (``w`` ``[N, out, in]``, ``b`` ``[N, out]`` or None):
    ``[B, in]`` (shared, one wide GEMM) or ``[N, B, in]`` (batched GEMM) -> ``[N, B, out]``."""
    n, out_f, in_f = w.shape
    if h.dim() == 2:
        wide = w.reshape(n * out_f, in_f).t()
        flat = torch.mm(h, wide) if b is None else torch.addmm(b.reshape(-1), h, wide)
        return flat.view(h.shape[0], n, out_f).transpose(0, 1)
    if torch.is_grad_enabled() and (h.requires_grad or w.requires_grad or (b is not None and b.requires_grad)):
        if torch._C._are_functorch_transforms_active():
            return BatchedLinearVmap.apply(h, w, b)
        return BatchedLinear.apply(h, w, b)
    return batched_linear(h, w, b)


def batched_linear(h: torch.Tensor, w: torch.Tensor, b: torch.Tensor | None) -> torch.Tensor:
    """``h @ wᵀ + b`` per member, ``[N, B, in]`` -> ``[N, B, out]``, with autograd's own backward."""
    if b is None:
        return torch.bmm(h, w.transpose(1, 2))
    return torch.baddbmm(b.unsqueeze(1), h, w.transpose(1, 2))


def _grads(ctx, g: torch.Tensor):
    h, w = ctx.saved_tensors
    need_h, need_w, need_b = ctx.needs_input_grad
    grad_h = torch.bmm(g, w) if need_h else None
    grad_w = torch.bmm(g.transpose(1, 2), h) if need_w else None
    grad_b = g.sum(1) if need_b else None
    return grad_h, grad_w, grad_b


class BatchedLinear(torch.autograd.Function):
    """``h @ wᵀ + b`` over a stack of layers; ``gᵀ h`` gives the weight gradient in ``w``'s layout.

    The ``forward(ctx, ...)`` form on purpose: with ``setup_context``, ``Function.apply``
    binds arguments through ``inspect.signature`` at every call (kept for ``vmap``).
    """

    @staticmethod
    def forward(ctx, h: torch.Tensor, w: torch.Tensor, b: torch.Tensor | None) -> torch.Tensor:
        ctx.save_for_backward(h, w)
        return batched_linear(h, w, b)

    backward = staticmethod(_grads)


class BatchedLinearVmap(torch.autograd.Function):
    """:class:`BatchedLinear` in the form ``torch.vmap`` accepts (``setup_context``)."""

    generate_vmap_rule = True

    @staticmethod
    def forward(h: torch.Tensor, w: torch.Tensor, b: torch.Tensor | None) -> torch.Tensor:
        return batched_linear(h, w, b)

    @staticmethod
    def setup_context(ctx, inputs, output) -> None:
        h, w, _ = inputs
        ctx.save_for_backward(h, w)

    backward = staticmethod(_grads)
