"""Faults a user meets on the command line that once ended in a traceback, ran silently or said
too little: each is one line on stderr, exit code 2, and leaves nothing behind."""

from __future__ import annotations

from pathlib import Path

import pytest

from td3_rl.cli import main

TRAIN = ["train", "--task", "Pendulum-v1", "--no-progress"]


def _one_line(capsys) -> str:
    """The one error line on stderr (the warnings of a first import of TorchRL aside)."""
    err = capsys.readouterr().err
    lines = [line for line in err.splitlines() if line.strip() and "warning:" not in line]
    assert len(lines) == 1 and "Traceback" not in err, err
    return lines[0]


@pytest.mark.parametrize("value", ["1e308", "1e300", "1001"])
def test_an_absurd_number_of_updates_per_step_is_refused(value, tmp_path, capsys):
    run_dir = tmp_path / "run"
    assert main([*TRAIN, "--updates-per-step", value, "--run-dir", str(run_dir)]) == 2
    assert "updates_per_step must lie in (0, 1000]" in _one_line(capsys)
    assert not run_dir.exists()


@pytest.mark.parametrize("resume", [False, True])
def test_a_run_folder_name_too_long_for_the_file_system_is_refused(resume, tmp_path, capsys):
    run_dir = tmp_path / ("a" * 300)
    assert main([*TRAIN, "--run-dir", str(run_dir), *(["--resume"] if resume else [])]) == 2
    assert "is 300 bytes long and file systems allow 255; choose a shorter name" in _one_line(capsys)


def test_a_path_too_long_for_the_file_system_is_refused(tmp_path, capsys):
    run_dir = Path(tmp_path, *["b" * 200] * 25)
    assert main([*TRAIN, "--run-dir", str(run_dir)]) == 2
    assert "its path is" in _one_line(capsys)
    assert not (tmp_path / ("b" * 200)).exists()


def test_a_ctrl_c_before_training_starts_says_so(monkeypatch, tmp_path, capsys):
    from td3_rl.cli import app

    def interrupted(config):  # Ctrl-C while the task's env is checked, before train() runs
        raise KeyboardInterrupt

    monkeypatch.setattr(app, "check_config", interrupted)
    run_dir = tmp_path / "run"
    assert main([*TRAIN, "--run-dir", str(run_dir)]) == 130
    assert _one_line(capsys) == "td3-rl train: interrupted before training started; nothing was written"
    assert not run_dir.exists()


def test_allow_changes_takes_one_name_as_a_string():
    from td3_rl.trainers.resume import check_allow_changes

    assert check_allow_changes("lr_critic") == ("lr_critic",)


def test_after_kill_9_the_lock_names_no_dead_process(tmp_path):
    import os
    import signal
    import subprocess
    import sys
    import time

    from td3_rl.run_folder.lock import RunLock, RunLockedError, lock_holder

    run_dir = tmp_path / "run"
    argv = [sys.executable, "-m", "td3_rl.cli", *TRAIN, "--total-steps", "100000", "--threads", "1"]
    proc = subprocess.Popen([*argv, "--run-dir", str(run_dir)], stderr=subprocess.DEVNULL, stdout=subprocess.DEVNULL)
    deadline = time.monotonic() + 120
    while lock_holder(run_dir) != proc.pid:
        assert proc.poll() is None and time.monotonic() < deadline
        time.sleep(0.05)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    assert (run_dir / ".lock").read_text().strip() == str(proc.pid)  # the dead PID stays in the file...
    assert lock_holder(run_dir) is None  # ...but is no holder
    with RunLock(run_dir):  # the kernel let go: the next writer takes the lock and writes its own PID
        (run_dir / ".lock").write_text(f"{proc.pid}\n")  # as if the holder's PID were stale
        with pytest.raises(RunLockedError) as err:
            RunLock(run_dir).acquire()
    assert str(proc.pid) not in str(err.value) and "another process" in str(err.value)
