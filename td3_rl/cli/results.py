"""Learning curves of finished or running runs: load, aggregate, tabulate, plot.

A run folder holds ``config.json`` and ``evaluations.csv`` (columns
``step,mean_return,std_return``: one row per periodic deterministic evaluation).
Runs are grouped by a config field (the task by default) and aggregated across
seeds the way the TD3 paper reports them:

* Table 1 ("max average return"): at every evaluation point take the mean return
  across seeds; report the maximum over points, with the std across seeds there.
* Table 2 ("last 10"): each seed's mean over its last 10 evaluations; report the
  mean and std of that across seeds.

Stds across seeds are population stds (``ddof=0``), as ``numpy.std``.

Example:
    >>> import tempfile, json, pathlib
    >>> root = pathlib.Path(tempfile.mkdtemp())
    >>> for seed, offset in enumerate([0.0, 10.0]):
    ...     run = root / f"seed{seed}"
    ...     run.mkdir()
    ...     _ = (run / "config.json").write_text(json.dumps({"task": "hopper", "seed": seed}))
    ...     rows = "".join(f"{s},{r + offset},1.0\\n" for s, r in [(0, 5), (5000, 30), (10000, 20)])
    ...     _ = (run / "evaluations.csv").write_text("step,mean_return,std_return\\n" + rows)
    >>> row = summarize([root])[0]
    >>> row["task"], row["runs"], row["max_mean"], row["max_std"], row["max_step"]
    ('hopper', 2, 35.0, 5.0, 5000)
    >>> print(markdown_table([row]))
    | task | runs | steps | max avg return | step of max | last-10 avg return |
    |---|---|---|---|---|---|
    | hopper | 2 | 10000 | 35.0 ± 5.0 | 5000 | 23.3 ± 5.0 |
"""

from __future__ import annotations

import csv
import json
import warnings
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

__all__ = [
    "EVALUATIONS_FILE",
    "Curve",
    "find_runs",
    "load_curve",
    "load_curves",
    "aggregate",
    "max_average_return",
    "last_evaluations_return",
    "summarize",
    "per_seed_rows",
    "per_seed_columns",
    "markdown_table",
    "plot_runs",
    "make_figure",
]

EVALUATIONS_FILE = "evaluations.csv"


@dataclass(frozen=True)
class Curve:
    """The evaluation curve of one run.

    Attributes:
        run_dir: the run folder.
        config: the run's ``config.json`` as a dict (empty if missing).
        steps: env steps of each evaluation (int array, increasing).
        returns: mean evaluation return at each step.
        stds: std of the episode returns within each evaluation.
    """

    run_dir: Path
    config: dict[str, Any]
    steps: np.ndarray = field(repr=False)
    returns: np.ndarray = field(repr=False)
    stds: np.ndarray = field(repr=False)

    @property
    def task(self) -> str:
        """The task from the config, or the folder name when there is no config."""
        return str(self.config.get("task", self.run_dir.name))


def find_runs(paths: Iterable[str | Path]) -> list[Path]:
    """Expand paths into runs: a folder with ``evaluations.csv`` is a run; any other
    folder stands for the runs found below it (e.g. ``runs/hopper``) or, holding none,
    for its ``seed*.csv`` files (the published layout of ``docs/results/``). A CSV file
    is a run of its own.

    Raises:
        FileNotFoundError: a path does not exist, or holds no run at all.
    """
    runs: list[Path] = []
    for p in map(Path, paths):
        if p.is_file() and p.suffix == ".csv":
            runs.append(p)
            continue
        if not p.is_dir():
            raise FileNotFoundError(f"run folder not found: {p}")
        if (p / EVALUATIONS_FILE).is_file():
            runs.append(p)
            continue
        below = sorted(f.parent for f in p.rglob(EVALUATIONS_FILE)) or sorted(p.glob("seed*.csv"))
        if not below:
            raise FileNotFoundError(
                f"no {EVALUATIONS_FILE} in {p} or below it, nor seed*.csv files (has the run evaluated yet?)"
            )
        runs.extend(below)
    return runs


def load_curve(run_dir: str | Path) -> Curve:
    """Read one run's ``evaluations.csv`` (and ``config.json`` if present), or one
    evaluations CSV file such as ``docs/results/hopper500k/seed0.csv``: its task is
    the folder name and its seed the number in the file name.

    Raises:
        FileNotFoundError: the folder or its ``evaluations.csv`` is missing.
    """
    run_dir = Path(run_dir)
    if run_dir.is_file():
        path = run_dir
        digits = "".join(ch for ch in path.stem if ch.isdigit())
        config: dict[str, Any] = {"task": path.parent.name}
        if digits:
            config["seed"] = int(digits)
    else:
        path = run_dir / EVALUATIONS_FILE
        if not path.is_file():
            raise FileNotFoundError(f"no {EVALUATIONS_FILE} in {run_dir}")
        cfg_path = run_dir / "config.json"
        config = json.loads(cfg_path.read_text()) if cfg_path.is_file() else {}
    rows = _read_rows(path)
    rows.sort(key=lambda r: r[0])
    return Curve(
        run_dir=run_dir,
        config=config,
        steps=np.array([int(r[0]) for r in rows], dtype=np.int64),
        returns=np.array([r[1] for r in rows], dtype=np.float64),
        stds=np.array([r[2] for r in rows], dtype=np.float64),
    )


def _read_rows(path: Path) -> list[tuple[float, float, float]]:
    """``(step, mean_return, std_return)`` of each whole row; a damaged one (a byte that is
    not UTF-8, a torn row, a value that is not a number) is skipped with a warning."""
    with path.open(newline="", encoding="utf-8", errors="replace") as f:
        reader = csv.DictReader(f)
        rows, bad = [], 0
        for r in reader:
            try:
                if None in r or any(v is None for v in r.values()):  # too many or too few fields
                    raise ValueError
                std = float(r["std_return"]) if "std_return" in r else float("nan")
                rows.append((float(r["step"]), float(r["mean_return"]), std))
            except (KeyError, ValueError):
                bad += 1
    if bad:
        warnings.warn(f"{path}: skipped {bad} damaged row(s) (not whole rows of numbers)", stacklevel=3)
    return rows


def load_curves(run_dirs: Iterable[str | Path], key: str | Callable[[Curve], str] = "task") -> dict[str, list[Curve]]:
    """Load runs (see :func:`find_runs`) and group them by a config field or a function.

    Runs without any evaluation yet are left out. Groups keep first-seen order.
    """
    if callable(key):
        group_of = key
    else:
        from td3_rl.trainers.config import TD3Config

        default = TD3Config.fill_defaults({}).get(key)  # once, not per run
        group_of = lambda c: c.task if key == "task" else str(c.config.get(key, default))  # noqa: E731
    groups: dict[str, list[Curve]] = {}
    for run in find_runs(run_dirs):
        curve = load_curve(run)
        if len(curve.steps):
            groups.setdefault(group_of(curve), []).append(curve)
    return groups


def aggregate(curves: Sequence[Curve]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(steps, mean, std)`` across runs, over the range of steps all runs cover.

    Runs of one protocol evaluate at the same steps: their values are used as they
    are, and a run still in progress only shortens the common range. Runs whose
    evaluation steps differ in that range (another ``eval_every``, a missed
    evaluation) are interpolated linearly onto every step any of them evaluated at
    there, so the mean is a line even where the grids share one step or none.

    Raises:
        ValueError: no curves, or curves that do not overlap at all.
    """
    if not curves:
        raise ValueError("no curves to aggregate")
    lo, hi = max(c.steps[0] for c in curves), min(c.steps[-1] for c in curves)
    if lo > hi:
        raise ValueError("the runs' evaluation steps do not overlap")
    grids = [c.steps[(c.steps >= lo) & (c.steps <= hi)] for c in curves]
    if all(np.array_equal(g, grids[0]) for g in grids[1:]):
        common = grids[0]
        values = np.stack([c.returns[np.searchsorted(c.steps, common)] for c in curves])
    else:
        common = np.unique(np.concatenate(grids))
        values = np.stack([np.interp(common, c.steps, c.returns) for c in curves])
    return common, values.mean(axis=0), values.std(axis=0)


def max_average_return(curves: Sequence[Curve]) -> tuple[float, float, int]:
    """Table 1 metric: ``(max over steps of the mean across runs, std there, that step)``."""
    steps, mean, std = aggregate(curves)
    i = int(np.argmax(mean))
    return float(mean[i]), float(std[i]), int(steps[i])


def last_evaluations_return(curves: Sequence[Curve], last: int = 10) -> tuple[float, float]:
    """Table 2 metric: mean and std across runs of each run's mean over its last ``last`` evaluations."""
    per_run = np.array([c.returns[-last:].mean() for c in curves])
    return float(per_run.mean()), float(per_run.std())


def summarize(
    run_dirs: Iterable[str | Path], key: str | Callable[[Curve], str] = "task", last: int = 10
) -> list[dict[str, Any]]:
    """One row per group: ``task`` (the group), ``runs``, ``steps`` (last common step),
    ``max_mean``, ``max_std``, ``max_step`` (Table 1) and ``last_mean``, ``last_std`` (Table 2).

    Raises:
        FileNotFoundError: see :func:`find_runs`.
        ValueError: no run has evaluated yet.
    """
    groups = load_curves(run_dirs, key)
    if not groups:
        raise ValueError("no run has any evaluation yet")
    rows = []
    for name, curves in groups.items():
        steps, _, _ = aggregate(curves)
        max_mean, max_std, max_step = max_average_return(curves)
        last_mean, last_std = last_evaluations_return(curves, last)
        rows.append(
            {
                "task": name,
                "runs": len(curves),
                "steps": int(steps[-1]),
                "max_mean": max_mean,
                "max_std": max_std,
                "max_step": max_step,
                "last_mean": last_mean,
                "last_std": last_std,
            }
        )
    return rows


def per_seed_rows(run_dirs: Iterable[str | Path], last: int = 10, reach: float | None = None) -> list[dict[str, Any]]:
    """One row per run: ``task``, ``seed``, ``steps`` (last evaluation), ``max`` and
    ``max_step`` (its best evaluation), ``last_mean`` (mean of its last ``last``
    evaluations), ``final`` (its last evaluation) and, given ``reach``, ``reached``:
    the first step whose evaluation is at least ``reach``, or ``"never"``.

    Example:
        >>> import tempfile, json, pathlib
        >>> run = pathlib.Path(tempfile.mkdtemp()) / "seed3"
        >>> run.mkdir()
        >>> _ = (run / "config.json").write_text(json.dumps({"task": "hopper", "seed": 3}))
        >>> rows = "".join(f"{s},{r},1.0\\n" for s, r in [(5000, 5), (10000, 30), (15000, 20)])
        >>> _ = (run / "evaluations.csv").write_text("step,mean_return,std_return\\n" + rows)
        >>> row = per_seed_rows([run], last=2, reach=25)[0]
        >>> row["seed"], row["max"], row["max_step"], row["last_mean"], row["final"], row["reached"]
        (3, 30.0, 10000, 25.0, 20.0, 10000)

    Raises:
        FileNotFoundError: see :func:`find_runs`.
        ValueError: no run has evaluated yet.
    """
    rows = []
    for curves in load_curves(run_dirs).values():
        for c in curves:
            best = int(np.argmax(c.returns))
            row: dict[str, Any] = {
                "task": c.task,
                "seed": c.config.get("seed", c.run_dir.name),
                "steps": int(c.steps[-1]),
                "max": float(c.returns[best]),
                "max_step": int(c.steps[best]),
                "last_mean": float(c.returns[-last:].mean()),
                "final": float(c.returns[-1]),
            }
            if reach is not None:
                hits = np.flatnonzero(c.returns >= reach)
                row["reached"] = int(c.steps[hits[0]]) if len(hits) else "never"
            rows.append(row)
    if not rows:
        raise ValueError("no run has any evaluation yet")
    return rows


def per_seed_columns(last: int = 10, reach: float | None = None) -> list[tuple[str, str | tuple[str, str]]]:
    """:func:`markdown_table` columns for :func:`per_seed_rows`.

    Example:
        >>> [h for h, _ in per_seed_columns(5, 2341)][-2:]
        ['final', 'first evaluation >= 2341']
    """
    columns: list[tuple[str, str | tuple[str, str]]] = [
        ("task", "task"),
        ("seed", "seed"),
        ("steps", "steps"),
        ("max avg return", "max"),
        ("step of max", "max_step"),
        (f"last-{last} avg return", "last_mean"),
        ("final", "final"),
    ]
    if reach is not None:
        columns.append((f"first evaluation >= {reach:g}", "reached"))
    return columns


# header, then how to print a row: a key, or a (mean key, std key) pair printed as "m ± s"
_COLUMNS: list[tuple[str, str | tuple[str, str]]] = [
    ("task", "task"),
    ("runs", "runs"),
    ("steps", "steps"),
    ("max avg return", ("max_mean", "max_std")),
    ("step of max", "max_step"),
    ("last-10 avg return", ("last_mean", "last_std")),
]


def _cell(value: Any, digits: int) -> str:
    return f"{value:.{digits}f}" if isinstance(value, float) else str(value)


def markdown_table(
    rows: Sequence[dict[str, Any]],
    columns: Sequence[tuple[str, str | tuple[str, str]]] | None = None,
    digits: int = 1,
) -> str:
    """A GitHub-Markdown table of :func:`summarize` rows (or any dicts, given ``columns``).

    Args:
        rows: the rows.
        columns: ``(header, key)`` or ``(header, (mean_key, std_key))`` pairs; the
            default shows the :func:`summarize` fields. Missing keys print empty. A
            ``(mean_key, std_key)`` pair prints ``mean ± std``, or the mean alone in a
            row of a single run (``"runs": 1``), whose std across runs says nothing.
        digits: decimals of float values.
    """
    columns = list(columns or _COLUMNS)
    lines = ["| " + " | ".join(h for h, _ in columns) + " |", "|" + "---|" * len(columns)]
    for row in rows:
        one_run = row.get("runs") == 1  # a std across one run is no spread: print the mean alone
        cells = []
        for _, spec in columns:
            if isinstance(spec, tuple):
                m, s = row.get(spec[0]), row.get(spec[1])
                spread = "" if one_run else f" ± {_cell(float(s or 0.0), digits)}"
                cells.append("" if m is None else f"{_cell(float(m), digits)}{spread}")
            else:
                cells.append("" if row.get(spec) is None else _cell(row[spec], digits))
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def plot_runs(
    run_dirs: Iterable[str | Path],
    out_png: str | Path,
    *,
    key: str | Callable[[Curve], str] = "task",
    title: str | None = None,
) -> Path:
    """Plot evaluation return vs env steps, one panel per group, mean ± std band across runs.

    Each run is drawn as a thin line under its group's mean (see :func:`aggregate`
    for runs on different evaluation grids). Uses matplotlib's Agg canvas directly,
    so it works headless and leaves pyplot's backend alone.

    Returns:
        The path of the written PNG.

    Raises:
        FileNotFoundError: see :func:`find_runs`.
        ValueError: no run has evaluated yet.
    """
    fig = make_figure(run_dirs, key=key, title=title)
    out = Path(out_png)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    return out


def draw_group(
    ax: Any, curves: Sequence[Curve], *, color: str = "C0", label: str | None = None, band_label: str | None = None
) -> None:
    """Draw runs on a matplotlib axes: each run thin, their mean thick, a ± std band (:func:`aggregate`)."""
    for c in curves:
        ax.plot(c.steps, c.returns, lw=0.7, alpha=0.35, color=color)
    steps, mean, std = aggregate(curves)
    ax.plot(steps, mean, lw=1.8, color=color, label=label)
    ax.fill_between(steps, mean - std, mean + std, color=color, alpha=0.2, label=band_label)


def make_figure(
    run_dirs: Iterable[str | Path],
    *,
    key: str | Callable[[Curve], str] = "task",
    title: str | None = None,
) -> Any:
    """The matplotlib ``Figure`` that :func:`plot_runs` saves (one axes per group).

    Raises:
        FileNotFoundError: see :func:`find_runs`.
        ValueError: no run has evaluated yet.
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure
    from matplotlib.ticker import FuncFormatter

    steps_fmt = FuncFormatter(lambda x, _: f"{x / 1e6:g}M" if abs(x) >= 1e6 else f"{x / 1e3:g}k" if x else "0")

    groups = load_curves(run_dirs, key)
    if not groups:
        raise ValueError("no run has any evaluation yet")
    n = len(groups)
    ncols = min(n, 3)
    nrows = -(-n // ncols)
    fig = Figure(figsize=(5.0 * ncols, 3.6 * nrows), layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(nrows, ncols, squeeze=False).ravel()
    for ax, (name, curves) in zip(axes, groups.items()):
        draw_group(ax, curves, label=f"mean of {len(curves)} run(s)", band_label="± std across runs")
        ax.set_title(name)
        ax.set_xlabel("environment steps")
        ax.xaxis.set_major_formatter(steps_fmt)
        ax.set_ylabel("evaluation return")
        ax.grid(alpha=0.3)
        ax.legend(loc="lower right", fontsize="small")
    for ax in axes[n:]:
        ax.set_visible(False)
    if title:
        fig.suptitle(title)
    return fig
