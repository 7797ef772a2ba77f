"""The complete examples in the docs run as written."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

DOCS = Path(__file__).resolve().parents[1] / "docs"


def python_blocks(path: Path) -> list[str]:
    return re.findall(r"```python\n(.*?)```", path.read_text(), flags=re.S)


@pytest.mark.parametrize("page", ["composing_the_loss.md"])
def test_first_example_runs(page, capsys):
    code = python_blocks(DOCS / page)[0]
    exec(compile(code, str(DOCS / page), "exec"), {"__name__": "__docs__"})
    out = capsys.readouterr().out
    assert "updates, evaluation return" in out
