#!/usr/bin/env python3
"""Fail on any import cycle between the modules of ``pbhw`` (function-level imports included,
``TYPE_CHECKING`` imports not): the strongly connected components of grimp's import graph.

Run from a folder holding the installed layout (``make lint`` builds one in build/importlint).
"""

from __future__ import annotations

import sys

import grimp


def cycles(package: str = "pbhw") -> list[list[str]]:
    """The groups of modules that import each other, directly or through others (Tarjan)."""
    graph = grimp.build_graph(package, exclude_type_checking_imports=True)
    edges = {m: sorted(graph.find_modules_directly_imported_by(m)) for m in sorted(graph.modules)}
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found: list[list[str]] = []

    def visit(v: str) -> None:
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
            group = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                group.append(w)
                if w == v:
                    break
            if len(group) > 1:
                found.append(sorted(group))

    sys.setrecursionlimit(max(10_000, sys.getrecursionlimit()))
    for module in edges:
        if module not in index:
            visit(module)
    return found


if __name__ == "__main__":
    groups = cycles()
    for group in groups:
        print("import cycle:", " <-> ".join(group))
    print(f"import cycles: {len(groups)}")
    sys.exit(1 if groups else 0)
