"""Issue #30 item 3: areas from tiled DEM sources. A folder or list of GeoTIFF tiles is one virtual
mosaic read by window (core.terrain.demtiles; each window equals the same window of the DEM written as one
file), and [terrain] roi, a region of interest in the DEM's CRS, makes the image the DEM samples
inside it (core.scale.scaleout.roi_box / plan_tiles). Bad tile sets and ROIs exit 2 naming the entry."""
from __future__ import annotations

import os

import numpy as np
import pytest

from ssmc_addon.core.scale import scaleout as S
from ssmc_addon.core.terrain.rasters import write_geotiff
from ssmc_addon.core.render.scene import load_scene
from ssmc_addon.errors import SSMCInputError
from tests.scaleout_scene import make_scene, split_dem


@pytest.fixture
def dems(tmp_path):
    scene = make_scene(tmp_path, n=80)
    split_dem(tmp_path / "dem.tif", tmp_path / "tiles", grid=(3, 2), buffer=2)
    split_dem(tmp_path / "dem.tif", tmp_path / "holes", grid=(2, 2), buffer=0, skip={(1, 0)})
    return scene, tmp_path


@pytest.mark.parametrize("window", [(0, 80, 0, 80), (10, 50, 20, 61), (39, 41, 25, 28), (0, 2, 0, 2)])
def test_mosaic_window_equals_the_single_file(dems, window):
    _scene, d = dems
    one = S.read_dem_window(d / "dem.tif", window)
    for src in (d / "tiles", sorted(str(p) for p in (d / "tiles").iterdir())):
        m = S.read_dem_window(src, window)
        np.testing.assert_array_equal(m.elevation_m, one.elevation_m)
        np.testing.assert_array_equal(m.x_m, one.x_m)
        np.testing.assert_array_equal(m.y_m, one.y_m)
        assert m.origin == one.origin


def test_mosaic_scan_and_holes(dems):
    _scene, d = dems
    a, b = S.scan_dem(d / "dem.tif"), S.scan_dem(d / "tiles")
    assert a.shape == b.shape == (80, 80) and a.z_range == b.z_range and a.valid_box == b.valid_box
    np.testing.assert_array_equal(a.x_m, b.x_m)
    # the north-east tile is missing: its samples are holes, the rest equals the single file
    one = S.read_dem_window(d / "dem.tif", (0, 80, 0, 80)).elevation_m
    h = S.read_dem_window(d / "holes", (0, 80, 0, 80)).elevation_m
    assert np.isnan(h[:40, 40:]).all()
    np.testing.assert_array_equal(h[40:], one[40:])
    np.testing.assert_array_equal(h[:40, :40], one[:40, :40])


def test_scene_takes_a_folder_or_a_list_and_fingerprints_it(dems):
    scene, d = dems
    text = scene.read_text()
    (d / "f.toml").write_text(text.replace('dem = "dem.tif"', 'dem = "tiles"'))
    (d / "l.toml").write_text(text.replace('dem = "dem.tif"', 'dem = ["tiles/dem_0_0.tif", "tiles/dem_1_0.tif"]'))
    f, lst = load_scene(d / "f.toml"), load_scene(d / "l.toml")
    assert f["terrain"]["dem"] == str((d / "tiles").resolve())
    assert lst["terrain"]["dem"] == [str((d / "tiles" / n).resolve()) for n in ("dem_0_0.tif", "dem_1_0.tif")]
    h0 = f.hash
    assert load_scene(d / "f.toml").hash == h0
    p = d / "tiles" / "dem_2_1.tif"
    st = p.stat()
    os.utime(p, ns=(st.st_atime_ns, st.st_mtime_ns + 10**9))       # a tile changed: a new hash
    assert load_scene(d / "f.toml").hash != h0


def _bad(d, name, **kw):
    z = np.full((20, 20), 5.0, np.float32)
    geo = dict(x_ul=500000.0, y_ul=4000000.0, sx=1.0, sy=1.0, epsg=32616)
    geo.update(kw)
    write_geotiff(d / name, z, **geo)


@pytest.mark.parametrize("case, message", [
    ("crs", "share one CRS"), ("spacing", "share one spacing"), ("offgrid", "lie on one grid"),
    ("empty", "holds no GeoTIFF tile"), ("lonlat", "projected tiles")])
def test_bad_tile_sets_name_the_tile_and_the_entry(tmp_path, case, message):
    d = tmp_path / "set"
    d.mkdir()
    if case != "empty":
        _bad(d, "a.tif")
    if case == "crs":
        _bad(d, "b.tif", x_ul=500020.0, epsg=32617)
    elif case == "spacing":
        _bad(d, "b.tif", x_ul=500020.0, sx=2.0, sy=2.0)
    elif case == "offgrid":
        _bad(d, "b.tif", x_ul=500020.5)
    elif case == "lonlat":
        (d / "a.tif").unlink()
        _bad(d, "a.tif", x_ul=-86.0, y_ul=36.0, sx=1e-5, sy=1e-5, epsg=4326, geographic=True)
    with pytest.raises(SSMCInputError) as e:
        S.scan_dem(d)
    assert message in e.value.message and e.value.field == "dem" and e.value.entry == "[terrain]"
    if case not in ("empty",):
        assert e.value.file is not None and str(e.value.file).endswith((".tif",))


def test_scene_list_entry_missing_names_its_index(dems):
    scene, d = dems
    (d / "l.toml").write_text(scene.read_text().replace('dem = "dem.tif"', 'dem = ["tiles/dem_0_0.tif", "nope.tif"]'))
    with pytest.raises(SSMCInputError) as e:
        load_scene(d / "l.toml")
    assert e.value.field == "dem[1]" and "not found" in e.value.message


def test_roi_makes_the_image_the_samples_inside_it(dems):
    """DEM samples of 1 m: centres at x = 500000.5 + c, y = 3999999.5 - r. ROI x 500010..500058,
    y 3999930..3999970 holds columns 10..57 (48) and rows 30..69 (40): a 48 x 40 px image whose
    camera box is those samples' centres, the same on the mosaic."""
    scene, d = dems
    roi = "roi = [500010.0, 3999930.0, 500058.0, 3999970.0]\n"
    for dem in ('"dem.tif"', '"tiles"'):
        text = scene.read_text().replace('dem = "dem.tif"', f"dem = {dem}\n{roi}")
        (d / "r.toml").write_text(text)
        plan = S.plan_tiles(load_scene(d / "r.toml"), (1, 1))
        assert plan.image_px == (48, 40) and plan.tile_px == (48, 40)
        x0 = plan.dem.origin_src[0]
        assert plan.bounds[0][0] + x0 == pytest.approx(500010.5) and plan.bounds[1][0] + x0 == pytest.approx(500057.5)
        y0 = plan.dem.origin_src[1]
        assert plan.bounds[0][1] + y0 == pytest.approx(3999930.5) and plan.bounds[1][1] + y0 == pytest.approx(3999969.5)


@pytest.mark.parametrize("roi, message", [
    ("[499990.0, 3999930.0, 500058.0, 3999970.0]", "extends beyond the DEM"),
    ("[500010.2, 3999930.2, 500010.4, 3999970.0]", "at least 2 x 2"),
    ("[500058.0, 3999930.0, 500010.0, 3999970.0]", "xmin < xmax"),
    ("[1.0, 2.0, 3.0]", "four finite numbers")])
def test_bad_roi_names_terrain_roi(dems, roi, message):
    scene, d = dems
    (d / "r.toml").write_text(scene.read_text().replace('dem = "dem.tif"', f'dem = "dem.tif"\nroi = {roi}'))
    with pytest.raises(SSMCInputError) as e:
        S.plan_tiles(load_scene(d / "r.toml"), (1, 1))
    assert message in e.value.message and e.value.field == "roi"
