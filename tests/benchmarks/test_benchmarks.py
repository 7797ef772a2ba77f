"""The benchmark scripts run, and their probes time the same math as td3_rl."""

from __future__ import annotations

import contextlib
import importlib.util
import io
from pathlib import Path

import pytest
import torch

ROOT = Path(__file__).parents[2] / "benchmarks"


def _load(name: str):
    spec = importlib.util.spec_from_file_location(name, ROOT / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


bench_update = _load("bench_update")
bench_batched_linear = _load("bench_batched_linear")


def test_bench_update_prints_every_row_and_the_ratios():
    threads = torch.get_num_threads()
    out = io.StringIO()
    try:
        with contextlib.redirect_stdout(out):
            med = bench_update.main(
                "--hidden 16 16 --batch 8 --updates 2 --repeats 1 --warmup 1 --threads 1 --bf16 --tune-malloc".split()
            )
    finally:
        torch.set_num_threads(threads)
    assert set(med) == {
        "td3_rl",
        "td3_rl, autograd backward",
        "torchrl TD3Loss+SoftUpdate",
        "plain eager PyTorch",
        "matrix products only",
        "td3_rl, matmul_dtype=bfloat16",
        "td3_rl, bfloat16, autograd backward",
    }
    assert all(v > 0 for v in med.values())
    assert "td3_rl / this" in out.getvalue() and "faults/update" in out.getvalue()
    assert "malloc tuned" in out.getvalue()


def _run_beside_td3_rl(make_probe, exact: bool):
    """td3_rl's update and a probe on the same batches and smoothing noise; their losses agree."""
    batches = bench_update.make_batches(4, 8)
    torch.manual_seed(0)
    shipped = bench_update.td3_rl_update((16, 16), 1e-3)
    torch.manual_seed(0)
    probe = make_probe((16, 16), 1e-3)
    same = torch.equal if exact else (lambda x, y: torch.allclose(x, y, rtol=1e-5))
    for i, batch in enumerate(batches):
        torch.manual_seed(i)  # the same smoothing noise
        a = shipped(batch.clone())
        torch.manual_seed(i)
        b = probe(batch.clone())
        assert same(a["loss_qvalue"], b["loss_qvalue"]) and same(a["loss_actor"], b["loss_actor"])
    return shipped, probe


def test_stock_plumbing_probe_runs_the_same_update_and_restores_the_shortcuts():
    import td3_rl._fast.fused_mlp as fused
    from td3_rl._fast.optim import LeanAdam

    kept = (fused._direct_leaves, LeanAdam.zero_grad)
    _run_beside_td3_rl(bench_update.td3_rl_stock_plumbing_update, exact=True)  # the same math, bit for bit
    assert (fused._direct_leaves, LeanAdam.zero_grad) == kept


def test_fresh_buffers_probe_runs_the_same_update_without_workspaces_and_restores_the_kernels():
    import td3_rl._fast.manual_grad as mg

    kept = (mg._threshold_backward_into, mg._tanh_backward_into)
    # equal up to the order of one bias-gradient sum (the gradient's memory layout differs)
    shipped, probe = _run_beside_td3_rl(bench_update.td3_rl_fresh_buffers_update, exact=False)
    assert (mg._threshold_backward_into, mg._tanh_backward_into) == kept
    assert all(ws is None for ws in probe.loss._fused_calls.workspaces.values())
    assert sum(ws.nbytes() for ws in shipped.__self__.loss_module._fused_calls.workspaces.values()) > 0


def test_batched_linear_matches_autograd_bmm_with_contiguous_weight_grads():
    """What the autograd-bmm probe swaps out: the same gradients, in the weights' own layout."""
    from td3_rl.modules.networks import _batched_linear, ensemble_linear

    torch.manual_seed(0)
    h = torch.randn(3, 8, 5, dtype=torch.float64, requires_grad=True)
    w = torch.randn(3, 4, 5, dtype=torch.float64, requires_grad=True)
    b = torch.randn(3, 4, dtype=torch.float64, requires_grad=True)
    g = torch.randn(3, 8, 4, dtype=torch.float64)
    grads = []
    for fn in (ensemble_linear, _batched_linear):
        out = fn(h, w, b)
        grads.append(torch.autograd.grad(out, (h, w, b), g))
        if fn is ensemble_linear:
            assert out.grad_fn.name().endswith("_BatchedLinearBackward")
    for mine, ref in zip(*grads):
        torch.testing.assert_close(mine, ref)
    assert grads[0][1].is_contiguous()
    assert torch.autograd.gradcheck(ensemble_linear, (h, w, b))
    assert torch.autograd.gradcheck(lambda h, w: ensemble_linear(h, w, None), (h, w))


def test_batched_linear_under_vmap_uses_the_vmap_capable_function():
    """``torch.vmap`` needs the ``setup_context`` form; outside vmap the cheaper form runs."""
    from td3_rl.modules.networks import _batched_linear, ensemble_linear

    torch.manual_seed(0)
    h = torch.randn(2, 3, 8, 5, dtype=torch.float64)
    w = torch.randn(3, 4, 5, dtype=torch.float64, requires_grad=True)
    b = torch.randn(3, 4, dtype=torch.float64, requires_grad=True)
    out = torch.vmap(ensemble_linear, (0, None, None))(h, w, b)
    ref = torch.stack([_batched_linear(h[i], w, b) for i in range(2)])
    torch.testing.assert_close(out, ref)
    g = torch.randn_like(out)
    torch.testing.assert_close(torch.autograd.grad(out, (w, b), g), torch.autograd.grad(ref, (w, b), g))


def test_bench_batched_linear_prints_its_three_rows():
    threads = torch.get_num_threads()
    out = io.StringIO()
    try:
        with contextlib.redirect_stdout(out):
            bench_batched_linear.main(["--calls", "3", "--repeats", "1"])
    finally:
        torch.set_num_threads(threads)
    text = out.getvalue()
    assert "setup_context form" in text and "autograd baddbmm" in text and "this / first" in text


@pytest.mark.parametrize("manual_grads", [True, False])
def test_profile_train_accounts_for_the_whole_window(manual_grads):
    profile_train = _load("profile_train")
    threads = torch.get_num_threads()
    try:
        timer, elapsed, steps = profile_train.profile(
            random_steps=100, steps=150, buffer=1000, threads=1, manual_grads=manual_grads
        )
    finally:
        torch.set_num_threads(threads)
    assert steps == 100  # batches 2 and 3 collected, batches 1 and 2 updated, in the window
    assert timer.calls["collection"] == 2 and timer.calls["update"] == 100 and timer.calls["replay sample"] == 100
    actor = "update: actor loss and its gradients (hand-written)" if manual_grads else "update: actor loss forward"
    assert timer.calls[actor] == 50  # the delayed actor: every second update
    parts = sum(v for k, v in timer.seconds.items() if k.startswith("update: "))
    assert 0 < parts < timer.seconds["update"]
    outside = sum(v for k, v in timer.seconds.items() if not k.startswith("update: "))
    assert 0 < outside < elapsed


def _interleaved_profile(**switch: bool):
    """profile_train.profile over 4 timed batches of 50, switching what ``switch`` names."""
    profile_train = _load("profile_train")
    threads = torch.get_num_threads()
    try:
        timer, _, _ = profile_train.profile(random_steps=100, steps=250, buffer=1000, threads=1, **switch)
    finally:
        torch.set_num_threads(threads)
    return timer


def test_profile_train_interleaves_the_gradient_paths_batch_by_batch():
    timer = _interleaved_profile(interleave_grads=True)
    # 200 timed updates in 4 batches of 50, two per path
    assert timer.calls["update, hand-written gradients"] == 100 and timer.calls["update, autograd"] == 100
    assert timer.calls["update: actor loss and its gradients (hand-written)"] == 50
    assert timer.calls["update: actor loss forward"] == 50


def test_profile_train_interleaves_the_replay_readers_batch_by_batch():
    timer = _interleaved_profile(interleave_sample=True)
    # 200 timed batches in 4 collected batches of 50, two per reader
    assert timer.calls["replay sample, UniformBatchReader"] == 100 and timer.calls["replay sample, sample()"] == 100
    assert "replay sample" not in timer.calls


@pytest.mark.parametrize("flag", ["--interleave-grads", "--interleave-sample"])
def test_profile_train_interleave_prints_both_settings_and_their_ratio(flag):
    profile_train = _load("profile_train")
    out, threads = io.StringIO(), torch.get_num_threads()
    try:
        with contextlib.redirect_stdout(out):
            profile_train.main([flag, "--random", "100", "--steps", "150", "--buffer", "1000", "--threads", "1"])
    finally:
        torch.set_num_threads(threads)
    text = out.getvalue()
    assert "switched at every batch" in text and "% of a training step" in text and text.count("| ") >= 3


def test_bench_sample_compares_the_readers_on_the_same_batches():
    bench_sample = _load("bench_sample")
    out, threads = io.StringIO(), torch.get_num_threads()
    try:
        with contextlib.redirect_stdout(out):
            bench_sample.main("--capacity 2000 --filled 1000 --batch 32 --calls 20 --repeats 2 --threads 1".split())
    finally:
        torch.set_num_threads(threads)
    text = out.getvalue()
    assert "same batch for the same seed: yes" in text and "reader / sample():" in text


def test_bench_update_isolate_runs_each_measurement_in_its_own_process():
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        med = bench_update.main("--hidden 8 --batch 4 --updates 2 --repeats 1 --warmup 1 --threads 1 --isolate".split())
    assert set(med) == {
        "td3_rl",
        "td3_rl, autograd backward",
        "torchrl TD3Loss+SoftUpdate",
        "plain eager PyTorch",
        "matrix products only",
    }
    assert all(v > 0 for v in med.values())
    assert "each measurement in its own process" in out.getvalue()
