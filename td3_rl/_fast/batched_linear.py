"""The critic ensemble's linear layers: one wide GEMM on a shared input, batched GEMMs after it.

Speed code behind :func:`td3_rl.modules.networks.ensemble_mlp`: a stack of ``N``
layers is evaluated as one product, and its autograd Function makes the weight
gradient in the weights' own ``[N, out, in]`` layout (no strided copy when it is
accumulated).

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
    """One linear layer of ``N`` stacked networks: ``[B, in]`` (shared) or ``[N, B, in]`` -> ``[N, B, out]``.

    Args:
        h: the layer input, shared by all members (2-D) or one per member (3-D).
        w: ``[N, out, in]`` (``nn.Linear`` layout, stacked).
        b: ``[N, out]`` or None.

    On a shared input this is one wide GEMM over the members' concatenated weights;
    otherwise a batched GEMM.
    """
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
    """``h @ wᵀ + b`` over a stack of layers, with the weight gradient made in ``w``'s own layout.

    Autograd's bmm backward yields ``∂L/∂wᵀ = hᵀ g`` and transposes it, which costs a
    strided copy of every weight gradient when it is accumulated; ``gᵀ h`` gives
    the ``[N, out, in]`` gradient directly.

    The ``forward(ctx, ...)`` form on purpose: with a separate ``setup_context``,
    ``Function.apply`` binds the arguments through ``inspect.signature`` on every
    call, a large part of a small layer's forward + backward
    (``benchmarks/bench_batched_linear.py`` measures it). That form is kept in
    :class:`BatchedLinearVmap` for calls under ``torch.vmap``, which needs it.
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
