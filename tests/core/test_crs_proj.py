"""Coordinate reference systems through PROJ (issue #29 item 1, issue #25 item 10).

Inputs are written by GDAL (rasterio) the way real products ship: a UTM (EPSG:32616) float32 COG
DEM (DEFLATE, floating-point predictor 3, internal tiles, overviews) and class maps in Albers
(EPSG:5070, 60 m, as the US national land-cover map ships), in EPSG:4326 (as ESA WorldCover
ships) and in the neighbouring UTM zone (EPSG:32617). The oracle for the codes on the DEM grid is
GDAL's own nearest-neighbour reprojection (rasterio.warp.reproject, Resampling.nearest); the
geographic-DEM positions are checked against the hand-written Krueger series (`tm_forward`, an
implementation independent of PROJ) on the datum's own ellipsoid.
"""
import math
from types import SimpleNamespace

import numpy as np
import pytest

import rasterio
from rasterio.transform import from_origin  # noqa: E402
from rasterio.warp import transform_bounds  # noqa: E402

from ssmc_addon.core.terrain import dem as D  # noqa: E402
from ssmc_addon.core.terrain import rasters
from ssmc_addon.core.terrain import georef as G  # noqa: E402
from ssmc_addon.errors import SSMCInputError  # noqa: E402
from tests.crs_inputs import (CODES, DEM_CELL, DEM_NX, DEM_NY, DEM_X_UL, DEM_Y_UL,  # noqa: E402
                              _blobs, gdal_nearest, on_boundary, write_classmap, write_cog_dem)

@pytest.mark.parametrize("crs,res,label", [
    ("EPSG:5070", 60.0, "Albers (NLCD) 60 m"),
    ("EPSG:4326", 1.0 / 1800.0, "lon/lat (WorldCover-like) 2 arc-seconds"),
    ("EPSG:32617", 45.0, "UTM 17N (the neighbouring zone) 45 m"),
])
def test_crs_classmap_on_another_crs_equals_gdal_nearest(tmp_path, crs, res, label):
    dem_p, cm_p = tmp_path / "dem.tif", tmp_path / "cm.tif"
    write_cog_dem(dem_p)
    write_classmap(cm_p, crs, res)
    dem = D.read_dem(dem_p)
    assert dem.crs == "EPSG:32616" and not dem.geographic
    cm = D.read_classmap(cm_p, dem, known_codes=set(CODES))
    assert cm.resampled and "through PROJ" in cm.info["resampled"]
    assert crs in cm.info["classmap_crs"] and "EPSG:32616" in cm.info["dem_crs"]
    assert cm.info["coverage_fraction"] == 1.0
    ref = gdal_nearest(cm_p, dem_p)
    assert (ref > 0).all(), "test set-up: the class map must cover the DEM"
    differ = cm.codes != ref
    agree = 1.0 - differ.mean()
    boundary = on_boundary(ref, differ)
    print(f"\n{label}: {cm.codes.size} DEM cells, {int(differ.sum())} differ from GDAL's nearest "
          f"({100 * agree:.3f} % agree), {int(boundary.sum())} of them on class boundaries")
    assert agree >= 0.995
    assert boundary.sum() == differ.sum()           # every difference on a class boundary


def test_crs_classmap_same_numbers_other_utm_zone_is_not_used_as_is(tmp_path):
    """#25 item 10: an EPSG:32617 class map with the DEM's own grid numbers is NOT the DEM's grid
    (600 km away): refused, the message naming both CRSs and the coverage (was: used as is)."""
    dem_p = tmp_path / "dem.tif"
    write_cog_dem(dem_p)
    cm_p = tmp_path / "cm17.tif"
    with rasterio.open(cm_p, "w", driver="GTiff", width=DEM_NX, height=DEM_NY, count=1,
                       dtype="uint8", crs="EPSG:32617",
                       transform=from_origin(DEM_X_UL, DEM_Y_UL, DEM_CELL, DEM_CELL)) as ds:
        ds.write(np.full((DEM_NY, DEM_NX), 3, np.uint8), 1)
    dem = D.read_dem(dem_p)
    with pytest.raises(SSMCInputError) as e:
        D.read_classmap(cm_p, dem, known_codes=None)
    msg = str(e.value)
    assert str(cm_p) in msg and e.value.field == "codes"
    assert "covers 0.00 %" in msg and "EPSG:32617" in msg and "EPSG:32616" in msg
    assert f"{DEM_NY * DEM_NX} lie outside its extent" in msg


def test_crs_poor_coverage_names_the_mismatch(tmp_path):
    """A class map that covers part of the DEM: the message gives the covered fraction and both
    grids with their CRSs (was: only a pixel count)."""
    dem_p, cm_p = tmp_path / "dem.tif", tmp_path / "cm.tif"
    write_cog_dem(dem_p)
    with rasterio.open(dem_p) as d:
        w, s, e, n = transform_bounds(d.crs, "EPSG:4326", *d.bounds)
    res = 1.0 / 1800.0
    nx, ny = int((e - w) / 2 / res), int((n - s) * 1.2 / res)   # the western half only
    with rasterio.open(cm_p, "w", driver="GTiff", width=nx, height=ny, count=1, dtype="uint8",
                       crs="EPSG:4326", transform=from_origin(w - 10 * res, n + 10 * res, res, res)) as ds:
        ds.write(np.full((ny, nx), 4, np.uint8), 1)
    dem = D.read_dem(dem_p)
    with pytest.raises(SSMCInputError) as e:
        D.read_classmap(cm_p, dem, known_codes=None)
    msg = str(e.value)
    cov = float(msg.split("covers ")[1].split(" %")[0])
    assert 30.0 < cov < 60.0, msg
    assert "EPSG:4326 (WGS 84)" in msg and "EPSG:32616 (WGS 84 / UTM zone 16N)" in msg


def test_crs_classmap_without_crs_beside_a_dem_with_one_warns(tmp_path):
    """Same grid, the class map states no CRS (no GeoKeyDirectory): used on the DEM's CRS with a
    stated warning; the reverse (DEM without CRS, class map with one) the same."""
    dem_p = tmp_path / "dem.tif"
    write_cog_dem(dem_p)
    codes = _blobs(DEM_NY, DEM_NX, 3)
    bare = tmp_path / "bare.tif"
    import tifffile
    tifffile.imwrite(bare, codes, extratags=[
        (33550, 12, 3, (DEM_CELL, DEM_CELL, 0.0), True),
        (33922, 12, 6, (0.0, 0.0, 0.0, DEM_X_UL, DEM_Y_UL, 0.0), True)])
    dem = D.read_dem(dem_p)
    cm = D.read_classmap(bare, dem, known_codes=set(CODES))
    np.testing.assert_array_equal(cm.codes, codes)
    assert "taken to be in the DEM's CRS" in cm.info["warning"]
    assert "no CRS" in cm.info["classmap_crs"]
    # the reverse: a DEM without CRS and a class map with EPSG:32616 on the same grid
    bare_dem = tmp_path / "bare_dem.tif"
    tifffile.imwrite(bare_dem, np.ones((DEM_NY, DEM_NX), np.float32), extratags=[
        (33550, 12, 3, (DEM_CELL, DEM_CELL, 0.0), True),
        (33922, 12, 6, (0.0, 0.0, 0.0, DEM_X_UL, DEM_Y_UL, 0.0), True)])
    cm_p = tmp_path / "cm.tif"
    with rasterio.open(cm_p, "w", driver="GTiff", width=DEM_NX, height=DEM_NY, count=1,
                       dtype="uint8", crs="EPSG:32616",
                       transform=from_origin(DEM_X_UL, DEM_Y_UL, DEM_CELL, DEM_CELL)) as ds:
        ds.write(codes, 1)
    cm2 = D.read_classmap(cm_p, D.read_dem(bare_dem), known_codes=None)
    np.testing.assert_array_equal(cm2.codes, codes)
    assert "taken to be in the DEM's CRS" in cm2.info["warning"]


def test_crs_classmap_same_crs_same_grid_is_used_as_is(tmp_path):
    dem_p, cm_p = tmp_path / "dem.tif", tmp_path / "cm.tif"
    write_cog_dem(dem_p)
    codes = _blobs(DEM_NY, DEM_NX, 4)
    with rasterio.open(cm_p, "w", driver="GTiff", width=DEM_NX, height=DEM_NY, count=1,
                       dtype="uint8", crs="EPSG:32616",
                       transform=from_origin(DEM_X_UL, DEM_Y_UL, DEM_CELL, DEM_CELL)) as ds:
        ds.write(codes, 1)
    cm = D.read_classmap(cm_p, D.read_dem(dem_p), known_codes=None)
    assert not cm.resampled and "warning" not in cm.info
    np.testing.assert_array_equal(cm.codes, codes)


# ------------------------------------------------------------------ CRSs PROJ cannot parse
def test_crs_unknown_epsg_geokey_is_refused_naming_the_geokey(tmp_path):
    p = tmp_path / "bad.tif"
    rasters.write_geotiff(p, np.ones((4, 5), np.float32), x_ul=0.0, y_ul=0.0, sx=1.0, sy=1.0, epsg=65000)
    with pytest.raises(SSMCInputError, match="PROJ cannot parse") as e:
        D.read_dem(p)
    assert e.value.file == str(p) and e.value.field.startswith("ProjectedCSTypeGeoKey")
    # the same as a class map beside a good DEM
    good = tmp_path / "good.tif"
    rasters.write_geotiff(good, np.ones((4, 5), np.float32), x_ul=0.0, y_ul=0.0, sx=1.0, sy=1.0,
                    epsg=32616)
    with pytest.raises(SSMCInputError, match="PROJ cannot parse") as e:
        D.read_classmap(p, D.read_dem(good), known_codes=None)
    assert e.value.file == str(p) and e.value.field.startswith("ProjectedCSTypeGeoKey")


def test_crs_user_crs_proj_cannot_parse_is_refused(tmp_path):
    p = tmp_path / "a.asc"
    rasters.write_asc(p, np.ones((3, 3)), xllcorner=0.0, yllcorner=0.0, cellsize=1.0)
    with pytest.raises(SSMCInputError, match="PROJ cannot parse") as e:
        D.read_dem(p, crs="EPSG:99999999")
    assert e.value.field == "crs"
    # what PROJ parses is accepted: a WKT, an EPSG code, LOCAL
    assert D.read_dem(p, crs="EPSG:32616").georef["crs_wkt"].startswith("PROJCRS")
    assert "crs_wkt" not in D.read_dem(p, crs="LOCAL").georef


def test_crs_cli_unparseable_crs_exit_2(tmp_path):
    """import-terrain --crs that PROJ cannot parse: exit 2, one line naming the file and --crs,
    nothing written."""
    import subprocess
    import sys
    from pathlib import Path
    root = Path(__file__).resolve().parents[2]
    p = tmp_path / "a.asc"
    rasters.write_asc(p, np.ones((3, 3)), xllcorner=0.0, yllcorner=0.0, cellsize=1.0)
    out = tmp_path / "o.blend"
    r = subprocess.run([sys.executable, "-m", "ssmc_addon", "import-terrain", str(p), "--out",
                        str(out), "--crs", "NOT_A_CRS"], capture_output=True, text=True,
                       cwd=root, timeout=300)
    assert r.returncode == 2, r.stderr
    lines = [ln for ln in r.stderr.splitlines() if "error" in ln.lower()]
    assert len(lines) == 1 and str(p) in lines[0] and "--crs" in lines[0], r.stderr
    assert not out.exists() and sorted(x.name for x in tmp_path.iterdir()) == ["a.asc"]


# ------------------------------------------------------------------ geographic DEMs through PROJ
def _tm_reference(lon, lat, lon0, lat0, a, f):
    x, y, _ = G.tm_forward(lon, lat, lon0, lat0, a=a, f=f)
    return x, y


@pytest.mark.parametrize("lat0,dlon", [(0.0, 2.0), (36.6, 2.0), (60.0, 2.0), (-45.0, 1.0)])
def test_crs_hand_written_tm_equals_proj(lat0, dlon):
    """The kept Krueger series equals PROJ's tmerc to < 1 mm within 2 deg of the central meridian
    (WGS84): why it may stay as the independent reference and for projection_error()."""
    forward, _local = G._proj_tm_forward("EPSG:4326", 10.0, lat0)
    lon, lat = np.meshgrid(np.linspace(10.0 - dlon, 10.0 + dlon, 41),
                           np.linspace(lat0 - 1.5, lat0 + 1.5, 31))
    x, y, k = forward(lon, lat)
    xr, yr, kr = G.tm_forward(lon, lat, 10.0, lat0)
    assert max(np.abs(x - xr).max(), np.abs(y - yr).max()) < 1e-3
    assert np.abs(k - kr).max() < 1e-9


def _write_geographic_dem(path, epsg, lon_w, lat_n, step, ny, nx):
    z = np.linspace(100.0, 400.0, ny * nx).reshape(ny, nx).astype(np.float32)
    with rasterio.open(path, "w", driver="GTiff", width=nx, height=ny, count=1, dtype="float32",
                       crs=f"EPSG:{epsg}", transform=from_origin(lon_w, lat_n, step, step)) as ds:
        ds.write(z, 1)


def test_crs_geographic_dem_positions_through_proj(tmp_path):
    """Mesh positions of geographic DEMs through PROJ against the hand-written projection
    ("today's"): a WGS84 (EPSG:4326) grid is the same to < 1 mm; a NAD27 (EPSG:4267) grid is now
    projected on its own ellipsoid (Clarke 1866) and equals the Krueger series on Clarke 1866 to
    < 1 mm, while today's WGS84-for-every-datum positions were off by the amount printed here
    (docs/terrain.md states it)."""
    step, ny, nx = 1.0 / 1200.0, 361, 481          # 3 arc-seconds, 0.3 x 0.4 deg
    lon_w, lat_n = -84.6, 36.8
    lon = lon_w + step * (np.arange(nx) + 0.5)
    lat = lat_n - step * (np.arange(ny) + 0.5)
    LON, LAT = np.meshgrid(lon, lat)
    lon0, lat0 = lon.mean(), lat.mean()
    res = {}
    for epsg in (4326, 4267):
        p = tmp_path / f"g{epsg}.tif"
        _write_geographic_dem(p, epsg, lon_w, lat_n, step, ny, nx)
        d = D.read_dem(p)
        assert d.geographic and d.crs == f"EPSG:{epsg}"
        assert d.origin == pytest.approx((lon0, lat0), abs=1e-12)
        X, Y = d.xy()
        ell = G.parse_crs(f"EPSG:{epsg}").ellipsoid
        a, f = ell.semi_major_metre, 1.0 / ell.inverse_flattening
        xr, yr = _tm_reference(LON, LAT, lon0, lat0, a, f)           # the datum's own ellipsoid
        xw, yw = _tm_reference(LON, LAT, lon0, lat0, G.WGS84_A, G.WGS84_F)   # today's
        own = max(np.abs(X - xr).max(), np.abs(Y - yr).max())
        today = float(np.hypot(X - xw, Y - yw).max())
        res[epsg] = (own, today)
        assert own < 1e-3 + d.georef.get("projection_float32_rounding_m", 0.0), epsg
        assert ("Clarke 1866" if epsg == 4267 else "WGS 84") in d.georef["projection"]
    print(f"\nmax |PROJ - hand-written WGS84 tmerc| over a 0.3 x 0.4 deg tile: EPSG:4326 "
          f"{res[4326][1] * 1e3:.3g} mm, EPSG:4267 {res[4267][1]:.3f} m")
    assert res[4326][1] < 1e-3 + 2e-3      # 2 mm: float32 storage of the interpolated grid
    # Clarke 1866 vs WGS84 to first order: a corner (dlon, dlat) from the centre lies at
    # (N cos(lat) dlon, M dlat) with the radii of curvature N, M of each ellipsoid
    def radii(a, f, phi):
        e2 = f * (2 - f)
        w = 1 - e2 * math.sin(phi) ** 2
        return a / math.sqrt(w), a * (1 - e2) / w ** 1.5
    phi = math.radians(lat0)
    n1, m1 = radii(6378206.4, 1 / 294.9786982, phi)          # Clarke 1866
    n2, m2 = radii(G.WGS84_A, G.WGS84_F, phi)
    dlam, dphi = math.radians(lon[-1] - lon0), math.radians(lat[0] - lat0)
    expect = math.hypot((n1 - n2) * math.cos(phi) * dlam, (m1 - m2) * dphi)
    assert res[4267][1] == pytest.approx(expect, rel=0.05)


def test_crs_npz_dem_stays_wgs84_and_jacksboro_unchanged():
    """The Jacksboro npz (EPSG:4326 assumed): PROJ's positions equal today's to < 1 mm."""
    import os
    import matplotlib
    p = os.path.join(matplotlib.get_data_path(), "sample_data", "jacksboro_fault_dem.npz")
    d = D.read_dem(p)
    X, Y = d.xy()
    sx, sy = d.georef["pixel_size_src"]
    x0, y0 = d.georef["first_centre_src"]
    ny, nx = d.shape
    LON, LAT = np.meshgrid(x0 + sx * np.arange(nx), y0 - sy * np.arange(ny))
    xr, yr, _ = G.tm_forward(LON, LAT, *d.origin)
    diff = float(np.hypot(X - xr, Y - yr).max())
    print(f"\nJacksboro (344 x 403, 3 arc-seconds): max |PROJ - hand-written| = {diff * 1e3:.3g} mm")
    assert diff < 1e-3


# ------------------------------------------------------------------ classify --truth
def test_crs_truth_map_on_another_crs_is_resampled(tmp_path):
    """classify --truth with an Albers truth map beside a UTM DEM: the truth codes at each pixel's
    position are GDAL's nearest reprojection of the truth map (at >= 99.5 % of positions)."""
    from ssmc_addon.cli import cmd_classify
    dem_p, cm_p = tmp_path / "dem.tif", tmp_path / "truth.tif"
    write_cog_dem(dem_p)
    write_classmap(cm_p, "EPSG:5070", 60.0, seed=7)
    dem = D.read_dem(dem_p)
    ref = gdal_nearest(cm_p, dem_p)
    X, Y = dem.xy()
    # a 'render' whose pixels sit on DEM cell centres (local metres, as position.X/Y hold them)
    pos = np.stack([X, Y], axis=-1)[::3, ::3].astype(np.float64)
    img = SimpleNamespace(position=pos, valid=np.ones(pos.shape[:2], bool), shape=pos.shape[:2],
                          truth=None, source=str(tmp_path / "r.exr"))
    truth = cmd_classify._truth(img, str(cm_p), dem)
    agree = (truth == ref[::3, ::3]).mean()
    assert agree >= 0.995, agree


# ------------------------------------------------------------------ tiled renders (by window)
def test_crs_tiled_window_refuses_a_classmap_on_another_crs_or_grid(tmp_path):
    """A tile reads the class map by window on the DEM's grid: one in another CRS with the same
    shape and numbers (was: used as is), or on other grid numbers, is refused naming both."""
    from ssmc_addon.core.scale import scaleout as S
    dem_p = tmp_path / "dem.tif"
    write_cog_dem(dem_p)
    win = (10, 40, 20, 70)
    dem = S.read_dem_window(dem_p, win)
    codes = _blobs(DEM_NY, DEM_NX, 5)

    def cm(name, crs, x_ul=DEM_X_UL):
        p = tmp_path / name
        with rasterio.open(p, "w", driver="GTiff", width=DEM_NX, height=DEM_NY, count=1,
                           dtype="uint8", crs=crs,
                           transform=from_origin(x_ul, DEM_Y_UL, DEM_CELL, DEM_CELL)) as ds:
            ds.write(codes, 1)
        return p
    ok = S.read_classmap_window(cm("same.tif", "EPSG:32616"), win, dem)
    np.testing.assert_array_equal(ok.codes, codes[10:40, 20:70])
    with pytest.raises(SSMCInputError, match="in the DEM's CRS.*EPSG:32617.*EPSG:32616") as e:
        S.read_classmap_window(cm("z17.tif", "EPSG:32617"), win, dem)
    assert e.value.field == "classmap"
    with pytest.raises(SSMCInputError, match="on the DEM's grid"):
        S.read_classmap_window(cm("shifted.tif", "EPSG:32616", DEM_X_UL + 90.0), win, dem)


# ------------------------------------------------------------------ image bands (continuous)
def test_crs_band_raster_on_another_crs_is_bilinear_through_proj(tmp_path):
    """A continuous band raster (radiance) in Albers at 60 m beside the UTM DEM: bilinear at the
    DEM's cell centres in the raster's CRS. A field linear in the raster's own coordinates is
    reproduced exactly by bilinear interpolation, so the expected values are that field at the
    DEM cell centres transformed by GDAL (rasterio.warp.transform), not by the code under test."""
    from rasterio.warp import transform as gdal_transform
    dem_p, b_p = tmp_path / "dem.tif", tmp_path / "band.tif"
    write_cog_dem(dem_p)
    dem_bounds = (DEM_X_UL, DEM_Y_UL - DEM_CELL * DEM_NY, DEM_X_UL + DEM_CELL * DEM_NX, DEM_Y_UL)
    w, s, e, n = transform_bounds("EPSG:32616", "EPSG:5070", *dem_bounds, densify_pts=51)
    w, s, e, n = w - 600, s - 600, e + 600, n + 600
    res = 60.0
    nx, ny = int(math.ceil((e - w) / res)), int(math.ceil((n - s) / res))
    uc = w + res * (np.arange(nx) + 0.5)
    vc = n - res * (np.arange(ny) + 0.5)
    U, V = np.meshgrid(uc, vc)

    def field(u, v):                 # W m^-2 sr^-1 um^-1, linear in Albers metres
        return 50.0 + 2e-3 * (u - w) + 1e-3 * (n - v)
    with rasterio.open(b_p, "w", driver="GTiff", width=nx, height=ny, count=1, dtype="float64",
                       crs="EPSG:5070", transform=from_origin(w, n, res, res)) as ds:
        ds.write(field(U, V), 1)
    dem = D.read_dem(dem_p)
    from ssmc_addon.core.terrain.rasters import read_geotiff
    arr, g = read_geotiff(b_p)
    out, info = D.resample_to_dem(arr, g, dem, file=b_p, field="bands[0].file")
    assert "bilinear" in info["resampled"] and "PROJ" in info["resampled"]
    assert info["coverage_fraction"] == 1.0 and "EPSG:5070" in info["raster_crs"]
    xs = DEM_X_UL + DEM_CELL * (np.arange(DEM_NX) + 0.5)
    ys = DEM_Y_UL - DEM_CELL * (np.arange(DEM_NY) + 0.5)
    X, Y = np.meshgrid(xs, ys)
    u, v = gdal_transform("EPSG:32616", "EPSG:5070", X.ravel().tolist(), Y.ravel().tolist())
    expect = field(np.array(u), np.array(v)).reshape(X.shape)
    assert np.abs(out - expect).max() < 1e-6          # W m^-2 sr^-1 um^-1 (values ~50-60)
    # the same grid and CRS: returned unchanged; a raster not covering the DEM: refused
    same, info2 = D.resample_to_dem(np.full(dem.shape, 7.0), {
        "x0": DEM_X_UL + 15, "y0": DEM_Y_UL - 15, "sx": 30.0, "sy": 30.0, "geographic": False,
        "crs": "EPSG:32616", "nodata": None, "extra": {"crs_wkt": dem.georef["crs_wkt"]}}, dem)
    assert "resampled" not in info2 and (same == 7.0).all()
    part = arr[: ny // 2]
    with pytest.raises(SSMCInputError, match=r"covers \d+\.\d+ % .*EPSG:5070.*EPSG:32616") as e:
        D.resample_to_dem(part, g, dem, file=b_p, field="bands[0].file")
    assert e.value.field == "bands[0].file" and e.value.file == str(b_p)
