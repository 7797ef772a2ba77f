"""One Ray Tune trial of td3_rl: a run folder trained by a child ``td3-rl train``.

The worker side of the Ray scheduler, :mod:`td3_rl.cli.ray_sweep`. A trial (:func:`trial_class`)
waits for its run folder's lock, works out the command from the folder as
:meth:`Sweep.jobs <td3_rl.cli.sweep.Sweep.jobs>` does (start, resume, skip),
starts it, and returns each new row of ``evaluations.csv`` to Tune as a result.
Tune stopping the trial (a scheduler, the sweep's Ctrl-C) stops the training with
SIGINT, so it writes a checkpoint first. The training inherits the lock
(``<run_dir>/.trial.lock``, a :class:`~td3_rl.run_folder.lock.RunLock`): it stays held until the training exits,
even if the Ray worker dies, so a retry never runs beside it. Only
:func:`trial_class` imports Ray.

Example:
    A trial's work without Ray, on a run that an earlier attempt finished:

    >>> import tempfile
    >>> sweep = Sweep("Pendulum-v1", [0], sweep_dir=Path(tempfile.mkdtemp()), overrides={"total_steps": 1200})
    >>> (sweep.run_dir(0) / "checkpoints").mkdir(parents=True)
    >>> _ = (sweep.run_dir(0) / "checkpoints" / "step_000001200.pt").write_bytes(b"")
    >>> _ = (sweep.run_dir(0) / "evaluations.csv").write_text("step,mean_return,std_return\\n1200,-150.5,2.0\\n")
    >>> run = ChildRun(sweep, 0, threads=1)
    >>> run.status, run.proc is None
    ('finished (1200/1200 steps), skipped', True)
    >>> run.next_result()  # a trial's last Tune result
    {'step': 1200, 'eval_return': -150.5, 'eval_return_std': 2.0, 'done': True}
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import os
import signal
import subprocess
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

from td3_rl.cli.run_dirs import (
    LOG_FILE,
    TRIAL_LOCK_FILE,
    checkpoint_step,
    drop_rows_after,
    log_tail,
    read_evaluations,
    start_training,
)
from td3_rl.cli.sweep import Job, Sweep
from td3_rl.run_folder.lock import RunLock, RunLockedError

__all__ = ["LOCK_FILE", "ChildRun", "SearchTrials", "trial_class", "trial_lock", "wait_for_runs"]

LOCK_FILE = TRIAL_LOCK_FILE


def trial_lock(run_dir: Path) -> RunLock:
    """The lock of a trial's run folder, ``<run_dir>/.trial.lock`` (the training takes ``.lock``)."""
    return RunLock(run_dir, what="trial's run folder", name=LOCK_FILE)


def wait_for_runs(run_dirs: Sequence[Path], timeout_s: float = 120.0) -> list[Path]:
    """Wait until no training holds the lock of these run folders; return those still held."""
    held = []
    deadline = time.monotonic() + timeout_s
    for run_dir in run_dirs:
        if not (run_dir / LOCK_FILE).is_file():
            continue
        try:
            trial_lock(run_dir).acquire(max(0.0, deadline - time.monotonic())).release()
        except RunLockedError:
            held.append(run_dir)
    return held


def _metrics(row: tuple[int, float, float]) -> dict[str, Any]:
    return {"step": row[0], "eval_return": row[1], "eval_return_std": row[2]}


class ChildRun:
    """One run of a sweep, trained by a child ``td3-rl train`` process: what a trial does.

    Creating it waits for the run folder's lock (an earlier attempt's training may
    still be writing its checkpoint), works out the command from the folder as
    :meth:`Sweep.jobs` does (start, resume or skip), and starts it. The lock passes
    to the child, so it is held until the training exits, even if this process dies.

    Args:
        sweep: the sweep of the run.
        seed: its seed.
        threads: torch threads of the training (unless the sweep's options set them).
        lock_timeout_s: how long to wait for the run folder's lock.
    """

    def __init__(self, sweep: Sweep, seed: int, threads: int, lock_timeout_s: float = 300.0) -> None:
        self.sweep = dataclasses.replace(sweep, seeds=[seed])
        self.run_dir = self.sweep.run_dir(seed).resolve()
        self.total = self.sweep.template.total_steps
        self.run_dir.mkdir(parents=True, exist_ok=True)
        self._lock: RunLock | None = trial_lock(self.run_dir).acquire(lock_timeout_s)
        self.proc: subprocess.Popen | None = None
        try:
            self.job: Job = self.sweep.jobs(threads)[0]
            self.status = self.job.status
            if self.job.before is not None:  # a stale folder: clear it, keeping the locks
                self.job.before()
            resumed = checkpoint_step(self.run_dir)
            self._reported = -1 if resumed is None else resumed
            evaluations = self.run_dir / "evaluations.csv"
            if resumed is not None and self.job.argv is not None:
                drop_rows_after(evaluations, resumed)
            self._evaluations = evaluations
            self._last: dict[str, Any] | None = None
            if self.job.argv is not None:
                self._start(self._lock.fd)
        except BaseException:
            self._release()
            raise

    def _start(self, lock_fd: int) -> None:
        self.proc = start_training(self.job.argv or [], self.run_dir, self.job.env, pass_fds=(lock_fd,))

    def _new_rows(self) -> list[tuple[int, float, float]]:
        return [row for row in read_evaluations(self._evaluations) if row[0] > self._reported]

    def next_result(self, poll_s: float = 1.0, should_stop: Callable[[], bool] | None = None) -> dict[str, Any]:
        """Block until the next evaluation (or the end) and return it as Tune metrics.

        The last one has ``done=True``: the training exited and its run is finished,
        or ``should_stop()`` turned true and the training stopped with a checkpoint.

        Raises:
            RuntimeError: the training exited before its last step.
        """
        while True:
            code = 0 if self.proc is None else self.proc.poll()
            rows = self._new_rows()  # after poll: an exited training's rows are all there
            if rows and not (len(rows) == 1 and code is None and rows[0][0] >= self.total):
                self._reported, self._last = rows[0][0], _metrics(rows[0])
                if len(rows) > 1 or code is None:
                    return self._last
                return self._finish(code)
            if not rows and code is not None:
                return self._finish(code)
            if should_stop is not None and should_stop():
                self.stop()
                return {**(self._last or {}), "done": True, "stopped": True}
            time.sleep(poll_s)

    def _finish(self, code: int | None) -> dict[str, Any]:
        self._release()
        if (code or 0) != 0 or not self.job.finished():
            why = f"exit {code}" if code else f"exited before step {self.total}"
            raise RuntimeError(
                f"training in {self.run_dir} failed ({why}); {self.run_dir / LOG_FILE}: {' | '.join(log_tail(self.run_dir / LOG_FILE))}"
            )
        if self._last is None:  # nothing new this attempt: report the newest evaluation
            rows = read_evaluations(self._evaluations)
            self._last = _metrics(rows[-1]) if rows else {"step": self.total}
        return {**self._last, "done": True}

    def stop(self, grace_s: float = 60.0) -> None:
        """Stop the training with SIGINT (it writes a checkpoint), SIGKILL after ``grace_s``."""
        if self.proc is not None and self.proc.poll() is None:
            with contextlib.suppress(ProcessLookupError, PermissionError):
                os.killpg(self.proc.pid, signal.SIGINT)
            try:
                self.proc.wait(grace_s)
            except subprocess.TimeoutExpired:
                with contextlib.suppress(ProcessLookupError, PermissionError):
                    os.killpg(self.proc.pid, signal.SIGKILL)
                self.proc.wait()
        self._release()

    def _release(self) -> None:
        lock, self._lock = self._lock, None
        if lock is None:
            return
        if self.proc is None:
            lock.release()
        else:  # the training holds the lock until it exits: drop only this process's copy
            lock.hand_over()


class _TrialBody:
    """The Tune ``Trainable`` methods (the class itself is made once Ray is imported)."""

    def setup(
        self,
        config: dict[str, Any],
        runs: Mapping[str, tuple[Sweep, int, int]] | None = None,
        search: SearchTrials | None = None,
        stop_file: Path | None = None,
    ) -> None:
        if runs is not None:
            sweep, seed, threads = runs[config["run"]]
        else:
            sweep, seed, threads = search.trial(config, self.trial_id)
        self._stop_file = stop_file
        # A trial that starts after Ctrl-C has nothing to do.
        self._child = None if self._should_stop() else ChildRun(sweep, seed, threads)

    def _should_stop(self) -> bool:
        return self._stop_file is not None and self._stop_file.exists()

    def step(self) -> dict[str, Any]:
        if self._child is None:
            return {"done": True, "stopped": True}
        return self._child.next_result(should_stop=self._should_stop)

    def cleanup(self) -> None:  # Tune stopped the trial (a scheduler's decision, the end)
        if getattr(self, "_child", None) is not None:
            self._child.stop()

    # The run folder holds the real checkpoints: a restored trial resumes from them.
    def save_checkpoint(self, checkpoint_dir: str) -> None:
        return None

    def load_checkpoint(self, checkpoint: Any) -> None:
        return None


@functools.cache
def trial_class() -> type:
    """The Tune ``Trainable`` class of td3_rl's trials (imports Ray)."""
    from ray import tune

    return type("TD3Trial", (_TrialBody, tune.Trainable), {"__module__": __name__})


@dataclasses.dataclass(frozen=True)
class SearchTrials:
    """Turns a Tune trial's sampled config into a one-seed sweep under ``root``.

    Example:
        >>> import tempfile
        >>> search = SearchTrials("Pendulum-v1", Path(tempfile.mkdtemp()), 0, 1, {"total_steps": 1200})
        >>> sweep, seed, threads = search.trial({"lr_actor": 3e-4, "hidden_sizes": [64, 64]}, "ab12_00000")
        >>> sweep.sweep_dir.name, seed, sweep.template.lr_actor, sweep.template.hidden_sizes
        ('trial_ab12_00000', 0, 0.0003, (64, 64))
        >>> (sweep.sweep_dir / "sweep.json").is_file()
        True
    """

    task: str
    root: Path
    seed: int
    threads: int
    fixed: dict[str, Any]

    def trial(self, config: Mapping[str, Any], trial_id: str) -> tuple[Sweep, int, int]:
        sampled = {k: tuple(v) if isinstance(v, list) else v for k, v in config.items()}
        seed = int(sampled.pop("seed", self.seed))  # a searched seed picks the run folder
        sweep = Sweep(self.task, [seed], overrides={**self.fixed, **sampled}, sweep_dir=self.root / f"trial_{trial_id}")
        sweep.record()
        return sweep, seed, self.threads
