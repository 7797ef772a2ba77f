"""What a run needs of this machine: a device that exists, and memory or disk for its
networks and buffer (:meth:`~td3_rl.trainers.config.TD3Config.validate` runs both checks last)."""

from __future__ import annotations

import os
import shutil
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from td3_rl.trainers.config import TD3Config

__all__ = ["check_memory", "device_problem"]


def _size(n: float) -> str:
    for unit in ("B", "KB", "MB", "GB", "TB"):
        if n < 1000:
            return f"{n:.3g} {unit}"
        n /= 1000
    return f"{n:.3g} PB"


def _physical_memory() -> int | None:
    try:
        return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (AttributeError, OSError, ValueError):  # pragma: no cover (not POSIX)
        return None


def _free_disk(path: Path) -> int | None:
    try:
        path = path.absolute()
        while not path.exists() and path != path.parent:
            path = path.parent
        return shutil.disk_usage(path).free
    except OSError:
        return None


def device_problem(device: str) -> str | None:
    """Why ``device`` cannot hold the networks here (``None``: it can)."""
    import torch

    try:
        dev = torch.device(device)
    except (RuntimeError, TypeError, ValueError):
        return f"device must be cpu, cuda, cuda:N or mps, got {device!r}"
    if dev.type == "cpu":
        return None
    if dev.type == "cuda":
        if not torch.cuda.is_available():
            return f"device {device!r} was asked for, but this machine has no usable CUDA GPU (use --device cpu)"
        count = torch.cuda.device_count()
        if dev.index is not None and dev.index >= count:
            return (
                f"device {device!r} does not exist: this machine has {count} CUDA GPU(s) (cuda:0 to cuda:{count - 1})"
            )
        return None
    if dev.type == "mps":
        ok = getattr(torch.backends, "mps", None) is not None and torch.backends.mps.is_available()
        return None if ok else f"device {device!r} was asked for, but MPS is not available here (use --device cpu)"
    return f"device must be cpu, cuda, cuda:N or mps, got {device!r}"


def check_memory(cfg: TD3Config) -> None:
    """Raise ``ValueError`` when the networks or the replay buffer cannot fit at the least they
    would take (input and output layers aside)."""
    widths = [int(h) for h in cfg.hidden_sizes]
    nets = 1 + cfg.num_critics  # the actor and the critics
    # Each network: weights, targets, gradients and two Adam moments, in float32.
    weights = sum(a * b for a, b in zip(widths, widths[1:])) + sum(widths)
    network_bytes = 4 * nets * (5 * weights + cfg.batch_size * sum(widths))
    # A transition holds at least an observation, the next one, an action and a reward.
    buffer_bytes = 16 * (cfg.buffer_size + cfg.frames_per_batch)
    memory = _physical_memory()
    if cfg.device.startswith("cuda"):
        import torch

        index = torch.device(cfg.device).index or 0
        device_memory, where = torch.cuda.get_device_properties(index).total_memory, f"GPU {cfg.device}"
    else:
        device_memory, where = memory, "this machine"
    if device_memory is not None and network_bytes > device_memory:
        raise ValueError(
            f"hidden_sizes {tuple(widths)} with {cfg.num_critics} critic(s) and batch_size {cfg.batch_size} "
            f"need at least {_size(network_bytes)} for the networks, their targets, gradients and Adam "
            f"moments; {where} has {_size(device_memory)}"
        )
    if cfg.buffer_storage == "memmap":
        disk = _free_disk(cfg.resolved_run_dir)
        if disk is not None and buffer_bytes > disk:
            raise ValueError(
                f"buffer_size {cfg.buffer_size} needs at least {_size(buffer_bytes)} on disk "
                f"(16 bytes or more per transition); {cfg.resolved_run_dir} has {_size(disk)} free"
            )
    elif memory is not None and buffer_bytes > memory:
        raise ValueError(
            f"buffer_size {cfg.buffer_size} (with frames_per_batch {cfg.frames_per_batch}) needs at least "
            f"{_size(buffer_bytes)} of memory (16 bytes or more per transition); this machine has {_size(memory)}"
        )
