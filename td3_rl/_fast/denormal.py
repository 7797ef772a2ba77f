"""Flush subnormal floats to zero on every thread torch computes with.

Adam's first moment of a weight without gradient decays through float32's subnormal
range, on which many CPUs compute far more slowly; flushing it changes no weight.
``torch.set_flush_denormal`` sets only the calling thread (threads inherit it when
created), so :func:`set_flush_denormal` also runs it on each thread of the GNU OpenMP
team through ``GOMP_parallel``.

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

    Returns the number of threads set: the team's where reachable, 1 where only this
    thread's, 0 where the CPU cannot flush subnormals (nothing changed).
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
