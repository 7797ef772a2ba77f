"""The local scheduler of ``td3-rl sweep``: a process pool on this machine.

:func:`run_jobs` runs :class:`~td3_rl.cli.sweep.Job` commands (``td3-rl train ...``
or any other command writing into a run folder) a few at a time, prints a
progress line per run from its folder (:func:`~td3_rl.cli.run_dirs.run_progress`),
and on Ctrl-C or SIGTERM stops every child with SIGINT, as a terminal's Ctrl-C
would: each finishes the batch in flight, writes an interrupt checkpoint and
exits, and the pool waits for that. A second Ctrl-C (or SIGTERM) passes a second
SIGINT on, which makes the children abort at once, keeping their last
checkpoints. A job whose folder a live process holds is not started (one line
says which process). :class:`LocalPool` is the :class:`~td3_rl.cli.sweep.Scheduler`
of ``--backend local``; ``benchmarks/bench_returns.py`` uses :func:`run_jobs` too.
"""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import time
from collections.abc import Callable, Sequence
from contextlib import AbstractContextManager
from dataclasses import dataclass
from typing import Any

from td3_rl.cli.run_dirs import LOG_FILE, checkpoint_step, log_tail, run_progress, start_training
from td3_rl.cli.sweep import Job, Sweep, threads_each
from td3_rl.run_folder.lock import RunLockedError

__all__ = ["Job", "LocalPool", "run_jobs"]


@dataclass
class LocalPool:
    """Runs a sweep's jobs as child processes of this one, ``workers`` at a time.

    Attributes:
        workers: runs at a time.
        threads: torch threads of each run (unless its options set them).
        progress_every: seconds between progress lines.
    """

    workers: int
    threads: int
    progress_every: float = 30.0

    def session(self) -> AbstractContextManager[None]:
        """Nothing to hold: the pool is this process."""
        return contextlib.nullcontext()

    def describe(self, jobs: Sequence[Job]) -> str:
        """``"<workers> at a time, <threads> thread(s) each"``."""
        return f"{self.workers} at a time, {threads_each(jobs, self.threads)} thread(s) each"

    def run(self, sweep: Sweep, jobs: Sequence[Job]) -> dict[str, int | None]:
        """:func:`run_jobs` on the pool's workers."""
        return run_jobs(jobs, self.workers, progress_every=self.progress_every)


_Running = dict[subprocess.Popen, tuple[Job, float]]  # a running command -> its job, its start
_Codes = dict[str, int | None]


def _start(job: Job) -> subprocess.Popen:
    if job.before is not None:
        job.before()
    return start_training(job.argv or [], job.run_dir, job.env)


def _progress_line(job: Job) -> str:
    step, _, eval_return = run_progress(job.run_dir)
    text = f"{job.name}: {step or 0}/{job.total_steps} steps"
    return text + (f", last eval {eval_return:.1f}" if eval_return is not None else ", no eval yet")


def _signal_all(running: _Running, sig: int) -> None:
    for proc in running:
        if proc.poll() is None:
            with contextlib.suppress(ProcessLookupError, PermissionError):
                os.killpg(proc.pid, sig)


def _stop(running: _Running, grace_s: float = 60.0) -> None:
    """SIGINT to every child (each finishes its batch and saves), then wait for them.

    Another Ctrl-C or SIGTERM while waiting sends a second SIGINT (the children abort at
    once, keeping their last checkpoints); after ``grace_s`` the rest get SIGKILL.
    """
    _signal_all(running, signal.SIGINT)  # td3-rl train saves a checkpoint at the batch boundary, then exits
    deadline = time.monotonic() + grace_s
    aborted = False
    while True:
        try:
            if all(proc.poll() is not None for proc in running) or time.monotonic() >= deadline:
                break
            time.sleep(0.05)
        except (KeyboardInterrupt, _Terminated):
            if not aborted:
                aborted = True
                _signal_all(running, signal.SIGINT)
    _signal_all(running, signal.SIGKILL)
    for proc in running:
        proc.wait()


class _Terminated(Exception):
    """SIGTERM to the pool: stop the children like Ctrl-C does."""


def _raise_terminated(signum: int, frame: Any) -> None:
    raise _Terminated()


def _fill(pending: list[Job], running: _Running, workers: int, codes: _Codes, out: Callable[[str], None]) -> None:
    """Start pending jobs until ``workers`` run; a job whose folder a live process holds is refused."""
    while pending and len(running) < workers:
        job = pending.pop(0)
        try:
            running[_start(job)] = (job, time.monotonic())
        except RunLockedError as err:  # leave the live run be
            codes[job.name] = 1
            out(f"{job.name}: not started: {err}")


def _reap(running: _Running, codes: _Codes, out: Callable[[str], None]) -> None:
    """Record and report the jobs whose command exited."""
    for proc in [p for p in running if p.poll() is not None]:
        job, started = running.pop(proc)
        code = proc.returncode
        if code == 0 and not job.finished():
            code = 1
        codes[job.name] = code
        took = f"{time.monotonic() - started:.0f} s"
        if code == 0:
            out(f"{_progress_line(job)} - done ({took})")
        else:
            why = f"exit {code}" if proc.returncode else f"exited before step {job.total_steps}"
            out(
                f"{job.name}: FAILED ({why}) after {took}; see {job.run_dir / LOG_FILE}:\n"
                + "\n".join("    " + line for line in log_tail(job.run_dir / LOG_FILE))
            )


def _stop_interrupted(running: _Running, out: Callable[[str], None]) -> None:
    """Ctrl-C or SIGTERM: stop the running jobs with a checkpoint, say where each stopped, raise."""
    out(
        f"interrupted: stopping {len(running)} run(s); each finishes its batch and saves a checkpoint "
        "(interrupt again to abort them at once, keeping their last checkpoints)"
    )
    _stop(running)
    for job, _ in running.values():
        step = checkpoint_step(job.run_dir)
        out(f"{job.name}: stopped; {'no checkpoint yet' if step is None else f'checkpoint at step {step}'}")
    raise KeyboardInterrupt("interrupted; run the same command again to resume") from None


def run_jobs(
    jobs: Sequence[Job],
    workers: int,
    *,
    progress_every: float = 30.0,
    poll_s: float = 0.2,
    out: Callable[[str], None] = print,
) -> dict[str, int | None]:
    """Run the jobs' commands, ``workers`` at a time; print progress lines.

    Finished jobs (``argv`` is ``None``) are only reported. Every ``progress_every``
    seconds a line per running job gives its step and last evaluation. On Ctrl-C
    or SIGTERM the running commands get SIGINT (SIGKILL 60 s later: time to
    save a checkpoint) and ``KeyboardInterrupt`` propagates; re-running picks up
    from their last checkpoints. A failed command does not stop the others.

    Returns:
        Job name -> exit code (``None``: skipped as finished; ``0`` with an
        unfinished run counts as a failure, code 1).

    Example:
        >>> import sys, tempfile
        >>> from pathlib import Path
        >>> run = Path(tempfile.mkdtemp())
        >>> job = Job("demo", run, 1, [sys.executable, "-c", "print('hi')"], "starting", lambda: True)
        >>> run_jobs([job, Job("done", run, 1, None, "finished", lambda: True)], 2, out=lambda s: None)
        {'done': None, 'demo': 0}
        >>> (run / "stdout.log").read_text().splitlines()[-1]
        'hi'
    """
    if workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    for job in jobs:
        out(f"{job.name}: {job.status}")
    codes: _Codes = {job.name: None for job in jobs if job.argv is None}
    pending = [job for job in jobs if job.argv is not None]
    running: _Running = {}
    old_handler = None
    with contextlib.suppress(ValueError):  # only the main thread may set handlers
        old_handler = signal.signal(signal.SIGTERM, _raise_terminated)
    try:
        last_report = time.monotonic()
        while pending or running:
            _fill(pending, running, workers, codes, out)
            time.sleep(poll_s)
            _reap(running, codes, out)
            if running and time.monotonic() - last_report >= progress_every:
                last_report = time.monotonic()
                for job, _ in running.values():
                    out(_progress_line(job))
    except (KeyboardInterrupt, _Terminated):
        _stop_interrupted(running, out)
    except BaseException:  # a bug or a closed stdout: leave no run behind
        _stop(running)
        raise
    finally:
        if old_handler is not None:
            signal.signal(signal.SIGTERM, old_handler)
    return codes
