"""Issue #30, noticed and left alone, item 1: a tiled render whose DEM's CRS has no EPSG code (a
custom transverse Mercator, WKT only: tests/gis30_crs.py) and whose [output] products can then write
no image (products = ["cog"]: the COG records its CRS by EPSG code in its GeoKeys and in the STAC
Item's proj:code) rendered every tile and failed only at the mosaic stage, naming --out. Now the
mosaic's outputs are decided before the first tile renders (core.scale.scaleout.mosaic_outputs, the one
rule of both mosaics): exit 2 naming the DEM file and its CRS, nothing written (--out not created).
On the command line, for the Cycles tiles (method auto -> deferred) and the raster tiles."""
from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np
import pytest

from ssmc_addon.core.files.paths import ROOT_DIR
from tests.gis30_crs import custom_crs_scene as _custom_crs_scene


def _render(*args):
    return subprocess.run([sys.executable, "-m", "ssmc_addon", "render", *map(str, args)], capture_output=True,
                          text=True, env=dict(os.environ, PYTHONPATH=str(ROOT_DIR)), timeout=600)


@pytest.mark.parametrize("method", ["auto", "raster"])
def test_cog_only_products_refused_before_any_tile_naming_the_dem(tmp_path, method):
    scene = _custom_crs_scene(tmp_path / "s", extra=f'method = "{method}"\n[output]\nproducts = ["cog"]\n')
    out = tmp_path / "out"
    r = _render(scene, "--out", out, "--tiles", "2x2", "--local-workers", "1")
    assert r.returncode == 2, r.stderr
    err = r.stderr.strip().splitlines()
    assert len(err) == 1, r.stderr                           # one line, no traceback
    assert str(tmp_path / "s" / "dem.tif") in err[0] and "field 'crs'" in err[0], err[0]
    assert "EPSG" in err[0] and "products" in err[0], err[0]
    assert "ssmc tiles: 0 of" not in r.stderr                # no tile was started
    assert not out.exists()                                  # nothing written


@pytest.mark.slow
def test_default_products_still_render_without_the_cog(tmp_path):
    """The rule refuses only a set that writes no image: with the default products the tiled raster
    render writes its EXR, preview, STAC Item and render.json, and says why there is no COG."""
    scene = _custom_crs_scene(tmp_path / "s", extra='method = "raster"\n')
    out = tmp_path / "out"
    r = _render(scene, "--out", out, "--tiles", "2x2", "--local-workers", "1")
    assert r.returncode == 0, r.stderr
    assert sorted(p.name for p in out.iterdir()) == ["preview.png", "radiance.exr", "render.json",
                                                     "render.stac.json", "tiles"]
    meta = json.loads((out / "render.json").read_text())
    assert "cog" not in meta["products"] and "EPSG" in meta["products_not_written"]["cog"]
    assert "no EPSG code" in meta["gis"]["reason"]
    stac = json.loads((out / "render.stac.json").read_text())
    assert stac["geometry"] is None and "radiance.tif" not in json.dumps(stac["assets"])
    assert np.isfinite(json.loads((out / "render.json").read_text())["tiled"]["plan"]["halo_m"])
