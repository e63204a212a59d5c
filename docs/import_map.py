"""The package map of docs/ARCHITECTURE.md, drawn from the code's own imports.

``python docs/import_map.py`` prints a Mermaid flowchart: one node per package of ``r3_ops``,
``r3_assets`` and ``storage`` (their second level), an edge where a module of one imports a
module of the other (function-local imports included; grimp reads them all).
``python docs/import_map.py --write`` replaces the block between the markers in
docs/ARCHITECTURE.md; tests/test_architecture.py checks that the block is current.
"""

from __future__ import annotations

import sys
from pathlib import Path

import grimp

PACKAGES = ("r3_ops", "r3_assets", "storage")
ARCHITECTURE = Path(__file__).with_name("ARCHITECTURE.md")
BEGIN, END = "<!-- import map: begin -->", "<!-- import map: end -->"


def package_edges() -> set[tuple[str, str]]:
    """(importer, imported) pairs between second-level packages (``r3_ops.perception``, ...)."""
    graph = grimp.build_graph(*PACKAGES, include_external_packages=False)

    def group(module: str) -> str:
        return ".".join(module.split(".")[:2])

    return {(group(m), group(d)) for m in graph.modules
            for d in graph.find_modules_directly_imported_by(m) if group(m) != group(d)}


def mermaid() -> str:
    """The flowchart, top-level packages as subgraphs, nodes and edges sorted."""
    edges = package_edges()
    nodes = sorted({n for edge in edges for n in edge})
    ident = {n: n.replace(".", "_") for n in nodes}
    lines = ["```mermaid", "flowchart TD"]
    for top in PACKAGES:
        members = [n for n in nodes if n.split(".")[0] == top]
        lines.append(f"  subgraph {top}")
        lines += [f"    {ident[n]}[{n.split('.', 1)[1] if '.' in n else n}]" for n in members]
        lines.append("  end")
    lines += [f"  {ident[a]} --> {ident[b]}" for a, b in sorted(edges)]
    lines.append("```")
    return "\n".join(lines)


def block() -> str:
    return f"{BEGIN}\n{mermaid()}\n{END}"


def current_block(text: str) -> str:
    start, end = text.index(BEGIN), text.index(END) + len(END)
    return text[start:end]


if __name__ == "__main__":
    if "--write" in sys.argv[1:]:
        text = ARCHITECTURE.read_text()
        ARCHITECTURE.write_text(text.replace(current_block(text), block()))
    else:
        print(mermaid())
