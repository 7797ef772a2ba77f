"""Where one td3_rl update spends its time: the torch profiler over ``bench_update``'s td3_rl step.

Prints the operators sorted by self CPU time and their shares grouped as in
docs/benchmarks.md ("Where the time goes"). Run::

    .venv/bin/python benchmarks/profile_update.py            # 2 threads, 30 warm-up + 20 profiled updates
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from td3_rl._fast.mkl_kernels import use_avx2_kernels

use_avx2_kernels()  # before torch loads, as td3-rl does (TD3_RL_MKL_AVX2=off: MKL's own kernels)

import torch  # noqa: E402
from torch.profiler import ProfilerActivity, profile  # noqa: E402

sys.path.insert(0, str(Path(__file__).parent))
from bench_update import make_batches, td3_rl_update  # noqa: E402

GROUPS = {
    "GEMMs": ("aten::bmm", "aten::baddbmm", "aten::addmm", "aten::mm"),
    "ReLU forward and backward": ("aten::clamp_min", "aten::threshold_backward", "aten::relu"),
    "Adam": ("aten::_fused_adam_", "Optimizer.step#LeanAdam.step", "Optimizer.zero_grad#LeanAdam.zero_grad"),
    "copies": ("aten::copy_",),
    "BatchedLinear Python": ("BatchedLinear", "BatchedLinearBackward"),
}


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--warmup", type=int, default=30)
    p.add_argument("--updates", type=int, default=20)
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    step = td3_rl_update((400, 300), 1e-3)
    batches = make_batches(16, 256)
    for i in range(args.warmup):
        step(batches[i % len(batches)])
    with profile(activities=[ProfilerActivity.CPU]) as prof:
        for i in range(args.updates):
            step(batches[i % len(batches)])
    events = prof.key_averages()
    total = sum(e.self_cpu_time_total for e in events)
    print(events.table(sort_by="self_cpu_time_total", row_limit=25))
    print(f"{args.updates} updates, {total / args.updates / 1e3:.2f} ms of self CPU time each (profiler included)")
    grouped = 0.0
    for name, keys in GROUPS.items():
        t = sum(e.self_cpu_time_total for e in events if e.key in keys)
        grouped += t
        print(f"{name:28s} {100 * t / total:5.1f}%")
    print(f"{'the rest':28s} {100 * (total - grouped) / total:5.1f}%")


if __name__ == "__main__":
    main()
