"""Divergence is caught before it is checkpointed; the run continues from the last good checkpoint with a new setting."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest
import torch

import td3_rl.trainers.checkpoint as ck
from td3_rl.cli import main
from td3_rl.trainers.config import TD3Config
from td3_rl.trainers.health import DivergenceError, find_divergence
from td3_rl.trainers.hook import DelayedUpdateHook, NonFiniteLossError
from td3_rl.trainers.training import ConfigMismatchError, train

ARGS = ["--task", "Pendulum-v1", "--init-random-steps", "100", "--frames-per-batch", "50"]
ARGS += ["--hidden-sizes", "16", "16", "--batch-size", "16", "--buffer-size", "1000", "--eval-every", "100"]
ARGS += ["--eval-episodes", "1", "--checkpoint-every", "100", "--save-buffer", "--threads", "1", "--no-progress"]


@pytest.fixture(autouse=True)
def _restore_threads():
    threads = torch.get_num_threads()
    yield
    torch.set_num_threads(threads)


@pytest.fixture(scope="module")
def runs(tmp_path_factory) -> dict[str, Path]:
    """An uninterrupted 400-step run, and a copy of it stopped at step 200."""
    tmp = tmp_path_factory.mktemp("divergence")
    threads = torch.get_num_threads()
    assert main(["train", *ARGS, "--total-steps", "400", "--run-dir", str(tmp / "reference")]) == 0
    assert main(["train", *ARGS, "--total-steps", "200", "--run-dir", str(tmp / "at200")]) == 0
    torch.set_num_threads(threads)
    return {"reference": tmp / "reference", "at200": tmp / "at200"}


def _saved_config(run_dir: Path) -> TD3Config:
    """The copied run's config, resuming in the copy (config.json names the original folder)."""
    return TD3Config.load(run_dir / "config.json").replace(resume=True, run_dir=str(run_dir))


def _all_finite_and_sane(payload: dict) -> bool:
    tensors = [v for v in payload["loss"].values() if v.is_floating_point()]
    for opt in ("critic_optimizer", "actor_optimizer"):
        tensors += [t for s in payload["hook"][opt]["state"].values() for t in s.values() if t.dim() > 0]
    return all(torch.isfinite(t).all() and t.abs().max() <= 1e6 for t in tensors)


def test_a_huge_learning_rate_stops_naming_the_last_good_checkpoint_then_resumes_from_it(runs, tmp_path, capsys):
    run_dir = tmp_path / "run"
    shutil.copytree(runs["at200"], run_dir)
    # lr 1e6 blows the critic up within a batch; the run must stop before saving any of it.
    argv = ["train", "--run-dir", str(run_dir), "--resume", "--total-steps", "400", "--override", "lr_critic=1e6"]
    assert main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    assert "diverged" in err[0] or "loss is" in err[0]
    assert "the last good checkpoint is" in err[0] and "step_000000200.pt" in err[0]
    assert "--resume --from step_000000200 --override lr_critic=" in err[0]
    names = [p.name for p in ck.list_checkpoints(run_dir)]
    assert names == ["step_000000100.pt", "step_000000200.pt"]  # nothing after the divergence, nothing rotated
    assert all(_all_finite_and_sane(ck.load_checkpoint(p)) for p in ck.list_checkpoints(run_dir))
    # No checkpoint holds lr 1e6, so config.json still has the checkpoint's lr: a plain resume
    # continues with the run's own settings, and the continuation is the uninterrupted run, bit for bit.
    assert TD3Config.load(run_dir / "config.json").lr_critic == 1e-3
    assert main(["train", "--run-dir", str(run_dir), "--resume", "--total-steps", "400"]) == 0
    mine, ref = ck.load_latest(run_dir), ck.load_latest(runs["reference"])
    assert all(torch.equal(mine["loss"][k], ref["loss"][k]) for k in ref["loss"])
    assert (run_dir / "evaluations.csv").read_bytes() == (runs["reference"] / "evaluations.csv").read_bytes()
    assert TD3Config.load(run_dir / "config.json").lr_critic == 1e-3


def test_a_changed_setting_continues_from_the_checkpoint(runs, tmp_path):
    run_dir = tmp_path / "run"
    shutil.copytree(runs["at200"], run_dir)
    cfg = _saved_config(run_dir).replace(total_steps=300, lr_critic=3e-4)
    with pytest.raises(ConfigMismatchError, match="lr_critic: saved 0.001, given 0.0003"):
        train(cfg)
    out = train(cfg, allow_changes=("lr_critic",))
    assert out["steps"] == 300
    saved = ck.load_latest(run_dir)
    assert saved["hook"]["critic_optimizer"]["param_groups"][0]["lr"] == 3e-4
    assert saved["config"]["lr_critic"] == 3e-4


def test_an_overflowed_adam_moment_is_caught_though_the_losses_stay_finite(runs, tmp_path, monkeypatch):
    run_dir = tmp_path / "run"
    shutil.copytree(runs["at200"], run_dir)
    real_step = DelayedUpdateHook.step
    calls = {"n": 0}

    def step(self, *args, **kwargs):
        out = real_step(self, *args, **kwargs)
        calls["n"] += 1
        if calls["n"] == 10:  # in the batch that ends at env step 250
            state = next(iter(self.critic_optimizer.state.values()))
            state["exp_avg_sq"].view(-1)[:3] = float("inf")
        return out

    monkeypatch.setattr(DelayedUpdateHook, "step", step)
    cfg = _saved_config(run_dir).replace(total_steps=400)
    with pytest.raises(DivergenceError, match=r"exp_avg_sq of parameter \d+ holds inf.*step_000000200\.pt"):
        train(cfg)
    assert [p.name for p in ck.list_checkpoints(run_dir)] == ["step_000000100.pt", "step_000000200.pt"]


def test_find_divergence_names_the_tensor():
    net = torch.nn.Sequential(torch.nn.Linear(2, 2), torch.nn.Linear(2, 1))
    assert find_divergence(net) is None
    with torch.no_grad():
        net[1].bias.fill_(float("nan"))
    assert find_divergence(net) == "1.bias holds nan (limit 1e+06)"
    assert find_divergence(torch.nn.Linear(2, 2), limit=1e-6).startswith("weight holds a value of magnitude")


def test_a_python_run_with_its_own_env_is_told_the_python_call_that_resumes_it(tmp_path):
    """The CLI cannot rebuild a create_env_fn run's env, so the hint names the Python call."""
    from td3_rl.envs.tasks import make_env

    def env_fn():
        return make_env("Pendulum-v1")

    fields = dict(task="Pendulum-v1", init_random_steps=100, frames_per_batch=50, hidden_sizes=(16, 16))
    fields.update(batch_size=16, buffer_size=1000, eval_every=100, eval_episodes=1, checkpoint_every=100)
    cfg = TD3Config(**fields, total_steps=200, threads=1, progress=False, run_dir=str(tmp_path / "run"))
    train(cfg, create_env_fn=env_fn)
    again = cfg.replace(resume=True, total_steps=400, lr_critic=1e6)
    with pytest.raises((DivergenceError, NonFiniteLossError)) as err:
        train(again, create_env_fn=env_fn, allow_changes=["lr_critic"])
    text = str(err.value)
    assert "train(config.replace(resume=True" in text and "create_env_fn=" in text, text
    assert "td3-rl train" not in text
