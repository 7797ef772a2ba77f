"""The names of a run folder's checkpoint files, and finding them, without importing torch.

``<run_dir>/checkpoints/`` holds ``step_<N>.pt`` (periodic), ``interrupt_step_<N>.pt``
(written when a signal stopped the run) and ``best.pt``; :mod:`td3_rl.trainers.checkpoint`
writes and reads their contents. The sweep schedulers and the folder checks only need the
names, so they stay as cheap as reading a directory.

Example:
    >>> import tempfile
    >>> run = Path(tempfile.mkdtemp())
    >>> checkpoint_dir(run).mkdir()
    >>> for name in ("step_000000300.pt", "interrupt_step_000001250.pt", ".step_000001500.pt.tmp-1", BEST):
    ...     _ = (checkpoint_dir(run) / name).write_bytes(b"")
    >>> [p.name for p in list_checkpoints(run)], newest_step(run), newest_step(run / "elsewhere")
    (['step_000000300.pt', 'interrupt_step_000001250.pt'], 1250, None)
    >>> checkpoint_name(300), checkpoint_step_of("interrupt_step_000001250.pt")
    ('step_000000300.pt', 1250)
"""

from __future__ import annotations

import re
from pathlib import Path

__all__ = [
    "KINDS",
    "BEST",
    "ABANDONED",
    "checkpoint_dir",
    "checkpoint_name",
    "checkpoint_step_of",
    "list_checkpoints",
    "newest_step",
]

KINDS = ("periodic", "interrupt")
BEST = "best.pt"  # not a step_*.pt name, so rotation never deletes it
ABANDONED = "abandoned"  # checkpoints/abandoned/: newer checkpoints set aside by a resume from an older one
_PREFIX = {"periodic": "step_", "interrupt": "interrupt_step_"}
_NAME = re.compile(r"^(interrupt_)?step_(\d+)\.pt$")


def checkpoint_dir(run_dir: str | Path) -> Path:
    """``<run_dir>/checkpoints``."""
    return Path(run_dir) / "checkpoints"


def checkpoint_name(step: int, kind: str = "periodic") -> str:
    """The file name of a checkpoint (``step_000000300.pt``, ``interrupt_step_000000350.pt``)."""
    if kind not in KINDS:
        raise ValueError(f"kind must be one of {KINDS}, got {kind!r}")
    return f"{_PREFIX[kind]}{int(step):09d}.pt"


def checkpoint_step_of(path: str | Path) -> int | None:
    """The step in a checkpoint's file name, ``None`` for any other name."""
    m = _NAME.match(Path(path).name)
    return int(m.group(2)) if m else None


def list_checkpoints(run_dir: str | Path, kind: str | None = None) -> list[Path]:
    """The run's checkpoints of ``kind`` (``None``: both), lowest step first; at one step a
    periodic checkpoint sorts before an interrupt one. Temp files are ignored."""
    folder = checkpoint_dir(run_dir)
    if not folder.is_dir():
        return []
    found = []
    for p in folder.iterdir():
        m = _NAME.match(p.name)
        this = "interrupt" if m and m.group(1) else "periodic"
        if m and p.is_file() and kind in (None, this):
            found.append((int(m.group(2)), this == "interrupt", p))
    return [p for *_, p in sorted(found)]


def newest_step(run_dir: str | Path) -> int | None:
    """The step of the run's newest checkpoint (periodic or interrupt), ``None`` without one."""
    found = list_checkpoints(run_dir)
    return checkpoint_step_of(found[-1]) if found else None
