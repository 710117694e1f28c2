"""Catalogue of bad inputs to `library`, `fit` and `eval` (issue #12, items 10-15 library part).

Each case runs the real command line in a subprocess (cwd and TMPDIR inside a private temporary
folder, no SSMC_LIBRARY_PATH, address space capped so that a runaway allocation is a MemoryError
rather than the OOM killer) and asserts the documented outcome: exit 2 with one line naming the
file, the entry and the field (or the documented success), no traceback, and nothing written or
left behind outside the private folder -- the bundled materials_library/ included.
One-edit data files are in tests/core/data/bad_inputs_library/.
"""
from __future__ import annotations

import json
import os
import resource
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[2]
DATA = Path(__file__).resolve().parent / "data" / "bad_inputs_library"
BROKEN = Path(__file__).resolve().parent / "data" / "library_broken"
VALID = Path(__file__).resolve().parent / "data" / "library_valid" / "07001_fixture.toml"
LIBRARY_DIR = ROOT / "materials_library"
MEM_LIMIT = 6 << 30   # bytes of address space for the child process


def _limit():
    resource.setrlimit(resource.RLIMIT_AS, (MEM_LIMIT, MEM_LIMIT))


def _snapshot(folder: Path) -> dict:
    out = {}
    for p in sorted(folder.rglob("*")):
        if p.is_file() or p.is_symlink():
            st = p.lstat()
            out[str(p.relative_to(folder))] = (st.st_size, st.st_mtime_ns)
    return out


class Run:
    def __init__(self, res, new_files, changed_library):
        self.rc, self.out, self.err = res.returncode, res.stdout, res.stderr
        self.new_files, self.changed_library = new_files, changed_library

    @property
    def last(self) -> str:
        """The (last) error line: `library validate` ends with a count line after the errors."""
        lines = self.err.strip().splitlines()
        errs = [ln for ln in lines if ": error: " in ln]
        return errs[-1] if errs else (lines[-1] if lines else "")


@pytest.fixture()
def cli(tmp_path):
    """cli(*argv, env=None, timeout=) -> Run. Inputs go in tmp_path/"in"; the command runs in
    tmp_path/"work" with TMPDIR tmp_path/"tmp"; new_files lists what appeared outside "in"."""
    work, tmpd, inp = tmp_path / "work", tmp_path / "tmp", tmp_path / "in"
    for d in (work, tmpd, inp):
        d.mkdir()
    made: list[Path] = []

    def run(*argv, env=None, timeout=240, allowed=()):
        e = {k: v for k, v in os.environ.items() if k != "SSMC_LIBRARY_PATH"}
        e.update(PYTHONNOUSERSITE="1", PYTHONPATH=str(ROOT), TMPDIR=str(tmpd))
        e.update(env or {})
        before_lib = _snapshot(LIBRARY_DIR)
        before = {d: _snapshot(d) for d in (work, tmpd, inp) + tuple(allowed)}
        try:
            res = subprocess.run([sys.executable, "-m", "ssmc_addon", *map(str, argv)], cwd=work, env=e,
                                 capture_output=True, text=True, timeout=timeout, preexec_fn=_limit)
        finally:
            after_lib = _snapshot(LIBRARY_DIR)
            for name in set(after_lib) - set(before_lib):   # never leave a stray file in the repo
                (LIBRARY_DIR / name).unlink()
                made.append(LIBRARY_DIR / name)
        new = []
        for d, snap in before.items():
            now = _snapshot(d)
            new += [str(d / k) for k in now if now[k] != snap.get(k)]
        return Run(res, new, after_lib != before_lib)

    run.work, run.inp, run.tmp = work, inp, tmpd
    yield run
    assert not made, f"the command wrote into the bundled library: {made}"


def refused(r: Run, *fragments):
    assert r.rc == 2, (r.rc, r.err[-3000:])
    assert "Traceback" not in r.err, r.err[-3000:]
    for f in fragments:
        assert str(f) in r.last, (f, r.last)
    assert not r.changed_library
    assert not r.new_files, r.new_files


# ------------------------------------------------------------------------------------ helpers
def spectrum_csv(folder: Path, name="spec.csv") -> Path:
    wl = np.arange(400, 2401, 10)
    p = folder / name
    p.write_text("wavelength_nm,reflectance\n" + "".join(f"{w},{0.1 + 0.1 * w / 2400:.5f}\n" for w in wl))
    return p


def measurement_csv(folder: Path, wavelengths_nm, name="meas.csv", n_i=3, n_e=5, n_psi=3) -> Path:
    from ssmc_addon.core.physics.geometry import geometry_from_angles
    from ssmc_addon.core.physics.hapke import evaluate
    from ssmc_addon.core.physics.params import HapkeParams
    wl = np.asarray(wavelengths_nm, float)
    w = 0.3 + 0.4 * (wl - wl.min()) / max(np.ptp(wl), 1.0)
    I, E, P = np.meshgrid(np.linspace(20, 60, n_i), np.linspace(0, 70, n_e), np.linspace(0, 180, n_psi),
                          indexing="ij")
    i, e, psi = I.ravel(), E.ravel(), P.ravel()
    y = evaluate(HapkeParams(w=w, h=0.08, xi=-0.2), geometry_from_angles(i, e, psi), quantity="reff").total
    head = "i_deg,e_deg,psi_deg," + ",".join(f"BRF_{x:g}nm" for x in wl)
    rows = [f"{a:g},{b:g},{c:g}," + ",".join(f"{v:.6f}" for v in yy) for a, b, c, yy in zip(i, e, psi, y)]
    p = folder / name
    p.write_text("# quantity: reff\n" + head + "\n" + "\n".join(rows) + "\n")
    return p


def libdir(cli, name="lib") -> Path:
    d = cli.work / name
    d.mkdir()
    return d


# ------------------------------------------------------------------------- 10: library add --step-um
@pytest.mark.parametrize("step", ["0", "nan", "inf", "-0.05", "1e-9"])
def test_10_step_um_checked_before_the_grid_is_built(cli, step):
    src = spectrum_csv(cli.inp)
    lib = libdir(cli)
    r = cli("library", "add", src, "--code", "7101", "--name", "x", "--class", "soil", "--to", lib,
            f"--step-um={step}", timeout=60)
    refused(r, src, "--step-um")
    if step == "1e-9":
        assert "10000" in r.last        # the sample limit, stated before anything is allocated
    assert not list(lib.iterdir())


# --------------------------------------------------------------------- 11: one verdict, one code path
def _verdicts(cli, path: Path) -> dict:
    lib = libdir(cli, f"lib_{path.stem}")
    v = {"validate": cli("library", "validate", path).rc,
         "dry-run": cli("library", "add", path, "--to", lib, "--dry-run").rc,
         "add": cli("library", "add", path, "--to", lib, allowed=(lib,)).rc}
    code = ("import sys; from ssmc_addon.core.materials.library import load_library\n"
            "from ssmc_addon.errors import SSMCInputError\n"
            f"try:\n    load_library([{str(path)!r}]); sys.exit(0)\nexcept SSMCInputError:\n    sys.exit(2)")
    res = subprocess.run([sys.executable, "-c", code], cwd=cli.work, capture_output=True, text=True,
                         env={k: x for k, x in os.environ.items() if k != "SSMC_LIBRARY_PATH"} |
                         {"PYTHONPATH": str(ROOT), "PYTHONNOUSERSITE": "1"}, timeout=120)
    v["load_library"] = res.returncode
    written = sorted(lib.iterdir())
    if written:   # what add wrote is itself valid, with the same verdict
        v["validate written"] = cli("library", "validate", written[0]).rc
    return v


def test_11_validate_add_dry_run_and_load_agree(cli):
    for path, verdict in [
        (DATA / "minimal_no_theta_bar.toml", 0),              # theta_bar_deg optional: valid everywhere
        (VALID, 0),
        (BROKEN / "26_theta_bar_beyond_physics.toml", 2),     # refused by core.physics.params everywhere
        (BROKEN / "09_missing_provenance_h.toml", 2),
    ]:
        v = _verdicts(cli, path)
        assert set(v.values()) == {verdict}, (path.name, v)


# ---------------------------------------------------------------------- 12: the bundled library
def test_12_add_refuses_the_bundled_library(cli):
    r = cli("library", "add", VALID, "--to", LIBRARY_DIR)
    refused(r, LIBRARY_DIR, "--to", "bundled", "tools/derive_library.py")


def test_12_add_refuses_a_symlink_or_relative_path_to_the_bundled_library(cli):
    link = cli.inp / "looks_like_mine"
    link.symlink_to(LIBRARY_DIR, target_is_directory=True)
    refused(cli("library", "add", VALID, "--to", link), "--to", "bundled")
    rel = os.path.relpath(LIBRARY_DIR, cli.work)
    refused(cli("library", "add", VALID, "--to", rel), "--to", "bundled")


def test_12_add_refuses_the_bundled_library_from_the_environment(cli):
    r = cli("library", "add", VALID, env={"SSMC_LIBRARY_PATH": str(LIBRARY_DIR)})
    refused(r, "field 'SSMC_LIBRARY_PATH'", "bundled", "tools/derive_library.py")


def test_12_fit_refuses_the_bundled_library_before_fitting(cli):
    meas = measurement_csv(cli.inp, [550, 850])
    r = cli("fit", meas, "--code", "7301", "--name", "x", "--out", LIBRARY_DIR, "--starts", "1")
    refused(r, "--out", "bundled")
    assert "start 1 of" not in r.err      # refused before the fit ran


def test_12_write_entry_refuses_unless_the_derivation_tool_asks(tmp_path, monkeypatch):
    from ssmc_addon.core.materials import library
    from ssmc_addon.errors import SSMCInputError
    data, _ = library.read_entry_file(VALID)
    with pytest.raises(SSMCInputError) as ei:
        library.write_entry(data, LIBRARY_DIR)
    assert ei.value.field == "(path)" and "bundled" in ei.value.message
    # tools/derive_library.py writes the bundled library through write_entry(..., bundled=True):
    # pointed (by monkeypatch) at a stand-in folder, its writer is accepted there
    monkeypatch.setattr(library, "LIBRARY_DIR", tmp_path)
    with pytest.raises(SSMCInputError):
        library.write_entry(data, tmp_path)
    p = library.write_entry(data, tmp_path, bundled=True)
    assert p.parent == tmp_path
    src = (ROOT / "tools" / "derive_library.py").read_text()
    assert "bundled=True" in src


# ----------------------------------------------------------------- 13: one band, thousands of bands
def test_13_one_band_fit_writes_a_valid_entry(cli):
    meas = measurement_csv(cli.inp, [550])
    lib = libdir(cli)
    r = cli("fit", meas, "--code", "7302", "--name", "one band", "--out", lib, "--starts", "2",
            allowed=(lib,))
    assert r.rc == 0, r.err[-3000:]
    [entry] = sorted(lib.glob("*.toml"))
    assert cli("library", "validate", entry).rc == 0
    ev = cli("eval", "--code", "7302", "--geometry", "30,0,0", env={"SSMC_LIBRARY_PATH": str(lib)})
    assert ev.rc == 0, ev.err
    d = json.loads(ev.out)
    assert d["nbands"] == 1 and 0 < d["geometries"][0]["total"][0] < 1


def test_13_thousands_of_bands_refused_before_fitting_with_the_limit(cli):
    meas = measurement_csv(cli.inp, np.arange(350, 3350, 1.0))       # 3000 bands (an ASD has 2151)
    lib = libdir(cli)
    r = cli("fit", meas, "--code", "7303", "--name", "asd", "--out", lib, timeout=300)
    refused(r, meas, "bands", "3000")
    assert "start 1 of" not in r.err


# --------------------------------------------------------------------- 14: readers of JSON/TOML/CSV
def test_14_eval_params_file_nested_too_deep(cli):
    f = cli.inp / "deep.json"
    f.write_text("[" * 100000 + "]" * 100000)
    refused(cli("eval", "--params", f"@{f}", "--geometry", "30,0,0"), f, "nested")


def test_14_eval_params_inline_nested_too_deep(cli):
    refused(cli("eval", "--params", '{"w":' + "[" * 20000 + "]" * 20000 + "}", "--geometry", "30,0,0"),
            "--params", "nested")


def test_14_eval_params_file_binary(cli):
    f = cli.inp / "p.json"
    f.write_bytes(bytes(range(256)) * 4)
    refused(cli("eval", "--params", f"@{f}", "--geometry", "30,0,0"), f)


@pytest.mark.parametrize("content", [bytes(range(1, 256)) * 4, b"i,e,psi\n" + b"1" * 200000 + b",0,0\n"])
def test_14_eval_geometry_file_binary_or_huge_cell(cli, content):
    f = cli.inp / "g.csv"
    f.write_bytes(content)
    refused(cli("eval", "--params", '{"w": 0.5, "h": 0.1}', "--geometry-file", f), f)


def test_14_library_entry_nested_too_deep(cli):
    f = cli.inp / "deep.toml"
    f.write_text("schema_version = 1\ncode = 7207\nname = 'x'\nmetadata = " + "[" * 100000 + "]" * 100000 + "\n")
    refused(cli("library", "validate", f), f, "entry 7207", "nested")
    refused(cli("library", "add", f, "--to", libdir(cli), "--dry-run"), f, "nested")


def test_14_fit_measurement_cell_too_large(cli):
    f = cli.inp / "m.csv"
    f.write_text("i_deg,e_deg,psi_deg,BRF_550nm\n" + "3" * 200000 + ",0,0,0.2\n30,10,0,0.2\n")
    refused(cli("fit", f, "--code", "7304", "--name", "x", "--dry-run"), f)


def test_14_library_add_spectrum_cell_too_large(cli):
    f = cli.inp / "s.csv"
    f.write_text("wavelength_nm,reflectance\n400,0.2\n" + "5" * 200000 + ",0.2\n")
    refused(cli("library", "add", f, "--code", "7102", "--name", "x", "--class", "soil", "--to",
                libdir(cli)), f)


# ----------------------------------------------------------------------------- 15: library part
def test_15_validate_a_folder_without_entries(cli):
    empty = cli.inp / "empty_lib"
    empty.mkdir()
    (empty / "notes.txt").write_text("no entries here\n")
    r = cli("library", "validate", empty)
    refused(r, empty, "no entry files")
    assert "OK" not in r.out
    r = cli("library", "validate", "--json", empty)
    assert r.rc == 2 and json.loads(r.out)["ok"] is False


@pytest.mark.parametrize("name,field", [
    ("name_nul.toml", "name"), ("name_newline.toml", "name"), ("name_escape.toml", "name"),
    ("description_nul.toml", "description"), ("band_name_bell.toml", "params.w.bands"),
])
def test_15_control_characters_rejected_naming_file_entry_field(cli, name, field):
    path = DATA / name
    code = {"name_nul.toml": 7202, "name_newline.toml": 7203, "name_escape.toml": 7204,
            "description_nul.toml": 7205, "band_name_bell.toml": 7206}[name]
    r = cli("library", "validate", path)
    refused(r, path, f"entry {code}:", f"field '{field}", "control character")
    refused(cli("library", "add", path, "--to", libdir(cli), "--dry-run"), path, "control character")


def test_15_spectrum_import_name_with_newline(cli):
    src = spectrum_csv(cli.inp)
    lib = libdir(cli)
    r = cli("library", "add", src, "--code", "7103", "--name", "two\nlines", "--class", "soil", "--to", lib)
    refused(r, "name", "control character")


def test_the_data_folder_is_what_the_tests_use():
    used = {"minimal_no_theta_bar.toml", "name_nul.toml", "name_newline.toml", "name_escape.toml",
            "description_nul.toml", "band_name_bell.toml"}
    assert {p.name for p in DATA.iterdir()} == used


# ------------------------------ 14: the same reader weakness in the scene's TOML and SRF table
def test_14_scene_file_nested_too_deep(tmp_path):
    from ssmc_addon.core.render.scene import load_scene
    from ssmc_addon.errors import SSMCInputError
    f = tmp_path / "deep.toml"
    f.write_text("x = " + "[" * 100000 + "]" * 100000 + "\n")
    with pytest.raises(SSMCInputError) as ei:
        load_scene(f)
    assert str(f) in str(ei.value) and "nested" in str(ei.value)


def test_14_sensor_response_table_cell_too_large(tmp_path):
    from ssmc_addon.core.sensing.sensor import read_srf_table
    from ssmc_addon.errors import SSMCInputError
    f = tmp_path / "srf.csv"
    f.write_text("wavelength_um,b1\n0.5,0.1\n0.6," + "1" * 200000 + "\n0.7,0.1\n")
    with pytest.raises(SSMCInputError) as ei:
        read_srf_table(f)
    assert str(f) in str(ei.value) and ei.value.field == "srf_table"


def test_15_toml_writer_quotes_a_key_that_ends_in_a_newline():
    # the writer's bare-key test used "$", which also matches before a final newline: a key
    # "0\n" was written bare and the entry could not be read back (found by the writer's own
    # hypothesis round trip in tests/core/test_library_core.py)
    import tomllib
    from ssmc_addon.core.materials import library_schema as schema
    for doc in ({"0\n": False}, {"a": {"b\n": 1}}, {"x\r\n": "y"}):
        assert tomllib.loads(schema.dumps_toml(doc)) == doc
