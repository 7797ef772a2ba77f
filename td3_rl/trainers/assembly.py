"""Building a run's pieces (envs, networks, loss, hook, buffer, collector, logger) and the
``torchrl.trainers.Trainer`` that holds them, once :mod:`~td3_rl.trainers.resume` has checked
and locked the run folder. The pieces are built in one fixed order, which fixes the
initial weights, and a resumed run's checkpoint is restored into them.
"""

from __future__ import annotations

import json
import math
import random
import sys
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tensordict.nn import TensorDictModule, TensorDictModuleBase, TensorDictSequential
from torchrl.collectors import Collector
from torchrl.envs import EnvBase, ParallelEnv, SerialEnv
from torchrl.objectives import ValueEstimators
from torchrl.trainers import Trainer

from td3_rl._fast.collector import TransitionCollector, lean_collector_fits
from td3_rl._fast.optim import make_optimizers
from td3_rl._fast.replay_reader import UniformBatchReader
from td3_rl._fast.threads import ThreadGovernor
from td3_rl.data.replay import make_replay_buffer
from td3_rl.envs.tasks import make_env
from td3_rl.modules.exploration import AdditiveGaussianExploration
from td3_rl.modules.networks import action_bounds, make_actor, make_critic
from td3_rl.objectives.target_update import TargetUpdater
from td3_rl.objectives.td3 import TD3Loss
from td3_rl.trainers import checkpoint as ckpt
from td3_rl.trainers.config import TD3Config
from td3_rl.trainers.hook import DelayedUpdateHook
from td3_rl.trainers.loggers import make_logger
from td3_rl.trainers.progress import ProgressLog, is_terminal
from td3_rl.trainers.resume import RunPlan, clean_run_dir, restore
from td3_rl.trainers.run import EVAL_SEED_OFFSET, EnvFactory, NetworkBuilder, RunSetupError, TD3Run
from td3_rl.trainers.schedule import ExtendBuffer, SampleBatch, Schedule, TrainReturn

__all__ = ["Builders", "build", "close_quietly", "save_config_if_changed", "make_collector", "make_envs"]


def seed_everything(seed: int) -> None:
    torch.manual_seed(seed)
    np.random.seed(seed % 2**32)
    random.seed(seed)


def make_collector(
    cfg: TD3Config, env: EnvBase, actor: TensorDictModule, policy: TensorDictModule, device: torch.device
):
    """The lean collector where it collects what TorchRL's would
    (:func:`~td3_rl._fast.collector.lean_collector_fits`), else TorchRL's Collector."""
    if cfg.collector == "lean" and lean_collector_fits(env):
        # The Collector's behaviour at a fraction of its per-step cost (benchmarks/bench_train.py).
        return TransitionCollector(
            env,
            actor,
            frames_per_batch=cfg.frames_per_batch,
            total_frames=-1,
            init_random_frames=cfg.init_random_steps,
            exploration_noise=cfg.exploration_noise,
            seed=cfg.seed,
        )
    # TorchRL counts the random phase in whole batches: round up.
    init_random = math.ceil(cfg.init_random_steps / cfg.frames_per_batch) * cfg.frames_per_batch
    return Collector(
        env,
        policy,
        frames_per_batch=cfg.frames_per_batch,
        total_frames=-1,  # the Trainer stops at total_steps
        init_random_frames=init_random or None,
        policy_device=device,
        env_device="cpu",
        storing_device="cpu",
    )


@dataclass(frozen=True)
class Builders:
    """What a caller may bring instead of td3_rl's own env and networks (``None``: ours)."""

    create_env_fn: EnvFactory | None = None
    actor_fn: NetworkBuilder | None = None
    critic_fn: NetworkBuilder | None = None


def close_quietly(env: EnvBase) -> None:
    try:
        env.close()
    except Exception:  # noqa: BLE001 - never started or already closed: nothing to release
        pass


def _one_env(env: Any, what: str) -> EnvBase:
    if not isinstance(env, EnvBase):
        raise TypeError(f"create_env_fn must return a TorchRL EnvBase, got {type(env).__name__} for {what}")
    if tuple(env.batch_size):
        close_quietly(env)
        raise RunSetupError(
            f"create_env_fn returned a batched env (batch_size {list(env.batch_size)}) for {what}: "
            "return one env and set num_envs to step several"
        )
    return env


def make_envs(cfg: TD3Config, create_env_fn: EnvFactory | None) -> tuple[EnvBase, EnvBase]:
    """The training env (``num_envs`` of them batched, seeded seed, seed + 1, ...) and the evaluation env."""
    if create_env_fn is None:
        task = cfg.task

        def create_env_fn() -> EnvBase:
            return make_env(task)

    if cfg.num_envs == 1:
        env = _one_env(create_env_fn(), "the training env")
    else:
        batched = SerialEnv if cfg.batched_env == "serial" else ParallelEnv
        env = batched(cfg.num_envs, create_env_fn)
    env.set_seed(cfg.seed)
    try:
        eval_env = _one_env(create_env_fn(), "the evaluation env")
    except BaseException:
        close_quietly(env)
        raise
    eval_env.set_seed(cfg.seed + EVAL_SEED_OFFSET)
    return env, eval_env


def _make_network(builder: NetworkBuilder, env: EnvBase, cfg: TD3Config, what: str) -> TensorDictModuleBase:
    module = builder(env, cfg)
    if not isinstance(module, TensorDictModuleBase):
        raise TypeError(f"{what} must return a TensorDictModule, got {type(module).__name__}")
    return module


def build(cfg: TD3Config, plan: RunPlan, builders: Builders = Builders()) -> Trainer:
    """The run of ``plan`` (checked and locked): clear what it says, seed, build the envs and the rest."""
    updates = round(cfg.frames_per_batch * cfg.updates_per_step)
    clean_run_dir(plan)
    if cfg.threads > 0:
        torch.set_num_threads(cfg.threads)
    device = torch.device(cfg.device)
    seed_everything(cfg.seed)

    env, eval_env = make_envs(cfg, builders.create_env_fn)
    try:
        return assemble(cfg, plan, updates, builders, env, eval_env, device)
    except BaseException:
        close_quietly(env)
        close_quietly(eval_env)
        raise


def assemble(
    cfg: TD3Config,
    plan: RunPlan,
    updates: int,
    builders: Builders,
    env: EnvBase,
    eval_env: EnvBase,
    device: torch.device,
) -> Trainer:
    """Build every piece on ``env`` and ``eval_env`` in a fixed order (which fixes the random
    numbers each draws), wire them into a Trainer, restore a resume."""
    run_dir, payload = plan.run_dir, plan.payload
    spec = eval_env.action_spec  # one env's: the training env may be batched
    low, high = action_bounds(spec)
    obs_dim, actor, critic = _make_networks(cfg, builders, eval_env, device)
    loss, updater, hook = _make_update(cfg, actor, critic, spec, device)
    policy = TensorDictSequential(actor, AdditiveGaussianExploration(spec, sigma=cfg.exploration_noise).to(device))
    replay_buffer = make_replay_buffer(cfg)
    collector = make_collector(cfg, env, actor, policy, device)
    logger = make_logger(cfg, run_dir)
    bar = cfg.progress and is_terminal(sys.stderr)  # a bar only where it can redraw itself
    trainer = _make_trainer(cfg, updates, collector, hook, replay_buffer, logger, bar)
    run = TD3Run(
        config=cfg,
        run_dir=run_dir,
        env=env,
        eval_env=eval_env,
        actor=actor,
        policy=policy,
        loss=loss,
        updater=updater,
        hook=hook,
        replay_buffer=replay_buffer,
        collector=collector,
        logger=logger,
        action_low=low,
        action_high=high,
        obs_dim=obs_dim,
        batch_reader=UniformBatchReader(replay_buffer),
        actor_builder=_builder_name(builders.actor_fn, ckpt.DEFAULT_ACTOR_BUILDER),
        env_builder=_builder_name(builders.create_env_fn, ckpt.DEFAULT_ENV_BUILDER),
        lock=plan.lock,
    )
    _register_hooks(trainer, run, device, bar)
    if payload is None:
        cfg.save(run_dir / "config.json")
    else:
        restore(trainer, run, payload, plan.changed)
        # config.json always says what the newest checkpoint holds: this resume's changes
        # reach it with the resume's first checkpoint (Schedule.save), not before.
        resumed = TD3Config.from_dict(payload["config"], source=payload["path"])
        save_config_if_changed(resumed, run_dir / "config.json")
    return trainer


def save_config_if_changed(cfg: TD3Config, path: Path) -> None:
    """Write ``cfg`` to ``path`` unless the file already holds exactly it."""
    try:
        same = TD3Config.load(path) == cfg and set(json.loads(path.read_text())) == set(cfg.to_dict())
    except (OSError, ValueError):  # missing, unreadable or damaged: rewrite it
        same = False
    if not same:
        cfg.save(path)


def _make_trainer(
    cfg: TD3Config, updates: int, collector: Any, hook: DelayedUpdateHook, replay_buffer: Any, logger: Any, bar: bool
) -> Trainer:
    """TorchRL's Trainer around the pieces: ``updates`` hook steps per collected batch."""
    return Trainer(
        collector=collector,
        total_frames=cfg.total_steps,
        frame_skip=1,
        optim_steps_per_batch=updates,
        loss_module=hook.loss_module,
        optimizer=None,
        optimization_stepper=hook,  # the whole TD3 update; see DelayedUpdateHook
        replay_buffer=replay_buffer,  # the hook updates PER priorities through it
        logger=logger,
        progress_bar=bar,
        seed=None,  # seeded before the networks were initialised
        log_interval=0,  # log every batch (the losses are per-batch averages)
        save_trainer_file=None,  # our own checkpoints: td3_rl.trainers.checkpoint
    )


def _make_networks(
    cfg: TD3Config, builders: Builders, eval_env: EnvBase, device: torch.device
) -> tuple[int, TensorDictModuleBase, TensorDictModuleBase]:
    """``(obs_dim, actor, critic)`` on ``device``: td3_rl's MLPs, or what the builders make."""
    spec = eval_env.action_spec
    observations = eval_env.observation_spec
    obs_dim = int(observations["observation"].shape[-1]) if "observation" in observations.keys() else 0
    if not obs_dim and (builders.actor_fn is None or builders.critic_fn is None):
        raise RunSetupError(
            f"td3_rl's networks read the flat 'observation' entry, which this env does not have "
            f"(observation keys: {list(observations.keys(True, True))}): pass actor_fn and critic_fn"
        )
    if builders.actor_fn is None:
        actor = make_actor(spec, obs_dim, hidden_sizes=cfg.hidden_sizes)
    else:
        actor = _make_network(builders.actor_fn, eval_env, cfg, "actor_fn")
    if builders.critic_fn is None:
        critic = make_critic(spec, obs_dim, hidden_sizes=cfg.hidden_sizes)
    else:
        critic = _make_network(builders.critic_fn, eval_env, cfg, "critic_fn")
    if not obs_dim:  # the size of the actor's one input, which a loaded policy takes
        keys = list(getattr(actor, "in_keys", ()))
        if len(keys) == 1 and keys[0] in observations.keys(True, True):
            obs_dim = int(observations[keys[0]].shape[-1])
    return obs_dim, actor.to(device), critic.to(device)


def _make_update(
    cfg: TD3Config, actor: TensorDictModuleBase, critic: TensorDictModuleBase, spec: Any, device: torch.device
) -> tuple[TD3Loss, TargetUpdater, DelayedUpdateHook]:
    """The loss, its target updater and the hook that runs the whole TD3 update."""
    loss = TD3Loss(
        actor,
        critic,
        action_spec=spec,
        matmul_dtype=getattr(torch, cfg.matmul_dtype),
        num_qvalue_nets=cfg.num_critics,
        policy_noise=cfg.policy_noise,
        noise_clip=cfg.noise_clip,
        loss_function="l2",
    ).to(device)
    loss.make_value_estimator(ValueEstimators.TD0, gamma=cfg.gamma)
    updater = TargetUpdater(loss, tau=cfg.tau)
    critic_opt, actor_opt = make_optimizers(loss, lr_critic=cfg.lr_critic, lr_actor=cfg.lr_actor)
    hook = DelayedUpdateHook(
        loss,
        critic_opt,
        actor_opt,
        updater,
        policy_delay=cfg.policy_delay,
        manual_grads=None if cfg.manual_grads else False,
    )  # None: where the loss supports them
    return loss, updater, hook


def _register_hooks(trainer: Trainer, run: TD3Run, device: torch.device, bar: bool) -> None:
    """Put the run on ``trainer.td3`` and register the buffer's and the schedule's hooks."""
    trainer.td3 = run
    schedule = Schedule(trainer, run)
    trainer.register_op("batch_process", ExtendBuffer(run.replay_buffer))
    trainer.register_op("process_optim_batch", SampleBatch(run.batch_reader, device))
    trainer.register_op("pre_steps_log", TrainReturn())
    if run.config.threads == 0 and (governor := ThreadGovernor.for_machine()) is not None:
        governor.register(trainer)  # before the schedule's hook, so evaluations are not timed
        run.thread_governor = governor
    trainer.register_op("post_steps", schedule.after_batch)
    if run.config.progress and not bar:
        trainer.register_op("post_steps", ProgressLog(trainer, run))
    trainer.register_op("post_steps_log", schedule.log_std)
    trainer.register_op("post_steps_log", schedule.log)
    trainer.register_op("setup", schedule.setup)
    trainer.register_op("shutdown", schedule.shutdown)


def _builder_name(fn: Callable[..., Any] | None, default: str) -> str:
    if fn is None:
        return default
    return f"{getattr(fn, '__module__', '?')}.{getattr(fn, '__qualname__', type(fn).__name__)}"
