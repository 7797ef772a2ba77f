"""The fast path of :class:`~td3_rl.objectives.td3.TD3Loss`: MLPs run straight from their parameters.

A plain stack of ``nn.Linear`` layers and element-wise activations (our builders,
``torchrl.modules.MLP``, an ``nn.Sequential``) is read once into an :class:`MLPProgram`
and evaluated on the loss's parameter tensors, without TensorDicts or ``vmap``.

Example:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> from tensordict.nn import TensorDictModule
    >>> net = TensorDictModule(torch.nn.Sequential(torch.nn.Linear(3, 4), torch.nn.ReLU(),
    ...                        torch.nn.Linear(4, 1)), in_keys=["x"], out_keys=["y"])
    >>> prog = MLPProgram.from_module(net)
    >>> params = TensorDict.from_module(net)
    >>> x = torch.randn(5, 3)
    >>> torch.allclose(prog.run(x, prog.tensors(params)), net.module(x))
    True
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from functools import cached_property, partial

import torch
import torch.nn.functional as F
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModule, TensorDictParams
from torch import nn

from td3_rl._fast.batched_linear import ensemble_linear
from td3_rl.modules.networks import MLP, ActorNet, ScaleToBounds

__all__ = ["INPLACE_ACTIVATIONS", "MLPProgram"]


def _activation(module: nn.Module) -> Callable[[torch.Tensor], torch.Tensor] | None:
    """The functional form of an element-wise activation, or None if unknown."""
    if type(module) is nn.ReLU:
        return torch.relu
    if type(module) is nn.Tanh:
        return torch.tanh
    if type(module) is nn.SiLU:
        return F.silu
    if type(module) is nn.ELU:
        return partial(F.elu, alpha=module.alpha)
    if type(module) is nn.LeakyReLU:
        return partial(F.leaky_relu, negative_slope=module.negative_slope)
    if type(module) is nn.GELU:
        return partial(F.gelu, approximate=module.approximate)
    return None


# Activations with an in-place form, used on outputs nothing else reads.
INPLACE_ACTIVATIONS: dict[Callable, Callable[[torch.Tensor], torch.Tensor]] = {
    torch.relu: torch.relu_,
    torch.tanh: torch.tanh_,
}


def cast_operands(
    h: torch.Tensor, w: torch.Tensor, b: torch.Tensor | None, dtype: torch.dtype | None, is_last: bool
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
    """One linear layer's operands cast to ``dtype``; the output layer (``is_last``) keeps the parameters'."""
    if is_last:
        return h.to(w.dtype), w, b
    if dtype is not None:
        return h.to(dtype), w.to(dtype), (None if b is None else b.to(dtype))
    return h, w, b


@dataclass(frozen=True)
class _Op:
    kind: str  # "linear" | "act" | "squash"
    keys: tuple = ()
    fn: Callable | None = None


def _is_plain_sequential(module: nn.Module) -> bool:
    """A Sequential whose forward is Sequential's, or one that only concatenates inputs first."""
    if type(module) in (nn.Sequential, MLP, ActorNet):
        return True
    try:  # torchrl's MLP concatenates its inputs; a tuple out_features reshapes: not plain.
        from torchrl.modules import MLP as TorchRLMLP
    except ImportError:  # pragma: no cover
        return False
    return (
        type(module) is TorchRLMLP
        and isinstance(module.out_features, int)
        and not getattr(module, "squeeze_output", False)
    )


def _flatten(module: nn.Module, prefix: tuple[str, ...], ops: list[_Op]) -> bool:
    if _is_plain_sequential(module):
        return all(_flatten(child, prefix + (name,), ops) for name, child in module.named_children())
    if type(module) in (nn.Linear,):
        if nn.parameter.is_lazy(module.weight):
            return False
        bias = prefix + ("bias",) if module.bias is not None else None
        ops.append(_Op("linear", (prefix + ("weight",), bias)))
        return True
    if type(module) is ScaleToBounds:
        ops.append(_Op("squash", (prefix + ("loc",), prefix + ("scale",))))
        return True
    if type(module) is nn.Identity:
        return True
    fn = _activation(module)
    if fn is None:
        return False
    ops.append(_Op("act", fn=fn))
    return True


def _direct_leaves(params: TensorDictBase, keys: Sequence[tuple | None]) -> list[torch.Tensor | None] | None:
    """``[params.get(k) for k in keys]`` by dict lookups, or None where ``get`` could differ."""
    root = params
    if type(root) is TensorDictParams:
        if root._get_post_hook:  # a hook may change what get returns
            return None
        root = root._param_td
    if type(root) is not TensorDict:
        return None
    out: list[torch.Tensor | None] = []
    for key in keys:
        if key is None:
            out.append(None)
            continue
        node = root
        for part in key:
            if type(node) is not TensorDict:
                return None
            node = node._tensordict.get(part)
            if node is None:
                return None
        if not isinstance(node, torch.Tensor):
            return None
        out.append(node)
    return out


@dataclass(frozen=True)
class MLPProgram:
    """A feed-forward network read into a list of ops over named parameter tensors."""

    ops: tuple[_Op, ...]

    @classmethod
    def from_module(cls, module: TensorDictModule) -> MLPProgram | None:
        """Read a TensorDictModule wrapping an MLP; None if it is anything else."""
        inner = getattr(module, "module", None)
        if not isinstance(inner, nn.Module) or not isinstance(module, TensorDictModule):
            return None
        if type(inner) is nn.Sequential and len(module.in_keys) != 1:
            return None  # a bare Sequential cannot take several inputs
        ops: list[_Op] = []
        if not _flatten(inner, ("module",), ops) or not any(op.kind == "linear" for op in ops):
            return None
        return cls(tuple(ops))

    def keys(self) -> list:
        """Parameter keys in the order :meth:`run` consumes them (None for a missing bias)."""
        return list(self._keys)

    @cached_property
    def _keys(self) -> tuple:
        return tuple(k for op in self.ops for k in op.keys)

    def tensors(self, params: TensorDictBase, detach: bool = False) -> list[torch.Tensor | None]:
        """This program's tensors from a (possibly stacked) parameter TensorDict, by dict lookups where possible."""
        out = _direct_leaves(params, self._keys)
        if out is None:
            out = [None if k is None else params.get(k) for k in self._keys]
        if detach:
            out = [None if t is None else t.detach() for t in out]
        return out

    @cached_property
    def _last_linear(self) -> int:
        """Index of the output layer in :attr:`ops`."""
        return max(i for i, op in enumerate(self.ops) if op.kind == "linear")

    def _evaluate(self, x, tensors, linear, dtype, squash) -> torch.Tensor:
        """Shared body of :meth:`run` / :meth:`run_ensemble`; ``dtype`` casts every linear layer but the last."""
        it = iter(tensors)
        last = self._last_linear
        h = x
        fresh = False  # h is a linear layer's new output that autograd does not track
        for i, op in enumerate(self.ops):
            if op.kind == "linear":
                h, w, b = cast_operands(h, next(it), next(it), dtype, dtype is not None and i == last)
                h = linear(h, w, b)
                fresh = not h.requires_grad
            elif op.kind == "act":
                # In place when nothing will read h again (e.g. the target networks under no_grad):
                # saves a tensor and a pass over fresh memory per layer.
                inplace = INPLACE_ACTIVATIONS.get(op.fn) if fresh else None
                h = inplace(h) if inplace is not None else op.fn(h)
                fresh = False
            else:
                loc, scale = next(it), next(it)
                h = squash(loc, h.tanh_() if fresh else torch.tanh(h), scale)
                fresh = False
        return h

    def run(
        self,
        x: torch.Tensor,
        tensors: Sequence[torch.Tensor | None],
        dtype: torch.dtype | None = None,
    ) -> torch.Tensor:
        """One network: ``[B, in]`` -> ``[B, out]``, tensors unstacked."""
        return self._evaluate(x, tensors, F.linear, dtype, torch.addcmul)

    def run_ensemble(
        self,
        x: torch.Tensor,
        tensors: Sequence[torch.Tensor | None],
        dtype: torch.dtype | None = None,
    ) -> torch.Tensor:
        """``N`` networks with stacked tensors on a shared ``[B, in]`` input -> ``[N, B, out]``."""
        return self._evaluate(
            x,
            tensors,
            ensemble_linear,
            dtype,
            lambda loc, t, scale: torch.addcmul(loc.unsqueeze(-2), t, scale.unsqueeze(-2)),
        )
