"""Keep glibc's ``malloc`` from handing freed memory back to the OS on every update.

A TD3 update on CPU allocates and frees a few MiB of activations and gradients
each call. With glibc's default settings, the free at the end of an update can
leave that much free memory at the top of the heap, and glibc *trims* it (gives it
back to the OS with ``brk``); the next update asks for it again and touches every
4 KiB page afresh, one page fault each. Whether this happens depends on the
process's allocation history; in a loop of updates that allocate afresh (an
autograd backward pass, TorchRL's loss) it can cost hundreds of page faults per
update (``benchmarks/bench_update.py`` counts them; figures in docs/benchmarks.md).
td3_rl's own update does not need this setting: its hidden-layer buffers live in
workspaces (:mod:`td3_rl._fast.workspace`) and its activations' backward works in
place. In training the heap does not cycle either, since collection and sampling
sit between the updates.

:func:`tune_malloc` sets two process-wide ``mallopt`` values so that freed memory
stays with the process: ``M_TRIM_THRESHOLD`` (how much free memory at the top of
the heap glibc keeps) and ``M_MMAP_THRESHOLD`` (allocations above this size get
their own ``mmap`` and are unmapped on free). It is opt-in, because it affects the
whole process: the trainer does not call it. The cost is that up to
``trim_threshold_mib`` of freed memory stays in the process's RSS.

Example:
    >>> from td3_rl._fast.allocator import tune_malloc
    >>> import sys
    >>> tune_malloc() == sys.platform.startswith("linux")  # True where glibc is the allocator
    True
"""

from __future__ import annotations

import ctypes
import ctypes.util
import sys

__all__ = ["tune_malloc"]

# mallopt parameter numbers from glibc's <malloc.h>.
_M_TRIM_THRESHOLD = -1
_M_MMAP_THRESHOLD = -3
# glibc refuses M_MMAP_THRESHOLD above HEAP_MAX_SIZE / 2, which is 32 MiB on 64-bit.
_MAX_MMAP_THRESHOLD_MIB = 32


def tune_malloc(trim_threshold_mib: int = 256, mmap_threshold_mib: int = _MAX_MMAP_THRESHOLD_MIB) -> bool:
    """Set glibc's trim and mmap thresholds for this process; return whether both took.

    Args:
        trim_threshold_mib: free memory (MiB) at the top of the heap that glibc keeps
            instead of returning it to the OS. Between 1 and 2047.
        mmap_threshold_mib: allocations at least this large (MiB) get their own
            mapping. Between 1 and 32 (glibc's limit on 64-bit). Large replay storages
            stay above it, so they are still released when freed.

    Returns:
        ``True`` if glibc accepted both values; ``False`` where the C library is not
        glibc (macOS, Windows, musl), in which case nothing changed.

    Raises:
        ValueError: a threshold out of range.
    """
    if not 1 <= trim_threshold_mib <= 2047:  # mallopt takes a C int of bytes
        raise ValueError(f"trim_threshold_mib must be in [1, 2047], got {trim_threshold_mib}")
    if not 1 <= mmap_threshold_mib <= _MAX_MMAP_THRESHOLD_MIB:
        raise ValueError(f"mmap_threshold_mib must be in [1, {_MAX_MMAP_THRESHOLD_MIB}], got {mmap_threshold_mib}")
    mallopt = _glibc_mallopt()
    if mallopt is None:
        return False
    ok_trim = mallopt(_M_TRIM_THRESHOLD, trim_threshold_mib << 20)
    ok_mmap = mallopt(_M_MMAP_THRESHOLD, mmap_threshold_mib << 20)
    return bool(ok_trim) and bool(ok_mmap)


def _glibc_mallopt():
    """glibc's ``mallopt`` as a ctypes function, or ``None`` without glibc."""
    if not sys.platform.startswith("linux"):
        return None
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        if not hasattr(libc, "gnu_get_libc_version"):  # musl has no mallopt thresholds
            return None
        fn = libc.mallopt
    except (OSError, AttributeError):
        return None
    fn.argtypes = [ctypes.c_int, ctypes.c_int]
    fn.restype = ctypes.c_int
    return fn
