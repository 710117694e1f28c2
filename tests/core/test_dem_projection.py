"""Geographic -> local metres: the transverse Mercator of core.terrain.dem against an independent geodesic
(Vincenty 1975 inverse on WGS84, written here from the paper, not shared with the code under test),
and the Jacksboro DEM's corners."""
import math
import os

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from ssmc_addon.core.terrain import dem as D
from ssmc_addon.core.terrain import georef

A, F = georef.WGS84_A, georef.WGS84_F


def vincenty_inverse(lon1, lat1, lon2, lat2):
    """Geodesic distance (m) and forward azimuth (rad, clockwise from north) on WGS84."""
    b = A * (1 - F)
    L = math.radians(lon2 - lon1)
    U1 = math.atan((1 - F) * math.tan(math.radians(lat1)))
    U2 = math.atan((1 - F) * math.tan(math.radians(lat2)))
    sU1, cU1, sU2, cU2 = math.sin(U1), math.cos(U1), math.sin(U2), math.cos(U2)
    lam = L
    for _ in range(200):
        sl, cl = math.sin(lam), math.cos(lam)
        ss = math.hypot(cU2 * sl, cU1 * sU2 - sU1 * cU2 * cl)
        if ss == 0:
            return 0.0, 0.0
        cs = sU1 * sU2 + cU1 * cU2 * cl
        sig = math.atan2(ss, cs)
        sa = cU1 * cU2 * sl / ss
        c2a = 1 - sa * sa
        c2sm = cs - 2 * sU1 * sU2 / c2a if c2a else 0.0
        C = F / 16 * c2a * (4 + F * (4 - 3 * c2a))
        lam_new = L + (1 - C) * F * sa * (sig + C * ss * (c2sm + C * cs * (-1 + 2 * c2sm ** 2)))
        if abs(lam_new - lam) < 1e-14:
            lam = lam_new
            break
        lam = lam_new
    u2 = c2a * (A * A - b * b) / (b * b)
    AA = 1 + u2 / 16384 * (4096 + u2 * (-768 + u2 * (320 - 175 * u2)))
    BB = u2 / 1024 * (256 + u2 * (-128 + u2 * (74 - 47 * u2)))
    ds = BB * ss * (c2sm + BB / 4 * (cs * (-1 + 2 * c2sm ** 2)
                                     - BB / 6 * c2sm * (-3 + 4 * ss ** 2) * (-3 + 4 * c2sm ** 2)))
    s = b * AA * (sig - ds)
    az = math.atan2(cU2 * math.sin(lam), cU1 * sU2 - sU1 * cU2 * math.cos(lam))
    return s, az


def jacksboro_path():
    import matplotlib
    return os.path.join(matplotlib.get_data_path(), "sample_data", "jacksboro_fault_dem.npz")


def test_tm_origin_and_axes():
    x, y, k = georef.tm_forward(np.array([10.0]), np.array([45.0]), 10.0, 45.0)
    assert abs(x[0]) < 1e-9 and abs(y[0]) < 1e-9 and abs(k[0] - 1) < 1e-12
    x, y, _ = georef.tm_forward(np.array([10.01, 10.0]), np.array([45.0, 45.01]), 10.0, 45.0)
    assert x[0] > 0 and abs(y[0]) < 2.0       # east is +x (y: tiny curvature of the parallel)
    assert y[1] > 0 and abs(x[1]) < 1e-9     # north is +y


def test_tm_central_meridian_is_the_meridian_arc():
    # along the central meridian y is the meridian arc length; 1 degree at 45 N = 111132.95 m
    # (geodesic between (0, 44.5) and (0, 45.5), Vincenty)
    s, _ = vincenty_inverse(0.0, 44.5, 0.0, 45.5)
    _, y, _ = georef.tm_forward(np.array([0.0, 0.0]), np.array([44.5, 45.5]), 0.0, 45.0)
    assert abs((y[1] - y[0]) - s) < 1e-3


def test_jacksboro_corners_land_at_the_right_metres():
    d = D.read_dem(jacksboro_path())
    ny, nx = d.shape
    assert (ny, nx) == (344, 403)
    raw = np.load(jacksboro_path())
    lon0, lat0 = d.origin
    # the tile centre is the centre of the extent given by the file's edge keys
    assert abs(lon0 - (raw["xmin"] + raw["xmax"]) / 2) < 1e-12
    assert abs(lat0 - (raw["ymin"] + raw["ymax"]) / 2) < 1e-12
    dx, dy = float(raw["dx"]), float(raw["dy"])
    X, Y = d.xy()
    kerr = d.georef["projection_max_scale_error"]
    assert 0 < kerr < 5e-6
    corners = {"NW": (0, 0), "NE": (0, nx - 1), "SW": (ny - 1, 0), "SE": (ny - 1, nx - 1)}
    for name, (r, c) in corners.items():
        lon = float(raw["xmin"]) + (c + 0.5) * dx
        lat = float(raw["ymin"]) - (r + 0.5) * dy       # rows run north -> south from the ymin key
        s, az = vincenty_inverse(lon0, lat0, lon, lat)
        x, y = X[r, c], Y[r, c]
        # grid distance = geodesic distance x (mean point scale along the line) in [1, 1 + kerr]
        assert s * (1 - 1e-9) - 1e-3 <= math.hypot(x, y) <= s * (1 + kerr) + 1e-3, name
        # grid bearing from the origin (on the central meridian: convergence 0) = geodesic
        # azimuth up to the arc-to-chord correction ~ d^2 / (6 R^2) ~ 1e-6 rad
        assert abs(math.atan2(x, y) - az) < 1e-5, name
    # the northern row is north (+y), the western column west (-x)
    assert Y[0, 0] > 15000 and Y[-1, 0] < -15000 and X[0, 0] < -14000 and X[0, -1] > 14000
    # nominal pixel sizes: 3 arc-seconds
    assert abs(d.pixel_size_m[1] - 92.5) < 0.5 and abs(d.pixel_size_m[0] - 74.5) < 0.5


def test_projection_error_is_measured_and_small():
    lon = np.linspace(-1, 1, 21)
    lat = np.linspace(44, 46, 21)
    LON, LAT = np.meshgrid(lon, lat)
    kerr, conv = georef.projection_error(LON, LAT, 0.0, 45.0)
    # k - 1 ~ x^2/(2R^2): x = 79 km at 1 deg of longitude, 45 N -> 7.7e-5
    assert 6e-5 < kerr < 9e-5
    assert abs(conv - math.degrees(math.atan(math.tan(math.radians(1)) * math.sin(math.radians(46))))) < 1e-9


@settings(max_examples=60, deadline=None)
@given(lat0=st.floats(-80, 80), dlon=st.floats(-2, 2), dlat=st.floats(-2, 2))
def test_tm_finite_and_consistent_with_geodesic(lat0, dlon, dlat):
    lat = max(-84.0, min(84.0, lat0 + dlat))
    x, y, k = georef.tm_forward(np.array([dlon]), np.array([lat]), 0.0, lat0)
    assert np.isfinite(x).all() and np.isfinite(y).all() and np.isfinite(k).all()
    assert k[0] >= 1 - 1e-12
    s, _ = vincenty_inverse(0.0, lat0, dlon, lat)
    # grid distance / geodesic distance within [1, k_max]
    assert math.hypot(x[0], y[0]) <= s * k[0] * (1 + 1e-9) + 1e-3
    assert math.hypot(x[0], y[0]) >= s * (1 - 1e-6) - 1e-3


@pytest.mark.parametrize("lat0,step", [(36.6, 1 / 3600), (60.0, 1 / 1200), (-10.0, 1 / 1200)])
def test_tm_grid_interpolation_error_is_measured_and_bounded(lat0, step):
    """Large grids are projected exactly on every s-th node and interpolated: the reported error
    (at the interpolation-cell centres) is the true maximum error and below the tolerance."""
    n = 300
    lon = 10.0 + step * np.arange(n + 7)
    lat = lat0 - step * np.arange(n)
    x, y, info = georef.tm_grid(lon, lat, lon.mean(), lat.mean(), exact_below=1000)
    assert info["projection_method"].startswith("exact on every")
    LON, LAT = np.meshgrid(lon, lat)
    xe, ye, _ = georef.tm_forward(LON, LAT, lon.mean(), lat.mean())
    assert x.dtype == np.float32
    err = max(np.abs(x - xe).max(), np.abs(y - ye).max())
    rounding = info["projection_float32_rounding_m"]
    assert err <= georef.PROJECTION_INTERP_TOL_M + rounding
    assert err <= info["projection_interpolation_max_error_m"] * 1.05 + rounding + 1e-9
    xs, ys, info_s = georef.tm_grid(lon, lat, lon.mean(), lat.mean())      # small: exact
    assert info_s["projection_interpolation_max_error_m"] == 0.0
    np.testing.assert_array_equal(xs, xe)
