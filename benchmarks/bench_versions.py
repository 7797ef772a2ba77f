"""Two versions of td3_rl side by side: does a change cost training speed?

Runs the td3_rl measurement children of ``bench_train.py`` (training-phase env
steps/s, threads fixed at 2) and ``bench_update.py`` (ms per update) under two
interpreters, the baseline's and this one's, in alternating order every repeat, and
prints the medians and the ratio current / baseline. Both use this checkout's
benchmark scripts, so only the package differs. An interpreter's td3_rl is whatever
it imports: a virtual environment with the other checkout installed, or one whose
``.pth`` file puts that checkout first. The paths are printed first, so a mix-up
shows.

The 2-thread row is used because a version without the thread governor cannot run
the default ``threads=0``; both versions then run the same kernels.

Run::

    .venv/bin/python benchmarks/bench_versions.py --baseline /path/to/old-venv/bin/python
    .venv/bin/python benchmarks/bench_versions.py --baseline OLD_PY --repeats 5 --steps 3000
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent


def package_path(python: str) -> str:
    """Where ``python`` imports td3_rl from (run outside the repository, so its cwd does not decide)."""
    code = "import td3_rl; print(td3_rl.__file__)"
    return subprocess.run([python, "-c", code], capture_output=True, text=True, cwd="/", check=True).stdout.strip()


def result_line(cmd: list[str]) -> dict:
    """Run one measurement process and return the JSON of its ``RESULT`` line."""
    proc = subprocess.run(cmd, capture_output=True, text=True)
    for line in reversed(proc.stdout.splitlines()):
        if line.startswith("RESULT "):
            return json.loads(line[len("RESULT ") :])
    raise RuntimeError(f"{' '.join(cmd)} failed (exit {proc.returncode}):\n{proc.stderr[-3000:]}")


def train_rate(python: str, args: argparse.Namespace) -> float:
    """Training-phase env steps/s of one whole ``bench_train.py`` child."""
    cmd = [python, str(HERE / "bench_train.py"), "--child", "td3_rl_2_threads", "--random", str(args.random)]
    cmd += ["--steps", str(args.steps), "--buffer", str(args.buffer), "--frames-per-batch", "50"]
    return result_line(cmd)["steps_per_s"]


def update_ms(python: str, args: argparse.Namespace) -> float:
    """Milliseconds per update of one ``bench_update.py`` child (2 threads, batch 256)."""
    cmd = [python, str(HERE / "bench_update.py"), "--child", "td3_rl", "--threads", "2"]
    cmd += ["--updates", str(args.updates), "--warmup", "30"]
    return result_line(cmd)["ms"]


def ratio_summary(name: str, current: list[float], baseline: list[float], higher_is_better: bool) -> str:
    """One line: both medians, and current/baseline as a speed ratio (> 1: current is faster).

    Example:
        >>> ratio_summary("update ms", [5.0, 5.2], [5.0, 5.4], higher_is_better=False)
        'update ms: current 5.10, baseline 5.20, speed current/baseline 1.020 (per repeat 1.000, 1.038)'
    """
    cur, base = statistics.median(current), statistics.median(baseline)
    ratios = [c / b if higher_is_better else b / c for c, b in zip(current, baseline)]
    per = ", ".join(f"{r:.3f}" for r in ratios)
    speed = cur / base if higher_is_better else base / cur
    return f"{name}: current {cur:.2f}, baseline {base:.2f}, speed current/baseline {speed:.3f} (per repeat {per})"


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--baseline", required=True, metavar="PYTHON", help="interpreter whose td3_rl is the baseline")
    p.add_argument("--current", default=sys.executable, metavar="PYTHON", help="default: this interpreter")
    p.add_argument("--repeats", type=int, default=3, help="alternating repeats; medians reported (default 3)")
    p.add_argument("--random", type=int, default=1000, help="untimed random steps per training run (default 1000)")
    p.add_argument("--steps", type=int, default=2000, help="timed training steps per run (default 2000)")
    p.add_argument("--buffer", type=int, default=1_000_000, help="replay capacity (default 1M)")
    p.add_argument("--updates", type=int, default=200, help="timed updates per update measurement (default 200)")
    args = p.parse_args(argv)
    versions = {"baseline": args.baseline, "current": args.current}
    for name, python in versions.items():
        print(f"{name}: {python} imports {package_path(python)}", flush=True)
    rates: dict[str, list[float]] = {name: [] for name in versions}
    ms: dict[str, list[float]] = {name: [] for name in versions}
    for r in range(args.repeats):
        order = list(versions) if r % 2 == 0 else list(reversed(versions))
        for name in order:
            rates[name].append(train_rate(versions[name], args))
            ms[name].append(update_ms(versions[name], args))
            print(f"repeat {r + 1} {name}: {rates[name][-1]:.1f} steps/s, {ms[name][-1]:.2f} ms/update", flush=True)
    print(ratio_summary("training steps/s", rates["current"], rates["baseline"], higher_is_better=True))
    print(ratio_summary("update ms", ms["current"], ms["baseline"], higher_is_better=False))


if __name__ == "__main__":
    main()
