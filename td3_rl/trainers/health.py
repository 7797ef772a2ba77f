"""Divergence checks: non-finite or exploding numbers are caught before a checkpoint holds them.

:func:`find_divergence` checks what a diverging run spoils: the loss module's tensors must
be finite and at most :data:`PARAMETER_LIMIT` in magnitude, the optimizers' states finite
(an Adam second moment at ``inf`` stops learning while the losses stay finite).

Example:
    >>> import torch
    >>> net = torch.nn.Linear(2, 1)
    >>> opt = torch.optim.Adam(net.parameters())
    >>> find_divergence(net, [opt]) is None
    True
    >>> with torch.no_grad():
    ...     net.weight[0, 1] = 1e9
    >>> find_divergence(net, [opt])
    'weight holds a value of magnitude 1e+09 (limit 1e+06)'
    >>> net.weight.grad = torch.ones_like(net.weight); net.bias.grad = torch.ones_like(net.bias)
    >>> opt.step(); opt.state[net.bias]["exp_avg_sq"].fill_(float("inf"))
    tensor([inf])
    >>> find_divergence(torch.nn.Identity(), [opt])
    "optimizer 0's exp_avg_sq of parameter 1 holds inf"
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import torch

from td3_rl.errors import TD3RLError

__all__ = ["PARAMETER_LIMIT", "DivergenceError", "find_divergence"]

# No sane TD3 weight comes near this: initial weights are O(1), and even the last
# layer of a critic whose Q-values reach 1e5 stays orders of magnitude below it.
PARAMETER_LIMIT = 1e6


class DivergenceError(TD3RLError, FloatingPointError):
    """Training diverged (a NaN/inf or exploding value); nothing of it was checkpointed."""


def _max_abs(tensors: list[torch.Tensor]) -> list[float]:
    """Largest magnitude of each tensor (NaN where it holds a NaN), with one host sync
    (``aminmax``: one pass, NaN propagating)."""
    tensors = [t.detach() for t in tensors if t.numel()]
    if not tensors:
        return []
    pairs = [torch.aminmax(t) for t in tensors]
    low = torch.stack([lo.float() for lo, _ in pairs])
    high = torch.stack([hi.float() for _, hi in pairs])
    return torch.maximum(low.abs(), high.abs()).cpu().tolist()


def _describe(value: float) -> str:
    return "nan" if value != value else ("inf" if value == float("inf") else f"a value of magnitude {value:.3g}")


def find_divergence(
    module: torch.nn.Module, optimizers: Sequence[Any] = (), *, limit: float = PARAMETER_LIMIT
) -> str | None:
    """``None`` when ``module``'s floating-point ``state_dict`` entries are finite and at most
    ``limit`` in magnitude and the optimizers' state tensors are finite; else one line naming
    the first offending tensor."""
    named = [
        (k, v)
        for k, v in module.state_dict(keep_vars=True).items()
        if torch.is_tensor(v) and v.is_floating_point() and v.numel()
    ]
    values = _max_abs([v for _, v in named])
    for (name, _), value in zip(named, values):
        if not value <= limit:  # also true for NaN
            return f"{name} holds {_describe(value)} (limit {limit:.0e})"
    for i, opt in enumerate(optimizers):
        state = [
            (j, key, t)
            for group in opt.param_groups
            for j, p in enumerate(group["params"])
            for key, t in opt.state.get(p, {}).items()
            if torch.is_tensor(t) and t.is_floating_point() and t.dim() > 0 and t.numel()
        ]
        for (j, key, _), value in zip(state, _max_abs([t for _, _, t in state])):
            if value != value or value == float("inf"):
                return f"optimizer {i}'s {key} of parameter {j} holds {_describe(value)}"
    return None
