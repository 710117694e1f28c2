"""The raster render method (core.render.raster) and horizons at any relief (core.terrain.skyview far field),
without bpy (issue #30 items 1 and 2).

- flat and tilted planes: every post equals core.physics.hapke.evaluate at the plane's analytic (i, e, psi)
  (direct sun), and the sky term equals E_sky r_hd(mu)/pi from hapke.hemispherical_directional_r
  at a finer rule than the one the render's table uses;
- a hill at low sun: the sun visibility equals an independent brute-force shadow test (fine
  steps along the sun ray, scipy's bilinear interpolation) wherever the ray does not graze the
  terrain within the interpolation bound derived below;
- the Dask path (map_overlap, the halo as overlap) equals the numpy path bit for bit;
- a seeded fractal mountain DEM (relief 2 km): near field + pyramid far field against brute-force
  horizons within a bound derived from the DEM (block relief and slopes), and the halo stays
  NEAR_POSTS + 2 posts while the shadow and sky searches are far longer;
- where the method is chosen: core.render.raster.applies; the command line renders it without bpy.
"""
import json
import math
import os
import subprocess
import sys

import numpy as np
import pytest
from scipy.ndimage import map_coordinates

from ssmc_addon.core.render import raster
from ssmc_addon.core.terrain import skyview
from ssmc_addon.core.physics.geometry import geometry_from_vectors, sun_vector, view_vector
from ssmc_addon.core.physics.hapke import evaluate, hemispherical_directional_r
from ssmc_addon.core.materials.library import load_library
from ssmc_addon.core.files.paths import ROOT_DIR, SCENES_DIR
from ssmc_addon.core.physics.spectral import Band, BandSet

BANDS = BandSet([Band("green", 0.56, 0.04), Band("nir", 0.86, 0.04), Band("swir", 1.61, 0.09)])
DIRECT = np.array([1800.0, 1000.0, 240.0])     # W m^-2 um^-1
SKY = np.array([300.0, 90.0, 12.0])


def _params(*codes):
    lib = load_library()
    return {c: lib.get(c).params(BANDS) for c in codes}


def _core_radiance(params, normal, to_sun, to_view):
    g = geometry_from_vectors(np.asarray(normal, float), np.asarray(to_sun, float), np.asarray(to_view, float))
    return np.asarray(evaluate(params, g, h_function="exact", quantity="radiance", irradiance=DIRECT).total)


@pytest.mark.parametrize("slope", [0.0, 0.3])
def test_raster_plane_equals_core(slope):
    """A plane z = slope x (east-rising: the normal (-slope, 0, 1)/norm, exact under central
    differences) of SSMC 4, sun 40 deg high in the south-east, view 25 deg from the west: every
    interior post's radiance is J r(i, e, psi) of core.physics.hapke at the analytic normal (float64
    arithmetic: 1e-10 relative), with the sky off; no post is shadowed (the plane casts none)."""
    p = _params(4)
    ny, nx, dx = 40, 50, 2.0
    x = (np.arange(nx) - 0.5 * (nx - 1)) * dx
    z = np.broadcast_to(slope * x, (ny, nx)).copy()
    s, v = sun_vector(135.0, 40.0), view_vector(25.0, 270.0)
    res = raster.render_raster(z, np.full((ny, nx), 4), dx, p, bands=BANDS, direct=DIRECT, sky=np.zeros(3),
                               to_sun=s, to_view=v, precision="float64")
    n = np.array([-slope, 0.0, 1.0]) / math.hypot(slope, 1.0)
    want = _core_radiance(p[4], n, s, v)
    got = res.radiance[1:-1, 1:-1]
    assert np.all(res.alpha == 1.0)
    np.testing.assert_allclose(got, np.broadcast_to(want, got.shape), rtol=1e-10)
    np.testing.assert_allclose(res.normal[1:-1, 1:-1], np.broadcast_to(n, got.shape[:2] + (3,)), atol=1e-14)
    assert np.all(res.layers["geometry.sun_visibility"] == 1.0)


def test_raster_flat_sky_term_equals_hemispherical_reflectance():
    """Flat open ground (V_d = 1 exactly, core.terrain.skyview) under sky light only (J = 0): each post is
    E_sky r_hd(mu)/pi (paper §4.2), r_hd from hapke.hemispherical_directional_r on a 96 x 96 rule.
    Bound: the render's 32 x 32 sky table is within 2e-4 of a 96 x 96 rule (core.render.deferred
    SKY_QUADRATURE) plus its interpolation error 5e-5 (bandkernel.SKY_TABLE_MAX_ERROR): 2.5e-4."""
    p = _params(4)
    ny, nx = 12, 14
    z = np.zeros((ny, nx))
    v = view_vector(30.0, 100.0)
    res = raster.render_raster(z, np.full((ny, nx), 4), 5.0, p, bands=BANDS, direct=np.zeros(3), sky=SKY,
                               to_sun=sun_vector(180.0, 45.0), to_view=v, precision="float64")
    np.testing.assert_array_equal(res.layers["geometry.sky_view"], 1.0)
    rhd = np.asarray(hemispherical_directional_r(p[4], np.array([v[2]]), "exact", n_mu=96, n_psi=96))[0]
    want = SKY * rhd / math.pi
    np.testing.assert_allclose(res.radiance, np.broadcast_to(want, res.radiance.shape), rtol=2.5e-4)


def _hill(n=72, dx=10.0, height=300.0):
    yy, xx = np.mgrid[0:n, 0:n].astype(float)
    return height * np.exp(-((xx - 0.45 * n) ** 2 + (yy - 0.5 * n) ** 2) / (2 * (0.12 * n) ** 2)), dx


def _brute_tan(z, dx, rows, cols, azimuth, step=0.1):
    """Independent horizon: max over fine steps (step cells) from the nearest post's distance (1
    cell: nearer is the post's own facet, whose horizon the view factor and mu0 carry) out to the
    grid's edge of (z(p + d u) - z(p)) / d, z by scipy's bilinear interpolation
    (map_coordinates order 1); floored at 0."""
    ny, nx = z.shape
    dmax = math.hypot(ny, nx)
    d = np.arange(1.0, dmax, step)                        # cells
    dr, dc = -np.cos(azimuth) * d, np.sin(azimuth) * d      # north = row up
    out = np.zeros(len(rows))
    for k, (r, c) in enumerate(zip(rows, cols)):
        rr, cc = r + dr, c + dc
        inside = (rr >= 0) & (rr <= ny - 1) & (cc >= 0) & (cc <= nx - 1)
        vals = map_coordinates(z, [rr[inside], cc[inside]], order=1)
        t = (vals - z[r, c]) / (d[inside] * dx)
        out[k] = max(0.0, t.max()) if t.size else 0.0
    return out


def _bilinear_bound(z, dx):
    """Largest amount (m) the bilinear surface rises above the chord between two consecutive
    samples of the march (one cell apart along the dominant axis): the segment crosses at most
    two cells, in each the surface along a line is the chord plus a twist term d t (1 - t) s
    (d = z00 - z01 - z10 + z11, s <= 1 the product of the line's slopes in cell units) whose
    maximum is |d| / 4: at most |d|max / 2."""
    d = z[:-1, :-1] - z[:-1, 1:] - z[1:, :-1] + z[1:, 1:]
    return float(np.abs(d).max()) / 2.0


def test_raster_hill_shadows_equal_brute_force():
    """Gaussian hill (300 m on a 72 x 72 grid of 10 m), sun 12 deg high from azimuth 250: the
    raster's cast shadows against the brute force at every post. The raster marches whole cells
    (samples on grid lines); the brute force sees the bilinear surface between them too, higher
    by at most _bilinear_bound (m) at >= 1 cell: posts whose brute-force horizon is within that
    (over one cell) of the sun elevation's tangent are grazing and left out (counted)."""
    z, dx = _hill()
    p = _params(4)
    az, el = 250.0, 12.0
    res = raster.render_raster(z, np.full(z.shape, 4), dx, p, bands=BANDS, direct=DIRECT, sky=SKY,
                               to_sun=sun_vector(az, el), to_view=view_vector(0.0, 0.0))
    rows, cols = np.mgrid[0:z.shape[0], 0:z.shape[1]]
    t = _brute_tan(z, dx, rows.ravel(), cols.ravel(), math.radians(az)).reshape(z.shape)
    lit_brute = t < math.tan(math.radians(el))
    eps = _bilinear_bound(z, dx) / dx
    clear = np.abs(t - math.tan(math.radians(el))) > eps
    lit = res.layers["geometry.sun_visibility"] > 0.5
    print(f"\nhill: {(~lit_brute).sum()} shadowed posts (brute force), {(~clear).sum()} grazing of {clear.size}")
    assert (~lit_brute & clear).sum() > 200, "the low sun must cast shadows that the test decides"
    np.testing.assert_array_equal(lit[clear], lit_brute[clear])
    shadowed = ~lit
    # shadowed posts get only sky light: radiance below the lit neighbours' direct term
    assert np.all(res.radiance[shadowed & clear].max(axis=-1) < res.radiance[lit & clear].max())


def test_raster_dask_overlap_equals_numpy():
    """The Dask path (3 x 3 blocks, map_overlap with a halo of NEAR + 2 posts) with the far field
    exercised (near field 12 posts, pyramid factor 4; shadows and sky search reach across blocks)
    equals the numpy path bit for bit: radiance, alpha and every layer. (dask is pinned in
    requirements/*.txt: imported plainly, a missing dask fails.)"""
    import dask.array  # noqa: F401
    z, dx = _hill(n=96, height=400.0)
    codes = np.where(np.arange(96)[None, :] < 48, 4, 12) + np.zeros((96, 1), int)
    p = _params(4, 12)
    kw = dict(bands=BANDS, direct=DIRECT, sky=SKY, to_sun=sun_vector(120.0, 14.0), to_view=view_vector(0.0, 0.0),
              near_posts=12, factor=4)
    a = raster.render_raster(z, codes, dx, p, **kw)
    b = raster.render_raster(z, codes, dx, p, chunks=32, **kw)
    assert a.info["arrays"] == "numpy" and b.info["arrays"] == "dask" and b.info["blocks"] == 9
    assert b.info["far_field"] == ["sky", "sun"] and b.info["halo_posts"] == 14
    np.testing.assert_array_equal(a.radiance, b.radiance)
    np.testing.assert_array_equal(a.alpha, b.alpha)
    for k in a.layers:
        np.testing.assert_array_equal(a.layers[k], b.layers[k], err_msg=k)


def fractal_dem(n=320, relief=2000.0, seed=30, beta=3.2):
    """tools/make_synthetic_scene.py's seeded fractal mountain (relief in m)."""
    import importlib.util
    spec = importlib.util.spec_from_file_location("make_synthetic_scene", ROOT_DIR / "tools" / "make_synthetic_scene.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod.fractal_dem(n, relief, seed, beta)


def test_far_field_horizons_against_brute_force_on_a_mountain():
    """A 2 km-relief fractal (640 x 640 posts of 30 m, 19.2 km; slopes to 60 deg), 16 azimuths,
    search to the grid's diagonal, the defaults (near field NEAR_POSTS = 256 posts at full
    resolution, far field from the block-maximum pyramid at PYRAMID_FACTOR = 8), against brute
    force at 300 random posts.
    Bound: what the horizons are for. A horizon error dh (rad) in a sector changes V_d by at most
    |sin 2H| dh / n per sector of n (Dozier & Frew's cos S sin^2 H term), so V_d stays within the
    render's sky tolerance RENDER_HALO_TOLERANCE (1 %, the truncation the search distance already
    accepts) when the sector mean of |dh| is <= 0.01 rad: asserted on V_d itself (every post) and
    on the far field's own change to the full-resolution march (sector mean <= 0.01 rad at 99 %
    of the posts). The horizon angle errors are printed (docs/render.md): the full-resolution
    march's own (samples on one family of grid lines) dominates them."""
    dx, n = 30.0, 640
    z = fractal_dem(n=n, beta=3.6)
    assert np.ptp(z) >= 1500.0
    phis = skyview.azimuths(16)
    dmax = skyview.default_max_distance_m(z.shape, dx)
    near_m = skyview.NEAR_POSTS * dx
    ff = skyview.far_field(z, dx, phis, max_distance_m=dmax, near_m=near_m, factor=skyview.PYRAMID_FACTOR)
    rng = np.random.default_rng(1)
    rows, cols = rng.integers(0, n, 300), rng.integers(0, n, 300)
    r0, r1, c0, c1 = 0, n, 0, n
    got = skyview.horizon_tan(z, dx, phis, max_distance_m=dmax, growth=0.0, far=ff)[:, rows, cols]
    full = skyview.horizon_tan(z, dx, phis, max_distance_m=dmax, growth=0.0)[:, rows, cols]
    brute = np.stack([_brute_tan(z[r0:r1, c0:c1], dx, rows, cols, phi, step=0.25) for phi in phis])
    nrm = skyview.facet_normals(z, dx)[rows, cols]
    v_got = skyview.view_factor(np.arctan(got), phis, nrm)
    v_brute = skyview.view_factor(np.arctan(brute), phis, nrm)
    e = np.arctan(got) - np.arctan(brute)
    e_far = np.abs(np.arctan(got) - np.arctan(full)).mean(axis=0)
    e_full = np.arctan(full) - np.arctan(brute)
    print(f"\nmountain {n}x{n} x {dx:g} m, relief {np.ptp(z):.0f} m, near {skyview.NEAR_POSTS} posts, pyramid x"
          f"{skyview.PYRAMID_FACTOR}: horizon vs brute force |dh| p50 {np.degrees(np.percentile(np.abs(e), 50)):.3f} deg, "
          f"p99 {np.degrees(np.percentile(np.abs(e), 99)):.3f} deg, max {np.degrees(np.abs(e).max()):.3f} deg, "
          f"mean {np.degrees(e.mean()):+.3f} deg (full-resolution march alone: p99 "
          f"{np.degrees(np.percentile(np.abs(e_full), 99)):.3f}, max {np.degrees(np.abs(e_full).max()):.3f} deg); "
          f"far field vs full march, sector mean |dh| p99 {np.percentile(e_far, 99):.4f} rad; "
          f"V_d vs brute force p99 {np.percentile(np.abs(v_got - v_brute), 99):.4f}, max {np.abs(v_got - v_brute).max():.4f}")
    assert np.all(np.abs(v_got - v_brute) <= skyview.RENDER_HALO_TOLERANCE)
    assert np.percentile(e_far, 99) <= 0.01
    # the near field alone misses horizons beyond it: without the far field V_d is off by more
    near_only = skyview.horizon_tan(z, dx, phis, max_distance_m=near_m, growth=0.0)[:, rows, cols]
    v_near = skyview.view_factor(np.arctan(near_only), phis, nrm)
    assert np.abs(v_near - v_brute).max() > np.abs(v_got - v_brute).max()


def test_halo_stays_near_posts_whatever_the_relief():
    """Relief 2 km at a 13 deg sun: the shadow search is ~8.7 km (290 posts of 30 m) and the sky
    search 20 km (grid diagonal 27 km), but a block's halo is NEAR_POSTS + 2 posts (the far field covers the rest)."""
    z = fractal_dem(n=640)
    res_info = raster._distances(z, (30.0, 30.0), sun_vector(180.0, 13.0), 0.0, skyview.NEAR_POSTS)
    _relief, sky_d, shadow_d, near_m = res_info
    assert shadow_d > 1.1 * near_m and sky_d > 2.0 * near_m
    assert raster.halo_posts(min(near_m, max(sky_d, shadow_d)), (30.0, 30.0)) == skyview.NEAR_POSTS + 2


def test_sun_disc_fraction():
    """Circular segment: centre on the horizon -> 1/2; a quarter diameter above -> the segment
    formula at u = 0.5: 1/2 + (asin 0.5 + 0.5 sqrt 0.75)/pi = 0.8045; a point sun: a step."""
    a = math.radians(0.5)
    assert raster.sun_disc_fraction(0.3, 0.3, a) == pytest.approx(0.5, abs=1e-15)
    assert raster.sun_disc_fraction(0.3 + a / 4, 0.3, a) == pytest.approx(0.5 + (math.pi / 6 + 0.5 * math.sqrt(0.75)) / math.pi)
    assert raster.sun_disc_fraction(0.3 + a, 0.3, a) == 1.0 and raster.sun_disc_fraction(0.3 - a, 0.3, a) == 0.0
    np.testing.assert_array_equal(raster.sun_disc_fraction(np.array([0.1, 0.2]), np.array([0.15, 0.15]), 0.0), [0.0, 1.0])


def _scene(tmp_path, **camera):
    cam = {"projection": "orthographic", "view_zenith_deg": 0.0, "resolution": [96, 64], "gsd_m": 1.0, **camera}
    lines = ["schema = 1", 'name = "raster-test"', "[terrain]",
             f'dem = "{(SCENES_DIR / "synthetic" / "dem.asc").as_posix()}"',
             f'classmap = "{(SCENES_DIR / "synthetic" / "classmap.asc").as_posix()}"',
             "[sun]", "azimuth_deg = 135.0", "elevation_deg = 15.0", "[sensor]", 'preset = "rgb"', "[camera]"]
    for k, v in cam.items():
        lines.append(f"{k} = {json.dumps(v)}")
    p = tmp_path / "s.toml"
    p.write_text("\n".join(lines) + "\n")
    return p


@pytest.mark.parametrize("camera, want", [
    ({}, True),
    ({"resolution": [48, 32]}, False),           # the camera frames another image
    ({"gsd_m": 2.0, "resolution": [48, 32]}, True),   # the DEM decimated 2 x 2: the mesh grid
    ({"view_zenith_deg": 20.0}, False),          # oblique: only on request
    ({"projection": "perspective", "gsd_m": None}, False),
])
def test_raster_chosen_where_it_applies(tmp_path, camera, want):
    from ssmc_addon.core.render.scene import load_scene
    from ssmc_addon.core.render.renderplan import prepare
    from ssmc_addon.core.render.renderrun import raster_choice
    sc = load_scene(_scene(tmp_path, **{k: v for k, v in camera.items() if v is not None}))
    ok, why = raster_choice(prepare(sc))
    assert ok is want, why


def test_raster_requested_where_it_cannot_apply_names_the_key(tmp_path):
    from ssmc_addon.core.render.renderplan import prepare
    from ssmc_addon.core.render.renderrun import raster_choice
    from ssmc_addon.core.render.scene import load_scene
    from ssmc_addon.errors import SSMCInputError
    sc = load_scene(_scene(tmp_path, projection="perspective"), overrides={"render": {"method": "raster"}})
    with pytest.raises(SSMCInputError) as ei:
        raster_choice(prepare(sc))
    assert ei.value.field == "method" and "orthographic" in str(ei.value)


def test_cli_render_raster_without_bpy(tmp_path):
    """`render` of a nadir scene on the DEM grid: method raster, recorded in render.json, and bpy
    is never imported (the whole command runs in a plain Python)."""
    out = tmp_path / "out"
    code = ("import sys; from ssmc_addon.cli import main; rc = main(['render', sys.argv[1], '--out', sys.argv[2]]); "
            "assert 'bpy' not in sys.modules, 'bpy imported'; sys.exit(rc)")
    env = dict(os.environ, PYTHONPATH=str(ROOT_DIR))
    r = subprocess.run([sys.executable, "-c", code, str(_scene(tmp_path)), str(out)], capture_output=True,
                       text=True, env=env, cwd=str(tmp_path), timeout=300)
    assert r.returncode == 0, r.stderr
    meta = json.loads((out / "render.json").read_text())
    assert meta["render"]["method"] == "raster" and meta["versions"]["blender"] is None
    assert meta["geometry"]["resolution_px"] == [96, 64]
    assert (out / "radiance.exr").is_file()


def test_raster_without_dask_is_the_numpy_path(monkeypatch):
    """dask is optional: with it unimportable, chunks fall back to one numpy call (the same image)."""
    z, dx = _hill(n=40)
    kw = dict(bands=BANDS, direct=DIRECT, sky=SKY, to_sun=sun_vector(120.0, 20.0), to_view=view_vector(0.0, 0.0))
    a = raster.render_raster(z, np.full(z.shape, 4), dx, _params(4), **kw)
    monkeypatch.setitem(sys.modules, "dask", None)
    monkeypatch.setitem(sys.modules, "dask.array", None)
    b = raster.render_raster(z, np.full(z.shape, 4), dx, _params(4), chunks=16, **kw)
    assert b.info["arrays"] == "numpy"
    np.testing.assert_array_equal(a.radiance, b.radiance)


def test_raster_oblique_view_hides_posts_behind_the_hill():
    """An oblique orthographic view (60 deg from the west): posts on the hill's east foot, behind
    it seen from the west, are left out (alpha 0) exactly where the brute-force horizon in the
    view azimuth is above the view elevation (30 deg), outside grazing posts."""
    z, dx = _hill()
    v = view_vector(60.0, 270.0)
    res = raster.render_raster(z, np.full(z.shape, 4), dx, _params(4), bands=BANDS, direct=DIRECT, sky=SKY,
                               to_sun=sun_vector(180.0, 60.0), to_view=v)
    rows, cols = np.mgrid[0:z.shape[0], 0:z.shape[1]]
    t = _brute_tan(z, dx, rows.ravel(), cols.ravel(), math.radians(270.0)).reshape(z.shape)
    tv = math.tan(math.radians(30.0))
    clear = np.abs(t - tv) > _bilinear_bound(z, dx) / dx
    hidden_brute = t >= tv
    assert (hidden_brute & clear).sum() > 50
    np.testing.assert_array_equal((res.alpha < 0.5)[clear], hidden_brute[clear])
    assert np.all(res.radiance[res.alpha < 0.5] == 0.0)


def test_raster_window_with_area_horizons_equals_the_whole():
    """A window of the area (a tile read with its halo) rendered with the whole area's horizons
    (raster.area_horizons: search distances and far fields computed once) equals the whole render
    bit for bit at its posts area.halo_posts or more from the window's edges; with the window's
    own horizons instead (its own relief and far field) it does not."""
    z, dx = _hill(n=96, height=400.0)
    p = _params(4)
    kw = dict(bands=BANDS, direct=DIRECT, sky=SKY, to_sun=sun_vector(120.0, 14.0), to_view=view_vector(0.0, 0.0))
    area = raster.area_horizons(z, dx, to_sun=kw["to_sun"], to_view=kw["to_view"], near_posts=12, factor=4)
    whole = raster.render_raster(z, np.full(z.shape, 4), dx, p, area=area, **kw)
    h = area.halo_posts
    assert h == 14 and area.far and area.shadow_m > area.near_m
    r0, r1, c0, c1 = 30 - h, 70 + h, 20 - h, 60 + h
    win = raster.render_raster(z[r0:r1, c0:c1], np.full((r1 - r0, c1 - c0), 4), dx, p, area=area,
                               offset=(r0, c0), **kw)
    inner = (slice(h, -h), slice(h, -h))
    np.testing.assert_array_equal(win.radiance[inner], whole.radiance[30:70, 20:60])
    for k in ("geometry.sun_visibility", "geometry.sky_view"):
        np.testing.assert_array_equal(win.layers[k][inner], whole.layers[k][30:70, 20:60], err_msg=k)
    own = raster.render_raster(z[r0:r1, c0:c1], np.full((r1 - r0, c1 - c0), 4), dx, p, near_posts=12, factor=4, **kw)
    assert not np.array_equal(own.radiance[inner], whole.radiance[30:70, 20:60])


def test_raster_grid_over_the_size_budget_is_refused(tmp_path, monkeypatch):
    """method 'raster' renders the grid (96 x 64 posts here), not the camera's 16 x 16 px: the size
    budget is checked on the grid (exit 2 naming [render] allow_large), before anything is written."""
    from ssmc_addon.cli.cmd_render import render_file
    from ssmc_addon.core.files import outputs
    from ssmc_addon.errors import SSMCInputError
    monkeypatch.setitem(outputs.RENDER_BUDGET, "pixels", 1000)
    scene = _scene(tmp_path, resolution=[16, 16])
    out = tmp_path / "out"
    with pytest.raises(SSMCInputError) as ei:
        render_file(scene, out, {"render": {"method": "raster"}})
    assert ei.value.field == "allow_large" and "96x64" in str(ei.value)
    assert not out.exists() or not any(out.iterdir())


def test_raster_nodata_holes():
    """NaN posts (nodata): alpha 0 and no radiance there, every other post finite; the Dask path
    equals the numpy path with the holes too."""
    import dask.array  # noqa: F401  (pinned)
    z, dx = _hill(n=64, height=200.0)
    z[10:14, 20:30] = np.nan
    z[40, :] = np.nan
    codes = np.full(z.shape, 4)
    kw = dict(bands=BANDS, direct=DIRECT, sky=SKY, to_sun=sun_vector(200.0, 25.0), to_view=view_vector(0.0, 0.0),
              near_posts=8, factor=4)
    a = raster.render_raster(z, codes, dx, _params(4), **kw)
    b = raster.render_raster(z, codes, dx, _params(4), chunks=20, **kw)
    hole = ~np.isfinite(z)
    assert np.all(a.alpha[hole] == 0.0) and np.all(a.alpha[~hole] == 1.0)
    assert np.all(a.radiance[hole] == 0.0) and np.all(np.isfinite(a.radiance)) and np.all(a.radiance[~hole].max(-1) > 0)
    assert np.all(np.isfinite(a.layers["geometry.sky_view"][~hole]))
    np.testing.assert_array_equal(a.radiance, b.radiance)
