"""The TD3 delayed update as a TorchRL optimisation stepper.

Each call steps the critic; every ``policy_delay``-th call then steps the actor and,
after it, moves the target networks once (docs/design.md, "The TD3 update, exactly").
Gradients are hand-written (``td3_rl._fast.manual_update``) where the loss allows, autograd
otherwise. Unlike TorchRL's ``TD3Trainer``, no target update follows a critic-only step.

Example (a plain loop, no Trainer):
    >>> import torch
    >>> from tensordict import TensorDict
    >>> from torchrl.data import Bounded
    >>> from td3_rl import TD3Loss, TargetUpdater, make_actor, make_critic
    >>> spec = Bounded(-1.0, 1.0, shape=(1,))
    >>> loss = TD3Loss(make_actor(spec, 3, hidden_sizes=(8,)),
    ...                make_critic(spec, 3, hidden_sizes=(8,)), action_spec=spec)
    >>> hook = DelayedUpdateHook(
    ...     loss,
    ...     torch.optim.Adam(loss.qvalue_network_params.values(True, True)),
    ...     torch.optim.Adam(loss.actor_network_params.values(True, True)),
    ...     TargetUpdater(loss, tau=0.005),
    ...     policy_delay=2,
    ... )
    >>> batch = TensorDict({
    ...     "observation": torch.randn(4, 3), "action": torch.rand(4, 1),
    ...     "next": {"observation": torch.randn(4, 3), "reward": torch.randn(4, 1),
    ...              "done": torch.zeros(4, 1, dtype=torch.bool),
    ...              "terminated": torch.zeros(4, 1, dtype=torch.bool)}}, [4])
    >>> out = hook.step(batch)
    >>> sorted(out.keys()), hook.num_updates, hook.num_actor_updates
    (['loss_actor', 'loss_qvalue'], 1, 0)
    >>> _ = hook.step(batch); hook.num_actor_updates
    1
"""

from __future__ import annotations

from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.trainers.trainers import OptimizationStepper, Trainer

from td3_rl._fast import manual_update
from td3_rl.errors import TD3RLError
from td3_rl.trainers import stepper_contract as contract

__all__ = ["DelayedUpdateHook", "NonFiniteLossError"]


class NonFiniteLossError(TD3RLError, FloatingPointError):
    """A TD3 loss came out NaN or infinite; no optimizer stepped on it."""


def _check_optimizer(opt: Any, name: str) -> None:
    if not (callable(getattr(opt, "step", None)) and callable(getattr(opt, "zero_grad", None))):
        raise TypeError(f"{name} must be an optimizer with step() and zero_grad(), got {type(opt).__name__}")


class DelayedUpdateHook(OptimizationStepper):
    """TD3's critic / delayed-actor / delayed-target update, one call per optimisation step.

    Pass it to a torchrl ``Trainer(..., optimizer=None, optimization_stepper=hook)``, which
    then registers it as a module (its :meth:`state_dict` is in ``trainer.state_dict()``);
    or call ``hook.step(batch)`` from any loop. The Trainer's options and hooks that act
    inside the step are honoured or refused with the fix (:mod:`~td3_rl.trainers.stepper_contract`,
    docs/hook.md). With a prioritized replay buffer known (``replay_buffer=``, the Trainer's,
    or a ``ReplayBufferTrainer``'s), each step writes the TD error (max over critics) under
    the loss's priority key and updates the buffer; the batch must carry its ``"index"``.

    Args:
        loss_module: a TD3 loss with ``value_loss(td)`` and ``actor_loss(td)``, each
            returning ``(loss, metadata)`` (``metadata["td_error"]`` of shape
            ``[num_critics, B]`` for the critic): :class:`td3_rl.TD3Loss` or torchrl's.
        critic_optimizer, actor_optimizer: step the critic and actor parameters.
        target_updater: anything with ``step()`` (``td3_rl.TargetUpdater``, ``SoftUpdate``).
        policy_delay: the actor and targets update every this many critic updates (>= 1).
        replay_buffer: a buffer whose priorities to update (default: the Trainer's).
        check_finite: raise :class:`NonFiniteLossError` before any optimizer steps on a
            NaN/inf loss (one host sync per loss).
        manual_grads: hand-written gradients for :class:`td3_rl.TD3Loss` on its fused
            backend: ``None`` where the loss allows them, ``True`` always (an error if it
            cannot), ``False`` never (autograd).

    :meth:`step` returns detached scalars ``loss_qvalue`` and ``loss_actor``; on critic-only
    steps ``loss_actor`` repeats the latest actor loss (0 before the first).
    """

    # Tells torchrl's Trainer that priorities are updated here (not by a hook).
    updates_replay_priority = True

    def __init__(
        self,
        loss_module: Any,
        critic_optimizer: torch.optim.Optimizer,
        actor_optimizer: torch.optim.Optimizer,
        target_updater: Any,
        *,
        policy_delay: int = 2,
        replay_buffer: Any | None = None,
        check_finite: bool = True,
        manual_grads: bool | None = None,
    ) -> None:
        if isinstance(policy_delay, bool) or int(policy_delay) != policy_delay or policy_delay < 1:
            raise ValueError(f"policy_delay must be an integer >= 1, got {policy_delay!r}")
        for method in ("value_loss", "actor_loss"):
            if not callable(getattr(loss_module, method, None)):
                raise TypeError(f"loss_module must define {method}(), got {type(loss_module).__name__}")
        _check_optimizer(critic_optimizer, "critic_optimizer")
        _check_optimizer(actor_optimizer, "actor_optimizer")
        if not callable(getattr(target_updater, "step", None)):
            raise TypeError(f"target_updater must have a step() method, got {type(target_updater).__name__}")
        self.loss_module = loss_module
        self.critic_optimizer = critic_optimizer
        self.actor_optimizer = actor_optimizer
        self.target_updater = target_updater
        self.policy_delay = int(policy_delay)
        self.replay_buffer = replay_buffer
        self.check_finite = bool(check_finite)
        if manual_grads not in (None, True, False):
            raise ValueError(f"manual_grads must be None, True or False, got {manual_grads!r}")
        self.manual_grads = manual_grads
        self.num_updates = 0  # critic updates done; the phase of the delay
        self.num_actor_updates = 0
        # Learning-rate schedulers stepped right after their optimizer (add_scheduler).
        self.critic_schedulers: list[Any] = []
        self.actor_schedulers: list[Any] = []
        self._saved_schedulers: dict[str, list] = {}  # states loaded before their schedulers were added
        self._last_actor_loss: torch.Tensor | None = None
        self._plan: tuple[tuple, contract.StepPlan] | None = None  # (trainer signature, plan)

    def add_scheduler(self, scheduler: Any) -> Any:
        """Step ``scheduler`` right after its optimizer, at that optimizer's cadence.

        A scheduler of ``critic_optimizer`` steps after every critic update, one of
        ``actor_optimizer`` after every actor update, so ``StepLR(step_size=k)`` means k
        updates of its optimizer (docs/hook.md, "Learning-rate schedulers"). Schedulers
        step in the order added; their states are in :meth:`state_dict`, and a state
        loaded before a scheduler is added is applied when it is added.

        Returns:
            ``scheduler``.

        Raises:
            ValueError: it schedules neither of the hook's optimizers, is added twice, or needs
                a metric to step (``ReduceLROnPlateau``).
        """
        optimizer = getattr(scheduler, "optimizer", None)
        if not callable(getattr(scheduler, "step", None)) or optimizer is None:
            raise ValueError(
                f"add_scheduler takes a learning-rate scheduler (step() and .optimizer), got {type(scheduler).__name__}"
            )
        if isinstance(scheduler, torch.optim.lr_scheduler.ReduceLROnPlateau):
            raise ValueError(
                "ReduceLROnPlateau steps on a metric the hook does not have: step it yourself, "
                "scheduler.step(metric), e.g. after each evaluation"
            )
        if optimizer is self.critic_optimizer:
            role, schedulers = "critic", self.critic_schedulers
        elif optimizer is self.actor_optimizer:
            role, schedulers = "actor", self.actor_schedulers
        else:
            raise ValueError(
                "the scheduler's optimizer is neither the hook's critic_optimizer nor its actor_optimizer: "
                "build it on one of them (hook.critic_optimizer, hook.actor_optimizer)"
            )
        if any(scheduler is other for other in (*self.critic_schedulers, *self.actor_schedulers)):
            raise ValueError("this scheduler was already added to the hook: it would step twice per update")
        saved = self._saved_schedulers.get(role, [])
        if len(saved) > len(schedulers):  # a loaded state waits for this scheduler
            scheduler.load_state_dict(saved[len(schedulers)])
        schedulers.append(scheduler)
        return scheduler

    @property
    def priority_key(self) -> Any:
        """Where the step writes the TD error for the priorities: the loss's priority key, read now."""
        return getattr(getattr(self.loss_module, "tensor_keys", None), "priority", "td_error")

    def register(self, trainer: Trainer, name: str = "optimization_stepper") -> None:
        """Register with a local torchrl ``Trainer`` (as a module, for its checkpoints); a
        ``TypeError`` for anything else (the ray learner moves the targets after every step)."""
        if not isinstance(trainer, Trainer):
            raise TypeError(
                f"DelayedUpdateHook runs in a local torchrl Trainer or a plain loop, not in {type(trainer).__name__} "
                "(learner_backend='ray' steps the target updater after every critic step): use learner_backend='local'"
            )
        super().register(trainer, name)

    def plan(self, trainer: Any = None) -> contract.StepPlan:
        """What a step run by ``trainer`` (None: a plain loop) does besides the update
        (:func:`~td3_rl.trainers.stepper_contract.plan_for`), re-read when the Trainer's setup changes."""
        key = (contract.signature(trainer), id(self.replay_buffer), self.priority_key)
        if self._plan is None or self._plan[0] != key:
            self._plan = (key, contract.plan_for(self, trainer))
        return self._plan[1]

    # -- the update ------------------------------------------------------------
    def step(
        self, trainer_or_batch: Trainer | TensorDictBase, sub_batch: TensorDictBase | None = None
    ) -> TensorDictBase:
        """One TD3 optimisation step: ``step(batch)`` from a loop, ``step(trainer, batch)`` by a Trainer.

        Raises:
            NonFiniteLossError: a loss was NaN/inf (with ``check_finite``); nothing stepped on it.
            ValueError: a Trainer option or hook the step cannot honour, or a batch from a
                prioritized sampler whose buffer is unknown.
        """
        trainer, batch = (None, trainer_or_batch) if sub_batch is None else (trainer_or_batch, sub_batch)
        plan = self.plan(trainer)
        contract.refuse_unknown_prioritized_batch(batch, self.loss_module, plan)
        step = self.num_updates + 1
        manual = self._manual()

        q_loss, q_meta = self._loss_and_grads("value", batch, step, manual)
        if plan.writes_priority:
            # Max over critics: the most pessimistic error sets the priority.
            batch.set(self.priority_key, q_meta["td_error"].detach().amax(0))
            for op, kwargs in plan.post_loss:  # as the Trainer runs them after its loss
                op(batch, **kwargs)
            if plan.buffer is not None:
                plan.buffer.update_tensordict_priority(batch)
        self._step_optimizer(self.critic_optimizer, self.critic_schedulers, plan)

        if step % self.policy_delay == 0:
            a_loss, _ = self._loss_and_grads("actor", batch, step, manual)
            self._step_optimizer(self.actor_optimizer, self.actor_schedulers, plan)
            # Targets move only after an actor step (TD3 paper, author code).
            self.target_updater.step()
            self.num_actor_updates += 1
            self._last_actor_loss = a_loss.detach()
        self.num_updates = step

        actor_out = self._last_actor_loss if self._last_actor_loss is not None else torch.zeros_like(q_loss.detach())
        return TensorDict({"loss_qvalue": q_loss.detach(), "loss_actor": actor_out}, batch_size=[])

    @staticmethod
    def _step_optimizer(optimizer: Any, schedulers: list[Any], plan: contract.StepPlan) -> None:
        contract.clip_gradients_(optimizer, plan)
        optimizer.step()
        optimizer.zero_grad(set_to_none=True)
        for scheduler in schedulers:
            scheduler.step()

    def _loss_and_grads(self, name: str, batch: TensorDictBase, step: int, manual: bool):
        """The ``"value"`` or ``"actor"`` loss, checked, with its gradients in ``.grad``."""
        which, optimizer = ("critic", self.critic_optimizer) if name == "value" else ("actor", self.actor_optimizer)
        if manual:  # the loss and its gradients in one pass, no autograd graph
            value, meta = getattr(manual_update, f"{name}_loss_with_grads")(self.loss_module, batch)
            self._guard(value, which, step, optimizer)
        else:
            value, meta = getattr(self.loss_module, f"{name}_loss")(batch)
            self._guard(value, which, step)
            value.backward()
        return value, meta

    def _manual(self) -> bool:
        """Whether this step uses the loss's hand-written gradients (checked per step:
        e.g. ``compile_losses()`` after construction switches them off)."""
        if self.manual_grads is False:
            return False
        available = manual_update.supports(self.loss_module)
        if self.manual_grads and not available:
            raise RuntimeError(
                "manual_grads=True, but this loss cannot use hand-written gradients (they need td3_rl.TD3Loss "
                "on its fused backend: plain ReLU/Tanh MLPs without hooks); pass manual_grads=None to fall back to autograd"
            )
        return available

    def _guard(self, value: torch.Tensor, which: str, step: int, optimizer: Any = None) -> None:
        if self.check_finite and not bool(torch.isfinite(value).all()):
            if optimizer is not None:  # its gradients were already written: drop them
                optimizer.zero_grad(set_to_none=True)
            raise NonFiniteLossError(
                f"the {which} loss is {value.item()} at optimisation step {step}; "
                "no optimizer stepped on it (check rewards/observations for NaN, or lower the learning rates)"
            )

    # -- state -----------------------------------------------------------------
    def state_dict(self) -> dict[str, Any]:
        """Counters, both optimizers, the updater and the added schedulers: all a resumed run needs from the hook."""
        updater_sd = getattr(self.target_updater, "state_dict", None)
        state = {
            "num_updates": self.num_updates,
            "num_actor_updates": self.num_actor_updates,
            "policy_delay": self.policy_delay,
            "last_actor_loss": None if self._last_actor_loss is None else float(self._last_actor_loss),
            "critic_optimizer": self.critic_optimizer.state_dict(),
            "actor_optimizer": self.actor_optimizer.state_dict(),
            # The updater's own bookkeeping; the targets live in the loss's state_dict.
            "target_updater": updater_sd() if callable(updater_sd) else {},
        }
        if self.critic_schedulers or self.actor_schedulers:
            state["schedulers"] = {
                "critic": [s.state_dict() for s in self.critic_schedulers],
                "actor": [s.state_dict() for s in self.actor_schedulers],
            }
        return state

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        """Restore :meth:`state_dict` output (the delay phase continues where it was).

        Raises:
            KeyError: a required entry is missing.
            ValueError: the saved ``policy_delay`` differs from this hook's.
        """
        missing = {"num_updates", "critic_optimizer", "actor_optimizer"} - set(state_dict)
        if missing:
            raise KeyError(f"hook state is missing {sorted(missing)}")
        saved_delay = state_dict.get("policy_delay", self.policy_delay)
        if saved_delay != self.policy_delay:
            raise ValueError(f"saved policy_delay {saved_delay} differs from this hook's {self.policy_delay}")
        self.num_updates = int(state_dict["num_updates"])
        self.num_actor_updates = int(state_dict.get("num_actor_updates", self.num_updates // self.policy_delay))
        last = state_dict.get("last_actor_loss")
        self._last_actor_loss = None if last is None else torch.tensor(last)
        self.critic_optimizer.load_state_dict(state_dict["critic_optimizer"])
        self.actor_optimizer.load_state_dict(state_dict["actor_optimizer"])
        updater_state = state_dict.get("target_updater") or {}
        if updater_state and callable(getattr(self.target_updater, "load_state_dict", None)):
            self.target_updater.load_state_dict(updater_state)
        # Schedulers added already take their states now; the others when add_scheduler adds them.
        self._saved_schedulers = {role: list(states) for role, states in (state_dict.get("schedulers") or {}).items()}
        for role, schedulers in (("critic", self.critic_schedulers), ("actor", self.actor_schedulers)):
            for scheduler, saved in zip(schedulers, self._saved_schedulers.get(role, [])):
                scheduler.load_state_dict(saved)
