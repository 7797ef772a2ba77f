"""What a resume may change: runtime settings freely (the run stays exact), algorithm settings only when named."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest
import torch
from tiny_runs import config_factory, restore_threads_fixture, tiny_pendulum

import td3_rl.trainers.checkpoint as ck
from td3_rl.trainers.training import (
    OVERRIDABLE_FIELDS,
    ConfigMismatchError,
    RunSetupError,
    build_trainer,
    train,
)

BASE = tiny_pendulum(
    total_steps=400,
    hidden_sizes=(16, 16),
    batch_size=16,
    buffer_size=1000,
    eval_every=100,
    checkpoint_every=100,
    save_buffer=True,
)
_cfg = config_factory(BASE)
_restore_threads = restore_threads_fixture()


@pytest.fixture(scope="module")
def runs(tmp_path_factory) -> dict[str, Path]:
    tmp = tmp_path_factory.mktemp("changes")
    train(_cfg(tmp / "reference"))
    train(_cfg(tmp / "at200", total_steps=200))
    return {"reference": tmp / "reference", "at200": tmp / "at200"}


def _copy(runs: dict[str, Path], tmp_path: Path) -> Path:
    run_dir = tmp_path / "run"
    shutil.copytree(runs["at200"], run_dir)
    return run_dir


def test_runtime_settings_change_freely_and_the_run_stays_exact(runs, tmp_path):
    run_dir = _copy(runs, tmp_path)
    changed = dict(eval_every=150, eval_episodes=2, checkpoint_every=50, logger="csv", progress=False, video=False)
    train(_cfg(run_dir, resume=True, flush_denormal=False, **changed))
    mine, ref = ck.load_latest(run_dir), ck.load_latest(runs["reference"])
    assert mine["step"] == ref["step"] == 400
    assert all(torch.equal(mine["loss"][k], ref["loss"][k]) for k in ref["loss"])


def test_an_algorithm_change_is_refused_unless_named(runs, tmp_path):
    run_dir = _copy(runs, tmp_path)
    with pytest.raises(ConfigMismatchError, match=r"tau: saved 0\.005, given 0\.01; to change tau on resume"):
        build_trainer(_cfg(run_dir, resume=True, tau=0.01))
    with pytest.raises(ConfigMismatchError, match="hidden_sizes cannot change on resume"):
        build_trainer(_cfg(run_dir, resume=True, hidden_sizes=(32, 32)))
    with pytest.raises(RunSetupError, match="hidden_sizes cannot change on resume: the saved"):
        build_trainer(_cfg(run_dir, resume=True, hidden_sizes=(32, 32)), allow_changes=("hidden_sizes",))
    with pytest.raises(RunSetupError, match="needs resume=True"):
        build_trainer(_cfg(run_dir), checkpoint="step_100")


# field -> (new value, what reads it back from the resumed run's pieces)
LIVE = {
    "lr_actor": (5e-4, lambda t: t.td3.hook.actor_optimizer.param_groups[0]["lr"]),
    "lr_critic": (5e-4, lambda t: t.td3.hook.critic_optimizer.param_groups[0]["lr"]),
    "tau": (0.01, lambda t: t.td3.updater.tau),
    "gamma": (0.95, lambda t: round(float(t.td3.loss._value_estimator.gamma), 6)),
    "policy_noise": (0.1, lambda t: t.td3.loss.policy_noise),
    "noise_clip": (0.3, lambda t: t.td3.loss.noise_clip),
    "exploration_noise": (0.2, lambda t: t.td3.collector.exploration_noise),
    "policy_delay": (3, lambda t: t.td3.hook.policy_delay),
    "batch_size": (8, lambda t: t.td3.batch_reader.sample().batch_size[0]),
    "updates_per_step": (0.5, lambda t: t.optim_steps_per_batch / 50),
    "frames_per_batch": (25, lambda t: t.td3.collector.frames_per_batch),
    "init_random_steps": (50, lambda t: t.td3.collector.init_random_frames),
    "priority_beta": (0.6, lambda t: t.td3.replay_buffer.sampler._beta),
    "matmul_dtype": ("bfloat16", lambda t: str(t.td3.loss.matmul_dtype).removeprefix("torch.")),
}


def test_every_overridable_field_is_covered():
    assert set(LIVE) == set(OVERRIDABLE_FIELDS)


@pytest.mark.parametrize("name", sorted(LIVE))
def test_a_named_change_reaches_the_resumed_run(name, runs, tmp_path):
    value, read = LIVE[name]
    if name == "priority_beta":  # a prioritized run of its own
        run_dir = tmp_path / "per"
        train(_cfg(run_dir, total_steps=200, prioritized=True))
        cfg = _cfg(run_dir, prioritized=True, resume=True, priority_beta=value)
    else:
        run_dir = _copy(runs, tmp_path)
        cfg = _cfg(run_dir, resume=True, **{name: value})
    trainer = build_trainer(cfg, allow_changes=(name,))
    try:
        assert read(trainer) == value
        assert trainer.collected_frames == 200
    finally:
        trainer.td3.close()


def test_resume_from_a_named_older_checkpoint_sets_the_newer_ones_aside(runs, tmp_path):
    run_dir = _copy(runs, tmp_path)
    with pytest.warns(UserWarning, match=r"what is newer moved to .*abandoned: step_000000200\.pt"):
        trainer = build_trainer(_cfg(run_dir, resume=True), checkpoint="step_100")
    trainer.td3.close()
    assert trainer.collected_frames == 100
    assert [p.name for p in ck.list_checkpoints(run_dir)] == ["step_000000100.pt"]
    assert (run_dir / "checkpoints" / "abandoned" / "step_000000200.pt").is_file()
    with pytest.raises(FileNotFoundError, match="has no checkpoint 'step_150'"):
        build_trainer(_cfg(run_dir, resume=True), checkpoint="step_150")


def _best_at_200(run_dir: Path) -> Path:
    """Make best.pt the state of step 200 (which evaluation won depends on the seed)."""
    best = ck.checkpoint_dir(run_dir) / ck.BEST
    shutil.copy(ck.checkpoint_dir(run_dir) / "step_000000200.pt", best)
    return best


def _rows(path: Path) -> list[int]:
    lines = path.read_text().splitlines()
    return [int(float(line.split(",")[0])) for line in lines if line and line[0].isdigit()]


def test_a_branch_from_an_older_checkpoint_keeps_nothing_of_the_abandoned_steps(runs, tmp_path):
    run_dir = _copy(runs, tmp_path)
    best = _best_at_200(run_dir)
    assert _rows(run_dir / "evaluations.csv") == [100, 200]
    # total_steps at the checkpoint: nothing is left to train, and the folder still branches.
    with pytest.warns(UserWarning, match=r"moved to .*abandoned: step_000000200\.pt, best\.pt"):
        train(_cfg(run_dir, resume=True, total_steps=100), checkpoint="step_100")
    assert not best.exists() and (ck.checkpoint_dir(run_dir) / "abandoned" / ck.BEST).is_file()
    assert _rows(run_dir / "evaluations.csv") == [100]
    scalars = list((run_dir / "logs" / "scalars").glob("*.csv"))
    assert scalars and all(max(_rows(f), default=0) <= 100 for f in scalars)
    abandoned = ck.checkpoint_dir(run_dir) / "abandoned" / "step_000000200.pt"
    with pytest.raises(RunSetupError, match="is not one of the checkpoints of"):
        build_trainer(_cfg(run_dir, resume=True, total_steps=400), checkpoint=abandoned)
    with pytest.raises(RunSetupError, match="is not one of the checkpoints of"):
        build_trainer(
            _cfg(run_dir, resume=True, total_steps=400),
            checkpoint=runs["reference"] / "checkpoints" / "step_000000400.pt",
        )


def test_a_resume_after_a_kill_drops_the_best_checkpoint_of_the_lost_steps(runs, tmp_path):
    run_dir = _copy(runs, tmp_path)
    best = _best_at_200(run_dir)
    (ck.checkpoint_dir(run_dir) / "step_000000200.pt").unlink()  # killed after the evaluation at 200
    trainer = build_trainer(_cfg(run_dir, resume=True))
    trainer.td3.close()
    assert trainer.collected_frames == 100 and not best.exists()
    assert _rows(run_dir / "evaluations.csv") == [100]


def test_total_steps_is_checked_against_the_checkpoint_a_resume_would_load(runs, tmp_path):
    run_dir = _copy(runs, tmp_path)
    newest = ck.checkpoint_dir(run_dir) / "step_000000200.pt"
    data = bytearray(newest.read_bytes())
    data[len(data) // 2 : len(data) // 2 + 64] = bytes(64)  # damaged: the resume falls back to step 100
    newest.write_bytes(bytes(data))
    with pytest.warns(ck.CheckpointWarning, match="using step_000000100.pt"):
        summary = train(_cfg(run_dir, resume=True, total_steps=150))
    assert summary["steps"] == 150
