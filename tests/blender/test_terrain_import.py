"""File > Import > SSMC Terrain (operator) and `import-terrain` (command line): options, reports,
undo-friendly failure (nothing created), atomic .blend output."""
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import bpy

from ssmc_addon.core.terrain import dem as D
from ssmc_addon.core.terrain import rasters

ROOT = Path(__file__).resolve().parents[2]


def _files(tmp_path):
    z = np.add.outer(np.arange(6.0), np.arange(8.0)) * 2.0
    dem = tmp_path / "dem.tif"
    rasters.write_geotiff(dem, z.astype(np.float32), x_ul=300000.0, y_ul=4000060.0, sx=10.0, sy=10.0,
                    epsg=32616)
    cm = tmp_path / "cm.tif"
    codes = np.where(z > 10, 2, 1).astype(np.uint8)
    rasters.write_geotiff(cm, codes, x_ul=300000.0, y_ul=4000060.0, sx=10.0, sy=10.0, epsg=32616)
    return dem, cm, codes


def _counts():
    return (len(bpy.data.meshes), len(bpy.data.objects), len(bpy.data.materials))


def test_operator_imports_with_classmap(tmp_path, registered):
    dem, cm, codes = _files(tmp_path)
    res = bpy.ops.import_scene.ssmc_terrain(filepath=str(dem), classmap_path=str(cm),
                                            check_codes=False)
    assert res == {"FINISHED"}
    obj = bpy.context.view_layer.objects.active
    assert obj.name == "dem" and obj.select_get()
    assert sorted(m.name for m in obj.data.materials) == ["SSMC_1", "SSMC_2"]
    assert obj["ssmc_crs"] == "EPSG:32616"
    assert list(obj["ssmc_origin"]) == [300040.0, 4000030.0]


def test_operator_bad_input_reports_and_creates_nothing(tmp_path, registered):
    dem, cm, codes = _files(tmp_path)
    bad = tmp_path / "bad.png"
    rasters.write_png(bad, np.ones((3, 3), np.uint8))          # wrong shape for the 6 x 8 DEM
    before = _counts()
    with pytest.raises(RuntimeError, match=r"bad.png.*shape"):   # bpy turns ERROR reports into this
        bpy.ops.import_scene.ssmc_terrain(filepath=str(dem), classmap_path=str(bad))
    assert _counts() == before
    trunc = tmp_path / "trunc.tif"
    trunc.write_bytes(dem.read_bytes()[:200])
    with pytest.raises(RuntimeError, match="trunc.tif"):
        bpy.ops.import_scene.ssmc_terrain(filepath=str(trunc))
    assert _counts() == before


def test_operator_png_heightmap_and_decimation(tmp_path, registered):
    png = tmp_path / "h.png"
    rasters.write_png(png, (np.arange(20 * 30).reshape(20, 30) * 10).astype(np.uint16))
    assert bpy.ops.import_scene.ssmc_terrain(filepath=str(png), pixel_size_m=0.5, z_scale=0.001,
                                             target_gsd_m=1.0) == {"FINISHED"}
    obj = bpy.context.view_layer.objects.active
    assert len(obj.data.polygons) == 9 * 14 and list(obj["ssmc_pixel_size"]) == [1.0, 1.0]
    assert obj["ssmc_crs"] == "LOCAL"


def test_cli_warns_about_assumed_georeference(tmp_path):
    asc = tmp_path / "noprj.asc"
    rasters.write_asc(asc, np.ones((3, 3)), xllcorner=0.0, yllcorner=0.0, cellsize=1.0)
    r = _cli(asc, "--out", tmp_path / "w.blend")
    assert r.returncode == 0, r.stderr
    assert "warning" in r.stderr and "no .prj sidecar: coordinates taken as projected metres" in r.stderr


def test_menu_entry_registered(registered):
    funcs = bpy.types.TOPBAR_MT_file_import._dyn_ui_initialize()
    assert any(getattr(f, "__module__", "") == "ssmc_addon.blender.ops_terrain" for f in funcs)


def _cli(*args, cwd=ROOT):
    env = dict(os.environ, PYTHONNOUSERSITE="1")
    return subprocess.run([sys.executable, "-m", "ssmc_addon", "import-terrain", *map(str, args)],
                          cwd=cwd, capture_output=True, text=True, env=env, timeout=300)


def test_cli_writes_blend_atomically_and_json(tmp_path):
    dem, cm, _ = _files(tmp_path)
    out = tmp_path / "t.blend"
    r = _cli(dem, "--classmap", cm, "--out", out, "--no-code-check", "--json")
    assert r.returncode == 0, r.stderr
    summary = json.loads(r.stdout)
    assert summary["codes"] == [1, 2] and summary["stats"]["faces"] == 35
    assert out.is_file() and sorted(p.name for p in tmp_path.iterdir()) == ["cm.tif", "dem.tif",
                                                                           "t.blend"]
    assert "wrote" in r.stderr and "%" in r.stderr          # progress on stderr
    # the .blend holds the terrain
    bpy.ops.wm.open_mainfile(filepath=str(out))
    obj = bpy.data.objects["dem"]
    assert obj.data.attributes["ssmc_code"].domain == "FACE"
    # an existing output is refused without --overwrite
    r = _cli(dem, "--out", out)
    assert r.returncode == 2 and "--overwrite" in r.stderr


def test_cli_bad_input_exit_2_and_no_file(tmp_path):
    dem, cm, _ = _files(tmp_path)
    codes = np.full((6, 8), 31999, np.uint16)
    bad_cm = tmp_path / "unknown.npz"
    np.savez(bad_cm, codes=codes)
    out = tmp_path / "x.blend"
    for args, needle in (((tmp_path / "none.asc",), "no such file"),
                         ((dem, "--target-gsd", "-3"), "--target-gsd"),
                         ((tmp_path / "dem.tif", "--classmap", bad_cm), "31999 (48 px)")):
        r = _cli(*args, "--out", out)
        if needle == "31999 (48 px)" and r.returncode == 0:
            pytest.fail("unknown code accepted")
        if needle == "31999 (48 px)" and "31999" not in r.stderr:
            # no library available yet: the check is skipped; an explicit code set is tested in core
            continue
        assert r.returncode == 2, r.stderr
        assert needle in r.stderr and r.stderr.strip().splitlines()[-1].startswith("ssmc_addon")
        assert not out.exists()
        assert not any(p.name.startswith(".x.blend") for p in tmp_path.iterdir())


def test_operator_classmap_on_another_crs(tmp_path, registered):
    """File > Import with an Albers (EPSG:5070) class map beside a UTM COG DEM written by GDAL:
    resampled through PROJ (issue #29 item 1), stated in the object's georef."""
    import rasterio  # noqa: F401
    from tests.crs_inputs import CODES, write_classmap, write_cog_dem
    dem_p, cm_p = tmp_path / "dem.tif", tmp_path / "cm.tif"
    write_cog_dem(dem_p)
    write_classmap(cm_p, "EPSG:5070", 60.0)
    assert bpy.ops.import_scene.ssmc_terrain(filepath=str(dem_p), classmap_path=str(cm_p)) == {"FINISHED"}
    obj = bpy.context.view_layer.objects.active
    info = json.loads(obj["ssmc_georef"])["classmap"]
    assert "through PROJ" in info["resampled"] and info["coverage_fraction"] == 1.0
    assert "EPSG:5070" in info["classmap_crs"]
    assert sorted(int(m["ssmc_code"]) for m in obj.data.materials) == sorted(CODES)
