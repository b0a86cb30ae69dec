#!/usr/bin/env python3
"""Module and function sizes of the Python source: every module over the line limit, every
function over the function limit, every module docstring over the docstring limit.

    python .ci/sizes.py [--module-lines 500] [--function-lines 80] [--docstring-lines 30] [--all]

Exit status 1 when anything is over a limit. Lines count the source as written (blank and
comment lines included); a function's lines run from its ``def`` (decorators included) to its
last line.
"""

from __future__ import annotations

import argparse
import ast
import sys
from pathlib import Path

ROOTS = ("pbhw", "sim", "drivers", "calibration")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--module-lines", type=int, default=500)
    parser.add_argument("--function-lines", type=int, default=80)
    parser.add_argument("--docstring-lines", type=int, default=30)
    parser.add_argument("--all", action="store_true", help="also list the ten largest modules and functions")
    args = parser.parse_args(argv)
    root = Path(__file__).resolve().parent.parent
    modules: list[tuple[int, str]] = []
    functions: list[tuple[int, str]] = []
    docstrings: list[tuple[int, str]] = []
    for top in ROOTS:
        for path in sorted((root / top).rglob("*.py")):
            rel = path.relative_to(root).as_posix()
            text = path.read_text()
            tree = ast.parse(text)
            modules.append((len(text.splitlines()), rel))
            doc = ast.get_docstring(tree, clean=False)
            if doc is not None:
                docstrings.append((len(doc.splitlines()), rel))
            for node in ast.walk(tree):
                if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
                    first = min([node.lineno, *(d.lineno for d in node.decorator_list)])
                    functions.append((node.end_lineno - first + 1, f"{rel}:{node.lineno} {node.name}"))
    over = 0
    for what, rows, limit in (
        ("modules", modules, args.module_lines),
        ("functions", functions, args.function_lines),
        ("module docstrings", docstrings, args.docstring_lines),
    ):
        big = sorted((r for r in rows if r[0] > limit), reverse=True)
        over += len(big)
        print(f"{what} over {limit} lines: {len(big)} of {len(rows)} (largest {max(rows)[0]})")
        for n, name in big if big else (sorted(rows, reverse=True)[:10] if args.all else []):
            print(f"  {n:5d}  {name}")
    return 1 if over else 0


if __name__ == "__main__":
    sys.exit(main())
