"""Workspace buffers: reused memory, the same numbers, and nothing a caller keeps is ever overwritten."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F
from td3_cases import BOUNDS, build, make_batch

from td3_rl._fast import manual_update
from td3_rl._fast.workspace import Workspace
from td3_rl.modules.networks import ensemble_linear


def test_a_slot_keeps_its_buffer_until_shape_dtype_or_device_change():
    ws = Workspace()
    like = torch.zeros(1)
    a = ws.buffer("x", (3, 4), like)
    assert ws.buffer("x", (3, 4), like) is a
    assert ws.buffer("y", (3, 4), like) is not a  # another slot, another buffer
    b = ws.buffer("x", (2, 4), like)
    assert b is not a and b.shape == (2, 4)
    c = ws.buffer("x", (2, 4), like.double())
    assert c is not b and c.dtype == torch.float64
    assert ws.nbytes() == 2 * 4 * 8 + 3 * 4 * 4
    ws.clear()
    assert ws.nbytes() == 0


@pytest.mark.parametrize("bias", [True, False])
@pytest.mark.parametrize("shape", ["single", "shared", "stacked"])
def test_linear_matches_the_layers_it_replaces(bias, shape):
    torch.manual_seed(0)
    ws = Workspace()
    if shape == "single":
        h, w, b = torch.randn(5, 3), torch.randn(4, 3), torch.randn(4)
        b = b if bias else None
        ref, got = F.linear(h, w, b), ws.linear(0, h, w, b)
    else:
        h = torch.randn(5, 3) if shape == "shared" else torch.randn(2, 5, 3)
        w, b = torch.randn(2, 4, 3), (torch.randn(2, 4) if bias else None)
        ref, got = ensemble_linear(h, w, b), ws.linear(0, h, w, b, ensemble=True)
    assert got.shape == ref.shape
    assert torch.equal(got, ref)
    again = ws.linear(0, h, w, b, ensemble=shape != "single")
    assert again.data_ptr() == got.data_ptr()


def test_other_ranks_get_a_fresh_result_or_a_clear_error():
    ws = Workspace()
    h, w = torch.randn(2, 5, 3), torch.randn(4, 3)
    assert torch.equal(ws.linear(0, h, w, None), F.linear(h, w))  # a [.., B, in] batch: plain F.linear
    assert ws.nbytes() == 0
    with pytest.raises(ValueError, match=r"\[B, in\] or \[N, B, in\]"):
        ws.linear(0, torch.randn(1, 2, 5, 3), torch.randn(2, 4, 3), None, ensemble=True)
    a, b = torch.randn(2, 3, 4), torch.randn(4, 5)
    assert torch.equal(ws.matmul(0, a, b), a @ b)
    for a, b in ((torch.randn(3, 4), torch.randn(4, 5)), (torch.randn(2, 3, 4), torch.randn(2, 4, 5))):
        assert torch.equal(ws.matmul(1, a, b), a @ b)


def test_program_run_reuses_hidden_buffers_but_returns_a_fresh_output():
    low, high = BOUNDS["unit"]
    loss = build(low, high)
    prog = loss._fused_calls.actor_program
    tensors = prog.tensors(loss.actor_network_params, detach=True)
    x = torch.randn(6, tensors[0].shape[-1])
    ws = Workspace()
    ref = prog.run(x, tensors)
    first = prog.run(x, tensors, workspace=ws)
    held = ws.nbytes()
    second = prog.run(x * 2, tensors, workspace=ws)
    assert torch.equal(first, ref) and held > 0 and ws.nbytes() == held
    assert first.data_ptr() != second.data_ptr()  # the output is not a workspace buffer
    assert torch.equal(first, ref)  # ... so the second call left the first's result alone
    # With autograd tracking the parameters the workspace is not used.
    tracked = prog.tensors(loss.actor_network_params)
    ws2 = Workspace()
    out = prog.run(x, tracked, workspace=ws2)
    assert out.requires_grad and ws2.nbytes() == 0


@pytest.mark.parametrize("matmul_dtype", [None, torch.bfloat16])
def test_what_an_update_returns_survives_the_next_update(matmul_dtype):
    """Losses, metadata and .grad of one update are untouched by the next, which reuses the workspaces."""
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
    for ws in loss._fused_calls.workspaces.values():
        for buf in ws._buffers.values():
            assert all(t.untyped_storage().data_ptr() != buf.untyped_storage().data_ptr() for t in kept)
    held = sum(ws.nbytes() for ws in loss._fused_calls.workspaces.values())
    assert held > 0
    for p in loss.parameters():
        p.grad = None
    other = make_batch(low, high, seed=2)
    manual_update.value_loss_with_grads(loss, other)
    manual_update.actor_loss_with_grads(loss, other)
    assert all(torch.equal(t, c) for t, c in zip(kept, copies))
    assert sum(ws.nbytes() for ws in loss._fused_calls.workspaces.values()) == held  # reused, not grown


def test_a_compiled_hand_written_update_skips_the_workspaces():
    """A user's torch.compile around the *_with_grads calls traces the fresh-tensor path."""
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
    assert sum(ws.nbytes() for ws in compiled._fused_calls.workspaces.values()) == 0
    for p, q in zip(eager.parameters(), compiled.parameters()):
        assert (p.grad is None) == (q.grad is None)
        if p.grad is not None:
            assert torch.allclose(p.grad, q.grad, rtol=1e-4, atol=1e-6)
