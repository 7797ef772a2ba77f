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


def test_hand_written_gradients_example_runs(capsys):
    page = DOCS / "composing_the_loss.md"
    code = next(b for b in python_blocks(page) if "value_loss_with_grads" in b)
    exec(compile(code, str(page), "exec"), {"__name__": "__docs__"})
    assert "hand-written gradients: critic loss" in capsys.readouterr().out
