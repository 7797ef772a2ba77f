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


def test_openblas_probe_runs_the_same_update_and_restores_the_gemms():
    import td3_rl._fast.fused_mlp as fused
    import td3_rl._fast.manual_grad as mg

    kept = (mg.F, fused.F, mg.ensemble_linear, fused.ensemble_linear, mg._linear_param_grads, mg._linear_input_grad)
    _run_beside_td3_rl(bench_update.td3_rl_openblas_update, exact=False)  # another BLAS: equal up to rounding
    assert (
        mg.F,
        fused.F,
        mg.ensemble_linear,
        fused.ensemble_linear,
        mg._linear_param_grads,
        mg._linear_input_grad,
    ) == kept


def test_batched_linear_matches_autograd_bmm_with_contiguous_weight_grads():
    """What the autograd-bmm probe swaps out: the same gradients, in the weights' own layout."""
    from td3_rl._fast.batched_linear import batched_linear, ensemble_linear

    torch.manual_seed(0)
    h = torch.randn(3, 8, 5, dtype=torch.float64, requires_grad=True)
    w = torch.randn(3, 4, 5, dtype=torch.float64, requires_grad=True)
    b = torch.randn(3, 4, dtype=torch.float64, requires_grad=True)
    g = torch.randn(3, 8, 4, dtype=torch.float64)
    grads = []
    for fn in (ensemble_linear, batched_linear):
        out = fn(h, w, b)
        grads.append(torch.autograd.grad(out, (h, w, b), g))
        if fn is ensemble_linear:
            assert out.grad_fn.name().endswith("BatchedLinearBackward")
    for mine, ref in zip(*grads):
        torch.testing.assert_close(mine, ref)
    assert grads[0][1].is_contiguous()
    assert torch.autograd.gradcheck(ensemble_linear, (h, w, b))
    assert torch.autograd.gradcheck(lambda h, w: ensemble_linear(h, w, None), (h, w))


def test_batched_linear_under_vmap_uses_the_vmap_capable_function():
    """``torch.vmap`` needs the ``setup_context`` form; outside vmap the cheaper form runs."""
    from td3_rl._fast.batched_linear import batched_linear, ensemble_linear

    torch.manual_seed(0)
    h = torch.randn(2, 3, 8, 5, dtype=torch.float64)
    w = torch.randn(3, 4, 5, dtype=torch.float64, requires_grad=True)
    b = torch.randn(3, 4, dtype=torch.float64, requires_grad=True)
    out = torch.vmap(ensemble_linear, (0, None, None))(h, w, b)
    ref = torch.stack([batched_linear(h[i], w, b) for i in range(2)])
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


def test_profile_train_interleaves_the_optimizer_paths_batch_by_batch():
    timer = _interleaved_profile(interleave_adam=True)
    # 200 timed updates in 4 batches of 50: 200 critic and 100 actor steps, half per path
    assert timer.calls["Adam, LeanAdam"] == 150 and timer.calls["Adam, stock fused Adam"] == 150
    assert "update: critic Adam" not in timer.calls


def test_profile_train_refuses_two_interleaves_at_once():
    profile_train = _load("profile_train")
    with pytest.raises(SystemExit) as err, contextlib.redirect_stderr(io.StringIO()):
        profile_train.main(["--interleave-grads", "--interleave-adam"])
    assert err.value.code == 2


@pytest.mark.parametrize("flag", ["--interleave-grads", "--interleave-sample", "--interleave-adam"])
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


def test_profile_train_compare_alternates_settings_with_their_environments(monkeypatch):
    profile_train = _load("profile_train")
    seen = []

    def fake_child(cmd, what, env=None):
        seen.append(env.get("OMP_WAIT_POLICY", "default"))
        total = {"default": 10.0, "ACTIVE": 8.0, "PASSIVE": 12.5}[seen[-1]]
        return {"collection": total / 2, "total": total}

    monkeypatch.setattr(profile_train, "child_result", fake_child)
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        profile_train.main(["--compare-omp-wait", "--repeats", "2"])
    # in turn, reversed in the second repeat, each child in its own environment
    assert seen == ["default", "ACTIVE", "PASSIVE", "PASSIVE", "ACTIVE", "default"]
    text = out.getvalue()
    assert "| collection | 5.000 | 4.000 | 6.250 | 0.80 | 1.25 |" in text
    assert "OMP_WAIT_POLICY=ACTIVE / libgomp's default wait: per repeat 1.250, 1.250; median 1.250" in text
    assert "OMP_WAIT_POLICY=PASSIVE / libgomp's default wait: per repeat 0.800, 0.800; median 0.800" in text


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


# ------------------------------------------------------- peers (CleanRL, LeanRL)
peer_runner = _load("peer_runner")


def test_peer_runner_size_map_resizes_only_the_peer_width():
    hidden = (400, 300)
    assert peer_runner.map_sizes(26, 256, hidden) == (26, 400)  # first hidden layer
    assert peer_runner.map_sizes(256, 256, hidden) == (400, 300)  # second
    assert peer_runner.map_sizes(256, 6, hidden) == (300, 6)  # output
    assert peer_runner.map_sizes(32, 6, hidden) == (32, 6)  # not a peer-width layer
    built = [{"peer": [26, 256], "built": [26, 400]}, {"peer": [256, 256], "built": [400, 300]}]
    with pytest.raises(AssertionError, match="output"):
        peer_runner.check_resized(built, hidden)
    peer_runner.check_resized([*built, {"peer": [256, 1], "built": [300, 1]}], hidden)
    with pytest.raises(AssertionError, match="256 wide"):
        peer_runner.check_resized([*built, {"peer": [256, 1], "built": [300, 1]}, {"built": [3, 256]}], hidden)


def test_peer_runner_resized_linear_builds_the_mapped_shapes_and_restores_linear():
    original = torch.nn.Linear.__init__
    with peer_runner.resized_linear((40, 30)) as built:
        layers = [torch.nn.Linear(5, 256), torch.nn.Linear(256, 256, device="meta"), torch.nn.Linear(256, 2)]
    assert [tuple(m.weight.shape) for m in layers] == [(40, 5), (30, 40), (2, 30)]
    assert [b["peer"] for b in built] == [[5, 256], [256, 256], [256, 2]]
    assert torch.nn.Linear.__init__ is original and torch.nn.Linear(3, 256).weight.shape == (256, 3)


_FAKE_PEER = """
import sys

import gymnasium as gym
import torch
import wandb

if __name__ == "__main__":
    wandb.init(project="x")
    wandb.log({"speed": 1.0})
    assert "HalfCheetahBulletEnv-v0" in gym.registry  # the runner registered the Bullet tasks
    nets = [torch.nn.Linear(10, 256), torch.nn.Linear(256, 256), torch.nn.Linear(256, 3)]
    print("SHAPES", [tuple(n.weight.shape) for n in nets], "THREADS", torch.get_num_threads(), "ARGV", sys.argv[1:])
"""


def test_peer_runner_runs_a_script_resized_with_its_arguments_and_no_tracking(tmp_path):
    import json
    import subprocess
    import sys

    script = tmp_path / "fake_td3.py"
    script.write_text(_FAKE_PEER)
    cmd = [sys.executable, str(ROOT / "peer_runner.py"), str(script), "--threads", "1", "--hidden", "40", "30"]
    proc = subprocess.run([*cmd, "--", "--env-id", "X", "--compile"], capture_output=True, text=True, cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "SHAPES [(256, 10), (256, 256), (3, 256)]" not in proc.stdout
    assert "SHAPES [(40, 10), (30, 40), (3, 30)] THREADS 1 ARGV ['--env-id', 'X', '--compile']" in proc.stdout
    result = json.loads(proc.stdout.splitlines()[-1].removeprefix("PEER_RESULT "))
    assert [layer["built"] for layer in result["layers"]] == [[10, 40], [40, 30], [30, 3]]


def test_peer_runner_gives_the_scripts_gymnasium_029s_final_observation(monkeypatch):
    import gymnasium as gym
    import numpy as np

    monkeypatch.setattr(gym.vector, "SyncVectorEnv", gym.vector.SyncVectorEnv)  # restored after the test
    peer_runner.legacy_vector_api()

    def make():
        return gym.wrappers.RecordEpisodeStatistics(gym.make("Pendulum-v1", max_episode_steps=3))

    envs = gym.vector.SyncVectorEnv([make])
    obs, _ = envs.reset(seed=0)
    for _ in range(3):
        next_obs, rewards, terminations, truncations, infos = envs.step(envs.action_space.sample())
    envs.close()
    assert truncations[0]
    final = infos["final_observation"][0]
    assert final.shape == (3,) and not np.array_equal(final, next_obs[0])  # the last obs; next_obs is the reset's
    (info,) = infos["final_info"]  # CleanRL's and LeanRL's loops read it like this
    assert float(np.asarray(info["episode"]["r"]).reshape(())) == pytest.approx(float(np.asarray(info["episode"]["r"])))
    assert int(info["episode"]["l"]) == 3


def test_peer_runner_times_the_env_steps_after_the_mark_inside_the_process(monkeypatch):
    import gymnasium as gym

    monkeypatch.setattr(gym.vector, "SyncVectorEnv", gym.vector.SyncVectorEnv)  # restored after the test
    clock = peer_runner.StepClock(start=3)
    peer_runner.legacy_vector_api(clock)
    envs = gym.vector.SyncVectorEnv([lambda: gym.make("Pendulum-v1")])
    envs.reset(seed=0)
    envs.step(envs.action_space.sample())
    envs.step(envs.action_space.sample())
    assert clock.steps == 2 and clock.rate() is None  # nothing timed before the mark
    for _ in range(4):
        envs.step(envs.action_space.sample())
    envs.close()
    assert clock.steps == 6 and clock.marked[0] == 3 and clock.rate() > 0
    assert clock.rate() == pytest.approx(3 / (clock.last - clock.marked[1]))


_INTEL = (
    "processor\t: 0\nmodel name\t: Intel(R) Xeon(R) Platinum 8480C\nflags\t\t: fpu avx2 avx512f amx_tile amx_bf16\n"
)


def test_bench_train_cpu_description_names_the_model_and_the_vector_units():
    assert bench_train.cpu_description(_INTEL * 2) == (
        "Intel(R) Xeon(R) Platinum 8480C, 2 logical CPU(s); AVX2 yes, AVX-512F yes, AMX yes"
    )
    lscpu = "CPU(s):   2\nModel name:   AMD EPYC\nFlags:   fpu sse avx avx2 fma\n"
    assert bench_train.cpu_description(lscpu=lscpu) == "AMD EPYC, 2 logical CPU(s); AVX2 yes, AVX-512F no, AMX no"
    assert bench_train.cpu_description().count("AVX2 ") == 1  # this machine's


def _fake_peers(tmp_path, monkeypatch):
    import dataclasses

    for peer in bench_train.PEERS.values():
        (tmp_path / peer.path).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / peer.path).write_text("")
    peers = {name: dataclasses.replace(p, needs=()) for name, p in bench_train.PEERS.items()}
    monkeypatch.setattr(bench_train, "PEERS", peers)
    return tmp_path


def test_bench_train_peer_rows_are_two_run_differences_for_every_row(tmp_path, monkeypatch):
    peers = _fake_peers(tmp_path, monkeypatch)
    rates = {"td3_rl": 30.0, "sb3": 20.0, "cleanrl": 25.0, "leanrl": 24.0}
    calls = []

    def fake_whole(impl, args, steps, buffer):
        calls.append((impl, steps))
        result = {"peak_rss_mib": 1.0}
        if steps == 2000:  # every long run times itself too
            result["steps_per_s"] = {"td3_rl": 99.0, "sb3": 66.0, "cleanrl": 90.0, "leanrl": 45.0}[impl]
        return 7.0 + steps / rates[impl], result  # a fixed start-up cost, then the rate

    monkeypatch.setattr(bench_train, "run_whole", fake_whole)
    monkeypatch.setattr(bench_train, "measure", lambda *a, **k: pytest.fail("measured in the process"))
    out = io.StringIO()
    argv = ["--only", "td3_rl", "sb3", "cleanrl", "leanrl", "--repeats", "2", "--peers", str(peers)]
    with contextlib.redirect_stdout(out):
        med = bench_train.main([*argv, "--short-steps", "500", "--steps", "2000"])
    assert {impl: round(v, 6) for (impl, _), v in med.items()} == rates  # start-up cancels
    assert calls[:2] == [("td3_rl", 500), ("td3_rl", 2000)]  # short, then long
    assert calls[8:10] == [("sb3", 2000), ("sb3", 500)]  # the next repeat starts one row later, long first
    text = out.getvalue()
    assert text.startswith("CPU: ") and "two-run difference of whole processes" in text
    assert "| cleanrl | 1,000,000 | 25.0 | 1 | 1.20 | 1.20 | 90.0 |" in text
    assert "| sb3 | 1,000,000 | 20.0 | 1 | 1.50 | 1.50 | 66.0 |" in text
    assert "Pairing: td3_rl / sb3 = 1.50, td3_rl / cleanrl = 1.20, td3_rl / leanrl = 1.25" in text
    assert "in-process rates (peers timed after their first 500 training steps): td3_rl / sb3 = 1.50 " in text
    assert "td3_rl / cleanrl = 1.10 (per repeat 1.10), td3_rl / leanrl = 2.20 (per repeat 2.20) (ratio of" in text
    with pytest.raises(SystemExit):
        bench_train.main([*argv, "--method", "in-process"])


def test_bench_train_skips_a_missing_peer_and_says_how_to_bring_it_in(tmp_path, monkeypatch):
    monkeypatch.setattr(bench_train, "run_whole", lambda impl, args, steps, buffer: (steps / 10, {"peak_rss_mib": 1.0}))
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        med = bench_train.main(["--only", "td3_rl", "leanrl", "--repeats", "1", "--peers", str(tmp_path)])
    assert [impl for impl, _ in med] == ["td3_rl"]
    line = next(x for x in out.getvalue().splitlines() if "skipped leanrl" in x)
    assert str(tmp_path / "leanrl/td3_continuous_action_torchcompile.py") in line
    assert "git clone https://github.com/pytorch-labs/LeanRL" in line


def test_bench_train_peer_command_runs_the_script_through_the_runner_with_the_protocol(tmp_path):
    cmd = bench_train.peer_command("leanrl", tmp_path, total=3000, random_steps=1000, buffer=10_000)
    assert cmd[1].endswith("peer_runner.py") and cmd[2] == str(
        tmp_path / "leanrl/td3_continuous_action_torchcompile.py"
    )
    ours, theirs = cmd[: cmd.index("--")], cmd[cmd.index("--") + 1 :]
    assert ours[3:] == ["--threads", "2", "--hidden", "400", "300"]
    timed = bench_train.peer_command("leanrl", tmp_path, total=3000, random_steps=1000, buffer=10_000, time_from=1500)
    assert timed[3 : timed.index("--")] == ["--threads", "2", "--hidden", "400", "300", "--time-from", "1500"]
    pairs = dict(zip(theirs[::2], theirs[1::2]))
    assert pairs["--env-id"] == "HalfCheetahBulletEnv-v0" and pairs["--total-timesteps"] == "3000"
    assert (
        pairs["--learning-starts"] == "1000" and pairs["--batch-size"] == "256" and pairs["--learning-rate"] == "0.001"
    )
    assert {"--compile", "--no-cudagraphs", "--no-cuda"} <= set(theirs)
    clean = bench_train.peer_command("cleanrl", tmp_path, total=3000, random_steps=1000, buffer=10_000)
    assert clean[clean.index("--cuda") + 1] == "False" and clean[clean.index("--track") + 1] == "False"


def test_peer_runner_historical_to_module_gives_leanrl_a_policy_without_gradients(monkeypatch):
    from tensordict import TensorDictBase, from_module

    monkeypatch.setattr(TensorDictBase, "to_module", TensorDictBase.to_module)  # restored after the test
    actor, actor_detach = torch.nn.Linear(3, 2), torch.nn.Linear(3, 2)
    if peer_runner.historical_to_module() is None:
        pytest.skip("this tensordict's to_module has no preserve_module_state")
    from_module(actor).data.to_module(actor_detach)  # as LeanRL builds its exploration policy
    out = actor_detach(torch.ones(1, 3))
    assert not out.requires_grad and torch.equal(out, actor(torch.ones(1, 3)).detach())
    with from_module(actor).data.to_module(actor_detach):  # the context-manager form still restores
        pass
    assert not actor_detach(torch.ones(1, 3)).requires_grad
