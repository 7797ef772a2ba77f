"""td3_rl's modules import each other without a cycle, lazy imports included, no module
imports another's private name, and each tier imports only what docs/design.md's tier table
says.

The graph is read from the source (every ``import`` statement, those inside functions
too), so an import hidden in a function to dodge a cycle shows up here. Imports under
``if TYPE_CHECKING:`` run only for type checkers and are left out.
"""

from __future__ import annotations

import ast
import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = ROOT / "td3_rl"


def _module_name(path: Path) -> str:
    parts = path.relative_to(ROOT).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


MODULES = {_module_name(p): p for p in PACKAGE.rglob("*.py")}


def _type_checking_lines(tree: ast.AST) -> set[int]:
    lines: set[int] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.If) and "TYPE_CHECKING" in ast.unparse(node.test):
            for inner in node.body:
                lines.update(range(inner.lineno, inner.end_lineno + 1))
    return lines


def _imports(name: str, path: Path) -> list[tuple[str, str | None, int]]:
    """``(module, imported name or None, line)`` of each td3_rl import in one module."""
    tree = ast.parse(path.read_text())
    skip = _type_checking_lines(tree)
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    out = []
    for node in ast.walk(tree):
        if getattr(node, "lineno", None) in skip:
            continue
        if isinstance(node, ast.Import):
            out += [(a.name, None, node.lineno) for a in node.names if a.name.split(".")[0] == "td3_rl"]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join(anchor + ([node.module] if node.module else []))
            if base.split(".")[0] == "td3_rl":
                out += [(base, a.name, node.lineno) for a in node.names]
    return out


def _edges() -> dict[str, set[str]]:
    """Module -> the td3_rl modules it imports (a ``from pkg import mod`` counts as ``pkg.mod``)."""
    graph: dict[str, set[str]] = {name: set() for name in MODULES}
    for name, path in MODULES.items():
        for base, imported, _ in _imports(name, path):
            target = f"{base}.{imported}" if f"{base}.{imported}" in MODULES else base
            if target in MODULES and target != name:
                graph[name].add(target)
    return graph


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan's algorithm)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    found: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        for w in graph[v]:
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                found.append(sorted(component))

    for v in graph:
        if v not in index:
            visit(v)
    return found


# A package's __init__ re-exports its modules' names (lazily, through td3_rl._lazy): it is the
# package's front door, not a module with a job, so the edges into it are left out.
def _without_package_fronts(graph: dict[str, set[str]]) -> dict[str, set[str]]:
    fronts = {name for name, path in MODULES.items() if path.name == "__init__.py"}
    return {v: {w for w in ws if w not in fronts} for v, ws in graph.items()}


def test_no_import_cycle_lazy_imports_included():
    cycles = _cycles(_without_package_fronts(_edges()))
    assert not cycles, f"import cycles among td3_rl's modules: {cycles}"


def test_the_check_finds_a_cycle():
    assert _cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]


def test_no_module_imports_a_private_name_of_another():
    private = [
        f"{MODULES[name].relative_to(ROOT)}:{line}: {base}.{imported}"
        for name, path in MODULES.items()
        for base, imported, line in _imports(name, path)
        if imported and imported.startswith("_") and not imported.startswith("__") and base != name
    ]
    assert not private, "private names imported from another module:\n" + "\n".join(private)


# docs/design.md's tier table, "imports from td3_rl"; the top-level errors and _lazy are open to all.
TIER_IMPORTS = {
    "objectives": {"modules", "_fast"},
    "modules": {"_fast"},
    "trainers": {"objectives", "modules", "envs", "data", "run_folder", "_fast"},
    "run_folder": set(),
    "envs": set(),
    "data": set(),
    "cli": {"trainers", "envs", "run_folder", "_fast"},
    "_fast": {"modules", "envs"},
}


def _tier(module: str) -> str | None:
    """The tier of a module (``td3_rl.cli.app`` -> ``cli``), None for the top level."""
    parts = module.split(".")
    return parts[1] if len(parts) > 2 or (len(parts) == 2 and MODULES[module].name == "__init__.py") else None


def test_each_tier_imports_only_what_the_design_table_says():
    assert set(TIER_IMPORTS) == {_tier(m) for m in MODULES} - {None}, "a tier is missing from TIER_IMPORTS"
    text = (ROOT / "docs" / "design.md").read_text()
    for tier, allowed in TIER_IMPORTS.items():
        row = re.search(rf"^\| `td3_rl/{tier}/` \|.*\| (.*) \|$", text, re.MULTILINE)
        assert row, f"docs/design.md's tier table has no row for {tier}"
        named = set(re.findall(r"`(\w+)`", row.group(1)))
        assert allowed <= named, f"docs/design.md's row for {tier} does not name {sorted(allowed - named)}"
    beyond = sorted(
        f"{v} -> {w}"
        for v, ws in _edges().items()
        for w in ws
        if _tier(v) and _tier(w) and _tier(w) != _tier(v) and _tier(w) not in TIER_IMPORTS[_tier(v)]
    )
    assert not beyond, "imports across tiers that docs/design.md's tier table does not allow:\n" + "\n".join(beyond)
