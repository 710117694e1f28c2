"""Write sites audited (hardening round 4, item 5; docs/developer.md "Write sites audited"): the two
that could replace or remove a file this run did not create.

- `fit --report FILE` / `--figure FILE` (and the default `<stem>.fit.json` / `.fit.png` beside the
  entry) replaced an existing file silently, with or without --dry-run, where the entry itself
  needs --overwrite: now refused before the fit (exit 2 naming the file and option), replaced only
  with --overwrite.
- The thumbnail cache removed every `<code:05d>_*.png` in its folder as a stale thumbnail; the
  folder may be the user's ($SSMC_PREVIEW_CACHE): only names the cache makes
  (`<code:05d>_<16 hex>.png`) are removed now.
"""
from pathlib import Path

import pytest

from ssmc_addon.cli import main
from ssmc_addon.core.materials import previews as P
from ssmc_addon.core.materials.library import cached_library

GONIO = Path(__file__).resolve().parents[2].parent / "shared" / "data" / "gonio"
BC03 = GONIO / "BC03-01_run1_dry_i40_extract.csv"
FIT = ["--starts", "1", "--h-function", "hapke2002"]


@pytest.mark.parametrize("option, name", [("--report", "notes.json"), ("--figure", "photo.png")])
@pytest.mark.parametrize("dry", [True, False])
def test_fit_refuses_to_replace_an_existing_report_or_figure(tmp_path, capsys, option, name, dry):
    mine = tmp_path / name
    mine.write_bytes(b"the user's own file\n")
    args = ["fit", str(BC03), "--code", "9311", "--name", "x", "--out", str(tmp_path), option, str(mine), *FIT]
    assert main(args + (["--dry-run"] if dry else [])) == 2
    err = capsys.readouterr().err
    assert str(mine) in err and option in err and "--overwrite" in err
    assert mine.read_bytes() == b"the user's own file\n"
    assert sorted(p.name for p in tmp_path.iterdir()) == [name]      # nothing else written


def test_fit_refuses_an_earlier_report_beside_the_entry(tmp_path, capsys):
    (tmp_path / "09312_x.fit.json").write_text("{}\n")
    assert main(["fit", str(BC03), "--code", "9312", "--name", "x", "--out", str(tmp_path), "--dry-run", *FIT]) == 2
    assert "09312_x.fit.json" in capsys.readouterr().err
    assert (tmp_path / "09312_x.fit.json").read_text() == "{}\n"


def test_fit_replaces_the_report_with_overwrite(tmp_path):
    rep = tmp_path / "r.json"
    rep.write_text("old\n")
    assert main(["fit", str(BC03), "--code", "9313", "--name", "x", "--out", str(tmp_path), "--dry-run",
                 "--report", str(rep), "--overwrite", *FIT]) == 0
    assert rep.read_text() != "old\n" and rep.read_text().startswith("{")


def test_stale_thumbnails_are_only_the_cache_own_names(tmp_path):
    entry = cached_library().get(4)
    keep = P.thumbnail_path(tmp_path, entry)
    old = tmp_path / f"{4:05d}_{'0' * 16}.png"                # an earlier hash of the entry: ours
    users = [tmp_path / "00004_holiday.png", tmp_path / "00004_0123456789abcdef_edit.png",
             tmp_path / f"00004_{'A' * 16}.png"]
    for p in [keep, old, *users]:
        p.write_bytes(b"png")
    (tmp_path / f"00004_{'1' * 16}.png").mkdir()             # not a regular file
    assert P.stale_thumbnails(tmp_path, entry) == [old]


ROOT = Path(__file__).resolve().parents[2]


def test_library_add_never_rewrites_its_own_input(tmp_path, capsys, monkeypatch):
    """`library add lib/mine.toml --to lib --overwrite` rewrote the input itself (the user's
    comments and layout lost): now exit 2 naming the file; another file with that code may still
    replace it."""
    monkeypatch.delenv("SSMC_LIBRARY_PATH", raising=False)
    text = (ROOT / "materials_library" / "00903_test_mirror_like_glint.toml").read_text()
    lib = tmp_path / "lib"
    lib.mkdir()
    mine = lib / "mine.toml"
    mine.write_text("# my own notes, keep\n" + text.replace("code = 903", "code = 7777"))
    before = mine.read_bytes()
    assert main(["library", "add", str(mine), "--to", str(lib), "--overwrite"]) == 2
    err = capsys.readouterr().err
    assert str(mine) in err and "--to" in err
    assert mine.read_bytes() == before and [p.name for p in lib.iterdir()] == ["mine.toml"]
    other = tmp_path / "new.toml"
    other.write_text(text.replace("code = 903", "code = 7777").replace("mirror-like", "mirror"))
    assert main(["library", "add", str(other), "--to", str(lib), "--overwrite"]) == 0
    assert "mirror glint" in mine.read_text() and other.read_text() != ""
