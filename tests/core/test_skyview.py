"""Sky-view factor (core.terrain.skyview): analytic limits, a brute-force visible-sky integral on a 60 deg
slope and in two valleys, DEM edges, nodata, world-position lookups, and property tests."""
import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings, strategies as st

from ssmc_addon.core.terrain import skyview as sv
from ssmc_addon.errors import SSMCInputError

pytestmark = pytest.mark.core
SETTINGS = dict(deadline=None, suppress_health_check=[HealthCheck.too_slow], max_examples=40)


def brute_force_vd(f, grad, x0, y0, box, *, n_zen=180, n_az=360, dt=0.2):
    """V_d = (1/pi) Int_visible sky max(n.d, 0) dOmega at (x0, y0) on z = f(x, y), by marching
    n_zen x n_az rays (midpoint grid over the upper hemisphere) over the analytic surface.

    box = ((xmin, xmax), (ymin, ymax), zmax): outside it nothing blocks (the terrain is open
    there, as the DEM's outside). Steps dt (m) grow by 0.5 % of the distance. Converged to
    3e-4 (doubling n_zen and n_az and halving dt changes V_d by < 3e-4 at every test point;
    measured: the module's V_d is within 0.3 % of it at every point, the 1 % bound is the issue's)."""
    z0 = f(x0, y0)
    gx, gy = grad(x0, y0)
    n = np.array([-gx, -gy, 1.0])
    n /= np.linalg.norm(n)
    t = (np.arange(n_zen) + 0.5) * (np.pi / 2) / n_zen
    p = (np.arange(n_az) + 0.5) * 2 * np.pi / n_az
    T, P = np.meshgrid(t, p, indexing="ij")
    d = np.stack([np.sin(T) * np.sin(P), np.sin(T) * np.cos(P), np.cos(T)], -1).reshape(-1, 3)
    w = (np.sin(T) * (np.pi / 2 / n_zen) * (2 * np.pi / n_az)).ravel()
    cosn = np.maximum(d @ n, 0.0)
    keep = cosn > 0
    d, w, cosn = d[keep], w[keep], cosn[keep]
    vis = np.ones(len(d), bool)
    (x_lo, x_hi), (y_lo, y_hi), z_hi = box
    s = dt
    while True:
        px, py, pz = x0 + s * d[:, 0], y0 + s * d[:, 1], z0 + s * d[:, 2]
        inside = vis & (px >= x_lo) & (px <= x_hi) & (py >= y_lo) & (py <= y_hi) & (pz <= z_hi)
        if not inside.any():
            break
        idx = np.nonzero(inside)[0]
        vis[idx[f(px[idx], py[idx]) > pz[idx]]] = False
        s += dt * (1.0 + s / 200.0)
    return float(np.sum(cosn * vis * w) / np.pi)


def grid_of(f, half_width, dx):
    xs = np.arange(-half_width, half_width + 1e-9, dx)
    ys = np.arange(-half_width, half_width + 1e-9, dx)
    X, Y = np.meshgrid(xs, ys[::-1])          # row 0 = north (largest y)
    return f(X, Y), sv.GridGeometry.regular(X.shape, dx, xs[0], ys[-1])


TAN60 = math.tan(math.radians(60.0))
H_V = 100.0


def v_valley(x, y):
    """A V-shaped valley along north-south with 60 deg walls, 100 m deep, flat plateaus above."""
    return np.minimum(TAN60 * np.abs(x), H_V)


def v_valley_grad(x, y):
    on_wall = np.abs(x) * TAN60 < H_V
    return TAN60 * np.sign(x) * on_wall, 0.0


A_G, S_G = 80.0, 40.0


def gauss_valley(x, y):
    """A Gaussian bowl 80 m deep, sigma 40 m."""
    return -A_G * np.exp(-(x * x + y * y) / (2 * S_G * S_G))


def gauss_valley_grad(x, y):
    e = A_G * np.exp(-(x * x + y * y) / (2 * S_G * S_G)) / (S_G * S_G)
    return x * e, y * e


@pytest.fixture(scope="module")
def v_grid():
    z, g = grid_of(v_valley, 200.0, 2.0)
    return z, g, sv.horizon_angles(z, 2.0, n_azimuth=32)


@pytest.fixture(scope="module")
def gauss_grid():
    z, g = grid_of(gauss_valley, 200.0, 2.0)
    return z, g, sv.horizon_angles(z, 2.0, n_azimuth=32)


# ---------------------------------------------------------------------------- analytic limits
def test_flat_open_ground_is_one():
    v = sv.sky_view_factor(np.zeros((12, 17)), 5.0, n_azimuth=16)
    assert np.all(v == 1.0)


@pytest.mark.parametrize("slope_deg", [10.0, 30.0, 45.0, 60.0, 75.0])
@pytest.mark.parametrize("aspect_deg", [0.0, 90.0, 200.0, 333.0])
def test_unobstructed_infinite_slope(slope_deg, aspect_deg):
    """A plane of slope S facing aspect A (downhill direction): V_d = (1 + cos S)/2 everywhere,
    including the DEM edges (the plane is its own horizon uphill, open downhill)."""
    dx = 3.0
    ny, nx = 21, 23
    X, Y = np.meshgrid(np.arange(nx) * dx, -np.arange(ny) * dx)
    a = math.radians(aspect_deg)
    z = -math.tan(math.radians(slope_deg)) * (X * math.sin(a) + Y * math.cos(a))
    v = sv.sky_view_factor(z, dx)
    expect = (1 + math.cos(math.radians(slope_deg))) / 2
    # exact: the plane hides no sky above its own tangent plane (rounding only)
    np.testing.assert_allclose(v, expect, rtol=1e-12)


def test_view_factor_of_a_tilted_facet_under_an_open_horizon():
    for slope in np.radians([0.0, 20.0, 60.0, 89.0]):
        n = np.array([math.sin(slope), 0.0, math.cos(slope)])
        v = sv.view_factor(np.zeros((64,)), sv.azimuths(64), n)
        assert v == pytest.approx((1 + math.cos(slope)) / 2, rel=1e-12)
    # horizontal normal: half of the half-space sees sky -> (1 + 0)/2; downward normal: none
    assert sv.view_factor(np.zeros(64), sv.azimuths(64), np.array([1.0, 0, 0])) == pytest.approx(0.5, rel=1e-12)
    assert sv.view_factor(np.zeros(64), sv.azimuths(64), np.array([0, 0, -1.0])) == 0.0


def test_uniform_horizon_on_flat_ground():
    """A flat facet under a horizon of constant elevation h: V_d = cos^2 h (Dozier & Frew: sin^2 H)."""
    for h in np.radians([0.0, 10.0, 35.0, 80.0]):
        v = sv.view_factor(np.full(32, h), sv.azimuths(32), np.array([0, 0, 1.0]))
        assert v == pytest.approx(math.cos(h) ** 2, rel=1e-12, abs=1e-15)


# ---------------------------------------------------------------------------- brute force
@pytest.mark.parametrize("x0,y0", [(30.0, 0.0), (-40.0, 10.0), (45.0, -60.0)])
def test_60_degree_valley_wall_against_brute_force(v_grid, x0, y0):
    """Points on the 60 deg walls of a V valley: within 1 % of the brute-force integral."""
    z, g, hz = v_grid
    gx, gy = v_valley_grad(x0, y0)
    n = np.array([[-gx, -gy, 1.0]])
    v = sv.sky_view_at(hz, g, np.array([x0]), np.array([y0]), n)[0]
    b = brute_force_vd(v_valley, v_valley_grad, x0, y0, ((-200, 200), (-200, 200), H_V))
    assert 0.4 < b < 0.75
    assert v == pytest.approx(b, rel=0.01)


@pytest.mark.parametrize("x0,y0", [(0.0, 0.0), (20.0, 10.0), (-35.0, 30.0), (60.0, -50.0)])
def test_gaussian_valley_against_brute_force(gauss_grid, x0, y0):
    z, g, hz = gauss_grid
    gx, gy = gauss_valley_grad(x0, y0)
    n = np.array([[-gx, -gy, 1.0]])
    v = sv.sky_view_at(hz, g, np.array([x0]), np.array([y0]), n)[0]
    b = brute_force_vd(gauss_valley, gauss_valley_grad, x0, y0, ((-200, 200), (-200, 200), 0.0))
    assert b < 0.99
    assert v == pytest.approx(b, rel=0.01)


def test_grid_sky_view_equals_the_per_sample_lookup_at_nodes(gauss_grid):
    z, g, hz = gauss_grid
    v = sv.view_factor(hz.angles, hz.azimuths, sv.facet_normals(z, 2.0))
    iy, ix = np.array([100, 37, 150]), np.array([100, 120, 20])
    x = g.x0_m + ix * g.dx_m
    y = g.y0_m - iy * g.dy_m
    n = sv.facet_normals(z, 2.0)[iy, ix]
    np.testing.assert_allclose(sv.sky_view_at(hz, g, x, y, n), v[iy, ix], rtol=1e-12)


# ---------------------------------------------------------------------------- edges, nodata, input
def test_edges_are_finite_and_open(gauss_grid):
    z, g, hz = gauss_grid
    assert np.all(np.isfinite(hz.angles))
    v = sv.view_factor(hz.angles, hz.azimuths, sv.facet_normals(z, 2.0))
    assert np.all(np.isfinite(v)) and v.min() >= 0 and v.max() <= 1
    # a single ridge at the east edge: the edge column itself sees open sky to the east
    zz = np.zeros((9, 9))
    zz[:, -1] = 50.0
    hz2 = sv.horizon_angles(zz, 1.0, n_azimuth=8)
    assert np.all(hz2.angles[2, :, -1] == 0.0)          # looking east from the edge: open
    assert np.all(hz2.angles[2, :, :-1] > 0.0)          # everyone else sees the ridge


def test_nodata_blocks_nothing_and_gives_nan_there():
    z = np.zeros((10, 10))
    z[4, 4] = np.nan
    v = sv.sky_view_factor(z, 2.0, n_azimuth=8)
    assert np.isnan(v[4, 4])
    assert np.all(v[np.isfinite(z)] == 1.0)


def test_max_distance_truncates_the_search():
    z = np.zeros((5, 41))
    z[:, -1] = 100.0                                      # a wall 40 m east of column 0
    far = sv.horizon_angles(z, 1.0, n_azimuth=4)
    near = sv.horizon_angles(z, 1.0, n_azimuth=4, max_distance_m=20.0)
    assert far.angles[1, 2, 0] == pytest.approx(math.atan(100 / 40))
    assert near.angles[1, 2, 0] == 0.0
    assert near.angles[1, 2, 25] == pytest.approx(math.atan(100 / 15))


def test_halo_distance_bounds_the_truncation_error():
    relief, tol = 300.0, 0.01
    d = sv.halo_distance_m(relief, tol)
    assert d == pytest.approx(relief / math.tan(math.asin(0.1)))
    # a wall of that relief just beyond d changes V_d of a flat point by <= tol
    h = math.atan(relief / d)
    assert 1 - sv.view_factor(np.full(16, h), sv.azimuths(16), np.array([0, 0, 1.0])) <= tol + 1e-12


@pytest.mark.parametrize("kw,field", [({"n_azimuth": 2}, "n_azimuth"), ({"n_azimuth": 8.0}, "n_azimuth"),
                                      ({"max_distance_m": -1.0}, "max_distance_m"),
                                      ({"max_distance_m": float("nan")}, "max_distance_m")])
def test_bad_arguments_name_the_field(kw, field):
    with pytest.raises(SSMCInputError) as exc:
        sv.horizon_angles(np.zeros((4, 4)), 1.0, **kw)
    assert exc.value.field == field


def test_bad_grids_are_refused():
    for z, sp, field in [(np.zeros(5), 1.0, "elevation"), (np.full((3, 3), np.inf), 1.0, "elevation"),
                         (np.full((3, 3), np.nan), 1.0, "elevation"), (np.zeros((3, 3)), 0.0, "spacing_m")]:
        with pytest.raises(SSMCInputError) as exc:
            sv.sky_view_factor(z, sp)
        assert exc.value.field == field


def test_progress_is_reported_per_azimuth():
    seen = []
    sv.horizon_angles(np.zeros((4, 4)), 1.0, n_azimuth=8, progress=seen.append)
    assert seen == [pytest.approx((k + 1) / 8) for k in range(8)]


# ---------------------------------------------------------------------------- world lookups
def test_sample_grid_regular_nodes_and_linear_fields():
    g = sv.GridGeometry.regular((6, 8), (2.0, 3.0), x0_m=-7.0, y0_m=7.5)
    r, c = np.mgrid[0:6, 0:8]
    x = -7.0 + 2.0 * c
    y = 7.5 - 3.0 * r
    field = 0.3 * x - 1.7 * y + 4.0
    np.testing.assert_allclose(sv.sample_grid(field, x, y, g), field, rtol=1e-12)
    xq = np.array([-6.1, 3.3, 0.25])
    yq = np.array([7.0, -5.2, -3.9])
    np.testing.assert_allclose(sv.sample_grid(field, xq, yq, g), 0.3 * xq - 1.7 * yq + 4.0, rtol=1e-12)
    stack = np.stack([field, 2 * field])
    assert sv.sample_grid(stack, xq, yq, g).shape == (2, 3)
    near = sv.sample_grid(field, np.array([-6.1]), np.array([7.0]), g, method="nearest")
    assert near[0] == field[0, 0]
    # outside: clamped to the edge
    assert sv.sample_grid(field, np.array([-100.0]), np.array([7.5]), g)[0] == pytest.approx(field[0, 0])


def test_sample_grid_curvilinear_grid():
    """A rotated, slightly sheared grid (like a geographic DEM projected to local metres)."""
    ny, nx = 30, 40
    r, c = np.mgrid[0:ny, 0:nx].astype(float)
    a = math.radians(1.5)
    X = 10.0 * (c * math.cos(a) + r * math.sin(a)) + 1e-3 * c * r
    Y = -12.0 * (r * math.cos(a) - c * math.sin(a))
    g = sv.GridGeometry(float(X[0, 0]), float(Y[0, 0]), 10.0, 12.0, (ny, nx), X, Y)
    val = 2.0 * r + 0.5 * c
    rq, cq = np.array([3.25, 17.5, 28.9]), np.array([1.5, 22.75, 38.1])
    xq = 10.0 * (cq * math.cos(a) + rq * math.sin(a)) + 1e-3 * cq * rq
    yq = -12.0 * (rq * math.cos(a) - cq * math.sin(a))
    np.testing.assert_allclose(sv.sample_grid(val, xq, yq, g), 2.0 * rq + 0.5 * cq, rtol=1e-9)


def test_grid_geometry_from_dem_matches_mesh_vertices():
    from ssmc_addon.core.terrain.dem import DEM
    xs = np.arange(5) * 30.0 - 60.0
    ys = 45.0 - np.arange(4) * 30.0
    dem = DEM(elevation_m=np.zeros((4, 5)), x_m=xs[None, :], y_m=ys[:, None], crs="LOCAL", origin=(0, 0),
              pixel_size_m=(30.0, 30.0))
    g = sv.GridGeometry.from_dem(dem)
    assert (g.x0_m, g.y0_m, g.dx_m, g.dy_m, g.shape) == (-60.0, 45.0, 30.0, 30.0, (4, 5))
    row, col = g.fractional_index(np.array([0.0]), np.array([0.0]))
    assert (row[0], col[0]) == (1.5, 2.0)


# ---------------------------------------------------------------------------- properties
@settings(**SETTINGS)
@given(st.integers(2, 9), st.integers(2, 9), st.floats(0.5, 100.0), st.integers(0, 2 ** 31 - 1),
       st.floats(0.0, 500.0), st.sampled_from([4, 7, 16]))
def test_random_dems_give_values_in_0_1(ny, nx, spacing, seed, relief, n_az):
    z = np.random.default_rng(seed).uniform(-relief, relief, (ny, nx))
    v = sv.sky_view_factor(z, spacing, n_azimuth=n_az)
    assert np.all(np.isfinite(v)) and np.all(v >= 0.0) and np.all(v <= 1.0)


@settings(**SETTINGS)
@given(st.lists(st.floats(-2.0, 2.0), min_size=3, max_size=3), st.integers(0, 2 ** 31 - 1))
def test_random_normals_and_horizons_give_values_in_0_1(n, seed):
    h = np.random.default_rng(seed).uniform(-0.5, 1.6, (16, 5))
    v = sv.view_factor(h, sv.azimuths(16), np.broadcast_to(np.asarray(n), (5, 3)))
    assert np.all(np.isfinite(v)) and np.all(v >= 0.0) and np.all(v <= 1.0)
    # more horizon never means more sky
    v2 = sv.view_factor(h + 0.1, sv.azimuths(16), np.broadcast_to(np.asarray(n), (5, 3)))
    assert np.all(v2 <= v + 1e-12)


def test_growing_steps_change_little(gauss_grid):
    """The default growth (steps of 2 % of the distance beyond 50 cells) against one-cell steps."""
    z, g, hz = gauss_grid
    exact = sv.horizon_angles(z, 2.0, n_azimuth=32, growth=0.0)
    n = sv.facet_normals(z, 2.0)
    v = sv.view_factor(hz.angles, hz.azimuths, n)
    v0 = sv.view_factor(exact.angles, exact.azimuths, n)
    assert np.max(np.abs(v - v0)) < 1e-3


def test_fast_and_general_view_factor_paths_agree():
    """view_factor takes a shorter path for upward normals (every DEM facet); both paths agree."""
    rng = np.random.default_rng(4)
    n = rng.normal(size=(2000, 3))
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    h = rng.uniform(-0.3, 1.6, (24, 2000))
    az = sv.azimuths(24)
    np.testing.assert_allclose(sv.view_factor(h, az, n), sv._view_factor_general(h, az, n), rtol=0, atol=1e-14)
    up = n[:, 2] > 0
    np.testing.assert_allclose(sv._view_factor_up(h[:, up], az, n[up]), sv._view_factor_general(h[:, up], az, n[up]),
                               rtol=0, atol=1e-14)


def test_sample_grid_on_a_geographic_dem_hits_its_mesh_vertices():
    """The Jacksboro DEM is geographic (lon/lat projected to local metres by core.terrain.dem: a bent grid);
    the mesh puts one vertex at each (x_m, y_m). Looking up (row, col) fields at the vertex
    positions and between them returns the fractional indices."""
    from ssmc_addon.core.terrain.dem import read_dem
    from ssmc_addon.core.files.paths import SCENES_DIR
    dem = read_dem(SCENES_DIR / "jacksboro" / "dem.tif")
    assert dem.x_m.shape == dem.elevation_m.shape          # curvilinear
    g = sv.GridGeometry.from_dem(dem)
    ny, nx = dem.shape
    r, c = np.mgrid[0:ny, 0:nx].astype(float)
    rng = np.random.default_rng(0)
    iy, ix = rng.integers(0, ny, 200), rng.integers(0, nx, 200)
    got = sv.sample_grid(np.stack([r, c]), dem.x_m[iy, ix], dem.y_m[iy, ix], g)
    np.testing.assert_allclose(got, np.stack([iy, ix]).astype(float), atol=1e-6)
    # the midpoint of a quad's corner vertices maps to the quad's centre
    iy, ix = np.minimum(iy, ny - 2), np.minimum(ix, nx - 2)
    xm = 0.25 * (dem.x_m[iy, ix] + dem.x_m[iy + 1, ix] + dem.x_m[iy, ix + 1] + dem.x_m[iy + 1, ix + 1])
    ym = 0.25 * (dem.y_m[iy, ix] + dem.y_m[iy + 1, ix] + dem.y_m[iy, ix + 1] + dem.y_m[iy + 1, ix + 1])
    got = sv.sample_grid(np.stack([r, c]), xm, ym, g)
    np.testing.assert_allclose(got, np.stack([iy + 0.5, ix + 0.5]), atol=1e-3)


def _synthetic(x, y):
    """scenes/synthetic's analytic elevation (tools/make_synthetic_scene.py) in the local frame of
    core.terrain.dem (origin at the tile centre: tool x = local x + 48 m, tool y = local y + 32 m)."""
    x = np.asarray(x, dtype=float)
    y = np.asarray(y, dtype=float)
    return 12.0 * np.exp(-((x - 16.0) ** 2 + y ** 2) / 200.0) + np.where(x < -16.0, 0.25 * (-16.0 - x), 0.0)


def _synthetic_grad(x, y):
    e = 12.0 * np.exp(-((x - 16.0) ** 2 + y ** 2) / 200.0) / 100.0
    return -(x - 16.0) * e - 0.25 * (x < -16.0), -y * e


@pytest.mark.parametrize("x0,y0", [(0.0, 0.0), (8.0, 6.0), (-30.0, 10.0), (30.0, -20.0)])
def test_shipped_synthetic_terrain_against_brute_force(x0, y0):
    """The project's synthetic test terrain (scenes/synthetic/dem.asc through core.terrain.dem.read_dem and
    GridGeometry.from_dem): flat ground beside the hill, the hill's flank, the 14 deg plane, the
    far side; within 1 % of the brute-force integral over the analytic surface."""
    from ssmc_addon.core.terrain.dem import read_dem
    from ssmc_addon.core.files.paths import SCENES_DIR
    dem = read_dem(SCENES_DIR / "synthetic" / "dem.asc")
    assert np.max(np.abs(dem.elevation_m - _synthetic(*dem.xy()))) < 1e-5    # the file is the function
    g = sv.GridGeometry.from_dem(dem)
    hz = sv.horizon_angles(dem.elevation_m, dem.pixel_size_m)
    gx, gy = _synthetic_grad(x0, y0)
    v = sv.sky_view_at(hz, g, np.array([x0]), np.array([y0]), np.array([[-gx, -gy, 1.0]]))[0]
    b = brute_force_vd(_synthetic, _synthetic_grad, x0, y0, ((-48, 48), (-32, 32), 20.0), dt=0.05)
    assert b < 0.999
    assert v == pytest.approx(b, rel=0.01)
