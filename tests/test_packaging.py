"""What a wheel of td3_rl ships besides the modules."""

from __future__ import annotations

import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_the_wheel_ships_py_typed_so_type_checkers_read_the_annotations(tmp_path):
    src = tmp_path / "src"  # a copy, so the build writes nothing into the working tree
    shutil.copytree(ROOT / "td3_rl", src / "td3_rl", ignore=shutil.ignore_patterns("__pycache__"))
    for name in ("pyproject.toml", "README.md"):
        shutil.copy(ROOT / name, src / name)
    build = [sys.executable, "-m", "pip", "wheel", str(src), "--no-deps", "--no-build-isolation", "-q"]
    subprocess.run([*build, "-w", str(tmp_path)], check=True, capture_output=True)
    (wheel,) = tmp_path.glob("td3_rl-*.whl")
    assert "td3_rl/py.typed" in zipfile.ZipFile(wheel).namelist()
