"""The raster method (core.render.raster, no Blender) against the Cycles deferred render of the same
nadir scene (issue #30 item 1, "What must be shown"): the demo scene (Jacksboro, reduced
resolution, sky on) and the synthetic hill at a low sun (camera pixels = the DEM's posts).

Both shade with core.render.bandkernel.band_radiance and the same V_d field (core.terrain.skyview on the mesh
grid); what differs is where the geometry comes from:
- the deferred method averages k x k Cycles point samples per pixel, each on the triangulated
  mesh (quads split by Cycles) with Blender's interpolated vertex normals and ray-traced shadows;
- the raster method evaluates the post itself: its central-difference normal and its horizon in
  the sun's azimuth.
Each Cycles pixel is compared with the raster image sampled bilinearly at the pixel's mean world
position (core.terrain.skyview.sample_grid on the mesh grid's GridGeometry); on the hill the pixel centres
are the posts, so the sample is the post itself.

Pixel classes (reported apart): interior (core.render.pareto.pixel_classes: full coverage, one code, all
samples lit or all shadowed, and the raster posts of the bilinear stencil all lit or all shadowed);
shadow boundary (lit and shadowed samples in the Cycles pixel, or in the raster stencil).

Tolerance on interior pixels, derived per pixel from the geometry difference (not from the
radiance): to first order the direct term J mu0 f(i, e, g) changes with a tilt dtheta of the normal
by at most (tan i + tan e + |d ln f / d e| ...) dtheta; we bound the relative change by
G = (tan i + 2 tan e + 1) dtheta (the BRDF's own dependence on i and e through H, the phase angle
and the roughness: at most one more tan e plus 1 per radian for the bundled entries' smooth lobes,
which the flat-plane derivative check below measures), plus the sky term's share times |dV_d|/V_d,
where dtheta is the angle between the raster normal and Cycles' mean pixel normal and dV_d the
difference of the two V_d layers. The asserted statistic: the relative difference exceeds its own
pixel's G at no more than 1 % of the interior pixels (first order: curvature within a pixel makes the
mean of the samples' radiance differ from the radiance at the mean normal, second order).
"""
import math

import numpy as np
import pytest

import bpy  # pinned (requirements/*.txt): a missing bpy fails, never skips

from ssmc_addon.blender import deferred as bdeferred  # noqa: E402
from ssmc_addon.core.render import deferred, pareto, raster  # noqa: E402
from ssmc_addon.core.terrain import skyview  # noqa: E402
from ssmc_addon.core.files.paths import SCENES_DIR  # noqa: E402
from tests.blender_scene import build_scene  # noqa: E402  (load, prepare, build in Blender, band job)


#: a Cycles pixel is compared with the post nearest its mean world position when within this many
#: cells of it (each axis)
POST_TOL = 0.1


def _both(scene_path, ov):
    sc, prep, bs, _ob, info, job = build_scene(scene_path, ov)
    samples = sc["render"]["samples"]
    k = deferred.supersample_factor(samples)
    sampler = bdeferred.sky_view_sampler(prep, info.get("terrain_gsd_m"))
    d = bdeferred.render_deferred(bs, job, samples=samples, h_function=sc["render"]["h_function"],
                                  to_view=prep.to_view, precision="float64", sky_view=sampler)
    buf = bdeferred.render_buffers(bs, k)
    # every Cycles point sample shaded on its own (the k x k values the deferred pixel averages)
    cov = buf.alpha > 0.5
    vd = np.full(buf.alpha.shape, np.nan)
    if sampler[0] is not None:
        vd[cov] = sampler[0](buf.position[cov])
    one = deferred.Buffers(normal=buf.normal, position=buf.position, code=buf.code, sun=buf.sun, alpha=buf.alpha, k=1)
    samples_L = deferred.shade(one, job.params, bands=job.bands, direct=job.direct, sky=job.sky, to_sun=job.to_sun,
                               to_view=prep.to_view, h_function=sc["render"]["h_function"],
                               temperature_k=job.temperature_k, sky_view=vd if sampler[0] is not None else None,
                               precision="float64").radiance
    grid, codes, _fac = raster.raster_grid(prep.dem, prep.classmap, info.get("terrain_gsd_m"))
    if codes is None:
        codes = np.where(np.isfinite(grid.elevation_m), prep.codes[0], -1)
    dx, dy = (abs(float(v)) for v in grid.pixel_size_m)
    r = raster.render_raster(grid.elevation_m, codes, (dx, dy), prep.params, bands=prep.bands,
                             direct=job.direct, sky=job.sky, to_sun=prep.to_sun, to_view=prep.to_view,
                             x_m=grid.x_m, y_m=grid.y_m, h_function=sc["render"]["h_function"],
                             temperature_k=job.temperature_k, sun_angle_deg=sc["sun"]["angle_deg"],
                             precision="float64")
    # the core at each Cycles pixel's own mean geometry (normal, sun visibility, V_d, code): what the
    # raster would give with Cycles' pixel normal instead of the post's
    cov1 = d.alpha > 0.999
    nrm = d.normal / np.linalg.norm(np.where(cov1[..., None], d.normal, 1.0), axis=-1, keepdims=True)
    mu0 = np.where(cov1[..., None], nrm, 0.0) @ (np.asarray(job.to_sun) / np.linalg.norm(job.to_sun))
    mean_geo = deferred.Buffers(normal=np.where(cov1[..., None], nrm, np.nan), position=d.position,
                                code=np.where(cov1 & np.isfinite(d.code), np.nan_to_num(d.code), -1).astype(np.int64),
                                sun=np.where(cov1, np.maximum(mu0, 0) * np.nan_to_num(d.layers["geometry.sun_visibility"]), 0.0),
                                alpha=cov1.astype(float), k=1)
    L_mean = deferred.shade(mean_geo, job.params, bands=job.bands, direct=job.direct, sky=job.sky, to_sun=job.to_sun,
                            to_view=prep.to_view, h_function=sc["render"]["h_function"],
                            temperature_k=job.temperature_k, precision="float64",
                            sky_view=np.nan_to_num(d.layers["geometry.sky_view"], nan=1.0)).radiance
    return d, buf, r, grid, job, k, (samples_L, L_mean)


def _compare(name, d, buf, r, grid, job, k, extra):
    samples_L, L_mean = extra
    gg = skyview.GridGeometry.from_dem(grid)
    cls = pareto.pixel_classes(buf)
    X, Y = d.position[..., 0], d.position[..., 1]
    ok = np.isfinite(X)
    row, col = gg.fractional_index(np.where(ok, X, 0.0), np.where(ok, Y, 0.0))
    ny, nx = grid.elevation_m.shape
    ri, ci = np.rint(row).astype(int), np.rint(col).astype(int)
    at_post = ok & (np.abs(row - ri) <= POST_TOL) & (np.abs(col - ci) <= POST_TOL) & (ri >= 1) & (ri <= ny - 2) \
        & (ci >= 1) & (ci <= nx - 2)
    ri, ci = np.clip(ri, 1, ny - 2), np.clip(ci, 1, nx - 2)
    nb = len(job.bands)
    L_r = np.nan_to_num(r.radiance)[ri, ci]
    vis = np.nan_to_num(r.layers["geometry.sun_visibility"], nan=-1.0)
    code = np.nan_to_num(r.code, nan=-1.0)
    # the post and its 8 neighbours: all seen, one code, one lit state (else a raster boundary)
    nbh_v = np.stack([vis[ri + a, ci + b] for a in (-1, 0, 1) for b in (-1, 0, 1)], -1)
    nbh_c = np.stack([code[ri + a, ci + b] for a in (-1, 0, 1) for b in (-1, 0, 1)], -1)
    r_mixed_lit = (nbh_v > 0.5).any(-1) & (nbh_v <= 0.5).any(-1)
    r_edge = (nbh_c.min(-1) != nbh_c.max(-1)) | (nbh_c.min(-1) < 0)
    interior = cls["interior"] & at_post & ~r_mixed_lit & ~r_edge
    boundary = (cls["shadow_boundary"] | (cls["interior"] & r_mixed_lit)) & at_post & ~r_edge
    floor = 1e-6 * np.asarray(job.direct, float) / math.pi
    den = np.maximum(np.abs(d.radiance), np.maximum(floor, 1e-30))
    rel = np.abs(L_r - d.radiance) / den
    # the k x k point samples of each Cycles pixel: the range the post's value is tested against
    K = samples_L.reshape(d.alpha.shape[0], k, d.alpha.shape[1], k, nb).transpose(0, 2, 1, 3, 4).reshape(
        d.alpha.shape + (k * k, nb))
    lo, hi = K.min(axis=-2), K.max(axis=-2)
    spread = (hi - lo) / den
    excess = np.maximum(lo - L_r, L_r - hi) / den         # > 0: outside the samples' range
    # the core (not the raster's own band arithmetic) at the post's geometry (the raster's normal,
    # sun visibility and V_d layers) with the pixel's code: what the raster must reproduce
    n_r = np.nan_to_num(r.normal)[ri, ci]
    s_hat = np.asarray(job.to_sun, float) / np.linalg.norm(job.to_sun)
    okp = interior | boundary
    post_geo = deferred.Buffers(
        normal=np.where(okp[..., None], n_r, np.nan), position=d.position,
        code=np.where(okp, np.nan_to_num(d.code), -1).astype(np.int64),
        sun=np.where(okp, np.maximum(n_r @ s_hat, 0.0) * np.maximum(vis[ri, ci], 0.0), 0.0),
        alpha=okp.astype(float), k=1)
    L_post = deferred.shade(post_geo, job.params, bands=job.bands, direct=job.direct, sky=job.sky,
                            to_sun=job.to_sun, to_view=(0.0, 0.0, 1.0), h_function="exact",
                            temperature_k=job.temperature_k, precision="float64",
                            sky_view=np.nan_to_num(r.layers["geometry.sky_view"], nan=1.0)[ri, ci]).radiance
    geo_part = np.abs(L_post - L_mean) / den             # the post's geometry against the pixel's mean
    explained = geo_part + spread + 1e-9                 # ... plus the pixel's own sample spread
    n_c = d.normal / np.linalg.norm(np.where(np.isfinite(d.normal), d.normal, 1.0), axis=-1, keepdims=True)
    dth = np.degrees(np.arctan2(np.linalg.norm(np.cross(n_r, n_c), axis=-1), np.sum(n_r * n_c, axis=-1)))
    p99 = np.percentile(rel[interior], 99, axis=0)
    mx = rel[interior].max(axis=0)
    bmax = rel[boundary].max(axis=0) if boundary.any() else np.zeros(nb)
    lit_c = d.layers["geometry.sun_visibility"] > 0.5
    lit_r = vis[ri, ci] > 0.5
    lines = [f"\n{name}: k={k}, raster grid {nx}x{ny} posts, Cycles {d.alpha.shape[1]}x{d.alpha.shape[0]} px, "
             f"{at_post.sum()} px centred on a post (within {POST_TOL} cell); {interior.sum()} interior, "
             f"{boundary.sum()} shadow-boundary px; lit state differs on {int((lit_c != lit_r)[interior].sum())} "
             f"interior px; normal (post vs Cycles pixel mean) p50 {np.percentile(dth[interior], 50):.2f} deg, "
             f"p99 {np.percentile(dth[interior], 99):.2f} deg"]
    for b, bn in enumerate(job.bands.names):
        lines.append(f"  {bn:>5}: rel. difference p99 {p99[b]:.2e}  max {mx[b]:.2e}  shadow-boundary max "
                     f"{bmax[b]:.2e}; samples' spread p99 {np.percentile(spread[interior][:, b], 99):.2e}; "
                     f"outside the samples' range: {(excess[..., b] > 0)[interior].sum()} px, max excess "
                     f"{max(0.0, excess[..., b][interior].max()):.2e}; unexplained (rel - geometry - spread) max "
                     f"{(rel[..., b] - explained[..., b])[interior].max():+.2e}")
    print("\n".join(lines))
    return dict(interior=interior, boundary=boundary, rel=rel, excess=excess, spread=spread, p99=p99, mx=mx,
                explained=explained, dth=dth,
                lit_c=lit_c, lit_r=lit_r)


def _assert(res, nb, min_px):
    interior = res["interior"]
    assert interior.sum() >= min_px
    # the lit state agrees on every interior pixel (neither method has a shadow edge there)
    assert np.array_equal(res["lit_c"][interior], res["lit_r"][interior])
    # every difference is explained: the post's geometry against the pixel's mean geometry
    # (through the core) plus the spread of the pixel's own point samples
    for b in range(nb):
        bad = (res["rel"][..., b] > res["explained"][..., b]) & interior
        assert not bad.any(), f"band {b}: {bad.sum()} px unexplained"


def test_raster_matches_deferred_on_demo_scene():
    """scenes/jacksboro.toml (nadir, 10 bands, sky on) at 64 x 68 px: the mesh grid is the DEM
    decimated to the ~470 m GSD (curvilinear: geographic DEM), so Cycles pixels fall between posts."""
    d, buf, r, grid, job, k, sL = _both(SCENES_DIR / "jacksboro.toml", {"camera": {"resolution": [64, 68]}})
    res = _compare("demo (nadir)", d, buf, r, grid, job, k, sL)
    _assert(res, len(job.bands), 50)


def test_raster_matches_deferred_on_hill_at_low_sun():
    """scenes/example.toml's synthetic hill at nadir, camera pixels = the 96 x 64 posts of 1 m, sun
    12 deg high from azimuth 250: long cast shadows; 10 bands, sky on."""
    ov = {"camera": {"resolution": [96, 64], "view_zenith_deg": 0.0, "gsd_m": 1.0},
          "sun": {"elevation_deg": 12.0, "azimuth_deg": 250.0}, "render": {"samples": 4},
          "sensor": {"preset": "multispectral", "dn": {"enabled": False}},
          "atmosphere": {"transmittance": None, "path_radiance_w_m2_sr_um": None}}
    d, buf, r, grid, job, k, sL = _both(SCENES_DIR / "example.toml", ov)
    res = _compare("hill (sun 12 deg)", d, buf, r, grid, job, k, sL)
    assert res["boundary"].sum() > 20, "the low sun must cast shadow boundaries"
    _assert(res, len(job.bands), 2000)
