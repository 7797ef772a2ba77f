"""bench_versions: both interpreters are measured in alternating order and compared as speed ratios."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2] / "benchmarks"
spec = importlib.util.spec_from_file_location("bench_versions", ROOT / "bench_versions.py")
bench_versions = importlib.util.module_from_spec(spec)
spec.loader.exec_module(bench_versions)


def test_package_path_names_the_checkout_an_interpreter_imports():
    assert bench_versions.package_path(sys.executable).endswith("td3_rl/__init__.py")


def test_versions_alternate_and_ratios_favour_the_faster(monkeypatch, capsys):
    calls: list[str] = []
    speed = {"old": 50.0, "new": 60.0}
    monkeypatch.setattr(bench_versions, "package_path", lambda python: f"/{python}/td3_rl/__init__.py")
    monkeypatch.setattr(bench_versions, "train_rate", lambda python, args: calls.append(python) or speed[python])
    monkeypatch.setattr(bench_versions, "update_ms", lambda python, args: 600.0 / speed[python])
    bench_versions.main(["--baseline", "old", "--current", "new", "--repeats", "2"])
    assert calls == ["old", "new", "new", "old"]
    out = capsys.readouterr().out
    assert "training steps/s: current 60.00, baseline 50.00, speed current/baseline 1.200" in out
    assert "update ms: current 10.00, baseline 12.00, speed current/baseline 1.200" in out
