"""Per-step cost of collection: td3_rl's TransitionCollector vs TorchRL's Collector vs raw gymnasium.

Same task (HalfCheetahBulletEnv-v0), same 400-300 actor and Gaussian exploration noise,
1 torch thread, no updates: only what a training loop pays per env step to act and
record a transition. Implementations alternate; medians over repeats.

    .venv/bin/python benchmarks/bench_collect.py
    .venv/bin/python benchmarks/bench_collect.py --steps 2000 --repeats 5
"""

from __future__ import annotations

import argparse
import statistics
import time

from td3_rl._fast.mkl_kernels import use_avx2_kernels

use_avx2_kernels()  # before torch loads, as td3-rl does (TD3_RL_MKL_AVX2=off: MKL's own kernels)

import torch  # noqa: E402


def main(argv: list[str] | None = None) -> dict[str, float]:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--task", default="halfcheetah", help="task name (default halfcheetah)")
    p.add_argument("--steps", type=int, default=1000, help="env steps per measurement (default 1000)")
    p.add_argument("--repeats", type=int, default=5, help="alternating repeats (default 5)")
    args = p.parse_args(argv)
    torch.set_num_threads(1)

    import gymnasium as gym
    from tensordict.nn import TensorDictSequential
    from torchrl.collectors import Collector

    from td3_rl import AdditiveGaussianExploration, make_actor, make_env
    from td3_rl._fast.collector import TransitionCollector
    from td3_rl.envs.tasks import resolve_env_id

    probe = make_env(args.task)
    actor = make_actor(probe.action_spec, probe.observation_spec)
    spec = probe.action_spec
    probe.close()

    def ours() -> float:
        env = make_env(args.task, seed=0)
        col = TransitionCollector(
            env, actor, frames_per_batch=50, total_frames=args.steps, exploration_noise=0.1, seed=0
        )
        t = time.perf_counter()
        for _ in col:
            pass
        dt = time.perf_counter() - t
        env.close()
        return dt / args.steps * 1e3

    def torchrl() -> float:
        env = make_env(args.task, seed=0)
        policy = TensorDictSequential(actor, AdditiveGaussianExploration(spec, sigma=0.1))
        col = Collector(env, policy, frames_per_batch=50, total_frames=args.steps)
        t = time.perf_counter()
        for _ in col:
            pass
        dt = time.perf_counter() - t
        col.shutdown()
        return dt / args.steps * 1e3

    def raw() -> float:
        env = gym.make(resolve_env_id(args.task))
        env.reset(seed=0)
        t = time.perf_counter()
        for _ in range(args.steps):
            _, _, term, trunc, _ = env.step(env.action_space.sample())
            if term or trunc:
                env.reset()
        dt = time.perf_counter() - t
        env.close()
        return dt / args.steps * 1e3

    impls = {
        "td3_rl TransitionCollector": ours,
        "torchrl Collector": torchrl,
        "raw gymnasium step (random actions)": raw,
    }
    times: dict[str, list[float]] = {k: [] for k in impls}
    names = list(impls)
    for r in range(args.repeats):
        for name in names[r % len(names) :] + names[: r % len(names)]:
            times[name].append(impls[name]())
    med = {k: statistics.median(v) for k, v in times.items()}
    print(f"{args.task}: ms per env step, median of {args.repeats} x {args.steps} steps, 1 thread")
    print("| implementation | ms / step | td3_rl / this |")
    print("|---|---:|---:|")
    ref = med["td3_rl TransitionCollector"]
    for k in names:
        print(f"| {k} | {med[k]:.3f} | {ref / med[k]:.2f} |")
    return med


if __name__ == "__main__":
    main()
