"""Where a td3_rl training step spends its time, phase by phase.

Runs ``bench_train.py``'s td3_rl setting (HalfCheetahBulletEnv-v0, 400-300, batch
256, one update per env step, 2 threads) through ``build_trainer`` and times each
phase with ``perf_counter`` wrappers on the trainer's own pieces:

* collection: ``TransitionCollector.collect`` (policy, noise, PyBullet steps);
* replay: ``extend`` of each collected batch and ``sample`` of each training batch;
* the update (``DelayedUpdateHook.step``), split into the critic and actor loss
  forwards, the two optimizer steps, the soft update, and the rest of the step
  (backward passes, finiteness checks);
* the Trainer's own work: everything else in the timed window (its loop, hooks,
  logging of the batch).

Only the training steps after the random warm-up are timed. Shares of the window
are printed (ratios within one run, as every figure on docs/benchmarks.md). Run::

    .venv/bin/python benchmarks/profile_train.py
    .venv/bin/python benchmarks/profile_train.py --steps 4000 --buffer 1000000
"""

from __future__ import annotations

import argparse
import tempfile
import time
from collections import defaultdict
from pathlib import Path
from typing import Any, Callable

import torch

HIDDEN = (400, 300)
BATCH = 256


class PhaseTimer:
    """Accumulates wall time per named phase while ``active``.

    Example:
        >>> t = PhaseTimer(); t.active = True
        >>> f = t.wrap("double", lambda x: 2 * x)
        >>> f(3), t.calls["double"]
        (6, 1)
    """

    def __init__(self) -> None:
        self.seconds: dict[str, float] = defaultdict(float)
        self.calls: dict[str, int] = defaultdict(int)
        self.active = False

    def wrap(self, name: str, fn: Callable[..., Any]) -> Callable[..., Any]:
        def timed(*args: Any, **kwargs: Any) -> Any:
            if not self.active:
                return fn(*args, **kwargs)
            start = time.perf_counter()
            try:
                return fn(*args, **kwargs)
            finally:
                self.seconds[name] += time.perf_counter() - start
                self.calls[name] += 1

        return timed


def profile(random_steps: int, steps: int, buffer: int, threads: int) -> tuple[PhaseTimer, float, int]:
    """Train once; return the timer, the timed window's seconds and its env steps."""
    from td3_rl import TD3Config
    from td3_rl.training import build_trainer

    timer = PhaseTimer()
    window: dict[str, float] = {}
    with tempfile.TemporaryDirectory() as tmp:
        cfg = TD3Config(
            task="halfcheetah", total_steps=random_steps + steps, init_random_steps=random_steps,
            batch_size=BATCH, hidden_sizes=HIDDEN, buffer_size=buffer, eval_every=0, eval_episodes=1,
            checkpoint_every=0, progress=False, run_dir=str(Path(tmp) / "run"), threads=threads,
        )
        trainer = build_trainer(cfg)
        run = trainer.td3
        hook, loss, rb, col = run.hook, run.loss, run.replay_buffer, run.collector
        col.collect = timer.wrap("collection", col.collect)
        rb.extend = timer.wrap("replay extend", rb.extend)
        rb.sample = timer.wrap("replay sample", rb.sample)
        hook.step = timer.wrap("update", hook.step)
        loss.value_loss = timer.wrap("update: critic loss forward", loss.value_loss)
        loss.actor_loss = timer.wrap("update: actor loss forward", loss.actor_loss)
        hook.critic_optimizer.step = timer.wrap("update: critic Adam", hook.critic_optimizer.step)
        hook.actor_optimizer.step = timer.wrap("update: actor Adam", hook.actor_optimizer.step)
        hook.target_updater.step = timer.wrap("update: soft update", hook.target_updater.step)

        def mark(batch: Any) -> None:  # after a batch is collected, before its updates
            # Window: from the first training batch's mark to the last batch's, i.e. the
            # collection of batches 2..K and the updates of batches 1..K-1 (equal counts).
            frames, now = int(trainer.collected_frames), time.perf_counter()
            if frames > random_steps and not timer.active and "start" not in window:
                timer.active, window["start"], window["frames"] = True, now, frames
            elif frames >= random_steps + steps and timer.active:
                timer.active, window["end"], window["end_frames"] = False, now, frames

        trainer.register_op("pre_steps_log", mark)
        trainer.train()
        elapsed = window["end"] - window["start"]
        timed_steps = window["end_frames"] - window["frames"]
        run.eval_env.close()
    return timer, elapsed, timed_steps


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--random", type=int, default=1000, help="untimed uniform-random warm-up steps (default 1000)")
    p.add_argument("--steps", type=int, default=2000, help="training steps (default 2000; the first batch's collection and the last batch's updates are untimed)")
    p.add_argument("--buffer", type=int, default=1_000_000, help="replay capacity (default 1M)")
    p.add_argument("--threads", type=int, default=2, help="torch threads (default 2)")
    p.add_argument("--flush-denormal", action="store_true", help="torch.set_flush_denormal(True) first")
    args = p.parse_args(argv)
    if args.steps < 100:
        p.error("--steps must be at least 100 (two collection batches of 50)")
    torch.manual_seed(0)
    if args.flush_denormal and not torch.set_flush_denormal(True):
        raise SystemExit("--flush-denormal: this CPU does not support flushing subnormals")
    timer, elapsed, n = profile(args.random, args.steps, args.buffer, args.threads)
    parts = {k: v for k, v in timer.seconds.items() if k.startswith("update: ")}
    top = {k: v for k, v in timer.seconds.items() if not k.startswith("update: ")}
    top["Trainer loop and hooks (the rest)"] = elapsed - sum(top.values())
    parts["update: backward passes and the rest"] = timer.seconds["update"] - sum(parts.values())
    print(f"HalfCheetahBulletEnv-v0, hidden {HIDDEN}, batch {BATCH}, {args.threads} threads: "
          f"{n} timed env steps, {n / elapsed:.1f} steps/s (profiling wrappers included)")
    print("| phase | ms / env step | share |")
    print("|---|---:|---:|")
    for name, sec in [*top.items(), *parts.items()]:
        print(f"| {name} | {1e3 * sec / n:.3f} | {100 * sec / elapsed:.1f}% |")


if __name__ == "__main__":
    main()
