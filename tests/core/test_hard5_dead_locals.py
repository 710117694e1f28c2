"""No local variable of ssmc_addon that is assigned and never read (hardening round 5, item 4;
pyflakes is not in the venvs, so a small ast scan stands in for its "local variable is assigned
to but never used"). core/render/raster.py's `render_raster` set `buf = None` in its Dask branch
and bound `buf` in its numpy branch, and read it nowhere.

A local is a name a function assigns by a plain statement (`x = ...`, `x: T = ...`, `x += ...`)
in its own body (nested functions, lambdas and classes are their own scopes); it is used when
the name is read anywhere in the function, nested scopes included (closures), or declared global /
nonlocal. Names starting with `_` are meant to be unused (`sh, _buf, svf = ...`). Tuple targets
are not counted (as pyflakes: unpacking names every element)."""
import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
pytestmark = pytest.mark.core


def _own(node):
    """The nodes of a function's own body (nested functions, lambdas, classes left out)."""
    for ch in ast.iter_child_nodes(node):
        if isinstance(ch, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda, ast.ClassDef)):
            continue
        yield ch
        yield from _own(ch)


def unused_locals(source: str):
    """[(line, function, name)] of plain local assignments whose name is never read."""
    out = []
    for fn in ast.walk(ast.parse(source)):
        if not isinstance(fn, (ast.FunctionDef, ast.AsyncFunctionDef)):
            continue
        read, declared = set(), set()
        for n in ast.walk(fn):
            if isinstance(n, ast.Name) and not isinstance(n.ctx, ast.Store):
                read.add(n.id)
            elif isinstance(n, (ast.Global, ast.Nonlocal)):
                declared.update(n.names)
        first = {}
        for n in _own(fn):
            if isinstance(n, (ast.Assign, ast.AnnAssign, ast.AugAssign)):
                for t in (n.targets if isinstance(n, ast.Assign) else [n.target]):
                    if isinstance(t, ast.Name):
                        first.setdefault(t.id, n.lineno)
        out += [(line, fn.name, name) for name, line in first.items()
                if name not in read and name not in declared and not name.startswith("_")]
    return sorted(out)


def test_the_scan_finds_an_unused_local_and_accepts_used_ones():
    src = ("def f(a):\n"
           "    buf = None\n"                     # 2: never read
           "    n = 1\n    n += a\n"              # read below
           "    sh, buf2, svf = a\n"              # tuple target: not counted
           "    def g():\n        return n\n"     # a closure reads n
           "    _skip = 3\n"
           "    return g, sh, svf\n"
           "def h():\n    global G\n    G = 1\n    k: int = 2\n")
    assert unused_locals(src) == [(2, "f", "buf"), (13, "h", "k")]


def test_render_raster_of_main_had_the_unused_buf():
    """What was wrong (main's code, as the issue found it), so the scan is known to catch it."""
    src = ("def render_raster(how):\n    if how == 'numpy':\n        sh, buf, svf = 1, 2, 3\n"
           "    else:\n        sh, svf = 1, 3\n        buf = None\n    return sh, svf\n")
    assert unused_locals(src) == [(6, "render_raster", "buf")]


def test_ssmc_addon_has_no_unused_locals():
    found = []
    for p in sorted((ROOT / "ssmc_addon").rglob("*.py")):
        rel = p.relative_to(ROOT).as_posix()
        found += [f"{rel}:{line}: {fn}: {name}" for line, fn, name in unused_locals(p.read_text(encoding="utf-8"))]
    assert found == []
