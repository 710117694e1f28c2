"""Hardening round 6, item 1: `fit --out DIR` checks and writes the same entry file.

What was wrong: the command checked `DIR/<code>_<name>.toml` against its inputs and other outputs
(and for "file exists"), while `write_entry(entry, DIR)` wrote the file of DIR that already holds
the code (any name, `library.entry_target`). So with `--overwrite` an entry file the checks never
saw was replaced: named as `--report`, the fitted entry was written into it and then the JSON
report over it (the entry lost, exit 0); without `--overwrite` the fit ran to the end before
`write_entry` refused. Now the target is resolved once (`entry_target`) before the fit, checked,
and written under exactly that name; the report and figure default beside it."""
import re
from pathlib import Path

import pytest

from ssmc_addon.cli import main
from ssmc_addon.core.files.paths import LIBRARY_DIR

pytestmark = pytest.mark.core

GONIO = Path(__file__).resolve().parents[2].parent / "shared" / "data" / "gonio"
BC03 = GONIO / "BC03-01_run1_dry_i40_extract.csv"
FIT = ["--starts", "1", "--h-function", "hapke2002"]


def _entry_text(code: int) -> str:
    """A valid library entry (the bundled garden dirt) under another code."""
    text = (Path(LIBRARY_DIR) / "00004_garden_dirt.toml").read_text()
    out, n = re.subn(r"(?m)^code = 4$", f"code = {code}", text)
    assert n == 1
    return out


def test_hard6_fit_refuses_a_report_named_as_the_entry_file_it_would_replace(tmp_path, capsys, monkeypatch):
    monkeypatch.delenv("SSMC_LIBRARY_PATH", raising=False)
    mine = tmp_path / "mine.toml"                  # holds the code: write_entry(entry, DIR) picks it
    mine.write_text(_entry_text(9321))
    before = mine.read_bytes()
    rc = main(["fit", str(BC03), "--code", "9321", "--name", "x", "--out", str(tmp_path), "--overwrite",
               "--report", str(mine), *FIT])
    err = capsys.readouterr().err
    assert rc == 2, err                            # main: 0, mine.toml left holding the JSON report
    assert "--out" in err and "--report" in err and str(mine) in err
    assert "geometries x" not in err              # refused before the fit (its first line)
    assert mine.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["mine.toml"]


def test_hard6_fit_refuses_an_existing_entry_with_the_code_before_the_fit(tmp_path, capsys, monkeypatch):
    monkeypatch.delenv("SSMC_LIBRARY_PATH", raising=False)
    (tmp_path / "sub").mkdir()
    mine = tmp_path / "sub" / "mine.toml"
    mine.write_text(_entry_text(9322))
    before = mine.read_bytes()
    rc = main(["fit", str(BC03), "--code", "9322", "--name", "x", "--out", str(tmp_path), *FIT])
    err = capsys.readouterr().err
    assert rc == 2 and str(mine) in err and "--overwrite" in err
    assert "geometries x" not in err              # main: the whole fit ran, then write_entry refused
    assert mine.read_bytes() == before
    assert sorted(p.relative_to(tmp_path).as_posix() for p in tmp_path.rglob("*")) == ["sub", "sub/mine.toml"]


def test_hard6_fit_overwrite_writes_the_checked_file_and_reports_beside_it(tmp_path, monkeypatch):
    monkeypatch.delenv("SSMC_LIBRARY_PATH", raising=False)
    mine = tmp_path / "mine.toml"
    mine.write_text(_entry_text(9323))
    assert main(["fit", str(BC03), "--code", "9323", "--name", "x", "--out", str(tmp_path), "--overwrite",
                 *FIT]) == 0
    names = sorted(p.name for p in tmp_path.iterdir())
    # the entry replaced the file holding the code; report and figure beside that file (main:
    # 09323_x.fit.json / .png, named after a file that was never written)
    assert names == ["mine.fit.json", "mine.fit.png", "mine.toml"], names
    text = mine.read_text()
    assert re.search(r"(?m)^code = 9323$", text) and re.search(r'(?m)^name = "x"$', text)


def test_hard6_fit_refuses_the_measurements_as_the_resolved_entry(tmp_path, capsys, monkeypatch):
    """The resolved entry file is the one checked against MEASUREMENTS: a measurement file given
    as the entry (--out FILE.toml, hard link) is refused before the fit, with or without --overwrite."""
    monkeypatch.delenv("SSMC_LIBRARY_PATH", raising=False)
    meas = tmp_path / "meas.csv"
    meas.write_bytes(BC03.read_bytes())
    link = tmp_path / "e.toml"
    link.hardlink_to(meas)
    rc = main(["fit", str(meas), "--code", "9324", "--name", "x", "--out", str(link), "--overwrite", *FIT])
    err = capsys.readouterr().err
    assert rc == 2 and "MEASUREMENTS" in err and "--out" in err
    assert meas.read_bytes() == BC03.read_bytes()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["e.toml", "meas.csv"]
