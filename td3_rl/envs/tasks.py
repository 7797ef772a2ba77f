"""The task table (PyBullet and MuJoCo) and :func:`make_env`.

:data:`TASKS` maps a short task name to its gymnasium id, sizes and notes;
:func:`make_env` turns a task name, or any registered gymnasium id with a
continuous action space, into ``TransformedEnv(GymWrapper(env), Compose([DoubleToFloat]
(float64 specs only), StepCounter, RewardSum, InitTracker))``. Time limits arrive as
``truncated``, never ``terminated``, so the TD3 target bootstraps through them.

Two suites (:data:`SUITES`): the eight PyBullet tasks (``"hopper"``, ...; pybullet has
no wheel for Python >= 3.12) and the TD3 paper's MuJoCo benchmark as gymnasium's v5
tasks (``"mujoco_hopper"``, ...; ``pip install 'td3_rl[mujoco]'``).

Example:
    >>> from td3_rl.envs.tasks import TASKS, make_env
    >>> TASKS["hopper"].env_id, TASKS["hopper"].obs_dim, TASKS["hopper"].act_dim
    ('HopperBulletEnv-v0', 15, 3)
    >>> env = make_env("hopper", seed=0, max_episode_steps=5)
    >>> td = env.rollout(10)
    >>> td["next", "truncated"].squeeze(-1).tolist()
    [False, False, False, False, True]
    >>> td["next", "step_count"][-1].item(), td["next", "observation"].dtype
    (5, torch.float32)
    >>> env.close()
"""

from __future__ import annotations

import contextlib
import ctypes
import difflib
import importlib.util
import numbers
import os
import sys
import warnings
from collections.abc import Iterator
from dataclasses import dataclass

import gymnasium as gym
import numpy as np
import torch
from torchrl.envs import (
    Compose,
    DoubleToFloat,
    EnvBase,
    GymWrapper,
    InitTracker,
    RewardSum,
    StepCounter,
    TransformedEnv,
)

__all__ = [
    "TaskSpec",
    "TASKS",
    "SUITES",
    "find_task",
    "register_pybullet",
    "pybullet_available",
    "resolve_env_id",
    "make_env",
]

SUITES = ("pybullet", "mujoco")


@dataclass(frozen=True)
class TaskSpec:
    """One row of the task table.

    Attributes:
        name: short name used on the command line and in run folders.
        env_id: the gymnasium id (PyBullet's are registered by ``pybullet_envs_gymnasium``).
        obs_dim, act_dim: sizes of the observation and action vectors.
        max_episode_steps: the registered time limit (reported as truncation).
        init_random_steps: suggested uniform random steps before the policy acts
            (TD3 paper: 1e4 for HalfCheetah and Ant, 1e3 otherwise).
        notes: anything a user should know about the task.
        suite: ``"pybullet"`` or ``"mujoco"``.
        action_bound: every action lies in ``[-action_bound, action_bound]``.
    """

    name: str
    env_id: str
    obs_dim: int
    act_dim: int
    max_episode_steps: int = 1000
    init_random_steps: int = 1_000
    notes: str = ""
    suite: str = "pybullet"
    action_bound: float = 1.0


_NEVER_TERMINATES = "Never terminates; every episode ends by the 1000-step time limit."
_BALANCED = "Reward 1 per balanced step: the maximum return is 1000."
TASKS: dict[str, TaskSpec] = {
    t.name: t
    for t in (
        TaskSpec("halfcheetah", "HalfCheetahBulletEnv-v0", 26, 6, init_random_steps=10_000, notes=_NEVER_TERMINATES),
        TaskSpec("ant", "AntBulletEnv-v0", 28, 8, init_random_steps=10_000, notes="Terminates when the torso falls."),
        TaskSpec("walker2d", "Walker2DBulletEnv-v0", 22, 6, notes="Terminates when the walker falls."),
        TaskSpec(
            "hopper", "HopperBulletEnv-v0", 15, 3, notes="Terminates when the hopper falls; early episodes are short."
        ),
        # Not in the paper's table; 1e4 random steps as for the other large bodies.
        TaskSpec(
            "humanoid",
            "HumanoidBulletEnv-v0",
            44,
            17,
            init_random_steps=10_000,
            notes="Hardest task; needs long runs (several million steps).",
        ),
        TaskSpec("inverted_pendulum", "InvertedPendulumBulletEnv-v0", 5, 1, notes=_BALANCED),
        TaskSpec(
            "inverted_double_pendulum",
            "InvertedDoublePendulumBulletEnv-v0",
            9,
            1,
            notes="Maximum return about 9350 (SB2 zoo: 9358).",
        ),
        TaskSpec(
            "reacher",
            "ReacherBulletEnv-v0",
            9,
            2,
            max_episode_steps=150,
            notes="150-step time limit; returns are small (threshold 18).",
        ),
        # The paper's own benchmark, as gymnasium's v5 MuJoCo tasks.
        TaskSpec(
            "mujoco_halfcheetah",
            "HalfCheetah-v5",
            17,
            6,
            init_random_steps=10_000,
            notes=_NEVER_TERMINATES,
            suite="mujoco",
        ),
        TaskSpec(
            "mujoco_ant",
            "Ant-v5",
            105,
            8,
            init_random_steps=10_000,
            suite="mujoco",
            notes="Terminates when the torso leaves its healthy height; the observation includes contact forces.",
        ),
        TaskSpec("mujoco_walker2d", "Walker2d-v5", 17, 6, notes="Terminates when the walker falls.", suite="mujoco"),
        TaskSpec("mujoco_hopper", "Hopper-v5", 11, 3, notes="Terminates when the hopper falls.", suite="mujoco"),
        # Not in the paper's table; 1e4 random steps as for the PyBullet humanoid.
        TaskSpec(
            "mujoco_humanoid",
            "Humanoid-v5",
            348,
            17,
            init_random_steps=10_000,
            suite="mujoco",
            action_bound=0.4,
            notes="Hardest task; needs long runs. Actions lie in [-0.4, 0.4].",
        ),
        TaskSpec(
            "mujoco_inverted_pendulum",
            "InvertedPendulum-v5",
            4,
            1,
            suite="mujoco",
            action_bound=3.0,
            notes=f"{_BALANCED} Actions lie in [-3, 3].",
        ),
        TaskSpec(
            "mujoco_inverted_double_pendulum",
            "InvertedDoublePendulum-v5",
            9,
            1,
            suite="mujoco",
            notes="Terminates when the tip of the second pole falls below 1 m.",
        ),
        TaskSpec(
            "mujoco_reacher",
            "Reacher-v5",
            10,
            2,
            max_episode_steps=50,
            suite="mujoco",
            notes="50-step time limit; never terminates.",
        ),
    )
}


def find_task(task: str) -> TaskSpec | None:
    """The table row of a task name or of its gymnasium id; ``None`` for anything else.

    Example:
        >>> find_task("mujoco_hopper").env_id, find_task("Hopper-v5").name, find_task("Pendulum-v1")
        ('Hopper-v5', 'mujoco_hopper', None)
    """
    if task in TASKS:
        return TASKS[task]
    return next((t for t in TASKS.values() if t.env_id == task), None)


# Quiet pybullet: its C library writes "pybullet build time: ..." to fd 2 when
# imported and "argv[0]=" (twice) to fd 1 when an env connects to its server.
def _libc_fflush() -> None:
    """Flush C stdio buffers so buffered pybullet text lands while the fds point at /dev/null."""
    try:
        ctypes.CDLL(None).fflush(None)
    except (OSError, AttributeError, TypeError):  # no libc symbol table (e.g. Windows)
        pass


@contextlib.contextmanager
def _quiet_fds(*fds: int) -> Iterator[None]:
    """Point file descriptors (1 = stdout, 2 = stderr) at /dev/null in the block.

    The descriptors themselves, since C code writes to them whatever ``sys.stdout``
    is; one that cannot be duplicated is left alone. Other threads' output is lost
    meanwhile, so keep blocks short.
    """
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()  # Python text written before must not go to /dev/null
        except (AttributeError, OSError, ValueError):
            pass
    saved: dict[int, int] = {}
    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        try:
            for fd in fds:
                try:
                    saved[fd] = os.dup(fd)
                    os.dup2(devnull, fd)
                except OSError:
                    saved.pop(fd, None)
        finally:
            os.close(devnull)
        yield
    finally:
        _libc_fflush()
        for fd, copy in saved.items():
            os.dup2(copy, fd)
            os.close(copy)


class _QuietConnect(gym.Wrapper):
    """Silence the first ``reset``, where a pybullet env connects to its physics server."""

    def reset(self, **kwargs):  # type: ignore[override]
        if getattr(self.env.unwrapped, "physicsClientId", 0) < 0:
            with _quiet_fds(1):
                return self.env.reset(**kwargs)
        return self.env.reset(**kwargs)


def register_pybullet() -> None:
    """Register the PyBullet tasks with gymnasium (idempotent, quiet; a no-op without pybullet).

    Every process that builds an env (ParallelEnv workers included) must run this,
    which :func:`make_env` does.
    """
    if "pybullet_envs_gymnasium" in sys.modules or not pybullet_available():
        return
    with _quiet_fds(1, 2):  # only the build-time banner is printed here
        import pybullet  # noqa: F401
    import pybullet_envs_gymnasium  # noqa: F401  (registration side effect)


def pybullet_available() -> bool:
    """Whether pybullet and its gymnasium tasks are installed (not on Python >= 3.12: no wheel)."""
    return all(importlib.util.find_spec(m) is not None for m in ("pybullet", "pybullet_envs_gymnasium"))


def resolve_env_id(task: str) -> str:
    """The gymnasium id of a task name from :data:`TASKS` or of a registered id.

    Raises:
        ValueError: ``task`` is neither a known task name nor a registered id.
        ImportError: a PyBullet task without pybullet installed.

    Example:
        >>> resolve_env_id("halfcheetah"), resolve_env_id("Pendulum-v1")
        ('HalfCheetahBulletEnv-v0', 'Pendulum-v1')
    """
    register_pybullet()  # here, so that it runs in every process that builds an env
    if task in TASKS:
        env_id = TASKS[task].env_id
        if TASKS[task].suite == "pybullet" and not pybullet_available():
            raise ImportError(
                f"task {task!r} needs pybullet, which is not installed (it has no wheel for Python >= 3.12): "
                f"pip install 'pybullet>=3.2,<3.3' pybullet-envs-gymnasium, or use the MuJoCo tasks (mujoco_*)"
            )
    elif task in gym.registry:
        env_id = task
    else:
        raise ValueError(
            f"unknown task {task!r}{_did_you_mean(task)}: use one of {', '.join(TASKS)} or a registered gymnasium id"
        )
    if _is_mujoco(env_id) and importlib.util.find_spec("mujoco") is None:
        raise ImportError(f"task {task!r} needs MuJoCo, which is not installed: pip install 'td3_rl[mujoco]'")
    return env_id


def _did_you_mean(task: str) -> str:
    """``" (did you mean 'hopper'?)"`` for a name close to a task name or else a gymnasium id.

    Example:
        >>> _did_you_mean("Hoper"), _did_you_mean("pendulum-v1"), _did_you_mean("xyz")
        (" (did you mean 'hopper'?)", " (did you mean 'Pendulum-v1'?)", '')
    """
    for names in (list(TASKS), list(gym.registry)):
        by_lower = {name.lower(): name for name in names}
        close = difflib.get_close_matches(str(task).lower(), list(by_lower), n=2, cutoff=0.75)
        if close:
            return f" (did you mean {' or '.join(repr(by_lower[c]) for c in close)}?)"
    return ""


# MuJoCo: its C warnings become Python warnings (not stderr and MUJOCO_LOG.TXT);
# headless Linux renders through EGL.
# A deprecation inside gymnasium's own model files (HalfCheetah): nothing a user can act on.
_IGNORED_MUJOCO_WARNINGS = ("compiler attribute 'settotalmass' is deprecated",)


def _is_mujoco(env_id: str) -> bool:
    entry = gym.spec(env_id).entry_point
    return isinstance(entry, str) and entry.startswith("gymnasium.envs.mujoco")


def _mujoco_warning(message: str) -> None:
    if not message.startswith(_IGNORED_MUJOCO_WARNINGS):
        warnings.warn(f"MuJoCo: {message}", RuntimeWarning, stacklevel=2)


def _prepare_mujoco(render: bool) -> None:
    """Route MuJoCo's warnings; pick a headless renderer (:func:`resolve_env_id` checked it is installed)."""
    import mujoco

    if mujoco.get_mju_user_warning() is None:  # a handler of the user's own stays
        mujoco.set_mju_user_warning(_mujoco_warning)
    if render and _headless():
        os.environ.setdefault("MUJOCO_GL", "egl")  # read when the first renderer is made


def _headless() -> bool:
    return sys.platform.startswith("linux") and not os.environ.get("DISPLAY") and not os.environ.get("WAYLAND_DISPLAY")


def _float64_keys(env: EnvBase) -> list:
    """Observation and reward keys whose spec is float64 (what DoubleToFloat must cast)."""
    keys = [k for k, s in env.observation_spec.items(True, True) if s.dtype == torch.float64]
    keys += [k for k in env.reward_keys if env.output_spec["full_reward_spec"][k].dtype == torch.float64]
    return keys


def make_env(
    task: str,
    *,
    seed: int | None = None,
    device: str | torch.device = "cpu",
    from_pixels: bool = False,
    pixels_only: bool = False,
    max_episode_steps: int | None = None,
    render: bool = False,
) -> TransformedEnv:
    """Build the TorchRL env of a task, with td3_rl's standard transforms.

    Args:
        task: a name from :data:`TASKS` or a registered gymnasium id with a continuous ``Box`` action space.
        seed: seed of the env (``None`` leaves it unseeded).
        device: device of the env's output tensors.
        from_pixels: add the rendered RGB frame as ``"pixels"``; ``pixels_only`` drops the state.
        max_episode_steps: override the registered time limit (still a truncation).
        render: ``render_mode="rgb_array"``, for :func:`render_frame` (videos).

    Raises:
        ValueError: unknown task, a non-continuous action space, or a negative seed.
        TypeError: a seed that is not an integer.
        ImportError: a package the task needs is not installed.

    Example:
        >>> from torchrl.envs.utils import check_env_specs
        >>> env = make_env("inverted_pendulum", seed=1)
        >>> check_env_specs(env)  # doctest: +ELLIPSIS
        >>> env.action_spec.shape, env.observation_spec["observation"].shape
        (torch.Size([1]), torch.Size([5]))
        >>> env.close()
    """
    _check_seed(seed)
    gym_env = _gym_make(task, max_episode_steps, render=from_pixels or render)
    base = GymWrapper(_QuietConnect(gym_env), from_pixels=from_pixels, pixels_only=pixels_only, device=device)
    transforms = [StepCounter(), RewardSum(), InitTracker()]
    doubles = _float64_keys(base)
    if doubles:
        transforms.insert(0, DoubleToFloat(in_keys=doubles))
    env = TransformedEnv(base, Compose(*transforms))
    if seed is not None:
        env.set_seed(int(seed))
    return env


def _gym_make(task: str, max_episode_steps: int | None, render: bool) -> gym.Env:
    """The gymnasium env of ``task``, refused unless its action space is a continuous Box."""
    env_id = resolve_env_id(task)
    if _is_mujoco(env_id):
        _prepare_mujoco(render)
    kwargs: dict = {"disable_env_checker": True}
    if max_episode_steps is not None:
        kwargs["max_episode_steps"] = int(max_episode_steps)
    if render:
        kwargs["render_mode"] = "rgb_array"
        if _headless():  # pygame (classic control) draws off-screen without a display server
            os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
    try:
        gym_env = gym.make(env_id, **kwargs)
    except gym.error.DependencyNotInstalled as err:
        raise ImportError(f"task {task!r} needs a package that is not installed: {err}") from err
    space = gym_env.action_space
    if not (isinstance(space, gym.spaces.Box) and np.issubdtype(space.dtype, np.floating)):
        gym_env.close()
        raise ValueError(f"task {task!r} has a {type(space).__name__} action space; TD3 needs a continuous Box")
    return gym_env


def _check_seed(seed: object) -> None:
    """Refuse a seed gymnasium would reject or silently truncate, naming the argument.

    Example:
        >>> _check_seed(-1)
        Traceback (most recent call last):
        ...
        ValueError: make_env(seed=...) must be an integer >= 0 or None, got -1
    """
    if seed is None:
        return
    if isinstance(seed, bool) or not isinstance(seed, numbers.Integral):
        raise TypeError(f"make_env(seed=...) must be an integer >= 0 or None, got {type(seed).__name__} {seed!r}")
    if seed < 0:
        raise ValueError(f"make_env(seed=...) must be an integer >= 0 or None, got {seed}")
