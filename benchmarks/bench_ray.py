"""What running a sweep on Ray costs against the local pool (docs/ray.md).

Runs the same one-seed ``td3-rl sweep`` (Pendulum-v1, 20k steps by default, the
same ``--threads`` on both sides) with ``--backend local`` and ``--backend ray``
(a fresh local Ray instance each time, ``--cpus-per-run`` = the threads),
alternating the two ``--repeats`` times, each as its own process into a fresh
sweep folder, and reports medians:

* training: from the run's ``config.json`` (written once the trainer is built) to
  its final checkpoint (the last write of a run), the same span on both backends;
  its ratio is Ray's per-step overhead (Ray's processes and the trial's
  polling of ``evaluations.csv`` beside the training);
* outside training: the command's wall time minus that span (interpreter and
  imports, starting Ray and Tune, the training's own start, shutdown); the
  difference is Ray's start-up cost.

Measure on a quiet machine: another process on the same cores moves both numbers
more than Ray does.

Run::

    .venv/bin/python benchmarks/bench_ray.py                        # 20k steps, 3 repeats
    .venv/bin/python benchmarks/bench_ray.py --total-steps 2000 --repeats 1 -- --hidden-sizes 64 64
"""

from __future__ import annotations

import argparse
import json
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from td3_rl.cli.options import parse_int

BACKENDS = ("local", "ray")


def run_once(backend: str, folder: Path, total_steps: int, threads: int, extra: list[str]) -> dict[str, float]:
    """One ``td3-rl sweep`` of seed 0 in its own process; its wall time and training span."""
    sweep_dir = folder / backend
    argv = [sys.executable, "-m", "td3_rl.cli", "sweep", "--task", "Pendulum-v1", "--seeds", "0"]
    argv += ["--total-steps", str(total_steps), "--threads", str(threads), "--sweep-dir", str(sweep_dir)]
    argv += ["--backend", backend] + (["--cpus-per-run", str(threads)] if backend == "ray" else []) + extra
    start = time.perf_counter()
    proc = subprocess.run(argv, capture_output=True, text=True)
    wall = time.perf_counter() - start
    if proc.returncode != 0:
        raise SystemExit(f"{backend} sweep failed (exit {proc.returncode}):\n{proc.stdout}{proc.stderr}")
    run = sweep_dir / "seed0"
    final = run / "checkpoints" / f"step_{total_steps:09d}.pt"
    training = (final.stat().st_mtime_ns - (run / "config.json").stat().st_mtime_ns) / 1e9
    shutil.rmtree(sweep_dir)
    return {"wall_s": wall, "training_s": training, "outside_s": wall - training}


def measure(total_steps: int, repeats: int, threads: int, extra: list[str]) -> dict[str, Any]:
    """Alternate the backends ``repeats`` times; medians per backend and Ray's costs."""
    samples: dict[str, list[dict[str, float]]] = {b: [] for b in BACKENDS}
    with tempfile.TemporaryDirectory(prefix="bench_ray_") as tmp:
        for i in range(repeats):
            for backend in BACKENDS if i % 2 == 0 else BACKENDS[::-1]:
                sample = run_once(backend, Path(tmp), total_steps, threads, extra)
                samples[backend].append(sample)
                print(
                    f"repeat {i + 1}/{repeats} {backend:5s}: wall {sample['wall_s']:.1f} s, "
                    f"training {sample['training_s']:.1f} s",
                    flush=True,
                )
    med = {b: {k: statistics.median(s[k] for s in samples[b]) for k in samples[b][0]} for b in BACKENDS}
    return {
        "total_steps": total_steps,
        "repeats": repeats,
        "threads": threads,
        "median": med,
        "startup_s": med["ray"]["outside_s"] - med["local"]["outside_s"],
        "per_step_overhead": med["ray"]["training_s"] / med["local"]["training_s"] - 1.0,
        "samples": samples,
    }


def table(result: dict[str, Any]) -> str:
    """The markdown table of docs/ray.md."""
    steps, med = result["total_steps"], result["median"]
    lines = [
        "| backend | wall (s) | training (s) | outside training (s) | steps/s in training |",
        "|---|---|---|---|---|",
    ]
    for b in BACKENDS:
        m = med[b]
        lines.append(
            f"| {b} | {m['wall_s']:.1f} | {m['training_s']:.1f} | {m['outside_s']:.1f} | "
            f"{steps / m['training_s']:.0f} |"
        )
    lines.append("")
    lines.append(
        f"Ray's start-up cost: {result['startup_s']:+.1f} s; per-step overhead: "
        f"{100 * result['per_step_overhead']:+.2f}% (medians of {result['repeats']}, {steps} steps, "
        f"{result['threads']} thread(s))"
    )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--total-steps", type=parse_int, default=20_000, help="Steps per run (default: 20000).")
    parser.add_argument("--repeats", type=parse_int, default=3, help="Runs per backend, alternating (default: 3).")
    parser.add_argument(
        "--threads",
        type=parse_int,
        default=1,
        help="Torch threads of the run, and its --cpus-per-run on Ray (default: 1).",
    )
    parser.add_argument("--json", type=Path, help="Also write the samples and medians here.")
    parser.add_argument("extra", nargs="*", help="More td3-rl sweep options, after --.")
    args = parser.parse_args(argv)
    if args.repeats < 1:
        parser.error("--repeats must be >= 1")
    result = measure(args.total_steps, args.repeats, args.threads, list(args.extra))
    print(table(result))
    if args.json:
        args.json.write_text(json.dumps(result, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
