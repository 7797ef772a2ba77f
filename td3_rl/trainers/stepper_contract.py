"""What a torchrl ``Trainer`` expects of :class:`~td3_rl.trainers.hook.DelayedUpdateHook`.

Given an ``optimization_stepper``, torchrl 0.15's ``Trainer`` calls ``stepper.step(trainer,
sub_batch)`` in place of its own loss, ``post_loss``, ``process_loss`` and ``optimizer``
stages. Each option or hook that would act inside the step is honoured by the hook
(``clip_grad_norm``/``clip_norm``, ``post_loss`` hooks, the replay buffer's priorities) or
refused here with the fix; docs/hook.md has the table.

Example:
    >>> from types import SimpleNamespace
    >>> plan = plan_for(None, SimpleNamespace(clip_norm=0.5, clip_grad_norm=True))
    >>> plan.clip_norm, plan.buffer, plan.post_loss
    (0.5, None, [])
"""

from __future__ import annotations

import inspect
from dataclasses import dataclass, field
from typing import Any

import torch
from tensordict import TensorDictBase
from tensordict.utils import unravel_key
from torchrl.data.replay_buffers import PrioritizedSampler
from torchrl.trainers.trainers import LRSchedulerHook, ReplayBufferTrainer, TargetNetUpdaterHook

__all__ = ["StepPlan", "plan_for", "clip_gradients_", "refuse_unknown_prioritized_batch", "signature"]

# The Trainer's hook lists (private attributes of torchrl 0.15's Trainer) read here;
# tests/trainers/test_hook_trainer_contract.py checks that each still exists.
OP_LISTS = (
    "_batch_process_ops",
    "_pre_epoch_ops",
    "_process_optim_batch_ops",
    "_post_loss_ops",
    "_process_loss_ops",
    "_optimizer_ops",
    "_post_optim_ops",
    "_post_steps_ops",
)


@dataclass
class StepPlan:
    """What one step does besides the update itself, read once from the Trainer.

    Attributes:
        clip_grad_norm: clip the gradients' total norm (True) or each value (False).
        clip_norm: the clip; None: no clipping.
        buffer: a prioritized buffer whose priorities the step updates itself.
        post_loss: the Trainer's ``post_loss`` hooks, ``(op, kwargs)`` pairs.
        updates_priorities: whether a prioritized buffer's priorities are updated,
            by the step itself or by a ``ReplayBufferTrainer`` among ``post_loss``.
    """

    clip_grad_norm: bool = True
    clip_norm: float | None = None
    buffer: Any | None = None
    post_loss: list = field(default_factory=list)
    updates_priorities: bool = False

    @property
    def writes_priority(self) -> bool:
        return self.buffer is not None or bool(self.post_loss)


def signature(trainer: Any) -> tuple:
    """Changes whenever anything :func:`plan_for` reads from ``trainer`` may have changed."""
    ops = tuple(len(getattr(trainer, name, ())) for name in OP_LISTS)
    attrs = ("loss_module", "optimizer", "target_net_updater", "replay_buffer")
    return (
        id(trainer),
        *(id(getattr(trainer, a, None)) for a in attrs),
        getattr(trainer, "clip_grad_norm", True),
        getattr(trainer, "clip_norm", None),
        len(getattr(trainer, "_modules", ())),
        *ops,
    )


def _ops(trainer: Any, name: str) -> list:
    return list(getattr(trainer, name, ()))


def _owner(op: Any) -> Any:
    """The object a hook was bound to (through the Trainer's timing wrapper)."""
    return getattr(inspect.unwrap(op), "__self__", inspect.unwrap(op))


def _is_prioritized(buffer: Any) -> bool:
    return isinstance(getattr(buffer, "sampler", None), PrioritizedSampler)


def _registered_buffer(trainer: Any) -> Any | None:
    """The Trainer's ``replay_buffer``, else the buffer of a ``ReplayBufferTrainer`` on it."""
    buffer = getattr(trainer, "replay_buffer", None)
    if buffer is not None:
        return buffer
    candidates = list(getattr(trainer, "_modules", {}).values())
    candidates += [_owner(op) for name in OP_LISTS for op, _ in _ops(trainer, name)]
    for obj in candidates:
        if isinstance(obj, ReplayBufferTrainer):
            return obj.replay_buffer
    return None


def _check_priority_key(buffer: Any, loss: Any) -> None:
    key = getattr(getattr(loss, "tensor_keys", None), "priority", "td_error")
    theirs = getattr(buffer, "priority_key", None)
    if theirs is not None and unravel_key(theirs) != unravel_key(key):
        raise ValueError(
            f"the loss writes priorities under {key!r} but the replay buffer reads {theirs!r}: "
            f"build the buffer with priority_key={key!r} or call loss.set_keys(priority={theirs!r})"
        )


def plan_for(hook: Any, trainer: Any) -> StepPlan:
    """Check ``trainer`` against the hook and say what each step must do for it.

    ``hook`` None (or a ``trainer`` with only some of a Trainer's attributes) checks only what is there.

    Raises:
        ValueError: an option or hook point the step cannot honour, with the fix.
    """
    loss = getattr(hook, "loss_module", None)
    if hook is not None:
        _refuse_foreign_parts(hook, trainer)
    _refuse_skipped_stages(trainer)
    _refuse_cadence_breakers(hook, trainer)
    post_loss = _ops(trainer, "_post_loss_ops")
    buffer = getattr(hook, "replay_buffer", None)
    if buffer is None:
        buffer = _registered_buffer(trainer)
    # A ReplayBufferTrainer's update_priority among the post_loss hooks updates its buffer itself.
    updated_by_hooks = [_owner(op).replay_buffer for op, _ in post_loss if isinstance(_owner(op), ReplayBufferTrainer)]
    for b in [buffer, *updated_by_hooks]:
        if b is not None and _is_prioritized(b):
            _check_priority_key(b, loss)
    if not _is_prioritized(buffer) or any(buffer is b for b in updated_by_hooks):
        buffer = None
    return StepPlan(
        clip_grad_norm=bool(getattr(trainer, "clip_grad_norm", True)),
        clip_norm=getattr(trainer, "clip_norm", None),
        buffer=buffer,
        post_loss=post_loss,
        updates_priorities=buffer is not None or any(_is_prioritized(b) for b in updated_by_hooks),
    )


def _refuse_foreign_parts(hook: Any, trainer: Any) -> None:
    """Refuse a Trainer ``loss_module``, ``optimizer`` or ``target_net_updater`` that is not the hook's."""
    own = getattr(trainer, "loss_module", None)
    if own is not None and own is not hook.loss_module:
        raise ValueError(
            "the Trainer's loss_module is not the DelayedUpdateHook's loss: pass the same loss "
            "to Trainer(loss_module=...) and DelayedUpdateHook(...)"
        )
    optimizer = getattr(trainer, "optimizer", None)
    if optimizer is not None and all(optimizer is not o for o in (hook.critic_optimizer, hook.actor_optimizer)):
        raise ValueError(
            "Trainer(optimizer=...) is never stepped when DelayedUpdateHook is the optimization_stepper "
            "(the hook steps critic_optimizer and actor_optimizer): pass optimizer=None"
        )
    updater = getattr(trainer, "target_net_updater", None)
    if updater is not None and updater is not hook.target_updater:
        raise ValueError(
            "Trainer(target_net_updater=...) is not the DelayedUpdateHook's target_updater, which alone "
            "moves the targets (after each actor step): pass the same updater or none"
        )


def _refuse_skipped_stages(trainer: Any) -> None:
    """Refuse ``optimizer`` and ``process_loss`` hooks, which never run beside an optimization_stepper."""
    if _ops(trainer, "_optimizer_ops"):
        raise ValueError(
            "an 'optimizer' hook (e.g. OptimizerHook) never runs when the Trainer has an optimization_stepper; "
            "DelayedUpdateHook steps both optimizers itself: remove the hook (pass optimizer=None)"
        )
    if _ops(trainer, "_process_loss_ops"):
        raise ValueError(
            "'process_loss' hooks never run when the Trainer has an optimization_stepper, and DelayedUpdateHook "
            "computes the critic and actor losses separately: change the loss in a TD3Loss subclass "
            "(value_loss / actor_loss) instead"
        )


def _all_ops(trainer: Any) -> list[tuple[str, Any]]:
    """``(stage, hook owner)`` of every hook registered on ``trainer``, at any stage."""
    names = [n for n in getattr(trainer, "__dict__", ()) if n.startswith("_") and n.endswith("_ops")]
    return [(n[1:-4], _owner(op)) for n in names for op, _ in _ops(trainer, n)]


def _refuse_cadence_breakers(hook: Any, trainer: Any) -> None:
    """Refuse TorchRL hooks that would move the targets or a learning rate off TD3's cadence."""
    for stage, owner in _all_ops(trainer):
        if isinstance(owner, TargetNetUpdaterHook):
            when = {"post_optim": "after every critic step", "post_steps": "after every collected batch"}.get(
                stage, f"at every {stage!r} call"
            )
            raise ValueError(
                f"a TargetNetUpdaterHook at {stage!r} would move the targets {when}; DelayedUpdateHook moves "
                "them after each actor step: do not register it (TargetNetUpdaterHook(...).register(trainer) "
                "puts it at 'post_steps', TorchRL's TD3Trainer at 'post_optim': build a plain torchrl Trainer "
                "with optimization_stepper=hook)"
            )
        if hook is None or not isinstance(owner, LRSchedulerHook):
            continue
        scheduler = owner.scheduler
        if any(scheduler is s for s in (*hook.critic_schedulers, *hook.actor_schedulers)):
            raise ValueError(
                "this scheduler is both added to DelayedUpdateHook (add_scheduler) and registered as an "
                "LRSchedulerHook, so it would step twice: keep one of the two"
            )
        if stage == "post_optim" and getattr(scheduler, "optimizer", None) is hook.actor_optimizer:
            raise ValueError(
                "LRSchedulerHook(interval='optim') on the actor optimizer steps after every critic update, "
                f"but the actor updates once every {hook.policy_delay} of them: use hook.add_scheduler(scheduler), "
                "which steps it after each actor update, or interval='batch'"
            )


def refuse_unknown_prioritized_batch(batch: TensorDictBase, loss: Any, plan: StepPlan) -> None:
    """Refuse a batch from a prioritized sampler when no step updates its buffer."""
    if plan.updates_priorities:
        return
    key = getattr(getattr(loss, "tensor_keys", None), "priority_weight", "priority_weight")
    if batch.get(key, None) is not None:
        raise ValueError(
            f"the batch carries {key!r}, so it comes from a prioritized sampler, but DelayedUpdateHook knows "
            "no prioritized buffer to update and its priorities would stay fixed: pass Trainer(replay_buffer=rb) "
            "or DelayedUpdateHook(..., replay_buffer=rb), or register torchrl's ReplayBufferTrainer(rb)"
        )


def clip_gradients_(optimizer: Any, plan: StepPlan) -> None:
    """Clip the gradients of ``optimizer``'s parameters as torchrl's ``TD3OptimizationStepper`` does."""
    if plan.clip_norm is None:
        return
    params = [p for group in optimizer.param_groups for p in group["params"]]
    if plan.clip_grad_norm:
        torch.nn.utils.clip_grad_norm_(params, plan.clip_norm)
    else:
        torch.nn.utils.clip_grad_value_(params, plan.clip_norm)
