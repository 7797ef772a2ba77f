"""Fault injection: kill -9, SIGINT, SIGTERM (once or twice) at random moments of a ``td3-rl train``
process, including in the middle of checkpoint writes; each run is resumed and compared bit for bit
(final parameters, optimizer states, evaluations.csv) with an uninterrupted run.

Run with ``pytest -m slow tests/trainers/test_fault_injection.py -s`` to see one line per trial.
"""

from __future__ import annotations

import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

import td3_rl.trainers.checkpoint as ck
from td3_rl.run_folder.lock import lock_holder

pytestmark = pytest.mark.slow

ARGS = ["--task", "Pendulum-v1", "--total-steps", "600", "--init-random-steps", "100", "--frames-per-batch", "50"]
ARGS += ["--hidden-sizes", "16", "16", "--batch-size", "16", "--buffer-size", "1000", "--eval-every", "100"]
ARGS += ["--eval-episodes", "1", "--checkpoint-every", "100", "--save-buffer", "--threads", "1", "--no-progress"]

# `td3-rl train` whose torch.save takes 0.3 s longer, half before and half after writing, so
# that a fault aimed at a checkpoint write lands while its temporary file is open or whole
# but not yet renamed. Nothing else changes: the numbers are the ones of a plain run.
LAUNCHER = """
import sys, time, torch
real_save = torch.save
def slow_save(obj, f, *args, **kwargs):
    time.sleep(0.15)
    real_save(obj, f, *args, **kwargs)
    time.sleep(0.15)
torch.save = slow_save
from td3_rl.cli import main
sys.exit(main(sys.argv[1:]))
"""

# (fault, when): "random" = a random moment after a random step of training, "write" = during a checkpoint write
TRIALS = [
    (fault, when)
    for fault in ("kill -9", "SIGINT", "SIGTERM", "SIGINT twice")
    for when in ("random", "random", "write", "write")
    if not (fault == "SIGINT twice" and when == "write")
]


def _train(run_dir: Path, *extra: str) -> subprocess.Popen:
    argv = [sys.executable, "-c", LAUNCHER, "train", *extra, "--run-dir", str(run_dir)]
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONUNBUFFERED": "1"}
    return subprocess.Popen(argv, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, env=env)


def _finish(proc: subprocess.Popen, timeout: float = 300) -> tuple[int, str]:
    _, err = proc.communicate(timeout=timeout)
    return proc.returncode, err


def _writing(run_dir: Path) -> bool:
    folder = run_dir / "checkpoints"
    return folder.is_dir() and any(".tmp-" in p.name for p in folder.iterdir())


def _logged_step(run_dir: Path) -> int | None:
    """The step of the newest row of the critic-loss log (written once per batch of updates)."""
    try:
        lines = (run_dir / "logs" / "scalars" / "loss_qvalue.csv").read_text().splitlines()
        return int(float(lines[-1].split(",", 1)[0])) if lines else None
    except (OSError, ValueError, IndexError):
        return None


def _fault(proc: subprocess.Popen, fault: str) -> None:
    if fault == "kill -9":
        os.kill(proc.pid, signal.SIGKILL)
    elif fault == "SIGTERM":
        os.kill(proc.pid, signal.SIGTERM)
    else:
        os.kill(proc.pid, signal.SIGINT)
        if fault == "SIGINT twice":
            time.sleep(0.05)
            os.kill(proc.pid, signal.SIGINT)


def _same(run_dir: Path, reference: Path) -> bool:
    mine, ref = ck.load_latest(run_dir), ck.load_latest(reference)
    if mine["step"] != ref["step"] or mine["loss"].keys() != ref["loss"].keys():
        return False
    if not all(torch.equal(mine["loss"][k], ref["loss"][k]) for k in ref["loss"]):
        return False
    for opt in ("critic_optimizer", "actor_optimizer"):
        a, b = mine["hook"][opt]["state"], ref["hook"][opt]["state"]
        if not all(torch.equal(a[i][k], b[i][k]) for i in b for k in b[i]):
            return False
    return (run_dir / "evaluations.csv").read_bytes() == (reference / "evaluations.csv").read_bytes()


@pytest.fixture(scope="module")
def reference(tmp_path_factory) -> Path:
    run_dir = tmp_path_factory.mktemp("faults") / "reference"
    code, err = _finish(_train(run_dir, *ARGS))
    assert code == 0, err
    return run_dir


@pytest.mark.parametrize(("fault", "when"), TRIALS, ids=[f"{f}@{w}-{i}" for i, (f, w) in enumerate(TRIALS)])
def test_a_fault_then_a_resume_gives_the_uninterrupted_run(fault, when, reference, tmp_path):
    rng = random.Random(f"{fault}/{when}/{TRIALS.index((fault, when))}")
    run_dir = tmp_path / "run"
    proc = _train(run_dir, *ARGS)
    deadline = time.monotonic() + 120
    while lock_holder(run_dir) != proc.pid:  # training has begun (its folder is locked)
        assert proc.poll() is None and time.monotonic() < deadline, proc.stderr.read()
        time.sleep(0.01)
    if when == "random":  # a random moment after a random step of the training phase
        target = rng.randrange(100, 600, 50)
        while (_logged_step(run_dir) or 0) < target and proc.poll() is None:
            time.sleep(0.005)
        time.sleep(rng.uniform(0.0, 0.3))
    else:  # during the n-th checkpoint write: let n - 1 writes pass, then strike in the next
        for _ in range(rng.randint(0, 4)):
            while not _writing(run_dir) and proc.poll() is None:
                time.sleep(0.002)
            while _writing(run_dir) and proc.poll() is None:
                time.sleep(0.002)
        while not _writing(run_dir) and proc.poll() is None:
            time.sleep(0.002)
    hit_write = _writing(run_dir)
    if proc.poll() is None:
        _fault(proc, fault)
    code, err = _finish(proc)
    stopped_at = max((ck.checkpoint_step_of(p) or 0 for p in ck.list_checkpoints(run_dir)), default=None)
    leftovers = [p.name for p in run_dir.rglob("*.tmp-*")]
    # Continue: a resume when a checkpoint exists, else the same command again (the folder restarts).
    again = ["--resume"] if ck.list_checkpoints(run_dir) else ARGS
    resumed, err2 = _finish(_train(run_dir, *again))
    assert resumed == 0, err2
    assert not list(run_dir.rglob("*.tmp-*")), "temporary files left after the resume"
    exact = _same(run_dir, reference)
    print(
        f"\nTRIAL {fault:12s} at {when:6s} (write in flight: {hit_write!s:5s}) exit {code:4d}; "
        f"newest checkpoint {stopped_at}; temp files left by the fault {len(leftovers)}; "
        f"resumed exit {resumed}; bit-identical: {exact}"
    )
    finished = stopped_at == 600  # the fault came after training (or its last checkpoint) was done
    if fault == "SIGINT" and not finished:
        assert code == 130 and "after the batch in flight" in err, err
    elif fault == "SIGTERM" and not finished:
        assert code == 143 and "after the batch in flight" in err, err
    elif fault == "SIGINT twice" and not finished:
        assert code == 130, err
    assert exact
