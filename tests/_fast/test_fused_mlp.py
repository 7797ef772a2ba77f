"""MLPProgram.tensors: the direct read of parameter leaves is exactly ``get``, and falls back otherwise."""

from __future__ import annotations

import torch
from tensordict import TensorDict
from torchrl.data import Bounded

from td3_rl import TD3Loss, make_actor, make_critic
from td3_rl._fast.fused_mlp import _direct_leaves


def _loss() -> TD3Loss:
    spec = Bounded(-torch.ones(2), torch.ones(2) * 3, shape=(2,))
    return TD3Loss(
        make_actor(spec, 5, hidden_sizes=(8, 8)), make_critic(spec, 5, hidden_sizes=(8, 8)), action_spec=spec
    )


def test_direct_read_returns_the_objects_get_returns():
    loss = _loss()
    for program, name in [
        (loss._fused_calls.actor_program, "actor_network_params"),
        (loss._fused_calls.actor_program, "target_actor_network_params"),
        (loss._fused_calls.critic_program, "qvalue_network_params"),
        (loss._fused_calls.critic_program, "target_qvalue_network_params"),
    ]:
        params = getattr(loss, name)
        direct = _direct_leaves(params, program._keys)
        assert direct is not None, name
        assert all(a is params.get(k) for a, k in zip(direct, program._keys)), name
        assert all(a is b for a, b in zip(program.tensors(params), direct))


def test_a_get_hook_or_a_missing_key_falls_back_to_get():
    loss = _loss()
    program, params = loss._fused_calls.critic_program, loss.qvalue_network_params
    seen = []
    params.register_get_post_hook(lambda td, value: seen.append(1))
    assert _direct_leaves(params, program._keys) is None
    assert len(program.tensors(params)) == len(program._keys) and seen  # read through get, hook ran
    assert _direct_leaves(TensorDict({"a": torch.ones(1)}), [("b", "weight")]) is None


def test_tensors_follow_replaced_parameters():
    loss = _loss()
    program, params = loss._fused_calls.actor_program, loss.actor_network_params
    before = program.tensors(params)
    new = torch.nn.Parameter(torch.zeros_like(before[0]))
    params.set(program._keys[0], new)
    assert program.tensors(params)[0] is params.get(program._keys[0])
