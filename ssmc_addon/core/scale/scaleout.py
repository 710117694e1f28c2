"""Tiled render on a Dask cluster (issue #19): plan, windowed DEM reads, tasks, mosaic. bpy-free.

`render SCENE --out DIR --tiles AUTO|NxM [--scheduler ADDRESS | --local-workers K]` (cli.cmd_render)
calls `run_tiled`. The scene's image (orthographic, nadir camera: pixel size = gsd_m on the
ground, image up = north) is cut into N x M tiles of whole pixels. Each tile is one Dask task that
runs one subprocess `python -m ssmc_addon.blender.tile_render SPEC` (its own bpy process; the module
is core.render.rendermethods.TILE_RUNNER, or run_tiled(runner=)): the
tile renders its region of the whole image's frame with the untiled camera (a cropped render
border, tile_spec's "frame": the same rays, so the mosaic is bit-equal to the untiled render; nothing
is resampled), and its terrain is the DEM window under the tile plus a
halo (docs/scaleout.md):

    halo_m = max(relief_m / tan(sun elevation),  sky horizon search distance D) + 2 x DEM spacing

relief_m / tan(elev): the longest cast shadow (terrain that rises relief_m above a point shades it
from at most that far); D = core.terrain.skyview.sky_search_distance_m(relief, grid, spacing) = the whole
job's horizon search distance (relief / tan(asin(sqrt(0.01))) ~ 10 x relief, at most the grid's
diagonal), which every tile uses, so V_d is the untiled one; 2 spacings: the central-difference
normals and the smooth-shaded vertex normals at the window edge.

Tasks are keyed by content (`Tile.key` = SHA-256 of the scene hash + the tile's pixel window +
the halo and search distance): a tile whose folder `DIR/tiles/<key>/` holds its render.json is
done and skipped on a re-run; a tile is rendered into a hidden attempt folder and renamed to
its key only when complete (a killed attempt never counts); Dask retries a task whose worker died
(`retries`; the scheduler reschedules work of a lost worker). The mosaic (one EXR with every
channel, where the image fits core.files.outputs.RENDER_BUDGET, plus a tiled, deflate-compressed,
georeferenced GeoTIFF of the radiance bands with overviews, and render.json with the job) is
published in one journalled set (core.files.atomic.OutputRun) that ends with render.json.

DEM inputs larger than memory: the planner scans the DEM window by window and each tile reads only
its window (`core.terrain.rasters.read_geotiff(window=)`: the strips / tiles of the GeoTIFF that overlap
it), so no process holds the whole DEM. Tiled renders need a projected GeoTIFF DEM (a class map,
if any, a GeoTIFF on the DEM's grid).
"""
from __future__ import annotations

import contextlib
import hashlib
import json
import math
import os
import platform
import re
import subprocess
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from ...errors import SSMCInputError
from ..render.rendermethods import TILE_RUNNER

#: AUTO picks the fewest tiles (dividing the image) whose side is at most this many pixels
AUTO_MAX_TILE_PX = 1024
#: rows of the DEM read at a time by the planner's scan (bounded memory)
SCAN_MAX_SAMPLES = 1 << 22
#: retries of a task after its worker died or its subprocess failed
TASK_RETRIES = 3
#: seconds to reach a scheduler before giving up (exit 2)
CONNECT_TIMEOUT_S = 5
TILES_DIR = "tiles"
#: one progress file per run of a job, `tiles/progress/run-NNNN-<UTC>-<pid>.json` (a re-run adds one)
PROGRESS_DIR = "progress"
GEOTIFF_TILE = 256
DASK_PACKAGES = "dask==2026.11.0 distributed==2026.11.0"


def require_distributed():
    """The optional Dask dependency, or SSMCInputError (exit 2) naming the missing package."""
    try:
        import dask  # noqa: F401
        import distributed
    except ModuleNotFoundError as exc:
        raise SSMCInputError(f"a tiled render needs the optional package '{exc.name}' "
                             f"(pip install {DASK_PACKAGES}; requirements/*.txt)", field="--tiles") from None
    return distributed


def parse_tiles(text) -> tuple | str:
    """'AUTO' or 'NxM' (N columns west -> east, M rows north -> south) -> "AUTO" | (N, M)."""
    t = str(text).strip()
    if t.upper() == "AUTO":
        return "AUTO"
    m = re.fullmatch(r"(\d+)\s*[xX]\s*(\d+)", t)
    if not m or int(m.group(1)) < 1 or int(m.group(2)) < 1:
        raise SSMCInputError(f"expected AUTO or NxM (e.g. 2x2), got {text!r}", field="--tiles")
    return int(m.group(1)), int(m.group(2))


# --------------------------------------------------------------------------------------------
# the DEM, by window
# --------------------------------------------------------------------------------------------
@dataclass
class DEMInfo:
    """What the planner learns from one windowed pass over the DEM (nothing else is kept)."""
    path: str
    shape: tuple                  # (ny, nx)
    x_m: np.ndarray               # (nx,) local easting of the sample centres (the whole file's frame)
    y_m: np.ndarray               # (ny,) local northing
    spacing_m: tuple              # (dx, dy)
    z_range: tuple                # (min, max) m over valid samples
    valid_box: tuple              # (r0, r1, c0, c1) of the valid samples
    crs: str
    origin_src: tuple             # source-CRS coordinates of local (0, 0)
    unit_m: float                 # metres per source unit
    georef: dict = field(default_factory=dict)


def _dem_header(path):
    """The DEM's header in core.terrain.rasters.read_geotiff's layout; a mosaic of tiles (core.terrain.demtiles: a
    folder or list) carries its core.terrain.demtiles.MosaicDEM under "mosaic" (read_dem_window reads
    through it)."""
    from ..terrain.demtiles import is_mosaic, open_mosaic
    from ..terrain.rasters import read_geotiff
    if is_mosaic(path):
        m = open_mosaic(path)
        return dict(m.header, mosaic=m)
    p = Path(path)
    if p.suffix.lower() not in (".tif", ".tiff"):
        raise SSMCInputError("a tiled render reads the DEM by window: it needs a GeoTIFF DEM "
                             f"(got '{p.suffix}')", file=p, entry="[terrain]", field="dem")
    _raw, g = read_geotiff(p, window=(0, 1, 0, 1))
    if g["geographic"]:
        raise SSMCInputError("a tiled render needs a projected DEM (metres); this one is lon/lat",
                             file=p, entry="[terrain]", field="dem")
    return g


def read_dem_window(path, window, g=None, *, nodata="hole", max_samples=None):
    """The DEM samples in rows r0:r1, columns c0:c1 as a core.terrain.dem.DEM in the WHOLE file's local
    frame (the same coordinates core.terrain.dem.read_dem gives those samples), decoding only the
    GeoTIFF segments under the window. `max_samples`: the DEM budget of the process
    (core.terrain.rasters.MAX_SAMPLES by default); a larger window is refused."""
    from ..terrain.dem import DEM, _finish
    from ..terrain.georef import local_grid
    if g is None:
        g = _dem_header(path)
    r0, r1, c0, c1 = window
    raw, gw, path = _read_window_raw(path, window, g, max_samples)
    extra = dict(gw["extra"])
    unit = extra.get("linear_unit_m", 1.0)
    sx, sy = gw["sx"], gw["sy"]
    ny, nx = extra["full_shape"]
    dem = _finish(raw, file=Path(path), crs=gw["crs"], geographic=False, x0=gw["x0"] + c0 * sx,
                  y0=gw["y0"] - r0 * sy, sx=sx, sy=sy, nodata_value=gw["nodata"], nodata=nodata,
                  z_scale=1.0, z_offset=0.0, georef_extra={**extra, "format": "tif"},
                  pixel_is_point=gw["pixel_is_point"], fields=gw["fields"])
    xf, yf, _ps, (cx, cy), _info = local_grid(crs=gw["crs"], geographic=False, x0=gw["x0"], y0=gw["y0"],
                                             sx=sx, sy=sy, ny=ny, nx=nx, unit=unit)
    georef = dict(dem.georef, window=[r0, r1, c0, c1], origin_src=[cx, cy], full_shape=[ny, nx])
    return DEM(elevation_m=dem.elevation_m, x_m=xf[:, c0:c1], y_m=yf[r0:r1, :], crs=dem.crs,
               origin=(cx, cy), pixel_size_m=dem.pixel_size_m, georef=georef, filled=None,
               source=str(path))


def _read_window_raw(path, window, g, max_samples=None):
    """(raw samples, their header, the source's name) of rows r0:r1, columns c0:c1 of the DEM (a GeoTIFF
    or a core.terrain.demtiles mosaic, `g` its _dem_header), as read_dem_window reads them."""
    from ..terrain.rasters import MAX_SAMPLES, read_geotiff
    if g.get("mosaic") is not None:
        from ..terrain.demtiles import read_window
        raw, gw = read_window(g["mosaic"], window, max_samples=max_samples or MAX_SAMPLES)
        return raw, gw, str(g["mosaic"])
    raw, gw = read_geotiff(path, window=window, max_samples=max_samples or MAX_SAMPLES)
    return raw, gw, path


def read_classmap_window(path, window, dem):
    """A class map GeoTIFF on the DEM's grid, rows r0:r1 and columns c0:c1 only (core.terrain.dem.ClassMap)."""
    from ..terrain.dem import ClassMap, check_code_range
    from ..terrain.rasters import read_geotiff
    raw, g = read_geotiff(path, window=window)
    if g["extra"]["full_shape"] != list(dem.georef["full_shape"]):
        raise SSMCInputError(f"a tiled render needs the class map on the DEM's grid: shape "
                             f"{g['extra']['full_shape']} vs the DEM's {dem.georef['full_shape']}",
                             file=path, entry="[terrain]", field="classmap")
    _same_grid_and_crs(g, window, dem, path)
    if raw.dtype.kind not in "iu":
        raise SSMCInputError(f"class map must hold integer codes, got {raw.dtype}", file=path,
                             entry="[terrain]", field="classmap")
    valid = np.ones(raw.shape, bool) if g["nodata"] is None else raw != g["nodata"]
    check_code_range(raw, valid, file=path)
    return ClassMap(codes=raw.astype(np.int32), valid=valid, source=str(path))


def _same_grid_and_crs(g, window, dem, path):
    """A tile reads the class map by window, so it must be on the DEM's grid in the DEM's CRS
    (an untiled render or import-terrain resamples another grid / CRS through PROJ,
    `core.terrain.dem.read_classmap`): refuse another CRS or other grid numbers instead of misusing them."""
    from ..terrain.georef import crs_label, parse_crs
    dem_wkt, cm_wkt = dem.georef.get("crs_wkt"), g["extra"].get("crs_wkt")
    if dem_wkt and cm_wkt and not parse_crs(dem_wkt).equals(parse_crs(cm_wkt), ignore_axis_order=True):
        raise SSMCInputError(f"a tiled render needs the class map in the DEM's CRS: it is in "
                             f"{crs_label(cm_wkt)}, the DEM in {crs_label(dem_wkt)} (render "
                             "untiled, which resamples it through PROJ, or reproject it first)",
                             file=path, entry="[terrain]", field="classmap")
    r0, _r1, c0, _c1 = window
    x0, y0 = dem.georef["first_centre_src"]
    sx, sy = dem.georef["pixel_size_src"]
    x0, y0 = x0 - c0 * sx, y0 + r0 * sy                  # the whole DEM's first sample centre
    if (abs(g["x0"] - x0) > 0.01 * sx or abs(g["y0"] - y0) > 0.01 * sy
            or abs(g["sx"] - sx) > 1e-6 * sx or abs(g["sy"] - sy) > 1e-6 * sy):
        raise SSMCInputError(f"a tiled render needs the class map on the DEM's grid: its first "
                             f"sample centre ({g['x0']:.6f}, {g['y0']:.6f}) and spacing "
                             f"{g['sx']:.6g} x {g['sy']:.6g}, the DEM's ({x0:.6f}, {y0:.6f}) and "
                             f"{sx:.6g} x {sy:.6g}", file=path, entry="[terrain]", field="classmap")


def scan_dem(path, *, max_samples=SCAN_MAX_SAMPLES, progress=None, band=None) -> DEMInfo:
    """One pass over the DEM in row bands of at most `max_samples` samples: elevation range and
    the box of valid samples, the local frame. Memory: one band. `band(r, z)`, if given, is called
    with each band's rows not given before (rows r:r + len(z) of the whole file, every column, m,
    NaN nodata), top to bottom: what else a caller computes from the same read
    (core.scale.rastertiles: the pyramid level of the raster tiles' horizons)."""
    from ..terrain.dem import _to_float_elevation
    from ..terrain.georef import local_grid
    g = _dem_header(path)
    ny, nx = g["extra"]["full_shape"]
    unit = g["extra"].get("linear_unit_m", 1.0)
    rows = max(2, min(ny, max_samples // max(1, nx)))
    zmin, zmax = math.inf, -math.inf
    rmin, rmax, cmin, cmax = ny, -1, nx, -1
    for r_start in range(0, ny, rows):
        r1 = min(ny, r_start + rows)
        r0 = max(0, min(r_start, r1 - 2))       # a band of at least 2 rows (core.terrain.dem's smallest grid)
        # the samples as read_dem_window's elevation (m, NaN nodata), without its DEM: a band with no
        # valid sample is no error here (was: "every sample is nodata" for a band of nodata rows, e.g.
        # the top of a footprint taller than one band)
        raw, gw, src = _read_window_raw(path, (r0, r1, 0, nx), g)
        z = _to_float_elevation(raw, gw["nodata"], file=Path(src))
        del raw
        if band is not None:
            band(r_start, z[r_start - r0:])
        ok = np.isfinite(z)
        if ok.any():
            zmin, zmax = min(zmin, float(z[ok].min())), max(zmax, float(z[ok].max()))
            rr = np.flatnonzero(ok.any(axis=1))
            cc = np.flatnonzero(ok.any(axis=0))
            rmin, rmax = min(rmin, r0 + int(rr[0])), max(rmax, r0 + int(rr[-1]))
            cmin, cmax = min(cmin, int(cc[0])), max(cmax, int(cc[-1]))
        if progress:
            progress(r1 / ny, f"scanned DEM rows {r1}/{ny}")
    if rmax < 0:
        raise SSMCInputError("every sample is nodata", file=path, entry="[terrain]", field="dem")
    xf, yf, ps, (cx, cy), _info = local_grid(crs=g["crs"], geographic=False, x0=g["x0"], y0=g["y0"],
                                             sx=g["sx"], sy=g["sy"], ny=ny, nx=nx, unit=unit)
    return DEMInfo(path=str(g["mosaic"]) if g.get("mosaic") is not None else str(path), shape=(ny, nx), x_m=xf[0].copy(), y_m=yf[:, 0].copy(),
                   spacing_m=(float(ps[0]), float(ps[1])), z_range=(zmin, zmax),
                   valid_box=(rmin, rmax + 1, cmin, cmax + 1), crs=g["crs"], origin_src=(cx, cy),
                   unit_m=unit, georef={"x0": g["x0"], "y0": g["y0"], "sx": g["sx"], "sy": g["sy"]})


# --------------------------------------------------------------------------------------------
# the plan
# --------------------------------------------------------------------------------------------
@dataclass
class Tile:
    ix: int                       # column of the grid (west -> east)
    iy: int                       # row of the grid (north -> south)
    px: tuple                     # (col0, row0, width, height) in pixels of the whole image
    centre_m: tuple               # (x, y) world metres of the tile image's centre
    window: tuple                 # (r0, r1, c0, c1) DEM rows / columns: the tile's ground + halo
    key: str
    render_px: tuple = None       # (col0, row0, width, height) rendered: px + the PSF's halo, in the image
    # (centre_m is the rendered image's centre)

    @property
    def name(self) -> str:
        return f"tile-{self.ix:03d}-{self.iy:03d}"


@dataclass
class Plan:
    scene_hash: str
    grid: tuple                   # (N columns, M rows)
    image_px: tuple               # (W, H)
    tile_px: tuple                # (w, h)
    gsd_m: float
    centre_m: tuple               # (x, y) camera target of the whole image
    bounds: tuple                 # ((lo x, y, z), (hi x, y, z)): the untiled camera's terrain box
    halo_m: float
    halo_parts: dict
    sky_distance_m: float
    dem: DEMInfo
    tiles: list
    max_dem_samples: int | None = None    # DEM budget per process (samples); None: core.terrain.rasters.MAX_SAMPLES
    psf_halo_px: int = 0          # image pixels rendered around each tile for the sensor PSF (psf_halo_px)
    method: str = "deferred"      # "deferred": Cycles tile processes; "raster": core.scale.rastertiles
    image_origin: tuple = (0, 0)  # raster: (row, col) of the image's first post in the DEM

    def to_dict(self) -> dict:
        d = {k: v for k, v in asdict(self).items() if k not in ("dem", "tiles")}
        d["dem"] = {"path": self.dem.path, "shape": list(self.dem.shape), "spacing_m": list(self.dem.spacing_m),
                    "z_range_m": list(self.dem.z_range), "crs": self.dem.crs}
        d["tiles"] = [{"name": t.name, "key": t.key, "px": list(t.px), "dem_window": list(t.window),
                       "rendered_px": list(t.render_px or t.px)}
                      for t in self.tiles]
        return d


def check_camera(sc):
    """What a tiled render needs of the scene (docs/scaleout.md "Limits"), else SSMCInputError."""
    c = sc["camera"]
    if c["projection"] != "orthographic":
        raise SSMCInputError("a tiled render needs an orthographic camera", file=sc.path, entry="[camera]",
                             field="projection")
    if c["view_zenith_deg"] != 0.0:
        raise SSMCInputError("a tiled render needs a nadir view (view_zenith_deg = 0)", file=sc.path,
                             entry="[camera]", field="view_zenith_deg")
    if sc.flat:
        raise SSMCInputError("a tiled render needs a DEM (the flat plane is one tile)", file=sc.path,
                             entry="[terrain]", field="dem")
    from ..render.rendermethods import choose_method
    method, _why = choose_method(sc["render"], file=sc.path)
    if method != "deferred":
        # the per-pass method's Cycles samples are jittered per pixel of the image it renders, and
        # light bounced between facets crosses any halo: tiles would not equal the whole image
        raise SSMCInputError("a tiled render uses the deferred method (max_bounces 0, sky_view 'dem', "
                             f"method 'auto' or 'deferred'); this scene resolves to {method!r}",
                             file=sc.path, entry="[render]", field="method")


def halo_m(relief_m, sun_elevation_deg, sky_distance_m, spacing_m) -> tuple[float, dict]:
    """Halo (m) around a tile's ground (module doc, docs/scaleout.md) and its parts."""
    shadow = relief_m / math.tan(math.radians(sun_elevation_deg))
    edge = 2.0 * max(spacing_m)
    parts = {"shadow_m": shadow, "sky_search_m": sky_distance_m, "normals_m": edge,
             "formula": "max(relief / tan(sun elevation), sky search distance) + 2 x DEM spacing"}
    return max(shadow, sky_distance_m) + edge, parts


def _auto_grid(W, H, halo_px):
    """Per axis: the fewest tiles (dividing the side) of at most AUTO_MAX_TILE_PX px whose side is
    not smaller than the halo; if none is that small, the smallest tiles that still hold the halo."""
    def pick(side):
        ok = [d for d in range(1, side + 1) if side % d == 0 and (d == 1 or side // d >= halo_px)]
        small = [d for d in ok if side // d <= AUTO_MAX_TILE_PX]
        return small[0] if small else ok[-1]
    return pick(W), pick(H)


def plan_tiles(sc, tiles, *, dem_info=None, progress=None, max_dem_samples=None) -> Plan:
    """The tile grid of a validated scene (`core.render.scene.Scene`) for --tiles `tiles` ("AUTO" or
    (N, M)). Bad input (a grid that does not divide the image, a halo larger than a tile, a tile
    over the render budget, a DEM window over `max_dem_samples`) raises SSMCInputError before
    anything is written."""
    from ..files.outputs import RENDER_BUDGET, describe_estimate, estimate_render
    from ..terrain.skyview import sky_search_distance_m
    check_camera(sc)
    t = sc["terrain"]
    if t["target_gsd_m"] is not None:
        raise SSMCInputError("a tiled render meshes the DEM at its own spacing: leave target_gsd_m unset",
                             file=sc.path, entry="[terrain]", field="target_gsd_m")
    if sc["render"].get("accuracy") is not None:     # issue #27: the estimate is of one whole render
        raise SSMCInputError("a tiled render does not estimate its error: leave accuracy unset with --tiles",
                             file=sc.path, entry="[render]", field="accuracy")
    info = dem_info or scan_dem(t["dem"], progress=progress,
                                **({"max_samples": max_dem_samples} if max_dem_samples else {}))
    W, H = sc["camera"]["resolution"]
    roi = t.get("roi")
    r0, r1, c0, c1 = info.valid_box if roi is None else roi_box(info, roi, file=sc.path)
    lo = np.array([info.x_m[c0], info.y_m[r1 - 1], info.z_range[0]])
    hi = np.array([info.x_m[c1 - 1], info.y_m[r0], info.z_range[1]])
    gsd = sc["camera"]["gsd_m"]
    if roi is not None:        # the image: the ROI's samples at gsd (the DEM spacing by default)
        gsd = gsd if gsd is not None else max(info.spacing_m)
        W = max(1, round((c1 - c0) * info.spacing_m[0] / gsd))
        H = max(1, round((r1 - r0) * info.spacing_m[1] / gsd))
    if gsd is None:            # core.render.renderplan.default_gsd at nadir: the terrain box fits the image
        gsd = max((hi[0] - lo[0]) / W, (hi[1] - lo[1]) / H)
    if max(info.spacing_m) < gsd * (1 - 1e-9):
        raise SSMCInputError(f"the camera's pixel ({gsd:.6g} m) is coarser than the DEM spacing "
                             f"({max(info.spacing_m):.6g} m): a tiled render meshes the DEM at full "
                             "resolution; set [camera] gsd_m to the DEM spacing or resample the DEM",
                             file=sc.path, entry="[camera]", field="gsd_m")
    # the untiled camera's box in Blender: the mesh's float32 vertex coordinates
    lo, hi = lo.astype(np.float32).astype(float), hi.astype(np.float32).astype(float)
    centre = 0.5 * (lo + hi)
    relief = info.z_range[1] - info.z_range[0]
    vb = info.valid_box           # the search's cap: the whole DEM's diagonal, also for a region of interest
    sky = sky_search_distance_m(relief, (vb[1] - vb[0], vb[3] - vb[2]), info.spacing_m)
    elev = sc["sun"]["resolved_elevation_deg"]
    halo, parts = halo_m(relief, elev, sky, info.spacing_m)
    halo_px = halo / gsd
    if tiles == "AUTO":
        N, M = _auto_grid(W, H, halo_px)
    else:
        N, M = tiles
        if W % N or H % M:
            raise SSMCInputError(f"a {N}x{M} grid does not divide the {W} x {H} px image into whole "
                                 "pixels (choose N dividing the width and M the height)", field="--tiles")
    w, h = W // N, H // M
    psf_px = psf_halo_px(sc)
    if N * M > 1 and halo > min(w, h) * gsd:
        raise SSMCInputError(f"the halo ({halo:.1f} m: {parts['formula']}; shadow {parts['shadow_m']:.1f} m, "
                             f"sky search {sky:.1f} m) is larger than a tile ({w * gsd:.1f} x {h * gsd:.1f} m): "
                             "use fewer, larger tiles", field="--tiles")
    r = sc["render"]
    nb = len(sc["sensor"]["resolved_bands"])
    est = estimate_render(min(W, w + 2 * psf_px), min(H, h + 2 * psf_px), nb, r["samples"], threads=r["threads"], dn=sc["sensor"]["dn"]["enabled"],
                          method="deferred")
    if est["over"] and not r["allow_large"]:
        raise SSMCInputError(f"one tile is over the render size budget ({describe_estimate(est)}; "
                             f"{RENDER_BUDGET}): use more tiles or --allow-large", field="--tiles")
    tiles_out = []
    dx, dy = info.spacing_m
    for iy in range(M):
        for ix in range(N):
            col0, row0 = ix * w, iy * h
            # rendered: the tile's pixels + the PSF's halo (clipped at the image's edges)
            rc0, rr0 = max(0, col0 - psf_px), max(0, row0 - psf_px)
            rw, rh = min(W, col0 + w + psf_px) - rc0, min(H, row0 + h + psf_px) - rr0
            cxm = centre[0] + (rc0 + rw / 2.0 - W / 2.0) * gsd
            cym = centre[1] - (rr0 + rh / 2.0 - H / 2.0) * gsd
            x_lo, x_hi = cxm - rw * gsd / 2 - halo, cxm + rw * gsd / 2 + halo
            y_lo, y_hi = cym - rh * gsd / 2 - halo, cym + rh * gsd / 2 + halo
            cols = np.flatnonzero((info.x_m >= x_lo - dx) & (info.x_m <= x_hi + dx))
            rows = np.flatnonzero((info.y_m >= y_lo - dy) & (info.y_m <= y_hi + dy))
            if cols.size < 2 or rows.size < 2:
                raise SSMCInputError(f"tile {ix},{iy} lies outside the DEM", field="--tiles")
            win = (int(rows[0]), int(rows[-1]) + 1, int(cols[0]), int(cols[-1]) + 1)
            if max_dem_samples and (win[1] - win[0]) * (win[3] - win[2]) > max_dem_samples:
                raise SSMCInputError(f"tile {ix},{iy}'s DEM window ({win[1] - win[0]} x {win[3] - win[2]} "
                                     f"samples with the halo) is over the DEM budget of {max_dem_samples:,} "
                                     "samples per process: use more tiles", field="--tiles")
            kd = {"scene": sc.hash, "px": [col0, row0, w, h], "image": [W, H], "gsd": gsd,
                  "halo": halo, "sky": sky, "window": win, "v": 1}
            if psf_px:
                kd["render_px"] = [rc0, rr0, rw, rh]
            key = "ssmc-tile-" + hashlib.sha256(json.dumps(kd, sort_keys=True).encode()).hexdigest()[:24]
            tiles_out.append(Tile(ix=ix, iy=iy, px=(col0, row0, w, h), centre_m=(float(cxm), float(cym)),
                                  window=win, key=key, render_px=(rc0, rr0, rw, rh)))
    return Plan(scene_hash=sc.hash, grid=(N, M), image_px=(W, H), tile_px=(w, h), gsd_m=float(gsd),
                max_dem_samples=max_dem_samples, psf_halo_px=psf_px,
                centre_m=(float(centre[0]), float(centre[1])), bounds=(tuple(lo), tuple(hi)), halo_m=halo,
                halo_parts=parts, sky_distance_m=sky, dem=info, tiles=tiles_out)


def roi_box(info: DEMInfo, roi, *, file=None) -> tuple:
    """(r0, r1, c0, c1): the DEM samples whose centres lie in the region of interest [xmin, ymin,
    xmax, ymax] (the DEM's CRS units, [terrain] roi); at least 2 x 2 samples, inside the DEM's
    extent (sample centres +- half a spacing), else SSMCInputError naming [terrain] roi."""
    xs = info.origin_src[0] + info.x_m / info.unit_m
    ys = info.origin_src[1] + info.y_m / info.unit_m
    hx, hy = 0.5 * abs(xs[1] - xs[0]), 0.5 * abs(ys[1] - ys[0])
    xmin, ymin, xmax, ymax = roi
    ext = (xs.min() - hx, ys.min() - hy, xs.max() + hx, ys.max() + hy)
    if xmin < ext[0] - 1e-9 * hx or ymin < ext[1] - 1e-9 * hy or xmax > ext[2] + 1e-9 * hx or ymax > ext[3] + 1e-9 * hy:
        raise SSMCInputError(f"the region of interest {list(roi)} extends beyond the DEM ({ext[0]:.3f}, "
                             f"{ext[1]:.3f}, {ext[2]:.3f}, {ext[3]:.3f} in its CRS)", file=file,
                             entry="[terrain]", field="roi")
    cols = np.flatnonzero((xs >= xmin) & (xs <= xmax))
    rows = np.flatnonzero((ys >= ymin) & (ys <= ymax))
    if cols.size < 2 or rows.size < 2:
        raise SSMCInputError(f"the region of interest {list(roi)} holds {cols.size} x {rows.size} DEM samples: "
                             "at least 2 x 2 are needed", file=file, entry="[terrain]", field="roi")
    return int(rows[0]), int(rows[-1]) + 1, int(cols[0]), int(cols[-1]) + 1


def psf_halo_px(sc) -> int:
    """Image pixels a tile renders beyond its own on each side so that the sensor PSF of its pixels
    equals the untiled one: core.sensing.noise.psf_radius_px of the PSF with [sensor.noise] on and
    mtf_nyquist set, else 0 (the noise draws need no halo: core.sensing.noise.pixel_words)."""
    nz = sc["sensor"]["noise"]
    if not nz["enabled"] or nz.get("mtf_nyquist") is None:
        return 0
    from ..sensing.noise import psf_radius_px, psf_sigma_px
    return psf_radius_px(psf_sigma_px(nz["mtf_nyquist"]))


def tile_spec(plan: Plan, tile: Tile, scene_path, overrides, tiles_dir) -> dict:
    """The JSON document a tile subprocess (blender.tile_render) renders from: it renders
    `tile.render_px` (its pixels + the PSF's halo), draws the noise at those global pixel
    coordinates (noise_origin) and keeps its own pixels (crop)."""
    rc0, rr0, rw, rh = tile.render_px or tile.px
    c0, r0, w, h = tile.px
    d = np.array(tile.centre_m) - np.array(plan.centre_m)
    lo = [plan.bounds[0][0] + d[0], plan.bounds[0][1] + d[1], plan.bounds[0][2]]
    hi = [plan.bounds[1][0] + d[0], plan.bounds[1][1] + d[1], plan.bounds[1][2]]
    return {"scene": str(Path(scene_path).resolve()), "overrides": overrides or {}, "key": tile.key,
            "name": tile.name, "tiles_dir": str(Path(tiles_dir).resolve()), "window": list(tile.window),
            "resolution": [rw, rh], "gsd_m": plan.gsd_m, "camera_bounds": [lo, hi],
            "sky_max_distance_m": plan.sky_distance_m, "max_dem_samples": plan.max_dem_samples,
            "noise_origin": [rr0, rc0], "crop": [r0 - rr0, c0 - rc0, h, w] if (rw, rh) != (w, h) else None,
            # the whole image's camera, of which the tile renders the region render_px (a render
            # border): every ray origin is the untiled render's, so the tiles are bit-equal to it at
            # any distance from the centre (a camera at the tile's centre rounded them differently)
            "frame": {"resolution": list(plan.image_px), "region_px": [rc0, rr0, rw, rh],
                      "camera_bounds": [list(plan.bounds[0]), list(plan.bounds[1])]}}


def tile_done(tiles_dir, key) -> bool:
    """A tile counts as done only when its folder holds the committed render.json (published last)."""
    return (Path(tiles_dir) / key / "render.json").is_file()


def commit_tile(tiles_dir, key, attempt_id, write) -> bool:
    """One attempt at the tile `key`: write(folder) fills the hidden attempt folder
    `tiles/.<key>.~<pid>-<host>~.tmp` (this process's own temporary), which gets TILE_ATTEMPT_FILE
    naming `attempt_id` and is renamed to `tiles/<key>` in one rename (a partial tile never has the
    key's name). Returns whether this attempt committed the tile (False: another attempt had
    committed it first; this one's folder is removed). The attempt folder is removed on every
    path. Used by blender.tile_render (a Cycles tile) and core.scale.rastertiles (a raster tile)."""
    import shutil

    from ..files.atomic import owner_tag
    tiles_dir = Path(tiles_dir)
    final = tiles_dir / key
    attempt = tiles_dir / f".{key}.{owner_tag()}.tmp"
    try:
        write(attempt)
        # the attempt that made this folder (tile_attempts: the mosaic uses exactly it)
        (attempt / TILE_ATTEMPT_FILE).write_text(json.dumps({"attempt": attempt_id}) + "\n", encoding="utf-8")
        try:
            os.rename(attempt, final)           # the tile's commit: complete or absent
        except OSError:
            if not tile_done(tiles_dir, key):
                raise
            return False                        # another attempt committed the tile first
        return True
    finally:
        if attempt.exists():
            shutil.rmtree(attempt, ignore_errors=True)


def run_tile(spec: dict) -> dict:
    """The Dask task: render one tile in its own bpy subprocess (idempotent: a done tile returns at
    once; a failed subprocess raises, so Dask retries it). Each start is an attempt with its own id
    (`mark_attempt`), told to the subprocess, which writes it into the tile folder it commits
    (TILE_ATTEMPT_FILE); the attempt's outcome is recorded (`record_outcome`): "committed" (its
    folder became the tile), "duplicate" (it succeeded, but another attempt had committed the tile
    first) or "failed"."""
    t0 = time.perf_counter()
    if tile_done(spec["tiles_dir"], spec["key"]):
        return {"key": spec["key"], "skipped": True, "seconds": 0.0, "peak_rss_mb": None, "pid": os.getpid()}
    aid = mark_attempt(spec)
    cmd = [sys.executable, "-m", spec.get("runner", TILE_RUNNER), json.dumps(dict(spec, attempt_id=aid))]   # core.render.rendermethods
    env = dict(os.environ)
    root = str(Path(__file__).resolve().parents[3])
    env["PYTHONPATH"] = root + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    p = subprocess.run(cmd, capture_output=True, text=True, env=env)
    if p.returncode != 0 or not tile_done(spec["tiles_dir"], spec["key"]):
        record_outcome(spec, aid, "failed")
        tail = (p.stderr or p.stdout or "").strip().splitlines()[-3:]
        raise RuntimeError(f"tile {spec['name']} failed (exit {p.returncode}): {' | '.join(tail)}")
    stats = {}
    for line in p.stdout.splitlines():
        if line.startswith("SSMC_TILE_STATS "):
            stats = json.loads(line.split(" ", 1)[1])
    record_outcome(spec, aid, "committed" if stats.get("committed") else "duplicate")
    return {"key": spec["key"], "skipped": False, "seconds": time.perf_counter() - t0, "attempt": aid,
            "committed": bool(stats.get("committed")),
            "peak_rss_mb": stats.get("peak_rss_mb"), "pid": os.getpid(), "host": platform.node()}


# --------------------------------------------------------------------------------------------
# the cluster
# --------------------------------------------------------------------------------------------
#: the most local worker processes --local-workers may start
MAX_LOCAL_WORKERS = 256
#: a Dask handshake frame larger than this is not one (it is a few hundred bytes: msgpack of a dict)
MAX_HANDSHAKE_BYTES = 1 << 20
DEFAULT_SCHEDULER_PORT = 8786


def check_cluster_options(scheduler=None, local_workers=None) -> None:
    """--scheduler / --local-workers checked before any work: not both; K an integer in
    1..MAX_LOCAL_WORKERS (0 is refused, not replaced by the default 2); ADDRESS a non-empty string
    that is a Dask scheduler (`probe_scheduler`, at most CONNECT_TIMEOUT_S)."""
    if scheduler is not None and local_workers is not None:
        raise SSMCInputError("give --scheduler or --local-workers, not both", field="--local-workers")
    if local_workers is not None and (isinstance(local_workers, bool) or not isinstance(local_workers, int)
                                      or not 1 <= local_workers <= MAX_LOCAL_WORKERS):
        raise SSMCInputError(f"must be a number of worker processes in 1..{MAX_LOCAL_WORKERS}, got "
                             f"{local_workers!r}", field="--local-workers")
    if scheduler is not None and (not isinstance(scheduler, str) or not scheduler.strip()):
        raise SSMCInputError(f"expected a scheduler address such as tcp://10.0.0.5:8786, got {scheduler!r}",
                             field="--scheduler")
    if scheduler is not None:
        probe_scheduler(scheduler)


def _recv_exact(sock, n: int, deadline: float, address: str, timeout_s: float) -> bytes:
    import socket
    buf = b""
    while len(buf) < n:
        left = deadline - time.monotonic()
        if left <= 0:
            raise socket.timeout
        sock.settimeout(left)
        chunk = sock.recv(n - len(buf))
        if not chunk:
            raise SSMCInputError(f"{address!r} closed the connection without a Dask handshake: not a Dask "
                                 "scheduler", field="--scheduler")
        buf += chunk
    return buf


def probe_scheduler(address: str, *, timeout_s: float = CONNECT_TIMEOUT_S) -> None:
    """Check, within `timeout_s` seconds in all, that a tcp:// (or scheme-less host:port) address is
    a Dask scheduler before distributed.Client is given it: a TCP connect, then the first frame of
    the handshake every Dask listener sends on accepting a connection (distributed.comm.tcp: a
    uint64 byte count, a uint64 frame count, then the frame sizes; a handshake is a few hundred
    bytes). An HTTP server (the dashboard port, 8787 by default) or any silent port sends nothing
    and times out; a peer that sends something else (an HTTP reply read as a byte count asked the
    client for 3.07 EiB) is refused. Raises SSMCInputError naming --scheduler. Other schemes
    (tls://, ws://, ...) are left to distributed.Client's own timeout."""
    import socket
    import struct
    from distributed.comm.addressing import parse_address, parse_host_port
    try:
        scheme, loc = parse_address(address)
        if scheme != "tcp":
            return
        host, port = parse_host_port(loc, default_port=DEFAULT_SCHEDULER_PORT)
    except (ValueError, TypeError) as exc:
        raise SSMCInputError(f"not a scheduler address ({exc}); expected e.g. tcp://10.0.0.5:8786",
                             field="--scheduler") from None
    deadline = time.monotonic() + timeout_s
    try:
        sock = socket.create_connection((host, int(port)), timeout=timeout_s)
    except (OSError, ValueError, OverflowError) as exc:
        raise SSMCInputError(f"cannot reach the Dask scheduler at {address!r} within {timeout_s:g} s "
                             f"({type(exc).__name__}: {exc})", field="--scheduler") from None
    with sock:
        try:
            head = _recv_exact(sock, 16, deadline, address, timeout_s)
            total, nframes = struct.unpack("=QQ", head)
            if not (1 <= nframes <= 64 and 8 + 8 * nframes <= total <= MAX_HANDSHAKE_BYTES):
                what = "an HTTP reply" if head.startswith(b"HTTP/") else f"first bytes {head[:16]!r}"
                raise SSMCInputError(f"{address!r} does not speak the Dask protocol ({what}, not a Dask "
                                     "handshake): not a Dask scheduler (a scheduler listens on port 8786 "
                                     "by default; 8787 is its dashboard)", field="--scheduler")
            sizes = struct.unpack(f"={nframes}Q", _recv_exact(sock, 8 * nframes, deadline, address, timeout_s))
            if total - 8 - 8 * nframes > sum(sizes):
                raise SSMCInputError(f"{address!r} does not speak the Dask protocol (inconsistent frame "
                                     "sizes): not a Dask scheduler", field="--scheduler")
        except (socket.timeout, TimeoutError):
            raise SSMCInputError(f"{address!r} accepted the connection but sent no Dask handshake within "
                                 f"{timeout_s:g} s: not a Dask scheduler (a silent port, or an HTTP server "
                                 "such as the Dask dashboard, port 8787 by default; the scheduler listens "
                                 "on 8786)", field="--scheduler") from None
        except OSError as exc:
            raise SSMCInputError(f"lost the connection to {address!r} during the Dask handshake "
                                 f"({type(exc).__name__}: {exc})", field="--scheduler") from None


def connect(scheduler=None, local_workers=None, *, stream=None):
    """(client, cluster or None). Unreachable scheduler, or an address that is not a Dask scheduler
    (`probe_scheduler`): SSMCInputError naming --scheduler within CONNECT_TIMEOUT_S."""
    distributed = require_distributed()
    stream = stream or sys.stderr
    check_cluster_options(scheduler, local_workers)      # a scheduler address is probed there
    if scheduler is not None:
        try:
            client = distributed.Client(scheduler, timeout=f"{CONNECT_TIMEOUT_S}s")
        except (OSError, TimeoutError, ValueError) as exc:
            raise SSMCInputError(f"cannot reach the Dask scheduler at {scheduler!r} within "
                                 f"{CONNECT_TIMEOUT_S} s ({type(exc).__name__}: {exc})", field="--scheduler") from None
        try:
            print(f"ssmc tiles: connected to scheduler {scheduler} "
                  f"({len(client.scheduler_info().get('workers', {}))} workers); dashboard {client.dashboard_link}",
                  file=stream, flush=True)
        except BaseException:
            close_cluster(client, None)
            raise
        return client, None
    k = 2 if local_workers is None else local_workers       # checked: 1..MAX_LOCAL_WORKERS
    cluster = distributed.LocalCluster(n_workers=k, threads_per_worker=1, processes=True,
                                       dashboard_address="127.0.0.1:0", host="127.0.0.1",
                                       silence_logs=40)
    client = None
    try:
        client = distributed.Client(cluster)
        print(f"ssmc tiles: local cluster of {k} workers; Dask dashboard {client.dashboard_link}",
              file=stream, flush=True)
    except BaseException:
        close_cluster(client, cluster)      # a LocalCluster left behind keeps the process alive
        raise
    return client, cluster


def close_cluster(client, cluster) -> None:
    """Close the client (None: none made) and then the local cluster (None: an external scheduler,
    left running), the cluster also where closing the client fails."""
    try:
        if client is not None:
            client.close()
    finally:
        if cluster is not None:
            cluster.close()


@contextlib.contextmanager
def dask_run(scheduler=None, local_workers=None, *, label: str, t0: float, stream=None):
    """Context for one job on a Dask cluster (run_tiled; cli.cmd_classify's `classify --tiles`):
    `connect` on entry; yields (client, written), `written` a dict the body fills with the published
    {name: Path}. On exit the client and any local cluster are closed on every path, an error or
    Ctrl-C included (a LocalCluster left behind kept the bpy 4.5 test process alive: tests/conftest.py);
    after a body that finished, one line "<label>: wrote <paths> in <s> s" (s: seconds since `t0`, a
    time.perf_counter() value)."""
    stream = stream or sys.stderr
    client, cluster = connect(scheduler, local_workers, stream=stream)
    written: dict = {}
    try:
        yield client, written
    finally:
        close_cluster(client, cluster)
    print(f"{label}: wrote {', '.join(str(p) for p in written.values())} in "
          f"{time.perf_counter() - t0:.1f} s", file=stream, flush=True)


def run_tiled(scene_path, out, tiles, *, scheduler=None, local_workers=None, overrides=None,
              stream=None, max_dem_samples=None, runner: str = TILE_RUNNER, max_pixels=None, tilers=()) -> dict:
    """The tiled `render`: plan, tasks on the cluster, mosaic; returns the published paths.
    `max_dem_samples`: DEM samples any one process may hold (the planner's scan bands and every
    tile's window; default core.terrain.rasters.MAX_SAMPLES). `runner`: the module each tile's subprocess
    runs (`python -m runner SPEC_JSON`; default core.render.rendermethods.TILE_RUNNER, the Blender layer's
    executor of one tile). `tilers`: other tilers, the first whose `applies(scene)` is true plans and
    runs the tiles instead (`plan(scene, grid, max_dem_samples=) -> (Plan, shared)`, `spec(plan, tile,
    scene_path, overrides, tiles_dir) -> dict`, `task(spec, shared) -> dict`, `shared` sent to every
    worker once): core.scale.rastertiles.TILERS, the raster method's tiles, which the command line passes
    (this module does not import it: rastertiles builds on it). `max_pixels`: the in-memory mosaic's
    limit (default core.files.outputs.RENDER_BUDGET's pixels; `mosaic_outputs`). What the mosaic will
    write is decided (and a set that can write no image refused, exit 2) before the first tile."""
    from ..files.atomic import output_run
    from ..render.scene import load_scene
    stream = stream or sys.stderr
    require_distributed()
    grid = parse_tiles(tiles)
    check_cluster_options(scheduler, local_workers)
    from ..files.atomic import check_output_dir
    out = check_output_dir(out)                  # before any work: not below a file, no dangling link
    ov = json.loads(json.dumps(overrides or {}))
    ov_full = json.loads(json.dumps(ov))
    ov_full.setdefault("render", {})["allow_large"] = True    # the whole image: budgeted per tile
    allow = bool((ov.get("render") or {}).get("allow_large", False))
    sc = load_scene(scene_path, overrides=ov_full)
    from ..files.outputs import check_scene_outputs_spare_inputs
    check_scene_outputs_spare_inputs(sc, out)    # before any work: no output replaces an input
    if not allow:
        sc.data["render"]["allow_large"] = False
    t0 = time.perf_counter()
    tiler = next((tl for tl in tilers if tl.applies(sc)), None)
    shared = None
    if tiler is not None:                        # e.g. core.scale.rastertiles: the raster method, no Blender
        plan, shared = tiler.plan(sc, grid, max_dem_samples=max_dem_samples)
    else:
        plan = plan_tiles(sc, grid, max_dem_samples=max_dem_samples)
    sc.data["render"]["allow_large"] = allow
    mosaic_outputs(plan, sc, max_pixels=max_pixels)    # before any tile: a mosaic that can write no image
    print(f"ssmc tiles: {plan.grid[0]}x{plan.grid[1]} tiles of {plan.tile_px[0]}x{plan.tile_px[1]} px "
          f"(image {plan.image_px[0]}x{plan.image_px[1]} px at {plan.gsd_m:.4g} m), halo {plan.halo_m:.1f} m "
          f"(shadow {plan.halo_parts['shadow_m']:.1f} m, sky search {plan.sky_distance_m:.1f} m)",
          file=stream, flush=True)
    with dask_run(scheduler, local_workers, label="ssmc tiles", t0=t0, stream=stream) as (client, written):
        with output_run(out, what="tiled render") as run:
            tiles_dir = out / TILES_DIR
            tiles_dir.mkdir(exist_ok=True)
            from ..files.atomic import cleanup_stale_temps
            cleanup_stale_temps(tiles_dir)          # attempts of dead tile processes on this host
            attempts = run.dir / "attempts"      # this run's attempt marks: inside its private run folder,
            attempts.mkdir()                     # removed with it on every path
            if tiler is not None:
                specs = {t.key: dict(tiler.spec(plan, t, scene_path, ov, tiles_dir),
                                     attempts_dir=str(attempts.resolve())) for t in plan.tiles}
            else:
                specs = {t.key: dict(tile_spec(plan, t, scene_path, ov, tiles_dir), attempts_dir=str(attempts.resolve()),
                                     runner=runner)
                         for t in plan.tiles}
            done0 = [t.key for t in plan.tiles if tile_done(tiles_dir, t.key)]
            todo = [t for t in plan.tiles if t.key not in done0]
            log = ProgressLog(tiles_dir)
            prog = {"run": log.name, "earlier_runs": log.earlier, "total": len(plan.tiles), "done": len(done0),
                    "skipped": len(done0), "failed_attempts": 0, "duplicate_successes": 0, "status": "running", "started_utc": _utc(),
                    "eta_s": None if todo else 0.0, "dashboard": client.dashboard_link, "tiles": {}}
            for k in done0:
                prog["tiles"][k] = {"status": "done (earlier run)"}
            print(f"ssmc tiles: {len(done0)} of {len(plan.tiles)} tiles done already; {len(todo)} to render",
                  file=stream, flush=True)
            log.write(prog)
            import distributed
            if tiler is not None:                # its shared data (the area's horizons): sent to every worker once
                fut_shared = client.scatter(shared, broadcast=True) if todo else None
                futs = [client.submit(tiler.task, specs[t.key], fut_shared, key=t.key, retries=TASK_RETRIES,
                                      pure=False) for t in todo]
            else:
                futs = [client.submit(run_tile, specs[t.key], key=t.key, retries=TASK_RETRIES, pure=False)
                        for t in todo]
            t_start = time.perf_counter()
            n_new = 0
            for fut in distributed.as_completed(futs):
                try:
                    res = fut.result()
                except Exception as exc:
                    for f in futs:
                        f.cancel()
                    rest = [t for t in todo if t.key not in prog["tiles"]]     # results not collected
                    n_rest = sum(count_attempts(attempts, t.key) for t in rest)
                    prog.update(status="failed", failed_utc=_utc(), error=str(exc)[:500],
                                failed_attempts=prog["failed_attempts"] + n_rest
                                - sum(1 for t in rest if tile_done(tiles_dir, t.key)))
                    log.write(prog)              # the history keeps the failed run and its attempts
                    raise RuntimeError(f"tile task {fut.key} failed after {TASK_RETRIES} retries: {exc}") from exc
                n_new += 1
                prog["done"] += 1
                el = time.perf_counter() - t_start
                left = len(todo) - n_new
                prog["eta_s"] = round(el / n_new * left, 1)
                ta = tile_attempts(tiles_dir, attempts, res["key"])    # exactly one successful attempt used
                prog["tiles"][res["key"]] = {"status": "done", "seconds": round(res["seconds"], 2),
                                             "peak_rss_mb": res["peak_rss_mb"], "worker_pid": res["pid"],
                                             "attempts": ta["attempts"], "attempt_used": ta["used"],
                                             "duplicate_successes": len(ta["duplicate"])}
                prog["failed_attempts"] += len(ta["failed"])
                prog["duplicate_successes"] += len(ta["duplicate"])
                log.write(prog)
                print(f"ssmc tiles: {prog['done']}/{prog['total']} done, ETA {prog['eta_s']:.0f} s"
                      + (f", {prog['failed_attempts']} failed attempt(s) retried" if prog["failed_attempts"] else "")
                      + (f", {prog['duplicate_successes']} duplicate success(es) not used"
                         if prog["duplicate_successes"] else ""),
                      file=stream, flush=True)
            if len({t.key for t in plan.tiles if tile_done(tiles_dir, t.key)}) != len(plan.tiles):
                raise RuntimeError("not every tile is done after the job")
            # the attempt folders of this job's killed writers (a raster tile's worker process, a Cycles
            # tile's bpy process): uncommitted, never a tile; removed before the mosaic is published
            # (was: left in OUT/tiles until the next job's start)
            cleanup_stale_temps(tiles_dir)
            prog["status"] = "done"
            prog["finished_utc"] = _utc()
            prog["seconds"] = round(time.perf_counter() - t0, 2)
            paths = write_mosaic(run, out, plan, sc, tiles_dir, prog, stream=stream, max_pixels=max_pixels)
            log.write(prog)
        written.update(paths)
    return paths


class ProgressLog:
    """The progress of one run of a tiled job: `tiles/progress/run-NNNN-<UTC>-<pid>.json`, created
    exclusively by this run (NNNN = 1 + the runs before it, under OUT's lock) and rewritten atomically
    by it only; the files of earlier runs are read (their names listed) and never written, so a
    re-run adds to the history instead of replacing it."""

    def __init__(self, tiles_dir):
        self.dir = Path(tiles_dir) / PROGRESS_DIR
        self.dir.mkdir(exist_ok=True)
        self.earlier = sorted(p.name for p in self.dir.iterdir() if re.fullmatch(r"run-\d{4,}-.+\.json", p.name))
        n = 1 + max((int(x.split("-")[1]) for x in self.earlier), default=0)
        import datetime as dt
        stamp = dt.datetime.now(dt.timezone.utc).strftime("%Y%m%dT%H%M%SZ")
        self.name = f"run-{n:04d}-{stamp}-{os.getpid()}.json"
        self.path = self.dir / self.name
        with open(self.path, "x", encoding="utf-8") as f:      # never an earlier run's file
            f.write("{}\n")

    def write(self, prog: dict) -> None:
        from ..files.atomic import atomic_write_json
        atomic_write_json(self.path, prog)


#: the file in a committed tile folder naming the attempt that made it ({"attempt": id})
TILE_ATTEMPT_FILE = "attempt.json"
#: outcomes of an attempt (`record_outcome`)
OUTCOMES = ("committed", "duplicate", "failed")
_ATTEMPT_RE = re.compile(r"(?P<key>.+)\.(?P<pid>\d+)\.(?P<ns>\d+)")


def mark_attempt(spec: dict) -> str:
    """One attempt of a tile's task starts: an empty file `<key>.<pid>.<ns>` (the attempt id) in the
    job run's attempt folder (spec["attempts_dir"]), made by this worker process; returns the id.
    `count_attempts` counts them, `tile_attempts` sorts them by outcome."""
    aid = f"{spec['key']}.{os.getpid()}.{time.time_ns()}"
    d = spec.get("attempts_dir")
    if d:
        with open(Path(d) / aid, "x"):
            pass
    return aid


def record_outcome(spec: dict, attempt_id: str, outcome: str) -> None:
    """The attempt `attempt_id` ended with `outcome` (OUTCOMES): an empty file `<id>.<outcome>` next
    to its start mark (a killed worker's attempt has none)."""
    if outcome not in OUTCOMES:
        raise ValueError(f"outcome {outcome!r} is not one of {OUTCOMES}")
    d = spec.get("attempts_dir")
    if d:
        with open(Path(d) / f"{attempt_id}.{outcome}", "x"):
            pass


def _attempt_ids(attempts_dir, key) -> list:
    return sorted(p.name for p in Path(attempts_dir).iterdir()
                  if (m := _ATTEMPT_RE.fullmatch(p.name)) and m["key"] == key)


def count_attempts(attempts_dir, key) -> int:
    """Attempts of the tile `key` started in this run (a killed worker's, a failed subprocess's, a
    duplicate success's and the one that committed the tile)."""
    return len(_attempt_ids(attempts_dir, key))


def tile_attempts(tiles_dir, attempts_dir, key) -> dict:
    """This run's attempts of a tile done in this run, by outcome: the attempt whose folder is the
    tile (`used`: its TILE_ATTEMPT_FILE, which must be one of this run's attempts, and the only one
    recorded as committed), the `duplicate` successes (rendered the tile again after it was
    committed: reported, not used, not failed) and the `failed` ones (a failed subprocess, or a start
    with no outcome that is not the used one: a killed worker's). Raises RuntimeError where the
    mosaic could not use exactly one successful attempt of this run."""
    ids = _attempt_ids(attempts_dir, key)
    d = Path(attempts_dir)
    by = {o: [a for a in ids if (d / f"{a}.{o}").exists()] for o in OUTCOMES}
    f = Path(tiles_dir) / key / TILE_ATTEMPT_FILE
    try:
        used = json.loads(f.read_text(encoding="utf-8"))["attempt"]
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise RuntimeError(f"tile {key}: {f} does not name the attempt that made it ({exc})") from exc
    if used not in ids:
        raise RuntimeError(f"tile {key}: its folder was made by attempt {used!r}, not one of this run's {ids}")
    if len(by["committed"]) > 1 or (by["committed"] and by["committed"] != [used]):
        raise RuntimeError(f"tile {key}: attempts {by['committed']} each recorded committing the tile "
                           f"(its folder names {used!r})")
    if used in by["failed"] or used in by["duplicate"]:
        raise RuntimeError(f"tile {key}: attempt {used!r} made the tile folder but recorded another outcome")
    failed = [a for a in ids if a != used and a not in by["duplicate"]]
    return {"attempts": len(ids), "used": used, "duplicate": by["duplicate"], "failed": failed}


def _utc():
    import datetime as dt
    return dt.datetime.now(dt.timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ")


# --------------------------------------------------------------------------------------------
# the mosaic
# --------------------------------------------------------------------------------------------
def _tile_channels(tiles_dir, tile):
    from ..files.outputs import read_exr
    d = Path(tiles_dir) / tile.key
    meta = json.loads((d / "render.json").read_text(encoding="utf-8"))
    ch, _h, _m = read_exr(d / meta["files"]["exr"])
    return ch, meta


def _mosaic_meta(meta0, plan, sc, prog, tif_name):
    from ..render.scene import scene_block
    meta = dict(meta0)
    meta["created_utc"] = _utc()
    meta["scene"] = scene_block(sc)
    geo = dict(meta0["geometry"])
    geo.update({"resolution_px": list(plan.image_px), "gsd_m": plan.gsd_m, "target_m": [*plan.centre_m, None]})
    for k in ("location_m", "frame_px", "region_px", "rendered_px", "kept_window_px"):   # tile 0's own
        geo.pop(k, None)
    meta["geometry"] = geo
    meta["tiled"] = {"plan": plan.to_dict(), "progress": prog, "geotiff": tif_name,
                     "engine": "dask.distributed", "tile_method": meta0["render"].get("method"),
                     "note": ("each tile: one task of core.scale.rastertiles (the raster method on the tile's "
                              "DEM window + halo, with the whole area's horizons; no Blender)"
                              if plan.method == "raster" else
                              "each tile: one bpy subprocess (blender.tile_render); its camera frames the "
                              "tile's pixels of this image; terrain = DEM window + halo (docs/scaleout.md)")}
    meta["render"] = dict(meta0["render"], passes=[{"tiles": len(plan.tiles)}])
    return meta


def mosaic_outputs(plan: Plan, sc, *, max_pixels=None) -> dict:
    """The one rule of what a tiled render's mosaic writes, for both the in-memory and the streamed
    mosaic (`write_mosaic` follows it; `run_tiled` calls it before the first tile renders, so a set
    that can write no image is refused, exit 2, with nothing written). The scene's `[output]
    products` as an untiled render has them (core.files.outputs.write_outputs): the EXR and the
    preview when named; the radiance COG when "cog" is named and the DEM's CRS can be recorded
    (`plan_georef`: an EPSG code, or a DEM that states none, "LOCAL"); the ENVI cube when "envi" is
    named and there are at least core.files.cog.ENVI_MIN_BANDS bands. Over `max_pixels` (default
    core.files.outputs.RENDER_BUDGET's) the mosaic is streamed and can write only the GeoTIFF: the
    products named that it cannot write are listed in `not_written` with the reason. Returns
    {"streamed", "products" (written, PRODUCTS order), "not_written" {product: why}, "georef",
    "reason"}; SSMCInputError where no image would be written: naming the DEM file and its CRS where
    the CRS is what stops the COG, else [output] products."""
    from ..files.outputs import RENDER_BUDGET, products_rule
    W, H = plan.image_px
    limit = int(max_pixels or RENDER_BUDGET["pixels"])
    georef = plan_georef(plan)
    crs_why = None if georef is not None else (
        f"the DEM's CRS {_crs_label(plan.dem.crs)} has no EPSG code, which the COG's GeoKeys and the STAC "
        "Item's proj:code record")
    reason = (f"the mosaic's pixel grid {W} x {H} px of {plan.gsd_m:g} m in {_crs_label(plan.dem.crs)}"
              if georef is not None else crs_why + ": no GeoTIFF")
    streamed = W * H > limit
    rule = products_rule(sc, nbands=len(sc["sensor"]["resolved_bands"]), cog_why=crs_why,
                         crs_file=None if crs_why is None else plan.dem.path,
                         streamed_why=(f"{W} x {H} px is over the {limit:,} px an in-memory mosaic may hold: only "
                                       "the GeoTIFF is streamed (every channel is in the tiles' EXRs)"
                                       if streamed else None),
                         what=f"this tiled render ({'streamed mosaic' if streamed else 'mosaic'})",
                         exr_hint=f" under {limit:,} px" if streamed else "",
                         products_hint=" (add 'cog')" if streamed else "")
    return {"streamed": streamed, "products": rule["products"], "not_written": rule["not_written"],
            "georef": georef, "reason": reason}


def _crs_label(crs) -> str:
    from ..files.cog import crs_name
    return crs_name(crs)


def write_mosaic(run, out, plan: Plan, sc, tiles_dir, prog, *, stream=None, max_pixels=None) -> dict:
    """Stitch the tiles into `out`, published as one set (render.json last), writing what
    `mosaic_outputs` decides from [output] products. An image of at most `max_pixels`
    (core.files.outputs.RENDER_BUDGET's) is assembled in memory: every EXR channel, the render's GIS
    outputs (core.files.outputs.write_gis: the radiance Cloud-Optimised GeoTIFF of core.files.cog in
    the DEM's CRS, the ENVI cube for many bands, the STAC Item), preview and render.json. A larger
    one: the GeoTIFF streamed tile row by tile row (`write_geotiff_streamed`: memory two rows of
    tiles, 2x overviews as reduced-resolution IFDs), its STAC Item and render.json."""
    from ..files.outputs import RENDER_BUDGET, preview_srgb, write_outputs
    W, H = plan.image_px
    rule = mosaic_outputs(plan, sc, max_pixels=max_pixels)
    first_ch, meta0 = _tile_channels(tiles_dir, plan.tiles[0])
    names = sorted(first_ch)
    band_names = [b["name"] for b in meta0["bands"]]
    tif_name = Path(sc["output"]["exr"]).stem + ".tif"
    if rule["streamed"]:
        write_geotiff_streamed(run.staging / tif_name, plan, tiles_dir, band_names, bands=meta0["bands"],
                               workdir=run.dir)
        meta = _mosaic_meta(meta0, plan, sc, prog, tif_name)
        meta["files"] = {"geotiff": tif_name, "json": sc["output"]["json"]}
        meta["products"] = rule["products"]
        meta["products_not_written"] = rule["not_written"]
        meta["gis"] = {"reason": rule["reason"], "georef": rule["georef"].to_dict(), "written": ["geotiff", "stac"]}
        meta["tiled"]["mosaic"] = (f"{W} x {H} px is over the {max_pixels or RENDER_BUDGET['pixels']:,} px an "
                                   "in-memory mosaic may hold: GeoTIFF only (streamed by windows, with "
                                   "2x overviews as reduced-resolution IFDs); "
                                   "every channel is in the tiles' EXRs")
        from ..files.stac import item, item_name
        stac_name = item_name(sc["output"]["json"])
        meta["files"]["stac"] = stac_name
        doc = item(item_id=f"{meta['scene'].get('name', 'render')}-{str(meta['scene'].get('hash', ''))[:12]}",
                   assets={"geotiff": {"href": tif_name, "roles": ["data"], "bands": True, "georef": True,
                                       "type": "image/tiff; application=geotiff",
                                       "title": "at-sensor spectral radiance (GeoTIFF, streamed: overviews as "
                                                "reduced-resolution IFDs)"},
                           "json": {"href": sc["output"]["json"], "roles": ["metadata"], "title": "render.json"}},
                   georef=rule["georef"], bands=meta["bands"], datetime_utc=_sun_time(sc),
                   created_utc=meta.get("created_utc"), scene=meta["scene"],
                   version=meta["versions"]["ssmc_addon"], fmt=meta.get("format"),
                   properties={"ssmc:gis": rule["reason"]})
        (run.staging / stac_name).write_text(json.dumps(doc, indent=2, allow_nan=False) + "\n", encoding="utf-8")
        (run.staging / sc["output"]["json"]).write_text(json.dumps(meta, indent=2, sort_keys=True, allow_nan=False)
                                                        + "\n", encoding="utf-8")
        pub = run.publish([tif_name, stac_name, sc["output"]["json"]])
        return {"json": pub[sc["output"]["json"]], "geotiff": pub[tif_name], "stac": pub[stac_name]}
    mosaic = {n: np.empty((H, W), dtype=first_ch[n].dtype) for n in names}
    for t in plan.tiles:
        ch, _meta = (first_ch, meta0) if t is plan.tiles[0] else _tile_channels(tiles_dir, t)
        c0, r0, w, h = t.px
        for n in names:
            mosaic[n][r0:r0 + h, c0:c0 + w] = ch[n]
    radiance = np.stack([mosaic[f"radiance.{b}"] for b in band_names], axis=-1)
    layers = {n: a for n, a in mosaic.items() if not n.startswith(("radiance.", "dn."))}
    dn = None
    if any(n.startswith("dn.") for n in names):
        dn = np.stack([mosaic[f"dn.{b}"] for b in band_names], axis=-1)
    # [output] products (mosaic_outputs), as core.render.renderrun.finish: the mosaic's EXR and preview
    # only when asked for (each tile wrote its own EXR whatever products says: the mosaic is read from them)
    products = rule["products"]
    meta = _mosaic_meta(meta0, plan, sc, prog, tif_name)
    meta["products_not_written"] = rule["not_written"]
    rgb8 = None
    if "preview" in products:          # colour-science is imported only here
        white = np.array([b["direct_w_m2_um"] for b in meta0["bands"]]) / math.pi
        centers = np.array([b["center_um"] for b in meta0["bands"]])
        rgb8, how = preview_srgb(radiance, centers, white, exposure_ev=sc["output"]["preview_exposure_ev"])
        meta["preview"] = {"method": how, "exposure_ev": sc["output"]["preview_exposure_ev"]}
    else:
        meta["preview"] = {"method": "not written ([output] products has no 'preview')",
                           "exposure_ev": sc["output"]["preview_exposure_ev"]}
    if "exr" not in products:          # the EXR's channels besides the radiance: none to write
        layers = {}
    files = {"exr": sc["output"]["exr"], "json": sc["output"]["json"], "preview": sc["output"]["preview"]}
    paths = write_outputs(out, files, radiance=radiance, band_names=band_names, layers=layers, metadata=meta,
                          preview_rgb8=rgb8, dn=dn, run=run, products=products,
                          exr_compression=sc["output"].get("exr_compression", "piz"), threads=sc["render"].get("threads", 1),
                          gis={"georef": rule["georef"], "datetime_utc": _sun_time(sc), "reason": rule["reason"],
                               "cog_compression": sc["output"].get("cog_compression", "deflate")})
    return paths


def _sun_time(sc):
    from ..files.stac import rfc3339
    return rfc3339(sc["sun"].get("time_utc"))


def plan_georef(plan: Plan):
    """core.files.cog.Georef of the mosaic's pixel grid (nadir orthographic) in the DEM's CRS; None when the
    CRS has no EPSG code (a DEM in local metres)."""
    from ..files.cog import Georef, crs_epsg
    info = plan.dem
    W, H = plan.image_px
    u = info.unit_m
    epsg, stated = crs_epsg(info.crs)
    if not stated:
        return None
    return Georef(crs="LOCAL" if epsg is None else f"EPSG:{epsg}", epsg=epsg, geographic=False,
                  x_ul=info.origin_src[0] + (plan.centre_m[0] - W * plan.gsd_m / 2.0) / u,
                  y_ul=info.origin_src[1] + (plan.centre_m[1] + H * plan.gsd_m / 2.0) / u,
                  sx=plan.gsd_m / u, sy=plan.gsd_m / u, shape=(H, W), mode="image_grid",
                  note="the mosaic's own pixel grid (nadir orthographic): values = the EXR's",
                  linear_unit=_linear_unit_code(u))


def _linear_unit_code(unit_m: float) -> int:
    """The GeoTIFF ProjLinearUnitsGeoKey of a CRS unit of `unit_m` metres (9001 metre, 9002 foot,
    9003 US survey foot), as core.terrain.rasters reads them."""
    from ..terrain.rasters import _LINEAR_UNITS_M
    return min(_LINEAR_UNITS_M, key=lambda k: abs(_LINEAR_UNITS_M[k] - float(unit_m)))


def _geotiff_georef(plan: Plan, band_names, bands=None):
    """GeoTIFF tags of the streamed mosaic: plan_georef's grid and EPSG code (the COG's; a DEM whose
    CRS has none is refused before any tile by mosaic_outputs), GDAL_NODATA nan, GDAL_METADATA."""
    from ..terrain.rasters import geotiff_tags
    g = plan_georef(plan)
    if g is None:
        raise SSMCInputError(f"the DEM's CRS {_crs_label(plan.dem.crs)} has no EPSG code: no GeoTIFF",
                             file=plan.dem.path, entry="[terrain] dem", field="crs")
    tags = geotiff_tags(x_ul=g.x_ul, y_ul=g.y_ul, sx=g.sx, sy=g.sy, epsg=g.epsg, nodata="nan",
                        linear_unit=g.linear_unit)
    if bands:                 # band descriptions, unit and wavelengths as core.files.cog's COG has them
        from ..files.cog import gdal_metadata
        from ..files.outputs import RADIANCE_UNIT
        tags.append((42112, "s", 0, gdal_metadata(bands, RADIANCE_UNIT), True))
    desc = json.dumps({"bands": band_names, "unit": "W m^-2 sr^-1 um^-1", "quantity": "at-sensor radiance"})
    return tags, desc


def _block_mean2(a: np.ndarray) -> np.ndarray:
    """2 x 2 block mean of the finite values of (h, w, nb) (NaN where a block has none); an odd last
    row / column is dropped (as the in-memory mosaic's overviews)."""
    hh, ww = a.shape[0] // 2 * 2, a.shape[1] // 2 * 2
    b = a[:hh, :ww].reshape(hh // 2, 2, ww // 2, 2, -1)
    ok = np.isfinite(b)
    n = ok.sum(axis=(1, 3))
    s = np.where(ok, b, 0.0).sum(axis=(1, 3), dtype=np.float64)
    return np.where(n > 0, s / np.maximum(n, 1), np.nan).astype(np.float32)


def overview_shapes(H: int, W: int, tile: int = GEOTIFF_TILE) -> list:
    """(h, w) of each 2x overview level below (H, W): halved (floor) while the level is larger than
    one tile and at least 2 px a side."""
    out, h, w = [], H, W
    while max(h, w) > tile and min(h, w) >= 2:
        h, w = h // 2, w // 2
        out.append((h, w))
    return out


def write_geotiff_streamed(path, plan: Plan, tiles_dir, band_names, *, bands=None, workdir=None):
    """The radiance GeoTIFF of a mosaic over the in-memory limit (band descriptions from `bands`,
    render.json's) written from the tiles' EXRs by windows: full
    resolution one 256-row band at a time (at most the render tiles of two tile rows in memory),
    then its 2x block-mean overviews as reduced-resolution IFDs (NewSubfileType 1: GDAL's internal
    overviews), each computed from the level above one 256-row band at a time. The levels below full
    resolution are spilled to float32 memory maps (1/3 of the image's bytes in all) as the full
    resolution streams past: memory is bounded by the bands and the tile rows, not the image. The
    spill files live in a private pid-tagged folder (core.files.atomic.private_tempdir) made inside
    `workdir` (default: the output's folder), removed with them on every exit path: a file the
    user keeps there (an overview-1.npy) is never opened. Written by core.files.cog.write_tiff_streamed."""
    from ..files.atomic import private_tempdir
    workdir = Path(workdir) if workdir is not None else Path(path).parent
    with private_tempdir(".ssmc-overviews.", dir=workdir) as spill:
        _write_geotiff_streamed(path, plan, tiles_dir, band_names, bands, spill)


def _write_geotiff_streamed(path, plan, tiles_dir, band_names, bands, workdir):
    from ..files.cog import write_tiff_streamed
    W, H = plan.image_px
    nb = len(band_names)
    T = GEOTIFF_TILE
    w, h = plan.tile_px
    N = plan.grid[0]
    rows = {}
    shapes = overview_shapes(H, W)
    maps = [np.lib.format.open_memmap(workdir / f"overview-{k + 1}.npy", mode="w+", dtype=np.float32,
                                      shape=(sh[0], sh[1], nb)) for k, sh in enumerate(shapes)]

    def strip(iy):
        if iy not in rows:
            a = np.empty((h, W, nb), np.float32)
            for t in plan.tiles[iy * N:(iy + 1) * N]:
                ch, _meta = _tile_channels(tiles_dir, t)
                c0 = t.px[0]
                for k, b in enumerate(band_names):
                    a[:, c0:c0 + w, k] = ch[f"radiance.{b}"]
            rows[iy] = a
        return rows[iy]

    def tiles_of(band, width):
        for c0 in range(0, width, T):
            seg = np.full((T, T, nb), np.nan, np.float32)
            blk = band[:, c0:c0 + T]
            seg[:blk.shape[0], :blk.shape[1]] = blk
            yield seg

    def level0():
        for r0 in range(0, H, T):
            r1 = min(H, r0 + T)
            band = np.full((r1 - r0, W, nb), np.nan, np.float32)
            for iy in range(r0 // h, (r1 - 1) // h + 1):
                s_ = strip(iy)
                a0, a1 = max(r0, iy * h), min(r1, (iy + 1) * h)
                band[a0 - r0:a1 - r0] = s_[a0 - iy * h:a1 - iy * h]
            for iy in [k for k in rows if (k + 1) * h <= r1]:
                del rows[iy]                      # tile rows above the next band: done
            if maps:                              # rows r0/2 .. of the first overview (T is even)
                m = _block_mean2(band)
                q0 = r0 // 2
                q1 = min(maps[0].shape[0], q0 + m.shape[0])
                maps[0][q0:q1] = m[:q1 - q0, :maps[0].shape[1]]
            yield from tiles_of(band, W)

    def level(k):                                 # overview k (1-based) from its memory map
        src = maps[k - 1]
        for r0 in range(0, src.shape[0], T):
            band = np.asarray(src[r0:r0 + T])
            if k < len(maps):                     # and the next one from these rows
                m = _block_mean2(band)
                q0 = r0 // 2
                q1 = min(maps[k].shape[0], q0 + m.shape[0])
                maps[k][q0:q1] = m[:q1 - q0, :maps[k].shape[1]]
            yield from tiles_of(band, src.shape[1])
    tags, desc = _geotiff_georef(plan, band_names, bands)
    try:
        write_tiff_streamed(path, [((H, W), level0())] + [(sh, level(k)) for k, sh in enumerate(shapes, start=1)],
                            dtype=np.float32, samples=nb, tile=T, extratags=tags, description=desc)
    finally:
        names = [m.filename for m in maps]
        maps.clear()
        for name in names:                        # this run's own spill files
            Path(name).unlink(missing_ok=True)

