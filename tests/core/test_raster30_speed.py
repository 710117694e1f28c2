"""The raster method's faster kernels (issue #30 item 1, throughput) keep its results:

- the horizon march by row strips (core.terrain.skyview.STRIP_ELEMENTS) equals the march of the whole grid
  per step bit for bit (float64: the Cycles deferred path's sky view and the raster's shadows);
- the sector term of V_d from the horizon's tangent (skyview._sector_loss_tan, no arctan of the
  horizon) equals the angle form (_sector_loss_up) to rounding, and is 0 on an open horizon;
- the raster's float32 sky (z - z_ref marched in float32, V_d in float32) is within the stated
  bound core.render.raster.sky_float32_bound of the float64 horizons + view factor on a 1.6 km mountain
  and on 300 m hills, and that bound is small (< 1e-3);
- the mesh's vertex normals (core.render.raster.mesh_normals, closed forms on the regular grid) equal the
  definition computed quad by quad with numpy's cross product (corner-angle weighted Newell normals).
"""
import math

import numpy as np
import pytest

from ssmc_addon.core.render import raster
from ssmc_addon.core.terrain import skyview
from ssmc_addon.core.physics.geometry import sun_vector, view_vector
from ssmc_addon.core.files.paths import ROOT_DIR


def _fractal(n, relief, seed=30, beta=3.6):
    import importlib.util
    spec = importlib.util.spec_from_file_location("make_synthetic_scene", ROOT_DIR / "tools" / "make_synthetic_scene.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod.fractal_dem(n, relief, seed, beta)


@pytest.mark.parametrize("phi", [0.0, 0.3, math.pi / 4, 1.1, math.pi / 2, 2.5, 4.0])
@pytest.mark.parametrize("growth", [0.0, 0.1])
def test_march_by_strips_equals_the_whole_grid(monkeypatch, phi, growth):
    """Strips of 3 rows (and a spacing that is not square, NaN holes) against one strip of the whole
    grid (the arithmetic of the march before strips): equal bit for bit."""
    z = _fractal(96, 200.0)
    z[40:44, 10:30] = np.nan
    monkeypatch.setattr(skyview, "STRIP_ELEMENTS", 10 ** 12)
    whole = skyview._march_tan(z, 1.0, 0.7, phi, 60.0, growth)
    monkeypatch.setattr(skyview, "STRIP_ELEMENTS", 3 * z.shape[1])
    strips = skyview._march_tan(z, 1.0, 0.7, phi, 60.0, growth)
    np.testing.assert_array_equal(strips, whole)
    assert np.count_nonzero(whole) > 0.3 * whole.size       # the horizons are not trivially open


def test_sector_loss_from_the_tangent_equals_the_angle_form():
    rng = np.random.default_rng(3)
    n = 50000
    nrm = rng.normal(size=(n, 3))
    nrm[:, 2] = np.abs(nrm[:, 2]) + 0.02
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
    tan_h = np.where(rng.random(n) < 0.2, 0.0, rng.exponential(0.7, n))
    cols = [np.ascontiguousarray(c) for c in nrm.T]
    for phi in skyview.azimuths(24)[::5]:
        want = skyview._sector_loss_up(np.arctan(tan_h), phi, *cols)
        got = skyview._sector_loss_tan(tan_h, phi, *cols)
        np.testing.assert_allclose(got, want, rtol=0, atol=1e-14)
        assert np.count_nonzero(want) > n // 4
        # an open horizon hides nothing
        np.testing.assert_array_equal(skyview._sector_loss_tan(np.zeros(n), phi, *cols)[cols[2] > 0], 0.0)


@pytest.mark.parametrize("relief, dx", [(1600.0, 10.0), (300.0, 1.0)])
def test_float32_sky_within_the_stated_bound(relief, dx):
    """The raster's V_d (float32 sky) against float64 horizons (skyview.horizon_tan, the same near
    field and far fields) and the angle-form view factor: within sky_float32_bound(relief, spacing)
    everywhere; the bound is < 1e-3 (an elevation of 3000 m above the datum, where float32 would
    resolve only 2.4e-4 m without z_ref)."""
    n = 192
    z = _fractal(n, relief) + 3000.0
    spacing = (dx, dx)
    s, v = sun_vector(150.0, 30.0), view_vector(0.0, 0.0)
    area = raster.area_horizons(z, spacing, to_sun=s, to_view=v, near_posts=48, factor=4)
    assert "sky" in area.far
    # the bound's premise: z_ref in the middle of the area's range (|z - z_ref| <= relief / 2)
    assert np.nanmax(np.abs(z - area.z_ref_m)) <= 0.5 * area.relief_m + 1e-3
    geo = raster.raster_geometry(z, spacing, s, v, sky=True, sky_distance_m=area.sky_m,
                                 shadow_distance_m=area.shadow_m, far=area.far, z_ref=area.z_ref_m)
    phis = skyview.azimuths(skyview.SKY_AZIMUTHS)
    h = np.arctan(skyview.horizon_tan(z, spacing, phis, max_distance_m=area.sky_m, growth=skyview.SKY_GROWTH,
                                      far=area.far["sky"]))
    want = skyview.view_factor(h, phis, skyview.facet_normals(z, spacing))
    bound = raster.sky_float32_bound(area.relief_m, spacing)
    err = np.abs(geo["svf"] - want)
    print(f"\nrelief {area.relief_m:.0f} m, {dx:g} m posts: max |dV_d| float32 {err.max():.2e}, bound {bound:.2e}")
    assert bound < 1e-3
    assert err.max() <= bound
    assert err.max() > 0                      # the float32 path is taken (not the float64 one)


def _newell_reference(z, dx, dy):
    """Vertex normals by the definition, quad by quad: each quad's Newell normal (the cross product
    of its diagonals, normalised) added to its four corners, weighted by the corner's angle
    between the quad's two edges there."""
    ny, nx = z.shape
    P = lambda i, j: np.array([j * dx, -i * dy, z[i, j]])  # noqa: E731
    acc = np.zeros((ny, nx, 3))
    for i in range(ny - 1):
        for j in range(nx - 1):
            a, b, c, d = P(i, j), P(i, j + 1), P(i + 1, j + 1), P(i + 1, j)
            fn = np.cross(c - a, b - d)
            if not np.all(np.isfinite(fn)):
                continue
            fn /= np.linalg.norm(fn)
            for (ii, jj), at, p, q in (((i, j), a, b, d), ((i, j + 1), b, c, a), ((i + 1, j + 1), c, d, b),
                                       ((i + 1, j), d, a, c)):
                u, w = p - at, q - at
                ang = math.acos(np.dot(u, w) / (np.linalg.norm(u) * np.linalg.norm(w)))
                acc[ii, jj] += ang * fn
    with np.errstate(invalid="ignore"):                     # the NaN post has no facet: 0 / 0
        out = acc / np.linalg.norm(acc, axis=-1, keepdims=True)
    return np.where(np.isfinite(z)[..., None], out, np.nan)


def test_mesh_normals_equal_the_definition():
    rng = np.random.default_rng(7)
    z = np.cumsum(rng.normal(0.0, 3.0, (13, 17)), axis=1) + rng.normal(0.0, 2.0, (13, 17))
    z[5, 6] = np.nan
    want = _newell_reference(z, 2.0, 1.5)
    got = raster.mesh_normals(z, (2.0, 1.5))
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-12)
    assert np.isnan(got[5, 6]).all() and np.isfinite(got[4, 6]).all()


@pytest.mark.parametrize("inner", [(0, 30, 0, 41), (17, 60, 22, 64), (50, 80, 61, 90)])
def test_geometry_of_a_window_equals_that_crop_of_the_whole(inner):
    """raster_geometry(inner=) (a Dask block's own posts, its halo read but not computed) against
    the whole grid's geometry cropped: normal, sun visibility, V_d and the seen mask bit for bit, with
    an oblique view (occlusion), NaN holes and far fields (near field 12 posts, pyramid factor 4)."""
    z = _fractal(96, 400.0)[:80, :90].copy()
    z[33:36, 40:47] = np.nan
    spacing = (5.0, 5.0)
    s, v = sun_vector(120.0, 14.0), view_vector(30.0, 200.0)
    area = raster.area_horizons(z, spacing, to_sun=s, to_view=v, near_posts=12, factor=4)
    assert sorted(area.far) == ["sky", "sun", "view"]
    kw = dict(sky=True, sky_distance_m=area.sky_m, shadow_distance_m=area.shadow_m, view_distance_m=area.view_m,
              far=area.far, z_ref=area.z_ref_m)
    whole = raster.raster_geometry(z, spacing, s, v, **kw)
    part = raster.raster_geometry(z, spacing, s, v, inner=inner, **kw)
    r0, r1, c0, c1 = inner
    for k in ("normal", "vis", "svf", "seen"):
        assert part[k].shape[:2] == (r1 - r0, c1 - c0)
        np.testing.assert_array_equal(part[k], whole[k][r0:r1, c0:c1], err_msg=k)
    assert not whole["seen"].all() and (whole["vis"] < 1).any()
