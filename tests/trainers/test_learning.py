"""One real learning run: the InvertedPendulum recipe, shortened, must clearly beat random.

InvertedPendulumBulletEnv-v0 with the recipe's settings clearly beats a uniform random
policy within 6000 steps; HalfCheetah or Hopper need far more than a test's budget to move
clearly. Figures in docs/results.md.
"""

from __future__ import annotations

import importlib.util
from pathlib import Path

import torch

from td3_rl import make_env
from td3_rl.trainers.training import EVAL_SEED_OFFSET, train

RECIPE = Path(__file__).resolve().parents[2] / "recipes" / "td3_inverted_pendulum.py"


def recipe_config():
    spec = importlib.util.spec_from_file_location("recipe_inverted_pendulum", RECIPE)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module.CONFIG


def random_policy_return(task: str, episodes: int, seed: int) -> float:
    env = make_env(task, seed=seed)
    torch.manual_seed(seed)
    returns = [float(env.rollout(1000)["next", "reward"].sum()) for _ in range(episodes)]
    env.close()
    return sum(returns) / len(returns)


def test_inverted_pendulum_recipe_learns(tmp_path):
    cfg = recipe_config().replace(
        total_steps=6_000,
        eval_every=6_000,
        eval_episodes=5,
        checkpoint_every=0,
        run_dir=str(tmp_path / "run"),
        progress=False,
        threads=2,
        seed=0,
    )
    result = train(cfg)
    baseline = random_policy_return(cfg.task, cfg.eval_episodes, cfg.seed + EVAL_SEED_OFFSET)
    assert result["steps"] == 6_000
    assert result["final_eval_mean"] > max(100.0, 4 * baseline), (result, baseline)
