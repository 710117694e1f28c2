"""build_terrain given something that is not a DEM (issue: hardening round 4, item 1).

On main these raised AttributeError / TypeError (`dem.source` read before the type check, the
DEM's arrays used unchecked) or, for a wrong `stats`, left the finished object in the .blend.
Each is now an SSMCInputError naming the file and field, and no mesh, object or material stays.
The file-level paths (a text file renamed .tif, a GeoTIFF without georeference, a 1 x N raster)
go through the reader and the operator's import_terrain and end the same way.
"""
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import bpy

from ssmc_addon.blender.ops_terrain import import_terrain
from ssmc_addon.blender.terrain import build_terrain
from ssmc_addon.core.terrain import dem as D
from ssmc_addon.errors import SSMCInputError

ROOT = Path(__file__).resolve().parents[2]
PIXEL_SCALE, TIEPOINT, GEOKEYS = 33550, 33922, 34735


def _counts():
    return (len(bpy.data.meshes), len(bpy.data.objects), len(bpy.data.materials),
            len(bpy.data.node_groups))


def _dem(**kw):
    d = dict(elevation_m=np.arange(12.0).reshape(3, 4), x_m=np.arange(4.0)[None, :],
             y_m=-np.arange(3.0)[:, None], crs="LOCAL", origin=(0.0, 0.0),
             pixel_size_m=(1.0, 1.0), source="/data/hill.tif")
    d.update(kw)
    return D.DEM(**d)


def _refused(call, field, file=None):
    before = _counts()
    with pytest.raises(SSMCInputError) as e:
        call()
    assert e.value.field == field, str(e.value)
    if file is not None:
        assert str(file) in str(e.value)
    assert _counts() == before, "something half-made was left in the .blend"
    return e.value


@pytest.mark.parametrize("thing", ["/data/hill.tif", Path("/data/hill.tif")])
def test_a_file_name_instead_of_a_dem_is_refused_naming_the_file(thing):
    err = _refused(lambda: build_terrain(thing), "dem", file="/data/hill.tif")
    assert "read_dem" in str(err)


@pytest.mark.parametrize("thing", [None, np.zeros((3, 4)), 5])
def test_something_else_instead_of_a_dem_is_refused(thing):
    _refused(lambda: build_terrain(thing), "dem")


@pytest.mark.parametrize("gsd", [None, 2.0])
@pytest.mark.parametrize("kw, field", [
    (dict(elevation_m=[[1.0, 2.0], [3.0, 4.0]]), "elevation"),
    (dict(elevation_m=None), "elevation"),
    (dict(elevation_m=np.array([["a", "b"], ["c", "d"]])), "elevation"),
    (dict(elevation_m=np.array([[1.0, None], [2.0, 3.0]], dtype=object)), "elevation"),
    (dict(elevation_m=np.zeros((2, 2), bool)), "elevation"),
    (dict(elevation_m=np.arange(12.0).reshape(1, 12), x_m=np.arange(12.0)[None, :],
          y_m=np.zeros((1, 1))), "elevation"),                       # a 1 x N grid
    (dict(elevation_m=np.full((3, 4), np.inf)), "elevation"),
    (dict(x_m=None), "x_m"),
    (dict(x_m=np.arange(7.0)[None, :]), "x_m"),
    (dict(y_m=None), "y_m"),
    (dict(y_m=np.full((3, 1), np.nan)), "y_m"),
    (dict(pixel_size_m=None), "pixel_size_m"),
    (dict(pixel_size_m=1.0), "pixel_size_m"),
    (dict(pixel_size_m=(-1.0, 1.0)), "pixel_size_m"),
    (dict(origin=None), "origin"),
    (dict(crs=None), "crs"),
    (dict(georef=None), "georef"),
    (dict(source=5), "source"),
])
def test_a_dem_with_a_malformed_field_is_refused_before_anything_is_made(kw, field, gsd):
    src = kw.get("source", "/data/hill.tif")
    _refused(lambda: build_terrain(_dem(**kw), target_gsd_m=gsd), field,
             file=src if field != "source" else None)


@pytest.mark.parametrize("cm, field", [
    (D.ClassMap(codes=None, valid=None), "codes"),
    (D.ClassMap(codes=np.zeros((3, 4), np.int32), valid=None), "valid"),
    (D.ClassMap(codes=np.zeros((3, 4), np.int32), valid=np.ones((2, 2), bool)), "valid"),
])
def test_a_malformed_class_map_is_refused(cm, field):
    _refused(lambda: build_terrain(_dem(), cm, known_codes=None), field)


@pytest.mark.parametrize("kw, field", [(dict(stats=[]), "stats"), (dict(progress=5), "progress"),
                                       (dict(collection="Collection"), "collection")])
def test_wrong_call_arguments_leave_nothing(kw, field):
    # stats=[] built the whole object and then failed in stats.update: the object stayed
    _refused(lambda: build_terrain(_dem(), **kw), field, file="/data/hill.tif")


def _geotiff(path, arr):
    import tifffile
    tifffile.imwrite(path, arr, photometric="minisblack", metadata=None, extratags=[
        (PIXEL_SCALE, 12, 3, (30.0, 30.0, 0.0), True),
        (TIEPOINT, 12, 6, (0.0, 0.0, 0.0, 500000.0, 4000000.0, 0.0), True),
        (GEOKEYS, 3, 16, (1, 1, 0, 3, 1024, 0, 1, 1, 1025, 0, 1, 1, 3072, 0, 1, 32616), True)])


def _files(tmp_path):
    import tifffile
    text = tmp_path / "notes.tif"
    text.write_text("elevation notes, not a raster\n" * 20)
    nogeo = tmp_path / "nogeo.tif"
    tifffile.imwrite(nogeo, np.arange(12, dtype=np.float32).reshape(3, 4))
    row = tmp_path / "row.tif"
    _geotiff(row, np.arange(12, dtype=np.float32).reshape(1, 12))
    asc = tmp_path / "row.asc"
    asc.write_text("ncols 3\nnrows 1\nxllcorner 0\nyllcorner 0\ncellsize 1\n1 2 3\n")
    return [(text, "dem"), (nogeo, "ModelPixelScaleTag"), (row, "elevation"),
            (asc, "elevation")]


def test_files_that_are_not_a_dem_are_refused_by_the_import(tmp_path):
    for path, field in _files(tmp_path):
        _refused(lambda: import_terrain(bpy.context, str(path)), field, file=path)


def test_command_line_exits_2_with_one_line_and_writes_no_blend(tmp_path):
    private = tmp_path / "private_tmp"
    private.mkdir()
    env = dict(os.environ, PYTHONNOUSERSITE="1", PYTHONPATH=str(ROOT), TMPDIR=str(private))
    out_dir = tmp_path / "out"
    out_dir.mkdir()
    for path, field in _files(tmp_path):
        r = subprocess.run([sys.executable, "-m", "ssmc_addon", "import-terrain", str(path),
                            "--out", str(out_dir / "t.blend")], capture_output=True, text=True,
                           env=env, timeout=300)
        assert r.returncode == 2, r.stderr
        lines = [ln for ln in r.stderr.splitlines() if "error:" in ln]
        assert len(lines) == 1 and str(path) in lines[0] and field in lines[0], r.stderr
        assert "Traceback" not in r.stderr
        assert list(out_dir.iterdir()) == [] and list(private.iterdir()) == []


def test_the_import_operator_reports_each_file_and_leaves_nothing(tmp_path):
    import ssmc_addon
    ssmc_addon.register()
    try:
        for path, field in _files(tmp_path):
            before = _counts()
            with pytest.raises(RuntimeError) as e:     # the operator's ERROR report, CANCELLED
                bpy.ops.import_scene.ssmc_terrain(filepath=str(path), check_codes=False)
            assert str(path) in str(e.value) and field in str(e.value)
            assert _counts() == before
    finally:
        ssmc_addon.unregister()
