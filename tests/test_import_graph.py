"""td3_rl's modules import each other without a cycle, lazy imports included, and no module
imports another's private name.

The graph is read from the source (every ``import`` statement, those inside functions
too), so an import hidden in a function to dodge a cycle shows up here. Imports under
``if TYPE_CHECKING:`` run only for type checkers and are left out.
"""

from __future__ import annotations

import ast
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
