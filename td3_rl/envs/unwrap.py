"""What lies under TorchRL's env wrappers: the transforms of ``TransformedEnv``\\ s and the
gymnasium env under a ``GymWrapper`` (its private ``_env``, read here only).

Example:
    >>> from td3_rl.envs.tasks import make_env
    >>> env = make_env("Pendulum-v1")
    >>> base, transforms = unwrap_transforms(env)
    >>> type(base).__name__, raw_gym_env(env).spec.id, raw_gym_env(base) is raw_gym_env(env)
    ('GymWrapper', 'Pendulum-v1', True)
"""

from __future__ import annotations

from typing import Any

from torchrl.envs import EnvBase, GymWrapper, TransformedEnv

__all__ = ["raw_gym_env", "unwrap_transforms"]


def unwrap_transforms(env: EnvBase) -> tuple[EnvBase, list[Any]]:
    """The env under every ``TransformedEnv`` around ``env``, and their transforms, outermost first."""
    transforms: list[Any] = []
    while isinstance(env, TransformedEnv):
        transforms += list(env.transform)
        env = env.base_env
    return env, transforms


def raw_gym_env(env: EnvBase) -> Any | None:
    """The gymnasium env under a TorchRL ``GymWrapper``/``GymEnv``, however many
    ``TransformedEnv``\\ s wrap it; ``None`` for any other env."""
    base, _ = unwrap_transforms(env)
    return getattr(base, "_env", None) if isinstance(base, GymWrapper) else None
