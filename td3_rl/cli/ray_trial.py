"""One Ray Tune trial of td3_rl: a run folder trained by a child ``td3-rl train``.

The worker side of :mod:`td3_rl.cli.ray_sweep`. A trial holds ``<run_dir>/.trial.lock``
and hands it to the training, so that it stays held until the training exits, even if
the Ray worker dies: a retry never runs beside it. Only :func:`trial_class` imports Ray.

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

import dataclasses
import functools
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

from td3_rl.cli import run_dirs
from td3_rl.cli.sweep import Sweep
from td3_rl.run_folder.checkpoint_files import newest_step
from td3_rl.run_folder.csv_rows import truncate_csv
from td3_rl.run_folder.lock import RunLock, RunLockedError

__all__ = ["LOCK_FILE", "ChildRun", "SearchTrials", "trial_class", "trial_lock", "wait_for_runs"]

LOCK_FILE = run_dirs.TRIAL_LOCK_FILE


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
    """What a trial does: wait for the run folder's lock (an earlier attempt's training may
    still be writing its checkpoint), work out the seed's :class:`~td3_rl.cli.sweep.Job` from
    the folder (start, resume or skip) and start it, handing the lock to the training."""

    def __init__(self, sweep: Sweep, seed: int, threads: int, lock_timeout_s: float = 300.0) -> None:
        self.run_dir = sweep.run_dir(seed).resolve()
        self.run_dir.mkdir(parents=True, exist_ok=True)
        self._lock: RunLock | None = trial_lock(self.run_dir).acquire(lock_timeout_s)
        self._evaluations = self.run_dir / run_dirs.EVALUATIONS_FILE
        self._last: dict[str, Any] | None = None
        self.proc = None
        try:
            self.job = sweep.job(seed, threads)  # from the folder as the lock's last holder left it
            self.status = self.job.status
            resumed = newest_step(self.run_dir)
            self._reported = -1 if resumed is None else resumed
            if self.job.argv is not None:
                if resumed is not None:  # a dead training's rows after its checkpoint
                    truncate_csv(self._evaluations, resumed, has_header=True)
                self.proc = self.job.start(pass_fds=(self._lock.fd,))
        except BaseException:
            self._release()
            raise

    def next_result(self, poll_s: float = 1.0, should_stop: Callable[[], bool] | None = None) -> dict[str, Any]:
        """Block until the next evaluation (or the end) and return it as Tune metrics.

        The last one has ``done=True``: the training exited and its run is finished, or
        ``should_stop()`` turned true and the training stopped with a checkpoint. A training
        that exited before its last step raises ``RuntimeError``.
        """
        while True:
            code = 0 if self.proc is None else self.proc.poll()
            rows = [row for row in run_dirs.read_evaluations(self._evaluations) if row[0] > self._reported]
            # after poll: an exited training's rows are all there; the last row waits for the exit
            if rows and not (len(rows) == 1 and code is None and rows[0][0] >= self.job.total_steps):
                self._reported, self._last = rows[0][0], _metrics(rows[0])
                return self._last if len(rows) > 1 or code is None else self._finish(code)
            if not rows and code is not None:
                return self._finish(code)
            if should_stop is not None and should_stop():
                self.stop()
                return {**(self._last or {}), "done": True, "stopped": True}
            time.sleep(poll_s)

    def _finish(self, code: int) -> dict[str, Any]:
        self._release()
        why = self.job.failure(code)
        if why is not None:
            log = self.run_dir / run_dirs.LOG_FILE
            raise RuntimeError(
                f"training in {self.run_dir} failed ({why}); {log}: {' | '.join(run_dirs.log_tail(self.run_dir))}"
            )
        if self._last is None:  # nothing new this attempt: report the newest evaluation
            rows = run_dirs.read_evaluations(self._evaluations)
            self._last = _metrics(rows[-1]) if rows else {"step": self.job.total_steps}
        return {**self._last, "done": True}

    def stop(self, grace_s: float = 60.0) -> None:
        """Stop the training with SIGINT (it writes a checkpoint), SIGKILL after ``grace_s``."""
        if self.proc is not None:
            run_dirs.stop_children([self.proc], grace_s)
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
        sweep, seed, threads = runs[config["run"]] if runs is not None else search.trial(config, self.trial_id)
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
