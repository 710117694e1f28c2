"""GIS rasters of a render (bpy-free, issue #29 items 2-3): Cloud-Optimised GeoTIFF, ENVI cube, the
georeference of an orthographic image.

`write_cog(path, planes, georef, ...)`: one float32 (or unsigned integer) band per sensor band, in the
DEM's CRS, written by this module's own TIFF writer in GDAL's COG layout (what rio-cogeo's and GDAL's
validators check): the header, then every IFD (full resolution first, then each 2x overview as a
following IFD with NewSubfileType = 1, smallest last), then the tile data of the smallest overview
first and of the full resolution last; 256 x 256 tiles, DEFLATE (level 1, libdeflate), bands as separate
planes (PlanarConfiguration 2, GDAL's INTERLEAVE=BAND: one band's tile is 256 KiB however many bands
the sensor has); overviews down to one tile (NaN-aware 2x2 mean for float, every second sample for
integers); classic TIFF below 4 GiB, BigTIFF above. Tags: ModelPixelScale + ModelTiepoint +
GeoKeyDirectory (core.terrain.rasters.geotiff_tags), GDAL_NODATA, GDAL_METADATA (per band: DESCRIPTION
"name: centre C um, FWHM F um", UNITTYPE, wavelength / fwhm / wavelength_units (ENVI's names, which
GDAL shows in the band metadata), and GDAL's IMAGERY-domain CENTRAL_WAVELENGTH_UM / FWHM_UM).

`write_envi(path_img, planes, georef, ...)`: the same cube as ENVI Standard band-sequential raw
(.img, little-endian) and its text header (.hdr: wavelength, fwhm, wavelength units, band names,
data ignore value, map info and the CRS's WKT as coordinate system string), for ENVI, SPy and QGIS.

`ortho_georef(dem, cam_info) -> (Georef | None, reason)`: where the image's pixels lie in the DEM's CRS.
- projected DEM, nadir orthographic camera: the image's own pixel grid (pixel = gsd_m, north up) in
  the DEM's CRS; the GeoTIFF's values are the EXR's.
- geographic DEM (lon/lat: the mesh is in a local transverse Mercator frame, so the image grid is not
  a lon/lat grid): the DEM's own grid (its CRS and transform), each cell taking the image pixel that
  contains the cell centre's local position (nearest; NaN outside the image) -- the orthorectified
  image on the DEM grid, as `classify` writes its maps.
- a DEM that states no CRS ("LOCAL ..."): the image grid in its local metres, no CRS keys.
- off-nadir orthographic camera (projected or geographic DEM): the DEM's own grid, orthorectified by
  the render's seen surface points (`seen_cells`: each cell the pixel whose seen point is nearest its
  centre; NaN where no pixel sees the cell: hidden by relief or outside the image; the covered
  fraction in render.json "gis").
- no GeoTIFF (reason recorded in render.json "gis"): a perspective view (pixels are not a map), the
  flat plane, a DEM whose CRS has no EPSG code.
"""
from __future__ import annotations

import re
import struct
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from xml.sax.saxutils import escape

import numpy as np

from ...errors import SSMCInputError

TILE = 256
DEFLATE_LEVEL = 1
#: [output] cog_compression -> (TIFF Compression tag, level): lossless both. DEFLATE (the default:
#: every GeoTIFF reader) or ZSTD (GDAL >= 2.3, libtiff >= 4.0.10): on a 2048^2 px 10-band radiance
#: COG level 1 of each gives the same ratio (1.13) and ZSTD takes 0.15 CPU-s against DEFLATE's 1.16
#: (the codecs alone; the whole write_cog with overviews 0.46-0.58 against 1.70-1.84; docs/scaleout.md
#: "The raster pipeline per tile")
COG_COMPRESSION = {"deflate": (8, DEFLATE_LEVEL), "zstd": (50000, 1)}
#: renders with more bands than this also get an ENVI cube (the multispectral preset has 10)
ENVI_MIN_BANDS = 11
COG_MEDIA_TYPE = "image/tiff; application=geotiff; profile=cloud-optimized"


@dataclass
class Georef:
    """A north-up raster grid in a CRS: upper-left CORNER (x_ul, y_ul) and pixel sizes (sx, sy) > 0 in
    the CRS's units; shape (H, W); epsg None: a DEM that states no CRS (crs "LOCAL", metres). `index`: None (the image's own grid) or (rows, cols, inside) arrays
    of shape (H, W) picking each cell's image pixel (the DEM-grid mode)."""
    crs: str
    epsg: int
    geographic: bool
    x_ul: float
    y_ul: float
    sx: float
    sy: float
    shape: tuple
    mode: str
    note: str
    linear_unit: int = 9001
    index: tuple | None = field(default=None, repr=False)

    @property
    def transform(self) -> list:
        """GDAL / rasterio affine (a, b, c, d, e, f): x = a col + b row + c, y = d col + e row + f."""
        return [self.sx, 0.0, self.x_ul, 0.0, -self.sy, self.y_ul]

    def sample(self, planes: np.ndarray, fill) -> np.ndarray:
        """(nb, H, W) planes on this grid from the image's (nb, h, w) planes."""
        if self.index is None:
            return planes
        rows, cols, inside = self.index
        out = planes[:, rows, cols]
        out[:, ~inside] = fill
        return out

    def to_dict(self) -> dict:
        return {"crs": self.crs, "epsg": self.epsg, "geographic": self.geographic, "mode": self.mode,
                "shape": list(self.shape), "transform": self.transform,
                "transform_note": "GDAL order (a, b, c, d, e, f): x = a col + b row + c, y = d col + e row + f, "
                                  "(col, row) = (0, 0) the upper-left corner; CRS units",
                "note": self.note}


def epsg_of(crs) -> int | None:
    """The EPSG code of a CRS name ("EPSG:32616", a WKT PROJ reads), else None."""
    m = re.fullmatch(r"\s*EPSG:(\d+)\s*", str(crs), flags=re.I)
    if m:
        return int(m.group(1))
    try:
        import pyproj
        return pyproj.CRS.from_user_input(str(crs)).to_epsg()
    except Exception:
        return None


def geotiff_epsg(georef: dict, *, file=None) -> int | None:
    """The EPSG code a GeoTIFF written on a DEM's grid records (its GeoKeys; the STAC Item's
    proj:code): the code of the DEM's CRS name or of its WKT (`epsg_of`); None for a DEM that states
    no CRS (its products state none either). A CRS that is stated (georef["crs_wkt"]) but has no EPSG
    code is refused (SSMCInputError naming `file` and field crs): a product without its CRS would
    be misplaced silently. Used by the imagery and classify maps (call it before the work)."""
    wkt = georef.get("crs_wkt")
    epsg = epsg_of(georef.get("crs", "")) or (epsg_of(wkt) if wkt else None)
    if epsg is None and wkt:
        raise SSMCInputError(f"the DEM's CRS {str(georef.get('crs', ''))[:60]!r} has no EPSG code: the GeoTIFF "
                             "products could not state it (reproject the DEM to a CRS with an EPSG code)",
                             file=file, field="crs")
    return epsg


def seen_cells(dem, position, valid) -> tuple[tuple, float]:
    """(index, covered fraction) of the DEM grid seen by an image: for each DEM cell the image pixel
    whose seen surface point (the render's position layer: x, y in the mesh's local metres) is the
    nearest to the cell centre among those nearest to that cell, within 0.75 of the larger cell
    spacing; index = (rows, cols, inside) arrays of the DEM's shape, inside False where no pixel
    sees the cell (hidden by relief, outside the image, or a cell finer than the pixels)."""
    from scipy.spatial import cKDTree
    ny, nx = dem.shape
    h, w = np.asarray(position).shape[:2]
    p = np.asarray(position, dtype=np.float64)[..., :2].reshape(-1, 2)
    ok = np.asarray(valid, dtype=bool).reshape(-1) & np.all(np.isfinite(p), axis=-1)
    pix = np.flatnonzero(ok)
    rows = np.zeros(ny * nx, np.intp)
    cols = np.zeros(ny * nx, np.intp)
    inside = np.zeros(ny * nx, bool)
    if pix.size:
        reach = 0.75 * max(abs(float(v)) for v in dem.pixel_size_m)
        x, y = (np.asarray(a, np.float64).reshape(-1) for a in dem.xy())
        lo, hi = p[pix].min(axis=0) - 2 * reach, p[pix].max(axis=0) + 2 * reach
        cand = np.flatnonzero((x >= lo[0]) & (x <= hi[0]) & (y >= lo[1]) & (y <= hi[1]))
        if cand.size:
            d, k = cKDTree(np.column_stack([x[cand], y[cand]])).query(p[pix])
            near = d <= reach
            cell, d, pix = cand[k[near]], d[near], pix[near]
            order = np.lexsort((d, cell))                 # by cell, nearest first: the first wins
            first = np.ones(order.size, bool)
            first[1:] = cell[order][1:] != cell[order][:-1]
            win = order[first]
            rows[cell[win]], cols[cell[win]] = np.divmod(pix[win], w)
            inside[cell[win]] = True
    return (rows.reshape(ny, nx), cols.reshape(ny, nx), inside.reshape(ny, nx)), float(inside.mean())


def crs_epsg(crs) -> tuple[int | None, bool]:
    """(EPSG code or None, whether a GeoTIFF can state the CRS `crs`): a name or WKT with an EPSG code
    (code, True), a DEM that states no CRS ("LOCAL ...": the GeoTIFF has none either; None, True), any
    other CRS (None, False: the COG's GeoKeys and the STAC Item's proj:code record it by code)."""
    if str(crs).upper().startswith("LOCAL"):
        return None, True
    epsg = epsg_of(crs)
    return epsg, epsg is not None


def grid_epsg(dem) -> int | None:
    """The EPSG code a GeoTIFF on `dem`'s (core.terrain.dem.DEM) grid records; None for a DEM that states
    no CRS (callers have checked `georef_blocker`)."""
    return None if str(dem.crs).upper().startswith("LOCAL") else crs_epsg(dem.georef.get("crs", dem.crs))[0]


def georef_blocker(dem, *, projection: str = "orthographic", raster: bool = False) -> tuple[str, bool] | None:
    """Why a render of `dem` (core.terrain.dem.DEM or None) seen by a `projection` camera can have no
    GeoTIFF, from the DEM and the view alone, so before any render (core.render.renderrun.check_products)
    as after it (`ortho_georef`, the raster method's grid: the same reasons): (why, the DEM's CRS is
    the cause), or None. raster: the raster method (a geographic DEM's decimated posts are no grid)."""
    if projection != "orthographic":
        return "perspective view: its pixels are not a map grid (no GeoTIFF)", False
    if dem is None or not dem.georef.get("crs") or not str(dem.crs).strip():
        if raster:
            return "no georeferenced DEM behind the render: no GeoTIFF", False
        if dem is None:
            return "no DEM behind the render (the Blender scene's own meshes): no GeoTIFF", False
        return "the flat calibration plane has no georeference: no GeoTIFF", False
    if raster and dem.geographic:
        return ("raster method on a geographic DEM: its decimated posts are not a grid in the DEM's CRS "
                "(no GeoTIFF)"), False
    if not str(dem.crs).upper().startswith("LOCAL") and not crs_epsg(dem.georef.get("crs", dem.crs))[1]:
        return f"the DEM's CRS {crs_name(dem.crs)} has no EPSG code for the GeoTIFF keys: no GeoTIFF", True
    return None


def crs_name(crs) -> str:
    """A CRS's short name for messages (core.terrain.georef.crs_label: "EPSG:32616 (WGS 84 / UTM zone
    16N)", a WKT's own name); its first 80 characters quoted where PROJ cannot read it (a label only:
    never an error of its own)."""
    from ..terrain.georef import crs_label
    try:
        return crs_label(crs)
    except Exception:
        return repr(str(crs)[:80])


def ortho_georef(dem, cam_info: dict, *, position=None, valid=None) -> tuple[Georef | None, str]:
    """(Georef, how) of an orthographic render of `dem` (core.terrain.dem.DEM) with the camera `cam_info`
    (blender.scene_setup.setup_camera's: projection, view_zenith_deg, gsd_m, target_m,
    resolution_px), or (None, why not). `position` (h, w, >= 2) / `valid` (h, w): the render's seen
    surface points, needed for an off-nadir view (`seen_cells`). See the module docstring."""
    if cam_info.get("projection") != "orthographic":
        return None, georef_blocker(dem, projection=cam_info.get("projection"))[0]
    off_nadir = float(cam_info.get("view_zenith_deg", 0.0)) != 0.0
    if "grid" in cam_info:                  # the raster method: pixels are the posts of the mesh's grid
        return _raster_grid_georef(dem, cam_info)
    if off_nadir and position is None:
        return None, ("off-nadir orthographic view without the render's surface positions: a pixel's "
                      "ground position depends on its height (no GeoTIFF)")
    blocked = georef_blocker(dem)
    if blocked is not None:
        return None, blocked[0]
    epsg = grid_epsg(dem)
    if off_nadir:
        grid = dem_georef(dem)
        if grid is None:
            return None, f"the DEM's CRS {dem.crs!r} has no EPSG code for the GeoTIFF keys: no GeoTIFF"
        grid.index, covered = seen_cells(dem, position, valid)
        ny, nx = dem.shape
        grid.note = ("off-nadir orthographic view, orthorectified onto the DEM's grid: each cell = the image "
                     "pixel whose seen surface point (the render's position layer) is nearest the cell centre; "
                     f"NaN where no pixel sees the cell (hidden by relief, outside the image); {covered:.1%} "
                     "of the cells seen")
        return grid, (f"DEM grid {nx} x {ny} cells (EPSG:{grid.epsg}), orthorectified from an off-nadir "
                      f"view by the seen surface points; {covered:.1%} of the cells seen")
    W, H = (int(v) for v in cam_info["resolution_px"])
    gsd = float(cam_info["gsd_m"])
    tx, ty = float(cam_info["target_m"][0]), float(cam_info["target_m"][1])
    left_m, top_m = tx - W * gsd / 2.0, ty + H * gsd / 2.0           # local metres, image corner
    g = dem.georef
    if not dem.geographic:
        unit = float(g.get("linear_unit_m", 1.0))
        ox, oy = (float(v) for v in dem.origin)
        crs = "LOCAL" if epsg is None else f"EPSG:{epsg}"
        return (Georef(crs=crs, epsg=epsg, geographic=False, x_ul=ox + left_m / unit,
                       y_ul=oy + top_m / unit, sx=gsd / unit, sy=gsd / unit, shape=(H, W), mode="image_grid",
                       note="the image's own pixel grid (nadir orthographic): values = the EXR's"
                            + ("; the DEM states no CRS: the GeoTIFF has none (local metres)" if epsg is None else ""),
                       linear_unit=int(g.get("geokeys", {}).get("3076", 9001))),
                f"image grid {W} x {H} px of {gsd:g} m in {crs}")
    grid = dem_georef(dem)
    ny, nx = dem.shape
    x_m, y_m = dem.xy()
    cols = np.floor((x_m - left_m) / gsd)
    rows = np.floor((top_m - y_m) / gsd)
    inside = (cols >= 0) & (cols < W) & (rows >= 0) & (rows < H)
    index = (np.where(inside, rows, 0).astype(np.intp), np.where(inside, cols, 0).astype(np.intp), inside)
    grid.index = index
    grid.note = ("the DEM's grid (lon/lat): each cell = the image pixel containing the cell centre's "
                 "position in the mesh's local frame (nearest); NaN outside the image")
    return grid, f"DEM grid {nx} x {ny} cells of the geographic DEM (EPSG:{epsg}), nearest image pixel"


def _raster_grid_georef(dem, cam_info: dict) -> tuple[Georef | None, str]:
    """A raster-method render (core.render.raster; cam_info["grid"]: spacing_m, first_post_m in the mesh's
    local metres, row 0 north): the posts' own grid in the DEM's CRS for a projected DEM, whatever
    the view (the product is orthorectified); none for a geographic DEM (its posts are not a regular
    grid in any CRS the GeoTIFF could state after decimation)."""
    blocked = georef_blocker(dem, raster=True)
    if blocked is not None:
        return None, blocked[0]
    epsg = grid_epsg(dem)
    g = cam_info["grid"]
    dx, dy = (float(v) for v in g["spacing_m"])
    x0, y0 = (float(v) for v in g["first_post_m"])
    W, H = (int(v) for v in cam_info["resolution_px"])
    unit = float(dem.georef.get("linear_unit_m", 1.0))
    ox, oy = (float(v) for v in dem.origin)
    crs = "LOCAL" if epsg is None else f"EPSG:{epsg}"
    return (Georef(crs=crs, epsg=epsg, geographic=False, x_ul=ox + (x0 - dx / 2.0) / unit,
                   y_ul=oy + (y0 + dy / 2.0) / unit, sx=dx / unit, sy=dy / unit, shape=(H, W), mode="image_grid",
                   note="the raster method's grid: one pixel per post of the terrain mesh (the DEM decimated "
                        "to the camera's GSD): values = the EXR's",
                   linear_unit=int(dem.georef.get("geokeys", {}).get("3076", 9001))),
            f"raster grid {W} x {H} posts of {dx:g} x {dy:g} m in {crs}")


def dem_georef(dem) -> Georef | None:
    """The DEM's own grid (core.terrain.dem.DEM: its CRS, first sample centre and spacing in source units) as
    a Georef (mode "dem_grid"), or None when its CRS has no EPSG code. Used by the GeoTIFF of a
    render of a geographic DEM and by `classify`'s maps' STAC Item."""
    g = dem.georef
    epsg = epsg_of(g.get("crs", dem.crs))
    if epsg is None or "pixel_size_src" not in g or "first_centre_src" not in g:
        return None
    psx, psy = (abs(float(v)) for v in g["pixel_size_src"])
    cx, cy = (float(v) for v in g["first_centre_src"])
    for key in ("cropped_to_valid",):                   # a sub-grid of the file: its first sample
        if g.get(key):
            r0, _r1, c0, _c1 = (int(v) for v in g[key])
            cx, cy = cx + c0 * psx, cy - r0 * psy
    return Georef(crs=f"EPSG:{epsg}", epsg=epsg, geographic=bool(dem.geographic), x_ul=cx - psx / 2.0,
                  y_ul=cy + psy / 2.0, sx=psx, sy=psy, shape=tuple(dem.shape), mode="dem_grid",
                  note="the DEM's grid")


# --- GDAL metadata -----------------------------------------------------------------------------

def band_description(b: dict) -> str:
    """A band's GDAL description: b["description"] where given, else its name, centre and FWHM."""
    if "description" in b:
        return str(b["description"])
    return f"{b['name']}: centre {float(b['center_um']):.6g} um, FWHM {float(b['fwhm_um']):.6g} um"


def gdal_metadata(bands: list, unit: str, dataset: dict | None = None) -> str:
    """The GDAL_METADATA XML: dataset items, then per band (sample k) the description, unit type,
    ENVI-style wavelength / fwhm / wavelength_units and the IMAGERY domain's wavelengths (um) (a
    band without center_um, e.g. a class map, has only its description and unit)."""
    out = ["<GDALMetadata>"]
    for k, v in (dataset or {}).items():
        out.append(f'<Item name="{escape(str(k))}">{escape(str(v))}</Item>')
    for i, b in enumerate(bands):
        out += [f'<Item name="DESCRIPTION" sample="{i}" role="description">{escape(band_description(b))}</Item>',
                f'<Item name="UNITTYPE" sample="{i}" role="unittype">{escape(unit)}</Item>']
        if "center_um" not in b:
            continue
        c, f = float(b["center_um"]), float(b["fwhm_um"])
        out += [f'<Item name="wavelength" sample="{i}">{c!r}</Item>',
                f'<Item name="fwhm" sample="{i}">{f!r}</Item>',
                f'<Item name="wavelength_units" sample="{i}">Micrometers</Item>',
                f'<Item name="CENTRAL_WAVELENGTH_UM" sample="{i}" domain="IMAGERY">{c!r}</Item>',
                f'<Item name="FWHM_UM" sample="{i}" domain="IMAGERY">{f!r}</Item>']
    out.append("</GDALMetadata>")
    return "\n".join(out)


# --- the TIFF writer ---------------------------------------------------------------------------

_SAMPLE_FORMAT = {"f": 3, "u": 1, "i": 2}


def overview_levels(planes: np.ndarray, tile: int = TILE) -> list:
    """[full, 1/2, 1/4, ...] (nb, h, w) levels down to one tile: each ceil(h/2) x ceil(w/2); float:
    the mean of the finite samples of each 2 x 2 block (float64 sums; NaN where none), integer: the
    block's upper-left sample. Band by band (a band's planes stay in the cache: 224 bands of the
    demo's DEM grid 0.13 s, 6x faster than the whole cube at once)."""
    levels = [planes]
    while max(levels[-1].shape[1:]) > tile:
        a = levels[-1]
        nb, h, w = a.shape
        h2, w2 = -(-h // 2), -(-w // 2)
        if a.dtype.kind != "f":
            levels.append(np.ascontiguousarray(a[:, ::2, ::2]))
            continue
        out = np.empty((nb, h2, w2), np.float32)
        p = np.full((2 * h2, 2 * w2), np.nan, np.float32)
        s = np.empty((h2, w2), np.float64)
        n = np.empty((h2, w2), np.float64)
        for k in range(nb):
            p[:h, :w] = a[k]
            s[...] = 0.0
            n[...] = 0.0
            for q in (p[0::2, 0::2], p[1::2, 0::2], p[0::2, 1::2], p[1::2, 1::2]):
                f = np.isfinite(q)
                n += f
                s += np.where(f, q, 0.0)
            with np.errstate(invalid="ignore", divide="ignore"):
                np.divide(s, n, out=s)            # 0 / 0: NaN where no sample is finite
            out[k] = s
        levels.append(out)
    return levels


def _tiles(level: np.ndarray, tile: int, fill):
    """Tiles of (nb, h, w) in TIFF order for PlanarConfiguration 2: band by band, rows of tiles."""
    nb, h, w = level.shape
    for k in range(nb):
        for r in range(0, h, tile):
            for c in range(0, w, tile):
                blk = level[k, r:r + tile, c:c + tile]
                if blk.shape != (tile, tile):
                    t = np.full((tile, tile), fill, level.dtype)
                    t[:blk.shape[0], :blk.shape[1]] = blk
                    blk = t
                yield np.ascontiguousarray(blk)


def _compress(t, codec: str = "deflate") -> bytes:
    """DEFLATE (zlib stream) of a tile, little-endian: libdeflate through the bundled imagecodecs
    when it imports (on the 224-band demo's tiles level 1 runs at 3.8x zlib's level-6 speed for
    the same size: ratio 2.16 against 2.14), else the standard library's zlib. codec "zstd": a
    Zstandard frame (level 1) by imagecodecs (COG_COMPRESSION)."""
    data = t.astype(t.dtype.newbyteorder("<"), copy=False)
    if codec == "zstd":
        return bytes(_zstd(data, level=COG_COMPRESSION["zstd"][1]))
    if _deflate is not None:
        return bytes(_deflate(data, level=DEFLATE_LEVEL))
    return zlib.compress(data.tobytes(), DEFLATE_LEVEL)


try:
    from imagecodecs import deflate_encode as _deflate
except Exception:             # noqa: BLE001  (any import failure: the standard library's zlib)
    _deflate = None
try:
    from imagecodecs import zstd_encode as _zstd
except Exception:             # noqa: BLE001  (no ZSTD: write_cog refuses compression "zstd")
    _zstd = None


def write_cog(path, planes, georef: Georef, *, bands: list, unit: str, nodata=None, dataset: dict | None = None,
              tile: int = TILE, threads: int = 1, bigtiff: bool | None = None, compression: str = "deflate") -> dict:
    """Write (nb, H, W) planes (float32, uint16 or uint32) on `georef`'s grid as a Cloud-Optimised
    GeoTIFF at `path` (the caller stages it: core.files.atomic.OutputRun). bands: [{name, center_um,
    fwhm_um}] per plane; unit: the values' unit (GDAL's unit type); nodata: the GDAL_NODATA value
    ("nan" for float) or None. threads: zlib compresses tiles on that many threads. bigtiff: None
    (automatic: BigTIFF when the raw tiles approach 4 GiB) or forced. Returns
    {overviews: [(h, w)...], bytes, bigtiff}. compression: a COG_COMPRESSION key (lossless)."""
    from ..terrain.rasters import geotiff_tags
    if compression not in COG_COMPRESSION:
        raise SSMCInputError(f"cog_compression {compression!r}: expected one of {', '.join(COG_COMPRESSION)}",
                             file=path, entry="[output]", field="cog_compression")
    if compression == "zstd" and _zstd is None:
        raise SSMCInputError("cog_compression 'zstd' needs imagecodecs with Zstandard (not importable here); "
                             "use 'deflate'", file=path, entry="[output]", field="cog_compression")
    tag259 = COG_COMPRESSION[compression][0]
    planes = np.asarray(planes)
    if planes.ndim != 3 or planes.shape[0] != len(bands):
        raise ValueError(f"planes {planes.shape} for {len(bands)} bands")
    if planes.dtype.kind not in "fu" or (planes.dtype.kind == "f" and planes.dtype.itemsize != 4):
        raise ValueError(f"dtype {planes.dtype}: float32, uint16 or uint32")
    fill = np.nan if planes.dtype.kind == "f" else 0
    levels = overview_levels(planes, tile)
    nb = planes.shape[0]
    geo = geotiff_tags(x_ul=georef.x_ul, y_ul=georef.y_ul, sx=georef.sx, sy=georef.sy, epsg=georef.epsg,
                       geographic=georef.geographic, nodata=None, linear_unit=georef.linear_unit)
    extra = [(code, {12: 12, 3: 3}[typ], tuple(val)) for code, typ, _n, val, _w in geo]
    text = [(42112, gdal_metadata(bands, unit, dataset))]
    if nodata is not None:
        text.append((42113, str(nodata)))
    itemsize = planes.dtype.itemsize
    raw = sum(lv.shape[0] * (-(-lv.shape[1] // tile)) * (-(-lv.shape[2] // tile)) * tile * tile * itemsize
              for lv in levels)
    # zlib never grows data by more than a few bytes per 16 KiB: BigTIFF when the raw tiles near 4 GiB
    big = raw > (4 << 30) - (64 << 20) if bigtiff is None else bool(bigtiff)
    ntiles = [nb * (-(-lv.shape[1] // tile)) * (-(-lv.shape[2] // tile)) for lv in levels]

    def ifd_entries(i, offsets, counts):
        lv = levels[i]
        _nb, h, w = lv.shape
        long_t = 16 if big else 4             # LONG8 / LONG
        e = [(254, 4, (0 if i == 0 else 1,)), (256, 4, (w,)), (257, 4, (h,)), (258, 3, (itemsize * 8,) * nb),
             (259, 3, (tag259,)), (262, 3, (1,)), (277, 3, (nb,)), (284, 3, (2,)), (322, 3, (tile,)), (323, 3, (tile,)),
             (324, long_t, offsets), (325, long_t, counts)]
        if nb > 1:
            e.append((338, 3, (0,) * (nb - 1)))
        e.append((339, 3, (_SAMPLE_FORMAT[lv.dtype.kind],) * nb))
        if i == 0:
            e += extra
            e += [(code, 2, s.encode("ascii", "xmlcharrefreplace") + b"\0") for code, s in text]
        elif nodata is not None:
            e.append((42113, 2, str(nodata).encode("ascii") + b"\0"))
        return sorted(e, key=lambda t: t[0])

    fmt = {3: "H", 4: "I", 12: "d", 16: "Q"}
    entry_size, count_fmt, off_fmt, inline = (20, "Q", "Q", 8) if big else (12, "H", "I", 4)

    def ifd_bytes(i, start, offsets, counts, next_ifd):
        ents = ifd_entries(i, offsets, counts)
        head = struct.calcsize("<" + count_fmt)
        n = len(ents)
        table_len = head + n * entry_size + struct.calcsize("<" + off_fmt)
        body = bytearray()
        table = bytearray(struct.pack("<" + count_fmt, n))
        for code, typ, val in ents:
            data = val if typ == 2 else struct.pack("<" + fmt[typ] * len(val), *val)
            count = len(val)
            if len(data) <= inline:
                field_ = data.ljust(inline, b"\0")
            else:
                if (start + table_len + len(body)) % 2:
                    body += b"\0"                  # word boundary
                field_ = struct.pack("<" + off_fmt, start + table_len + len(body))
                body += data
            table += struct.pack("<HH" + ("Q" if big else "I"), code, typ, count) + field_
        table += struct.pack("<" + off_fmt, next_ifd)
        return bytes(table + body)

    header = (b"II" + struct.pack("<HHHQ", 43, 8, 0, 0)) if big else (b"II" + struct.pack("<HI", 42, 0))
    # sizes of the IFD blocks do not depend on the offsets' values: lay them out with zeros first
    starts, pos = [], len(header)
    for i in range(len(levels)):
        pos += pos % 2
        starts.append(pos)
        pos += len(ifd_bytes(i, pos, (0,) * ntiles[i], (0,) * ntiles[i], 0))
    data_start = pos
    offsets, counts = [None] * len(levels), [None] * len(levels)
    pool = None
    if threads > 1:
        from concurrent.futures import ThreadPoolExecutor
        pool = ThreadPoolExecutor(max_workers=int(threads))
    try:
        with open(path, "wb") as f:
            f.seek(data_start)
            pos = data_start
            for i in reversed(range(len(levels))):        # smallest overview first, full resolution last
                tiles = _tiles(levels[i], tile, fill)
                offs, cnts = [], []
                for c in _compressed(tiles, pool, codec=compression):
                    offs.append(pos)
                    cnts.append(len(c))
                    f.write(c)
                    pos += len(c)
                offsets[i], counts[i] = tuple(offs), tuple(cnts)
            total = pos
            if not big and total >= 1 << 32:
                raise SSMCInputError(f"GeoTIFF of {total} bytes needs BigTIFF (estimate was off)", file=path)
            f.seek(0)
            f.write(header[:-(8 if big else 4)] + struct.pack("<" + off_fmt, starts[0]))
            for i in range(len(levels)):
                nxt = starts[i + 1] if i + 1 < len(levels) else 0
                blk = ifd_bytes(i, starts[i], offsets[i], counts[i], nxt)
                f.seek(starts[i])
                f.write(blk)
            f.flush()
    finally:
        if pool is not None:
            pool.shutdown()
    return {"overviews": [list(lv.shape[1:]) for lv in levels[1:]], "bytes": int(total), "bigtiff": big,
            "tile_px": tile, "interleave": "band",
            "compression": (f"deflate (level {DEFLATE_LEVEL}, {'libdeflate' if _deflate else 'zlib'})"
                            if compression == "deflate" else f"zstd (level {COG_COMPRESSION['zstd'][1]}, imagecodecs)")}


def write_tiff_streamed(path, levels, *, dtype, samples: int | None = None, tile: int = TILE,
                        extratags=(), description=None, bigtiff: bool | None = None) -> None:
    """The one streamed tiled-TIFF writer (tifffile; for images over the in-memory limit, which
    `write_cog` holds whole): 256 x 256 tiles (`tile`), DEFLATE (zlib), photometric minisblack,
    no tifffile metadata, written one tile at a time from generators, so memory is what the
    generators hold.

    levels: [((h, w), tiles), ...]: the full resolution first, with `extratags` (tifffile's
    (code, type, count, value, writeonce) tuples: georeference, GDAL_NODATA) and `description`,
    then each reduced-resolution level as a following IFD with NewSubfileType 1 (GDAL's internal
    overviews); `tiles` yields (tile, tile) or, with `samples`, (tile, tile, samples) arrays of
    `dtype` in row-major tile order, padded at the right and bottom edges. samples: None for one
    band (shape (h, w)), else that many bands per pixel (PlanarConfiguration 1, contiguous).
    bigtiff: None: BigTIFF when the full resolution holds more than 2^31 bytes uncompressed.
    Used by core.scale.scaleout (the mosaic GeoTIFF) and core.scale.scaleclassify (the tiled classify maps)."""
    import tifffile
    dt = np.dtype(dtype)
    (h0, w0), _ = levels[0]
    if bigtiff is None:
        bigtiff = h0 * w0 * (samples or 1) * dt.itemsize > 2 ** 31
    kw = dict(dtype=dt, tile=(tile, tile), compression="zlib", photometric="minisblack", metadata=None)
    if samples is not None:
        kw["planarconfig"] = "contig"

    def shape(hw):
        return tuple(hw) if samples is None else (hw[0], hw[1], samples)
    with tifffile.TiffWriter(path, bigtiff=bigtiff) as tw:
        for k, (hw, tiles) in enumerate(levels):
            if k == 0:
                tw.write(tiles, shape=shape(hw), extratags=list(extratags), description=description, **kw)
            else:
                tw.write(tiles, shape=shape(hw), subfiletype=1, **kw)


def _compressed(tiles, pool, batch: int = 64, codec: str = "deflate"):
    """Compressed tiles in order (`_compress` by `codec`); with a thread pool, `batch` tiles at a
    time (the memory held is that many tiles, not the image)."""
    def one(t):
        return _compress(t, codec)
    if pool is None:
        yield from map(one, tiles)
        return
    while True:
        group = [t for _, t in zip(range(batch), tiles)]
        if not group:
            return
        yield from pool.map(one, group)


# --- ENVI --------------------------------------------------------------------------------------

_ENVI_TYPE = {"f4": 4, "u2": 12, "u4": 13}


def _envi_text(s: str) -> str:
    return re.sub(r"[{},]", "_", str(s))


def envi_header(shape, dtype, georef: Georef | None, *, bands: list, unit: str, nodata=None,
                description: str = "") -> str:
    """The ENVI .hdr text of a band-sequential little-endian cube."""
    nb, h, w = shape
    key = np.dtype(dtype).str[1:]
    lines = ["ENVI", f"description = {{{_envi_text(description)}}}", f"samples = {w}", f"lines = {h}",
             f"bands = {nb}", "header offset = 0", "file type = ENVI Standard",
             f"data type = {_ENVI_TYPE[key]}", "interleave = bsq", "byte order = 0"]
    if georef is not None and georef.epsg is None:          # a DEM that states no CRS: local metres
        lines.append(f"map info = {{Arbitrary, 1, 1, {georef.x_ul!r}, {georef.y_ul!r}, {georef.sx!r}, "
                     f"{georef.sy!r}, units=Meters}}")
    elif georef is not None:
        import pyproj
        crs = pyproj.CRS.from_epsg(georef.epsg)
        units = "Degrees" if georef.geographic else "Meters"
        name = "Geographic Lat/Lon" if georef.geographic else _envi_text(crs.name)
        datum = _envi_text(crs.datum.name) if crs.datum else "unknown"
        lines.append(f"map info = {{{name}, 1, 1, {georef.x_ul!r}, {georef.y_ul!r}, {georef.sx!r}, "
                     f"{georef.sy!r}, {datum}, units={units}}}")
        lines.append(f"coordinate system string = {{{crs.to_wkt('WKT1_ESRI')}}}")
    lines += ["wavelength units = Micrometers",
              "wavelength = {" + ", ".join(repr(float(b["center_um"])) for b in bands) + "}",
              "fwhm = {" + ", ".join(repr(float(b["fwhm_um"])) for b in bands) + "}",
              "band names = {" + ", ".join(_envi_text(b["name"]) for b in bands) + "}"]
    if nodata is not None:
        lines.append(f"data ignore value = {nodata}")
    lines.append(f"radiance units = {{{_envi_text(unit)}}}")
    return "\n".join(lines) + "\n"


def write_envi(path_img, planes, georef: Georef | None, *, bands: list, unit: str, nodata=None,
               description: str = "") -> Path:
    """Write (nb, H, W) planes as ENVI BSQ raw `path_img` and its header beside it (same stem, .hdr);
    the caller stages both. Returns the header's path."""
    planes = np.asarray(planes)
    path_img = Path(path_img)
    hdr = path_img.with_suffix(".hdr")
    with open(path_img, "wb") as f:
        for k in range(planes.shape[0]):
            f.write(np.ascontiguousarray(planes[k], dtype=planes.dtype.newbyteorder("<")).tobytes())
    hdr.write_text(envi_header(planes.shape, planes.dtype, georef, bands=bands, unit=unit, nodata=nodata,
                               description=description), encoding="ascii")
    return hdr


def dn_dtype(bits: int):
    return np.uint16 if int(bits) <= 16 else np.uint32

