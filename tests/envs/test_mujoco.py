"""The paper's MuJoCo tasks (gymnasium v5): table rows, specs, 1000 training steps, a clear error without MuJoCo."""

from __future__ import annotations

import importlib.util
import runpy
import warnings
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch
from torchrl.envs.utils import check_env_specs

import td3_rl.envs.tasks as tasks
from td3_rl.cli import main
from td3_rl.envs.render import render_frame
from td3_rl.envs.tasks import TASKS, find_task, make_env
from td3_rl.trainers.config import TD3Config
from td3_rl.trainers.training import train

MUJOCO = [name for name, task in TASKS.items() if task.suite == "mujoco"]
needs_mujoco = pytest.mark.skipif(importlib.util.find_spec("mujoco") is None, reason="needs pip install mujoco")
# One final evaluation episode lasts up to 1000 steps: the tasks that rarely end early take longer.
QUICK = ("mujoco_inverted_pendulum", "mujoco_inverted_double_pendulum", "mujoco_reacher")
RECIPES = Path(__file__).parents[2] / "recipes"


def test_the_papers_tasks_as_gymnasium_v5_with_paper_start_steps():
    assert {TASKS[n].env_id for n in MUJOCO} == {
        "HalfCheetah-v5",
        "Hopper-v5",
        "Walker2d-v5",
        "Ant-v5",
        "InvertedPendulum-v5",
        "InvertedDoublePendulum-v5",
        "Reacher-v5",
        "Humanoid-v5",
    }
    paper = {n: TD3Config.for_task(n).init_random_steps for n in MUJOCO}
    assert paper.pop("mujoco_halfcheetah") == paper.pop("mujoco_ant") == 10_000
    assert paper.pop("mujoco_humanoid") == 10_000  # not in the paper: as the PyBullet humanoid
    assert set(paper.values()) == {1_000}
    # a table task's gymnasium id gets the task's settings too
    assert TD3Config.for_task("HalfCheetah-v5").init_random_steps == 10_000
    assert find_task("Ant-v5") is TASKS["mujoco_ant"]
    for name in MUJOCO:
        assert gym.spec(TASKS[name].env_id).max_episode_steps == TASKS[name].max_episode_steps
        recipe = runpy.run_path(str(RECIPES / f"td3_{name}.py"))["CONFIG"]
        assert recipe == TD3Config.for_task(name), name


def test_without_mujoco_a_one_line_error_names_the_extra(monkeypatch, tmp_path, capsys):
    real = importlib.util.find_spec
    monkeypatch.setattr(
        tasks.importlib.util, "find_spec", lambda name, *a: None if name == "mujoco" else real(name, *a)
    )
    with pytest.raises(ImportError, match=r"needs MuJoCo, which is not installed: pip install 'td3_rl\[mujoco\]'"):
        make_env("mujoco_hopper")
    assert main(["train", "--task", "mujoco_hopper", "--run-dir", str(tmp_path / "run"), "--no-progress"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("td3-rl train: error: task 'mujoco_hopper' needs MuJoCo") and "\n" not in err
    assert main(["sweep", "--task", "mujoco_hopper", "--seeds", "0", "--sweep-dir", str(tmp_path / "sweep")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("td3-rl sweep: error: task 'mujoco_hopper' needs MuJoCo") and "\n" not in err
    assert not (tmp_path / "run").exists() and not (tmp_path / "sweep").exists()


@needs_mujoco
def test_without_pybullet_the_mujoco_tasks_still_work(monkeypatch):
    """Python >= 3.12, where pybullet has no wheel: PyBullet tasks say so, MuJoCo's run."""
    real = importlib.util.find_spec
    monkeypatch.setattr(
        tasks.importlib.util, "find_spec", lambda name, *a: None if name.startswith("pybullet") else real(name, *a)
    )
    assert not tasks.pybullet_available()
    with pytest.raises(ImportError, match="needs pybullet, which is not installed.*use the MuJoCo tasks"):
        make_env("hopper")
    env = make_env("mujoco_hopper", seed=0)
    assert env.rollout(3)["next", "observation"].shape == (3, 11)
    env.close()


@needs_mujoco
@pytest.mark.parametrize("name", MUJOCO)
def test_every_mujoco_task_passes_check_env_specs_with_the_table_dims(name):
    task = TASKS[name]
    env = make_env(name, seed=0, max_episode_steps=8)
    try:
        check_env_specs(env, check_dtype=True)
        assert env.observation_spec["observation"].shape == (task.obs_dim,)
        assert env.observation_spec["observation"].dtype == torch.float32  # float64 cast by DoubleToFloat
        assert env.action_spec.shape == (task.act_dim,)
        assert torch.equal(env.action_spec.space.high, torch.full((task.act_dim,), task.action_bound))
        assert torch.equal(env.action_spec.space.low, -env.action_spec.space.high)
        td = env.rollout(20, break_when_any_done=False)
        assert td["next", "step_count"].max() <= 8  # the time limit ends episodes, as a truncation
        assert not (td["next", "terminated"] & td["next", "truncated"]).any()
    finally:
        env.close()


@needs_mujoco
@pytest.mark.parametrize("name", [n if n in QUICK else pytest.param(n, marks=pytest.mark.slow) for n in MUJOCO])
def test_every_mujoco_task_trains_1000_steps(name, tmp_path):
    cfg = TD3Config.for_task(
        name,
        total_steps=1_000,
        init_random_steps=500,
        hidden_sizes=(32, 32),
        batch_size=32,
        buffer_size=2_000,
        eval_every=0,
        eval_episodes=1,
        checkpoint_every=0,
        progress=False,
        threads=1,
        run_dir=str(tmp_path / "run"),
    )
    summary = train(cfg)
    assert summary["steps"] == 1_000 and np.isfinite(summary["final_eval_mean"])
    assert (tmp_path / "run" / "checkpoints" / "step_000001000.pt").is_file()


@needs_mujoco
def test_mujoco_warnings_leave_no_log_file_and_no_stderr(tmp_path, monkeypatch, capfd):
    monkeypatch.chdir(tmp_path)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # gymnasium's own model deprecation is not passed on
        env = make_env("mujoco_halfcheetah", seed=0)  # its model file uses a deprecated attribute
        env.rollout(3)
    env.close()
    assert not (tmp_path / "MUJOCO_LOG.TXT").exists()
    assert "settotalmass" not in capfd.readouterr().err


@needs_mujoco
def test_headless_mujoco_frames(monkeypatch):
    monkeypatch.delenv("MUJOCO_GL", raising=False)  # make_env picks EGL without a display
    monkeypatch.delenv("DISPLAY", raising=False)
    env = make_env("mujoco_inverted_pendulum", seed=0, render=True)
    try:
        env.reset()
        frame = render_frame(env)
        assert frame.ndim == 3 and frame.shape[-1] == 3 and frame.dtype == np.uint8 and frame.std() > 0
    finally:
        env.close()
