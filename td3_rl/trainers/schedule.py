"""The Trainer hooks of a run: the replay buffer's writes and reads, and the schedule
of evaluations, checkpoints, health checks, the final video and signal stops, by env step.
Evaluations go to ``evaluations.csv`` and the logger.
"""

from __future__ import annotations

import csv
import io
import warnings
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDictBase
from torchrl.trainers import Trainer

from td3_rl._fast.collector import collector_carrier
from td3_rl._fast.denormal import set_flush_denormal
from td3_rl._fast.replay_reader import UniformBatchReader
from td3_rl.envs.state import env_state
from td3_rl.envs.tasks import make_env
from td3_rl.errors import first_line
from td3_rl.trainers import checkpoint as ckpt
from td3_rl.trainers.evaluate import evaluate_policy
from td3_rl.trainers.health import DivergenceError, find_divergence
from td3_rl.trainers.run import EVAL_SEED_OFFSET, TD3Run

__all__ = [
    "EVAL_COLUMNS",
    "HEALTH_EVERY",
    "ExtendBuffer",
    "SampleBatch",
    "TrainReturn",
    "Schedule",
    "append_eval_row",
]

EVAL_COLUMNS = ("step", "mean_return", "std_return")
HEALTH_EVERY = 20  # batches between divergence checks when no evaluation or checkpoint is due


class ExtendBuffer:
    """``batch_process``: write the collected transitions into the buffer (flat)."""

    def __init__(self, buffer: Any) -> None:
        self.buffer = buffer

    def __call__(self, batch: TensorDictBase) -> TensorDictBase:
        # Trajectory ids are collector bookkeeping, not part of a transition.
        self.buffer.extend(batch.exclude("collector").reshape(-1))
        return batch


class SampleBatch:
    """``process_optim_batch``: one training batch from the buffer, on the update device
    (:class:`~td3_rl._fast.replay_reader.UniformBatchReader`: ``buffer.sample()``'s batch, cheaper)."""

    def __init__(self, reader: UniformBatchReader, device: torch.device) -> None:
        self.reader = reader
        self.device = device

    def __call__(self, batch: TensorDictBase) -> TensorDictBase:
        sample = self.reader.sample()
        return sample if sample.device == self.device else sample.to(self.device, non_blocking=True)


class TrainReturn:
    """``pre_steps_log``: mean return of the training episodes that ended in the batch."""

    def __call__(self, batch: TensorDictBase) -> dict[str, float] | None:
        done = batch.get(("next", "done"), None)
        ret = batch.get(("next", "episode_reward"), None)
        if done is None or ret is None or not bool(done.any()):
            return None
        return {"train_episode_return": float(ret[done].mean())}


class Schedule:
    """``post_steps`` / ``post_steps_log``: evaluations and checkpoints by env step.

    After the last batch it runs the final evaluation (and video) and checkpoint, so
    ``trainer.train()`` alone completes a run. A new best evaluation also writes
    ``checkpoints/best.pt`` (without the replay buffer).
    """

    def __init__(self, trainer: Trainer, run: TD3Run) -> None:
        self.trainer = trainer
        self.run = run
        self._new_eval = False  # an evaluation not yet logged
        self._batches = 0  # batches seen (the divergence check's cadence)
        self._flushing = False  # whether setup turned on flush-to-zero
        self._config_saved = False  # config.json written with this run's first checkpoint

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
        if save_due:
            self.save(now)
        if final and cfg.video:  # after the final checkpoint: a failing video loses nothing
            self.record_video()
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

    def record_video(self) -> None:
        """One deterministic episode to ``final.mp4``; a failure is a warning, the run being saved."""
        run, cfg = self.run, self.run.config
        path = run.run_dir / "final.mp4"
        try:
            env = make_env(cfg.task, seed=cfg.seed + EVAL_SEED_OFFSET, render=True)
            try:
                evaluate_policy(run.actor, env, 1, video_path=path)
            finally:
                env.close()
        except Exception as err:  # noqa: BLE001 - the video is the run's last, optional output
            warnings.warn(
                f"could not record {path} ({first_line(err)}); the run is saved: record it with "
                f"td3-rl eval {run.run_dir} --episodes 1 --video {path}",
                stacklevel=2,
            )

    def evaluate(self, now: int) -> dict[str, Any]:
        run = self.run
        # Reseeded every time: every evaluation sees the same start states.
        result = evaluate_policy(
            run.actor, run.eval_env, run.config.eval_episodes, seed=run.config.seed + EVAL_SEED_OFFSET
        )
        run.last_eval, run.last_eval_step = result, now
        row = {"step": now, "mean_return": result["mean"], "std_return": result["std"]}
        run.evaluations.append(row)
        append_eval_row(run.run_dir / "evaluations.csv", row)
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
        if not self._config_saved:  # now a checkpoint holds this run's config (a resume's changes)
            run.config.save(run.run_dir / "config.json")
            self._config_saved = True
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
            env=env_state(run.env, collector_carrier(run.collector)),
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


def append_eval_row(path: Path, row: dict[str, float]) -> None:
    """One row, written whole: built in memory, then appended with one write."""
    text = io.StringIO()
    writer = csv.DictWriter(text, fieldnames=EVAL_COLUMNS)
    if not path.exists():
        writer.writeheader()
    writer.writerow(row)
    with open(path, "a", newline="") as f:
        f.write(text.getvalue())
