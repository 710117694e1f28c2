"""Issue #30, noticed and left alone, item 2: the streamed mosaic (an image over the in-memory limit)
ignored `[output] products` (it wrote its GeoTIFF whatever products said, and render.json had no
"products"), while the in-memory mosaic honoured it. Both now follow one rule
(core.scale.scaleout.mosaic_outputs), decided before the first tile renders: products = ["cog"]
through the streamed path writes exactly the GeoTIFF, its STAC Item and render.json (its values the
untiled render's, bit for bit); a set the streamed mosaic cannot write (no "cog") exits 2 naming
[output] products with nothing written. The job: the raster tiles (core.scale.rastertiles) of a
64 x 64 post scene, 2 x 2 tiles, 1 worker, run through core.scale.scaleout.run_tiled with an
in-memory limit of 1000 px (the command line's is 4096^2)."""
from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np
import pytest

from ssmc_addon.core.files.outputs import read_exr
from ssmc_addon.core.files.paths import ROOT_DIR
from tests.scaleout_scene import make_scene

import tifffile  # noqa: E402  (pinned dependency)

_JOB = ("import sys\nfrom ssmc_addon.core.scale.rastertiles import run_tiled\nfrom ssmc_addon.errors import SSMCInputError\n"
        "try:\n    run_tiled(sys.argv[1], sys.argv[2], '2x2', local_workers=1, max_pixels=1000)\n"
        "except SSMCInputError as e:\n    print('error:', e, file=sys.stderr); sys.exit(2)\n")


def _run(*cmd):
    return subprocess.run([sys.executable, *map(str, cmd)], capture_output=True, text=True,
                          env=dict(os.environ, PYTHONPATH=str(ROOT_DIR)), timeout=900)


@pytest.mark.slow
def test_streamed_mosaic_with_cog_only_writes_exactly_the_geotiff_stac_and_render_json(tmp_path):
    scene = make_scene(tmp_path / "s", n=64, extra='method = "raster"\n[output]\nproducts = ["cog"]\n')
    out = tmp_path / "out"
    r = _run("-c", _JOB, scene, out)
    assert r.returncode == 0, r.stderr
    assert sorted(p.name for p in out.iterdir()) == ["radiance.tif", "render.json", "render.stac.json", "tiles"]
    meta = json.loads((out / "render.json").read_text())
    assert meta["products"] == ["cog"] and meta["products_not_written"] == {}
    assert meta["files"] == {"geotiff": "radiance.tif", "json": "render.json", "stac": "render.stac.json"}
    assert "over the 1,000 px" in meta["tiled"]["mosaic"]
    # the streamed GeoTIFF's values are the untiled raster render's radiance, bit for bit
    s2 = make_scene(tmp_path / "s2", n=64, extra='method = "raster"\n[output]\nproducts = ["exr"]\n')
    u = _run("-m", "ssmc_addon", "render", s2, "--out", tmp_path / "u")
    assert u.returncode == 0, u.stderr
    ch, _h, _m = read_exr(tmp_path / "u" / "radiance.exr")
    with tifffile.TiffFile(out / "radiance.tif") as f:
        level0 = f.pages[0].asarray()
        assert len(f.pages) == 1                                   # 64 px: no overview level
    names = [b["name"] for b in meta["bands"]]
    for k, b in enumerate(names):
        np.testing.assert_array_equal(level0[..., k], ch[f"radiance.{b}"], err_msg=b)


@pytest.mark.parametrize("products", ['["exr"]', '["exr", "preview", "envi"]'])
def test_streamed_mosaic_without_cog_is_refused_before_any_tile(tmp_path, products):
    scene = make_scene(tmp_path / "s", n=64, extra=f'method = "raster"\n[output]\nproducts = {products}\n')
    out = tmp_path / "out"
    r = _run("-c", _JOB, scene, out)
    assert r.returncode == 2, r.stderr
    assert "field 'products'" in r.stderr and "only the GeoTIFF" in r.stderr and "add 'cog'" in r.stderr, r.stderr
    assert not out.exists()
