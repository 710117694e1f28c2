"""Issue #28 item 1 (the terrain's correlation on real imagery): the DEM co-registered to the image
(core.sensing.imagery.estimate_dem_shift, shift_dem). A synthetic reflectance stack is made from an
analytic terrain evaluated at positions offset by a known fraction of a pixel, the DEM from the
same terrain at the nominal positions; the estimated shift is the offset put in. shift_dem's
convention on a plane (a cubic B-spline reproduces it exactly)."""
from __future__ import annotations

import math

import numpy as np
import pytest

from ssmc_addon.core.sensing import imagery as I
from ssmc_addon.core.terrain.dem import read_dem
from ssmc_addon.core.terrain.rasters import write_geotiff

pytestmark = pytest.mark.core
PX = 30.0
X_UL, Y_UL = 600000.0, 9550000.0
NY, NX = 150, 160
SUN = (120.0, 50.0)                      # azimuth (deg clockwise from north), elevation (deg)


def _terrain(x, y):
    """Elevation (m) of a smooth hilly terrain at easting x, northing y (m): slopes up to ~25 deg."""
    return (100.0 + 30.0 * np.sin(2 * np.pi * x / 640.0) * np.cos(2 * np.pi * y / 910.0)
            + 22.0 * np.sin(2 * np.pi * (x + 0.6 * y) / 470.0 + 0.7) + 12.0 * np.cos(2 * np.pi * (y - 0.3 * x) / 330.0))


def _cos_i(z):
    """cos i of the sun on the grid z (rows south, columns east), central differences (numpy)."""
    dz_drow, dz_dcol = np.gradient(z, PX)
    n = np.stack([-dz_dcol, dz_drow, np.ones_like(z)], -1)          # east, north, up
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    az, el = np.radians(SUN[0]), np.radians(SUN[1])
    s = np.array([math.sin(az) * math.cos(el), math.cos(az) * math.cos(el), math.sin(el)])
    return n @ s


def _scene(tmp_path, shift_px, seed=3):
    """(DEM path, stack path): the DEM at the nominal cell centres; the stack's Lambertian surface
    (reflectance factor R = rho cos i / cos z_s, 1 % noise) lit over the terrain at the centres
    displaced so that the truth's elevation at (r, c) is the DEM's at (r - dr, c - dc)."""
    import rasterio
    from affine import Affine
    dr, dc = shift_px
    r, c = np.mgrid[0:NY, 0:NX].astype(float)
    x = X_UL + PX / 2 + c * PX
    y = Y_UL - PX / 2 - r * PX
    dem = tmp_path / "dem.tif"
    write_geotiff(dem, _terrain(x, y).astype(np.float32), x_ul=X_UL, y_ul=Y_UL, sx=PX, sy=PX, epsg=32622)
    truth = _terrain(x - dc * PX, y + dr * PX)
    ci = np.clip(_cos_i(truth), 0.0, None)
    cz = math.cos(math.radians(90.0 - SUN[1]))
    rng = np.random.default_rng(seed)
    rho = {"B02": 0.03, "B04": 0.03, "B08": 0.35}                   # NDVI 0.84: a dense canopy
    stack = tmp_path / "stack.tif"
    with rasterio.open(stack, "w", driver="GTiff", width=NX, height=NY, count=3, dtype="float32", crs="EPSG:32622",
                       transform=Affine(PX, 0.0, X_UL, 0.0, -PX, Y_UL)) as ds:
        for k, (n, a) in enumerate(rho.items(), start=1):
            ds.write((a * ci / cz * (1 + 0.01 * rng.standard_normal(ci.shape))).astype(np.float32), k)
            ds.set_band_description(k, n)
    return dem, stack


def _read(dem, stack, **kw):
    return I.read_reflectance_stack(stack, dem, sensor="SENTINEL_2A_MSI", sun=SUN, date="2020-06-21", **kw)


@pytest.mark.parametrize("shift", [(0.4, -0.7), (-0.35, 0.55)])
def test_imagery_coreg_recovers_a_known_dem_offset(tmp_path, shift):
    dem, stack = _scene(tmp_path, shift)
    img = _read(dem, stack, coregister=True)
    rec = img.meta["coregistration"]
    assert rec["applied"] is True
    np.testing.assert_allclose(rec["shift_px"], shift, atol=0.05)
    assert rec["dem_sampled_offset_m"]["east"] == pytest.approx(-rec["shift_px"][1] * PX)
    assert rec["dem_sampled_offset_m"]["north"] == pytest.approx(rec["shift_px"][0] * PX)
    assert all(a > b for a, b in zip(rec["corr_after"], rec["corr_before"]))
    # the geometry is the shifted DEM's: cos i now matches the truth's (the uncorrected one does not)
    plain = _read(dem, stack)
    assert "coregistration" not in plain.meta
    r, c = np.mgrid[0:NY, 0:NX].astype(float)
    truth = _terrain(X_UL + PX / 2 + (c - shift[1]) * PX, Y_UL - PX / 2 - (r - shift[0]) * PX)
    inner = (slice(6, -6), slice(6, -6))
    want = _cos_i(truth)[inner]
    err_co = np.abs(np.cos(np.radians(img.incidence_deg[inner])) - want)
    err_plain = np.abs(np.cos(np.radians(plain.incidence_deg[inner])) - want)
    assert np.median(err_co) < 0.2 * np.median(err_plain)
    # cells whose DEM source lies outside the grid have no elevation: not valid
    assert not img.valid[:, -1].any() if shift[1] < 0 else not img.valid[:, 0].any()


def test_imagery_coreg_registered_dem_is_left_alone(tmp_path):
    dem, stack = _scene(tmp_path, (0.0, 0.0))
    img = _read(dem, stack, coregister=True)
    rec = img.meta["coregistration"]
    assert rec["applied"] is False and "below" in rec["why_not"]
    assert max(abs(v) for v in rec["shift_px"]) < I.COREG_MIN_SHIFT_PX
    plain = _read(dem, stack)
    np.testing.assert_array_equal(img.incidence_deg, plain.incidence_deg)


def test_imagery_coreg_too_few_vegetated_pixels_is_said(tmp_path):
    import rasterio
    dem, stack = _scene(tmp_path, (0.4, -0.7))
    with rasterio.open(stack, "r+") as ds:                          # NDVI 0: bare soil everywhere
        ds.write(ds.read(3) * 0 + ds.read(2), 3)
    img = _read(dem, stack, coregister=True)
    rec = img.meta["coregistration"]
    assert rec["applied"] is False and rec["pixels"] == 0 and "NDVI" in rec["why_not"]


def test_imagery_shift_dem_convention():
    dem_path = None
    from ssmc_addon.core.terrain.dem import DEM
    r, c = np.mgrid[0:40, 0:50].astype(float)
    # a plane: the cubic B-spline reproduces it up to its prefilter's edge effect, which decays by
    # |sqrt(3) - 2| = 0.268 per cell: 12 cells in, below 1e-7 of the edge's (~0.02 m here)
    z = 5.0 + 2.0 * r - 3.0 * c
    dem = DEM(elevation_m=z, x_m=c[:1] * PX, y_m=-r[:, :1] * PX, crs="LOCAL", origin=(0.0, 0.0),
              pixel_size_m=(PX, PX), georef={}, source=dem_path)
    out = I.shift_dem(dem, (0.25, -1.5))
    want = 5.0 + 2.0 * (r - 0.25) - 3.0 * (c + 1.5)
    inner = (slice(12, -12), slice(12, -12))
    np.testing.assert_allclose(out.elevation_m[inner], want[inner], atol=1e-6)
    assert np.isnan(out.elevation_m[:, -2:]).all() and np.isnan(out.elevation_m[0]).all()
    assert np.isfinite(out.elevation_m[1:, :-2]).all()
    assert out.georef["coregistration_shift_px"] == [0.25, -1.5]
    assert dem.elevation_m is z and np.isfinite(z).all()             # the input is not changed
