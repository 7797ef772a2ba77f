"""Target-network updates: Polyak (soft) and hard copies, and an updater bound to a loss.

``soft_update_`` computes ``θ' ← τ·θ + (1−τ)·θ'`` in one ``torch._foreach_lerp_`` pass,
on modules, lists of tensors or TensorDicts (TorchRL's ``TensorDictParams`` included).

Example:
    >>> import torch
    >>> from td3_rl.objectives.target_update import soft_update_, hard_update_
    >>> src, tgt = torch.nn.Linear(2, 2), torch.nn.Linear(2, 2)
    >>> hard_update_(tgt, src)
    >>> bool(torch.equal(tgt.weight, src.weight))
    True
    >>> a, b = [torch.zeros(3)], [torch.ones(3)]
    >>> soft_update_(a, b, tau=0.25)
    >>> a[0]
    tensor([0.2500, 0.2500, 0.2500])
"""

from __future__ import annotations

from collections.abc import Iterable
from typing import Any

import torch
from tensordict import TensorDictBase
from torch import nn

__all__ = ["soft_update_", "hard_update_", "TargetUpdater", "check_tau"]

TensorSource = nn.Module | TensorDictBase | Iterable[torch.Tensor]


def check_tau(tau: float) -> float:
    """Return ``tau`` as a float if it lies in (0, 1], else raise ``ValueError``."""
    tau = float(tau)
    if not 0.0 < tau <= 1.0:
        raise ValueError(f"tau must lie in (0, 1], got {tau}")
    return tau


def _tensors(obj: TensorSource) -> list[torch.Tensor]:
    """The floating-point leaf tensors of a module, TensorDict or iterable, as plain data."""
    if isinstance(obj, TensorDictBase):
        leaves = obj.values(include_nested=True, leaves_only=True)
    elif isinstance(obj, nn.Module):
        leaves = [*obj.parameters(), *obj.buffers()]
    else:
        leaves = list(obj)
    # .data: target updates are never part of a graph.
    return [t.data for t in leaves if torch.is_floating_point(t)]


def _pairs(target: TensorSource, source: TensorSource) -> tuple[list[torch.Tensor], list[torch.Tensor]]:
    tgt, src = _tensors(target), _tensors(source)
    if len(tgt) != len(src):
        raise ValueError(f"target has {len(tgt)} tensors but source has {len(src)}")
    for t, s in zip(tgt, src):
        if t.shape != s.shape:
            raise ValueError(f"shape mismatch between target {tuple(t.shape)} and source {tuple(s.shape)}")
    return tgt, src


@torch.no_grad()
def soft_update_(target: TensorSource, source: TensorSource, tau: float) -> None:
    """In place, ``target ← tau·source + (1 − tau)·target`` for every tensor pair."""
    tau = check_tau(tau)
    tgt, src = _pairs(target, source)
    if tgt:
        torch._foreach_lerp_(tgt, src, tau)


@torch.no_grad()
def hard_update_(target: TensorSource, source: TensorSource) -> None:
    """In place, ``target ← source`` for every tensor pair."""
    tgt, src = _pairs(target, source)
    if tgt:
        torch._foreach_copy_(tgt, src)


class TargetUpdater:
    """Soft-updates every ``target_<name>_params`` of a TorchRL loss (TD3, DDPG, SAC, ...) from
    ``<name>_params`` at each :meth:`step`, with Polyak rate ``tau`` in (0, 1].

    Example:
        >>> import torch
        >>> from torchrl.data import Bounded
        >>> from td3_rl import TD3Loss, make_actor, make_critic
        >>> spec = Bounded(-1.0, 1.0, shape=(2,))
        >>> loss = TD3Loss(make_actor(spec, 3, hidden_sizes=(8,)),
        ...                make_critic(spec, 3, hidden_sizes=(8,)), action_spec=spec)
        >>> updater = TargetUpdater(loss, tau=0.5)
        >>> with torch.no_grad():
        ...     _ = [p.add_(1.0) for p in loss.actor_network_params.values(True, True)]
        >>> updater.step()
        >>> updater.num_updates
        1
    """

    def __init__(self, loss_module: nn.Module, tau: float = 0.005) -> None:
        self.tau = check_tau(tau)
        self.loss_module = loss_module
        names = [
            name for name, _ in loss_module.named_children() if name.startswith("target_") and name.endswith("_params")
        ]
        if not names:
            raise ValueError(f"{type(loss_module).__name__} has no target_*_params: nothing to update")
        self._names = [(name, name[len("target_") :]) for name in names]
        for _, src in self._names:
            if not hasattr(loss_module, src):
                raise ValueError(f"{src} missing on the loss for its target target_{src}")
        # Tell TorchRL losses that an updater exists (silences their warning).
        associated = getattr(loss_module, "_has_update_associated", None)
        if isinstance(associated, dict):
            for key in associated:
                associated[key] = True
        self.num_updates = 0
        self._cache: tuple[list[torch.Tensor], list[torch.Tensor]] | None = None
        self._cache_key: tuple[int, ...] | None = None

    def _lists(self) -> tuple[list[torch.Tensor], list[torch.Tensor]]:
        holders = [(getattr(self.loss_module, t), getattr(self.loss_module, s)) for t, s in self._names]
        # Rebuild the flat lists only when the holders changed (e.g. after .to()).
        key = tuple(id(x) for pair in holders for x in pair)
        first = holders[0][0]
        if isinstance(first, TensorDictBase):
            leaf = next(iter(first.values(True, True)), None)
            key = key + ((leaf.data_ptr() if leaf is not None else 0),)
        if self._cache is None or key != self._cache_key:
            tgt: list[torch.Tensor] = []
            src: list[torch.Tensor] = []
            for target, source in holders:
                t, s = _pairs(target, source)
                tgt += t
                src += s
            self._cache, self._cache_key = (tgt, src), key
        return self._cache

    @torch.no_grad()
    def step(self) -> None:
        """One Polyak step of every target."""
        tgt, src = self._lists()
        torch._foreach_lerp_(tgt, src, self.tau)
        self.num_updates += 1

    @torch.no_grad()
    def init_(self) -> None:
        """Hard-copy the online parameters into the targets."""
        tgt, src = self._lists()
        torch._foreach_copy_(tgt, src)

    def state_dict(self) -> dict[str, Any]:
        """``tau`` and the update counter (the targets live in the loss's state_dict)."""
        return {"tau": self.tau, "num_updates": self.num_updates}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore :meth:`state_dict` output."""
        self.tau = check_tau(state["tau"])
        self.num_updates = int(state["num_updates"])
