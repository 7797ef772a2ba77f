"""Hand-written forward and backward passes of :class:`~td3_rl._fast.fused_mlp.MLPProgram` networks.

At TD3's sizes on a CPU autograd's bookkeeping is a sizeable part of an update. For
linear layers, ReLU/Tanh and the tanh squash, the backward is a fixed sequence of
matrix products and masks: :func:`forward_with_tape` keeps what it needs and
:func:`backward_from_tape` runs it, for :mod:`td3_rl._fast.manual_update`. The
gradients equal autograd's up to float rounding.

Example:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> from tensordict.nn import TensorDictModule
    >>> from td3_rl._fast.fused_mlp import MLPProgram
    >>> net = TensorDictModule(torch.nn.Sequential(torch.nn.Linear(3, 4), torch.nn.ReLU(),
    ...                        torch.nn.Linear(4, 1)), in_keys=["x"], out_keys=["y"])
    >>> prog = MLPProgram.from_module(net)
    >>> supports(prog)
    True
    >>> tensors = prog.tensors(TensorDict.from_module(net))
    >>> x = torch.randn(5, 3)
    >>> out, tape = forward_with_tape(prog, x, tensors)
    >>> _, grads = backward_from_tape(prog, tape, torch.ones_like(out))
    >>> net.module(x).sum().backward()
    >>> torch.allclose(grads[0], net.module[0].weight.grad, atol=1e-6)
    True
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import torch
import torch.nn.functional as F

from td3_rl._fast.batched_linear import ensemble_linear
from td3_rl._fast.fused_mlp import INPLACE_ACTIVATIONS, MLPProgram, cast_operands

__all__ = ["Tape", "supports", "forward_with_tape", "backward_from_tape", "small_loss_and_grad", "accumulate_grads"]

_threshold_backward = torch.ops.aten.threshold_backward
_tanh_backward = torch.ops.aten.tanh_backward
# The out= forms, writing into the incoming gradient when this pass made it: the
# largest buffers of a critic's backward are then not freed and faulted in again.
_threshold_backward_into = torch.ops.aten.threshold_backward.grad_input
_tanh_backward_into = torch.ops.aten.tanh_backward.grad_input
_ACTIVATIONS = (torch.relu, torch.tanh)  # the activations with a hand-written backward (all have an in-place form)


def supports(program: MLPProgram | None) -> bool:
    """Whether ``program`` is made only of linear layers, ReLU/Tanh and the tanh squash."""
    if program is None:
        return False
    return all(op.kind != "act" or op.fn in _ACTIVATIONS for op in program.ops)


@dataclass
class Tape:
    """What :func:`backward_from_tape` needs of one forward pass, one entry per op."""

    ensemble: bool
    tensors: list[torch.Tensor | None]
    input_dtype: torch.dtype
    saved: list[tuple] = field(default_factory=list)


def forward_with_tape(
    program: MLPProgram,
    x: torch.Tensor,
    tensors: Sequence[torch.Tensor | None],
    ensemble: bool = False,
    dtype: torch.dtype | None = None,
) -> tuple[torch.Tensor, Tape]:
    """Run ``program`` without autograd; return ``(output, tape)``.

    Args:
        x: ``[B, in]`` (shared by an ensemble's members) or ``[N, B, in]``.
        tensors: in :meth:`MLPProgram.keys` order; stacked ``[N, ...]`` for an ensemble.
        ensemble: evaluate ``N`` stacked networks (output ``[N, B, out]``).
        dtype: run every linear layer but the last on casts to this dtype, as :meth:`MLPProgram.run`.
    """
    tape = Tape(ensemble, [None if t is None else t.detach() for t in tensors], x.dtype)
    it = iter(tape.tensors)
    last = program._last_linear if dtype is not None else -1
    # owned: h is a fresh buffer that nothing saved, so an activation may overwrite it in place.
    h, owned = x.detach(), False
    with torch.no_grad():
        for i, op in enumerate(program.ops):
            if op.kind == "linear":
                h, w, b = cast_operands(h, next(it), next(it), dtype, i == last)
                cast = w if dtype is not None and i != last else None  # the weight's cast, for the backward
                tape.saved.append((h, cast))
                h = ensemble_linear(h, w, b) if ensemble else F.linear(h, w, b)
                owned = True
            elif op.kind == "act":
                h = INPLACE_ACTIVATIONS[op.fn](h) if owned else op.fn(h)
                owned = False  # saved below: the backward reads this output
                tape.saved.append((h,))
            else:  # squash: loc + tanh(h) * scale
                loc, scale = next(it), next(it)
                t = h.tanh_() if owned else torch.tanh(h)
                if ensemble:
                    loc, scale = loc.unsqueeze(-2), scale.unsqueeze(-2)
                tape.saved.append((t, scale))
                h = torch.addcmul(loc, t, scale)
                owned = True
    return h, tape


def backward_from_tape(
    program: MLPProgram,
    tape: Tape,
    grad_output: torch.Tensor,
    need_input_grad: bool = False,
    need_param_grads: bool = True,
) -> tuple[torch.Tensor | None, list[torch.Tensor | None]]:
    """``(∂L/∂x or None, grads)`` for ``L = Σ grad_output · output``, ``grads`` in the tensors' order.

    ``need_input_grad`` makes ∂L/∂x (summed over members for a shared input);
    ``need_param_grads=False`` makes none of the parameters' (None, as for loc/scale).
    """
    tensors = tape.tensors
    grads: list[torch.Tensor | None] = [None] * len(tensors)
    slot = len(tensors)
    first_linear = next(i for i, op in enumerate(program.ops) if op.kind == "linear")
    # owned: g is a buffer this pass made, so it may be overwritten in place.
    g, owned = grad_output, False
    with torch.no_grad():
        for i in range(len(program.ops) - 1, -1, -1):
            op, saved = program.ops[i], tape.saved[i]
            if op.kind == "act":
                out = saved[0]
                g_in = g.to(out.dtype)  # from an fp32 output layer into a reduced-precision one
                g, owned = g_in, owned or g_in is not g
                if op.fn is torch.relu:
                    g = _threshold_backward_into(g, out, 0, grad_input=g) if owned else _threshold_backward(g, out, 0)
                else:
                    g = _tanh_backward_into(g, out, grad_input=g) if owned else _tanh_backward(g, out)
                owned = True
            elif op.kind == "squash":
                slot -= 2
                t, scale = saved
                g = g * scale
                g = _tanh_backward_into(g, t, grad_input=g)
                owned = True
            else:
                slot -= 2
                w, b = tensors[slot], tensors[slot + 1]
                h, cast = saved
                if cast is not None:
                    g = g.to(cast.dtype)
                if need_param_grads:
                    gw, gb = _linear_param_grads(g, h, b is not None, tape.ensemble)
                    grads[slot], grads[slot + 1] = gw.to(w.dtype), (None if gb is None else gb.to(b.dtype))
                if i == first_linear and not need_input_grad:
                    return None, grads
                g = _linear_input_grad(g, w if cast is None else cast, h, tape.ensemble)
                owned = True
    return g.to(tape.input_dtype), grads


def _linear_param_grads(g: torch.Tensor, h: torch.Tensor, has_bias: bool, ensemble: bool):
    if not ensemble:
        return g.t() @ h, (g.sum(0) if has_bias else None)
    if h.dim() == 2:
        h = h.expand(g.shape[0], *h.shape)
    return torch.bmm(g.transpose(1, 2), h), (g.sum(1) if has_bias else None)


def _linear_input_grad(g: torch.Tensor, w: torch.Tensor, h: torch.Tensor, ensemble: bool) -> torch.Tensor:
    if not ensemble:
        return g @ w
    gh = torch.bmm(g, w)
    return gh.sum(0) if h.dim() == 2 else gh


def small_loss_and_grad(pred: torch.Tensor, loss_of) -> tuple[torch.Tensor, torch.Tensor]:
    """``loss_of(pred)`` and ∂loss/∂pred by autograd on this small tensor only (masks, weights, L1)."""
    leaf = pred.detach().requires_grad_()
    with torch.enable_grad():
        loss = loss_of(leaf)
    (grad,) = torch.autograd.grad(loss, leaf)
    return loss.detach(), grad


def accumulate_grads(params: Sequence[torch.Tensor | None], grads: Sequence[torch.Tensor | None]) -> None:
    """Add ``grads`` to the parameters' ``.grad`` as ``backward()`` would (set if None)."""
    for p, g in zip(params, grads):
        if g is None or p is None or not p.requires_grad:
            continue
        if p.grad is None:
            p.grad = g
        else:
            p.grad.add_(g)
