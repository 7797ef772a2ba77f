"""Atomic file writes: a temporary file in the same folder, flushed, then renamed.

A reader sees the old file or the new one, never half of either. The temporary name
is ``.<name>.tmp-<pid>``; :func:`remove_temp_files` clears those a killed process left.

Example:
    >>> import tempfile
    >>> from pathlib import Path
    >>> folder = Path(tempfile.mkdtemp())
    >>> write_text_atomic(folder / "config.json", '{"seed": 0}\\n')
    >>> (folder / "config.json").read_text()
    '{"seed": 0}\\n'
    >>> write_json_atomic(folder / "config.json", {"seed": 1})
    >>> (folder / "config.json").read_text()
    '{\\n  "seed": 1\\n}\\n'
    >>> with atomic_write(folder / "data.bin") as f:
    ...     _ = f.write(b"abc")
    >>> (folder / "data.bin").read_bytes()
    b'abc'
    >>> _ = (folder / ".data.bin.tmp-99999").write_bytes(b"left by a kill -9")
    >>> [p.name for p in remove_temp_files(folder)]
    ['.data.bin.tmp-99999']
    >>> sorted(p.name for p in folder.iterdir())
    ['config.json', 'data.bin']
"""

from __future__ import annotations

import contextlib
import json
import os
import re
from collections.abc import Iterator
from pathlib import Path
from typing import IO, Any

__all__ = ["atomic_write", "write_text_atomic", "write_json_atomic", "temp_path", "remove_temp_files"]

_TEMP = re.compile(r"^\..+\.tmp-\d+$")


def temp_path(path: str | Path) -> Path:
    """The temporary file :func:`atomic_write` uses for ``path`` in this process."""
    path = Path(path)
    return path.with_name(f".{path.name}.tmp-{os.getpid()}")


def _fsync_dir(folder: Path) -> None:
    """Make the rename itself durable (POSIX; a no-op where folders cannot be opened)."""
    with contextlib.suppress(OSError):
        fd = os.open(folder, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


@contextlib.contextmanager
def atomic_write(path: str | Path, mode: str = "wb", *, fsync: bool = True, **open_kwargs) -> Iterator[IO]:
    """Open a temporary file for writing (``mode`` ``"wb"`` or ``"w"``); on success rename it to ``path``.

    On any exception the temporary file is removed and ``path`` left as it was.
    ``fsync`` flushes to disk before the rename.
    """
    if mode not in ("w", "wb"):
        raise ValueError(f"mode must be 'w' or 'wb', got {mode!r}")
    path = Path(path)
    tmp = temp_path(path)
    try:
        with open(tmp, mode, **open_kwargs) as f:
            yield f
            f.flush()
            if fsync:
                os.fsync(f.fileno())
        os.replace(tmp, path)
    finally:
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()
    if fsync:
        _fsync_dir(path.parent)


def write_text_atomic(path: str | Path, text: str, *, fsync: bool = True) -> None:
    """Replace ``path`` with ``text`` atomically (see :func:`atomic_write`)."""
    with atomic_write(path, "w", fsync=fsync) as f:
        f.write(text)


def write_json_atomic(path: str | Path, data: Any, *, fsync: bool = True) -> None:
    """Replace ``path`` with ``data`` as indented JSON with sorted keys, atomically."""
    write_text_atomic(path, json.dumps(data, indent=2, sort_keys=True) + "\n", fsync=fsync)


def remove_temp_files(folder: str | Path, *, recursive: bool = True) -> list[Path]:
    """Delete temporary files (``.<name>.tmp-<pid>``) under ``folder``; return them. Hold the folder's lock."""
    folder = Path(folder)
    if not folder.is_dir():
        return []
    found = folder.rglob(".*.tmp-*") if recursive else folder.glob(".*.tmp-*")
    removed = []
    for p in sorted(found):
        if _TEMP.match(p.name) and p.is_file():
            with contextlib.suppress(FileNotFoundError):
                p.unlink()
                removed.append(p)
    return removed
