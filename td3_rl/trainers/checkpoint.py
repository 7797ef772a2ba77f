"""Checkpoints of a TD3 run: atomic writes, rotation, verification and loading.

A checkpoint is one ``torch.save`` dict (:func:`make_payload`) in ``<run_dir>/checkpoints/``:
``step_<N>.pt`` on the schedule and at the end (the newest ``keep`` stay),
``interrupt_step_<N>.pt`` when a signal stopped the run (deleted once a newer periodic
one supersedes it), and ``best.pt``, the state at the best evaluation (never rotated).
Writes are atomic (:mod:`td3_rl.run_folder.atomic`); loads check every zip entry's
CRC-32 and use ``weights_only=True``; :func:`load_latest` falls back past a damaged
file with one warning (docs/reliability.md).

Example:
    >>> import tempfile, warnings
    >>> run = tempfile.mkdtemp()
    >>> for step in (100, 200, 300):
    ...     _ = save_checkpoint(run, {"format": FORMAT, "version": VERSION, "step": step}, step, keep=2)
    >>> _ = save_checkpoint(run, {"format": FORMAT, "version": VERSION, "step": 350}, 350, kind="interrupt")
    >>> [p.name for p in list_checkpoints(run)]
    ['step_000000200.pt', 'step_000000300.pt', 'interrupt_step_000000350.pt']
    >>> load_latest(run)["step"]
    350
    >>> _ = open(list_checkpoints(run)[-1], "wb").write(b"garbage")
    >>> with warnings.catch_warnings(record=True) as caught:
    ...     warnings.simplefilter("always")
    ...     load_latest(run)["step"]
    300
    >>> "is truncated or corrupt" in str(caught[0].message)
    True
"""

from __future__ import annotations

import contextlib
import copy
import errno
import math
import random
import re
import shutil
import warnings
import zipfile
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tensordict.nn import TensorDictModule

from td3_rl._fast import mkl_kernels
from td3_rl.errors import TD3RLError, first_line
from td3_rl.run_folder.atomic import atomic_write
from td3_rl.run_folder.checkpoint_files import (
    ABANDONED,
    BEST,
    KINDS,
    checkpoint_dir,
    checkpoint_name,
    checkpoint_step_of,
    list_checkpoints,
)

__all__ = [
    "FORMAT",
    "VERSION",
    "KINDS",
    "BEST",
    "CheckpointError",
    "CheckpointWriteError",
    "CheckpointWarning",
    "checkpoint_dir",
    "checkpoint_name",
    "checkpoint_step_of",
    "list_checkpoints",
    "save_checkpoint",
    "save_best",
    "verify_checkpoint",
    "load_checkpoint",
    "load_latest",
    "find_checkpoint",
    "set_aside_newer",
    "env_builder_of",
    "make_payload",
    "rng_state",
    "set_rng_state",
    "buffer_state",
    "load_buffer_state",
]

# The payload tag of every checkpoint, as the first release wrote it: older runs still load.
FORMAT = "td3_rl.checkpoint"
VERSION = 1
DEFAULT_ACTOR_BUILDER = "td3_rl.make_actor"  # the payload's "actor_builder" when td3_rl built the actor
DEFAULT_ENV_BUILDER = "td3_rl.make_env"  # its "env_builder" when the run trained on make_env(config.task)


class CheckpointError(TD3RLError, RuntimeError):
    """A checkpoint file is truncated, corrupt, foreign or from an incompatible version."""


class CheckpointWriteError(TD3RLError, OSError):
    """A checkpoint could not be written (full disk, read-only or vanished folder); nothing was replaced."""


class CheckpointWarning(UserWarning):
    """A damaged checkpoint was skipped in favour of an older one."""


# --------------------------------------------------------------------------- files
def _write(path: Path, payload: dict[str, Any], what: str, kept: str) -> None:
    """``torch.save`` to ``path`` atomically, or raise :class:`CheckpointWriteError` saying why."""
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        with atomic_write(path) as f:
            torch.save(payload, f)
    except (OSError, RuntimeError) as err:  # a full disk is a RuntimeError inside torch's zip writer
        raise CheckpointWriteError(f"could not write {what} {path} ({_write_failure(err, path.parent)}){kept}") from err


def _write_failure(err: BaseException, folder: Path) -> str:
    """Why a write failed, in words. Torch's zip writer reports a full disk as a bare
    ``RuntimeError`` ("... unexpected pos"), so the free space of ``folder`` decides."""
    text = str(err).strip()
    if isinstance(err, OSError) and err.errno == errno.ENOSPC:
        return f"no space left on device in {folder}"
    if isinstance(err, RuntimeError) and ("unexpected pos" in text or "failed writing" in text):
        with contextlib.suppress(OSError):
            free = shutil.disk_usage(folder).free
            if free < 64 * 2**20:
                return f"no space left on device in {folder}: {free // 2**10} KiB free"
        return "the write stopped part-way (a full disk or quota is the usual cause)"
    return first_line(err)


def save_checkpoint(
    run_dir: str | Path, payload: dict[str, Any], step: int, *, keep: int = 2, kind: str = "periodic"
) -> Path:
    """Atomically write ``payload`` as the checkpoint of ``step``, then rotate.

    Args:
        keep: how many of the newest checkpoints of this kind stay (>= 1).
        kind: ``"periodic"`` or ``"interrupt"``; a periodic one also deletes the
            interrupt checkpoints it supersedes.

    Raises:
        CheckpointWriteError: the file could not be written; the existing checkpoints are untouched.
    """
    if keep < 1:
        raise ValueError(f"keep must be >= 1, got {keep}")
    path = checkpoint_dir(run_dir) / checkpoint_name(step, kind)
    _write(path, payload, "checkpoint", "; the earlier checkpoints are untouched")
    # Rotate only once the new file is in place: a failure above keeps the old ones.
    for old in list_checkpoints(run_dir, kind)[:-keep]:
        if old != path:
            old.unlink(missing_ok=True)
    if kind == "periodic":
        for old in list_checkpoints(run_dir, "interrupt"):
            if checkpoint_step_of(old) <= step:
                old.unlink(missing_ok=True)
    return path


def save_best(run_dir: str | Path, payload: dict[str, Any]) -> Path:
    """Atomically replace ``checkpoints/best.pt`` (the best evaluation's state) with ``payload``.

    Raises:
        CheckpointWriteError: the file could not be written; the previous best is untouched.
    """
    path = checkpoint_dir(run_dir) / BEST
    _write(path, payload, "the best checkpoint", "")
    return path


def verify_checkpoint(path: str | Path) -> None:
    """Check every entry of a checkpoint file against the CRC-32 its zip records.

    Raises:
        CheckpointError: the file is not a zip (truncated, garbage) or an entry is damaged.
    """
    try:
        with zipfile.ZipFile(path) as z:
            bad = z.testzip()
    except (zipfile.BadZipFile, OSError, EOFError, ValueError, RuntimeError) as err:
        raise CheckpointError(f"checkpoint {path} is truncated or corrupt ({type(err).__name__}: {err})") from err
    if bad is not None:
        raise CheckpointError(f"checkpoint {path} is truncated or corrupt (its entry {bad} fails its CRC check)")


def load_checkpoint(path: str | Path, map_location: str | torch.device = "cpu") -> dict[str, Any]:
    """Read, verify and validate one checkpoint file (``payload["path"]`` is set to it).

    Raises:
        FileNotFoundError: no such file.
        CheckpointError: truncated/corrupt, not a td3_rl checkpoint, or a newer format.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no checkpoint file at {path}")
    verify_checkpoint(path)
    try:
        payload = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as err:  # zip/pickle errors differ by torch version and damage
        raise CheckpointError(
            f"checkpoint {path} is truncated or corrupt, or not a td3_rl checkpoint "
            f"(torch.load raised {type(err).__name__}); delete or move it to fall back "
            f"on an older checkpoint of {path.parent}"
        ) from err
    if not isinstance(payload, dict) or payload.get("format") != FORMAT:
        raise CheckpointError(f"{path} is not a td3_rl checkpoint (no format tag {FORMAT!r})")
    version = payload.get("version")
    if not isinstance(version, int) or version > VERSION:
        raise CheckpointError(f"{path} has checkpoint format version {version!r}; this td3_rl reads <= {VERSION}")
    payload["path"] = str(path)
    return payload


def load_latest(
    run_dir: str | Path, map_location: str | torch.device = "cpu", *, fallback: bool = True
) -> dict[str, Any]:
    """The newest good checkpoint of a run folder (``payload["path"]`` says which).

    A damaged newest checkpoint is reported in one :class:`CheckpointWarning` and the
    one before is tried, down to the oldest; ``fallback=False`` raises instead.

    Raises:
        FileNotFoundError: the folder does not exist or holds no checkpoint.
        CheckpointError: every checkpoint is damaged or foreign (or the newest, without ``fallback``).
    """
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise FileNotFoundError(f"run folder {run_dir} does not exist")
    files = list_checkpoints(run_dir)
    if not files:
        raise FileNotFoundError(
            f"run folder {run_dir} holds no checkpoint (looked for {checkpoint_dir(run_dir)}/step_*.pt)"
        )
    errors: list[CheckpointError] = []
    for path in reversed(files):
        try:
            payload = load_checkpoint(path, map_location=map_location)
        except CheckpointError as err:
            if not fallback:
                raise
            errors.append(err)
            continue
        for err in errors:
            warnings.warn(
                f"{str(err).split('; delete or move')[0]}; using {path.name} instead", CheckpointWarning, stacklevel=2
            )
        return payload
    if len(errors) == 1:
        raise errors[0]
    raise CheckpointError(f"all {len(errors)} checkpoints of {run_dir} are damaged or foreign; the newest: {errors[0]}")


def find_checkpoint(run_dir: str | Path, which: str | int) -> Path:
    """The checkpoint of ``run_dir`` that ``which`` names: a step (``300``, either kind), a name
    with or without padding and suffix (``step_300``, ``interrupt_step_000000350.pt``) or a path.

    Example:
        >>> import tempfile
        >>> run = tempfile.mkdtemp()
        >>> _ = save_checkpoint(run, {"format": FORMAT, "version": VERSION, "step": 300}, 300)
        >>> find_checkpoint(run, "step_300").name, find_checkpoint(run, 300).name
        ('step_000000300.pt', 'step_000000300.pt')

    Raises:
        FileNotFoundError: no such checkpoint (the message lists the ones there are).
    """
    files = list_checkpoints(run_dir)
    text = str(which).strip()
    candidate = Path(text)
    if candidate.is_file() and checkpoint_step_of(candidate) is not None:
        return candidate
    m = re.fullmatch(r"(interrupt_)?(?:step_)?(\d+)(?:\.pt)?", candidate.name)
    if m:
        step, interrupt = int(m.group(2)), bool(m.group(1))
        matches = [p for p in files if checkpoint_step_of(p) == step and p.name.startswith("interrupt_") == interrupt]
        if not matches and not m.group(1) and not text.startswith("step_"):  # a bare number: either kind
            matches = [p for p in files if checkpoint_step_of(p) == step]
        if matches:
            return matches[0]
    have = ", ".join(p.stem for p in files) or "none"
    raise FileNotFoundError(f"run folder {run_dir} has no checkpoint {text!r} (it has: {have})")


def set_aside_newer(run_dir: str | Path, step: int) -> list[Path]:
    """Move the checkpoints newer than ``step``, and ``best.pt`` when its state is newer (or
    unreadable), to ``checkpoints/abandoned/``: a resume from an older checkpoint starts a new
    branch, which rotation and the best checkpoint must not mix with the old one."""
    newer = [p for p in list_checkpoints(run_dir) if checkpoint_step_of(p) > step]
    best = checkpoint_dir(run_dir) / BEST
    if best.is_file() and not _saved_step(best) <= step:
        newer.append(best)
    moved = []
    for p in newer:
        target = checkpoint_dir(run_dir) / ABANDONED / p.name
        target.parent.mkdir(exist_ok=True)
        target.unlink(missing_ok=True)
        shutil.move(str(p), str(target))
        moved.append(target)
    return moved


def _saved_step(path: Path) -> float:
    """The step a checkpoint file holds (read memory-mapped); infinity when it cannot be read."""
    try:
        return int(torch.load(path, map_location="cpu", weights_only=True, mmap=True)["step"])
    except Exception:  # noqa: BLE001 - damaged or foreign: not a state to keep
        return math.inf


# --------------------------------------------------------------------------- RNG
def rng_state() -> dict[str, Any]:
    """The global RNG states of torch (CPU, and CUDA when in use), numpy and ``random``."""
    kind, keys, pos, has_gauss, cached = np.random.get_state()
    version, internal, gauss = random.getstate()
    # Plain ints and lists: loadable with weights_only=True.
    numpy_state = {"kind": kind, "keys": keys.tolist(), "pos": int(pos), "has_gauss": int(has_gauss)}
    state: dict[str, Any] = {
        "torch": torch.get_rng_state(),
        "numpy": {**numpy_state, "cached": float(cached)},
        "python": {"version": version, "internal": list(internal), "gauss": gauss},
    }
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def set_rng_state(state: dict[str, Any]) -> None:
    """Restore :func:`rng_state` output."""
    torch.set_rng_state(state["torch"])
    n = state["numpy"]
    np.random.set_state((n["kind"], np.asarray(n["keys"], dtype=np.uint32), n["pos"], n["has_gauss"], n["cached"]))
    p = state["python"]
    random.setstate((p["version"], tuple(p["internal"]), p["gauss"]))
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


# --------------------------------------------------------------------------- replay buffer
_TREES = ("_sum_tree", "_min_tree")
_ROWS = "__rows__"  # marks a storage saved without its unwritten rows; holds the capacity


def _map_tensors(tree: Any, fn: Any) -> Any:
    """``fn`` on every tensor of a nested state dict, keeping each mapping's type and
    ``_metadata`` (where a TensorDict state dict keeps its batch size: the capacity)."""
    if isinstance(tree, dict):
        out = type(tree)((k, _map_tensors(v, fn)) for k, v in tree.items())
        if hasattr(tree, "_metadata"):
            out._metadata = copy.deepcopy(tree._metadata)
        return out
    return fn(tree) if isinstance(tree, torch.Tensor) else tree


def buffer_state(buffer: Any) -> dict[str, Any]:
    """``buffer.state_dict()`` in a form ``weights_only`` loading accepts, without unwritten rows.

    A PrioritizedSampler's segment trees (C++ objects) are stored as tensors of their
    leaf values; a storage not full yet as its written rows only.
    """
    state = buffer.state_dict()
    sampler = state.get("_sampler")
    if isinstance(sampler, dict) and any(k in sampler for k in _TREES):
        sampler = dict(sampler)
        index = torch.arange(int(buffer.sampler._max_capacity))
        for key in _TREES:
            if key in sampler and not isinstance(sampler[key], torch.Tensor):
                sampler[key] = {"__leaf_values__": torch.as_tensor(sampler[key][index]).clone()}
        state = {**state, "_sampler": sampler}
    storage = state.get("_storage")
    if isinstance(storage, dict) and isinstance(storage.get("_storage"), (dict, torch.Tensor)):
        rows, capacity = int(storage.get("_len", 0)), int(buffer.storage.max_size)
        if rows < capacity:
            # clone: saving a slice would write the whole tensor it views
            filled = _map_tensors(storage["_storage"], lambda t: t[:rows].clone())
            state = {**state, "_storage": {**storage, "_storage": filled, _ROWS: capacity}}
    return state


def load_buffer_state(buffer: Any, state: dict[str, Any]) -> None:
    """Load :func:`buffer_state` output into a buffer built like the saved one."""
    storage = state.get("_storage")
    if isinstance(storage, dict) and _ROWS in storage:
        capacity = int(storage[_ROWS])

        def pad(t: torch.Tensor) -> torch.Tensor:
            full = t.new_zeros((capacity, *t.shape[1:]))
            full[: t.shape[0]] = t
            return full

        storage = {k: v for k, v in storage.items() if k != _ROWS}
        state = {**state, "_storage": {**storage, "_storage": _map_tensors(storage["_storage"], pad)}}
    sampler = state.get("_sampler")
    if isinstance(sampler, dict) and any(isinstance(sampler.get(k), dict) for k in _TREES):
        sampler = dict(sampler)
        for key in _TREES:
            saved = sampler.get(key)
            if isinstance(saved, dict) and "__leaf_values__" in saved:
                values = saved["__leaf_values__"]
                tree = copy.deepcopy(getattr(buffer.sampler, key))  # a fresh tree of the right kind
                tree[torch.arange(values.numel())] = values
                sampler[key] = tree
        state = {**state, "_sampler": sampler}
    buffer.load_state_dict(state)


# --------------------------------------------------------------------------- payload
def make_payload(
    *,
    step: int,
    config: Any,
    loss_module: torch.nn.Module,
    hook: Any,
    actor: TensorDictModule,
    action_low: torch.Tensor,
    action_high: torch.Tensor,
    obs_dim: int,
    collector: Any | None = None,
    trainer: Any | None = None,
    replay_buffer: Any | None = None,
    env: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """The checkpoint dict of a run; RNG states are taken now.

    Args:
        loss_module, hook: the TD3 loss (online and target networks) and its
            :class:`~td3_rl.trainers.hook.DelayedUpdateHook` (counters, optimizers).
        actor, action_low, action_high, obs_dim: what rebuilds the actor without an env.
        collector, trainer: their frame counters, when given.
        replay_buffer: included when given (exact resume; large).
        env: :func:`td3_rl.envs.state.env_state` output.
    """
    return {
        "format": FORMAT,
        "version": VERSION,
        "step": int(step),
        "config": config.to_dict(),
        "loss": loss_module.state_dict(),
        "hook": hook.state_dict(),
        "collector": None if collector is None else collector.state_dict(),
        "trainer": None
        if trainer is None
        else {"collected_frames": int(trainer.collected_frames), "optim_count": int(trainer._optim_count)},
        "policy": {
            "state_dict": actor.state_dict(),
            "action_low": action_low.detach().cpu(),
            "action_high": action_high.detach().cpu(),
            "obs_dim": int(obs_dim),
        },
        "replay_buffer": None if replay_buffer is None else buffer_state(replay_buffer),
        "env": env,
        "rng": rng_state(),
        "mkl_avx2": mkl_kernels.active(),  # the GEMMs' kernels shape the floats: resume checks them
    }


def env_builder_of(payload: dict[str, Any]) -> str:
    """What built a loaded checkpoint's envs: a ``create_env_fn``'s name, or
    :data:`DEFAULT_ENV_BUILDER` (also for checkpoints older than the field).

    >>> env_builder_of({"policy": {"env_builder": "my_envs.make"}}), env_builder_of({"policy": {}})
    ('my_envs.make', 'td3_rl.make_env')
    """
    return str((payload.get("policy") or {}).get("env_builder", DEFAULT_ENV_BUILDER))
