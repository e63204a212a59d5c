"""The layout holds: import contracts (lint-imports), no import cycles, short functions."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import grimp

REPO = Path(__file__).resolve().parents[1]
PACKAGES = ("r3_ops", "r3_assets", "storage")
MAX_FUNCTION_LINES = 80


def test_import_contracts_of_pyproject_are_kept():
    """r3_ops imports no Dagster, storage or assets; storage no algorithm; layers point down."""
    lint = Path(sys.executable).with_name("lint-imports")
    result = subprocess.run([str(lint)], cwd=REPO, capture_output=True, text=True)
    assert result.returncode == 0, result.stdout + result.stderr
    assert "0 broken" in result.stdout


def _cycles(edges: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components with more than one member (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found: list[list[str]] = []

    def visit(node: str) -> None:
        index[node] = low[node] = len(index)
        stack.append(node)
        on_stack.add(node)
        for nxt in sorted(edges.get(node, ())):
            if nxt not in index:
                visit(nxt)
                low[node] = min(low[node], low[nxt])
            elif nxt in on_stack:
                low[node] = min(low[node], index[nxt])
        if low[node] == index[node]:
            component = []
            while True:
                member = stack.pop()
                on_stack.discard(member)
                component.append(member)
                if member == node:
                    break
            if len(component) > 1:
                found.append(sorted(component))

    for node in sorted(edges):
        if node not in index:
            visit(node)
    return found


def test_cycle_finder_finds_a_planted_cycle():
    assert _cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
    assert _cycles({"a": {"b"}, "b": set()}) == []


def test_no_module_imports_itself_through_others():
    """No import cycle between modules, function-local imports included (grimp sees them)."""
    graph = grimp.build_graph(*PACKAGES, include_external_packages=False)
    edges = {m: set(graph.find_modules_directly_imported_by(m)) for m in graph.modules}
    # a package's __init__ importing its own modules is not a cycle of the code's layering
    edges = {m: {d for d in ds if not m.startswith(d + ".")} for m, ds in edges.items()}
    assert _cycles(edges) == []


def _is_numba_kernel(node: ast.FunctionDef) -> bool:
    return any("jit" in ast.unparse(d) for d in node.decorator_list)


def test_no_function_is_longer_than_80_lines_outside_numba_kernels():
    long = []
    for folder in (*PACKAGES, "tests", "bench"):
        for path in sorted((REPO / folder).rglob("*.py")):
            for node in ast.walk(ast.parse(path.read_text(), str(path))):
                if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)) \
                        and not _is_numba_kernel(node):
                    lines = node.end_lineno - node.lineno + 1
                    if lines > MAX_FUNCTION_LINES:
                        long.append(f"{path.relative_to(REPO)}:{node.lineno} {node.name} ({lines})")
    assert long == []


def test_import_map_of_the_architecture_doc_is_current():
    """docs/ARCHITECTURE.md's picture equals the one drawn from today's imports."""
    sys.path.insert(0, str(REPO / "docs"))
    try:
        import import_map
    finally:
        sys.path.pop(0)
    text = import_map.ARCHITECTURE.read_text()
    assert import_map.current_block(text) == import_map.block(), \
        "run `python docs/import_map.py --write`"


def test_tests_import_their_helpers_as_support_not_tests_support():
    """`make test` runs `.venv/bin/pytest`, which puts tests/ on sys.path, not the repository root.

    `from tests.support ...` then fails at collection on a clean clone (it only works under
    `python -m pytest`, which adds the working directory).
    """
    wrong = []
    for path in sorted((REPO / "tests").rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            names = [node.module or ""] if isinstance(node, ast.ImportFrom) else \
                [alias.name for alias in node.names] if isinstance(node, ast.Import) else []
            wrong += [f"{path.relative_to(REPO)}:{node.lineno} {name}"
                      for name in names if name == "tests" or name.startswith("tests.")]
    assert wrong == []
