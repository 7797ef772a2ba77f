"""A lean single-env collector of flat transitions for off-policy training.

TorchRL's ``Collector`` pays for generality at every env step (a TensorDict per step,
transforms, ``step_mdp``). :class:`TransitionCollector` steps the gymnasium env under
a ``GymEnv``/``GymWrapper`` directly, runs the actor on a plain tensor and yields one
TensorDict per batch in the layout of TorchRL's collector. It offers what
``torchrl.trainers.Trainer`` uses of a collector, so it can replace one there.

Example:
    >>> import torch
    >>> from torchrl.envs import GymEnv
    >>> from td3_rl import make_actor
    >>> env = GymEnv("Pendulum-v1")
    >>> actor = make_actor(env.action_spec, env.observation_spec, hidden_sizes=(16,))
    >>> col = TransitionCollector(env, actor, frames_per_batch=100, total_frames=300,
    ...                           init_random_frames=100, exploration_noise=0.1, seed=0)
    >>> batches = list(col)
    >>> len(batches), batches[0]["next", "reward"].shape, col.frames
    (3, torch.Size([100, 1]), 300)
"""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

import numpy as np
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torchrl.envs import DoubleToFloat, EnvBase, GymWrapper, InitTracker, RewardSum, StepCounter
from torchrl.envs.utils import ExplorationType, exploration_type

from td3_rl.envs.unwrap import raw_gym_env, unwrap_transforms
from td3_rl.modules.networks import action_bounds

__all__ = ["TransitionCollector", "collector_carrier", "gym_env_of", "lean_collector_fits", "unwrap_transforms"]

# The transforms whose outputs the collector computes itself (make_env's standard set).
_REPRODUCED = (StepCounter, RewardSum, InitTracker, DoubleToFloat)


def lean_collector_fits(env: EnvBase) -> bool:
    """Whether :class:`TransitionCollector` collects from ``env`` what TorchRL's ``Collector`` would.

    True for one gymnasium-backed env without pixels or a frame skip of the wrapper's, with a
    single ``"observation"``, bare or under :func:`td3_rl.make_env`'s transforms only.

    Example:
        >>> from torchrl.envs import ObservationNorm, TransformedEnv
        >>> from td3_rl import make_env
        >>> env = make_env("Pendulum-v1")
        >>> lean_collector_fits(env), lean_collector_fits(TransformedEnv(env, ObservationNorm(0.0, 2.0, in_keys=["observation"])))
        (True, False)
    """
    base, transforms = unwrap_transforms(env)
    if not isinstance(base, GymWrapper) or base.from_pixels or tuple(env.batch_size):
        return False
    if getattr(base, "wrapper_frame_skip", 1) != 1:  # TorchRL repeats each action; the raw env would not
        return False
    if list(base.observation_spec.keys()) != ["observation"]:
        return False
    for t in transforms:
        if not isinstance(t, _REPRODUCED):
            return False
        if isinstance(t, StepCounter) and t.max_steps is not None:
            return False
        if isinstance(t, RewardSum) and (list(t.in_keys) != ["reward"] or list(t.out_keys) != ["episode_reward"]):
            return False
    return True


def gym_env_of(env: EnvBase) -> Any:
    """The gymnasium env underneath a TorchRL GymEnv/GymWrapper (or TransformedEnvs of one)."""
    gym_env = raw_gym_env(env)
    if gym_env is None or not hasattr(gym_env, "step"):
        base, _ = unwrap_transforms(env)
        raise TypeError(f"TransitionCollector needs a gymnasium-backed TorchRL env, got {type(base).__name__}")
    return gym_env


class TransitionCollector:
    """Collects ``frames_per_batch`` transitions per iteration from one env.

    Args:
        env: a gymnasium-backed TorchRL env (e.g. :func:`td3_rl.make_env`); its transforms are not run.
        actor: deterministic actor ``observation -> action``, its parameters read live.
        total_frames: stop after this many transitions (``-1``: never).
        init_random_frames: the first transitions use uniform random actions.
        exploration_noise: Gaussian noise std in half-ranges (off under a deterministic exploration type).
        seed: seeds the env's first reset (the action noise uses torch's RNG).
    """

    def __init__(
        self,
        env: EnvBase,
        actor: TensorDictModule,
        *,
        frames_per_batch: int,
        total_frames: int,
        init_random_frames: int = 0,
        exploration_noise: float = 0.1,
        seed: int | None = None,
    ) -> None:
        if frames_per_batch < 1:
            raise ValueError(f"frames_per_batch must be >= 1, got {frames_per_batch}")
        if exploration_noise < 0:
            raise ValueError(f"exploration_noise must be >= 0, got {exploration_noise}")
        self.env = env
        self.gym_env = gym_env_of(env)
        self.actor = actor
        self.frames_per_batch = int(frames_per_batch)
        self.total_frames = int(total_frames)
        self.init_random_frames = int(init_random_frames)
        self.exploration_noise = float(exploration_noise)
        self.frames = 0
        self.episodes = 0
        self._seed = seed
        # The actor may live on an accelerator; the env speaks numpy on the CPU.
        self._device = next((p.device for p in actor.parameters()), torch.device("cpu"))
        low, high = (b.to(self._device) for b in action_bounds(env.action_spec))
        self._low, self._high = low, high
        self._noise_std = (high - low) / 2 * self.exploration_noise
        self._obs: np.ndarray | None = None
        self._ep_return = 0.0
        self._ep_len = 0
        obs_dim = int(env.observation_spec["observation"].shape[-1])
        self._obs_dim, self._act_dim = obs_dim, low.numel()
        fast = (
            isinstance(actor, TensorDictModule)
            and list(actor.in_keys) == ["observation"]
            and list(actor.out_keys) == ["action"]
        )
        self._actor_fn = actor.module if fast else None
        self.last_episode_returns: list[float] = []

    # ------------------------------------------------------------------ API
    def set_seed(self, seed: int, static_seed: bool = False) -> int:
        """Seed the next reset of the env; returns the seed (TorchRL's contract)."""
        self._seed = int(seed)
        self._obs = None  # next batch starts with a seeded reset
        return self._seed

    @property
    def carrier(self) -> TensorDict | None:
        """None: the pending episode lives in the gym env and in :meth:`state_dict`."""
        return None

    def update_policy_weights_(self, *args: Any, **kwargs: Any) -> None:
        """No-op: the actor's parameters are shared, not copied."""

    def shutdown(self) -> None:
        """Close the env."""
        try:
            self.env.close()
        except Exception:  # noqa: BLE001 - closing twice is harmless
            pass

    def state_dict(self) -> dict[str, Any]:
        """Counters and the pending episode (observation, return, length), not the env's own state."""
        return {
            "frames": self.frames,
            "episodes": self.episodes,
            "obs": None if self._obs is None else torch.from_numpy(self._obs.copy()),
            "ep_return": self._ep_return,
            "ep_len": self._ep_len,
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore :meth:`state_dict` output (the env is not re-seeded afterwards)."""
        self.frames = int(state["frames"])
        self.episodes = int(state.get("episodes", 0))
        obs = state.get("obs")
        self._obs = None if obs is None else np.asarray(obs, dtype=np.float32).copy()
        self._ep_return = float(state.get("ep_return", 0.0))
        self._ep_len = int(state.get("ep_len", 0))
        self._seed = None

    def reset(self) -> None:
        """Drop the pending episode: the next step starts with an env reset."""
        self._obs = None

    def __iter__(self) -> Iterator[TensorDict]:
        while self.total_frames < 0 or self.frames < self.total_frames:
            n = self.frames_per_batch
            if self.total_frames >= 0:
                n = min(n, self.total_frames - self.frames)
            yield self.collect(n)

    # ------------------------------------------------------------- stepping
    def _reset(self) -> None:
        obs, _ = self.gym_env.reset(seed=self._seed) if self._seed is not None else self.gym_env.reset()
        self._seed = None  # seed only the first reset: later episodes continue the env's RNG
        self._obs = np.asarray(obs, dtype=np.float32)
        self._ep_return, self._ep_len = 0.0, 0

    def _policy(self, obs: np.ndarray) -> np.ndarray:
        x = torch.from_numpy(obs).to(self._device)
        with torch.no_grad():
            if self._actor_fn is not None:
                a = self._actor_fn(x)
            else:
                a = self.actor(TensorDict({"observation": x}, [])).get("action")
            mode = exploration_type()
            if self.exploration_noise > 0 and (mode is None or mode == ExplorationType.RANDOM):
                a = torch.clamp(torch.addcmul(a, torch.randn_like(a), self._noise_std), self._low, self._high)
        return a.cpu().numpy()

    def _random_action(self) -> np.ndarray:
        low, high = self._low.cpu(), self._high.cpu()
        return (low + (high - low) * torch.rand(self._act_dim)).numpy()

    def collect(self, n: int) -> TensorDict:
        """Step the env ``n`` times and return the transitions as a ``[n]`` TensorDict."""
        obs = np.empty((n, self._obs_dim), np.float32)
        nxt = np.empty((n, self._obs_dim), np.float32)
        act = np.empty((n, self._act_dim), np.float32)
        rew = np.empty((n, 1), np.float32)
        term = np.zeros((n, 1), bool)
        trunc = np.zeros((n, 1), bool)
        ep_ret = np.empty((n, 1), np.float32)
        steps = np.empty((n, 1), np.int64)
        for i in range(n):
            if self._obs is None:
                self._reset()
            a = self._random_action() if self.frames < self.init_random_frames else self._policy(self._obs)
            o2, r, terminated, truncated, _ = self.gym_env.step(a)
            self._ep_return += float(r)
            self._ep_len += 1
            obs[i], act[i], rew[i, 0] = self._obs, a, r
            nxt[i] = o2
            term[i, 0], trunc[i, 0] = terminated, truncated
            ep_ret[i, 0], steps[i, 0] = self._ep_return, self._ep_len
            self.frames += 1
            if terminated or truncated:
                self.episodes += 1
                self.last_episode_returns.append(self._ep_return)
                self._obs = None
            else:
                self._obs = np.asarray(o2, dtype=np.float32)
        t = torch.from_numpy
        done = term | trunc
        return TensorDict(
            {
                "observation": t(obs),
                "action": t(act),
                "next": {
                    "observation": t(nxt),
                    "reward": t(rew),
                    "terminated": t(term),
                    "truncated": t(trunc),
                    "done": t(done),
                    "episode_reward": t(ep_ret),
                    "step_count": t(steps),
                },
            },
            batch_size=[n],
        )


def collector_carrier(collector: Any) -> TensorDict | None:
    """The pending step a collector carries into its next batch (TorchRL's private ``_carrier``), or None."""
    if isinstance(collector, TransitionCollector):
        return collector.carrier
    return getattr(collector, "_carrier", None)
