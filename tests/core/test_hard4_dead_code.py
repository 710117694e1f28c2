"""No unused imports in ssmc_addon (hardening round 4, item 4; pyflakes is not in the venvs, so a
small ast scan stands in for its "imported but unused" check).

An import is used when its bound name is read anywhere in the scope that imports it (nested
functions included), or listed in the module's `__all__`. Package `__init__.py` files are left
out (re-exports). Imports made only to check that a module is importable are listed in
INTENTIONAL with the reason.
"""
import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]

INTENTIONAL = {
    ("ssmc_addon/blender/compat.py", "oslquery"): "ensure_oslquery_importable: the import is the check",
    ("ssmc_addon/core/scale/scaleout.py", "dask"): "require_distributed: the import is the check",
}


def _direct(node):
    """The nodes of `node`'s own scope (class bodies included, nested functions not)."""
    for ch in ast.iter_child_nodes(node):
        if isinstance(ch, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda)):
            continue
        yield ch
        yield from _direct(ch)


def unused_imports(source: str, is_package_init: bool = False):
    """[(line, name)] of imports whose bound name is never read in their scope."""
    tree = ast.parse(source)
    exported = set()
    for n in tree.body:
        if isinstance(n, ast.Assign) and any(isinstance(t, ast.Name) and t.id == "__all__"
                                             for t in n.targets):
            exported |= {e.value for e in ast.walk(n.value) if isinstance(e, ast.Constant)}
    out = []
    scopes = [tree] + [n for n in ast.walk(tree) if isinstance(n, (ast.FunctionDef, ast.AsyncFunctionDef))]
    for scope in scopes:
        if scope is tree and is_package_init:
            continue
        read = {n.id for n in ast.walk(scope) if isinstance(n, ast.Name) and not isinstance(n.ctx, ast.Store)}
        for n in _direct(scope):
            if not isinstance(n, (ast.Import, ast.ImportFrom)):
                continue
            if isinstance(n, ast.ImportFrom) and n.module == "__future__":
                continue
            for a in n.names:
                name = a.asname or a.name.split(".")[0]
                if name != "*" and name not in read and name not in exported:
                    out.append((n.lineno, name))
    return out


def test_the_scan_finds_an_unused_import_and_accepts_used_ones():
    src = ("from __future__ import annotations\nimport math\nimport os\nfrom json import dumps\n"
           "__all__ = ['dumps']\n"
           "def f():\n    import struct\n    import re\n    return os.sep + re.escape('x')\n"
           "def g(x: 'int') -> int:\n    def h():\n        return math.pi\n    return h\n")
    assert unused_imports(src) == [(7, "struct")]
    assert unused_imports("import os\n", is_package_init=True) == []


def test_ssmc_addon_has_no_unused_imports():
    found = []
    for p in sorted((ROOT / "ssmc_addon").rglob("*.py")):
        rel = p.relative_to(ROOT).as_posix()
        for line, name in unused_imports(p.read_text(encoding="utf-8"), p.name == "__init__.py"):
            if (rel, name) not in INTENTIONAL:
                found.append(f"{rel}:{line}: {name}")
    assert found == []
