"""The two Adam optimizers of TD3, built the way that measures fastest here.

Example:
    >>> import torch
    >>> from torchrl.data import Bounded
    >>> from td3_rl import TD3Loss, make_actor, make_critic
    >>> spec = Bounded(-1.0, 1.0, shape=(2,))
    >>> loss = TD3Loss(make_actor(spec, 3, hidden_sizes=(8,)), make_critic(spec, 3, hidden_sizes=(8,)),
    ...                action_spec=spec)
    >>> critic_opt, actor_opt = make_optimizers(loss, lr_critic=1e-3, lr_actor=1e-3)
    >>> len(critic_opt.param_groups[0]["params"]), len(actor_opt.param_groups[0]["params"])
    (4, 4)
"""

from __future__ import annotations

import torch
from torch import nn

__all__ = ["make_optimizers"]


def _trainable(params) -> list[torch.Tensor]:
    return [p for p in params.values(True, True) if isinstance(p, torch.Tensor) and p.requires_grad]


def make_optimizers(
    loss: nn.Module, *, lr_critic: float = 1e-3, lr_actor: float = 1e-3, fused: bool | None = None
) -> tuple[torch.optim.Adam, torch.optim.Adam]:
    """``(critic_optimizer, actor_optimizer)``: Adam over the loss's critic and actor parameters.

    Args:
        loss: a TD3Loss (or any TorchRL loss with ``qvalue_network_params`` and
            ``actor_network_params``).
        lr_critic, lr_actor: learning rates.
        fused: use PyTorch's fused Adam kernel; default: on (it is the fastest
            variant measured by ``benchmarks/bench_update.py --adam``).
    """
    fused = True if fused is None else fused
    critic = torch.optim.Adam(_trainable(loss.qvalue_network_params), lr=lr_critic, fused=fused)
    actor = torch.optim.Adam(_trainable(loss.actor_network_params), lr=lr_actor, fused=fused)
    return critic, actor
