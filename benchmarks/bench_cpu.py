"""Where a TD3 update's matrix products stand on this CPU: each GEMM backend, each thread count.

The GEMMs of one td3_rl update are recorded with the torch profiler (their shapes
and how often each runs in an update: the protocol's sizes, 400-300, batch 256,
obs 26, act 6), then each shape is timed alone with every CPU matrix-product
backend this install offers:

* ``mkl``: torch's ``addmm``/``bmm``, which its x86 wheels route to Intel MKL for
  float32 (what td3_rl and every peer runs), on the kernels ``td3-rl`` chooses
  (``td3_rl/_fast/mkl_kernels.py``; ``TD3_RL_MKL_AVX2=off`` for MKL's own);
* ``onednn``: the same product through oneDNN (``torch.ops.mkldnn._linear_pointwise``,
  the kernel ``torch.compile``'s CPU backend calls);
* ``openblas``: numpy's ``matmul``, which numpy's wheels route to OpenBLAS.

Each at 1 and 2 threads, reported in GFLOP/s and as a share of the ceiling of
this CPU: a large square float32 GEMM with every core (the best this machine's
cores deliver with MKL), printed first with the CPU's model and vector extensions.
A last table weights each backend by how often the update runs each shape: the
update's GEMM milliseconds per backend. Run::

    .venv/bin/python benchmarks/bench_cpu.py
    .venv/bin/python benchmarks/bench_cpu.py --repeats 5 --threads 1 2
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from collections import Counter
from collections.abc import Callable
from pathlib import Path

from td3_rl._fast.mkl_kernels import status, use_avx2_kernels

use_avx2_kernels()  # before torch loads, as td3-rl does (TD3_RL_MKL_AVX2=off: MKL's own kernels)

import numpy as np  # noqa: E402
import torch  # noqa: E402
from torch.profiler import ProfilerActivity, profile  # noqa: E402

sys.path.insert(0, str(Path(__file__).parent))
from bench_update import make_batches, td3_rl_update  # noqa: E402

GEMM_OPS = ("aten::addmm", "aten::mm", "aten::bmm", "aten::baddbmm")


def cpu_description() -> str:
    """``"AMD EPYC, 2 cores, AVX2 (no AVX-512, no AMX)"``: the model and its vector extensions."""
    model, flags = "unknown CPU", set()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            key, _, value = line.partition(":")
            if key.strip() == "model name" and model == "unknown CPU":
                model = value.strip()
            elif key.strip() == "flags" and not flags:
                flags = set(value.split())
    except OSError:
        pass
    have = [name for flag, name in (("avx2", "AVX2"), ("avx512f", "AVX-512"), ("amx_tile", "AMX")) if flag in flags]
    lack = [name for flag, name in (("avx512f", "AVX-512"), ("amx_tile", "AMX")) if flag not in flags]
    ext = ", ".join(have) or "no AVX2"
    return f"{model}, {os.cpu_count()} cores, {ext}" + (f" (no {', no '.join(lack)})" if lack else "")


def nominal_peak() -> float | None:
    """Float32 GFLOP/s of every core at its listed clock: 2 FMA pipes x lanes x 2 flops per cycle.

    Lanes: 16 with AVX-512, 8 with AVX2 and FMA; ``None`` where the clock or the flags are unknown.
    """
    mhz, flags = None, set()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            key, _, value = line.partition(":")
            if key.strip() == "cpu MHz" and mhz is None:
                mhz = float(value)
            elif key.strip() == "flags" and not flags:
                flags = set(value.split())
    except (OSError, ValueError):
        return None
    lanes = 16 if "avx512f" in flags else 8 if {"avx2", "fma"} <= flags else 0
    if not mhz or not lanes:
        return None
    return (os.cpu_count() or 1) * mhz / 1e3 * 2 * lanes * 2


def update_gemms(updates: int = 4) -> Counter:
    """``{(op, shapes): calls per update}`` of td3_rl's update at the protocol's sizes."""
    step = td3_rl_update((400, 300), 1e-3)
    batches = make_batches(updates + 4, 256)
    for b in batches[:4]:
        step(b)
    with profile(activities=[ProfilerActivity.CPU], record_shapes=True) as prof:
        for b in batches[4:]:
            step(b)
    calls: Counter = Counter()
    for evt in prof.events():
        if evt.name in GEMM_OPS:
            shapes = tuple(tuple(s) for s in evt.input_shapes if s)
            calls[(evt.name, shapes)] += 1
    return Counter({key: n / updates for key, n in calls.items()})


def _operands(op: str, shapes: tuple) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
    """Random operands ``(a, b, bias)`` of one recorded GEMM (``a @ b (+ bias)``)."""
    if op in ("aten::addmm", "aten::baddbmm"):
        bias_shape, a_shape, b_shape = shapes[:3]
        return torch.randn(a_shape), torch.randn(b_shape), torch.randn(bias_shape)
    a_shape, b_shape = shapes[:2]
    return torch.randn(a_shape), torch.randn(b_shape), None


def backends(a: torch.Tensor, b: torch.Tensor, bias: torch.Tensor | None) -> dict[str, Callable[[], object]]:
    """The same product ``a @ b (+ bias)`` through each backend."""
    out: dict[str, Callable[[], object]] = {}
    if a.dim() == 2:
        out["mkl"] = (lambda: torch.addmm(bias, a, b)) if bias is not None else (lambda: torch.mm(a, b))
        w = b.t().contiguous()  # oneDNN's linear takes the weight as [out, in]
        out["onednn"] = lambda: torch.ops.mkldnn._linear_pointwise(a, w, bias, "none", [], "")
    else:
        out["mkl"] = (lambda: torch.baddbmm(bias, a, b)) if bias is not None else (lambda: torch.bmm(a, b))
    an, bn = a.numpy(), b.numpy()
    out["openblas"] = lambda: np.matmul(an, bn)
    return out


def seconds_per_call(fn: Callable[[], object], min_time: float = 0.05) -> float:
    """Median over 5 blocks of the time of one call (each block at least ``min_time``)."""
    fn()
    n, t = 1, 0.0
    while t < min_time:
        n *= 2
        t0 = time.perf_counter()
        for _ in range(n):
            fn()
        t = time.perf_counter() - t0
    blocks = []
    for _ in range(5):
        t0 = time.perf_counter()
        for _ in range(n):
            fn()
        blocks.append((time.perf_counter() - t0) / n)
    return statistics.median(blocks)


def set_threads(n: int) -> None:
    """The thread count of torch's kernels and of numpy's OpenBLAS, together."""
    torch.set_num_threads(n)
    # Without threadpoolctl OpenBLAS keeps every core, and its "1 thread" column would be false.
    from threadpoolctl import threadpool_limits

    threadpool_limits(n, user_api="blas")


def ceiling(threads: int, size: int = 2048) -> float:
    """GFLOP/s of a ``size``-cubed float32 MKL GEMM: what the cores deliver on a large product."""
    set_threads(threads)
    a, b = torch.randn(size, size), torch.randn(size, size)
    return 2 * size**3 / seconds_per_call(lambda: torch.mm(a, b), 0.2) / 1e9


def flops(a: torch.Tensor, b: torch.Tensor) -> float:
    """Floating-point operations of ``a @ b`` (multiply and add)."""
    return 2.0 * a.shape[:-1].numel() * a.shape[-1] * b.shape[-1]


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--threads", type=int, nargs="+", default=[1, 2], help="thread counts to time (default 1 2)")
    args = p.parse_args(argv)
    try:
        import threadpoolctl  # noqa: F401 - checked before minutes of timing
    except ImportError:
        p.error("the OpenBLAS columns need threadpoolctl to set its thread count: pip install -e '.[bench]'")
    print(f"CPU: {cpu_description()}; torch {torch.__version__}, numpy {np.__version__}")
    print(f"the mkl columns: {status()}")
    peak = {n: ceiling(n) for n in args.threads}
    print("ceiling (2048^3 float32 MKL GEMM): " + ", ".join(f"{n} thread(s) {g:.0f} GFLOP/s" for n, g in peak.items()))
    top = max(peak.values())
    nominal = nominal_peak()
    if nominal:
        print(
            f"nominal peak of all cores at the listed clock: {nominal:.0f} GFLOP/s (the ceiling is {100 * top / nominal:.0f}% of it)"
        )
    set_threads(max(args.threads))
    calls = update_gemms()
    print(
        f"\nthe update's GEMMs: {sum(calls.values()):.1f} calls per update, {len(calls)} shapes; GFLOP/s (share of {top:.0f})"
    )
    names = ("mkl", "onednn", "openblas")
    print("| op | shapes | calls/update | " + " | ".join(f"{b} {n}t" for n in args.threads for b in names) + " |")
    print("|---|---|---:|" + "---:|" * (len(names) * len(args.threads)))
    ms: dict[tuple[str, int], float] = {}
    for (op, shapes), per_update in sorted(calls.items(), key=lambda kv: -kv[1]):
        a, b, bias = _operands(op, shapes)
        cells = []
        for n in args.threads:
            set_threads(n)
            fns = backends(a, b, bias)
            s_mkl = 0.0
            for name in names:
                if name not in fns:  # counted at MKL's time in the per-update totals
                    ms[(name, n)] = ms.get((name, n), 0.0) + 1e3 * s_mkl * per_update
                    cells.append("–")
                    continue
                s = seconds_per_call(fns[name])
                if name == "mkl":
                    s_mkl = s
                ms[(name, n)] = ms.get((name, n), 0.0) + 1e3 * s * per_update
                g = flops(a, b) / s / 1e9
                cells.append(f"{g:.0f} ({100 * g / top:.0f}%)")
        shape_text = " ".join("x".join(map(str, s)) for s in shapes)
        print(f"| {op[6:]} | {shape_text} | {per_update:g} | " + " | ".join(cells) + " |")
    print("\nthe update's GEMMs in ms per update (bmm rows counted as MKL where a backend has none):")
    for n in args.threads:
        print(f"  {n} thread(s): " + ", ".join(f"{b} {ms.get((b, n), float('nan')):.2f}" for b in names))


if __name__ == "__main__":
    main()
