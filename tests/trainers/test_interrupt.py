"""Ctrl-C during training writes a checkpoint of the current step; resume continues from it."""

from __future__ import annotations

import pytest
import torch

from td3_rl import TD3Config
from td3_rl.trainers.checkpoint import load_latest
from td3_rl.trainers.hook import DelayedUpdateHook
from td3_rl.trainers.training import TrainingInterrupted, train


def _cfg(run_dir, **kw) -> TD3Config:
    base = dict(
        task="Pendulum-v1",
        total_steps=400,
        init_random_steps=100,
        frames_per_batch=50,
        hidden_sizes=(16, 16),
        batch_size=32,
        buffer_size=1000,
        eval_every=0,
        eval_episodes=1,
        checkpoint_every=0,
        progress=False,
        threads=1,
        run_dir=str(run_dir),
    )
    base.update(kw)
    return TD3Config(**base)


def test_keyboard_interrupt_saves_then_resume_finishes(tmp_path, monkeypatch):
    threads = torch.get_num_threads()
    real_step = DelayedUpdateHook.step
    calls = {"n": 0}

    def interrupting_step(self, *args, **kwargs):
        calls["n"] += 1
        if calls["n"] == 120:  # in the 3rd batch of updates (frames 200)
            raise KeyboardInterrupt
        return real_step(self, *args, **kwargs)

    monkeypatch.setattr(DelayedUpdateHook, "step", interrupting_step)
    with pytest.raises(TrainingInterrupted, match="checkpoint .* written"):
        train(_cfg(tmp_path / "run"))
    saved = load_latest(tmp_path / "run")
    assert saved["step"] == 200  # frames collected when the interrupt hit (updates start at 100)
    monkeypatch.setattr(DelayedUpdateHook, "step", real_step)
    out = train(_cfg(tmp_path / "run", resume=True))
    assert out["steps"] == 400 and out["final_eval_mean"] == out["final_eval_mean"]
    torch.set_num_threads(threads)
