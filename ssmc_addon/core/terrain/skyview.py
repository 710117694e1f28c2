"""Sky-view factor of terrain facets from a DEM's horizon angles (bpy-free, numpy).

The sky term of the rendering equation needs, per facet, the fraction of an isotropic sky's
irradiance that reaches it. Standard terrain-radiation approach (Dozier & Frew 1990, IEEE TGRS 28:
963, "Rapid calculation of terrain parameters for radiation modeling from digital elevation model
data", Eq. 7-10; Dozier 2022, IEEE GRSL 19: 8024605, "Revisiting topographic horizons in the era of
big data and parallel computing", Eq. 3):

1. horizon angles: per azimuth sector phi_k (k = 0..n-1, phi_k = 2 pi k / n clockwise from north),
   the elevation angle h_k of the highest terrain seen along that azimuth from the grid point,
   found by marching along the azimuth on the bilinearly interpolated DEM out to a maximum search
   distance (`horizon_angles`);
2. the visible fraction of the isotropic sky on the tilted facet, weighted by the cosine to the
   facet normal (`view_factor`):

       V_d = (1/pi) Int_visible sky  cos(angle to the facet normal) dOmega
           = 1/(2 pi) Int_0^2pi [cos S sin^2 H + sin S cos(phi - A) (H - sin H cos H)] dphi,

   S the facet slope, A its aspect, H(phi) the horizon ZENITH angle (pi/2 - h) truncated by the
   horizontal (H <= pi/2: the sky is the upper hemisphere) and by the facet's own tangent plane
   (where cos(phi - A) < 0 the plane cuts the sky at tan H_f = cos S / (-sin S cos(phi - A))).
   It is evaluated as the unobstructed value (1 + cos S)/2 minus the sky the terrain hides
   between H(phi) and the facet's own horizon, the phi integral of that loss by the midpoint
   rule over the n sectors. V_d = 1 on flat open ground and (1 + cos S)/2 on an unobstructed
   infinite slope, exactly (to rounding) whatever n (tested).

Quantity: V_d is dimensionless, in [0, 1]: the sky irradiance on the facet divided by the
horizontal unobstructed sky irradiance E_sky of `core.physics.illumination` (isotropic sky). It is the
exact replacement of Cycles' ambient occlusion (cosine-weighted visible fraction) in the sky term
E_sky q(mu) V_d of docs/shaders.md, without its sampling noise.

Conventions (core.terrain.dem, blender.terrain): `z` (ny, nx) elevation in metres, row 0 the NORTHERN
edge, columns west -> east; grid spacing (dx, dy) in metres; world frame +X east, +Y north, +Z up.
Azimuths in radians clockwise from north (0 = N, pi/2 = E), as core.physics.solar.

Limits (docs/render.md, "Sky-view factor"):
- Outside the grid the horizon is open (elevation 0): points near the DEM edge see more sky than
  they would with the surrounding terrain; give the DEM a halo of at least `max_distance_m`.
- NaN elevations (nodata) block nothing; V_d is NaN at a NaN sample (there is no surface).
- The sky is isotropic and ends at the horizontal (no circumsolar brightening; light reflected by
  the surrounding terrain is not part of V_d).
- Horizons are resolved on the DEM's own resolution: features narrower than a cell are not seen;
  marching steps grow with distance (see `horizon_angles`), which can miss a narrow far peak
  between two steps (measured effect in the docstring and in docs/render.md).
"""
from __future__ import annotations

import dataclasses
import math

import numpy as np

from ...errors import SSMCInputError

__all__ = ["Horizons", "GridGeometry", "horizon_angles", "horizon_tan", "far_field", "far_field_from_level", "pyramid_level_by_rows", "far_tan", "FarField",
           "pyramid_level", "view_factor_streamed", "facet_normals", "view_factor",
           "sky_view_factor", "sample_grid", "sky_view_at", "azimuths", "default_max_distance_m",
           "halo_distance_m"]


@dataclasses.dataclass(frozen=True)
class Horizons:
    """Horizon elevation angles of a DEM grid.

    angles: (n_azimuth, ny, nx) float64 horizon ELEVATION angle h in radians, >= 0 (0 = open
    horizontal horizon), NaN where the DEM is NaN; azimuths: (n_azimuth,) radians clockwise from
    north; spacing_m: (dx, dy) metres; max_distance_m: the search distance used (metres).
    """

    angles: np.ndarray
    azimuths: np.ndarray
    spacing_m: tuple
    max_distance_m: float

    @property
    def n_azimuth(self) -> int:
        return int(self.azimuths.shape[0])


def azimuths(n_azimuth: int) -> np.ndarray:
    """Sector centres phi_k = 2 pi k / n (radians, clockwise from north), k = 0..n-1."""
    return 2.0 * np.pi * np.arange(int(n_azimuth)) / int(n_azimuth)


def _spacing(spacing_m):
    s = np.atleast_1d(np.asarray(spacing_m, dtype=np.float64)).ravel()
    if s.size == 1:
        s = np.repeat(s, 2)
    if s.size != 2 or not np.all(np.isfinite(s)) or np.any(s <= 0):
        raise SSMCInputError(f"grid spacing {spacing_m!r} must be one or two finite numbers > 0 (metres)",
                             field="spacing_m")
    return float(s[0]), float(s[1])


def _check_z(z, keep_float32=False):
    z = np.asarray(z)
    z = z if keep_float32 and z.dtype == np.float32 else np.asarray(z, dtype=np.float64)
    if z.ndim != 2 or z.shape[0] < 2 or z.shape[1] < 2:
        raise SSMCInputError(f"elevation grid must be 2-D with at least 2 x 2 samples, got shape {z.shape}",
                             field="elevation")
    if np.any(np.isinf(z)):
        raise SSMCInputError("elevation grid has infinite values", field="elevation")
    if not np.any(np.isfinite(z)):
        raise SSMCInputError("elevation grid has no finite sample", field="elevation")
    return z


def _check_n_azimuth(n_azimuth):
    if isinstance(n_azimuth, bool) or not isinstance(n_azimuth, (int, np.integer)) or not 4 <= n_azimuth <= 4096:
        raise SSMCInputError(f"n_azimuth = {n_azimuth!r} must be an integer in 4..4096", field="n_azimuth")
    return int(n_azimuth)


def default_max_distance_m(shape, spacing_m) -> float:
    """The grid's diagonal (metres): every point of the DEM is searched (exact, most expensive)."""
    dx, dy = _spacing(spacing_m)
    return float(math.hypot((shape[1] - 1) * dx, (shape[0] - 1) * dy))


def halo_distance_m(relief_m: float, tolerance: float = 0.01) -> float:
    """Search distance (= halo a tile needs) that bounds the V_d error from terrain beyond it.

    Terrain at distance > D that rises at most `relief_m` above a point subtends at most
    h = atan(relief / D); a horizon h over a whole azimuth range lowers V_d by at most sin^2 h
    (flat facet, Dozier & Frew Eq.: cos S sin^2 H term), so D = relief / tan(asin(sqrt(tol)))
    ~ relief / sqrt(tol) keeps the truncation error <= tol (1 % -> 10 x relief).
    """
    if not relief_m >= 0 or not 0 < tolerance < 1:
        raise SSMCInputError("relief must be >= 0 m and tolerance in (0, 1)", field="relief_m")
    return float(relief_m / math.tan(math.asin(math.sqrt(tolerance))))


#: truncation tolerance of the render's horizon search (blender.deferred.SKY_HALO_TOLERANCE)
RENDER_HALO_TOLERANCE = 0.01


def sky_search_distance_m(relief_m, shape, spacing_m, tolerance=RENDER_HALO_TOLERANCE) -> float:
    """Horizon search distance (m) of the render's sky term on a mesh grid: `halo_distance_m`
    at `tolerance`, at most the grid's diagonal, at least one sample spacing (blender.deferred;
    also the sky part of a tiled job's halo, core.scale.scaleout)."""
    dist = min(halo_distance_m(relief_m, tolerance), default_max_distance_m(shape, spacing_m))
    return float(max(dist, min(_spacing(spacing_m))))


def _march_distances(cell_m, max_distance, growth):
    """Marching distances (m) along one azimuth: whole steps of `cell_m` (the distance that moves the
    sample by one cell along the grid axis the azimuth runs closest to), k = 1, 2, ... out to
    1/growth steps, then k grows by growth x k (rounded, so every sample stays on a grid line of
    that axis), up to max_distance (the last step may be a fraction of a cell)."""
    d = []
    k = 1
    while k * cell_m < max_distance * (1.0 - 1e-12):
        d.append(k * cell_m)
        k += max(1, int(round(growth * k)))
    d.append(max_distance)
    return np.asarray(d)


def _shift_plan(shape, dr, dc):
    """The slices of a constant shift (dr, dc) (cells) of a grid of `shape`: (r0, c0, fr, fc, r1, c1,
    i_lo, i_hi, j_lo, j_hi), the whole and fractional offsets, whether the +1 neighbours are
    needed, and the target rows / columns whose sample lies inside; None when none does."""
    ny, nx = shape
    # offsets within 1e-9 cell of an integer are that integer (cos(pi/2) = 6e-17 must not move
    # a sample into the row above)
    dr = float(round(dr)) if abs(dr - round(dr)) < 1e-9 else dr
    dc = float(round(dc)) if abs(dc - round(dc)) < 1e-9 else dc
    r0 = math.floor(dr)
    c0 = math.floor(dc)
    fr = dr - r0
    fc = dc - c0
    # target rows i with 0 <= i + r0 and i + r0 + 1 <= ny - 1 (the +1 neighbour only if fr > 0)
    r1 = 1 if fr > 0 else 0
    c1 = 1 if fc > 0 else 0
    i_lo, i_hi = max(0, -r0), min(ny, ny - r0 - r1)
    j_lo, j_hi = max(0, -c0), min(nx, nx - c0 - c1)
    if i_lo >= i_hi or j_lo >= j_hi:
        return None
    return r0, c0, fr, fc, r1, c1, i_lo, i_hi, j_lo, j_hi


def _shifted_bilinear(z, dr, dc, rows=None, plan=None, buf=None, cols=None):
    """z sampled at (row + dr, col + dc) by bilinear interpolation, for every grid point whose
    sample lies inside the grid (a constant fractional shift: four shifted slices); `rows`, `cols`
    (lo, hi): only the grid points of those rows / columns (a strip of `_march_tan`); `plan`: the shift's
    `_shift_plan` if made already; `buf`: two flat arrays of z's dtype at least the target's size,
    written into instead of new arrays (the same arithmetic: bit for bit).

    Returns (target, values): the slice pair of the grid points concerned and their samples, or
    None when no sample lies inside."""
    plan = _shift_plan(z.shape, dr, dc) if plan is None else plan
    if plan is None:
        return None
    r0, c0, fr, fc, r1, c1, i_lo, i_hi, j_lo, j_hi = plan
    if rows is not None:
        i_lo, i_hi = max(i_lo, int(rows[0])), min(i_hi, int(rows[1]))
        if i_lo >= i_hi:
            return None
    if cols is not None:
        j_lo, j_hi = max(j_lo, int(cols[0])), min(j_hi, int(cols[1]))
        if j_lo >= j_hi:
            return None
    a = z[i_lo + r0:i_hi + r0, j_lo + c0:j_hi + c0]
    if r1 and c1:
        b = z[i_lo + r0:i_hi + r0, j_lo + c0 + 1:j_hi + c0 + 1]
        c = z[i_lo + r0 + 1:i_hi + r0 + 1, j_lo + c0:j_hi + c0]
        d = z[i_lo + r0 + 1:i_hi + r0 + 1, j_lo + c0 + 1:j_hi + c0 + 1]
        v = (1 - fr) * ((1 - fc) * a + fc * b) + fr * ((1 - fc) * c + fc * d)
    elif r1 or c1:
        b = z[i_lo + r0 + 1:i_hi + r0 + 1, j_lo + c0:j_hi + c0] if r1 else z[i_lo + r0:i_hi + r0, j_lo + c0 + 1:j_hi + c0 + 1]
        f = fr if r1 else fc
        if buf is None:
            v = (1 - f) * a + f * b
        else:                                            # (1 - f) a + f b into the buffers
            n = a.size
            v, t = buf[0][:n].reshape(a.shape), buf[1][:n].reshape(a.shape)
            np.multiply(a, 1 - f, out=v)
            np.multiply(b, f, out=t)
            v += t
    elif buf is None:
        v = a.copy()
    else:
        v = buf[0][:a.size].reshape(a.shape)
        np.copyto(v, a)
    return (slice(i_lo, i_hi), slice(j_lo, j_hi)), v


def horizon_angles(z, spacing_m, *, n_azimuth: int = 32, max_distance_m: float | None = None,
                   growth: float = 0.02, progress=None) -> Horizons:
    """Horizon elevation angles (radians, >= 0) of every grid point in n_azimuth directions.

    z: (ny, nx) elevation in metres (row 0 north, columns west -> east; NaN = nodata, blocks
    nothing); spacing_m: dx (east) and dy (north) in metres (one number: both). For each azimuth
    phi_k the terrain is sampled at distances d_j along (east, north) = d (sin phi, cos phi) by
    bilinear interpolation (all grid points at once: a constant shift of the grid) and
    h = max(0, max_j atan((z(d_j) - z0) / d_j)). The steps are whole cells along the grid axis
    the azimuth runs closest to, so every sample lies on a grid line (linear interpolation between
    two samples of it). Samples outside the grid are open horizon.
    max_distance_m: search distance (None: the grid diagonal, exact); `halo_distance_m` says how
    to choose it. growth: steps of one cell out to 1/growth cells, then growing as growth x
    distance (default 0.02: 50 cells, then 2 % of the distance; 0 = one cell all the way). Larger
    steps can miss a peak narrower than a step: on the Jacksboro DEM (344 x 403, 75-92 m cells,
    40 km search) 0.02 changes V_d by at most 1.9e-4 against 0 at half the cost (0.05: 7.8e-4,
    a third; 0.1: 2.1e-3, a fifth); docs/render.md.
    progress(fraction) is called after each azimuth.
    """
    z = _check_z(z)
    dx, dy = _spacing(spacing_m)
    n_az = _check_n_azimuth(n_azimuth)
    if max_distance_m is None:
        max_distance_m = default_max_distance_m(z.shape, (dx, dy))
    if not (isinstance(max_distance_m, (int, float, np.floating)) and math.isfinite(max_distance_m)
            and max_distance_m > 0):
        raise SSMCInputError(f"max_distance_m = {max_distance_m!r} must be a finite number > 0 (metres)",
                             field="max_distance_m")
    if not 0.0 <= growth < 1.0:
        raise SSMCInputError(f"growth = {growth!r} must be in [0, 1)", field="growth")
    phis = azimuths(n_az)
    out = np.empty((n_az,) + z.shape)
    for k, phi in enumerate(phis):
        out[k] = np.arctan(_march_tan(z, dx, dy, phi, float(max_distance_m), float(growth)))
        if progress is not None:
            progress((k + 1) / n_az)
    out[:, ~np.isfinite(z)] = np.nan
    return Horizons(angles=out, azimuths=phis, spacing_m=(dx, dy), max_distance_m=float(max_distance_m))


def _cell_m(phi, dx, dy):
    """One marching step (m) along azimuth phi: one cell along the grid axis it runs closest to."""
    return 1.0 / max(abs(math.sin(phi)) / dx, abs(math.cos(phi)) / dy)


#: elements of one row strip of `_march_tan` (its temporaries stay in the CPU cache: 64 k float64
#: = 512 KiB; the whole march over a 1 Mpx grid was memory-bound at ~6 passes of the grid per step)
STRIP_ELEMENTS = 65536


def _march_tan(z, dx, dy, phi, max_distance_m, growth, best=None, window=None):
    """max(0, max_d (z(d) - z0) / d) over the marching distances along azimuth phi (radians) out to
    max_distance_m: the tangent of the horizon elevation of every grid point (horizon_angles).
    In the dtype of z (float64; core.render.raster's sky sectors give float32). Marched one strip of
    rows (STRIP_ELEMENTS) at a time, every step over the strip before the next strip: each post's
    arithmetic is the same as marching the whole grid per step (bit for bit), the temporaries a
    strip's. window (r0, r1, c0, c1): only those posts (the result has the window's shape; the
    samples come from all of z: a block's interior with its halo around it, core.render.raster)."""
    se, ce = math.sin(phi), math.cos(phi)
    # one step = one cell along the dominant axis: the sample lies on a grid line and the
    # bilinear interpolation is linear between two samples of that line (half the work)
    dist = _march_distances(_cell_m(phi, dx, dy), max_distance_m, growth)
    ny, nx = z.shape
    r_a, r_b, c_a, c_b = (0, ny, 0, nx) if window is None else (int(w) for w in window)
    if best is None:                              # tan of the horizon elevation, floored at horizontal
        best = np.zeros((r_b - r_a, c_b - c_a), dtype=z.dtype)
    one = z.dtype.type(1.0)
    # east offset d sin(phi) -> columns; north offset d cos(phi) -> rows go south (minus)
    plans = []
    for d in dist:
        plan = _shift_plan(z.shape, -d * ce / dy, d * se / dx)
        if plan is None:
            break                # every later step is further outside (the shift grows monotonically)
        plans.append((plan, one / z.dtype.type(d)))
    w = max(1, c_b - c_a)
    step = max(1, min(r_b - r_a, STRIP_ELEMENTS // w))
    buf = (np.empty(step * w, dtype=z.dtype), np.empty(step * w, dtype=z.dtype))
    for lo in range(r_a, r_b, step):
        rows = (lo, min(r_b, lo + step))
        for plan, inv_d in plans:
            hit = _shifted_bilinear(z, 0.0, 0.0, rows, plan, buf, (c_a, c_b))
            if hit is None:
                break            # outside for this strip, and for every later step
            tgt, v = hit
            v -= z[tgt]
            v *= inv_d
            region = best[tgt[0].start - r_a:tgt[0].stop - r_a, tgt[1].start - c_a:tgt[1].stop - c_a]
            np.fmax(region, v, out=region)           # NaN (nodata) ignored by fmax; outside: not sampled
    return best


# ============================================================================================
# Horizons at any relief: near field at full resolution, far field from a coarser pyramid level
# ============================================================================================

#: horizon search of the render's sky term (moved here from blender.deferred, which re-exports
#: them): sectors and step growth. On the demo DEM (344 x 403, 650 m relief) against 64 sectors /
#: growth 0.05: 24 sectors max |dV_d| 0.0035 (p99 0.0012) in 1.8 s; 32 sectors 0.0019 in 3.4 s;
#: 16 sectors 0.0064 in 1.2 s (docs/render.md)
SKY_AZIMUTHS = 24
SKY_GROWTH = 0.1
#: the near field of `horizon_tan` in posts: searched at full resolution; beyond it the far field
#: comes from the pyramid level (so a tile's full-resolution halo is this many posts, whatever the
#: relief; docs/render.md "Raster method", error measured there and in tests/core/test_raster_render.py)
NEAR_POSTS = 256
#: the pyramid level's coarsening factor (posts per coarse cell along each axis)
PYRAMID_FACTOR = 8


@dataclasses.dataclass(frozen=True)
class FarField:
    """Far-field horizons of a whole DEM, computed once on a coarse pyramid level (`far_field`).

    Per azimuth k and coarse node (I, J) (node centre at fine row I f + (f - 1)/2, column
    J f + (f - 1)/2): the highest obstacle beyond `near_m` seen from the node -- its elevation
    `obstacle_z` (m above the datum; NaN: none above the node's horizontal) and its distance
    `obstacle_d` (m) along the azimuth. A fine post p takes the obstacle of its nearest node q
    and sees it at tan h = (Z* - z(p)) / (d* + (q - p) . u), u the azimuth's unit vector
    (`far_tan`). factor: f; near_m: where the near field ends (m); azimuths: radians;
    spacing_m: the fine grid's (dx, dy) (m); shape: the fine grid's (ny, nx); max_distance_m:
    the search distance (m)."""

    obstacle_z: np.ndarray
    obstacle_d: np.ndarray
    azimuths: np.ndarray
    factor: int
    near_m: float
    spacing_m: tuple
    shape: tuple
    max_distance_m: float

    def sector(self, k: int) -> "FarField":
        """The far field of azimuth k alone (views, no copy)."""
        return dataclasses.replace(self, obstacle_z=self.obstacle_z[k:k + 1], obstacle_d=self.obstacle_d[k:k + 1],
                                   azimuths=self.azimuths[k:k + 1])


def pyramid_level(z, factor: int) -> np.ndarray:
    """The coarse pyramid level of `z`: the MAXIMUM of the finite samples of each factor x factor
    block (trailing blocks partial; NaN where a block has none). The maximum keeps every peak, so
    the far field never misses terrain that rises into a horizon (its error is one-sided: a
    horizon at most the block's relief too high, tested)."""
    z = np.asarray(z, dtype=np.float64)
    f = int(factor)
    ny, nx = z.shape
    my, mx = -(-ny // f), -(-nx // f)
    pad = np.full((my * f, mx * f), -np.inf)
    pad[:ny, :nx] = np.where(np.isfinite(z), z, -np.inf)
    out = pad.reshape(my, f, mx, f).max(axis=(1, 3))
    out[~np.isfinite(out)] = np.nan
    return out


def far_field(z, spacing_m, azimuths_rad, *, max_distance_m: float, near_m: float,
              factor: int = PYRAMID_FACTOR, growth: float = 0.0) -> FarField:
    """The far-field horizons (`FarField`) of the whole grid `z` (m; row 0 north) in the given
    azimuths (radians clockwise from north), for distances in (near_m, max_distance_m]: marched
    on `pyramid_level(z, factor)` from each coarse node (steps of one coarse cell, growing by
    `growth` as in horizon_angles). Computed once for a whole area; tiles read it by
    `far_tan` with their global offset."""
    z = _check_z(z)
    f = int(factor)
    if f < 2:
        raise SSMCInputError(f"pyramid factor {factor!r} must be an integer >= 2", field="factor")
    return far_field_from_level(pyramid_level(z, f), z.shape, spacing_m, azimuths_rad, max_distance_m=max_distance_m,
                                near_m=near_m, factor=f, growth=growth)


def far_field_from_level(zc, shape, spacing_m, azimuths_rad, *, max_distance_m: float, near_m: float,
                         factor: int = PYRAMID_FACTOR, growth: float = 0.0) -> FarField:
    """`far_field` of a grid of `shape` (ny, nx) posts from its pyramid level `zc` alone
    (`pyramid_level(z, factor)`, of shape (ceil(ny / factor), ceil(nx / factor))): what a caller that
    never holds the whole grid passes (core.scale.rastertiles reads the level by windows,
    `pyramid_level_by_rows`). Equal to far_field(z) bit for bit when zc is z's level."""
    dx, dy = _spacing(spacing_m)
    f = int(factor)
    if f < 2:
        raise SSMCInputError(f"pyramid factor {factor!r} must be an integer >= 2", field="factor")
    zc = np.asarray(zc, dtype=np.float64)
    ny, nx = (int(v) for v in shape)
    if zc.shape != (-(-ny // f), -(-nx // f)):
        raise SSMCInputError(f"pyramid level of shape {zc.shape} is not the x{f} level of a {ny} x {nx} grid",
                             field="zc")
    cdx, cdy = dx * f, dy * f
    phis = np.atleast_1d(np.asarray(azimuths_rad, dtype=np.float64))
    oz = np.full((phis.size,) + zc.shape, np.nan)
    od = np.full((phis.size,) + zc.shape, np.nan)
    for k, phi in enumerate(phis):
        se, ce = math.sin(phi), math.cos(phi)
        dist = _march_distances(_cell_m(phi, cdx, cdy), float(max_distance_m), float(growth))
        best = np.zeros(zc.shape)
        bz, bd = oz[k], od[k]
        for d in dist[dist > near_m]:
            hit = _shifted_bilinear(zc, -d * ce / cdy, d * se / cdx)
            if hit is None:
                break
            tgt, v = hit
            t = (v - zc[tgt]) / d
            region = best[tgt]
            better = t > region                          # NaN compares False: nodata blocks nothing
            region[better] = t[better]
            bz[tgt][better] = v[better]
            bd[tgt][better] = d
    return FarField(obstacle_z=oz, obstacle_d=od, azimuths=phis, factor=f, near_m=float(near_m),
                    spacing_m=(dx, dy), shape=(ny, nx), max_distance_m=float(max_distance_m))


def pyramid_level_by_rows(read_rows, shape, factor: int = PYRAMID_FACTOR, *, max_samples: int = 1 << 22):
    """(`pyramid_level` of a grid of `shape` (ny, nx), (min, max) of its finite samples (m; NaN, NaN
    when it has none)) from bands of rows: read_rows(r0, r1) returns rows r0:r1 of the grid as
    float (ny_band, nx) (NaN nodata), called for bands of a multiple of `factor` rows holding at
    most ~max_samples samples (at least `factor` rows). Memory: one band plus the level (1 /
    factor^2 of the grid). The block maximum of a band of whole blocks is the block maximum of the
    whole grid, so the level is equal to pyramid_level(z) bit for bit."""
    f = int(factor)
    ny, nx = (int(v) for v in shape)
    rows = max(f, (max(1, int(max_samples) // max(1, nx)) // f) * f)
    parts = []
    lo, hi = math.inf, -math.inf
    for r0 in range(0, ny, rows):
        z = np.asarray(read_rows(r0, min(ny, r0 + rows)), dtype=np.float64)
        parts.append(pyramid_level(z, f))
        ok = np.isfinite(z)
        if ok.any():
            lo, hi = min(lo, float(z[ok].min())), max(hi, float(z[ok].max()))
    level = np.concatenate(parts, axis=0) if parts else np.empty((0, -(-nx // f)))
    return level, ((lo, hi) if hi >= lo else (math.nan, math.nan))


def far_tan(ff: FarField, k: int, z, offset=(0, 0), z_ref: float = 0.0) -> np.ndarray:
    """tan of the far-field horizon (floored at 0) in azimuth ff.azimuths[k] for the fine posts of
    `z` (a window of the grid whose first sample is the grid's (row, col) = offset): each post
    sees the obstacle of its nearest coarse node at its own distance (`FarField`). (The highest
    of the 2 x 2 nodes around the post was measured worse: p99 0.37 deg against 0.20 deg on the
    2 km fractal of docs/render.md.) z: elevation minus `z_ref` (m), float64 or float32 (the
    arithmetic in z's dtype: core.render.raster's sky sectors)."""
    z = np.asarray(z)
    dt = np.float32 if z.dtype == np.float32 else np.float64
    z = z.astype(dt, copy=False)
    f = ff.factor
    dx, dy = ff.spacing_m
    rows = np.arange(z.shape[0]) + int(offset[0])
    cols = np.arange(z.shape[1]) + int(offset[1])
    ir = np.minimum(rows // f, ff.obstacle_z.shape[1] - 1)
    ic = np.minimum(cols // f, ff.obstacle_z.shape[2] - 1)
    # offset (m) of the node from the post, east and north, projected on the azimuth
    off_e = (ic * f + 0.5 * (f - 1) - cols) * dx
    off_n = -(ir * f + 0.5 * (f - 1) - rows) * dy
    phi = ff.azimuths[k]
    proj = (off_n[:, None] * math.cos(phi) + off_e[None, :] * math.sin(phi)).astype(dt, copy=False)
    # the coarse nodes' values in z's frame and dtype, then gathered per post (rows, then columns)
    oz = ff.obstacle_z[k] - z_ref if z_ref else ff.obstacle_z[k]
    zs = oz.astype(dt, copy=False).take(ir, axis=0).take(ic, axis=1)
    ds = ff.obstacle_d[k].astype(dt, copy=False).take(ir, axis=0).take(ic, axis=1)
    ds += proj
    with np.errstate(invalid="ignore"):
        t = (zs - z) / ds
    return np.where(np.isfinite(t) & (ds > 0) & (t > 0), t, 0.0)


def horizon_tan(z, spacing_m, azimuths_rad, *, max_distance_m: float, growth: float = SKY_GROWTH,
                far: FarField | None = None, offset=(0, 0), z_ref: float = 0.0, window=None) -> np.ndarray:
    """(n_azimuth, ny, nx) tan of the horizon elevation (>= 0; NaN where z is NaN) in each azimuth
    (radians clockwise from north) of every post of `z`: the march of horizon_angles out to
    max_distance_m, or, with `far` (a FarField of the whole grid whose azimuths are these), the
    march out to far.near_m at full resolution and beyond it the far field (the larger of the
    two). `offset`: the (row, col) of z's first post in the grid `far` was made from (a tile's
    window). z float32: the march and far field in float32 (core.render.raster's sky sectors; z is then
    elevation minus `z_ref` m, so that float32 resolves elevation differences: its rounding of
    z - z_ref is the error, docs/render.md "Raster method"). window (r0, r1, c0, c1): the horizons of
    those posts of z only (shape of the window; the march samples all of z), equal to that crop of
    the whole result bit for bit."""
    z = _check_z(z, keep_float32=True)
    dx, dy = _spacing(spacing_m)
    phis = np.atleast_1d(np.asarray(azimuths_rad, dtype=np.float64))
    r0, r1, c0, c1 = (0, z.shape[0], 0, z.shape[1]) if window is None else (int(w) for w in window)
    zw = z[r0:r1, c0:c1]
    win = (r0, r1, c0, c1)
    out = np.empty((phis.size,) + zw.shape, dtype=z.dtype)
    for k, phi in enumerate(phis):
        if far is None:
            out[k] = _march_tan(z, dx, dy, float(phi), float(max_distance_m), float(growth), window=win)
            continue
        if abs(float(far.azimuths[k]) - float(phi)) > 1e-12:
            raise SSMCInputError("the far field's azimuths differ from the ones asked for", field="far")
        near = _march_tan(z, dx, dy, float(phi), min(far.near_m, float(max_distance_m)), float(growth), window=win)
        out[k] = (np.fmax(near, far_tan(far, k, zw, (int(offset[0]) + r0, int(offset[1]) + c0), z_ref))
                  if far.near_m < max_distance_m else near)
    out[:, ~np.isfinite(zw)] = np.nan
    return out


def facet_normals(z, spacing_m) -> np.ndarray:
    """Unit surface normals (ny, nx, 3) (east, north, up) of the DEM by central differences
    (one-sided at the edges and next to NaN samples): n = (-dz/dx, -dz/dy_north, 1) / norm;
    NaN at NaN samples."""
    z = _check_z(z)
    dx, dy = _spacing(spacing_m)

    def deriv(a, step):
        # d/d(axis 1): central difference; one-sided where a neighbour is missing (the grid edge or
        # a NaN sample); 0 where both are (an isolated sample is flat)
        fwd = np.full(a.shape, np.nan)
        bwd = np.full(a.shape, np.nan)
        fwd[:, :-1] = a[:, 1:] - a[:, :-1]
        bwd[:, 1:] = a[:, 1:] - a[:, :-1]
        out = np.where(np.isfinite(fwd) & np.isfinite(bwd), 0.5 * (fwd + bwd),
                       np.where(np.isfinite(fwd), fwd, np.where(np.isfinite(bwd), bwd, 0.0)))
        return np.where(np.isfinite(a), out / step, np.nan)

    dz_dcol = deriv(z, dx)
    dz_drow = deriv(z.T, dy).T
    n = np.stack([-dz_dcol, dz_drow, np.ones_like(z)], axis=-1)    # rows run south: d/dnorth = -d/drow
    return n / np.linalg.norm(n, axis=-1, keepdims=True)


def view_factor(horizon_elev, azimuths_rad, normals) -> np.ndarray:
    """V_d from horizon elevation angles and facet normals (Dozier & Frew 1990; module docstring).

    horizon_elev: (n_azimuth, ...) elevation angles in radians (values < 0 are taken as 0: the sky
    ends at the horizontal); azimuths_rad: (n_azimuth,) sector centres, equally spaced;
    normals: (..., 3) (east, north, up), normalised here. Returns (...) in [0, 1]; NaN where the
    horizon is NaN; 0 for a normal pointing down or horizontally away from all sky.
    """
    h = np.asarray(horizon_elev, dtype=np.float64)
    phi = np.asarray(azimuths_rad, dtype=np.float64).ravel()
    if h.shape[0] != phi.shape[0]:
        raise SSMCInputError(f"{h.shape[0]} horizon sectors but {phi.shape[0]} azimuths", field="azimuths")
    n = np.asarray(normals, dtype=np.float64)
    ln = np.sqrt(np.einsum("...i,...i->...", n, n))[..., None]
    n = n / np.where(ln > 0, ln, 1.0)
    shape = np.broadcast_shapes(h.shape[1:], n.shape[:-1])
    h = np.broadcast_to(h, (phi.shape[0],) + shape)
    n = np.broadcast_to(n, shape + (3,))
    up = n[..., 2] > 0
    if np.all(up):
        return _view_factor_up(h, phi, n)
    v = np.empty(shape)
    v[up] = _view_factor_up(h[:, up], phi, n[up])
    v[~up] = _view_factor_general(h[:, ~up], phi, n[~up])
    return v


def _view_factor_up(h, phi, n):
    """view_factor for normals with nz > 0 (every DEM facet): the facet's own horizon is
    t_f = atan2(nz, max(0, -a)) and the visible zenith range [0, min(H, t_f)]; sines and cosines
    of t_f and H by algebra (sin t_f = nz / sqrt(nz^2 + m^2), sin H = cos h)."""
    return view_factor_streamed(lambda k: h[k], phi, n)


def _sector_loss_up(hk, phi_k, nx_, ny_, nz):
    """The sky sector phi_k's share of the hidden sky (x n sectors) for normals with nz > 0."""
    a = nx_ * math.sin(phi_k) + ny_ * math.cos(phi_k)              # sin S cos(phi - A)
    m = np.maximum(0.0, -a)
    r = np.hypot(nz, m)                                              # > 0 (nz > 0; no underflow)
    t_f = np.arctan2(nz, m)                                          # facet horizon (zenith angle)
    sf, cf = nz / r, m / r
    hk = np.clip(hk, 0.0, 0.5 * np.pi)
    H = 0.5 * np.pi - hk                                             # terrain horizon (zenith angle)
    hidden = H < t_f
    t2 = np.where(hidden, H, t_f)
    s2 = np.where(hidden, np.cos(hk), sf)
    c2 = np.where(hidden, np.sin(hk), cf)
    # Dozier & Frew 1990 Eq. 7 integrand F(t) = nz sin^2 t + a (t - sin t cos t): the sky the
    # terrain hides between t2 and t_f (0 where the terrain is below the facet's horizon)
    return nz * (sf * sf - s2 * s2) + a * ((t_f - sf * cf) - (t2 - s2 * c2))


def _sector_loss_tan(T, phi_k, nx_, ny_, nz):
    """_sector_loss_up with the horizon given by its TANGENT T = tan h >= 0 (the march's own
    quantity: no arctan of the horizon), in the dtype of the normals (core.render.raster: float32).
    The same integral by algebra: with m = max(0, -a) the facet's horizon t_f = atan2(nz, m) and
    the terrain's H = pi/2 - h, tan H = 1/T:
      hidden (H < t_f)  <=>  nz T > m;
      cos^2 h = 1/(1 + T^2), sin h cos h = T/(1 + T^2), sin^2 t_f = nz^2/r^2, sin t_f cos t_f = nz m/r^2
      (r^2 = nz^2 + m^2), and t_f - H = atan2(nz T - m, m T + nz) (both angles in [0, pi/2]: the
      tangent of a difference), so that the sector's hidden sky is
      nz (nz^2/r^2 - 1/(1+T^2)) + a (t_f - H - nz m/r^2 + T/(1+T^2)) where hidden, else 0
    (tested against _sector_loss_up at arctan(T))."""
    a = nx_ * nx_.dtype.type(math.sin(phi_k))
    a += ny_ * ny_.dtype.type(math.cos(phi_k))                     # sin S cos(phi - A)
    m = np.maximum(-a, 0)
    inv_r2 = 1 / (nz * nz + m * m)                                   # > 0 (nz > 0)
    q = 1 / (1 + T * T)
    out = nz * inv_r2                                                # sin^2 t_f / nz
    out *= nz
    out -= q
    out *= nz
    dth = np.arctan2(nz * T - m, m * T + nz)                         # t_f - H (> 0 where hidden)
    dth -= nz * m * inv_r2
    dth += T * q
    dth *= a
    out += dth
    return np.where(nz * T > m, out, 0)


def view_factor_streamed(horizon_of, azimuths_rad, normals, *, tangent: bool = False) -> np.ndarray:
    """view_factor for normals with nz > 0 (every DEM facet; normalised here) with the horizon
    elevation of sector k (radians, (...) like the normals) given by `horizon_of(k)` one sector
    at a time, so that the n_azimuth horizon grids are never held together (core.render.raster's blocks).
    Equal to view_factor bit for bit (the same arithmetic in the same order).
    tangent: horizon_of(k) gives tan h instead (>= 0), and the arithmetic is in the dtype of the
    normals (float32 normals: float32; `_sector_loss_tan`; core.render.raster)."""
    phi = np.asarray(azimuths_rad, dtype=np.float64).ravel()
    n = np.asarray(normals)
    dt = np.float32 if tangent and n.dtype == np.float32 else np.float64
    n = n.astype(dt, copy=False)
    ln = np.sqrt(np.einsum("...i,...i->...", n, n))[..., None]
    n = n / np.where(ln > 0, ln, 1)
    nx_, ny_, nz = n[..., 0], n[..., 1], n[..., 2]
    loss = np.zeros(nz.shape, dtype=dt)
    if tangent:
        nx_, ny_, nz = (np.ascontiguousarray(c) for c in (nx_, ny_, nz))
        for k in range(phi.shape[0]):
            loss += _sector_loss_tan(np.broadcast_to(horizon_of(k), nz.shape).astype(dt, copy=False), phi[k],
                                     nx_, ny_, nz)
        return np.clip(0.5 * (1 + nz) - loss / dt(phi.shape[0]), 0, 1)
    for k in range(phi.shape[0]):
        loss += _sector_loss_up(np.broadcast_to(horizon_of(k), nz.shape), phi[k], nx_, ny_, nz)
    # the unobstructed value (1 + nz)/2 minus the hidden part (see _view_factor_general)
    return np.clip(0.5 * (1.0 + nz) - loss / phi.shape[0], 0.0, 1.0)


def _view_factor_general(h, phi, n):
    nx_, ny_, nz = n[..., 0], n[..., 1], n[..., 2]
    loss = np.zeros(nz.shape)
    for k in range(phi.shape[0]):
        # component of the normal along the azimuth: sin S cos(phi - A)
        a = nx_ * math.sin(phi[k]) + ny_ * math.cos(phi[k])
        H = 0.5 * np.pi - np.clip(h[k], 0.0, 0.5 * np.pi)            # horizon zenith angle, <= pi/2
        # n.d = nz cos t + a sin t >= 0 on [t1, t_f] within [0, pi/2] (t zenith angle):
        # nz > 0: t1 = 0, t_f = the facet's own horizon atan2(nz, max(0, -a));
        # nz <= 0: t1 = atan2(-nz, a), t_f = pi/2 where a > 0 (else no sky: t1 = t_f)
        t_f = np.where(nz > 0, np.arctan2(nz, np.maximum(0.0, -a)), np.where(a > 0, 0.5 * np.pi, 0.0))
        t1 = np.where(nz > 0, 0.0, np.where(a > 0, np.arctan2(-nz, np.where(a > 0, a, 1.0)), 0.0))
        t2 = np.clip(H, t1, t_f)
        # Dozier & Frew 1990 Eq. 7 integrand F(t) = nz sin^2 t + a (t - sin t cos t), i.e.
        # 2 Int_0^t (nz cos u + a sin u) sin u du: the sky the terrain hides between t2 and t_f
        s2, sf = np.sin(t2), np.sin(t_f)
        loss += nz * (sf * sf - s2 * s2) + a * ((t_f - sf * np.cos(t_f)) - (t2 - s2 * np.cos(t2)))
    # The unobstructed value (1 + nz)/2 (any unit normal: Int_upper hemisphere max(n.d, 0) dOmega
    # = pi (1 + nz)/2) minus the hidden part, so an open horizon is exact whatever the sectors.
    v = 0.5 * (1.0 + nz) - loss / phi.shape[0]
    return np.clip(v, 0.0, 1.0)


def sky_view_factor(z, spacing_m, *, normals=None, n_azimuth: int = 32, max_distance_m: float | None = None,
                    growth: float = 0.02, progress=None) -> np.ndarray:
    """Sky-view factor V_d (ny, nx), dimensionless in [0, 1], of every DEM grid point.

    The isotropic-sky irradiance on the facet over that on an unobstructed horizontal surface
    (module docstring). normals: (ny, nx, 3) facet normals (east, north, up); default the DEM's own
    (`facet_normals`). The other arguments as `horizon_angles`. NaN where z is NaN.
    """
    z = _check_z(z)
    hz = horizon_angles(z, spacing_m, n_azimuth=n_azimuth, max_distance_m=max_distance_m, growth=growth,
                        progress=progress)
    if normals is None:
        normals = facet_normals(z, spacing_m)
    normals = np.asarray(normals, dtype=np.float64)
    if normals.shape != z.shape + (3,):
        raise SSMCInputError(f"normals must have shape {z.shape + (3,)}, got {normals.shape}", field="normals")
    return view_factor(hz.angles, hz.azimuths, normals)


# ============================================================================================
# World positions -> grid values (for per-sample lookups of the deferred render)
# ============================================================================================

@dataclasses.dataclass(frozen=True)
class GridGeometry:
    """Where a DEM grid's samples lie in the world (metres, +X east, +Y north).

    Either a regular grid: x0_m, y0_m = centre of sample (row 0, col 0) (the north-west one),
    dx_m, dy_m > 0 (columns run east, rows run SOUTH), shape (ny, nx); or a curvilinear one (a
    geographic DEM projected by core.terrain.dem: x_m, y_m full (ny, nx) arrays), where positions are
    inverted to fractional (row, col) by a quadratic fit refined by Newton steps on the bilinear
    map of the grid (the mesh's quads). Build it with `GridGeometry.from_dem(dem)`: the mesh of
    blender.terrain has one vertex per sample at exactly these positions.
    """

    x0_m: float
    y0_m: float
    dx_m: float
    dy_m: float
    shape: tuple
    x_m: np.ndarray | None = None
    y_m: np.ndarray | None = None

    @classmethod
    def regular(cls, shape, spacing_m, x0_m: float = 0.0, y0_m: float = 0.0) -> "GridGeometry":
        dx, dy = _spacing(spacing_m)
        return cls(float(x0_m), float(y0_m), dx, dy, tuple(int(s) for s in shape))

    @classmethod
    def from_dem(cls, dem) -> "GridGeometry":
        """From a core.terrain.dem.DEM (after decimation / cropping, i.e. the grid the mesh was built from)."""
        shape = tuple(dem.elevation_m.shape)
        dx, dy = (float(v) for v in dem.pixel_size_m)
        X = np.asarray(dem.x_m, dtype=np.float64)
        Y = np.asarray(dem.y_m, dtype=np.float64)
        if X.shape[0] == 1 and Y.shape[-1] == 1:
            xs, ys = X[0], Y[:, 0]
            if shape[1] > 1:
                dx = float((xs[-1] - xs[0]) / (shape[1] - 1))
            if shape[0] > 1:
                dy = float((ys[0] - ys[-1]) / (shape[0] - 1))
            return cls(float(xs[0]), float(ys[0]), dx, dy, shape)
        Xf, Yf = np.broadcast_to(X, shape).copy(), np.broadcast_to(Y, shape).copy()
        return cls(float(Xf[0, 0]), float(Yf[0, 0]), dx, dy, shape, Xf, Yf)

    def fractional_index(self, x_m, y_m):
        """(row, col) float arrays of world positions (metres); not clipped."""
        x = np.asarray(x_m, dtype=np.float64)
        y = np.asarray(y_m, dtype=np.float64)
        col = (x - self.x0_m) / self.dx_m
        row = (self.y0_m - y) / self.dy_m
        if self.x_m is None:
            return row, col
        return _curvilinear_index(self, x, y, row, col)


def _curvilinear_index(g, x, y, row, col, iterations=4):
    ny, nx = g.shape
    X, Y = g.x_m, g.y_m
    for _ in range(iterations):
        r = np.clip(row, 0.0, ny - 1.0)
        c = np.clip(col, 0.0, nx - 1.0)
        r0 = np.minimum(np.floor(r).astype(np.intp), max(ny - 2, 0))
        c0 = np.minimum(np.floor(c).astype(np.intp), max(nx - 2, 0))
        fr, fc = r - r0, c - c0

        def at(A):
            a, b = A[r0, c0], A[r0, c0 + 1]
            cc, d = A[r0 + 1, c0], A[r0 + 1, c0 + 1]
            val = (1 - fr) * ((1 - fc) * a + fc * b) + fr * ((1 - fc) * cc + fc * d)
            dval_dc = (1 - fr) * (b - a) + fr * (d - cc)
            dval_dr = (1 - fc) * (cc - a) + fc * (d - b)
            return val, dval_dr, dval_dc

        px, xr, xc = at(X)
        py, yr, yc = at(Y)
        det = xr * yc - xc * yr
        det = np.where(np.abs(det) > 0, det, 1.0)
        ex, ey = x - px, y - py
        # Newton step on the bilinear map (row, col) -> (x, y), extrapolating linearly outside
        row = row + (yc * ex - xc * ey) / det
        col = col + (-yr * ex + xr * ey) / det
    return row, col


_SAMPLE_METHODS = ("bilinear", "nearest")


def sample_grid(values, x_m, y_m, grid: GridGeometry, *, method: str = "bilinear"):
    """Values of a grid at world positions (metres, +X east, +Y north).

    values: (..., ny, nx) (e.g. V_d (ny, nx) or horizon angles (n_azimuth, ny, nx)); x_m, y_m: any
    shape S (e.g. the deferred render's position buffer). Returns (..., *S). Bilinear (default)
    or nearest-sample lookup; positions outside the grid take the nearest edge value (clamped);
    NaN values propagate (bilinear) as NaN.
    """
    if method not in _SAMPLE_METHODS:
        raise SSMCInputError(f"unknown method {method!r}; expected one of {', '.join(_SAMPLE_METHODS)}",
                             field="method")
    v = np.asarray(values)
    ny, nx = grid.shape
    if v.shape[-2:] != (ny, nx):
        raise SSMCInputError(f"values have grid shape {v.shape[-2:]}, the grid is {(ny, nx)}", field="values")
    row, col = grid.fractional_index(x_m, y_m)
    shape = row.shape
    row = np.clip(row.ravel(), 0.0, ny - 1.0)
    col = np.clip(col.ravel(), 0.0, nx - 1.0)
    lead = v.shape[:-2]
    vf = v.reshape(lead + (ny * nx,))
    if method == "nearest":
        idx = np.rint(row).astype(np.intp) * nx + np.rint(col).astype(np.intp)
        return vf[..., idx].reshape(lead + shape)
    r0 = np.minimum(np.floor(row).astype(np.intp), max(ny - 2, 0))
    c0 = np.minimum(np.floor(col).astype(np.intp), max(nx - 2, 0))
    fr, fc = row - r0, col - c0
    r1 = np.minimum(r0 + 1, ny - 1)
    c1 = np.minimum(c0 + 1, nx - 1)
    out = ((1 - fr) * ((1 - fc) * vf[..., r0 * nx + c0] + fc * vf[..., r0 * nx + c1])
           + fr * ((1 - fc) * vf[..., r1 * nx + c0] + fc * vf[..., r1 * nx + c1]))
    return out.reshape(lead + shape)


def sky_view_at(horizons: Horizons, grid: GridGeometry, x_m, y_m, normals) -> np.ndarray:
    """V_d per sample: the horizons interpolated (bilinearly) to each world position and combined
    with that sample's own normal (e.g. the render's per-sample facet normal). x_m, y_m: shape S;
    normals: S + (3,) (east, north, up). Returns S, in [0, 1]."""
    h = sample_grid(horizons.angles, x_m, y_m, grid)
    return view_factor(h, horizons.azimuths, normals)
