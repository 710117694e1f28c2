"""Hardening round 7, item 2 (the adversarial probe of every command's inputs, docs/developer.md
"Hardening round 7"): what the probe found at the shared readers, each through the command line.

- A truncated GeoTIFF with uncompressed strips (half of a Landsat band file, as a band or a DEM) was read
  as valid data: tifffile pads the missing strips with zeros and says so only in a log line, and
  `imagery` wrote its 37 maps from it (exit 0). core.terrain.rasters now refuses a strip or tile that
  ends past the end of the file.
- An unreadable class map GeoTIFF was reported under the field 'dem' (core.terrain.rasters' default):
  now 'classmap' (the reader takes the caller's field, as a Landsat band's FILE_NAME_BAND_<n>).
- A JSON key given twice in one object kept the last value silently (`eval --params '{"w": 0.6,
  "w": 0.9, ...}'`): core.files.textread.parse_json refuses it.
- A UTF-16 file (byte-order mark) was reported as "binary data (NUL bytes)": it is named as UTF-16.
- Absurd values accepted: [camera] gsd_m = 1e300 rendered (the raster method quietly decimated the DEM
  to its own posts); `eval --geometry 30,0,400` (psi 400 deg) and `eval --fwhm nan` (ignored without
  --wavelength) answered exit 0. Now refused with the key named."""
from __future__ import annotations

import os
import shutil
import subprocess
import sys

import numpy as np
import pytest

from ssmc_addon.core.files.paths import ROOT_DIR
from ssmc_addon.core.files.textread import decode_text, parse_json
from ssmc_addon.errors import SSMCInputError
from tests.scaleout_scene import make_scene

LANDSAT = "landsat5_tm_224063"
B3 = "LT52240631988227CUB02_B3.TIF"


def _cli(tmp_path, *args, timeout=300):
    sys_tmp = tmp_path / "systmp"
    sys_tmp.mkdir(exist_ok=True)
    r = subprocess.run([sys.executable, "-m", "ssmc_addon", *map(str, args)], capture_output=True, text=True,
                       timeout=timeout, env=dict(os.environ, PYTHONPATH=str(ROOT_DIR), TMPDIR=str(sys_tmp)))
    return r


def _exit2(r, *needles):
    assert r.returncode == 2, r.stderr
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert "Traceback" not in r.stderr, r.stderr
    for n in needles:
        assert str(n) in lines[-1], lines[-1]
    return lines[-1]


def _halve(path):
    b = path.read_bytes()
    path.write_bytes(b[: len(b) // 2])


def test_truncated_uncompressed_dem_is_refused_not_padded(tmp_path, shared_dir):
    """A DEM with uncompressed strips (the Landsat band file, 8-bit samples as elevations in metres),
    cut in half: before, its missing strips were zeros and the render went ahead."""
    d = tmp_path / "s"
    d.mkdir()
    shutil.copyfile(shared_dir / "data" / LANDSAT / B3, d / "dem.tif")
    _halve(d / "dem.tif")
    scene = d / "scene.toml"
    scene.write_text('schema = 1\n[terrain]\ndem = "dem.tif"\ndefault_code = 4\n[sun]\nelevation_deg = 40.0\n'
                     '[sensor]\npreset = "rgb"\n[camera]\nresolution = [16, 16]\n[render]\nmethod = "raster"\n'
                     'samples = 1\nthreads = 1\n', encoding="utf-8")
    out = tmp_path / "out"
    line = _exit2(_cli(tmp_path, "render", scene, "--out", out), d / "dem.tif", "truncated")
    assert "field 'dem'" in line, line
    assert not out.exists()


def test_truncated_landsat_band_is_refused_naming_its_field(tmp_path, shared_dir):
    src = shared_dir / "data" / LANDSAT
    prod = tmp_path / "L1"
    shutil.copytree(src, prod)
    os.chmod(prod, 0o755)
    for p in prod.iterdir():
        os.chmod(p, 0o644)
    _halve(prod / B3)
    out = tmp_path / "out"
    line = _exit2(_cli(tmp_path, "imagery", prod, "--dem", prod / "srtm_dem.tif", "--out", out),
                  prod / B3, "FILE_NAME_BAND_3", "truncated")
    assert "18,382 bytes" in line, line          # half of the 36,765-byte file
    assert not out.exists()


def test_unreadable_classmap_is_reported_as_the_classmap(tmp_path):
    scene = make_scene(tmp_path / "s", n=16, extra='method = "raster"\n')
    (tmp_path / "s" / "classes.tif").write_bytes(b"II*\x00" + b"\x00" * 4 + b"not a TIFF at all")
    out = tmp_path / "out"
    line = _exit2(_cli(tmp_path, "render", scene, "--out", out), tmp_path / "s" / "classes.tif")
    assert "field 'classmap'" in line and "field 'dem'" not in line, line


def test_json_duplicate_key_refused():
    with pytest.raises(SSMCInputError) as ei:
        parse_json('{"w": 0.6, "h": 0.1, "w": 0.9}', file="p.json")
    assert "'w' appears twice" in ei.value.message
    assert parse_json('{"a": {"w": 1}, "b": {"w": 2}}') == {"a": {"w": 1}, "b": {"w": 2}}   # per object


def test_eval_params_duplicate_key_exit_2(tmp_path):
    p = tmp_path / "p.json"
    p.write_text('{"w": [0.6, 0.3], "h": 0.06, "xi": -0.3, "s": 5, "w": [0.9, 0.9]}')
    _exit2(_cli(tmp_path, "eval", "--params", f"@{p}", "--geometry", "30,0,0"), p, "'w' appears twice")


@pytest.mark.parametrize("encoding,mark", [("utf-16-le", "FF FE"), ("utf-16-be", "FE FF")])
def test_utf16_text_is_named(encoding, mark):
    raw = "\ufeffschema = 1\n".encode(encoding)
    with pytest.raises(SSMCInputError) as ei:
        decode_text(raw, file="s.toml", what="scene file (TOML)")
    assert f"UTF-16 text (byte-order mark {mark})" in ei.value.message and "UTF-8" in ei.value.message


def test_utf16_scene_exit_2_names_the_encoding(tmp_path):
    scene = make_scene(tmp_path / "s", n=16, extra='method = "raster"\n')
    scene.write_bytes(scene.read_text().encode("utf-16"))
    _exit2(_cli(tmp_path, "render", scene, "--out", tmp_path / "out"), scene, "UTF-16")


@pytest.mark.parametrize("key,value", [("gsd_m", "1e300"), ("gsd_m", "4.1e7")])
def test_absurd_gsd_refused(tmp_path, key, value):
    """No pixel is wider than one turn of the equator, 2 pi 6378137 m = 40,075,017 m."""
    scene = make_scene(tmp_path / "s", n=16, extra='method = "raster"\n')
    scene.write_text(scene.read_text().replace("gsd_m = 1.0", f"{key} = {value}"))
    out = tmp_path / "out"
    line = _exit2(_cli(tmp_path, "render", scene, "--out", out), scene, f"field '{key}'", "40075016.68")
    assert not out.exists(), line


@pytest.mark.parametrize("args,field", [(["--geometry", "30,0,400"], "--geometry"),
                                        (["--geometry", "30,0,30", "--fwhm", "nan"], "--fwhm"),
                                        (["--geometry", "30,0,30", "--fwhm", "-0.01"], "--fwhm")])
def test_eval_absurd_geometry_and_fwhm_refused(tmp_path, args, field):
    _exit2(_cli(tmp_path, "eval", "--code", "4", *args), f"field '{field}'")


def test_eval_geometry_file_psi_out_of_range(tmp_path):
    g = tmp_path / "g.csv"
    g.write_text("i,e,psi\n30,0,30\n30,10,-400\n")
    _exit2(_cli(tmp_path, "eval", "--code", "4", "--geometry-file", g), g, "row 3", "field 'psi'")


@pytest.mark.parametrize("kind", ["folder", "fifo"])
def test_demo_scene_not_a_file_says_what_it_is(tmp_path, kind):
    """`demo --scene X` said "demo scene not found" for a folder or FIFO that is there."""
    s = tmp_path / "s.toml"
    s.mkdir() if kind == "folder" else os.mkfifo(s)
    line = _exit2(_cli(tmp_path, "demo", "--scene", s, "--out", tmp_path / "out"), s, "field '--scene'")
    assert ("is a directory" if kind == "folder" else "is a FIFO") in line and "not found" not in line, line
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("kind", ["file", "fifo"])
def test_library_add_to_a_non_folder_says_what_it_is(tmp_path, kind):
    """`library add E --to X` said "target library directory does not exist" for a file or FIFO X."""
    entry = sorted((ROOT_DIR / "materials_library").glob("00004_*.toml"))[0]
    to = tmp_path / "lib"
    to.write_text("my notes\n") if kind == "file" else os.mkfifo(to)
    line = _exit2(_cli(tmp_path, "library", "add", entry, "--to", to), to, "field '--to'")
    assert ("is a file" if kind == "file" else "is a FIFO") in line and "does not exist" not in line, line


@pytest.mark.parametrize("csv,extra,field,needle", [
    ("wavelength_um,reflectance,reflectance\n0.4,0.1,0.5\n0.5,0.2,0.5\n2.5,0.3,0.5\n", [], "line 2", "got 3"),
    ("wavelength_um,reflectance\n0.4,0.1\n0.5,0.2\n2.5,0.3\n", ["--scale", "0"], "--scale", "> 0, got 0.0"),
    ("wavelength_um,reflectance\n-0.4,0.1\n0.5,0.2\n2.5,0.3\n", [], "wavelength", "-0.4 um at sample 1"),
])
def test_library_add_spectrum_nonsense_refused(tmp_path, csv, extra, field, needle):
    """A spectrum CSV with a third column (which one is the reflectance?) used the first two silently;
    `--scale 0` made every reflectance 0 (an entry of w = 0); a negative wavelength was reported as
    "entry b1: field 'center_um'" without the file. Now exit 2 naming the file, nothing written."""
    s = tmp_path / "s.csv"
    s.write_text(csv)
    lib = tmp_path / "lib"
    lib.mkdir()
    _exit2(_cli(tmp_path, "library", "add", s, "--code", "9001", "--name", "x", "--class", "soil", "--to", lib,
                *extra), s, f"field '{field}'", needle)
    assert list(lib.iterdir()) == []


def test_fit_measurements_in_utf16_named(tmp_path, shared_dir):
    """The measurement reader had its own decoding: a UTF-16 file was "not a text CSV file (binary
    content)"; it now decodes with core.files.textread.decode_text like every text input."""
    src = (shared_dir / "data" / "gonio" / "BC03-01_run1_dry_i40_extract.csv").read_text()
    m = tmp_path / "m.csv"
    m.write_bytes(src.encode("utf-16"))
    _exit2(_cli(tmp_path, "fit", m, "--code", "9001", "--name", "x", "--out", tmp_path / "e.toml"), m, "UTF-16")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["m.csv", "systmp"]
