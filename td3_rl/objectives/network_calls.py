"""How :class:`~td3_rl.objectives.td3.TD3Loss` calls its networks: the reference way.

The loss writes its math against three calls. :class:`TensorDictCalls` runs the
TensorDict modules with the loss's parameters swapped in and ``torch.vmap`` over the
critics, so any module works with its hooks; ``td3_rl._fast.fused_calls`` offers the
same calls on plain MLPs. With ``td`` the batch or its ``"next"`` sub-TensorDict:

* ``actor(params, td) -> [B, act]``;
* ``critics(params, td, action) -> [N, B, 1]``, all N critics;
* ``first_critic(params, td, action) -> [B, 1]``, Q_1 on a detached *copy* of its
  parameters (the critic optimizer may step before the actor loss is
  backpropagated, and the critics must get no gradient from it).

Example:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> from torchrl.data import Bounded
    >>> from td3_rl import TD3Loss, make_actor, make_critic
    >>> spec = Bounded(-1.0, 1.0, shape=(1,))
    >>> loss = TD3Loss(make_actor(spec, 3, hidden_sizes=(8,)), make_critic(spec, 3, hidden_sizes=(8,)),
    ...                action_spec=spec, fast_path=False)
    >>> calls = TensorDictCalls(loss)
    >>> td = TensorDict({"observation": torch.randn(4, 3)}, [4])
    >>> a = calls.actor(loss.actor_network_params, td)
    >>> calls.critics(loss.qvalue_network_params, td, a).shape
    torch.Size([2, 4, 1])
"""

from __future__ import annotations

from typing import Any

import torch
from tensordict import TensorDictBase
from tensordict.utils import unravel_key

__all__ = ["TensorDictCalls"]


class TensorDictCalls:
    """The networks of ``loss`` (a :class:`~td3_rl.objectives.td3.TD3Loss`) called as TensorDict modules.

    Keys are read at each call, so ``set_keys`` takes effect at once.
    """

    def __init__(self, loss: Any) -> None:
        self.loss = loss

    def check_keys(self) -> None:
        """Raise ``KeyError`` with the fix unless the modules write and read the loss's keys (as in
        TorchRL, keys are not guessed from the modules)."""
        keys, actor, critic = self.loss.tensor_keys, self.loss.actor_network, self.loss.qvalue_network
        for found, key, message in (
            (
                actor.out_keys,
                "action",
                "the actor writes {found}, not the loss's action key {key!r}: "
                "call loss.set_keys(action=<the actor's action key>)",
            ),
            (
                critic.in_keys,
                "action",
                "the critic reads {found}, not the loss's action key {key!r} that the "
                "actor writes: give the critic that key among its in_keys (make_critic(..., action_key=...))",
            ),
            (
                critic.out_keys,
                "state_action_value",
                "the critic writes {found}, not the loss's "
                "state_action_value key {key!r}: call loss.set_keys(state_action_value=<the critic's output key>)",
            ),
        ):
            key = getattr(keys, key)
            if unravel_key(key) not in [unravel_key(k) for k in found]:
                raise KeyError(message.format(found=list(found), key=key))

    def actor(self, params: TensorDictBase, td: TensorDictBase) -> torch.Tensor:
        module = self.loss.actor_network
        td = td.select(*module.in_keys, strict=False)
        with params.to_module(module):
            td = module(td)
        a = td.get(self.loss.tensor_keys.action)
        return a.reshape(-1, a.shape[-1])

    def critics(self, params: TensorDictBase, td: TensorDictBase, action: torch.Tensor) -> torch.Tensor:
        module, keys = self.loss.qvalue_network, self.loss.tensor_keys
        td = td.select(*module.in_keys, strict=False)
        td = td.reshape(-1) if td.batch_dims != 1 else td
        td.set(keys.action, action)

        def call(p: TensorDictBase, t: TensorDictBase) -> torch.Tensor:
            with p.to_module(module):
                return module(t.copy()).get(keys.state_action_value)

        if self.loss.deactivate_vmap:
            return torch.stack([call(params[i], td) for i in range(params.batch_size[0])])
        return torch.vmap(call, (0, None), randomness="different")(params, td)

    def first_critic(self, params: TensorDictBase, td: TensorDictBase, action: torch.Tensor) -> torch.Tensor:
        return self.critics(params[:1].detach().clone(), td, action)[0]
