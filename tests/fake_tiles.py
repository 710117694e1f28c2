"""Synthetic tiled jobs for the mosaic writers' tests (tests/core/test_tiles30_cog_stream.py,
tests/core/test_hard5_write_sites.py): tile EXRs and a core.scale.scaleout.Plan, no render."""
from __future__ import annotations

import json

import numpy as np

from ssmc_addon.core.files.outputs import write_exr
from ssmc_addon.core.scale import scaleout as S


def fake_tile_job(tmp_path, W=600, H=520, grid=(3, 2), nb=2, *, holes=True):
    """A W x H px job of N x M synthetic tile EXRs (no render) and its Plan: (plan, tiles folder, the
    whole image). holes: NaN (no terrain) in a corner and a few pixels of band 1."""
    rng = np.random.default_rng(1)
    image = rng.uniform(1.0, 100.0, (H, W, nb)).astype(np.float32)
    if holes:
        image[:7, :9] = np.nan                               # no terrain in a corner
        image[300:302, 100:103, 1] = np.nan
    N, M = grid
    w, h = W // N, H // M
    tiles_dir = tmp_path / "tiles"
    tiles = []
    for iy in range(M):
        for ix in range(N):
            key = f"ssmc-tile-fake{ix}{iy}"
            d = tiles_dir / key
            d.mkdir(parents=True)
            ch = {f"radiance.b{k}": np.ascontiguousarray(image[iy * h:(iy + 1) * h, ix * w:(ix + 1) * w, k])
                  for k in range(nb)}
            write_exr(d / "radiance.exr", ch, {"scene": {"hash": "x"}, "bands": [{"name": f"b{k}"} for k in range(nb)],
                                                "versions": {"ssmc_addon": "test"}})
            (d / "render.json").write_text(json.dumps({"files": {"exr": "radiance.exr"}}))
            tiles.append(S.Tile(ix=ix, iy=iy, px=(ix * w, iy * h, w, h), centre_m=(0.0, 0.0), window=(0, 1, 0, 1),
                                key=key))
    info = S.DEMInfo(path="x.tif", shape=(H, W), x_m=np.arange(W, dtype=float), y_m=-np.arange(H, dtype=float),
                     spacing_m=(1.0, 1.0), z_range=(0.0, 1.0), valid_box=(0, H, 0, W), crs="EPSG:32616",
                     origin_src=(500000.0 + W / 2, 4000000.0 - H / 2), unit_m=1.0)
    plan = S.Plan(scene_hash="x", grid=grid, image_px=(W, H), tile_px=(w, h), gsd_m=1.0, centre_m=(0.0, 0.0),
                  bounds=((0, 0, 0), (1, 1, 1)), halo_m=0.0, halo_parts={}, sky_distance_m=0.0, dem=info,
                  tiles=tiles)
    return plan, tiles_dir, image
