"""Issue #30 item 3 on the Cycles paths: a region of interest ([terrain] roi, in the DEM's CRS) of a
DEM given as a folder of GeoTIFF tiles (2 x 2, with 2 samples of overlap, as lidar ships), rendered
untiled (camera offset onto the ROI, the DEM read by window: the ROI + the halo) and tiled (2 x 2 on
a local cluster), equals the same pixels of the untiled render of the whole DEM written as one file.
Tolerance as tests/render/test_scaleout_tiles.py (1e-4 relative; the same point samples of the same
mesh vertices with the same horizon search). Cycles deferred throughout (method "auto" would render
the whole DEM by the raster method)."""
import json
import os
import subprocess
import sys

import numpy as np
import pytest

from ssmc_addon.core.files.outputs import read_exr
from ssmc_addon.core.files.paths import ROOT_DIR
from tests.scaleout_scene import make_scene, split_dem

import distributed  # noqa: F401  (pinned test dependency: missing fails, never skips)

pytestmark = pytest.mark.slow
# DEM sample centres x = 500000.5 + column, y = 3999999.5 - row (1 m): columns 16..63, rows 20..67
ROI = "roi = [500016.0, 3999932.0, 500064.0, 3999980.0]\n"
ROWS, COLS = slice(20, 68), slice(16, 64)


def _run(scene, out, *extra):
    p = subprocess.run([sys.executable, "-m", "ssmc_addon", "render", str(scene), "--out", str(out), *extra],
                       capture_output=True, text=True, env=dict(os.environ, PYTHONPATH=str(ROOT_DIR)), timeout=600)
    assert p.returncode == 0, p.stderr
    return read_exr(out / "radiance.exr")


def _same(a, b):
    assert sorted(a) == sorted(b)
    for name in a:
        x, y = a[name].astype(np.float64), b[name].astype(np.float64)
        np.testing.assert_array_equal(np.isfinite(x), np.isfinite(y), err_msg=name)
        ok = np.isfinite(x)
        np.testing.assert_allclose(y[ok], x[ok], rtol=1e-4, atol=1e-6, err_msg=name)


def test_roi_of_a_tile_folder_untiled_and_tiled_equal_the_whole_render(tmp_path):
    scene = make_scene(tmp_path, relief=0.5, extra='method = "deferred"\n')   # halo 14.9 m: fits 24 px tiles
    split_dem(tmp_path / "dem.tif", tmp_path / "lidar", grid=(2, 2), buffer=2)
    roi_scene = tmp_path / "roi.toml"
    roi_scene.write_text(scene.read_text().replace('dem = "dem.tif"', f'dem = "lidar"\n{ROI}'), encoding="utf-8")
    whole, _h, _m = _run(scene, tmp_path / "whole")
    crop = {k: v[ROWS, COLS] for k, v in whole.items()}
    untiled, _h, meta = _run(roi_scene, tmp_path / "roi")
    assert meta["geometry"]["resolution_px"] == [48, 48]
    _same(crop, untiled)
    tiled, _h, tmeta = _run(roi_scene, tmp_path / "roi-tiled", "--tiles", "2x2", "--local-workers", "2")
    assert tmeta["tiled"]["plan"]["image_px"] == [48, 48] and tmeta["tiled"]["plan"]["grid"] == [2, 2]
    _same(crop, tiled)
    # the mosaic GeoTIFF's georeference: the ROI's first sample centre
    from ssmc_addon.core.terrain.rasters import read_geotiff
    _raw, g = read_geotiff(tmp_path / "roi-tiled" / "radiance.tif")
    assert g["x0"] == pytest.approx(500016.5, abs=1e-6) and g["y0"] == pytest.approx(3999979.5, abs=1e-6)
    rec = json.loads((tmp_path / "roi-tiled" / "render.json").read_text())
    assert "4 GeoTIFF tiles" in rec["tiled"]["plan"]["dem"]["path"]
