"""Blender-level half of the terrain bad-input catalogue (issue #12; core half:
tests/core/test_bad_inputs_terrain.py): what is refused inside build_terrain / the operator leaves
no datablock, and what the fixes make possible builds: a key-less lon/lat GeoTIFF once its CRS is
stated (item 15), a compressed cloud-optimised DEM product through the command line (item 18)."""
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import bpy

import ssmc_addon
from ssmc_addon.blender.terrain import build_terrain
from ssmc_addon.core.terrain import dem as D
from ssmc_addon.core.terrain import rasters
from ssmc_addon.errors import SSMCInputError

ROOT = Path(__file__).resolve().parents[2]
PIXEL_SCALE, TIEPOINT, GEOKEYS = 33550, 33922, 34735


def _counts():
    return (len(bpy.data.meshes), len(bpy.data.objects), len(bpy.data.materials),
            len(bpy.data.node_groups))


def _cli(tmp_path, *args):
    private = tmp_path / "private_tmp"
    private.mkdir(exist_ok=True)
    env = dict(os.environ, PYTHONNOUSERSITE="1", PYTHONPATH=str(ROOT), TMPDIR=str(private))
    r = subprocess.run([sys.executable, "-m", "ssmc_addon", "import-terrain", *map(str, args)],
                       cwd=tmp_path, capture_output=True, text=True, env=env, timeout=300)
    assert list(private.iterdir()) == []
    return r


def _nokeys_lonlat(path):
    import tifffile
    z = np.add.outer(np.arange(6.0), np.arange(8.0)).astype(np.float32)
    tifffile.imwrite(path, z, photometric="minisblack", metadata=None, extratags=[
        (PIXEL_SCALE, 12, 3, (1 / 3600, 1 / 3600, 0.0), True),
        (TIEPOINT, 12, 6, (0.0, 0.0, 0.0, -84.25, 36.59, 0.0), True)])


def test_code_above_pass_index_range_in_an_array_is_refused_before_anything_is_made():
    dem = D.DEM(elevation_m=np.zeros((3, 4)), x_m=np.arange(4.0)[None, :],
                y_m=-np.arange(3.0)[:, None], crs="LOCAL", origin=(0.0, 0.0),
                pixel_size_m=(1.0, 1.0))
    before = _counts()
    for codes in (np.full((3, 4), 40000, np.uint16), np.full((3, 4), 2 ** 32 - 1, np.uint32)):
        with pytest.raises(SSMCInputError, match=r"outside 0\.\.32767.*pass_index") as e:
            build_terrain(dem, codes, known_codes=None)
        assert e.value.field == "codes"
        assert _counts() == before


def test_keyless_lonlat_geotiff_builds_once_the_crs_is_stated(tmp_path):
    p = tmp_path / "nokeys.tif"
    _nokeys_lonlat(p)
    out = tmp_path / "t.blend"
    r = _cli(tmp_path, p, "--out", out, "--crs", "EPSG:4326", "--json")
    assert r.returncode == 0, r.stderr
    s = json.loads(r.stdout)
    assert s["crs"] == "EPSG:4326" and s["georef"]["geographic"]
    assert s["pixel_size_m"][1] == pytest.approx(30.87, rel=2e-3)   # 1 arc-second of latitude
    assert "warning" not in r.stderr
    # metres, if that is what the user says (then the mesh is what they asked for)
    r = _cli(tmp_path, p, "--out", out, "--overwrite", "--crs", "LOCAL", "--json")
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)["pixel_size_m"] == [pytest.approx(1 / 3600)] * 2


def test_operator_refuses_keyless_lonlat_and_takes_a_stated_crs(tmp_path):
    p = tmp_path / "nokeys.tif"
    _nokeys_lonlat(p)
    ssmc_addon.register()
    try:
        before = _counts()
        with pytest.raises(RuntimeError, match="GeoKeyDirectoryTag"):
            bpy.ops.import_scene.ssmc_terrain(filepath=str(p), check_codes=False)
        assert _counts() == before
        assert bpy.ops.import_scene.ssmc_terrain(filepath=str(p), check_codes=False,
                                                 crs="EPSG:4326") == {"FINISHED"}
        assert bpy.context.view_layer.objects.active["ssmc_crs"] == "EPSG:4326"
    finally:
        ssmc_addon.unregister()


def test_cloud_optimised_deflate_predictor3_dem_imports(tmp_path):
    import tifffile
    rng = np.random.default_rng(3)
    a = (rng.standard_normal((200, 240)) * 50 + 500).astype(np.float32)
    keys = (1, 1, 0, 3, 1024, 0, 1, 2, 1025, 0, 1, 1, 2048, 0, 1, 4326)
    tags = [(PIXEL_SCALE, 12, 3, (1 / 3600, 1 / 3600, 0.0), True),
            (TIEPOINT, 12, 6, (0.0, 0.0, 0.0, -84.5, 36.75, 0.0), True),
            (GEOKEYS, 3, len(keys), keys, True)]
    p = tmp_path / "cop.tif"
    kw = dict(compression="zlib", predictor=3, tile=(128, 128), photometric="minisblack",
              metadata=None)
    with tifffile.TiffWriter(p) as tw:
        tw.write(a, extratags=tags, **kw)
        tw.write(np.zeros((100, 120), np.float32), subfiletype=1, **kw)      # overview
    out = tmp_path / "cop.blend"
    r = _cli(tmp_path, p, "--out", out, "--json")
    assert r.returncode == 0, r.stderr
    s = json.loads(r.stdout)
    assert s["stats"]["vertices"] == 200 * 240 and s["crs"] == "EPSG:4326"
    assert s["georef"]["elevation_range_m"] == [float(a.min()), float(a.max())]
    assert sorted(q.name for q in tmp_path.iterdir()) == ["cop.blend", "cop.tif", "private_tmp"]


def test_lonlat_looking_asc_without_prj_warns_naming_the_crs_option(tmp_path):
    p = tmp_path / "noprj.asc"
    rasters.write_asc(p, np.ones((3, 3)), xllcorner=-84.25, yllcorner=36.59, cellsize=1 / 3600)
    r = _cli(tmp_path, p, "--out", tmp_path / "w.blend")
    assert r.returncode == 0, r.stderr
    warning = [ln for ln in r.stderr.splitlines() if "warning" in ln]
    assert warning and "lon/lat degrees" in warning[0] and "--crs EPSG:4326" in warning[0]
    # and stated, it is geographic
    r = _cli(tmp_path, p, "--out", tmp_path / "w.blend", "--overwrite", "--crs", "EPSG:4326", "--json")
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)["georef"]["geographic"]
