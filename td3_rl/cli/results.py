"""Learning curves of finished or running runs: load, aggregate, tabulate, plot.

Runs (folders with ``config.json`` and ``evaluations.csv``) are grouped by a config field,
the task by default, and aggregated across seeds as the TD3 paper reports them
(docs/results.md): Table 1's max over evaluation points of the mean across seeds, and each
seed's mean over its last 10 evaluations; stds across seeds are population stds (``ddof=0``).

Example:
    >>> import tempfile, json, pathlib
    >>> root = pathlib.Path(tempfile.mkdtemp())
    >>> for seed, offset in enumerate([0.0, 10.0]):
    ...     run = root / f"seed{seed}"
    ...     run.mkdir()
    ...     _ = (run / "config.json").write_text(json.dumps({"task": "hopper", "seed": seed}))
    ...     rows = "".join(f"{s},{r + offset},1.0\\n" for s, r in [(0, 5), (5000, 30), (10000, 20)])
    ...     _ = (run / "evaluations.csv").write_text("step,mean_return,std_return\\n" + rows)
    >>> print(markdown_table(summarize([root])))
    | task | runs | steps | max avg return | step of max | last-10 avg return |
    |---|---|---|---|---|---|
    | hopper | 2 | 10000 | 35.0 ± 5.0 | 5000 | 23.3 ± 5.0 |
"""

from __future__ import annotations

import json
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from td3_rl.cli.run_dirs import EVALUATIONS_FILE, read_evaluations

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

Columns = Sequence[tuple[str, str | tuple[str, str]]]  # header, then a key or a (mean key, std key) pair


@dataclass(frozen=True)
class Curve:
    """The evaluation curve of one run: its folder, its ``config.json`` (empty if missing), and
    per evaluation the env ``steps`` (increasing), mean ``returns`` and ``stds`` of the episodes."""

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
    """Expand paths into runs: a folder with ``evaluations.csv`` is a run; any other folder
    stands for the runs below it or, holding none, for its ``seed*.csv`` files (the published
    layout of ``docs/results/``); a CSV file is a run of its own. A run named twice (``runs
    runs/hopper``) counts once. ``FileNotFoundError`` for a path that does not exist or holds no run."""
    runs: list[Path] = []
    for p in map(Path, paths):
        if (p.is_file() and p.suffix == ".csv") or (p / EVALUATIONS_FILE).is_file():
            runs.append(p)
            continue
        if not p.is_dir():
            raise FileNotFoundError(f"run folder not found: {p}")
        below = sorted(f.parent for f in p.rglob(EVALUATIONS_FILE)) or sorted(p.glob("seed*.csv"))
        if not below:
            raise FileNotFoundError(
                f"no {EVALUATIONS_FILE} in {p} or below it, nor seed*.csv files (has the run evaluated yet?)"
            )
        runs.extend(below)
    unique: dict[Path, Path] = {}
    for run in runs:
        unique.setdefault(run.resolve(), run)
    return list(unique.values())


def load_curve(run_dir: str | Path) -> Curve:
    """Read one run folder, or one evaluations CSV file such as ``docs/results/hopper500k/seed0.csv``
    (its task is the folder name, its seed the number in the file name)."""
    run_dir = Path(run_dir)
    if run_dir.is_file():
        path, config = run_dir, {"task": run_dir.parent.name}
        digits = "".join(ch for ch in run_dir.stem if ch.isdigit())
        if digits:
            config["seed"] = int(digits)
    else:
        path, cfg_path = run_dir / EVALUATIONS_FILE, run_dir / "config.json"
        if not path.is_file():
            raise FileNotFoundError(f"no {EVALUATIONS_FILE} in {run_dir}")
        config = _read_config(cfg_path) if cfg_path.is_file() else {}
    rows = sorted(read_evaluations(path, warn=True), key=lambda r: r[0])
    return Curve(
        run_dir,
        config,
        steps=np.array([r[0] for r in rows], dtype=np.int64),
        returns=np.array([r[1] for r in rows], dtype=np.float64),
        stds=np.array([r[2] for r in rows], dtype=np.float64),
    )


def _read_config(path: Path) -> dict[str, Any]:
    """A run's ``config.json`` as a dict; ``ValueError`` naming the file when it is not one."""
    try:
        config = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, ValueError) as err:
        raise ValueError(f"{path} cannot be read as a run's config ({err}): repair or remove it") from None
    if not isinstance(config, dict):
        raise ValueError(f"{path} is not a run's config (a JSON {type(config).__name__}, not an object)")
    return config


def load_curves(run_dirs: Iterable[str | Path], key: str | Callable[[Curve], str] = "task") -> dict[str, list[Curve]]:
    """Load runs (see :func:`find_runs`) with evaluations, grouped in first-seen order by a
    config field (a run without it: the field's default) or a function of the curve."""
    if callable(key):
        group_of = key
    else:
        from td3_rl.trainers.config import TD3Config

        default = TD3Config.fill_defaults({}).get(key)
        group_of = lambda c: c.task if key == "task" else str(c.config.get(key, default))  # noqa: E731
    groups: dict[str, list[Curve]] = {}
    for run in find_runs(run_dirs):
        curve = load_curve(run)
        if len(curve.steps):
            groups.setdefault(group_of(curve), []).append(curve)
    return groups


def aggregate(curves: Sequence[Curve]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(steps, mean, std)`` across runs, over the range of steps all runs cover.

    Runs on the same evaluation steps there are used as they are (a run still in progress
    only shortens the range); runs on different steps are interpolated linearly onto every
    step any of them evaluated at in the range. ``ValueError`` for no curves or curves that
    do not overlap."""
    if not curves:
        raise ValueError("no curves to aggregate")
    lo, hi = max(c.steps[0] for c in curves), min(c.steps[-1] for c in curves)
    if lo > hi:
        first, last = max(curves, key=lambda c: c.steps[0]), min(curves, key=lambda c: c.steps[-1])
        raise ValueError(
            f"the runs' evaluation steps do not overlap: {last.run_dir} ends at step {last.steps[-1]}, before "
            f"{first.run_dir} starts at {first.steps[0]} (td3-rl table --per-seed shows each run alone)"
        )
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


def _groups(run_dirs: Iterable[str | Path], key: str | Callable[[Curve], str]) -> dict[str, list[Curve]]:
    groups = load_curves(run_dirs, key)
    if not groups:
        raise ValueError("no run has any evaluation yet")
    return groups


def summarize(
    run_dirs: Iterable[str | Path], key: str | Callable[[Curve], str] = "task", last: int = 10
) -> list[dict[str, Any]]:
    """One row per group: ``task`` (the group), ``runs``, ``steps`` (last common step),
    ``max_mean``, ``max_std``, ``max_step`` (Table 1) and ``last_mean``, ``last_std`` (Table 2);
    ``ValueError`` when no run has evaluated yet."""
    rows = []
    for name, curves in _groups(run_dirs, key).items():
        row = {"task": name, "runs": len(curves), "steps": int(aggregate(curves)[0][-1])}
        row |= dict(zip(("max_mean", "max_std", "max_step"), max_average_return(curves)))
        row |= dict(zip(("last_mean", "last_std"), last_evaluations_return(curves, last)))
        rows.append(row)
    return rows


def per_seed_rows(run_dirs: Iterable[str | Path], last: int = 10, reach: float | None = None) -> list[dict[str, Any]]:
    """One row per run: ``run`` (its folder or CSV file), ``task``, ``seed``, ``steps`` (last evaluation), ``max`` and ``max_step``
    (its best evaluation), ``last_mean`` (mean of its last ``last``), ``final`` (its last) and,
    given ``reach``, ``reached``: the first step evaluated at ``reach`` or more, or ``"never"``.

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
    """
    rows = []
    for curves in _groups(run_dirs, "task").values():
        for c in curves:
            best = int(np.argmax(c.returns))
            row: dict[str, Any] = {
                "run": str(c.run_dir),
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
    return rows


def per_seed_columns(last: int = 10, reach: float | None = None, runs: bool = False) -> Columns:
    """:func:`markdown_table` columns for :func:`per_seed_rows`; ``runs``: a first column naming
    each run (for rows that share a task and seed)."""
    columns = [("run", "run")] if runs else []
    columns += [
        ("task", "task"),
        ("seed", "seed"),
        ("steps", "steps"),
        ("max avg return", "max"),
        ("step of max", "max_step"),
        (f"last-{last} avg return", "last_mean"),
        ("final", "final"),
    ]
    return columns + ([(f"first evaluation >= {reach:g}", "reached")] if reach is not None else [])


_COLUMNS: Columns = [
    ("task", "task"),
    ("runs", "runs"),
    ("steps", "steps"),
    ("max avg return", ("max_mean", "max_std")),
    ("step of max", "max_step"),
    ("last-10 avg return", ("last_mean", "last_std")),
]


def _cell(value: Any, digits: int) -> str:
    return f"{value:.{digits}f}" if isinstance(value, float) else str(value)


def markdown_table(rows: Sequence[dict[str, Any]], columns: Columns | None = None, digits: int = 1) -> str:
    """A GitHub-Markdown table of :func:`summarize` rows (or any dicts, given ``columns``).

    ``columns`` are ``(header, key)`` or ``(header, (mean_key, std_key))`` pairs (default: the
    :func:`summarize` fields); a missing key prints empty, a pair prints ``mean ± std``, or the
    mean alone in a row of one run (``"runs": 1``), whose std across runs says nothing.
    """
    columns = list(columns or _COLUMNS)
    lines = ["| " + " | ".join(h for h, _ in columns) + " |", "|" + "---|" * len(columns)]
    for row in rows:
        cells = []
        for _, spec in columns:
            if isinstance(spec, tuple):
                m, s = row.get(spec[0]), row.get(spec[1])
                spread = "" if row.get("runs") == 1 else f" ± {_cell(float(s or 0.0), digits)}"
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
    """Save :func:`make_figure` at ``out_png`` (a PNG; ``.png`` is added to a name without a
    suffix, matplotlib's other formats go by theirs); return the path written."""
    fig = make_figure(run_dirs, key=key, title=title)
    out = Path(out_png)
    out = out if out.suffix else out.with_suffix(".png")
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
    run_dirs: Iterable[str | Path], *, key: str | Callable[[Curve], str] = "task", title: str | None = None
) -> Any:
    """A matplotlib ``Figure`` of evaluation return vs env steps, one panel per group
    (:func:`draw_group`), on the Agg canvas: headless, and pyplot's backend stays as it is."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure
    from matplotlib.ticker import FuncFormatter

    steps_fmt = FuncFormatter(lambda x, _: f"{x / 1e6:g}M" if abs(x) >= 1e6 else f"{x / 1e3:g}k" if x else "0")
    groups = _groups(run_dirs, key)
    ncols = min(len(groups), 3)
    nrows = -(-len(groups) // ncols)
    fig = Figure(figsize=(5.0 * ncols, 3.6 * nrows), layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(nrows, ncols, squeeze=False).ravel()
    for ax, (name, curves) in zip(axes, groups.items()):
        draw_group(ax, curves, label=f"mean of {len(curves)} run(s)", band_label="± std across runs")
        ax.set(title=name, xlabel="environment steps", ylabel="evaluation return")
        ax.xaxis.set_major_formatter(steps_fmt)
        ax.grid(alpha=0.3)
        ax.legend(loc="lower right", fontsize="small")
    for ax in axes[len(groups) :]:
        ax.set_visible(False)
    if title:
        fig.suptitle(title)
    return fig
