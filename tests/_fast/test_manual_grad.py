"""The hand-written gradients (``TD3Loss.*_with_grads``, ``td3_rl._fast.manual_grad``) against
the independent reference of the formulas and against autograd on the same loss."""

from __future__ import annotations

import copy
import functools

import pytest
import torch
from td3_cases import BOUNDS, B, build, checked_value_loss, make_batch, trainable
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.data import Bounded

from td3_rl import TargetUpdater, TD3Loss, make_actor, make_critic
from td3_rl._fast import manual_update
from td3_rl._fast.optim import make_optimizers
from td3_rl.trainers.hook import DelayedUpdateHook, NonFiniteLossError


def grads(params):
    return [p.grad for p in trainable(params)]


def zero(loss):
    loss.zero_grad(set_to_none=True)


@pytest.mark.parametrize("n", [1, 2, 3])
@pytest.mark.parametrize("bounds", ["unit", "asymmetric"])
def test_matches_independent_reference(n, bounds):
    low, high = BOUNDS[bounds]
    loss = build(low, high, n=n)
    assert manual_update.supports(loss)
    batch = make_batch(low, high)
    loss_q, (_, _, ref_cg, ref_pi, ref_ag) = checked_value_loss(
        loss, batch, low, high, functools.partial(manual_update.value_loss_with_grads, loss)
    )
    assert not loss_q.requires_grad
    for g, ref in zip(grads(loss.qvalue_network_params), ref_cg, strict=True):
        torch.testing.assert_close(g, ref, atol=1e-5, rtol=1e-5)
    assert all(p.grad is None for p in loss.actor_network_params.values(True, True))

    zero(loss)
    loss_pi, meta_pi = manual_update.actor_loss_with_grads(loss, batch)
    torch.testing.assert_close(loss_pi, ref_pi, atol=1e-5, rtol=1e-5)
    for g, ref in zip(grads(loss.actor_network_params), ref_ag, strict=True):
        torch.testing.assert_close(g, ref, atol=1e-5, rtol=1e-5)
    # the actor's gradient never reaches a critic parameter
    assert all(p.grad is None for p in loss.qvalue_network_params.values(True, True))


def _same_as_autograd(loss: TD3Loss, batch: TensorDict, tol: float = 1e-5) -> None:
    """Both losses, values, metadata and every gradient: hand-written vs autograd."""
    twin = copy.deepcopy(loss)
    for name in ("value", "actor"):
        zero(loss), zero(twin)
        torch.manual_seed(7)
        got, got_meta = getattr(manual_update, f"{name}_loss_with_grads")(loss, batch)
        torch.manual_seed(7)
        want, want_meta = getattr(twin, f"{name}_loss")(batch)
        want.backward()
        torch.testing.assert_close(got, want.detach(), atol=tol, rtol=tol)
        assert got_meta.keys() == want_meta.keys()
        for key in got_meta:
            torch.testing.assert_close(got_meta[key], want_meta[key].detach(), atol=tol, rtol=tol)
        for params in ("qvalue_network_params", "actor_network_params"):
            mine, theirs = grads(getattr(loss, params)), grads(getattr(twin, params))
            assert [g is None for g in mine] == [g is None for g in theirs], params
            for g, ref in zip(mine, theirs):
                if ref is not None:
                    assert g.dtype == ref.dtype == torch.float32
                    torch.testing.assert_close(g, ref, atol=tol, rtol=tol)


@pytest.mark.parametrize("case", ["weights", "l1", "smooth_l1", "sum", "mask"])
def test_every_loss_variant_matches_autograd(case):
    low, high = BOUNDS["asymmetric"]
    kw = {"loss_function": case} if case in ("l1", "smooth_l1") else {}
    if case == "sum":
        kw["reduction"] = "sum"
    loss = build(low, high, n=2, **kw)
    batch = make_batch(low, high)
    if case == "weights":
        batch.set("priority_weight", torch.rand(B))
    if case == "mask":
        mask = torch.rand(B, 1) < 0.7
        batch.set(("collector", "mask"), mask)
        assert any(batch.get(k, None) is not None for k in loss._loss_mask_keys())
    _same_as_autograd(loss, batch)


def test_torchrl_mlp_with_tanh_and_action_first_critic_matches_autograd():
    from torchrl.modules import MLP

    spec = Bounded(-2.0, 3.0, shape=(3,))
    torch.manual_seed(0)
    actor = TensorDictModule(
        nn.Sequential(MLP(in_features=5, out_features=3, num_cells=[16, 8]), nn.Tanh()),
        in_keys=["observation"],
        out_keys=["action"],
    )
    # action first: the actor's gradient must be read from the right columns
    critic = TensorDictModule(
        MLP(in_features=8, out_features=1, num_cells=[16, 8]),
        in_keys=["action", "observation"],
        out_keys=["state_action_value"],
    )
    loss = TD3Loss(actor, critic, action_spec=spec)
    assert manual_update.supports(loss) and loss._fused_calls.critic_program is not None
    low, high = spec.space.low, spec.space.high
    _same_as_autograd(loss, make_batch(low, high))


def test_batch_with_two_dims_matches_autograd():
    low, high = BOUNDS["unit"]
    loss = build(low, high)
    batch = make_batch(low, high).reshape(4, B // 4)
    _same_as_autograd(loss, batch)


def test_gradients_accumulate_like_backward():
    low, high = BOUNDS["unit"]
    loss = build(low, high, policy_noise=0.0)  # deterministic, so two calls agree
    batch = make_batch(low, high)
    manual_update.value_loss_with_grads(loss, batch)
    once = [g.clone() for g in grads(loss.qvalue_network_params)]
    manual_update.value_loss_with_grads(loss, batch)
    for g, g1 in zip(grads(loss.qvalue_network_params), once):
        torch.testing.assert_close(g, 2 * g1)


def test_frozen_parameters_get_no_gradient():
    low, high = BOUNDS["unit"]
    loss = build(low, high)
    frozen = loss.actor_network_params.get(("module", "0", "0", "weight"))
    frozen.requires_grad_(False)
    manual_update.actor_loss_with_grads(loss, make_batch(low, high))
    assert frozen.grad is None
    assert loss.actor_network_params.get(("module", "0", "0", "bias")).grad is not None


@pytest.mark.parametrize("n", [1, 2])
def test_bf16_matmuls_match_autograd_in_bf16(n):
    """matmul_dtype=bfloat16: the same casts as the autograd path, fp32 gradients for fp32 weights."""
    low, high = BOUNDS["asymmetric"]
    loss = build(low, high, n=n, matmul_dtype=torch.bfloat16)
    assert manual_update.supports(loss)
    _same_as_autograd(loss, make_batch(low, high))


@pytest.mark.parametrize("why", ["compiled", "reduction_none", "silu", "generic"])
def test_unsupported_losses_say_so(why):
    low, high = BOUNDS["unit"]
    if why == "silu":
        spec = Bounded(low=low, high=high)
        actor = TensorDictModule(
            nn.Sequential(nn.Linear(5, 8), nn.SiLU(), nn.Linear(8, 2), nn.Tanh()),
            in_keys=["observation"],
            out_keys=["action"],
        )
        critic = TensorDictModule(
            nn.Sequential(nn.Linear(7, 8), nn.ReLU(), nn.Linear(8, 1)),
            in_keys=["observation", "action"],
            out_keys=["state_action_value"],
        )
        loss = TD3Loss(actor, critic, action_spec=spec)
    else:
        kw = {"reduction_none": {"reduction": "none"}, "generic": {"fast_path": False}}.get(why, {})
        loss = build(low, high, **kw)
        if why == "compiled":
            loss.compile_losses()
    assert not manual_update.supports(loss)
    with pytest.raises(RuntimeError, match="hand-written gradients"):
        manual_update.value_loss_with_grads(loss, make_batch(low, high))


def _hook(loss, manual):
    opt_q, opt_pi = make_optimizers(loss, lr_critic=1e-3, lr_actor=1e-3)
    return DelayedUpdateHook(loss, opt_q, opt_pi, TargetUpdater(loss, tau=0.05), manual_grads=manual)


def test_hook_trains_the_same_with_either_gradients():
    low, high = BOUNDS["asymmetric"]
    loss = build(low, high)
    twin = copy.deepcopy(loss)
    fast, slow = _hook(loss, None), _hook(twin, False)
    assert fast._manual() and not slow._manual()
    for seed in range(6):
        batch = make_batch(low, high, seed=seed)
        torch.manual_seed(seed)
        out_fast = fast.step(batch)
        torch.manual_seed(seed)
        out_slow = slow.step(batch)
        torch.testing.assert_close(out_fast["loss_qvalue"], out_slow["loss_qvalue"], atol=1e-5, rtol=1e-5)
    assert fast.num_actor_updates == 3
    for (key, a), b in zip(loss.state_dict().items(), twin.state_dict().values()):
        torch.testing.assert_close(a, b, atol=1e-5, rtol=1e-5, msg=key)


def test_hook_manual_true_needs_a_loss_that_supports_it():
    low, high = BOUNDS["unit"]
    hook = _hook(build(low, high, fast_path=False), True)
    with pytest.raises(RuntimeError, match="manual_grads=True"):
        hook.step(make_batch(low, high))
    with pytest.raises(ValueError, match="manual_grads"):
        _hook(build(low, high), "yes")


def test_non_finite_loss_on_the_manual_path_leaves_no_gradient_and_no_step():
    low, high = BOUNDS["unit"]
    loss = build(low, high)
    hook = _hook(loss, True)
    batch = make_batch(low, high)
    batch.set(("next", "reward"), torch.full((B, 1), float("nan")))
    before = [p.detach().clone() for p in trainable(loss.qvalue_network_params)]
    with pytest.raises(NonFiniteLossError, match="critic"):
        hook.step(batch)
    assert all(p.grad is None for p in trainable(loss.qvalue_network_params))
    assert all(torch.equal(a, p) for a, p in zip(before, trainable(loss.qvalue_network_params)))


def test_a_subclass_that_changes_a_loss_is_not_bypassed():
    """A subclass overriding value_loss (e.g. to add a penalty) gets autograd in the hook."""
    low, high = BOUNDS["unit"]

    class Penalised(TD3Loss):
        def value_loss(self, tensordict):
            loss, meta = super().value_loss(tensordict)
            return loss + 1.0, meta

    spec = Bounded(low=low, high=high)
    loss = Penalised(make_actor(spec, 5, hidden_sizes=(8,)), make_critic(spec, 5, hidden_sizes=(8,)), action_spec=spec)
    assert not manual_update.supports(loss)
    hook = _hook(loss, None)
    out = hook.step(make_batch(low, high))
    assert not hook._manual() and out["loss_qvalue"] > 1.0


@pytest.mark.parametrize("last", ["linear", "relu", "tanh"])
@pytest.mark.parametrize("ensemble", [False, True])
def test_backward_overwrites_only_its_own_buffers(last, ensemble):
    """The activations' backward runs in place on the gradients the pass made, never on
    the caller's grad_output or the tape (which can be replayed), and gives the same
    gradients as the out-of-place ops."""
    from torch.utils._python_dispatch import TorchDispatchMode

    from td3_rl._fast.fused_mlp import MLPProgram
    from td3_rl._fast.manual_grad import backward_from_tape, forward_with_tape

    torch.manual_seed(0)
    layers = [nn.Linear(5, 16), nn.ReLU(), nn.Linear(16, 8), nn.Tanh(), nn.Linear(8, 3)]
    layers += {"linear": [], "relu": [nn.ReLU()], "tanh": [nn.Tanh()]}[last]
    net = TensorDictModule(nn.Sequential(*layers), in_keys=["x"], out_keys=["y"])
    prog = MLPProgram.from_module(net)
    tensors = [t.detach() for t in prog.tensors(TensorDict.from_module(net))]
    if ensemble:
        tensors = [torch.stack([t, t + 0.1]) for t in tensors]
    x = torch.randn(7, 5)
    out, tape = forward_with_tape(prog, x, tensors, ensemble=ensemble)
    grad_output = torch.randn_like(out)
    kept_grad_output = grad_output.clone()
    kept_tape = [tuple(t.clone() for t in s if t is not None) for s in tape.saved]

    class Count(TorchDispatchMode):
        def __init__(self):
            super().__init__()
            self.calls = []

        def __torch_dispatch__(self, func, types, args=(), kwargs=None):
            self.calls.append(str(func))
            return func(*args, **(kwargs or {}))

    with Count() as count:
        gx, grads = backward_from_tape(prog, tape, grad_output, need_input_grad=True)
    assert torch.equal(grad_output, kept_grad_output)
    for s, kept in zip(tape.saved, kept_tape):
        assert all(torch.equal(a, b) for a, b in zip((t for t in s if t is not None), kept))
    # only an activation that receives the caller's grad_output allocates its result
    out_of_place = [c for c in count.calls if c in ("aten.threshold_backward.default", "aten.tanh_backward.default")]
    assert len(out_of_place) == (0 if last == "linear" else 1)
    gx2, grads2 = backward_from_tape(prog, tape, grad_output, need_input_grad=True)  # the tape replays
    assert torch.equal(gx, gx2) and all(torch.equal(a, b) for a, b in zip(grads, grads2) if a is not None)
    xr = x.clone().requires_grad_()
    leaves = [t.clone().requires_grad_() for t in tensors]
    ref = _replay_with_autograd(prog, xr, leaves, ensemble)
    ref.backward(grad_output)
    assert torch.allclose(gx, xr.grad, atol=1e-6)
    for g, leaf in zip(grads, leaves):
        assert torch.allclose(g, leaf.grad, atol=1e-6)


def _replay_with_autograd(prog, x, leaves, ensemble):
    """The program's forward with autograd, written here from its ops."""
    it, h = iter(leaves), x
    for op in prog.ops:
        if op.kind == "linear":
            w, b = next(it), next(it)
            h = (h @ w.transpose(-1, -2) + b.unsqueeze(-2)) if ensemble else h @ w.t() + b
        else:
            h = op.fn(h)
    return h


@pytest.mark.parametrize("matmul_dtype", [None, torch.bfloat16])
def test_what_an_update_returns_survives_the_next_update(matmul_dtype):
    """Losses, metadata and .grad of one update are untouched by the next (the in-place
    activations work only on buffers a pass made)."""
    low, high = BOUNDS["asymmetric"]
    loss = build(low, high, matmul_dtype=matmul_dtype)
    assert manual_update.supports(loss)
    batch = make_batch(low, high)
    torch.manual_seed(3)
    q_loss, q_meta = manual_update.value_loss_with_grads(loss, batch.clone())
    a_loss, a_meta = manual_update.actor_loss_with_grads(loss, batch.clone())
    kept = [q_loss, a_loss, *q_meta.values(), *a_meta.values()] + [
        p.grad for p in loss.parameters() if p.grad is not None
    ]
    copies = [t.clone() for t in kept]
    for p in loss.parameters():
        p.grad = None
    other = make_batch(low, high, seed=2)
    manual_update.value_loss_with_grads(loss, other)
    manual_update.actor_loss_with_grads(loss, other)
    assert all(torch.equal(t, c) for t, c in zip(kept, copies))


def test_a_compiled_hand_written_update_matches_the_eager_one():
    """A user's torch.compile around the *_with_grads calls traces them and gives the same numbers."""
    low, high = BOUNDS["unit"]
    eager, compiled = build(low, high), build(low, high)
    batch = make_batch(low, high)

    def update(loss):
        torch.manual_seed(0)
        q_loss, _ = manual_update.value_loss_with_grads(loss, batch.clone())
        a_loss, _ = manual_update.actor_loss_with_grads(loss, batch.clone())
        return q_loss, a_loss

    ref = update(eager)
    got = torch.compile(update, backend="eager")(compiled)
    assert all(torch.allclose(a, b, rtol=1e-5, atol=1e-6) for a, b in zip(ref, got))
    for p, q in zip(eager.parameters(), compiled.parameters()):
        assert (p.grad is None) == (q.grad is None)
        if p.grad is not None:
            assert torch.allclose(p.grad, q.grad, rtol=1e-4, atol=1e-6)
