"""The package's modules import each other without cycles (DESIGN: imports point down).

Every ``import`` and ``from ... import`` of every module is read with :mod:`ast`, at module
level and inside functions alike (a deferred import still ties two modules together), except
those under ``if TYPE_CHECKING:`` (never executed). Relative names are resolved against the
importing module's package; ``from explore_slam.x import y`` counts as an import of
``explore_slam.x.y`` when that is a module, else of ``explore_slam.x``.
"""

from __future__ import annotations

import ast
from pathlib import Path

import explore_slam

PACKAGE = "explore_slam"
ROOT = Path(explore_slam.__file__).resolve().parent


def _modules() -> dict[str, Path]:
    """Every module of the package by dotted name (a package by its ``__init__``'s)."""
    out: dict[str, Path] = {}
    for path in sorted(ROOT.rglob("*.py")):
        parts = list(path.relative_to(ROOT.parent).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        out[".".join(parts)] = path
    return out


def _is_type_checking(test: ast.expr) -> bool:
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or (
        isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING"
    )


def _import_nodes(tree: ast.AST) -> list[ast.Import | ast.ImportFrom]:
    """Every import statement of ``tree`` outside ``if TYPE_CHECKING:`` blocks."""
    found: list[ast.Import | ast.ImportFrom] = []

    def visit(node: ast.AST) -> None:
        if isinstance(node, ast.If) and _is_type_checking(node.test):
            for child in node.orelse:
                visit(child)
            return
        if isinstance(node, ast.Import | ast.ImportFrom):
            found.append(node)
        for child in ast.iter_child_nodes(node):
            visit(child)

    visit(tree)
    return found


def _base_package(module: str, path: Path, level: int) -> str:
    """The package a relative import of ``level`` dots in ``module`` starts from."""
    parts = module.split(".")
    if path.name != "__init__.py":
        parts = parts[:-1]
    return ".".join(parts[: len(parts) - (level - 1)])


def _owner(name: str, modules: dict[str, Path]) -> str | None:
    """The package module ``name`` lives in (itself, or its longest module prefix)."""
    while name:
        if name in modules:
            return name
        name = name.rpartition(".")[0]
    return None


def import_graph() -> dict[str, set[str]]:
    """``{module: modules of the package it imports}``."""
    modules = _modules()
    graph: dict[str, set[str]] = {m: set() for m in modules}
    for module, path in modules.items():
        for node in _import_nodes(ast.parse(path.read_text(), str(path))):
            targets: list[str] = []
            if isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            else:
                base = node.module or ""
                if node.level:
                    pkg = _base_package(module, path, node.level)
                    base = f"{pkg}.{base}" if base else pkg
                targets = [f"{base}.{a.name}" for a in node.names] or [base]
            for t in targets:
                owner = _owner(t, modules)
                if owner is not None and owner != module:
                    graph[module].add(owner)
    return graph


def find_cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan), each sorted."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    out: list[list[str]] = []
    counter = 0

    def strong(v: str) -> None:
        nonlocal counter
        index[v] = low[v] = counter
        counter += 1
        stack.append(v)
        on_stack.add(v)
        for w in sorted(graph.get(v, ())):
            if w not in index:
                strong(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            strong(v)
    return sorted(out)


def test_no_import_cycles() -> None:
    cycles = find_cycles(import_graph())
    assert cycles == [], "import cycles: " + "; ".join(" <-> ".join(c) for c in cycles)


def test_the_graph_sees_deferred_and_relative_imports() -> None:
    graph = import_graph()
    # A function-level import: the sweep loads worlds only when it plans runs.
    assert "explore_slam.world" in graph["explore_slam.sweep"]
    # Module-level imports, and the world layer pointing down.
    assert "explore_slam.ground_truth" in graph["explore_slam.worldgen"]
    assert {"explore_slam.worldgen", "explore_slam.houseexpo"} <= graph["explore_slam.world"]
    # TYPE_CHECKING imports are not edges.
    assert "explore_slam.world" not in graph["explore_slam.sim.lidar"]


def test_find_cycles_on_a_known_graph() -> None:
    graph = {"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}, "e": {"e"}}
    assert find_cycles(graph) == [["a", "b", "c"]]
    assert find_cycles({"a": {"b"}, "b": set()}) == []


def test_relative_imports_resolve(tmp_path: Path) -> None:
    tree = ast.parse("from . import grid\nfrom ..errors import WorldError\n")
    nodes = _import_nodes(tree)
    assert [n.level for n in nodes if isinstance(n, ast.ImportFrom)] == [1, 2]
    sub = ROOT / "slam" / "icp.py"
    assert _base_package("explore_slam.slam.icp", sub, 1) == "explore_slam.slam"
    assert _base_package("explore_slam.slam.icp", sub, 2) == "explore_slam"
    init = ROOT / "slam" / "__init__.py"
    assert _base_package("explore_slam.slam", init, 1) == "explore_slam.slam"
