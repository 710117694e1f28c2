"""Render outputs (bpy-free): multi-channel float32 OpenEXR, render.json, sRGB preview PNG, DN.

Files (names from the scene's [output] table), written by `write_outputs`:
- `radiance.exr`: one scanline part, PIZ-compressed (lossless), channels
    `radiance.<band>`   FLOAT  at-sensor spectral radiance, W m^-2 sr^-1 um^-1
    `geometry.incidence_deg`, `geometry.emission_deg`, `geometry.phase_deg`, `geometry.azimuth_deg`
                        FLOAT  i, e, g and the relative azimuth psi per pixel (deg; NaN off-terrain)
    `normal.X/Y/Z`      FLOAT  world-space unit surface normal (+X east, +Y north, +Z up)
    `geometry.elevation_m` FLOAT  surface height above the scene origin (m)
    `id.ssmc_code`      FLOAT  SSMC material code (material index pass; NaN off-terrain)
    `dn.<band>`         UINT   digital numbers, paper Eq. 4.1-2 (only when [sensor.dn] enabled)
  Header: `ssmc_metadata` (the render.json document as JSON), `ssmc_scene_hash`, `ssmc_bands`
  (comma-separated names), `ssmc_radiance_unit`, `ssmc_version`.
- `render.json`: the same metadata document (bands, channels with units, geometry, versions...).
- `preview.png`: 8-bit sRGB, see `preview_srgb` for the exposure.

Atomicity and locking (core.files.atomic): everything is rendered first; the run holds the output folder's
lock (`atomic.output_run`: a second writer to the same folder gets exit 2) and writes the set
under its final names into its private folder ``.ssmc-run.~<pid>-<host>~<random>.tmp`` inside the
output folder; `OutputRun.publish` then moves the old render.json aside first, each old file aside
as its new one is renamed in, and the new render.json LAST (the commit). An error before the commit
puts the old set back at once; a killed run's set is put back by the next run that takes the lock.
A directory holding a render.json holds a complete set from one run, and an interrupted render
leaves the previous set byte-identical. Output names must be plain file names
(`atomic.check_plain_name`, checked by the scene validation and again here).

`estimate_render(...)` and `RENDER_BUDGET`: time and peak memory of a render, checked against the
budget before anything is built (core.render.scene; `render --allow-large` / `[render] allow_large`).
"""
from __future__ import annotations

import json
import math
import struct
import zlib
from pathlib import Path

import numpy as np

from ...errors import SSMCInputError

RADIANCE_UNIT = "W m^-2 sr^-1 um^-1"
FORMAT = "ssmc-render/1"

GEOMETRY_CHANNELS = {
    "geometry.incidence_deg": ("incidence angle i", "deg"),
    "geometry.emission_deg": ("emission angle e", "deg"),
    "geometry.phase_deg": ("phase angle g", "deg"),
    "geometry.azimuth_deg": ("relative azimuth psi (0 = backscatter)", "deg"),
    "normal.X": ("surface normal, east component", "1"),
    "normal.Y": ("surface normal, north component", "1"),
    "normal.Z": ("surface normal, up component", "1"),
    "geometry.elevation_m": ("surface elevation", "m"),
    "id.ssmc_code": ("SSMC material code", "code"),
}

#: per-pixel layers written when the render provides them (the deferred method does; issue #16:
#: what core.classification.classify needs besides i, e, psi): name -> (quantity, unit)
OPTIONAL_CHANNELS = {
    "geometry.sun_visibility": ("sun visibility (cast shadow, 0..1), mean over the pixel's terrain samples", "1"),
    "geometry.sky_view": ("sky-view factor V_d (0..1), mean over the pixel's terrain samples", "1"),
    "position.X": ("surface position, east (world frame of the terrain mesh)", "m"),
    "position.Y": ("surface position, north (world frame of the terrain mesh)", "m"),
}


# --- per-pixel geometry ------------------------------------------------------------------------

def geometry_layers(normal, position, to_sun, *, to_view=None, camera_location=None, valid=None):
    """Per-pixel i, e, g, psi (deg) from world normals (..., 3), positions (..., 3), the unit vector
    to the sun and either the constant unit vector to the viewer (orthographic) or the camera
    location (perspective). Off-terrain pixels (valid False) are NaN. cos g = s.v (paper Eq. 1);
    angles via atan2(|a x b|, a.b) (notes §5: accurate near 0)."""
    n = np.asarray(normal, dtype=np.float64)
    nrm = np.linalg.norm(n, axis=-1, keepdims=True)
    n = n / np.where(nrm > 0, nrm, 1.0)
    s = np.broadcast_to(np.asarray(to_sun, dtype=np.float64), n.shape)
    if to_view is not None:
        v = np.broadcast_to(np.asarray(to_view, dtype=np.float64), n.shape)
    else:
        d = np.asarray(camera_location, dtype=np.float64) - np.asarray(position, dtype=np.float64)
        v = d / np.linalg.norm(d, axis=-1, keepdims=True)

    def ang(a, b):
        return np.degrees(np.arctan2(np.linalg.norm(np.cross(a, b), axis=-1), np.sum(a * b, axis=-1)))

    i = ang(n, s)
    e = ang(n, v)
    g = ang(s, v)
    # psi: angle between the projections of s and v on the tangent plane; 0 where undefined
    sp = s - np.sum(s * n, axis=-1, keepdims=True) * n
    vp = v - np.sum(v * n, axis=-1, keepdims=True) * n
    ok = (np.linalg.norm(sp, axis=-1) > 1e-9) & (np.linalg.norm(vp, axis=-1) > 1e-9)
    psi = np.where(ok, ang(sp, vp), 0.0)
    out = {"geometry.incidence_deg": i, "geometry.emission_deg": e, "geometry.phase_deg": g,
           "geometry.azimuth_deg": psi}
    if valid is not None:
        for k in out:
            out[k] = np.where(valid, out[k], np.nan)
    return out


def at_sensor(radiance, transmittance=None, path_radiance=None):
    """At-sensor radiance L = T L_ground + L_path (per band, last axis), W m^-2 sr^-1 um^-1."""
    L = np.asarray(radiance, dtype=np.float64)
    T = None if transmittance is None else np.asarray(transmittance, dtype=np.float64)
    P = None if path_radiance is None else np.asarray(path_radiance, dtype=np.float64)
    if T is None and P is None:
        return L
    shape = np.broadcast_shapes(L.shape, *(x.shape for x in (T, P) if x is not None))
    if shape != L.shape:          # T or L_path carry more axes than the radiance: new arrays
        L = L * T if T is not None else L
        return L + P if P is not None else L
    # one new float64 array, L_path added in place (the same operations and rounding as
    # L * T + L_path); a transmittance of exactly 1 in every band (the default) is skipped:
    # x * 1.0 is x in IEEE arithmetic
    if T is not None and np.all(T == 1.0):
        T = None
    if P is not None and np.all(P == 0.0):
        P = None                  # likewise x + 0.0 is x (radiance is never -0.0): no copy
    if T is None:
        return L + P if P is not None else L
    L = L * T
    if P is not None:
        L += P
    return L


# --- digital numbers (paper Eq. 4.1-2) ----------------------------------------------------------

def digital_numbers(radiance, *, i_min, i_sat, gamma, bits):
    """DN = (2^bits - 1) [(I - I_min)/(I_sat - I_min)]^gamma, 0 below I_min, full scale above I_sat
    (paper Eq. 4.1-2 with 255 generalised to the bit depth). Radiance-like I in any consistent unit;
    i_sat may be per band (last axis). Returns uint32."""
    I = np.nan_to_num(np.asarray(radiance, dtype=np.float64), nan=0.0)
    i_sat = np.asarray(i_sat, dtype=np.float64)
    x = ((np.clip(I, i_min, i_sat) - i_min) / (i_sat - i_min)) ** gamma   # clip first: no overflow
    full = float(2 ** int(bits) - 1)
    return np.floor(x * full + 0.5).astype(np.uint32)


# --- sRGB preview ------------------------------------------------------------------------------

VISIBLE_UM = (0.38, 0.78)


def preview_srgb(radiance, centers_um, white_radiance, *, exposure_ev=1.0):
    """8-bit sRGB (ny, nx, 3) from band radiance (ny, nx, nb) and a "white" radiance per band.

    With >= 3 bands whose centres lie in 0.38-0.78 um: the spectrum between band centres is linearly
    interpolated (held constant beyond the outer centres, up to 0.38 and 0.78 um), integrated against
    the CIE 1931 2-degree colour-matching functions (colour-science) to XYZ, scaled so that the white
    radiance (a perfectly white Lambertian surface facing the sun, J/pi per band) has Y = 1, times
    2^exposure_ev, chromatically adapted (CAT02) from the white's chromaticity to D65, converted to
    linear sRGB, clipped to [0, 1] and encoded with the sRGB transfer function.
    Otherwise (e.g. a thermal band): grey from the first band, scaled so its 99th percentile is 1.
    Returns (uint8 image, description string)."""
    radiance = np.asarray(radiance)
    c = np.asarray(centers_um, dtype=np.float64)
    vis = np.where((c >= VISIBLE_UM[0]) & (c <= VISIBLE_UM[1]))[0]
    import colour
    if vis.size >= 3:
        order = vis[np.argsort(c[vis])]
        # only the bands used are read (NaN -> 0): ~40 visible of a 224-band render
        L = np.nan_to_num(np.asarray(radiance[..., order], dtype=np.float64), nan=0.0)
        cmfs = colour.MSDS_CMFS["CIE 1931 2 Degree Standard Observer"]
        wl_nm = np.arange(380.0, 781.0, 1.0)
        xyz_bar = cmfs.copy().align(colour.SpectralShape(380, 780, 1)).values  # (401, 3)
        M = np.zeros((order.size, 3))
        for k in range(order.size):
            e = np.zeros(order.size)
            e[k] = 1.0
            basis = np.interp(wl_nm / 1000.0, c[order], e)
            M[k] = basis @ xyz_bar * 1.0  # 1 nm steps
        white = np.asarray(white_radiance, dtype=np.float64)[order] @ M
        if not white[1] > 0:
            raise SSMCInputError("preview: the white reference has no visible irradiance", field="illumination")
        XYZ = (L @ M) / white[1] * 2.0 ** exposure_ev
        xy_w = colour.XYZ_to_xy(white / white[1])
        rgb = colour.XYZ_to_RGB(XYZ, colour.RGB_COLOURSPACES["sRGB"], illuminant=xy_w,
                                chromatic_adaptation_transform="CAT02", apply_cctf_encoding=False)
        how = (f"CIE 1931 2-deg XYZ from bands {', '.join(str(x) for x in c[order])} um (linear "
               f"interpolation), Y = 1 for a white Lambertian facing the sun x 2^{exposure_ev} EV, "
               f"CAT02 to D65, sRGB")
    else:
        band = np.nan_to_num(np.asarray(radiance[..., 0], dtype=np.float64), nan=0.0)
        p99 = float(np.percentile(band, 99)) if band.size else 0.0
        scale = 1.0 / p99 if p99 > 0 else 0.0
        rgb = np.repeat((band * scale)[..., None], 3, axis=-1)
        how = f"grey: band 0 ({c[0]} um) / its 99th percentile ({p99:.6g} {RADIANCE_UNIT}), sRGB"
    rgb = np.clip(np.nan_to_num(rgb, nan=0.0), 0.0, 1.0)
    enc = colour.cctf_encoding(rgb, function="sRGB")
    return np.floor(np.clip(enc, 0, 1) * 255.0 + 0.5).astype(np.uint8), how


def png_bytes(rgb8) -> bytes:
    """Encode an (ny, nx, 3) uint8 image as PNG (stdlib zlib; no pillow needed in Blender)."""
    a = np.ascontiguousarray(rgb8, dtype=np.uint8)
    ny, nx = a.shape[:2]
    raw = b"".join(b"\x00" + a[y].tobytes() for y in range(ny))

    def chunk(tag, data):
        return struct.pack(">I", len(data)) + tag + data + struct.pack(">I", zlib.crc32(tag + data) & 0xFFFFFFFF)

    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", nx, ny, 8, 2, 0, 0, 0))
            + chunk(b"IDAT", zlib.compress(raw, 6)) + chunk(b"IEND", b""))


# --- EXR + JSON --------------------------------------------------------------------------------

def exr_channels(radiance, band_names, layers, dn=None, *, radiance_planes=None) -> dict:
    """The EXR channel dict (name -> 2-D array) in the documented layout. radiance_planes: the
    radiance already band-major float32 (nb, ny, nx) (`_band_major`), else made here."""
    ch = {}
    # one cast and one transpose to band-major (nb, ny, nx): each channel is a contiguous view
    # (same values as a per-band strided copy; 224 bands: one pass instead of 224)
    planes = _band_major(radiance, np.float32) if radiance_planes is None else radiance_planes
    for k, plane in enumerate(planes):
        ch[f"radiance.{band_names[k]}"] = plane
    for name in (*GEOMETRY_CHANNELS, *OPTIONAL_CHANNELS):
        if name in layers:
            ch[name] = np.ascontiguousarray(layers[name], dtype=np.float32)
    if dn is not None:
        for k, plane in enumerate(_band_major(dn, np.uint32)):
            ch[f"dn.{band_names[k]}"] = plane
    return ch


def _band_major(a, dtype):
    """(ny, nx, nb) -> C-contiguous (nb, ny, nx) of dtype (cast and transposed in one pass), a few
    rows of the image at a time (~2 MiB of the source: its strided reads stay in the cache; 224
    bands of the demo: 8x faster than one whole-array copy, the same values)."""
    a = np.asarray(a)
    out = np.empty((a.shape[-1],) + a.shape[:-1], dtype=dtype)
    if a.ndim < 2 or a.shape[0] == 0:
        np.copyto(out, np.moveaxis(a, -1, 0), casting="unsafe")
        return out
    step = max(1, (2 << 20) // max(1, a[0].nbytes))
    for r in range(0, a.shape[0], step):
        np.copyto(out[:, r:r + step], np.moveaxis(a[r:r + step], -1, 0), casting="unsafe")
    return out


#: [output] exr_compression -> OpenEXR codec name (lossless codecs only: the pixels are the data)
EXR_COMPRESSION = {"piz": "PIZ_COMPRESSION", "zip": "ZIP_COMPRESSION", "zips": "ZIPS_COMPRESSION",
                   "rle": "RLE_COMPRESSION", "none": "NO_COMPRESSION"}


def write_exr(path, channels: dict, metadata: dict, *, compression: str = "piz", threads: int = 1) -> None:
    """Write the channels as one scanline OpenEXR with the SSMC header attributes. compression: a
    key of EXR_COMPRESSION (default PIZ: wavelet + Huffman, lossless like ZIP; on the 224-band demo's
    channels 0.67x ZIP's write time and 13% smaller, benchmarks/results/bench_exr_write.json).
    threads: OpenEXR's worker threads for compressing the scanline blocks (its global pool, set for
    this write and restored after; the file's bytes do not depend on it)."""
    import OpenEXR
    if compression not in EXR_COMPRESSION:
        raise SSMCInputError(f"exr_compression {compression!r}: expected one of {', '.join(EXR_COMPRESSION)}",
                             file=path, entry="[output]", field="exr_compression")
    header = {
        "compression": getattr(OpenEXR, EXR_COMPRESSION[compression]),
        "type": OpenEXR.scanlineimage,
        "ssmc_metadata": json.dumps(metadata, sort_keys=True, allow_nan=False),
        "ssmc_scene_hash": metadata["scene"]["hash"],
        "ssmc_bands": ",".join(b["name"] for b in metadata["bands"]),
        "ssmc_radiance_unit": RADIANCE_UNIT,
        "ssmc_version": metadata["versions"]["ssmc_addon"],
    }
    before = OpenEXR.global_thread_count()
    want = int(threads) if int(threads) > 1 else 0       # 0: compress in the calling thread
    if want != before:
        OpenEXR.set_global_thread_count(want)
    try:
        OpenEXR.File(header, channels).write(str(path))
    finally:
        if want != before:
            OpenEXR.set_global_thread_count(before)


#: Memory budget of `read_exr`: the decoded pixels an EXR declares (width x height x channels x 4
#: bytes: float32, half counted as 4) are checked against it from the header alone, before any pixel
#: is decoded (a 35 KB file can declare 60000 x 60000 px = 13.4 GiB per channel). 8 GiB: a 4096 x
#: 4096 render with 10 bands and its geometry layers holds ~1.5 GiB.
EXR_MAX_BYTES = 8 << 30


def read_exr(path, *, max_bytes: int = EXR_MAX_BYTES, field: str = "IMAGE"):
    """(channels {name: array}, header dict, metadata dict) of an SSMC render EXR. Only a regular
    file is opened (textread.check_regular_file), and its declared size (header only) is checked
    against ``max_bytes`` before the pixels are read; either -> SSMCInputError naming the file."""
    import OpenEXR

    from .textread import check_regular_file
    check_regular_file(path, field=field, what="OpenEXR image")
    header = dict(OpenEXR.File(str(path), header_only=True).header())
    lo, hi = header.get("dataWindow", ((0, 0), (-1, -1)))
    width, height = int(hi[0]) - int(lo[0]) + 1, int(hi[1]) - int(lo[1]) + 1
    nch = len(header.get("channels") or ())
    need = max(width, 0) * max(height, 0) * max(nch, 1) * 4
    if need > max_bytes:
        raise SSMCInputError(
            f"declares {width} x {height} px x {nch} channels = {need / 2**30:.1f} GiB of float32 "
            f"pixels (dataWindow), above the memory budget of {max_bytes / 2**30:.1f} GiB; refused "
            f"before reading the pixels", file=path, field=f"{field} dataWindow")
    f = OpenEXR.File(str(path))
    header = dict(f.header())
    chans = {k: np.asarray(v.pixels) for k, v in f.channels().items()}
    meta = json.loads(header["ssmc_metadata"]) if "ssmc_metadata" in header else None
    return chans, header, meta


def channel_table(band_names, dn: bool, bands_meta, optional=()) -> list[dict]:
    """render.json's channel list; `optional`: the OPTIONAL_CHANNELS names present."""
    out = []
    for b in bands_meta:
        out.append({"name": f"radiance.{b['name']}", "quantity": "at-sensor spectral radiance",
                    "unit": RADIANCE_UNIT, "type": "FLOAT", "band": b["name"]})
    for name, (q, unit) in GEOMETRY_CHANNELS.items():
        out.append({"name": name, "quantity": q, "unit": unit, "type": "FLOAT"})
    for name in optional:
        q, unit = OPTIONAL_CHANNELS[name]
        out.append({"name": name, "quantity": q, "unit": unit, "type": "FLOAT"})
    if dn:
        for b in bands_meta:
            out.append({"name": f"dn.{b['name']}", "quantity": "digital number (paper Eq. 4.1-2)",
                        "unit": "DN", "type": "UINT", "band": b["name"]})
    return out


OUTPUT_SUFFIXES = {"exr": ".exr", "json": ".json", "preview": ".png"}

#: [output] products: the image files a render may write beside render.json (default all of them)
PRODUCTS = ("exr", "preview", "cog", "envi")


def check_products(products) -> str | None:
    """Why `products` is not a list of distinct PRODUCTS names holding an image (exr, cog or envi;
    None when it is)."""
    if not isinstance(products, (list, tuple)) or not products:
        return f"expected a non-empty list of {', '.join(PRODUCTS)}, got {products!r}"
    for p in products:
        if p not in PRODUCTS:
            return f"unknown product {p!r}; expected some of {', '.join(PRODUCTS)}"
    if len(set(products)) != len(products):
        return f"{products!r} names a product twice"
    if not {"exr", "cog", "envi"} & set(products):
        return f"{products!r} writes no image: name at least one of exr, cog, envi"
    return None


def products_rule(sc, *, nbands: int, cog_why: str | None = None, crs_file=None, streamed_why: str | None = None,
                  what: str = "this render", exr_hint: str = "", products_hint: str = " (add 'exr')") -> dict:
    """The one rule of which [output] products a render writes, decided before anything renders (the
    untiled render: core.render.renderrun.check_products; the tiled mosaic: core.scale.scaleout.mosaic_outputs).
    `sc` the scene (its [output] products, default PRODUCTS); `nbands` the sensor's bands; `cog_why`
    why the COG cannot be written (core.files.cog.georef_blocker's reason, None when it can) and
    `crs_file` the DEM file when the DEM's CRS is that reason; `streamed_why` (a streamed mosaic)
    why only the GeoTIFF can be written. The ENVI cube needs core.files.cog.ENVI_MIN_BANDS bands.
    Returns {"asked", "products" (those written, PRODUCTS order), "not_written" {product: why}};
    SSMCInputError where no image (EXR, COG or ENVI cube) would be written: naming `crs_file`, entry
    [terrain] dem, field crs where the CRS stops the COG, else the scene's [output] products."""
    from .cog import ENVI_MIN_BANDS
    asked = [p for p in PRODUCTS if p in list(sc["output"].get("products", PRODUCTS))]
    why_not = {}
    for p in asked:
        if streamed_why and p != "cog":
            why_not[p] = streamed_why
        elif p == "cog" and cog_why:
            why_not[p] = cog_why
        elif p == "envi" and nbands < ENVI_MIN_BANDS:
            why_not[p] = f"an ENVI cube is written for renders of at least {ENVI_MIN_BANDS} bands ({nbands} here)"
    written = [p for p in asked if p not in why_not]
    if not set(written) & {"exr", "cog", "envi"}:
        if "cog" in asked and cog_why and crs_file is not None:
            raise SSMCInputError(f"{cog_why}: [output] products {asked} of {what} would write no image "
                                 f"(reproject the DEM to a CRS with an EPSG code, or add 'exr' to products{exr_hint})",
                                 file=crs_file, entry="[terrain] dem", field="crs")
        raise SSMCInputError(f"[output] products {asked} would write no image for {what}: "
                             + "; ".join(f"{k}: {v}" for k, v in why_not.items()) + products_hint,
                             file=sc.path, entry="[output]", field="products")
    return {"asked": asked, "products": written, "not_written": why_not}


def check_output_names(files: dict) -> str | None:
    """Why the {kind: name} output names are not plain, distinct file names with the right suffix
    (None when they are). Kinds: exr (.exr), json (.json), preview (.png); the GIS names made from
    the exr and json names (`gis_names`) must be plain file names too."""
    from .atomic import check_plain_name
    for kind, name in files.items():
        why = check_plain_name(name, suffix=OUTPUT_SUFFIXES.get(kind))
        if why:
            return f"{kind}: {why}"
    seen: dict = {}
    for kind, name in files.items():
        key = name.lower()     # case-insensitive file systems (macOS, Windows)
        if key in seen:
            return f"{kind}: {name!r} is also the {seen[key]} file name: output names must be distinct"
        seen[key] = kind
    if "exr" in files and "json" in files:
        # the GIS files' names are made from these (gis_names): refused here, before any render,
        # rather than at the publication
        for kind, name in gis_names(files).items():
            why = check_plain_name(name)
            if why:
                src = "json" if kind == "stac" else "exr"
                return f"{src}: the {kind} file name made from it, {why}"
    return None


def write_outputs(out_dir, files: dict, *, radiance, band_names, layers, metadata, preview_rgb8,
                  dn=None, progress=None, run=None, extra=(), exr_compression: str = "piz",
                  threads: int = 1, gis: dict | None = None, products=PRODUCTS) -> dict:
    """Write EXR, preview and render.json into `out_dir` atomically (see module docstring).
    `files` = {"exr": name, "json": name, "preview": name}: plain file names (refused otherwise,
    whoever calls); preview_rgb8 None and no "preview" name: no preview (a tile of a tiled render). `run`: the `core.files.atomic.OutputRun` of the caller that holds the folder's lock
    (the render pipeline takes it before rendering); without one, this takes it. Returns
    {kind: Path}. `extra`: names of further files the caller staged in `run.staging`
    (core.scale.scaleout's GeoTIFF), published in the same set, before render.json. exr_compression and
    threads: write_exr's (recorded in render.json "exr"). gis: {"georef": core.files.cog.Georef or None,
    "reason": how / why not, "datetime_utc": the scene's sun time or None}: also the GIS files of
    `write_gis` (radiance COG, ENVI cube for more than cog.ENVI_MIN_BANDS bands, the DN likewise,
    the STAC Item), recorded in render.json "files" and "gis". products: the PRODUCTS written
    ([output] products; render.json "products"): without "exr" / "preview" that file is not made
    (preview_rgb8 may then be None), without "cog" / "envi" write_gis leaves those out; a set that
    would write no image (no exr, and no COG or ENVI cube for this render) is refused before
    anything is published."""
    from .atomic import output_run
    why = check_output_names(files)
    if why:
        raise SSMCInputError(why, file=out_dir, field=why.split(":")[0])
    if run is None:
        with output_run(out_dir) as own:
            return write_outputs(out_dir, files, radiance=radiance, band_names=band_names, layers=layers,
                                 metadata=metadata, preview_rgb8=preview_rgb8, dn=dn, progress=progress,
                                 run=own, extra=extra, exr_compression=exr_compression, threads=threads,
                                 gis=gis, products=products)
    why = check_products(list(products))
    if why:
        raise SSMCInputError(why, file=out_dir, entry="[output]", field="products")
    products = tuple(p for p in products                 # no preview image or name: no preview (a tile)
                     if p != "preview" or (preview_rgb8 is not None and "preview" in files))
    out_dir = Path(out_dir)
    meta = dict(metadata)
    kinds = [k for k in files if k == "json" or k in products]
    meta["files"] = {k: files[k] for k in kinds}
    meta["products"] = list(products)
    if "exr" in products:               # the EXR's channels
        meta["channels"] = channel_table(band_names, dn is not None, meta["bands"],
                                         [n for n in OPTIONAL_CHANNELS if n in layers])
    if "exr" in products:
        meta["exr"] = {"compression": exr_compression, "lossless": True}
    stage = run.staging                  # nothing under a final name in out_dir until publish
    planes = _band_major(radiance, np.float32)
    gis_files = {}
    if gis is not None:
        gis_files = gis_names(files)
        dn_planes = None if dn is None else _band_major(dn, np.uint32)
        meta["gis"] = write_gis(stage, gis_files, planes, dn_planes, meta, gis, threads=threads,
                                cog="cog" in products, envi="envi" in products)
        gis_files = {k: v for k, v in gis_files.items() if k in meta["gis"]["written"]}
        meta["files"].update(gis_files)
    if "exr" not in products and not set(gis_files) - {"stac"}:
        raise SSMCInputError(f"[output] products {list(products)} writes no image for this render (no EXR, and "
                             f"{(gis or {}).get('reason') or 'no GIS output'}): add 'exr'", file=out_dir,
                             entry="[output]", field="products")
    if "exr" in products:
        channels = exr_channels(radiance, band_names, layers, dn, radiance_planes=planes)
        write_exr(stage / files["exr"], channels, meta, compression=exr_compression, threads=threads)
    if "preview" in products:
        (stage / files["preview"]).write_bytes(png_bytes(preview_rgb8))
    if "stac" in gis_files:
        doc = render_stac(meta, {k: files[k] for k in kinds}, gis_files, gis)
        (stage / gis_files["stac"]).write_text(json.dumps(doc, indent=2, allow_nan=False) + "\n",
                                               encoding="utf-8")
    (stage / files["json"]).write_text(json.dumps(meta, indent=2, sort_keys=True, allow_nan=False) + "\n",
                                       encoding="utf-8")
    names = [*extra, *([files["exr"]] if "exr" in products else []),
             *(v for k, v in gis_files.items() if k != "stac"), *([files["preview"]] if "preview" in products else []),
             *([gis_files["stac"]] if "stac" in gis_files else []), files["json"]]
    published = run.publish(names)   # render.json last
    out = {kind: published[files[kind]] for kind in ("exr", "json", "preview") if kind in kinds}
    out.update({kind: published[name] for kind, name in gis_files.items()})
    return out


def scene_inputs(cfg: dict) -> list:
    """[(label, path)] of the files a render reads that could share a name with an output: the
    [terrain] DEM (its tiles for a folder or list) and class map, the [sensor] srf_table. `cfg` is a
    loaded scene's data (paths resolved by core.render.scene)."""
    from ..terrain.demtiles import tile_paths
    t, out = cfg.get("terrain") or {}, []
    dem = t.get("dem")
    if isinstance(dem, (list, tuple)) or (dem is not None and Path(dem).is_dir()):
        try:
            out += [("[terrain] dem", p) for p in tile_paths(dem)]
        except (SSMCInputError, OSError):
            pass                              # (the scene loader reports a bad mosaic)
    elif dem is not None:
        out.append(("[terrain] dem", Path(dem)))
    if t.get("classmap") is not None:
        out.append(("[terrain] classmap", Path(t["classmap"])))
    srf = (cfg.get("sensor") or {}).get("srf_table")
    if srf is not None:
        out.append(("[sensor] srf_table", Path(srf)))
    return out


def check_outputs_spare_inputs(out_dir, files: dict, inputs) -> None:
    """No output of a render set (`files` = {"exr", "json", "preview"} names and the GIS names
    derived from them, `gis_names`: written or not, they may be) is the same file as one of its
    `inputs` [(label, path)] (`scene_inputs`): `--out` the DEM's folder with [output] exr =
    "dem.exr" would have replaced the DEM dem.tif by the radiance COG. SSMCInputError naming both
    (core.files.atomic.check_distinct_files); call it before rendering."""
    from .atomic import check_distinct_files, check_outputs_ours
    out_dir = Path(out_dir)
    outs = [(f"[output] {k}", out_dir / v) for k, v in files.items()]
    outs += [("[output] exr", out_dir / v) for v in gis_names(files).values()]   # named after the EXR
    check_distinct_files(inputs, outs)
    check_outputs_ours(out_dir, [p.name for _k, p in outs])    # nor a file no run of ours wrote


def check_names_spare_inputs(out_dir, names, inputs, *, field: str = "--out", ours: bool = False) -> None:
    """No file a command writes into `out_dir` under one of `names` (plain file names, written or
    not: they may be) is the same file as one of its `inputs` [(label, path)] or as another of
    `names`: a generic-layout JSON called summary.json in classify's --out, or a DEM called
    class_map.tif there, would have been replaced. SSMCInputError naming the output (file, field
    "<field> <name>") and the input's label and path (core.files.atomic.check_distinct_files);
    call it before any work. `inputs` labels get their path appended (the message names both files).
    ours: also no name is a file in `out_dir` that no earlier output set of ours there lists
    (core.files.atomic.check_outputs_ours; the call that knows every input passes it, so that an input
    named like an output is reported as that)."""
    from .atomic import check_distinct_files, check_outputs_ours
    out_dir = Path(out_dir)
    ins = [(f"{label} ({p})", p) for label, p in inputs if p is not None]
    check_distinct_files(ins, [(f"{field} {n}", out_dir / n) for n in names])
    if ours:
        check_outputs_ours(out_dir, list(names), field=field)   # nor a file no run of ours wrote


def check_scene_outputs_spare_inputs(sc, out_dir) -> None:
    """Before any work: no output name of scene `sc` in `out_dir` is the scene file itself (its
    suffix is not checked: a TOML scene called render.json in --out) or one of the scene's input
    files (`scene_inputs`); exit 2 naming both (check_outputs_spare_inputs). Called by the render
    command and by core.scale.scaleout.run_tiled on the scene each has loaded."""
    o = sc["output"]
    scene = [] if sc.path is None else [(f"SCENE ({sc.path})", Path(sc.path))]
    check_outputs_spare_inputs(out_dir, {"exr": o["exr"], "json": o["json"], "preview": o["preview"]},
                               scene + scene_inputs(sc.data))


def gis_names(files: dict) -> dict:
    """{kind: file name} of the GIS outputs beside an EXR / render.json pair: the radiance COG
    (<exr stem>.tif), its ENVI cube (.img + .hdr), the DN's (<exr stem>_dn.*), the STAC Item
    (<json stem>.stac.json). Which are written depends on the render (`write_gis`)."""
    from .stac import item_name
    stem = Path(files["exr"]).stem
    return {"geotiff": f"{stem}.tif", "envi": f"{stem}.img", "envi_header": f"{stem}.hdr",
            "dn_geotiff": f"{stem}_dn.tif", "dn_envi": f"{stem}_dn.img", "dn_envi_header": f"{stem}_dn.hdr",
            "stac": item_name(files["json"])}


def write_gis(stage, names: dict, planes, dn_planes, meta: dict, gis: dict, *, threads: int = 1,
              cog: bool = True, envi: bool = True) -> dict:
    """Write the GIS files of a render into `stage` (core.files.cog): the radiance COG (float32, NaN nodata)
    where gis["georef"] is a Georef, the DN COG when DN are on (uint16 for <= 16 bits, else uint32;
    no nodata: 0 is a DN), their ENVI cubes when there are more than cog.ENVI_MIN_BANDS - 1 bands
    (georeferenced with map info when the COG is). cog / envi False ([output] products): those are
    not written. gis["cog_compression"]: the COGs' codec (core.files.cog.COG_COMPRESSION; default deflate). Returns render.json's "gis" block: written kinds, reason, georeference, seconds."""
    import time

    want_cog = cog
    from . import cog
    t0 = time.perf_counter()
    georef = gis.get("georef")
    bands = meta["bands"]
    written = ["stac"]
    info = {"reason": gis.get("reason"), "georef": None if georef is None else georef.to_dict()}
    envi = bool(envi) and len(bands) >= cog.ENVI_MIN_BANDS
    codec = gis.get("cog_compression", "deflate")           # [output] cog_compression
    desc = f"SSMC render {meta['scene'].get('name')} (scene hash {meta['scene'].get('hash')})"
    parts = {}
    if georef is not None and (want_cog or envi):
        t = time.perf_counter()
        rad = georef.sample(planes, np.nan)
        parts["sample"] = time.perf_counter() - t
    else:
        rad = planes
    if georef is not None and want_cog:
        t = time.perf_counter()
        info["geotiff"] = cog.write_cog(stage / names["geotiff"], rad, georef, bands=bands, unit=RADIANCE_UNIT,
                                        nodata="nan", threads=threads, compression=codec,
                                        dataset={"QUANTITY": "at-sensor spectral radiance", "SSMC_SCENE_HASH":
                                                 meta["scene"].get("hash"), "SSMC_GRID": georef.mode})
        written.append("geotiff")
        parts["geotiff"] = time.perf_counter() - t
    if envi:
        t = time.perf_counter()
        cog.write_envi(stage / names["envi"], rad, georef, bands=bands, unit=RADIANCE_UNIT, nodata="nan",
                       description=desc + ", at-sensor spectral radiance " + RADIANCE_UNIT)
        written += ["envi", "envi_header"]
        parts["envi"] = time.perf_counter() - t
    if dn_planes is not None:
        bits = int((meta.get("dn") or {}).get("bits", 32))
        dn = dn_planes.astype(cog.dn_dtype(bits), copy=False)
        if georef is not None and (want_cog or envi):
            dn = georef.sample(dn, 0)
        if georef is not None and want_cog:
            info["dn_geotiff"] = cog.write_cog(stage / names["dn_geotiff"], dn, georef, bands=bands, unit="DN",
                                               nodata=None, threads=threads, compression=codec,
                                               dataset={"QUANTITY": "digital number (paper Eq. 4.1-2)"})
            written.append("dn_geotiff")
        if envi:
            cog.write_envi(stage / names["dn_envi"], dn, georef, bands=bands, unit="DN",
                           description=desc + ", digital numbers (paper Eq. 4.1-2)")
            written += ["dn_envi", "dn_envi_header"]
    info["written"] = written
    info["envi_rule"] = f"ENVI cube (BSQ .img + .hdr) for renders of at least {cog.ENVI_MIN_BANDS} bands"
    info["seconds"] = round(time.perf_counter() - t0, 3)
    info["seconds_parts"] = {k: round(v, 3) for k, v in parts.items()}
    return info


def render_stac(meta: dict, files: dict, gis_files: dict, gis: dict) -> dict:
    """The STAC Item of a render's output set (core.files.stac)."""
    from . import stac
    roles = {"exr": (["data"], "radiance and geometry layers (OpenEXR)", True, False),
             "preview": (["overview"], "sRGB preview", False, False),
             "json": (["metadata"], "render.json (the render's metadata)", False, False),
             "geotiff": (["data"], "at-sensor spectral radiance, " + RADIANCE_UNIT + " (COG)", True, True),
             "envi": (["data"], "radiance cube, ENVI band-sequential", True, True),
             "envi_header": (["metadata"], "ENVI header of the radiance cube", False, False),
             "dn_geotiff": (["data"], "digital numbers (COG)", True, True),
             "dn_envi": (["data"], "digital numbers, ENVI band-sequential", True, True),
             "dn_envi_header": (["metadata"], "ENVI header of the DN cube", False, False)}
    georef = gis.get("georef")
    assets = {}
    for kind, name in [*files.items(), *gis_files.items()]:
        if kind == "stac":
            continue
        r, title, has_bands, geo = roles[kind]
        assets[kind] = {"href": name, "roles": r, "title": title, "bands": has_bands,
                        "georef": geo and georef is not None}
    if "envi" in assets:
        assets["envi"]["type"] = "application/x-envi"
    sc = meta["scene"]
    return stac.item(item_id=f"{sc.get('name', 'render')}-{str(sc.get('hash', ''))[:12]}", assets=assets,
                     georef=georef, bands=meta["bands"], datetime_utc=gis.get("datetime_utc"),
                     created_utc=meta.get("created_utc"), scene=sc, version=meta["versions"]["ssmc_addon"],
                     fmt=meta.get("format"), properties={"ssmc:gis": gis.get("reason")})


# --- cost of a render, checked before it starts ----------------------------------------------------

# Budget (docs/render.md "Size budget"): a render estimated above any of these is refused unless
# allowed (`render --allow-large`, `[render] allow_large = true`).
RENDER_BUDGET = {"pixels": 4096 * 4096, "memory_bytes": 8 << 30, "seconds": 3600.0}

# Measured on the project's 2-core machine (docs/render.md), calibration_flat.toml with 10 bands:
_BYTES_BASE = 750e6          # B: Python + bpy + Cycles before any pixel (peak RSS at 256 x 256)
_BYTES_PER_PX = 280.0        # B per pixel, plus _BYTES_PER_PX_BAND per band: 1024^2 -> 2048^2 peak RSS
_BYTES_PER_PX_BAND = 32.0    #   grew 594 B/px at 10 bands (render buffers, readback, layers, EXR)
_S_PER_PX_PASS = 2.5e-6      # s per pixel per Cycles pass at 1 sample (sync, readback): 1024^2, 2048^2
_S_PER_PX_SAMPLE = 1.6e-7    # s per pixel-sample on 2 threads (256^2, 1 vs 64 samples)
_S_PER_PX_OUT = 5e-6         # s per pixel (10 bands) for layers, DN, preview and the EXR
_S_START = 4.0               # s: interpreter, bpy import, scene build
_BAND_EVALS_PER_S = 2.0e7    # method deferred: sample-band radiances per s (bench_bandkernel: 24-29 M/s)


def estimate_render(width: int, height: int, nbands: int, samples: int, *, threads: int = 2,
                    dn: bool = False, method: str = "passes") -> dict:
    """Rough cost of a render before it starts: {pixels, passes, pixel_samples, memory_bytes,
    exr_bytes, seconds, over: [what exceeds RENDER_BUDGET]}. memory_bytes is the process's peak
    (linear in pixels and bands, fitted to measured peaks); exr_bytes the uncompressed size of
    the float32 channels; seconds scales the measured per-pixel and per-sample costs (a full-model
    terrain shader is slower than the flat plane they were measured on: an order of magnitude).
    method "deferred" (core.render.rendermethods.choose_method): one Cycles render of k x k point samples per
    pixel at 1 sample, then every band's radiance per point sample in the core."""
    px = int(width) * int(height)
    from ..render.rendermethods import METHODS  # the registry's cost model of each method
    deferred = method in METHODS and METHODS[method].cost == "buffers"   # raster: estimated as deferred
    passes = 1 if deferred else -(-int(nbands) // 3)
    nch = nbands + len(GEOMETRY_CHANNELS) + (len(OPTIONAL_CHANNELS) if deferred else 0) + (nbands if dn else 0)
    mem = _BYTES_BASE + px * (_BYTES_PER_PX + _BYTES_PER_PX_BAND * nbands * (2 if dn else 1))
    sec = _S_START + px * (passes * (_S_PER_PX_PASS + _S_PER_PX_SAMPLE * samples * 2.0 / max(1, threads))
                           + _S_PER_PX_OUT * max(1.0, nbands / 10.0))
    if deferred:
        k = math.ceil(math.sqrt(int(samples)) - 1e-9)        # core.render.deferred.supersample_factor
        sec += px * k * k * int(nbands) / _BAND_EVALS_PER_S
    est = {"pixels": px, "passes": passes, "pixel_samples": px * passes * int(samples),
           "memory_bytes": int(mem), "exr_bytes": px * nch * 4, "seconds": float(sec)}
    est["over"] = [k for k in ("pixels", "memory_bytes", "seconds") if est[k] > RENDER_BUDGET[k]]
    return est


def describe_estimate(est: dict) -> str:
    """One line: pixels, passes, samples, memory and time of `estimate_render`."""
    return (f"{est['pixels']:,} px x {est['passes']} passes, {est['pixel_samples']:,} pixel-samples, "
            f"~{est['memory_bytes'] / 2**30:.2f} GiB peak, EXR ~{est['exr_bytes'] / 2**20:.1f} MiB "
            f"uncompressed, ~{_duration(est['seconds'])} (rough, measured on 2 cores)")


def _duration(s: float) -> str:
    return f"{s:.0f} s" if s < 120 else (f"{s / 60:.0f} min" if s < 7200 else f"{s / 3600:.1f} h")


def nan_safe(x):
    """JSON-safe float (NaN/Inf -> None)."""
    x = float(x)
    return x if math.isfinite(x) else None


def jsonable(d):
    """`d` (dicts, lists, tuples of JSON values) with every non-finite float None (render.json's
    scene block, classify's and imagery's summaries: strict JSON)."""
    if isinstance(d, dict):
        return {k: jsonable(v) for k, v in d.items()}
    if isinstance(d, (list, tuple)):
        return [jsonable(v) for v in d]
    if isinstance(d, float) and not math.isfinite(d):
        return None
    return d
