"""Dropping the rows a run logged after its last checkpoint, from its CSV logs.

A resumed run logs those steps again, so the rows past the checkpoint's step go, together
with a last line cut short by a kill and, with a warning, any row that is not a whole row
of numbers. The file is rewritten atomically, and only when something changed.

Example:
    >>> import tempfile
    >>> from pathlib import Path
    >>> path = Path(tempfile.mkdtemp()) / "evaluations.csv"
    >>> _ = path.write_text("step,mean_return\\n100,1.5\\n200,2.5\\n300,3")
    >>> truncate_csv(path, 200, has_header=True)
    >>> path.read_text()
    'step,mean_return\\n100,1.5\\n200,2.5\\n'
"""

from __future__ import annotations

import warnings
from pathlib import Path

from td3_rl.run_folder.atomic import atomic_write

__all__ = ["truncate_csv"]


def _row_step(line: bytes, fields: int | None) -> int | None:
    """The step of a whole CSV row of numbers (``None``: undecodable, torn or not numbers)."""
    try:
        values = [float(v) for v in line.decode("utf-8").strip().split(",")]
    except (UnicodeDecodeError, ValueError):
        return None
    if not values or (fields is not None and len(values) != fields):
        return None
    return int(values[0])


def truncate_csv(path: Path, max_step: int, has_header: bool) -> None:
    """Drop rows logged after ``max_step``, torn and damaged rows too; nothing if ``path`` is absent."""
    if not path.is_file():
        return
    original = path.read_bytes()  # as bytes: one bad byte must not block the resume
    lines = original.splitlines(keepends=True)
    if lines and not lines[-1].endswith(b"\n"):
        lines.pop()
    head, body = (lines[:1], lines[1:]) if has_header else ([], lines)
    fields = len(head[0].split(b",")) if head else None
    keep, bad = [], 0
    for line in body:
        step = _row_step(line, fields)
        if step is None:
            bad += 1
        elif step <= max_step:
            keep.append(line)
    if bad:
        warnings.warn(f"{path}: dropped {bad} row(s) that are not whole rows of numbers (damaged)", stacklevel=2)
    data = b"".join(head + keep)
    if data != original:
        with atomic_write(path, "wb") as f:
            f.write(data)
