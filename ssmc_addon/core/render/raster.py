"""The raster render method: the orthorectified image on the DEM's own grid, no Blender process.

An Earth-observation product is an image on a map grid. Where the camera is orthographic and its
pixels are the posts of the terrain mesh's grid (the DEM, or the DEM decimated by an integer factor
by core.terrain.dem.decimate: the grid blender.terrain meshes and blender.deferred computes V_d on), every
pixel's geometry comes from the grid itself, so nothing needs a ray tracer:

- facet normals: `mesh_normals`, the mean of the four quad facets' normals around the post
  (corner-angle weighted: the terrain mesh's own vertex normal, which Cycles interpolates); the
  sky-view factor uses core.terrain.skyview.facet_normals (central differences), as the deferred method's
  V_d field does;
- i, e, psi: from that normal, the sun vector and the (constant) view vector;
- cast shadows: the horizon elevation in the sun's azimuth (core.terrain.skyview.horizon_tan) against the
  sun's elevation: lit where the sun is above it (a collimated sun); with a sun disc of diameter
  `angle_deg` the visible fraction of the disc above the horizon (circular segment);
- occlusion of the view (oblique orthographic views): a post is seen where the view elevation
  is above its horizon in the view azimuth, else it is left out (alpha 0);
- the sky-view factor V_d: core.terrain.skyview.view_factor on the horizons of SKY_AZIMUTHS sectors
  (the deferred method's sectors, growth and search distance), with the post's own normal;
- every band: core.render.deferred.shade on a one-sample-per-pixel core.render.deferred.Buffers (normal,
  position, code, sun factor S = mu0 vis), i.e. core.render.bandkernel.band_radiance.

Horizons at any relief (issue #30 item 2): beyond NEAR_POSTS posts the horizons come from the
far field (core.terrain.skyview.far_field), computed once for the whole grid on a pyramid level coarser by
PYRAMID_FACTOR; the full-resolution march stops at NEAR_POSTS posts. So a tile of the Dask path
needs a halo of NEAR_POSTS + 2 posts whatever the relief, and reads the whole-area far field.

Dask (optional): with `chunks` the grid is a dask array and each block is shaded by
dask.array.map_overlap with the halo as overlap (boundary "none"): equal to the numpy path
(tested bit for bit). Without dask (or chunks None) one numpy call does the whole grid.

What differs from the Cycles deferred render of the same scene (docs/render.md "Raster method"):
the deferred method shades Cycles' point samples of the mesh (k x k per pixel, each at its own
point of the triangulated quads, Blender's interpolated vertex normals, ray-traced shadows), the
raster method the post itself (central-difference normal, horizon shadows); the same V_d field.
"""
from __future__ import annotations

import contextlib
import math
import time
from dataclasses import dataclass

import numpy as np

from ...errors import SSMCInputError
from ..terrain import skyview
from ..terrain.skyview import NEAR_POSTS, PYRAMID_FACTOR, SKY_AZIMUTHS, SKY_GROWTH

__all__ = ["RasterResult", "render_raster", "raster_geometry", "mesh_normals", "AreaHorizons", "area_horizons", "area_horizons_from_level", "applies", "raster_grid", "sun_disc_fraction",
           "halo_posts", "REL_GRID_TOL", "heap_reuse"]

#: the camera's pixel and the grid's spacing are "equal" within this relative difference
REL_GRID_TOL = 1e-6
#: growth of the marching steps of the shadow horizon (0: one cell every step, exact to the grid)
SHADOW_GROWTH = 0.0


@dataclass
class RasterResult:
    """radiance (ny, nx, nb) W m^-2 sr^-1 um^-1; alpha (ny, nx) (1 on a seen post, 0 on nodata
    or a post hidden from an oblique view); normal, position (ny, nx, 3); code (ny, nx) float (NaN
    off terrain); layers: core.files.outputs.OPTIONAL_CHANNELS (sun visibility, sky view, X, Y);
    info: what was computed (distances in m, posts, seconds) for render.json."""
    radiance: np.ndarray
    alpha: np.ndarray
    normal: np.ndarray
    position: np.ndarray
    code: np.ndarray
    layers: dict
    info: dict


def sun_disc_fraction(elev_rad, horizon_rad, angle_rad):
    """Fraction of the sun's disc (diameter angle_rad; 0 = a point) above a horizon at horizon_rad
    when its centre is at elev_rad (radians): a straight horizon across the disc, the circular
    segment's area over the disc's. 1 / 0 for a point sun above / not above."""
    t = np.asarray(elev_rad, float) - np.asarray(horizon_rad, float)
    if angle_rad <= 0.0:
        return (t > 0.0).astype(float)
    u = np.clip(t / (0.5 * angle_rad), -1.0, 1.0)
    return 0.5 + (np.arcsin(u) + u * np.sqrt(1.0 - u * u)) / math.pi


def halo_posts(near_m: float, spacing_m) -> int:
    """Posts of overlap a block needs: the near-field march (near_m) plus the bilinear neighbour
    and the normals' central difference."""
    return int(math.ceil(near_m / min(spacing_m) - 1e-9)) + 2


def mesh_normals(z, spacing_m) -> np.ndarray:
    """Unit normals (ny, nx, 3) (east, north, up) of the posts as the terrain mesh has them: the
    mean of the normals of the (up to four) quad facets around the post, each facet's normal by
    Newell's method (for a quad: the cross product of its diagonals), weighted by the facet's
    corner angle at the post -- Blender's vertex normal of blender.terrain's quad grid, which
    Cycles interpolates over the facets (smooth shading). NaN where the post is NaN; a post with
    no complete facet takes core.terrain.skyview.facet_normals' (central differences)."""
    z = np.asarray(z, dtype=np.float64)
    dx, dy = (float(v) for v in spacing_m)
    # the quad (i, j) has corners a = NW (i, j), b = NE (i, j+1), c = SE (i+1, j+1), d = SW (i+1, j);
    # its edges: ht = z_b - z_a, hb = z_c - z_d (east), vl = z_d - z_a, vr = z_c - z_b (south)
    ht, hb = z[:-1, 1:] - z[:-1, :-1], z[1:, 1:] - z[1:, :-1]
    vl, vr = z[1:, :-1] - z[:-1, :-1], z[1:, 1:] - z[:-1, 1:]
    # Newell's normal of the quad = (c - a) x (b - d) = (-dy (ht + hb), dx (vl + vr), 2 dx dy)
    fx, fy = -dy * (ht + hb), dx * (vl + vr)
    fz = 2.0 * dx * dy
    inv = 1.0 / np.sqrt(fx * fx + fy * fy + fz * fz)
    fx *= inv
    fy *= inv
    fz = fz * inv
    ok = np.isfinite(fx) & np.isfinite(fy)
    fx, fy, fz = (np.where(ok, c, 0.0) for c in (fx, fy, fz))
    # the corner angle between an east edge (+-dx, 0, e) and a south/north edge (0, +-dy, g):
    # atan2(|u x v|, u . v), |u x v|^2 = dy^2 e^2 + dx^2 g^2 + dx^2 dy^2, u . v = e g (signs by corner)
    dd = (dx * dy) ** 2
    sh = [(dy * ht) ** 2, (dy * hb) ** 2]
    sv = [(dx * vl) ** 2, (dx * vr) ** 2]
    corners = (((slice(0, -1), slice(0, -1)), sh[0] + sv[0], ht * vl),         # a: edges to b and d
               ((slice(0, -1), slice(1, None)), sh[0] + sv[1], -(ht * vr)),    # b: to c and a
               ((slice(1, None), slice(1, None)), sh[1] + sv[1], hb * vr),     # c: to d and b
               ((slice(1, None), slice(0, -1)), sh[1] + sv[0], -(hb * vl)))    # d: to a and c
    acc = np.zeros((3,) + z.shape)
    for sl, cr2, dot in corners:
        w = np.where(ok, np.arctan2(np.sqrt(cr2 + dd), dot), 0.0)
        acc[0][sl] += fx * w
        acc[1][sl] += fy * w
        acc[2][sl] += fz * w
    nrm = np.sqrt(acc[0] * acc[0] + acc[1] * acc[1] + acc[2] * acc[2])
    pos = nrm > 0
    acc /= np.where(pos, nrm, 1.0)
    out = np.moveaxis(acc, 0, -1)
    if not pos.all():
        out = np.where(pos[..., None], out, skyview.facet_normals(z, (dx, dy)))
    return np.where(np.isfinite(z)[..., None], out, np.nan)


def _distances(z, spacing, to_sun, sun_angle_deg, near_posts):
    return _distances_of(float(np.nanmax(z) - np.nanmin(z)), z.shape, spacing, to_sun, sun_angle_deg, near_posts)


def _distances_of(relief, shape, spacing, to_sun, sun_angle_deg, near_posts):
    """(relief, sky, shadow, near) m of a grid of `shape` posts and `relief` m (`_distances`)."""
    dx, dy = spacing
    diag = skyview.default_max_distance_m(shape, spacing)
    sky_d = skyview.sky_search_distance_m(relief, shape, spacing)
    elev = math.asin(max(min(float(to_sun[2]), 1.0), -1.0))
    low = max(elev - 0.5 * math.radians(sun_angle_deg), 1e-6)
    shadow_d = float(max(min(relief / math.tan(low) + 2 * max(dx, dy), diag), min(dx, dy)))
    near_m = float(near_posts) * min(dx, dy)
    return relief, sky_d, shadow_d, near_m


def _view_distance(relief, z, spacing, to_view):
    """Search distance (m) of the view's horizon (oblique views): relief / tan(view elevation) +
    2 cells, at most the grid's diagonal; 0 at nadir (nothing hides a post from straight above).
    z: the grid, or its shape."""
    v = np.asarray(to_view, float) / np.linalg.norm(to_view)
    if v[2] >= 1.0 - 1e-12:
        return 0.0
    el = math.asin(min(float(v[2]), 1.0))
    diag = skyview.default_max_distance_m(np.shape(z) if np.ndim(z) == 2 else tuple(z), spacing)
    return float(max(min(relief / math.tan(el) + 2 * max(spacing), diag), min(spacing)))


def _even_chunks(n, c):
    """n split into max(1, n // c) near-equal blocks, each at least c long (the last block of a
    plain split may be shorter than the halo, which map_overlap would rechunk)."""
    m = max(1, n // max(1, c))
    base, extra = divmod(n, m)
    return tuple(base + (1 if k < extra else 0) for k in range(m))


def _azimuth_of(v):
    return math.atan2(float(v[0]), float(v[1])) % (2.0 * math.pi)


def sky_z_ref(z, z_range=None) -> float:
    """The reference elevation (m) of the float32 sky march: the middle of z's range (or of
    `z_range` (min, max) m, z then unused), rounded to a float32 value (so |z - z_ref| <= relief / 2
    and float32 rounds it to <= ulp(relief / 2) / 2)."""
    lo, hi = (float(np.nanmin(z)), float(np.nanmax(z))) if z_range is None else (float(v) for v in z_range)
    return float(np.float32(0.5 * (lo + hi)))


def sky_float32_bound(relief_m: float, spacing_m) -> float:
    """Upper bound on |V_d(float32) - V_d(float64)| of `raster_geometry`'s sky term (dimensionless).
    Derivation: the march differences z(d) - z0 of z - z_ref (|z - z_ref| <= relief / 2) carry the
    float32 rounding of both samples and of the interpolation, <= 2 ulp(relief / 2) m, and the
    tangent (z(d) - z0) / d (d >= one spacing) <= 2 ulp / spacing + 4 eps32 tan_max (tan_max =
    relief / spacing); a horizon error dh (|dh| <= |dT|) changes a sector's hidden sky by at most
    2 sin t (n . d) dh <= 2 dh (the derivative of Dozier & Frew's integrand), so V_d by <= 2 max
    |dT|; plus the float32 evaluation of the n sector terms and their sum, <= 64 eps32 (24 terms
    of ~20 rounded operations of magnitude <= 2, averaged; generous)."""
    eps = float(np.finfo(np.float32).eps)
    dmin = float(min(spacing_m))
    r = max(0.5 * float(relief_m), 1e-30)
    ulp = float(np.spacing(np.float32(r)))
    return 2.0 * (2.0 * ulp / dmin + 4.0 * eps * float(relief_m) / dmin) + 64.0 * eps


def raster_geometry(z, spacing_m, to_sun, to_view, *, sun_angle_deg: float = 0.0, sky: bool = True,
                    sky_distance_m: float, shadow_distance_m: float, view_distance_m: float = 0.0, far=None,
                    offset=(0, 0), z_ref: float | None = None, inner=None) -> dict:
    """Per-post geometry of the grid `z` (m, row 0 north; spacing (dx, dy) m): normal (ny, nx, 3),
    vis (sun visibility in [0, 1]), svf (V_d, or None without sky), seen (bool: the view reaches
    the post). far: {"sun": FarField, "view": FarField | None, "sky": FarField | None} of the
    whole grid (None: no far field, the full march out to the distances) and `offset` the
    (row, col) of z's first post in that grid (a Dask block).
    The sun's and the view's horizons (binary shadows and occlusion) are marched in float64; the
    sky's SKY_AZIMUTHS sectors in float32 on z - z_ref (z_ref: the whole area's `sky_z_ref`, the
    same for every block; None: z's own), with V_d from the horizons' tangents
    (skyview.view_factor_streamed(tangent=True)): within `sky_float32_bound` of float64.
    inner (r0, r1, c0, c1): the geometry of those posts only (arrays of that shape; the horizons
    sample all of z, the normals the posts' neighbours): a Dask block's interior, its halo read but
    not computed; equal to that crop of the whole grid's geometry bit for bit (tested)."""
    far = far or {}
    dx, dy = spacing_m
    ny, nx = z.shape
    r0, r1, c0, c1 = (0, ny, 0, nx) if inner is None else (int(w) for w in inner)
    win = (r0, r1, c0, c1)
    # normals from the window and its neighbour ring (what a post's quads and central differences use)
    e0, e1, f0, f1 = max(r0 - 1, 0), min(r1 + 1, ny), max(c0 - 1, 0), min(c1 + 1, nx)
    crop = (slice(r0 - e0, r1 - e0), slice(c0 - f0, c1 - f0))
    normal = mesh_normals(z[e0:e1, f0:f1], (dx, dy))[crop]
    grid_normal = skyview.facet_normals(z[e0:e1, f0:f1], (dx, dy))[crop]   # V_d's, as blender.deferred
    zw = z[r0:r1, c0:c1]
    s = np.asarray(to_sun, float)
    el_sun = math.asin(max(min(s[2] / np.linalg.norm(s), 1.0), -1.0))
    t_sun = skyview.horizon_tan(z, (dx, dy), [_azimuth_of(s)], max_distance_m=shadow_distance_m,
                                growth=SHADOW_GROWTH, far=far.get("sun"), offset=offset, window=win)[0]
    vis = sun_disc_fraction(el_sun, np.arctan(t_sun), math.radians(sun_angle_deg))
    v = np.asarray(to_view, float)
    v = v / np.linalg.norm(v)
    seen = np.isfinite(zw)
    if v[2] < 1.0 - 1e-12:            # oblique: posts behind terrain in the view azimuth are hidden
        t_view = skyview.horizon_tan(z, (dx, dy), [_azimuth_of(v)], max_distance_m=view_distance_m,
                                     growth=SHADOW_GROWTH, far=far.get("view"), offset=offset, window=win)[0]
        seen &= np.arctan(t_view) < math.asin(v[2])
    svf = None
    if sky:
        phis = skyview.azimuths(SKY_AZIMUTHS)
        far_sky = far.get("sky")

        zr = sky_z_ref(z) if z_ref is None else float(z_ref)
        z32 = (z - zr).astype(np.float32)

        def horizon(k):          # one sector at a time: the n horizon grids are never held together
            ff = far_sky.sector(k) if far_sky is not None else None
            return skyview.horizon_tan(z32, (dx, dy), phis[k:k + 1], max_distance_m=sky_distance_m,
                                       growth=SKY_GROWTH, far=ff, offset=offset, z_ref=zr, window=win)[0]
        up = np.where(np.isfinite(grid_normal), grid_normal, (0.0, 0.0, 1.0)).astype(np.float32)
        v32 = skyview.view_factor_streamed(horizon, phis, up, tangent=True)
        svf = np.where(np.isfinite(zw), v32.astype(np.float64), np.nan)
    return {"normal": normal, "vis": np.where(np.isfinite(zw), vis, 0.0), "svf": svf, "seen": seen}


@dataclass(frozen=True)
class AreaHorizons:
    """What a whole area's raster render shares between its windows (`area_horizons`): relief
    (m), the search distances (m) of the sky, the shadows and an oblique view's occlusion, the near
    field (posts and m), the pyramid factor, the far fields ({"sun" | "view" | "sky":
    core.terrain.skyview.FarField}), the halo a window needs (posts) and the reference elevation (m) of
    the float32 sky march (`sky_z_ref` of the whole area)."""
    relief_m: float
    sky_m: float
    shadow_m: float
    view_m: float
    near_posts: int
    near_m: float
    factor: int
    far: dict
    halo_posts: int
    z_ref_m: float = 0.0


def area_horizons(z, spacing_m, *, to_sun, to_view, sky: bool = True, sun_angle_deg: float = 0.0,
                  near_posts: int = NEAR_POSTS, factor: int = PYRAMID_FACTOR) -> AreaHorizons:
    """The search distances and far fields of a whole area `z` (m; spacing (dx, dy) m), computed
    once: a window of the area rendered with them (render_raster(area=, offset=)) equals the
    whole render at its posts `halo_posts` or more from the window's edges. They use only the
    area's shape, elevation range and pyramid level: `area_horizons_from_level` takes those (a
    driver that reads the area by windows, core.scale.rastertiles) and equals this bit for bit."""
    z = np.asarray(z, dtype=np.float64)
    f = int(factor)
    level = skyview.pyramid_level(z, f) if min(z.shape) >= 2 * f else None
    return area_horizons_from_level(z.shape, (float(np.nanmin(z)), float(np.nanmax(z))), level, spacing_m,
                                    to_sun=to_sun, to_view=to_view, sky=sky, sun_angle_deg=sun_angle_deg,
                                    near_posts=near_posts, factor=f)


def area_horizons_from_level(shape, z_range, level, spacing_m, *, to_sun, to_view, sky: bool = True,
                             sun_angle_deg: float = 0.0, near_posts: int = NEAR_POSTS,
                             factor: int = PYRAMID_FACTOR) -> AreaHorizons:
    """`area_horizons` of an area of `shape` (ny, nx) posts from its elevation range z_range (min,
    max) m and its pyramid level (core.terrain.skyview.pyramid_level(z, factor); None where the
    grid is smaller than 2 x factor posts a side, which has no far field): never the whole grid."""
    shape = tuple(int(v) for v in shape)
    spacing = tuple(float(v) for v in np.broadcast_to(np.asarray(spacing_m, float), (2,)))
    s = np.asarray(to_sun, float) / np.linalg.norm(to_sun)
    v = np.asarray(to_view, float) / np.linalg.norm(to_view)
    f = int(factor)
    relief, sky_d, shadow_d, near_m = _distances_of(float(z_range[1] - z_range[0]), shape, spacing, s,
                                                    sun_angle_deg, int(near_posts))
    view_d = _view_distance(relief, shape, spacing, v)
    far = {}
    if min(shape) >= 2 * f:
        if level is None:
            raise SSMCInputError(f"a {shape[0]} x {shape[1]} grid needs its x{f} pyramid level", field="level")
        far = _far_fields(level, shape, spacing, s, v, sky, sky_d, shadow_d, view_d, near_m, f)
    reach = max(sky_d if sky else 0.0, shadow_d, view_d)
    # every search longer than the near field has a far field (unless the grid is too small for the
    # pyramid: then the whole search is the halo)
    halo = halo_posts(min(near_m, reach) if min(shape) >= 2 * f else reach, spacing)
    return AreaHorizons(relief_m=relief, sky_m=sky_d, shadow_m=shadow_d, view_m=view_d, near_posts=int(near_posts),
                        near_m=near_m, factor=f, far=far, halo_posts=int(halo),
                        z_ref_m=sky_z_ref(None, z_range))


def _far_fields(level, shape, spacing, to_sun, to_view, sky, sky_d, shadow_d, view_d, near_m, factor):
    """The whole grid's far fields from its pyramid level (None where the near field covers the distance)."""
    out = {}
    kw = dict(near_m=near_m, factor=factor)
    if shadow_d > near_m:
        out["sun"] = skyview.far_field_from_level(level, shape, spacing, [_azimuth_of(to_sun)],
                                                  max_distance_m=shadow_d, growth=SHADOW_GROWTH, **kw)
    if view_d > near_m:
        out["view"] = skyview.far_field_from_level(level, shape, spacing, [_azimuth_of(to_view)],
                                                   max_distance_m=view_d, growth=SHADOW_GROWTH, **kw)
    if sky and sky_d > near_m:
        out["sky"] = skyview.far_field_from_level(level, shape, spacing, skyview.azimuths(SKY_AZIMUTHS),
                                                  max_distance_m=sky_d, growth=SKY_GROWTH, **kw)
    return out


def _shade(z, codes, X, Y, geo, params, *, bands, direct, sky, to_sun, to_view, h_function, temperature_k,
           threads, precision):
    """(radiance (ny, nx, nb), Buffers, V_d): core.render.deferred.shade on one sample per post."""
    from .deferred import Buffers, shade
    valid = np.isfinite(z) & geo["seen"] & (codes >= 0)
    s = np.asarray(to_sun, float)
    s = s / np.linalg.norm(s)
    n = np.where(valid[..., None], geo["normal"], 0.0)
    mu0 = n @ s
    buf = Buffers(normal=np.where(valid[..., None], geo["normal"], np.nan),
                  position=np.stack([np.broadcast_to(X, z.shape), np.broadcast_to(Y, z.shape),
                                     np.where(valid, z, np.nan)], axis=-1),
                  code=np.where(valid, codes, -1).astype(np.int64),
                  sun=np.where(valid, np.maximum(mu0, 0.0) * geo["vis"], 0.0),
                  alpha=valid.astype(float), k=1)
    svf = geo["svf"]
    sh = shade(buf, params, bands=bands, direct=direct, sky=sky, to_sun=s, to_view=np.asarray(to_view, float),
               h_function=h_function, temperature_k=temperature_k, sky_view=svf, threads=threads,
               precision=precision)
    return sh, buf, svf


def render_raster(z, codes, spacing_m, params: dict, *, bands, direct, sky, to_sun, to_view, x_m=None, y_m=None,
                  h_function: str = "exact", temperature_k=None, sun_angle_deg: float = 0.0, threads: int = 1,
                  precision: str = "float32", chunks=None, near_posts: int = NEAR_POSTS,
                  factor: int = PYRAMID_FACTOR, area: "AreaHorizons | None" = None,
                  offset=(0, 0)) -> RasterResult:
    """Every band of the orthorectified image on the grid `z` (module doc).

    z: (ny, nx) elevation (m, row 0 north, NaN nodata); codes: (ny, nx) SSMC codes (< 0: none);
    spacing_m: (dx, dy) m; params: {code: HapkeParams over the bands}; bands: core.physics.spectral.BandSet;
    direct, sky: J and E_sky per band (W m^-2 um^-1); to_sun, to_view: unit vectors (world);
    x_m, y_m: the posts' local easting / northing (m; default a regular grid centred on 0);
    sun_angle_deg: the sun disc's diameter (deg); chunks: None (numpy) or the block size in posts
    (int or (rows, cols)) of the Dask path (blocks at least the halo); near_posts, factor: the
    near field (posts) and the pyramid factor of the far field.
    area, offset: a window of a larger area (a tile read with its halo): `area_horizons` of the
    whole area (its far fields and search distances, computed once) and the (row, col) of z's
    first post in the area's grid; the window's posts at least `area.halo_posts` from its edges
    then equal the whole area's render bit for bit (tested). near_posts / factor come from area."""
    t0 = time.perf_counter()
    z = np.asarray(z, dtype=np.float64)
    codes = np.asarray(codes)
    if codes.shape != z.shape:
        raise SSMCInputError(f"codes have shape {codes.shape}, the grid {z.shape}", field="codes")
    if codes.dtype.kind not in "iu":
        raise SSMCInputError("codes must be integers (negative: no code)", field="codes")
    spacing = tuple(float(v) for v in np.broadcast_to(np.asarray(spacing_m, float), (2,)))
    if not all(math.isfinite(v) and v > 0 for v in spacing):
        raise SSMCInputError(f"grid spacing {spacing_m!r} must be finite and > 0 (m)", field="spacing_m")
    ny, nx = z.shape
    if x_m is None or y_m is None:
        x_m = ((np.arange(nx) - 0.5 * (nx - 1)) * spacing[0])[None, :]
        y_m = ((0.5 * (ny - 1) - np.arange(ny)) * spacing[1])[:, None]
    X = np.broadcast_to(np.asarray(x_m, float), z.shape)
    Y = np.broadcast_to(np.asarray(y_m, float), z.shape)
    to_sun = np.asarray(to_sun, float) / np.linalg.norm(to_sun)
    to_view = np.asarray(to_view, float) / np.linalg.norm(to_view)
    if to_view[2] <= 0.0:
        raise SSMCInputError("the view must come from above the horizon", field="to_view")
    has_sky = bool(np.any(np.asarray(sky, float) > 0))
    if area is None:
        area = area_horizons(z, spacing, to_sun=to_sun, to_view=to_view, sky=has_sky, sun_angle_deg=sun_angle_deg,
                             near_posts=near_posts, factor=factor)
        offset = (0, 0)
    relief, sky_d, shadow_d, view_d, near_m = area.relief_m, area.sky_m, area.shadow_m, area.view_m, area.near_m
    near_posts, factor, far = area.near_posts, area.factor, area.far
    t_far = time.perf_counter() - t0
    nb = len(bands)
    kw = dict(bands=bands, direct=direct, sky=sky, to_sun=to_sun, to_view=to_view, h_function=h_function,
              temperature_k=temperature_k, threads=threads, precision=precision)
    gkw = dict(sun_angle_deg=sun_angle_deg, sky=has_sky, sky_distance_m=sky_d, shadow_distance_m=shadow_d,
               view_distance_m=view_d, z_ref=area.z_ref_m)
    halo = area.halo_posts
    how = "numpy"
    if chunks is not None:
        try:
            import dask.array as da
        except ImportError:
            da = None
        if da is not None:
            how = "dask"
    off0 = (int(offset[0]), int(offset[1]))
    if how == "numpy":
        geo = raster_geometry(z, spacing, to_sun, to_view, far=far, offset=off0, **gkw)
        sh, _buf, svf = _shade(z, codes, X, Y, geo, params, **kw)
        radiance, vis_layer, alpha = sh.radiance, geo["vis"], sh.alpha
        svf_all = svf
        n_blocks = 1
    else:
        ch = (int(chunks), int(chunks)) if np.ndim(chunks) == 0 else tuple(int(c) for c in chunks)
        ch = (max(ch[0], halo), max(ch[1], halo))      # map_overlap needs blocks at least the halo
        stack = np.stack([z, codes.astype(np.float64), X, Y], axis=-1)
        zd = da.from_array(stack, chunks=(_even_chunks(ny, ch[0]), _even_chunks(nx, ch[1]), 4))
        rows_c, cols_c = zd.chunks[0], zd.chunks[1]
        r_starts = np.concatenate([[0], np.cumsum(rows_c)])
        c_starts = np.concatenate([[0], np.cumsum(cols_c)])
        nc = nb + 3                                      # radiance, alpha, vis, svf

        def block(a, block_info=None):
            i, j = block_info[0]["chunk-location"][:2]
            lr = halo if i > 0 else 0
            lc = halo if j > 0 else 0
            off = (off0[0] + int(r_starts[i]) - lr, off0[1] + int(c_starts[j]) - lc)
            zb = np.ascontiguousarray(a[..., 0])
            inner = (lr, lr + rows_c[i], lc, lc + cols_c[j])
            isl = (slice(inner[0], inner[1]), slice(inner[2], inner[3]))
            cb = np.rint(a[..., 1][isl]).astype(np.int64)
            # the block's own posts only: the halo is read (horizons, normals) but neither its
            # geometry nor its radiance is computed
            geo = raster_geometry(zb, spacing, to_sun, to_view, far=far, offset=off, inner=inner, **gkw)
            sh, _buf, svf = _shade(zb[isl], cb, a[..., 2][isl], a[..., 3][isl], geo, params, **kw)
            return np.concatenate([sh.radiance, sh.alpha[..., None], geo["vis"][..., None],
                                   (svf if svf is not None else np.ones(cb.shape))[..., None]], axis=-1)

        res = da.map_overlap(block, zd, depth={0: halo, 1: halo, 2: 0}, boundary="none", trim=False,
                             dtype=np.float64, chunks=(rows_c, cols_c, (nc,)), meta=np.empty((0, 0, 0)))
        out = res.compute(scheduler="threads" if threads > 1 else "synchronous")
        radiance, alpha, vis_layer = out[..., :nb], out[..., nb], out[..., nb + 1]
        svf_all = out[..., nb + 2] if has_sky else None
        n_blocks = len(rows_c) * len(cols_c)
        geo = {"normal": mesh_normals(z, spacing), "seen": alpha > 0.5}
    valid = alpha > 0.5
    normal = np.where(valid[..., None], geo["normal"], np.nan)
    position = np.where(valid[..., None], np.stack([X, Y, z], axis=-1), np.nan)
    code = np.where(valid, codes, np.nan).astype(float)
    layers = {"geometry.sun_visibility": np.where(valid, vis_layer, np.nan),
              "geometry.sky_view": np.where(valid, svf_all if svf_all is not None else 1.0, np.nan),
              "position.X": np.where(valid, X, np.nan), "position.Y": np.where(valid, Y, np.nan)}
    info = {"grid_px": [int(nx), int(ny)], "spacing_m": list(spacing), "relief_m": relief,
            "shadow_search_m": shadow_d, "sky_search_m": sky_d if has_sky else None,
            "view_search_m": view_d or None,
            "sky_azimuths": SKY_AZIMUTHS, "sky_growth": SKY_GROWTH, "near_field_posts": int(near_posts),
            "near_field_m": near_m, "pyramid_factor": int(factor) if far else None,
            "far_field": sorted(far), "halo_posts": int(halo), "arrays": how, "blocks": n_blocks,
            "seconds": round(time.perf_counter() - t0, 3), "far_field_seconds": round(t_far, 3)}
    return RasterResult(radiance=radiance, alpha=alpha, normal=normal, position=position, code=code,
                        layers=layers, info=info)


# --- the process's heap during a raster render ---------------------------------------------------

#: glibc mallopt parameters (malloc.h) and their documented defaults
_M_TRIM_THRESHOLD, _M_MMAP_MAX = -1, -4
_GLIBC_DEFAULTS = {_M_TRIM_THRESHOLD: 128 * 1024, _M_MMAP_MAX: 65536}


@contextlib.contextmanager
def heap_reuse():
    """Keep freed large arrays in the heap for the next allocation during the block (glibc only:
    mallopt M_MMAP_MAX = 0, M_TRIM_THRESHOLD = 2^31 - 1), then restore glibc's defaults and return the
    free heap to the system (malloc_trim). Why: every numpy array above glibc's mmap threshold
    (<= 32 MiB; a 2048^2 float64 plane is 32 MiB) is a fresh mmap whose pages the kernel zeroes on
    first touch and unmaps on free: a 2048^2 px, 10-band raster render's ~3.6e5 page faults cost ~4
    system CPU-s of its ~25 (benchmarks/bench_scaleout.py --part pipeline; docs/scaleout.md). Same
    arithmetic, same pixels; the peak RSS grows by the freed arrays the heap keeps (~+9 %).
    Yields what it did (a string for render.json); a no-op off glibc."""
    import ctypes
    import ctypes.util
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        mallopt, trim = libc.mallopt, libc.malloc_trim
        ok = bool(mallopt(_M_MMAP_MAX, 0)) and bool(mallopt(_M_TRIM_THRESHOLD, ctypes.c_int(2**31 - 1)))
    except (OSError, AttributeError):
        ok = False
    if not ok:
        yield "default allocator"
        return
    try:
        yield "glibc heap kept across arrays (mallopt M_MMAP_MAX 0, M_TRIM_THRESHOLD 2^31-1; restored after)"
    finally:
        for k, v in _GLIBC_DEFAULTS.items():
            mallopt(k, v)
        trim(0)


# --- where the method applies ------------------------------------------------------------------

def raster_grid(dem, classmap, gsd_m, *, crop: bool = True):
    """(grid DEM, codes (ny, nx) int, decimation (ky, kx)) for a camera GSD (m): the grid the
    terrain mesh is built from (core.terrain.dem.mesh_grid: decimate to gsd_m, then crop_to_valid; as
    blender.terrain and blender.deferred.mesh_grid_sky_view). codes: the class map's (-1 on nodata).
    crop False: decimated only (a tile's window of an area, core.scale.rastertiles: its nodata
    border is the area's, not its own)."""
    from ..terrain.dem import decimate, mesh_grid
    if crop:
        g, cm, fac, _crop = mesh_grid(dem, gsd_m, classmap)
    else:
        g, cm, fac = decimate(dem, gsd_m, classmap)
    if cm is None:
        codes = None
    else:
        codes = np.where(cm.valid & np.isfinite(g.elevation_m), cm.codes, -1).astype(np.int64)
    return g, codes, fac


def applies(scene_cfg, dem, gsd_m, *, requested: bool) -> tuple[bool, str]:
    """(applies, why) for a resolved scene (core.render.scene dict), its DEM and the camera's GSD (m; None:
    fit to the terrain). The raster method needs an orthographic camera, max_bounces 0, sky_view
    "dem" and a DEM (not the flat plane). Chosen automatically (`requested` False: method "auto",
    no [render] accuracy) only where it renders the very image the camera frames: a nadir view
    whose pixel is the grid's spacing after decimation (square cells, within REL_GRID_TOL) and whose
    resolution is the grid's size; `requested` (method "raster"): any orthographic view, on that
    grid (an oblique view gives the orthorectified product, not the camera's image plane)."""
    r = scene_cfg["render"]
    cam = scene_cfg["camera"]
    if scene_cfg["terrain"]["dem"] is None:
        return False, "raster: needs a DEM (the flat calibration plane is framed by the camera)"
    if cam["projection"] != "orthographic":
        return False, "raster: needs an orthographic camera"
    if int(r["max_bounces"]) > 0 or r.get("sky_view", "dem") != "dem":
        return False, "raster: needs max_bounces 0 and sky_view 'dem'"
    if requested:
        return True, "raster: requested (orthographic view on the DEM grid)"
    if r.get("accuracy") is not None:
        return False, "raster: not a rung of [render] accuracy's table"
    if abs(float(cam["view_zenith_deg"])) > 0.0:
        return False, "raster: auto only at nadir (an oblique raster is the orthorectified product)"
    if gsd_m is None:
        return False, "raster: the camera's GSD is not the DEM grid's"
    g, _codes, _fac = raster_grid(dem, None, scene_cfg["terrain"]["target_gsd_m"] or gsd_m)
    X, Y = g.x_m, g.y_m
    if not (X.shape[0] == 1 and Y.shape[-1] == 1):
        return False, "raster: the DEM grid is not regular in local metres (a geographic DEM)"
    dx, dy = (abs(float(v)) for v in g.pixel_size_m)
    if abs(dx - gsd_m) > REL_GRID_TOL * gsd_m or abs(dy - gsd_m) > REL_GRID_TOL * gsd_m:
        return False, f"raster: the camera's GSD {gsd_m:g} m is not the grid's spacing {dx:g} x {dy:g} m"
    w, h = cam["resolution"]
    if (int(w), int(h)) != (g.shape[1], g.shape[0]):
        return False, f"raster: the resolution {w}x{h} px is not the grid's {g.shape[1]}x{g.shape[0]} posts"
    return True, f"raster: nadir orthographic view on the {g.shape[1]}x{g.shape[0]} DEM grid"
