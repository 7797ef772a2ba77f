"""Training speed on a machine shared with other work: alone, beside a busy process, beside a second run.

Each implementation trains with ``bench_train.py``'s protocol (HalfCheetahBulletEnv-v0,
400-300, batch 256, one update per env step; the rate over the training steps, in its
own process) in three situations:

* ``alone``: nothing else runs;
* ``busy``: beside one process that keeps a core busy (a Python spin loop, as a
  build, a test suite or a second terminal would);
* ``pair``: two copies of the same implementation at once, as a two-seed sweep
  runs them (their mean rate is reported).

Rows: ``td3_rl`` as the recipes run it (``threads=0``: the thread count chosen while
training), ``td3_rl_2_threads`` (two threads, fixed), and ``sb3`` (Stable-Baselines3,
torch's default threads). Printed: steps/s per situation, each situation's slowdown
against ``alone``, and td3_rl / SB3 per situation. Run::

    .venv/bin/python benchmarks/bench_shared.py
    .venv/bin/python benchmarks/bench_shared.py --steps 1000 --repeats 2
    .venv/bin/python benchmarks/bench_shared.py --only td3_rl sb3 --situations alone busy
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
from bench_train import cpu_description  # noqa: E402

BENCH_TRAIN = Path(__file__).with_name("bench_train.py")
IMPLS = ("td3_rl", "td3_rl_2_threads", "sb3")
SITUATIONS = ("alone", "busy", "pair")
SPIN = "while True: pass"


def child(impl: str, random_steps: int, steps: int) -> subprocess.Popen:
    """Start one ``bench_train.py --child`` measurement (it prints a ``RESULT {json}`` line)."""
    cmd = [sys.executable, str(BENCH_TRAIN), "--child", impl, "--random", str(random_steps), "--steps", str(steps)]
    cmd += ["--buffer", "1000000", "--frames-per-batch", "50"]
    return subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def result(proc: subprocess.Popen, what: str) -> float:
    """The steps/s a finished child reported."""
    out, err = proc.communicate()
    for line in out.splitlines():
        if line.startswith("RESULT "):
            return float(json.loads(line[len("RESULT ") :])["steps_per_s"])
    raise RuntimeError(f"{what} failed:\n{out[-2000:]}\n{err[-4000:]}")


def measure(impl: str, situation: str, random_steps: int, steps: int) -> float:
    """Steps/s of ``impl`` in ``situation`` (the mean of both runs for ``pair``)."""
    spinner = subprocess.Popen([sys.executable, "-c", SPIN]) if situation == "busy" else None
    try:
        procs = [child(impl, random_steps, steps) for _ in range(2 if situation == "pair" else 1)]
        return statistics.mean(result(p, f"{impl} {situation}") for p in procs)
    finally:
        if spinner is not None:
            spinner.kill()
            spinner.wait()


def report(rates: dict[tuple[str, str], list[float]], impls: list[str], situations: list[str]) -> None:
    """The table of medians, slowdowns and the td3_rl / SB3 ratios."""
    med = {key: statistics.median(v) for key, v in rates.items()}
    print(
        "| implementation | "
        + " | ".join(f"{s} steps/s" for s in situations)
        + " | slowdown "
        + ", ".join(s for s in situations if s != "alone")
        + " |"
    )
    print("|---|" + "---:|" * (len(situations) + 1))
    for impl in impls:
        cells = [f"{med[(impl, s)]:.1f}" for s in situations]
        slow = [
            f"{med[(impl, 'alone')] / med[(impl, s)]:.2f}x"
            for s in situations
            if s != "alone" and "alone" in situations
        ]
        print(f"| {impl} | " + " | ".join(cells) + " | " + ", ".join(slow) + " |")
    if "sb3" in impls:
        for impl in (i for i in impls if i != "sb3"):
            ratios = ", ".join(f"{s} {med[(impl, s)] / med[('sb3', s)]:.2f}x" for s in situations)
            print(f"{impl} / sb3: {ratios}")


def main(argv: list[str] | None = None) -> dict[tuple[str, str], list[float]]:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--random", type=int, default=1000, help="untimed uniform-random steps first (default 1000)")
    p.add_argument("--steps", type=int, default=600, help="timed training steps per measurement (default 600)")
    p.add_argument("--repeats", type=int, default=1, help="rounds over every row and situation; medians (default 1)")
    p.add_argument("--only", nargs="+", choices=IMPLS, default=list(IMPLS), help="rows to run (default: all)")
    p.add_argument("--situations", nargs="+", choices=SITUATIONS, default=list(SITUATIONS), help="default: all")
    args = p.parse_args(argv)
    print(f"CPU: {cpu_description()}", flush=True)
    rates: dict[tuple[str, str], list[float]] = {}
    for rep in range(args.repeats):
        for impl in args.only:
            for situation in args.situations:
                rate = measure(impl, situation, args.random, args.steps)
                rates.setdefault((impl, situation), []).append(rate)
                print(f"  repeat {rep + 1}: {impl:17s} {situation:5s} {rate:7.1f} steps/s", flush=True)
    print(
        f"\nHalfCheetahBulletEnv-v0, 400-300, batch 256, UTD 1; {args.random} random + {args.steps} timed steps; "
        f"median of {args.repeats}"
    )
    report(rates, args.only, args.situations)
    return rates


if __name__ == "__main__":
    main()
