"""TD3's two losses and their gradients in one pass each, with a hand-written backward.

:class:`~td3_rl.trainers.hook.DelayedUpdateHook` calls :func:`value_loss_with_grads`
and :func:`actor_loss_with_grads` instead of ``loss.value_loss(td)[0].backward()``
when :func:`supports` says the loss allows it. Each returns what the loss method
returns and adds the same gradients to ``.grad`` (up to float rounding), without an
autograd graph. The target is the loss's own :meth:`~td3_rl.objectives.td3.TD3Loss.td_target`.

Example:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> from torchrl.data import Bounded
    >>> from td3_rl import TD3Loss, make_actor, make_critic
    >>> spec = Bounded(-1.0, 1.0, shape=(1,))
    >>> loss = TD3Loss(make_actor(spec, 3, hidden_sizes=(8,)), make_critic(spec, 3, hidden_sizes=(8,)),
    ...                action_spec=spec)
    >>> batch = TensorDict({"observation": torch.randn(4, 3), "action": torch.rand(4, 1),
    ...     "next": {"observation": torch.randn(4, 3), "reward": torch.randn(4, 1),
    ...              "terminated": torch.zeros(4, 1, dtype=torch.bool)}}, [4])
    >>> supports(loss)
    True
    >>> q_loss, meta = value_loss_with_grads(loss, batch)
    >>> all(p.grad is not None for p in loss.qvalue_network_params.values(True, True))
    True
"""

from __future__ import annotations

from typing import Any

import torch
from tensordict import TensorDictBase

from td3_rl._fast import manual_grad
from td3_rl._fast.fused_calls import FusedCalls

__all__ = ["supports", "value_loss_with_grads", "actor_loss_with_grads"]


def supports(loss: Any) -> bool:
    """Whether the hand-written update computes what ``loss``'s own losses would: its uncompiled
    losses on the fused backend with ReLU/Tanh MLPs and a ``"mean"`` or ``"sum"`` reduction."""
    return _fused_calls(loss) is not None


def _fused_calls(loss: Any) -> FusedCalls | None:
    if not getattr(loss, "losses_are_reference", False) or loss.reduction not in ("mean", "sum"):
        return None
    fused = loss.calls
    ok = (
        isinstance(fused, FusedCalls)
        and manual_grad.supports(fused.actor_program)
        and manual_grad.supports(fused.critic_program)
    )
    return fused if ok else None


def _fused(loss: Any) -> FusedCalls:
    fused = _fused_calls(loss)
    if fused is None:
        raise RuntimeError(
            "hand-written gradients need td3_rl.TD3Loss on its fused backend (plain ReLU/Tanh MLPs without hooks), "
            "reduction 'mean' or 'sum' and uncompiled losses; use value_loss()/actor_loss() and backward()"
        )
    return fused


def value_loss_with_grads(loss: Any, tensordict: TensorDictBase) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """``loss.value_loss(td)`` (the loss detached) and its ``backward()`` in one pass."""
    fused = _fused(loss)
    batch_shape = tensordict.batch_size
    target, next_value = loss.td_target(tensordict)
    target = target.reshape(-1)  # [B]
    act = tensordict.get(loss.tensor_keys.action)
    program = fused.critic_program
    params = program.tensors(loss.qvalue_network_params)
    q, tape = manual_grad.forward_with_tape(
        program,
        fused.critic_input(tensordict, act.reshape(-1, act.shape[-1])),
        params,
        ensemble=True,
        dtype=fused.matmul_dtype,
    )
    q = q.squeeze(-1)  # [N, B]
    diff = q - target
    td_error = diff.square()
    scale = loss.plain_reduction_scale(tensordict) if loss.loss_function == "l2" else None
    if scale is not None:  # Σ_i mean (q_i − y)²: the gradient is 2 (q − y) / B
        per_sample = td_error.sum(0)
        value = per_sample.mean() if loss.reduction == "mean" else per_sample.sum()
        dq = diff.mul_(2.0 * scale)
    else:
        value, dq = manual_grad.small_loss_and_grad(q, lambda p: loss.critic_loss(p, target, tensordict))
    _, grads = manual_grad.backward_from_tape(program, tape, dq.unsqueeze(-1))
    manual_grad.accumulate_grads(params, grads)
    return value, loss.value_metadata(q, td_error, target, next_value, batch_shape)


def actor_loss_with_grads(loss: Any, tensordict: TensorDictBase) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """``loss.actor_loss(td)`` (the loss detached) and its ``backward()`` in one pass; the critics get no gradient."""
    fused = _fused(loss)
    batch_shape = tensordict.batch_size
    actor, critic = fused.actor_program, fused.critic_program
    actor_params = actor.tensors(loss.actor_network_params)
    action, actor_tape = manual_grad.forward_with_tape(
        actor,
        fused.actor_input(tensordict),
        actor_params,
        dtype=fused.matmul_dtype,
    )
    q1_tensors = [None if t is None else t[0] for t in critic.tensors(loss.qvalue_network_params, detach=True)]
    q1, critic_tape = manual_grad.forward_with_tape(
        critic,
        fused.critic_input(tensordict, action),
        q1_tensors,
        dtype=fused.matmul_dtype,
    )
    q1 = q1.reshape(-1)  # [B]
    scale = loss.plain_reduction_scale(tensordict)
    if scale is not None:
        value = -(q1.mean() if loss.reduction == "mean" else q1.sum())
        dq1 = torch.full_like(q1, -scale)
    else:
        value, dq1 = manual_grad.small_loss_and_grad(q1, lambda p: loss.reduce(-p.reshape(batch_shape), tensordict))
    dx, _ = manual_grad.backward_from_tape(
        critic, critic_tape, dq1.unsqueeze(-1), need_input_grad=True, need_param_grads=False
    )
    start = fused.action_column(tensordict)
    d_action = dx[:, start : start + action.shape[-1]]
    _, grads = manual_grad.backward_from_tape(actor, actor_tape, d_action)
    manual_grad.accumulate_grads(actor_params, grads)
    return value, {"state_action_value_actor": q1.reshape(batch_shape)}
