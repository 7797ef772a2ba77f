"""A process pool for training runs: start, watch, report, stop with a checkpoint.

:func:`run_jobs` runs :class:`Job` commands (``td3-rl train ...`` or any other
command writing into a run folder) a few at a time, prints a progress line per
run from its folder (:func:`run_progress`), and on Ctrl-C or SIGTERM stops every
child with SIGINT, as a terminal's Ctrl-C would: each finishes the batch in
flight, writes an interrupt checkpoint and exits, and the pool waits for that. A
second Ctrl-C (or SIGTERM) passes a second SIGINT on, which makes the children
abort at once, keeping their last checkpoints. ``td3-rl sweep`` and
``benchmarks/bench_returns.py`` both use it.
"""

from __future__ import annotations

import contextlib
import ctypes
import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

__all__ = ["Job", "LOG_FILE", "checkpoint_step", "child_setup", "run_jobs", "run_progress"]

LOG_FILE = "stdout.log"


# --------------------------------------------------------------------------- run folders
def checkpoint_step(run_dir: str | Path) -> int | None:
    """Step of a run's newest checkpoint (from its file name), ``None`` without one.

    Reads the names ``td3_rl.trainers.checkpoint`` writes (``checkpoints/step_<N>.pt``
    and ``checkpoints/interrupt_step_<N>.pt``) without importing torch, so the sweep's
    parent process stays light.

    Example:
        >>> import tempfile
        >>> run = Path(tempfile.mkdtemp())
        >>> checkpoint_step(run) is None
        True
        >>> (run / "checkpoints").mkdir()
        >>> for name in ("step_000000300.pt", "step_000001200.pt", ".step_000001500.pt.tmp-1"):
        ...     _ = (run / "checkpoints" / name).write_bytes(b"")
        >>> checkpoint_step(run)
        1200
        >>> _ = (run / "checkpoints" / "interrupt_step_000001250.pt").write_bytes(b"")
        >>> checkpoint_step(run)
        1250
    """
    steps = []
    for pattern in ("step_*.pt", "interrupt_step_*.pt"):
        for p in (Path(run_dir) / "checkpoints").glob(pattern):
            with contextlib.suppress(ValueError):
                steps.append(int(p.stem.rsplit("step_", 1)[1]))
    return max(steps) if steps else None


def _last_line(path: Path) -> str | None:
    """The last non-empty line of a text file, read from its end."""
    try:
        with open(path, "rb") as f:
            f.seek(0, os.SEEK_END)
            f.seek(max(0, f.tell() - 512))
            lines = f.read().decode(errors="replace").strip().splitlines()
    except OSError:
        return None
    return lines[-1] if lines else None


def run_progress(run_dir: str | Path) -> tuple[int | None, int | None, float | None]:
    """``(step, last_eval_step, last_eval_return)`` of a run that may still be writing.

    The step is the newest one found in ``evaluations.csv`` and the CSV logger's
    ``logs/scalars/*.csv`` (written every batch once updates start).

    Example:
        >>> import tempfile
        >>> run = Path(tempfile.mkdtemp())
        >>> run_progress(run)
        (None, None, None)
        >>> _ = (run / "evaluations.csv").write_text("step,mean_return,std_return\\n300,-512.5,3.0\\n")
        >>> (run / "logs" / "scalars").mkdir(parents=True)
        >>> _ = (run / "logs" / "scalars" / "loss_actor.csv").write_text("350,1.5\\n400,1.25\\n")
        >>> run_progress(run)
        (400, 300, -512.5)
    """
    run_dir = Path(run_dir)
    step = eval_step = eval_return = None
    line = _last_line(run_dir / "evaluations.csv")
    if line and not line.startswith("step"):
        with contextlib.suppress(ValueError, IndexError):
            cells = line.split(",")
            eval_step, eval_return = int(float(cells[0])), float(cells[1])
            step = eval_step
    for scalars in (run_dir / "logs" / "scalars").glob("*.csv"):
        line = _last_line(scalars)
        with contextlib.suppress(ValueError, TypeError, AttributeError):
            step = max(step or 0, int(float(line.split(",", 1)[0])))
    return step, eval_step, eval_return


# --------------------------------------------------------------------------- the pool
@dataclass
class Job:
    """One run of a pool: a command writing into a run folder.

    Attributes:
        name: how progress lines name it (``"seed 1"``).
        run_dir: its run folder; the command's output goes to ``run_dir/stdout.log``.
        total_steps: the budget, for progress lines.
        argv: the command; ``None`` when there is nothing to do (finished).
        status: what the pool prints when it starts (``"starting"``, ``"resuming from step 300"``).
        finished: whether the run is complete (checked after the command exits).
        before: run just before the command starts (clear a stale folder, write settings).
        env: extra environment variables of the command.
    """

    name: str
    run_dir: Path
    total_steps: int
    argv: list[str] | None
    status: str
    finished: Callable[[], bool]
    before: Callable[[], None] | None = None
    env: dict[str, str] = field(default_factory=dict)


def child_setup() -> None:  # pragma: no cover (runs in the child, before exec)
    """Make SIGINT reach the child as Ctrl-C (it saves a checkpoint), also when the pool
    was started with SIGINT ignored (``cmd &`` in a script); on Linux send it SIGINT
    when the pool dies, even by SIGKILL."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)
    if sys.platform.startswith("linux"):
        with contextlib.suppress(OSError, AttributeError):
            ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGINT)  # 1 = PR_SET_PDEATHSIG


def _start(job: Job) -> tuple[subprocess.Popen, Any]:
    if job.before is not None:
        job.before()
    job.run_dir.mkdir(parents=True, exist_ok=True)
    log = open(job.run_dir / LOG_FILE, "a")
    log.write(f"=== {time.strftime('%Y-%m-%d %H:%M:%S')} {' '.join(job.argv or [])}\n")
    log.flush()
    env = {**os.environ, "PYTHONUNBUFFERED": "1", **job.env}
    proc = subprocess.Popen(
        job.argv,
        stdout=log,
        stderr=subprocess.STDOUT,
        stdin=subprocess.DEVNULL,
        env=env,
        start_new_session=True,  # Ctrl-C reaches the pool only; it stops the children itself
        preexec_fn=child_setup,
    )
    return proc, log


def _progress_line(job: Job) -> str:
    step, _, eval_return = run_progress(job.run_dir)
    text = f"{job.name}: {step or 0}/{job.total_steps} steps"
    return text + (f", last eval {eval_return:.1f}" if eval_return is not None else ", no eval yet")


def _log_tail(path: Path, lines: int = 3) -> str:
    try:
        tail = path.read_text(errors="replace").strip().splitlines()[-lines:]
    except OSError:
        return ""
    return "\n".join("    " + line for line in tail)


def _signal_all(running: dict[subprocess.Popen, tuple[Job, Any, float]], sig: int) -> None:
    for proc in running:
        if proc.poll() is None:
            with contextlib.suppress(ProcessLookupError, PermissionError):
                os.killpg(proc.pid, sig)


def _stop(running: dict[subprocess.Popen, tuple[Job, Any, float]], grace_s: float = 60.0) -> None:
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
    for proc, (_, log, _) in running.items():
        proc.wait()
        log.close()


class _Terminated(Exception):
    """SIGTERM to the pool: stop the children like Ctrl-C does."""


def _raise_terminated(signum: int, frame: Any) -> None:
    raise _Terminated()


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
        >>> import tempfile
        >>> run = Path(tempfile.mkdtemp())
        >>> job = Job("demo", run, 1, [sys.executable, "-c", "print('hi')"], "starting",
        ...           finished=lambda: True)
        >>> run_jobs([job, Job("done", run, 1, None, "finished", lambda: True)], 2, out=lambda s: None)
        {'done': None, 'demo': 0}
        >>> (run / "stdout.log").read_text().splitlines()[-1]
        'hi'
    """
    if workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    codes: dict[str, int | None] = {}
    pending = []
    for job in jobs:
        out(f"{job.name}: {job.status}")
        if job.argv is None:
            codes[job.name] = None
        else:
            pending.append(job)
    running: dict[subprocess.Popen, tuple[Job, Any, float]] = {}
    old_handler = None
    with contextlib.suppress(ValueError):  # only the main thread may set handlers
        old_handler = signal.signal(signal.SIGTERM, _raise_terminated)
    try:
        last_report = time.monotonic()
        while pending or running:
            while pending and len(running) < workers:
                job = pending.pop(0)
                proc, log = _start(job)
                running[proc] = (job, log, time.monotonic())
            time.sleep(poll_s)
            for proc in [p for p in running if p.poll() is not None]:
                job, log, started = running.pop(proc)
                log.close()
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
                        f"{job.name}: FAILED ({why}) after {took}; "
                        f"see {job.run_dir / LOG_FILE}:\n{_log_tail(job.run_dir / LOG_FILE)}"
                    )
            if running and time.monotonic() - last_report >= progress_every:
                last_report = time.monotonic()
                for job, _, _ in running.values():
                    out(_progress_line(job))
    except (KeyboardInterrupt, _Terminated):
        out(
            f"interrupted: stopping {len(running)} run(s); each finishes its batch and saves a checkpoint "
            "(interrupt again to abort them at once, keeping their last checkpoints)"
        )
        _stop(running)
        for job, _, _ in running.values():
            step = checkpoint_step(job.run_dir)
            out(f"{job.name}: stopped; {'no checkpoint yet' if step is None else f'checkpoint at step {step}'}")
        raise KeyboardInterrupt("interrupted; run the same command again to resume") from None
    except BaseException:  # a bug or a closed stdout: leave no run behind
        _stop(running)
        raise
    finally:
        if old_handler is not None:
            signal.signal(signal.SIGTERM, old_handler)
    return codes
