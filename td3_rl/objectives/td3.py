"""The TD3 loss as a TorchRL ``LossModule``: clipped double-Q targets, target smoothing.

A drop-in for ``torchrl.objectives.TD3Loss`` (torchrl 0.15): same constructor, methods,
parameter attributes and output keys, so TorchRL's ``SoftUpdate``,
``TD3OptimizationStepper`` and prioritized replay buffers work with it unchanged.
Where TorchRL departs from the paper, we follow the paper: the critic loss defaults
to ``"l2"`` (TorchRL: ``"smooth_l1"``); the smoothing noise is scaled by the action
half-range; the extra critics start as fresh layers; the actor loss evaluates only ``Q1``
(its ``state_action_value_actor`` is ``[B]``, TorchRL's every critic's ``[N, B]``).

The math (Fujimoto et al., 2018), with ``scale = (high − low) / 2``::

    ã = clip(π'(s') + clip(σ·ε, −c, c)·scale, low, high),   ε ~ N(0, I)
    y = r + γ·(1 − terminated)·min_i Q'_i(s', ã)             (no gradient through y)
    loss_qvalue = Σ_i mean_batch (Q_i(s, a) − y)²
    loss_actor  = −mean_batch Q_1(s, π(s))                   (gradient into the actor only)

Truncation (a time limit) is not terminal: only ``("next", "terminated")`` stops
the bootstrap. The networks are called by
:class:`~td3_rl.objectives.network_calls.TensorDictCalls` or, for plain MLPs without
hooks, by private fused programs that compute the same numbers faster.

Example:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> from torchrl.data import Bounded
    >>> from td3_rl import TD3Loss, make_actor, make_critic
    >>> spec = Bounded(low=-1.0, high=1.0, shape=(2,))
    >>> actor, critic = make_actor(spec, 4, hidden_sizes=(16,)), make_critic(spec, 4, hidden_sizes=(16,))
    >>> loss = TD3Loss(actor, critic, action_spec=spec)
    >>> batch = TensorDict({
    ...     "observation": torch.randn(8, 4), "action": torch.rand(8, 2) * 2 - 1,
    ...     "next": {"observation": torch.randn(8, 4), "reward": torch.randn(8, 1),
    ...              "done": torch.zeros(8, 1, dtype=torch.bool),
    ...              "terminated": torch.zeros(8, 1, dtype=torch.bool)},
    ... }, batch_size=[8])
    >>> loss_q, meta = loss.value_loss(batch)
    >>> meta["td_error"].shape
    torch.Size([2, 8])
    >>> loss_pi, _ = loss.actor_loss(batch)
    >>> out = loss(batch)
    >>> sorted(k for k in out.keys() if k.startswith("loss_"))
    ['loss_actor', 'loss_qvalue']
"""

from __future__ import annotations

import copy
from dataclasses import dataclass
from typing import Any

import torch
import torch.nn.functional as F
from tensordict import TensorDict, TensorDictBase, TensorDictParams
from tensordict.nn import TensorDictModule, dispatch
from tensordict.utils import NestedKey, unravel_key
from torch import nn
from torchrl.data import Composite, TensorSpec
from torchrl.objectives.common import LossModule
from torchrl.objectives.utils import ValueEstimators, dispatch_value_estimator
from torchrl.objectives.value import TD0Estimator

from td3_rl._fast.fused_calls import FusedCalls
from td3_rl.modules.networks import action_bounds, ensemble_members
from td3_rl.objectives.compile import CompiledCopies, compile_losses
from td3_rl.objectives.network_calls import TensorDictCalls

__all__ = ["TD3Loss", "distance"]

_LOSS_FUNCTIONS = ("l2", "l1", "smooth_l1")


def distance(pred: torch.Tensor, target: torch.Tensor, kind: str) -> torch.Tensor:
    """Element-wise critic loss term: ``"l2"`` (squared), ``"l1"`` or ``"smooth_l1"``."""
    if kind == "l2":
        return (pred - target).square()
    if kind == "l1":
        return (pred - target).abs()
    return F.smooth_l1_loss(pred, target.expand_as(pred), reduction="none")


def _fresh_copy(module: nn.Module) -> nn.Module:
    """A deep copy with every layer re-initialised by its own ``reset_parameters``."""
    clone = copy.deepcopy(module)
    for m in clone.modules():
        reset = getattr(m, "reset_parameters", None)
        if callable(reset) and m is not clone:
            reset()
    return clone


def _critic_list(qvalue_network: Any, num_qvalue_nets: int) -> list[nn.Module]:
    """The ``num_qvalue_nets`` critics: a list as given, an ensemble's members, or copies of one."""
    members = ensemble_members(qvalue_network) if isinstance(qvalue_network, TensorDictModule) else None
    if members is not None and len(members) != num_qvalue_nets:
        raise ValueError(
            f"the critic ensemble has {len(members)} members but num_qvalue_nets={num_qvalue_nets}: "
            f"pass num_qvalue_nets={len(members)}"
        )
    if members is None and not isinstance(qvalue_network, (list, tuple)):
        return [qvalue_network] + [_fresh_copy(qvalue_network) for _ in range(num_qvalue_nets - 1)]
    critics = list(qvalue_network) if members is None else members
    if len(critics) != num_qvalue_nets:
        raise ValueError(f"got {len(critics)} critics but num_qvalue_nets={num_qvalue_nets}")
    return critics


class TD3Loss(CompiledCopies, LossModule):
    """TD3's critic and actor losses over a batch of flat transitions.

    Args:
        actor_network: deterministic policy writing the action key (another key needs
            ``set_keys(action=...)`` before the first loss, as in TorchRL).
        qvalue_network: one critic ``(observation, action) -> state_action_value``
            (copy 0 keeps its weights, the other copies start fresh), a list of
            ``num_qvalue_nets`` critics, or a critic ensemble
            (:func:`~td3_rl.modules.networks.make_critic_ensemble`), whose members become the critics.

    Keyword Args:
        action_spec: a Bounded action spec, or a Composite holding it under the action
            key (or the one actor ``out_keys`` entry it holds). Exactly one of
            ``action_spec`` and ``bounds`` is required.
        bounds: ``(low, high)``, scalars or per-dimension sequences/tensors.
        num_qvalue_nets: number of critics N >= 1; the target takes the min over all N.
        policy_noise: σ of the target smoothing noise, in half-ranges (paper 0.2).
        noise_clip: c, the clip of that noise, in half-ranges (paper 0.5).
        loss_function: ``"l2"`` (default, the paper's MSE), ``"l1"`` or ``"smooth_l1"``.
        delay_actor, delay_qvalue: keep a target actor / target critics (default True).
        gamma: discount, shorthand for ``make_value_estimator(TD0, gamma=gamma)`` (default 0.99).
        priority_key: refused, as in TorchRL: use ``set_keys(priority=...)``.
        separate_losses: keep parameters shared with the actor out of the critic loss.
        reduction: ``"mean"`` (default), ``"sum"`` or ``"none"``.
        deactivate_vmap: reference calls only: loop over the critics instead of ``torch.vmap``.
        use_prioritized_weights: ``"auto"`` weights the critic loss by ``priority_weight``
            when the batch carries it; ``False`` never does.
        fast_path: use the fused MLP backend when the networks allow it (default True).
        matmul_dtype: ``torch.bfloat16`` runs the hidden layers' matrix products in bf16 on
            casts of the fp32 parameters (needs the fast backend); default fp32.
    """

    @dataclass
    class _AcceptedKeys:
        """Tensordict keys the loss reads and writes; change them with ``set_keys``.

        ``reward``, ``done`` and ``terminated`` are read under ``"next"``; ``forward``
        writes the TD error to ``priority``.
        """

        action: NestedKey = "action"
        state_action_value: NestedKey = "state_action_value"
        priority: NestedKey = "td_error"
        reward: NestedKey = "reward"
        done: NestedKey = "done"
        terminated: NestedKey = "terminated"
        priority_weight: NestedKey = "priority_weight"

    tensor_keys: _AcceptedKeys
    default_keys = _AcceptedKeys
    default_value_estimator = ValueEstimators.TD0
    SUPPORTED_VALUE_ESTIMATORS = (ValueEstimators.TD0, ValueEstimators.TD1, ValueEstimators.TDLambda)
    out_keys = [
        "loss_actor",
        "loss_qvalue",
        "pred_value",
        "state_action_value_actor",
        "next_state_value",
        "target_value",
    ]

    actor_network: TensorDictModule
    qvalue_network: TensorDictModule
    actor_network_params: TensorDictParams
    qvalue_network_params: TensorDictParams
    target_actor_network_params: TensorDictParams
    target_qvalue_network_params: TensorDictParams

    def __init__(
        self,
        actor_network: TensorDictModule,
        qvalue_network: TensorDictModule | list[TensorDictModule],
        *,
        action_spec: TensorSpec | None = None,
        bounds: tuple[Any, Any] | None = None,
        num_qvalue_nets: int = 2,
        policy_noise: float = 0.2,
        noise_clip: float = 0.5,
        loss_function: str = "l2",
        delay_actor: bool = True,
        delay_qvalue: bool = True,
        gamma: float | None = None,
        priority_key: str | None = None,
        separate_losses: bool = False,
        reduction: str | None = None,
        deactivate_vmap: bool = False,
        use_prioritized_weights: str | bool = "auto",
        fast_path: bool = True,
        matmul_dtype: torch.dtype | None = None,
    ) -> None:
        reduction = "mean" if reduction is None else reduction
        _check_arguments(num_qvalue_nets, policy_noise, noise_clip, loss_function, reduction, matmul_dtype)
        _check_actor_and_bounds(actor_network, action_spec, bounds)
        super().__init__()
        self.use_prioritized_weights = use_prioritized_weights
        self._losses_compiled = False  # set by compile_losses
        self._in_keys = None
        self._set_deprecated_ctor_keys(priority=priority_key)
        self._composite_spec = action_spec if isinstance(action_spec, Composite) else None
        low, high = _bounds(action_spec, bounds, self.tensor_keys.action, actor_network.out_keys)
        self.delay_actor, self.delay_qvalue = delay_actor, delay_qvalue
        self.deactivate_vmap = deactivate_vmap
        self.num_qvalue_nets = num_qvalue_nets
        self.policy_noise, self.noise_clip = float(policy_noise), float(noise_clip)
        self.loss_function, self.reduction = loss_function, reduction

        self.convert_to_functional(actor_network, "actor_network", create_target_params=delay_actor)
        critics = _critic_list(qvalue_network, num_qvalue_nets)
        compare = list(actor_network.parameters()) if separate_losses else None
        self.convert_to_functional(
            critics, "qvalue_network", num_qvalue_nets, create_target_params=delay_qvalue, compare_against=compare
        )
        self.qvalue_network_params = _as_leaves(self.qvalue_network_params)
        self._set_bounds(low, high, next(iter(self.actor_network_params.values(True, True))).device)
        self._follow_bounds_on_load()

        # The backends: reference calls always, fused programs when the networks allow.
        self._matmul_dtype = None if matmul_dtype in (None, torch.float32) else matmul_dtype
        self._reference_calls = TensorDictCalls(self)
        self._fused_calls = FusedCalls.build(self, self._matmul_dtype) if fast_path else None
        if self._matmul_dtype is not None and self._fused_calls is None:
            raise ValueError(
                f"matmul_dtype={matmul_dtype} needs the fast backend: plain MLP actor and critic "
                "(td3_rl.make_actor / make_critic, torchrl.modules.MLP or nn.Sequential of Linear layers) "
                "and fast_path=True"
            )
        if gamma is not None:
            self.make_value_estimator(ValueEstimators.TD0, gamma=gamma)

    def td_target(self, tensordict: TensorDictBase) -> tuple[torch.Tensor, torch.Tensor]:
        """``y = r + γ (1 − terminated) min_i Q'_i(s', ã)``, ã the smoothed target action.

        Returns:
            ``(y, min_i Q'_i(s', ã))``, both ``[*batch]`` and without a graph.
        """
        calls, keys, next_td = self.calls, self.tensor_keys, tensordict.get("next")
        act = tensordict.get(keys.action)
        # Drawn first, with the action's shape, so a seeded run is reproducible.
        eps = torch.randn(act.reshape(-1, act.shape[-1]).shape, dtype=self.action_scale.dtype, device=act.device)
        with torch.no_grad():
            # Target policy smoothing: clipped noise, scaled to the action range.
            noise = (eps * self.policy_noise).clamp_(-self.noise_clip, self.noise_clip).mul_(self.action_scale)
            next_action = calls.actor(self.target_actor_network_params, next_td)
            next_action = torch.clamp(next_action + noise, self.min_action, self.max_action)
            # Clipped double-Q: the min over every target critic.
            q_next = calls.critics(self.target_qvalue_network_params, next_td, next_action)
            next_value = q_next.min(0).values if q_next.shape[0] > 1 else q_next[0]  # [B, 1]
            return self._bootstrap(tensordict, next_value), next_value.reshape(tensordict.batch_size)

    def _bootstrap(self, tensordict: TensorDictBase, next_value: torch.Tensor) -> torch.Tensor:
        """``r + γ (1 − terminated) next_value``; truncation (a time limit) bootstraps."""
        reward = tensordict.get(("next", self.tensor_keys.reward))
        gamma = self._plain_td0_gamma(tensordict)
        if gamma is None:  # TD(λ), TD(1), or a TD(0) with options: the value estimator
            td = tensordict.clone(False)
            td.set(
                unravel_key(("next", self.tensor_keys.state_action_value)), next_value.reshape(*reward.shape[:-1], 1)
            )
            return self.value_estimator.value_estimate(td).reshape(reward.shape[:-1])
        terminated = tensordict.get(("next", self.tensor_keys.terminated), None)
        if terminated is None:
            terminated = tensordict.get(("next", self.tensor_keys.done))
        not_term = (~terminated.bool()).reshape(next_value.shape)
        return (reward.reshape(next_value.shape) + (gamma * not_term) * next_value).reshape(reward.shape[:-1])

    def value_loss(self, tensordict: TensorDictBase) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """Critic loss ``Σ_i mean (Q_i(s, a) − y)²``, and metadata: ``td_error`` and ``pred_value``
        ``[N, *batch]`` (squared error per critic, TorchRL's convention), ``target_value``,
        ``next_state_value``."""
        batch_shape = tensordict.batch_size
        target, next_value = self.td_target(tensordict)
        target = target.reshape(-1)
        act = tensordict.get(self.tensor_keys.action)
        q = self.calls.critics(self.qvalue_network_params, tensordict, act.reshape(-1, act.shape[-1]))
        q = q.squeeze(-1)  # [N, B]
        loss = self.critic_loss(q, target, tensordict)
        with torch.no_grad():
            td_error = (q - target).square()
        return loss, self.value_metadata(q.detach(), td_error, target, next_value, batch_shape)

    def actor_loss(self, tensordict: TensorDictBase) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """Actor loss ``−mean Q_1(s, π(s))``, and ``state_action_value_actor``; the critics get no gradient."""
        action = self.calls.actor(self.actor_network_params, tensordict)
        q1 = self.calls.first_critic(self.qvalue_network_params, tensordict, action)
        q1 = q1.squeeze(-1).reshape(tensordict.batch_size)
        return self.reduce(-q1, tensordict), {"state_action_value_actor": q1.detach()}

    @dispatch
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Both losses; writes the max-over-critics TD error to the priority key."""
        loss_actor, meta_actor = self.actor_loss(tensordict)
        loss_qvalue, meta_value = self.value_loss(tensordict)
        tensordict.set(self.tensor_keys.priority, meta_value.pop("td_error").max(0).values)
        return TensorDict(loss_actor=loss_actor, loss_qvalue=loss_qvalue, **meta_actor, **meta_value)

    @property
    def calls(self) -> TensorDictCalls | FusedCalls:
        """The network calls this loss uses now: fused when usable, else the reference."""
        fused = self._fused_calls
        if fused is not None and fused.usable():
            return fused
        if self._matmul_dtype is not None:
            why = fused.unusable_reason() if fused is not None else "no fused programs were built"
            raise RuntimeError(f"matmul_dtype={self._matmul_dtype} needs the fast backend, which is off now: {why}")
        self._reference_calls.check_keys()
        return self._reference_calls

    def critic_loss(self, q: torch.Tensor, target: torch.Tensor, tensordict: TensorDictBase) -> torch.Tensor:
        """``Σ_i`` of the distance between ``q`` ``[N, B]`` and ``target`` ``[B]``, reduced."""
        return self.reduce(distance(q, target, self.loss_function).sum(0).reshape(tensordict.batch_size), tensordict)

    def reduce(self, per_sample: torch.Tensor, tensordict: TensorDictBase) -> torch.Tensor:
        """Weight ``per_sample`` ``[*batch]`` by priority weights (if any), mask, and reduce."""
        weights = self._maybe_get_priority_weight(tensordict)
        return self._reduce_loss(per_sample, tensordict=tensordict, weights=weights)

    def plain_reduction_scale(self, tensordict: TensorDictBase) -> float | None:
        """``1/B`` (mean) or 1 (sum) when :meth:`reduce` is a plain mean or sum, else None."""
        if self.reduction == "none" or self._maybe_get_priority_weight(tensordict) is not None:
            return None
        if any(tensordict.get(k, None) is not None for k in self._loss_mask_keys()):
            return None
        return 1.0 / tensordict.numel() if self.reduction == "mean" else 1.0

    @staticmethod
    def value_metadata(q, td_error, target, next_value, batch_shape) -> dict[str, torch.Tensor]:
        """:meth:`value_loss`'s metadata from ``[N, B]`` predictions and errors."""
        n = q.shape[0]
        return {
            "td_error": td_error.reshape(n, *batch_shape),
            "next_state_value": next_value.reshape(batch_shape),
            "pred_value": q.reshape(n, *batch_shape),
            "target_value": target.reshape(batch_shape),
        }

    def _set_bounds(self, low: torch.Tensor, high: torch.Tensor, device: torch.device) -> None:
        self.register_buffer("max_action", high.to(device))
        self.register_buffer("min_action", low.to(device))
        self.register_buffer("action_scale", ((high - low) / 2).to(device), persistent=False)

    def _follow_bounds_on_load(self) -> None:
        """action_scale follows from the loaded bounds, so state dicts hold TorchRL's keys (either way)."""
        self.register_load_state_dict_pre_hook(_drop_action_scale)
        self.register_load_state_dict_post_hook(_rescale)

    @property
    def matmul_dtype(self) -> torch.dtype:
        """The dtype of the hidden layers' matrix products (``torch.float32`` unless set)."""
        return torch.float32 if self._matmul_dtype is None else self._matmul_dtype

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        spec, key = self._composite_spec, unravel_key(self.tensor_keys.action)
        if kwargs.get("action") is not None and spec is not None and key in spec.keys(True, True):
            self._set_bounds(*action_bounds(spec, key), self.max_action.device)
        if self._value_estimator is not None:
            self._value_estimator.set_keys(**_estimator_keys(self.tensor_keys))
        self._in_keys = None

    @property
    def in_keys(self) -> list[NestedKey]:
        if self._in_keys is None:
            keys, actor_keys = self.tensor_keys, self.actor_network.in_keys
            every = [
                keys.action,
                *[("next", k) for k in (keys.reward, keys.done, keys.terminated)],
                *actor_keys,
                *[("next", k) for k in actor_keys],
                *self.qvalue_network.in_keys,
            ]
            self._in_keys = list(dict.fromkeys(unravel_key(k) for k in every))
        return self._in_keys

    @in_keys.setter
    def in_keys(self, values: list[NestedKey]) -> None:
        self._in_keys = values

    def make_value_estimator(self, value_type: ValueEstimators | None = None, **hyperparams) -> TD3Loss:
        """Choose how targets are built: TD0 (default, γ = 0.99), TD1 or TDLambda."""
        value_type, hp = self._prepare_value_estimator_kwargs(value_type, **hyperparams)
        if value_type is None:
            return self
        supported, keys = self.SUPPORTED_VALUE_ESTIMATORS, _estimator_keys(self.tensor_keys)
        dispatch_value_estimator(self, value_type, supported=supported, value_network=None, tensor_keys=keys, **hp)
        return self

    def _plain_td0_gamma(self, tensordict: TensorDictBase) -> torch.Tensor | None:
        """γ when the target is plain TD(0), computed inline; None for the value estimator."""
        est = self.value_estimator
        if type(est) is not TD0Estimator or est.average_rewards:
            return None
        if est.tensor_keys.steps_to_next_obs in tensordict.keys(True):
            return None
        return est.gamma

    def compile_losses(self, **compile_kwargs: Any) -> TD3Loss:
        """``torch.compile`` both losses in place (:func:`~td3_rl.objectives.compile.compile_losses`)."""
        return compile_losses(self, **compile_kwargs)

    @property
    def is_compiled(self) -> bool:
        """Whether :meth:`compile_losses` was called."""
        return self._losses_compiled

    @property
    def losses_are_reference(self) -> bool:
        """Whether both losses are this class's own, uncompiled (else the hand-written gradients are off)."""
        cls = type(self)
        return not self.is_compiled and cls.value_loss is TD3Loss.value_loss and cls.actor_loss is TD3Loss.actor_loss


def _as_leaves(params: TensorDictParams) -> TensorDictParams:
    """With ``num_qvalue_nets=1``, ``TensorDict.from_modules`` returns ``unsqueeze``
    views that an optimizer refuses; make them leaves (N >= 2 already are)."""
    if all(t.is_leaf or not t.requires_grad for t in params.values(True, True)):
        return params
    leaves = params.apply(
        lambda t: nn.Parameter(t.detach().clone()) if t.requires_grad else t.detach().clone(), filter_empty=False
    )
    return TensorDictParams(leaves, no_convert=True)


def _estimator_keys(keys: Any) -> dict[str, NestedKey]:
    """The value estimator's keys (``value``, ``reward``, ``done``, ``terminated``) from the loss's."""
    return {"value": keys.state_action_value, "reward": keys.reward, "done": keys.done, "terminated": keys.terminated}


def _check_arguments(num_qvalue_nets, policy_noise, noise_clip, loss_function, reduction, matmul_dtype) -> None:
    """``ValueError`` for a ``TD3Loss`` setting out of range."""
    if isinstance(num_qvalue_nets, bool) or not isinstance(num_qvalue_nets, int) or num_qvalue_nets < 1:
        raise ValueError(f"num_qvalue_nets must be an int >= 1, got {num_qvalue_nets!r}")
    for name, value in (("noise_clip", noise_clip), ("policy_noise", policy_noise)):
        if not (value >= 0 and value < float("inf")):
            raise ValueError(f"{name} must be a finite number >= 0, got {value}")
    if loss_function not in _LOSS_FUNCTIONS:
        raise ValueError(f"loss_function must be one of {_LOSS_FUNCTIONS}, got {loss_function!r}")
    if reduction not in ("mean", "sum", "none"):
        raise ValueError(f"reduction must be 'mean', 'sum' or 'none', got {reduction!r}")
    if matmul_dtype not in (None, torch.float32, torch.bfloat16, torch.float16):
        raise ValueError(
            f"matmul_dtype must be None, torch.float32, torch.bfloat16 or torch.float16, got {matmul_dtype!r}"
        )


def _check_actor_and_bounds(actor_network, action_spec, bounds) -> None:
    """``TypeError`` for an actor without keys, ``ValueError`` unless exactly one of the bounds' sources is given."""
    if (action_spec is None) == (bounds is None):
        raise ValueError(
            "TD3Loss needs the action bounds: pass exactly one of action_spec= or bounds= "
            f"(got action_spec={action_spec!r}, bounds={bounds!r})"
        )
    if not isinstance(actor_network, TensorDictModule) and not hasattr(actor_network, "out_keys"):
        raise TypeError("actor_network must be a TensorDictModule (with in_keys/out_keys)")


def _drop_action_scale(module: TD3Loss, state_dict: dict, prefix: str, *_: Any) -> None:
    state_dict.pop(prefix + "action_scale", None)  # held by checkpoints written before it followed the bounds


def _rescale(module: TD3Loss, _: Any) -> None:
    with torch.no_grad():
        module.action_scale.copy_((module.max_action - module.min_action) / 2)


def _bounds(action_spec: TensorSpec | None, bounds: tuple[Any, Any] | None, action_key: NestedKey, actor_keys):
    """``(low, high)`` float tensors from a spec or from explicit bounds.

    A Composite spec without the action key is read at the one key of the actor's
    ``out_keys`` that it holds (the loss's keys cannot be set before construction).
    """
    if isinstance(action_spec, Composite) and unravel_key(action_key) not in action_spec.keys(True, True):
        found = [k for k in map(unravel_key, actor_keys) if k in action_spec.keys(True, True)]
        if len(found) != 1:
            raise ValueError(
                f"action_spec holds no {action_key!r} entry and the actor writes {list(actor_keys)}: "
                "pass the action's own spec (action_spec=spec[<action key>]) or bounds=(low, high)"
            )
        action_key = found[0]
    if action_spec is not None:
        return action_bounds(action_spec, action_key)
    low, high = (torch.as_tensor(b, dtype=torch.float32) for b in bounds)
    low, high = torch.broadcast_tensors(low, high)
    if (low > high).any():
        raise ValueError("bounds: low must be <= high")
    if not (torch.isfinite(low).all() and torch.isfinite(high).all()):
        raise ValueError("bounds must be finite")
    return low, high
