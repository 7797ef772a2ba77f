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
                "--hidden 16 16 --batch 8 --updates 2 --repeats 1 --warmup 1 --threads 1 --bf16".split()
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
    assert "malloc glibc defaults" in out.getvalue()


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


def test_out_of_place_backward_probe_runs_the_same_update_and_restores_the_kernels():
    import td3_rl._fast.manual_grad as mg

    kept = (mg._threshold_backward_into, mg._tanh_backward_into)
    _run_beside_td3_rl(bench_update.td3_rl_out_of_place_backward_update, exact=True)  # the same math, bit for bit
    assert (mg._threshold_backward_into, mg._tanh_backward_into) == kept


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


# ---------------------------------------------------------------- bench_train
bench_train = _load("bench_train")


def _train_row(variant: str, run_dir: Path):
    """A bench_train td3_rl row on Pendulum with tiny networks, 100 training steps: its trainer and
    which internals it ran with (read after building, before training)."""
    threads = torch.get_num_threads()
    try:
        trainer = bench_train.build_td3_rl(
            variant,
            random_steps=100,
            steps=100,
            buffer=1000,
            frames_per_batch=50,
            run_dir=run_dir,
            task="Pendulum-v1",
            hidden=(32, 32),
            batch=32,
            threads=1,
        )
        on = _internals_on(trainer)
        trainer.train()
        trainer.td3.eval_env.close()
    finally:
        torch.set_num_threads(threads)
    assert trainer.collected_frames == 200 and trainer.td3.hook.num_updates >= 100
    return trainer, on


def _internals_on(trainer) -> set[str]:
    """The speed internals (bench_train's names) that ``trainer`` trains with."""
    from td3_rl._fast import manual_update
    from td3_rl._fast.collector import TransitionCollector
    from td3_rl._fast.optim import LeanAdam

    run = trainer.td3
    loss, hook, reader = run.loss, run.hook, run.batch_reader
    fused = loss._fused_calls
    on = {
        "fused program": fused is not None and loss.calls is fused,
        "hand-written backward": hook.manual_grads is not False and manual_update.supports(loss),
        "LeanAdam": all(type(o) is LeanAdam for o in (hook.critic_optimizer, hook.actor_optimizer)),
        "replay reader": getattr(reader.sample, "__func__", None) is type(reader).sample,
        "subnormal flushing": run.config.flush_denormal,
        "lean collector": type(run.collector) is TransitionCollector,
    }
    return {name for name, value in on.items() if value}


ALL_INTERNALS = {
    "fused program",
    "hand-written backward",
    "LeanAdam",
    "replay reader",
    "subnormal flushing",
    "lean collector",
}
# What each row runs without, and how its run compares with td3_rl's: "exact" where the
# row computes the same numbers, "close" where float rounding differs, None where the
# runs differ by design.
_ROWS = {
    # The reference calls have no hand-written backward.
    "td3_rl_without_fused_program": ({"fused program", "hand-written backward"}, "close"),
    "td3_rl_without_manual_grads": ({"hand-written backward"}, "close"),
    "td3_rl_without_lean_adam": ({"LeanAdam"}, "exact"),  # the same fused kernel
    "td3_rl_without_replay_reader": ({"replay reader"}, "exact"),  # the same batches
    "td3_rl_without_flush": ({"subnormal flushing"}, "exact"),  # no weight moves (tests/_fast/test_optim.py)
    "td3_rl_without_lean_collector": ({"lean collector"}, None),  # TorchRL's collector draws other random actions
}


@pytest.fixture(scope="module")
def shipped_actor(tmp_path_factory):
    """td3_rl's row as it ships (every internal on): its actor's parameters after the tiny run."""
    trainer, on = _train_row("td3_rl", tmp_path_factory.mktemp("td3_rl") / "run")
    assert on == ALL_INTERNALS and trainer.td3.batch_reader.is_direct()  # a uniform in-memory buffer
    return [p.detach().clone() for p in trainer.td3.loss.actor_network_params.values(True, True)]


def test_bench_train_internal_rows_cover_every_internal():
    assert set(_ROWS) == set(bench_train.INTERNAL_ROWS)


@pytest.mark.parametrize("variant", list(_ROWS))
def test_bench_train_internal_row_undoes_exactly_its_internal(variant, tmp_path, shipped_actor):
    off, same_run = _ROWS[variant]
    assert bench_train.TD3_RL_ROWS[variant].internal in off
    trainer, on = _train_row(variant, tmp_path / "run")
    assert on == ALL_INTERNALS - off, f"{variant} trains without {sorted(ALL_INTERNALS - on)}, not {sorted(off)}"
    hook = trainer.td3.hook
    if variant == "td3_rl_without_lean_adam":  # stock fused Adam over the same parameters
        assert all(type(o) is torch.optim.Adam for o in (hook.critic_optimizer, hook.actor_optimizer))
        assert hook.critic_optimizer.param_groups[0]["fused"] and hook.actor_optimizer.param_groups[0]["fused"]
        params = trainer.td3.loss.qvalue_network_params.values(True, True)
        assert all(p is q for p, q in zip(hook.critic_optimizer.param_groups[0]["params"], params))
    if variant == "td3_rl_without_replay_reader":
        assert trainer.td3.batch_reader.sample == trainer.td3.replay_buffer.sample
    actor = [p.detach() for p in trainer.td3.loss.actor_network_params.values(True, True)]
    if same_run == "exact":
        assert all(torch.equal(a, b) for a, b in zip(actor, shipped_actor))
    elif same_run == "close":
        for a, b in zip(actor, shipped_actor):
            torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-5)


def test_bench_train_rows_keep_their_names_and_aliases():
    rows = bench_train.TD3_RL_ROWS
    assert set(bench_train.IMPLS) >= {"td3_rl", "sb3", "torchrl", "plain", "td3_rl_bf16", "td3_rl_compile"}
    assert rows["td3_rl_autograd"] is rows["td3_rl_without_manual_grads"]
    assert rows["td3_rl_no_flush"] is rows["td3_rl_without_flush"]
    assert {rows[r].internal for r in bench_train.INTERNAL_ROWS} == {
        "fused program",
        "hand-written backward",
        "LeanAdam",
        "replay reader",
        "subnormal flushing",
        "lean collector",
    }
    assert all(r.startswith(("td3_rl_without_", "td3_rl_with_")) for r in bench_train.INTERNAL_ROWS)


def test_bench_train_stock_fused_adam_copies_groups_and_refuses_a_stepped_optimizer():
    from td3_rl._fast.optim import LeanAdam

    w = torch.nn.Parameter(torch.ones(3))
    lean = LeanAdam([w], lr=3e-4)
    stock = bench_train.stock_fused_adam(lean)
    assert type(stock) is torch.optim.Adam and stock.param_groups[0]["params"][0] is w
    assert {k: v for k, v in stock.param_groups[0].items() if k != "params"} == {
        k: v for k, v in lean.param_groups[0].items() if k != "params"
    }
    w.grad = torch.ones(3)
    lean.step()
    with pytest.raises(RuntimeError, match="before its first step"):
        bench_train.stock_fused_adam(lean)


def test_bench_train_internals_alternates_the_rows_and_prints_what_each_buys(monkeypatch):
    rates = {row: 100.0 for row in bench_train.INTERNAL_ROWS}
    rates.update(td3_rl=100.0, td3_rl_without_fused_program=80.0)
    calls = []

    def fake_measure(impl, args, buffer=None):
        calls.append(impl)
        return {"steps_per_s": rates[impl], "peak_rss_mib": 1.0}

    monkeypatch.setattr(bench_train, "measure", fake_measure)
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        med = bench_train.main(["--internals", "--repeats", "2"])
    rows = ["td3_rl", *bench_train.INTERNAL_ROWS]
    assert calls == rows + rows[1:] + rows[:1]  # the second repeat starts one row later
    assert {impl for impl, _ in med} == set(rows)
    text = out.getvalue()
    assert "| fused program | td3_rl_without_fused_program |" in text and "| 1.250 | 1.250 | yes |" in text
    assert "fused program alone (both on autograd): without_manual_grads / without_fused_program = 1.250" in text
    figures = bench_train.what_internals_buy({impl: [rates[impl]] * 2 for impl in rows})
    assert [f["internal"] for f in figures if f["keep"]] == ["fused program"]


def test_bench_train_only_accepts_the_internal_rows_and_internals_excludes_only(monkeypatch, capsys):
    calls = []
    monkeypatch.setattr(
        bench_train,
        "measure",
        lambda impl, args, buffer=None: calls.append(impl) or {"steps_per_s": 1.0, "peak_rss_mib": 1.0},
    )
    with contextlib.redirect_stdout(io.StringIO()):
        bench_train.main(["--only", "td3_rl", "td3_rl_without_lean_adam", "td3_rl_autograd", "--repeats", "1"])
    assert calls == ["td3_rl", "td3_rl_without_lean_adam", "td3_rl_autograd"]
    with pytest.raises(SystemExit):
        bench_train.main(["--internals", "--only", "td3_rl"])
    assert "not allowed with argument" in capsys.readouterr().err
