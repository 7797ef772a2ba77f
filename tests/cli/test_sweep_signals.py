"""An interrupted sweep stops its runs at a batch boundary; re-running it resumes every seed exactly."""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

import td3_rl.trainers.checkpoint as ck

pytestmark = pytest.mark.slow

OPTIONS = ["--task", "Pendulum-v1", "--seeds", "0", "1", "--workers", "2", "--total-steps", "1500"]
OPTIONS += ["--init-random-steps", "100", "--hidden-sizes", "16", "16", "--batch-size", "16", "--buffer-size", "2000"]
OPTIONS += ["--eval-every", "500", "--eval-episodes", "1", "--checkpoint-every", "500", "--save-buffer"]
OPTIONS += ["--threads", "1", "--progress-every", "1"]


def _sweep(folder: Path) -> subprocess.Popen:
    argv = [sys.executable, "-m", "td3_rl.cli", "sweep", *OPTIONS, "--sweep-dir", str(folder)]
    return subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def test_ctrl_c_to_a_sweep_then_the_same_command_resumes_every_seed_exactly(tmp_path):
    reference = _sweep(tmp_path / "reference")
    out, _ = reference.communicate(timeout=600)
    assert reference.returncode == 0, out

    interrupted = _sweep(tmp_path / "sweep")
    deadline = time.monotonic() + 300
    # Both runs are training (their CSV logs have rows) before the Ctrl-C.
    logs = [tmp_path / "sweep" / f"seed{s}" / "logs" / "scalars" / "loss_qvalue.csv" for s in (0, 1)]
    while not all(p.is_file() and p.stat().st_size for p in logs):
        assert interrupted.poll() is None and time.monotonic() < deadline
        time.sleep(0.05)
    os.kill(interrupted.pid, signal.SIGINT)
    out, _ = interrupted.communicate(timeout=300)
    assert interrupted.returncode != 0 and "each finishes its batch and saves a checkpoint" in out, out
    for seed in (0, 1):
        run_dir = tmp_path / "sweep" / f"seed{seed}"
        names = [p.name for p in ck.list_checkpoints(run_dir)]
        said = re.search(rf"seed {seed}: stopped; checkpoint at step (\d+)", out)
        assert names and said, (seed, names, out)
        # A signal that lands on a checkpoint boundary keeps that periodic checkpoint.
        step = int(said.group(1))
        assert names[-1] in (ck.checkpoint_name(step, "interrupt"), ck.checkpoint_name(step)), (seed, names, out)
        assert 0 < step < 1500, out

    resumed = _sweep(tmp_path / "sweep")
    out, _ = resumed.communicate(timeout=600)
    assert resumed.returncode == 0 and "resuming from step" in out, out
    for seed in (0, 1):
        mine = ck.load_latest(tmp_path / "sweep" / f"seed{seed}")
        ref = ck.load_latest(tmp_path / "reference" / f"seed{seed}")
        assert mine["step"] == ref["step"] == 1500
        assert all(torch.equal(mine["loss"][k], ref["loss"][k]) for k in ref["loss"]), seed
        evals = [tmp_path / name / f"seed{seed}" / "evaluations.csv" for name in ("sweep", "reference")]
        assert evals[0].read_bytes() == evals[1].read_bytes()
