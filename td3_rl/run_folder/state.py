"""What a run folder holds, whether it can be written, and clearing it for a fresh start.

A run folder (:func:`folder_state`) is ``"absent"`` or ``"empty"`` (a fresh run starts
in it), ``"unsaved"`` (outputs but no checkpoint: a run starts again from step 0 after
:func:`clear_outputs`) or ``"saved"`` (resume it, or ``overwrite``). Only the files a
run writes (:data:`OUTPUTS`) are ever deleted.

Example:
    >>> import tempfile
    >>> from pathlib import Path
    >>> run = Path(tempfile.mkdtemp())
    >>> folder_state(run)
    'empty'
    >>> _ = (run / "config.json").write_text("{}")
    >>> _ = (run / "notes.txt").write_text("mine")
    >>> folder_state(run)
    'unsaved'
    >>> [p.name for p in clear_outputs(run)], folder_state(run), (run / "notes.txt").exists()
    (['config.json'], 'empty', True)
    >>> check_writable_folder(run / "notes.txt")
    Traceback (most recent call last):
    ...
    td3_rl.run_folder.state.RunFolderError: run_dir .../notes.txt is a file, not a folder
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path

from td3_rl.errors import TD3RLError
from td3_rl.run_folder.checkpoint_files import list_checkpoints

__all__ = [
    "OUTPUTS",
    "SWEEP_FILE",
    "RunFolderError",
    "folder_state",
    "clear_outputs",
    "check_writable_folder",
    "check_not_a_sweep",
]

NAME_MAX = 255  # bytes in one file or folder name (Linux, macOS and Windows file systems)
PATH_MAX = 4096  # bytes in a whole path (Linux)
# Everything a run writes into its folder (the lock file and a sweep's stdout.log stay).
OUTPUTS = ("config.json", "evaluations.csv", "logs", "checkpoints", "final.mp4", "replay", "wandb")
SWEEP_FILE = "sweep.json"  # what marks a sweep folder, which holds run folders (seed<k>/), never a run


class RunFolderError(TD3RLError, ValueError):
    """A run folder that cannot be used: a file, unwritable, on a read-only file system."""


def folder_state(run_dir: str | Path) -> str:
    """``"absent"``, ``"empty"``, ``"unsaved"`` or ``"saved"``."""
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        return "absent"
    if list_checkpoints(run_dir):
        return "saved"
    return "unsaved" if any((run_dir / name).exists() for name in OUTPUTS) else "empty"


def clear_outputs(run_dir: str | Path) -> list[Path]:
    """Delete the run's own outputs (:data:`OUTPUTS`) from ``run_dir``; return what was deleted."""
    removed = []
    for name in OUTPUTS:
        p = Path(run_dir) / name
        if p.is_dir() and not p.is_symlink():
            shutil.rmtree(p)
        elif p.exists() or p.is_symlink():
            p.unlink()
        else:
            continue
        removed.append(p)
    return removed


def check_writable_folder(path: str | Path, what: str = "run_dir") -> None:
    """Raise :class:`RunFolderError` unless ``path`` is (or can be created as) a writable folder; writes nothing."""
    path = Path(path)
    _check_name_lengths(path, what)
    try:
        if path.exists() and not path.is_dir():
            raise RunFolderError(f"{what} {path} is a file, not a folder")
        probe = path
        while not probe.exists():
            if probe == probe.parent:
                break
            probe = probe.parent
    except OSError as err:  # a name the file system cannot look up
        raise RunFolderError(f"{what} {_short(path)} cannot be used: {err.strerror or err}") from None
    if probe.exists() and not probe.is_dir():
        raise RunFolderError(f"{what} {path} cannot be created: {probe} is a file, not a folder")
    if not os.access(probe, os.W_OK | os.X_OK):
        reason = "is read-only" if _read_only_fs(probe) else "is not writable by this user"
        where = "" if probe == path else f" (its parent {probe} {reason})"
        raise RunFolderError(f"{what} {path} cannot be written{where}" + ("" if where else f": the folder {reason}"))


def check_not_a_sweep(run_dir: str | Path) -> None:
    """Refuse a run folder that is a sweep folder: tables and plots read a folder with a run's
    outputs as one run, and would drop the sweep's seeds under it."""
    if (Path(run_dir) / SWEEP_FILE).is_file():
        raise RunFolderError(
            f"run_dir {run_dir} is a sweep folder (it holds {SWEEP_FILE}): train into one of its seed "
            "folders with td3-rl sweep, or choose another run_dir"
        )


def _short(path: Path, limit: int = 80) -> str:
    """``path`` for a message: cut in the middle when longer than ``limit`` characters."""
    text = str(path)
    return text if len(text) <= limit else f"{text[: limit // 2]}...{text[-limit // 4 :]}"


def _check_name_lengths(path: Path, what: str) -> None:
    """Refuse a path whose name (or one of its folders') is longer than file systems allow."""
    for part in path.parts:
        size = len(os.fsencode(part))
        if size > NAME_MAX:
            raise RunFolderError(
                f"{what} {_short(path)} cannot be created: the name {_short(Path(part), 40)} is {size} bytes "
                f"long and file systems allow {NAME_MAX}; choose a shorter name"
            )
    size = len(os.fsencode(str(path.absolute())))
    if size > PATH_MAX:
        raise RunFolderError(
            f"{what} {_short(path)} cannot be created: its path is {size} bytes long and file systems allow "
            f"{PATH_MAX}; choose a shorter path"
        )


def _read_only_fs(path: Path) -> bool:
    try:
        return bool(os.statvfs(path).f_flag & os.ST_RDONLY)
    except (AttributeError, OSError):  # pragma: no cover (not POSIX)
        return False
