"""Issue #30, noticed and left alone, items 3 and 4: `render --tiles` with `[render] method = "raster"`
runs raster tiles (core.scale.rastertiles: the area's horizons once, each task its own DEM window,
run_tiled's Dask scheduling, retries and mosaic), equal to the untiled raster render bit for bit;
and the driver reads the far field through the pyramid level by windows of whole pyramid rows
(core.terrain.skyview.pyramid_level_by_rows), never the whole DEM, with far fields equal to the
whole grid's bit for bit (so the horizon error against brute force is the untiled render's:
tests/core/test_raster_render.py::test_far_field_horizons_against_brute_force_on_a_mountain).
Before (main): `render --tiles` refused method "raster" (exit 2, "a tiled render uses the deferred
method"); the raster tiles were a benchmark job (benchmarks/bench_scaleout.py raster_tiled_job) whose
driver read the whole DEM (core.render.renderplan.prepare) to compute the horizons."""
from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np
import pytest

from ssmc_addon.core.files.outputs import read_exr
from ssmc_addon.core.files.paths import ROOT_DIR
from ssmc_addon.core.physics.geometry import sun_vector, view_vector
from ssmc_addon.core.render import raster
from ssmc_addon.core.scale import rastertiles, scaleout
from ssmc_addon.core.terrain import skyview
from ssmc_addon.core.terrain.rasters import write_geotiff
from tests.core.test_raster_render import fractal_dem
from tests.scaleout_scene import make_scene, progress_runs


def test_pyramid_level_by_rows_equals_the_whole_grids():
    """Bands of whole pyramid rows give the block maxima of the whole grid (the last band partial),
    NaN blocks included, and the grid's finite range."""
    rng = np.random.default_rng(3)
    z = rng.normal(100.0, 30.0, (101, 77))
    z[:9, :13] = np.nan                                   # a nodata block and a partial one
    z[50, 40] = np.nan
    for budget in (77 * 8, 77 * 20, 77 * 101):           # 1, 2 and 13 pyramid rows a band
        calls = []

        def rows(r0, r1):
            calls.append((r0, r1))
            return z[r0:r1]
        level, zr = skyview.pyramid_level_by_rows(rows, z.shape, 8, max_samples=budget)
        np.testing.assert_array_equal(level, skyview.pyramid_level(z, 8))
        assert zr == (np.nanmin(z), np.nanmax(z))
        assert all((r1 - r0) * 77 <= max(budget, 8 * 77) and r0 % 8 == 0 for r0, r1 in calls)
        assert calls[-1][1] == 101 and len(calls) > (1 if budget < 77 * 101 else 0)


def _mountain_tif(path, n=320, dx=30.0, border=5):
    """tests/core/test_raster_render.py's 2 km fractal on n x n posts of dx m as a GeoTIFF in 64 x 64
    tiles, with a nodata border of `border` posts (the valid box is not the file)."""
    z = fractal_dem(n=n).astype(np.float32)
    z[:border], z[:, :border + 2] = np.nan, np.nan
    write_geotiff(path, z, x_ul=500000.0, y_ul=4000000.0, sx=dx, sy=dx, epsg=32616, nodata="nan",
                  tile=(64, 64), compression="zlib")
    return z


def test_far_field_by_windows_equals_the_whole_grids_and_never_reads_the_dem_whole(tmp_path):
    z = _mountain_tif(tmp_path / "dem.tif").astype(np.float64)
    info = scaleout.scan_dem(tmp_path / "dem.tif")
    a0, a1, b0, b1 = info.valid_box
    assert (a0, b0) == (5, 7)
    to_sun, to_view = sun_vector(200.0, 13.0), view_vector(0.0, 0.0)
    budget = z.size // 6                    # below the DEM: a whole read is refused (read_dem_window's budget)
    with pytest.raises(Exception, match="budget|samples"):
        scaleout.read_dem_window(tmp_path / "dem.tif", (0, 320, 0, 320), max_samples=budget)
    got = rastertiles.area_by_windows(info, to_sun, to_view, sky=True, sun_angle_deg=0.53, max_samples=budget)
    ref = raster.area_horizons(z[a0:a1, b0:b1], 30.0, to_sun=to_sun, to_view=to_view, sky=True, sun_angle_deg=0.53)
    assert set(got.far) == set(ref.far) == {"sun", "sky"}             # 2 km relief: both beyond the near field
    for k in ref.far:
        np.testing.assert_array_equal(got.far[k].obstacle_z, ref.far[k].obstacle_z)
        np.testing.assert_array_equal(got.far[k].obstacle_d, ref.far[k].obstacle_d)
        assert got.far[k].shape == ref.far[k].shape == (a1 - a0, b1 - b0)
    for f in ("relief_m", "sky_m", "shadow_m", "view_m", "near_m", "halo_posts", "z_ref_m"):
        assert getattr(got, f) == getattr(ref, f), f


def _render(*args, timeout=900):
    return subprocess.run([sys.executable, "-m", "ssmc_addon", "render", *map(str, args)], capture_output=True,
                          text=True, env=dict(os.environ, PYTHONPATH=str(ROOT_DIR)), timeout=timeout)


def _channels_equal(a_dir, b_dir):
    a, _h, _m = read_exr(a_dir / "radiance.exr")
    b, _h, _m = read_exr(b_dir / "radiance.exr")
    assert sorted(a) == sorted(b)
    assert any(n.startswith("radiance.") for n in a) and "geometry.sky_view" in a
    for n in a:
        np.testing.assert_array_equal(a[n], b[n], err_msg=n)          # bit for bit (NaN where NaN)
    return a


@pytest.mark.slow
def test_tiled_raster_equals_untiled_bit_for_bit_with_far_fields(tmp_path):
    """520 x 520 posts of 1 m, relief ~80 m at a 15 deg sun: shadow and sky searches (~300 m and ~730 m)
    beyond the near field (256 posts): both far fields on; 2 x 2 tiles of 260 posts with a halo of
    258, so tiles 1..3 start their windows inside the area (offsets != 0); 1 worker."""
    scene = make_scene(tmp_path / "s", n=520, relief=40.0, tile=(64, 64), extra='method = "raster"\n')
    r = _render(scene, "--out", tmp_path / "u")
    assert r.returncode == 0, r.stderr
    t = _render(scene, "--out", tmp_path / "t", "--tiles", "2x2", "--local-workers", "1")
    assert t.returncode == 0, t.stderr
    ch = _channels_equal(tmp_path / "u", tmp_path / "t")
    assert np.mean(ch["geometry.sun_visibility"] < 0.5) > 0.01           # cast shadows cross the tiles
    meta = json.loads((tmp_path / "t" / "render.json").read_text())
    plan = meta["tiled"]["plan"]
    assert plan["method"] == "raster" and plan["halo_parts"]["far_field"] == ["sky", "sun"]
    wins = [tl["dem_window"] for tl in plan["tiles"]]
    assert any(w[0] > 0 or w[2] > 0 for w in wins) and all(w != [0, 520, 0, 520] for w in wins)
    prog = progress_runs(tmp_path / "t")[-1][1]
    assert prog["status"] == "done" and prog["done"] == 4 and prog["failed_attempts"] == 0
    untiled = json.loads((tmp_path / "u" / "render.json").read_text())
    assert untiled["render"]["passes"][0]["raster"]["far_field"] == ["sky", "sun"]


@pytest.mark.slow
def test_tiled_raster_with_sensor_noise_and_psf_equals_untiled_bit_for_bit(tmp_path):
    """128 x 128 posts, 4 x 4 tiles of 32: each tile renders its posts + the PSF's 16 px and reads a
    window of those + the 26-post halo; the noise (PSF MTF 0.3, shot and read noise) drawn at the
    global pixel coordinates: the mosaic equals the untiled noisy render bit for bit."""
    noise = '[sensor.noise]\nenabled = true\nseed = 5\nsnr = 60.0\nread_noise_e = 3.0\nmtf_nyquist = 0.3\n'
    scene = make_scene(tmp_path / "s", n=128, extra='method = "raster"\n' + noise)
    r = _render(scene, "--out", tmp_path / "u")
    assert r.returncode == 0, r.stderr
    t = _render(scene, "--out", tmp_path / "t", "--tiles", "4x4", "--local-workers", "2")
    assert t.returncode == 0, t.stderr
    _channels_equal(tmp_path / "u", tmp_path / "t")
    plan = json.loads((tmp_path / "t" / "render.json").read_text())["tiled"]["plan"]
    assert plan["psf_halo_px"] == 16
    H = round(plan["halo_m"] / plan["gsd_m"])                            # posts (no far field here)
    inner = [tl for tl in plan["tiles"] if tl["px"][:2] == [32, 32]][0]
    lo, hi = max(0, 16 - H), min(128, 80 + H)
    assert inner["rendered_px"] == [16, 16, 64, 64] and inner["dem_window"] == [lo, hi, lo, hi]
    assert hi < 128                                                      # a window, not the whole area


def test_raster_tiles_refuse_a_pixel_that_is_not_a_post(tmp_path):
    """The image is the DEM's posts: [camera] gsd_m other than the spacing exits 2 before any work."""
    scene = make_scene(tmp_path / "s", n=32, extra='method = "raster"\n')
    text = scene.read_text().replace("gsd_m = 1.0", "gsd_m = 2.0")
    scene.write_text(text)
    r = _render(scene, "--out", tmp_path / "o", "--tiles", "2x2", "--local-workers", "1", timeout=300)
    assert r.returncode == 2 and "gsd_m" in r.stderr and not (tmp_path / "o").exists(), r.stderr


@pytest.mark.slow
def test_tiled_raster_region_of_interest_equals_those_posts_of_the_untiled_render(tmp_path):
    """[terrain] roi with the raster tiles: the image is the ROI's posts (32 x 32 of the 64 x 64 DEM,
    columns / rows 16..47), the horizons the whole DEM's: equal to those posts of the untiled raster
    render of the whole DEM bit for bit, and the COG's upper-left corner is the ROI's first post's."""
    import rasterio  # test-only oracle
    scene = make_scene(tmp_path / "s", n=64, extra='method = "raster"\n')
    r = _render(scene, "--out", tmp_path / "u")
    assert r.returncode == 0, r.stderr
    text = scene.read_text().replace("[terrain]\n", "[terrain]\nroi = [500016.0, 3999952.0, 500048.0, 3999984.0]\n", 1)
    (tmp_path / "s" / "roi.toml").write_text(text)
    t = _render(tmp_path / "s" / "roi.toml", "--out", tmp_path / "t", "--tiles", "2x2", "--local-workers", "1")
    assert t.returncode == 0, t.stderr
    a, _h, _m = read_exr(tmp_path / "u" / "radiance.exr")
    b, _h, _m = read_exr(tmp_path / "t" / "radiance.exr")
    assert sorted(a) == sorted(b)
    for n in b:
        assert b[n].shape == (32, 32)
        np.testing.assert_array_equal(b[n], a[n][16:48, 16:48], err_msg=n)
    with rasterio.open(tmp_path / "t" / "radiance.tif") as ds:
        assert (ds.transform.c, ds.transform.f) == (500016.0, 4000000.0 - 16.0) and ds.crs.to_epsg() == 32616
