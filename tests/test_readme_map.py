"""The README's map of the tree ("Where things live") matches the tree.

Every path the map names exists, and the map names every subpackage of ``td3_rl/``
and every top-level folder a reader needs (recipes, benchmarks, docs, tests).
"""

from __future__ import annotations

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
TOP_FOLDERS = ("recipes", "benchmarks", "docs", "tests")

_CODE = re.compile(r"`([^`]+)`")
_LINK = re.compile(r"\]\(([^)#\s]+)[^)]*\)")
# A backticked name in a description that is a path: a Python file or a folder.
_PATHLIKE = re.compile(r"^[\w.\-/]+(\.py|/)$")


def map_rows(readme: str) -> list[tuple[str, str]]:
    """``(path, description)`` of each row of the README's "Where things live" table.

    Example:
        >>> text = "## Where things live\\n\\n| path | what |\\n|---|---|\\n| `a/` | the `b.py` file |\\n\\n## Next\\n"
        >>> map_rows(text)
        [('a/', 'the `b.py` file')]
    """
    section = readme.split("## Where things live", 1)[1].split("\n## ", 1)[0]
    rows = []
    for line in section.splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if not line.startswith("|") or len(cells) < 2 or set(cells[0]) <= {"-", ":"} or cells[0] == "path":
            continue
        first = _CODE.fullmatch(cells[0]) or _LINK.search(cells[0])
        assert first, f"README map: the first cell of {line!r} is neither `path` nor [text](path)"
        rows.append((first.group(1), " | ".join(cells[1:])))
    return rows


def named_paths(rows: list[tuple[str, str]]) -> list[tuple[str, Path]]:
    """``(as written, resolved path)`` of every path the map names.

    A row's own path is relative to the repository root, and so are links. A backticked
    ``.py`` file or ``folder/`` in a description is relative to the row's folder (the
    parent, for a file). Rows whose path has a placeholder (``runs/<task>/...``) name
    what a run creates, so they are not checked.
    """
    out = []
    for path, description in rows:
        if "<" in path:
            continue
        own = ROOT / path
        out.append((path, own))
        base = own if path.endswith("/") else own.parent
        out += [(name, base / name) for name in _CODE.findall(description) if _PATHLIKE.match(name)]
        out += [(link, ROOT / link) for link in _LINK.findall(description)]
    return out


def test_every_path_in_the_map_exists():
    rows = map_rows((ROOT / "README.md").read_text())
    assert rows, "README has no 'Where things live' table"
    missing = [written for written, resolved in named_paths(rows) if not resolved.exists()]
    assert not missing, f"README's map names paths that do not exist: {missing}"


def test_the_map_names_every_subpackage_and_top_folder():
    named = {path.rstrip("/") for path, _ in map_rows((ROOT / "README.md").read_text())}
    subpackages = sorted(
        f"td3_rl/{d.name}" for d in (ROOT / "td3_rl").iterdir() if d.is_dir() and (d / "__init__.py").exists()
    )
    assert subpackages, "found no subpackages under td3_rl/"
    unnamed = [p for p in [*subpackages, *TOP_FOLDERS] if p not in named]
    assert not unnamed, f"README's map does not name {unnamed} (one row each: `path/` | what is there)"
