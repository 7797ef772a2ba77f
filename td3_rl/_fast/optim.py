"""The two Adam optimizers of TD3, on PyTorch's fused Adam kernel.

:class:`LeanAdam` is ``torch.optim.Adam(fused=True)`` with a shorter way to its
kernel: stock Adam regroups every tensor by device and dtype and re-reads the
optimizer state on each ``step()``, Python work that costs as much as the fused
kernel itself at TD3's sizes. LeanAdam keeps those lists and calls the same
kernel, so its numbers are bit-identical to stock fused Adam, and it *is* an
Adam: ``state_dict``, ``load_state_dict``, schedulers and hooks work unchanged.

Example:
    >>> import torch
    >>> from torchrl.data import Bounded
    >>> from td3_rl import TD3Loss, make_actor, make_critic
    >>> spec = Bounded(-1.0, 1.0, shape=(2,))
    >>> loss = TD3Loss(make_actor(spec, 3, hidden_sizes=(8,)), make_critic(spec, 3, hidden_sizes=(8,)),
    ...                action_spec=spec)
    >>> critic_opt, actor_opt = make_optimizers(loss, lr_critic=1e-3, lr_actor=1e-3)
    >>> len(critic_opt.param_groups[0]["params"]), len(actor_opt.param_groups[0]["params"])
    (4, 4)
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from typing import Any

import torch
from torch import nn

__all__ = ["LeanAdam", "make_optimizers"]


class LeanAdam(torch.optim.Adam):
    """Fused Adam whose ``step()`` goes straight to ``torch._fused_adam_``.

    The short path needs every gradient, one device and dtype, and none of amsgrad,
    maximize, capturable, differentiable, decoupled weight decay, tensor rates or a
    closure; otherwise (and on the first step) it is stock ``Adam.step``. Each group's
    ``state[p]["step"]`` tensors become views into one tensor, counted by one ``add_``.

    Example:
        >>> import torch
        >>> def train(opt_cls, **kw):
        ...     w = torch.nn.Parameter(torch.arange(3.0))
        ...     opt = opt_cls([w], lr=0.1, **kw)
        ...     for _ in range(5):
        ...         opt.zero_grad(); (w * w).sum().backward(); opt.step()
        ...     return w.detach()
        >>> torch.equal(train(LeanAdam), train(torch.optim.Adam, fused=True))
        True
    """

    def __init__(self, params: Iterable[Any], lr: float = 1e-3, **kwargs: Any) -> None:
        kwargs.setdefault("fused", True)
        super().__init__(params, lr=lr, **kwargs)
        self._lists: list[tuple[list, list, list, list, torch.Tensor]] | None = None

    # State tensors are replaced by these: the cached lists must be rebuilt.
    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        self._lists = None
        super().load_state_dict(state_dict)

    def add_param_group(self, param_group: dict[str, Any]) -> None:
        self._lists = None
        super().add_param_group(param_group)

    def zero_grad(self, set_to_none: bool = True) -> None:
        """``Optimizer.zero_grad``; ``set_to_none=True`` on the cached lists is a plain loop."""
        if not set_to_none or self._lists is None:
            return super().zero_grad(set_to_none)
        # The stock method wraps the same loop in a profiler range and a dynamo guard,
        # which cost more than the loop itself at TD3's sizes.
        for params, *_ in self._lists:
            for p in params:
                p.grad = None
        return None

    def _short_path_ok(self) -> bool:
        for g in self.param_groups:
            if (
                not g.get("fused")
                or g["amsgrad"]
                or g["maximize"]
                or g["capturable"]
                or g["differentiable"]
                or g.get("decoupled_weight_decay", False)
                or isinstance(g["lr"], torch.Tensor)
                or isinstance(g["betas"][0], torch.Tensor)
                or isinstance(g["betas"][1], torch.Tensor)
            ):
                return False
        return True

    def _build_lists(self) -> list[tuple[list, list, list, list, torch.Tensor]] | None:
        out = []
        for g in self.param_groups:
            params = list(g["params"])
            if not params:
                continue
            if len({(p.device, p.dtype) for p in params}) != 1:
                return None
            states = [self.state.get(p) for p in params]
            if any(not s for s in states):
                return None  # state not created yet: the stock step creates it
            if any(s["step"].dim() != 0 for s in states):
                return None
            steps = torch.stack([s["step"] for s in states])
            for i, s in enumerate(states):
                # Each parameter's step becomes a view into one tensor, so one add_ counts
                # them all: on CPU _foreach_add_ is a loop of n dispatched add_ calls.
                s["step"] = steps[i]
            out.append(
                (
                    params,
                    [s["exp_avg"] for s in states],
                    [s["exp_avg_sq"] for s in states],
                    [s["step"] for s in states],
                    steps,
                )
            )
        return out

    def _stock_step(self, closure: Callable[[], float] | None = None) -> float | None:
        # Adam.step unwrapped: our own step is already wrapped with the hooks.
        stock = getattr(torch.optim.Adam.step, "__wrapped__", torch.optim.Adam.step)
        return stock(self, closure)

    @torch.no_grad()
    def step(self, closure: Callable[[], float] | None = None) -> float | None:  # type: ignore[override]
        if closure is not None or not self._short_path_ok():
            self._lists = None
            return self._stock_step(closure)
        if self._lists is None:
            self._lists = self._build_lists()
            if self._lists is None:
                return self._stock_step()
        for g, (params, exp_avgs, exp_avg_sqs, steps, all_steps) in zip(
            [g for g in self.param_groups if g["params"]], self._lists
        ):
            grads = [p.grad for p in params]
            if any(x is None for x in grads):
                self._lists = None
                return self._stock_step()
            beta1, beta2 = g["betas"]
            all_steps.add_(1)
            torch._fused_adam_(
                params,
                grads,
                exp_avgs,
                exp_avg_sqs,
                [],
                steps,
                lr=g["lr"],
                beta1=beta1,
                beta2=beta2,
                weight_decay=g["weight_decay"],
                eps=g["eps"],
                amsgrad=False,
                maximize=False,
                grad_scale=None,
                found_inf=None,
            )
        return None


def _trainable(params) -> list[torch.Tensor]:
    return [p for p in params.values(True, True) if isinstance(p, torch.Tensor) and p.requires_grad]


def make_optimizers(
    loss: nn.Module, *, lr_critic: float = 1e-3, lr_actor: float = 1e-3, fused: bool | None = None
) -> tuple[torch.optim.Adam, torch.optim.Adam]:
    """``(critic_optimizer, actor_optimizer)`` over a TorchRL loss's critic and actor parameters:
    :class:`LeanAdam` (default) or, with ``fused=False``, stock ``torch.optim.Adam``."""
    fused = True if fused is None else fused
    cls = LeanAdam if fused else torch.optim.Adam
    critic = cls(_trainable(loss.qvalue_network_params), lr=lr_critic)
    actor = cls(_trainable(loss.actor_network_params), lr=lr_actor)
    return critic, actor
