"""Share of subnormal floats in the Adam moments of td3_rl runs, from their latest checkpoints.

A float32 is subnormal when it is non-zero and smaller in magnitude than 1.2e-38;
many CPUs compute on such values many times more slowly (docs/benchmarks.md, "Subnormal
floats"). With two runs and ``--compare``, also says whether their parameters are
bit-identical (e.g. the same seed with and without ``--no-flush-denormal``). Run::

    .venv/bin/python benchmarks/count_subnormals.py runs/hopper/seed0
    .venv/bin/python benchmarks/count_subnormals.py RUN_A RUN_B --compare
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).parents[1]))
from td3_rl.trainers.checkpoint import load_latest  # noqa: E402

TINY = torch.finfo(torch.float32).tiny


def moment_shares(payload: dict) -> dict[str, tuple[int, int, int]]:
    """``{"critic exp_avg": (subnormal, zero, total), ...}`` over the hook's two optimizers."""
    out: dict[str, tuple[int, int, int]] = {}
    for net in ("critic", "actor"):
        state = payload["hook"][f"{net}_optimizer"]["state"]
        for moment in ("exp_avg", "exp_avg_sq"):
            tensors = [s[moment] for s in state.values() if moment in s]
            sub = sum(int(((t != 0) & (t.abs() < TINY)).sum()) for t in tensors)
            zero = sum(int((t == 0).sum()) for t in tensors)
            out[f"{net} {moment}"] = (sub, zero, sum(t.numel() for t in tensors))
    return out


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("runs", nargs="+", type=Path, help="td3_rl run folders (with checkpoints/)")
    p.add_argument("--compare", action="store_true", help="with two runs: are their parameters bit-identical?")
    args = p.parse_args(argv)
    if args.compare and len(args.runs) != 2:
        p.error("--compare takes exactly two runs")
    payloads = [load_latest(run) for run in args.runs]
    for run, payload in zip(args.runs, payloads):
        print(f"{run} (step {payload['step']}):")
        for name, (sub, zero, total) in moment_shares(payload).items():
            print(
                f"  {name:18s} subnormal {100 * sub / max(total, 1):5.1f}%, zero {100 * zero / max(total, 1):5.1f}% of {total}"
            )
    if args.compare:
        a, b = (pl["loss"] for pl in payloads)
        same = a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
        print(f"parameters (all {len(a)} tensors of the loss, targets included) bit-identical: {same}")


if __name__ == "__main__":
    main()
