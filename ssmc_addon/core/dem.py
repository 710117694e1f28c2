"""Digital elevation models and SSMC class maps (bpy-free): readers, projection, nodata, resampling.

Formats read by `read_dem(path, **opts)` (chosen by file extension):
- GeoTIFF (`.tif`, `.tiff`) through tifffile: ModelPixelScale + ModelTiepoint (or a rotation-free
  ModelTransformation), GeoKeyDirectory (model type, CRS code, linear units, raster type
  PixelIsArea / PixelIsPoint), GDAL_NODATA; int16, uint16, int32, float32, float64; strips or tiles;
  uncompressed or deflate (LZW and others need the optional `imagecodecs` package).
- ESRI ASCII grid (`.asc`), with an optional `.prj` sidecar (WKT) telling geographic from projected.
- numpy `.npz` in the layout of matplotlib's `sample_data/jacksboro_fault_dem.npz`: `elevation`
  (ny, nx), `dx`, `dy` (degrees), `xmin`, `xmax`, `ymin`, `ymax` (the EDGES of the grid, degrees).
  Its rows run north -> south and its `ymin` holds the latitude of the FIRST (northern) row's edge,
  so `ymin > ymax` in that file; we take the first row to lie at the `ymin` key and check that
  `|ymax - ymin| / dy == ny` (and the same for x) so a file with another meaning is refused.
  (matplotlib's own gallery example custom_shaded_3d_surface maps row 0 to `ymin` the same way,
  and shows the file with imshow's default origin, row 0 on top = north.)
- 16-bit (or 8-bit) greyscale PNG heightmaps (`.png`), decoded by the small stdlib-zlib reader in
  this module (no pillow needed); elevation = `z_offset_m + z_scale * DN` with the user-given
  `z_scale` (metres per DN) and `pixel_size_m`.

Conventions of the returned `DEM` (architecture.md "core.dem"):
- `elevation_m` (ny, nx) float64 metres, NaN where there is no data (never 0).
- Rows run north -> south, columns west -> east (row 0 is the northern edge), for every format.
- `x_m`, `y_m`: cell-centre coordinates in LOCAL metres, +x east, +y north, relative to `origin`.
  Regular projected grids give shapes (1, nx) and (ny, 1) (broadcast them, or use `DEM.xy()`);
  geographic grids give full (ny, nx) arrays because the projection bends the grid.
- `origin`: the point of the source CRS (its units: metres, or degrees lon/lat) that is local (0, 0):
  the centre of the tile.
- Geographic (degree) grids are projected to local metres with a transverse Mercator projection
  on the WGS84 ellipsoid, central meridian and latitude of origin at the tile centre, scale 1 on the
  central meridian (Krueger series to n^4, Karney 2011, J. Geodesy 85: 475, Eqs. 6-9 and 35).
  Its error is the point scale distortion `k - 1 ~ x^2 / (2 R^2)` at a distance x from the central
  meridian: measured per tile into `DEM.georef["projection_max_scale_error"]` (the Jacksboro tile,
  30 x 32 km: 2.8e-6, i.e. under 5 cm over 15 km; `projection_error()` computes it for any points). The local y axis is grid north, which differs from
  true north by the meridian convergence `dlon * sin(lat)` away from the central meridian (stored
  as `projection_max_convergence_deg`). `DEM.local_crs` is the PROJ string of this local frame.
- Projected grids keep their metres (feet are converted with the GeoTIFF linear unit).

Nodata: `nodata="hole"` (default: NaN, the mesh gets holes), `"fill"` (filled from the nearest
valid sample, scipy.ndimage.distance_transform_edt; `DEM.filled` marks which), or `"error"`.
Non-finite values (NaN) are nodata; +-Inf is an error. A DEM with no valid sample is an error.

Class maps (`read_classmap(path, dem, known_codes=...)`): integer SSMC codes on the DEM grid; same
formats (GeoTIFF, .asc, .npz with a `codes` array, 8/16-bit PNG). Same shape -> used as is (for
georeferenced files the grids must agree to 1/100 pixel); georeferenced class maps on another
grid of the same CRS are resampled by NEAREST NEIGHBOUR onto the DEM's cell centres; anything else
is an error naming both shapes. Unknown codes: an error listing each unknown code and its pixel count.
"""
from __future__ import annotations

import hashlib
import json
import math
import struct
import time
import zlib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import SSMCInputError
from .atomic import atomic_path, atomic_write_bytes

__all__ = [
    "DEM", "ClassMap", "read_dem", "read_classmap", "decimate", "crop_to_valid", "face_codes",
    "check_codes",
    "code_counts",
    "tm_forward", "tm_grid", "projection_error", "read_png", "write_png", "write_asc", "write_geotiff",
    "DEM_SUFFIXES", "NODATA_MODES", "WGS84_A", "WGS84_F",
]

DEM_SUFFIXES = (".tif", ".tiff", ".asc", ".npz", ".png")
NODATA_MODES = ("hole", "fill", "error")
WGS84_A = 6378137.0               # m, WGS84 semi-major axis
WGS84_F = 1.0 / 298.257223563     # WGS84 flattening

# GeoTIFF tags and keys (GeoTIFF 1.1, OGC 19-008r4)
_TAG_PIXEL_SCALE = 33550
_TAG_TIEPOINT = 33922
_TAG_TRANSFORM = 34264
_TAG_GEOKEYS = 34735
_TAG_GEODOUBLE = 34736
_TAG_GEOASCII = 34737
_TAG_GDAL_NODATA = 42113
_KEY_MODEL_TYPE = 1024       # 1 projected, 2 geographic, 3 geocentric
_KEY_RASTER_TYPE = 1025      # 1 PixelIsArea, 2 PixelIsPoint
_KEY_CITATION = 1026
_KEY_GEOGRAPHIC_TYPE = 2048
_KEY_GEOG_CITATION = 2049
_KEY_PROJECTED_TYPE = 3072
_KEY_PCS_CITATION = 3073
_KEY_PROJ_LINEAR_UNITS = 3076
_LINEAR_UNITS_M = {9001: 1.0, 9002: 0.3048, 9003: 1200.0 / 3937.0}


# --------------------------------------------------------------------------------------------
# data classes
# --------------------------------------------------------------------------------------------
@dataclass
class DEM:
    """An elevation grid in local metres. See the module docstring for every convention."""
    elevation_m: np.ndarray            # (ny, nx) float64, metres, NaN = nodata
    x_m: np.ndarray                    # (1, nx) or (ny, nx): cell-centre easting, local metres
    y_m: np.ndarray                    # (ny, 1) or (ny, nx): cell-centre northing, local metres
    crs: str                           # source CRS, e.g. "EPSG:32616", "EPSG:4326", "LOCAL"
    origin: tuple                      # source-CRS coordinates of local (0, 0) (tile centre)
    pixel_size_m: tuple                # (dx, dy) metres (nominal at the tile centre if geographic)
    georef: dict = field(default_factory=dict)   # provenance + georeference details (JSON-able)
    filled: np.ndarray | None = None   # bool (ny, nx): samples filled by nodata="fill"
    source: str | None = None

    @property
    def shape(self):
        return self.elevation_m.shape

    @property
    def geographic(self) -> bool:
        return bool(self.georef.get("geographic", False))

    @property
    def local_crs(self) -> str:
        return self.georef.get("local_crs", self.crs)

    @property
    def valid(self) -> np.ndarray:
        return np.isfinite(self.elevation_m)

    def xy(self):
        """Full (ny, nx) arrays of local easting and northing, metres (cell centres)."""
        shp = self.elevation_m.shape
        return np.broadcast_to(self.x_m, shp), np.broadcast_to(self.y_m, shp)


@dataclass
class ClassMap:
    """SSMC codes on a DEM's grid. `codes` (ny, nx) int32; `valid` False where the file had nodata."""
    codes: np.ndarray
    valid: np.ndarray
    source: str | None = None
    resampled: bool = False
    info: dict = field(default_factory=dict)

    def counts(self) -> dict:
        """{code: pixel count} over valid pixels."""
        return code_counts(self.codes, None if self.valid.all() else self.valid)


# --------------------------------------------------------------------------------------------
# projection: transverse Mercator (Krueger series, Karney 2011)
# --------------------------------------------------------------------------------------------
def _tm_constants(a=WGS84_A, f=WGS84_F):
    n = f / (2.0 - f)
    n2, n3, n4 = n * n, n ** 3, n ** 4
    big_a = a / (1.0 + n) * (1.0 + n2 / 4.0 + n4 / 64.0)          # Karney 2011 Eq. 14
    alpha = (n / 2 - 2 * n2 / 3 + 5 * n3 / 16 + 41 * n4 / 180,       # Karney 2011 Eq. 35
             13 * n2 / 48 - 3 * n3 / 5 + 557 * n4 / 1440,
             61 * n3 / 240 - 103 * n4 / 140,
             49561 * n4 / 161280)
    e = math.sqrt(f * (2.0 - f))
    return big_a, alpha, e


def tm_forward(lon_deg, lat_deg, lon0_deg, lat0_deg, *, a=WGS84_A, f=WGS84_F):
    """Geographic (deg) -> transverse Mercator (x east, y north) metres, k0 = 1 on lon0, y = 0 at lat0.

    Krueger series (Karney 2011, Eqs. 7-9 and 35); accurate to well under a millimetre within a few
    degrees of the central meridian. Returns (x_m, y_m, k) with k the point scale factor.
    """
    big_a, alpha, e = _tm_constants(a, f)

    def _xi_eta(lon, lat):
        phi = np.radians(lat)
        lam = np.radians(lon - lon0_deg)
        s = np.sin(phi)
        tau = np.tan(phi)
        # conformal latitude tau' (Karney 2011 Eq. 7)
        sigma = np.sinh(e * np.arctanh(e * s))
        taup = tau * np.sqrt(1.0 + sigma * sigma) - sigma * np.sqrt(1.0 + tau * tau)
        xip = np.arctan2(taup, np.cos(lam))                      # Eq. 9
        etap = np.arcsinh(np.sin(lam) / np.hypot(taup, np.cos(lam)))
        xi, eta = xip.copy(), etap.copy()
        dp, dq = np.ones_like(xip), np.zeros_like(xip)          # for the scale factor
        for j, aj in enumerate(alpha, start=1):                   # Eq. 11
            c2, s2 = np.cos(2 * j * xip), np.sin(2 * j * xip)
            ch, sh = np.cosh(2 * j * etap), np.sinh(2 * j * etap)
            xi += aj * s2 * ch
            eta += aj * c2 * sh
            dp += 2 * j * aj * c2 * ch
            dq += 2 * j * aj * s2 * sh
        # point scale (Eq. 25-26): k = A/a * sqrt(p^2+q^2) * sqrt(1+tau^2)/sqrt(tau'^2+cos^2 lam) * sqrt(1-e^2 sin^2 phi)
        k = (big_a / a) * np.hypot(dp, dq) * np.sqrt(1 + tau * tau) * np.sqrt(1 - (e * s) ** 2) \
            / np.hypot(taup, np.cos(lam))
        return xi, eta, k

    lon = np.asarray(lon_deg, dtype=np.float64)
    lat = np.asarray(lat_deg, dtype=np.float64)
    xi, eta, k = _xi_eta(lon, lat)
    xi0, _, _ = _xi_eta(np.float64(lon0_deg), np.float64(lat0_deg))
    return big_a * eta, big_a * (xi - xi0), k


def projection_error(lon_deg, lat_deg, lon0_deg, lat0_deg):
    """Max |k - 1| (relative distance error) and max grid convergence (deg) over the given points.

    k is the transverse Mercator point scale: a distance measured on the local grid differs from
    the ellipsoidal distance by the factor k (Karney 2011 Eq. 25). The convergence (angle between
    grid north and true north) is ~ (lon - lon0) sin(lat) for small offsets.
    """
    _, _, k = tm_forward(lon_deg, lat_deg, lon0_deg, lat0_deg)
    conv = np.degrees(np.arctan(np.tan(np.radians(np.asarray(lon_deg) - lon0_deg))
                                * np.sin(np.radians(lat_deg))))
    return float(np.max(np.abs(k - 1.0))), float(np.max(np.abs(conv)))


PROJECTION_INTERP_TOL_M = 2e-3   # m: largest allowed interpolation error (float32 resolves 2 mm at 32 km)


def tm_grid(lon, lat, lon0, lat0, *, tol_m=PROJECTION_INTERP_TOL_M, exact_below=1 << 18):
    """Transverse Mercator of a regular lon/lat grid (1-D `lon` (nx,), `lat` (ny,), degrees).

    Returns (x_m, y_m, info): (ny, nx) local metres and a dict of measured errors.
    Small grids (< `exact_below` samples) are projected exactly sample by sample. Larger ones are
    projected exactly on every s-th row and column (plus the last) and bilinearly interpolated in
    between (the projection is smooth: the error is ~ h^2/8 times its second derivative, e.g. the
    curvature of the parallels tan(lat)/R); s starts at 16 and is halved until the error measured
    against the exact projection at the centres of the interpolation cells (where bilinear error
    peaks) is below `tol_m` (2 mm). The interpolated coordinates are stored as float32 (what the
    mesh holds anyway; within one ulp, 2 mm at 16 km: `projection_float32_rounding_m`).
    info: projection_max_scale_error (max |k - 1| on the exact nodes, which include the tile's
    edges where it peaks), projection_max_convergence_deg, projection_method,
    projection_interpolation_max_error_m.
    """
    lon = np.asarray(lon, np.float64)
    lat = np.asarray(lat, np.float64)
    ny, nx = lat.size, lon.size
    info = {}

    def stats_from(LONc, LATc, k):
        conv = np.degrees(np.arctan(np.tan(np.radians(LONc - lon0)) * np.sin(np.radians(LATc))))
        info["projection_max_scale_error"] = float(np.max(np.abs(k - 1.0)))
        info["projection_max_convergence_deg"] = float(np.max(np.abs(conv)))

    if ny * nx < exact_below:
        LON, LAT = np.meshgrid(lon, lat)
        x, y, k = tm_forward(LON, LAT, lon0, lat0)
        stats_from(LON, LAT, k)
        info["projection_method"] = "exact at every sample"
        info["projection_interpolation_max_error_m"] = 0.0
        return x, y, info
    s = 16
    while True:
        ri = np.unique(np.r_[np.arange(0, ny, s), ny - 1])
        ci = np.unique(np.r_[np.arange(0, nx, s), nx - 1])
        LONc, LATc = np.meshgrid(lon[ci], lat[ri])
        xc, yc, k = tm_forward(LONc, LATc, lon0, lat0)
        # error check at the centres of the interpolation cells
        rm = (ri[:-1] + ri[1:]) / 2.0
        cm = (ci[:-1] + ci[1:]) / 2.0
        lon_m = np.interp(cm, np.arange(nx), lon)
        lat_m = np.interp(rm, np.arange(ny), lat)
        LONm, LATm = np.meshgrid(lon_m, lat_m)
        xm, ym, _ = tm_forward(LONm, LATm, lon0, lat0)
        xi = 0.25 * (xc[:-1, :-1] + xc[1:, :-1] + xc[:-1, 1:] + xc[1:, 1:])
        yi = 0.25 * (yc[:-1, :-1] + yc[1:, :-1] + yc[:-1, 1:] + yc[1:, 1:])
        err = float(max(np.max(np.abs(xi - xm)), np.max(np.abs(yi - ym))))
        if err <= tol_m or s <= 2:
            break
        s //= 2
    stats_from(LONc, LATc, k)
    info["projection_method"] = (f"exact on every {s}th row and column, bilinear in between, "
                                 "stored as float32")
    info["projection_interpolation_max_error_m"] = err
    # float32 storage (the mesh positions are float32 anyway): one ulp at the largest |x|, |y|
    big = float(max(np.abs(xc).max(), np.abs(yc).max()))
    info["projection_float32_rounding_m"] = big * 2.0 ** -23
    return (_bilinear_up(xc, ri, ci, ny, nx, np.float32), _bilinear_up(yc, ri, ci, ny, nx, np.float32),
            info)


def _bilinear_up(a, ri, ci, ny, nx, dtype=np.float64):
    """Bilinear interpolation of node values a (len(ri), len(ci)) onto the full (ny, nx) grid.

    Nodes are rows/columns 0, s, 2s, ..., m s and the last one (ri, ci from `tm_grid`). The node
    differences are formed in float64 and only then rounded to `dtype`, so a float32 result is
    within one ulp of the float64 interpolation.
    """
    j = np.clip(np.searchsorted(ci, np.arange(nx), side="right") - 1, 0, ci.size - 2)
    t = (np.arange(nx) - ci[j]) / (ci[j + 1] - ci[j])
    b64 = a[:, j] * (1.0 - t) + a[:, j + 1] * t           # (len(ri), nx): along the columns
    b = b64.astype(dtype)
    out = np.empty((ny, nx), dtype)
    s = int(ri[1] - ri[0]) if ri.size > 1 else 1
    m = (ny - 1) // s                                      # node intervals of full length s
    full = out[:m * s].reshape(m, s, nx)
    tr = (np.arange(s) / s).astype(dtype)[None, :, None]
    np.multiply(tr, (b64[1:m + 1] - b64[:m]).astype(dtype)[:, None, :], out=full)
    full += b[:m][:, None, :]
    r0 = m * s
    if r0 < ny - 1:                                        # a shorter last interval
        tl = ((np.arange(r0, ny) - r0) / (ny - 1 - r0))[:, None]
        out[r0:] = b64[m] + tl * (b64[m + 1] - b64[m])
    else:
        out[ny - 1] = b[m]
    return out


# --------------------------------------------------------------------------------------------
# helpers
# --------------------------------------------------------------------------------------------
def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 22), b""):
            h.update(chunk)
    return h.hexdigest()


def _positive(value, *, file, field):
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise SSMCInputError(f"must be a number, got {value!r}", file=file, field=field) from None
    if not math.isfinite(v) or v <= 0:
        raise SSMCInputError(f"must be a finite positive number, got {v!r}", file=file, field=field)
    return v


def _finite(value, *, file, field):
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise SSMCInputError(f"must be a number, got {value!r}", file=file, field=field) from None
    if not math.isfinite(v):
        raise SSMCInputError(f"must be finite, got {v!r}", file=file, field=field)
    return v


def _check_grid(arr, *, file, what="elevation"):
    if arr.ndim != 2:
        raise SSMCInputError(f"expected a 2-D grid, got shape {arr.shape}", file=file, field=what)
    if arr.shape[0] < 2 or arr.shape[1] < 2:
        raise SSMCInputError(f"grid of shape {arr.shape} is too small (need at least 2 x 2 samples)",
                             file=file, field=what)


def _to_float_elevation(raw, nodata_value, *, file):
    """Raw samples -> float64 metres with NaN for nodata; +-Inf is an error."""
    if raw.dtype.kind not in "iuf":
        raise SSMCInputError(f"unsupported sample type {raw.dtype}", file=file, field="elevation")
    z = raw.astype(np.float64, copy=True)
    if nodata_value is not None and math.isfinite(nodata_value):
        if raw.dtype.kind == "f":
            z[raw == raw.dtype.type(nodata_value)] = np.nan
        else:
            z[raw == nodata_value] = np.nan
    if raw.dtype.kind == "f":
        fin = np.isfinite(z)
        if not fin.all():
            n = int(np.isinf(z[~fin]).sum())
            if n:
                raise SSMCInputError(f"{n} samples are +-Inf (not a valid elevation or nodata "
                                     "marker)", file=file, field="elevation")
    return z


def _apply_nodata(z, mode, *, file):
    if mode not in NODATA_MODES:
        raise SSMCInputError(f"unknown nodata mode {mode!r} (expected one of {NODATA_MODES})",
                             file=file, field="nodata")
    fin = np.isfinite(z)
    nbad = int(z.size - np.count_nonzero(fin))
    if nbad == z.size:
        raise SSMCInputError("every sample is nodata (or NaN): nothing to build", file=file,
                             field="elevation")
    if nbad == 0:
        return z, None
    bad = ~fin
    del fin
    if mode == "error":
        raise SSMCInputError(f"{nbad} of {bad.size} samples are nodata (nodata='error'); use "
                             "nodata='hole' or 'fill'", file=file, field="elevation")
    if mode == "fill":
        from scipy import ndimage
        idx = ndimage.distance_transform_edt(bad, return_distances=False, return_indices=True)
        z = z[tuple(idx)]
        return z, bad
    return z, None


def _finish(z_raw, *, file, crs, geographic, x0, y0, sx, sy, nodata_value, nodata, z_scale, z_offset,
            georef_extra, pixel_is_point=False, stats=None):
    """Common tail: elevation floats, nodata, local coordinates, georef dict.

    (x0, y0) is the source-CRS coordinate of the CENTRE of sample (row 0, col 0); sx, sy > 0 are the
    sample spacings in source units; rows run north -> south.
    """
    _check_grid(z_raw, file=file)
    t_conv = time.perf_counter()
    z = _to_float_elevation(z_raw, nodata_value, file=file)
    if z_scale != 1.0 or z_offset != 0.0:
        z = z * z_scale + z_offset
    z, filled = _apply_nodata(z, nodata, file=file)
    t_proj = time.perf_counter()
    ny, nx = z.shape
    cx = x0 + sx * (nx - 1) / 2.0      # tile centre (source units)
    cy = y0 - sy * (ny - 1) / 2.0
    georef = {"source_file": str(file), "crs": crs, "geographic": geographic,
              "shape": [ny, nx], "rows": "north_to_south",
              "pixel_size_src": [sx, sy], "first_centre_src": [x0, y0],
              "nodata_value": nodata_value, "nodata_mode": nodata,
              "nodata_count": None,
              "z_scale": z_scale, "z_offset_m": z_offset}
    georef.update(georef_extra)
    if geographic:
        if not (-180.0 <= x0 <= 360.0 and -90.0 <= y0 - sy * (ny - 1) and y0 <= 90.0):
            raise SSMCInputError(f"geographic grid lies outside lon/lat range (first sample "
                                 f"{x0}, {y0}; last latitude {y0 - sy * (ny - 1)})", file=file,
                                 field="georeference")
        lon = x0 + sx * np.arange(nx, dtype=np.float64)
        lat = y0 - sy * np.arange(ny, dtype=np.float64)
        x_m, y_m, info = tm_grid(lon, lat, cx, cy)
        georef["projection"] = ("transverse Mercator, WGS84 ellipsoid, k0=1, centred on the tile "
                                "(Krueger series, Karney 2011)")
        georef["local_crs"] = (f"+proj=tmerc +lat_0={cy:.10f} +lon_0={cx:.10f} +k_0=1 +x_0=0 +y_0=0 "
                               "+ellps=WGS84 +units=m +no_defs")
        georef.update(info)
        # nominal metres per sample at the tile centre
        xc, yc, _ = tm_forward(np.array([cx - sx / 2, cx + sx / 2, cx, cx]),
                               np.array([cy, cy, cy - sy / 2, cy + sy / 2]), cx, cy)
        pixel_size_m = (float(xc[1] - xc[0]), float(yc[3] - yc[2]))
    else:
        unit = georef.get("linear_unit_m", 1.0)
        x_m = ((x0 - cx) + sx * np.arange(nx, dtype=np.float64))[None, :] * unit
        y_m = ((y0 - cy) - sy * np.arange(ny, dtype=np.float64))[:, None] * unit
        pixel_size_m = (sx * unit, sy * unit)
        georef["local_crs"] = f"{crs} shifted by -origin"
    georef["pixel_size_m"] = list(pixel_size_m)
    georef["origin_src"] = [cx, cy]
    georef["pixel_is_point"] = bool(pixel_is_point)
    fin = np.isfinite(z)
    n_valid = int(np.count_nonzero(fin))
    georef["nodata_count"] = int(z.size - n_valid) if filled is None else int(filled.sum())
    if n_valid == z.size:
        georef["elevation_range_m"] = [float(z.min()), float(z.max())]
    else:
        georef["elevation_range_m"] = [float(np.min(z, where=fin, initial=np.inf)),
                                       float(np.max(z, where=fin, initial=-np.inf))]
    del fin
    if stats is not None:
        stats["nodata"] = t_proj - t_conv
        stats["project"] = time.perf_counter() - t_proj
    return DEM(elevation_m=z, x_m=x_m, y_m=y_m, crs=crs, origin=(cx, cy),
               pixel_size_m=pixel_size_m, georef=georef, filled=filled, source=str(file))


# --------------------------------------------------------------------------------------------
# readers
# --------------------------------------------------------------------------------------------
def read_dem(path, *, nodata="hole", nodata_value=None, z_scale=1.0, z_offset_m=0.0,
             pixel_size_m=None, crs=None, band=0, stats=None) -> DEM:
    """Read an elevation raster into a `DEM` (metres; see the module docstring).

    nodata: "hole" | "fill" | "error". nodata_value: override the file's nodata marker.
    z_scale, z_offset_m: elevation = z_offset_m + z_scale * sample (required scale for PNG).
    pixel_size_m: sample spacing for PNG heightmaps (required there; not allowed elsewhere).
    crs: override / declare the CRS ("EPSG:4326" makes an .asc grid geographic).
    band: which sample of a multi-band GeoTIFF.
    stats: if a dict, filled with stage times in seconds: "read" (file parsing and decoding,
    hashing), "nodata" (conversion to float metres and nodata handling), "project" (local
    coordinates: the projection for geographic grids).
    """
    t_read = time.perf_counter()
    path = Path(path)
    if not path.is_file():
        raise SSMCInputError("no such file", file=path, field="dem")
    suffix = path.suffix.lower()
    if suffix not in DEM_SUFFIXES:
        raise SSMCInputError(f"unknown DEM format '{suffix}' (expected one of {DEM_SUFFIXES})",
                             file=path, field="dem")
    if path.stat().st_size == 0:
        raise SSMCInputError("file is empty", file=path, field="dem")
    z_scale = _finite(z_scale, file=path, field="z_scale")
    if z_scale == 0:
        raise SSMCInputError("must not be 0", file=path, field="z_scale")
    z_offset_m = _finite(z_offset_m, file=path, field="z_offset_m")
    if nodata_value is not None:
        nodata_value = float(nodata_value)
    if nodata not in NODATA_MODES:
        raise SSMCInputError(f"unknown nodata mode {nodata!r} (expected one of {NODATA_MODES})",
                             file=path, field="nodata")
    if suffix != ".png" and pixel_size_m is not None:
        raise SSMCInputError("pixel_size_m applies to PNG heightmaps only (this file carries its "
                             "own georeference)", file=path, field="pixel_size_m")
    sub = {}
    common = dict(nodata=nodata, z_scale=z_scale, z_offset=z_offset_m, stats=sub)
    georef_extra = {"sha256": _sha256(path), "format": suffix.lstrip(".")}
    if suffix in (".tif", ".tiff"):
        raw, g = _read_geotiff(path, band=band)
        georef_extra.update(g.pop("extra"))
        nd = g.pop("nodata") if nodata_value is None else nodata_value
        if crs is not None:
            g["crs"] = crs
        dem = _finish(raw, file=path, nodata_value=nd, georef_extra=georef_extra, **g, **common)
    elif suffix == ".asc":
        raw, g = _read_asc(path, crs=crs)
        georef_extra.update(g.pop("extra"))
        nd = g.pop("nodata") if nodata_value is None else nodata_value
        dem = _finish(raw, file=path, nodata_value=nd, georef_extra=georef_extra, **g, **common)
    elif suffix == ".npz":
        raw, g = _read_npz(path)
        if crs is not None:
            g["crs"] = crs
        dem = _finish(raw, file=path, nodata_value=nodata_value, georef_extra=georef_extra, **g,
                      **common)
    else:  # .png
        if pixel_size_m is None:
            raise SSMCInputError("a PNG heightmap needs pixel_size_m (metres per sample)",
                                 file=path, field="pixel_size_m")
        ps = _positive(pixel_size_m, file=path, field="pixel_size_m")
        raw, bitdepth = read_png(path)
        georef_extra["png_bit_depth"] = bitdepth
        if z_scale == 1.0:
            georef_extra["warning"] = "z_scale = 1 m per DN (the PNG carries no vertical scale)"
        dem = _finish(raw, file=path, nodata_value=nodata_value, georef_extra=georef_extra,
                      crs=crs or "LOCAL", geographic=False, x0=0.0, y0=0.0, sx=ps, sy=ps, **common)
    if stats is not None:
        total = time.perf_counter() - t_read
        stats["read"] = total - sub.get("nodata", 0.0) - sub.get("project", 0.0)
        stats.update(sub)
    return dem


def _read_geotiff(path, *, band=0):
    import tifffile
    try:
        with tifffile.TiffFile(path) as tif:
            if not tif.pages:
                raise SSMCInputError("TIFF has no image", file=path, field="dem")
            page = tif.pages[0]
            tags = {t.code: t.value for t in page.tags.values()}
            try:
                arr = page.asarray()
            except SSMCInputError:
                raise
            except Exception as exc:  # truncated strips, unsupported compression ...
                raise SSMCInputError(f"cannot decode the image data ({type(exc).__name__}: {exc})",
                                     file=path, field="image") from None
    except SSMCInputError:
        raise
    except Exception as exc:
        raise SSMCInputError(f"not a readable TIFF ({type(exc).__name__}: {exc})", file=path,
                             field="dem") from None
    if arr.ndim == 3:
        # planar (bands, ny, nx) or contiguous (ny, nx, bands)
        spp = int(tags.get(277, 1))
        if arr.shape[-1] == spp:
            if not 0 <= band < spp:
                raise SSMCInputError(f"band {band} out of range (file has {spp})", file=path,
                                     field="band")
            arr = arr[..., band]
        elif arr.shape[0] == spp:
            arr = arr[band]
    if arr.ndim != 2:
        raise SSMCInputError(f"expected a single 2-D elevation band, got shape {arr.shape}",
                             file=path, field="image")
    keys = _parse_geokeys(tags, path)
    model_type = keys.get(_KEY_MODEL_TYPE)
    if model_type == 3:
        raise SSMCInputError("geocentric GeoTIFFs are not supported", file=path,
                             field="GTModelTypeGeoKey")
    geographic = model_type == 2
    pixel_is_point = keys.get(_KEY_RASTER_TYPE, 1) == 2
    extra = {"geokeys": {str(k): (v if isinstance(v, (int, float, str)) else str(v))
                         for k, v in keys.items()}}
    if geographic:
        code = keys.get(_KEY_GEOGRAPHIC_TYPE)
        crs = f"EPSG:{code}" if isinstance(code, int) and code != 32767 else \
            (keys.get(_KEY_GEOG_CITATION) or "geographic (user-defined; WGS84 ellipsoid assumed)")
    elif model_type == 1:
        code = keys.get(_KEY_PROJECTED_TYPE)
        crs = f"EPSG:{code}" if isinstance(code, int) and code != 32767 else \
            (keys.get(_KEY_PCS_CITATION) or keys.get(_KEY_CITATION) or "projected (user-defined)")
        unit = keys.get(_KEY_PROJ_LINEAR_UNITS, 9001)
        if unit not in _LINEAR_UNITS_M:
            raise SSMCInputError(f"unsupported linear unit code {unit} (metre 9001, foot 9002, "
                                 "US survey foot 9003)", file=path, field="ProjLinearUnitsGeoKey")
        extra["linear_unit_m"] = _LINEAR_UNITS_M[unit]
    else:
        crs = "LOCAL (no GeoKeyDirectory: projected metres assumed)"
        extra["warning"] = "no GeoKeyDirectory: coordinates taken as projected metres"
    # affine georeference: centre of sample (0, 0), spacings
    if _TAG_TRANSFORM in tags and _TAG_PIXEL_SCALE not in tags:
        m = np.asarray(tags[_TAG_TRANSFORM], dtype=np.float64)
        if m.size != 16:
            raise SSMCInputError(f"ModelTransformation must have 16 values, has {m.size}",
                                 file=path, field="ModelTransformationTag")
        m = m.reshape(4, 4)
        if m[0, 1] != 0 or m[1, 0] != 0:
            raise SSMCInputError("rotated / sheared grids are not supported", file=path,
                                 field="ModelTransformationTag")
        sx, sy_signed = m[0, 0], m[1, 1]
        tx, ty = m[0, 3], m[1, 3]
        if sx <= 0:
            raise SSMCInputError(f"negative or zero x pixel size {sx}", file=path,
                                 field="ModelTransformationTag")
        if sy_signed > 0:   # rows run south -> north: flip to our north -> south convention
            arr = arr[::-1]
            ty = ty + sy_signed * (arr.shape[0])
            extra["flipped_rows"] = True
        sy = abs(sy_signed)
        if sy == 0:
            raise SSMCInputError("zero y pixel size", file=path, field="ModelTransformationTag")
        off = 0.0 if pixel_is_point else 0.5
        x0, y0 = tx + off * sx, ty - off * sy
    else:
        if _TAG_PIXEL_SCALE not in tags or _TAG_TIEPOINT not in tags:
            raise SSMCInputError("no georeference: needs ModelPixelScale + ModelTiepoint or "
                                 "ModelTransformation", file=path, field="ModelPixelScaleTag")
        scale = np.asarray(tags[_TAG_PIXEL_SCALE], dtype=np.float64).ravel()
        tie = np.asarray(tags[_TAG_TIEPOINT], dtype=np.float64).ravel()
        if scale.size < 2 or tie.size < 6:
            raise SSMCInputError("ModelPixelScale needs 3 values and ModelTiepoint 6", file=path,
                                 field="ModelPixelScaleTag")
        sx = _positive(scale[0], file=path, field="ModelPixelScaleTag[0] (x pixel size)")
        sy = _positive(scale[1], file=path, field="ModelPixelScaleTag[1] (y pixel size)")
        i, j, _, tx, ty, _ = tie[:6]
        if not all(math.isfinite(v) for v in (i, j, tx, ty)):
            raise SSMCInputError("non-finite tiepoint", file=path, field="ModelTiepointTag")
        off = 0.0 if pixel_is_point else 0.5
        x0 = tx + (off - i) * sx
        y0 = ty - (off - j) * sy
    nodata = None
    if _TAG_GDAL_NODATA in tags:
        txt = str(tags[_TAG_GDAL_NODATA]).strip().strip("\x00")
        try:
            nodata = float(txt)
        except ValueError:
            raise SSMCInputError(f"GDAL_NODATA is not a number: {txt!r}", file=path,
                                 field="GDAL_NODATA") from None
    extra["dtype"] = str(arr.dtype)
    return arr, dict(crs=crs, geographic=geographic, x0=float(x0), y0=float(y0), sx=float(sx),
                     sy=float(sy), nodata=nodata, pixel_is_point=pixel_is_point, extra=extra)


def _parse_geokeys(tags, path):
    if _TAG_GEOKEYS not in tags:
        return {}
    d = [int(v) for v in np.asarray(tags[_TAG_GEOKEYS]).ravel()]
    if len(d) < 4 or len(d) < 4 + 4 * d[3]:
        raise SSMCInputError("GeoKeyDirectory is truncated", file=path, field="GeoKeyDirectoryTag")
    doubles = np.asarray(tags.get(_TAG_GEODOUBLE, ()), dtype=np.float64).ravel()
    ascii_ = tags.get(_TAG_GEOASCII, "")
    if isinstance(ascii_, bytes):
        ascii_ = ascii_.decode("latin-1")
    keys = {}
    for k in range(d[3]):
        key, loc, count, off = d[4 + 4 * k: 8 + 4 * k]
        if loc == 0:
            keys[key] = off
        elif loc == _TAG_GEODOUBLE:
            keys[key] = float(doubles[off]) if off < doubles.size else None
        elif loc == _TAG_GEOASCII:
            keys[key] = ascii_[off:off + count].rstrip("|").strip()
    return keys


def _read_asc(path, *, crs=None):
    try:
        text = path.read_text(encoding="ascii")
    except UnicodeDecodeError:
        raise SSMCInputError("not an ESRI ASCII grid (non-ASCII bytes)", file=path,
                             field="dem") from None
    lines = text.splitlines()
    header = {}
    n_head = 0
    for line in lines[:10]:
        tok = line.split()
        if len(tok) == 2 and tok[0][:1].isalpha():
            header[tok[0].lower()] = tok[1]
            n_head += 1
        else:
            break
    for req in ("ncols", "nrows"):
        if req not in header:
            raise SSMCInputError("missing header key", file=path, field=req)
    try:
        nx, ny = int(header["ncols"]), int(header["nrows"])
    except ValueError:
        raise SSMCInputError("ncols / nrows must be integers", file=path, field="ncols") from None
    if nx <= 0 or ny <= 0:
        raise SSMCInputError(f"zero or negative size ({ny} rows x {nx} columns)", file=path,
                             field="nrows" if ny <= 0 else "ncols")
    if "cellsize" in header:
        sx = sy = _positive(header["cellsize"], file=path, field="cellsize")
    elif "dx" in header and "dy" in header:
        sx = _positive(header["dx"], file=path, field="dx")
        sy = _positive(header["dy"], file=path, field="dy")
    else:
        raise SSMCInputError("missing header key", file=path, field="cellsize")
    if "xllcorner" in header:
        xll = _finite(header["xllcorner"], file=path, field="xllcorner") + sx / 2
    elif "xllcenter" in header:
        xll = _finite(header["xllcenter"], file=path, field="xllcenter")
    else:
        raise SSMCInputError("missing header key", file=path, field="xllcorner")
    if "yllcorner" in header:
        yll = _finite(header["yllcorner"], file=path, field="yllcorner") + sy / 2
    elif "yllcenter" in header:
        yll = _finite(header["yllcenter"], file=path, field="yllcenter")
    else:
        raise SSMCInputError("missing header key", file=path, field="yllcorner")
    nodata = None
    if "nodata_value" in header:
        nodata = _finite(header["nodata_value"], file=path, field="NODATA_value")
    body = "\n".join(lines[n_head:]).split()
    if len(body) != nx * ny:
        raise SSMCInputError(f"expected nrows*ncols = {ny}*{nx} = {nx * ny} values, found "
                             f"{len(body)} (truncated or corrupt)", file=path, field="data")
    try:
        vals = np.array(body, dtype=np.float64)
    except ValueError:
        for k, tok in enumerate(body):
            try:
                float(tok)
            except ValueError:
                raise SSMCInputError(f"value {tok!r} is not a number (data row {k // nx + 1}, "
                                     f"column {k % nx + 1})", file=path, field="data") from None
        raise
    vals = vals.reshape(ny, nx)
    extra = {}
    geographic = False
    prj = path.with_suffix(".prj")
    if crs is not None:
        geographic = crs.upper() in ("EPSG:4326", "EPSG:4269", "EPSG:4267", "WGS84", "LONLAT")
    elif prj.is_file():
        wkt = prj.read_text(encoding="utf-8", errors="replace").strip()
        extra["prj_wkt"] = wkt
        geographic = wkt.upper().startswith("GEOGCS") or wkt.upper().startswith("GEOGCRS")
        crs = wkt.split('"')[1] if '"' in wkt else wkt[:60]
    else:
        crs = "LOCAL (no .prj: projected metres assumed)"
        extra["warning"] = "no .prj sidecar: coordinates taken as projected metres"
    x0 = xll
    y0 = yll + sy * (ny - 1)       # centre of the first (northern) row
    return vals, dict(crs=crs, geographic=geographic, x0=x0, y0=y0, sx=sx, sy=sy, nodata=nodata,
                      extra=extra)


def _read_npz(path):
    try:
        with np.load(path, allow_pickle=False) as d:
            data = {k: d[k] for k in d.files}
    except Exception as exc:
        raise SSMCInputError(f"not a readable .npz ({type(exc).__name__}: {exc})", file=path,
                             field="dem") from None
    for k in ("elevation", "dx", "dy", "xmin", "xmax", "ymin", "ymax"):
        if k not in data:
            raise SSMCInputError("missing array (matplotlib jacksboro layout: elevation, dx, dy, "
                                 "xmin, xmax, ymin, ymax)", file=path, field=k)
    z = data["elevation"]
    _check_grid(z, file=path)
    ny, nx = z.shape
    dx = _positive(data["dx"], file=path, field="dx")
    dy = _positive(data["dy"], file=path, field="dy")
    xmin, xmax = (_finite(data[k], file=path, field=k) for k in ("xmin", "xmax"))
    ymin, ymax = (_finite(data[k], file=path, field=k) for k in ("ymin", "ymax"))
    # the keys are the grid's EDGES: |xmax - xmin| = nx dx, |ymax - ymin| = ny dy (to 1e-3 pixel)
    for name, span, n, d in (("xmin/xmax", xmax - xmin, nx, dx), ("ymin/ymax", ymax - ymin, ny, dy)):
        if abs(abs(span) / d - n) > 1e-3:
            raise SSMCInputError(f"extent {abs(span)} / spacing {d} = {abs(span) / d:.4f} does not "
                                 f"match the grid size {n} (keys are read as grid edges)",
                                 file=path, field=name)
    if xmax < xmin:
        raise SSMCInputError("xmax < xmin: columns running east -> west are not supported",
                             file=path, field="xmin/xmax")
    # rows: the first row lies at the `ymin` key's edge (matplotlib's file: ymin is the north edge)
    if ymin > ymax:        # first row north (matplotlib's file)
        y0 = ymin - dy / 2
    else:                  # first row south: flip to north -> south
        z = z[::-1]
        y0 = ymax - dy / 2
    return z, dict(crs="EPSG:4326 (assumed: the npz layout names no datum)", geographic=True,
                   x0=xmin + dx / 2, y0=y0, sx=dx, sy=dy)


# --------------------------------------------------------------------------------------------
# PNG (stdlib zlib) reader and writer
# --------------------------------------------------------------------------------------------
_PNG_SIG = b"\x89PNG\r\n\x1a\n"


def read_png(path, *, unfilter="auto"):
    """Decode a greyscale PNG (8 or 16 bit, non-interlaced) -> (array uint8/uint16 (ny, nx), bit depth).

    Implements the PNG filters (RFC 2083 section 6). unfilter="rows": row by row (None/Sub/Up
    vectorised, Average/Paeth a Python loop over the row's bytes); "wavefront": all rows at once,
    one anti-diagonal of pixels per vectorised step; "auto" (default) takes the wavefront when
    more than half of the rows are Average/Paeth (measured: 2.4x faster for an all-Paeth 1024^2
    16-bit image, equal for pillow's typical mix; benchmarks/bench_terrain.py --png).
    """
    path = Path(path)
    data = path.read_bytes()
    if not data.startswith(_PNG_SIG):
        raise SSMCInputError("not a PNG file (bad signature)", file=path, field="dem")
    pos, ihdr, idat, ended = 8, None, [], False
    while pos + 8 <= len(data):
        (length,) = struct.unpack(">I", data[pos:pos + 4])
        ctype = data[pos + 4:pos + 8]
        body = data[pos + 8:pos + 8 + length]
        crc = data[pos + 8 + length:pos + 12 + length]
        if len(body) != length or len(crc) != 4:
            raise SSMCInputError(f"PNG truncated inside chunk {ctype!r}", file=path, field="dem")
        if struct.unpack(">I", crc)[0] != zlib.crc32(ctype + body):
            raise SSMCInputError(f"PNG chunk {ctype!r} fails its CRC (corrupt file)", file=path,
                                 field="dem")
        pos += 12 + length
        if ctype == b"IHDR":
            ihdr = struct.unpack(">IIBBBBB", body)
        elif ctype == b"IDAT":
            idat.append(body)
        elif ctype == b"IEND":
            ended = True
            break
    if ihdr is None:
        raise SSMCInputError("PNG has no IHDR chunk", file=path, field="dem")
    if not ended:
        raise SSMCInputError("PNG truncated (no IEND chunk)", file=path, field="dem")
    w, h, depth, ctype, comp, filt, interlace = ihdr
    if ctype != 0 or depth not in (8, 16):
        raise SSMCInputError(f"only greyscale 8- or 16-bit PNGs are height maps (colour type "
                             f"{ctype}, bit depth {depth})", file=path, field="dem")
    if interlace:
        raise SSMCInputError("interlaced PNGs are not supported", file=path, field="dem")
    if w == 0 or h == 0:
        raise SSMCInputError("zero-size PNG", file=path, field="dem")
    try:
        raw = zlib.decompress(b"".join(idat))
    except zlib.error as exc:
        raise SSMCInputError(f"PNG image data is corrupt ({exc})", file=path, field="dem") from None
    bpp = depth // 8
    stride = w * bpp
    if len(raw) != h * (stride + 1):
        raise SSMCInputError(f"PNG image data has {len(raw)} bytes, expected {h * (stride + 1)}",
                             file=path, field="dem")
    rows = np.frombuffer(raw, dtype=np.uint8).reshape(h, stride + 1)
    ftype = rows[:, 0]
    if (ftype > 4).any():
        raise SSMCInputError("PNG uses an unknown row filter (corrupt file)", file=path, field="dem")
    if unfilter not in ("auto", "rows", "wavefront"):
        raise ValueError(f"unfilter must be 'auto', 'rows' or 'wavefront', not {unfilter!r}")
    slow_share = float(np.isin(ftype, (3, 4)).mean())
    if unfilter == "wavefront" or (unfilter == "auto" and slow_share > 0.5 and h > 8 and w > 8):
        out = _unfilter_wavefront(rows[:, 1:], ftype, h, w, bpp)
    else:
        out = np.empty((h, stride), dtype=np.uint8)
        prev = np.zeros(stride, dtype=np.uint8)
        for r in range(h):
            line = rows[r, 1:]
            f = ftype[r]
            if f == 0:
                cur = line
            elif f == 1:   # Sub: cumulative sum per byte position modulo bpp
                cur = np.cumsum(line.reshape(-1, bpp), axis=0, dtype=np.uint64).astype(np.uint8) \
                    .ravel()
            elif f == 2:   # Up
                cur = line + prev
            else:
                cur = _unfilter_slow(line, prev, bpp, f)
            out[r] = cur
            prev = out[r]
    if depth == 16:
        arr = out.view(">u2").reshape(h, w).astype(np.uint16)
    else:
        arr = out.reshape(h, w)
    return arr, depth


def _unfilter_wavefront(data, ftype, h, w, bpp):
    """Undo every PNG row filter at once, one anti-diagonal of pixels at a time.

    Pixel (r, c) depends on (r, c-1), (r-1, c) and (r-1, c-1) only (RFC 2083 6.2-6.6), all on
    earlier anti-diagonals r + c, so each diagonal is one vectorised step: h + w - 1 numpy steps
    instead of h * w * bpp Python steps for the Average and Paeth filters.
    """
    x = data.reshape(h, w, bpp).astype(np.int16)
    out = np.zeros((h + 1, w + 1, bpp), np.int16)           # zero row/column of padding
    ft = ftype.astype(np.int16)
    for d in range(h + w - 1):
        r = np.arange(max(0, d - w + 1), min(h - 1, d) + 1)
        c = d - r
        a = out[r + 1, c]           # left
        b = out[r, c + 1]           # up
        cc = out[r, c]              # up-left
        f = ft[r][:, None]
        p = a + b - cc
        pa, pb, pc = np.abs(p - a), np.abs(p - b), np.abs(p - cc)
        paeth = np.where((pa <= pb) & (pa <= pc), a, np.where(pb <= pc, b, cc))
        pred = np.select([f == 1, f == 2, f == 3, f == 4], [a, b, (a + b) >> 1, paeth], 0)
        out[r + 1, c + 1] = (x[r, c] + pred) & 0xFF
    return out[1:, 1:].astype(np.uint8).reshape(h, w * bpp)


def _unfilter_slow(line, prev, bpp, f):
    cur = bytearray(line.tobytes())
    up = prev.tobytes()
    n = len(cur)
    if f == 3:   # Average
        for i in range(n):
            a = cur[i - bpp] if i >= bpp else 0
            cur[i] = (cur[i] + ((a + up[i]) >> 1)) & 0xFF
    else:        # Paeth
        for i in range(n):
            a = cur[i - bpp] if i >= bpp else 0
            b = up[i]
            c = up[i - bpp] if i >= bpp else 0
            p = a + b - c
            pa, pb, pc = abs(p - a), abs(p - b), abs(p - c)
            pred = a if (pa <= pb and pa <= pc) else (b if pb <= pc else c)
            cur[i] = (cur[i] + pred) & 0xFF
    return np.frombuffer(bytes(cur), dtype=np.uint8)


def write_png(path, arr):
    """Write a uint8 or uint16 greyscale PNG (filter None), atomically."""
    arr = np.asarray(arr)
    if arr.ndim != 2 or arr.dtype not in (np.uint8, np.uint16):
        raise ValueError("write_png needs a 2-D uint8 or uint16 array")
    depth = 8 if arr.dtype == np.uint8 else 16
    h, w = arr.shape
    body = arr.astype(">u2").tobytes() if depth == 16 else arr.tobytes()
    stride = w * (depth // 8)
    raw = b"".join(b"\x00" + body[r * stride:(r + 1) * stride] for r in range(h))

    def chunk(t, b):
        return struct.pack(">I", len(b)) + t + b + struct.pack(">I", zlib.crc32(t + b))
    png = (_PNG_SIG + chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, depth, 0, 0, 0, 0))
           + chunk(b"IDAT", zlib.compress(raw, 9)) + chunk(b"IEND", b""))
    _atomic_write(path, png)


def write_asc(path, arr, *, xllcorner, yllcorner, cellsize, nodata_value=None, fmt="%.6g"):
    """Write an ESRI ASCII grid (rows north -> south), atomically."""
    arr = np.asarray(arr)
    ny, nx = arr.shape
    head = [f"ncols {nx}", f"nrows {ny}", f"xllcorner {xllcorner!r}", f"yllcorner {yllcorner!r}",
            f"cellsize {cellsize!r}"]
    if nodata_value is not None:
        head.append(f"NODATA_value {nodata_value}")
    a = arr.astype(np.float64)
    if nodata_value is not None:
        a = np.where(np.isfinite(a), a, nodata_value)
    body = "\n".join(" ".join(fmt % v for v in row) for row in a)
    _atomic_write(path, ("\n".join(head) + "\n" + body + "\n").encode("ascii"))


def write_geotiff(path, arr, *, x_ul, y_ul, sx, sy, epsg=None, geographic=False, nodata=None,
                  tile=None, compression=None, pixel_is_point=False, linear_unit=9001):
    """Write a single-band GeoTIFF (ModelPixelScale + ModelTiepoint + GeoKeys), atomically.

    (x_ul, y_ul) is the upper-left CORNER of the grid (PixelIsArea) or the centre of the first
    sample (pixel_is_point=True).
    """
    import tifffile
    keys = [1, 1, 0, 0]
    entries = [(_KEY_MODEL_TYPE, 0, 1, 2 if geographic else 1),
               (_KEY_RASTER_TYPE, 0, 1, 2 if pixel_is_point else 1)]
    if geographic:
        entries.append((_KEY_GEOGRAPHIC_TYPE, 0, 1, epsg or 4326))
    else:
        if epsg is not None:
            entries.append((_KEY_PROJECTED_TYPE, 0, 1, epsg))
        entries.append((_KEY_PROJ_LINEAR_UNITS, 0, 1, linear_unit))
    keys[3] = len(entries)
    for e in entries:
        keys.extend(e)
    extratags = [(_TAG_PIXEL_SCALE, 12, 3, (float(sx), float(sy), 0.0), True),
                 (_TAG_TIEPOINT, 12, 6, (0.0, 0.0, 0.0, float(x_ul), float(y_ul), 0.0), True),
                 (_TAG_GEOKEYS, 3, len(keys), tuple(keys), True)]
    if nodata is not None:
        extratags.append((_TAG_GDAL_NODATA, 2, 0, str(nodata), True))
    with atomic_path(path) as tmp:
        tifffile.imwrite(tmp, np.asarray(arr), tile=tile, compression=compression,
                         extratags=extratags, photometric="minisblack", metadata=None)


def _atomic_write(path, data: bytes):
    atomic_write_bytes(path, data)


# --------------------------------------------------------------------------------------------
# class maps
# --------------------------------------------------------------------------------------------
_LIBRARY_CACHE: dict = {}


def cached_library():
    """`core.library.load_library()` (bundled + SSMC_LIBRARY_PATH), cached on the files' paths,
    sizes and modification times (a changed, added or removed entry file reloads it); None when
    core.library is not available. A library that fails to load raises its own SSMCInputError."""
    try:
        from . import library
    except ImportError:
        return None
    key = []
    for _name, paths in library.library_layers():
        for root in paths:
            root = Path(root)
            files = sorted(root.rglob("*.toml")) if root.is_dir() else [root]
            for f in files:
                try:
                    st = f.stat()
                    key.append((str(f), st.st_size, st.st_mtime_ns))
                except OSError:
                    key.append((str(f), None, None))
    key = tuple(key)
    lib = _LIBRARY_CACHE.get(key)
    if lib is None:
        lib = library.load_library()
        _LIBRARY_CACHE.clear()
        _LIBRARY_CACHE[key] = lib
    return lib


def _library_codes():
    """Known SSMC codes of the library, or None when it is unavailable or holds no entry yet."""
    lib = cached_library()
    if lib is None:
        return None
    codes = set(int(c) for c in lib.codes())
    return codes or None


def code_counts(codes: np.ndarray, mask: np.ndarray | None = None) -> dict:
    """{code: count} of the integer array `codes` where `mask` (or everywhere): bincount, O(n)."""
    c = codes if mask is None else codes[mask]
    if c.size == 0:
        return {}
    lo, hi = int(c.min()), int(c.max())
    if lo >= 0 and hi < (1 << 22):
        n = np.bincount(c.ravel(), minlength=hi + 1)
        nz = np.nonzero(n)[0]
        return {int(v): int(n[v]) for v in nz}
    vals, cnt = np.unique(c, return_counts=True)
    return {int(v): int(k) for v, k in zip(vals, cnt)}


def check_codes(codes: np.ndarray, valid: np.ndarray | None, known_codes, *, file=None):
    """Raise SSMCInputError listing each unknown code with its pixel count."""
    counts = code_counts(codes, None if valid is None or valid.all() else valid)
    unknown = [(v, c) for v, c in counts.items() if v not in known_codes]
    if unknown:
        listing = ", ".join(f"{v} ({c} px)" for v, c in unknown)
        raise SSMCInputError(f"{len(unknown)} unknown SSMC code(s): {listing}; known codes: "
                             f"{sorted(known_codes)}", file=file, field="codes")


def read_classmap(path, dem: DEM, *, known_codes="library", nodata_value=None) -> ClassMap:
    """Read a raster of SSMC codes onto `dem`'s grid (see the module docstring).

    known_codes: a set of valid codes, "library" (the bundled library when it is available; no check
    when it is not) or None (no check). Class-map nodata pixels where the DEM has elevation are an
    error (a face must have a material); where the DEM has no data they are ignored.
    """
    path = Path(path)
    if not path.is_file():
        raise SSMCInputError("no such file", file=path, field="classmap")
    if path.stat().st_size == 0:
        raise SSMCInputError("file is empty", file=path, field="classmap")
    suffix = path.suffix.lower()
    georef = None
    nd = nodata_value
    if suffix in (".tif", ".tiff"):
        arr, g = _read_geotiff(path)
        georef = g
        if nd is None:
            nd = g["nodata"]
    elif suffix == ".asc":
        arr, g = _read_asc(path)
        georef = g
        if nd is None:
            nd = g["nodata"]
    elif suffix == ".npz":
        try:
            with np.load(path, allow_pickle=False) as d:
                if "codes" not in d.files:
                    raise SSMCInputError("missing array 'codes'", file=path, field="codes")
                arr = d["codes"]
                if nd is None and "nodata" in d.files:
                    nd = float(d["nodata"])
        except SSMCInputError:
            raise
        except Exception as exc:
            raise SSMCInputError(f"not a readable .npz ({type(exc).__name__}: {exc})", file=path,
                                 field="classmap") from None
    elif suffix == ".png":
        arr, _ = read_png(path)
    else:
        raise SSMCInputError(f"unknown class-map format '{suffix}'", file=path, field="classmap")
    arr = np.asarray(arr)
    if arr.ndim != 2 or arr.size == 0:
        raise SSMCInputError(f"expected a 2-D grid of codes, got shape {arr.shape}", file=path,
                             field="codes")
    if arr.dtype.kind == "f":
        fin = np.isfinite(arr)
        if nd is not None:
            fin &= arr != nd
        if (arr[fin] != np.round(arr[fin])).any():
            raise SSMCInputError("codes must be integers (found fractional values)", file=path,
                                 field="codes")
    elif arr.dtype.kind not in "iu":
        raise SSMCInputError(f"unsupported sample type {arr.dtype}", file=path, field="codes")
    valid = np.ones(arr.shape, bool) if arr.dtype.kind != "f" else np.isfinite(arr)
    if nd is not None:
        valid &= arr != nd
    all_valid = bool(valid.all())
    src = arr if all_valid else np.where(valid, arr, 0)
    lo, hi = (src.min(), src.max())
    if lo < 0 or hi > np.iinfo(np.int32).max:
        raise SSMCInputError("codes must be non-negative 32-bit integers", file=path, field="codes")
    codes = src.astype(np.int32)
    del src
    resampled = False
    info = {"source_file": str(path), "sha256": _sha256(path)}
    if arr.shape != dem.shape:
        if georef is None or not dem.georef or "first_centre_src" not in dem.georef:
            raise SSMCInputError(f"class map has shape {arr.shape} but the DEM has {dem.shape} "
                                 "and the class map carries no georeference to resample it",
                                 file=path, field="shape")
        codes, valid = _resample_nearest(codes, valid, georef, dem, path)
        resampled = True
        info["resampled"] = "nearest neighbour onto the DEM cell centres"
    elif georef is not None and "first_centre_src" in dem.georef:
        x0, y0 = dem.georef["first_centre_src"]
        sx, sy = dem.georef["pixel_size_src"]
        if (abs(georef["x0"] - x0) > 0.01 * sx or abs(georef["y0"] - y0) > 0.01 * sy
                or abs(georef["sx"] - sx) > 1e-6 * sx or abs(georef["sy"] - sy) > 1e-6 * sy):
            codes, valid = _resample_nearest(codes, valid, georef, dem, path)
            resampled = True
            info["resampled"] = "nearest neighbour onto the DEM cell centres (grids differ)"
    demvalid = dem.valid
    missing = demvalid & ~valid
    if missing.any():
        raise SSMCInputError(f"{int(missing.sum())} class-map pixels are nodata (or outside the "
                             "class map) where the DEM has elevation", file=path, field="codes")
    if isinstance(known_codes, str) and known_codes == "library":
        known_codes = _library_codes()
        info["code_check"] = "library" if known_codes is not None else "none (library unavailable)"
    if known_codes is not None:
        check_codes(codes, demvalid, set(int(c) for c in known_codes), file=path)
        info["checked_codes"] = sorted(int(c) for c in known_codes)
    return ClassMap(codes=codes, valid=valid, source=str(path), resampled=resampled, info=info)


def _resample_nearest(codes, valid, g, dem, path):
    """Nearest-neighbour lookup of class-map pixels at the DEM's cell centres (same CRS)."""
    if bool(g["geographic"]) != dem.geographic:
        raise SSMCInputError("class map and DEM are in different coordinate systems "
                             f"({g['crs']} vs {dem.crs})", file=path, field="crs")
    ny, nx = dem.shape
    x0, y0 = dem.georef["first_centre_src"]
    sx, sy = dem.georef["pixel_size_src"]
    xs = x0 + sx * np.arange(nx)
    ys = y0 - sy * np.arange(ny)
    cols = np.floor((xs - g["x0"]) / g["sx"] + 0.5).astype(np.int64)
    rows = np.floor((g["y0"] - ys) / g["sy"] + 0.5).astype(np.int64)
    cny, cnx = codes.shape
    cin = (cols >= 0) & (cols < cnx)
    rin = (rows >= 0) & (rows < cny)
    out = codes[np.clip(rows, 0, cny - 1)][:, np.clip(cols, 0, cnx - 1)]
    ov = valid[np.clip(rows, 0, cny - 1)][:, np.clip(cols, 0, cnx - 1)] & rin[:, None] & cin[None, :]
    return out, ov


# --------------------------------------------------------------------------------------------
# decimation and per-face codes
# --------------------------------------------------------------------------------------------
def decimate(dem: DEM, target_gsd_m, classmap: ClassMap | None = None):
    """Coarsen to a ground sample distance as close to target_gsd_m as possible, never coarser.

    Integer factors per axis: kx = floor(target / dx), ky = floor(target / dy) (1 = unchanged;
    each at most half the grid so at least 2 x 2 samples remain). Elevation: mean of the valid
    samples of each ky x kx block (NaN if none); trailing rows/columns that do not fill a block are
    dropped. Local coordinates: block means of the cell centres. Codes: the most frequent valid code
    of each block (ties -> the smallest code). Returns (dem, classmap, (ky, kx)); a factor of
    (1, 1) returns the inputs themselves.
    """
    if target_gsd_m is None:
        return dem, classmap, (1, 1)
    t = _positive(target_gsd_m, file=dem.source, field="target_gsd_m")
    ny, nx = dem.shape
    kx = max(1, min(int(math.floor(t / dem.pixel_size_m[0] + 1e-9)), nx // 2))
    ky = max(1, min(int(math.floor(t / dem.pixel_size_m[1] + 1e-9)), ny // 2))
    if kx == 1 and ky == 1:
        return dem, classmap, (1, 1)
    my, mx = ny // ky, nx // kx

    def blocks(a):
        return a[:my * ky, :mx * kx].reshape(my, ky, mx, kx)

    z = dem.elevation_m
    fin = np.isfinite(z)
    s = blocks(np.where(fin, z, 0.0)).sum(axis=(1, 3))
    c = blocks(fin).sum(axis=(1, 3))
    zz = np.where(c > 0, s / np.maximum(c, 1), np.nan)
    X, Y = dem.x_m, dem.y_m
    if X.shape[0] == 1 and Y.shape[1] == 1:
        xm = X[:, :mx * kx].reshape(1, mx, kx).mean(axis=2)
        ym = Y[:my * ky, :].reshape(my, ky, 1).mean(axis=1)
    else:
        Xf, Yf = dem.xy()
        xm = blocks(Xf).mean(axis=(1, 3))
        ym = blocks(Yf).mean(axis=(1, 3))
    georef = dict(dem.georef)
    georef["decimation_factor"] = [ky, kx]
    georef["decimated_shape"] = [my, mx]
    ps = (dem.pixel_size_m[0] * kx, dem.pixel_size_m[1] * ky)
    georef["pixel_size_m"] = list(ps)
    out = DEM(elevation_m=zz, x_m=xm, y_m=ym, crs=dem.crs, origin=dem.origin, pixel_size_m=ps,
              georef=georef, filled=None, source=dem.source)
    cm = None
    if classmap is not None:
        codes = classmap.codes
        valid = classmap.valid & fin
        present = np.unique(codes[valid])
        best = np.zeros((my, mx), np.int32)
        best_n = np.full((my, mx), -1, np.int64)
        for code in present:           # ascending: ties keep the smaller code
            n = blocks(valid & (codes == code)).sum(axis=(1, 3))
            better = n > best_n
            best[better] = code
            best_n[better] = n[better]
        cm = ClassMap(codes=best, valid=best_n > 0, source=classmap.source, resampled=True,
                      info=dict(classmap.info, decimation=f"block mode {ky}x{kx}"))
    return out, cm, (ky, kx)


def crop_to_valid(dem: DEM, classmap: ClassMap | None = None):
    """Crop to the bounding box of the valid samples (nodata borders cost nothing to mesh).

    Returns (dem, classmap, (r0, r1, c0, c1)) with the kept rows r0:r1 and columns c0:c1; the
    inputs themselves when nothing can be cropped. Local coordinates stay those of the full tile
    (same origin), so the georeference is unchanged; `georef["cropped_to_valid"]` records it.
    """
    valid = np.isfinite(dem.elevation_m)
    rows = np.flatnonzero(valid.any(axis=1))
    cols = np.flatnonzero(valid.any(axis=0))
    ny, nx = valid.shape
    if rows.size == 0:
        return dem, classmap, (0, ny, 0, nx)
    r0, r1, c0, c1 = int(rows[0]), int(rows[-1]) + 1, int(cols[0]), int(cols[-1]) + 1
    if (r0, r1, c0, c1) == (0, ny, 0, nx) or r1 - r0 < 2 or c1 - c0 < 2:
        return dem, classmap, (0, ny, 0, nx)
    X, Y = dem.x_m, dem.y_m
    xm = X[:, c0:c1] if X.shape[0] == 1 else X[r0:r1, c0:c1]
    ym = Y[r0:r1, :] if Y.shape[1] == 1 else Y[r0:r1, c0:c1]
    georef = dict(dem.georef)
    georef["cropped_to_valid"] = [r0, r1, c0, c1]
    out = DEM(elevation_m=dem.elevation_m[r0:r1, c0:c1], x_m=xm, y_m=ym, crs=dem.crs,
              origin=dem.origin, pixel_size_m=dem.pixel_size_m, georef=georef,
              filled=None if dem.filled is None else dem.filled[r0:r1, c0:c1], source=dem.source)
    cm = None
    if classmap is not None:
        cm = ClassMap(codes=classmap.codes[r0:r1, c0:c1], valid=classmap.valid[r0:r1, c0:c1],
                      source=classmap.source, resampled=classmap.resampled,
                      info=dict(classmap.info, cropped_to_valid=[r0, r1, c0, c1]))
    return out, cm, (r0, r1, c0, c1)


def face_codes(codes: np.ndarray) -> np.ndarray:
    """Per-face codes of a grid mesh whose vertices are the samples: face (r, c) has corners
    (r, c), (r, c+1), (r+1, c), (r+1, c+1); its code is the most frequent of the four corner
    samples' codes, ties going to the first in the order NW, NE, SW, SE. Returns (ny-1, nx-1).
    Faces whose four corners agree (most of them) take the fast path.
    """
    nw, ne, sw, se = codes[:-1, :-1], codes[:-1, 1:], codes[1:, :-1], codes[1:, 1:]
    best = nw.copy()
    mixed = (nw != ne)
    mixed |= (nw != sw)
    mixed |= (nw != se)
    if not mixed.any():
        return best
    corners = (nw[mixed], ne[mixed], sw[mixed], se[mixed])
    b = corners[0].copy()
    b_n = np.zeros(b.shape, np.int8)
    for cand in corners:
        n = sum((cand == o).astype(np.int8) for o in corners)
        better = n > b_n
        b[better] = cand[better]
        b_n = np.maximum(b_n, n)
    best[mixed] = b
    return best
