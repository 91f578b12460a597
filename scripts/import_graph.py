"""Print ravla's import graph by package (grimp, the graph import-linter checks its contracts on).

One line per package of ravla/ (``ravla.data``, ``ravla.runner``, ...): the other packages of ravla
it imports, directly, counting imports inside functions too. Cycles between packages are listed
at the end. Usage: ``python scripts/import_graph.py``.
"""

from __future__ import annotations

import sys

import grimp


def package_of(module: str) -> str:
    parts = module.split(".")
    return ".".join(parts[:2])


def main() -> int:
    graph = grimp.build_graph("ravla")
    edges: dict[str, set[str]] = {}
    for mod in graph.modules:
        src = package_of(mod)
        edges.setdefault(src, set())
        for imp in graph.find_modules_directly_imported_by(mod):
            dst = package_of(imp)
            if dst != src and dst != "ravla":
                edges[src].add(dst)
    for src in sorted(edges):
        if src == "ravla":
            continue
        print(f"{src:<22} -> {', '.join(sorted(d.removeprefix('ravla.') for d in edges[src])) or '-'}")
    cycles = sorted({tuple(sorted((a, b))) for a in edges for b in edges[a] if a in edges.get(b, set())})
    print("\ncycles between packages:", ", ".join(f"{a} <-> {b}" for a, b in cycles) or "none")
    return 0


if __name__ == "__main__":
    sys.exit(main())
