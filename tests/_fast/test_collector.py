"""The lean transition collector: layout, counts, random phase, seeding, truncation."""

from __future__ import annotations

import pytest
import torch
from torchrl.envs import GymEnv
from torchrl.envs.utils import ExplorationType, set_exploration_type

from td3_rl import make_actor, make_env
from td3_rl._fast.collector import TransitionCollector


def _collector(env, actor, **kw):
    args = dict(frames_per_batch=50, total_frames=200, init_random_frames=0, exploration_noise=0.1, seed=0)
    args.update(kw)
    return TransitionCollector(env, actor, **args)


def test_layout_counts_and_consistency_with_the_env():
    env = GymEnv("Pendulum-v1")
    actor = make_actor(env.action_spec, env.observation_spec, hidden_sizes=(8,))
    col = _collector(env, actor, total_frames=230)
    batches = list(col)
    assert [b.batch_size[0] for b in batches] == [50, 50, 50, 50, 30]
    b = torch.cat(batches)
    # next observation of step t is the observation of step t+1 inside an episode
    same_ep = ~b["next", "done"].squeeze(-1)[:-1]
    torch.testing.assert_close(b["next", "observation"][:-1][same_ep], b["observation"][1:][same_ep])
    assert (b["action"].abs() <= 2.0).all()
    # Pendulum: 200-step time limit is a truncation, never a termination
    assert b["next", "truncated"].sum() == 1 and not b["next", "terminated"].any()
    assert b["next", "step_count"][199].item() == 200
    torch.testing.assert_close(
        b["next", "episode_reward"][199, 0], b["next", "reward"][:200].sum(), rtol=1e-4, atol=1e-3
    )
    assert col.frames == 230 and col.episodes == 1 and len(col.last_episode_returns) == 1


def test_random_phase_ignores_the_actor_and_policy_phase_uses_it():
    env = GymEnv("Pendulum-v1")
    actor = make_actor(env.action_spec, env.observation_spec, hidden_sizes=(8,))
    col = _collector(env, actor, init_random_frames=100, total_frames=200, exploration_noise=0.0, frames_per_batch=100)
    random_b, policy_b = list(col)
    with torch.no_grad():
        expected = actor.module(policy_b["observation"])
    torch.testing.assert_close(policy_b["action"], expected)
    assert not torch.allclose(random_b["action"], actor.module(random_b["observation"]).detach())
    assert random_b["action"].std() > 0.5  # uniform on [-2, 2]


def test_same_seed_same_data_and_deterministic_mode_has_no_noise():
    def run():
        torch.manual_seed(0)
        env = GymEnv("Pendulum-v1")
        actor = make_actor(env.action_spec, env.observation_spec, hidden_sizes=(8,))
        return torch.cat(list(_collector(env, actor, init_random_frames=20, total_frames=100)))

    a, b = run(), run()
    assert (a == b).all()
    env = GymEnv("Pendulum-v1")
    actor = make_actor(env.action_spec, env.observation_spec, hidden_sizes=(8,))
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        d = torch.cat(list(_collector(env, actor, total_frames=50)))
    torch.testing.assert_close(d["action"], actor.module(d["observation"]).detach())


def test_pybullet_task_and_bad_arguments():
    env = make_env("inverted_pendulum", seed=0)
    actor = make_actor(env.action_spec, env.observation_spec, hidden_sizes=(8,))
    b = next(iter(_collector(env, actor, total_frames=100, frames_per_batch=100, init_random_frames=100)))
    assert b["next", "terminated"].any()  # the pole falls under random actions
    with pytest.raises(ValueError, match="frames_per_batch"):
        _collector(env, actor, frames_per_batch=0)
    with pytest.raises(ValueError, match="exploration_noise"):
        _collector(env, actor, exploration_noise=-1)
