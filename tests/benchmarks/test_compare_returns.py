"""benchmarks/compare_returns.py: per-seed metrics, Welch's t and the exact permutation test."""

from __future__ import annotations

import contextlib
import doctest
import importlib.util
import io
from pathlib import Path

import pytest

PATH = Path(__file__).parents[2] / "benchmarks" / "compare_returns.py"
spec = importlib.util.spec_from_file_location("compare_returns", PATH)
compare_returns = importlib.util.module_from_spec(spec)
spec.loader.exec_module(compare_returns)


def _write_set(folder: Path, finals: list[float]) -> Path:
    folder.mkdir(parents=True)
    for seed, final in enumerate(finals):
        rows = [f"{5000 * (i + 1)},{final * i / 3},1.0" for i in range(4)]
        (folder / f"seed{seed}.csv").write_text("step,mean_return,std_return\n" + "\n".join(rows) + "\n")
    return folder


def test_docstring_examples():
    assert doctest.testmod(compare_returns).failed == 0


def test_separated_sets_reach_the_smallest_p(tmp_path):
    low = compare_returns.load_set(_write_set(tmp_path / "low", [10, 11, 12, 13, 14]))
    high = compare_returns.load_set(_write_set(tmp_path / "high", [30, 31, 32, 33, 34]))
    result = compare_returns.compare(low, high, last=2, skip=1)
    assert result["final"]["diff"] == pytest.approx(20.0)
    assert result["final"]["p"] == pytest.approx(2 / 252)  # the observed split and its mirror
    same = compare_returns.compare(low, low, last=2, skip=1)
    assert same["final"]["diff"] == 0.0 and same["final"]["p"] == 1.0


def test_main_prints_both_sets_and_draws(tmp_path):
    a = _write_set(tmp_path / "a", [10, 20, 30])
    b = _write_set(tmp_path / "b", [15, 25, 35])
    png = tmp_path / "out" / "c.png"
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        assert compare_returns.main([str(a), str(b), "--labels", "A", "B", "--last", "2", "--png", str(png)]) == 0
    text = out.getvalue()
    assert "A: 3 seeds; Table-1 20.0 ± 8.2 at 20000" in text
    assert "B minus A" in text and "permutation p 0.700" in text
    assert png.stat().st_size > 0


def test_refuses_a_set_of_one_seed(tmp_path, capsys):
    a = _write_set(tmp_path / "a", [10])
    b = _write_set(tmp_path / "b", [15, 25])
    with pytest.raises(SystemExit) as exit_:
        compare_returns.main([str(a), str(b)])
    assert exit_.value.code == 2 and "needs at least 2 per set" in capsys.readouterr().err
