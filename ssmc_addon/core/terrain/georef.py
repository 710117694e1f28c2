"""Georeferencing and projection of DEM grids (bpy-free): coordinate reference systems through
PROJ (pyproj), transverse Mercator.

CRSs (`parse_crs`): any EPSG code, WKT (1 or 2, ESRI's too) or PROJ string PROJ understands; the
GeoTIFF / .asc readers turn what a file states into a `pyproj.CRS` and keep its WKT
(`georef["crs_wkt"]`); what PROJ cannot parse is an SSMCInputError naming the GeoKey / field.
`crs_transformer` / `transform_xy` move coordinates between two CRSs (with PROJ's datum shifts:
its best available operation, the one GDAL uses too).

Geographic (degree) grids are projected to local metres with PROJ's transverse Mercator on the
grid's OWN datum and ellipsoid (`local_tm_crs`; NAD27 grids on Clarke 1866, not WGS84), central
meridian and latitude of origin at the tile centre, scale 1 on the central meridian (PROJ's
`tmerc`: the Poder / Engsager extended series). The hand-written Krueger series (`tm_forward`,
Karney 2011, J. Geodesy 85: 475, Eqs. 6-9 and 35) is kept as an independent reference and for
`projection_error()`: tests/core/test_crs_proj.py shows it equal to PROJ to < 1 mm within 2 deg
of the central meridian. The projection's error is the point scale distortion
`k - 1 ~ x^2 / (2 R^2)` at a distance x from the central meridian (`tm_grid` measures it per tile
from PROJ's own scale factors). The local y axis is grid north, which differs from true north by
the meridian convergence `dlon * sin(lat)`.
Used by `core.terrain.dem` (assembly); the readers (`core.terrain.rasters`) give source-CRS coordinates, which
`local_grid` turns into local metres after `check_georeference` has refused numbers that cannot
make a mesh (non-finite, an extent whose vertex coordinates overflow float32, an origin so large
that float64 no longer resolves the sample spacing).
"""
from __future__ import annotations

import math

import numpy as np
import pyproj
from pyproj.crs import ProjectedCRS
from pyproj.crs.coordinate_operation import TransverseMercatorConversion
from pyproj.exceptions import CRSError

from ...errors import SSMCInputError

__all__ = ["tm_forward", "tm_grid", "projection_error", "local_grid", "check_georeference",
           "crs_is_geographic", "looks_like_degrees", "WGS84_A", "WGS84_F",
           "PROJECTION_INTERP_TOL_M", "MESH_COORD_LIMIT_M", "GEOGRAPHIC_CRS",
           "parse_crs", "crs_label", "crs_transformer", "transform_xy", "local_tm_crs",
           "geographic_spacing_m", "geographic_normals",
           "NO_CRS_NAMES"]

WGS84_A = 6378137.0               # m, WGS84 semi-major axis
WGS84_F = 1.0 / 298.257223563     # WGS84 flattening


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


def tm_grid(lon, lat, lon0, lat0, *, tol_m=PROJECTION_INTERP_TOL_M, exact_below=1 << 18,
            forward=None):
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
    forward: (lon, lat) -> (x_m, y_m, k) (`_proj_tm_forward`, what `local_grid` uses: PROJ on the
    grid's datum); default the hand-written WGS84 `tm_forward` about (lon0, lat0).
    """
    if forward is None:
        def forward(lo, la, with_k=True):
            return tm_forward(lo, la, lon0, lat0)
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
        x, y, k = forward(LON, LAT)
        stats_from(LON, LAT, k)
        info["projection_method"] = "exact at every sample"
        info["projection_interpolation_max_error_m"] = 0.0
        return x, y, info
    s = 16
    while True:
        ri = np.unique(np.r_[np.arange(0, ny, s), ny - 1])
        ci = np.unique(np.r_[np.arange(0, nx, s), nx - 1])
        LONc, LATc = np.meshgrid(lon[ci], lat[ri])
        xc, yc, k = forward(LONc, LATc)
        # error check at the centres of the interpolation cells
        rm = (ri[:-1] + ri[1:]) / 2.0
        cm = (ci[:-1] + ci[1:]) / 2.0
        lon_m = np.interp(cm, np.arange(nx), lon)
        lat_m = np.interp(rm, np.arange(ny), lat)
        LONm, LATm = np.meshgrid(lon_m, lat_m)
        xm, ym, _ = forward(LONm, LATm, with_k=False)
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
# coordinate reference systems through PROJ
# --------------------------------------------------------------------------------------------
#: Names that mean "no CRS: local metres" when the user states the CRS (`--crs LOCAL`).
NO_CRS_NAMES = ("LOCAL",)


def parse_crs(spec, *, file=None, field="crs"):
    """A CRS statement -> `pyproj.CRS`, or None for "no CRS" (`NO_CRS_NAMES`, None, "").

    spec: "EPSG:32616", an integer EPSG code, WKT 1 / 2 (ESRI's too), a PROJ string, or one of
    `GEOGRAPHIC_CRS` ("LONLAT" is EPSG:4326). What PROJ cannot parse is an SSMCInputError naming
    `file` and `field` (the GeoKey, .prj or option the text came from).
    """
    if spec is None:
        return None
    if isinstance(spec, pyproj.CRS):
        return spec
    if isinstance(spec, (int, np.integer)) and not isinstance(spec, bool):
        text = f"EPSG:{int(spec)}"
    else:
        text = str(spec).strip()
    if not text or text.split()[0].upper() in NO_CRS_NAMES:
        return None
    if text.upper() == "LONLAT":
        text = "EPSG:4326"
    if text.upper().startswith("ESRI PE STRING ="):     # GDAL's citation of an ESRI WKT
        text = text.split("=", 1)[1].strip()
    try:
        crs = pyproj.CRS.from_user_input(text)
    except CRSError as exc:
        short = text if len(text) <= 80 else text[:77] + "..."
        raise SSMCInputError(f"PROJ cannot parse the coordinate reference system {short!r} "
                             f"({str(exc).splitlines()[0][:200]})", file=file, field=field) from None
    if not (crs.is_geographic or crs.is_projected):
        raise SSMCInputError(f"coordinate reference system {crs.name!r} is neither geographic "
                             f"nor projected ({crs.type_name}): a DEM grid needs one of them",
                             file=file, field=field)
    return crs


def crs_label(crs) -> str:
    """Short name of a CRS for messages and metadata: "EPSG:32616 (WGS 84 / UTM zone 16N)"."""
    if crs is None:
        return "no CRS"
    crs = pyproj.CRS.from_user_input(crs)
    auth = crs.to_authority(min_confidence=90)
    return f"{auth[0]}:{auth[1]} ({crs.name})" if auth else crs.name


def crs_transformer(src, dst):
    """`pyproj.Transformer` from CRS `src` to `dst` (CRS, WKT or code), x = easting / longitude
    first (always_xy). PROJ picks its best available operation (datum shifts included)."""
    return pyproj.Transformer.from_crs(pyproj.CRS.from_user_input(src),
                                       pyproj.CRS.from_user_input(dst), always_xy=True)


def transform_xy(transformer, x, y, *, chunk=1 << 20):
    """Transform coordinate arrays (any equal shapes) in chunks of `chunk` points; points PROJ
    cannot transform come back as +inf. Returns float64 arrays of the input shape."""
    x = np.asarray(x, np.float64)
    y = np.asarray(y, np.float64)
    xf, yf = x.ravel(), y.ravel()
    ox = np.empty(xf.size, np.float64)
    oy = np.empty(xf.size, np.float64)
    for i in range(0, xf.size, chunk):
        a, b = transformer.transform(xf[i:i + chunk], yf[i:i + chunk], errcheck=False)
        ox[i:i + chunk], oy[i:i + chunk] = a, b
    bad = ~(np.isfinite(ox) & np.isfinite(oy))
    ox[bad] = np.inf
    oy[bad] = np.inf
    return ox.reshape(x.shape), oy.reshape(x.shape)


def local_tm_crs(src, lon0, lat0):
    """The local frame of a geographic grid: transverse Mercator on `src`'s own geodetic datum
    (and so its ellipsoid), origin (lon0, lat0) in degrees, k0 = 1, no false easting / northing."""
    src = pyproj.CRS.from_user_input(src)
    conv = TransverseMercatorConversion(latitude_natural_origin=float(lat0),
                                        longitude_natural_origin=float(lon0),
                                        false_easting=0.0, false_northing=0.0,
                                        scale_factor_natural_origin=1.0)
    return ProjectedCRS(conversion=conv, geodetic_crs=src.geodetic_crs,
                        name=f"SSMC local transverse Mercator at {lon0:.8f}, {lat0:.8f} "
                             f"({src.geodetic_crs.name})")


def _proj_ellps(ell) -> str:
    """PROJ string term of an ellipsoid: "+ellps=WGS84" when PROJ has it by name, else +a +rf."""
    a, rf = float(ell.semi_major_metre), float(ell.inverse_flattening)
    for key, d in pyproj.get_ellps_map().items():
        if d.get("a") == a and (d.get("rf") == rf
                                or abs(d.get("b", 0.0) - float(ell.semi_minor_metre)) < 1e-6):
            return f"+ellps={key}"
    return f"+a={a!r} +rf={rf!r}" if rf else f"+a={a!r} +b={float(ell.semi_minor_metre)!r}"


def _proj_tm_forward(src, lon0, lat0):
    """forward(lon, lat) -> (x_m, y_m, k) through PROJ's tmerc on src's datum (`local_tm_crs`);
    k is PROJ's point scale factor (meridional = parallel scale: tmerc is conformal)."""
    local = local_tm_crs(src, lon0, lat0)
    tr = pyproj.Transformer.from_crs(pyproj.CRS.from_user_input(src).geodetic_crs, local,
                                     always_xy=True)
    pj = pyproj.Proj(local)

    def forward(lon, lat, with_k=True):
        x, y = transform_xy(tr, lon, lat)
        k = None
        if with_k:
            k = np.asarray(pj.get_factors(np.asarray(lon, np.float64), np.asarray(lat, np.float64),
                                          errcheck=False).meridional_scale, np.float64)
        return x, y, k
    return forward, local


# --------------------------------------------------------------------------------------------
# georeference checks and local coordinates
# --------------------------------------------------------------------------------------------
#: Largest |vertex coordinate| in metres a terrain mesh may have. Blender stores positions as
#: float32 and forms face normals from products of coordinate differences, so a coordinate must
#: stay below sqrt(float32 max) / 4 (4.6e18 m) for those products to stay finite too.
MESH_COORD_LIMIT_M = math.sqrt(float(np.finfo(np.float32).max)) / 4.0

#: The sample spacing must be resolved by float64 at the magnitude of the source coordinates to
#: this fraction of a sample (otherwise the local coordinates, origin - tile centre + k * spacing,
#: come out wrong): one float64 ulp of the largest coordinate <= 1e-3 of the spacing.
SPACING_RESOLUTION = 1e-3

#: CRS names that mean lon/lat degrees when the user states the CRS (`crs=`, `--crs`).
GEOGRAPHIC_CRS = ("EPSG:4326", "EPSG:4269", "EPSG:4267", "WGS84", "LONLAT")

#: A grid without a CRS statement (GeoTIFF without GeoKeyDirectory, .asc without .prj) "could be
#: lon/lat degrees" when every sample centre lies within lon -180..360, lat -90..90 and both
#: spacings are below 1/30 (2 arc-minutes): read as metres it would be a mesh a few metres wide.
DEGREE_LIKE_MAX_SPACING = 1.0 / 30.0


def crs_is_geographic(crs) -> bool:
    """True for a lon/lat CRS: the names of `GEOGRAPHIC_CRS` or anything PROJ parses as
    geographic (EPSG:4258, a GEOGCRS WKT, ...); False for "LOCAL" and what PROJ cannot parse."""
    if str(crs).strip().upper() in GEOGRAPHIC_CRS:
        return True
    try:
        c = parse_crs(crs)
    except SSMCInputError:
        return False
    return bool(c is not None and c.is_geographic)


def looks_like_degrees(x0, y0, sx, sy, ny, nx) -> bool:
    """Could this grid (first sample centre (x0, y0), spacings sx, sy > 0, rows north -> south)
    be lon/lat degrees? See DEGREE_LIKE_MAX_SPACING."""
    x1, y1 = x0 + sx * (nx - 1), y0 - sy * (ny - 1)
    return (sx < DEGREE_LIKE_MAX_SPACING and sy < DEGREE_LIKE_MAX_SPACING
            and -180.0 <= x0 and x1 <= 360.0 and -90.0 <= y1 and y0 <= 90.0)


def check_georeference(*, file, x0, y0, sx, sy, ny, nx, geographic, unit=1.0, fields=None):
    """Refuse georeferencing that cannot make a mesh, naming the tag / header key it came from.

    fields: {"sx", "sy", "x0", "y0"} -> the name of the tag or key each value came from
    (e.g. "ModelPixelScaleTag", "cellsize"). Refused: a non-finite value; a projected grid whose
    local vertex coordinates (half the extent, metres) exceed MESH_COORD_LIMIT_M (they would
    overflow float32); a geographic grid spanning more than 540 deg of longitude or 180 deg of
    latitude, or lying outside lon -180..360, lat -90..90; coordinates so large that float64
    cannot resolve the spacing to SPACING_RESOLUTION of a sample.
    """
    f = {"sx": "georeference", "sy": "georeference", "x0": "georeference", "y0": "georeference"}
    f.update(fields or {})
    for k, v in (("sx", sx), ("sy", sy), ("x0", x0), ("y0", y0)):
        if not math.isfinite(v):
            raise SSMCInputError(f"non-finite georeference value {v!r} "
                                 f"({'sample spacing' if k[0] == 's' else 'origin'})",
                                 file=file, field=f[k])
    if not geographic:
        for k, s, n in (("sx", sx, nx), ("sy", sy, ny)):
            half = s * unit * (n - 1) / 2.0
            if not half <= MESH_COORD_LIMIT_M:
                raise SSMCInputError(
                    f"sample spacing {s!r} x {n} samples puts vertices {half:.3g} m from the tile "
                    f"centre: the mesh coordinates would overflow float32 (limit "
                    f"{MESH_COORD_LIMIT_M:.2g} m)", file=file, field=f[k])
    else:
        for k, s, n, span in (("sx", sx, nx, 540.0), ("sy", sy, ny, 180.0)):
            if not s * (n - 1) <= span:
                raise SSMCInputError(f"a lon/lat grid of {n} samples {s!r} deg apart spans more "
                                     f"than {span:g} deg", file=file, field=f[k])
        x1, y1 = x0 + sx * (nx - 1), y0 - sy * (ny - 1)
        if not (-180.0 <= x0 and x1 <= 360.0 and -90.0 <= y1 and y0 <= 90.0):
            raise SSMCInputError(f"geographic grid lies outside lon/lat range (first sample "
                                 f"{x0}, {y0}; last {x1}, {y1})", file=file,
                                 field=f["x0"] if not (-180.0 <= x0 and x1 <= 360.0) else f["y0"])
    for k, c0, c1, s in (("x0", x0, x0 + sx * (nx - 1), sx), ("y0", y0, y0 - sy * (ny - 1), sy)):
        big = max(abs(c0), abs(c1))
        if not big * 2.0 ** -52 <= SPACING_RESOLUTION * s:
            raise SSMCInputError(
                f"coordinate {c0!r} is too large for its sample spacing {s!r}: float64 resolves "
                f"only {big * 2.0 ** -52:.3g} there, so local coordinates (and float32 vertices) "
                "would be wrong", file=file, field=f[k])


def local_grid(*, crs, geographic, x0, y0, sx, sy, ny, nx, unit=1.0, crs_wkt=None):
    """Local metric cell-centre coordinates of a regular grid (rows north -> south).

    (x0, y0): source-CRS coordinate of the centre of sample (0, 0); sx, sy > 0 the spacings in
    source units (degrees for geographic grids; `unit` metres per unit for projected ones).
    The numbers must have passed `check_georeference` (callers check before any heavy work).
    crs_wkt: the grid's CRS as PROJ reads it (`parse_crs`); for a geographic grid its datum gives
    the ellipsoid of the local projection (None: EPSG:4326, WGS84).
    Returns (x_m, y_m, pixel_size_m, (cx, cy),
    info): x_m (1, nx) / y_m (ny, 1) for projected grids, (ny, nx) each for geographic ones
    (PROJ's transverse Mercator about the tile centre on the grid's datum, `tm_grid` with
    `_proj_tm_forward`); pixel_size_m nominal at the centre;
    (cx, cy) the tile centre in source units (local (0, 0)); info: local_crs and, for geographic
    grids, the projection and its measured errors.
    """
    cx = x0 + sx * (nx - 1) / 2.0      # tile centre (source units)
    cy = y0 - sy * (ny - 1) / 2.0
    info = {}
    if geographic:
        src = pyproj.CRS.from_user_input(crs_wkt) if crs_wkt else pyproj.CRS.from_epsg(4326)
        if not src.is_geographic:
            src = src.geodetic_crs
        forward, local = _proj_tm_forward(src, cx, cy)
        lon = x0 + sx * np.arange(nx, dtype=np.float64)
        lat = y0 - sy * np.arange(ny, dtype=np.float64)
        x_m, y_m, pinfo = tm_grid(lon, lat, cx, cy, forward=forward)
        ell = src.ellipsoid
        info["projection"] = (f"transverse Mercator through PROJ {pyproj.proj_version_str} "
                              f"(tmerc), datum {src.datum.name}, ellipsoid {ell.name}, k0=1, "
                              "centred on the tile")
        info["local_crs"] = (f"+proj=tmerc +lat_0={cy:.10f} +lon_0={cx:.10f} +k_0=1 +x_0=0 +y_0=0 "
                             f"{_proj_ellps(ell)} +units=m +no_defs")
        info["local_crs_wkt"] = local.to_wkt()
        info.update(pinfo)
        # nominal metres per sample at the tile centre
        xc, yc, _ = forward(np.array([cx - sx / 2, cx + sx / 2, cx, cx]),
                            np.array([cy, cy, cy - sy / 2, cy + sy / 2]), with_k=False)
        pixel_size_m = (float(xc[1] - xc[0]), float(yc[3] - yc[2]))
    else:
        x_m = ((x0 - cx) + sx * np.arange(nx, dtype=np.float64))[None, :] * unit
        y_m = ((y0 - cy) - sy * np.arange(ny, dtype=np.float64))[:, None] * unit
        pixel_size_m = (sx * unit, sy * unit)
        info["local_crs"] = f"{crs} shifted by -origin"
    return x_m, y_m, pixel_size_m, (cx, cy), info


# --------------------------------------------------------------------------------------------
# metric spacing of a lon/lat grid (slopes of a geographic DEM)
# --------------------------------------------------------------------------------------------

def geographic_spacing_m(lat_deg, sx_deg, sy_deg, crs_wkt=None):
    """(dx_m, dy_m): metres of one sample step east (along the parallel, sx_deg of longitude) and
    north (along the meridian, sy_deg of latitude) centred on each latitude of `lat_deg`, on the
    grid datum's ellipsoid (crs_wkt; None: WGS 84), as geodesic distances through PROJ's
    `pyproj.Geod` (Karney 2013). A lon/lat grid's east spacing shrinks with cos(lat): the tile
    centre's nominal spacing (`local_grid`'s pixel_size_m) is off by 1.5 % one half-degree from
    the centre at 60 deg (tests/core/test_imgaudit_geographic.py against N cos(lat) dlon, M dlat)."""
    src = pyproj.CRS.from_user_input(crs_wkt) if crs_wkt else pyproj.CRS.from_epsg(4326)
    ell = src.ellipsoid
    geod = pyproj.Geod(a=float(ell.semi_major_metre), b=float(ell.semi_minor_metre))
    lat = np.asarray(lat_deg, np.float64)
    zero = np.zeros_like(lat)
    _, _, dx = geod.inv(zero - sx_deg / 2.0, lat, zero + sx_deg / 2.0, lat)
    _, _, dy = geod.inv(zero, lat - sy_deg / 2.0, zero, lat + sy_deg / 2.0)
    return np.asarray(dx, np.float64), np.asarray(dy, np.float64)


def geographic_normals(dem):
    """Unit facet normals (ny, nx, 3) (east, north, up: true north, which is a lon/lat grid's
    column direction) of a geographic DEM with each row's own metric spacing
    (`geographic_spacing_m` at the row's latitude): core.terrain.skyview.facet_normals' central
    differences per sample, divided by the row's metres per sample east and north."""
    from .skyview import facet_normals
    g = dem.georef
    sx, sy = (abs(float(v)) for v in g["pixel_size_src"])
    _x0, y0 = (float(v) for v in g["first_centre_src"])
    ky, kx = (int(v) for v in g.get("decimation_factor", (1, 1)))      # core.terrain.dem.decimate's blocks
    r0 = int(g["cropped_to_valid"][0]) if g.get("cropped_to_valid") else 0
    rows = r0 + np.arange(dem.shape[0], dtype=np.float64)
    lat = y0 - sy * (ky * rows + (ky - 1) / 2.0)                          # each (block) row's centre
    dx, dy = geographic_spacing_m(lat, sx * kx, sy * ky, g.get("crs_wkt"))
    n = facet_normals(dem.elevation_m, (1.0, 1.0))        # per-sample derivatives: (-dz/dc, -dz/dr_north, 1)
    gx = n[..., 0] / n[..., 2] / dx[:, None]
    gy = n[..., 1] / n[..., 2] / dy[:, None]
    out = np.stack([gx, gy, np.ones_like(gx)], axis=-1)
    return out / np.linalg.norm(out, axis=-1, keepdims=True)
