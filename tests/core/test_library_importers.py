"""Importers (CSV, ENVI .sli) -> entries, and the reproducible derivation of the bundled library."""
from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import numpy as np
import pytest

from ssmc_addon.cli import main
from ssmc_addon.core.materials import importers
from ssmc_addon.core.materials.library import ENV_VAR, MU0_LAB_DEFAULT, load_library, r_h, write_entry
from ssmc_addon.core.files.paths import LIBRARY_DIR
from ssmc_addon.errors import SSMCInputError

ROOT = Path(__file__).resolve().parents[2]
WL_NM = np.arange(350, 2501, 10)


@pytest.fixture(autouse=True)
def _no_user_env(monkeypatch):
    monkeypatch.delenv(ENV_VAR, raising=False)


def _refl(wl_um):
    return 0.1 + 0.2 * np.clip(wl_um - 0.5, 0, 1)  # a soil-like ramp, 0.1 .. 0.3


def write_csv(path, header="wavelength_nm,reflectance", scale=1.0, wl=WL_NM):
    lines = ["# a comment line", header] if header else []
    lines += [f"{w},{_refl(w / 1000) * scale:.6f}" for w in wl]
    path.write_text("\n".join(lines) + "\n")
    return path


def write_sli(base: Path, spectra, wl_um, names, dtype="<f4", extra=""):
    arr = np.asarray(spectra, dtype=dtype)
    (base.with_suffix(".sli")).write_bytes(arr.tobytes())
    dt = {"<f4": 4, "<f8": 5, ">f4": 4}[dtype]
    bo = 1 if dtype.startswith(">") else 0
    hdr = (f"ENVI\ndescription = {{test library}}\nsamples = {len(wl_um)}\nlines = {len(names)}\nbands = 1\n"
           f"header offset = 0\nfile type = ENVI Spectral Library\ndata type = {dt}\ninterleave = bsq\n"
           f"byte order = {bo}\nwavelength units = Micrometers\n"
           f"spectra names = {{ {' , '.join(names)} }}\n"
           f"wavelength = {{\n " + " ,\n ".join(f"{w:g}" for w in wl_um) + " }\n" + extra)
    Path(str(base.with_suffix(".sli")) + ".hdr").write_text(hdr)
    return base.with_suffix(".sli")


def test_csv_units_from_header_and_percent(tmp_path):
    s = importers.read_csv_spectrum(write_csv(tmp_path / "a.csv"))
    assert s.wavelength_um[0] == pytest.approx(0.35) and s.reflectance.max() == pytest.approx(0.3)
    pct = write_csv(tmp_path / "p.csv", header="wl (um);R", scale=100.0)
    pct.write_text(pct.read_text().replace(",", ";"))
    with pytest.raises(SSMCInputError, match="percent"):
        importers.read_csv_spectrum(pct)
    with pytest.raises(SSMCInputError, match="outside the spectrum|micrometres|um"):
        # header says um but the values are nm -> 350..2500 um: the grid does not fit any table
        importers.spectrum_to_w(importers.read_csv_spectrum(pct, scale=0.01), grid_um=[0.5, 1.0])
    s2 = importers.read_csv_spectrum(write_csv(tmp_path / "n.csv", header=None))
    assert any("read as nm" in n for n in s2.notes)


@pytest.mark.parametrize("content, field", [
    ("wl,r\n400,0.1\n390,0.2\n", "wavelength"),
    ("wl,r\n400,0.1\n410\n", "line 3"),
    ("wl,r\n400,0.1\n410,abc\n", "line 3"),
    ("# only comments\n", "(file)"),
    ("wl,r\n400,0.1\n410,nan\n", "reflectance"),
])
def test_csv_errors_name_the_field(tmp_path, content, field):
    p = tmp_path / "bad.csv"
    p.write_text(content)
    with pytest.raises(SSMCInputError) as ei:
        importers.read_csv_spectrum(p)
    assert ei.value.field == field and ei.value.file == str(p)


def test_spectrum_to_w_inverts_exactly(tmp_path):
    s = importers.read_csv_spectrum(write_csv(tmp_path / "a.csv"))
    res = importers.spectrum_to_w(s, decimals=12)
    wl = np.array(res["wavelength_um"])
    assert wl[0] == pytest.approx(0.35) and wl[-1] == pytest.approx(2.5)
    # the ramp is linear between kinks: the band average is the ramp value away from the kinks
    away = (np.abs(wl - 0.5) > 0.1) & (np.abs(wl - 1.5) > 0.1)
    np.testing.assert_allclose(np.array(res["r_h"])[away], _refl(wl)[away], atol=1e-9)
    np.testing.assert_allclose(r_h(np.array(res["w"]), MU0_LAB_DEFAULT), res["r_h"], atol=1e-9)
    assert all(u > 0 for u in res["uncertainty"])


def test_envi_roundtrip_and_errors(tmp_path):
    wl = np.round(np.arange(0.4, 2.451, 0.01), 3)
    spectra = np.stack([_refl(wl), 0.5 * _refl(wl)])
    p = write_sli(tmp_path / "lib", spectra, wl, ["soil_a", "soil_b"])
    f = importers.read_envi_sli(p)
    assert f.names == ["soil_a", "soil_b"] and f.spectra.shape == (2, wl.size)
    np.testing.assert_allclose(f.spectrum("soil_b").reflectance, 0.5 * _refl(wl), rtol=1e-6)
    assert importers.read_envi_sli(Path(str(p) + ".hdr")).names == f.names  # header path works too
    with pytest.raises(SSMCInputError, match="no spectrum named") as ei:
        f.spectrum("soil_c")
    assert ei.value.field == "spectra names"
    # big-endian float32 + scale factor
    p2 = write_sli(tmp_path / "be", spectra * 10000, wl, ["a", "b"], dtype=">f4",
                   extra="reflectance scale factor = 10000\n")
    np.testing.assert_allclose(importers.read_envi_sli(p2).spectra, spectra, rtol=1e-6)
    # truncated data file
    p.write_bytes(p.read_bytes()[:100])
    with pytest.raises(SSMCInputError, match="truncated"):
        importers.read_envi_sli(p)
    # wrong number of wavelengths
    h = Path(str(p2) + ".hdr")
    h.write_text(h.read_text().replace("samples = 206", "samples = 205"))
    with pytest.raises(SSMCInputError) as ei:
        importers.read_envi_sli(p2)
    assert ei.value.field == "wavelength"
    h.write_text("not a header\n")
    with pytest.raises(SSMCInputError, match="not an ENVI header"):
        importers.read_envi_sli(p2)


def test_cli_add_csv_and_sli(tmp_path, capsys, monkeypatch):
    user = tmp_path / "user"
    user.mkdir()
    csvp = write_csv(tmp_path / "garden.csv")
    assert main(["library", "add", str(csvp), "--to", str(user), "--code", "7200", "--name", "My soil",
                 "--class", "soil", "--template", "4", "--licence", "CC0", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    e = load_library([user]).get(7200)
    assert e.raw_params["b0"] == load_library().get(4).raw_params["b0"]  # copied from the template
    assert "copied from library entry 4" in e.provenance["h"]["method"]
    assert e.provenance["w"]["licence"] == "CC0" and out["entry"]["code"] == 7200
    # no template: documented nominal defaults
    monkeypatch.setenv(ENV_VAR, str(user))
    wl = np.round(np.arange(0.4, 2.451, 0.01), 3)
    sli = write_sli(tmp_path / "lib", np.stack([_refl(wl)]), wl, ["x1"])
    assert main(["library", "add", str(sli), "--spectrum", "x1", "--code", "7201", "--name", "X",
                 "--class", "sand"]) == 0
    e = load_library().get(7201)
    assert e.provenance["h"]["nominal"] and e.layer == "env"
    capsys.readouterr()
    assert main(["library", "add", str(sli), "--code", "7202", "--name", "Y", "--class", "sand"]) == 2
    assert "--spectrum" in capsys.readouterr().err
    assert main(["library", "add", str(csvp), "--code", "7203", "--name", "Z"]) == 2
    assert "--class" in capsys.readouterr().err


def test_importer_entry_validates_through_write_entry(tmp_path):
    s = importers.read_csv_spectrum(write_csv(tmp_path / "a.csv"))
    doc = importers.entry_from_spectrum(s, code=7300, name="Ramp", klass="soil", mu0="hemispherical")
    p = write_entry(doc, tmp_path)
    e = load_library([tmp_path], include_bundled=False).get(7300)
    assert e.source_file == p and "bihemispherical" in e.provenance["w"]["method"]


@pytest.mark.skipif(importlib.util.find_spec("earthlib") is None, reason="earthlib (dev dependency) absent")
def test_bundled_library_is_reproduced_byte_for_byte(tmp_path):
    """tools/derive_library.py regenerates materials_library/ exactly (no hand edits, no timestamps)."""
    spec = importlib.util.spec_from_file_location("derive_library", ROOT / "tools" / "derive_library.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    mod.derive(tmp_path, quiet=True)
    derived = {p.name: p.read_text() for p in tmp_path.glob("*.toml")}
    bundled = {p.name: p.read_text() for p in LIBRARY_DIR.glob("*.toml")}
    assert derived.keys() == bundled.keys()
    different = [n for n in derived if derived[n] != bundled[n]]
    assert not different, f"re-run tools/derive_library.py: {different} differ"
