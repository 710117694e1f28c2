"""A DEM shipped as many GeoTIFF tiles, read as one virtual mosaic by windows (issue #30 item 3).

`[terrain] dem` may name a folder (every *.tif / *.tiff in it, not recursive, in name order) or a
list of GeoTIFF files, as national 1 m lidar and global DEMs ship (one large cloud-optimised
GeoTIFF is a single file: core.terrain.rasters.read_geotiff(window=) reads it by window already).

The tiles must share one projected CRS, one sample spacing and one grid (each tile's first sample
centre a whole number of samples from the others', within 1e-6 of a sample); the mosaic's grid is
the union of their boxes, and samples no tile covers are nodata (NaN: holes). Where tiles overlap
(lidar tiles often carry a buffer) the first tile in name / list order that has a valid sample
there gives it. Nothing else of a tile is read than its header (`open_mosaic`: the first segment)
and, per window, the segments of the tiles under the window (`read_window`), so no process holds
the whole mosaic.

The scene hash fingerprints each tile by (name, size, modification time) instead of its content:
hashing a national lidar set (tens of GB) at every scene load (every tile process loads the scene)
would cost minutes.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ...errors import SSMCInputError

TILE_SUFFIXES = (".tif", ".tiff")
#: the most tiles a mosaic may list (each header is kept: a few hundred bytes)
MAX_TILES = 100_000


def is_mosaic(dem) -> bool:
    """True for a [terrain] dem that is a list of tiles or a folder of them."""
    return isinstance(dem, (list, tuple)) or (dem is not None and Path(dem).is_dir())


def tile_paths(dem, *, file=None, field="dem") -> list:
    """The tile files of a [terrain] dem folder (its *.tif / *.tiff regular files, name order) or
    list (as given), each a regular file; SSMCInputError naming the scene and the entry otherwise."""
    from ..files.textread import check_regular_file
    if isinstance(dem, (list, tuple)):
        paths = [Path(p) for p in dem]
        what = "list"
    else:
        d = Path(dem)
        paths = sorted(p for p in d.iterdir() if p.suffix.lower() in TILE_SUFFIXES)
        what = f"folder {d}"
    if not paths:
        raise SSMCInputError(f"the DEM {what} holds no GeoTIFF tile (*.tif, *.tiff)", file=file,
                             entry="[terrain]", field=field)
    if len(paths) > MAX_TILES:
        raise SSMCInputError(f"the DEM {what} has {len(paths)} tiles, more than {MAX_TILES}", file=file,
                             entry="[terrain]", field=field)
    for k, p in enumerate(paths):
        if p.suffix.lower() not in TILE_SUFFIXES:
            raise SSMCInputError(f"{p}: a DEM tile must be a GeoTIFF (.tif, .tiff)", file=file,
                                 entry="[terrain]", field=f"{field}[{k}]" if what == "list" else field)
        try:
            check_regular_file(p, what="DEM tile")
        except SSMCInputError as exc:
            raise SSMCInputError(f"{p}: {exc.message}", file=file, entry="[terrain]",
                                 field=f"{field}[{k}]" if what == "list" else field) from None
    return paths


def fingerprint(paths) -> str:
    """SHA-256 of (name, size, mtime_ns) of every tile (module doc: not the content)."""
    import hashlib
    h = hashlib.sha256(b"ssmc-dem-mosaic/1;")
    for p in paths:
        st = Path(p).stat()
        h.update(f"{Path(p).resolve()}|{st.st_size}|{st.st_mtime_ns};".encode())
    return h.hexdigest()


@dataclass
class MosaicDEM:
    """The virtual mosaic: each tile's path and (r0, r1, c0, c1) box in the mosaic grid, and the
    mosaic's header in core.terrain.rasters.read_geotiff's layout (x0, y0 = centre of the mosaic's sample
    (0, 0) in source units; extra["full_shape"] = [ny, nx])."""
    paths: list
    boxes: list
    header: dict
    nodata: list = field(default_factory=list)     # each tile's nodata value (None: none)

    @property
    def shape(self) -> tuple:
        return tuple(self.header["extra"]["full_shape"])

    def __str__(self) -> str:                       # render.json / messages: the first tile and the count
        return f"{self.paths[0].parent} ({len(self.paths)} GeoTIFF tiles)"


def open_mosaic(dem, *, file=None, field="dem") -> MosaicDEM:
    """Read the header of every tile (the first segment of each) and lay them on one grid."""
    from .georef import parse_crs
    from .rasters import read_geotiff
    paths = tile_paths(dem, file=file, field=field)
    heads = []
    for p in paths:
        _raw, g = read_geotiff(p, window=(0, 1, 0, 1))
        if g["geographic"]:
            raise SSMCInputError("a DEM mosaic needs projected tiles (metres); this one is lon/lat", file=p,
                                 entry="[terrain]", field=field)
        heads.append(g)
    g0 = heads[0]
    crs0 = g0["extra"].get("crs_wkt") or g0["crs"]
    for p, g in zip(paths[1:], heads[1:]):
        crs = g["extra"].get("crs_wkt") or g["crs"]
        same = crs == crs0
        if not same and crs and crs0:
            try:
                same = parse_crs(crs).equals(parse_crs(crs0), ignore_axis_order=True)
            except Exception:
                same = False
        if not same:
            raise SSMCInputError(f"a DEM mosaic's tiles must share one CRS: {g['crs']} here, {g0['crs']} in "
                                 f"{paths[0].name}", file=p, entry="[terrain]", field=field)
        for k in ("sx", "sy"):
            if abs(g[k] - g0[k]) > 1e-9 * abs(g0[k]):
                raise SSMCInputError(f"a DEM mosaic's tiles must share one spacing: {k} = {g[k]!r} here, "
                                     f"{g0[k]!r} in {paths[0].name}", file=p, entry="[terrain]", field=field)
        if g["pixel_is_point"] != g0["pixel_is_point"] or (g["extra"].get("linear_unit_m", 1.0)
                                                           != g0["extra"].get("linear_unit_m", 1.0)):
            raise SSMCInputError(f"a DEM mosaic's tiles must share one raster type and unit (as {paths[0].name})",
                                 file=p, entry="[terrain]", field=field)
    sx, sy = g0["sx"], g0["sy"]
    X0 = min(g["x0"] for g in heads)
    Y0 = max(g["y0"] for g in heads)
    boxes = []
    for p, g in zip(paths, heads):
        fc, fr = (g["x0"] - X0) / sx, (Y0 - g["y0"]) / sy
        c0, r0 = round(fc), round(fr)
        if abs(fc - c0) > 1e-6 or abs(fr - r0) > 1e-6:
            raise SSMCInputError(f"a DEM mosaic's tiles must lie on one grid: this tile's first sample is "
                                 f"{fc - math.floor(fc):.4f} x {fr - math.floor(fr):.4f} samples off the grid "
                                 f"of {paths[0].name}", file=p, entry="[terrain]", field=field)
        ny, nx = g["extra"]["full_shape"]
        boxes.append((int(r0), int(r0) + ny, int(c0), int(c0) + nx))
    ny = max(b[1] for b in boxes)
    nx = max(b[3] for b in boxes)
    header = dict(g0, x0=X0, y0=Y0, nodata=None,
                  extra={**g0["extra"], "full_shape": [ny, nx], "mosaic_tiles": len(paths)})
    return MosaicDEM(paths=paths, boxes=boxes, header=header, nodata=[g["nodata"] for g in heads])


def read_window(m: MosaicDEM, window, *, max_samples=None):
    """(float64 samples of rows r0:r1, columns c0:c1 of the mosaic, NaN where no tile has a valid
    sample; the header) decoding only the tiles under the window, each by its own window."""
    from .dem import _to_float_elevation
    from .rasters import MAX_SAMPLES, read_geotiff
    r0, r1, c0, c1 = (int(v) for v in window)
    ny, nx = m.shape
    if not (0 <= r0 < r1 <= ny and 0 <= c0 < c1 <= nx):
        raise SSMCInputError(f"window rows {r0}:{r1}, columns {c0}:{c1} is outside the {ny} x {nx} mosaic",
                             file=m.paths[0].parent, entry="[terrain]", field="dem")
    budget = max_samples or MAX_SAMPLES
    if (r1 - r0) * (c1 - c0) > budget:
        raise SSMCInputError(f"a window of {r1 - r0} x {c1 - c0} samples is over the DEM budget of {budget:,} "
                             "samples per process", file=m.paths[0].parent, entry="[terrain]", field="dem")
    out = np.full((r1 - r0, c1 - c0), np.nan)
    for p, (a0, a1, b0, b1), nd in zip(m.paths, m.boxes, m.nodata):
        i0, i1, j0, j1 = max(r0, a0), min(r1, a1), max(c0, b0), min(c1, b1)
        if i0 >= i1 or j0 >= j1:
            continue
        raw, _g = read_geotiff(p, window=(i0 - a0, i1 - a0, j0 - b0, j1 - b0), max_samples=budget)
        z = _to_float_elevation(raw, nd, file=p)
        dst = out[i0 - r0:i1 - r0, j0 - c0:j1 - c0]
        hole = np.isnan(dst)
        dst[hole] = z[hole]                      # the first tile with a valid sample gives it
    return out, m.header
