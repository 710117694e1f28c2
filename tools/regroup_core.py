#!/usr/bin/env python3
"""Group ssmc_addon/core/ into subpackages by area, and remove the re-export shims (issue #26 item 3).

    python tools/regroup_core.py            # apply: git mv + rewrite every reference, print each change
    python tools/regroup_core.py --check    # change nothing; exit 1 (listing the changes) if any is due
    python tools/regroup_core.py --allow-dirty   # apply although the work tree has uncommitted changes

What it does, all of it computed on an in-memory copy of the tracked (and untracked, not ignored)
text files before anything is written:

1. **Moves.** Every core module is placed by `MAPPING` (module -> subpackage of `PACKAGES`).
   `git mv ssmc_addon/core/X.py ssmc_addon/core/<pkg>/X.py`; each subpackage gets an `__init__.py`
   holding only a docstring (no re-exports). A core module the mapping does not place (flat, or
   in a subpackage) is refused: exit 2, listing them (add them to `MAPPING`). A module already in
   its subpackage is left where it is, so a second run changes nothing.
2. **References.** `from ssmc_addon.core import X` / `from ..core import X` (regrouped by new
   parent package, one statement per parent), `from ssmc_addon.core.X import ...`, relative
   imports inside the core at their new depth (`from . import X`, `from .X import`,
   `from ..errors import` -> `from ...errors import`), both recomputed with the `ast` module;
   dotted names anywhere in text (`import ssmc_addon.core.X`, monkeypatch targets
   "ssmc_addon.core.X.f", `-m ssmc_addon.core.X`, `core.X` in docs, TOML and JSON) and paths
   `ssmc_addon/core/X.py` / `core/X.py` with word-boundary regexes; `Path(__file__)` depth in a
   moved module (`.parent` chains and `parents[N]`; any other use of `__file__` there is refused).
3. **Shims.** A module of `ssmc_addon.core` or `ssmc_addon.blender` (not a package `__init__`)
   that binds a name by `from <another ssmc_addon module> import name` and whose callers take
   that name from it (`from M import name`, or `M.name` through a module alias) is a re-export
   shim: its callers are rewritten to import from the module that defines the name (an import of
   that module is added next to the alias's own import where needed), then the name is dropped
   from M's imports when M itself does not use it, and from M's `__all__`. A name still patched
   through M (`setattr(M, "name", ...)`, "ssmc_addon....M.name" strings) is kept and reported.
4. **docs/architecture.md** gets the generated "Core layout" section (between the markers below)
   from `PACKAGES` and `MAPPING`, so the doc and the code stay in step.

Files never edited: this script, its test (tests/core/test_structure_regroup.py) and
requirements/*.txt (pinned; a comment there naming `core.scaleout` is left for the maintainer).
Exit status: 0 done / nothing to do, 1 (--check) changes are due, 2 refused (unplaced modules, a
dirty work tree, an unhandled `__file__`), with the reason on stderr.
"""
from __future__ import annotations

import argparse
import ast
import difflib
import io
import re
import subprocess
import sys
import textwrap
import tokenize
from pathlib import Path, PurePosixPath

#: subpackage -> what it holds (its __init__ docstring and the doc's layout table)
PACKAGES = {
    "physics": "the Hapke-Shepard model and its inputs: geometry, H-function, parameters and their "
               "declaration, the equation's terms, spectral bands, solar position, illumination",
    "files": "files in and out: package paths, atomic writes and run folders, bounded text reading, "
             "render outputs (EXR, render.json, PNG), Cloud-Optimised GeoTIFF / ENVI, STAC items",
    "terrain": "elevation models and class maps: DEM assembly, raster codecs, georeferencing and "
               "projection, tiled DEM mosaics, sky-view factor",
    "materials": "the SSMC materials library: entries, schema, importers of spectra, browser "
                 "previews",
    "fit": "the inverse model on measurements: goniometer measurements, the fit and its "
           "diagnostics, reports, entries learned from an image's training areas",
    "render": "the render method and plan: scene file, render plan, method choice, the deferred and "
              "raster methods, band arithmetic, accuracy estimate, Pareto and failure maps",
    "shading": "shaders and real-time materials: the shading program, its parameters and baked "
               "tables, sensor-view LUTs, the paper's Section 4 mapping and its rung",
    "sensing": "sensors and real images: band presets, spectral responses, sensor noise, sensor "
               "products in, atmosphere, topographic correction",
    "classification": "per-pixel classification: the model, what it accepts, goodness of fit and "
                      "the unexplained label",
    "scale": "scale-out on Dask: tiled renders and tiled classification",
}

#: core module -> subpackage. A module merged later must be added here (the script refuses
#: otherwise). Names not in the tree are skipped (fit_model / fit_diagnostics: split26's split of
#: fitting.py; classify_read, realtime_rung: names other branches of issue #26 may create).
MAPPING = {
    # physics
    "geometry": "physics", "hfunc": "physics", "hapke": "physics", "params": "physics",
    "paramspec": "physics", "spectral": "physics", "solar": "physics", "illumination": "physics",
    # files
    "paths": "files", "atomic": "files", "textread": "files", "outputs": "files", "cog": "files",
    "stac": "files",
    # terrain
    "dem": "terrain", "rasters": "terrain", "georef": "terrain", "demtiles": "terrain",
    "skyview": "terrain",
    # materials
    "library": "materials", "library_schema": "materials", "importers": "materials",
    "previews": "materials",
    # fit
    "measurements": "fit", "fitting": "fit", "fit_report": "fit", "imagefit": "fit",
    "fit_model": "fit", "fit_diagnostics": "fit",
    # render
    "scene": "render", "renderplan": "render", "methodchoice": "render", "deferred": "render",
    "raster": "render", "bandkernel": "render", "accuracy": "render", "pareto": "render",
    "failuremaps": "render", "rendermethods": "render", "renderrun": "render",
    # shading
    "shaderexpr": "shading", "shaderparams": "shading", "shadertables": "shading",
    "shaderlut": "shading", "realtime": "shading", "rtrung": "shading", "realtime_rung": "shading",
    # sensing
    "sensor": "sensing", "srf": "sensing", "noise": "sensing", "imagery": "sensing",
    "atmosphere": "sensing", "topocorr": "sensing",
    # classification
    "classify": "classification", "classify_inputs": "classification",
    "classify_read": "classification", "goodness": "classification",
    # scale
    "scaleout": "scale", "scaleclassify": "scale", "rastertiles": "scale",
}

ROOT = Path(__file__).resolve().parents[1]
CORE = "ssmc_addon/core"
#: never rewritten: this script, its test, the pinned requirements
SELF = ("tools/regroup_core.py", "tests/core/test_structure_regroup.py")
SKIP_PREFIXES = ("requirements/",)
TEXT_SUFFIXES = {".py", ".md", ".toml", ".json", ".txt", ".ini", ".cfg", ".sh", ".yml", ".yaml",
                 ".rst", ".osl", ".ssmc", ".csv"}
MAX_FILE_BYTES = 8 << 20
WIDTH = 110
DOC = "docs/architecture.md"
BEGIN = "<!-- BEGIN core layout: generated by tools/regroup_core.py from its MAPPING; do not edit -->"
END = "<!-- END core layout -->"


class Refused(Exception):
    """The tree cannot be regrouped as it is (exit 2)."""


# --------------------------------------------------------------------------------------------
# the tree in memory
# --------------------------------------------------------------------------------------------
class Tree:
    def __init__(self, root: Path):
        self.root = root
        out = subprocess.run(["git", "ls-files", "-z", "--cached", "--others", "--exclude-standard"],
                             cwd=root, capture_output=True, check=True).stdout.decode()
        self.text: dict[str, str] = {}
        for rel in sorted(set(filter(None, out.split("\0")))):
            p = root / rel
            if p.is_symlink() or not p.is_file():
                continue
            if PurePosixPath(rel).suffix not in TEXT_SUFFIXES or p.stat().st_size > MAX_FILE_BYTES:
                continue
            try:
                self.text[rel] = p.read_text(encoding="utf-8")
            except UnicodeDecodeError:
                continue
        self.orig = dict(self.text)
        self.moves: list[tuple[str, str]] = []
        self.created: list[str] = []
        self.notes: list[str] = []

    def move(self, old: str, new: str):
        self.text[new] = self.text.pop(old)
        self.moves.append((old, new))

    def origin(self, path: str) -> str:
        for old, new in self.moves:
            if new == path:
                return old
        return path

    def editable(self, path: str) -> bool:
        return path not in SELF and not path.startswith(SKIP_PREFIXES)

    def py_files(self):
        return [p for p in self.text if p.endswith(".py")]


def modname(path: str) -> str:
    parts = PurePosixPath(path).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def package_of(path: str) -> str:
    m = modname(path)
    return m if path.endswith("__init__.py") else m.rsplit(".", 1)[0]


def resolve(pkg: str, node: ast.ImportFrom) -> str | None:
    """The absolute module an ImportFrom names, for a file in package `pkg` (None: not resolvable)."""
    if not node.level:
        return node.module or ""
    if not pkg:
        return None
    parts = pkg.split(".")
    if node.level - 1 > len(parts) - 1:
        return None
    base = parts[:len(parts) - (node.level - 1)]
    return ".".join(base + ([node.module] if node.module else []))


def relative(target: str, pkg: str) -> str:
    t, p = target.split("."), pkg.split(".")
    c = 0
    while c < min(len(t), len(p)) and t[c] == p[c]:
        c += 1
    return "." * (len(p) - c + 1) + ".".join(t[c:])


class Edits:
    """Non-overlapping text edits by (line, byte column) as ast gives them."""

    def __init__(self, text: str):
        self.text = text
        self.lines = text.splitlines(keepends=True)
        self.starts = [0]
        for ln in self.lines:
            self.starts.append(self.starts[-1] + len(ln))
        self.edits: list[tuple[int, int, str]] = []

    def offset(self, lineno: int, col_bytes: int) -> int:
        line = self.lines[lineno - 1]
        return self.starts[lineno - 1] + len(line.encode()[:col_bytes].decode(errors="ignore"))

    def line_start(self, lineno: int) -> int:
        return self.starts[min(lineno - 1, len(self.lines))]

    def add(self, start: int, end: int, new: str):
        self.edits.append((start, end, new))

    def apply(self) -> str:
        text = self.text
        last = None
        for start, end, new in sorted(self.edits, key=lambda e: (e[0], e[1]), reverse=True):
            if last is not None and end > last:
                raise Refused(f"overlapping edits at offset {start}")
            text = text[:start] + new + text[end:]
            last = start
        return text


def comments_in(segment: str) -> list[str]:
    out = []
    try:
        for tok in tokenize.generate_tokens(io.StringIO(segment).readline):
            if tok.type == tokenize.COMMENT:
                out.append(tok.string)
    except (tokenize.TokenError, IndentationError, SyntaxError):
        pass
    return out


def render_from(mod: str, names: list[str], indent: str, comment: str) -> str:
    head = f"from {mod} import "
    suffix = f"  {comment}" if comment else ""
    one = indent + head + ", ".join(names)
    if len(one) + len(suffix) <= WIDTH:
        return one + suffix
    pad = " " * len(indent + head + "(")
    lines, cur = [], indent + head + "("
    for i, n in enumerate(names):
        tok = n + (", " if i < len(names) - 1 else ")")
        if cur.strip() and not cur.endswith("(") and len(cur + tok.rstrip()) > WIDTH:
            lines.append(cur.rstrip())
            cur = pad
        cur += tok
    lines.append(cur)
    lines[0] += suffix
    return "\n".join(lines)


def alias_text(a: ast.alias) -> str:
    return a.name + (f" as {a.asname}" if a.asname else "")


def rewrite_import_from(ed: Edits, node: ast.ImportFrom, groups: list[tuple[str, list[str]]],
                        relative_to: str | None, comment_filter=None):
    """Replace one ImportFrom by one statement per (absolute base, [alias texts]) group."""
    stmts_mods = [(relative(b, relative_to) if relative_to else b, names) for b, names in groups]
    first = ed.lines[node.lineno - 1]
    indent = first[:len(first.encode()[:node.col_offset].decode(errors="ignore"))]
    seg_start = ed.offset(node.lineno, node.col_offset)
    seg_end = ed.offset(node.end_lineno, node.end_col_offset)
    tail = ed.lines[node.end_lineno - 1][len(ed.lines[node.end_lineno - 1].encode()[:node.end_col_offset]
                                              .decode(errors="ignore")):]
    alone = not indent.strip() and (not tail.strip() or tail.strip().startswith("#"))
    if alone:
        start = ed.line_start(node.lineno)
        end = ed.line_start(node.end_lineno + 1)
        comments = comments_in(ed.text[start:end])
        if comment_filter:
            comments = [c for c in map(comment_filter, comments) if c]
        comment = " ".join(comments)
        body = "\n".join(render_from(m, n, indent, comment) for m, n in stmts_mods)
        newline = "\n" if ed.text[start:end].endswith("\n") else ""
        ed.add(start, end, (body + newline) if stmts_mods else "")
    else:
        body = "; ".join(f"from {m} import {', '.join(n)}" for m, n in stmts_mods) or "pass"
        ed.add(seg_start, seg_end, body)


def unshim_comment(c: str) -> str:
    """A comment of an import whose names are all used now: no F401 waiver, no "re-exported" note."""
    c = re.sub(r"\s*\([^)]*re-export[^)]*\)", "", c)
    c = re.sub(r";?\s*re-exported\b[^#]*$", "", c)
    m = re.search(r"noqa:\s*([A-Z0-9]+(?:\s*,\s*[A-Z0-9]+)*)", c)
    if m:
        codes = [x.strip() for x in m.group(1).split(",") if x.strip() and x.strip() != "F401"]
        c = c[:m.start()] + (f"noqa: {','.join(codes)}" if codes else "") + c[m.end():]
    c = re.sub(r"#\s*$", "", c.rstrip()).rstrip()
    return "# " + c.lstrip("# ").strip() if c.strip("# ") else ""


def group(pairs: list[tuple[str, str]]) -> list[tuple[str, list[str]]]:
    out: dict[str, list[str]] = {}
    for base, text in pairs:
        out.setdefault(base, []).append(text)
    return list(out.items())


# --------------------------------------------------------------------------------------------
# 1. placement and moves
# --------------------------------------------------------------------------------------------
def placement(tree: Tree) -> dict[str, str | None]:
    """Core module -> the subpackage it is in now (None: directly under core/)."""
    found: dict[str, str | None] = {}
    unplaced = []
    for path in tree.text:
        parts = PurePosixPath(path).parts
        if parts[:2] != ("ssmc_addon", "core") or not path.endswith(".py") or parts[-1] == "__init__.py":
            continue
        if len(parts) == 3:
            found[parts[2][:-3]] = None
        elif len(parts) == 4:
            found[parts[3][:-3]] = parts[2]
        else:
            unplaced.append(path)
    clash = sorted(set(found) & set(PACKAGES))
    if clash:
        raise Refused(f"core modules named like a subpackage: {clash}")
    unplaced += sorted(f"{CORE}/{(p + '/') if p else ''}{m}.py" for m, p in found.items()
                       if m not in MAPPING)
    if unplaced:
        raise Refused("core modules the MAPPING does not place (add them to tools/regroup_core.py): "
                      + ", ".join(unplaced))
    bad = sorted({p for p in MAPPING.values() if p not in PACKAGES})
    if bad:
        raise Refused(f"MAPPING names subpackages missing from PACKAGES: {bad}")
    return found


def init_text(pkg: str) -> str:
    head = textwrap.fill(f'"""Core subpackage `{pkg}`: {PACKAGES[pkg]}.', 100, break_on_hyphens=False)
    return (f'{head}\n\nGrouped by tools/regroup_core.py; the layout is in docs/architecture.md '
            '("Core layout").\n"""\n')


def plan_moves(tree: Tree) -> dict[str, str]:
    """Apply the moves to the tree; return {old dotted module: new dotted module}."""
    found = placement(tree)
    renames = {}
    for mod, cur in sorted(found.items()):
        want = MAPPING[mod]
        if cur == want:
            continue
        old = f"{CORE}/{(cur + '/') if cur else ''}{mod}.py"
        new = f"{CORE}/{want}/{mod}.py"
        tree.move(old, new)
        renames[modname(old)] = modname(new)
    for pkg in sorted(set(MAPPING[m] for m in found)):
        init = f"{CORE}/{pkg}/__init__.py"
        if init not in tree.text:
            tree.text[init] = init_text(pkg)
            tree.created.append(init)
    return renames


def fix_file_depth(tree: Tree, path: str, deeper: int):
    """A moved module's `Path(__file__)` paths reach as far up as before."""
    if not deeper:
        return
    out = []
    for i, line in enumerate(tree.text[path].splitlines(keepends=True), 1):
        if "__file__" in line and not line.lstrip().startswith("#"):
            new = re.sub(r"(__file__\)(?:\.resolve\(\))?\.parents\[)(\d+)\]",
                         lambda m: f"{m.group(1)}{int(m.group(2)) + deeper}]", line)
            if new == line:
                new = re.sub(r"(__file__\)(?:\.resolve\(\))?)((?:\.parent)+)(?!s)",
                             lambda m: m.group(1) + m.group(2) + ".parent" * deeper, line)
            if new == line:
                raise Refused(f"{path}:{i}: a use of __file__ this script cannot move: {line.strip()}")
            line = new
        out.append(line)
    tree.text[path] = "".join(out)


def rewrite_moved_imports(tree: Tree, renames: dict[str, str]):
    def new_name(dotted: str) -> str:
        for old, new in renames.items():
            if dotted == old or dotted.startswith(old + "."):
                return new + dotted[len(old):]
        return dotted

    for path in tree.py_files():
        if not tree.editable(path):
            continue
        origin = tree.origin(path)
        old_pkg = package_of(origin) if origin.startswith("ssmc_addon/") else ""
        new_pkg = package_of(path) if path.startswith("ssmc_addon/") else ""
        text = tree.text[path]
        try:
            mod = ast.parse(text)
        except SyntaxError as exc:
            raise Refused(f"{path}: does not parse: {exc}") from None
        ed = Edits(text)
        for node in ast.walk(mod):
            if not isinstance(node, ast.ImportFrom):
                continue
            base = resolve(old_pkg, node)
            if base is None:
                continue
            pairs = []
            for a in node.names:
                full = f"{base}.{a.name}"
                if full in renames:
                    pairs.append((renames[full].rsplit(".", 1)[0], alias_text(a)))
                else:
                    pairs.append((new_name(base), alias_text(a)))
            groups = group(pairs)
            rel = new_pkg if node.level else None
            before = [(relative(base, old_pkg) if node.level else base, [alias_text(a) for a in node.names])]
            after = [(relative(b, rel) if rel else b, n) for b, n in groups]
            if before != after:
                rewrite_import_from(ed, node, groups, rel)
        tree.text[path] = ed.apply()
        if origin != path:
            fix_file_depth(tree, path, len(PurePosixPath(path).parts) - len(PurePosixPath(origin).parts))


def rewrite_text_references(tree: Tree, renames: dict[str, str]):
    if not renames:
        return
    rel = {old[len("ssmc_addon.core."):]: new[len("ssmc_addon.core."):] for old, new in renames.items()}
    alt = "|".join(re.escape(o) for o in sorted(rel, key=len, reverse=True))
    dotted = {o.replace(".", "/"): n.replace(".", "/") for o, n in rel.items()}
    alt_p = "|".join(re.escape(o) for o in sorted(dotted, key=len, reverse=True))
    subs = [
        (re.compile(rf"(?<![\w])(ssmc_addon\.core\.)({alt})\b"), lambda m: m.group(1) + rel[m.group(2)]),
        (re.compile(rf"(?<![\w.])(\.*core\.)({alt})\b"), lambda m: m.group(1) + rel[m.group(2)]),
        (re.compile(rf"(ssmc_addon/core/)({alt_p})(\.py)\b"), lambda m: m.group(1) + dotted[m.group(2)] + m.group(3)),
        (re.compile(rf"(?<![\w./-])(core/)({alt_p})(\.py)\b"), lambda m: m.group(1) + dotted[m.group(2)] + m.group(3)),
    ]
    # `from ssmc_addon.core import a, b` written in text (code in a string, a doc): by new parent
    moved = {o: n for o, n in rel.items() if "." not in o}

    def from_core(m):
        prefix, names = m.group(1), [x.strip() for x in m.group(2).split(",")]
        pairs = []
        for n in names:
            mod = n.split(" as ")[0].strip()
            pairs.append((f"core.{moved[mod].rsplit('.', 1)[0]}" if mod in moved else "core", n))
        return "; ".join(f"from {prefix}{b} import {', '.join(ns)}" for b, ns in group(pairs))

    from_rx = re.compile(r"from (ssmc_addon\.|\.\.+)core import (\w+(?: as \w+)?(?:, *\w+(?: as \w+)?)*)")
    for path, text in tree.text.items():
        if not tree.editable(path) or "core" not in text:
            continue
        new = from_rx.sub(from_core, text) if path.endswith(".py") or "from " in text else text
        for rx, rep in subs:
            new = rx.sub(rep, new)
        tree.text[path] = new


# --------------------------------------------------------------------------------------------
# 3. re-export shims
# --------------------------------------------------------------------------------------------
def _defined(mod: ast.Module) -> set[str]:
    out = set()
    for node in mod.body:
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
            out.add(node.name)
        elif isinstance(node, (ast.Assign, ast.AnnAssign, ast.AugAssign)):
            for t in (node.targets if isinstance(node, ast.Assign) else [node.target]):
                for n in ast.walk(t):
                    if isinstance(n, ast.Name):
                        out.add(n.id)
    return out


def _scopes(mod: ast.Module) -> dict[int, ast.AST]:
    """id(node) -> its innermost enclosing function (or the module)."""
    owner = {}

    def visit(node, scope):
        for child in ast.iter_child_nodes(node):
            owner[id(child)] = scope
            visit(child, child if isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda))
                  else scope)
    visit(mod, mod)
    return owner


class FileScopes:
    """The module aliases of one file and which of them a node sees."""

    def __init__(self, mod: ast.Module, pkg: str, paths: dict[str, str]):
        self.mod = mod
        self.owner = _scopes(mod)
        self.aliases: dict[str, list[tuple[ast.AST, str, ast.AST]]] = {}   # name -> [(scope, module, stmt)]
        for node in ast.walk(mod):
            if isinstance(node, ast.ImportFrom):
                base = resolve(pkg, node)
                if base is None:
                    continue
                for a in node.names:
                    if f"{base}.{a.name}" in paths:
                        self.add(a.asname or a.name, f"{base}.{a.name}", node)
            elif isinstance(node, ast.Import):
                for a in node.names:
                    if a.asname and a.name in paths:
                        self.add(a.asname, a.name, node)

    def add(self, name, module, stmt):
        self.aliases.setdefault(name, []).append((self.owner[id(stmt)], module, stmt))

    def binding(self, name, node):
        scope = self.owner[id(node)]
        cands = self.aliases.get(name, [])
        while True:
            here = [c for c in cands if c[0] is scope]
            if here:
                return here[0]
            if scope is self.mod:
                return None
            scope = self.owner[id(scope)]

    def module_of(self, name, node):
        b = self.binding(name, node)
        return b[1] if b else None


def _is_setattr(node) -> bool:
    return (isinstance(node, ast.Call) and len(node.args) >= 2 and isinstance(node.args[1], ast.Constant)
            and isinstance(node.args[0], ast.Name)
            and ((isinstance(node.func, ast.Attribute) and node.func.attr == "setattr")
                 or (isinstance(node.func, ast.Name) and node.func.id == "setattr")))


def remove_shims(tree: Tree) -> list[str]:
    paths = {modname(p): p for p in tree.text if p.startswith("ssmc_addon/") and p.endswith(".py")}
    parsed = {}
    for p in tree.py_files():
        try:
            parsed[p] = ast.parse(tree.text[p])
        except SyntaxError as exc:
            raise Refused(f"{p}: does not parse: {exc}") from None
    is_pkg = {m for m, p in paths.items() if p.endswith("__init__.py")}
    pkg_of = {p: (package_of(p) if p.startswith("ssmc_addon/") else "") for p in parsed}

    # M -> {bound name: (module S it comes from, its name there)}
    bindings: dict[str, dict[str, tuple[str, str]]] = {}
    for m, p in paths.items():
        if m in is_pkg or not (m.startswith("ssmc_addon.core.") or m.startswith("ssmc_addon.blender.")):
            continue
        defined = _defined(parsed[p])
        b = {}
        for node in parsed[p].body:
            if isinstance(node, ast.ImportFrom):
                base = resolve(pkg_of[p], node)
                if base not in paths or base in is_pkg:
                    continue
                for a in node.names:
                    bound = a.asname or a.name
                    if a.name != "*" and f"{base}.{a.name}" not in paths and bound not in defined:
                        b[bound] = (base, a.name)
        bindings[m] = b

    def origin(m, n):
        seen = set()
        while n in bindings.get(m, {}) and (m, n) not in seen:
            seen.add((m, n))
            m, n = bindings[m][n]
        return m, n

    # only files that name a module with bindings can take a name from it
    lasts = {m.rsplit(".", 1)[1] for m, b in bindings.items() if b}
    word = re.compile(r"\b(" + "|".join(sorted(map(re.escape, lasts))) + r")\b") if lasts else None
    parsed = {p: t for p, t in parsed.items() if word and word.search(tree.text[p])}
    scopes = {p: FileScopes(parsed[p], pkg_of[p], paths) for p in parsed}
    # names patched through M (setattr(M, "name", ...), "ssmc_addon....M.name" strings): M's own
    # binding is what the patch changes, so neither the callers nor M's import are touched
    kept: dict[str, set[str]] = {m: set() for m in bindings}
    for p, mod in parsed.items():
        if "setattr" not in tree.text[p]:
            continue
        for node in ast.walk(mod):
            if _is_setattr(node):
                m = scopes[p].module_of(node.args[0].id, node)
                if m in bindings and node.args[1].value in bindings[m]:
                    kept[m].add(node.args[1].value)
    strings = set()
    for t in tree.text.values():
        strings.update(re.findall(r"['\"](ssmc_addon\.[\w.]+)['\"]", t))
    for m, b in bindings.items():
        kept[m].update(n for n in b if f"{m}.{n}" in strings)

    def shim(m, n):
        return m in bindings and n in bindings[m] and n not in kept[m]

    taken: dict[str, set[str]] = {m: set() for m in bindings}     # names callers took from M
    report = []
    for p in sorted(parsed):
        if not tree.editable(p):
            continue
        mod, pkg, sc = parsed[p], pkg_of[p], scopes[p]
        ed = Edits(tree.text[p])
        for node in ast.walk(mod):
            if not isinstance(node, ast.ImportFrom):
                continue
            base = resolve(pkg, node)
            if base is None or not any(shim(base, a.name) for a in node.names):
                continue
            pairs = []
            for a in node.names:
                if shim(base, a.name):
                    s, orig = origin(base, a.name)
                    bound = a.asname or a.name
                    pairs.append((s, orig if bound == orig else f"{orig} as {bound}"))
                    taken[base].add(a.name)
                else:
                    pairs.append((base, alias_text(a)))
            rewrite_import_from(ed, node, group(pairs), pkg if node.level else None)
            report.append(f"{p}:{node.lineno}: from {base} import ... -> "
                          + "; ".join(f"{b}: {', '.join(n)}" for b, n in group(pairs) if b != base))

        inserted: dict[tuple[int, str], str] = {}
        used = {n.id for n in ast.walk(mod) if isinstance(n, ast.Name)} | set(sc.aliases)
        for node in ast.walk(mod):
            if not (isinstance(node, ast.Attribute) and isinstance(node.ctx, ast.Load)
                    and isinstance(node.value, ast.Name)):
                continue
            bd = sc.binding(node.value.id, node)
            if not bd or not shim(bd[1], node.attr):
                continue
            m, stmt = bd[1], bd[2]
            s, orig = origin(m, node.attr)
            taken[m].add(node.attr)
            # a name that already means S here, else a new import right after the alias's own
            mine = [n for n, lst in sc.aliases.items() if any(c[1] == s for c in lst)
                    and (sc.binding(n, node) or (None, None))[1] == s]
            if mine:
                new = mine[0]
            else:
                key = (stmt.lineno, s)
                if key not in inserted:
                    parent, last = s.rsplit(".", 1)
                    name = last
                    if name in used:
                        name = f"{last}_mod"
                        if name in used:
                            raise Refused(f"{p}:{node.lineno}: no free name for module {s}")
                    first = ed.lines[stmt.lineno - 1]
                    indent = first[:len(first) - len(first.lstrip())]
                    if isinstance(stmt, ast.ImportFrom):
                        line = f"from {relative(parent, pkg) if stmt.level else parent} import {last}"
                        line += f" as {name}" if name != last else ""
                    else:
                        line = f"import {s} as {name}"
                    at = ed.line_start(stmt.end_lineno + 1)
                    ed.add(at, at, f"{indent}{line}\n")
                    inserted[key] = name
                    used.add(name)
                    sc.add(name, s, stmt)
                    report.append(f"{p}:{stmt.end_lineno}: + {line.strip()}")
                new = inserted[key]
            if orig != node.attr:
                ed.add(ed.offset(node.value.lineno, node.value.col_offset),
                       ed.offset(node.end_lineno, node.end_col_offset), f"{new}.{orig}")
            else:
                ed.add(ed.offset(node.value.lineno, node.value.col_offset),
                       ed.offset(node.value.end_lineno, node.value.end_col_offset), new)
        tree.text[p] = ed.apply()

    # drop the shim names from M: from its imports where M does not use them, from its __all__
    for m, b in bindings.items():
        p = paths[m]
        mod = ast.parse(tree.text[p])
        used = {n.id for n in ast.walk(mod) if isinstance(n, ast.Name)}
        drop = {n for n in b if n not in used and n not in kept[m]}
        for n in sorted(kept[m]):
            report.append(f"{p}: kept {n} (patched through {m} by a test or a string: left as it is)")
        if not drop and not (set(b) - kept[m]) & taken[m]:
            continue
        ed = Edits(tree.text[p])
        for node in mod.body:
            if isinstance(node, ast.ImportFrom):
                names = [a.asname or a.name for a in node.names]
                rest = [a for a in node.names if (a.asname or a.name) not in drop]
                all_used = all((a.asname or a.name) in used for a in rest)
                seg = "".join(ed.lines[node.lineno - 1:node.end_lineno])
                stale = all_used and set(names) & set(b) and ("F401" in seg or "re-export" in seg)
                if not (set(names) & drop or stale):
                    continue
                base = resolve(package_of(p), node)
                rewrite_import_from(ed, node, [(base, [alias_text(a) for a in rest])] if rest else [],
                                    package_of(p) if node.level else None,
                                    comment_filter=unshim_comment if all_used else None)
                report.append(f"{p}:{node.lineno}: dropped re-exports "
                              + (", ".join(sorted(set(names) & drop)) or "none (a stale F401 waiver)"))
            elif (isinstance(node, ast.Assign) and len(node.targets) == 1
                  and isinstance(node.targets[0], ast.Name) and node.targets[0].id == "__all__"
                  and isinstance(node.value, (ast.List, ast.Tuple))):
                elts = [e for e in node.value.elts if isinstance(e, ast.Constant)]
                gone = [e.value for e in elts if e.value in b and e.value not in kept[m]]
                keep = [e.value for e in elts if e.value not in gone]
                one = "__all__ = [" + ", ".join(f'"{v}"' for v in keep) + "]"
                if gone and len(one) <= WIDTH:
                    ed.add(ed.line_start(node.lineno), ed.line_start(node.end_lineno + 1), one + "\n")
                    report.append(f"{p}:{node.lineno}: __all__ less " + ", ".join(gone))
                elif gone:
                    body, cur = ["__all__ = ["], "    "
                    for v in (e.value for e in elts if e.value not in gone):
                        tok = f'"{v}", '
                        if len(cur + tok.rstrip()) > WIDTH:
                            body.append(cur.rstrip())
                            cur = "    "
                        cur += tok
                    body += [cur.rstrip(), "]"]
                    ed.add(ed.line_start(node.lineno), ed.line_start(node.end_lineno + 1),
                           "\n".join(body) + "\n")
                    report.append(f"{p}:{node.lineno}: __all__ less " + ", ".join(gone))
        tree.text[p] = ed.apply()
    return report


#: sentences that said a shim re-exports names (module name or file, regex, replacement): true
#: before this script, false after it; a pattern not found (already edited) is skipped
PROSE = [
    ("dem", r"Every public name of those\s*\nthat callers used from here is re-exported \(`from "
            r"ssmc_addon\.core\.terrain\.dem import read_png` keeps working\)\.",
     "Callers import those\nnames from the modules that define them (no re-exports here)."),
    ("renderplan", r"blender/render\.py re-exports\s*\nevery name here, so `from ssmc_addon\.blender\.render "
                   r"import BandJob` keeps working\.",
     "Callers import these\nnames from here (blender/render.py re-exports none of them)."),
    ("geometry", r"blender\.scene_setup \(which re-exports them\) so", "blender.scene_setup so"),
    ("library", r" \(Moved here from core\.terrain\.dem, which re-exports it\.\)", " (Moved here from core.terrain.dem.)"),
    (DOC, r"moved from blender\.scene_setup, which re-exports them\)", "moved from blender.scene_setup)"),
    (DOC, r" It re-exports the public names of the two modules\s*\n\s*below \(and `cached_library`\), so "
          r"`from ssmc_addon\.core\.terrain\.dem import X` works for all of them\.",
     " Callers import the names of the two modules\n  below (and `cached_library`) from them: no "
     "re-exports."),
    (DOC, r"\(moved from\s*\n(\s*)blender/render\.py, which re-exports it\)", r"(moved from\n\1blender/render.py)"),
]


def edit_prose(tree: Tree) -> list[str]:
    where = {PurePosixPath(p).stem: p for p in tree.text
             if p.startswith(CORE + "/") and p.endswith(".py")}
    out = []
    for name, rx, rep in PROSE:
        path = where.get(name, name)
        if path in tree.text and tree.editable(path):
            new, n = re.subn(rx, rep, tree.text[path])
            if n:
                tree.text[path] = new
                out.append(f"{path}: prose about a re-export rewritten ({n}x)")
    return out


# --------------------------------------------------------------------------------------------
# 4. the doc's layout section
# --------------------------------------------------------------------------------------------
def layout_section(tree: Tree) -> str:
    found = placement(tree)
    intro = ("`ssmc_addon/core/` holds only `__init__.py` and these subpackages (each `__init__.py` a "
             "docstring, no re-exports); a module is imported from its subpackage, "
             "`from ssmc_addon.core.physics import hapke`, or inside the core `from ..terrain.dem "
             "import read_dem`. `tools/regroup_core.py` places every module (its `MAPPING`) and "
             "writes this table; tests/core/test_structure_regroup.py fails when a core module is "
             "not placed, or the core is half regrouped.")
    lines = [BEGIN, "## Core layout", textwrap.fill(intro, 100, break_on_hyphens=False,
                                                    break_long_words=False), "",
             "| subpackage | area | modules |", "|---|---|---|"]
    for pkg, what in PACKAGES.items():
        mods = sorted(m for m in found if MAPPING[m] == pkg)
        if mods:
            lines.append(f"| `core.{pkg}` | {what} | {', '.join(mods)} |")
    lines.append(END)
    return "\n".join(lines) + "\n"


def write_layout(tree: Tree):
    if DOC not in tree.text:
        return
    text = tree.text[DOC]
    section = layout_section(tree)
    if BEGIN in text and END in text:
        a = text.index(BEGIN)
        b = text.index(END) + len(END)
        b += 1 if text[b:b + 1] == "\n" else 0
        text = text[:a] + section + text[b:]
    else:
        anchor = "## Core modules"
        i = text.find(anchor)
        text = (text[:i] + section + "\n" + text[i:]) if i >= 0 else (text.rstrip("\n") + "\n\n" + section)
    tree.text[DOC] = text


# --------------------------------------------------------------------------------------------
def regroup(tree: Tree) -> list[str]:
    renames = plan_moves(tree)
    rewrite_moved_imports(tree, renames)
    rewrite_text_references(tree, renames)
    report = remove_shims(tree)
    report += edit_prose(tree)
    write_layout(tree)
    return report


def changes(tree: Tree) -> list[str]:
    out = [f"git mv {a} {b}" for a, b in tree.moves]
    out += [f"create {p}" for p in tree.created]
    for path in sorted(tree.text):
        before = tree.orig.get(tree.origin(path))
        if path in tree.created or before == tree.text[path]:
            continue
        for line in difflib.unified_diff(before.splitlines(), tree.text[path].splitlines(),
                                         f"a/{tree.origin(path)}", f"b/{path}", n=0, lineterm=""):
            out.append(line)
    return out


def summary(tree: Tree) -> str:
    edited = [p for p in tree.text if p not in tree.created and tree.orig.get(tree.origin(p)) != tree.text[p]]
    lines = 0
    for p in edited:
        lines += sum(1 for ln in difflib.unified_diff(tree.orig[tree.origin(p)].splitlines(),
                                                      tree.text[p].splitlines(), n=0, lineterm="")
                     if ln.startswith("-") and not ln.startswith("---"))
    return (f"{len(tree.moves)} modules moved, {len(tree.created)} subpackage __init__.py created, "
            f"{len(edited)} files edited ({lines} lines replaced)")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--check", action="store_true", help="change nothing; exit 1 if changes are due")
    ap.add_argument("--allow-dirty", action="store_true", help="apply although git status is not clean")
    ap.add_argument("--root", type=Path, default=ROOT, help="repository root (default: this checkout)")
    args = ap.parse_args(argv)
    root = args.root.resolve()
    try:
        tree = Tree(root)
        report = regroup(tree)
    except Refused as exc:
        print(f"regroup_core: refused: {exc}", file=sys.stderr)
        return 2
    diff = changes(tree)
    for line in diff:
        print(line)
    for line in report:
        print(f"shim: {line}")
    print(f"regroup_core: {summary(tree)}")
    if args.check:
        return 1 if diff else 0
    if not diff:
        return 0
    dirty = subprocess.run(["git", "status", "--porcelain"], cwd=root, capture_output=True,
                           text=True, check=True).stdout.strip()
    if dirty and not args.allow_dirty:
        print("regroup_core: refused: the work tree has uncommitted changes (commit them, or "
              "--allow-dirty):\n" + dirty, file=sys.stderr)
        return 2
    for old, new in tree.moves:
        (root / new).parent.mkdir(parents=True, exist_ok=True)
        subprocess.run(["git", "mv", old, new], cwd=root, check=True)
    for path, text in tree.text.items():
        if path in tree.created or tree.orig.get(tree.origin(path)) != text:
            (root / path).write_text(text, encoding="utf-8")
    if tree.created:
        subprocess.run(["git", "add", "--", *tree.created], cwd=root, check=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
