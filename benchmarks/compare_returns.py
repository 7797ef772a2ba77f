"""Two sets of evaluation curves, seed by seed: is the gap between them more than seed noise?

A set is a folder of ``seed<k>.csv`` files (the layout of ``docs/results/<task>/<library>/``)
or of run folders with ``evaluations.csv`` (a sweep). For each set it prints every seed's
last-N average, maximum, final evaluation and mean over the evaluations after the first
``--skip`` (the random phase), and the Table-1 and last-N metrics as ``td3-rl table``
computes them. For each per-seed metric it prints the difference of the means (second set
minus first), Welch's t, and the p-value of an exact two-sided permutation test: the share
of all splits of the pooled seeds into two sets of the same sizes whose difference is at
least as large. With 5 seeds a side there are 252 splits, so p cannot go below 2/252.

    python benchmarks/compare_returns.py docs/results/hopper/td3_rl docs/results/hopper/sb3 \\
        --labels td3_rl SB3 --png docs/results/hopper.png
"""

from __future__ import annotations

import argparse
import itertools
import math
import statistics
import sys
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from td3_rl.cli.results import Curve, draw_group, load_curves, max_average_return

METRICS = ("last", "max", "final", "after_skip")


def load_set(folder: Path) -> list[Curve]:
    """The curves of one set: the runs below it, else its ``seed*.csv`` files.

    Raises:
        FileNotFoundError: the folder holds neither.
    """
    return [c for group in load_curves([folder], key=lambda c: "all").values() for c in group]


def seed_metrics(curve: Curve, last: int = 10, skip: int = 2) -> dict[str, float]:
    """One seed's metrics: ``last`` (mean of its last ``last`` evaluations), ``max``,
    ``final`` and ``after_skip`` (mean of every evaluation after the first ``skip``).

    >>> c = Curve(Path("s"), {}, np.arange(1, 5) * 5000, np.array([0.0, 10, 20, 30]), np.zeros(4))
    >>> seed_metrics(c, last=2, skip=1)
    {'last': 25.0, 'max': 30.0, 'final': 30.0, 'after_skip': 20.0}
    """
    r = curve.returns
    return {
        "last": float(r[-last:].mean()),
        "max": float(r.max()),
        "final": float(r[-1]),
        "after_skip": float(r[skip:].mean()),
    }


def welch_t(x: Sequence[float], y: Sequence[float]) -> float:
    """Welch's t of ``mean(y) - mean(x)`` (sample variances).

    >>> round(welch_t([1.0, 2.0, 3.0], [4.0, 5.0, 6.0]), 3)
    3.674
    """
    se = math.sqrt(statistics.variance(x) / len(x) + statistics.variance(y) / len(y))
    return (statistics.fmean(y) - statistics.fmean(x)) / se if se > 0 else math.inf


def permutation_p(x: Sequence[float], y: Sequence[float]) -> float:
    """Exact two-sided permutation p-value of the difference of means.

    >>> permutation_p([1.0, 2.0, 3.0], [4.0, 5.0, 6.0])  # 2 of the 20 splits are as extreme
    0.1
    >>> permutation_p([1.0, 2.0], [1.0, 2.0])
    1.0
    """
    pool = [*x, *y]
    total = sum(pool)
    observed = abs(statistics.fmean(y) - statistics.fmean(x))
    n, m = len(x), len(y)
    hits = splits = 0
    for chosen in itertools.combinations(range(len(pool)), n):
        first = sum(pool[i] for i in chosen)
        splits += 1
        hits += abs((total - first) / m - first / n) >= observed - 1e-9 * (1 + observed)
    return hits / splits


def compare(first: list[Curve], second: list[Curve], last: int = 10, skip: int = 2) -> dict[str, dict[str, float]]:
    """Per metric: ``diff`` (second minus first), ``t`` (Welch) and ``p`` (permutation)."""
    out = {}
    for k in METRICS:
        x = [seed_metrics(c, last, skip)[k] for c in first]
        y = [seed_metrics(c, last, skip)[k] for c in second]
        out[k] = {"diff": statistics.fmean(y) - statistics.fmean(x), "t": welch_t(x, y), "p": permutation_p(x, y)}
    return out


def plot(sets: dict[str, list[Curve]], png: Path, title: str) -> None:
    """Every seed's curve (thin) and each set's mean ± std across seeds, in one panel."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(6.0, 3.9), layout="constrained")
    FigureCanvasAgg(fig)
    ax = fig.subplots()
    for color, (label, curves) in zip(("C0", "C1", "C2", "C3"), sets.items()):
        draw_group(ax, curves, color=color, label=f"{label} (mean of {len(curves)} seeds)")
    ax.set(title=title, xlabel="environment steps", ylabel="evaluation return")
    ax.grid(alpha=0.3)
    ax.legend(loc="upper left", fontsize="small")
    png.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(png, dpi=110)


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0], formatter_class=argparse.ArgumentDefaultsHelpFormatter
    )
    p.add_argument("first", type=Path, help="Folder of the first set (seed<k>.csv files or run folders).")
    p.add_argument("second", type=Path, help="Folder of the second set.")
    p.add_argument("--labels", nargs=2, default=None, metavar=("FIRST", "SECOND"), help="Names (default: folders).")
    p.add_argument("--last", type=int, default=10, help="Evaluations per seed in the last-N metric.")
    p.add_argument("--skip", type=int, default=2, help="First evaluations left out of the after-skip mean.")
    p.add_argument("--png", type=Path, help="Write the curves here.")
    p.add_argument("--title", default="", help="Plot title.")
    args = p.parse_args(argv)
    labels = args.labels or [args.first.name, args.second.name]
    try:
        sets = {label: load_set(folder) for label, folder in zip(labels, (args.first, args.second))}
    except FileNotFoundError as err:
        p.error(str(err))
    for label, curves in sets.items():
        if len(curves) < 2:
            p.error(f"{label} has {len(curves)} seed(s): a comparison needs at least 2 per set")
        table1 = max_average_return(curves)
        per_seed = [seed_metrics(c, args.last, args.skip) for c in curves]
        lasts = np.array([m["last"] for m in per_seed])
        print(
            f"{label}: {len(curves)} seeds; Table-1 {table1[0]:.1f} ± {table1[1]:.1f} at {table1[2]}, "
            f"last-{args.last} {lasts.mean():.1f} ± {lasts.std():.1f}"
        )
        for k in METRICS:
            print(f"  {k:>10}: " + " ".join(f"{m[k]:8.1f}" for m in per_seed))
    print(f"{labels[1]} minus {labels[0]} (means over seeds; ± above are population stds):")
    for k, r in compare(*sets.values(), last=args.last, skip=args.skip).items():
        print(f"  {k:>10}: {r['diff']:+8.1f}   Welch t {r['t']:5.2f}   permutation p {r['p']:.3f}")
    if args.png is not None:
        plot(sets, args.png, args.title)
        print(f"wrote {args.png}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
