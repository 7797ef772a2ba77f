"""Flush subnormal floats to zero on every thread torch computes with.

Why: Adam's first moment of a weight that stops getting gradient (an inactive ReLU
unit) decays by ``beta1`` per step and spends about 150 steps in float32's
subnormal range (below 1.2e-38) before it reaches 0. Many CPUs (x86 among them)
compute on subnormals many times more slowly than on normal floats, and in a TD3
run a large share of Adam's first moments is subnormal at any time
(``benchmarks/count_subnormals.py`` counts them; docs/benchmarks.md, "Subnormal floats").
Flushing them changes no weight: a step of ``lr * m / (sqrt(v) + eps)`` with
``|m| < 1.2e-38`` lies far below any weight's rounding step (``tests/test_optim.py``).

Why not just ``torch.set_flush_denormal(True)``: it sets the FTZ/DAZ bits of the
calling thread, and threads inherit them only when they are created. The OpenMP
workers that already run torch's kernels keep computing subnormals, so a kernel
split over threads flushes on one part of a tensor and not on the other.
:func:`set_flush_denormal` also runs the setting on each thread of the OpenMP team
(GNU OpenMP, the runtime of torch's Linux wheels), through ``GOMP_parallel``.

Example:
    >>> import torch
    >>> from td3_rl._fast.denormal import set_flush_denormal
    >>> n = set_flush_denormal(True)
    >>> (torch.tensor([1e-30]) * torch.tensor([1e-10])).item() == 0.0 or n == 0  # 1e-40 is subnormal
    True
    >>> _ = set_flush_denormal(False)
    >>> (torch.tensor([1e-30]) * torch.tensor([1e-10])).item() > 0.0
    True
"""

from __future__ import annotations

import ctypes
import functools
import os
import threading

import torch

__all__ = ["set_flush_denormal"]

_TEAM_FN = ctypes.CFUNCTYPE(None, ctypes.c_void_p)


@functools.lru_cache(maxsize=1)
def _gnu_openmp() -> ctypes.CDLL | None:
    """The GNU OpenMP runtime already loaded into this process (torch's), or None."""
    try:
        with open("/proc/self/maps") as maps:
            paths = sorted({line.split()[-1] for line in maps if "libgomp" in line and "/" in line})
    except OSError:  # not Linux
        return None
    for path in paths:
        if not os.path.basename(path).startswith("libgomp"):
            continue
        try:
            lib = ctypes.CDLL(path)  # already mapped: the same instance, the same thread pool
        except OSError:
            continue
        if hasattr(lib, "GOMP_parallel"):
            lib.GOMP_parallel.argtypes = [_TEAM_FN, ctypes.c_void_p, ctypes.c_uint, ctypes.c_uint]
            lib.GOMP_parallel.restype = None
            return lib
    return None


def set_flush_denormal(enabled: bool = True) -> int:
    """Turn flush-to-zero (FTZ/DAZ) on or off for this thread and torch's OpenMP threads.

    Threads created later by this thread (a larger ``torch.set_num_threads``)
    inherit the setting.

    Args:
        enabled: flush subnormals to zero (True) or compute them (False, PyTorch's
            default).

    Returns:
        The number of threads set: ``torch.get_num_threads()`` where the OpenMP
        team could be reached, 1 where only this thread could (another OpenMP
        runtime, not Linux, or one thread), 0 where the CPU cannot flush
        subnormals (then nothing changed).
    """
    if not torch.set_flush_denormal(bool(enabled)):
        return 0
    n = torch.get_num_threads()
    lib = _gnu_openmp()
    if lib is None or n <= 1:
        return 1
    done: set[int] = set()
    lock = threading.Lock()

    @_TEAM_FN
    def on_each_thread(_: int | None) -> None:  # runs on every team thread, this one included
        torch.set_flush_denormal(bool(enabled))
        with lock:
            done.add(threading.get_native_id())

    lib.GOMP_parallel(on_each_thread, None, n, 0)
    return len(done)
