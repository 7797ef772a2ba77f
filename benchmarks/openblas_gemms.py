"""A probe for ``bench_update.py --openblas``: td3_rl's update with its GEMMs through numpy's OpenBLAS.

``bench_cpu.py`` times each GEMM of an update alone with MKL (torch's), oneDNN and
OpenBLAS (numpy's). This module answers the next question: what the update gains
when its GEMMs really run on OpenBLAS. :func:`patches` lists the ``(module,
attribute, replacement)`` triples that route the hand-written update's linear
layers and their gradients (``td3_rl._fast.manual_grad``, ``td3_rl._fast.fused_mlp``)
through ``np.matmul`` into torch-owned outputs; everything else stays on torch.
Results equal torch's up to float rounding. OpenBLAS's thread count is set with
``threadpoolctl`` (the ``bench`` extra). Example::

    .venv/bin/python benchmarks/bench_update.py --openblas --threads 1
"""

from __future__ import annotations

import types
from typing import Any

import numpy as np
import torch

__all__ = ["patches", "limit_openblas"]


def _np(t: torch.Tensor) -> np.ndarray:
    return t.detach().numpy()


def linear(h: torch.Tensor, w: torch.Tensor, b: torch.Tensor | None = None) -> torch.Tensor:
    """``F.linear`` on OpenBLAS."""
    out = torch.empty(h.shape[0], w.shape[0])
    np.matmul(_np(h), _np(w).T, out=out.numpy())
    return out if b is None else out.add_(b.detach())


def ensemble_linear(h: torch.Tensor, w: torch.Tensor, b: torch.Tensor | None) -> torch.Tensor:
    """``batched_linear.ensemble_linear`` on OpenBLAS (same layouts)."""
    n, out_f, in_f = w.shape
    if h.dim() == 2:
        flat = torch.empty(h.shape[0], n * out_f)
        np.matmul(_np(h), _np(w).reshape(n * out_f, in_f).T, out=flat.numpy())
        if b is not None:
            flat.add_(b.detach().reshape(-1))
        return flat.view(h.shape[0], n, out_f).transpose(0, 1)
    out = torch.empty(n, h.shape[1], out_f)
    np.matmul(_np(h), _np(w).transpose(0, 2, 1), out=out.numpy())
    return out if b is None else out.add_(b.detach().unsqueeze(1))


def param_grads(g: torch.Tensor, h: torch.Tensor, has_bias: bool, ensemble: bool):
    """``manual_grad._linear_param_grads`` on OpenBLAS."""
    if not ensemble:
        gw = torch.empty(g.shape[1], h.shape[1])
        np.matmul(_np(g).T, _np(h), out=gw.numpy())
        return gw, (g.sum(0) if has_bias else None)
    gw = torch.empty(g.shape[0], g.shape[2], h.shape[-1])
    np.matmul(_np(g).transpose(0, 2, 1), _np(h), out=gw.numpy())
    return gw, (g.sum(1) if has_bias else None)


def input_grad(g: torch.Tensor, w: torch.Tensor, h: torch.Tensor, ensemble: bool) -> torch.Tensor:
    """``manual_grad._linear_input_grad`` on OpenBLAS."""
    if not ensemble:
        out = torch.empty(g.shape[0], w.shape[1])
        np.matmul(_np(g), _np(w), out=out.numpy())
        return out
    gh = torch.empty(g.shape[0], g.shape[1], w.shape[2])
    np.matmul(_np(g), _np(w), out=gh.numpy())
    return gh.sum(0) if h.dim() == 2 else gh


def patches() -> list[tuple[Any, str, Any]]:
    """The replacements, as ``bench_update._patched_during`` takes them."""
    import td3_rl._fast.fused_mlp as fused_mlp
    import td3_rl._fast.manual_grad as manual_grad

    functional = types.SimpleNamespace(linear=linear)  # what the two modules call as F.linear
    return [
        (manual_grad, "F", functional),
        (fused_mlp, "F", functional),
        (manual_grad, "ensemble_linear", ensemble_linear),
        (fused_mlp, "ensemble_linear", ensemble_linear),
        (manual_grad, "_linear_param_grads", param_grads),
        (manual_grad, "_linear_input_grad", input_grad),
    ]


def limit_openblas(threads: int) -> None:
    """Set OpenBLAS's thread count (numpy's own default is every core)."""
    try:
        from threadpoolctl import threadpool_limits
    except ImportError as e:
        raise SystemExit("the OpenBLAS rows need threadpoolctl: pip install -e '.[bench]'") from e
    threadpool_limits(threads, user_api="blas")
