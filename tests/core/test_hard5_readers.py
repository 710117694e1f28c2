"""Hardening round 5, item 5: "read only regular files of bounded size" at every reader of a user
file. Each input of each command is given a FIFO (open() would block forever), a symbolic link to
/dev/zero (read() would never end) and a symbolic link to a folder: the command must exit 2 with
one line naming that file, without hanging (the subprocess is killed after 120 s: a hang fails the
test, no time is measured).

Fixed this round: a Level-1 band GeoTIFF that is not a regular file was refused under the field
'dem' (core.terrain.rasters' default); now under its MTL field FILE_NAME_BAND_<n>."""
from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
SCENE = ROOT.parent / "shared" / "data" / "landsat5_tm_224063"
STEM = "LT52240631988227CUB02"
pytestmark = pytest.mark.core
needs_scene = pytest.mark.skipif(not SCENE.is_dir(), reason="the shared Landsat scene is not here")

KINDS = ("fifo", "zero", "dirlink")


def _special(tmp: Path, kind: str, name: str) -> Path:
    """`tmp/name` as a FIFO, a link to /dev/zero or a link to a folder."""
    p = tmp / name
    if kind == "fifo":
        os.mkfifo(p)
    elif kind == "zero":
        p.symlink_to("/dev/zero")
    else:
        (tmp / "a_folder").mkdir(exist_ok=True)
        p.symlink_to(tmp / "a_folder")
    return p


def _cli(tmp, *args):
    env = dict(os.environ, PYTHONNOUSERSITE="1", PYTHONPATH=str(ROOT))
    r = subprocess.run([sys.executable, "-m", "ssmc_addon", *map(str, args)], capture_output=True, text=True,
                       timeout=120, env=env, cwd=tmp)
    return r.returncode, r.stderr.strip().splitlines()


def _refused(tmp, bad: Path, *args, field=None):
    """Exit 2 with one error line (progress lines before it are the command's own) naming `bad`."""
    rc, err = _cli(tmp, *args)
    assert rc == 2, err
    errors = [line for line in err if ": error: " in line]
    assert len(errors) == 1 and str(bad) in errors[0], err
    if field is not None:
        assert f"field '{field}'" in errors[0], err
    return errors[0]


def _scene(tmp: Path, **paths) -> Path:
    """scenes/jacksboro.toml at 32 x 34 px with its files absolute, `paths` replacing [terrain] ones."""
    text = (ROOT / "scenes" / "jacksboro.toml").read_text()
    for key, default in (("dem", "jacksboro/dem.tif"), ("classmap", "jacksboro/classmap.tif")):
        text = text.replace(default, str(paths.get(key, ROOT / "scenes" / default)))
    text = text.replace("resolution = [256, 272]", "resolution = [32, 34]")
    p = tmp / "scene.toml"
    p.write_text(text)
    return p


# each case: (name, build(tmp, bad) -> argv, the name the bad file gets, field or None)
CASES = {
    "render SCENE": (lambda t, b: ["render", b, "--out", t / "o"], "s.toml", None),
    "render [terrain] dem": (lambda t, b: ["render", _scene(t, dem=b), "--out", t / "o"], "d.tif", "dem"),
    "render [terrain] classmap": (lambda t, b: ["render", _scene(t, classmap=b), "--out", t / "o"], "c.tif",
                                  "classmap"),
    "import-terrain DEM": (lambda t, b: ["import-terrain", b, "--out", t / "t.blend"], "d.tif", "dem"),
    "import-terrain --classmap": (lambda t, b: ["import-terrain", ROOT / "scenes/jacksboro/dem.tif", "--classmap", b,
                                                "--out", t / "t.blend"], "c.tif", "classmap"),
    "classify IMAGE (EXR)": (lambda t, b: ["classify", b, "--out", t / "o", "--snr", "100"], "r.exr", "IMAGE"),
    "classify IMAGE (layout)": (lambda t, b: ["classify", b, "--out", t / "o", "--snr", "100"], "l.json", "LAYOUT"),
    "fit MEASUREMENTS": (lambda t, b: ["fit", b, "--code", "5001", "--name", "x", "--dry-run"], "m.csv", None),
    "library add FILE": (lambda t, b: ["library", "add", b, "--to", t / "lib"], "e.toml", None),
    "library add CSV": (lambda t, b: ["library", "add", b, "--to", t / "lib", "--code", "5001", "--name", "x",
                                      "--class", "soil"], "s.csv", None),
    "eval --geometry-file": (lambda t, b: ["eval", "--code", "4", "--geometry-file", b], "g.csv", None),
    "eval --params @FILE": (lambda t, b: ["eval", "--geometry", "30,0,0", "--params", f"@{b}"], "p.json", None),
    "realtime --table": (lambda t, b: ["realtime", "--table", b], "t.md", "--table"),
}


# a folder is a valid [terrain] dem (its GeoTIFF tiles: a special tile below), so not a link to one
PAIRS = [(c, k) for c in sorted(CASES) for k in KINDS if (c, k) != ("render [terrain] dem", "dirlink")]


@pytest.mark.parametrize("case, kind", PAIRS)
def test_a_special_file_as_input_is_refused(tmp_path, case, kind):
    build, name, field = CASES[case]
    bad = _special(tmp_path, kind, name)
    _refused(tmp_path, bad, *build(tmp_path, bad), field=field)


@pytest.mark.parametrize("kind", KINDS)
def test_a_layout_band_file_that_is_special_is_refused(tmp_path, kind):
    """The generic layout names a band GeoTIFF that is a FIFO / /dev/zero / a folder."""
    bad = _special(tmp_path, kind, "L_red.tif")
    doc = {"unit": "W m^-2 sr^-1 um^-1", "dem": str(ROOT / "scenes/jacksboro/dem.tif"),
           "sun": {"azimuth_deg": 135.0, "elevation_deg": 60.0}, "view": {"zenith_deg": 0.0, "azimuth_deg": 0.0},
           "bands": [{"name": "red", "center_um": 0.65, "fwhm_um": 0.05, "file": bad.name, "direct_w_m2_um": 1500.0,
                      "sky_w_m2_um": 0.0, "transmittance": 0.9, "path_radiance_w_m2_sr_um": 5.0}]}
    from ssmc_addon.core.classification.classify import GENERIC_FORMAT
    doc = {"format": GENERIC_FORMAT, **doc}
    layout = tmp_path / "layout.json"
    layout.write_text(json.dumps(doc))
    _refused(tmp_path, bad, "classify", layout, "--out", tmp_path / "o", "--snr", "100", field="bands[0].file")


@pytest.mark.parametrize("kind", ["fifo", "zero"])     # a folder called x.toml: test_hard6_library_validate.py
def test_a_library_folder_holding_a_special_entry_is_refused(tmp_path, kind):
    lib = tmp_path / "lib"
    lib.mkdir()
    bad = _special(lib, kind, "x.toml")
    rc, out_err = _cli(tmp_path, "library", "validate", lib)
    assert rc == 2 and any(str(bad) in line for line in out_err), out_err


def _product(tmp: Path) -> Path:
    dst = tmp / "product"
    shutil.copytree(SCENE, dst)
    for p in dst.iterdir():
        p.chmod(0o644)
    return dst


@needs_scene
@pytest.mark.parametrize("kind", KINDS)
def test_a_level1_band_file_that_is_special_is_refused_under_its_field(tmp_path, kind):
    """main: refused naming the file but under the field 'dem'."""
    prod = _product(tmp_path)
    band = prod / f"{STEM}_B1.TIF"
    band.unlink()
    _special(prod, kind, band.name)
    _refused(tmp_path, band, "imagery", prod, "--dem", SCENE / "srtm_dem.tif", "--out", tmp_path / "o",
             field="FILE_NAME_BAND_1")


@needs_scene
@pytest.mark.parametrize("kind", KINDS)
def test_a_level1_mtl_that_is_special_is_refused(tmp_path, kind):
    prod = _product(tmp_path)
    mtl = prod / f"{STEM}_MTL.txt"
    mtl.unlink()
    _special(prod, kind, mtl.name)
    for cmd in (["imagery", prod, "--dem", SCENE / "srtm_dem.tif", "--out", tmp_path / "o"], ["product-info", prod]):
        _refused(tmp_path, mtl, *cmd, field="MTL")


@needs_scene
@pytest.mark.parametrize("option, name, field", [("--dem", "d.tif", "dem"), ("--atmosphere", "a.json", "--atmosphere"),
                                                 ("--training", "t.geojson", "--training")])
@pytest.mark.parametrize("kind", KINDS)
def test_imagery_options_that_are_special_are_refused(tmp_path, kind, option, name, field):
    bad = _special(tmp_path, kind, name)
    args = {"--dem": SCENE / "srtm_dem.tif", option: bad}
    _refused(tmp_path, bad, "imagery", SCENE, "--dem", args["--dem"], "--out", tmp_path / "o",
             *([option, bad] if option != "--dem" else []), field=field)


@needs_scene
@pytest.mark.parametrize("kind", KINDS)
def test_reflectance_stack_metadata_that_is_special_is_refused(tmp_path, kind):
    bad = _special(tmp_path, kind, "MTL.txt")
    _refused(tmp_path, bad, "imagery", SCENE / "srtm_dem.tif", "--dem", SCENE / "srtm_dem.tif", "--out",
             tmp_path / "o", "--metadata", bad, field="--metadata")


@pytest.mark.parametrize("kind", KINDS)
def test_a_dem_tile_that_is_special_is_refused(tmp_path, kind):
    """[terrain] dem a folder of GeoTIFF tiles, one of them special."""
    tiles = tmp_path / "tiles"
    tiles.mkdir()
    shutil.copyfile(ROOT / "scenes/jacksboro/dem.tif", tiles / "a.tif")
    bad = _special(tiles, kind, "b.tif")
    _refused(tmp_path, bad, "render", _scene(tmp_path, dem=tiles), "--out", tmp_path / "o", field="dem")
