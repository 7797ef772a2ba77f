"""One writer per run folder: a second writer is refused naming the holder's PID; a dead holder's lock is taken over."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from tiny_runs import config_factory, restore_threads_fixture, tiny_pendulum

from td3_rl.cli import main
from td3_rl.run_folder.lock import LOCK_FILE, RunLock, RunLockedError, lock_holder
from td3_rl.trainers.training import build_trainer

_cfg = config_factory(
    tiny_pendulum(total_steps=150, hidden_sizes=(16, 16), batch_size=16, buffer_size=500, eval_every=0)
)
_restore_threads = restore_threads_fixture()


def _holder(folder: Path) -> subprocess.Popen:
    """Another process holding ``folder``'s lock until it is killed."""
    code = (
        "import sys, time\n"
        "from td3_rl.run_folder.lock import RunLock\n"
        f"lock = RunLock({str(folder)!r}).acquire()\n"
        "print('locked', flush=True)\n"
        "time.sleep(120)\n"
    )
    proc = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    assert proc.stdout.readline().strip() == "locked"
    return proc


def test_the_lock_file_holds_the_pid_only_while_held(tmp_path):
    lock = RunLock(tmp_path).acquire()
    assert lock.held and lock_holder(tmp_path) == os.getpid()
    with pytest.raises(RunLockedError, match="in use by this process"):
        RunLock(tmp_path).acquire()
    lock.release()
    assert (tmp_path / LOCK_FILE).read_text() == "" and lock_holder(tmp_path) is None
    with RunLock(tmp_path):  # free again
        pass


def test_another_process_is_named_and_its_lock_taken_over_after_kill_9(tmp_path, capsys):
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    holder = _holder(run_dir)
    try:
        with pytest.raises(RunLockedError, match=f"in use by process {holder.pid} "):
            RunLock(run_dir).acquire()
        argv = ["train", "--task", "Pendulum-v1", "--run-dir", str(run_dir), "--total-steps", "150"]
        argv += ["--init-random-steps", "100", "--hidden-sizes", "16", "16", "--threads", "1", "--no-progress"]
        assert main(argv) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and f"is in use by process {holder.pid}" in err[0]
        assert sorted(p.name for p in run_dir.iterdir()) == [LOCK_FILE]  # nothing else written
    finally:
        holder.send_signal(signal.SIGKILL)
        holder.wait()
    # The kernel dropped the dead holder's flock: the next writer just takes it.
    assert main(argv) == 0
    assert (run_dir / "checkpoints").is_dir() and (run_dir / LOCK_FILE).read_text() == ""
    capsys.readouterr()
    holder = _holder(run_dir)
    try:  # an evaluation that would write its video into the run folder is a writer too
        assert main(["eval", str(run_dir), "--episodes", "1", "--video", str(run_dir / "v.mp4")]) == 2
        assert f"is in use by process {holder.pid}" in capsys.readouterr().err
        assert main(["eval", str(run_dir), "--episodes", "1"]) == 0  # reading needs no lock
    finally:
        holder.send_signal(signal.SIGKILL)
        holder.wait()


def test_a_built_trainer_holds_the_folder_until_it_trains_or_closes(tmp_path):
    cfg = _cfg(tmp_path / "run")
    first = build_trainer(cfg)
    with pytest.raises(RunLockedError, match="in use by this process"):
        build_trainer(cfg.replace(seed=1))  # two fresh runs into one folder
    first.train()  # ends by releasing the lock
    resumed = build_trainer(cfg.replace(resume=True, total_steps=200))
    with pytest.raises(RunLockedError):
        build_trainer(cfg.replace(resume=True, total_steps=200))
    resumed.td3.close()
    build_trainer(cfg.replace(resume=True, total_steps=200)).td3.close()


def test_a_resume_while_the_run_trains_is_refused(tmp_path):
    """The reliability trial's case: ``--resume`` started while the run was still training."""
    run_dir = tmp_path / "run"
    argv = [sys.executable, "-m", "td3_rl.cli", "train", "--task", "Pendulum-v1", "--run-dir", str(run_dir)]
    argv += ["--total-steps", "100000", "--hidden-sizes", "16", "16", "--threads", "1", "--no-progress"]
    trainer = subprocess.Popen(argv, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 120
        while lock_holder(run_dir) != trainer.pid:
            assert trainer.poll() is None and time.monotonic() < deadline, trainer.stderr.read()
            time.sleep(0.2)
        resume = subprocess.run(
            [sys.executable, "-m", "td3_rl.cli", "train", "--run-dir", str(run_dir), "--resume"],
            capture_output=True,
            text=True,
            timeout=120,
        )
        assert resume.returncode == 2
        assert resume.stderr.strip().splitlines() == [
            f"td3-rl train: error: run folder {run_dir} is in use by process {trainer.pid} (it holds "
            f"{run_dir / LOCK_FILE}); wait for it to finish or stop it (Ctrl-C saves a checkpoint), then run again"
        ]
    finally:
        trainer.send_signal(signal.SIGTERM)
        trainer.wait(120)
