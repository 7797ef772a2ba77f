"""The local scheduler of ``td3-rl sweep``: a process pool on this machine.

On Ctrl-C or SIGTERM every child gets SIGINT, as a terminal's Ctrl-C would: it finishes
its batch, writes an interrupt checkpoint and exits, and the pool waits for that; a second
Ctrl-C makes them abort at once (:func:`~td3_rl.cli.run_dirs.stop_children`).
"""

from __future__ import annotations

import contextlib
import signal
import subprocess
import time
from collections.abc import Callable, Sequence
from contextlib import AbstractContextManager
from dataclasses import dataclass

from td3_rl.cli.run_dirs import LOG_FILE, log_tail, run_progress, signal_handlers, stop_children
from td3_rl.cli.sweep import Job, Sweep, announce, threads_each
from td3_rl.run_folder.lock import RunLockedError

__all__ = ["Job", "LocalPool", "run_jobs"]


@dataclass
class LocalPool:
    """Runs a sweep's jobs as child processes of this one, ``workers`` at a time, each with
    ``threads`` torch threads (unless its options set them), a progress line every ``progress_every`` s."""

    workers: int
    threads: int
    progress_every: float = 30.0

    def session(self) -> AbstractContextManager[None]:
        return contextlib.nullcontext()

    def describe(self, jobs: Sequence[Job]) -> str:
        return f"{self.workers} at a time, {threads_each(jobs, self.threads)} thread(s) each"

    def run(self, sweep: Sweep, jobs: Sequence[Job]) -> dict[str, int | None]:
        return run_jobs(jobs, self.workers, progress_every=self.progress_every)


_Running = dict[subprocess.Popen, tuple[Job, float]]  # a running command -> its job, its start


def _progress_line(job: Job) -> str:
    step, eval_return = run_progress(job.run_dir)
    text = f"{job.name}: {step or 0}/{job.total_steps} steps"
    return text + (f", last eval {eval_return:.1f}" if eval_return is not None else ", no eval yet")


def _report(job: Job, code: int, took_s: float, out: Callable[[str], None]) -> int:
    """Print how a job's command ended; its code (``1`` for an exit 0 that left the run unfinished)."""
    why = job.failure(code)
    if why is None:
        out(f"{_progress_line(job)} - done ({took_s:.0f} s)")
        return 0
    tail = "".join("\n    " + line for line in log_tail(job.run_dir))
    out(f"{job.name}: FAILED ({why}) after {took_s:.0f} s; see {job.run_dir / LOG_FILE}:{tail}")
    return code or 1


def _run(
    pending: list[Job],
    running: _Running,
    workers: int,
    codes: dict[str, int | None],
    every: float,
    poll_s: float,
    out: Callable[[str], None],
) -> None:
    """Start pending jobs as workers free up and report those that exit, with a line per running
    job every ``every`` seconds, until none is left."""
    last_report = time.monotonic()
    while pending or running:
        while pending and len(running) < workers:
            job = pending.pop(0)
            try:
                running[job.start()] = (job, time.monotonic())
            except RunLockedError as err:  # leave the live run be
                codes[job.name] = 1
                out(f"{job.name}: not started: {err}")
        time.sleep(poll_s)
        for proc in [p for p in running if p.poll() is not None]:
            job, started = running.pop(proc)
            codes[job.name] = _report(job, proc.returncode, time.monotonic() - started, out)
        if running and time.monotonic() - last_report >= every:
            last_report = time.monotonic()
            for job, _ in running.values():
                out(_progress_line(job))


def run_jobs(
    jobs: Sequence[Job],
    workers: int,
    *,
    progress_every: float = 30.0,
    poll_s: float = 0.2,
    out: Callable[[str], None] = print,
) -> dict[str, int | None]:
    """Run the jobs' commands, ``workers`` at a time, with a line per running job every
    ``progress_every`` seconds; a failed command does not stop the others, and a job whose
    folder a live process holds is not started. Returns job name -> exit code (``None``:
    finished before); Ctrl-C or SIGTERM raise ``KeyboardInterrupt`` once the commands stopped.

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
    codes, pending = announce(jobs, out)
    running: _Running = {}
    with signal_handlers({signal.SIGTERM: signal.default_int_handler}):  # SIGTERM as Ctrl-C
        try:
            _run(pending, running, workers, codes, progress_every, poll_s, out)
        except KeyboardInterrupt:
            out(
                f"interrupted: stopping {len(running)} run(s); each finishes its batch and saves a checkpoint "
                "(interrupt again to abort them at once, keeping their last checkpoints)"
            )
            stop_children(list(running))
            for job, _ in running.values():
                out(job.stopped_line())
            raise KeyboardInterrupt("interrupted; run the same command again to resume") from None
        except BaseException:  # a bug or a closed stdout: leave no run behind
            stop_children(list(running))
            raise
    return codes
