"""A training env's state in a checkpoint: what continues it where it stopped.

:func:`env_state` reads a gymnasium env under TorchRL's ``GymWrapper`` into plain
values that ``torch.load(weights_only=True)`` reads back; :func:`restore_env_state`
puts them back. Envs whose whole state is plain Python and numpy attributes
(gymnasium's classic control and toy text) continue exactly, mid-episode; any other
env resumes on a fresh episode with only its reset RNG carried over.

Example:
    >>> from td3_rl.envs.tasks import make_env
    >>> env = make_env("Pendulum-v1", seed=0)
    >>> state = env_state(env)
    >>> state["exact"], restore_env_state(make_env("Pendulum-v1", seed=1), state)
    (True, True)
"""

from __future__ import annotations

import warnings
from typing import Any

import numpy as np
import torch
from tensordict import TensorDict
from torchrl.envs import EnvBase

from td3_rl.envs.unwrap import raw_gym_env

__all__ = ["env_state", "restore_env_state"]

# Envs whose whole state is plain Python/numpy attributes (no physics engine).
_PLAIN_STATE_MODULES = ("gymnasium.envs.classic_control.", "gymnasium.envs.toy_text.")


def _layers(gym_env: Any) -> list[Any]:
    layers = [gym_env]
    while hasattr(layers[-1], "env") and layers[-1] is not getattr(layers[-1], "unwrapped", None):
        layers.append(layers[-1].env)
    return layers


def _plain(value: Any) -> Any:
    """A weights_only-loadable copy of a plain attribute, or ``...`` when not plain."""
    if value is None or isinstance(value, (bool, int, float, str)):
        return value
    if isinstance(value, np.ndarray) and value.dtype.kind in "biuf":
        return {"__ndarray__": torch.from_numpy(value.copy())}
    if isinstance(value, np.random.Generator):
        return {"__np_generator__": value.bit_generator.state}
    return ...


def _unplain(value: Any, current: Any) -> Any:
    if isinstance(value, dict) and "__ndarray__" in value:
        return value["__ndarray__"].numpy().copy()
    if isinstance(value, dict) and "__np_generator__" in value:
        current.bit_generator.state = value["__np_generator__"]
        return current
    return value


def env_state(env: EnvBase, carrier: TensorDict | None = None) -> dict[str, Any] | None:
    """What is needed to continue ``env`` where it is (with ``carrier``, the collector's pending
    input, for an exact state), or ``None`` for a non-gymnasium env."""
    gym_env = raw_gym_env(env)
    if gym_env is None:
        return None
    unwrapped = gym_env.unwrapped
    if type(unwrapped).__module__.startswith(_PLAIN_STATE_MODULES):
        layers = []
        for layer in _layers(gym_env):
            attrs = {k: _plain(v) for k, v in vars(layer).items() if k != "env"}
            layers.append({"class": type(layer).__name__, "attrs": {k: v for k, v in attrs.items() if v is not ...}})
        return {"exact": True, "layers": layers, "carrier": None if carrier is None else carrier.to_dict()}
    rng = getattr(unwrapped, "np_random", None)
    return {"exact": False, "np_random": None if rng is None else rng.bit_generator.state}


def restore_env_state(env: EnvBase, state: dict[str, Any] | None, carrier: TensorDict | None = None) -> bool:
    """Put ``env`` (and the collector's ``carrier``) back into :func:`env_state`'s state.

    Returns ``True`` when the env continues exactly; ``False`` when only its RNG was
    restored and the caller must start a fresh episode.
    """
    gym_env = raw_gym_env(env)
    if state is None or gym_env is None:
        return False
    if not state.get("exact"):
        saved = state.get("np_random")
        rng = getattr(gym_env.unwrapped, "np_random", None)
        if saved is not None and rng is not None:
            rng.bit_generator.state = saved
        return False
    layers = _layers(gym_env)
    if [type(layer).__name__ for layer in layers] != [s["class"] for s in state["layers"]]:
        warnings.warn("the env's wrappers differ from the checkpoint's; starting a fresh episode", stacklevel=2)
        return False
    for layer, saved in zip(layers, state["layers"]):
        for key, value in saved["attrs"].items():
            setattr(layer, key, _unplain(value, getattr(layer, key, None)))
    if carrier is not None and state.get("carrier") is not None:
        saved_carrier = TensorDict.from_dict(state["carrier"], batch_size=carrier.batch_size)
        carrier.update(saved_carrier.to(carrier.device) if carrier.device is not None else saved_carrier)
    return True
