"""bench_cpu: the update's GEMMs are found, and every backend computes the same product."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[2] / "benchmarks"
sys.path.insert(0, str(ROOT))
spec = importlib.util.spec_from_file_location("bench_cpu", ROOT / "bench_cpu.py")
bench_cpu = importlib.util.module_from_spec(spec)
spec.loader.exec_module(bench_cpu)


def test_the_update_gemms_are_recorded_with_their_calls_per_update():
    threads = torch.get_num_threads()
    try:
        calls = bench_cpu.update_gemms(updates=2)
    finally:
        torch.set_num_threads(threads)
    assert calls and all(op in bench_cpu.GEMM_OPS for op, _ in calls)
    shapes = {s for _, shapes in calls for s in shapes}
    assert (256, 400) in shapes or any(256 in s and 400 in s for s in shapes)  # the protocol's batch and width
    assert 20 <= sum(calls.values()) <= 200


def test_every_backend_computes_the_same_product():
    for op, shapes in [
        ("aten::addmm", ((300,), (256, 400), (400, 300))),
        ("aten::bmm", ((2, 256, 400), (2, 400, 300))),
    ]:
        a, b, bias = bench_cpu._operands(op, shapes)
        want = (a @ b + (bias if bias is not None else 0)).numpy()
        for name, fn in bench_cpu.backends(a, b, bias).items():
            got = np.asarray(fn())
            if name == "openblas" and bias is not None:
                got = got + bias.numpy()  # numpy's matmul has no bias term; only the product is timed
            assert np.allclose(got, want, rtol=1e-4, atol=1e-3), name


def test_the_nominal_peak_counts_fma_lanes():
    peak = bench_cpu.nominal_peak()
    assert peak is None or peak > 1.0
    assert bench_cpu.flops(torch.zeros(2, 256, 400), torch.zeros(2, 400, 300)) == 2.0 * 2 * 256 * 400 * 300
