"""Issue #30 item 3: the mosaic of a job over the in-memory limit is written by windows as one tiled
GeoTIFF WITH 2x overviews (reduced-resolution IFDs, as GDAL reads internal overviews); before, the
streamed mosaic had none. The tiles are synthetic EXRs (no render): level 0 must equal the tiles
put side by side, each overview the mean of the finite values of 2 x 2 blocks of the level above,
computed here independently (numpy nanmean)."""
from __future__ import annotations

import json
import warnings

import numpy as np
import pytest

from ssmc_addon.core.scale import scaleout as S
from ssmc_addon.core.files.outputs import write_exr


def _fake_job(tmp_path, W=600, H=520, grid=(3, 2), nb=2):
    rng = np.random.default_rng(1)
    image = rng.uniform(1.0, 100.0, (H, W, nb)).astype(np.float32)
    image[:7, :9] = np.nan                                   # no terrain in a corner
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


def _means(a):
    hh, ww = a.shape[0] // 2 * 2, a.shape[1] // 2 * 2
    b = a[:hh, :ww].astype(np.float64).reshape(hh // 2, 2, ww // 2, 2, -1)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)      # all-NaN blocks -> NaN
        return np.nanmean(b, axis=(1, 3)).astype(np.float32)


def test_streamed_mosaic_has_overviews_equal_to_block_means(tmp_path):
    import tifffile
    plan, tiles_dir, image = _fake_job(tmp_path)
    work = tmp_path / "work"
    work.mkdir()
    path = tmp_path / "radiance.tif"
    S.write_geotiff_streamed(path, plan, tiles_dir, ["b0", "b1"], workdir=work)
    assert list(work.iterdir()) == []                        # the spill files are gone
    with tifffile.TiffFile(path) as tif:
        pages = list(tif.pages)
        assert [p.shape for p in pages] == [(520, 600, 2), (260, 300, 2), (130, 150, 2)]
        assert all(p.is_tiled and p.compression == tifffile.COMPRESSION.ADOBE_DEFLATE for p in pages)
        assert [p.subfiletype for p in pages] == [0, 1, 1]
        levels = [p.asarray() for p in pages]
    np.testing.assert_array_equal(levels[0], image)
    ref = image
    for lv in levels[1:]:
        ref = _means(ref)
        np.testing.assert_allclose(lv, ref, rtol=2e-7, equal_nan=True)   # float64 sum vs nanmean: rounding


def test_streamed_mosaic_overviews_are_gdals(tmp_path):
    """GDAL (rasterio, the test-only oracle) reads the georeference and sees the two overviews."""
    import rasterio  # test-only oracle (requirements/*.txt): missing fails, never skips
    plan, tiles_dir, image = _fake_job(tmp_path)
    path = tmp_path / "radiance.tif"
    S.write_geotiff_streamed(path, plan, tiles_dir, ["b0", "b1"], workdir=tmp_path)
    with rasterio.open(path) as ds:
        assert ds.overviews(1) == [2, 4] and ds.count == 2 and (ds.width, ds.height) == (600, 520)
        assert ds.crs.to_epsg() == 32616
        assert ds.transform.c == pytest.approx(500000.0) and ds.transform.f == pytest.approx(4000000.0)
        np.testing.assert_array_equal(ds.read(1), image[..., 0])
        small = ds.read(2, out_shape=(130, 150))                # GDAL reads the overview level
    ref = _means(_means(image))[..., 1]
    np.testing.assert_allclose(small, ref, rtol=2e-7, equal_nan=True)
