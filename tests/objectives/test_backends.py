"""TD3Loss's two backends: the fused one runs only where it computes what the modules would."""

from __future__ import annotations

import pytest
import torch
from td3_cases import BOUNDS, build, make_batch
from torch.nn.utils import parametrize

from td3_rl._fast import manual_update
from td3_rl._fast.fused_calls import FusedCalls
from td3_rl.objectives.network_calls import TensorDictCalls


def _pair(**kw):
    """The same loss twice, fused backend allowed and not."""
    low, high = BOUNDS["asymmetric"]
    fast, ref = build(low, high, **kw), build(low, high, fast_path=False, **kw)
    ref.load_state_dict(fast.state_dict())
    return fast, ref, make_batch(low, high)


def _losses(loss, batch):
    torch.manual_seed(3)
    q_loss, meta = loss.value_loss(batch)
    pi_loss, _ = loss.actor_loss(batch)
    return q_loss, meta["pred_value"], pi_loss


def test_plain_networks_use_the_fused_backend_with_the_reference_numbers():
    fast, ref, batch = _pair()
    assert isinstance(fast.calls, FusedCalls) and isinstance(ref.calls, TensorDictCalls)
    for a, b in zip(_losses(fast, batch), _losses(ref, batch)):
        torch.testing.assert_close(a, b, rtol=1e-6, atol=1e-6)


@pytest.mark.parametrize("kind", ["forward", "forward_pre"])
def test_a_hook_on_a_critic_layer_fires_as_on_the_reference_path(kind):
    fast, ref, batch = _pair()
    calls = {"fast": 0, "ref": 0}
    captured = {"fast": [], "ref": []}

    def hook_for(name):
        def hook(module, args, *out):
            calls[name] += 1
            captured[name].append(args[0].detach().clone())

        return hook

    for name, loss in (("fast", fast), ("ref", ref)):
        layer = loss.qvalue_network.module[0]
        register = layer.register_forward_hook if kind == "forward" else layer.register_forward_pre_hook
        register(hook_for(name))
    assert isinstance(fast.calls, TensorDictCalls)  # the hook rules the fused programs out
    got, want = _losses(fast, batch), _losses(ref, batch)
    assert calls["fast"] == calls["ref"] > 0
    for a, b in zip(captured["fast"], captured["ref"]):
        torch.testing.assert_close(a, b)
    for a, b in zip(got, want):
        torch.testing.assert_close(a, b)


def test_a_hook_that_changes_the_output_changes_the_loss_as_on_the_reference_path():
    fast, ref, batch = _pair()
    for loss in (fast, ref):
        loss.actor_network.module[0][0].register_forward_hook(lambda m, i, out: out * 0.5)
    for a, b in zip(_losses(fast, batch), _losses(ref, batch)):
        torch.testing.assert_close(a, b)


def test_hooks_added_after_construction_switch_the_backend_and_removing_them_switches_back():
    fast, _, batch = _pair()
    handle = fast.qvalue_network.module[2].register_forward_hook(lambda *a: None)
    assert isinstance(fast.calls, TensorDictCalls) and not manual_update.supports(fast)
    handle.remove()
    assert isinstance(fast.calls, FusedCalls) and manual_update.supports(fast)


def test_a_global_module_hook_switches_the_backend():
    fast, _, _ = _pair()
    handle = torch.nn.modules.module.register_module_forward_hook(lambda *a: None)
    try:
        assert isinstance(fast.calls, TensorDictCalls)
    finally:
        handle.remove()
    assert isinstance(fast.calls, FusedCalls)


def test_a_parametrized_critic_runs_on_the_reference_backend_with_its_parametrization():
    from torchrl.data import Bounded

    from td3_rl import TD3Loss, make_actor, make_critic

    class Halve(torch.nn.Module):
        def forward(self, w):
            return w * 0.5

    low, high = BOUNDS["asymmetric"]
    spec = Bounded(low=low, high=high)
    losses = []
    for fast_path in (True, False):
        torch.manual_seed(0)
        actor, critic = make_actor(spec, 5, hidden_sizes=(16, 12)), make_critic(spec, 5, hidden_sizes=(16, 12))
        parametrize.register_parametrization(critic.module[0], "weight", Halve())
        losses.append(TD3Loss(actor, critic, action_spec=spec, fast_path=fast_path))
    fast, ref = losses
    ref.load_state_dict(fast.state_dict())
    assert isinstance(fast.calls, TensorDictCalls)
    batch = make_batch(low, high)
    for a, b in zip(_losses(fast, batch), _losses(ref, batch)):
        torch.testing.assert_close(a, b)


def test_bf16_without_the_fused_backend_is_a_clear_error():
    low, high = BOUNDS["asymmetric"]
    loss = build(low, high, matmul_dtype=torch.bfloat16)
    loss.qvalue_network.module[0].register_forward_hook(lambda *a: None)
    with pytest.raises(RuntimeError, match="needs the fast backend"):
        loss.value_loss(make_batch(low, high))


def test_a_hook_on_the_users_critic_before_construction_fires_on_both_backends():
    from tensordict import TensorDict
    from torchrl.data import Bounded

    from td3_rl import TD3Loss, make_actor, make_critic

    spec = Bounded(-1.0, 1.0, shape=(2,))
    fired = {True: 0, False: 0}
    values = {}
    for fast_path in (True, False):
        torch.manual_seed(0)
        actor, critic = make_actor(spec, 3, hidden_sizes=(8,)), make_critic(spec, 3, hidden_sizes=(8,))
        critic.module[0].register_forward_hook(lambda m, i, o, fp=fast_path: fired.__setitem__(fp, fired[fp] + 1))
        loss = TD3Loss(actor, critic, action_spec=spec)
        batch = TensorDict(
            {
                "observation": torch.randn(4, 3),
                "action": torch.zeros(4, 2),
                "next": {
                    "observation": torch.randn(4, 3),
                    "reward": torch.ones(4, 1),
                    "terminated": torch.zeros(4, 1, dtype=torch.bool),
                },
            },
            [4],
        )
        torch.manual_seed(1)
        values[fast_path] = loss.value_loss(batch)[1]["pred_value"]
    assert fired[True] == fired[False] > 0
    torch.testing.assert_close(values[True], values[False])
