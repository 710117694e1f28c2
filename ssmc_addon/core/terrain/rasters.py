"""Raster readers and writers for DEMs and class maps (bpy-free): GeoTIFF, ESRI .asc, .npz, PNG.

Each reader returns the raw samples as stored (rows as in the file unless the format says
otherwise) and the file's own georeference in SOURCE-CRS units; `core.terrain.dem` assembles them into a
`DEM` (metres, nodata, local coordinates) or a `ClassMap`.
- GeoTIFF (`read_geotiff`) through tifffile: ModelPixelScale + ModelTiepoint (or a rotation-free
  ModelTransformation), GeoKeyDirectory (model type, CRS code, linear units, raster type
  PixelIsArea / PixelIsPoint), GDAL_NODATA; int16, uint16, int32, float32, float64; strips or tiles;
  uncompressed or deflate (LZW and others need the optional `imagecodecs` package).
- ESRI ASCII grid (`read_asc`), with an optional `.prj` sidecar (WKT) telling geographic from
  projected.
- numpy `.npz` (`read_npz`) in the layout of matplotlib's `sample_data/jacksboro_fault_dem.npz`
  (see `core.terrain.dem` for its row order).
- 16-bit (or 8-bit) greyscale PNG (`read_png`), decoded by the small stdlib-zlib reader in this
  module (no pillow needed).
Writers (`write_geotiff`, `write_asc`, `write_png`) are atomic (`core.files.atomic`).
"""
from __future__ import annotations

import math
import struct
import zlib
from pathlib import Path

import numpy as np

from ...errors import SSMCInputError
from ..files.atomic import atomic_path, atomic_write_bytes
from .georef import crs_is_geographic, parse_crs
from ..files.textread import check_regular_file, read_bytes_bounded

__all__ = ["read_geotiff", "read_asc", "read_npz", "read_png", "write_png", "write_asc",
           "write_geotiff"]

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
MAX_PRJ_BYTES = 1 << 20      # a .prj sidecar is one WKT string: refuse anything larger unread


# --------------------------------------------------------------------------------------------
# helpers (shared with core.terrain.dem)
# --------------------------------------------------------------------------------------------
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


#: Memory budget of one raster, in samples, checked against the size a file DECLARES before any
#: decoding (docs/terrain.md, "Memory budget"): 2^26 = 67 M samples (8192 x 8192). An import
#: needs about BYTES_PER_SAMPLE bytes per sample at its peak (read + mesh; benchmarks/bench_terrain.py:
#: 2.27 GB for 4096^2 including ~0.3 GB of bpy), so about 8 GB at the budget. `max_samples=` (the
#: command line's --max-samples) raises it.
MAX_SAMPLES = 1 << 26
BYTES_PER_SAMPLE = 120


#: File-size limits of the formats read whole (ESRI ASCII, PNG), from the memory budget: an ASCII
#: sample is at most ~32 characters ("-1234.56789012345678e+00 " and a line end), a PNG sample at
#: most 2 bytes + the filter byte per row, compressed (zlib's worst case expands by 0.03 %), plus
#: 1 MiB for headers and ancillary chunks.
ASC_BYTES_PER_SAMPLE = 32
PNG_BYTES_PER_SAMPLE = 3


def max_file_bytes(max_samples, bytes_per_sample) -> int:
    """The largest file a reader of a format read whole accepts for this sample budget (bytes)."""
    return int(max_samples) * int(bytes_per_sample) + (1 << 20)


def check_max_samples(max_samples, *, file=None):
    """The budget itself: a positive integer."""
    if isinstance(max_samples, bool) or not isinstance(max_samples, (int, np.integer)) \
            or max_samples <= 0:
        raise SSMCInputError(f"must be a positive integer number of samples, got {max_samples!r}",
                             file=file, field="max_samples")
    return int(max_samples)


def check_declared_size(ny, nx, *, file, field, max_samples=MAX_SAMPLES, bands=1):
    """Refuse a raster whose declared ny x nx (x bands) samples exceed the memory budget."""
    n = int(ny) * int(nx) * int(bands)
    if n > max_samples:
        what = f"{ny} x {nx}" + (f" x {bands} bands" if bands > 1 else "")
        raise SSMCInputError(
            f"declares {what} = {n:,} samples, above the memory budget of {max_samples:,} samples "
            f"(an import needs about {n * BYTES_PER_SAMPLE / 1e9:.1f} GB at ~{BYTES_PER_SAMPLE} bytes "
            f"per sample); to read it anyway raise the budget: --max-samples {n} (max_samples=)",
            file=file, field=field)


def _check_grid(arr, *, file, what="elevation"):
    if arr.ndim != 2:
        raise SSMCInputError(f"expected a 2-D grid, got shape {arr.shape}", file=file, field=what)
    if arr.shape[0] < 2 or arr.shape[1] < 2:
        raise SSMCInputError(f"grid of shape {arr.shape} is too small (need at least 2 x 2 samples)",
                             file=file, field=what)


def read_geotiff(path, *, band=0, crs=None, max_samples=MAX_SAMPLES, window=None, field="dem"):
    """GeoTIFF -> (samples of `band` (ny, nx) as stored, georeference dict in source units).

    field: the input's name in an error about the file itself (not a regular file, not a readable
    TIFF, no image): "dem" by default, "classmap" for a class map, a band's own field, ...

    window: (r0, r1, c0, c1) rows r0:r1 and columns c0:c1 only, decoded from the strips / tiles
    that overlap it (`read_window`; the memory budget applies to the window); the georeference
    is the whole file's (x0, y0 = centre of sample (0, 0)); extra["full_shape"] = [ny, nx].

    Reads the first IFD, the full-resolution image (overviews of a cloud-optimised GeoTIFF are
    later IFDs and ignored). The declared size is checked against `max_samples` before decoding.
    crs: the CRS the user states; used for a file without GeoKeyDirectory (a geographic name from
    `core.terrain.georef.GEOGRAPHIC_CRS` makes it lon/lat), otherwise `core.terrain.dem.read_dem` relabels.
    Compression: whatever tifffile decodes, with the bundled imagecodecs (LZW, DEFLATE with
    predictors 2 and 3, ZSTD, ...).
    """
    arr, tags, full_shape, window = _decode_first_page(path, band, max_samples, window, field=field)
    arr = _one_band(arr, tags, band, path)
    crs, geographic, pixel_is_point, extra = _geotiff_crs(tags, crs, path)
    arr, x0, y0, sx, sy, fields = _geotiff_affine(tags, arr, pixel_is_point, window, extra, path)
    nodata = _gdal_nodata(tags, path)
    extra["dtype"] = str(arr.dtype)
    extra["full_shape"] = full_shape
    if window is not None:
        extra["window"] = list(window)
    return arr, dict(crs=crs, geographic=geographic, x0=float(x0), y0=float(y0), sx=float(sx),
                     sy=float(sy), nodata=nodata, pixel_is_point=pixel_is_point, extra=extra,
                     fields=fields)


def _check_segments_inside(page, size: int, path, field) -> None:
    """A truncated file: a strip or tile (StripOffsets / TileOffsets + byte counts) that ends past
    the end of the file is refused (tifffile would pad it with zeros and say so only in a log line,
    so half a DEM or band file read as valid data)."""
    offsets, counts = page.dataoffsets, page.databytecounts
    if not len(offsets):
        return
    end = int(np.max(np.asarray(offsets, dtype=np.int64) + np.asarray(counts, dtype=np.int64)))
    if end > size:
        raise SSMCInputError(f"truncated: its image data ends at byte {end:,} but the file has {size:,} bytes",
                             file=path, field=field)


def _decode_first_page(path, band, max_samples, window, *, field="dem"):
    """The first IFD's samples (all of them, or the window's strips / tiles), its tags {code: value},
    its full shape [ny, nx] and the window checked; the declared size is checked against
    max_samples before decoding."""
    import tifffile
    check_regular_file(path, field=field, what="GeoTIFF")   # tifffile would open a FIFO / device
    try:
        with tifffile.TiffFile(path) as tif:
            if not tif.pages:
                raise SSMCInputError("TIFF has no image", file=path, field=field)
            page = tif.pages[0]
            tags = {t.code: t.value for t in page.tags.values()}
            _check_segments_inside(page, Path(path).stat().st_size, path, field)
            full_shape = [int(page.imagelength), int(page.imagewidth)]
            if window is not None:
                window = _check_window(window, full_shape, path)
            wy, wx = ((page.imagelength, page.imagewidth) if window is None
                      else (window[1] - window[0], window[3] - window[2]))
            check_declared_size(wy, wx, file=path,
                                field="ImageLength x ImageWidth", max_samples=max_samples,
                                bands=1 if window is not None else
                                max(1, int(page.samplesperpixel)) * max(1, int(page.imagedepth)))
            try:
                arr = page.asarray() if window is None else read_window(tif, page, window, band, path)
            except SSMCInputError:
                raise
            except Exception as exc:  # truncated strips, unsupported compression ...
                raise SSMCInputError(f"cannot decode the image data ({type(exc).__name__}: {exc})",
                                     file=path, field="image") from None
    except SSMCInputError:
        raise
    except Exception as exc:
        raise SSMCInputError(f"not a readable TIFF ({type(exc).__name__}: {exc})", file=path,
                             field=field) from None
    return arr, tags, full_shape, window


def _one_band(arr, tags, band, path):
    """`band` of a planar (bands, ny, nx) or contiguous (ny, nx, bands) image; a 2-D array."""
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
    return arr


def _geotiff_crs(tags, crs, path):
    """The CRS from the GeoKeyDirectory (geographic EPSG code, projected code with its linear
    unit), else the one the user states, else LOCAL projected metres with a warning.
    -> (crs, geographic, pixel_is_point, extra with the geokeys)."""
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
        _geokey_crs(extra, code, (_KEY_GEOG_CITATION, _KEY_CITATION), keys, path,
                    "GeographicTypeGeoKey", geographic=True)
    elif model_type == 1:
        code = keys.get(_KEY_PROJECTED_TYPE)
        crs = f"EPSG:{code}" if isinstance(code, int) and code != 32767 else \
            (keys.get(_KEY_PCS_CITATION) or keys.get(_KEY_CITATION) or "projected (user-defined)")
        unit = keys.get(_KEY_PROJ_LINEAR_UNITS, 9001)
        if unit not in _LINEAR_UNITS_M:
            raise SSMCInputError(f"unsupported linear unit code {unit} (metre 9001, foot 9002, "
                                 "US survey foot 9003)", file=path, field="ProjLinearUnitsGeoKey")
        extra["linear_unit_m"] = _LINEAR_UNITS_M[unit]
        _geokey_crs(extra, code, (_KEY_PCS_CITATION, _KEY_CITATION), keys, path,
                    "ProjectedCSTypeGeoKey", geographic=False)
    elif crs is not None:      # no GeoKeyDirectory; the user states the CRS
        geographic = crs_is_geographic(crs)
        extra["crs_stated_by_user"] = crs
        c = parse_crs(crs, file=path, field="crs")
        if c is not None:
            extra["crs_wkt"] = c.to_wkt()
    else:
        crs = "LOCAL (no GeoKeyDirectory: projected metres assumed)"
        extra["warning"] = "no GeoKeyDirectory: coordinates taken as projected metres"
        extra["crs_unstated"] = "GeoKeyDirectoryTag"
    return crs, geographic, pixel_is_point, extra


def _geotiff_affine(tags, arr, pixel_is_point, window, extra, path):
    """The affine georeference (centre of sample (0, 0) x0, y0 and the spacings sx, sy > 0, rows
    north -> south: a south -> north file is flipped) from ModelTransformation or from
    ModelPixelScale + ModelTiepoint. -> (arr, x0, y0, sx, sy, the tag of each number)."""
    if _TAG_TRANSFORM in tags and _TAG_PIXEL_SCALE not in tags:
        return _from_transformation(tags, arr, pixel_is_point, window, extra, path)
    x0, y0, sx, sy, fields = _from_tiepoint(tags, pixel_is_point, path)
    return arr, x0, y0, sx, sy, fields


def _from_transformation(tags, arr, pixel_is_point, window, extra, path):
    """The georeference of a 4 x 4 ModelTransformation (no rotation or shear)."""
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
    if not all(math.isfinite(v) for v in (sx, sy_signed, tx, ty)):
        raise SSMCInputError(f"non-finite georeference: x scale {sx!r}, y scale {sy_signed!r}, "
                             f"translation ({tx!r}, {ty!r})", file=path,
                             field="ModelTransformationTag")
    if sx <= 0:
        raise SSMCInputError(f"negative or zero x pixel size {sx}", file=path,
                             field="ModelTransformationTag")
    if sy_signed > 0:   # rows run south -> north: flip to our north -> south convention
        if window is not None:
            raise SSMCInputError("a windowed read needs rows stored north -> south",
                                 file=path, field="ModelTransformationTag")
        arr = arr[::-1]
        ty = ty + sy_signed * (arr.shape[0])
        extra["flipped_rows"] = True
    sy = abs(sy_signed)
    if sy == 0:
        raise SSMCInputError("zero y pixel size", file=path, field="ModelTransformationTag")
    off = 0.0 if pixel_is_point else 0.5
    x0, y0 = tx + off * sx, ty - off * sy
    fields = dict.fromkeys(("sx", "sy", "x0", "y0"), "ModelTransformationTag")
    return arr, x0, y0, sx, sy, fields


def _from_tiepoint(tags, pixel_is_point, path):
    """The georeference of ModelPixelScale + ModelTiepoint (tiepoint (i, j) -> (x, y))."""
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
    fields = {"sx": "ModelPixelScaleTag", "sy": "ModelPixelScaleTag",
              "x0": "ModelTiepointTag", "y0": "ModelTiepointTag"}
    return x0, y0, sx, sy, fields


def _gdal_nodata(tags, path):
    """GDAL_NODATA as a float, or None."""
    nodata = None
    if _TAG_GDAL_NODATA in tags:
        txt = str(tags[_TAG_GDAL_NODATA]).strip().strip("\x00")
        try:
            nodata = float(txt)
        except ValueError:
            raise SSMCInputError(f"GDAL_NODATA is not a number: {txt!r}", file=path,
                                 field="GDAL_NODATA") from None
    return nodata


def _check_window(window, full_shape, path):
    try:
        r0, r1, c0, c1 = (int(v) for v in window)
    except (TypeError, ValueError):
        raise SSMCInputError(f"window must be (r0, r1, c0, c1), got {window!r}", file=path,
                             field="window") from None
    ny, nx = full_shape
    if not (0 <= r0 < r1 <= ny and 0 <= c0 < c1 <= nx):
        raise SSMCInputError(f"window rows {r0}:{r1}, columns {c0}:{c1} is not inside the "
                             f"{ny} x {nx} grid", file=path, field="window")
    return (r0, r1, c0, c1)


def read_window(tif, page, window, band, path):
    """Samples of `band` in rows r0:r1, columns c0:c1 of a TIFF page, decoding only the strips /
    tiles that overlap the window (tifffile `TiffPage.decode` per segment): the memory held is
    the window plus one segment, never the whole image."""
    r0, r1, c0, c1 = window
    spp = max(1, int(page.samplesperpixel))
    if not 0 <= band < spp:
        raise SSMCInputError(f"band {band} out of range (file has {spp})", file=path, field="band")
    if int(page.imagedepth) > 1:
        raise SSMCInputError("volumetric TIFFs cannot be read by window", file=path, field="image")
    out = np.empty((r1 - r0, c1 - c0), dtype=page.dtype)
    if page.is_tiled:
        th, tw = int(page.tilelength), int(page.tilewidth)
    else:
        th, tw = int(page.rowsperstrip) if page.rowsperstrip else int(page.imagelength), int(page.imagewidth)
    ny, nx = int(page.imagelength), int(page.imagewidth)
    per_plane = ((ny + th - 1) // th) * ((nx + tw - 1) // tw)
    across = (nx + tw - 1) // tw
    planar = int(page.planarconfig) == 2 and spp > 1
    fh = tif.filehandle
    jpt = getattr(page, "jpegtables", None)
    for ty in range(r0 // th, (r1 - 1) // th + 1):
        for tx in range(c0 // tw, (c1 - 1) // tw + 1):
            idx = ty * across + tx + (band * per_plane if planar else 0)
            off, n = int(page.dataoffsets[idx]), int(page.databytecounts[idx])
            if n == 0:
                raise SSMCInputError(f"segment {idx} is empty", file=path, field="image")
            fh.seek(off)
            seg, _ix, _shp = page.decode(fh.read(n), idx, jpegtables=jpt)
            if seg is None:
                raise SSMCInputError(f"segment {idx} cannot be decoded", file=path, field="image")
            seg = seg.reshape(seg.shape[-4:])[0]          # (h, w, samples)
            seg = seg[..., 0] if planar else seg[..., band]
            ys, xs = ty * th, tx * tw
            a0, a1 = max(r0, ys), min(r1, ys + seg.shape[0])
            b0, b1 = max(c0, xs), min(c1, xs + seg.shape[1])
            out[a0 - r0:a1 - r0, b0 - c0:b1 - c0] = seg[a0 - ys:a1 - ys, b0 - xs:b1 - xs]
    return out


def _geokey_crs(extra, code, citation_keys, keys, path, field, *, geographic):
    """The CRS a GeoKeyDirectory states, through PROJ, into extra["crs_wkt"].

    An EPSG code PROJ does not know is an SSMCInputError naming the GeoKey. A user-defined CRS
    (code 32767, or none) is looked up by its citation (GDAL writes the CRS name or an ESRI WKT
    there); when PROJ cannot read that either, the file is still read (as today: projected
    metres / WGS84 degrees) with extra["crs_unparsed"] saying why, and it cannot be aligned with
    a raster in another CRS (`core.terrain.dem.read_classmap` refuses then).
    """
    if isinstance(code, int) and code != 32767:
        c = parse_crs(f"EPSG:{code}", file=path, field=f"{field} = {code}")
        if c.is_geographic != geographic:
            raise SSMCInputError(f"EPSG:{code} ({c.name}) is {'geographic' if c.is_geographic else 'projected'} "
                                 f"but GTModelTypeGeoKey says {'geographic' if geographic else 'projected'}",
                                 file=path, field=field)
        extra["crs_wkt"] = c.to_wkt()
        return
    for k in citation_keys:
        cit = keys.get(k)
        if isinstance(cit, str) and cit.strip():
            try:
                c = parse_crs(cit, file=path, field=str(k))
            except SSMCInputError:
                continue
            if c is not None and c.is_geographic == geographic:
                extra["crs_wkt"] = c.to_wkt()
                extra["crs_from_citation"] = cit
                return
    if code is None:
        extra["crs_unstated_key"] = f"{field} (absent)"     # no CRS stated: like no GeoKeys
        return
    extra["crs_unparsed"] = (f"{field} is user-defined ({code!r}) and PROJ cannot read a CRS from "
                             "its citation GeoKeys")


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


def _asc_lower_left(header, axis: str, step: float, path, fields: dict) -> float:
    """Centre of the lower-left sample along `axis` ("x" or "y"), source-CRS units: the header's
    <axis>llcorner plus half a sample, or <axis>llcenter; records the key in fields["<axis>0"]."""
    corner, center = f"{axis}llcorner", f"{axis}llcenter"
    if corner in header:
        fields[f"{axis}0"] = corner
        return _finite(header[corner], file=path, field=corner) + step / 2
    if center in header:
        fields[f"{axis}0"] = center
        return _finite(header[center], file=path, field=center)
    raise SSMCInputError("missing header key", file=path, field=corner)


def read_asc(path, *, crs=None, max_samples=MAX_SAMPLES):
    """ESRI ASCII grid -> (values (ny, nx) float64, georeference dict in source units).

    The header's nrows x ncols is checked against `max_samples` before the body is parsed.
    crs: the CRS the user states (a geographic name makes the grid lon/lat); else the `.prj`
    sidecar's WKT decides; with neither, projected metres are assumed (with a warning)."""
    path = Path(path)
    raw = read_bytes_bounded(path, max_bytes=max_file_bytes(max_samples, ASC_BYTES_PER_SAMPLE),
                             field="dem", what="ESRI ASCII grid")
    try:
        text = raw.decode("ascii")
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
    check_declared_size(ny, nx, file=path, field="nrows x ncols", max_samples=max_samples)
    fields = {}
    if "cellsize" in header:
        sx = sy = _positive(header["cellsize"], file=path, field="cellsize")
        fields["sx"] = fields["sy"] = "cellsize"
    elif "dx" in header and "dy" in header:
        sx = _positive(header["dx"], file=path, field="dx")
        sy = _positive(header["dy"], file=path, field="dy")
        fields["sx"], fields["sy"] = "dx", "dy"
    else:
        raise SSMCInputError("missing header key", file=path, field="cellsize")
    xll = _asc_lower_left(header, "x", sx, path, fields)
    yll = _asc_lower_left(header, "y", sy, path, fields)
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
        geographic = crs_is_geographic(crs)
        extra["crs_stated_by_user"] = crs
        c = parse_crs(crs, file=path, field="crs")
        if c is not None:
            extra["crs_wkt"] = c.to_wkt()
    elif prj.exists():   # a .prj that is a FIFO / device / too large: refused (read_bytes_bounded)
        wkt = read_bytes_bounded(prj, max_bytes=MAX_PRJ_BYTES, field=".prj", what="WKT sidecar (.prj)"
                                 ).decode("utf-8", errors="replace").strip()
        extra["prj_wkt"] = wkt
        c = parse_crs(wkt, file=prj, field=".prj (WKT)")
        if c is None:
            raise SSMCInputError("states no coordinate reference system", file=prj, field=".prj")
        geographic = bool(c.is_geographic)
        extra["crs_wkt"] = c.to_wkt()
        crs = wkt.split('"')[1] if '"' in wkt else wkt[:60]
    else:
        crs = "LOCAL (no .prj: projected metres assumed)"
        extra["warning"] = "no .prj sidecar: coordinates taken as projected metres"
        extra["crs_unstated"] = ".prj"
    x0 = xll
    y0 = yll + sy * (ny - 1)       # centre of the first (northern) row
    return vals, dict(crs=crs, geographic=geographic, x0=x0, y0=y0, sx=sx, sy=sy, nodata=nodata,
                      extra=extra, fields=fields)


def _npy_shape(npz, name):
    """Declared shape of member `name` of an open NpzFile, from its .npy header (nothing loaded);
    None when the member is not a .npy array."""
    member = name + ".npy" if name + ".npy" in npz.zip.namelist() else name
    with npz.zip.open(member) as fh:
        try:
            version = np.lib.format.read_magic(fh)
        except ValueError:
            return None
        read = np.lib.format.read_array_header_1_0 if version == (1, 0) else \
            np.lib.format.read_array_header_2_0
        shape, _, _ = read(fh)
    return tuple(int(n) for n in shape)


def load_npz(path, names, *, max_samples=MAX_SAMPLES, what="dem"):
    """{name: array} for those of `names` present in the .npz (never unpickles). Each array's
    declared shape is checked against `max_samples` before it is read; other members are never
    read. Callers decide what a missing name means."""
    out = {}
    check_regular_file(path, field=what, what=".npz file")   # numpy would open a FIFO / device
    try:
        with np.load(path, allow_pickle=False) as d:
            for k in names:
                if k not in d.files:
                    continue
                shape = _npy_shape(d, k)
                if shape:
                    check_declared_size(shape[0], int(np.prod(shape[1:], dtype=np.int64)),
                                        file=path, field=k, max_samples=max_samples)
                out[k] = d[k]
    except SSMCInputError:
        raise
    except Exception as exc:
        raise SSMCInputError(f"not a readable .npz ({type(exc).__name__}: {exc})", file=path,
                             field=what) from None
    return out


NPZ_KEYS = ("elevation", "dx", "dy", "xmin", "xmax", "ymin", "ymax")


def read_npz(path, *, max_samples=MAX_SAMPLES):
    """matplotlib-layout .npz (see `core.terrain.dem`) -> (elevation (ny, nx) rows north -> south,
    georeference dict in degrees)."""
    data = load_npz(path, NPZ_KEYS, max_samples=max_samples)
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
                   x0=xmin + dx / 2, y0=y0, sx=dx, sy=dy,
                   fields={"sx": "dx", "sy": "dy", "x0": "xmin", "y0": "ymin/ymax"})


# --------------------------------------------------------------------------------------------
# PNG (stdlib zlib) reader and writer
# --------------------------------------------------------------------------------------------
_PNG_SIG = b"\x89PNG\r\n\x1a\n"


def read_png(path, *, unfilter="auto", max_samples=MAX_SAMPLES):
    """Decode a greyscale PNG (8 or 16 bit, non-interlaced) -> (array uint8/uint16 (ny, nx), bit depth).

    Implements the PNG filters (RFC 2083 section 6). unfilter="rows": row by row (None/Sub/Up
    vectorised, Average/Paeth a Python loop over the row's bytes); "wavefront": all rows at once,
    one anti-diagonal of pixels per vectorised step; "auto" (default) takes the wavefront when
    more than half of the rows are Average/Paeth (measured: 2.4x faster for an all-Paeth 1024^2
    16-bit image, equal for pillow's typical mix; benchmarks/bench_terrain.py --png).
    The IHDR's declared width x height is checked against `max_samples` before the image data is
    inflated, and inflating stops at the declared size (a small file cannot expand past it).
    """
    path = Path(path)
    data = read_bytes_bounded(path, max_bytes=max_file_bytes(max_samples, PNG_BYTES_PER_SAMPLE),
                              field="dem", what="PNG heightmap")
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
            if length != 13:
                raise SSMCInputError(f"PNG IHDR chunk has {length} bytes, not 13", file=path,
                                     field="IHDR")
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
    check_declared_size(h, w, file=path, field="IHDR", max_samples=max_samples)
    bpp = depth // 8
    stride = w * bpp
    try:       # inflate at most one byte more than the declared image needs
        raw = zlib.decompressobj().decompress(b"".join(idat), h * (stride + 1) + 1)
    except zlib.error as exc:
        raise SSMCInputError(f"PNG image data is corrupt ({exc})", file=path, field="dem") from None
    if len(raw) > h * (stride + 1):
        raise SSMCInputError(f"PNG image data holds more than the {h * (stride + 1)} bytes its "
                             f"IHDR ({w} x {h}, {depth} bit) declares", file=path, field="dem")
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
                  tile=None, compression=None, pixel_is_point=False, linear_unit=9001, gdal_metadata=None):
    """Write a single-band GeoTIFF (ModelPixelScale + ModelTiepoint + GeoKeys), atomically.

    (x_ul, y_ul) is the upper-left CORNER of the grid (PixelIsArea) or the centre of the first
    sample (pixel_is_point=True). gdal_metadata: GDAL_METADATA XML (tag 42112: the band's
    description and unit, dataset items; core.files.cog.gdal_metadata) or None.
    """
    import tifffile
    extratags = geotiff_tags(x_ul=x_ul, y_ul=y_ul, sx=sx, sy=sy, epsg=epsg, geographic=geographic,
                             nodata=nodata, pixel_is_point=pixel_is_point, linear_unit=linear_unit)
    if gdal_metadata is not None:
        extratags.append((42112, "s", 0, str(gdal_metadata), True))
    arr = np.ascontiguousarray(arr, dtype=np.asarray(arr).dtype.newbyteorder("="))
    kw = dict(tile=tile, compression=compression, extratags=extratags, photometric="minisblack",
              metadata=None)
    with atomic_path(path) as tmp:
        if compression in ("zlib", "deflate"):
            # encode the segments with the standard library's zlib (level 6, tifffile's default)
            # rather than whichever codec tifffile finds (imagecodecs' libdeflate gives other
            # bytes): the same file with or without imagecodecs, so scene data rebuilds byte for
            # byte (tools/make_jacksboro_scene.py --check)
            segs, rps = _zlib_segments(arr, tile)
            tifffile.imwrite(tmp, segs, shape=arr.shape, dtype=arr.dtype,
                             **({} if tile else {"rowsperstrip": rps}), **kw)
        else:
            tifffile.imwrite(tmp, arr, **kw)


def geotiff_tags(*, x_ul, y_ul, sx, sy, epsg=None, geographic=False, nodata=None,
                 pixel_is_point=False, linear_unit=9001):
    """tifffile `extratags` of a north-up GeoTIFF: ModelPixelScale, ModelTiepoint (sample (0, 0)
    at (x_ul, y_ul): its upper-left corner, or its centre with pixel_is_point), GeoKeyDirectory,
    GDAL_NODATA. Used by `write_geotiff` and core.scale.scaleout's mosaic."""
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
    return extratags


def _zlib_segments(arr, tile):
    """Strips (or tiles, edge tiles zero-padded) of a 2-D array as zlib streams, in TIFF order,
    and the rows per strip (tifffile's choice: as many rows as fit in 256 KiB, at least 1)."""
    ny, nx = arr.shape
    if tile:
        th, tw = tile

        def gen():
            for r in range(0, ny, th):
                for c in range(0, nx, tw):
                    t = np.zeros((th, tw), arr.dtype)
                    blk = arr[r:r + th, c:c + tw]
                    t[:blk.shape[0], :blk.shape[1]] = blk
                    yield zlib.compress(t.tobytes(), 6)
        return gen(), None
    rps = max(1, min(ny, (1 << 18) // max(1, nx * arr.itemsize)))
    return (zlib.compress(arr[r:r + rps].tobytes(), 6) for r in range(0, ny, rps)), rps


def _atomic_write(path, data: bytes):
    atomic_write_bytes(path, data)

