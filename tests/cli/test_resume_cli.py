"""Resumes the way a user meets them on the command line: ``td3-rl train --run-dir RUN --resume ...``
on a finished run, with lower budgets, overrides, and a config.json that is incomplete or gone."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest
from tiny_runs import restore_threads_fixture

import td3_rl.trainers.checkpoint as ck
from td3_rl.cli import main

TINY = ["--task", "Pendulum-v1", "--init-random-steps", "100", "--frames-per-batch", "50"]
TINY += ["--hidden-sizes", "16", "16", "--batch-size", "16", "--buffer-size", "1000", "--eval-every", "100"]
TINY += ["--eval-episodes", "1", "--checkpoint-every", "100", "--threads", "1", "--no-progress"]

_restore_threads = restore_threads_fixture()


@pytest.fixture(scope="module")
def finished(tmp_path_factory) -> Path:
    """A run that trained its whole budget: 300 steps, checkpoints at 200 and 300."""
    run_dir = tmp_path_factory.mktemp("resume_cli") / "run"
    assert main(["train", *TINY, "--total-steps", "300", "--run-dir", str(run_dir)]) == 0
    return run_dir


@pytest.fixture
def run(finished, tmp_path) -> Path:
    copy = tmp_path / "run"
    shutil.copytree(finished, copy)
    return copy


def _resume(run_dir: Path, *extra: str) -> int:
    return main(["train", "--run-dir", str(run_dir), "--resume", "--no-progress", *extra])


def _error(capsys) -> str:
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "Traceback" not in err, err
    return err


@pytest.mark.parametrize("total", ["250", "100", "50"])
def test_a_resume_below_the_runs_step_is_refused_and_changes_nothing(run, total, capsys):
    before = (run / "config.json").read_bytes()
    capsys.readouterr()
    assert _resume(run, "--total-steps", total) == 2
    err = _error(capsys)
    assert f"already at step 300; total_steps {total} would end before it" in err, err
    assert "give total_steps >= 300" in err and "init_random_steps" not in err
    assert (run / "config.json").read_bytes() == before


def test_resuming_a_finished_run_says_that_nothing_was_trained(run, capsys):
    before = (run / "evaluations.csv").read_bytes()
    capsys.readouterr()
    assert _resume(run) == 0
    err = capsys.readouterr().err
    assert "is already at total_steps (300): nothing was trained; give a larger total_steps" in err, err
    assert (run / "evaluations.csv").read_bytes() == before


def test_an_override_on_a_finished_run_leaves_config_json_with_the_checkpoint(run, capsys):
    """A resume that ends before a checkpoint holds the new value must not desynchronise the run."""
    assert _resume(run, "--override", "lr_critic=3e-4") == 0
    assert json.loads((run / "config.json").read_text())["lr_critic"] == 0.001
    assert _resume(run) == 0, capsys.readouterr().err  # a plain resume: nothing given, nothing refused
    assert _resume(run, "--override", "lr_critic=3e-4", "--total-steps", "400") == 0
    assert json.loads((run / "config.json").read_text())["lr_critic"] == 3e-4
    assert ck.load_latest(run)["config"]["lr_critic"] == 3e-4
    assert _resume(run, "--total-steps", "450") == 0, capsys.readouterr().err
    assert ck.load_latest(run)["step"] == 450


def test_a_config_json_without_total_steps_resumes_with_the_checkpoints_budget(run, capsys):
    data = json.loads((run / "config.json").read_text())
    del data["total_steps"], data["hidden_sizes"]
    (run / "config.json").write_text(json.dumps(data))
    capsys.readouterr()
    assert _resume(run) == 0
    err = capsys.readouterr().err
    assert "config.json lacks hidden_sizes, total_steps: taken from the config saved in" in err, err
    assert ck.load_latest(run)["step"] == 300  # not trained on toward the default 1,000,000
    assert json.loads((run / "config.json").read_text())["total_steps"] == 300  # completed again


def test_a_deleted_config_json_resumes_from_the_checkpoints_config(run, capsys):
    (run / "config.json").unlink()
    capsys.readouterr()
    assert _resume(run, "--total-steps", "350") == 0
    assert "config.json is missing: taken from the config saved in" in capsys.readouterr().err
    assert ck.load_latest(run)["step"] == 350
    saved = json.loads((run / "config.json").read_text())
    assert (saved["task"], saved["hidden_sizes"], saved["total_steps"]) == ("Pendulum-v1", [16, 16], 350)


def test_a_byte_that_is_not_utf8_in_evaluations_csv_does_not_block_the_resume(run, capsys):
    with open(run / "evaluations.csv", "ab") as f:
        f.write(b"250,\xff-1.0,0.0\n")
    capsys.readouterr()
    assert _resume(run, "--total-steps", "350") == 0
    assert "dropped 1 row(s) that are not whole rows of numbers" in capsys.readouterr().err
    steps = [line.split(",")[0] for line in (run / "evaluations.csv").read_text().splitlines()[1:]]
    assert steps == ["100", "200", "300", "350"]


def test_a_torn_row_is_skipped_by_the_resume_and_by_the_table(run, capsys):
    lines = (run / "evaluations.csv").read_text().splitlines(keepends=True)
    lines.insert(2, "150,-1\n")  # a row torn in the middle of the file
    (run / "evaluations.csv").write_text("".join(lines))
    capsys.readouterr()
    assert main(["table", str(run), "--per-seed"]) == 0
    out = capsys.readouterr()
    assert "skipped 1 damaged row(s)" in out.err and "-1.0" not in out.out
    assert _resume(run, "--total-steps", "350") == 0
    assert "150,-1" not in (run / "evaluations.csv").read_text()
