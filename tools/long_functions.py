"""Print the longest functions in ssmc_addon/ (lines from `def` to the last line of the body).

Usage: python tools/long_functions.py [N] [PATH...]   (N longest, default 20; PATH default ssmc_addon)
"""
from __future__ import annotations

import ast
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def functions(paths):
    """(lines, 'file:qualified.name') for every function and method under paths."""
    out = []
    for base in paths:
        files = [base] if base.is_file() else sorted(base.rglob("*.py"))
        for f in files:
            tree = ast.parse(f.read_text(), filename=str(f))

            def walk(node, prefix):
                for child in ast.iter_child_nodes(node):
                    if isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef)):
                        name = prefix + child.name
                        out.append((child.end_lineno - child.lineno + 1,
                                    f"{f.relative_to(ROOT) if f.is_relative_to(ROOT) else f}:{name}"))
                        walk(child, name + ".")
                    elif isinstance(child, ast.ClassDef):
                        walk(child, prefix + child.name + ".")
            walk(tree, "")
    return sorted(out, reverse=True)


def main(argv):
    n = int(argv[0]) if argv and argv[0].isdigit() else 20
    rest = argv[1:] if argv and argv[0].isdigit() else argv
    paths = [Path(p).resolve() for p in rest] or [ROOT / "ssmc_addon"]
    for lines, name in functions(paths)[:n]:
        print(f"{lines:5d}  {name}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
