"""Issue #28 item 1 audit, "DEMs and images in geographic or projected CRSs": a lon/lat (EPSG:4326)
DEM's slopes use each row's metric post spacing (core.terrain.georef.geographic_normals; before
this change the tile centre's nominal spacing: 1.5 % off in the east gradient half a degree from
the centre at 60 deg N), and the generic layout (core.classification.classify_read.read_generic)
accepts a geographic DEM (it refused one).

Expected values from a hand derivation on the WGS 84 ellipsoid, independent of PROJ: on
z = A (lon - lon0) + B (lat - lat0) (A, B in metres per degree) the gradient at latitude phi is
dz/dx_east = A / (N cos(phi) pi / 180), dz/dy_north = B / (M pi / 180), with the radii of
curvature N = a / sqrt(1 - e^2 sin^2 phi) (prime vertical) and M = a (1 - e^2) / (1 - e^2 sin^2
phi)^1.5 (meridian); the normal is (-dz/dx, -dz/dy, 1) normalised. Central differences of a
linear function are exact; the geodesic over one 0.01 deg step differs from the parallel's arc
by ~1e-9 relative; so the tolerance is 1e-6 relative."""
from __future__ import annotations

import json
import math

import numpy as np
import pytest

from ssmc_addon.core.classification import classify as C
from ssmc_addon.core.classification.classify_read import read_generic
from ssmc_addon.core.terrain.dem import read_dem
from ssmc_addon.core.terrain.rasters import write_geotiff

A_WGS84 = 6378137.0
F_WGS84 = 1.0 / 298.257223563
E2 = F_WGS84 * (2.0 - F_WGS84)
LON0, LAT_TOP, STEP, N = 10.0, 61.0, 0.01, 101          # a 1 x 1 deg tile of 0.01 deg posts, 60-61 deg N
A_M_PER_DEG, B_M_PER_DEG = 5000.0, 3000.0               # elevation gradient in metres per degree lon / lat


def _hand_normals(lat):
    s2 = np.sin(np.radians(lat)) ** 2
    n_rad = A_WGS84 / np.sqrt(1.0 - E2 * s2)
    m_rad = A_WGS84 * (1.0 - E2) / (1.0 - E2 * s2) ** 1.5
    gx = A_M_PER_DEG / (n_rad * np.cos(np.radians(lat)) * math.pi / 180.0)
    gy = B_M_PER_DEG / (m_rad * math.pi / 180.0)
    n = np.stack([-gx, -gy, np.ones_like(gx)], -1)
    return n / np.linalg.norm(n, axis=-1, keepdims=True)


def _geographic_dem(tmp_path):
    lon = LON0 + STEP * np.arange(N)
    lat = LAT_TOP - STEP * np.arange(N)
    z = A_M_PER_DEG * (lon[None, :] - LON0) + B_M_PER_DEG * (lat[:, None] - (LAT_TOP - 1.0))
    geo = dict(x_ul=LON0 - STEP / 2, y_ul=LAT_TOP + STEP / 2, sx=STEP, sy=STEP, epsg=4326, geographic=True)
    write_geotiff(tmp_path / "dem.tif", z.astype(np.float64), **geo)
    return tmp_path / "dem.tif", lat, geo


def test_imgaudit_geographic_dem_slopes_use_each_rows_metres(tmp_path):
    path, lat, _ = _geographic_dem(tmp_path)
    dem = read_dem(path)
    assert dem.geographic
    t = C.terrain_geometry(dem, math.radians(135.0), math.radians(40.0), 0.0, 0.0)
    want = np.broadcast_to(_hand_normals(lat)[:, None, :], t["normals"].shape)
    np.testing.assert_allclose(t["normals"], want, rtol=1e-6, atol=1e-9)
    # the slope itself (deg) at the tile's top and bottom rows differs: the geometry is per row
    slope = np.degrees(np.arccos(t["normals"][..., 2]))
    assert slope[0, 50] - slope[-1, 50] > 0.05


def test_imgaudit_generic_layout_takes_a_geographic_dem(tmp_path):
    """A generic layout on a lon/lat DEM: read (main refused it: 'needs a projected DEM'); the cos of
    the incidence per pixel equals the hand-derived normal against the stated sun."""
    path, lat, geo = _geographic_dem(tmp_path)
    L = np.full((N, N), 50.0, np.float32)
    write_geotiff(tmp_path / "L1.tif", L, **geo)
    doc = {"format": C.GENERIC_FORMAT, "unit": "W m^-2 sr^-1 um^-1", "dem": "dem.tif",
           "sun": {"azimuth_deg": 135.0, "elevation_deg": 40.0}, "view": {"zenith_deg": 0.0, "azimuth_deg": 0.0},
           "bands": [{"name": "red", "center_um": 0.65, "fwhm_um": 0.03, "file": "L1.tif", "direct_w_m2_um": 1500.0,
                      "sky_w_m2_um": 0.0, "transmittance": 0.9, "path_radiance_w_m2_sr_um": 0.0}]}
    (tmp_path / "image.json").write_text(json.dumps(doc))
    img = read_generic(tmp_path / "image.json")
    az, el = math.radians(135.0), math.radians(40.0)
    to_sun = np.array([math.sin(az) * math.cos(el), math.cos(az) * math.cos(el), math.sin(el)])
    n = _hand_normals(lat)
    cos_i = np.broadcast_to((n @ to_sun)[:, None], img.shape)
    np.testing.assert_allclose(np.cos(np.radians(img.incidence_deg.astype(np.float64))), cos_i, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(img.normal_z, np.broadcast_to(n[:, None, 2], img.shape), rtol=1e-6)
    assert img.valid.all()


@pytest.mark.parametrize("crop", [False, True])
def test_imgaudit_geographic_normals_follow_crop_and_decimation(tmp_path, crop):
    """A cropped (nodata border) or block-decimated geographic DEM: each row's latitude is its own
    (block) centre's."""
    from ssmc_addon.core.terrain.dem import crop_to_valid, decimate
    from ssmc_addon.core.terrain.georef import geographic_normals
    path, lat, _ = _geographic_dem(tmp_path)
    dem = read_dem(path)
    if crop:
        z = dem.elevation_m.copy()
        z[:7] = np.nan
        import dataclasses
        d2, _, (r0, _r1, _c0, _c1) = crop_to_valid(dataclasses.replace(dem, elevation_m=z))
        assert r0 == 7
        want = _hand_normals(lat[7:])
    else:
        d2, _, (ky, kx) = decimate(dem, dem.pixel_size_m[1] * 3.2)
        assert ky == 3
        my = N // ky
        want = _hand_normals(np.array([lat[ky * r:ky * r + ky].mean() for r in range(my)]))
        # block means of a linear function are linear: the hand gradient with the block's step holds
    got = geographic_normals(d2)
    np.testing.assert_allclose(got[:, 1:-1], np.broadcast_to(want[:, None, :], got[:, 1:-1].shape), rtol=1e-6,
                               atol=1e-9)
