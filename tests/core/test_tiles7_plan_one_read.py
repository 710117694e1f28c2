"""The raster tiles' planner reads the DEM once (issue #30's follow-ups): core.scale.rastertiles
.plan_raster_tiles gathers the pyramid level of the area's horizons during scaleout.scan_dem's one pass
(`scan_with_level`) instead of reading the box of valid samples a second time (`area_by_windows`),
and the level and far fields are the whole grid's bit for bit (core.terrain.skyview.pyramid_level and
core.render.raster.area_horizons on the box, read whole here as the oracle).

Before (main, 7c96ff8): plan_raster_tiles called scan_dem (every sample of the file) and then
area_by_windows (every sample of the valid box again): 2 x 310 x 313 + ... samples on the fractal below,
1.97 reads per sample."""
from __future__ import annotations

import numpy as np
import pytest

from ssmc_addon.core.physics.geometry import sun_vector, view_vector
from ssmc_addon.core.render import raster
from ssmc_addon.core.render.scene import load_scene
from ssmc_addon.core.scale import rastertiles, scaleout
from ssmc_addon.core.terrain import skyview
from ssmc_addon.core.terrain.rasters import write_geotiff
from tests.core.test_raster_render import fractal_dem
from tests.scaleout_scene import make_scene


def _fractal_tif(path, n=320, dx=30.0, top=5, left=7, bottom=3):
    """The 2 km fractal of tests/core/test_raster_render.py as a GeoTIFF in 64 x 64 tiles with nodata
    borders (the valid box starts at row 5, column 7: not on a pyramid block of the file) and a nodata
    hole inside."""
    z = fractal_dem(n=n).astype(np.float32)
    z[:top], z[:, :left], z[n - bottom:] = np.nan, np.nan, np.nan
    z[100:140, 60:75] = np.nan
    write_geotiff(path, z, x_ul=500000.0, y_ul=4000000.0, sx=dx, sy=dx, epsg=32616, nodata="nan",
                  tile=(64, 64), compression="zlib")
    return z.astype(np.float64)


@pytest.mark.parametrize("budget", [320 * 2, 320 * 13, 320 * 320])     # bands of 2, 13 and all rows
def test_scan_with_level_is_the_boxs_pyramid_level_and_its_far_fields_the_whole_grids(tmp_path, budget):
    z = _fractal_tif(tmp_path / "dem.tif")
    info, level = rastertiles.scan_with_level(tmp_path / "dem.tif", max_samples=budget)
    a0, a1, b0, b1 = info.valid_box
    assert (a0, a1, b0, b1) == (5, 317, 7, 320)
    box = z[a0:a1, b0:b1]
    np.testing.assert_array_equal(level, skyview.pyramid_level(box, skyview.PYRAMID_FACTOR))
    assert np.isnan(level).any() and level.shape == (39, 40)          # the inner hole holds whole blocks
    to_sun, to_view = sun_vector(200.0, 13.0), view_vector(0.0, 0.0)
    got = rastertiles.area_of_level(info, level, to_sun, to_view, sky=True, sun_angle_deg=0.53)
    ref = raster.area_horizons(box, 30.0, to_sun=to_sun, to_view=to_view, sky=True, sun_angle_deg=0.53)
    assert set(got.far) == set(ref.far) == {"sun", "sky"}
    for k in ref.far:
        np.testing.assert_array_equal(got.far[k].obstacle_z, ref.far[k].obstacle_z)
        np.testing.assert_array_equal(got.far[k].obstacle_d, ref.far[k].obstacle_d)
    for f in ("relief_m", "sky_m", "shadow_m", "view_m", "near_m", "halo_posts", "z_ref_m"):
        assert getattr(got, f) == getattr(ref, f), f


def test_scan_dem_with_bands_of_nodata_rows(tmp_path):
    """A band of the scan holding only nodata rows (here the 5 top rows, 2 rows a band) is no error:
    the valid box and elevation range (m) are those of the valid samples (was: exit 2, "every sample is
    nodata (or NaN): nothing to build", for any DEM whose nodata top is taller than one band)."""
    z = _fractal_tif(tmp_path / "dem.tif")
    for budget in (320 * 2, 320 * 320):
        info = scaleout.scan_dem(tmp_path / "dem.tif", max_samples=budget)
        assert info.valid_box == (5, 317, 7, 320)
        assert info.z_range == (float(np.nanmin(z)), float(np.nanmax(z)))


def test_a_box_under_two_pyramid_blocks_has_no_level(tmp_path):
    z = np.full((40, 40), np.nan, np.float32)
    z[10:24, 3:39] = 100.0 + np.arange(36, dtype=np.float32)           # 14 rows: under 2 x 8
    write_geotiff(tmp_path / "dem.tif", z, x_ul=500000.0, y_ul=4000000.0, sx=1.0, sy=1.0, epsg=32616, nodata="nan")
    info, level = rastertiles.scan_with_level(tmp_path / "dem.tif")
    assert info.valid_box == (10, 24, 3, 39) and level is None


def test_plan_raster_tiles_reads_every_dem_sample_once(tmp_path, monkeypatch):
    """The DEM samples plan_raster_tiles decodes (every core.terrain.rasters.read_geotiff window,
    counted; the 1 x 1 header reads left out): the file's posts once (was: the file, then the valid box
    again: 2 x 96 x 96)."""
    from ssmc_addon.core.terrain import rasters
    scene = make_scene(tmp_path / "s", n=96, relief=40.0, tile=(32, 32), extra='method = "raster"\n')
    sc = load_scene(scene)
    plain = rasters.read_geotiff
    read = []

    def counted(path, *a, window=None, **kw):
        if window is not None and tuple(window) != (0, 1, 0, 1) and str(path).endswith("dem.tif"):
            read.append((window[1] - window[0]) * (window[3] - window[2]))
        return plain(path, *a, window=window, **kw)
    monkeypatch.setattr(rasters, "read_geotiff", counted)
    plan, area = rastertiles.plan_raster_tiles(sc, (2, 2))
    assert sum(read) == 96 * 96
    assert plan.grid == (2, 2) and area.halo_posts > 0
    # the same horizons as the two-pass way (scan, then the level read again by windows)
    monkeypatch.setattr(rasters, "read_geotiff", plain)
    to_sun, to_view, sky = rastertiles.scene_vectors(sc)
    two = rastertiles.area_by_windows(scaleout.scan_dem(sc["terrain"]["dem"]), to_sun, to_view, sky=sky,
                                      sun_angle_deg=sc["sun"]["angle_deg"])
    assert set(area.far) == set(two.far)
    for k in two.far:
        np.testing.assert_array_equal(area.far[k].obstacle_z, two.far[k].obstacle_z)
    assert area.halo_posts == two.halo_posts and area.sky_m == two.sky_m
