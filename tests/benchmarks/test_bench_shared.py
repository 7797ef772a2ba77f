"""bench_shared: each situation starts what it says, and the table reports medians and ratios."""

from __future__ import annotations

import importlib.util
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2] / "benchmarks"
sys.path.insert(0, str(ROOT))
spec = importlib.util.spec_from_file_location("bench_shared", ROOT / "bench_shared.py")
bench_shared = importlib.util.module_from_spec(spec)
spec.loader.exec_module(bench_shared)


class FakeChild:
    def __init__(self, rate: float) -> None:
        self.rate = rate

    def communicate(self):
        return f'noise\nRESULT {{"steps_per_s": {self.rate}}}\n', ""


def test_situations_start_a_spinner_or_a_second_run(monkeypatch):
    started: list[str] = []
    spinners: list[list[str]] = []
    real_popen = subprocess.Popen

    def fake_child(impl, random_steps, steps):
        started.append(impl)
        return FakeChild(10.0 * len(started))

    def spy_popen(cmd, *a, **k):
        spinners.append(cmd)
        return real_popen([sys.executable, "-c", "import time; time.sleep(30)"])

    monkeypatch.setattr(bench_shared, "child", fake_child)
    monkeypatch.setattr(bench_shared.subprocess, "Popen", spy_popen)
    assert bench_shared.measure("sb3", "alone", 10, 20) == 10.0 and spinners == []
    assert bench_shared.measure("sb3", "busy", 10, 20) == 20.0
    assert len(spinners) == 1 and spinners[0][-1] == bench_shared.SPIN
    assert bench_shared.measure("td3_rl", "pair", 10, 20) == 35.0  # mean of the two runs (30 and 40)
    assert started == ["sb3", "sb3", "td3_rl", "td3_rl"]


def test_report_prints_slowdowns_and_ratios_to_sb3(capsys):
    rates = {
        ("td3_rl", "alone"): [80.0, 60.0, 70.0],
        ("td3_rl", "busy"): [50.0],
        ("sb3", "alone"): [50.0],
        ("sb3", "busy"): [10.0],
    }
    bench_shared.report(rates, ["td3_rl", "sb3"], ["alone", "busy"])
    out = capsys.readouterr().out
    assert "| td3_rl | 70.0 | 50.0 | 1.40x |" in out
    assert "| sb3 | 50.0 | 10.0 | 5.00x |" in out
    assert "td3_rl / sb3: alone 1.40x, busy 5.00x" in out
