"""SIGINT/SIGTERM stop training at a batch boundary; the resume is bit-identical to an uninterrupted run."""

from __future__ import annotations

import os
import signal
from pathlib import Path

import pytest
import torch
from tiny_runs import config_factory, restore_threads_fixture, tiny_pendulum

import td3_rl.trainers.checkpoint as ck
from td3_rl.trainers.hook import DelayedUpdateHook
from td3_rl.trainers.training import TrainingInterrupted, train

# 600 steps: 100 random, then 10 batches of 50 updates; checkpoints and evaluations every 200.
BASE = tiny_pendulum(
    total_steps=600,
    hidden_sizes=(32, 32),
    batch_size=32,
    buffer_size=1000,
    eval_every=200,
    checkpoint_every=200,
    save_buffer=True,
)
_cfg = config_factory(BASE)
_restore_threads = restore_threads_fixture(scope="module")


@pytest.fixture(scope="module")
def reference(tmp_path_factory) -> Path:
    """An uninterrupted run."""
    run_dir = tmp_path_factory.mktemp("reference")
    train(_cfg(run_dir))
    return run_dir


def _signal_at(monkeypatch, calls: dict[int, int]) -> None:
    """Send ``calls[n]`` to this process from inside the n-th optimisation step (mid-batch)."""
    real_step = DelayedUpdateHook.step
    count = {"n": 0}

    def step(self, *args, **kwargs):
        count["n"] += 1
        if count["n"] in calls:
            os.kill(os.getpid(), calls[count["n"]])
        return real_step(self, *args, **kwargs)

    monkeypatch.setattr(DelayedUpdateHook, "step", step)


def assert_same_run(run_dir: Path, reference: Path) -> None:
    """Final parameters, optimizer states and evaluations equal, bit for bit."""
    mine, ref = ck.load_latest(run_dir), ck.load_latest(reference)
    assert mine["step"] == ref["step"] == BASE["total_steps"]
    assert mine["loss"].keys() == ref["loss"].keys()
    assert all(torch.equal(mine["loss"][k], ref["loss"][k]) for k in ref["loss"])
    for opt in ("critic_optimizer", "actor_optimizer"):
        a, b = mine["hook"][opt]["state"], ref["hook"][opt]["state"]
        assert all(torch.equal(a[i][k], b[i][k]) for i in b for k in b[i])
    assert mine["hook"]["num_updates"] == ref["hook"]["num_updates"]
    assert (run_dir / "evaluations.csv").read_bytes() == (reference / "evaluations.csv").read_bytes()


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_signal_stops_at_the_batch_boundary_and_resumes_bit_identically(tmp_path, monkeypatch, reference, sig):
    run_dir = tmp_path / "run"
    _signal_at(monkeypatch, {160: sig})  # the 160th update lies in the batch that ends at env step 250
    with pytest.raises(TrainingInterrupted, match="stopped at env step 250, after the batch in flight") as exc:
        train(_cfg(run_dir))
    assert exc.value.exit_code == 128 + sig
    names = [p.name for p in ck.list_checkpoints(run_dir)]
    assert names == ["step_000000200.pt", "interrupt_step_000000250.pt"]  # the periodic one is kept
    saved = ck.load_latest(run_dir)
    assert saved["path"] == exc.value.checkpoint
    # A whole batch: 4 batches of 50 updates (from env step 100), 250 transitions, counters agreeing.
    assert saved["step"] == 250 and saved["hook"]["num_updates"] == 200 == saved["trainer"]["optim_count"]
    assert saved["replay_buffer"]["_storage"]["_len"] == 250
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler  # handlers restored
    monkeypatch.undo()
    train(_cfg(run_dir, resume=True))
    assert_same_run(run_dir, reference)
    assert [p.name for p in ck.list_checkpoints(run_dir)] == ["step_000000400.pt", "step_000000600.pt"]


def test_second_signal_aborts_at_once_keeping_the_last_checkpoint(tmp_path, monkeypatch, reference):
    run_dir = tmp_path / "run"
    _signal_at(monkeypatch, {160: signal.SIGINT, 161: signal.SIGINT})
    with pytest.raises(TrainingInterrupted, match=r"second SIGINT: aborted at once .*step_000000200\.pt") as exc:
        train(_cfg(run_dir))
    assert exc.value.exit_code == 130 and exc.value.checkpoint is None
    assert [p.name for p in ck.list_checkpoints(run_dir)] == ["step_000000200.pt"]  # nothing mid-batch
    assert not [p for p in (run_dir / "checkpoints").iterdir() if ".tmp-" in p.name]
    monkeypatch.undo()
    train(_cfg(run_dir, resume=True))
    assert_same_run(run_dir, reference)


def test_a_background_start_ignoring_sigint_still_stops(tmp_path, monkeypatch):
    """``cmd &`` in a script starts a process with SIGINT ignored; training still answers it."""
    run_dir = tmp_path / "run"
    previous = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        _signal_at(monkeypatch, {10: signal.SIGINT})
        with pytest.raises(TrainingInterrupted, match="SIGINT: stopped at env step 100"):
            train(_cfg(run_dir, total_steps=300, checkpoint_every=0, eval_every=0))
        assert signal.getsignal(signal.SIGINT) is signal.SIG_IGN  # put back as it was
    finally:
        signal.signal(signal.SIGINT, previous)
    assert [p.name for p in ck.list_checkpoints(run_dir)] == ["interrupt_step_000000100.pt"]


def test_a_signal_in_the_last_batch_just_finishes(tmp_path, monkeypatch):
    run_dir = tmp_path / "run"
    _signal_at(monkeypatch, {230: signal.SIGTERM})  # the last batch (env step 300) holds updates 201-250
    out = train(_cfg(run_dir, total_steps=300, checkpoint_every=0, eval_every=0))
    assert out["steps"] == 300
    assert [p.name for p in ck.list_checkpoints(run_dir)] == ["step_000000300.pt"]
