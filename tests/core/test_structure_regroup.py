"""tools/regroup_core.py (issue #26 item 3: the core grouped into subpackages, the shims removed).

The script is applied once, after the branches of issue #26 are merged; until then these tests run
it on copies: a small made-up package whose behaviour is known (imports at the new depth, a
re-export shim, `__file__` paths, code in strings), and a copy of this repository, where the result
must import and name only modules and names that exist. Once the repository is regrouped the same
tests hold (the run on the copy is then a no-op) and a core module added later fails them until
the MAPPING places it."""
from __future__ import annotations

import ast
import importlib.util
import re
import shutil
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
SCRIPT = ROOT / "tools" / "regroup_core.py"


def _load():
    spec = importlib.util.spec_from_file_location("regroup_core_under_test", SCRIPT)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


rc = _load()


def _git(cwd, *args):
    return subprocess.run(["git", *args], cwd=cwd, capture_output=True, text=True, check=True).stdout


def _commit_all(root: Path):
    _git(root, "init", "-q")
    _git(root, "add", "-A")
    _git(root, "-c", "user.name=t", "-c", "user.email=t@t", "commit", "-qm", "base")


def _run(root: Path, *args):
    return subprocess.run([sys.executable, str(SCRIPT), "--root", str(root), *args],
                          capture_output=True, text=True, timeout=600)


def _write(root: Path, files: dict[str, str]):
    for rel, text in files.items():
        p = root / rel
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text(textwrap.dedent(text))


# --------------------------------------------------------------------------------------------
# a made-up package: behaviour before and after must be the same
# --------------------------------------------------------------------------------------------
TOY = {
    "ssmc_addon/__init__.py": '__version__ = "9.9"\n',
    "ssmc_addon/errors.py": "class SSMCInputError(Exception):\n    pass\n",
    "ssmc_addon/core/__init__.py": '"""core"""\n',
    # physics: hapke uses hfunc; re-exports H without using it (a shim)
    "ssmc_addon/core/hfunc.py": "def H(x):\n    return 2 * x\n",
    "ssmc_addon/core/hapke.py": """\
        from .. import __version__
        from ..errors import SSMCInputError
        from .hfunc import H  # noqa: F401  (re-export)
        from . import paths


        def version():
            return __version__, SSMCInputError.__name__, paths.where()
        """,
    # files: paths reaches the package folder through __file__
    "ssmc_addon/core/paths.py": """\
        from pathlib import Path
        PACKAGE_DIR = Path(__file__).resolve().parent.parent      # ssmc_addon/


        def where():
            return str(PACKAGE_DIR)
        """,
    # terrain: dem re-exports a writer of rasters and uses a reader of it
    "ssmc_addon/core/rasters.py": "def write(x):\n    return ('w', x)\n\n\ndef read(x):\n    return ('r', x)\n",
    "ssmc_addon/core/dem.py": """\
        from .rasters import read, write  # noqa: F401
        from . import hapke, hfunc

        __all__ = ["read_dem", "write"]


        def read_dem(x):
            return read(x), hfunc.H(x), hapke.version()[0]
        """,
    # a caller outside the core: every import form
    "ssmc_addon/cli/__init__.py": "",
    "ssmc_addon/cli/cmd.py": """\
        import ssmc_addon.core.hfunc
        from ssmc_addon.core import dem, hapke as hp, paths
        from ..core.dem import write as dem_write


        def run():
            from ..core import dem as D
            return (D.write(1), dem.write(2), dem_write(3), hp.H(4), ssmc_addon.core.hfunc.H(5),
                    paths.where(), dem.read_dem(6))
        """,
    "tests/core/test_toy.py": """\
        CODE = "from ssmc_addon.core import dem, paths; print(dem.read_dem(1))"
        TARGET = "ssmc_addon.core.hfunc.H"
        CMD = ["python", "-m", "ssmc_addon.core.dem"]
        """,
    "docs/architecture.md": "# A\n\n## Core modules\n- `core.hapke` and `core.dem` (ssmc_addon/core/dem.py)\n"
                            "\n## Blender layer\n",
}
TOY_MAPPING = {"hfunc": "physics", "hapke": "physics", "paths": "files", "rasters": "terrain",
               "dem": "terrain"}
PROBE = ("import json, sys; sys.path.insert(0, sys.argv[1]); import ssmc_addon.cli.cmd as c; "
         "print(json.dumps(c.run()))")


@pytest.fixture
def toy(tmp_path, monkeypatch):
    root = tmp_path / "toy"
    _write(root, TOY)
    _commit_all(root)
    # the script, run as a subprocess, reads its MAPPING from a copy with the toy's placement
    script = root.parent / "regroup_core.py"
    text = SCRIPT.read_text()
    a, b = text.index("MAPPING = {"), text.index("\n}\n", text.index("MAPPING = {")) + 3
    script.write_text(text[:a] + f"MAPPING = {TOY_MAPPING!r}\n" + text[b:])
    monkeypatch.setattr(sys.modules[__name__], "SCRIPT", script)
    return root


def _probe(root):
    p = subprocess.run([sys.executable, "-c", PROBE, str(root)], capture_output=True, text=True,
                       cwd=root.parent)
    assert p.returncode == 0, p.stderr
    return p.stdout


def test_toy_regrouped_behaves_as_before(toy):
    before = _probe(toy)
    # independent expectation: the toy's own arithmetic, the package folder of the copy
    pkg = str((toy / "ssmc_addon").resolve())
    assert before.strip() == (f'[["w", 1], ["w", 2], ["w", 3], 8, 10, "{pkg}", '
                              f'[["r", 6], 12, "9.9"]]')
    r = _run(toy)
    assert r.returncode == 0, r.stderr
    assert _probe(toy) == before
    core = toy / "ssmc_addon" / "core"
    assert sorted(p.name for p in core.iterdir() if p.name != "__pycache__") == [
        "__init__.py", "files", "physics", "terrain"]
    for m, pkg_name in TOY_MAPPING.items():
        assert (core / pkg_name / f"{m}.py").is_file()
    # the shims are gone: dem no longer binds `write`, hapke no longer binds `H`
    dem_src = (core / "terrain" / "dem.py").read_text()
    assert "write" not in dem_src.split("__all__")[0] and '"write"' not in dem_src
    assert "hfunc import H" not in (core / "physics" / "hapke.py").read_text()
    assert "noqa: F401" not in dem_src
    # text references follow: code in a string, a patch target, -m, the doc
    t = (toy / "tests" / "core" / "test_toy.py").read_text()
    assert "from ssmc_addon.core.terrain import dem; from ssmc_addon.core.files import paths" in t
    assert '"ssmc_addon.core.physics.hfunc.H"' in t and '"ssmc_addon.core.terrain.dem"]' in t
    doc = (toy / "docs" / "architecture.md").read_text()
    assert "`core.physics.hapke` and `core.terrain.dem` (ssmc_addon/core/terrain/dem.py)" in doc
    assert rc.BEGIN in doc and "| `core.terrain` |" in doc and doc.index(rc.BEGIN) < doc.index("## Core modules")
    # idempotent: a second run finds nothing to do
    _git(toy, "add", "-A")
    _git(toy, "-c", "user.name=t", "-c", "user.email=t@t", "commit", "-qm", "applied")
    again = _run(toy, "--check")
    assert again.returncode == 0, again.stdout
    assert not _git(toy, "status", "--porcelain")


def test_check_mode_lists_the_changes_and_writes_nothing(toy):
    files = {p: p.read_bytes() for p in toy.rglob("*") if p.is_file() and ".git" not in p.parts}
    r = _run(toy, "--check")
    assert r.returncode == 1
    assert "git mv ssmc_addon/core/dem.py ssmc_addon/core/terrain/dem.py" in r.stdout
    assert "+from ..physics import hfunc" in r.stdout or "+from ..physics import hapke, hfunc" in r.stdout
    assert {p: p.read_bytes() for p in toy.rglob("*") if p.is_file() and ".git" not in p.parts} == files


def test_unplaced_module_is_refused_naming_it_and_nothing_changes(toy):
    (toy / "ssmc_addon" / "core" / "newcomer.py").write_text("X = 1\n")
    _git(toy, "add", "-A")
    _git(toy, "-c", "user.name=t", "-c", "user.email=t@t", "commit", "-qm", "new module")
    r = _run(toy)
    assert r.returncode == 2
    assert "ssmc_addon/core/newcomer.py" in r.stderr and "MAPPING" in r.stderr
    assert not _git(toy, "status", "--porcelain")
    assert (toy / "ssmc_addon" / "core" / "dem.py").is_file()


def test_dirty_tree_is_refused(toy):
    (toy / "docs" / "architecture.md").write_text("# edited\n\n## Core modules\n\n## Blender layer\n")
    r = _run(toy)
    assert r.returncode == 2 and "uncommitted" in r.stderr
    assert (toy / "ssmc_addon" / "core" / "dem.py").is_file()


# --------------------------------------------------------------------------------------------
# this repository
# --------------------------------------------------------------------------------------------
def test_every_core_module_is_placed_and_the_core_is_flat_or_wholly_regrouped():
    found = rc.placement(rc.Tree(ROOT))            # raises (lists them) for an unplaced module
    flat = sorted(m for m, p in found.items() if p is None)
    placed = sorted(m for m, p in found.items() if p == rc.MAPPING[m])
    assert flat == sorted(found) or placed == sorted(found), (
        f"the core is half regrouped: directly under core/: {flat}; run tools/regroup_core.py")


def _top_names(path: Path) -> set[str] | None:
    """Names bound at the top level of a module (None: it has a module __getattr__)."""
    tree = ast.parse(path.read_text())
    out = set()
    for node in ast.walk(tree):
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)) and node.name == "__getattr__" \
                and node in tree.body:
            return None
    for node in tree.body:
        for n in ast.walk(node) if isinstance(node, (ast.If, ast.Try)) else [node]:
            if isinstance(n, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
                out.add(n.name)
            elif isinstance(n, (ast.Assign, ast.AnnAssign, ast.AugAssign)):
                for t in (n.targets if isinstance(n, ast.Assign) else [n.target]):
                    out.update(x.id for x in ast.walk(t) if isinstance(x, ast.Name))
            elif isinstance(n, (ast.Import, ast.ImportFrom)):
                out.update((a.asname or a.name).split(".")[0] for a in n.names)
    return out


def _dangling_imports(root: Path) -> list[str]:
    """`from ssmc_addon.X import n` / `import ssmc_addon.X` naming a module or name that is not there."""
    mods = {}
    for f in (root / "ssmc_addon").rglob("*.py"):
        parts = f.relative_to(root).with_suffix("").parts
        mods[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = f
    bad = []
    for f in sorted(root.rglob("*.py")):
        rel = f.relative_to(root)
        if rel.parts[0] in (".git", ".venv", ".venv-lts") or "__pycache__" in rel.parts:
            continue
        pkg = ".".join(rel.with_suffix("").parts[:-1]) if rel.parts[0] == "ssmc_addon" else ""
        if f.name == "__init__.py":
            pkg = ".".join(rel.parts[:-1])
        for node in ast.walk(ast.parse(f.read_text())):
            if isinstance(node, ast.ImportFrom):
                base = rc.resolve(pkg, node) if (node.level == 0 or pkg) else None
                if not base or not (base == "ssmc_addon" or base.startswith("ssmc_addon.")):
                    continue
                if base not in mods:
                    bad.append(f"{rel}:{node.lineno}: no module {base}")
                    continue
                names = _top_names(mods[base])
                for a in node.names:
                    if a.name != "*" and f"{base}.{a.name}" not in mods and names is not None \
                            and a.name not in names:
                        bad.append(f"{rel}:{node.lineno}: {base} has no {a.name}")
            elif isinstance(node, ast.Import):
                for a in node.names:
                    if a.name.startswith("ssmc_addon.") and a.name not in mods:
                        bad.append(f"{rel}:{node.lineno}: no module {a.name}")
    return bad


def test_the_dangling_import_check_finds_one(tmp_path):
    _write(tmp_path, {"ssmc_addon/__init__.py": "", "ssmc_addon/a.py": "X = 1\n",
                      "ssmc_addon/b.py": "from .a import X, Y\nimport ssmc_addon.c\n"})
    assert _dangling_imports(tmp_path) == ["ssmc_addon/b.py:1: ssmc_addon.a has no Y",
                                           "ssmc_addon/b.py:2: no module ssmc_addon.c"]


@pytest.mark.slow
def test_this_repository_regrouped_in_a_copy(tmp_path):
    """Copy the work tree, run the script, and check what it made: the layout, no dangling import,
    no reference to a flat core module left, the core importable without bpy, idempotence."""
    copy = tmp_path / "repo"
    listed = _git(ROOT, "ls-files", "-z", "--cached", "--others", "--exclude-standard").split("\0")
    for rel in filter(None, listed):
        src = ROOT / rel
        if src.is_file() and not src.is_symlink():
            (copy / rel).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(src, copy / rel)
    _commit_all(copy)
    assert not _dangling_imports(copy), "dangling imports before the regrouping"
    regrouped = not [p for p in (copy / "ssmc_addon" / "core").glob("*.py") if p.name != "__init__.py"]
    r = _run(copy)
    assert r.returncode == 0, r.stderr
    if regrouped:   # once applied, the repository is kept up to date (doc table, shims, names)
        assert "0 modules moved, 0 subpackage __init__.py created, 0 files edited" in r.stdout, \
            r.stdout[-3000:]
    core = copy / "ssmc_addon" / "core"
    assert not [p.name for p in core.glob("*.py") if p.name != "__init__.py"]
    found = rc.placement(rc.Tree(copy))
    assert found == {m: rc.MAPPING[m] for m in found}
    for pkg in set(found.values()):
        body = ast.parse((core / pkg / "__init__.py").read_text()).body
        assert len(body) == 1 and isinstance(body[0].value, ast.Constant), f"{pkg}/__init__.py re-exports"
    assert not _dangling_imports(copy)
    # no text names a module where it was (outside the script, its test and the pinned requirements)
    flat = "|".join(sorted(found))
    stale = re.compile(rf"ssmc_addon\.core\.({flat})\b|(?<![\w.])core\.({flat})\b|core/({flat})\.py\b")
    left = []
    for rel in filter(None, _git(copy, "ls-files", "-z").split("\0")):
        if rel in rc.SELF or rel.startswith(rc.SKIP_PREFIXES) or Path(rel).suffix not in rc.TEXT_SUFFIXES:
            continue
        for i, line in enumerate((copy / rel).read_text(errors="replace").splitlines(), 1):
            if stale.search(line):
                left.append(f"{rel}:{i}: {line.strip()}")
    assert not left, left[:20]
    # every core module imports with bpy blocked (as tests/core/test_core_has_no_bpy.py does), and
    # the copy's architecture doc describes each at its new name in "## Core modules"
    names = sorted(f"ssmc_addon.core.{p}.{m}" for m, p in found.items())
    code = ("import sys, importlib; sys.modules['bpy'] = None; sys.path.insert(0, sys.argv[1])\n"
            f"for n in {names!r}: importlib.import_module(n)\n"
            "import ssmc_addon.cli; assert ssmc_addon.cli.__file__.startswith(sys.argv[1])\n")
    t = subprocess.run([sys.executable, "-c", code, str(copy)], cwd=tmp_path, capture_output=True,
                       text=True, timeout=600)
    assert t.returncode == 0, t.stderr[-3000:]
    doc = (copy / "docs" / "architecture.md").read_text()
    section = doc[doc.index("## Core modules"):doc.index("## Blender layer")]
    undescribed = [n for n in names if not re.search(rf"`{re.escape(n[len('ssmc_addon.'):])}\b", section)]
    assert not undescribed, undescribed
    # idempotent
    _git(copy, "add", "-A")
    _git(copy, "-c", "user.name=t", "-c", "user.email=t@t", "commit", "-q", "--allow-empty", "-m", "applied")
    again = _run(copy, "--check")
    assert again.returncode == 0, again.stdout[-3000:]
