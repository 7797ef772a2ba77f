"""td3-rl sweep and td3-rl table: parallel seeds, resume, refusals, ablation values, the pool."""

from __future__ import annotations

import _thread
import argparse
import contextlib
import csv
import io
import json
import os
import sys
import threading
from pathlib import Path

import pytest

import td3_rl
from td3_rl.cli import add_config_arguments, config_from_args, main
from td3_rl.cli.pool import run_jobs
from td3_rl.cli.sweep import ABLATIONS, Job, Sweep, config_to_args
from td3_rl.trainers.config import TD3Config

# 600 steps of Pendulum: 200 random, 400 updates; checkpoints and evaluations at 300 and 600.
TINY = (
    "--task Pendulum-v1 --total-steps 600 --init-random-steps 200 --hidden-sizes 32 32 --batch-size 32 "
    "--buffer-size 10000 --eval-every 300 --eval-episodes 1 --checkpoint-every 300 --progress-every 2"
).split()


def _run(argv: list[str]) -> tuple[int, str, str]:
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = main(argv)
    return code, out.getvalue(), err.getvalue()


def _sweep(sweep_dir: Path, *extra: str) -> tuple[int, str, str]:
    return _run(["sweep", *TINY, "--sweep-dir", str(sweep_dir), "--ablation", "ddpg_style", *extra])


def _starts(run_dir: Path) -> int:
    """How many times the sweep launched a command in this run folder."""
    return (run_dir / "stdout.log").read_text().count("=== ")


def _eval_steps(run_dir: Path) -> list[int]:
    with open(run_dir / "evaluations.csv") as f:
        return [int(r["step"]) for r in csv.DictReader(f)]


def _eval_steps_returns(run_dir: Path) -> list[float]:
    with open(run_dir / "evaluations.csv") as f:
        return [float(r["mean_return"]) for r in csv.DictReader(f)]


@pytest.fixture(scope="module")
def sweep(tmp_path_factory):
    """A finished 2-seed sweep of the ddpg_style ablation (all three switches), run once for the module."""
    sweep_dir = tmp_path_factory.mktemp("sweeps") / "pend"
    code, out, err = _sweep(sweep_dir, "--seeds", "0", "1")
    assert code == 0, out + err
    return sweep_dir, out


def test_sweep_runs_each_seed_into_its_folder(sweep):
    sweep_dir, out = sweep
    assert "seed 0: starting" in out and "seed 1: starting" in out
    assert "seed 1: 600/600 steps, last eval" in out and "- done" in out
    for seed in (0, 1):
        run = sweep_dir / f"seed{seed}"
        cfg = json.loads((run / "config.json").read_text())
        # the ablation and the options reached the run; the rest are the paper's values
        assert (cfg["seed"], cfg["run_dir"], cfg["total_steps"]) == (seed, str(run), 600)
        assert (cfg["num_critics"], cfg["policy_delay"], cfg["policy_noise"], cfg["hidden_sizes"]) == (
            1,
            1,
            0.0,
            [32, 32],
        )
        assert cfg["threads"] >= 1 and cfg["progress"] is False
        assert sorted(p.name for p in (run / "checkpoints").iterdir()) == [
            "best.pt",
            "step_000000300.pt",
            "step_000000600.pt",
        ]
        assert _eval_steps(run) == [300, 600] and _starts(run) == 1
    saved = json.loads((sweep_dir / "sweep.json").read_text())
    assert (saved["task"], saved["ablation"], saved["seeds"], saved["total_steps"]) == (
        "Pendulum-v1",
        "ddpg_style",
        [0, 1],
        600,
    )
    assert saved["overrides"]["batch_size"] == 32 and saved["config"]["num_critics"] == 1
    assert "| pend | 2 | 600 |" in out  # the sweep ends with its table


def test_table_of_sweeps_and_runs(sweep):
    sweep_dir, _ = sweep
    code, out, _ = _run(["table", str(sweep_dir), "--last", "1"])
    assert code == 0
    lines = out.strip().splitlines()
    assert lines[0] == "| sweep | seeds | steps | max avg return (Table 1) | step of max | last-1 avg return |"
    returns = {s: _eval_steps_returns(sweep_dir / f"seed{s}") for s in (0, 1)}
    means = [(returns[0][i] + returns[1][i]) / 2 for i in range(2)]
    best = max(range(2), key=lambda i: means[i])
    assert lines[2].startswith(f"| pend | 2 | 600 | {means[best]:.1f} ± ") and f"| {(300, 600)[best]} |" in lines[2]
    assert lines[2].endswith(f"| {means[1]:.1f} ± {abs(returns[0][1] - returns[1][1]) / 2:.1f} |")
    code, out, _ = _run(["table", str(sweep_dir / "seed0"), str(sweep_dir / "seed1"), "--group-by", "task"])
    assert code == 0 and "| Pendulum-v1 | 2 | 600 |" in out and "last-10 avg return" in out
    code, _, err = _run(["table", str(sweep_dir / "nothing")])
    assert code == 2 and "not found" in err


def test_other_settings_in_the_same_folder_are_refused(sweep):
    sweep_dir, _ = sweep
    before = {s: _starts(sweep_dir / f"seed{s}") for s in (0, 1)}
    code, _, err = _sweep(sweep_dir, "--seeds", "0", "1", "--batch-size", "64")
    assert code == 2 and "holds another experiment" in err and "batch_size: saved 32, given 64" in err
    code, _, err = _run(["sweep", *TINY, "--sweep-dir", str(sweep_dir), "--seeds", "0"])  # no ablation
    assert code == 2 and "ablation: saved 'ddpg_style', given 'none'" in err
    code, _, err = _sweep(sweep_dir, "--seeds", "0", "--seed", "3")
    assert code == 2 and "a sweep sets seed itself" in err
    code, _, err = _sweep(sweep_dir, "--seeds", "0", "--num-critics", "2")
    assert code == 2 and "--ablation ddpg_style sets num_critics=1, but num_critics=2 was given" in err
    assert before == {s: _starts(sweep_dir / f"seed{s}") for s in (0, 1)}  # nothing ran


def test_rerun_resumes_only_unfinished_runs(sweep):
    """seed 0 finished; seed 1 lost its final checkpoint; seed 2 stopped before any checkpoint."""
    sweep_dir, _ = sweep
    (sweep_dir / "seed1" / "checkpoints" / "step_000000600.pt").unlink()
    stale = sweep_dir / "seed2"
    stale.mkdir()
    (stale / "config.json").write_text("{}")  # a fresh run here would raise FileExistsError
    (stale / "evaluations.csv").write_text("step,mean_return,std_return\n300,-1.0,0.0\n")
    code, out, err = _sweep(sweep_dir, "--seeds", "0", "1", "2")
    assert code == 0, out + err
    assert "seed 0: finished (600/600 steps), skipped" in out
    assert "seed 1: resuming from step 300 of 600" in out
    assert "seed 2: restarting (it stopped before its first checkpoint)" in out
    assert _starts(sweep_dir / "seed0") == 1 and _starts(sweep_dir / "seed1") == 2
    launches = [
        line for line in (sweep_dir / "seed1" / "stdout.log").read_text().splitlines() if line.startswith("=== ")
    ]
    assert "--resume" in launches[-1] and "--resume" not in launches[0]
    for seed in (1, 2):
        assert (sweep_dir / f"seed{seed}" / "checkpoints" / "step_000000600.pt").is_file()
        assert _eval_steps(sweep_dir / f"seed{seed}") == [300, 600]  # no rows twice, none stale
    assert json.loads((stale / "config.json").read_text())["seed"] == 2
    assert json.loads((sweep_dir / "sweep.json").read_text())["seeds"] == [0, 1, 2]
    assert "| pend | 3 | 600 |" in out


@pytest.mark.parametrize("ablation", sorted(ABLATIONS))
def test_ablations_are_plain_config_values(ablation, tmp_path):
    expected = {"num_critics": 2, "policy_delay": 2, "policy_noise": 0.2}
    expected.update(ABLATIONS[ablation])
    sweep = Sweep("hopper", [4], ablation=ablation, overrides={"total_steps": 2000})
    assert sweep.sweep_dir == Path("runs/sweeps") / ("hopper" if ablation == "none" else f"hopper-{ablation}")
    cfg = sweep.config(4, threads=1)
    assert {k: getattr(cfg, k) for k in expected} == expected
    # what the child `td3-rl train` parses from the command line the sweep builds
    parser = argparse.ArgumentParser()
    add_config_arguments(parser, TD3Config())
    assert config_from_args(parser.parse_args(config_to_args(cfg)), TD3Config()) == cfg


def test_one_critic_run_builds(tmp_path):
    """no_cdq and ddpg_style need a one-critic TD3Loss whose parameters an optimizer accepts."""
    cfg = TD3Config(task="Pendulum-v1", num_critics=1, hidden_sizes=(8,), progress=False, run_dir=str(tmp_path / "r"))
    td3_rl.build_trainer(cfg).td3.eval_env.close()


def test_pool_reports_failures_and_stops_children_on_ctrl_c(tmp_path):
    lines: list[str] = []
    fail = Job(
        "bad",
        tmp_path / "bad",
        1,
        [sys.executable, "-c", "print('boom'); raise SystemExit(3)"],
        "starting",
        finished=lambda: False,
    )
    ok_but_unfinished = Job(
        "short", tmp_path / "short", 1, [sys.executable, "-c", "pass"], "starting", finished=lambda: False
    )
    assert run_jobs([fail, ok_but_unfinished], 2, out=lines.append) == {"bad": 3, "short": 1}
    assert any(line.startswith("bad: FAILED (exit 3)") and "boom" in line for line in lines)

    # A child that "saves a checkpoint" on Ctrl-C, as td3-rl train does.
    pid_file, saved = tmp_path / "sleeper.pid", tmp_path / "saved"
    code = (
        f"import os, time\nopen({str(pid_file)!r}, 'w').write(str(os.getpid()))\n"
        f"try:\n    time.sleep(60)\nexcept KeyboardInterrupt:\n    open({str(saved)!r}, 'w').close()"
    )
    sleeper = Job("sleeper", tmp_path / "sleep", 1, [sys.executable, "-c", code], "starting", lambda: False)
    timer = threading.Timer(2.0, _thread.interrupt_main)  # Ctrl-C to the pool while the child sleeps
    timer.start()
    with pytest.raises(KeyboardInterrupt, match="run the same command again"):
        run_jobs([sleeper], 1, out=lines.append)
    timer.cancel()
    assert any("interrupted: stopping 1 run(s)" in line for line in lines)
    assert lines[-1] == "sleeper: stopped; no checkpoint yet"
    assert saved.is_file()  # the child got SIGINT, not SIGKILL
    with pytest.raises(ProcessLookupError):
        os.kill(int(pid_file.read_text()), 0)  # and it is gone (reaped)


@pytest.mark.parametrize(("given", "expected"), [(["--threads", "1"], "1 thread(s) each"), ([], "2 thread(s) each")])
def test_sweep_header_says_the_threads_each_run_gets(given, expected, tmp_path, monkeypatch):
    from td3_rl.cli import pool, sweep_command

    started: list[Job] = []
    monkeypatch.setattr(sweep_command, "cpu_count", lambda: 2)
    monkeypatch.setattr(pool, "run_jobs", lambda jobs, workers, **kw: started.extend(jobs) or {})
    code, out, err = _run(["sweep", *TINY, "--seeds", "0", "--sweep-dir", str(tmp_path / "s"), *given])
    assert code == 0, err
    assert f"1 at a time, {expected}" in out.splitlines()[0]
    assert started[0].env["OMP_NUM_THREADS"] == expected.split()[0]  # what the run really gets


@pytest.mark.slow
def test_sweep_never_clears_a_live_run_it_did_not_start(tmp_path):
    """A training started by hand into a sweep's run folder, before its first checkpoint,
    looks like a stale run to the sweep: the sweep must see its lock and leave it be."""
    import signal
    import subprocess
    import time

    sweep_dir = tmp_path / "SW"
    run_dir = sweep_dir / "seed0"
    small = ["--hidden-sizes", "32", "32", "--batch-size", "32", "--buffer-size", "10000", "--threads", "1"]
    train = [sys.executable, "-m", "td3_rl.cli", "train", "--task", "Pendulum-v1", "--seed", "0"]
    train += ["--total-steps", "1000000", "--checkpoint-every", "0", "--no-progress", *small]
    live = subprocess.Popen([*train, "--run-dir", str(run_dir)], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 120
        while not (run_dir / "config.json").is_file():
            assert live.poll() is None and time.monotonic() < deadline, "the training did not start"
            time.sleep(0.2)
        before = sorted(p.name for p in run_dir.iterdir())
        code, out, err = _run(
            ["sweep", "--task", "Pendulum-v1", "--seeds", "0", "--workers", "1", "--sweep-dir", str(sweep_dir), *small]
        )
        assert code == 1, out + err
        refusal = [line for line in out.splitlines() if line.startswith("seed 0: not started: ")]
        assert len(refusal) == 1 and f"is in use by process {live.pid}" in refusal[0], out
        assert live.poll() is None  # still training
        assert set(before) <= {p.name for p in run_dir.iterdir()}  # its files are all there
        assert (run_dir / ".lock").read_text().strip() == str(live.pid)
        assert not (run_dir / "stdout.log").exists()  # the sweep started nothing there
    finally:
        live.send_signal(signal.SIGINT)
        try:
            live.wait(60)
        except subprocess.TimeoutExpired:
            live.kill()
            live.wait()


def test_a_run_folder_and_a_sweep_folder_are_never_one_folder(tmp_path):
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    (run_dir / "config.json").write_text("{}")
    code, _, err = _run(["sweep", *TINY, "--seeds", "0", "--sweep-dir", str(run_dir)])
    assert (
        code == 2
        and err.strip()
        == f"td3-rl sweep: error: sweep folder {run_dir} holds a run (config.json, checkpoints); use another --sweep-dir"
    )
    sweep_dir = tmp_path / "sweep"
    sweep_dir.mkdir()
    (sweep_dir / "sweep.json").write_text("{}")
    code, _, err = _run(["train", *TINY[:-2], "--run-dir", str(sweep_dir), "--no-progress"])
    errors = [line for line in err.splitlines() if ": error: " in line]  # pytest shows torchrl's deprecations
    assert code == 2 and len(errors) == 1 and "Traceback" not in err
    assert f"run_dir {sweep_dir} is a sweep folder (it holds sweep.json)" in errors[0]
    assert sorted(p.name for p in sweep_dir.iterdir()) == ["sweep.json"] and sorted(
        p.name for p in run_dir.iterdir()
    ) == ["config.json"]
