"""A trained policy in two lines: load a run's actor, act on numpy observations.

:func:`load_policy` rebuilds the actor of one checkpoint of a run folder (the newest,
``"best"`` by evaluation, or one you name) without creating an env. The actor acts on
observations after the env's transforms; for a ``create_env_fn`` run, pass one env of it
(``env=create_env_fn()``) to apply its observation transforms to raw observations
(:class:`ObservationTransform`; docs/trainer.md, "Your own env and networks").

Example:
    >>> import tempfile
    >>> from td3_rl.trainers.config import TD3Config
    >>> from td3_rl.trainers.training import train
    >>> run = tempfile.mkdtemp()
    >>> _ = train(TD3Config(task="Pendulum-v1", total_steps=150, init_random_steps=100, hidden_sizes=(8,),
    ...                     eval_every=0, eval_episodes=1, progress=False, run_dir=run))
    >>> policy = load_policy(run)
    >>> policy.step, policy.obs_dim, policy.act_dim
    (150, 3, 1)
    >>> policy.predict(np.zeros(3)).shape, policy.predict(np.zeros((5, 3))).dtype
    ((1,), dtype('float32'))
    >>> load_policy(run, "best").step  # the final evaluation is the only one, so the best
    150
    >>> actor, config = policy
    >>> config.task
    'Pendulum-v1'
"""

from __future__ import annotations

import os
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModule, TensorDictModuleBase
from torchrl.envs import Compose, DTypeCastTransform, EnvBase, ObservationNorm, TransformedEnv
from torchrl.envs.batched_envs import BatchedEnvBase
from torchrl.envs.utils import ExplorationType, set_exploration_type

from td3_rl.trainers import checkpoint as ckpt
from td3_rl.trainers.config import TD3Config

__all__ = ["Policy", "ObservationTransform", "action_key", "load_policy", "resolve_checkpoint", "actor_from_payload"]


def action_key(actor: TensorDictModuleBase) -> Any:
    """The key of the action among an actor's out_keys: ``"action"`` (td3_rl's builders, the
    ``actor_fn`` contract), else its last (a ``TensorDictSequential`` writes more than one)."""
    out_keys = list(actor.out_keys)
    return "action" if "action" in out_keys else out_keys[-1]


class ObservationTransform(torch.nn.Module):
    """An env's observation transforms as plain torch ops: raw observations in, the actor's input out.

    It carries ``ObservationNorm`` (its ``loc`` and ``scale`` as they are now, with TorchRL's
    float operations) and dtype casts; transforms that leave the actor's input key alone are
    skipped, any other transform of it is refused. ``descriptions`` names each carried one.

    Example:
        >>> from torchrl.envs import ObservationNorm
        >>> from td3_rl.envs.tasks import make_env
        >>> env = make_env("Pendulum-v1").append_transform(ObservationNorm(1.0, 0.5, in_keys=["observation"]))
        >>> transform = ObservationTransform.from_env(env)
        >>> transform.descriptions
        ['ObservationNorm(loc=1.0, scale=0.5, standard_normal=False)']
        >>> transform(torch.tensor([[2.0, 0.0, 4.0]])).tolist()  # obs * scale + loc
        [[2.0, 1.0, 3.0]]
    """

    def __init__(self, steps: list[tuple[str, Any]]) -> None:
        super().__init__()
        self.descriptions: list[str] = []
        self._affine: list[int] = []  # which steps are affine, by buffer index
        for kind, value in steps:
            if kind == "affine":
                *coefficients, text = value
                i = len(self._affine)
                for name, t in zip(("mul", "sub", "div", "add"), coefficients):
                    self.register_buffer(f"_{name}{i}", t.detach().to(torch.float32).clone())
                self._affine.append(i)
                self.descriptions.append(text)
            else:
                self.descriptions.append(str(value))

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        """The transformed observations (float32), ``[..., obs_dim]`` in, the same shape out."""
        x = obs.to(torch.float32)
        for i in self._affine:
            # (value * mul - sub) / div + add: ObservationNorm's own float operations, so the same numbers.
            x = (x * getattr(self, f"_mul{i}") - getattr(self, f"_sub{i}")) / getattr(self, f"_div{i}")
            x = x + getattr(self, f"_add{i}")
        return x

    @classmethod
    def from_env(cls, env: EnvBase, in_key: Any = "observation") -> ObservationTransform:
        """The observation transforms ``env`` (one env as ``create_env_fn`` builds it) applies to ``in_key``.

        Raises:
            TypeError: ``env`` is not a TorchRL env.
            ValueError: a batched env, an ``ObservationNorm`` without statistics yet, or a
                transform of ``in_key`` that cannot be carried (named in the message).
        """
        if not isinstance(env, EnvBase):
            raise TypeError(f"env must be a TorchRL env (what create_env_fn returns), got {type(env).__name__}")
        chain: list[Any] = []
        while isinstance(env, TransformedEnv):
            chain = _flatten(env.transform) + chain  # an outer env's transforms run after the inner ones
            env = env.base_env
        if isinstance(env, BatchedEnvBase):
            raise ValueError(
                f"env is a batched {type(env).__name__}, whose envs' transforms cannot be read: "
                "pass one env as create_env_fn() builds it"
            )
        steps: list[tuple[str, Any]] = []
        for t in chain:
            keys = [*(t.in_keys or []), *(t.out_keys or [])]
            if isinstance(t, DTypeCastTransform) and (not keys or in_key in keys):
                steps.append(("cast", type(t).__name__))
            elif in_key not in keys:
                continue  # leaves the actor's input alone
            elif isinstance(t, ObservationNorm) and _maps_in_place(t, in_key):
                steps.append(("affine", _affine_of(t)))
            else:
                raise ValueError(
                    f"the env's {type(t).__name__} transforms {in_key!r}, which the policy cannot carry (it "
                    "carries ObservationNorm and dtype casts): apply the env's transforms to observations "
                    "yourself and load the policy without env="
                )
        return cls(steps)


def _flatten(transform: Any) -> list[Any]:
    if isinstance(transform, Compose):
        return [t for inner in transform for t in _flatten(inner)]
    return [transform]


def _maps_in_place(t: ObservationNorm, key: Any) -> bool:
    """Whether ``t`` reads ``key`` and writes the result back under ``key`` (and only there)."""
    pairs = list(zip(t.in_keys, t.out_keys))
    return (key, key) in pairs and sum(out == key for _, out in pairs) == 1


def _affine_of(t: ObservationNorm) -> tuple[Any, ...]:
    """ObservationNorm's map as ``(value * mul - sub) / div + add`` coefficients, and its description."""
    if not t.initialized:
        raise ValueError("the env's ObservationNorm has no loc and scale yet: call its init_stats() first")
    loc, scale, normalize = t.loc.detach(), t.scale.detach(), t.standard_normal.detach()
    one, zero = torch.ones_like(scale), torch.zeros_like(loc)
    text = f"ObservationNorm(loc={loc.tolist()}, scale={scale.tolist()}, standard_normal={bool(normalize)})"
    return (
        torch.where(normalize, one, scale),
        torch.where(normalize, loc, zero),
        torch.where(normalize, scale, one),
        torch.where(normalize, zero, loc),
        text,
    )


class Policy:
    """A trained TD3 actor with a numpy interface; unpacks as ``(module, config)``.

    Attributes:
        module: the actor, a TensorDict module (``observation -> action``) in eval mode.
        config: the run's config.
        path, step, evaluation: the checkpoint file, its env steps and its latest evaluation.
        env_builder: ``"td3_rl.make_env"`` or the name of the run's ``create_env_fn``.
        obs_dim, act_dim, action_low, action_high: sizes and bounds (float32 numpy arrays).
        observation_transform: the env's observation transforms that :meth:`predict` and
            an exported program apply before the actor, or ``None``.
    """

    def __init__(
        self,
        module: TensorDictModule,
        config: TD3Config,
        *,
        obs_dim: int,
        action_low: torch.Tensor,
        action_high: torch.Tensor,
        path: str | Path | None = None,
        step: int = 0,
        evaluation: dict[str, Any] | None = None,
        env_builder: str = ckpt.DEFAULT_ENV_BUILDER,
        observation_transform: ObservationTransform | None = None,
    ) -> None:
        self.module = module
        self.observation_transform = observation_transform
        self.config = config
        self.obs_dim = int(obs_dim)
        self.action_low = np.asarray(torch.as_tensor(action_low).cpu(), dtype=np.float32)
        self.action_high = np.asarray(torch.as_tensor(action_high).cpu(), dtype=np.float32)
        self.act_dim = int(self.action_low.size)
        self.path = None if path is None else Path(path)
        self.step = int(step)
        self.evaluation = evaluation
        self.env_builder = env_builder

    @property
    def transforms_known(self) -> bool:
        """Whether :meth:`predict` takes the env's raw observations (a ``make_env`` run, or carried transforms)."""
        return self.observation_transform is not None or self.env_builder == ckpt.DEFAULT_ENV_BUILDER

    @property
    def input(self) -> str:
        """What :meth:`predict` (and an exported program) takes, in words.

        Example:
            >>> from torchrl.data import Bounded
            >>> from td3_rl.modules.networks import make_actor
            >>> spec = Bounded(-1.0, 1.0, shape=(1,))
            >>> Policy(make_actor(spec, 3, hidden_sizes=(8,)), TD3Config(task="Pendulum-v1"), obs_dim=3,
            ...        action_low=spec.space.low, action_high=spec.space.high).input
            "observations [batch, 3] of make_env('Pendulum-v1')"
        """
        shape = f"[batch, {self.obs_dim}]"
        if self.observation_transform is not None:
            carried = ", ".join(self.observation_transform.descriptions) or "none that change values"
            return f"raw observations {shape} of the env of {self.env_builder}, its transforms applied: {carried}"
        if self.env_builder == ckpt.DEFAULT_ENV_BUILDER:
            return f"observations {shape} of make_env({self.config.task!r})"
        return (
            f"observations {shape} after the transforms of the env of create_env_fn={self.env_builder}, which are "
            "not applied: load_policy(run, env=create_env_fn()) applies them to raw observations"
        )

    @property
    def device(self) -> torch.device:
        """Where the actor's parameters are (the CPU for a module without any)."""
        return next(self.module.parameters(), torch.empty(0)).device

    def predict(self, obs: Any) -> np.ndarray:
        """The deterministic action(s), float32 numpy within the bounds, for ``[obs_dim]`` or
        ``[batch, obs_dim]`` observations as :attr:`input` says.

        Raises:
            ValueError: ``obs`` has another shape.
        """
        if isinstance(obs, torch.Tensor):
            obs = obs.detach().cpu().numpy()
        x = np.asarray(obs, dtype=np.float32)
        if x.ndim not in (1, 2) or x.shape[-1] != self.obs_dim:
            raise ValueError(
                f"expected one observation of shape ({self.obs_dim},) or a batch of shape "
                f"(batch, {self.obs_dim}), got shape {x.shape}"
            )
        tensor = torch.from_numpy(x).to(self.device)
        if self.observation_transform is not None:
            tensor = self.observation_transform.to(self.device)(tensor)
        (in_key,), out_key = self.module.in_keys, action_key(self.module)
        td = TensorDict({in_key: tensor}, batch_size=tensor.shape[:-1], device=tensor.device)
        with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
            action = self.module(td).get(out_key)
        return action.cpu().numpy().astype(np.float32, copy=False)

    def __call__(self, tensordict: TensorDictBase) -> TensorDictBase:
        """The actor on a TensorDict (so a :class:`Policy` serves as a TorchRL policy)."""
        return self.module(tensordict)

    def to(self, device: str | torch.device) -> Policy:
        """Move the actor to ``device`` (in place); returns ``self``."""
        self.module.to(device)
        return self

    def __iter__(self):
        return iter((self.module, self.config))

    def __repr__(self) -> str:
        source = f"{self.path}" if self.path is not None else "not from a file"
        inputs = "" if self.transforms_known else ", takes transformed observations"
        return (
            f"Policy({self.config.task}, step {self.step}, obs_dim {self.obs_dim}, act_dim {self.act_dim}, "
            f"{source}{inputs})"
        )


def resolve_checkpoint(run: str | Path, which: str | int | Path = "latest") -> Path | None:
    """The checkpoint file that ``which`` names in run folder ``run`` (or ``run`` itself, a file).

    ``which`` is ``"latest"`` (``None`` is returned: the loader picks the newest good one),
    ``"best"`` or ``"best.pt"`` (``checkpoints/best.pt``), a step (``300000``, ``"step_300000"``) or a file.

    Raises:
        FileNotFoundError: no run folder, or no such checkpoint (the message says what there is).
    """
    run = Path(run)
    if run.is_file():
        if str(which) != "latest":
            raise FileNotFoundError(f"{run} is a checkpoint file; give a run folder to pick checkpoint {which!r}")
        return run
    if not run.is_dir():
        raise FileNotFoundError(f"run folder {run} does not exist")
    text = str(which).strip()
    if text == "latest":
        return None
    if text in ("best", ckpt.BEST):
        best = ckpt.checkpoint_dir(run) / ckpt.BEST
        if not best.is_file():
            raise FileNotFoundError(
                f"run folder {run} has no best checkpoint ({best} is written when an evaluation beats "
                "the best so far; runs trained before it existed have none): use latest or a step"
            )
        return best
    if Path(text).is_file():
        return Path(text)
    try:
        return ckpt.find_checkpoint(run, text)
    except FileNotFoundError as err:
        if (ckpt.checkpoint_dir(run) / ckpt.BEST).is_file():
            raise FileNotFoundError(str(err).removesuffix(")") + ", best)") from None
        raise


def actor_from_payload(payload: dict[str, Any], actor: TensorDictModule | None = None) -> tuple[TensorDictModule, Any]:
    """The actor (on the CPU, in eval mode) and the config of a loaded checkpoint.

    ``actor`` is a module to load the saved weights into, needed when the run built its
    actor with its own ``actor_fn``; otherwise the actor is rebuilt from the config.

    Raises:
        td3_rl.trainers.checkpoint.CheckpointError: the saved actor does not fit its config
            (or ``actor``), or the run's own actor builder is needed and no ``actor`` was given.
    """
    from torchrl.data import Bounded

    from td3_rl.modules.networks import make_actor

    meta = payload.get("policy") or {}
    builder = meta.get("actor_builder", ckpt.DEFAULT_ACTOR_BUILDER)
    if actor is None and builder != ckpt.DEFAULT_ACTOR_BUILDER:
        raise ckpt.CheckpointError(
            f"the actor of {payload.get('path')} was built by {builder} (actor_fn): build one the same way "
            "and pass it, load_policy(run, actor=actor_fn(env, config))"
        )
    try:
        config = TD3Config.from_dict(payload["config"])
        if actor is None:
            low, high = meta["action_low"], meta["action_high"]
            spec = Bounded(low=low, high=high, shape=low.shape)
            actor = make_actor(spec, int(meta["obs_dim"]), hidden_sizes=config.hidden_sizes)
        actor.load_state_dict(meta["state_dict"])
    except (KeyError, ValueError, RuntimeError, TypeError) as err:
        raise ckpt.CheckpointError(f"cannot rebuild the actor from {payload.get('path')}: {err}") from err
    return actor.eval(), config


def load_policy(
    run: str | Path,
    which: str | int | Path = "latest",
    *,
    device: str | torch.device = "cpu",
    actor: TensorDictModule | None = None,
    env: EnvBase | None = None,
) -> Policy:
    """The trained policy of a run folder (or of one checkpoint file), built without an env.

    Args:
        run: the run folder (``runs/hopper/seed0``) or a checkpoint file.
        which: ``"latest"``, ``"best"``, a step or a checkpoint file (:func:`resolve_checkpoint`).
        device: where the actor goes.
        actor: the module to load the weights into, for a run trained with its own ``actor_fn``.
        env: for a ``create_env_fn`` run, one env it builds: :meth:`Policy.predict` and the
            exported program then apply its observation transforms to raw observations.

    Raises:
        TypeError: ``run`` is not a path, or ``env`` not a TorchRL env.
        FileNotFoundError: no such run folder or checkpoint.
        ValueError: ``env``'s observation transforms cannot be carried, or its size is not the actor's.
        td3_rl.trainers.checkpoint.CheckpointError: a damaged or foreign checkpoint, or an actor
            that does not fit its config.
    """
    if not isinstance(run, (str, os.PathLike)):
        raise TypeError(
            f"load_policy(run=...) must be a run folder or checkpoint path, got {type(run).__name__} {run!r}"
        )
    path = resolve_checkpoint(run, which)
    payload = ckpt.load_latest(run) if path is None else ckpt.load_checkpoint(path)
    actor, config = actor_from_payload(payload, actor)
    meta = payload["policy"]
    policy = Policy(
        actor.to(device).eval(),
        config,
        obs_dim=meta["obs_dim"],
        action_low=meta["action_low"],
        action_high=meta["action_high"],
        path=payload["path"],
        step=int(payload["step"]),
        evaluation=(payload.get("evaluation") or {}).get("last_eval"),
        env_builder=ckpt.env_builder_of(payload),
        observation_transform=None if env is None else _transform_of(env, actor, int(meta["obs_dim"])),
    )
    if not policy.transforms_known:
        warnings.warn(f"{policy.path}: the policy takes {policy.input}", UserWarning, stacklevel=2)
    return policy


def _transform_of(env: EnvBase, actor: TensorDictModule, obs_dim: int) -> ObservationTransform:
    """``env``'s observation transforms of the actor's input, checked against the actor's size."""
    (in_key,) = actor.in_keys
    transform = ObservationTransform.from_env(env, in_key)
    size = env.observation_spec[in_key].shape[-1]
    if size != obs_dim:
        raise ValueError(f"env's {in_key!r} has {size} entries, the actor takes {obs_dim}: not the run's env")
    return transform
