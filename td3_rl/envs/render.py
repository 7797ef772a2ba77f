"""Frames of a task for videos: :func:`render_frame`, and :func:`check_rendering`, which finds a
renderer that cannot work on this machine before a run that wants a video trains.

PyBullet renders in software; MuJoCo through OpenGL (``MUJOCO_GL``: ``egl`` on a headless
Linux, :func:`~td3_rl.envs.tasks.make_env` sets it); classic-control tasks through pygame.

Example:
    >>> check_rendering("reacher")  # None: this machine renders it
"""

from __future__ import annotations

import contextlib
import gc
import os
import sys
from typing import Any

import gymnasium as gym
import numpy as np
from torchrl.envs import EnvBase

from td3_rl.envs.tasks import make_env
from td3_rl.envs.unwrap import raw_gym_env
from td3_rl.errors import TD3RLError, first_line

__all__ = ["RenderError", "render_frame", "check_rendering"]


def _is_mujoco(spec: Any) -> bool:
    entry = getattr(spec, "entry_point", None)
    return isinstance(entry, str) and entry.startswith("gymnasium.envs.mujoco")


class RenderError(TD3RLError, RuntimeError):
    """The renderer failed (no OpenGL context: a ``MUJOCO_GL`` backend this machine lacks, no display)."""


def render_frame(env: EnvBase) -> np.ndarray:
    """An RGB frame (``H x W x 3`` uint8) of an env made with ``render=True`` or ``from_pixels=True``.

    Raises:
        ValueError: the env was not made to render.
        ImportError: the renderer's package is not installed (pygame-ce for classic control).
        RenderError: the renderer failed for another reason (its first line and, for MuJoCo, the backend).

    Example:
        >>> env = make_env("reacher", render=True)
        >>> _ = env.reset()
        >>> render_frame(env).shape
        (240, 320, 3)
        >>> env.close()
    """
    gym_env = raw_gym_env(env)
    if gym_env is None or getattr(gym_env, "render_mode", None) != "rgb_array":
        raise ValueError("render_frame needs an env made with make_env(..., render=True)")
    name = gym_env.spec.id if gym_env.spec else "this env"
    try:
        frame = gym_env.render()
    except gym.error.DependencyNotInstalled as err:  # raised on the first frame, not by make_env
        raise ImportError(f"cannot render {name}: {err}") from err
    except Exception as err:  # noqa: BLE001 - OpenGL backends fail in many ways (FatalError, AttributeError, ...)
        backend = os.environ.get("MUJOCO_GL")
        hint = (
            f" (MuJoCo renders through MUJOCO_GL={backend}; without a display use egl, which needs libEGL, "
            "or osmesa, which needs libOSMesa)"
            if backend is not None and _is_mujoco(gym_env.spec)
            else ""
        )
        raise RenderError(f"cannot render {name}: {first_line(err)}{hint}") from err
    return np.asarray(frame, dtype=np.uint8)


def check_rendering(task: str) -> None:
    """Render one frame of ``task`` as a video would, so that a run asked for a video fails before it trains.

    Raises:
        ImportError, RenderError: as :func:`render_frame`.
    """
    failure: Exception | None = None
    hook = sys.unraisablehook
    # A renderer that failed half-built raises again when closed and when collected: the
    # first error says it all, so the others are dropped (the hook only while this runs),
    # and the error raised holds no frame of it.
    sys.unraisablehook = lambda _: None
    try:
        env = make_env(task, render=True)
        try:
            env.reset()
            render_frame(env)
        except (ImportError, RenderError) as err:
            failure = type(err)(str(err))
        finally:
            with contextlib.suppress(Exception):
                env.close()
            del env
        gc.collect()
    finally:
        sys.unraisablehook = hook
    if failure is not None:
        raise failure
