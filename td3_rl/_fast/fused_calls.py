"""The fast backend of :class:`~td3_rl.objectives.td3.TD3Loss`: its three network
calls on :class:`~td3_rl._fast.fused_mlp.MLPProgram` programs.

The calls of :class:`~td3_rl.objectives.network_calls.TensorDictCalls`, same numbers,
on the parameter tensors. The loss asks :meth:`FusedCalls.usable` before each loss, so
the reference calls take over when a module carries a hook or a parametrization, or
its keys are not read as the loss does.

Example:
    >>> import torch
    >>> from torchrl.data import Bounded
    >>> from td3_rl import TD3Loss, make_actor, make_critic
    >>> spec = Bounded(-1.0, 1.0, shape=(1,))
    >>> loss = TD3Loss(make_actor(spec, 3, hidden_sizes=(8,)), make_critic(spec, 3, hidden_sizes=(8,)),
    ...                action_spec=spec)
    >>> calls = FusedCalls.build(loss, matmul_dtype=None)
    >>> calls.usable()
    True
    >>> handle = loss.qvalue_network.module[0].register_forward_hook(lambda m, i, o: None)
    >>> calls.usable()
    False
"""

from __future__ import annotations

from typing import Any

import torch
from tensordict import TensorDictBase
from tensordict.utils import unravel_key
from torch import nn
from torch.nn.modules import module as _module_globals

from td3_rl._fast.fused_mlp import MLPProgram

__all__ = ["FusedCalls", "carries_hooks"]

# Per-module hook dicts (and ``_modules``) and the process-wide ones that a program would skip (private
# torch attributes; tests/test_private_apis.py checks each still exists).
MODULE_HOOK_ATTRS = ("_forward_hooks", "_forward_pre_hooks", "_backward_hooks", "_backward_pre_hooks")
GLOBAL_HOOK_ATTRS = (
    "_global_forward_hooks",
    "_global_forward_pre_hooks",
    "_global_backward_hooks",
    "_global_backward_pre_hooks",
)


def carries_hooks(module: nn.Module) -> bool:
    """Whether calling ``module`` runs anything besides its layers' math.

    Example:
        >>> net = torch.nn.Sequential(torch.nn.Linear(2, 2))
        >>> carries_hooks(net)
        False
        >>> _ = net[0].register_forward_pre_hook(lambda m, i: None)
        >>> carries_hooks(net)
        True
    """
    return _HookWatch(list(module.modules())).any()


class _HookWatch:
    """The hook dicts of a fixed set of modules, collected once (registering adds to them), checked in one pass."""

    def __init__(self, modules: list[nn.Module]) -> None:
        self.hook_dicts = [getattr(m, name) for m in modules for name in MODULE_HOOK_ATTRS]
        self.children = [m._modules for m in modules]

    def any(self) -> bool:
        if any(getattr(_module_globals, name) for name in GLOBAL_HOOK_ATTRS) or any(self.hook_dicts):
            return True
        # A parametrized module holds a "parametrizations" ModuleDict child.
        return any("parametrizations" in children for children in self.children)


class FusedCalls:
    """The loss's actor and critics as fused MLP programs; :meth:`build` returns None for other networks."""

    def __init__(self, loss: Any, actor: MLPProgram, critic: MLPProgram, matmul_dtype: torch.dtype | None) -> None:
        self.loss = loss
        self.actor_program = actor
        self.critic_program = critic
        self.matmul_dtype = matmul_dtype
        # The modules whose hooks would be skipped: their tree is fixed once read into programs.
        self._hooks = _HookWatch([*loss.actor_network.modules(), *loss.qvalue_network.modules()])

    @classmethod
    def build(cls, loss: Any, matmul_dtype: torch.dtype | None) -> FusedCalls | None:
        """Programs for ``loss.actor_network`` and ``loss.qvalue_network``, or None."""
        actor = MLPProgram.from_module(loss.actor_network)
        critic = MLPProgram.from_module(loss.qvalue_network)
        if actor is None or critic is None:
            return None
        return cls(loss, actor, critic, matmul_dtype)

    def keys_fit(self) -> bool:
        """Whether the actor writes only the loss's action key, and the critic reads it and writes only the value."""
        keys, actor, critic = self.loss.tensor_keys, self.loss.actor_network, self.loss.qvalue_network
        action = unravel_key(keys.action)
        return (
            actor.out_keys == [action]
            and action in critic.in_keys
            and critic.out_keys == [unravel_key(keys.state_action_value)]
        )

    def usable(self) -> bool:
        """Whether these calls compute what the modules would (checked before each loss)."""
        return self.keys_fit() and not self._hooks.any()

    def unusable_reason(self) -> str | None:
        """Why :meth:`usable` is False, in words; None when it is True."""
        if not self.keys_fit():
            keys, actor, critic = self.loss.tensor_keys, self.loss.actor_network, self.loss.qvalue_network
            return (
                f"the actor writes {actor.out_keys} and the critic reads {critic.in_keys} and writes "
                f"{critic.out_keys}, where the loss's keys are action={keys.action!r}, "
                f"state_action_value={keys.state_action_value!r} (loss.set_keys(...) names them)"
            )
        if self._hooks.any():
            return "a module carries a hook or a parametrization (or a global module hook is set)"
        return None

    # ------------------------------------------------------------------ inputs
    def actor_input(self, td: TensorDictBase) -> torch.Tensor:
        xs = [td.get(k) for k in self.loss.actor_network.in_keys]
        x = xs[0] if len(xs) == 1 else torch.cat(xs, -1)
        return x.reshape(-1, x.shape[-1])

    def critic_input(self, td: TensorDictBase, action: torch.Tensor) -> torch.Tensor:
        action_key, xs = unravel_key(self.loss.tensor_keys.action), []
        for k in self.loss.qvalue_network.in_keys:
            if k == action_key:
                xs.append(action)
            else:
                t = td.get(k)
                xs.append(t.reshape(-1, t.shape[-1]))
        return xs[0] if len(xs) == 1 else torch.cat(xs, -1)

    def action_column(self, td: TensorDictBase) -> int:
        """Where the action starts in :meth:`critic_input`'s columns."""
        start, action_key = 0, unravel_key(self.loss.tensor_keys.action)
        for k in self.loss.qvalue_network.in_keys:
            if k == action_key:
                break
            start += td.get(k).shape[-1]
        return start

    # ------------------------------------------------------------------- calls
    def actor(self, params: TensorDictBase, td: TensorDictBase) -> torch.Tensor:
        program = self.actor_program
        return program.run(self.actor_input(td), program.tensors(params), dtype=self.matmul_dtype)

    def critics(self, params: TensorDictBase, td: TensorDictBase, action: torch.Tensor) -> torch.Tensor:
        program = self.critic_program
        return program.run_ensemble(self.critic_input(td, action), program.tensors(params), dtype=self.matmul_dtype)

    def first_critic(self, params: TensorDictBase, td: TensorDictBase, action: torch.Tensor) -> torch.Tensor:
        q1 = [None if t is None else t[:1].clone() for t in self.critic_program.tensors(params, detach=True)]
        return self.critic_program.run_ensemble(self.critic_input(td, action), q1, dtype=self.matmul_dtype)[0]
