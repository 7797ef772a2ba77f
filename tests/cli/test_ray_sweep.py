"""td3-rl sweep --backend ray: same runs as the local pool, retries, resume, Ctrl-C, user errors.

The tests that run Ray start one local instance (2 CPUs, no dashboard) for the
module and are skipped when Ray is not installed; the user-error tests run without it.
"""

from __future__ import annotations

import contextlib
import csv
import io
import json
import os
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from td3_rl.cli import main
from td3_rl.cli.ray_trial import LOCK_FILE, ChildRun, wait_for_runs
from td3_rl.cli.sweep import Sweep
from td3_rl.run_folder.checkpoint_files import newest_step

ROOT = Path(__file__).resolve().parents[2]
# 600 steps of Pendulum: 200 random, 400 updates; checkpoints and evaluations at 300 and 600.
TINY = (
    "--task Pendulum-v1 --total-steps 600 --init-random-steps 200 --hidden-sizes 32 32 --batch-size 32 "
    "--buffer-size 10000 --eval-every 300 --eval-episodes 1 --checkpoint-every 300 --threads 1"
).split()


def _run(argv: list[str]) -> tuple[int, str, str]:
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = main(argv)
    return code, out.getvalue(), err.getvalue()


def _cli(argv: list[str], **kwargs) -> subprocess.Popen:
    """``python -m td3_rl.cli ARGV`` in its own process (its own Ray, its own signals)."""
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    return subprocess.Popen(
        [sys.executable, "-m", "td3_rl.cli", *argv],
        cwd=ROOT,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        **kwargs,
    )


def _evaluations(run_dir: Path) -> list[tuple[int, float]]:
    with open(run_dir / "evaluations.csv") as f:
        return [(int(r["step"]), float(r["mean_return"])) for r in csv.DictReader(f)]


def _launches(run_dir: Path) -> list[str]:
    return [line for line in (run_dir / "stdout.log").read_text().splitlines() if line.startswith("=== ")]


def _wait_for(predicate, timeout_s: float = 300.0, what: str = "") -> None:
    deadline = time.monotonic() + timeout_s
    while not predicate():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.2)


def _training_pid(run_dir: Path) -> int | None:
    """The pid of the ``td3-rl train`` process writing into ``run_dir``."""
    for proc in Path("/proc").iterdir():
        if not proc.name.isdigit():
            continue
        with contextlib.suppress(OSError):
            argv = (proc / "cmdline").read_bytes().split(b"\0")
            if b"td3_rl.cli" in argv and b"train" in argv and str(run_dir).encode() in argv:
                return int(proc.name)
    return None


def _parent(pid: int) -> int:
    return int((Path("/proc") / str(pid) / "stat").read_text().rsplit(")", 1)[1].split()[1])


# --------------------------------------------------------------------------- without Ray
def test_missing_ray_is_one_line_and_exit_2(tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "ray", None)  # `import ray` raises ImportError
    code, out, err = _run(["sweep", *TINY, "--seeds", "0", "--sweep-dir", str(tmp_path / "s"), "--backend", "ray"])
    assert code == 2 and out == ""
    assert err.count("\n") == 1 and err.startswith("td3-rl sweep: error: --backend ray needs Ray Tune")
    assert "pip install 'td3_rl[ray]'" in err
    assert not (tmp_path / "s").exists()  # nothing written


def test_ray_options_need_the_ray_backend(tmp_path):
    code, _, err = _run(["sweep", *TINY, "--seeds", "0", "--sweep-dir", str(tmp_path / "s"), "--cpus-per-run", "2"])
    assert code == 2 and err == "td3-rl sweep: error: --cpus-per-run needs --backend ray\n"
    code, _, err = _run(
        ["sweep", *TINY, "--seeds", "0", "--sweep-dir", str(tmp_path / "s"), "--backend", "ray", "--gpus-per-run", "1"]
    )
    assert code == 2 and "--gpus-per-run reserves GPUs, but the runs train on the CPU" in err
    assert not (tmp_path / "s").exists()


def test_child_run_skips_a_finished_run_and_waits_for_a_held_lock(tmp_path):
    sweep = Sweep("Pendulum-v1", [0], sweep_dir=tmp_path, overrides={"total_steps": 600, "init_random_steps": 100})
    run_dir = sweep.run_dir(0)
    (run_dir / "checkpoints").mkdir(parents=True)
    (run_dir / "checkpoints" / "step_000000600.pt").write_bytes(b"")
    (run_dir / "evaluations.csv").write_text("step,mean_return,std_return\n300,-900.0,1.0\n600,-150.5,2.0\n")
    # another process (an earlier attempt's training) holds the run folder
    holder = subprocess.Popen(
        [sys.executable, "-c", "import fcntl, sys, time; f = open(sys.argv[1], 'w'); "
         "fcntl.flock(f, fcntl.LOCK_EX); print(flush=True); time.sleep(1.5)", str(run_dir / LOCK_FILE)],
        stdout=subprocess.PIPE,
    )  # fmt: skip
    holder.stdout.readline()
    assert wait_for_runs([run_dir], timeout_s=0.1) == [run_dir]
    start = time.monotonic()
    run = ChildRun(sweep, 0, threads=1)
    assert time.monotonic() - start > 0.5 and holder.wait() == 0  # it waited for the holder
    assert run.status == "finished (600/600 steps), skipped" and run.proc is None
    assert run.next_result() == {"step": 600, "eval_return": -150.5, "eval_return_std": 2.0, "done": True}
    assert wait_for_runs([run_dir], timeout_s=0.1) == []  # released


# --------------------------------------------------------------------------- with Ray
@pytest.fixture(scope="module")
def ray_local():
    ray = pytest.importorskip("ray")
    pytest.importorskip("ray.tune")
    sigterm = signal.getsignal(signal.SIGTERM)
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    yield ray
    ray.shutdown()
    signal.signal(signal.SIGTERM, sigterm)  # ray.init leaves its own handler behind


@pytest.fixture(scope="module")
def both_backends(ray_local, tmp_path_factory):
    """The same 2-seed sweep on the local pool and on Ray."""
    root = tmp_path_factory.mktemp("backends")
    done = {}
    for backend in ("local", "ray"):
        code, out, err = _run(
            ["sweep", *TINY, "--seeds", "0", "1", "--sweep-dir", str(root / backend), "--backend", backend]
        )
        assert code == 0, out + err
        done[backend] = (root / backend, out)
    return done


@pytest.mark.slow
def test_ray_sweep_gives_the_local_pools_runs(both_backends):
    (local, _), (ray_dir, out) = both_backends["local"], both_backends["ray"]
    assert "on Ray (2 CPUs" in out and "seed 0: starting" in out and "seed 1: done" in out
    for seed in (0, 1):
        mine, theirs = ray_dir / f"seed{seed}", local / f"seed{seed}"
        assert _evaluations(mine) == _evaluations(theirs) and [s for s, _ in _evaluations(mine)] == [300, 600]
        for step, value in _evaluations(mine):  # each evaluation reached Tune as a metric
            assert f"seed {seed}: {step}/600 steps, eval {value:.1f}" in out
        a, b = (json.loads((d / "config.json").read_text()) for d in (mine, theirs))
        assert {k: v for k, v in a.items() if k != "run_dir"} == {k: v for k, v in b.items() if k != "run_dir"}
        assert sorted(p.name for p in (mine / "checkpoints").glob("step_*.pt")) == [
            "step_000000300.pt",
            "step_000000600.pt",
        ]
        assert len(_launches(mine)) == 1
    assert json.loads((ray_dir / "sweep.json").read_text())["seeds"] == [0, 1]
    assert any((ray_dir / "tune").iterdir())  # Tune's records
    code, table, _ = _run(["table", str(ray_dir), str(local), "--last", "1"])
    rows = table.strip().splitlines()[2:]
    assert code == 0 and len(rows) == 2 and rows[0].split("|")[2:] == rows[1].split("|")[2:]


@pytest.mark.slow
def test_rerun_skips_finished_runs(both_backends):
    ray_dir, _ = both_backends["ray"]
    code, out, err = _run(["sweep", *TINY, "--seeds", "0", "1", "--sweep-dir", str(ray_dir), "--backend", "ray"])
    assert code == 0, out + err
    assert "seed 0: finished (600/600 steps), skipped" in out and "seed 1: finished (600/600 steps), skipped" in out
    assert [len(_launches(ray_dir / f"seed{s}")) for s in (0, 1)] == [1, 1]
    code, _, err = _run(
        ["sweep", *TINY, "--seeds", "0", "--sweep-dir", str(ray_dir), "--backend", "ray", "--tau", "0.01"]
    )
    assert code == 2 and "holds another experiment" in err  # the sweep folder checks of the local backend


@pytest.mark.slow
def test_a_trial_whose_worker_dies_is_retried_and_resumes(ray_local, tmp_path):
    argv = ["sweep", *TINY, "--total-steps", "3000", "--seeds", "0", "--sweep-dir", str(tmp_path), "--backend", "ray"]
    result = {}
    thread = threading.Thread(target=lambda: result.update(zip(("code", "out", "err"), _run(argv))))
    thread.start()
    run_dir = tmp_path / "seed0"
    _wait_for(lambda: (run_dir / "checkpoints" / "step_000000300.pt").is_file(), what="the first checkpoint")
    pid = _training_pid(run_dir)
    assert pid is not None
    os.kill(_parent(pid), signal.SIGKILL)  # the Ray worker running the trial
    thread.join(600)
    assert result["code"] == 0, result["out"] + result["err"]
    assert "seed 0: failed (" in result["out"] and "retrying from its last checkpoint" in result["out"]
    launches = _launches(run_dir)
    assert len(launches) == 2 and "--resume" in launches[1] and "--resume" not in launches[0]
    assert [s for s, _ in _evaluations(run_dir)] == list(range(300, 3001, 300))  # no row twice
    assert (run_dir / "checkpoints" / "step_000003000.pt").is_file()


def test_bad_address_is_one_line_and_exit_2(tmp_path, monkeypatch):
    ray = pytest.importorskip("ray")
    monkeypatch.setattr(ray, "is_initialized", lambda: False)  # as in a fresh process, also beside ray_local
    monkeypatch.setattr(ray, "init", lambda *a, **k: pytest.fail("ray.init was called"))
    base = ["sweep", *TINY, "--seeds", "0", "--sweep-dir", str(tmp_path / "s"), "--backend", "ray"]
    for address, why in [
        ("127.0.0.1:1", "Connection refused"),
        ("ray://127.0.0.1:1", "Connection refused"),
        ("head-node", "not auto, HOST:PORT or ray://HOST:PORT"),
    ]:
        code, out, err = _run([*base, "--address", address])
        assert code == 2 and out == "" and err.count("\n") == 1, err
        assert err.startswith(f"td3-rl sweep: error: cannot connect to the Ray cluster at {address}: ") and why in err
    assert not (tmp_path / "s").exists()


@pytest.mark.slow
def test_ctrl_c_stops_every_run_with_a_checkpoint(tmp_path):
    pytest.importorskip("ray")
    argv = ["sweep", *TINY, "--total-steps", "20000", "--seeds", "0", "1", "--sweep-dir", str(tmp_path)]
    argv += ["--backend", "ray"]
    proc = _cli(argv, start_new_session=True)
    runs = [tmp_path / "seed0", tmp_path / "seed1"]
    _wait_for(lambda: all((r / "evaluations.csv").is_file() for r in runs), what="both runs' first evaluation")
    os.killpg(proc.pid, signal.SIGINT)  # as Ctrl-C in a terminal: the whole process group
    out, err = proc.communicate(timeout=300)
    assert proc.returncode == 130, out + err
    assert "interrupted: every run writes a checkpoint and stops" in out
    assert "seed 0: stopped; checkpoint at step " in out and "seed 1: stopped; checkpoint at step " in out
    assert err.strip().endswith("interrupted; run the same command again to resume")
    for run_dir in runs:
        assert _training_pid(run_dir) is None  # no training left behind
        log = (run_dir / "stdout.log").read_text()
        assert "SIGINT" in log and "written" in log.splitlines()[-1]
        assert newest_step(run_dir) is not None  # a re-run resumes from it


@pytest.mark.slow
def test_several_sweeps_in_one_tune_run(ray_local, tmp_path):
    from td3_rl.cli.ray_sweep import run_sweeps

    options = {"total_steps": 600, "init_random_steps": 200, "hidden_sizes": (32, 32), "batch_size": 32}
    options |= {"buffer_size": 10000, "eval_every": 300, "eval_episodes": 1, "checkpoint_every": 300}
    sweeps = [
        Sweep("Pendulum-v1", [0], ablation=a, overrides=options, sweep_dir=tmp_path / a) for a in ("none", "no_cdq")
    ]
    for sweep in sweeps:
        sweep.record()
    lines: list[str] = []
    codes = run_sweeps(sweeps, out=lines.append)
    assert codes == {"none-seed0": 0, "no_cdq-seed0": 0}, lines
    assert "none-seed0: starting" in lines and "no_cdq-seed0: done" in lines
    assert json.loads((tmp_path / "no_cdq" / "seed0" / "config.json").read_text())["num_critics"] == 1
    assert run_sweeps(sweeps, out=lines.append) == {"none-seed0": None, "no_cdq-seed0": None}  # all finished


@pytest.mark.slow
def test_the_search_in_the_docs_runs_as_written(ray_local, tmp_path, monkeypatch, capsys):
    pytest.importorskip("optuna")
    page = ROOT / "docs" / "ray.md"
    code = next(b for b in re.findall(r"```python\n(.*?)```", page.read_text(), flags=re.S) if "OptunaSearch" in b)
    monkeypatch.chdir(tmp_path)
    handlers = {sig: signal.getsignal(sig) for sig in (signal.SIGINT, signal.SIGUSR1)}
    try:
        exec(compile(code, str(page), "exec"), {"__name__": "__docs__"})
    finally:  # Tuner.fit leaves its own handlers behind
        for sig, handler in handlers.items():
            signal.signal(sig, handler)
    assert "best: {'lr_actor': " in capsys.readouterr().out
    trials = sorted((tmp_path / "runs" / "search" / "pendulum").glob("trial_*"))
    assert len(trials) == 4 and all((t / "seed0" / "evaluations.csv").is_file() for t in trials)
    code, out, _ = _run(["table", str(tmp_path / "runs" / "search" / "pendulum"), "--last", "1"])
    assert code == 0 and out.count("| trial_") == 4
