"""End-to-end runs on Pendulum-v1: outputs, cadence in the Trainer, resume, seeding, faults."""

from __future__ import annotations

import csv
import shutil
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch
from tiny_runs import config_factory, restore_threads_fixture, tiny_pendulum
from torchrl.trainers import Trainer

import td3_rl.trainers.checkpoint as ck
from td3_rl.trainers.config import TD3Config
from td3_rl.trainers.hook import DelayedUpdateHook, NonFiniteLossError
from td3_rl.trainers.training import ConfigMismatchError, build_trainer, train

# 400 steps: 100 random, then 6 batches of 50 updates; Pendulum episodes are 200 steps.
BASE = tiny_pendulum(
    seed=3,
    total_steps=400,
    hidden_sizes=(32, 32),
    batch_size=32,
    buffer_size=10_000,
    eval_every=150,
    checkpoint_every=150,
    save_buffer=True,
)
_cfg = config_factory(BASE)
_restore_threads = restore_threads_fixture(scope="module")


def _evals(run_dir: Path) -> list[dict[str, str]]:
    with open(Path(run_dir) / "evaluations.csv") as f:
        return list(csv.DictReader(f))


def _params(run_dir: Path) -> dict[str, torch.Tensor]:
    return ck.load_latest(run_dir)["loss"]


def _same_params(a: dict, b: dict) -> bool:
    return a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


@pytest.fixture(scope="module")
def full_run(tmp_path_factory):
    """One uninterrupted run, built by hand to check the Trainer and a user hook."""
    run_dir = tmp_path_factory.mktemp("full")
    trainer = build_trainer(_cfg(run_dir))
    batches: list[int] = []
    trainer.register_op("post_steps", lambda: batches.append(trainer.collected_frames))
    trainer.train()
    return run_dir, trainer, batches


def test_trainer_is_assembled_around_the_hook(full_run):
    _, trainer, batches = full_run
    assert isinstance(trainer, Trainer)
    assert isinstance(trainer.optimization_stepper, DelayedUpdateHook)
    assert trainer.optimizer is None  # no OptimizerHook: the hook owns both optimizers
    assert batches == list(range(50, 401, 50))  # the user's hook ran after every batch
    run = trainer.td3
    # Updates start once the 100 random steps are in: 7 batches x 50 updates.
    assert run.hook.num_updates == trainer._optim_count == 350
    # Targets moved exactly on the 175 actor steps, not on every critic step.
    assert run.updater.num_updates == run.hook.num_actor_updates == 175
    assert len(run.replay_buffer) == 400


def test_run_folder_outputs(full_run):
    run_dir, trainer, _ = full_run
    assert TD3Config.load(run_dir / "config.json") == trainer.td3.config
    rows = _evals(run_dir)
    assert [int(r["step"]) for r in rows] == [150, 300, 400]
    assert all(np.isfinite(float(r["mean_return"])) for r in rows)
    scalars = run_dir / "logs" / "scalars"
    for name in ("loss_qvalue", "loss_actor", "eval_return", "eval_return_std", "train_episode_return"):
        assert (scalars / f"{name}.csv").stat().st_size > 0, name
    loss_rows = (scalars / "loss_qvalue.csv").read_text().split()
    assert [int(r.split(",")[0]) for r in loss_rows] == list(range(100, 401, 50))  # per batch
    assert [p.name for p in ck.list_checkpoints(run_dir)] == ["step_000000300.pt", "step_000000400.pt"]
    latest = ck.load_latest(run_dir)
    assert latest["step"] == 400 and latest["hook"]["num_updates"] == 350
    assert latest["replay_buffer"] is not None


def test_train_summary_and_same_seed_same_numbers(tmp_path, full_run):
    summary = train(_cfg(tmp_path))
    assert summary == {
        "final_eval_mean": pytest.approx(float(_evals(tmp_path)[-1]["mean_return"])),
        "final_eval_std": 0.0,
        "run_dir": str(tmp_path),
        "steps": 400,
    }
    assert _evals(tmp_path) == _evals(full_run[0])  # the same evaluation curve
    assert _same_params(_params(tmp_path), _params(full_run[0]))


def test_another_seed_gives_other_numbers(tmp_path, full_run):
    train(_cfg(tmp_path, seed=4, total_steps=150, eval_every=0))
    assert _evals(tmp_path)[0] != _evals(full_run[0])[0]


def test_resume_continues_exactly(tmp_path, full_run):
    first = train(_cfg(tmp_path, total_steps=250))  # stops mid-episode, at step 250
    assert first["steps"] == 250
    resumed = build_trainer(_cfg(tmp_path, resume=True))
    assert resumed.collected_frames == 250 and resumed.td3.hook.num_updates == 200
    assert resumed.td3.exact_resume
    resumed.train()
    assert resumed.collected_frames == 400 and resumed.td3.hook.num_updates == 350
    assert _same_params(_params(tmp_path), _params(full_run[0]))
    evals = {int(r["step"]): r for r in _evals(tmp_path)}
    assert {s: evals[s] for s in (150, 300, 400)} == {int(r["step"]): r for r in _evals(full_run[0])}


@pytest.mark.needs_per
def test_prioritized_memmap_run_resumes_exactly(tmp_path):
    per = dict(prioritized=True, buffer_storage="memmap", total_steps=300, eval_every=0, checkpoint_every=0)
    whole = tmp_path / "whole"
    train(_cfg(whole, **per))
    assert list((whole / "replay").rglob("*.memmap"))
    parts = tmp_path / "parts"
    train(_cfg(parts, **{**per, "total_steps": 200}))
    resumed = build_trainer(_cfg(parts, resume=True, **per))
    sampler = resumed.td3.replay_buffer.sampler
    assert len(resumed.td3.replay_buffer) == 200 and sampler._sum_tree.query(0, 200) > 0
    resumed.train()
    assert _same_params(_params(parts), _params(whole))


def test_config_errors_touch_nothing(tmp_path):
    run_dir = tmp_path / "run"
    with pytest.raises(ValueError, match="tau"):
        build_trainer(_cfg(run_dir, tau=2.0))
    with pytest.raises(ValueError, match="unknown task"):
        build_trainer(_cfg(run_dir, task="NoSuchTask-v0"))
    with pytest.raises(ValueError, match="rounds to 0 updates"):
        build_trainer(_cfg(run_dir, updates_per_step=0.001))
    with pytest.raises(TypeError):
        build_trainer({"task": "Pendulum-v1"})
    with pytest.raises(FileNotFoundError, match="cannot resume"):
        build_trainer(_cfg(run_dir, resume=True))
    assert not run_dir.exists()


def test_logger_package_missing(tmp_path, monkeypatch):
    import td3_rl.trainers.loggers as tr

    real = tr.importlib.util.find_spec
    monkeypatch.setattr(tr.importlib.util, "find_spec", lambda name: None if name == "wandb" else real(name))
    with pytest.raises(ImportError, match="wandb"):
        build_trainer(_cfg(tmp_path / "run", logger="wandb"))
    assert not (tmp_path / "run").exists()


def test_existing_run_and_mismatched_resume(tmp_path, full_run):
    run_dir = tmp_path / "copy"
    shutil.copytree(full_run[0], run_dir)
    before = {p: p.read_bytes() for p in run_dir.rglob("*") if p.is_file()}
    with pytest.raises(FileExistsError, match="resume=True"):
        build_trainer(_cfg(run_dir))
    with pytest.raises(ConfigMismatchError, match="lr_actor"):
        build_trainer(_cfg(run_dir, resume=True, lr_actor=3e-4))
    assert {p: p.read_bytes() for p in run_dir.rglob("*") if p.is_file()} == before
    # total_steps may change on resume: already done at 400, nothing more to do.
    more = build_trainer(_cfg(run_dir, resume=True, total_steps=450))
    assert more.collected_frames == 400
    more.td3.close()  # a built trainer holds the run folder's lock until it trains or closes
    done = train(_cfg(run_dir, resume=True))  # already at total_steps: nothing to run
    assert done["steps"] == 400 and done["final_eval_mean"] == pytest.approx(float(_evals(run_dir)[-1]["mean_return"]))


def test_corrupt_checkpoint_falls_back_on_the_previous_one(tmp_path, full_run):
    run_dir = tmp_path / "copy"
    shutil.copytree(full_run[0], run_dir)
    latest = ck.list_checkpoints(run_dir)[-1]
    latest.write_bytes(latest.read_bytes()[:1000])
    with pytest.warns(ck.CheckpointWarning, match=r"step_000000400\.pt is truncated or corrupt.*using step_000000300"):
        resumed = build_trainer(_cfg(run_dir, resume=True))
    assert resumed.collected_frames == 300
    resumed.train()
    # Rows after step 300 were dropped and logged again: no duplicates, same numbers.
    assert _evals(run_dir) == _evals(full_run[0])
    steps = [int(line.split(",")[0]) for line in (run_dir / "logs/scalars/loss_qvalue.csv").read_text().split()]
    assert steps == list(range(100, 401, 50))
    assert _same_params(_params(run_dir), _params(full_run[0]))


class _NaNRewardAfter(gym.Wrapper):
    """Pendulum whose rewards turn NaN after a number of env steps."""

    def __init__(self, after: int) -> None:
        super().__init__(gym.make("Pendulum-v1"))
        self.after, self.steps = after, 0

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        self.steps += 1
        return obs, (float("nan") if self.steps > self.after else reward), terminated, truncated, info


def test_nan_loss_stops_and_keeps_the_last_good_checkpoint(tmp_path):
    env_id = "NaNAfter260Pendulum-v0"
    if env_id not in gym.registry:
        gym.register(env_id, entry_point=lambda **kw: _NaNRewardAfter(260), max_episode_steps=200)
    cfg = _cfg(tmp_path, task=env_id, checkpoint_every=100, eval_every=0, save_buffer=False)
    with pytest.raises(NonFiniteLossError, match=r"critic loss is nan.*last good checkpoint is .*step_000000200\.pt"):
        train(cfg)
    assert [p.name for p in ck.list_checkpoints(tmp_path)] == ["step_000000100.pt", "step_000000200.pt"]
    good = ck.load_latest(tmp_path)
    assert all(torch.isfinite(v).all() for v in good["loss"].values() if v.is_floating_point())


def test_docs_trainer_md(tmp_path):
    """docs/trainer.md's example runs and its table lists every config field."""
    import dataclasses
    import doctest

    doc = Path(__file__).resolve().parents[2] / "docs" / "trainer.md"
    result = doctest.testfile(
        str(doc), module_relative=False, optionflags=doctest.ELLIPSIS | doctest.NORMALIZE_WHITESPACE
    )
    assert result.failed == 0
    text = doc.read_text()
    missing = [f.name for f in dataclasses.fields(TD3Config) if f"| `{f.name}` |" not in text]
    assert not missing, f"docs/trainer.md lacks {missing}"


def test_resume_without_a_saved_buffer_warns(tmp_path):
    train(_cfg(tmp_path, total_steps=300, eval_every=0, save_buffer=False))
    with pytest.warns(UserWarning, match="holds no replay buffer"):
        train(_cfg(tmp_path, total_steps=400, eval_every=0, save_buffer=False, resume=True))


def test_bf16_matmuls_run_end_to_end(tmp_path):
    trainer = build_trainer(_cfg(tmp_path, total_steps=300, eval_every=0, matmul_dtype="bfloat16"))
    run = trainer.td3
    assert run.loss.matmul_dtype is torch.bfloat16
    trainer.train()
    assert run.hook.num_updates > 0
    assert all(p.dtype == torch.float32 and torch.isfinite(p).all() for p in run.loss.parameters())
    assert TD3Config.load(tmp_path / "config.json").matmul_dtype == "bfloat16"


def _flushes() -> bool:
    """Whether this thread flushes subnormals: 1e-30 * 1e-10 is 1e-40, a float32 subnormal."""
    return (torch.tensor([1e-30]) * torch.tensor([1e-10])).item() == 0.0


@pytest.mark.parametrize("flush", [True, False])
def test_flush_denormal_only_while_training(tmp_path, flush):
    if flush and not torch.set_flush_denormal(False):
        pytest.skip("this CPU cannot flush subnormals")
    assert not _flushes()
    trainer = build_trainer(_cfg(tmp_path, total_steps=200, eval_every=0, checkpoint_every=0, flush_denormal=flush))
    seen: list[bool] = []
    trainer.register_op("post_steps", lambda: seen.append(_flushes()))
    trainer.train()
    trainer.td3.eval_env.close()
    assert seen and all(s is flush for s in seen)
    assert not _flushes()  # PyTorch's default again once training ends


def test_manual_grads_train_like_autograd(tmp_path):
    """The hand-written gradients (the default) and autograd give the same run."""
    runs = {}
    for manual in (True, False):
        trainer = build_trainer(
            _cfg(tmp_path / str(manual), total_steps=300, eval_every=0, checkpoint_every=0, manual_grads=manual)
        )
        assert trainer.td3.hook._manual() is manual
        trainer.train()
        trainer.td3.eval_env.close()
        runs[manual] = _params(tmp_path / str(manual))
    assert runs[True].keys() == runs[False].keys()
    for key in runs[True]:
        torch.testing.assert_close(runs[True][key], runs[False][key], atol=1e-4, rtol=1e-4, msg=key)
