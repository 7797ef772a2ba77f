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
