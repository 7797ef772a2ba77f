"""Where a td3_rl training step spends its time, phase by phase.

Runs ``bench_train.py``'s td3_rl setting (HalfCheetahBulletEnv-v0, 400-300, batch
256, one update per env step, 2 threads) through ``build_trainer`` and times each
phase with ``perf_counter`` wrappers on the trainer's own pieces:

* collection: ``TransitionCollector.collect`` (policy, noise, PyBullet steps);
* replay: ``extend`` of each collected batch and the read of each training batch
  (``UniformBatchReader``, which falls back to ``sample()``);
* the update (``DelayedUpdateHook.step``), split into the critic and actor losses
  (with hand-written gradients, the default, each loss call makes its gradients
  too; with ``--autograd`` the backward passes are in "the rest"), the two
  optimizer steps, the soft update, and the rest of the step (finiteness checks);
* the Trainer's own work: everything else in the timed window (its loop, hooks,
  logging of the batch).

Only the training steps after the random warm-up are timed. Shares of the window
are printed (ratios within one run, as every figure on docs/benchmarks.md). Run::

    .venv/bin/python benchmarks/profile_train.py
    .venv/bin/python benchmarks/profile_train.py --steps 6000
    .venv/bin/python benchmarks/profile_train.py --steps 6000 --no-flush   # PyTorch's default
    .venv/bin/python benchmarks/profile_train.py --steps 6000 --compare-flush   # both, alternating
    .venv/bin/python benchmarks/profile_train.py --autograd                    # manual_grads=False
    .venv/bin/python benchmarks/profile_train.py --compare-grads --repeats 3    # hand-written vs autograd
    .venv/bin/python benchmarks/profile_train.py --compare-omp-wait --repeats 3 # libgomp's wait policies
    .venv/bin/python benchmarks/profile_train.py --steps 6000 --interleave-grads   # both in one run, batch by batch
    .venv/bin/python benchmarks/profile_train.py --steps 6000 --interleave-sample  # the two replay readers, likewise
    .venv/bin/python benchmarks/profile_train.py --steps 6000 --interleave-adam    # LeanAdam and stock fused Adam

``--interleave-grads`` switches the hook between hand-written gradients and autograd
at every collected batch of one training run (both give the same parameters, so the
run is the same) and times the updates of each: an A/B test at the same moment,
on the same data, that the VM's drift between processes cannot bias.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import tempfile
import time
from collections import defaultdict
from collections.abc import Callable
from pathlib import Path
from typing import Any

from td3_rl._fast.mkl_kernels import use_avx2_kernels

use_avx2_kernels()  # before torch loads, as td3-rl does (TD3_RL_MKL_AVX2=off: MKL's own kernels)

import torch  # noqa: E402

from td3_rl._fast import manual_update  # noqa: E402

sys.path.insert(0, str(Path(__file__).parent))
from bench_train import child_result  # noqa: E402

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

        timed.__wrapped_by_profile__ = fn  # so a second profile in this process wraps the original
        return timed


def profile(
    random_steps: int,
    steps: int,
    buffer: int,
    threads: int,
    flush_denormal: bool = True,
    manual_grads: bool = True,
    interleave_grads: bool = False,
    interleave_sample: bool = False,
    interleave_adam: bool = False,
) -> tuple[PhaseTimer, float, int]:
    """Train once; return the timer, the timed window's seconds and its env steps."""
    from td3_rl import TD3Config
    from td3_rl.trainers.training import build_trainer

    timer = PhaseTimer()
    window: dict[str, float] = {}
    with tempfile.TemporaryDirectory() as tmp:
        cfg = TD3Config(
            task="halfcheetah",
            total_steps=random_steps + steps,
            init_random_steps=random_steps,
            batch_size=BATCH,
            hidden_sizes=HIDDEN,
            buffer_size=buffer,
            eval_every=0,
            eval_episodes=1,
            checkpoint_every=0,
            progress=False,
            run_dir=str(Path(tmp) / "run"),
            threads=threads,
            flush_denormal=flush_denormal,
            manual_grads=manual_grads,
        )
        trainer = build_trainer(cfg)
        run = trainer.td3
        hook, loss, rb, col = run.hook, run.loss, run.replay_buffer, run.collector
        col.collect = timer.wrap("collection", col.collect)
        rb.extend = timer.wrap("replay extend", rb.extend)
        reader = run.batch_reader  # the trainer's training batches (its fallback is rb.sample)
        if interleave_sample:  # each reader under its own name
            reads = {
                "UniformBatchReader": timer.wrap("replay sample, UniformBatchReader", reader.sample),
                "sample()": timer.wrap("replay sample, sample()", rb.sample),
            }
            use = {"reader": "UniformBatchReader"}
            reader.sample = lambda: reads[use["reader"]]()
        else:
            reader.sample = timer.wrap("replay sample", reader.sample)
        if interleave_grads:  # the updates of each path under their own name
            timed = {mode: timer.wrap(f"update, {mode}", hook.step) for mode in ("hand-written gradients", "autograd")}
            hook.step = lambda *a, **k: timed["autograd" if hook.manual_grads is False else "hand-written gradients"](
                *a, **k
            )
        else:
            hook.step = timer.wrap("update", hook.step)
        loss.value_loss = timer.wrap("update: critic loss forward", loss.value_loss)
        loss.actor_loss = timer.wrap("update: actor loss forward", loss.actor_loss)
        for name in ("value", "actor"):  # the hook looks these up at every step
            fn = getattr(manual_update, f"{name}_loss_with_grads")
            setattr(
                manual_update,
                f"{name}_loss_with_grads",
                timer.wrap(
                    f"update: {'critic' if name == 'value' else 'actor'} loss and its gradients (hand-written)",
                    getattr(fn, "__wrapped_by_profile__", fn),
                ),
            )
        adam = {"path": "LeanAdam"}
        if interleave_adam:
            # Torch wraps Adam.step with the step hooks and a profiler range when the first Adam
            # is built: then Adam.step is what Adam(fused=True) runs.
            torch.optim.Adam([torch.zeros(1, requires_grad=True)])
        for opt, name in ((hook.critic_optimizer, "critic"), (hook.actor_optimizer, "actor")):
            if interleave_adam:  # both optimizers' steps of each path under its own name
                # The stock step updates the same state tensors, so both paths give the same parameters.
                stock = torch.optim.Adam.step.__get__(opt)
                paths = {
                    "LeanAdam": timer.wrap("Adam, LeanAdam", opt.step),
                    "stock fused Adam": timer.wrap("Adam, stock fused Adam", stock),
                }
                opt.step = lambda *a, _paths=paths, **k: _paths[adam["path"]](*a, **k)
            else:
                opt.step = timer.wrap(f"update: {name} Adam", opt.step)
        hook.target_updater.step = timer.wrap("update: soft update", hook.target_updater.step)

        def mark(batch: Any) -> None:  # after a batch is collected, before its updates
            # Window: from the first training batch's mark to the last batch's, i.e. the
            # collection of batches 2..K and the updates of batches 1..K-1 (equal counts).
            frames, now = int(trainer.collected_frames), time.perf_counter()
            if interleave_grads:  # the next batch's updates use the other path
                hook.manual_grads = None if hook.manual_grads is False else False
            if interleave_sample:  # and the other reader
                use["reader"] = "sample()" if use["reader"] == "UniformBatchReader" else "UniformBatchReader"
            if interleave_adam:  # and the other optimizer path
                adam["path"] = "stock fused Adam" if adam["path"] == "LeanAdam" else "LeanAdam"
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


def phase_ms(timer: PhaseTimer, elapsed: float, steps: int) -> dict[str, float]:
    """Milliseconds per env step of each phase, the window's total under ``"total"``."""
    parts = {k: v for k, v in timer.seconds.items() if k.startswith("update: ")}
    top = {k: v for k, v in timer.seconds.items() if not k.startswith("update: ")}
    top["Trainer loop and hooks (the rest)"] = elapsed - sum(top.values())
    parts["update: backward passes and the rest"] = timer.seconds["update"] - sum(parts.values())
    return {k: 1e3 * v / steps for k, v in {**top, **parts, "total": elapsed}.items()}


# The settings --compare-* alternate: (child flag, label, environment) for the default first.
# libgomp reads OMP_WAIT_POLICY once, at start-up: how its idle threads wait between parallel
# regions (spin a while, the default; spin always; sleep at once).
COMPARISONS = {
    "flush": (("", "flushed", {}), ("--no-flush", "computed (PyTorch's default)", {})),
    "grads": (("", "hand-written gradients", {}), ("--autograd", "autograd", {})),
    "omp-wait": (
        ("", "libgomp's default wait", {}),
        ("", "OMP_WAIT_POLICY=ACTIVE", {"OMP_WAIT_POLICY": "ACTIVE"}),
        ("", "OMP_WAIT_POLICY=PASSIVE", {"OMP_WAIT_POLICY": "PASSIVE"}),
    ),
}


def _child_ms(args: argparse.Namespace, flag: str, env: dict[str, str]) -> dict[str, float]:
    cmd = [
        sys.executable,
        __file__,
        "--json",
        "--random",
        str(args.random),
        "--steps",
        str(args.steps),
        "--buffer",
        str(args.buffer),
        "--threads",
        str(args.threads),
    ] + ([flag] if flag else [])
    return child_result(cmd, "profile child", env={**os.environ, **env})


def compare(args: argparse.Namespace, what: str) -> None:
    """Each setting of ``what`` in fresh processes, in turn (reversed every other repeat),
    ``--repeats`` times; medians, and ratios to the first setting."""
    settings = COMPARISONS[what]
    runs: dict[int, list[dict[str, float]]] = {i: [] for i in range(len(settings))}
    for r in range(args.repeats):
        for i in runs if r % 2 == 0 else reversed(runs):
            flag, label, env = settings[i]
            runs[i].append(_child_ms(args, flag, env))
            print(f"  repeat {r + 1}, {label}: {1e3 / runs[i][-1]['total']:.1f} steps/s", flush=True)
    names = list(dict.fromkeys(n for ms in runs.values() for n in ms[0]))  # phases of any setting
    med = {i: {n: statistics.median(m.get(n, 0.0) for m in ms) for n in names} for i, ms in runs.items()}
    labels = [label for _, label, _ in settings]
    print(
        f"HalfCheetahBulletEnv-v0, hidden {HIDDEN}, batch {BATCH}, {args.threads} threads, "
        f"{args.steps} steps after {args.random} random; median of {args.repeats}"
    )
    print(
        "| phase | "
        + " | ".join(f"ms / env step, {x}" for x in labels)
        + "".join(f" | {x} / first" for x in labels[1:])
        + " |"
    )
    print("|---|" + "---:|" * (2 * len(labels) - 1))
    for name in names:
        a = med[0][name]
        ratios = [f"{med[i][name] / a:.2f}" if a > 0 and med[i][name] > 0 else "-" for i in range(1, len(labels))]
        print(
            f"| {name} | " + " | ".join(f"{med[i][name]:.3f}" for i in runs) + "".join(f" | {x}" for x in ratios) + " |"
        )
    for i in range(1, len(labels)):  # whole steps: the per-repeat ratios of the rates, this / first
        per = [first["total"] / this["total"] for this, first in zip(runs[i], runs[0])]
        print(
            f"steps/s, {labels[i]} / {labels[0]}: per repeat "
            + ", ".join(f"{x:.3f}" for x in per)
            + f"; median {statistics.median(per):.3f}"
        )


# What --interleave-* alternates batch by batch: (profile() keyword, what switches, the two timed names).
INTERLEAVED = {
    "grads": ("interleave_grads", "the gradient path", ("update, hand-written gradients", "update, autograd")),
    "sample": (
        "interleave_sample",
        "the replay reader (both draw the same batch)",
        ("replay sample, UniformBatchReader", "replay sample, sample()"),
    ),
    "adam": (
        "interleave_adam",
        "the optimizer step (both update the same state)",
        ("Adam, LeanAdam", "Adam, stock fused Adam"),
    ),
}


def _setting(timed_name: str) -> str:
    return timed_name.split(", ", 1)[1]  # "update, autograd" -> "autograd"


def interleave(args: argparse.Namespace, what: str) -> None:
    """Both settings of ``what`` in one run, switched at every batch; time per call of each."""
    keyword, switched, names = INTERLEAVED[what]
    torch.manual_seed(0)
    timer, elapsed, n = profile(args.random, args.steps, args.buffer, args.threads, **{keyword: True})
    per_call = {k: 1e3 * timer.seconds[k] / timer.calls[k] for k in names}
    step_ms = 1e3 * elapsed / n
    print(
        f"HalfCheetahBulletEnv-v0, hidden {HIDDEN}, batch {BATCH}, {args.threads} threads, "
        f"{args.steps} steps after {args.random} random, {switched} switched at every batch; "
        f"a training step took {step_ms:.3f} ms"
    )
    print("| setting | calls | ms / call |\n|---|---:|---:|")
    for k in names:
        print(f"| {_setting(k)} | {timer.calls[k]} | {per_call[k]:.3f} |")
    first, second = (per_call[k] for k in names)
    print(
        f"{_setting(names[0])} / {_setting(names[1])}: {first / second:.3f}; the difference is "
        f"{100 * (second - first) / step_ms:.1f}% of a training step"
    )


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--random", type=int, default=1000, help="untimed uniform-random warm-up steps (default 1000)")
    p.add_argument(
        "--steps",
        type=int,
        default=2000,
        help="training steps (default 2000; the first batch's collection and the last batch's updates are untimed)",
    )
    p.add_argument("--buffer", type=int, default=1_000_000, help="replay capacity (default 1M)")
    p.add_argument("--threads", type=int, default=2, help="torch threads (default 2)")
    p.add_argument(
        "--no-flush", action="store_true", help="flush_denormal=False: compute on subnormal floats (PyTorch's default)"
    )
    p.add_argument(
        "--autograd",
        action="store_true",
        help="manual_grads=False: autograd's backward instead of the hand-written one",
    )
    p.add_argument(
        "--compare-flush",
        action="store_true",
        help="run both flush settings in fresh processes, alternating, and print the ratios",
    )
    p.add_argument(
        "--compare-grads",
        action="store_true",
        help="the same for hand-written gradients (the default) against autograd",
    )
    p.add_argument(
        "--compare-omp-wait",
        action="store_true",
        help="the same for libgomp's wait policy: its default, OMP_WAIT_POLICY=ACTIVE and PASSIVE",
    )
    p.add_argument(
        "--interleave-grads",
        action="store_true",
        help="one run, switching between hand-written gradients and autograd at every batch; "
        "prints the ms per update of each",
    )
    p.add_argument(
        "--interleave-sample",
        action="store_true",
        help="one run, switching between td3_rl's UniformBatchReader and the buffer's sample() at "
        "every batch (the same batches); prints the µs per batch of each",
    )
    p.add_argument(
        "--interleave-adam",
        action="store_true",
        help="one run, switching both optimizers between LeanAdam's short path and stock fused Adam's "
        "step at every batch; prints the ms per optimizer step of each",
    )
    p.add_argument("--repeats", type=int, default=3, help="repeats of a --compare-* (default 3)")
    p.add_argument("--json", action="store_true", help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.steps < 100:
        p.error("--steps must be at least 100 (two collection batches of 50)")
    compared = [w for w in COMPARISONS if getattr(args, f"compare_{w.replace('-', '_')}")]
    if len(compared) > 1:
        p.error("choose one --compare-* at a time")
    if compared:
        return compare(args, compared[0])
    chosen = [w for w in INTERLEAVED if getattr(args, f"interleave_{w}")]
    if len(chosen) > 1:
        p.error("choose one --interleave-* at a time")
    if chosen:
        return interleave(args, chosen[0])
    torch.manual_seed(0)
    timer, elapsed, n = profile(
        args.random,
        args.steps,
        args.buffer,
        args.threads,
        flush_denormal=not args.no_flush,
        manual_grads=not args.autograd,
    )
    ms = phase_ms(timer, elapsed, n)
    if args.json:
        print("RESULT " + json.dumps(ms), flush=True)
        return
    print(
        f"HalfCheetahBulletEnv-v0, hidden {HIDDEN}, batch {BATCH}, {args.threads} threads, "
        f"subnormals {'computed' if args.no_flush else 'flushed'}, "
        f"{'autograd' if args.autograd else 'hand-written gradients'}: "
        f"{n} timed env steps, {n / elapsed:.1f} steps/s (profiling wrappers included)"
    )
    print("| phase | ms / env step | share |")
    print("|---|---:|---:|")
    total = ms.pop("total")
    for name, v in ms.items():
        print(f"| {name} | {v:.3f} | {100 * v / total:.1f}% |")


if __name__ == "__main__":
    main()
