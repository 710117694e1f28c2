"""Digital elevation models and SSMC class maps (bpy-free): assembly, nodata, resampling, decimation.

This module assembles what the readers give into a `DEM` or a `ClassMap`; the codecs live in
`core.terrain.rasters` (GeoTIFF, .asc, .npz, PNG readers and writers), the transverse Mercator projection
in `core.terrain.georef`, the cached library in `core.materials.library.cached_library`. Callers import those
names from the modules that define them (no re-exports here).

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
  `core.terrain.rasters` (no pillow needed); elevation = `z_offset_m + z_scale * DN` with the user-given
  `z_scale` (metres per DN) and `pixel_size_m`.

Conventions of the returned `DEM` (architecture.md "core.terrain.dem"):
- `elevation_m` (ny, nx) float64 metres, NaN where there is no data (never 0).
- Rows run north -> south, columns west -> east (row 0 is the northern edge), for every format.
- `x_m`, `y_m`: cell-centre coordinates in LOCAL metres, +x east, +y north, relative to `origin`.
  Regular projected grids give shapes (1, nx) and (ny, 1) (broadcast them, or use `DEM.xy()`);
  geographic grids give full (ny, nx) arrays because the projection bends the grid.
- `origin`: the point of the source CRS (its units: metres, or degrees lon/lat) that is local (0, 0):
  the centre of the tile.
- Geographic (degree) grids are projected to local metres with PROJ's transverse Mercator on
  the grid's own datum and ellipsoid (`core.terrain.georef.local_tm_crs`), central meridian and latitude
  of origin at the tile centre, scale 1 on the central meridian (equal to the hand-written Krueger
  series, Karney 2011, J. Geodesy 85: 475, to < 1 mm on WGS84: tests/core/test_crs_proj.py).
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
formats (GeoTIFF, .asc, .npz with a `codes` array, 8/16-bit PNG). Same CRS and shape -> used as
is (for georeferenced files the grids must agree to 1/100 pixel); georeferenced class maps on
another grid of the same CRS are resampled by NEAREST NEIGHBOUR onto the DEM's cell centres, and
those in another CRS (PROJ's CRS.equals) by nearest neighbour through PROJ (`_resample_proj`);
one side without a CRS: taken to be in the other's, with a warning in `ClassMap.info`; a shape
mismatch without georeference is an error naming both shapes; DEM cells left without a class, an
error with the covered fraction and both grids. Unknown codes: an error listing each unknown code
and its pixel count. Continuous rasters (image bands): `resample_to_dem` (bilinear).
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ...errors import SSMCInputError
from .georef import (MESH_COORD_LIMIT_M, check_georeference, crs_label, crs_transformer, local_grid,
                     looks_like_degrees, parse_crs, transform_xy)
from ..materials.library import cached_library
from ..materials.library_schema import CODE_MAX
from .rasters import (MAX_SAMPLES, _check_grid, _finite, _positive, check_max_samples, load_npz,
                      read_asc, read_geotiff, read_npz, read_png)
from ..files.textread import check_regular_file, sha256_file

__all__ = [
    "DEM", "ClassMap", "read_dem", "read_classmap", "decimate", "crop_to_valid", "face_codes", "check_codes",
    "check_code_range", "code_counts", "classmap_notes", "resample_to_dem", "DEM_SUFFIXES", "NODATA_MODES",
]

DEM_SUFFIXES = (".tif", ".tiff", ".asc", ".npz", ".png")
NODATA_MODES = ("hole", "fill", "error")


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
            georef_extra, pixel_is_point=False, stats=None, fields=None):
    """Common tail: elevation floats, nodata, local coordinates, georef dict.

    (x0, y0) is the source-CRS coordinate of the CENTRE of sample (row 0, col 0); sx, sy > 0 are the
    sample spacings in source units; rows run north -> south. fields: the tag / header key each of
    sx, sy, x0, y0 came from (named in errors; `core.terrain.georef.check_georeference`).
    """
    _check_grid(z_raw, file=file)
    ny, nx = z_raw.shape
    unit = georef_extra.get("linear_unit_m", 1.0)
    check_georeference(file=file, x0=x0, y0=y0, sx=sx, sy=sy, ny=ny, nx=nx, geographic=geographic,
                       unit=unit, fields=fields)
    t_conv = time.perf_counter()
    z = _to_float_elevation(z_raw, nodata_value, file=file)
    if z_scale != 1.0 or z_offset != 0.0:
        n_finite = np.count_nonzero(np.isfinite(z))
        with np.errstate(over="ignore", invalid="ignore"):
            z = z * z_scale + z_offset
        if np.count_nonzero(np.isfinite(z)) != n_finite:
            raise SSMCInputError(f"elevation = z_offset_m + z_scale x sample overflows float64 "
                                 f"(z_scale {z_scale!r}, z_offset_m {z_offset!r})", file=file,
                                 field=_z_field(z_scale, z_offset))
    z, filled = _apply_nodata(z, nodata, file=file)
    fin = np.isfinite(z)
    n_valid = int(np.count_nonzero(fin))
    if n_valid == z.size:
        z_range = [float(z.min()), float(z.max())]
    else:
        z_range = [float(np.min(z, where=fin, initial=np.inf)),
                   float(np.max(z, where=fin, initial=-np.inf))]
    del fin
    if max(abs(z_range[0]), abs(z_range[1])) > MESH_COORD_LIMIT_M:
        raise SSMCInputError(f"elevations reach {max(z_range, key=abs):.3g} m (z_scale {z_scale!r}, "
                             f"z_offset_m {z_offset!r}): the mesh's float32 coordinates would "
                             f"overflow (limit {MESH_COORD_LIMIT_M:.2g} m)", file=file,
                             field=_z_field(z_scale, z_offset))
    t_proj = time.perf_counter()
    georef = {"source_file": str(file), "crs": crs, "geographic": geographic,
              "shape": [ny, nx], "rows": "north_to_south",
              "pixel_size_src": [sx, sy], "first_centre_src": [x0, y0],
              "nodata_value": nodata_value, "nodata_mode": nodata,
              "nodata_count": None,
              "z_scale": z_scale, "z_offset_m": z_offset}
    georef.update(georef_extra)
    x_m, y_m, pixel_size_m, (cx, cy), info = local_grid(
        crs=crs, geographic=geographic, x0=x0, y0=y0, sx=sx, sy=sy, ny=ny, nx=nx, unit=unit,
        crs_wkt=georef_extra.get("crs_wkt"))
    georef.update(info)
    georef["pixel_size_m"] = list(pixel_size_m)
    georef["origin_src"] = [cx, cy]
    georef["pixel_is_point"] = bool(pixel_is_point)
    georef["nodata_count"] = int(z.size - n_valid) if filled is None else int(filled.sum())
    georef["elevation_range_m"] = z_range
    if stats is not None:
        stats["nodata"] = t_proj - t_conv
        stats["project"] = time.perf_counter() - t_proj
    return DEM(elevation_m=z, x_m=x_m, y_m=y_m, crs=crs, origin=(cx, cy),
               pixel_size_m=pixel_size_m, georef=georef, filled=filled, source=str(file))


def _z_field(z_scale, z_offset):
    """Which vertical option an elevation overflow is blamed on."""
    if abs(z_offset) > MESH_COORD_LIMIT_M:
        return "z_offset_m"
    return "z_scale" if z_scale != 1.0 else "elevation"


# --------------------------------------------------------------------------------------------
# readers
# --------------------------------------------------------------------------------------------
def read_dem(path, *, nodata="hole", nodata_value=None, z_scale=1.0, z_offset_m=0.0,
             pixel_size_m=None, crs=None, band=0, stats=None, max_samples=MAX_SAMPLES) -> DEM:
    """Read an elevation raster into a `DEM` (metres; see the module docstring).

    nodata: "hole" | "fill" | "error". nodata_value: override the file's nodata marker.
    z_scale, z_offset_m: elevation = z_offset_m + z_scale * sample (required scale for PNG).
    pixel_size_m: sample spacing for PNG heightmaps (required there; not allowed elsewhere).
    crs: override / declare the CRS ("EPSG:4326" makes an .asc grid or a GeoTIFF without
    GeoKeyDirectory geographic). A GeoTIFF without GeoKeyDirectory whose numbers look like lon/lat
    degrees (`core.terrain.georef.looks_like_degrees`) is refused unless `crs` is given; an .asc without
    .prj that looks so is read as metres with a warning that says it.
    band: which sample of a multi-band GeoTIFF.
    max_samples: memory budget in samples (`core.terrain.rasters.MAX_SAMPLES`); a file declaring more is
    refused before it is decoded.
    stats: if a dict, filled with stage times in seconds: "read" (file parsing and decoding,
    hashing), "nodata" (conversion to float metres and nodata handling), "project" (local
    coordinates: the projection for geographic grids).
    """
    t_read = time.perf_counter()
    path = Path(path)
    check_regular_file(path, field="dem", what="DEM file")   # a FIFO / device / folder says so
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
    max_samples = check_max_samples(max_samples, file=path)
    if crs is not None and (not isinstance(crs, str) or not crs.strip()):
        raise SSMCInputError(f"must be a CRS name such as 'EPSG:4326' or 'LOCAL', got {crs!r}",
                             file=path, field="crs")
    user_crs = parse_crs(crs, file=path, field="crs") if crs is not None else None
    if suffix != ".png" and pixel_size_m is not None:
        raise SSMCInputError("pixel_size_m applies to PNG heightmaps only (this file carries its "
                             "own georeference)", file=path, field="pixel_size_m")
    sub = {}
    common = dict(nodata=nodata, z_scale=z_scale, z_offset=z_offset_m, stats=sub)
    georef_extra = {"sha256": sha256_file(path), "format": suffix.lstrip(".")}
    if suffix in (".tif", ".tiff"):
        raw, g = read_geotiff(path, band=band, crs=crs, max_samples=max_samples)
        _refuse_unstated_degrees(raw, g, path)
        georef_extra.update(g.pop("extra"))
        nd = g.pop("nodata") if nodata_value is None else nodata_value
        if crs is not None:
            g["crs"] = crs
            _user_crs_wkt(georef_extra, user_crs)
        dem = _finish(raw, file=path, nodata_value=nd, georef_extra=georef_extra, **g, **common)
    elif suffix == ".asc":
        raw, g = read_asc(path, crs=crs, max_samples=max_samples)
        if g["extra"].get("crs_unstated") and looks_like_degrees(g["x0"], g["y0"], g["sx"], g["sy"],
                                                                  *raw.shape):
            g["extra"]["warning"] += ("; its numbers look like lon/lat degrees: if they are, "
                                      "state the CRS (--crs EPSG:4326, crs='EPSG:4326')")
        georef_extra.update(g.pop("extra"))
        nd = g.pop("nodata") if nodata_value is None else nodata_value
        dem = _finish(raw, file=path, nodata_value=nd, georef_extra=georef_extra, **g, **common)
    elif suffix == ".npz":
        raw, g = read_npz(path, max_samples=max_samples)
        georef_extra["crs_wkt"] = parse_crs("EPSG:4326").to_wkt()     # the layout's assumption
        if crs is not None:
            g["crs"] = crs
            _user_crs_wkt(georef_extra, user_crs)
        dem = _finish(raw, file=path, nodata_value=nodata_value, georef_extra=georef_extra, **g,
                      **common)
    else:  # .png
        if pixel_size_m is None:
            raise SSMCInputError("a PNG heightmap needs pixel_size_m (metres per sample)",
                                 file=path, field="pixel_size_m")
        ps = _positive(pixel_size_m, file=path, field="pixel_size_m")
        raw, bitdepth = read_png(path, max_samples=max_samples)
        georef_extra["png_bit_depth"] = bitdepth
        _user_crs_wkt(georef_extra, user_crs)
        if z_scale == 1.0:
            georef_extra["warning"] = "z_scale = 1 m per DN (the PNG carries no vertical scale)"
        dem = _finish(raw, file=path, nodata_value=nodata_value, georef_extra=georef_extra,
                      crs=crs or "LOCAL", geographic=False, x0=0.0, y0=0.0, sx=ps, sy=ps,
                      fields=dict.fromkeys(("sx", "sy", "x0", "y0"), "pixel_size_m"), **common)
    if stats is not None:
        total = time.perf_counter() - t_read
        stats["read"] = total - sub.get("nodata", 0.0) - sub.get("project", 0.0)
        stats.update(sub)
    return dem


def _user_crs_wkt(georef_extra, user_crs):
    """The CRS the user stated (`crs=`, `--crs`) replaces the file's in georef["crs_wkt"]
    ("LOCAL": no CRS)."""
    georef_extra.pop("crs_wkt", None)
    georef_extra.pop("crs_unparsed", None)
    if user_crs is not None:
        georef_extra["crs_wkt"] = user_crs.to_wkt()


def _refuse_unstated_degrees(raw, g, path):
    """A GeoTIFF that states no CRS (no GeoKeyDirectory) and whose numbers look like lon/lat
    degrees: refuse (read as metres it would be a mesh a few metres wide) unless the user states
    the CRS. (An .asc without .prj only gets a warning saying so: metric local grids without a
    .prj, e.g. 1 cm cells from (0, 0), are common and valid.)"""
    where = g["extra"].get("crs_unstated")
    if where is None or raw.ndim != 2:
        return
    ny, nx = raw.shape
    if looks_like_degrees(g["x0"], g["y0"], g["sx"], g["sy"], ny, nx):
        raise SSMCInputError(
            f"states no CRS (no {where}) and its georeference looks like lon/lat degrees (spacing "
            f"{g['sx']:.6g} x {g['sy']:.6g}, first sample at {g['x0']:.6g}, {g['y0']:.6g}); read as "
            f"metres it would be a mesh {g['sx'] * nx:.3g} m wide. State the CRS: --crs EPSG:4326 "
            "(crs='EPSG:4326') for degrees, --crs LOCAL for metres", file=path, field=where)


# --------------------------------------------------------------------------------------------
# class maps
# --------------------------------------------------------------------------------------------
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


def check_code_range(codes: np.ndarray, valid: np.ndarray | None, *, file=None):
    """Refuse codes above CODE_MAX (32767) or below 0 where `valid` (or everywhere), listing each
    with its pixel count: the code layer is Material.pass_index, which Blender clamps to 0..32767,
    so such a code would silently become another one (library codes are 1..CODE_MAX)."""
    c = codes if valid is None or valid.all() else codes[valid]
    if c.size == 0 or (int(c.min()) >= 0 and int(c.max()) <= CODE_MAX):
        return
    bad = code_counts(c[(c < 0) | (c > CODE_MAX)])
    listing = ", ".join(f"{v} ({n} px)" for v, n in sorted(bad.items())[:20])
    more = f" and {len(bad) - 20} more" if len(bad) > 20 else ""
    raise SSMCInputError(f"{len(bad)} code(s) outside 0..{CODE_MAX}: {listing}{more}. The code "
                         f"layer is the material's pass_index, which Blender holds as 0..{CODE_MAX} "
                         f"(SSMC codes are 1..{CODE_MAX}); renumber the class map", file=file,
                         field="codes")


def check_codes(codes: np.ndarray, valid: np.ndarray | None, known_codes, *, file=None):
    """Raise SSMCInputError listing each unknown code with its pixel count."""
    counts = code_counts(codes, None if valid is None or valid.all() else valid)
    unknown = [(v, c) for v, c in counts.items() if v not in known_codes]
    if unknown:
        listing = ", ".join(f"{v} ({c} px)" for v, c in unknown)
        raise SSMCInputError(f"{len(unknown)} unknown SSMC code(s): {listing}; known codes: "
                             f"{sorted(known_codes)}", file=file, field="codes")


def read_classmap(path, dem: DEM, *, known_codes="library", nodata_value=None,
                  max_samples=MAX_SAMPLES) -> ClassMap:
    """Read a raster of SSMC codes onto `dem`'s grid (see the module docstring).

    known_codes: a set of valid codes, "library" (the bundled library when it is available; no check
    when it is not) or None (no check). Class-map nodata pixels where the DEM has elevation are an
    error (a face must have a material); where the DEM has no data they are ignored.
    Codes above `library_schema.CODE_MAX` (32767) are refused whatever `known_codes` says: the
    code layer is Material.pass_index, which Blender holds as 0..32767 (`check_code_range`).
    max_samples: memory budget in samples, checked against the declared size before decoding.
    """
    path = Path(path)
    check_regular_file(path, field="classmap", what="class map file")   # a FIFO / device / folder says so
    if path.stat().st_size == 0:
        raise SSMCInputError("file is empty", file=path, field="classmap")
    suffix = path.suffix.lower()
    max_samples = check_max_samples(max_samples, file=path)
    georef = None
    nd = nodata_value
    if suffix in (".tif", ".tiff"):
        arr, g = read_geotiff(path, max_samples=max_samples, field="classmap")
        georef = g
        if nd is None:
            nd = g["nodata"]
    elif suffix == ".asc":
        arr, g = read_asc(path, max_samples=max_samples)
        georef = g
        if nd is None:
            nd = g["nodata"]
    elif suffix == ".npz":
        d = load_npz(path, ("codes", "nodata"), max_samples=max_samples, what="classmap")
        if "codes" not in d:
            raise SSMCInputError("missing array 'codes'", file=path, field="codes")
        arr = d["codes"]
        if nd is None and "nodata" in d:
            try:
                nd = float(d["nodata"])
            except (TypeError, ValueError):
                raise SSMCInputError(f"must be a number, got {d['nodata']!r}", file=path,
                                     field="nodata") from None
    elif suffix == ".png":
        arr, _ = read_png(path, max_samples=max_samples)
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
    info = {"source_file": str(path), "sha256": sha256_file(path)}
    inside = None
    how = _alignment(georef, dem, path, info)
    if how == "proj":
        codes, valid, inside = _resample_proj(codes, valid, georef, dem, path)
        resampled = True
        info["resampled"] = (f"nearest neighbour through PROJ: the DEM's cell centres "
                             f"({info['dem_crs']}) transformed into the class map's CRS "
                             f"({info['classmap_crs']}), each takes the class-map pixel it "
                             "falls in")
    elif arr.shape != dem.shape:
        if georef is None or not dem.georef or "first_centre_src" not in dem.georef:
            raise SSMCInputError(f"class map has shape {arr.shape} but the DEM has {dem.shape} "
                                 "and the class map carries no georeference to resample it",
                                 file=path, field="shape")
        codes, valid, inside = _resample_nearest(codes, valid, georef, dem, path)
        resampled = True
        info["resampled"] = "nearest neighbour onto the DEM cell centres"
    elif georef is not None and "first_centre_src" in dem.georef:
        x0, y0 = dem.georef["first_centre_src"]
        sx, sy = dem.georef["pixel_size_src"]
        if (abs(georef["x0"] - x0) > 0.01 * sx or abs(georef["y0"] - y0) > 0.01 * sy
                or abs(georef["sx"] - sx) > 1e-6 * sx or abs(georef["sy"] - sy) > 1e-6 * sy):
            codes, valid, inside = _resample_nearest(codes, valid, georef, dem, path)
            resampled = True
            info["resampled"] = "nearest neighbour onto the DEM cell centres (grids differ)"
    demvalid = dem.valid
    missing = demvalid & ~valid
    n_dem = int(np.count_nonzero(demvalid))
    n_missing = int(np.count_nonzero(missing))
    info["coverage_fraction"] = 1.0 - n_missing / n_dem if n_dem else 1.0
    if n_missing:
        n_out = int(np.count_nonzero(missing & ~inside)) if inside is not None else 0
        raise SSMCInputError(
            f"{n_missing} class-map pixels are nodata (or outside the class map) where the DEM "
            f"has elevation: the class map covers {100 * info['coverage_fraction']:.2f} % of the "
            f"{n_dem} DEM cells with elevation ({n_out} lie outside its extent, "
            f"{n_missing - n_out} on its nodata); {_mismatch(georef, dem, arr.shape, info)}",
            file=path, field="codes")
    check_code_range(codes, demvalid, file=path)
    if isinstance(known_codes, str) and known_codes == "library":
        known_codes = _library_codes()
        info["code_check"] = "library" if known_codes is not None else "none (library unavailable)"
    if known_codes is not None:
        check_codes(codes, demvalid, set(int(c) for c in known_codes), file=path)
        info["checked_codes"] = sorted(int(c) for c in known_codes)
    return ClassMap(codes=codes, valid=valid, source=str(path), resampled=resampled, info=info)


def classmap_notes(cm) -> list:
    """The lines a command prints about how a class map met the DEM: a warning when one of them
    states no CRS, and the resampling (method, both CRSs, covered fraction) when it was resampled.
    cm: a `ClassMap`, or its `info` dict (as the .blend's ssmc_georef["classmap"] keeps it)."""
    info = cm.info if isinstance(cm, ClassMap) else dict(cm or {})
    source = cm.source if isinstance(cm, ClassMap) else info.get("source_file")
    out = []
    if info.get("warning"):
        out.append(f"warning: {source}: {info['warning']}")
    if info.get("resampled"):
        cov = info.get("coverage_fraction")
        out.append(f"class map {source}: {info['resampled']}"
                   + (f"; covers {100 * cov:.2f} % of the DEM cells with elevation"
                      if cov is not None else ""))
    return out


def _alignment(g, dem, path, info, what="class map", key="classmap_crs"):
    """How a georeferenced class map (or another raster: `what`, its CRS under info[key]) meets
    the DEM: "proj" (CRSs differ: through PROJ) or "numbers" (same CRS, or one side states none:
    by the georeference numbers). Fills info with both CRSs and, when one side has no CRS, a
    warning that says what was assumed."""
    if g is None or not dem.georef or "first_centre_src" not in dem.georef:
        return "numbers"
    ext = g.get("extra", {})
    dem_wkt, cm_wkt = dem.georef.get("crs_wkt"), ext.get("crs_wkt")
    info["dem_crs"] = crs_label(dem_wkt) if dem_wkt else f"no CRS ({dem.crs})"
    info[key] = crs_label(cm_wkt) if cm_wkt else f"no CRS ({g['crs']})"
    if dem_wkt and cm_wkt:
        if parse_crs(dem_wkt).equals(parse_crs(cm_wkt), ignore_axis_order=True):
            return "numbers"
        return "proj"
    unparsed = ext.get("crs_unparsed") if not cm_wkt else dem.georef.get("crs_unparsed")
    if unparsed and (dem_wkt or cm_wkt):
        raise SSMCInputError(f"cannot align the {what} ({info[key]}) with the DEM "
                             f"({info['dem_crs']}): {unparsed}", file=path if not cm_wkt else
                             dem.source, field="coordinate reference system")
    if dem_wkt or cm_wkt:
        info["warning"] = (f"the {what} states {info[key]} and the DEM "
                           f"{info['dem_crs']}: the {what}'s coordinates are taken to be in "
                           "the DEM's CRS")
    return "numbers"


def _mismatch(g, dem, shape, info, what="class map", key="classmap_crs"):
    """What the class map (or raster) and the DEM each are (for a coverage error)."""
    if g is None or "first_centre_src" not in dem.georef:
        return f"{what} {shape[0]} x {shape[1]} pixels without georeference"
    x0, y0 = dem.georef["first_centre_src"]
    sx, sy = dem.georef["pixel_size_src"]
    ny, nx = dem.shape
    cny, cnx = shape
    cu = _src_unit(g["geographic"], g.get("extra", {}).get("linear_unit_m", 1.0))
    du = _src_unit(dem.geographic, dem.georef.get("linear_unit_m", 1.0))
    return (f"{what} {info.get(key, g['crs'])}: {cny} x {cnx} pixels of "
            f"{g['sx']:.6g} x {g['sy']:.6g} {cu}, first centre ({g['x0']:.6f}, {g['y0']:.6f}) "
            f"{cu}; DEM {info.get('dem_crs', dem.crs)}: {ny} x {nx} samples of {sx:.6g} x "
            f"{sy:.6g} {du}, first centre ({x0:.6f}, {y0:.6f}) {du}"
            + ("" if info.get("resampled", "").startswith("nearest neighbour through PROJ")
               or not info.get("warning") else f"; {info['warning']}"))


def _src_unit(geographic, unit_m):
    """Name of a grid's source-CRS unit for messages."""
    if geographic:
        return "deg"
    return "m" if unit_m == 1.0 else f"ft ({unit_m:.10g} m)"


def _nearest_lookup(codes, valid, g, xs, ys):
    """Class-map pixel containing each point (xs, ys: class-map CRS coordinates, equal shapes
    or broadcastable): (codes, valid, inside)."""
    cols = np.floor((xs - g["x0"]) / g["sx"] + 0.5)
    rows = np.floor((g["y0"] - ys) / g["sy"] + 0.5)
    cny, cnx = codes.shape
    inside = (cols >= 0) & (cols < cnx) & (rows >= 0) & (rows < cny)   # False for inf / NaN
    ci = np.where(inside, cols, 0).astype(np.int64)
    ri = np.where(inside, rows, 0).astype(np.int64)
    return codes[ri, ci], valid[ri, ci] & inside, inside


def _resample_nearest(codes, valid, g, dem, path):
    """Nearest-neighbour lookup of class-map pixels at the DEM's cell centres (same CRS)."""
    if bool(g["geographic"]) != dem.geographic:
        raise SSMCInputError("class map and DEM are in different coordinate systems "
                             f"({g['crs']} vs {dem.crs})", file=path, field="coordinate reference system")
    ny, nx = dem.shape
    x0, y0 = dem.georef["first_centre_src"]
    sx, sy = dem.georef["pixel_size_src"]
    xs = (x0 + sx * np.arange(nx))[None, :]
    ys = (y0 - sy * np.arange(ny))[:, None]
    xs, ys = np.broadcast_arrays(xs, ys)
    return _nearest_lookup(codes, valid, g, xs, ys)


def _dem_centres_in(g, dem, transformer=None, *, rows_per_chunk=None):
    """Yield (r0, r1, U, V): the DEM's cell centres of rows r0:r1 in the coordinates of the
    raster whose georeference is `g`: the DEM's own source coordinates (transformer None: same
    CRS), or transformed through PROJ (`core.terrain.georef.transform_xy`: inf where PROJ fails). A block
    of rows at a time (about 1 M points) bounds the memory."""
    ny, nx = dem.shape
    x0, y0 = dem.georef["first_centre_src"]
    sx, sy = dem.georef["pixel_size_src"]
    xs = x0 + sx * np.arange(nx)
    step = rows_per_chunk or max(1, (1 << 20) // nx)
    for r0 in range(0, ny, step):
        r1 = min(ny, r0 + step)
        X, Y = np.broadcast_arrays(xs[None, :], (y0 - sy * np.arange(r0, r1))[:, None])
        if transformer is not None:
            X, Y = transform_xy(transformer, X, Y)
        yield r0, r1, X, Y


def _resample_proj(codes, valid, g, dem, path, *, rows_per_chunk=None):
    """Nearest-neighbour lookup through PROJ: each DEM cell centre (DEM CRS) is transformed into
    the class map's CRS (datum shift included: `core.terrain.georef.crs_transformer`) and takes the code
    of the class-map pixel it falls in."""
    tr = crs_transformer(dem.georef["crs_wkt"], g["extra"]["crs_wkt"])
    out_c = np.empty(dem.shape, codes.dtype)
    out_v = np.empty(dem.shape, bool)
    out_i = np.empty(dem.shape, bool)
    for r0, r1, U, V in _dem_centres_in(g, dem, tr, rows_per_chunk=rows_per_chunk):
        out_c[r0:r1], out_v[r0:r1], out_i[r0:r1] = _nearest_lookup(codes, valid, g, U, V)
    return out_c, out_v, out_i


def _bilinear_lookup(values, g, xs, ys):
    """Bilinear interpolation of a continuous raster (NaN = no data) at points (xs, ys) in its
    CRS: the four pixel centres around each point, weighted by distance; NaN when one of them is
    NaN or the point lies outside the raster's footprint (within the outer half pixel the edge
    pixels are extended)."""
    ny, nx = values.shape
    fc = (xs - g["x0"]) / g["sx"]
    fr = (g["y0"] - ys) / g["sy"]
    inside = (fc >= -0.5) & (fc < nx - 0.5) & (fr >= -0.5) & (fr < ny - 0.5)
    fc = np.clip(np.where(inside, fc, 0.0), 0.0, max(nx - 1, 0))
    fr = np.clip(np.where(inside, fr, 0.0), 0.0, max(ny - 1, 0))
    c0 = np.minimum(np.floor(fc).astype(np.int64), max(nx - 2, 0))
    r0 = np.minimum(np.floor(fr).astype(np.int64), max(ny - 2, 0))
    c1, r1 = np.minimum(c0 + 1, nx - 1), np.minimum(r0 + 1, ny - 1)
    tc, tr = fc - c0, fr - r0
    v = ((values[r0, c0] * (1 - tc) + values[r0, c1] * tc) * (1 - tr)
         + (values[r1, c0] * (1 - tc) + values[r1, c1] * tc) * tr)
    return np.where(inside, v, np.nan), inside


def resample_to_dem(values, g, dem, *, file=None, field="file"):
    """A continuous raster (an image band: radiance, ...) onto the DEM's grid.

    values: (ny, nx) samples as read, `g` its georeference (`core.terrain.rasters.read_geotiff`'s dict,
    nodata -> NaN). On the DEM's grid in the DEM's CRS: returned as they are. Otherwise
    **bilinear** at the DEM's cell centres, in the raster's own CRS (through PROJ when the CRSs
    differ; one side without a CRS: taken to be in the DEM's, with a warning, as for class maps).
    Returns (float64 (ny, nx) on the DEM grid, info: method, both CRSs, coverage_fraction,
    warning). A DEM cell with elevation that gets no value is an SSMCInputError naming `file`,
    `field`, the covered fraction and both grids.
    """
    vals = np.asarray(values, np.float64)
    if g.get("nodata") is not None and math.isfinite(g["nodata"]):
        vals = np.where(vals == g["nodata"], np.nan, vals)
    info = {}
    how = _alignment(g, dem, file, info, "raster", "raster_crs")
    tr = None
    if how == "proj":
        tr = crs_transformer(dem.georef["crs_wkt"], g["extra"]["crs_wkt"])
    elif vals.shape == dem.shape:
        x0, y0 = dem.georef["first_centre_src"]
        sx, sy = dem.georef["pixel_size_src"]
        if not (abs(g["x0"] - x0) > 0.01 * sx or abs(g["y0"] - y0) > 0.01 * sy
                or abs(g["sx"] - sx) > 1e-6 * sx or abs(g["sy"] - sy) > 1e-6 * sy):
            out = vals
            info["coverage_fraction"] = _coverage(out, dem, g, vals.shape, info, file, field)
            return out, info
    if bool(g["geographic"]) != dem.geographic and how != "proj":
        raise SSMCInputError("raster and DEM are in different coordinate systems "
                             f"({g['crs']} vs {dem.crs})", file=file, field=field)
    out = np.empty(dem.shape, np.float64)
    for r0, r1, U, V in _dem_centres_in(g, dem, tr):
        out[r0:r1], _ = _bilinear_lookup(vals, g, U, V)
    info["resampled"] = ("bilinear at the DEM's cell centres"
                         + (f" through PROJ ({info['dem_crs']} -> {info['raster_crs']})"
                            if how == "proj" else " (grids differ)"))
    info["coverage_fraction"] = _coverage(out, dem, g, vals.shape, info, file, field)
    return out, info


def _coverage(out, dem, g, shape, info, file, field):
    """Fraction of the DEM cells with elevation that got a finite value; an error if not all."""
    demvalid = dem.valid
    n_dem = int(np.count_nonzero(demvalid))
    miss = int(np.count_nonzero(demvalid & ~np.isfinite(out)))
    cov = 1.0 - miss / n_dem if n_dem else 1.0
    if miss:
        raise SSMCInputError(f"{miss} DEM cells with elevation get no value from this raster: it "
                             f"covers {100 * cov:.2f} % of the {n_dem} DEM cells with elevation "
                             f"(no data, or outside its extent); "
                             f"{_mismatch(g, dem, shape, info, 'raster', 'raster_crs')}",
                             file=file, field=field)
    return cov


# --------------------------------------------------------------------------------------------
# decimation and per-face codes
# --------------------------------------------------------------------------------------------
def decimation_factor(dem: DEM, target_gsd_m) -> tuple[int, int]:
    """(ky, kx): the integer block factors `decimate` uses for `target_gsd_m` (m; None: (1, 1)).
    The mesh's grid spacing is then (kx dx, ky dy) m."""
    if target_gsd_m is None:
        return 1, 1
    t = _positive(target_gsd_m, file=dem.source, field="target_gsd_m")
    ny, nx = dem.shape
    kx = max(1, min(int(math.floor(t / dem.pixel_size_m[0] + 1e-9)), nx // 2))
    ky = max(1, min(int(math.floor(t / dem.pixel_size_m[1] + 1e-9)), ny // 2))
    return ky, kx


def decimate(dem: DEM, target_gsd_m, classmap: ClassMap | None = None):
    """Coarsen to a ground sample distance as close to target_gsd_m as possible, never coarser.

    Integer factors per axis: kx = floor(target / dx), ky = floor(target / dy) (1 = unchanged;
    each at most half the grid so at least 2 x 2 samples remain). Elevation: mean of the valid
    samples of each ky x kx block (NaN if none); trailing rows/columns that do not fill a block are
    dropped. Local coordinates: block means of the cell centres. Codes: the most frequent valid code
    of each block (ties -> the smallest code). Returns (dem, classmap, (ky, kx)); a factor of
    (1, 1) returns the inputs themselves.
    """
    ky, kx = decimation_factor(dem, target_gsd_m)
    if kx == 1 and ky == 1:
        return dem, classmap, (1, 1)
    ny, nx = dem.shape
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


def mesh_grid(dem: DEM, target_gsd_m, classmap: ClassMap | None = None):
    """The grid the terrain mesh is built from (one mesh vertex per valid sample, row-major):
    `decimate` to `target_gsd_m` (m; None: the DEM's own posts), then `crop_to_valid`. Returns
    (dem, classmap, (ky, kx) decimation, (r0, r1, c0, c1) kept rows / columns of the decimated
    grid). The one definition blender.terrain.build_terrain meshes and blender.deferred's sky-view
    factor is computed on."""
    g, cm, fac = decimate(dem, target_gsd_m, classmap)
    g, cm, crop = crop_to_valid(g, cm)      # nodata borders: nothing to mesh there
    return g, cm, fac, crop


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
