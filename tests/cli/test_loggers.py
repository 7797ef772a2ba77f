"""Loggers as a user starts them: ``td3-rl train --logger ... [--logger-project P --logger-name N]``.

Runs are named by task and seed (two tasks' seed 0 never collide), project and name can be
set, and a W&B logger that cannot log in is refused before the run folder exists. wandb is
not a test dependency: its runs go through a stand-in for TorchRL's ``WandbLogger`` that
records what W&B would be given.
"""

from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest
from tiny_runs import restore_threads_fixture
from torchrl.record import loggers

from td3_rl.cli import main
from td3_rl.trainers import loggers as td3_loggers

TINY = ["train", "--task", "Pendulum-v1", "--total-steps", "150", "--init-random-steps", "100"]
TINY += ["--frames-per-batch", "50", "--hidden-sizes", "8", "--batch-size", "8", "--buffer-size", "500"]
TINY += ["--eval-every", "0", "--eval-episodes", "1", "--checkpoint-every", "0", "--threads", "1", "--no-progress"]

_restore_threads = restore_threads_fixture()


def _one_line(capsys) -> str:
    err = capsys.readouterr().err
    lines = [line for line in err.splitlines() if line.strip() and "warning:" not in line]
    assert len(lines) == 1 and "Traceback" not in err, err
    return lines[0]


@pytest.fixture
def no_wandb_login(monkeypatch, tmp_path):
    """wandb 'installed', but no API key anywhere and no terminal to ask in."""
    monkeypatch.setattr(td3_loggers, "_installed", lambda package: True)
    for name in ("WANDB_API_KEY", "WANDB_MODE", "WANDB_BASE_URL"):
        monkeypatch.delenv(name, raising=False)
    monkeypatch.setenv("NETRC", str(tmp_path / "no-netrc"))


@pytest.fixture
def wandb_calls(monkeypatch) -> list[dict]:
    """TorchRL's WandbLogger replaced by one that records its arguments and logs to CSV."""
    calls: list[dict] = []

    def fake(**kwargs):
        calls.append(kwargs)
        return loggers.CSVLogger(exp_name="logs", log_dir=kwargs["save_dir"])

    monkeypatch.setattr(td3_loggers, "_installed", lambda package: True)
    monkeypatch.setenv("WANDB_MODE", "offline")
    monkeypatch.setattr(loggers, "WandbLogger", fake)
    return calls


def test_wandb_without_an_api_key_is_refused_before_the_folder_exists(no_wandb_login, tmp_path, capsys):
    run_dir = tmp_path / "runs" / "seed0"
    assert main([*TINY, "--logger", "wandb", "--run-dir", str(run_dir)]) == 2
    assert "needs a W&B API key" in _one_line(capsys)
    assert not run_dir.exists()


def test_a_wandb_start_that_fails_leaves_no_folder_behind(no_wandb_login, monkeypatch, tmp_path, capsys):
    def fails(**kwargs):
        raise RuntimeError("api_key not configured (no-tty). call wandb.login(key=[your_api_key])")

    monkeypatch.setenv("WANDB_API_KEY", "not-a-key")
    monkeypatch.setattr(loggers, "WandbLogger", fails)
    run_dir = tmp_path / "runs" / "seed0"
    assert main([*TINY, "--logger", "wandb", "--run-dir", str(run_dir)]) == 2
    assert "logger='wandb' could not start (RuntimeError: api_key not configured" in _one_line(capsys)
    assert not run_dir.exists()


def test_wandb_runs_are_named_by_task_and_seed_in_the_td3_rl_project(wandb_calls, tmp_path):
    assert main([*TINY, "--logger", "wandb", "--run-dir", str(tmp_path / "a" / "seed0")]) == 0
    assert main([*TINY, "--logger", "wandb", "--seed", "1", "--run-dir", str(tmp_path / "b" / "seed1")]) == 0
    assert [(c["project"], c["exp_name"]) for c in wandb_calls] == [
        ("td3_rl", "Pendulum-v1-seed0"),
        ("td3_rl", "Pendulum-v1-seed1"),
    ]


def test_wandb_project_and_name_can_be_set_and_changed_on_resume(wandb_calls, tmp_path):
    run_dir = tmp_path / "run"
    named = ["--logger-project", "pendulum-study", "--logger-name", "lr-1e-3"]
    assert main([*TINY, "--logger", "wandb", *named, "--run-dir", str(run_dir)]) == 0
    resume = ["train", "--run-dir", str(run_dir), "--resume", "--total-steps", "200", "--no-progress"]
    assert main([*resume, "--logger-name", "lr-1e-3-more"]) == 0  # a runtime setting, not an algorithm change
    assert [(c["project"], c["exp_name"]) for c in wandb_calls] == [
        ("pendulum-study", "lr-1e-3"),
        ("pendulum-study", "lr-1e-3-more"),
    ]


@pytest.mark.parametrize("bad", ["a/b", "x" * 129, ".hidden", "what?"])
def test_a_logger_name_that_cannot_name_a_run_is_refused(bad, tmp_path, capsys):
    assert main([*TINY, "--logger-name", bad, "--run-dir", str(tmp_path / "run")]) == 2
    assert "logger_name must be" in _one_line(capsys)


@pytest.mark.skipif(importlib.util.find_spec("tensorboard") is None, reason="tensorboard is not installed")
def test_tensorboard_runs_are_named_by_task_and_seed_or_as_given(tmp_path):
    assert main([*TINY, "--logger", "tensorboard", "--run-dir", str(tmp_path / "one")]) == 0
    assert main([*TINY, "--logger", "tensorboard", "--logger-name", "mine", "--run-dir", str(tmp_path / "two")]) == 0
    for run_dir, name in ((tmp_path / "one", "Pendulum-v1-seed0"), (tmp_path / "two", "mine")):
        assert [p.name for p in (run_dir / "logs").iterdir()] == [name]
        assert any(p.name.startswith("events.out.tfevents") for p in Path(run_dir, "logs", name).iterdir())


def test_csv_logs_stay_where_resumes_and_tools_read_them(tmp_path):
    assert main([*TINY, "--logger-name", "ignored-by-csv", "--run-dir", str(tmp_path / "run")]) == 0
    assert (tmp_path / "run" / "logs" / "scalars" / "loss_qvalue.csv").is_file()
