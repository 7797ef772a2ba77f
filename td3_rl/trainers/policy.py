"""A trained policy in two lines: load a run's actor, act on numpy observations.

:func:`load_policy` rebuilds the actor of one checkpoint of a run folder (the
newest, the best by evaluation, or one you name) without creating an env, and
wraps it in a :class:`Policy`::

    policy = td3_rl.load_policy("runs/hopper/seed0")           # newest checkpoint
    policy = td3_rl.load_policy("runs/hopper/seed0", "best")   # best evaluation so far
    action = policy.predict(obs)                               # numpy in, numpy out

``policy.module`` is the actor as a TensorDict module (for TorchRL code: rollouts,
:func:`~td3_rl.trainers.evaluate.evaluate_policy`), ``policy.config`` the run's
:class:`~td3_rl.trainers.config.TD3Config`. A policy unpacks as ``(module, config)``,
what ``load_policy`` returned before it returned a :class:`Policy`.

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

from pathlib import Path
from typing import Any

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModule
from torchrl.envs.utils import ExplorationType, set_exploration_type

from td3_rl.trainers import checkpoint as ckpt
from td3_rl.trainers.config import TD3Config

__all__ = ["Policy", "load_policy", "resolve_checkpoint", "CHECKPOINT_CHOICES"]

CHECKPOINT_CHOICES = "latest, best, a step (300000) or a checkpoint file"


class Policy:
    """A trained TD3 actor with a numpy interface.

    Attributes:
        module: the actor, a TensorDict module (``observation -> action``) in eval mode.
        config: the run's config.
        path: the checkpoint file it was loaded from (``None`` if built by hand).
        step: env steps of training behind it.
        evaluation: the checkpoint's latest evaluation (``{"mean", "std", ...}``), if any.
        env_builder: what built the run's envs: ``"td3_rl.make_env"`` (``make_env(config.task)``)
            or the name of the run's ``create_env_fn``, whose env ``config.task`` does not describe.
        obs_dim, act_dim: observation and action sizes.
        action_low, action_high: the action bounds (float32 numpy arrays).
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
    ) -> None:
        self.module = module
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
    def device(self) -> torch.device:
        """Where the actor's parameters are (the CPU for a module without any)."""
        return next(self.module.parameters(), torch.empty(0)).device

    def predict(self, obs: Any) -> np.ndarray:
        """The deterministic action for one observation or a batch of them.

        Args:
            obs: ``[obs_dim]`` or ``[batch, obs_dim]`` numbers (numpy array, list, tensor).

        Returns:
            ``[act_dim]`` or ``[batch, act_dim]`` float32 numpy actions, within the bounds.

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
        (in_key,), (out_key,) = self.module.in_keys, self.module.out_keys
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
        """``module, config = policy``: the pair ``load_policy`` returned before."""
        return iter((self.module, self.config))

    def __repr__(self) -> str:
        source = f"{self.path}" if self.path is not None else "not from a file"
        return f"Policy({self.config.task}, step {self.step}, obs_dim {self.obs_dim}, act_dim {self.act_dim}, {source})"


def resolve_checkpoint(run: str | Path, which: str | int | Path = "latest") -> Path | None:
    """The checkpoint file that ``which`` names in run folder ``run``.

    Args:
        run: a run folder, or a checkpoint file itself.
        which: ``"latest"`` (the newest good checkpoint: ``None`` is returned, the
            loader picks it and falls back past a damaged one), ``"best"``
            (``checkpoints/best.pt``), a step (``300000``, ``"step_300000"``) or a
            checkpoint file.

    Raises:
        FileNotFoundError: no run folder, or no such checkpoint (the message says
            what there is).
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
    if text == "best":
        best = ckpt.checkpoint_dir(run) / ckpt.BEST
        if not best.is_file():
            raise FileNotFoundError(
                f"run folder {run} has no best checkpoint ({best} is written when an evaluation beats "
                "the best so far; runs trained before it existed have none): use latest or a step"
            )
        return best
    if Path(text).is_file():
        return Path(text)
    return ckpt.find_checkpoint(run, text)


def load_policy(
    run: str | Path,
    which: str | int | Path = "latest",
    *,
    device: str | torch.device = "cpu",
    actor: TensorDictModule | None = None,
) -> Policy:
    """The trained policy of a run folder (or of one checkpoint file).

    The actor is rebuilt from the config's ``hidden_sizes`` and the saved action
    bounds and observation size, so no env is created.

    Args:
        run: the run folder (``runs/hopper/seed0``) or a checkpoint file.
        which: ``"latest"`` (default), ``"best"``, a step or a checkpoint file
            (see :func:`resolve_checkpoint`).
        device: where the actor goes.
        actor: the module to load the weights into, for a run trained with its own
            ``actor_fn`` (build it the same way); ``None`` rebuilds td3_rl's actor.

    Raises:
        FileNotFoundError: no such run folder or checkpoint.
        td3_rl.trainers.checkpoint.CheckpointError: the checkpoint is damaged,
            foreign, or its actor does not fit its config.
    """
    path = resolve_checkpoint(run, which)
    payload = ckpt.load_latest(run) if path is None else ckpt.load_checkpoint(path)
    actor, config = ckpt.actor_from_payload(payload, actor)
    meta = payload["policy"]
    evaluation = (payload.get("evaluation") or {}).get("last_eval")
    return Policy(
        actor.to(device).eval(),
        config,
        obs_dim=int(meta["obs_dim"]),
        action_low=meta["action_low"],
        action_high=meta["action_high"],
        path=payload["path"],
        step=int(payload["step"]),
        evaluation=evaluation,
        env_builder=ckpt.env_builder_of(payload),
    )
