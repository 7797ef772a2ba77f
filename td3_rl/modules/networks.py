"""Actor, critic and critic-ensemble builders for continuous control.

The builders return :class:`tensordict.nn.TensorDictModule` objects with TorchRL's
standard keys: the actor ``"observation" -> "action"`` (an MLP, tanh rescaled to the
bounds), the critic ``("observation", "action") -> "state_action_value"``, and the
critic ensemble, ``N`` critics with stacked parameters in one pass (``[..., N]``).

A critic is an ensemble when its network is an :class:`EnsembleMLP`. ``TD3Loss`` takes
it as its ``N`` critics; TorchRL's losses take ``ensemble_members(twin)`` (SAC) or
``reduce_ensemble(twin)`` (DDPG).

Example:
    >>> import torch
    >>> from torchrl.data import Bounded
    >>> from td3_rl.modules.networks import make_actor, make_critic
    >>> spec = Bounded(low=-2.0, high=2.0, shape=(3,))
    >>> actor = make_actor(spec, obs_dim=5, hidden_sizes=(32, 32))
    >>> critic = make_critic(spec, obs_dim=5, hidden_sizes=(32, 32))
    >>> from tensordict import TensorDict
    >>> td = TensorDict({"observation": torch.randn(4, 5)}, batch_size=[4])
    >>> td = critic(actor(td))
    >>> td["action"].shape, td["state_action_value"].shape
    (torch.Size([4, 3]), torch.Size([4, 1]))
    >>> bool(td["action"].abs().max() <= 2.0)
    True
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict.nn import TensorDictModule
from torch import nn
from torch.nn.utils.parametrize import is_parametrized
from torchrl.data import Bounded, Composite, TensorSpec

from td3_rl._fast.batched_linear import ensemble_linear

__all__ = [
    "MLP",
    "ScaleToBounds",
    "ActorNet",
    "EnsembleMLP",
    "action_bounds",
    "make_actor",
    "make_critic",
    "make_critic_ensemble",
    "ensemble_members",
    "reduce_ensemble",
    "EnsembleReduce",
]


# The per-module hook dicts a copy of the members would not carry over.
_HOOK_ATTRS = ("_forward_hooks", "_forward_pre_hooks", "_backward_hooks", "_backward_pre_hooks")


def action_bounds(action_spec: TensorSpec, action_key="action") -> tuple[torch.Tensor, torch.Tensor]:
    """``(low, high)`` float tensors of a Bounded action spec (or a Composite holding one); else ``ValueError``."""
    if isinstance(action_spec, Composite):
        action_spec = action_spec[action_key]
    if not isinstance(action_spec, Bounded):
        raise ValueError(f"TD3 needs a Bounded continuous action spec, got {type(action_spec).__name__}")
    low = action_spec.space.low.detach().clone().float()
    high = action_spec.space.high.detach().clone().float()
    # A batched env spec repeats the bounds along the batch dims: keep one row.
    while low.ndim > 1:
        low, high = low[0], high[0]
    if not (torch.isfinite(low).all() and torch.isfinite(high).all()):
        raise ValueError("action bounds must be finite")
    if (low > high).any():
        raise ValueError("action spec has low > high")
    return low, high


def _feature_size(spec_or_size: int | TensorSpec, key="observation") -> int:
    if isinstance(spec_or_size, int):
        if spec_or_size < 1:
            raise ValueError(f"obs_dim must be >= 1, got {spec_or_size}")
        return spec_or_size
    if isinstance(spec_or_size, Composite):
        spec_or_size = spec_or_size[key]
    if isinstance(spec_or_size, TensorSpec):
        return int(spec_or_size.shape[-1])
    raise TypeError(f"expected an int or a TensorSpec, got {type(spec_or_size).__name__}")


class MLP(nn.Sequential):
    """Linear layers with an activation between them; several inputs are concatenated.

    A plain ``nn.Sequential``, which :class:`~td3_rl.objectives.td3.TD3Loss` runs fused.

    Example:
        >>> import torch
        >>> net = MLP(5, 1, hidden_sizes=(8,))
        >>> net(torch.randn(2, 3), torch.randn(2, 2)).shape
        torch.Size([2, 1])
    """

    def __init__(
        self,
        in_features: int,
        out_features: int,
        hidden_sizes: Sequence[int] = (400, 300),
        activation: type[nn.Module] = nn.ReLU,
    ) -> None:
        sizes = [in_features, *hidden_sizes, out_features]
        if any(int(s) < 1 for s in sizes):
            raise ValueError(f"all layer sizes must be >= 1, got {sizes}")
        layers: list[nn.Module] = []
        for i, (n_in, n_out) in enumerate(zip(sizes[:-1], sizes[1:])):
            layers.append(nn.Linear(n_in, n_out))
            if i < len(sizes) - 2:
                layers.append(activation())
        super().__init__(*layers)

    def forward(self, *inputs: torch.Tensor) -> torch.Tensor:  # type: ignore[override]
        x = inputs[0] if len(inputs) == 1 else torch.cat(inputs, dim=-1)
        return super().forward(x)


class ScaleToBounds(nn.Module):
    """Maps a tanh output in [-1, 1] onto ``[low, high]`` per dimension."""

    def __init__(self, low: torch.Tensor, high: torch.Tensor) -> None:
        super().__init__()
        self.register_buffer("loc", (high + low) / 2)
        self.register_buffer("scale", (high - low) / 2)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.addcmul(self.loc, torch.tanh(x), self.scale)


class ActorNet(nn.Sequential):
    """MLP followed by :class:`ScaleToBounds` (kept as a named pair for the fast path)."""

    def __init__(self, mlp: MLP, squash: ScaleToBounds) -> None:
        super().__init__(mlp, squash)


def make_actor(
    action_spec: TensorSpec,
    obs_dim: int | TensorSpec,
    *,
    hidden_sizes: Sequence[int] = (400, 300),
    observation_key="observation",
    action_key="action",
) -> TensorDictModule:
    """A deterministic actor ``observation -> action`` within the spec's bounds."""
    low, high = action_bounds(action_spec)
    n_obs = _feature_size(obs_dim, observation_key)
    net = ActorNet(MLP(n_obs, low.numel(), hidden_sizes), ScaleToBounds(low, high))
    return TensorDictModule(net, in_keys=[observation_key], out_keys=[action_key])


def make_critic(
    action_spec: TensorSpec,
    obs_dim: int | TensorSpec,
    *,
    hidden_sizes: Sequence[int] = (400, 300),
    observation_key="observation",
    action_key="action",
    value_key="state_action_value",
) -> TensorDictModule:
    """One critic ``(observation, action) -> state_action_value`` (shape ``[..., 1]``)."""
    low, _ = action_bounds(action_spec)
    n_in = _feature_size(obs_dim, observation_key) + low.numel()
    return TensorDictModule(MLP(n_in, 1, hidden_sizes), in_keys=[observation_key, action_key], out_keys=[value_key])


def ensemble_mlp(
    x: torch.Tensor, weights: Sequence[torch.Tensor], biases: Sequence[torch.Tensor], activation=torch.relu
) -> torch.Tensor:
    """``N`` MLPs in one pass: ``x`` ``[B, in]`` (shared) or ``[N, B, in]``, per layer ``weights``
    ``[N, out, in]`` and ``biases`` ``[N, out]``; returns ``[N, B, out]``."""
    h = ensemble_linear(x, weights[0], biases[0])
    for w, b in zip(weights[1:], biases[1:]):
        h = ensemble_linear(activation(h), w, b)
    return h


class EnsembleMLP(nn.Module):
    """``N`` MLPs of one shape with stacked parameters; ``forward(*inputs)`` returns ``[..., N]``.

    Example:
        >>> import torch
        >>> ens = EnsembleMLP(4, num_members=3, hidden_sizes=(16,))
        >>> ens(torch.randn(7, 4)).shape
        torch.Size([7, 3])
    """

    def __init__(self, in_features: int, num_members: int = 2, hidden_sizes: Sequence[int] = (400, 300)) -> None:
        super().__init__()
        if num_members < 1:
            raise ValueError(f"num_members must be >= 1, got {num_members}")
        members = [MLP(in_features, 1, hidden_sizes) for _ in range(num_members)]
        # Per layer, that layer of every member.
        layers = list(zip(*[[m for m in net if isinstance(m, nn.Linear)] for net in members]))
        self.weights = nn.ParameterList([nn.Parameter(torch.stack([m.weight.detach() for m in ls])) for ls in layers])
        self.biases = nn.ParameterList([nn.Parameter(torch.stack([m.bias.detach() for m in ls])) for ls in layers])
        self.num_members = num_members

    def forward(self, *inputs: torch.Tensor) -> torch.Tensor:
        x = inputs[0] if len(inputs) == 1 else torch.cat(inputs, dim=-1)
        lead = x.shape[:-1]
        flat = x.reshape(-1, x.shape[-1])
        out = ensemble_mlp(flat, list(self.weights), list(self.biases))  # [N, B, 1]
        return out.squeeze(-1).transpose(0, 1).reshape(*lead, self.num_members)

    def members(self) -> list[MLP]:
        """The ``N`` members as separate :class:`MLP` s holding copies of their weights (no RNG draws)."""
        hidden = [w.shape[1] for w in self.weights[:-1]]
        nets = []
        for i in range(self.num_members):
            with torch.device("meta"):
                net = MLP(self.weights[0].shape[-1], 1, hidden)
            net.to_empty(device=self.weights[0].device).to(self.weights[0].dtype)
            linears = [m for m in net if isinstance(m, nn.Linear)]
            with torch.no_grad():
                for layer, w, b in zip(linears, self.weights, self.biases):
                    layer.weight.copy_(w[i])
                    layer.bias.copy_(b[i])
            nets.append(net)
        return nets


def make_critic_ensemble(
    action_spec: TensorSpec,
    obs_dim: int | TensorSpec,
    *,
    num_critics: int = 2,
    hidden_sizes: Sequence[int] = (400, 300),
    observation_key="observation",
    action_key="action",
    value_key="state_action_value",
) -> TensorDictModule:
    """A twin (or N-) critic ensemble ``(observation, action) -> [..., N]``, members initialised independently.

    Example:
        >>> from tensordict import TensorDict
        >>> spec = Bounded(low=-1.0, high=1.0, shape=(2,))
        >>> twin = make_critic_ensemble(spec, obs_dim=3, hidden_sizes=(8,))
        >>> td = TensorDict({"observation": torch.randn(5, 3), "action": torch.zeros(5, 2)}, [5])
        >>> twin(td)["state_action_value"].shape
        torch.Size([5, 2])
    """
    low, _ = action_bounds(action_spec)
    n_in = _feature_size(obs_dim, observation_key) + low.numel()
    return TensorDictModule(
        EnsembleMLP(n_in, num_critics, hidden_sizes), in_keys=[observation_key, action_key], out_keys=[value_key]
    )


def ensemble_members(critic: TensorDictModule) -> list[TensorDictModule] | None:
    """A critic ensemble's members as ``N`` separate critics (copies of its weights); None for one critic.

    Example:
        >>> from tensordict import TensorDict
        >>> spec = Bounded(low=-1.0, high=1.0, shape=(2,))
        >>> twin = make_critic_ensemble(spec, obs_dim=3, hidden_sizes=(8,))
        >>> members = ensemble_members(twin)
        >>> td = TensorDict({"observation": torch.randn(5, 3), "action": torch.zeros(5, 2)}, [5])
        >>> both = twin(td.clone())["state_action_value"]
        >>> torch.allclose(members[1](td.clone())["state_action_value"][:, 0], both[:, 1])
        True
        >>> ensemble_members(make_critic(spec, 3, hidden_sizes=(8,))) is None
        True
    """
    net = getattr(critic, "module", None)
    if not isinstance(net, EnsembleMLP):
        return None
    hooked = [m for m in (critic, *net.modules()) if any(getattr(m, a) for a in _HOOK_ATTRS) or is_parametrized(m)]
    if hooked:
        raise ValueError(
            "the critic ensemble carries hooks or parametrizations, which its separate members would not run: "
            "register them on the members (ensemble_members(...), or the loss's qvalue_network) instead"
        )
    return [TensorDictModule(m, in_keys=list(critic.in_keys), out_keys=list(critic.out_keys)) for m in net.members()]


class EnsembleReduce(nn.Module):
    """An ensemble network's ``[..., N]`` output reduced to ``[..., 1]`` by ``"mean"`` or ``"min"``."""

    def __init__(self, ensemble: nn.Module, reduction: str = "mean") -> None:
        super().__init__()
        if reduction not in ("mean", "min"):
            raise ValueError(f"reduction must be 'mean' or 'min', got {reduction!r}")
        self.ensemble, self.reduction = ensemble, reduction

    def forward(self, *inputs: torch.Tensor) -> torch.Tensor:
        values = self.ensemble(*inputs)
        return values.mean(-1, keepdim=True) if self.reduction == "mean" else values.amin(-1, keepdim=True)


def reduce_ensemble(critic: TensorDictModule, reduction: str = "mean") -> TensorDictModule:
    """A critic ensemble as one critic (``[..., 1]``, sharing its parameters), for DDPG.

    Example:
        >>> from tensordict import TensorDict
        >>> spec = Bounded(low=-1.0, high=1.0, shape=(2,))
        >>> one = reduce_ensemble(make_critic_ensemble(spec, obs_dim=3, hidden_sizes=(8,)), "min")
        >>> td = TensorDict({"observation": torch.randn(5, 3), "action": torch.zeros(5, 2)}, [5])
        >>> one(td)["state_action_value"].shape
        torch.Size([5, 1])
    """
    return TensorDictModule(
        EnsembleReduce(critic.module, reduction), in_keys=list(critic.in_keys), out_keys=list(critic.out_keys)
    )
