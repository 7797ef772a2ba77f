"""Time one replay sample: td3_rl's ``UniformBatchReader`` vs ``TensorDictReplayBuffer.sample()``.

The buffer is the trainer's (``make_replay_buffer``: ``LazyTensorStorage``,
``RandomSampler``) filled with HalfCheetah-shaped transitions as the collector
writes them (obs 26, act 6, reward, terminated / truncated / done, episode
return, step count), batch 256. Both readers draw from the same buffer,
alternating, several repeats; the script prints the median µs per batch of each
and the ratio, and checks that both give the same batch for the same seed. Run:

    .venv/bin/python benchmarks/bench_sample.py
    .venv/bin/python benchmarks/bench_sample.py --filled 1000000 --capacity 1000000 --repeats 9
"""

from __future__ import annotations

import argparse
import statistics
import time
from collections.abc import Callable

from td3_rl._fast.mkl_kernels import use_avx2_kernels

use_avx2_kernels()  # before torch loads, as td3-rl does (TD3_RL_MKL_AVX2=off: MKL's own kernels)

import torch  # noqa: E402
from tensordict import TensorDict  # noqa: E402

from td3_rl._fast.replay_reader import UniformBatchReader  # noqa: E402
from td3_rl.data.replay import make_replay_buffer  # noqa: E402

OBS, ACT = 26, 6


def transitions(n: int, seed: int = 0) -> TensorDict:
    """``n`` random transitions with the collector's keys and dtypes."""
    g = torch.Generator().manual_seed(seed)
    term = torch.rand(n, 1, generator=g) < 0.01
    trunc = torch.rand(n, 1, generator=g) < 0.001
    return TensorDict(
        {
            "observation": torch.randn(n, OBS, generator=g),
            "action": torch.rand(n, ACT, generator=g) * 2 - 1,
            "next": {
                "observation": torch.randn(n, OBS, generator=g),
                "reward": torch.randn(n, 1, generator=g),
                "terminated": term,
                "truncated": trunc,
                "done": term | trunc,
                "episode_reward": torch.randn(n, 1, generator=g),
                "step_count": torch.randint(0, 1000, (n, 1), generator=g),
            },
        },
        [n],
    )


def time_per_call(fn: Callable[[], object], calls: int) -> float:
    """Microseconds per call of ``fn``, over ``calls`` calls."""
    start = time.perf_counter()
    for _ in range(calls):
        fn()
    return (time.perf_counter() - start) / calls * 1e6


def same_batch(rb, read: UniformBatchReader, seed: int = 0) -> bool:
    torch.manual_seed(seed)
    a = read()
    torch.manual_seed(seed)
    b = rb.sample()
    return set(a.keys(True, True)) == set(b.keys(True, True)) and all(
        torch.equal(a.get(k), b.get(k)) for k in b.keys(True, True)
    )


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--capacity", type=int, default=1_000_000, help="buffer capacity (the recipes' default)")
    p.add_argument("--filled", type=int, default=100_000, help="transitions in the buffer")
    p.add_argument("--batch", type=int, default=256)
    p.add_argument("--calls", type=int, default=2000, help="samples per measurement")
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--threads", type=int, default=2)
    args = p.parse_args(argv)
    if not 1 <= args.batch <= args.filled <= args.capacity:
        p.error("need 1 <= --batch <= --filled <= --capacity")
    torch.set_num_threads(args.threads)
    rb = make_replay_buffer(capacity=args.capacity, batch_size=args.batch)
    rb.extend(transitions(args.filled))
    read = UniformBatchReader(rb)
    if not read.is_direct():
        raise SystemExit("the reader does not read this buffer directly: nothing to compare")
    if not same_batch(rb, read):
        raise SystemExit("the reader's batch differs from sample()'s: the comparison would be meaningless")
    rows: dict[str, Callable[[], object]] = {
        "td3_rl UniformBatchReader": read,
        "TensorDictReplayBuffer.sample()": rb.sample,
    }
    for fn in rows.values():  # warm-up
        time_per_call(fn, 100)
    times: dict[str, list[float]] = {name: [] for name in rows}
    for _ in range(args.repeats):
        for name, fn in rows.items():
            times[name].append(time_per_call(fn, args.calls))
    print(
        f"batch {args.batch} from {args.filled} of {args.capacity} transitions, {args.threads} threads, "
        f"{args.repeats} alternating repeats x {args.calls} samples; same batch for the same seed: yes"
    )
    print("| reader | µs / batch (median) | repeats |\n|---|---:|---|")
    med = {name: statistics.median(ts) for name, ts in times.items()}
    for name, ts in times.items():
        print(f"| {name} | {med[name]:.1f} | {', '.join(f'{t:.0f}' for t in ts)} |")
    fast, stock = med["td3_rl UniformBatchReader"], med["TensorDictReplayBuffer.sample()"]
    ratios = [a / b for a, b in zip(times["td3_rl UniformBatchReader"], times["TensorDictReplayBuffer.sample()"])]
    print(f"reader / sample(): {fast / stock:.2f} (per-repeat median {statistics.median(ratios):.2f})")


if __name__ == "__main__":
    main()
