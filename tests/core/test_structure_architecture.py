"""docs/architecture.md describes every module there is (issue #26: "a test fails when a core
module is missing from it"), and the package has no import cycle at all (any cycle fails: issue #26 item 1 broke the last ones)."""
from __future__ import annotations

import ast
import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
PKG = ROOT / "ssmc_addon"
DOC = (ROOT / "docs" / "architecture.md").read_text()


def _modules(area: str) -> list[str]:
    """The modules of an area, dotted below it ("hapke", or "physics.hapke" in a subpackage)."""
    return sorted(".".join(p.relative_to(PKG / area).with_suffix("").parts)
                  for p in (PKG / area).rglob("*.py") if p.stem != "__init__")


def test_every_core_module_is_in_the_architecture_doc():
    """Described in "## Core modules" (the generated "Core layout" table only lists names)."""
    section = DOC[DOC.index("## Core modules"):DOC.index("## Blender layer")]
    missing = [m for m in _modules("core") if not re.search(rf"`core\.{re.escape(m)}\b", section)]
    assert not missing, f"docs/architecture.md does not describe core modules: {missing}"


def test_every_blender_module_is_in_the_architecture_doc():
    section = DOC[DOC.index("## Blender layer"):DOC.index("## Command line")]
    missing = [m for m in _modules("blender")
               if not re.search(rf"`(blender\.)?{m}\b", section)]
    assert not missing, f"docs/architecture.md's Blender layer does not describe: {missing}"


def test_the_doc_check_fails_for_an_undescribed_module():
    assert not re.search(r"`core\.no_such_module\b", DOC)


def import_graph() -> dict[str, set[str]]:
    """module -> the package modules it imports (module level and inside functions alike)."""
    mods = {}
    for f in PKG.rglob("*.py"):
        parts = f.relative_to(ROOT).with_suffix("").parts
        name = ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
        mods[name] = f
    graph = {}
    for m, f in mods.items():
        pkg = m if f.name == "__init__.py" else m.rsplit(".", 1)[0]
        deps = set()
        for node in ast.walk(ast.parse(f.read_text())):
            if isinstance(node, ast.ImportFrom):
                if node.level:
                    base = pkg.split(".")[:len(pkg.split(".")) - (node.level - 1)]
                    b = ".".join(base + ([node.module] if node.module else []))
                else:
                    b = node.module or ""
                cands = [f"{b}.{a.name}" if f"{b}.{a.name}" in mods else b for a in node.names]
            elif isinstance(node, ast.Import):
                cands = [a.name for a in node.names]
            else:
                continue
            for d in cands:
                while d not in mods and "." in d:
                    d = d.rsplit(".", 1)[0]
                if d in mods and d != m and not m.startswith(d + "."):
                    deps.add(d)
        graph[m] = deps
    return graph


def cycles(graph) -> list[list[str]]:
    """Strongly connected components with more than one module (Tarjan)."""
    index, low, stack, on, out = {}, {}, [], set(), []

    def visit(v):
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in sorted(graph[v]):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


#: cycles allowed: none (issue #26 item 1 broke the last, blender.deferred <-> blender.render: the
#: Cycles primitives live in blender.cycles_io; ops_materials <-> props_ui before it)
KNOWN: list = []


def test_no_import_cycle():
    found = cycles(import_graph())
    new = [c for c in found if not any(set(c) <= set(k) for k in KNOWN)]
    assert not new, f"import cycles: {new}"


def test_the_cycle_check_finds_a_cycle():
    g = {"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}
    assert cycles(g) == [["a", "b", "c"]]


def test_blender_menus_do_not_respell_core_choices():
    """H-function menus and material classes come from the core (issue #26 item 3): a literal copy
    of the H methods or of library_schema.CLASSES in the Blender layer fails."""
    from ssmc_addon.core.physics import hfunc
    from ssmc_addon.core.materials import library_schema
    h_literal = re.compile(r"\(\s*[\"']hapke2002[\"']\s*,\s*[\"']Hapke")
    classes = library_schema.CLASSES
    found = []
    for f in sorted((PKG / "blender").glob("*.py")):
        text = f.read_text()
        if h_literal.search(text):
            found.append(f"{f.name}: H-function menu items spelled out (use core.physics.hfunc.H_CHOICES)")
        for node in ast.walk(ast.parse(text)):
            if isinstance(node, (ast.Tuple, ast.List)) and len(node.elts) >= 5:
                vals = [e.value for e in node.elts if isinstance(e, ast.Constant)]
                if len(vals) == len(node.elts) and set(vals) <= set(classes):
                    found.append(f"{f.name}:{node.lineno}: material classes spelled out "
                                 "(use core.materials.library_schema.CLASSES)")
    assert not found, found
    assert list(hfunc.H_CHOICES) == ["exact", "hapke2002", "hapke1981"] and set(hfunc.H_CHOICES) == set(hfunc.H_METHODS)
