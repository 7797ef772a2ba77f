"""``td3-rl eval --video`` on a classic-control task: an MP4 with pygame, one line without it."""

from __future__ import annotations

import sys

import pytest
from tiny_runs import config_factory, tiny_pendulum

from td3_rl.cli import main
from td3_rl.trainers.training import train


@pytest.fixture(scope="module")
def pendulum_run(tmp_path_factory):
    run_dir = tmp_path_factory.mktemp("pendulum") / "run"
    train(config_factory(tiny_pendulum(total_steps=150, hidden_sizes=(8,), eval_every=0))(run_dir))
    return run_dir


def test_eval_video_of_pendulum_writes_an_mp4(pendulum_run, tmp_path, capsys):
    pytest.importorskip("pygame", reason="classic-control videos need pygame: pip install 'td3_rl[classic-control]'")
    video = tmp_path / "pendulum.mp4"
    assert main(["eval", str(pendulum_run), "--episodes", "1", "--video", str(video)]) == 0
    assert video.stat().st_size > 1000 and f"video: {video}" in capsys.readouterr().out


def test_eval_video_without_pygame_is_one_line(pendulum_run, tmp_path, capsys, monkeypatch):
    monkeypatch.setitem(sys.modules, "pygame", None)  # `import pygame` raises ImportError
    video = tmp_path / "pendulum.mp4"
    assert main(["eval", str(pendulum_run), "--episodes", "1", "--video", str(video)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("td3-rl eval: error: cannot render Pendulum-v1: pygame is not installed")
    assert "\n" not in err and "Traceback" not in err
    assert not video.exists()


@pytest.mark.parametrize("command", ["train", "sweep"])
def test_a_video_that_cannot_be_rendered_is_refused_before_any_run(command, tmp_path, capsys, monkeypatch):
    monkeypatch.setitem(sys.modules, "pygame", None)
    where = tmp_path / "out"
    folder = ["--run-dir", str(where)] if command == "train" else ["--seeds", "0", "1", "--sweep-dir", str(where)]
    argv = [
        command,
        "--task",
        "Pendulum-v1",
        "--total-steps",
        "300",
        "--init-random-steps",
        "100",
        "--video",
        "--no-progress",
        *folder,
    ]
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert (
        err.startswith(f"td3-rl {command}: error: ")
        and "no video can be recorded here: cannot render Pendulum-v1" in err
    )
    assert "\n" not in err and not where.exists()
