"""The complete examples in the docs run as written."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

DOCS = Path(__file__).resolve().parents[1] / "docs"


def python_blocks(path: Path) -> list[str]:
    return re.findall(r"```python\n(.*?)```", path.read_text(), flags=re.S)


# TorchRL's Collector warns when the env lacks a transform the policy needs (InitTracker's "is_init").
@pytest.mark.filterwarnings("error:.*missing transforms required by the policy:FutureWarning")
@pytest.mark.parametrize("page", ["composing_the_loss.md"])
def test_first_example_runs(page, capsys):
    code = python_blocks(DOCS / page)[0]
    exec(compile(code, str(DOCS / page), "exec"), {"__name__": "__docs__"})
    out = capsys.readouterr().out
    assert "updates, evaluation return" in out


def test_hand_written_gradients_example_runs(capsys):
    page = DOCS / "composing_the_loss.md"
    code = next(b for b in python_blocks(page) if "hand-written gradients" in b)
    exec(compile(code, str(page), "exec"), {"__name__": "__docs__"})
    assert "hand-written gradients: critic loss" in capsys.readouterr().out


# The composition examples: remapped keys, prioritized replay, a critic ensemble, a Trainer
# with TorchRL's own hooks (clip_norm, ReplayBufferTrainer). Each block starts with its marker.
COMPOSITION_EXAMPLES = [
    ("composing_the_loss.md", "# Other keys: flat or nested", "('next', 'agent', 'obs')"),
    pytest.param(
        "composing_the_loss.md",
        "# Prioritized replay in your own loop",
        "priority weights now",
        marks=pytest.mark.needs_per,
    ),
    ("composing_the_loss.md", "# A critic ensemble", "DDPGLoss ['loss_actor', 'loss_value']"),
    pytest.param("hook.md", "# A Trainer with TorchRL's own hooks", "250 updates", marks=pytest.mark.needs_per),
    ("hook.md", "# Other keys and an ensemble in the hook", "hand-written gradients: True"),
    (
        "hook.md",
        "# Learning-rate schedulers per optimizer",
        "250 critic and 125 actor updates; lr decayed 0.081 and 0.285",
    ),
]


@pytest.mark.parametrize(("page", "marker", "expected"), COMPOSITION_EXAMPLES)
def test_composition_examples_run(page, marker, expected, capsys):
    import torch

    code = next(b for b in python_blocks(DOCS / page) if b.startswith(marker))
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # tiny networks; a second thread only waits on a busy machine
    try:
        exec(compile(code, str(DOCS / page), "exec"), {"__name__": "__docs__"})
    finally:
        torch.set_num_threads(threads)
    assert expected in capsys.readouterr().out


@pytest.mark.parametrize("page", ["trainer.md"])
def test_interactive_examples_run(page):
    """The pages' ``>>>`` examples give the output they show (torchrl's INFO lines aside)."""
    import doctest
    import logging

    import torch

    torchrl_log = logging.getLogger("torchrl")
    level, threads = torchrl_log.level, torch.get_num_threads()
    torchrl_log.setLevel(logging.WARNING)
    torch.set_num_threads(1)
    try:
        result = doctest.testfile(
            str(DOCS / page), module_relative=False, optionflags=doctest.ELLIPSIS | doctest.NORMALIZE_WHITESPACE
        )
    finally:
        torchrl_log.setLevel(level)
        torch.set_num_threads(threads)
    assert result.attempted > 0 and result.failed == 0, f"{result.failed} of {result.attempted} examples failed"


def _resolve(dotted: str) -> object:
    """The object a dotted ``td3_rl...`` name in the docs refers to: the longest importable module, then attributes."""
    import importlib

    parts = dotted.split(".")
    for i in range(len(parts), 0, -1):
        try:
            obj = importlib.import_module(".".join(parts[:i]))
        except ImportError:
            continue
        for attr in parts[i:]:
            obj = getattr(obj, attr)
        return obj
    raise ImportError(dotted)  # pragma: no cover - td3_rl itself always imports


def test_every_td3_rl_name_the_docs_use_exists_and_is_public():
    """A name the docs tell users to call resolves, and none is a private internal that warns on access."""
    import warnings

    pages = [*DOCS.glob("*.md"), DOCS.parent / "README.md"]
    names = sorted({n for p in pages for n in re.findall(r"(?<![\w/.])td3_rl(?:\.[A-Za-z_]\w*)+", p.read_text())})
    assert "td3_rl.evaluate_policy" in names and len(names) > 20
    for name in names:
        with warnings.catch_warnings():
            warnings.filterwarnings("error", message=r"td3_rl\.\w+ is a private", category=DeprecationWarning)
            _resolve(name)
