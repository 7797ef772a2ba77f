"""Forward + backward of one stacked layer: the three ways ``td3_rl.modules.networks`` could run it.

Times, in one process, alternating, at tiny sizes (where the per-call overhead shows):

1. ``BatchedLinear`` (``forward(ctx, ...)`` form, what ``ensemble_linear`` uses);
2. ``BatchedLinearVmap`` (the ``setup_context`` form, used only under ``torch.vmap``:
   ``Function.apply`` binds its arguments through ``inspect.signature`` each call);
3. autograd's own ``baddbmm`` (``batched_linear``).

Run::

    .venv/bin/python benchmarks/benchbatched_linear.py
"""

from __future__ import annotations

import argparse
import statistics
import time

from td3_rl._fast.mkl_kernels import use_avx2_kernels

use_avx2_kernels()  # before torch loads, as td3-rl does (TD3_RL_MKL_AVX2=off: MKL's own kernels)

import torch  # noqa: E402

from td3_rl._fast.batched_linear import BatchedLinear, BatchedLinearVmap, batched_linear  # noqa: E402


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--calls", type=int, default=2000, help="forward+backward calls per timed block (default 2000)")
    p.add_argument("--repeats", type=int, default=7, help="alternating repeats; medians reported (default 7)")
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    torch.manual_seed(0)
    h = torch.randn(2, 4, 8, requires_grad=True)
    w = torch.randn(2, 8, 8, requires_grad=True)
    b = torch.randn(2, 8, requires_grad=True)
    impls = {
        "BatchedLinear (forward(ctx) form)": BatchedLinear.apply,
        "BatchedLinearVmap (setup_context form)": BatchedLinearVmap.apply,
        "autograd baddbmm": batched_linear,
    }
    times: dict[str, list[float]] = {k: [] for k in impls}

    def block(fn) -> float:
        start = time.perf_counter()
        for _ in range(args.calls):
            fn(h, w, b).sum().backward()
        return (time.perf_counter() - start) / args.calls * 1e6

    for fn in impls.values():
        block(fn)  # warm-up
    for _ in range(args.repeats):
        for name, fn in impls.items():
            times[name].append(block(fn))
    ref = statistics.median(times["BatchedLinear (forward(ctx) form)"])
    print(
        f"one stacked layer [2, 4, 8] x [2, 8, 8], forward + backward, 1 thread, {args.repeats} repeats x {args.calls} calls"
    )
    print(f"{'implementation':42s} {'us/call':>8s} {'this / first':>13s}")
    for name, ts in times.items():
        med = statistics.median(ts)
        print(f"{name:42s} {med:8.1f} {med / ref:13.2f}")


if __name__ == "__main__":
    main()
