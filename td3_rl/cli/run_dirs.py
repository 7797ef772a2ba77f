"""A sweep's run folder as both schedulers see it: read, cleared, trained into, stopped.

None of it imports torch, so a sweep's parent process stays light.
"""

from __future__ import annotations

import contextlib
import ctypes
import os
import shutil
import signal
import subprocess
import sys
import time
import warnings
from collections.abc import Mapping, Sequence
from pathlib import Path

from td3_rl.run_folder.lock import LOCK_FILE, RunLock
from td3_rl.run_folder.signals import signal_handlers

__all__ = [
    "EVALUATIONS_FILE",
    "LOG_FILE",
    "TRIAL_LOCK_FILE",
    "child_setup",
    "clear_run_dir",
    "clear_stale_run",
    "is_stale",
    "log_tail",
    "read_evaluations",
    "run_progress",
    "signal_handlers",
    "start_training",
    "stop_children",
]

EVALUATIONS_FILE = "evaluations.csv"
LOG_FILE = "stdout.log"  # the child's output, kept across restarts
TRIAL_LOCK_FILE = ".trial.lock"  # a Ray trial's lock; the training itself takes LOCK_FILE
_NOT_OUTPUTS = (LOG_FILE, LOCK_FILE, TRIAL_LOCK_FILE)  # what a run folder holds besides the run's outputs


# --------------------------------------------------------------------------- reading
def read_evaluations(path: Path, warn: bool = False) -> list[tuple[int, float, float]]:
    """``(step, mean_return, std_return)`` of the whole rows of an ``evaluations.csv``; a last
    line without its newline is still being written. With ``warn``, damaged rows (torn, or
    not numbers) are counted in a warning.

    Example:
        >>> import tempfile
        >>> path = Path(tempfile.mkdtemp()) / "evaluations.csv"
        >>> _ = path.write_text("step,mean_return,std_return\\n300,-512.5,3.0\\n600,-20")
        >>> read_evaluations(path)
        [(300, -512.5, 3.0)]
    """
    try:
        text = path.read_text(encoding="utf-8", errors="replace")
    except OSError:
        return []
    rows, bad = [], 0
    for line in text.splitlines(keepends=True):
        if not line.endswith("\n") or not line.strip() or line.startswith("step"):
            continue
        try:
            step, mean, std = line.split(",")
            rows.append((int(float(step)), float(mean), float(std)))
        except ValueError:
            bad += 1
    if bad and warn:
        warnings.warn(f"{path}: skipped {bad} damaged row(s) (not whole rows of numbers)", stacklevel=3)
    return rows


def _last_line(path: Path) -> str | None:
    """The last non-empty line of a text file, read from its end (the file may be long)."""
    try:
        with open(path, "rb") as f:
            f.seek(max(0, f.seek(0, os.SEEK_END) - 512))
            lines = f.read().decode(errors="replace").strip().splitlines()
    except OSError:
        return None
    return lines[-1] if lines else None


def run_progress(run_dir: str | Path) -> tuple[int | None, float | None]:
    """``(step, last evaluation return)`` of a run that may still be writing; the step is the
    newest of ``evaluations.csv`` and the CSV logger's ``logs/scalars/*.csv`` (one row a batch).

    Example:
        >>> import tempfile
        >>> run = Path(tempfile.mkdtemp())
        >>> _ = (run / "evaluations.csv").write_text("step,mean_return,std_return\\n300,-512.5,3.0\\n")
        >>> (run / "logs" / "scalars").mkdir(parents=True)
        >>> _ = (run / "logs" / "scalars" / "loss_actor.csv").write_text("350,1.5\\n400,1.25\\n")
        >>> run_progress(run), run_progress(run / "elsewhere")
        ((400, -512.5), (None, None))
    """
    rows = read_evaluations(Path(run_dir) / EVALUATIONS_FILE)
    step, eval_return = (rows[-1][0], rows[-1][1]) if rows else (None, None)
    for scalars in (Path(run_dir) / "logs" / "scalars").glob("*.csv"):
        with contextlib.suppress(ValueError, AttributeError):
            step = max(step or 0, int(float(_last_line(scalars).split(",", 1)[0])))
    return step, eval_return


def log_tail(run_dir: Path, lines: int = 3) -> list[str]:
    """The last ``lines`` lines of a run's ``stdout.log`` (none when it cannot be read)."""
    with contextlib.suppress(OSError):
        return (run_dir / LOG_FILE).read_text(errors="replace").strip().splitlines()[-lines:]
    return []


# --------------------------------------------------------------------------- clearing
def clear_run_dir(run_dir: str | Path, keep: Sequence[str] = (LOG_FILE,)) -> None:
    """Empty a run folder except ``keep``, taking no lock (a sweep uses :func:`clear_stale_run`)."""
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        return
    for p in run_dir.iterdir():
        if p.name in keep:
            continue
        if p.is_dir() and not p.is_symlink():
            shutil.rmtree(p)
        else:
            p.unlink()


def is_stale(run_dir: Path) -> bool:
    """Whether a run folder holds outputs (of a run that stopped before its first checkpoint)."""
    return run_dir.is_dir() and any(p.name not in _NOT_OUTPUTS for p in run_dir.iterdir())


def clear_stale_run(run_dir: str | Path) -> None:
    """Clear a run that stopped before its first checkpoint, holding the run folder's lock
    (``RunLockedError``, nothing deleted, when a live training holds it); the lock files and
    ``stdout.log`` stay.

    Example:
        >>> import tempfile
        >>> run = Path(tempfile.mkdtemp())
        >>> for name in ("config.json", "stdout.log"):
        ...     _ = (run / name).write_text("{}")
        >>> clear_stale_run(run)
        >>> sorted(p.name for p in run.iterdir())
        ['.lock', 'stdout.log']
    """
    if Path(run_dir).is_dir():
        with RunLock(Path(run_dir)):
            clear_run_dir(run_dir, keep=_NOT_OUTPUTS)


# --------------------------------------------------------------------------- training
def child_setup() -> None:  # pragma: no cover (runs in the child, before exec)
    """Make SIGINT reach the child as Ctrl-C (it saves a checkpoint), also when the sweep
    was started with SIGINT ignored (``cmd &``); on Linux send it SIGINT when its parent dies."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)
    if sys.platform.startswith("linux"):
        with contextlib.suppress(OSError, AttributeError):
            ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGINT)  # 1 = PR_SET_PDEATHSIG


def start_training(
    argv: Sequence[str], run_dir: Path, env: Mapping[str, str], pass_fds: Sequence[int] = ()
) -> subprocess.Popen:
    """Start ``argv`` in its own session (a terminal's Ctrl-C reaches the sweep only, which
    stops its children itself), its output appended to ``run_dir/stdout.log``; ``pass_fds``
    hands it open descriptors (a lock)."""
    run_dir.mkdir(parents=True, exist_ok=True)
    with open(run_dir / LOG_FILE, "a") as log:
        log.write(f"=== {time.strftime('%Y-%m-%d %H:%M:%S')} {' '.join(argv)}\n")
        log.flush()
        return subprocess.Popen(
            list(argv),
            stdout=log,
            stderr=subprocess.STDOUT,
            stdin=subprocess.DEVNULL,
            env={**os.environ, "PYTHONUNBUFFERED": "1", **env},
            start_new_session=True,
            preexec_fn=child_setup,
            pass_fds=tuple(pass_fds),
        )


def _signal(procs: Sequence[subprocess.Popen], sig: int) -> None:
    for proc in procs:
        if proc.poll() is None:
            with contextlib.suppress(ProcessLookupError, PermissionError):
                os.killpg(proc.pid, sig)


def stop_children(procs: Sequence[subprocess.Popen], grace_s: float = 60.0) -> None:
    """SIGINT to each child (``td3-rl train`` finishes its batch and saves), then wait for them.

    Ctrl-C again while waiting sends a second SIGINT (they abort at once, keeping their last
    checkpoints); after ``grace_s`` the rest get SIGKILL.
    """
    _signal(procs, signal.SIGINT)
    deadline = time.monotonic() + grace_s
    aborted = False
    while True:
        try:
            if all(proc.poll() is not None for proc in procs) or time.monotonic() >= deadline:
                break
            time.sleep(0.05)
        except KeyboardInterrupt:
            if not aborted:
                aborted = True
                _signal(procs, signal.SIGINT)
    _signal(procs, signal.SIGKILL)
    for proc in procs:
        proc.wait()
