"""The readers of `classify`'s images (bpy-free): an `Image` (core.classification.classify) from our own render
(`read_render`: the radiance EXR and its render.json) or from the documented generic layout
(`read_generic`: GeoTIFF radiance on a DEM grid, docs/classify.md). The values they read are
checked by `core.classification.classify_inputs`; bad input raises SSMCInputError naming the file and the field.
"""
from __future__ import annotations

import math

import numpy as np

from ...errors import SSMCInputError
from .classify import GENERIC_FORMAT, NODATA, Image, terrain_geometry

# --- reading our own render -----------------------------------------------------------------------

REQUIRED_LAYERS = ("geometry.incidence_deg", "geometry.emission_deg", "geometry.azimuth_deg",
                   "geometry.sun_visibility", "geometry.sky_view")


def read_render(exr_path, json_path=None) -> Image:
    """An Image from our render: the radiance EXR and its render.json (default: the file named in
    the EXR's metadata, beside it; else render.json beside it). Disagreements between the two
    (scene hash, size, bands, units), missing geometry layers and values of the wrong type or out
    of their physical range (core.classification.classify_inputs) raise SSMCInputError naming the file and the
    field (channel name, header attribute or render.json's JSON path)."""
    from pathlib import Path

    from . import classify_inputs as V
    exr_path = Path(exr_path)
    ch, header, hmeta = _read_render_exr(exr_path)
    json_path = _render_json_path(exr_path, hmeta, json_path)
    meta = _read_render_json(json_path)
    F = json_path
    scene = _check_same_render(meta, header, hmeta, exr_path, F)
    bands_meta, names, vals = _render_bands(meta, header, exr_path, F)
    geo = V.obj(V.need(meta, "geometry", file=F), file=F, field="geometry")
    res = V.array(V.need(geo, "resolution_px", file=F, where="geometry."), file=F, field="geometry.resolution_px", n=2)
    w_px, h_px = (V.number(v, V.Num(1, None, integer=True, unit="px"), file=F, field=f"geometry.resolution_px[{j}]")
                  for j, v in enumerate(res))
    shape = (h_px, w_px)
    sun_el = V.number(V.need(geo, "sun_elevation_deg", file=F, where="geometry."), V.SUN_ELEVATION, file=F,
                      field="geometry.sun_elevation_deg")
    render = V.obj(meta.get("render") or {}, file=F, field="render")
    h_fn = V.h_function(render.get("h_function", "exact"), file=F, field="render.h_function")
    direct = np.asarray([v["direct_w_m2_um"] for v in vals], np.float64)
    noise = V.check_noise_model(meta.get("noise"), names, direct, file=F)
    _check_channels(ch, names, shape, exr_path)
    # float32 as stored (the EXR's precision): half the memory of float64; chunks compute in float64
    y = np.stack([np.asarray(ch[f"radiance.{n}"], np.float32) for n in names], axis=-1)
    g = {k: np.asarray(ch[k], np.float32) for k in REQUIRED_LAYERS}
    V.check_layers(g, file=exr_path)
    valid = np.isfinite(g["geometry.incidence_deg"]) & np.isfinite(g["geometry.emission_deg"]) \
        & np.all(np.isfinite(y), axis=-1)
    T = np.asarray([v["transmittance"] for v in vals], np.float64)
    Lp = np.asarray([v["path_radiance_w_m2_sr_um"] for v in vals], np.float64)
    bands = _render_bandset(bands_meta, scene, names, vals, F)
    pos = None
    if "position.X" in ch and "position.Y" in ch:
        pos = np.stack([np.asarray(ch["position.X"], np.float32), np.asarray(ch["position.Y"], np.float32)], -1)
    truth = None
    if "id.ssmc_code" in ch:
        c = np.asarray(ch["id.ssmc_code"], np.float64)
        truth = np.where(np.isfinite(c), np.rint(np.nan_to_num(c, nan=-1)), NODATA).astype(np.int64)
    return Image(radiance=y, incidence_deg=g["geometry.incidence_deg"], emission_deg=g["geometry.emission_deg"],
                 azimuth_deg=np.nan_to_num(g["geometry.azimuth_deg"]),
                 sun_visibility=np.nan_to_num(g["geometry.sun_visibility"], nan=0.0),
                 sky_view=np.nan_to_num(g["geometry.sky_view"], nan=1.0), valid=valid, bands=bands,
                 direct=direct, sky=np.asarray([v["sky_w_m2_um"] for v in vals], np.float64), transmittance=T,
                 path_radiance=Lp, noise=noise,
                 sun_zenith_deg=90.0 - float(sun_el), h_function=h_fn,
                 normal_z=np.asarray(ch["normal.Z"], np.float32) if "normal.Z" in ch else None,
                 position=pos, truth=truth, source=str(exr_path), meta=meta, meta_file=str(json_path))


def _read_render_exr(exr_path):
    """The EXR's channels, header and embedded metadata (ssmc_metadata, a JSON object or None)."""
    import json

    from . import classify_inputs as V
    from ..files.outputs import read_exr
    from ..files.textread import check_regular_file
    if not exr_path.exists():
        raise SSMCInputError("image not found", file=exr_path, field="IMAGE")
    check_regular_file(exr_path, field="IMAGE", what="OpenEXR image")   # a FIFO / device says so
    try:
        ch, header, hmeta = read_exr(exr_path)
    except SSMCInputError:
        raise
    except json.JSONDecodeError as exc:    # the header's ssmc_metadata
        raise SSMCInputError(f"not valid JSON: {exc}", file=exr_path, field="ssmc_metadata") from exc
    except Exception as exc:     # OpenEXR raises plain exceptions on a damaged / foreign file
        raise SSMCInputError(f"not a readable OpenEXR file: {exc}", file=exr_path, field="IMAGE") from exc
    if hmeta is not None:
        V.obj(hmeta, file=exr_path, field="ssmc_metadata")
    return ch, header, hmeta


def _render_json_path(exr_path, hmeta, json_path):
    """The render.json to read: `json_path` (--meta) if given, else the sibling the EXR's header
    names by plain name (default render.json); a path in the header is never followed."""
    from pathlib import Path

    from . import classify_inputs as V
    from ..files.atomic import check_plain_name
    if json_path is None:
        files = V.obj(hmeta.get("files", {}), file=exr_path, field="ssmc_metadata.files") if hmeta else {}
        name = V.string(files.get("json", "render.json"), file=exr_path, field="ssmc_metadata.files.json")
        # the header names the metadata file beside the image by plain name ([output] json, default
        # render.json); a path (absolute, with a separator or ..) is never followed: --meta gives one
        why = check_plain_name(name, suffix=".json")
        if why:
            raise SSMCInputError(f"names {why}: only a sibling file by plain name (default render.json) "
                                 f"is read from the image's header; give another metadata file with --meta",
                                 file=exr_path, field="ssmc_metadata.files.json")
        json_path = exr_path.parent / name
    return Path(json_path)


def _read_render_json(json_path) -> dict:
    """render.json parsed (bounded read), format ssmc-render/1."""
    from ..files.textread import parse_json, read_text
    if not json_path.exists():
        raise SSMCInputError("the image's metadata (render.json) is missing", file=json_path, field="--meta")
    meta = parse_json(read_text(json_path, field="--meta", what="render.json"), file=json_path)
    if not isinstance(meta, dict) or meta.get("format") != "ssmc-render/1":
        raise SSMCInputError("not an SSMC render.json (format ssmc-render/1)", file=json_path, field="format")
    return meta


def _check_same_render(meta, header, hmeta, exr_path, F) -> dict:
    """The same render: the EXR's scene hash (header attribute and its embedded metadata) is
    render.json's, and both state the radiance unit. -> render.json's scene object."""
    from . import classify_inputs as V
    from ..files.outputs import RADIANCE_UNIT
    scene = V.obj(V.need(meta, "scene", file=F), file=F, field="scene")
    shash = V.string(V.need(scene, "hash", file=F, where="scene."), file=F, field="scene.hash")
    hh = header.get("ssmc_scene_hash")
    if hh is None:
        raise SSMCInputError("the EXR has no ssmc_scene_hash: not an SSMC render", file=exr_path,
                             field="ssmc_scene_hash")
    emb = (hmeta or {}).get("scene")
    for what, h in (("ssmc_scene_hash", hh), ("ssmc_metadata.scene.hash", emb.get("hash") if isinstance(emb, dict)
                                               else shash)):
        if h != shash:
            raise SSMCInputError(f"render.json is another render's: its scene hash {shash[:16]}... is not the EXR's "
                                 f"{what} {str(h)[:16]}... (give the image's own render.json with --meta)",
                                 file=F, field="scene.hash")
    units = V.obj(V.need(meta, "units", file=F), file=F, field="units")
    if V.need(units, "radiance", file=F, where="units.") != RADIANCE_UNIT:
        raise SSMCInputError(f"radiance unit {units['radiance']!r}, expected {RADIANCE_UNIT!r}", file=F,
                             field="units.radiance")
    if header.get("ssmc_radiance_unit", RADIANCE_UNIT) != RADIANCE_UNIT:
        raise SSMCInputError(f"radiance unit {header['ssmc_radiance_unit']!r}, expected {RADIANCE_UNIT!r}",
                             file=exr_path, field="ssmc_radiance_unit")
    return scene


def _render_bands(meta, header, exr_path, F):
    """render.json's bands (names, values, unit) and the EXR's ssmc_bands agreeing with them.
    -> (the bands' objects, names, checked values per band)."""
    from . import classify_inputs as V
    from ..files.outputs import RADIANCE_UNIT
    bands_meta = V.array(V.need(meta, "bands", file=F), file=F, field="bands")
    if not bands_meta:
        raise SSMCInputError("no bands", file=F, field="bands")
    names, vals, seen = [], [], {}
    for k, b in enumerate(bands_meta):
        V.obj(b, file=F, field=f"bands[{k}]")
        names.append(V.band_name(V.need(b, "name", file=F, where=f"bands[{k}]."), k, file=F, seen=seen))
        vals.append(V.band_values(b, k, file=F))
        if V.need(b, "unit", file=F, where=f"bands[{k}].") != RADIANCE_UNIT:
            raise SSMCInputError(f"band {b['name']!r} unit {b['unit']!r}, expected {RADIANCE_UNIT!r}",
                                 file=F, field=f"bands[{k}].unit")
    hb = header.get("ssmc_bands")
    if hb is not None and str(hb).split(",") != names:
        raise SSMCInputError(f"the EXR holds bands {hb!r}, render.json {','.join(names)!r}", file=exr_path,
                             field="ssmc_bands")
    return bands_meta, names, vals


def _check_channels(ch, names, shape, exr_path):
    """Every band channel and geometry layer present, of render.json's size (h, w) px."""
    for name in [f"radiance.{n}" for n in names] + list(REQUIRED_LAYERS):
        if name not in ch:
            what = "geometry layer" if name.startswith("geometry.") else "band channel"
            hint = " (rendered with method 'passes'? the deferred method writes it)" if name in REQUIRED_LAYERS[3:] else ""
            raise SSMCInputError(f"missing {what}{hint}", file=exr_path, field=name)
        if ch[name].shape != shape:
            raise SSMCInputError(f"{ch[name].shape[1]} x {ch[name].shape[0]} px, render.json says "
                                 f"{shape[1]} x {shape[0]} (geometry.resolution_px)", file=exr_path, field=name)


def _render_bandset(bands_meta, scene, names, vals, F):
    """The sensor's bands (core.physics.spectral.BandSet): Gaussian from render.json's centres and FWHM,
    or the scene's resolved tabulated responses where the bands are tabulated."""
    from . import classify_inputs as V
    from ..sensing.sensor import to_bandset
    nb = len(names)
    specs = [{"name": n, "center_um": v["center_um"], "fwhm_um": v["fwhm_um"], "srf": None}
             for n, v in zip(names, vals)]
    if any(b.get("response") == "tabulated" for b in bands_meta):
        resolved = V.obj(scene.get("resolved") or {}, file=F, field="scene.resolved")
        srf = V.obj(resolved.get("sensor") or {}, file=F, field="scene.resolved.sensor").get("resolved_bands")
        if srf and len(srf) == nb:
            specs = srf
    try:
        return to_bandset(specs)
    except SSMCInputError as exc:
        raise SSMCInputError(exc.message, file=F, field="scene.resolved.sensor.resolved_bands"
                             if specs is not None and specs and specs[0].get("srf") else "bands") from None
    except (TypeError, KeyError, ValueError, AttributeError) as exc:
        raise SSMCInputError(f"not a list of band specs ({type(exc).__name__}: {exc})", file=F,
                             field="scene.resolved.sensor.resolved_bands") from None


# --- the generic layout: GeoTIFF radiance on a DEM grid --------------------------------------------

def read_generic(path) -> Image:
    """An Image from the documented generic layout (docs/classify.md): a JSON file (format
    GENERIC_FORMAT) naming at-sensor radiance GeoTIFFs (one band each, or `band` of a multi-band
    file) on the grid of a DEM (an orthorectified image), the bands with their irradiance and
    atmosphere, the sun and the view direction, optionally a core.sensing.noise model. Per pixel: the
    DEM's facet normals, i, e, psi (core.files.outputs.geometry_layers), the sky-view factor and the sun
    visibility from the DEM's horizons (core.terrain.skyview; the sun is visible where its elevation
    exceeds the horizon in its azimuth, interpolated between sectors). Bad input raises
    SSMCInputError naming the file and the field."""
    from pathlib import Path

    from . import classify_inputs as V
    from ..terrain.dem import read_dem, resample_to_dem
    from ..files.outputs import RADIANCE_UNIT
    from ..terrain.rasters import read_geotiff
    from ..sensing.sensor import to_bandset
    from ..files.textread import parse_json, read_text
    path = Path(path)
    doc = parse_json(read_text(path, field="LAYOUT", what="generic layout (JSON)"), file=path)
    F = path
    if not isinstance(doc, dict) or doc.get("format") != GENERIC_FORMAT:
        raise SSMCInputError(f"not an {GENERIC_FORMAT} file", file=path, field="format")
    V.obj(doc, file=F, field="", keys=V.LAYOUT_KEYS)
    if V.string(V.need(doc, "unit", file=F), file=F, field="unit") != RADIANCE_UNIT:
        raise SSMCInputError(f"radiance unit {doc['unit']!r}, expected {RADIANCE_UNIT!r}", file=path, field="unit")
    if "description" in doc:
        V.string(doc["description"], file=F, field="description")

    # every value of the document first (core.classification.classify_inputs), then the files
    dem_name = V.string(V.need(doc, "dem", file=F), file=F, field="dem")
    specs, vals, files = _layout_bands(doc, F)
    direct = [v["direct_w_m2_um"] for v in vals]
    sky = [v["sky_w_m2_um"] for v in vals]
    T = [v["transmittance"] for v in vals]
    Lp = [v["path_radiance_w_m2_sr_um"] for v in vals]
    bands = to_bandset(specs)
    az, el, vz, vaz = _layout_sun_view(doc, F)
    h_fn = V.h_function(doc.get("h_function", "exact"), file=F, field="h_function")
    noise = V.layout_noise(doc.get("noise"), bands, direct, file=F)

    # a projected or a geographic DEM (lon/lat posts: core.classification.classify.terrain_geometry takes each
    # row's metric spacing, core.terrain.georef.geographic_normals)
    dem = read_dem(_layout_file(path, dem_name, "dem"))
    planes, resampled, band_files = [], {}, []
    for k, (rel, band) in enumerate(files):
        w = f"bands[{k}]."
        f = _layout_file(path, rel, f"{w}file")
        band_files.append(f)
        arr, geo = read_geotiff(f, band=band - 1, field=f"{w}file")
        # on another grid or CRS: bilinear onto the DEM grid (through PROJ), said in meta
        arr, rinfo = resample_to_dem(arr, geo, dem, file=f, field=f"{w}file")
        if rinfo.get("resampled") or rinfo.get("warning"):
            resampled[specs[k]["name"]] = rinfo
        planes.append(np.asarray(arr, np.float32))
    t = terrain_geometry(dem, az, el, vz, vaz)
    to_sun, to_view, normals, svf, vis, valid, x, y, g = (t[k] for k in (
        "to_sun", "to_view", "normals", "sky_view", "sun_visibility", "valid", "x", "y", "layers"))
    rad = np.stack(planes, -1)
    valid &= np.all(np.isfinite(rad), -1)
    return Image(radiance=rad, incidence_deg=g["geometry.incidence_deg"].astype(np.float32),
                 emission_deg=g["geometry.emission_deg"].astype(np.float32),
                 azimuth_deg=np.nan_to_num(g["geometry.azimuth_deg"]).astype(np.float32),
                 sun_visibility=vis, sky_view=np.nan_to_num(svf, nan=1.0).astype(np.float32), valid=valid,
                 bands=bands, direct=np.asarray(direct), sky=np.asarray(sky), transmittance=np.asarray(T),
                 path_radiance=np.asarray(Lp), noise=noise, sun_zenith_deg=90.0 - math.degrees(el),
                 h_function=h_fn, normal_z=normals[..., 2].astype(np.float32),
                 position=np.stack([x, y], -1).astype(np.float32), truth=None, source=str(path),
                 meta={"format": GENERIC_FORMAT, "dem": str(dem.source), "band_files": [str(f) for f in band_files],
                       "geometry": {"to_sun": to_sun.tolist(),
                                                                                  "to_view": to_view.tolist()},
                       **({"bands_resampled": resampled} if resampled else {})})


def _layout_file(path, rel, field):
    """A raster the layout names (relative to the layout's folder): an existing regular file."""
    from pathlib import Path

    from ..files.textread import check_regular_file
    p = Path(rel)
    p = p if p.is_absolute() else path.parent / p
    if not p.exists():
        raise SSMCInputError(f"file not found: {p}", file=path, field=field)
    try:
        check_regular_file(p, what="raster")
    except SSMCInputError as exc:
        raise SSMCInputError(f"{p}: {exc.message}", file=path, field=field) from None
    return p


def _layout_bands(doc, F):
    """The layout's bands: -> (band specs for core.sensing.sensor.to_bandset, checked values per band,
    (file, 1-based band) per band)."""
    from . import classify_inputs as V
    bands_doc = V.array(V.need(doc, "bands", file=F), file=F, field="bands")
    if not bands_doc:
        raise SSMCInputError("no bands", file=F, field="bands")
    specs, vals, files, seen = [], [], [], {}
    for k, b in enumerate(bands_doc):
        V.obj(b, file=F, field=f"bands[{k}]", keys=V.LAYOUT_BAND_KEYS)
        name = V.band_name(V.need(b, "name", file=F, where=f"bands[{k}]."), k, file=F, seen=seen)
        v = V.band_values(b, k, file=F)
        vals.append(v)
        specs.append({"name": name, "center_um": v["center_um"], "fwhm_um": v["fwhm_um"], "srf": None})
        files.append((V.string(V.need(b, "file", file=F, where=f"bands[{k}]."), file=F, field=f"bands[{k}].file"),
                      V.number(b.get("band", 1), V.Num(1, None, integer=True), file=F, field=f"bands[{k}].band")))
    return specs, vals, files


def _layout_sun_view(doc, F):
    """The sun's azimuth and elevation and the view's zenith and azimuth, RADIANS (the file: deg)."""
    from . import classify_inputs as V
    sun = V.obj(V.need(doc, "sun", file=F), file=F, field="sun", keys=("azimuth_deg", "elevation_deg"))
    view = V.obj(V.need(doc, "view", file=F), file=F, field="view", keys=("zenith_deg", "azimuth_deg"))
    az = math.radians(V.number(V.need(sun, "azimuth_deg", file=F, where="sun."), V.AZIMUTH, file=F,
                               field="sun.azimuth_deg"))
    el = math.radians(V.number(V.need(sun, "elevation_deg", file=F, where="sun."), V.SUN_ELEVATION, file=F,
                               field="sun.elevation_deg"))
    vz = math.radians(V.number(V.need(view, "zenith_deg", file=F, where="view."), V.VIEW_ZENITH, file=F,
                               field="view.zenith_deg"))
    vaz = math.radians(V.number(V.need(view, "azimuth_deg", file=F, where="view."), V.AZIMUTH, file=F,
                                field="view.azimuth_deg"))
    return az, el, vz, vaz
