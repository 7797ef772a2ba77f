"""docs/results.md's summary tables rebuild from the committed CSVs under docs/results/.

Each figure of the PyBullet summary (best run's peak, max avg return, last-10) and of the
td3_rl-against-SB3 table is recomputed with the functions behind ``td3-rl table`` and
compared with the page as printed (one decimal), so a new seed or a changed CSV cannot
leave the page behind.
"""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from td3_rl.cli.results import per_seed_rows, summarize

ROOT = Path(__file__).resolve().parents[1]
PAGE = (ROOT / "docs" / "results.md").read_text()
RESULTS = ROOT / "docs" / "results"

# The summary's task names and the folders of their curves.
LONG_RUNS = {
    "HopperBulletEnv-v0": "hopper500k",
    "HalfCheetahBulletEnv-v0": "halfcheetah500k",
    "Walker2DBulletEnv-v0": "walker2d500k",
    "AntBulletEnv-v0": "ant500k",
    "InvertedPendulumBulletEnv-v0": "inverted_pendulum/td3_rl",
}
SHORT_RUNS = {
    "HopperBulletEnv-v0": "hopper",
    "HalfCheetahBulletEnv-v0": "halfcheetah",
    "Walker2DBulletEnv-v0": "walker2d",
    "AntBulletEnv-v0": "ant",
}


def _row(task: str, after: str) -> list[str]:
    """The cells of the first table row for ``task`` after the text ``after``."""
    start = PAGE.index(after)
    match = re.search(rf"^\| {re.escape(task)} \|(.*)\|$", PAGE[start:], re.MULTILINE)
    assert match, f"no row for {task} after {after!r}"
    return [cell.strip() for cell in match.group(1).split("|")]


def _mean_std(row: dict, prefix: str) -> str:
    return f"{row[prefix + '_mean']:.1f} ± {row[prefix + '_std']:.1f}"


@pytest.mark.parametrize("task", list(LONG_RUNS))
def test_pybullet_summary_rebuilds_from_the_csvs(task):
    folder = RESULTS / LONG_RUNS[task]
    _steps, _report, peak, table1, last10, _sb3 = _row(task, "**PyBullet at 500k steps")
    (summary,) = summarize([folder])
    assert table1 == _mean_std(summary, "max"), f"{task}: max avg return"
    assert last10 == _mean_std(summary, "last"), f"{task}: last-10"
    seeds = per_seed_rows([folder])
    best = max(r["max"] for r in seeds)
    assert peak.startswith(f"{best:.1f} "), f"{task}: best run's peak"
    if "every seed" not in peak:
        (seed,) = [r["seed"] for r in seeds if r["max"] == best]
        assert peak == f"{best:.1f} (seed {seed})"


@pytest.mark.parametrize("task", list(SHORT_RUNS))
def test_sb3_comparison_rebuilds_from_the_csvs(task):
    seeds, ours_max, sb3_max, ours_last, sb3_last = _row(task, "**td3_rl against SB3 under one protocol")
    (ours,) = summarize([RESULTS / SHORT_RUNS[task] / "td3_rl"])
    (sb3,) = summarize([RESULTS / SHORT_RUNS[task] / "sb3"])
    assert int(seeds) == ours["runs"] == sb3["runs"]
    assert (ours_max, sb3_max) == (_mean_std(ours, "max"), _mean_std(sb3, "max"))
    assert (ours_last, sb3_last) == (_mean_std(ours, "last"), _mean_std(sb3, "last"))


def test_mujoco_hopper_figures_rebuild_from_the_csvs():
    cells = _row("Hopper-v5", "| task | paper (v1, 1M): max avg return |")
    (summary,) = summarize([RESULTS / "mujoco_hopper1m"])
    assert cells[1].startswith(f"{_mean_std(summary, 'max')} at {summary['max_step'] // 1000}k")
    assert cells[2].startswith(_mean_std(summary, "last"))
    assert f"to {summary['steps'] // 1000}k" in cells[1]


def test_mujoco_halfcheetah_figures_rebuild_from_the_csv():
    cells = _row("HalfCheetah-v5", "| task | paper (v1, 1M): max avg return |")
    (summary,) = summarize([RESULTS / "mujoco_halfcheetah1m"])
    assert summary["runs"] == 1 and f"1 seed, to {summary['steps'] // 1000}k" in cells[1]
    assert cells[1].startswith(f"{summary['max_mean']:.1f} at {summary['max_step'] // 1000}k")
    assert cells[2].startswith(f"{summary['last_mean']:.1f}")
