"""benchmarks/bench_returns.py at a tiny budget: both libraries, one protocol, re-runs continue."""

from __future__ import annotations

import contextlib
import csv
import doctest
import importlib.util
import io
import json
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch
from tensordict.nn import TensorDictModule

from td3_rl.envs.tasks import make_env
from td3_rl.trainers.evaluate import evaluate_policy

pytest.importorskip("stable_baselines3")

PATH = Path(__file__).parents[2] / "benchmarks" / "bench_returns.py"
spec = importlib.util.spec_from_file_location("bench_returns", PATH)
bench = importlib.util.module_from_spec(spec)
spec.loader.exec_module(bench)

# Pendulum-v1, one seed: 200 random steps, evaluations at 300 and 600 (2 episodes each).
TINY = (
    "--task Pendulum-v1 --seeds 0 --eval-every 300 --eval-episodes 2 --hidden 32 32 --batch-size 32 "
    "--init-random-steps 200 --buffer-size 10000 --threads 1 --workers 2 --progress-every 5"
).split()


def _run(out: Path, *extra: str) -> tuple[int, str, str]:
    so, se = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(so), contextlib.redirect_stderr(se):
        code = bench.main([*TINY, "--out", str(out), *extra])
    return code, so.getvalue(), se.getvalue()


def _rows(run_dir: Path) -> list[dict[str, str]]:
    with open(run_dir / "evaluations.csv") as f:
        return list(csv.DictReader(f))


def test_doctests():
    assert doctest.testmod(bench).failed == 0


def test_sb3_evaluation_sees_the_start_states_td3_rl_sees():
    """Both sides: 2 deterministic episodes, env reseeded with seed + 10000 (a constant policy here)."""
    action = torch.tensor([0.7])
    ours = evaluate_policy(
        TensorDictModule(lambda obs: action.expand(*obs.shape[:-1], 1), ["observation"], ["action"]),
        make_env("Pendulum-v1"),
        2,
        seed=10_007,
    )
    theirs = bench.evaluate_gym(lambda obs: np.array([0.7]), gym.make("Pendulum-v1"), 2, seed=10_007)
    assert theirs == pytest.approx((ours["mean"], ours["std"]), rel=1e-4)


@pytest.fixture(scope="module")
def out(tmp_path_factory):
    out = tmp_path_factory.mktemp("bench")
    code, stdout, stderr = _run(out, "--steps", "600")
    assert code == 0, stdout + stderr
    return out, stdout


def test_both_libraries_write_the_same_outputs(out):
    out, stdout = out
    for lib in ("ours", "sb3"):
        run = out / lib / "seed0"
        assert [r["step"] for r in _rows(run)] == ["300", "600"]
        assert all(set(r) == {"step", "mean_return", "std_return"} for r in _rows(run))
        cfg = json.loads((run / "config.json").read_text())
        assert (cfg["task"], cfg["seed"], cfg["batch_size"], cfg["hidden_sizes"]) == ("Pendulum-v1", 0, 32, [32, 32])
        assert (cfg["gamma"], cfg["tau"], cfg["policy_noise"], cfg["noise_clip"], cfg["policy_delay"]) == (
            0.99,
            0.005,
            0.2,
            0.5,
            2,
        )
        assert (cfg["exploration_noise"], cfg["init_random_steps"], cfg["eval_episodes"]) == (0.1, 200, 2)
    ours = json.loads((out / "ours" / "seed0" / "config.json").read_text())
    assert (
        ours["lr_actor"] == ours["lr_critic"] == json.loads((out / "sb3" / "seed0" / "config.json").read_text())["lr"]
    )
    assert (out / "curves.png").stat().st_size > 10_000
    header = next(line for line in stdout.splitlines() if line.startswith("| task"))
    assert "max avg return (Table 1), td3_rl" in header and "last-10 avg return, SB3" in header
    row = next(line for line in stdout.splitlines() if line.startswith("| Pendulum-v1"))
    assert row.startswith("| Pendulum-v1 | 1/1 | 600/600 |") and row.count("±") == 4


def test_rerun_skips_finished_runs_and_a_larger_budget_extends_them(out):
    out, _ = out
    code, stdout, _ = _run(out, "--steps", "600")
    assert code == 0
    assert (
        "seed 0: finished (600/600 steps), skipped" in stdout
        and "sb3 seed 0: finished (600/600 steps), skipped" in stdout
    )
    code, stdout, stderr = _run(out, "--steps", "900", "--only", "sb3")
    assert code == 0, stdout + stderr
    assert "sb3 seed 0: continuing from step 600 to 900" in stdout
    assert [r["step"] for r in _rows(out / "sb3" / "seed0")] == ["300", "600", "900"]
    assert "| Pendulum-v1 | 1/1 | 600/900 |" in stdout  # the table shows what each side has
    code, _, stderr = _run(out, "--steps", "900", "--hidden", "64")
    assert code == 2 and "hidden_sizes: saved [32, 32], given [64]" in stderr


def test_frames_per_batch_reaches_the_td3_rl_side_only(tmp_path):
    default = bench.ours_sweep(bench.parse_args(["--task", "halfcheetah", "--out", str(tmp_path)]))
    sb3_cadence = bench.ours_sweep(
        bench.parse_args(["--task", "halfcheetah", "--frames-per-batch", "1", "--out", str(tmp_path)])
    )
    assert default.template.frames_per_batch == 50  # the recipe's
    assert sb3_cadence.template.frames_per_batch == 1
    assert "frames_per_batch" not in bench.shared_settings(bench.parse_args(["--frames-per-batch", "1"]))


def test_a_run_stopped_before_its_due_evaluation_gets_it_on_continuing(out, tmp_path):
    import shutil

    src, _ = out
    copy = tmp_path / "bench"
    shutil.copytree(src, copy)
    run = copy / "sb3" / "seed0"
    step = json.loads((run / "state.json").read_text())["step"]
    rows = _rows(run)
    assert rows[-1]["step"] == str(step)
    with open(run / "evaluations.csv", "w", newline="") as f:  # stopped on step `step`, not yet evaluated
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows[:-1])
    code, stdout, stderr = _run(copy, "--steps", str(step + 300), "--only", "sb3")
    assert code == 0, stdout + stderr
    assert [r["step"] for r in _rows(run)][-2:] == [str(step), str(step + 300)]
