"""Hardening round 6, item 3: `library validate DIR` reports every `*.toml` name it lists.

What was wrong: `collect_library` listed `DIR/*.toml` (recursively) and handed each name to
`validate_files`, which expanded it again as a folder: a folder called `x.toml` (or a symbolic
link to a folder) was listed, found to hold no entry, and skipped in silence ("OK: 1 entries").
Now every listed name is read as an entry file: a folder, a link to one, a FIFO, a dangling link
called `*.toml` is an error naming it (exit 2); an entry inside a folder called `x.toml` is
still read (the listing is recursive)."""
import os
import re
from pathlib import Path

import pytest

from ssmc_addon.cli import main
from ssmc_addon.core.files.paths import LIBRARY_DIR

pytestmark = pytest.mark.core


def _entry(path: Path, code: int) -> Path:
    text = (Path(LIBRARY_DIR) / "00004_garden_dirt.toml").read_text()
    path.write_text(re.sub(r"(?m)^code = 4$", f"code = {code}", text))
    return path


def _special(lib: Path, kind: str) -> Path:
    p = lib / f"{kind}.toml"
    if kind == "folder":
        p.mkdir()
    elif kind == "folderlink":
        (lib.parent / "elsewhere").mkdir()
        p.symlink_to(lib.parent / "elsewhere")
    elif kind == "fifo":
        os.mkfifo(p)
    elif kind == "dangling":
        p.symlink_to(lib.parent / "missing.toml")
    return p


@pytest.mark.parametrize("kind", ["folder", "folderlink", "fifo", "dangling"])
def test_hard6_validate_reports_a_listed_name_that_is_not_an_entry_file(tmp_path, capsys, monkeypatch, kind):
    monkeypatch.delenv("SSMC_LIBRARY_PATH", raising=False)
    lib = tmp_path / "lib"
    lib.mkdir()
    _entry(lib / "09401_a.toml", 9401)
    bad = _special(lib, kind)
    rc = main(["library", "validate", str(lib)])
    err = capsys.readouterr().err
    lines = [ln for ln in err.splitlines() if ": error: " in ln]
    # main: the folder and the link to one were skipped, exit 0 "OK: 1 entries valid"
    assert rc == 2, err
    assert len(lines) == 1 and str(bad) in lines[0], err


def test_hard6_validate_still_reads_the_entries_inside_a_folder_called_toml(tmp_path, capsys, monkeypatch):
    monkeypatch.delenv("SSMC_LIBRARY_PATH", raising=False)
    lib = tmp_path / "lib"
    (lib / "group.toml").mkdir(parents=True)
    _entry(lib / "group.toml" / "09402_b.toml", 9402)
    rc = main(["library", "validate", "--json", str(lib)])
    out = capsys.readouterr().out
    import json
    rep = json.loads(out)
    assert rc == 2 and rep["entries"] == 1
    assert [e["file"] for e in rep["errors"]] == [str(lib / "group.toml")]


def test_hard6_validate_a_folder_of_valid_entries_is_ok(tmp_path, capsys, monkeypatch):
    monkeypatch.delenv("SSMC_LIBRARY_PATH", raising=False)
    lib = tmp_path / "lib"
    (lib / "sub").mkdir(parents=True)
    _entry(lib / "09403_c.toml", 9403)
    _entry(lib / "sub" / "09404_d.toml", 9404)
    assert main(["library", "validate", str(lib)]) == 0
    assert "OK: 2 entries valid" in capsys.readouterr().out
