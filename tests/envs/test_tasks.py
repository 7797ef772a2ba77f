"""Behaviour of the task table and make_env: specs, time limits, workers, frames, quiet."""

from __future__ import annotations

import dataclasses
import subprocess
import sys
from functools import partial

import gymnasium as gym
import numpy as np
import pytest
import torch
from torchrl.envs import DoubleToFloat, ParallelEnv
from torchrl.envs.utils import check_env_specs

from td3_rl.envs.render import render_frame
from td3_rl.envs.tasks import TASKS, make_env, resolve_env_id

PYBULLET = [name for name, task in TASKS.items() if task.suite == "pybullet"]  # MuJoCo's: tests/envs/test_mujoco.py


@pytest.mark.parametrize("name", PYBULLET)
def test_every_task_passes_check_env_specs_with_the_table_dims(name):
    task = TASKS[name]
    env = make_env(name, seed=0, max_episode_steps=8)
    try:
        check_env_specs(env, check_dtype=True)  # a short random rollout
        assert env.observation_spec["observation"].shape == (task.obs_dim,)
        assert env.action_spec.shape == (task.act_dim,)
        assert torch.equal(env.action_spec.space.low, -torch.ones(task.act_dim))
        assert torch.equal(env.action_spec.space.high, torch.ones(task.act_dim))
        assert gym.spec(task.env_id).max_episode_steps == task.max_episode_steps
        for key in ("step_count", "episode_reward", "is_init"):
            assert key in env.observation_spec.keys()
    finally:
        env.close()


def test_table_is_the_eight_design_tasks_with_paper_start_steps():
    assert len(PYBULLET) == 8 and {t.suite for t in TASKS.values()} == {"pybullet", "mujoco"}
    assert TASKS["halfcheetah"].init_random_steps == TASKS["ant"].init_random_steps == 10_000
    assert TASKS["hopper"].init_random_steps == 1_000
    assert TASKS["reacher"].max_episode_steps == 150
    with pytest.raises(dataclasses.FrozenInstanceError):
        TASKS["hopper"].obs_dim = 3  # type: ignore[misc]


def test_time_limit_is_truncation_not_termination():
    env = make_env("halfcheetah", seed=0, max_episode_steps=12)
    td = env.rollout(30, break_when_any_done=False)
    env.close()
    truncated = td["next", "truncated"].squeeze(-1)
    assert not td["next", "terminated"].any()  # halfcheetah never terminates
    assert truncated.nonzero().squeeze(-1).tolist() == [11, 23]
    assert torch.equal(td["next", "done"].squeeze(-1), truncated)
    assert td["next", "step_count"][11].item() == 12
    assert td["next", "episode_reward"][11].item() == pytest.approx(td["next", "reward"][:12].sum().item(), rel=1e-5)


def test_seed_makes_resets_reproducible():
    a, b = (make_env("hopper", seed=3) for _ in range(2))
    assert torch.equal(a.reset()["observation"], b.reset()["observation"])
    a.close()
    b.close()


def test_registered_gymnasium_id_works():
    env = make_env("Pendulum-v1", seed=0)
    assert env.action_spec.shape == (1,)
    assert env.rollout(3)["next", "observation"].dtype == torch.float32
    env.close()


def test_unknown_task_lists_known_names():
    with pytest.raises(ValueError, match="unknown task 'cheetah'.*halfcheetah.*reacher"):
        make_env("cheetah")
    with pytest.raises(ValueError, match="unknown task"):
        resolve_env_id("NoSuchEnv-v9")


@pytest.mark.parametrize(
    ("typo", "suggestion"),
    [("Hoper", "'hopper'"), ("halfchetah", "'halfcheetah'"), ("pendulum-v1", "'Pendulum-v1'")],
)
def test_a_task_typo_gets_a_one_line_did_you_mean(typo, suggestion):
    with pytest.raises(ValueError) as err:
        make_env(typo)
    message = str(err.value)
    assert f"unknown task {typo!r} (did you mean {suggestion}" in message and "\n" not in message
    with pytest.raises(ValueError) as err:
        make_env("qqqq")
    assert "did you mean" not in str(err.value)


@pytest.mark.parametrize(
    ("seed", "error", "message"),
    [
        ("x", TypeError, "make_env(seed=...) must be an integer >= 0 or None, got str 'x'"),
        (2.5, TypeError, "make_env(seed=...) must be an integer >= 0 or None, got float 2.5"),
        (True, TypeError, "got bool True"),
        (-1, ValueError, "make_env(seed=...) must be an integer >= 0 or None, got -1"),
    ],
)
def test_a_bad_seed_is_a_one_line_error_naming_the_argument(seed, error, message):
    with pytest.raises(error) as err:
        make_env("Pendulum-v1", seed=seed)
    assert message in str(err.value) and "\n" not in str(err.value)
    make_env("Pendulum-v1", seed=np.int64(3)).close()  # numpy integers are integers


def test_discrete_action_space_is_rejected():
    with pytest.raises(ValueError, match="Discrete action space; TD3 needs a continuous Box"):
        make_env("CartPole-v1")


class _Float64Env(gym.Env):
    """A 2-d float64 observation and a Box action: exercises the DoubleToFloat branch."""

    observation_space = gym.spaces.Box(-1.0, 1.0, (2,), np.float64)
    action_space = gym.spaces.Box(-1.0, 1.0, (1,), np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        return np.zeros(2), {}

    def step(self, action):
        return np.full(2, float(action[0])), 1.0, False, False, {}


def test_float64_observations_get_double_to_float_and_float32_ones_do_not():
    gym.register("td3rl-test/Float64-v0", entry_point=_Float64Env, max_episode_steps=5)
    env = make_env("td3rl-test/Float64-v0")
    assert any(isinstance(t, DoubleToFloat) for t in env.transform)
    assert env.rollout(3)["next", "observation"].dtype == torch.float32
    check_env_specs(env)
    assert not any(isinstance(t, DoubleToFloat) for t in make_env("reacher").transform)


def test_parallel_env_workers_register_the_tasks_themselves():
    env = ParallelEnv(2, partial(make_env, "hopper"), mp_start_method="spawn")
    try:
        env.set_seed(0)
        td = env.rollout(4, break_when_any_done=False)
        assert td.shape == (2, 4)
        assert td["next", "observation"].shape == (2, 4, TASKS["hopper"].obs_dim)
    finally:
        env.close()


def test_headless_frames_for_video_and_pixels():
    env = make_env("halfcheetah", seed=0, render=True)
    env.reset()
    frame = render_frame(env)
    assert frame.shape == (240, 320, 3) and frame.dtype == np.uint8
    assert frame.std() > 0  # a real image, not a blank placeholder
    assert "pixels" not in env.observation_spec.keys()
    env.close()

    env = make_env("reacher", from_pixels=True, pixels_only=False)
    td = env.rollout(2)
    assert td["pixels"].shape == (2, 240, 320, 3) and "observation" in td.keys()
    env.close()

    with pytest.raises(ValueError, match="render=True"):
        render_frame(make_env("reacher"))


def test_pybullet_banners_are_silenced_in_a_fresh_process():
    code = "from td3_rl.envs.tasks import make_env\nenv = make_env('hopper', seed=0)\nenv.rollout(3)\nprint('done')\n"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=True)
    assert out.stdout == "done\n"
    assert "pybullet build time" not in out.stderr and "argv[0]" not in out.stderr


def test_connect_banner_is_silenced_under_fd_capture(capfd):
    env = make_env("ant", seed=0)
    env.reset()
    print("visible")
    env.close()
    assert capfd.readouterr().out == "visible\n"
