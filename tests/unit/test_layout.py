"""The house's layout rules that import-linter cannot check (docs/design.md §1.2).

Rooms of a readable size: no hand-written module over :data:`MAX_LINES` lines. No
private name (a leading underscore) imported from another module: a helper two
modules share is public in the module that owns it.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
PACKAGES = (ROOT / "src" / "dadhil", ROOT / "firmware_sim")
MAX_LINES = 800


def _modules() -> list[Path]:
    found = [p for pkg in PACKAGES for p in sorted(pkg.rglob("*.py"))]
    assert len(found) > 40, "or this test checks nothing"
    return found


def test_no_module_is_over_the_readable_size() -> None:
    long = {
        str(p.relative_to(ROOT)): n
        for p in _modules()
        if (n := len(p.read_text().splitlines())) > MAX_LINES
    }
    assert long == {}, f"split these along a real seam: {long}"


def test_no_private_name_is_imported_from_another_module() -> None:
    found = []
    for path in _modules():
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom) and (node.module or "").startswith(
                ("dadhil", "firmware_sim")
            ):
                found += [
                    f"{path.relative_to(ROOT)}:{node.lineno} {alias.name} from {node.module}"
                    for alias in node.names
                    if alias.name.startswith("_") and not alias.name.startswith("__")
                ]
    assert found == []


def test_no_import_circle_between_any_two_modules() -> None:
    """No module reaches itself through its imports (the strongly connected components
    of grimp's import graph, the one import-linter checks the contracts on, are single)."""
    grimp = pytest.importorskip("grimp")  # import-linter's graph library (the dev extra)
    graph = grimp.build_graph("dadhil", "firmware_sim")
    edges = {m: graph.find_modules_directly_imported_by(m) for m in graph.modules}
    assert sum(map(len, edges.values())) > 200, "or this test checks nothing"
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    circles: list[list[str]] = []

    def visit(v: str) -> None:  # Tarjan's strongly connected components
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in edges[v]:
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            part = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                part.append(w)
                if w == v:
                    break
            if len(part) > 1:
                circles.append(sorted(part))

    for module in sorted(graph.modules):
        if module not in index:
            visit(module)
    assert circles == []
