"""``torch.compile`` of a TD3 loss's two losses, for a user's own loop.

The trainer does not use it. The smoothing noise is drawn by torch's own generator
(inductor's ``fallback_random``), so a seeded compiled run draws eager's noise.

Example:
    >>> import torch
    >>> from torchrl.data import Bounded
    >>> from td3_rl import TD3Loss, make_actor, make_critic
    >>> spec = Bounded(-1.0, 1.0, shape=(1,))
    >>> loss = TD3Loss(make_actor(spec, 3, hidden_sizes=(8,)), make_critic(spec, 3, hidden_sizes=(8,)),
    ...                action_spec=spec).compile_losses()
    >>> loss.is_compiled
    True
"""

from __future__ import annotations

from typing import Any

import torch

__all__ = ["compile_losses", "CompiledCopies"]

_COMPILED = ("value_loss", "actor_loss")


class CompiledCopies:
    """A loss base whose copies (``copy.deepcopy``, pickling) compile their own losses.

    :func:`compile_losses` binds the compiled functions to one loss, so a copy that kept them
    would compute the original's losses with the original's parameters: they stay out of the
    state, and a copy compiles again with the same options.
    """

    _losses_compiled = False  # set by compile_losses
    _compile_kwargs: dict[str, Any] = {}  # compile_losses' options; replaced, never mutated

    def __getstate__(self) -> dict[str, Any]:
        return {k: v for k, v in super().__getstate__().items() if k not in _COMPILED}

    def __setstate__(self, state: dict[str, Any]) -> None:
        super().__setstate__(state)
        if self._losses_compiled:
            compile_losses(self, **self._compile_kwargs)


def compile_losses(loss: Any, **compile_kwargs: Any) -> Any:
    """Replace the ``value_loss`` and ``actor_loss`` of a :class:`~td3_rl.objectives.td3.TD3Loss` by
    compiled versions; return ``loss``, whose ``is_compiled`` turns the hand-written gradients off.

    ``compile_kwargs`` go to ``torch.compile`` (default ``dynamic=False``; ``options`` are
    merged with ``fallback_random=True``).
    """
    loss._compile_kwargs = dict(compile_kwargs)  # a copy or an unpickled loss compiles its own
    options = {"fallback_random": True, **compile_kwargs.pop("options", {})}
    compile_kwargs.setdefault("dynamic", False)
    # The class's methods, not loss.value_loss: a second call must not compile a compiled function.
    eager_value, eager_actor = type(loss).value_loss.__get__(loss), type(loss).actor_loss.__get__(loss)
    loss.value_loss = torch.compile(eager_value, options=options, **compile_kwargs)
    loss.actor_loss = torch.compile(eager_actor, options=options, **compile_kwargs)
    loss._losses_compiled = True
    return loss
