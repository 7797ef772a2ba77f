"""Deterministic evaluation of a policy, with an optional MP4 of the first episode.

Exploration noise and gradients are off (``ExplorationType.DETERMINISTIC``); the env is
the caller's, with its own seed (``train`` reseeds it with ``seed + 10_000`` before every
evaluation, so every evaluation sees the same start states).

Example:
    >>> import torch
    >>> from tensordict.nn import TensorDictModule
    >>> from td3_rl.envs.tasks import make_env
    >>> env = make_env("Pendulum-v1", max_episode_steps=20)
    >>> zero = TensorDictModule(lambda obs: torch.zeros(*obs.shape[:-1], 1),
    ...                         in_keys=["observation"], out_keys=["action"])
    >>> out = evaluate_policy(zero, env, episodes=2, seed=0)
    >>> len(out["returns"]), out["mean"] <= 0.0
    (2, True)
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torchrl.envs import EnvBase
from torchrl.envs.utils import ExplorationType, set_exploration_type

from td3_rl.envs.render import render_frame

__all__ = ["evaluate_policy"]


def evaluate_policy(
    policy: Callable[..., Any],
    env: EnvBase,
    episodes: int,
    *,
    video_path: str | Path | None = None,
    seed: int | None = None,
    max_steps: int = 100_000,
    fps: int = 30,
) -> dict[str, Any]:
    """Run ``episodes`` deterministic episodes and summarise their returns.

    Args:
        policy: a TensorDict policy (``observation -> action``), noise modules allowed.
        env: a TorchRL env; for a video one that renders (``make_env(..., render=True)``).
        episodes: number of episodes (>= 1).
        video_path: if given, the first episode is written there as an MP4 at ``fps``.
        seed: if given, ``env.set_seed(seed)`` first (reproducible start states).
        max_steps: cap on one episode's length (the env's time limit normally ends it first).

    Returns:
        ``{"mean", "std", "returns"}``; ``std`` is the population std (``ddof=0``).

    Raises:
        ValueError: ``episodes < 1``, or a video was asked of an env that cannot render.
    """
    if episodes < 1:
        raise ValueError(f"episodes must be >= 1, got {episodes}")
    if seed is not None:
        env.set_seed(int(seed))
    returns: list[float] = []
    frames: list[np.ndarray] = []
    with set_exploration_type(ExplorationType.DETERMINISTIC), torch.no_grad():
        for episode in range(episodes):
            record = video_path is not None and episode == 0
            start = env.reset()
            if record:
                frames.append(render_frame(env))
            rollout = env.rollout(
                max_steps,
                policy,
                auto_reset=False,
                tensordict=start,
                break_when_any_done=True,
                callback=(lambda *_: frames.append(render_frame(env))) if record else None,
            )
            returns.append(float(rollout.get(("next", "reward")).sum()))
    if video_path is not None:
        _write_mp4(Path(video_path), frames, fps)
    arr = np.asarray(returns, dtype=np.float64)
    return {"mean": float(arr.mean()), "std": float(arr.std()), "returns": returns}


def _write_mp4(path: Path, frames: list[np.ndarray], fps: int) -> None:
    """Write RGB frames as an H.264 MP4 via imageio (its ffmpeg plugin)."""
    import imageio.v2 as imageio

    path.parent.mkdir(parents=True, exist_ok=True)
    # macro_block_size=1: keep odd frame sizes instead of resizing with a warning.
    imageio.mimwrite(str(path), frames, fps=fps, macro_block_size=1)
