"""A sweep's run folder as its schedulers see it: read, cleared, trained into.

Both schedulers of ``td3-rl sweep`` (the local pool, :mod:`td3_rl.cli.pool`, and
Ray Tune, :mod:`td3_rl.cli.ray_sweep`) watch a run through its files and start
its training the same way, with this module:

- reading: the newest checkpoint's step (:func:`checkpoint_step`), a running
  run's progress (:func:`run_progress`), the rows of ``evaluations.csv``
  (:func:`read_evaluations`) and the tail of the child's ``stdout.log``;
- clearing a run that stopped before its first checkpoint
  (:func:`clear_stale_run`), under the run folder's lock, so that a live
  training in the folder is never cleared away;
- starting the training (:func:`start_training`) as a child that stops with a
  checkpoint on SIGINT.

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
from collections.abc import Mapping, Sequence
from pathlib import Path

from td3_rl.run_folder.atomic import write_text_atomic
from td3_rl.run_folder.lock import LOCK_FILE, RunLock

__all__ = [
    "LOG_FILE",
    "TRIAL_LOCK_FILE",
    "checkpoint_step",
    "child_setup",
    "clear_run_dir",
    "clear_stale_run",
    "drop_rows_after",
    "log_tail",
    "read_evaluations",
    "run_progress",
    "start_training",
]

LOG_FILE = "stdout.log"  # the child's output, kept across restarts
TRIAL_LOCK_FILE = ".trial.lock"  # a Ray trial's lock; the training itself takes LOCK_FILE


# --------------------------------------------------------------------------- reading
def checkpoint_step(run_dir: str | Path) -> int | None:
    """Step of a run's newest checkpoint (from its file name), ``None`` without one.

    Reads the names ``td3_rl.trainers.checkpoint`` writes (``checkpoints/step_<N>.pt``
    and ``checkpoints/interrupt_step_<N>.pt``) without importing torch.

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


def read_evaluations(path: Path) -> list[tuple[int, float, float]]:
    """``(step, mean_return, std_return)`` of the complete lines of ``evaluations.csv``.

    Example:
        >>> import tempfile
        >>> path = Path(tempfile.mkdtemp()) / "evaluations.csv"
        >>> _ = path.write_text("step,mean_return,std_return\\n300,-512.5,3.0\\n600,-20")
        >>> read_evaluations(path)  # the last line is still being written
        [(300, -512.5, 3.0)]
    """
    try:
        text = path.read_text()
    except OSError:
        return []
    rows = []
    for line in text.splitlines(keepends=True):
        cells = line.rstrip("\n").split(",")
        if not line.endswith("\n") or len(cells) < 3 or cells[0] == "step":
            continue
        with contextlib.suppress(ValueError):
            rows.append((int(float(cells[0])), float(cells[1]), float(cells[2])))
    return rows


def drop_rows_after(path: Path, step: int) -> None:
    """Drop evaluation rows past ``step`` (a dead training's rows after its last checkpoint),
    so that the resumed training's rows are the only ones reported."""
    try:
        lines = path.read_text().splitlines(keepends=True)
    except OSError:
        return
    keep = [line for line in lines if not line[:1].isdigit() or int(float(line.split(",")[0])) <= step]
    if len(keep) != len(lines):
        write_text_atomic(path, "".join(keep))


def log_tail(path: Path, lines: int = 3) -> list[str]:
    """The last ``lines`` lines of a child's output (none when it cannot be read)."""
    with contextlib.suppress(OSError):
        return path.read_text(errors="replace").strip().splitlines()[-lines:]
    return []


# --------------------------------------------------------------------------- clearing
def clear_run_dir(run_dir: str | Path, keep: Sequence[str] = (LOG_FILE,)) -> None:
    """Empty a run folder except ``keep`` (a run restarted from scratch needs an empty folder).

    It takes no lock: :func:`clear_stale_run` is the sweep's way to clear a run folder.
    """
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


def clear_stale_run(run_dir: str | Path) -> None:
    """Clear a run that stopped before its first checkpoint, holding the run folder's lock.

    The lock files and ``stdout.log`` stay.

    Raises:
        RunLockedError: a live process (a training started by hand, another sweep's
            run) holds the folder's lock; nothing was deleted.

    Example:
        >>> import tempfile
        >>> run = Path(tempfile.mkdtemp())
        >>> for name in ("config.json", "stdout.log"):
        ...     _ = (run / name).write_text("{}")
        >>> with RunLock(run):  # a live training
        ...     try:
        ...         clear_stale_run(run)
        ...     except RuntimeError as err:
        ...         print("is in use by this process" in str(err))
        True
        >>> clear_stale_run(run)
        >>> sorted(p.name for p in run.iterdir())
        ['.lock', 'stdout.log']
    """
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        return
    with RunLock(run_dir):
        clear_run_dir(run_dir, keep=(LOG_FILE, LOCK_FILE, TRIAL_LOCK_FILE))


# --------------------------------------------------------------------------- training
def child_setup() -> None:  # pragma: no cover (runs in the child, before exec)
    """Make SIGINT reach the child as Ctrl-C (it saves a checkpoint), also when the sweep
    was started with SIGINT ignored (``cmd &`` in a script); on Linux send it SIGINT
    when its parent dies, even by SIGKILL."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)
    if sys.platform.startswith("linux"):
        with contextlib.suppress(OSError, AttributeError):
            ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGINT)  # 1 = PR_SET_PDEATHSIG


def start_training(
    argv: Sequence[str], run_dir: Path, env: Mapping[str, str], pass_fds: Sequence[int] = ()
) -> subprocess.Popen:
    """Start ``argv`` in its own session, its output appended to ``run_dir/stdout.log``.

    The child is in its own session, so a terminal's Ctrl-C reaches the sweep only,
    which stops its children itself; ``pass_fds`` hands it open descriptors (a lock).
    """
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
