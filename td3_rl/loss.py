"""The TD3 loss as a TorchRL ``LossModule``: clipped double-Q targets, target smoothing.

A drop-in for ``torchrl.objectives.TD3Loss`` (torchrl 0.15): same constructor, same
methods (``value_loss``, ``actor_loss``, ``forward``, ``make_value_estimator``,
``set_keys``), same parameter attributes (``actor_network_params``,
``qvalue_network_params``, ``target_*_params``) and output keys, so TorchRL's
``SoftUpdate``, ``TD3OptimizationStepper`` and prioritized replay buffers work with
it unchanged. Where TorchRL departs from the paper, we follow the paper:

* the critic loss defaults to ``"l2"`` (the paper's MSE; TorchRL: ``"smooth_l1"``);
* the smoothing noise is scaled per dimension by the action half-range
  ``(high − low) / 2`` (TorchRL adds it unscaled), so any Bounded action space works;
* the extra critics are initialised like fresh ``nn.Linear`` layers (TorchRL
  resamples them uniformly between the min and max of the first critic's weights);
* the actor loss evaluates only ``Q1`` (TorchRL evaluates all N and keeps the first).

The math (Fujimoto et al., 2018), with ``scale = (high − low) / 2``::

    ã = clip(π'(s') + clip(σ·ε, −c, c)·scale, low, high),   ε ~ N(0, I)
    y = r + γ·(1 − terminated)·min_i Q'_i(s', ã)             (no gradient through y)
    loss_qvalue = Σ_i mean_batch (Q_i(s, a) − y)²
    loss_actor  = −mean_batch Q_1(s, π(s))                   (gradient into the actor only)

Truncation (a time limit) is not terminal: only ``("next", "terminated")`` stops
the bootstrap.

When both networks are plain MLPs (our builders, ``torchrl.modules.MLP``, an
``nn.Sequential`` of Linear + activations) the loss runs a fused fast path straight
on the parameter tensors (see :mod:`td3_rl.fused_mlp`); any other TensorDictModule
goes through the generic path (``torch.vmap`` over the stacked critic parameters).
Both compute the same numbers. On the fast path, ``value_loss_with_grads`` and
``actor_loss_with_grads`` also compute each loss *and* its gradients in one pass
with a hand-written backward (:mod:`td3_rl.manual_grad`), without an autograd
graph; :class:`~td3_rl.hooks.DelayedUpdateHook` uses them when they are available
(``has_manual_grads``).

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
from tensordict.utils import NestedKey
from torch import nn
from torchrl.data import TensorSpec
from torchrl.objectives.common import LossModule
from torchrl.objectives.utils import ValueEstimators, dispatch_value_estimator
from torchrl.objectives.value import TD0Estimator

from td3_rl import manual_grad
from td3_rl.fused_mlp import MLPProgram
from td3_rl.networks import action_bounds
from td3_rl.workspace import Workspace

__all__ = ["TD3Loss"]

_LOSS_FUNCTIONS = ("l2", "l1", "smooth_l1")
_PARAM_NAMES = (
    "actor_network_params",
    "qvalue_network_params",
    "target_actor_network_params",
    "target_qvalue_network_params",
)


def _distance(pred: torch.Tensor, target: torch.Tensor, kind: str) -> torch.Tensor:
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


class TD3Loss(LossModule):
    """TD3's critic and actor losses over a batch of flat transitions.

    Args:
        actor_network: deterministic policy; reads its ``in_keys`` and writes the
            action key.
        qvalue_network: one critic ``(observation, action) -> state_action_value``,
            copied ``num_qvalue_nets`` times (copy 0 keeps its weights, the others
            are freshly initialised), or a list of ``num_qvalue_nets`` critics.

    Keyword Args:
        action_spec: a Bounded action spec giving the bounds. Exactly one of
            ``action_spec`` and ``bounds`` is required.
        bounds: ``(low, high)``, scalars or per-dimension sequences/tensors.
        num_qvalue_nets: number of critics N >= 1 (2 = TD3; 1 = DDPG-style target).
            The target takes the min over all N; the actor uses the first.
        policy_noise: σ of the target smoothing noise, in half-ranges (paper 0.2).
        noise_clip: c, the clip of that noise, in half-ranges (paper 0.5).
        loss_function: ``"l2"`` (default, the paper's MSE), ``"l1"`` or ``"smooth_l1"``.
        delay_actor: keep a target actor (default True).
        delay_qvalue: keep target critics (default True).
        gamma: discount; shorthand for ``make_value_estimator(TD0, gamma=gamma)``.
            Default TD(0) with γ = 0.99.
        priority_key: deprecated alias of ``set_keys(priority=...)``.
        separate_losses: when actor and critic share parameters, keep the shared
            ones out of the critic loss (as in TorchRL).
        reduction: ``"mean"`` (default), ``"sum"`` or ``"none"``.
        deactivate_vmap: generic path only: loop instead of ``torch.vmap``.
        use_prioritized_weights: ``"auto"`` (default) weights the critic loss by
            ``priority_weight`` when the batch carries it; ``False`` never does.
        fast_path: use the fused MLP path when the networks allow it (default True).
        matmul_dtype: ``None``/``torch.float32`` (default): everything in fp32.
            ``torch.bfloat16``: the hidden layers' matrix products run in bf16 (the
            AMX units of recent x86 CPUs, tensor cores on GPUs) on casts of the fp32
            parameters, which stay the optimizer's master weights; every network's
            output layer, the target ``y`` and the losses stay fp32. Needs the fast
            path. Measured in docs/benchmarks.md and docs/results.md.

    Raises:
        ValueError: on missing or contradictory bounds, ``noise_clip < 0``,
            ``policy_noise < 0``, ``num_qvalue_nets < 1``, an unknown loss function,
            or an actor that does not write the action key; a ``matmul_dtype`` other
            than fp32/bf16/fp16, or one without the fast path.
    """

    @dataclass
    class _AcceptedKeys:
        """Tensordict keys the loss reads and writes; change them with ``set_keys``.

        Attributes:
            action: the action in the batch (and written by the actor). ``"action"``.
            state_action_value: written by the critic. ``"state_action_value"``.
            priority: where ``forward`` writes the TD error for prioritized replay.
                ``"td_error"``.
            reward: under ``"next"``. ``"reward"``.
            done: under ``"next"``. ``"done"``.
            terminated: under ``"next"``; stops the bootstrap. ``"terminated"``.
            priority_weight: importance weights from a prioritized sampler.
                ``"priority_weight"``.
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
        if not isinstance(num_qvalue_nets, int) or num_qvalue_nets < 1:
            raise ValueError(f"num_qvalue_nets must be an int >= 1, got {num_qvalue_nets!r}")
        if not noise_clip >= 0:
            raise ValueError(f"noise_clip must be >= 0, got {noise_clip}")
        if not policy_noise >= 0:
            raise ValueError(f"policy_noise must be >= 0, got {policy_noise}")
        if loss_function not in _LOSS_FUNCTIONS:
            raise ValueError(f"loss_function must be one of {_LOSS_FUNCTIONS}, got {loss_function!r}")
        reduction = "mean" if reduction is None else reduction
        if reduction not in ("mean", "sum", "none"):
            raise ValueError(f"reduction must be 'mean', 'sum' or 'none', got {reduction!r}")
        if (action_spec is None) == (bounds is None):
            raise ValueError(
                "TD3Loss needs the action bounds: pass exactly one of action_spec= or bounds= "
                f"(got action_spec={action_spec!r}, bounds={bounds!r})"
            )
        if not isinstance(actor_network, TensorDictModule) and not hasattr(actor_network, "out_keys"):
            raise TypeError("actor_network must be a TensorDictModule (with in_keys/out_keys)")
        super().__init__()
        self.use_prioritized_weights = use_prioritized_weights
        self._in_keys = None
        self._set_deprecated_ctor_keys(priority=priority_key)
        if self.tensor_keys.action not in actor_network.out_keys:
            raise ValueError(
                f"actor_network must write the action key {self.tensor_keys.action!r}, "
                f"but its out_keys are {actor_network.out_keys}"
            )

        if action_spec is not None:
            low, high = action_bounds(action_spec, self.tensor_keys.action)
        else:
            low, high = (torch.as_tensor(b, dtype=torch.float32) for b in bounds)
            low, high = torch.broadcast_tensors(low, high)
            if (low > high).any():
                raise ValueError("bounds: low must be <= high")
        self.delay_actor = delay_actor
        self.delay_qvalue = delay_qvalue
        self.deactivate_vmap = deactivate_vmap
        self.num_qvalue_nets = num_qvalue_nets
        self.policy_noise = float(policy_noise)
        self.noise_clip = float(noise_clip)
        self.loss_function = loss_function
        self.reduction = reduction

        self.convert_to_functional(actor_network, "actor_network", create_target_params=delay_actor)
        if isinstance(qvalue_network, (list, tuple)):
            critics = list(qvalue_network)
            if len(critics) != num_qvalue_nets:
                raise ValueError(f"got {len(critics)} critics but num_qvalue_nets={num_qvalue_nets}")
        else:
            critics = [qvalue_network] + [_fresh_copy(qvalue_network) for _ in range(num_qvalue_nets - 1)]
        compare = list(actor_network.parameters()) if separate_losses else None
        self.convert_to_functional(
            critics,
            "qvalue_network",
            num_qvalue_nets,
            create_target_params=delay_qvalue,
            compare_against=compare,
        )
        self._make_critic_params_leaves()
        device = next(iter(self.actor_network_params.values(True, True))).device
        self.register_buffer("max_action", high.to(device))
        self.register_buffer("min_action", low.to(device))
        self.register_buffer("action_scale", ((high - low) / 2).to(device))

        self._use_fast_path = fast_path
        self._actor_program = MLPProgram.from_module(self.actor_network) if fast_path else None
        self._qvalue_program = MLPProgram.from_module(self.qvalue_network) if fast_path else None
        if matmul_dtype not in (None, torch.float32, torch.bfloat16, torch.float16):
            raise ValueError(f"matmul_dtype must be None, torch.float32, torch.bfloat16 or torch.float16, got {matmul_dtype!r}")
        self._matmul_dtype = None if matmul_dtype in (None, torch.float32) else matmul_dtype
        # Reused hidden-layer buffers, one workspace per network pass of the fast path
        # (td3_rl/workspace.py): an update then allocates far less. They make the fast
        # path's calls on one loss not thread-safe, as gradients in .grad already are.
        self._workspaces = {name: Workspace() for name in ("target_actor", "target_q", "q", "actor", "q1")}
        if self._matmul_dtype is not None and (self._actor_program is None or self._qvalue_program is None):
            raise ValueError(
                f"matmul_dtype={matmul_dtype} needs the fast path: plain MLP actor and critic "
                "(td3_rl.make_actor / make_critic, torchrl.modules.MLP or nn.Sequential of Linear layers) "
                "and fast_path=True"
            )
        if gamma is not None:
            self.make_value_estimator(ValueEstimators.TD0, gamma=gamma)

    def _make_critic_params_leaves(self) -> None:
        """Stacking a single critic yields views of its parameters, not leaves: make them leaves.

        With ``num_qvalue_nets=1``, ``TensorDict.from_modules`` returns ``unsqueeze``
        views that an optimizer refuses; N >= 2 already gives fresh stacked Parameters.
        """
        params = self.qvalue_network_params
        if all(t.is_leaf or not t.requires_grad for t in params.values(True, True)):
            return
        leaves = params.apply(
            lambda t: nn.Parameter(t.detach().clone()) if t.requires_grad else t.detach().clone(),
            filter_empty=False,
        )
        self.qvalue_network_params = TensorDictParams(leaves, no_convert=True)

    # ------------------------------------------------------------------ keys
    def _forward_value_estimator_keys(self, **kwargs) -> None:
        if self._value_estimator is not None:
            self._value_estimator.set_keys(
                value=self.tensor_keys.state_action_value,
                reward=self.tensor_keys.reward,
                done=self.tensor_keys.done,
                terminated=self.tensor_keys.terminated,
            )
        self._in_keys = None

    @property
    def in_keys(self) -> list[NestedKey]:
        if self._in_keys is None:
            keys = [
                self.tensor_keys.action,
                ("next", self.tensor_keys.reward),
                ("next", self.tensor_keys.done),
                ("next", self.tensor_keys.terminated),
                *self.actor_network.in_keys,
                *[("next", k) for k in self.actor_network.in_keys],
                *self.qvalue_network.in_keys,
            ]
            self._in_keys = list(dict.fromkeys(keys))
        return self._in_keys

    @in_keys.setter
    def in_keys(self, values: list[NestedKey]) -> None:
        self._in_keys = values

    # -------------------------------------------------------- value estimator
    def make_value_estimator(self, value_type: ValueEstimators | None = None, **hyperparams) -> "TD3Loss":
        """Choose how targets are built: TD0 (default, γ = 0.99), TD1 or TDLambda."""
        value_type, hp = self._prepare_value_estimator_kwargs(value_type, **hyperparams)
        if value_type is None:
            return self
        dispatch_value_estimator(
            self,
            value_type,
            supported=self.SUPPORTED_VALUE_ESTIMATORS,
            tensor_keys={
                "value": self.tensor_keys.state_action_value,
                "reward": self.tensor_keys.reward,
                "done": self.tensor_keys.done,
                "terminated": self.tensor_keys.terminated,
            },
            value_network=None,
            **hp,
        )
        return self

    def _fast_gamma(self, tensordict: TensorDictBase) -> torch.Tensor | None:
        """γ when the target is plain TD(0) we can compute inline, else None."""
        est = self.value_estimator
        if type(est) is not TD0Estimator or est.average_rewards:
            return None
        if est.tensor_keys.steps_to_next_obs in tensordict.keys(True):
            return None
        return est.gamma

    def _target_value(self, tensordict: TensorDictBase, next_value: torch.Tensor) -> torch.Tensor:
        """``y`` of shape ``[*batch]`` from the min target value ``[*batch, 1]``."""
        gamma = self._fast_gamma(tensordict)
        reward = tensordict.get(("next", self.tensor_keys.reward))
        if gamma is not None:
            terminated = tensordict.get(("next", self.tensor_keys.terminated), None)
            if terminated is None:
                terminated = tensordict.get(("next", self.tensor_keys.done))
            not_term = (~terminated.bool()).reshape(next_value.shape)
            y = reward.reshape(next_value.shape) + (gamma * not_term) * next_value
            return y.squeeze(-1)
        td = tensordict.clone(False)
        td.set(("next", self.tensor_keys.state_action_value), next_value.reshape(*reward.shape[:-1], 1))
        return self.value_estimator.value_estimate(td).reshape(reward.shape[:-1])

    # ------------------------------------------------------------ networks
    @property
    def matmul_dtype(self) -> torch.dtype:
        """The dtype of the hidden layers' matrix products (``torch.float32`` unless set)."""
        return torch.float32 if self._matmul_dtype is None else self._matmul_dtype

    def compile_losses(self, **compile_kwargs: Any) -> "TD3Loss":
        """``torch.compile`` :meth:`value_loss` and :meth:`actor_loss` of this loss, in place.

        The matrix products stay library calls; what compiling buys is the fused
        element-wise work around them (noise, clamps, target, ReLU backward, the loss
        terms) in forward and backward. On this project's 2-core CPU it measured 1.07x
        on the update (``benchmarks/bench_update.py --probes``) and nothing on whole
        training steps (docs/benchmarks.md), so the trainer does not use it. The first
        call of each loss compiles (tens of seconds on a CPU); a new batch size
        compiles again. The smoothing noise is drawn by torch's own generator
        (inductor's ``fallback_random``), so a seeded compiled run draws the same
        noise as an eager one.

        Args:
            compile_kwargs: passed to ``torch.compile`` (default ``dynamic=False``;
                ``options`` are merged with ``fallback_random=True``).

        Returns:
            ``self``.

        Example:
            >>> import torch
            >>> from torchrl.data import Bounded
            >>> from td3_rl import make_actor, make_critic
            >>> spec = Bounded(-1.0, 1.0, shape=(1,))
            >>> loss = TD3Loss(make_actor(spec, 3, hidden_sizes=(8,)), make_critic(spec, 3, hidden_sizes=(8,)),
            ...                action_spec=spec).compile_losses()
            >>> loss.is_compiled
            True
        """
        options = {"fallback_random": True, **compile_kwargs.pop("options", {})}
        compile_kwargs.setdefault("dynamic", False)
        # The class's methods, not self.value_loss: a second call must not compile a compiled function.
        eager_value, eager_actor = type(self).value_loss.__get__(self), type(self).actor_loss.__get__(self)
        self.value_loss = torch.compile(eager_value, options=options, **compile_kwargs)
        self.actor_loss = torch.compile(eager_actor, options=options, **compile_kwargs)
        self._losses_compiled = True
        return self

    @property
    def is_compiled(self) -> bool:
        """Whether :meth:`compile_losses` was called."""
        return getattr(self, "_losses_compiled", False)

    def _fast(self) -> bool:
        fast = (
            self._actor_program is not None
            and self._qvalue_program is not None
            and self.actor_network.out_keys == [self.tensor_keys.action]
            and self.tensor_keys.action in self.qvalue_network.in_keys
            and self.qvalue_network.out_keys == [self.tensor_keys.state_action_value]
        )
        if not fast and self._matmul_dtype is not None:
            raise RuntimeError(
                f"matmul_dtype={self._matmul_dtype} needs the fast path, which these keys rule out "
                "(the actor must write only the action key and the critic only the value key)"
            )
        return fast

    @staticmethod
    def _under(prefix: tuple, key: NestedKey) -> tuple:
        return prefix + ((key,) if isinstance(key, str) else tuple(key))

    def _actor_input(self, tensordict: TensorDictBase, prefix: tuple = ()) -> torch.Tensor:
        xs = [tensordict.get(self._under(prefix, k)) for k in self.actor_network.in_keys]
        x = xs[0] if len(xs) == 1 else torch.cat(xs, -1)
        return x.reshape(-1, x.shape[-1])

    def _critic_input(self, tensordict: TensorDictBase, action: torch.Tensor, prefix: tuple = ()) -> torch.Tensor:
        xs = []
        for k in self.qvalue_network.in_keys:
            if k == self.tensor_keys.action:
                xs.append(action)
            else:
                t = tensordict.get(self._under(prefix, k))
                xs.append(t.reshape(-1, t.shape[-1]))
        return xs[0] if len(xs) == 1 else torch.cat(xs, -1)

    def _generic_actor(self, params: TensorDictBase, tensordict: TensorDictBase) -> torch.Tensor:
        td = tensordict.select(*self.actor_network.in_keys, strict=False)
        with params.to_module(self.actor_network):
            td = self.actor_network(td)
        a = td.get(self.tensor_keys.action)
        return a.reshape(-1, a.shape[-1])

    def _generic_critics(self, params: TensorDictBase, tensordict: TensorDictBase, action: torch.Tensor) -> torch.Tensor:
        """All N critics via vmap over stacked params: ``[N, B, 1]``."""
        td = tensordict.select(*self.qvalue_network.in_keys, strict=False)
        td = td.reshape(-1) if td.batch_dims != 1 else td
        td.set(self.tensor_keys.action, action)
        module, key = self.qvalue_network, self.tensor_keys.state_action_value

        def call(p: TensorDictBase, t: TensorDictBase) -> torch.Tensor:
            with p.to_module(module):
                return module(t.copy()).get(key)

        if self.deactivate_vmap:
            return torch.stack([call(params[i], td) for i in range(self.num_qvalue_nets)])
        return torch.vmap(call, (0, None), randomness="different")(params, td)

    def _next_state_value(self, tensordict: TensorDictBase) -> torch.Tensor:
        """min_i Q'_i(s', ã) with the smoothed target action: ``[B, 1]``, no graph."""
        act = tensordict.get(self.tensor_keys.action)
        # Drawn first, with the action's shape, so a seeded run is reproducible.
        eps = torch.randn(act.reshape(-1, act.shape[-1]).shape, dtype=self.action_scale.dtype, device=act.device)
        fast = self._fast()
        with torch.no_grad():
            noise = (eps * self.policy_noise).clamp_(-self.noise_clip, self.noise_clip).mul_(self.action_scale)
            if fast:
                next_action = self._actor_program.run(
                    self._actor_input(tensordict, ("next",)),
                    self._actor_program.tensors(self.target_actor_network_params), dtype=self._matmul_dtype,
                    workspace=self._workspaces["target_actor"],
                )
            else:
                next_action = self._generic_actor(self.target_actor_network_params, tensordict.get("next"))
            next_action = torch.clamp(next_action + noise, self.min_action, self.max_action)
            if fast:
                q_next = self._qvalue_program.run_ensemble(
                    self._critic_input(tensordict, next_action, ("next",)),
                    self._qvalue_program.tensors(self.target_qvalue_network_params), dtype=self._matmul_dtype,
                    workspace=self._workspaces["target_q"],
                )
            else:
                q_next = self._generic_critics(self.target_qvalue_network_params, tensordict.get("next"), next_action)
            return q_next.min(0).values if q_next.shape[0] > 1 else q_next[0]

    # --------------------------------------------------------------- losses
    def value_loss(self, tensordict: TensorDictBase) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """Critic loss ``Σ_i mean (Q_i(s, a) − y)²`` and metadata.

        Returns:
            ``(loss, metadata)`` with ``td_error`` ``[N, *batch]`` (squared error per
            critic, TorchRL's convention), ``pred_value`` ``[N, *batch]``,
            ``target_value`` and ``next_state_value`` ``[*batch]``.
        """
        batch_shape = tensordict.batch_size
        weights = self._maybe_get_priority_weight(tensordict)
        next_value = self._next_state_value(tensordict)
        target = self._target_value(tensordict, next_value)  # [B]
        act = tensordict.get(self.tensor_keys.action)
        act = act.reshape(-1, act.shape[-1])
        if self._fast():
            q = self._qvalue_program.run_ensemble(
                self._critic_input(tensordict, act), self._qvalue_program.tensors(self.qvalue_network_params),
                dtype=self._matmul_dtype,
            )
        else:
            q = self._generic_critics(self.qvalue_network_params, tensordict, act)
        q = q.squeeze(-1)  # [N, B]
        target = target.reshape(-1)
        loss = _distance(q, target, self.loss_function).sum(0).reshape(batch_shape)
        loss = self._reduce_loss(loss, tensordict=tensordict, weights=weights)
        with torch.no_grad():
            td_error = (q - target).square()
        n = q.shape[0]
        metadata = {
            "td_error": td_error.reshape(n, *batch_shape),
            "next_state_value": next_value.reshape(batch_shape),
            "pred_value": q.detach().reshape(n, *batch_shape),
            "target_value": target.reshape(batch_shape),
        }
        return loss, metadata

    def actor_loss(self, tensordict: TensorDictBase) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """Actor loss ``−mean Q_1(s, π(s))``; the critics get no gradient.

        Returns:
            ``(loss, metadata)`` with ``state_action_value_actor`` ``[*batch]`` (Q_1).
        """
        batch_shape = tensordict.batch_size
        weights = self._maybe_get_priority_weight(tensordict)
        if self._fast():
            action = self._actor_program.run(
                self._actor_input(tensordict), self._actor_program.tensors(self.actor_network_params),
                dtype=self._matmul_dtype,
            )
            # A detached *copy* of Q1: the critic optimizer may step before this
            # graph is backpropagated without invalidating it.
            q1_tensors = [None if t is None else t[:1].clone() for t in
                          self._qvalue_program.tensors(self.qvalue_network_params, detach=True)]
            q1 = self._qvalue_program.run_ensemble(self._critic_input(tensordict, action), q1_tensors,
                                                   dtype=self._matmul_dtype)[0]
        else:
            action = self._generic_actor(self.actor_network_params, tensordict)
            q1 = self._generic_critics(self.qvalue_network_params[:1].detach().clone(), tensordict, action)[0]
        q1 = q1.squeeze(-1).reshape(batch_shape)
        loss = self._reduce_loss(-q1, tensordict=tensordict, weights=weights)
        return loss, {"state_action_value_actor": q1.detach()}

    # ------------------------------------------- losses with hand-written gradients
    @property
    def has_manual_grads(self) -> bool:
        """Whether :meth:`value_loss_with_grads` and :meth:`actor_loss_with_grads` can run.

        True on the fast path (any ``matmul_dtype``) with ReLU/Tanh MLPs, a scalar
        reduction and losses that :meth:`compile_losses` did not replace. False in a
        subclass that overrides :meth:`value_loss` or :meth:`actor_loss` but not its
        ``*_with_grads`` twin, so a changed loss is never bypassed.
        """
        cls = type(self)
        for name in ("value_loss", "actor_loss"):
            if getattr(cls, name) is not getattr(TD3Loss, name) and (
                    getattr(cls, f"{name}_with_grads") is getattr(TD3Loss, f"{name}_with_grads")):
                return False
        return (
            not self.is_compiled
            and self.reduction in ("mean", "sum")
            and manual_grad.supports(self._actor_program)
            and manual_grad.supports(self._qvalue_program)
            and self._fast()
        )

    def _check_manual_grads(self) -> None:
        if not self.has_manual_grads:
            raise RuntimeError(
                "hand-written gradients need the fast path with ReLU or Tanh MLPs, "
                "reduction 'mean' or 'sum' and uncompiled losses; use value_loss()/actor_loss() and backward()"
            )

    def _hand_reduction(self, tensordict: TensorDictBase, weights: torch.Tensor | None) -> float | None:
        """``1/B`` or 1 when the reduction is a plain mean or sum over the batch, else None."""
        if weights is not None or any(tensordict.get(k, None) is not None for k in self._loss_mask_keys()):
            return None
        return 1.0 / tensordict.numel() if self.reduction == "mean" else 1.0

    def value_loss_with_grads(self, tensordict: TensorDictBase) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """:meth:`value_loss` and its ``backward()`` in one, with a hand-written backward.

        Adds ∂loss/∂θ to each critic parameter's ``.grad`` exactly where
        ``value_loss(td)[0].backward()`` would (up to float rounding), without building
        an autograd graph; on TD3's sizes this makes the update faster
        (docs/benchmarks.md). Needs :attr:`has_manual_grads`. The hidden layers reuse
        this loss's buffers from call to call (:mod:`td3_rl.workspace`); the loss,
        metadata and gradients are fresh tensors that later calls leave alone.

        Returns:
            ``(loss, metadata)`` as :meth:`value_loss`, the loss detached.

        Example:
            >>> import torch
            >>> from tensordict import TensorDict
            >>> from torchrl.data import Bounded
            >>> from td3_rl import make_actor, make_critic
            >>> spec = Bounded(-1.0, 1.0, shape=(1,))
            >>> loss = TD3Loss(make_actor(spec, 3, hidden_sizes=(8,)), make_critic(spec, 3, hidden_sizes=(8,)),
            ...                action_spec=spec)
            >>> batch = TensorDict({"observation": torch.randn(4, 3), "action": torch.rand(4, 1),
            ...     "next": {"observation": torch.randn(4, 3), "reward": torch.randn(4, 1),
            ...              "terminated": torch.zeros(4, 1, dtype=torch.bool)}}, [4])
            >>> q_loss, meta = loss.value_loss_with_grads(batch)
            >>> all(p.grad is not None for p in loss.qvalue_network_params.values(True, True))
            True
        """
        self._check_manual_grads()
        batch_shape = tensordict.batch_size
        weights = self._maybe_get_priority_weight(tensordict)
        next_value = self._next_state_value(tensordict)
        target = self._target_value(tensordict, next_value).reshape(-1)  # [B]
        act = tensordict.get(self.tensor_keys.action)
        params = self._qvalue_program.tensors(self.qvalue_network_params)
        ws = self._workspaces["q"]
        q, tape = manual_grad.forward_with_tape(
            self._qvalue_program, self._critic_input(tensordict, act.reshape(-1, act.shape[-1])), params,
            ensemble=True, dtype=self._matmul_dtype, workspace=ws,
        )
        q = q.squeeze(-1)  # [N, B]
        diff = q - target
        td_error = diff.square()
        scale = self._hand_reduction(tensordict, weights) if self.loss_function == "l2" else None
        if scale is not None:  # Σ_i mean (q_i − y)²: the gradient is 2 (q − y) / B
            per_sample = td_error.sum(0)
            loss = per_sample.mean() if self.reduction == "mean" else per_sample.sum()
            dq = diff.mul_(2.0 * scale)
        else:
            loss, dq = manual_grad.small_loss_and_grad(q, lambda p: self._reduce_loss(
                _distance(p, target, self.loss_function).sum(0).reshape(batch_shape),
                tensordict=tensordict, weights=weights))
        _, grads = manual_grad.backward_from_tape(self._qvalue_program, tape, dq.unsqueeze(-1), workspace=ws)
        manual_grad.accumulate_grads(params, grads)
        n = q.shape[0]
        metadata = {
            "td_error": td_error.reshape(n, *batch_shape),
            "next_state_value": next_value.reshape(batch_shape),
            "pred_value": q.reshape(n, *batch_shape),
            "target_value": target.reshape(batch_shape),
        }
        return loss, metadata

    def actor_loss_with_grads(self, tensordict: TensorDictBase) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """:meth:`actor_loss` and its ``backward()`` in one, with a hand-written backward.

        Adds ∂loss/∂φ to each actor parameter's ``.grad``; the critics get none. Q_1 is
        read when this is called, as by :meth:`actor_loss`. Needs :attr:`has_manual_grads`.

        Returns:
            ``(loss, metadata)`` as :meth:`actor_loss`, the loss detached.
        """
        self._check_manual_grads()
        batch_shape = tensordict.batch_size
        weights = self._maybe_get_priority_weight(tensordict)
        actor_params = self._actor_program.tensors(self.actor_network_params)
        actor_ws, q1_ws = self._workspaces["actor"], self._workspaces["q1"]
        action, actor_tape = manual_grad.forward_with_tape(
            self._actor_program, self._actor_input(tensordict), actor_params, dtype=self._matmul_dtype,
            workspace=actor_ws,
        )
        q1_tensors = [None if t is None else t[0] for t in
                      self._qvalue_program.tensors(self.qvalue_network_params, detach=True)]
        x, start = self._critic_input_and_action_column(tensordict, action)
        q1, critic_tape = manual_grad.forward_with_tape(self._qvalue_program, x, q1_tensors, dtype=self._matmul_dtype,
                                                        workspace=q1_ws)
        q1 = q1.reshape(-1)  # [B]
        scale = self._hand_reduction(tensordict, weights)
        if scale is not None:
            loss = -(q1.mean() if self.reduction == "mean" else q1.sum())
            dq1 = torch.full_like(q1, -scale)
        else:
            loss, dq1 = manual_grad.small_loss_and_grad(
                q1, lambda p: self._reduce_loss(-p.reshape(batch_shape), tensordict=tensordict, weights=weights))
        dx, _ = manual_grad.backward_from_tape(self._qvalue_program, critic_tape, dq1.unsqueeze(-1),
                                               need_input_grad=True, need_param_grads=False, workspace=q1_ws)
        d_action = dx[:, start:start + action.shape[-1]]
        _, grads = manual_grad.backward_from_tape(self._actor_program, actor_tape, d_action, workspace=actor_ws)
        manual_grad.accumulate_grads(actor_params, grads)
        return loss, {"state_action_value_actor": q1.reshape(batch_shape)}

    def _critic_input_and_action_column(self, tensordict: TensorDictBase, action: torch.Tensor):
        """The critic's input for ``action`` and the column where the action starts in it."""
        start = 0
        for k in self.qvalue_network.in_keys:
            if k == self.tensor_keys.action:
                break
            start += tensordict.get(k).shape[-1]
        return self._critic_input(tensordict, action), start

    @dispatch
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Both losses; writes the max-over-critics TD error to the priority key."""
        loss_actor, meta_actor = self.actor_loss(tensordict)
        loss_qvalue, meta_value = self.value_loss(tensordict)
        tensordict.set(self.tensor_keys.priority, meta_value.pop("td_error").max(0).values)
        return TensorDict(loss_actor=loss_actor, loss_qvalue=loss_qvalue, **meta_actor, **meta_value)
