"""Issue #30 (noise30 item 2): the tiled mosaic (core.scale.scaleout.write_mosaic) honours
[output] products as an untiled render does (core.render.renderrun.finish): products = ["cog"]
writes the COG, its STAC Item and render.json, no EXR and no preview; the default writes them all.
A tile always writes its EXR (the mosaic reads it). The tile here is a 1 x 1 grid's one tile,
rendered by the raster method (no Blender process) into the tile folder the mosaic reads."""
import json
import os
import subprocess
import sys

import numpy as np
import pytest

from ssmc_addon.core.files.atomic import output_run
from ssmc_addon.core.files.outputs import read_exr
from ssmc_addon.core.files.paths import ROOT_DIR
from ssmc_addon.core.render.scene import load_scene
from ssmc_addon.core.scale import scaleout as S
from tests.scaleout_scene import make_scene

import tifffile  # noqa: E402  (pinned dependency: the COG reader)


@pytest.fixture(scope="module")
def tile(tmp_path_factory):
    d = tmp_path_factory.mktemp("mosaic")
    scene = make_scene(d / "tile", n=32)                   # default products: EXR, preview, COG
    plan = S.plan_tiles(load_scene(scene), (1, 1))
    tiles_dir = d / "tiles"
    r = subprocess.run([sys.executable, "-m", "ssmc_addon", "render", str(scene), "--out",
                        str(tiles_dir / plan.tiles[0].key)], capture_output=True, text=True,
                       env=dict(os.environ, PYTHONPATH=str(ROOT_DIR)), timeout=300)
    assert r.returncode == 0, r.stderr
    return d, tiles_dir


def _mosaic(d, tiles_dir, name, output):
    scene = make_scene(d / name, n=32, extra=output)
    sc = load_scene(scene)
    plan = S.plan_tiles(sc, (1, 1))
    out = d / f"out-{name}"
    with output_run(out, what="test") as run:
        paths = S.write_mosaic(run, out, plan, sc, tiles_dir, {"total": 1})
    return out, paths


def test_mosaic_cog_only_writes_no_exr_and_no_preview(tile):
    d, tiles_dir = tile
    out, paths = _mosaic(d, tiles_dir, "cog", '[output]\nproducts = ["cog"]\n')
    assert sorted(p.name for p in out.iterdir()) == ["radiance.tif", "render.json", "render.stac.json"]
    assert sorted(p.name for p in paths.values()) == ["radiance.tif", "render.json", "render.stac.json"]
    meta = json.loads((out / "render.json").read_text())
    assert meta["products"] == ["cog"]
    assert "exr" not in meta["files"] and "preview" not in meta["files"]
    assert "not written" in meta["preview"]["method"]
    # the COG holds the tile's radiance (the tile's own EXR, which it wrote whatever products says)
    ch, _h, tmeta = read_exr(tiles_dir / S.plan_tiles(load_scene(d / "cog" / "scene.toml"), (1, 1)).tiles[0].key
                             / "radiance.exr")
    with tifffile.TiffFile(out / "radiance.tif") as f:
        planes = f.pages[0].asarray()
    for k, b in enumerate(tmeta["bands"]):
        np.testing.assert_array_equal(planes[k], ch[f"radiance.{b['name']}"])


def test_mosaic_default_products_write_every_output(tile):
    d, tiles_dir = tile
    out, _paths = _mosaic(d, tiles_dir, "all", "")
    names = sorted(p.name for p in out.iterdir())
    assert names == ["preview.png", "radiance.exr", "radiance.tif", "render.json", "render.stac.json"]
    meta = json.loads((out / "render.json").read_text())
    assert meta["files"]["exr"] == "radiance.exr" and meta["files"]["preview"] == "preview.png"
    assert meta["preview"]["method"] and "not written" not in meta["preview"]["method"]


def test_mosaic_exr_only_writes_no_cog_and_no_preview(tile):
    d, tiles_dir = tile
    out, _paths = _mosaic(d, tiles_dir, "exr", '[output]\nproducts = ["exr"]\n')
    # the STAC Item describes the EXR (core.files.outputs.write_outputs, as for an untiled render)
    assert sorted(p.name for p in out.iterdir()) == ["radiance.exr", "render.json", "render.stac.json"]
    ch, _h, _m = read_exr(out / "radiance.exr")
    assert any(n.startswith("radiance.") for n in ch) and "id.ssmc_code" in ch
