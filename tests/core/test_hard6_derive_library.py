"""Hardening round 6, item 7 (audit): tools/derive_library.py --out DIR and the user's files.

What was wrong: `derive(out_dir)` wrote every entry with overwrite=True and then removed every
`NNNNN_*.toml` of out_dir that it had not just written ("stale" entries). That is right for the
bundled materials_library/ (this script is its one writer), but `--out DIR` may be any folder: a
user's library folder lost its entries (a `09001_my_sand.toml` removed, a `00004_garden_dirt.toml`
of their own replaced). Now a folder other than the bundled library is the user's: an entry file
name already there is refused before anything is derived or written, and nothing is removed.
(earthlib is a pinned development dependency of both series: missing fails, never skips.)"""
import importlib.util
from pathlib import Path

import pytest

pytestmark = pytest.mark.core

ROOT = Path(__file__).resolve().parents[2]


def _tool():
    spec = importlib.util.spec_from_file_location("derive_library_hard6", ROOT / "tools" / "derive_library.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_hard6_derive_into_a_user_folder_removes_nothing(tmp_path, monkeypatch):
    import earthlib  # noqa: F401
    mod = _tool()
    monkeypatch.setattr(mod, "ENTRIES", mod.ENTRIES[:1])     # one entry: the behaviour, not the cost
    mine = tmp_path / "09001_my_sand.toml"
    mine.write_text("# the user's own entry\n")
    written = mod.derive(tmp_path, quiet=True)
    assert mine.read_text() == "# the user's own entry\n"         # main: removed as "stale"
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted([mine.name] + [p.name for p in written])


def test_hard6_derive_refuses_a_user_file_under_an_entry_name_before_any_work(tmp_path, monkeypatch, capsys):
    mod = _tool()
    name = mod.library.entry_filename(mod.ENTRIES[3])
    mine = tmp_path / name
    mine.write_text("# the user's own entry\n")
    monkeypatch.setattr(mod, "earthlib_files", lambda: pytest.fail("derived before refusing"))
    assert mod.main(["--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert name in err and "--out" in err and str(tmp_path) in err
    assert mine.read_text() == "# the user's own entry\n"         # main: replaced (overwrite=True)
    assert sorted(p.name for p in tmp_path.iterdir()) == [name]
