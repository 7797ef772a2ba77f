"""The TD3 delayed update as a TorchRL optimisation stepper.

One :class:`DelayedUpdateHook` owns the whole gradient step of TD3 (docs/design.md, "The TD3 update, exactly"):

* every call: critic loss → backward → critic optimizer step → zero grad;
* every ``policy_delay``-th call, after the critic: actor loss → backward → actor
  optimizer step → zero grad, and *then* one soft update of every target network.

"Loss → backward" is one hand-written pass (``td3_rl._fast.manual_update``) when
the loss allows it, autograd otherwise.

Targets move only on actor steps. TorchRL 0.15's ``TD3Trainer`` registers a
``TargetNetUpdaterHook`` at ``post_optim`` and so moves them after every critic
step; this hook refuses to run beside one (:mod:`td3_rl.trainers.stepper_contract`
lists what else a Trainer may ask of the step, and what the hook does about it).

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

    **Why an OptimizationStepper.** In torchrl 0.15 the ``Trainer`` calls
    ``optimization_stepper.step(trainer, sub_batch)`` once per optimisation step and
    nothing else touches the gradients; this is the extension point made for
    algorithms with several optimizers and delayed updates. The older route
    (``register_op("optimizer", ...)`` plus ``"post_loss"`` / ``"post_optim"`` hooks)
    warns as deprecated, runs one loss forward for all components, and cannot order
    "actor step, *then* targets" inside one step. So pass the hook to the Trainer::

        trainer = Trainer(..., loss_module=loss, optimizer=None,
                          optimization_stepper=hook)

    The Trainer then registers the hook as a module (its :meth:`state_dict` goes into
    ``trainer.state_dict()``), and no ``OptimizerHook`` or target-updater hook is
    added. Calling ``hook.register(trainer)`` by hand does the same registration.

    **Without a Trainer**, call ``hook.step(batch)`` from any loop.

    **What a Trainer expects of the step** (:mod:`td3_rl.trainers.stepper_contract`):
    its ``clip_grad_norm`` / ``clip_norm`` clip each optimizer's parameters before
    its step, as TorchRL's ``TD3OptimizationStepper`` does; its ``post_loss`` hooks
    run after the critic loss; its ``post_optim`` hooks run after every step, so once
    per critic update; options and hook points the step cannot honour or that break
    TD3's cadence (``process_loss`` and ``optimizer`` hooks, another ``optimizer``, a
    ``TargetNetUpdaterHook`` at any stage, an ``LRSchedulerHook`` stepping the actor
    optimizer's scheduler per critic update) are refused with the fix at the first step.

    **Learning-rate schedulers**: :meth:`add_scheduler` steps a scheduler right after
    its optimizer, the critic's every step and the actor's every ``policy_delay``-th.

    Replay priorities: when a replay buffer with a
    :class:`~torchrl.data.PrioritizedSampler` is known (``replay_buffer=`` here, the
    Trainer's ``replay_buffer``, or a TorchRL ``ReplayBufferTrainer`` registered on
    the Trainer), each step writes the per-sample TD error (max over critics) under
    the loss's priority key and updates the buffer. The batch must then carry the
    ``"index"`` the buffer's ``sample()`` put there. A batch from a prioritized
    sampler (it carries ``"priority_weight"``) with no such buffer known is refused.

    Args:
        loss_module: a TD3 loss with ``value_loss(td) -> (loss, metadata)`` (metadata
            holding ``"td_error"`` of shape ``[num_critics, B]``) and
            ``actor_loss(td) -> (loss, metadata)``: :class:`td3_rl.TD3Loss` or
            ``torchrl.objectives.TD3Loss``.
        critic_optimizer: steps the critic parameters.
        actor_optimizer: steps the actor parameters.
        target_updater: anything with ``step()`` (``td3_rl.TargetUpdater``,
            ``torchrl.objectives.SoftUpdate``); it validates its own ``tau``.
        policy_delay: the actor and targets update every this many critic updates
            (``d >= 1``; the paper uses 2, 1 means no delay).
        replay_buffer: a buffer whose priorities to update; defaults to the
            Trainer's ``replay_buffer`` (or its ``ReplayBufferTrainer``'s) when run
            by a Trainer.
        check_finite: raise :class:`NonFiniteLossError` *before* any optimizer step
            when a loss is NaN/inf, so the parameters stay the last finite ones
            (one host sync per loss; turn off for the last bit of speed).
        manual_grads: use hand-written gradients for :class:`td3_rl.TD3Loss` on
            its fused backend instead of ``loss.backward()``. ``None``
            (default): whenever the loss allows them; ``True``:
            always (an error if it cannot); ``False``: always autograd. Both give the
            same gradients up to float rounding; the hand-written ones are faster
            (docs/benchmarks.md).

    Returns of :meth:`step`: a TensorDict of detached scalars ``loss_qvalue`` and
    ``loss_actor``; on critic-only steps ``loss_actor`` repeats the latest actor
    loss (0 before the first actor update), so a Trainer's per-batch average stays
    meaningful.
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
        """Step ``scheduler`` right after the optimizer it schedules, at that optimizer's cadence.

        A scheduler of ``critic_optimizer`` steps after every critic update, one of
        ``actor_optimizer`` after every actor update (every ``policy_delay``-th), so
        ``StepLR(step_size=k)`` means k updates of *its* optimizer. The Trainer's own
        routes cannot do this for the actor: a ``post_optim`` hook runs after every critic
        update. Schedulers are stepped in the order added; their states are part of
        :meth:`state_dict`, and a state loaded before a scheduler is added is applied when
        it is added (a resumed run that attaches its schedulers after building the hook).

        Args:
            scheduler: a ``torch.optim.lr_scheduler`` scheduler (anything with
                ``step()`` and an ``optimizer`` attribute) of one of the hook's optimizers.

        Returns:
            ``scheduler``.

        Raises:
            ValueError: it schedules neither of the hook's optimizers, or is added twice.

        Example:
            >>> from torch.optim.lr_scheduler import ExponentialLR
            >>> from td3_rl import TD3Loss, TargetUpdater, make_actor, make_critic
            >>> from torchrl.data import Bounded
            >>> spec = Bounded(-1.0, 1.0, shape=(1,))
            >>> loss = TD3Loss(make_actor(spec, 3, hidden_sizes=(8,)),
            ...                make_critic(spec, 3, hidden_sizes=(8,)), action_spec=spec)
            >>> actor_opt = torch.optim.Adam(loss.actor_network_params.values(True, True), lr=1e-3)
            >>> hook = DelayedUpdateHook(loss, torch.optim.Adam(loss.qvalue_network_params.values(True, True)),
            ...                          actor_opt, TargetUpdater(loss, tau=0.005), policy_delay=2)
            >>> _ = hook.add_scheduler(ExponentialLR(actor_opt, gamma=0.5))
            >>> batch = TensorDict({
            ...     "observation": torch.randn(4, 3), "action": torch.rand(4, 1),
            ...     "next": {"observation": torch.randn(4, 3), "reward": torch.randn(4, 1),
            ...              "done": torch.zeros(4, 1, dtype=torch.bool),
            ...              "terminated": torch.zeros(4, 1, dtype=torch.bool)}}, [4])
            >>> for _ in range(4):
            ...     _ = hook.step(batch)
            >>> hook.num_actor_updates, actor_opt.param_groups[0]["lr"]  # halved once per actor update
            (2, 0.00025)
        """
        optimizer = getattr(scheduler, "optimizer", None)
        if not callable(getattr(scheduler, "step", None)) or optimizer is None:
            raise ValueError(
                f"add_scheduler takes a learning-rate scheduler (step() and .optimizer), got {type(scheduler).__name__}"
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
        """Register with a local torchrl ``Trainer`` (as a module, for its checkpoints).

        Raises:
            TypeError: ``trainer`` is not a torchrl ``Trainer`` (e.g. the learner of
                ``learner_backend="ray"``, which moves the targets after every step).
        """
        if not isinstance(trainer, Trainer):
            raise TypeError(
                f"DelayedUpdateHook runs in a local torchrl Trainer or a plain loop, not in {type(trainer).__name__} "
                "(learner_backend='ray' steps the target updater after every critic step): use learner_backend='local'"
            )
        super().register(trainer, name)

    def plan(self, trainer: Any = None) -> contract.StepPlan:
        """What a step run by ``trainer`` (None: a plain loop) does besides the update; see
        :mod:`td3_rl.trainers.stepper_contract`. Re-read whenever the Trainer's setup changes.

        Raises:
            ValueError: an option or hook point of ``trainer`` that the step cannot honour.
        """
        key = (contract.signature(trainer), id(self.replay_buffer), self.priority_key)
        if self._plan is None or self._plan[0] != key:
            self._plan = (key, contract.plan_for(self, trainer))
        return self._plan[1]

    # -- the update ------------------------------------------------------------
    def step(
        self, trainer_or_batch: Trainer | TensorDictBase, sub_batch: TensorDictBase | None = None
    ) -> TensorDictBase:
        """One TD3 optimisation step.

        Called as ``step(batch)`` from a plain loop or ``step(trainer, batch)`` by
        a torchrl ``Trainer``.

        Raises:
            NonFiniteLossError: a loss was NaN/inf (with ``check_finite``); nothing
                was stepped for it.
            ValueError: a Trainer option or hook point the step cannot honour, or a
                batch from a prioritized sampler whose buffer is unknown.
        """
        if sub_batch is None:
            trainer, batch = None, trainer_or_batch
        else:
            trainer, batch = trainer_or_batch, sub_batch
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
        contract.clip_gradients_(self.critic_optimizer, plan)
        self.critic_optimizer.step()
        self.critic_optimizer.zero_grad(set_to_none=True)
        for scheduler in self.critic_schedulers:
            scheduler.step()

        if step % self.policy_delay == 0:
            a_loss, _ = self._loss_and_grads("actor", batch, step, manual)
            contract.clip_gradients_(self.actor_optimizer, plan)
            self.actor_optimizer.step()
            self.actor_optimizer.zero_grad(set_to_none=True)
            for scheduler in self.actor_schedulers:
                scheduler.step()
            # Targets move only after an actor step (TD3 paper, author code).
            self.target_updater.step()
            self.num_actor_updates += 1
            self._last_actor_loss = a_loss.detach()
        self.num_updates = step

        actor_out = self._last_actor_loss if self._last_actor_loss is not None else torch.zeros_like(q_loss.detach())
        return TensorDict({"loss_qvalue": q_loss.detach(), "loss_actor": actor_out}, batch_size=[])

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
