"""TD3Loss against an independent plain-PyTorch computation of the paper's formulas."""

from __future__ import annotations

import pytest
import torch
from td3_cases import (
    BOUNDS,
    OBS,
    B,
    build,
    checked_value_loss,
    make_batch,
    trainable,
)  # noqa: F401
from torchrl.data import Bounded

from td3_rl import TD3Loss, make_actor, make_critic


@pytest.mark.parametrize("n", [2, 3])
@pytest.mark.parametrize("bounds", ["unit", "asymmetric"])
@pytest.mark.parametrize("fast_path", [True, False])
def test_matches_independent_reference(n, bounds, fast_path):
    low, high = BOUNDS[bounds]
    loss = build(low, high, n=n, fast_path=fast_path)
    assert (type(loss.calls).__name__ == "FusedCalls") == fast_path
    batch = make_batch(low, high)
    loss_q, (_, _, ref_cg, ref_pi, ref_ag) = checked_value_loss(loss, batch, low, high, loss.value_loss)
    loss_q.backward()
    for g, ref in zip([p.grad for p in trainable(loss.qvalue_network_params)], ref_cg, strict=True):
        torch.testing.assert_close(g, ref, atol=1e-5, rtol=1e-5)
    assert all(p.grad is None for p in loss.actor_network_params.values(True, True))

    loss.zero_grad(set_to_none=True)
    loss_pi, meta_pi = loss.actor_loss(batch)
    torch.testing.assert_close(loss_pi, ref_pi, atol=1e-5, rtol=1e-5)
    loss_pi.backward()
    for g, ref in zip([p.grad for p in trainable(loss.actor_network_params)], ref_ag, strict=True):
        torch.testing.assert_close(g, ref, atol=1e-5, rtol=1e-5)
    # gradient isolation: the actor loss never reaches a critic parameter
    assert all(p.grad is None for p in loss.qvalue_network_params.values(True, True))


def test_steps_in_either_order_with_separate_optimizers():
    low, high = BOUNDS["asymmetric"]
    loss = build(low, high)
    opt_q = torch.optim.Adam(loss.qvalue_network_params.values(True, True), lr=1e-3)
    opt_pi = torch.optim.Adam(loss.actor_network_params.values(True, True), lr=1e-3)
    batch = make_batch(low, high)
    for order in ("critic_first", "actor_first"):
        lq, _ = loss.value_loss(batch)
        lpi, _ = loss.actor_loss(batch)
        pairs = [(lq, opt_q), (lpi, opt_pi)]
        if order == "actor_first":
            pairs.reverse()
        for l, opt in pairs:  # no retain_graph anywhere: the graphs are disjoint
            opt.zero_grad()
            l.backward()
            opt.step()


def test_value_loss_leaves_targets_without_grad():
    low, high = BOUNDS["unit"]
    loss = build(low, high)
    batch = make_batch(low, high)
    lq, meta = loss.value_loss(batch)
    lq.backward()
    assert not meta["target_value"].requires_grad
    for name in ("target_actor_network_params", "target_qvalue_network_params"):
        assert all(t.grad is None and not t.requires_grad for t in getattr(loss, name).values(True, True))


def test_terminated_stops_bootstrap_but_truncated_does_not():
    low, high = BOUNDS["unit"]
    loss = build(low, high, policy_noise=0.0)
    batch = make_batch(low, high, terminated_frac=0.0)
    batch["next", "truncated"][:] = True
    batch["next", "done"][:] = True
    _, meta = loss.value_loss(batch)
    r = batch["next", "reward"].squeeze(-1)
    torch.testing.assert_close(meta["target_value"], r + 0.99 * meta["next_state_value"])
    assert not torch.allclose(meta["target_value"], r)
    batch["next", "terminated"][:] = True
    _, meta = loss.value_loss(batch)
    torch.testing.assert_close(meta["target_value"], r)


def test_gamma_shorthand_and_value_estimator():
    from torchrl.objectives.utils import ValueEstimators

    low, high = BOUNDS["unit"]
    batch = make_batch(low, high, terminated_frac=0.0)
    loss = build(low, high, gamma=0.5, policy_noise=0.0)
    _, meta = loss.value_loss(batch)
    torch.testing.assert_close(
        meta["target_value"], batch["next", "reward"].squeeze(-1) + 0.5 * meta["next_state_value"]
    )
    loss.make_value_estimator(ValueEstimators.TD0, gamma=0.9)
    _, meta = loss.value_loss(batch)
    torch.testing.assert_close(
        meta["target_value"], batch["next", "reward"].squeeze(-1) + 0.9 * meta["next_state_value"]
    )


def test_set_keys_remaps_every_read():
    low, high = BOUNDS["unit"]
    loss = build(low, high)
    batch = make_batch(low, high)
    torch.manual_seed(0)
    ref, _ = loss.value_loss(batch)
    renamed = batch.clone()
    nxt = renamed["next"]
    nxt.rename_key_("reward", "rew")
    nxt.rename_key_("terminated", "term")
    nxt.rename_key_("done", "finished")
    loss.set_keys(reward="rew", terminated="term", done="finished", priority="prio")
    torch.manual_seed(0)
    got, _ = loss.value_loss(renamed)
    torch.testing.assert_close(got, ref)
    loss(renamed)
    assert "prio" in renamed.keys() and renamed["prio"].shape == (B,)
    assert ("next", "rew") in loss.in_keys


def test_state_dict_round_trip_includes_targets():
    low, high = BOUNDS["asymmetric"]
    src = build(low, high, seed=0)
    dst = build(low, high, seed=7)
    dst.load_state_dict(src.state_dict())
    batch = make_batch(low, high)
    for name in (
        "actor_network_params",
        "qvalue_network_params",
        "target_actor_network_params",
        "target_qvalue_network_params",
    ):
        assert (getattr(src, name) == getattr(dst, name)).all()
    torch.manual_seed(3)
    a, _ = src.value_loss(batch)
    torch.manual_seed(3)
    b, _ = dst.value_loss(batch)
    torch.testing.assert_close(a, b)


def test_forward_outputs_like_torchrl():
    low, high = BOUNDS["unit"]
    loss = build(low, high)
    batch = make_batch(low, high)
    out = loss(batch)
    for key in (
        "loss_actor",
        "loss_qvalue",
        "pred_value",
        "state_action_value_actor",
        "next_state_value",
        "target_value",
    ):
        assert key in out.keys()
    assert batch["td_error"].shape == (B,)


def test_priority_weights_are_applied():
    low, high = BOUNDS["unit"]
    loss = build(low, high)
    batch = make_batch(low, high)
    torch.manual_seed(0)
    plain, meta = loss.value_loss(batch)
    w = torch.rand(B)
    batch.set("priority_weight", w)
    torch.manual_seed(0)
    weighted, _ = loss.value_loss(batch)
    per_sample = meta["td_error"].sum(0)
    # TorchRL convention: weighted mean = sum(w * l) / sum(w)
    torch.testing.assert_close(weighted, (per_sample * w).sum() / w.sum(), atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(plain, per_sample.mean(), atol=1e-5, rtol=1e-5)


def test_single_critic_is_ddpg_style_target():
    low, high = BOUNDS["unit"]
    loss = build(low, high, n=1, policy_noise=0.0)
    batch = make_batch(low, high)
    lq, meta = loss.value_loss(batch)
    assert meta["td_error"].shape == (1, B)
    params = [t for t in loss.qvalue_network_params.values(True, True) if t.requires_grad]
    assert params and all(t.is_leaf for t in params)  # an optimizer accepts them
    opt = torch.optim.Adam(params, lr=1e-2)
    before = [t.detach().clone() for t in params]
    lq.backward()
    opt.step()
    assert all(not torch.equal(a, b) for a, b in zip(before, params))


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"action_spec": None}, "exactly one of action_spec"),
        ({"bounds": (-1.0, 1.0)}, "exactly one of action_spec"),
        ({"noise_clip": -0.1}, "noise_clip"),
        ({"policy_noise": -0.1}, "policy_noise"),
        ({"num_qvalue_nets": 0}, "num_qvalue_nets"),
        ({"loss_function": "huber"}, "loss_function"),
    ],
)
def test_bad_arguments_fail_at_construction(kwargs, match):
    low, high = BOUNDS["unit"]
    spec = Bounded(low=low, high=high)
    args = {"action_spec": spec, **kwargs}
    if args["action_spec"] is None:
        del args["action_spec"]
    with pytest.raises(ValueError, match=match):
        TD3Loss(make_actor(spec, OBS, hidden_sizes=(4,)), make_critic(spec, OBS, hidden_sizes=(4,)), **args)


def test_actor_that_does_not_write_action_is_refused_at_the_first_loss():
    from tensordict.nn import TensorDictModule

    low, high = BOUNDS["unit"]
    spec = Bounded(low=low, high=high)
    bad = TensorDictModule(torch.nn.Linear(OBS, 2), in_keys=["observation"], out_keys=["act"])
    loss = TD3Loss(bad, make_critic(spec, OBS, hidden_sizes=(4,)), action_spec=spec)  # as TorchRL: accepted here
    with pytest.raises(KeyError, match=r"set_keys\(action="):
        loss.value_loss(make_batch(low, high))


def test_bounds_argument_equals_spec():
    low, high = BOUNDS["asymmetric"]
    spec = Bounded(low=low, high=high)
    torch.manual_seed(0)
    a = TD3Loss(make_actor(spec, OBS, hidden_sizes=(4,)), make_critic(spec, OBS, hidden_sizes=(4,)), bounds=(low, high))
    assert torch.equal(a.min_action, low) and torch.equal(a.max_action, high)


def test_runs_under_torch_compile_with_same_numbers():
    import torch._inductor.config as inductor_config

    low, high = BOUNDS["asymmetric"]
    loss = build(low, high)
    batch = make_batch(low, high)

    def both(td):
        lq, _ = loss.value_loss(td)
        lpi, _ = loss.actor_loss(td)
        return lq, lpi

    torch.manual_seed(5)
    eager = both(batch)
    old = inductor_config.fallback_random
    inductor_config.fallback_random = True  # same RNG stream as eager for the smoothing noise
    try:
        compiled = torch.compile(both)
        torch.manual_seed(5)
        got = compiled(batch)
    finally:
        inductor_config.fallback_random = old
    for g, e in zip(got, eager):
        torch.testing.assert_close(g, e, atol=1e-5, rtol=1e-5)


def test_compile_losses_trains_like_eager():
    """``compile_losses``: the same parameters as eager after updates through the hook (fwd and bwd compiled)."""
    from td3_rl import TargetUpdater, make_optimizers
    from td3_rl.trainers.hook import DelayedUpdateHook

    low, high = BOUNDS["asymmetric"]
    losses = [build(low, high), build(low, high).compile_losses()]
    assert not losses[0].is_compiled and losses[1].is_compiled
    hooks = [DelayedUpdateHook(l, *make_optimizers(l), TargetUpdater(l, tau=0.05), policy_delay=2) for l in losses]
    for k in range(4):
        batch = make_batch(low, high, seed=10 + k)
        for hook in hooks:
            torch.manual_seed(k)  # the same smoothing noise in both (fallback_random)
            hook.step(batch.clone())
    eager, compiled = (l.state_dict() for l in losses)
    assert eager.keys() == compiled.keys()
    for key in eager:
        torch.testing.assert_close(compiled[key], eager[key], atol=1e-5, rtol=1e-5, msg=lambda m: f"{key}: {m}")
    moved = build(low, high).state_dict()
    assert any(not torch.equal(moved[k], eager[k]) for k in eager)


def test_a_copy_of_a_compiled_loss_computes_with_its_own_parameters():
    import copy
    import pickle

    low, high = BOUNDS["asymmetric"]
    loss = build(low, high).compile_losses(dynamic=False)
    batch = make_batch(low, high, seed=3)
    for other in (copy.deepcopy(loss), pickle.loads(pickle.dumps(loss))):
        assert other.is_compiled and other.value_loss is not loss.value_loss
        with torch.no_grad():
            for p in other.qvalue_network_params.values(True, True):
                p.mul_(2.0)
        values = []
        for module in (loss, other):
            torch.manual_seed(0)
            values.append(module.value_loss(batch.clone())[0])
        reference = copy.deepcopy(other)
        reference.__dict__.pop("value_loss")  # the class's eager value_loss, on the copy's parameters
        torch.manual_seed(0)
        torch.testing.assert_close(values[1], reference.value_loss(batch.clone())[0], atol=1e-5, rtol=1e-5)
        assert not torch.allclose(values[0], values[1])


def test_bf16_matmuls_stay_close_to_fp32_with_fp32_outputs_and_grads():
    low, high = BOUNDS["asymmetric"]
    ref = build(low, high)
    half = TD3Loss(ref.actor_network, ref.qvalue_network, bounds=(low, high), matmul_dtype=torch.bfloat16)
    half.load_state_dict(ref.state_dict())
    assert half.matmul_dtype is torch.bfloat16 and ref.matmul_dtype is torch.float32
    batch = make_batch(low, high)
    out = {}
    for name, loss in (("fp32", ref), ("bf16", half)):
        torch.manual_seed(3)
        lq, meta = loss.value_loss(batch)
        lpi, _ = loss.actor_loss(batch)
        (lq + lpi).backward()
        assert lq.dtype == lpi.dtype == meta["pred_value"].dtype == meta["target_value"].dtype == torch.float32
        grads = [p.grad for p in loss.parameters() if p.grad is not None]
        assert grads and all(g.dtype == torch.float32 for g in grads)
        out[name] = (lq.detach(), lpi.detach(), meta["target_value"], grads)
    (q32, pi32, y32, g32), (q16, pi16, y16, g16) = out["fp32"], out["bf16"]
    torch.testing.assert_close(q16, q32, rtol=3e-2, atol=1e-2)
    torch.testing.assert_close(pi16, pi32, rtol=3e-2, atol=1e-2)
    torch.testing.assert_close(y16, y32, rtol=3e-2, atol=3e-2)
    for a, b in zip(g16, g32):  # bf16 keeps ~3 significant digits: gradients agree in direction
        assert torch.nn.functional.cosine_similarity(a.flatten(), b.flatten(), dim=0) > 0.99


def test_bf16_needs_the_fast_path_and_a_float_dtype():
    low, high = BOUNDS["unit"]
    spec = Bounded(low=low, high=high)
    nets = lambda: (make_actor(spec, OBS, hidden_sizes=(4,)), make_critic(spec, OBS, hidden_sizes=(4,)))  # noqa: E731
    with pytest.raises(ValueError, match="needs the fast backend"):
        TD3Loss(*nets(), action_spec=spec, matmul_dtype=torch.bfloat16, fast_path=False)
    with pytest.raises(ValueError, match="matmul_dtype must be"):
        TD3Loss(*nets(), action_spec=spec, matmul_dtype=torch.int8)
    assert TD3Loss(*nets(), action_spec=spec, matmul_dtype=torch.float32).matmul_dtype is torch.float32


def test_bf16_with_keys_that_rule_out_the_fast_path_is_a_clear_error():
    low, high = BOUNDS["unit"]
    spec = Bounded(low=low, high=high)
    loss = TD3Loss(
        make_actor(spec, OBS, hidden_sizes=(4,)),
        make_critic(spec, OBS, hidden_sizes=(4,)),
        action_spec=spec,
        matmul_dtype=torch.bfloat16,
    )
    loss.set_keys(state_action_value="q")  # the critic still writes "state_action_value"
    with pytest.raises(RuntimeError, match="needs the fast backend.*state_action_value='q'"):
        loss.value_loss(make_batch(low, high))
