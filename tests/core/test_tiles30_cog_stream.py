"""Issue #30 item 3: the mosaic of a job over the in-memory limit is written by windows as one tiled
GeoTIFF WITH 2x overviews (reduced-resolution IFDs, as GDAL reads internal overviews); before, the
streamed mosaic had none. The tiles are synthetic EXRs (no render): level 0 must equal the tiles
put side by side, each overview the mean of the finite values of 2 x 2 blocks of the level above,
computed here independently (numpy nanmean)."""
from __future__ import annotations

import warnings

import numpy as np
import pytest

from ssmc_addon.core.scale import scaleout as S
from tests.fake_tiles import fake_tile_job


def _means(a):
    hh, ww = a.shape[0] // 2 * 2, a.shape[1] // 2 * 2
    b = a[:hh, :ww].astype(np.float64).reshape(hh // 2, 2, ww // 2, 2, -1)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)      # all-NaN blocks -> NaN
        return np.nanmean(b, axis=(1, 3)).astype(np.float32)


def test_streamed_mosaic_has_overviews_equal_to_block_means(tmp_path):
    import tifffile
    plan, tiles_dir, image = fake_tile_job(tmp_path)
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
    plan, tiles_dir, image = fake_tile_job(tmp_path)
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
