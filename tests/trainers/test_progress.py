"""Progress of runs whose output is not a terminal: plain lines at an interval, no bar."""

from __future__ import annotations

import io
import sys
import types

from tiny_runs import config_factory, restore_threads_fixture, tiny_pendulum

from td3_rl.trainers.progress import ProgressLog, is_terminal
from td3_rl.trainers.training import build_trainer, train

_restore_threads = restore_threads_fixture()


class _Clock:
    def __init__(self) -> None:
        self.now = 0.0

    def __call__(self) -> float:
        return self.now


def _fake_run(total: int):
    trainer = types.SimpleNamespace(collected_frames=0, total_frames=total)
    run = types.SimpleNamespace(last_eval=None, last_eval_step=-1)
    return trainer, run


def test_one_line_per_interval_plus_first_and_last():
    trainer, run = _fake_run(total=10_000)
    out, clock = io.StringIO(), _Clock()
    log = ProgressLog(trainer, run, every=60, stream=out, clock=clock)
    for step in range(50, 10_001, 50):  # a batch of 50 steps each second
        trainer.collected_frames, clock.now = step, step / 50
        if step == 5000:
            run.last_eval, run.last_eval_step = {"mean": 917.25}, 5000
        log()
    lines = out.getvalue().splitlines()
    # 200 s of batches: the first, one a minute after it, and the last.
    assert len(lines) == 5, lines
    assert lines[0] == "step 50/10000 (0.5%)"
    assert lines[1].startswith("step 3050/10000 (30.5%), 50 steps/s, about 2m19s left")
    assert lines[-1] == "step 10000/10000 (100.0%), 50 steps/s, eval return 917.2 (step 5000)"


def test_a_run_into_a_file_logs_lines_not_a_bar(tmp_path, capsys):
    fields = tiny_pendulum(total_steps=300, hidden_sizes=(16,), batch_size=16, eval_every=0, progress=True)
    cfg = config_factory(fields)(tmp_path / "run")
    assert not is_terminal(sys.stderr)  # pytest captures it
    trainer = build_trainer(cfg)
    assert not trainer.progress_bar
    trainer.td3.close()
    train(cfg.replace(run_dir=str(tmp_path / "run2")))
    err = capsys.readouterr().err
    lines = [line for line in err.splitlines() if line.startswith("step ")]
    assert lines[0].startswith("step 50/300") and lines[-1].startswith("step 300/300 (100.0%)")
    assert "it/s" not in err and "\r" not in err


def test_is_terminal_of_odd_streams():
    closed = io.StringIO()
    closed.close()
    assert not is_terminal(None) and not is_terminal(closed)
