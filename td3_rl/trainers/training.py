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

What a run guarantees (docs/reliability.md):

* **One writer.** ``build_trainer`` locks the run folder
  (:mod:`~td3_rl.run_folder.lock`) until training ends (``train`` returns,
  ``trainer.train()`` shuts down, or ``trainer.td3.close()``).
* **Stops at a batch boundary.** Under :func:`train`, SIGINT/SIGTERM let the batch
  in flight finish, write ``checkpoints/interrupt_step_<N>.pt`` and raise
  :class:`TrainingInterrupted`; a resume from it is bit-identical to a run that
  was never stopped. A second signal aborts at once, keeping the last checkpoint.
* **Nothing spoiled is saved.** Before every evaluation and checkpoint (and every
  :data:`HEALTH_EVERY` batches between them), parameters and optimizer states are
  checked (:mod:`~td3_rl.trainers.health`); a diverged run stops with
  :class:`~td3_rl.trainers.health.DivergenceError` naming the last good checkpoint,
  from which ``resume=True, checkpoint=..., allow_changes=("lr_critic",)``
  continues with a changed setting.
* **Never bricked.** A folder whose run wrote no checkpoint starts afresh;
  ``overwrite=True`` replaces a saved run.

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
import io
import math
import random
import sys
import warnings
from collections.abc import Callable, Collection
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModule, TensorDictModuleBase, TensorDictSequential
from torchrl.collectors import Collector
from torchrl.envs import EnvBase, ParallelEnv, SerialEnv
from torchrl.objectives import ValueEstimators
from torchrl.record.loggers import Logger
from torchrl.trainers import Trainer

from td3_rl._fast.collector import TransitionCollector, lean_collector_fits
from td3_rl._fast.denormal import set_flush_denormal
from td3_rl._fast.optim import make_optimizers
from td3_rl._fast.replay_reader import UniformBatchReader
from td3_rl.data.replay import make_replay_buffer
from td3_rl.envs.tasks import make_env, resolve_env_id
from td3_rl.errors import TD3RLError
from td3_rl.modules.exploration import AdditiveGaussianExploration
from td3_rl.modules.networks import action_bounds, make_actor, make_critic
from td3_rl.objectives.target_update import TargetUpdater
from td3_rl.objectives.td3 import TD3Loss
from td3_rl.run_folder.atomic import atomic_write, remove_temp_files
from td3_rl.run_folder.lock import RunLock
from td3_rl.run_folder.signals import GracefulStop, exit_code
from td3_rl.run_folder.state import check_writable_folder, clear_outputs, folder_state
from td3_rl.trainers import checkpoint as ckpt
from td3_rl.trainers.config import TD3Config
from td3_rl.trainers.evaluate import evaluate_policy
from td3_rl.trainers.health import DivergenceError, find_divergence
from td3_rl.trainers.hook import DelayedUpdateHook, NonFiniteLossError
from td3_rl.trainers.progress import ProgressLog, is_terminal

__all__ = [
    "TD3Run",
    "build_trainer",
    "train",
    "ConfigMismatchError",
    "RunSetupError",
    "TrainingInterrupted",
    "DivergenceError",
    "EVAL_SEED_OFFSET",
    "RUNTIME_FIELDS",
    "OVERRIDABLE_FIELDS",
    "EnvFactory",
    "NetworkBuilder",
]

EnvFactory = Callable[[], EnvBase]  # builds one (unbatched) TorchRL env, as TorchRL's create_env_fn
NetworkBuilder = Callable[[EnvBase, TD3Config], TensorDictModuleBase]  # (one env for its specs, config) -> module

EVAL_SEED_OFFSET = 10_000
# Fields a resumed run may change freely: they move no number of the training itself.
# flush_denormal moves no weight (tests/test_optim.py); manual_grads gives autograd's
# gradients up to rounding (tests/test_manual_grad.py); evaluations are reseeded and
# draw from no RNG of the training.
RUNTIME_FIELDS = (
    "resume",
    "total_steps",
    "progress",
    "run_dir",
    "flush_denormal",
    "manual_grads",
    "threads",
    "device",
    "eval_every",
    "eval_episodes",
    "logger",
    "checkpoint_every",
    "save_buffer",
    "video",
)
RESUMABLE_FIELDS = RUNTIME_FIELDS  # the older name
# Algorithm settings a resume may change only when asked to (allow_changes / --override):
# the run continues from the checkpoint with the new value.
OVERRIDABLE_FIELDS = (
    "lr_actor",
    "lr_critic",
    "tau",
    "gamma",
    "policy_noise",
    "noise_clip",
    "exploration_noise",
    "policy_delay",
    "batch_size",
    "updates_per_step",
    "frames_per_batch",
    "init_random_steps",
    "priority_beta",
    "matmul_dtype",
)
EVAL_COLUMNS = ("step", "mean_return", "std_return")
HEALTH_EVERY = 20  # batches between divergence checks when no evaluation or checkpoint is due


class TrainingInterrupted(KeyboardInterrupt):
    """Training stopped on a signal (or Ctrl-C); the message says what was kept.

    Attributes:
        exit_code: the process exit status that reports it (130 for SIGINT, 143 for SIGTERM).
        checkpoint: the checkpoint to resume from (``None`` when none was written).
    """

    def __init__(self, message: str, *, signum: int | None = None, checkpoint: str | None = None) -> None:
        super().__init__(message)
        self.exit_code = exit_code(signum)
        self.checkpoint = checkpoint


class ConfigMismatchError(TD3RLError, ValueError):
    """``resume=True`` with a config that differs from the run folder's."""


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
    resume_step: int = -1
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
    check_health: bool = True  # the divergence check before evaluations and checkpoints (td3_rl.trainers.health)
    actor_builder: str = ckpt.DEFAULT_ACTOR_BUILDER  # what built the actor (checkpoints say it, for load_policy)
    env_builder: str = ckpt.DEFAULT_ENV_BUILDER  # what built the envs: a create_env_fn run cannot resume without it

    def close(self) -> None:
        """Close the evaluation env and release the run folder's lock (idempotent)."""
        self.eval_env.close()
        if self.lock is not None:
            self.lock.release()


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
    final checkpoint, so ``trainer.train()`` alone completes a run. An evaluation
    that beats the best so far also writes ``checkpoints/best.pt`` (no replay buffer;
    never rotated), which ``load_policy(run, "best")`` loads.
    """

    def __init__(self, trainer: Trainer, run: TD3Run) -> None:
        self.trainer = trainer
        self.run = run
        self._new_eval = False  # an evaluation not yet logged
        self._batches = 0  # batches seen (the divergence check's cadence)
        self._flushing = False  # whether setup turned on flush-to-zero

    @staticmethod
    def _due(now: int, last: int, every: int) -> bool:
        return every > 0 and now // every > max(last, 0) // every

    def _check_health(self, now: int) -> None:
        run = self.run
        if run.check_health:
            problem = find_divergence(run.loss, [run.hook.critic_optimizer, run.hook.actor_optimizer])
            if problem is not None:
                raise DivergenceError(f"training diverged by env step {now}: {problem}")

    def after_batch(self) -> None:
        cfg, run, now = self.run.config, self.run, int(self.trainer.collected_frames)
        final = now >= self.trainer.total_frames or getattr(self.trainer, "_stop_training", False)
        eval_due = (self._due(now, run.last_eval_step, cfg.eval_every) or final) and run.last_eval_step != now
        save_due = (self._due(now, run.last_checkpoint_step, cfg.checkpoint_every) or final) and (
            run.last_checkpoint_step != now
        )
        self._batches += 1
        # Before this batch's numbers reach an evaluation or a checkpoint; between those,
        # every HEALTH_EVERY batches, so a diverged run stops soon without a check per batch.
        checked = eval_due or save_due or self._batches % HEALTH_EVERY == 0
        if checked:
            self._check_health(now)
        if eval_due:
            self.evaluate(now)
        if final and cfg.video:
            env = make_env(cfg.task, seed=cfg.seed + EVAL_SEED_OFFSET, render=True)
            try:
                evaluate_policy(run.actor, env, 1, video_path=run.run_dir / "final.mp4")
            finally:
                env.close()
        if save_due:
            self.save(now)
        if run.stop is not None and run.stop.requested:
            # A batch boundary: the state is whole. Checked last, so a signal that came
            # while this batch ran is answered here and not a batch later.
            if run.last_checkpoint_step != now:
                if not checked:
                    self._check_health(now)
                run.interrupt_checkpoint = str(self.save(now, kind="interrupt"))
            else:
                run.interrupt_checkpoint = run.last_checkpoint
            self.trainer.request_stop(f"received {run.stop.name}")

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
        if result["mean"] > run.best_eval_mean:  # a new best: keep its state beside the rotated ones
            run.best_eval_mean, run.best_eval_step = float(result["mean"]), now
            ckpt.save_best(run.run_dir, self._payload(now, with_buffer=False))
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

    def save(self, now: int, kind: str = "periodic") -> Path:
        run = self.run
        path = ckpt.save_checkpoint(run.run_dir, self._payload(now, with_buffer=run.config.save_buffer), now, kind=kind)
        run.last_checkpoint, run.last_checkpoint_step = str(path), now
        return path

    def _payload(self, now: int, *, with_buffer: bool) -> dict[str, Any]:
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
            replay_buffer=run.replay_buffer if with_buffer else None,
            env=ckpt.env_state(run.env, getattr(run.collector, "_carrier", None)),
        )
        payload["policy"]["actor_builder"] = run.actor_builder
        payload["policy"]["env_builder"] = run.env_builder
        payload["evaluation"] = {
            "last_eval_step": run.last_eval_step,
            "last_eval": run.last_eval,
            "best_eval_mean": run.best_eval_mean,
            "best_eval_step": run.best_eval_step,
        }
        return payload

    def setup(self) -> None:
        run = self.run
        if run.lock is not None:
            run.lock.acquire()  # again, when trainer.train() runs after a shutdown released it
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
        if self.run.lock is not None:
            self.run.lock.release()


# --------------------------------------------------------------------------- helpers
def _append_eval_row(path: Path, row: dict[str, float]) -> None:
    """One row, written whole: built in memory, then appended with one write."""
    text = io.StringIO()
    writer = csv.DictWriter(text, fieldnames=EVAL_COLUMNS)
    if not path.exists():
        writer.writeheader()
    writer.writerow(row)
    with open(path, "a", newline="") as f:
        f.write(text.getvalue())


def _truncate_csv(path: Path, max_step: int, has_header: bool) -> None:
    """Drop rows logged after ``max_step`` (a resumed run logs them again), atomically.

    A last line without its newline was cut short by a kill: it is dropped too.
    """
    if not path.is_file():
        return
    with open(path, newline="") as f:  # keep the csv module's \r\n line ends as they are
        original = f.read()
    lines = original.splitlines(keepends=True)
    if lines and not lines[-1].endswith("\n"):
        lines.pop()
    head, body = (lines[:1], lines[1:]) if has_header else ([], lines)
    keep = []
    for line in body:
        try:
            if int(float(line.split(",", 1)[0])) <= max_step:
                keep.append(line)
        except ValueError:
            keep.append(line)
    text = "".join(head + keep)
    if text != original:
        with atomic_write(path, "w", newline="") as f:
            f.write(text)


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


def _config_diff(saved: TD3Config, given: TD3Config, allowed: Collection[str] = ()) -> list[str]:
    a, b = saved.to_dict(), given.to_dict()
    return [
        f"{k}: saved {a[k]!r}, given {b[k]!r}"
        for k in a
        if k not in RUNTIME_FIELDS and k not in allowed and a[k] != b.get(k)
    ]


def _mismatch(what: str, diffs: list[str]) -> ConfigMismatchError:
    names = [d.split(":", 1)[0] for d in diffs]
    changeable = [f for f in names if f in OVERRIDABLE_FIELDS]
    hint = (
        f"; to change {', '.join(changeable)} on resume, name it: --override {changeable[0]}=VALUE "
        f"(allow_changes=({changeable[0]!r},))"
        if changeable
        else ""
    )
    fixed = [f for f in names if f not in OVERRIDABLE_FIELDS]
    if fixed:
        hint += f"; {', '.join(fixed)} cannot change on resume: start a new run (another run_dir)"
    return ConfigMismatchError(f"cannot resume {what} with a different config: " + "; ".join(diffs) + hint)


def _check_allow_changes(allow_changes: Collection[str]) -> tuple[str, ...]:
    names = {f for f in TD3Config.__dataclass_fields__}
    allowed = tuple(dict.fromkeys(str(a).replace("-", "_") for a in allow_changes))
    for name in allowed:
        if name not in names:
            raise RunSetupError(f"cannot override {name!r}: not a config field")
        if name not in OVERRIDABLE_FIELDS and name not in RUNTIME_FIELDS:
            raise RunSetupError(
                f"cannot override {name} on resume: the saved networks, buffer or env depend on it "
                f"(overridable: {', '.join(OVERRIDABLE_FIELDS)}); start a new run instead"
            )
    return allowed


@dataclass
class _Plan:
    """What :func:`_prepare_run_dir` decided: the checkpoint to resume and what to clear."""

    run_dir: Path
    lock: RunLock
    payload: dict[str, Any] | None = None
    clear: str | None = None  # why the folder's outputs are cleared before starting, if they are
    changed: tuple[str, ...] = ()  # overridden fields whose value differs from the checkpoint's
    chosen: bool = False  # the checkpoint was named (`checkpoint=`), not the newest good one


def _prepare_run_dir(
    cfg: TD3Config,
    *,
    overwrite: bool = False,
    checkpoint: str | Path | int | None = None,
    allow_changes: Collection[str] = (),
) -> _Plan:
    """Check the run folder against ``resume``, lock it, pick the checkpoint to resume.

    Nothing is written before every check passed, except the lock file.
    """
    run_dir = cfg.resolved_run_dir
    allowed = _check_allow_changes(allow_changes)
    if overwrite and cfg.resume:
        raise RunSetupError("overwrite and resume clash: overwrite starts the run afresh, resume continues it")
    if checkpoint is not None and not cfg.resume:
        raise RunSetupError("a checkpoint to resume from (--from) needs resume=True (--resume)")
    if allowed and not cfg.resume:
        raise RunSetupError("allow_changes (--override) applies to resume=True (--resume); a fresh run takes any value")
    check_writable_folder(run_dir)
    if cfg.resume and folder_state(run_dir) in ("absent", "empty"):
        raise FileNotFoundError(f"cannot resume: {run_dir / 'config.json'} does not exist (no run in {run_dir})")
    run_dir.mkdir(parents=True, exist_ok=True)
    lock = RunLock(run_dir).acquire()
    try:
        plan = _Plan(run_dir, lock)
        state = folder_state(run_dir)  # again, now that no one else writes here
        if not cfg.resume:
            if state == "saved" and not overwrite:
                raise FileExistsError(
                    f"run folder {run_dir} already holds a run; pass resume=True (--resume) to continue it, "
                    "overwrite=True (--overwrite) to replace it, or choose another run_dir (nothing was changed)"
                )
            if state == "saved":
                plan.clear = "overwriting the run it held (overwrite)"
            elif state == "unsaved":
                plan.clear = "its earlier run stopped before writing a checkpoint: starting afresh"
            return plan
        config_file = run_dir / "config.json"
        if config_file.is_file():
            diffs = _config_diff(TD3Config.load(config_file), cfg, allowed)
            if diffs and state == "saved":
                raise _mismatch(str(run_dir), diffs)
        if state == "unsaved":
            plan.clear = "it holds no checkpoint (its run stopped before the first): starting from step 0"
            return plan
        if checkpoint is not None:
            path = ckpt.find_checkpoint(run_dir, checkpoint)
            payload = ckpt.load_checkpoint(path)
        else:
            payload = ckpt.load_latest(run_dir)
        saved = TD3Config.from_dict(payload["config"], source=payload["path"])
        diffs = _config_diff(saved, cfg, allowed)
        if diffs:
            raise _mismatch(f"from checkpoint {payload['path']}", diffs)
        plan.payload, plan.chosen = payload, checkpoint is not None
        plan.changed = tuple(k for k in allowed if getattr(saved, k) != getattr(cfg, k))
        return plan
    except BaseException:
        lock.release()
        raise


def _seed_everything(seed: int) -> None:
    torch.manual_seed(seed)
    np.random.seed(seed % 2**32)
    random.seed(seed)


def _apply_changes(run: TD3Run, trainer: Trainer, changed: Collection[str]) -> None:
    """Put overridden settings back on the pieces whose loaded state carries the saved value.

    Everything else of :data:`OVERRIDABLE_FIELDS` is read from the config when the
    pieces are built, and no checkpoint state overrides it.
    """
    cfg = run.config
    if "lr_critic" in changed:
        for group in run.hook.critic_optimizer.param_groups:
            group["lr"] = cfg.lr_critic
    if "lr_actor" in changed:
        for group in run.hook.actor_optimizer.param_groups:
            group["lr"] = cfg.lr_actor
    if "tau" in changed:
        run.updater.tau = cfg.tau
    if "gamma" in changed:
        with torch.no_grad():
            run.loss._value_estimator.gamma.fill_(cfg.gamma)
    if "batch_size" in changed:
        run.replay_buffer._batch_size = cfg.batch_size
    if "priority_beta" in changed and hasattr(run.replay_buffer.sampler, "_beta"):
        run.replay_buffer.sampler._beta = cfg.priority_beta


def _restore(trainer: Trainer, run: TD3Run, payload: dict[str, Any], changed: Collection[str] = ()) -> None:
    """Load a checkpoint into freshly built pieces (RNG states last), then the overridden settings."""
    try:
        run.loss.load_state_dict(payload["loss"])
        hook_state = payload["hook"]
        if "policy_delay" in changed:  # the delay phase (num_updates) carries on under the new delay
            hook_state = {**hook_state, "policy_delay": run.hook.policy_delay}
        run.hook.load_state_dict(hook_state)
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
                stacklevel=4,  # build_trainer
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
    run.best_eval_mean = float(evaluation.get("best_eval_mean", -math.inf))
    run.best_eval_step = int(evaluation.get("best_eval_step", -1))
    run.last_checkpoint, run.last_checkpoint_step = payload["path"], int(payload["step"])
    run.resumed_from, run.resume_step = payload["path"], int(payload["step"])
    _apply_changes(run, trainer, changed)
    ckpt.set_rng_state(payload["rng"])


def _make_collector(
    cfg: TD3Config, env: EnvBase, actor: TensorDictModule, policy: TensorDictModule, device: torch.device
):
    """The lean collector where it collects what TorchRL's would (one gymnasium env with
    make_env's transforms at most, :func:`~td3_rl._fast.collector.lean_collector_fits`);
    TorchRL's Collector for every other env (its transforms run) or on request."""
    if cfg.collector == "lean" and lean_collector_fits(env):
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
def build_trainer(
    config: TD3Config,
    *,
    create_env_fn: EnvFactory | None = None,
    actor_fn: NetworkBuilder | None = None,
    critic_fn: NetworkBuilder | None = None,
    overwrite: bool = False,
    checkpoint: str | Path | int | None = None,
    allow_changes: Collection[str] = (),
) -> Trainer:
    """Build the whole TD3 run as a ``torchrl.trainers.Trainer`` (nothing runs yet).

    The config is validated, the task resolved and the run folder checked and
    locked before anything is created or written; with ``config.resume`` the run
    folder's newest good checkpoint (or ``checkpoint``) is loaded into the new pieces.

    Args:
        config: the run's settings.
        create_env_fn: builds one TorchRL env (any ``EnvBase``, transforms included),
            called without arguments like TorchRL's ``create_env_fn``, for the training
            env (``config.num_envs`` of them, batched) and the evaluation env; each is
            seeded with ``set_seed``. Default: :func:`~td3_rl.envs.tasks.make_env` of
            ``config.task``, which is then only the run's name.
        actor_fn: ``actor_fn(env, config)`` builds the deterministic actor (a
            TensorDictModule writing ``"action"``), ``env`` being one unbatched env of
            the run for its specs. Default: :func:`~td3_rl.modules.networks.make_actor`
            with ``config.hidden_sizes``. A run with its own actor loads back with
            ``load_policy(run, actor=actor_fn(env, config))``.
        critic_fn: ``critic_fn(env, config)`` builds one critic (observation and action
            to ``"state_action_value"``); the loss makes ``config.num_critics`` of it.
            Default: :func:`~td3_rl.modules.networks.make_critic`.
        overwrite: a fresh run may replace the saved run in ``run_dir`` (its outputs are deleted).
        checkpoint: with ``resume``, the checkpoint to continue from (a step, a name
            such as ``"step_300"``, or a path) instead of the newest. Newer
            checkpoints are moved to ``checkpoints/abandoned/``.
        allow_changes: with ``resume``, fields of :data:`OVERRIDABLE_FIELDS` that may
            differ from the checkpoint's config (the run continues with the new values).

    Returns:
        A Trainer; call ``trainer.train()``. Its pieces are on ``trainer.td3``.

    Raises:
        ValueError: an invalid config value, an unknown task, clashing arguments
            or an unusable run folder (:class:`~td3_rl.run_folder.state.RunFolderError`).
        FileExistsError: a fresh run into a folder that holds a saved run, without ``overwrite``.
        FileNotFoundError: ``resume`` without a run in the folder, or an unknown ``checkpoint``.
        ConfigMismatchError: ``resume`` with a config that differs from the run's.
        td3_rl.run_folder.lock.RunLockedError: another process writes into the folder.
        td3_rl.trainers.checkpoint.CheckpointError: every checkpoint is damaged or foreign.
        ImportError: the logger's package is missing.
    """
    if not isinstance(config, TD3Config):
        raise TypeError(f"config must be a TD3Config, got {type(config).__name__}")
    cfg = config
    cfg.validate()
    if create_env_fn is None:
        resolve_env_id(cfg.task)  # unknown task: fail before touching the disk
    else:
        if isinstance(create_env_fn, EnvBase) or not callable(create_env_fn):
            raise TypeError(
                f"create_env_fn must be a callable that builds a TorchRL env, got {type(create_env_fn).__name__}: "
                "a run builds several envs (training and evaluation), e.g. create_env_fn=lambda: make_env(...)"
            )
        if cfg.video:
            raise RunSetupError(
                "video=True records an episode of make_env(task, render=True); with create_env_fn, record "
                "one yourself: td3_rl.evaluate_policy(policy, env, 1, video_path=...) on an env that renders"
            )
    for name, fn in (("actor_fn", actor_fn), ("critic_fn", critic_fn)):
        if fn is not None and not callable(fn):
            raise TypeError(f"{name} must be a callable (env, config) -> TensorDictModule, got {fn!r}")
    _check_logger_package(cfg)
    updates = round(cfg.frames_per_batch * cfg.updates_per_step)
    plan = _prepare_run_dir(cfg, overwrite=overwrite, checkpoint=checkpoint, allow_changes=allow_changes)
    try:
        _check_env_builder(plan, create_env_fn)
        return _build(cfg, plan, updates, _Builders(create_env_fn, actor_fn, critic_fn))
    except BaseException:
        plan.lock.release()
        raise


def _check_env_builder(plan: _Plan, create_env_fn: EnvFactory | None) -> None:
    """Refuse to resume a run trained on a ``create_env_fn`` env on ``make_env(task)`` instead."""
    if plan.payload is None or create_env_fn is not None:
        return
    builder = ckpt.env_builder_of(plan.payload)
    if builder != ckpt.DEFAULT_ENV_BUILDER:
        raise RunSetupError(
            f"{plan.payload.get('path')} was trained on the envs of create_env_fn={builder}: resume it in Python "
            "with the same create_env_fn, build_trainer(config, create_env_fn=...) (nothing was changed)"
        )


def _clean_run_dir(plan: _Plan) -> None:
    """The writes of a start, all checks passed: stale temporary files, a cleared or branched folder."""
    run_dir = plan.run_dir
    remove_temp_files(run_dir)
    if plan.clear is not None:
        removed = clear_outputs(run_dir)
        if removed:
            warnings.warn(f"run folder {run_dir}: {plan.clear}", stacklevel=4)
    if plan.payload is not None:
        moved = ckpt.set_aside_newer(run_dir, int(plan.payload["step"]))
        # Without `checkpoint`, the newer ones were damaged: load_latest's warning named them.
        if moved and plan.chosen:
            warnings.warn(
                f"resuming {run_dir} from {Path(plan.payload['path']).name}: its {len(moved)} newer checkpoint(s) "
                f"moved to {moved[0].parent}",
                stacklevel=4,
            )


@dataclass(frozen=True)
class _Builders:
    """What a caller may bring instead of td3_rl's own env and networks (``None``: ours)."""

    create_env_fn: EnvFactory | None = None
    actor_fn: NetworkBuilder | None = None
    critic_fn: NetworkBuilder | None = None


def _close_quietly(env: EnvBase) -> None:
    try:
        env.close()
    except Exception:  # noqa: BLE001 - never started or already closed: nothing to release
        pass


def _one_env(env: Any, what: str) -> EnvBase:
    if not isinstance(env, EnvBase):
        raise TypeError(f"create_env_fn must return a TorchRL EnvBase, got {type(env).__name__} for {what}")
    if tuple(env.batch_size):
        _close_quietly(env)
        raise RunSetupError(
            f"create_env_fn returned a batched env (batch_size {list(env.batch_size)}) for {what}: "
            "return one env and set num_envs to step several"
        )
    return env


def _make_envs(cfg: TD3Config, create_env_fn: EnvFactory | None) -> tuple[EnvBase, EnvBase]:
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
        _close_quietly(env)
        raise
    eval_env.set_seed(cfg.seed + EVAL_SEED_OFFSET)
    return env, eval_env


def _make_network(builder: NetworkBuilder, env: EnvBase, cfg: TD3Config, what: str) -> TensorDictModuleBase:
    module = builder(env, cfg)
    if not isinstance(module, TensorDictModuleBase):
        raise TypeError(f"{what} must return a TensorDictModule, got {type(module).__name__}")
    return module


def _build(cfg: TD3Config, plan: _Plan, updates: int, builders: _Builders = _Builders()) -> Trainer:
    _clean_run_dir(plan)
    if cfg.threads > 0:
        torch.set_num_threads(cfg.threads)
    device = torch.device(cfg.device)
    _seed_everything(cfg.seed)

    env, eval_env = _make_envs(cfg, builders.create_env_fn)
    try:
        return _assemble(cfg, plan, updates, builders, env, eval_env, device)
    except BaseException:
        _close_quietly(env)
        _close_quietly(eval_env)
        raise


def _assemble(
    cfg: TD3Config,
    plan: _Plan,
    updates: int,
    builders: _Builders,
    env: EnvBase,
    eval_env: EnvBase,
    device: torch.device,
) -> Trainer:
    run_dir, payload = plan.run_dir, plan.payload
    spec = eval_env.action_spec  # one env's: the training env may be batched
    low, high = action_bounds(spec)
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
    actor, critic = actor.to(device), critic.to(device)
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

    bar = cfg.progress and is_terminal(sys.stderr)  # a bar only where it can redraw itself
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
        progress_bar=bar,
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
        actor_builder=_builder_name(builders.actor_fn, ckpt.DEFAULT_ACTOR_BUILDER),
        env_builder=_builder_name(builders.create_env_fn, ckpt.DEFAULT_ENV_BUILDER),
    )
    run.lock = plan.lock
    trainer.td3 = run
    schedule = _Schedule(trainer, run)
    trainer.register_op("batch_process", _Extend(replay_buffer))
    trainer.register_op("process_optim_batch", _Sample(run.batch_reader, device))
    trainer.register_op("pre_steps_log", _TrainReturn())
    trainer.register_op("post_steps", schedule.after_batch)
    if cfg.progress and not bar:
        trainer.register_op("post_steps", ProgressLog(trainer, run))
    trainer.register_op("post_steps_log", schedule.log_std)
    trainer.register_op("post_steps_log", schedule.log)
    trainer.register_op("setup", schedule.setup)
    trainer.register_op("shutdown", schedule.shutdown)

    if payload is not None:
        _restore(trainer, run, payload, plan.changed)
    cfg.save(run_dir / "config.json")
    return trainer


def _builder_name(fn: Callable[..., Any] | None, default: str) -> str:
    if fn is None:
        return default
    return f"{getattr(fn, '__module__', '?')}.{getattr(fn, '__qualname__', type(fn).__name__)}"


def _newest_checkpoint(run_dir: Path) -> str:
    files = ckpt.list_checkpoints(run_dir)
    return str(files[-1]) if files else "none (no checkpoint was written yet; a new start begins at step 0)"


def train(
    config: TD3Config,
    *,
    create_env_fn: EnvFactory | None = None,
    actor_fn: NetworkBuilder | None = None,
    critic_fn: NetworkBuilder | None = None,
    overwrite: bool = False,
    checkpoint: str | Path | int | None = None,
    allow_changes: Collection[str] = (),
) -> dict[str, Any]:
    """Train TD3 as ``config`` says; see :func:`build_trainer` for the arguments and errors.

    SIGINT and SIGTERM stop the run at the end of the batch in flight, with an
    interrupt checkpoint (see the module doc).

    Returns:
        ``{"final_eval_mean", "final_eval_std", "run_dir", "steps"}``.

    Raises:
        NonFiniteLossError: a loss became NaN/inf; the run stopped, the checkpoints
            already written are kept (the message names the last good one).
        DivergenceError: parameters or optimizer states became non-finite or
            exploded; nothing of it was saved (the message names the last good checkpoint).
        td3_rl.trainers.checkpoint.CheckpointWriteError: a checkpoint could not be
            written (full disk); the earlier ones are kept.
        TrainingInterrupted: a signal stopped the run at a batch boundary after writing
            a checkpoint; a second signal aborted at once, keeping the last checkpoint.
    """
    threads = torch.get_num_threads()  # config.threads is for this run only
    with GracefulStop() as stop:
        try:
            trainer = build_trainer(
                config,
                create_env_fn=create_env_fn,
                actor_fn=actor_fn,
                critic_fn=critic_fn,
                overwrite=overwrite,
                checkpoint=checkpoint,
                allow_changes=allow_changes,
            )
            run: TD3Run = trainer.td3
            run.stop = stop
            try:
                if trainer.collected_frames < trainer.total_frames:  # a resumed run may be done
                    trainer.train()
            except (NonFiniteLossError, DivergenceError) as err:
                resume = (
                    f"td3-rl train --run-dir {run.run_dir} --resume --from {Path(run.last_checkpoint).stem} "
                    "--override lr_critic=... (or another setting)"
                    if run.last_checkpoint
                    else "a new start in the same folder begins at step 0"
                )
                raise type(err)(
                    f"{err}. Training stopped at env step {trainer.collected_frames}; the last good checkpoint is "
                    f"{run.last_checkpoint or 'none (no checkpoint was written yet)'}; continue with changed settings: "
                    f"{resume}"
                ) from err
            except ckpt.CheckpointWriteError as err:
                raise ckpt.CheckpointWriteError(
                    f"{err}. Training stopped at env step {trainer.collected_frames}; "
                    f"the last checkpoint is {_newest_checkpoint(run.run_dir)}"
                ) from err
            except (MemoryError, RuntimeError) as err:
                text = str(err)
                if not isinstance(err, MemoryError) and "allocate" not in text and "out of memory" not in text:
                    raise
                detail = text.strip().splitlines()[0] if text.strip() else type(err).__name__
                raise MemoryError(
                    f"out of memory at env step {trainer.collected_frames} ({detail}); the last checkpoint is "
                    f"{_newest_checkpoint(run.run_dir)}: resume with a smaller buffer_size, batch_size or network"
                ) from err
            except TrainingInterrupted:
                raise
            except KeyboardInterrupt as err:  # a second signal, or Ctrl-C outside the main thread's handler
                why = str(err) or "interrupted"
                raise TrainingInterrupted(
                    f"{why} during the batch after env step {trainer.collected_frames}; nothing of that batch "
                    f"was saved; kept: the last checkpoint, {_newest_checkpoint(run.run_dir)}; continue with "
                    f"resume=True (td3-rl train --run-dir {run.run_dir} --resume)",
                    signum=stop.signum,
                ) from None
            finally:
                run.close()
        finally:
            torch.set_num_threads(threads)
    if run.interrupt_checkpoint is not None and trainer.collected_frames < trainer.total_frames:
        now = int(trainer.collected_frames)
        raise TrainingInterrupted(
            f"{stop.name}: stopped at env step {now}, after the batch in flight; checkpoint "
            f"{run.interrupt_checkpoint} written; continue with resume=True "
            f"(td3-rl train --run-dir {run.run_dir} --resume)",
            signum=stop.signum,
            checkpoint=run.interrupt_checkpoint,
        )
    ev = run.last_eval or {"mean": float("nan"), "std": float("nan")}
    return {
        "final_eval_mean": float(ev["mean"]),
        "final_eval_std": float(ev["std"]),
        "run_dir": str(run.run_dir),
        "steps": int(trainer.collected_frames),
    }
