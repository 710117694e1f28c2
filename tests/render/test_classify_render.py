"""Issue #16 on real renders: the synthetic hill (scenes/example.toml: oblique view, slopes, known
class map) rendered tiny (48 x 32 px, 1 sample, deferred) with [sensor.noise] at SNR 100, then
`python -m ssmc_addon classify` in a subprocess: the round trip, the outputs, and the bad input
(image and render.json disagreeing in size, bands or units, missing geometry: exit 2 naming the
file and field, nothing written)."""
from __future__ import annotations

import json
import shutil
import subprocess
import sys

import numpy as np
import pytest

from ssmc_addon.core.files.paths import ROOT_DIR, SCENES_DIR

CODES = "12,901,902,903,904"


def _run(*args, timeout=300):
    return subprocess.run([sys.executable, "-m", "ssmc_addon", *map(str, args)], cwd=ROOT_DIR,
                          capture_output=True, text=True, timeout=timeout, env={**__import__("os").environ,
                                                                                "PYTHONNOUSERSITE": "1"})


def _scene(tmp, *, noise=True, method="auto", name="s.toml"):
    text = (SCENES_DIR / "example.toml").read_text()
    text = text.replace("resolution = [192, 128]", "resolution = [48, 32]").replace("samples = 8", "samples = 1")
    text = text.replace('dem = "synthetic/', f'dem = "{SCENES_DIR}/synthetic/').replace(
        'classmap = "synthetic/', f'classmap = "{SCENES_DIR}/synthetic/')
    if noise:
        text = text.replace("# enabled = false                   # Default false: the outputs",
                            "enabled = true                   # the outputs")
    text = text.replace('# method = "auto"', f'method = "{method}"  #')
    p = tmp / name
    p.write_text(text)
    return p


@pytest.fixture(scope="module")
def rendered(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("classify")
    r = _run("render", _scene(tmp), "--out", tmp / "r")
    assert r.returncode == 0, r.stderr
    return tmp / "r"


def test_classify_render_round_trip_snr100(rendered, tmp_path):
    meta = json.loads((rendered / "render.json").read_text())
    assert meta["noise"]["enabled"] and meta["noise"]["snr"] == [100.0] * 3
    names = [c["name"] for c in meta["channels"]]
    assert {"geometry.sun_visibility", "geometry.sky_view", "position.X", "position.Y"} <= set(names)
    out = tmp_path / "k"
    r = _run("classify", rendered / "radiance.exr", "--out", out, "--truth", "render", "--codes", CODES,
             "--retrieve-w")
    assert r.returncode == 0, r.stderr
    assert sorted(p.name for p in out.iterdir()) == sorted(
        ["classes.exr", "class_map.tif", "confidence_map.tif", "class_map_lambert.tif", "summary.json",
         "summary.stac.json"])
    import pystac          # issue #29: the STAC Item of the classify set
    item = pystac.Item.from_file(str(out / "summary.stac.json"))
    item.validate()
    import rasterio
    with rasterio.open(out / "class_map.tif") as f:     # the synthetic DEM (.asc, no .prj) has no CRS:
        assert f.crs is None or f.crs.to_epsg() is None  # GDAL: a local CS (metres); no proj: fields
    assert item.geometry is None and "proj:code" not in item.assets["class_map"].extra_fields
    assert [a.roles for a in item.assets.values()].count(["metadata"]) == 1
    s = json.loads((out / "summary.json").read_text())
    h, b = s["hapke"]["accuracy"]["all"], s["lambert"]["accuracy"]["all"]
    assert h["pixels"] == s["valid_px"] > 500
    # the oblique, sloped scene: the Hapke-aware classifier must beat the flat Lambertian one
    assert h["overall_accuracy"] > 0.9 and h["overall_accuracy"] > b["overall_accuracy"]
    wr = s["w_retrieval"]["by_code"]
    lib_w, med = np.array(wr["12"]["library_w"]), np.array(wr["12"]["median_w"])
    assert np.all(np.abs(med - lib_w) < 4 * np.array(wr["12"]["median_sigma"]) + 0.01)   # playa's w back
    from ssmc_addon.core.files.outputs import read_exr
    ch, _h, _m = read_exr(out / "classes.exr")
    assert {"class.hapke", "class.lambert", "w.blue", "w_sigma.red"} <= set(ch)
    from ssmc_addon.core.terrain.rasters import read_geotiff
    z, g = read_geotiff(out / "class_map.tif")
    assert z.shape == (64, 96) and (g["x0"], g["y0"], g["sx"]) == (0.5, 63.5, 1.0)   # the DEM's grid
    assert set(np.unique(z)) <= {-1, 12, 901, 902, 903, 904}


def _copy(rendered, tmp_path):
    d = tmp_path / "img"
    shutil.copytree(rendered, d)
    return d


def _edit_json(d, fn):
    m = json.loads((d / "render.json").read_text())
    fn(m)
    (d / "render.json").write_text(json.dumps(m))


def _check_exit2(r, out, *words):
    assert r.returncode == 2, (r.returncode, r.stderr)
    line = r.stderr.strip().splitlines()[-1]
    for w in words:
        assert w in line, (w, line)
    assert not out.exists()


@pytest.mark.parametrize("case, words", [
    ("size", ["radiance.exr", "geometry.resolution_px"]),
    ("bands", ["radiance.exr", "ssmc_bands"]),
    ("unit", ["render.json", "units.radiance"]),
    ("band_unit", ["render.json", "bands[1].unit"]),
    ("no_meta", ["render.json", "--meta"]),
])
def test_classify_bad_metadata_exits_2_naming_file_and_field(rendered, tmp_path, case, words):
    d = _copy(rendered, tmp_path)
    if case == "size":
        _edit_json(d, lambda m: m["geometry"].__setitem__("resolution_px", [40, 32]))
    elif case == "bands":
        _edit_json(d, lambda m: m["bands"].append(dict(m["bands"][-1], name="nir")))
    elif case == "unit":
        _edit_json(d, lambda m: m["units"].__setitem__("radiance", "W m^-2 sr^-1 nm^-1"))
    elif case == "band_unit":
        _edit_json(d, lambda m: m["bands"][1].__setitem__("unit", "uW cm^-2 sr^-1 nm^-1"))
    elif case == "no_meta":
        (d / "render.json").unlink()
    out = tmp_path / "k"
    _check_exit2(_run("classify", d / "radiance.exr", "--out", out, "--codes", CODES), out, *words)


def test_classify_missing_geometry_layer_exits_2(rendered, tmp_path):
    from ssmc_addon.core.files.outputs import read_exr, write_exr
    d = _copy(rendered, tmp_path)
    ch, _h, meta = read_exr(d / "radiance.exr")
    ch.pop("geometry.sun_visibility")
    write_exr(d / "radiance.exr", ch, meta)
    out = tmp_path / "k"
    _check_exit2(_run("classify", d / "radiance.exr", "--out", out, "--codes", CODES), out,
                 "radiance.exr", "geometry.sun_visibility")


def test_classify_bad_arguments_exit_2(rendered, tmp_path):
    out = tmp_path / "k"
    _check_exit2(_run("classify", rendered / "radiance.exr", "--out", out, "--codes", "12,x"), out, "--codes")
    _check_exit2(_run("classify", rendered / "radiance.exr", "--out", out, "--codes", "12,77777"), out, "--codes")
    _check_exit2(_run("classify", tmp_path / "nope.exr", "--out", out), out, "nope.exr", "IMAGE")
