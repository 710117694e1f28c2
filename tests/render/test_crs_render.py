"""Issue #29 item 1 end to end: a UTM (EPSG:32616) float32 COG DEM written by GDAL and a class
map in Albers (EPSG:5070, 60 m: the US land-cover map's CRS) or in EPSG:4326 (WorldCover's):
`import-terrain` and `render` succeed, and the codes the mesh's faces carry equal those of GDAL's
own nearest-neighbour reprojection of the class map onto the DEM grid (the same per-face rule,
core.terrain.dem.face_codes, applied to both) in >= 99.5 % of faces, the rest on class boundaries."""
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import bpy
import rasterio  # noqa: F401

from ssmc_addon.core.terrain import dem as D  # noqa: E402
from tests.crs_inputs import CODES, gdal_nearest, on_boundary, write_classmap, write_cog_dem  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]


def _run(*args, timeout=600):
    return subprocess.run([sys.executable, "-m", "ssmc_addon", *map(str, args)], cwd=ROOT,
                          capture_output=True, text=True, timeout=timeout,
                          env={**os.environ, "PYTHONNOUSERSITE": "1"})


CASES = [("EPSG:5070", 60.0), ("EPSG:4326", 1.0 / 1800.0)]


@pytest.mark.parametrize("crs,res", CASES, ids=["albers-60m", "lonlat-2arcsec"])
def test_crs_import_terrain_and_render_with_classmap_on_another_crs(tmp_path, crs, res):
    dem_p, cm_p = tmp_path / "dem.tif", tmp_path / "cm.tif"
    write_cog_dem(dem_p)
    write_classmap(cm_p, crs, res, seed=11)
    ref = gdal_nearest(cm_p, dem_p)                 # GDAL's codes on the DEM grid
    assert (ref > 0).all()

    # import-terrain: the .blend's faces against GDAL
    out = tmp_path / "t.blend"
    r = _run("import-terrain", dem_p, "--classmap", cm_p, "--out", out, "--json")
    assert r.returncode == 0, r.stderr
    assert "through PROJ" in r.stderr and "covers 100.00 %" in r.stderr, r.stderr
    summary = json.loads(r.stdout)
    cm_info = summary["georef"]["classmap"]
    assert cm_info["coverage_fraction"] == 1.0 and "through PROJ" in cm_info["resampled"]
    assert crs in cm_info["classmap_crs"] and summary["crs"] == "EPSG:32616"
    bpy.ops.wm.open_mainfile(filepath=str(out))
    obj = bpy.data.objects[summary["object"]]
    me = obj.data
    codes_of_slot = np.array([int(m["ssmc_code"]) for m in me.materials])
    idx = np.empty(len(me.polygons), np.int64)
    me.polygons.foreach_get("material_index", idx)
    ny, nx = ref.shape
    faces = codes_of_slot[idx].reshape(ny - 1, nx - 1)        # rows north -> south, as the grid
    ref_faces = D.face_codes(ref.astype(np.int32))
    differ = faces != ref_faces
    boundary = on_boundary(ref_faces, differ)
    print(f"\n{crs}: {faces.size} faces, {int(differ.sum())} differ from GDAL's nearest "
          f"({100 * (1 - differ.mean()):.3f} % agree), {int(boundary.sum())} of them on class "
          "boundaries")
    assert 1 - differ.mean() >= 0.995
    assert boundary.sum() == differ.sum()

    # render: orthographic nadir view of the same inputs
    scene = tmp_path / "s.toml"
    scene.write_text(f'''schema = 1
name = "crs-{crs.replace(':', '')}"
[terrain]
dem = "{dem_p}"
classmap = "{cm_p}"
[sun]
azimuth_deg = 135.0
elevation_deg = 40.0
[sensor]
preset = "rgb"
[camera]
projection = "orthographic"
view_zenith_deg = 0.0
resolution = [36, 30]
[render]
samples = 1
''')
    r = _run("render", scene, "--out", tmp_path / "r")
    assert r.returncode == 0, r.stderr
    assert "through PROJ" in r.stderr, r.stderr
    meta = json.loads((tmp_path / "r" / "render.json").read_text())
    from ssmc_addon.core.files.outputs import read_exr
    chans, _header, _meta = read_exr(tmp_path / "r" / "radiance.exr")
    code_img = chans["id.ssmc_code"]
    seen = set(np.unique(code_img[np.isfinite(code_img) & (code_img > 0)]).astype(int))
    assert seen == set(CODES) == set(np.unique(ref).tolist()), (seen, meta.get("codes"))
