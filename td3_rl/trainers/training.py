"""Assemble a TD3 run as a TorchRL ``Trainer`` and run it.

:func:`build_trainer` wires, from one :class:`~td3_rl.trainers.config.TD3Config`::

    make_env(task, seed) ─► Collector(actor + exploration noise; uniform random
                                      actions for init_random_steps)
        ─► batch_process: replay_buffer.extend          (every batch)
        ─► process_optim_batch: replay_buffer.sample    (every optimisation step)
        ─► optimization_stepper: DelayedUpdateHook      (critic; every d-th: actor, targets)
        ─► post_steps: evaluation / checkpoint schedule (every batch, cheap check)

and returns the ``torchrl.trainers.Trainer``, so you can register your own hooks
before calling ``trainer.train()``. The run's pieces are on ``trainer.td3``
(a :class:`TD3Run`). :func:`train` is ``build_trainer`` + ``trainer.train()`` +
a summary.

Example (a few hundred steps of Pendulum; a real run uses a recipe):
    >>> import tempfile
    >>> from td3_rl.trainers.config import TD3Config
    >>> cfg = TD3Config(task="Pendulum-v1", total_steps=200, init_random_steps=100,
    ...                 hidden_sizes=(32, 32), batch_size=32, eval_every=0,
    ...                 eval_episodes=1, progress=False, threads=1, run_dir=tempfile.mkdtemp())
    >>> summary = train(cfg)
    >>> summary["steps"], sorted(summary)
    (200, ['final_eval_mean', 'final_eval_std', 'run_dir', 'steps'])
"""

from __future__ import annotations

import csv
import importlib.util
import math
import random
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModule, TensorDictSequential
from torchrl.collectors import Collector
from torchrl.envs import EnvBase
from torchrl.objectives import ValueEstimators
from torchrl.record.loggers import Logger
from torchrl.trainers import Trainer

from td3_rl._fast.collector import TransitionCollector
from td3_rl._fast.denormal import set_flush_denormal
from td3_rl._fast.optim import make_optimizers
from td3_rl._fast.replay_reader import UniformBatchReader
from td3_rl.data.replay import make_replay_buffer
from td3_rl.envs.tasks import make_env, resolve_env_id
from td3_rl.modules.exploration import AdditiveGaussianExploration
from td3_rl.modules.networks import action_bounds, make_actor, make_critic
from td3_rl.objectives.target_update import TargetUpdater
from td3_rl.objectives.td3 import TD3Loss
from td3_rl.trainers import checkpoint as ckpt
from td3_rl.trainers.config import TD3Config
from td3_rl.trainers.evaluate import evaluate_policy
from td3_rl.trainers.hook import DelayedUpdateHook, NonFiniteLossError

__all__ = ["TD3Run", "build_trainer", "train", "ConfigMismatchError", "TrainingInterrupted", "EVAL_SEED_OFFSET"]

EVAL_SEED_OFFSET = 10_000
# Fields a resumed run may change; anything else must match the saved run.
# flush_denormal moves no weight (tests/test_optim.py); manual_grads gives autograd's
# gradients up to rounding (tests/test_manual_grad.py): a resume may switch either.
RESUMABLE_FIELDS = ("resume", "total_steps", "progress", "run_dir", "flush_denormal", "manual_grads")
EVAL_COLUMNS = ("step", "mean_return", "std_return")


class TrainingInterrupted(KeyboardInterrupt):
    """Training was interrupted (Ctrl-C) after writing a checkpoint of the current step."""


class ConfigMismatchError(ValueError):
    """``resume=True`` with a config that differs from the run folder's."""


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
    resume_step: int = -1
    exact_resume: bool = False
    last_eval: dict[str, Any] | None = None
    last_eval_step: int = -1
    last_checkpoint: str | None = None
    last_checkpoint_step: int = -1
    evaluations: list[dict[str, float]] = field(default_factory=list)


# --------------------------------------------------------------------------- hooks
class _Extend:
    """``batch_process``: write the collected transitions into the buffer (flat)."""

    def __init__(self, buffer: Any) -> None:
        self.buffer = buffer

    def __call__(self, batch: TensorDictBase) -> TensorDictBase:
        # Trajectory ids are collector bookkeeping, not part of a transition.
        self.buffer.extend(batch.exclude("collector").reshape(-1))
        return batch


class _Sample:
    """``process_optim_batch``: one training batch from the buffer, on the update device.

    Uniform in-memory buffers are read by :class:`~td3_rl._fast.replay_reader.UniformBatchReader`
    (the same batch as ``buffer.sample()``, cheaper); other buffers by ``sample()``.
    """

    def __init__(self, reader: UniformBatchReader, device: torch.device) -> None:
        self.reader = reader
        self.device = device

    def __call__(self, batch: TensorDictBase) -> TensorDictBase:
        sample = self.reader.sample()
        return sample if sample.device == self.device else sample.to(self.device, non_blocking=True)


class _TrainReturn:
    """``pre_steps_log``: mean return of the training episodes that ended in the batch."""

    def __call__(self, batch: TensorDictBase) -> dict[str, float] | None:
        done = batch.get(("next", "done"), None)
        ret = batch.get(("next", "episode_reward"), None)
        if done is None or ret is None or not bool(done.any()):
            return None
        return {"train_episode_return": float(ret[done].mean())}


class _Schedule:
    """``post_steps`` / ``post_steps_log``: evaluations and checkpoints by env step.

    After the last batch it runs the final evaluation (and video) and writes the
    final checkpoint, so ``trainer.train()`` alone completes a run.
    """

    def __init__(self, trainer: Trainer, run: TD3Run) -> None:
        self.trainer = trainer
        self.run = run
        self._new_eval = False  # an evaluation not yet logged
        self._flushing = False  # whether setup turned on flush-to-zero

    @staticmethod
    def _due(now: int, last: int, every: int) -> bool:
        return every > 0 and now // every > max(last, 0) // every

    def after_batch(self) -> None:
        cfg, run, now = self.run.config, self.run, int(self.trainer.collected_frames)
        final = now >= self.trainer.total_frames or getattr(self.trainer, "_stop_training", False)
        if (self._due(now, run.last_eval_step, cfg.eval_every) or final) and run.last_eval_step != now:
            self.evaluate(now)
        if final and cfg.video:
            env = make_env(cfg.task, seed=cfg.seed + EVAL_SEED_OFFSET, render=True)
            try:
                evaluate_policy(run.actor, env, 1, video_path=run.run_dir / "final.mp4")
            finally:
                env.close()
        if (
            self._due(now, run.last_checkpoint_step, cfg.checkpoint_every) or final
        ) and run.last_checkpoint_step != now:
            self.save(now)

    def evaluate(self, now: int) -> dict[str, Any]:
        run = self.run
        # Reseeded every time: every evaluation sees the same start states.
        result = evaluate_policy(
            run.actor, run.eval_env, run.config.eval_episodes, seed=run.config.seed + EVAL_SEED_OFFSET
        )
        run.last_eval, run.last_eval_step = result, now
        row = {"step": now, "mean_return": result["mean"], "std_return": result["std"]}
        run.evaluations.append(row)
        _append_eval_row(run.run_dir / "evaluations.csv", row)
        self._new_eval = True
        return result

    def log(self, batch: TensorDictBase) -> dict[str, Any] | None:
        """The evaluation just run, for the logger and the progress bar."""
        if not self._new_eval:
            return None
        self._new_eval = False
        return {"eval_return": self.run.last_eval["mean"], "log_pbar": True}

    def log_std(self, batch: TensorDictBase) -> dict[str, Any] | None:
        """Its std, logged but kept off the bar (registered before :meth:`log`)."""
        return {"eval_return_std": self.run.last_eval["std"]} if self._new_eval else None

    def save(self, now: int) -> Path:
        run = self.run
        payload = ckpt.make_payload(
            step=now,
            config=run.config,
            loss_module=run.loss,
            hook=run.hook,
            actor=run.actor,
            action_low=run.action_low,
            action_high=run.action_high,
            obs_dim=run.obs_dim,
            collector=run.collector,
            trainer=self.trainer,
            replay_buffer=run.replay_buffer if run.config.save_buffer else None,
            env=ckpt.env_state(run.env, getattr(run.collector, "_carrier", None)),
        )
        payload["evaluation"] = {"last_eval_step": run.last_eval_step, "last_eval": run.last_eval}
        path = ckpt.save_checkpoint(run.run_dir, payload, now)
        run.last_checkpoint, run.last_checkpoint_step = str(path), now
        return path

    def setup(self) -> None:
        run = self.run
        # Per-thread CPU state: set here, in the thread that trains (and its OpenMP team), undone in shutdown.
        self._flushing = run.config.flush_denormal and set_flush_denormal(True) > 0
        if run.resumed_from is not None:
            # Rows logged after the checkpoint belong to the lost part of the run;
            # the resumed run logs them again. Dropped only once training starts.
            _truncate_csv(run.run_dir / "evaluations.csv", run.resume_step, has_header=True)
            for scalar_file in (run.run_dir / "logs" / "scalars").glob("*.csv"):
                _truncate_csv(scalar_file, run.resume_step, has_header=False)
        pbar = getattr(self.trainer, "_pbar", None)
        if pbar is not None:  # the Trainer's tqdm counts env steps: say so
            pbar.unit = "step"

    def shutdown(self) -> None:
        if self._flushing:
            set_flush_denormal(False)  # PyTorch's default
            self._flushing = False
        pbar = getattr(self.trainer, "_pbar", None)
        if pbar is not None:  # the Trainer leaves its bar open
            pbar.close()


# --------------------------------------------------------------------------- helpers
def _append_eval_row(path: Path, row: dict[str, float]) -> None:
    new = not path.exists()
    with open(path, "a", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=EVAL_COLUMNS)
        if new:
            writer.writeheader()
        writer.writerow(row)


def _truncate_csv(path: Path, max_step: int, has_header: bool) -> None:
    """Drop rows logged after ``max_step`` (a resumed run logs them again)."""
    if not path.is_file():
        return
    lines = path.read_text().splitlines(keepends=True)
    head, body = (lines[:1], lines[1:]) if has_header else ([], lines)
    keep = []
    for line in body:
        try:
            if int(float(line.split(",", 1)[0])) <= max_step:
                keep.append(line)
        except ValueError:
            keep.append(line)
    path.write_text("".join(head + keep))


def _make_logger(cfg: TD3Config, run_dir: Path) -> Logger:
    from torchrl.record import loggers

    if cfg.logger == "csv":
        return loggers.CSVLogger(exp_name="logs", log_dir=str(run_dir))
    if cfg.logger == "tensorboard":
        return loggers.TensorboardLogger(exp_name="logs", log_dir=str(run_dir))
    return loggers.WandbLogger(exp_name=run_dir.name, save_dir=str(run_dir), project="td3_rl", config=cfg.to_dict())


def _check_logger_package(cfg: TD3Config) -> None:
    package = {"tensorboard": "tensorboard", "wandb": "wandb"}.get(cfg.logger)
    if package and importlib.util.find_spec(package) is None:
        raise ImportError(
            f"logger={cfg.logger!r} needs the {package!r} package, which is not installed: "
            f"pip install 'td3_rl[{package}]' (or use logger='csv')"
        )


def _config_diff(saved: TD3Config, given: TD3Config) -> list[str]:
    a, b = saved.to_dict(), given.to_dict()
    return [f"{k}: saved {a[k]!r}, given {b[k]!r}" for k in a if k not in RESUMABLE_FIELDS and a[k] != b.get(k)]


def _prepare_run_dir(cfg: TD3Config) -> tuple[Path, dict[str, Any] | None]:
    """Check the run folder against ``resume``; return it and the checkpoint to resume."""
    run_dir = cfg.resolved_run_dir
    config_file = run_dir / "config.json"
    if not cfg.resume:
        if config_file.exists() or ckpt.list_checkpoints(run_dir):
            raise FileExistsError(
                f"run folder {run_dir} already holds a run; pass resume=True to continue it "
                "or choose another run_dir (nothing was changed)"
            )
        return run_dir, None
    if not config_file.is_file():
        raise FileNotFoundError(f"cannot resume: {config_file} does not exist (no run in {run_dir})")
    diffs = _config_diff(TD3Config.load(config_file), cfg)
    if diffs:
        raise ConfigMismatchError(
            f"cannot resume {run_dir} with a different config (only {', '.join(RESUMABLE_FIELDS)} "
            "may change): " + "; ".join(diffs)
        )
    payload = ckpt.load_latest(run_dir)
    diffs = _config_diff(TD3Config.from_dict(payload["config"]), cfg)
    if diffs:
        raise ConfigMismatchError(f"checkpoint {payload['path']} was written by another config: " + "; ".join(diffs))
    return run_dir, payload


def _seed_everything(seed: int) -> None:
    torch.manual_seed(seed)
    np.random.seed(seed % 2**32)
    random.seed(seed)


def _restore(trainer: Trainer, run: TD3Run, payload: dict[str, Any]) -> None:
    """Load a checkpoint into freshly built pieces (RNG states last)."""
    try:
        run.loss.load_state_dict(payload["loss"])
        run.hook.load_state_dict(payload["hook"])
        if payload.get("collector") is not None:
            run.collector.load_state_dict(payload["collector"])
        counters = payload.get("trainer") or {}
        trainer.collected_frames = int(counters.get("collected_frames", payload["step"]))
        trainer._optim_count = int(counters.get("optim_count", run.hook.num_updates))
        if payload.get("replay_buffer") is not None:
            ckpt.load_buffer_state(run.replay_buffer, payload["replay_buffer"])
        elif int(payload["step"]) > 0:
            warnings.warn(
                f"{payload.get('path')} holds no replay buffer (it was written with save_buffer=False): "
                "training resumes from an empty buffer, so the first updates see only new transitions; "
                "pass save_buffer=True (--save-buffer) for an exact resume",
                stacklevel=3,
            )
    except (KeyError, RuntimeError, ValueError, TypeError) as err:
        raise ckpt.CheckpointError(f"checkpoint {payload.get('path')} does not fit this run: {err}") from err
    carrier = getattr(run.collector, "_carrier", None)
    run.exact_resume = ckpt.restore_env_state(run.env, payload.get("env"), carrier)
    if not run.exact_resume:
        run.collector.reset()  # a fresh episode, drawn from the restored env RNG
    evaluation = payload.get("evaluation") or {}
    run.last_eval_step = int(evaluation.get("last_eval_step", -1))
    run.last_eval = evaluation.get("last_eval")
    run.last_checkpoint, run.last_checkpoint_step = payload["path"], int(payload["step"])
    run.resumed_from, run.resume_step = payload["path"], int(payload["step"])
    ckpt.set_rng_state(payload["rng"])


def _make_collector(
    cfg: TD3Config, env: EnvBase, actor: TensorDictModule, policy: TensorDictModule, device: torch.device
):
    """The lean collector by default (gymnasium envs); TorchRL's Collector on request."""
    if cfg.collector == "lean":
        # Same behaviour as the Collector below, a fraction of its per-step cost
        # (benchmarks/bench_train.py): exact random phase, live actor weights.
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


# --------------------------------------------------------------------------- API
def build_trainer(config: TD3Config) -> Trainer:
    """Build the whole TD3 run as a ``torchrl.trainers.Trainer`` (nothing runs yet).

    The config is validated, the task resolved and the run folder checked before
    anything is created or written; with ``config.resume`` the run folder's
    latest checkpoint is loaded into the new pieces.

    Args:
        config: the run's settings.

    Returns:
        A Trainer; call ``trainer.train()``. Its pieces are on ``trainer.td3``.

    Raises:
        ValueError: an invalid config value or an unknown task.
        FileExistsError: a fresh run into a folder that holds a run.
        FileNotFoundError: ``resume`` without a run or checkpoint in the folder.
        ConfigMismatchError: ``resume`` with a config that differs from the run's.
        td3_rl.trainers.checkpoint.CheckpointError: a truncated or foreign checkpoint.
        ImportError: the logger's package is missing.
    """
    if not isinstance(config, TD3Config):
        raise TypeError(f"config must be a TD3Config, got {type(config).__name__}")
    cfg = config
    cfg.validate()
    resolve_env_id(cfg.task)  # unknown task: fail before touching the disk
    _check_logger_package(cfg)
    updates = round(cfg.frames_per_batch * cfg.updates_per_step)
    if updates < 1:
        raise ValueError(
            f"frames_per_batch * updates_per_step = {cfg.frames_per_batch * cfg.updates_per_step} "
            "rounds to 0 updates per batch; raise frames_per_batch or updates_per_step"
        )
    run_dir, payload = _prepare_run_dir(cfg)
    if cfg.threads > 0:
        torch.set_num_threads(cfg.threads)
    device = torch.device(cfg.device)
    _seed_everything(cfg.seed)

    env = make_env(cfg.task, seed=cfg.seed)
    eval_env = make_env(cfg.task, seed=cfg.seed + EVAL_SEED_OFFSET)
    spec = env.action_spec
    low, high = action_bounds(spec)
    obs_dim = int(env.observation_spec["observation"].shape[-1])

    actor = make_actor(spec, obs_dim, hidden_sizes=cfg.hidden_sizes).to(device)
    critic = make_critic(spec, obs_dim, hidden_sizes=cfg.hidden_sizes).to(device)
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

    policy = TensorDictSequential(actor, AdditiveGaussianExploration(spec, sigma=cfg.exploration_noise).to(device))
    replay_buffer = make_replay_buffer(cfg)
    collector = _make_collector(cfg, env, actor, policy, device)
    logger = _make_logger(cfg, run_dir)

    trainer = Trainer(
        collector=collector,
        total_frames=cfg.total_steps,
        frame_skip=1,
        optim_steps_per_batch=updates,
        loss_module=loss,
        optimizer=None,
        optimization_stepper=hook,  # the whole TD3 update; see DelayedUpdateHook
        replay_buffer=replay_buffer,  # the hook updates PER priorities through it
        logger=logger,
        progress_bar=cfg.progress,
        seed=None,  # seeded above, before the networks were initialised
        log_interval=0,  # log every batch (the losses are per-batch averages)
        save_trainer_file=None,  # our own checkpoints: td3_rl.trainers.checkpoint
    )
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
    )
    trainer.td3 = run
    schedule = _Schedule(trainer, run)
    trainer.register_op("batch_process", _Extend(replay_buffer))
    trainer.register_op("process_optim_batch", _Sample(run.batch_reader, device))
    trainer.register_op("pre_steps_log", _TrainReturn())
    trainer.register_op("post_steps", schedule.after_batch)
    trainer.register_op("post_steps_log", schedule.log_std)
    trainer.register_op("post_steps_log", schedule.log)
    trainer.register_op("setup", schedule.setup)
    trainer.register_op("shutdown", schedule.shutdown)

    if payload is not None:
        _restore(trainer, run, payload)
    run_dir.mkdir(parents=True, exist_ok=True)
    cfg.save(run_dir / "config.json")
    return trainer


def train(config: TD3Config) -> dict[str, Any]:
    """Train TD3 as ``config`` says; see :func:`build_trainer` for the errors raised.

    Returns:
        ``{"final_eval_mean", "final_eval_std", "run_dir", "steps"}``.

    Raises:
        NonFiniteLossError: a loss became NaN/inf; the run stopped, the checkpoints
            already written are kept (the message names the last good one).
        TrainingInterrupted: Ctrl-C (KeyboardInterrupt); a checkpoint of the current
            step was written first, so ``resume=True`` continues the run.
    """
    threads = torch.get_num_threads()  # config.threads is for this run only
    try:
        trainer = build_trainer(config)
        run: TD3Run = trainer.td3
        try:
            if trainer.collected_frames < trainer.total_frames:  # a resumed run may be done
                trainer.train()
        except NonFiniteLossError as err:
            last = run.last_checkpoint or "none (no checkpoint was written yet)"
            raise NonFiniteLossError(
                f"{err}. Training stopped at env step {trainer.collected_frames}; the last good checkpoint is {last}"
            ) from err
        except KeyboardInterrupt:
            now = int(trainer.collected_frames)
            path = _Schedule(trainer, run).save(now)
            raise TrainingInterrupted(
                f"interrupted at env step {now}; checkpoint {path} written; "
                f"continue with resume=True (td3-rl train --run-dir {run.run_dir} --resume)"
            ) from None
        finally:
            run.eval_env.close()
    finally:
        torch.set_num_threads(threads)
    ev = run.last_eval or {"mean": float("nan"), "std": float("nan")}
    return {
        "final_eval_mean": float(ev["mean"]),
        "final_eval_std": float(ev["std"]),
        "run_dir": str(run.run_dir),
        "steps": int(trainer.collected_frames),
    }
