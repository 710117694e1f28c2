"""tools/datasource.import_package_file: the one place where a tool imports a registry package's .py
file to read its values (tools/derive_srf.py, tools/extract_spectrl2.py had a copy each): the file
located, its provenance, the module imported from that same file, and a stop when the import finds
another copy. Checked on a throw-away package written here (version and bytes known)."""
from __future__ import annotations

import hashlib
import importlib
import sys
import types
from pathlib import Path

import pytest

pytestmark = pytest.mark.core

ROOT = Path(__file__).resolve().parents[2]


def _datasource():
    sys.path.insert(0, str(ROOT / "tools"))
    try:
        import datasource
    finally:
        sys.path.remove(str(ROOT / "tools"))
    return datasource


def _package(base: Path, value: str) -> Path:
    """dup7pkg 1.0 (a distribution with metadata) with a submodule tables.py holding VALUE."""
    pkg = base / "dup7pkg"
    pkg.mkdir(parents=True)
    (pkg / "__init__.py").write_text("")
    (pkg / "tables.py").write_text(f"VALUE = {value!r}\n")
    meta = base / "dup7pkg-1.0.dist-info"
    meta.mkdir()
    (meta / "METADATA").write_text("Metadata-Version: 2.1\nName: dup7pkg\nVersion: 1.0\n")
    return pkg / "tables.py"


@pytest.fixture
def clean_modules():
    yield
    for name in ("dup7pkg", "dup7pkg.tables"):
        sys.modules.pop(name, None)


def test_import_package_file_locates_hashes_and_imports_the_same_file(tmp_path, monkeypatch, clean_modules):
    ds = _datasource()
    f = _package(tmp_path / "site", "a")
    monkeypatch.syspath_prepend(str(tmp_path / "site"))
    importlib.invalidate_caches()
    src, mod = ds.import_package_file("dup7pkg.tables", "tables.py")
    assert src.path == f.resolve() and src.package == "dup7pkg" and src.version == "1.0"
    assert src.sha256 == hashlib.sha256(f"VALUE = {'a'!r}\n".encode()).hexdigest()
    assert mod.VALUE == "a" and Path(mod.__file__).resolve() == f.resolve()


def test_import_package_file_stops_on_a_second_copy(tmp_path, monkeypatch, clean_modules):
    ds = _datasource()
    _package(tmp_path / "site", "a")
    other = _package(tmp_path / "elsewhere", "b")
    monkeypatch.syspath_prepend(str(tmp_path / "site"))
    importlib.invalidate_caches()
    stale = types.ModuleType("dup7pkg.tables")          # already imported from the other copy
    stale.__file__ = str(other)
    monkeypatch.setitem(sys.modules, "dup7pkg.tables", stale)
    with pytest.raises(SystemExit, match="dup7pkg imported from .*elsewhere.* located at .*site.*two copies"):
        ds.import_package_file("dup7pkg.tables", "tables.py")


@pytest.mark.parametrize("tool", ["derive_srf.py", "extract_spectrl2.py"])
def test_the_tools_have_no_copy_of_the_import_check(tool):
    text = (ROOT / "tools" / tool).read_text()
    assert "import_package_file(" in text and "import_module(" not in text and "two copies" not in text
