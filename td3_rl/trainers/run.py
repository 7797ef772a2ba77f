"""What a built run holds (:class:`TD3Run`, on ``trainer.td3``) and the types its builders take."""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from tensordict.nn import TensorDictModule, TensorDictModuleBase
from torchrl.collectors import Collector
from torchrl.envs import EnvBase
from torchrl.record.loggers import Logger

from td3_rl._fast.collector import TransitionCollector
from td3_rl._fast.replay_reader import UniformBatchReader
from td3_rl._fast.threads import ThreadGovernor
from td3_rl.errors import TD3RLError
from td3_rl.objectives.target_update import TargetUpdater
from td3_rl.objectives.td3 import TD3Loss
from td3_rl.run_folder.lock import RunLock
from td3_rl.run_folder.signals import GracefulStop
from td3_rl.trainers import checkpoint as ckpt
from td3_rl.trainers.config import TD3Config
from td3_rl.trainers.hook import DelayedUpdateHook

__all__ = ["TD3Run", "RunSetupError", "EnvFactory", "NetworkBuilder", "EVAL_SEED_OFFSET"]

EnvFactory = Callable[[], EnvBase]  # builds one (unbatched) TorchRL env, as TorchRL's create_env_fn
NetworkBuilder = Callable[[EnvBase, TD3Config], TensorDictModuleBase]  # (one env for its specs, config) -> module

EVAL_SEED_OFFSET = 10_000


class RunSetupError(TD3RLError, ValueError):
    """Arguments of a run that clash (``overwrite`` with ``resume``, ...) or name what cannot change."""


@dataclass
class TD3Run:
    """Everything :func:`build_trainer` made, kept on ``trainer.td3``."""

    config: TD3Config
    run_dir: Path
    env: EnvBase
    eval_env: EnvBase
    actor: TensorDictModule
    policy: TensorDictModule
    loss: TD3Loss
    updater: TargetUpdater
    hook: DelayedUpdateHook
    replay_buffer: Any
    collector: Collector | TransitionCollector
    logger: Logger | None
    action_low: torch.Tensor
    action_high: torch.Tensor
    obs_dim: int
    batch_reader: UniformBatchReader  # the training batches: replay_buffer.sample() or its direct read
    resumed_from: str | None = None
    exact_resume: bool = False
    last_eval: dict[str, Any] | None = None
    last_eval_step: int = -1
    last_checkpoint: str | None = None
    last_checkpoint_step: int = -1
    evaluations: list[dict[str, float]] = field(default_factory=list)
    best_eval_mean: float = -math.inf  # the best evaluation so far: checkpoints/best.pt holds its state
    best_eval_step: int = -1
    lock: RunLock | None = None  # the run folder's lock, held while the run may write
    stop: GracefulStop | None = None  # set by train(): signals stop at a batch boundary
    interrupt_checkpoint: str | None = None  # written when a signal stopped the run
    thread_governor: ThreadGovernor | None = None  # chooses torch's threads when config.threads == 0
    check_health: bool = True  # the divergence check before evaluations and checkpoints (td3_rl.trainers.health)
    actor_builder: str = ckpt.DEFAULT_ACTOR_BUILDER  # what built the actor (checkpoints say it, for load_policy)
    env_builder: str = ckpt.DEFAULT_ENV_BUILDER  # what built the envs: a create_env_fn run cannot resume without it

    def close(self) -> None:
        """Close the evaluation env and release the run folder's lock (idempotent)."""
        self.eval_env.close()
        if self.lock is not None:
            self.lock.release()
