"""MKL's AVX2 kernels on AVX2 CPUs that are not Intel's (AMD EPYC, Ryzen).

torch's x86 wheels carry Intel MKL for float32 GEMMs. MKL picks its kernels by the CPU's
vendor, and on other vendors' CPUs it runs a slower generic path even where the CPU has
AVX2 and FMA. MKL asks one internal function, ``mkl_serv_intel_cpu_true``, which torch's
``libtorch_cpu.so`` exports and calls through its symbol table; a one-line library that
defines it, loaded into the process's global scope before torch, takes its place. MKL's
strict reproducibility mode (``MKL_CBWR=AVX2,STRICT``) then keeps every GEMM's result the
same at every thread count, which the thread governor needs.

This must happen before torch is first imported, so only the training app does it: the
``td3-rl`` command, recipes and sweep workers call :func:`use_avx2_kernels` first. The library
is compiled once with the system C compiler and kept in the user's cache folder; without a
compiler, on Intel CPUs, off Linux x86-64, or with ``TD3_RL_MKL_AVX2=off``, nothing changes.
Results differ from MKL's own path by float rounding, so a run reproduces byte for byte under
the same setting.

Example:
    >>> said = use_avx2_kernels()  # where td3_rl.cli loaded first, the AVX2 kernels are in place
    >>> said == status() and active() == said.startswith("MKL's AVX2 kernels")
    True
"""

from __future__ import annotations

import ctypes
import hashlib
import os
import platform
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

__all__ = ["ENV", "SYMBOL", "active", "setting_problem", "status", "use_avx2_kernels", "wanted"]

ENV = "TD3_RL_MKL_AVX2"  # "auto" (the default) or "off"
SYMBOL = "mkl_serv_intel_cpu_true"  # private to MKL; tests/test_private_apis.py checks torch still exports it
_SOURCE = f"int {SYMBOL}(void) {{ return 1; }}\n"
_state: dict[str, object] = {"active": False, "status": "not tried"}


def wanted(cpuinfo: str | None = None, machine: str | None = None, setting: str | None = None) -> str | None:
    """Why MKL's own dispatch stays (a reason), or None where the AVX2 kernels should run.

    Example:
        >>> wanted("vendor_id : AuthenticAMD\\nflags : fpu avx2 fma\\n", "x86_64", "auto") is None
        True
        >>> wanted("vendor_id : GenuineIntel\\nflags : avx2 fma\\n", "x86_64", "auto")
        'an Intel CPU: MKL picks its own kernels'
    """
    setting = _setting() if setting is None else setting.strip().lower()
    if setting != "auto":
        return f"{ENV}=off" if setting == "off" else _bad_setting(setting)
    if not sys.platform.startswith("linux") or (machine or platform.machine()) != "x86_64":
        return "not Linux on x86-64"
    if cpuinfo is None:
        try:
            cpuinfo = Path("/proc/cpuinfo").read_text(errors="replace")
        except OSError:
            return "no /proc/cpuinfo"
    fields = dict(
        (k.strip(), v.strip()) for k, _, v in (line.partition(":") for line in cpuinfo.splitlines()[:64]) if v
    )
    if fields.get("vendor_id") == "GenuineIntel":
        return "an Intel CPU: MKL picks its own kernels"
    if not {"avx2", "fma"} <= set(fields.get("flags", "").split()):
        return "the CPU lacks AVX2 or FMA"
    return None


def setting_problem() -> str | None:
    """Why :data:`ENV`'s value is not one this module knows (None: unset, ``auto`` or ``off``).

    Example:
        >>> os.environ[ENV] = "of"
        >>> setting_problem()
        "TD3_RL_MKL_AVX2='of' must be 'auto' (the default) or 'off'"
        >>> del os.environ[ENV]
    """
    setting = _setting()
    return None if setting in ("auto", "off") else _bad_setting(setting)


def _setting() -> str:
    return os.environ.get(ENV, "auto").strip().lower()


def _bad_setting(setting: str) -> str:
    return f"{ENV}={setting!r} must be 'auto' (the default) or 'off'"


def _library() -> Path | None:
    """The compiled one-function library, built on first use into the cache folder."""
    cache = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "td3_rl"
    path = cache / f"mkl_avx2_{hashlib.sha256(_SOURCE.encode()).hexdigest()[:12]}.so"
    if path.is_file():
        return path
    compiler = shutil.which("cc") or shutil.which("gcc")
    if compiler is None:
        return None
    try:
        cache.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryDirectory(dir=cache) as tmp:
            src, out = Path(tmp) / "shim.c", Path(tmp) / "shim.so"
            src.write_text(_SOURCE)
            subprocess.run(
                [compiler, "-shared", "-fPIC", "-O2", "-o", str(out), str(src)], check=True, capture_output=True
            )
            os.replace(out, path)  # atomic: a concurrent process sees the whole file or none
    except (OSError, subprocess.CalledProcessError):
        return None
    return path


def use_avx2_kernels() -> str:
    """Make MKL run its AVX2 kernels where :func:`wanted` allows; returns what was done, in words.

    Only effective before torch is imported; a second call returns the first one's status.
    """
    if _state["status"] != "not tried":
        return str(_state["status"])
    reason = wanted()
    if reason is None and "torch" in sys.modules:
        reason = "torch was imported first"
    library = _library() if reason is None else None
    if reason is None and library is None:
        reason = "no C compiler to build the library (or the cache folder is not writable)"
    if reason is None:
        try:
            ctypes.CDLL(str(library), mode=os.RTLD_GLOBAL | os.RTLD_NOW)
        except OSError as err:
            reason = f"the library did not load ({err})"
    if reason is None:
        os.environ.setdefault("MKL_CBWR", "AVX2,STRICT")  # read by MKL at its first call
        _state.update(active=True, status="MKL's AVX2 kernels (vendor check bypassed), strict reproducibility")
    else:
        _state["status"] = f"MKL's own kernels: {reason}"
    return str(_state["status"])


def active() -> bool:
    """Whether :func:`use_avx2_kernels` put the AVX2 kernels in place in this process."""
    return bool(_state["active"])


def status() -> str:
    """What :func:`use_avx2_kernels` did in this process, in words."""
    return str(_state["status"])
