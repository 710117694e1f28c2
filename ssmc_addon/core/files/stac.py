"""STAC Items beside every output set (bpy-free, issue #29 item 3): render, tiled render, classify.

`item(...) -> dict`: a STAC 1.1.0 Item (GeoJSON Feature) with
- geometry and bbox in WGS84 lon/lat (EPSG:4326 through PROJ, `wgs84_footprint`: the grid's outline,
  every edge densified to `EDGE_POINTS` points, so a projected grid's curved edges are followed), or
  geometry null (no bbox) when the output has no georeference (perspective view, flat plane);
- datetime: the scene's sun time ([sun] time_utc); a scene that gives the sun by angles has none, and
  the Item then carries the render's creation time with `ssmc:datetime_source` saying so;
- the eo extension (v1.1.0) `eo:bands` per band (name, center_wavelength and full_width_half_max in
  um) on the Item and on each band asset; the projection extension (v2.0.0) `proj:code` (EPSG),
  `proj:shape` [rows, cols], `proj:transform` (GDAL order, CRS units) on each georeferenced asset;
- one asset per file (href relative to the Item, media type, roles: data / metadata / overview);
- the project's provenance: `ssmc:scene_hash`, `ssmc:version`, `ssmc:scene`, `ssmc:format`.
Item JSON validates against the schemas pystac ships (tests: offline).
"""
from __future__ import annotations

import numpy as np

STAC_VERSION = "1.1.0"
EO = "https://stac-extensions.github.io/eo/v1.1.0/schema.json"
PROJ = "https://stac-extensions.github.io/projection/v2.0.0/schema.json"
EDGE_POINTS = 21

MEDIA = {".tif": "image/tiff; application=geotiff; profile=cloud-optimized", ".exr": "image/x-exr",
         ".json": "application/json", ".png": "image/png", ".hdr": "text/plain",
         ".img": "application/octet-stream", ".npz": "application/octet-stream"}


def wgs84_footprint(georef) -> tuple[dict, list]:
    """(GeoJSON Polygon, [west, south, east, north]) of a `core.files.cog.Georef` grid in WGS84 lon/lat
    (deg), through pyproj (PROJ, with datum shifts); the outline runs counter-clockwise."""
    import pyproj
    H, W = georef.shape
    t = np.linspace(0.0, 1.0, EDGE_POINTS)
    # grid corners (col, row) counter-clockwise from the lower-left: bottom, right, top, left edges
    cols = np.concatenate([t * W, np.full_like(t, W), (1 - t) * W, np.zeros_like(t)])
    rows = np.concatenate([np.full_like(t, H), (1 - t) * H, np.zeros_like(t), t * H])
    x = georef.x_ul + cols * georef.sx
    y = georef.y_ul - rows * georef.sy
    if georef.epsg == 4326:
        lon, lat = x, y
    else:
        tr = pyproj.Transformer.from_crs(pyproj.CRS.from_epsg(georef.epsg), pyproj.CRS.from_epsg(4326),
                                         always_xy=True)
        lon, lat = tr.transform(x, y)
    pts = []
    for a, b in zip(lon.tolist(), lat.tolist()):
        p = [round(a, 9), round(b, 9)]
        if not pts or pts[-1] != p:
            pts.append(p)
    if pts[-1] != pts[0]:
        pts.append(pts[0])
    bbox = [float(np.min(lon)), float(np.min(lat)), float(np.max(lon)), float(np.max(lat))]
    return {"type": "Polygon", "coordinates": [pts]}, bbox


def eo_bands(bands: list) -> list:
    return [{"name": b["name"], "center_wavelength": float(b["center_um"]),
             "full_width_half_max": float(b["fwhm_um"])} for b in bands]


def item(*, item_id: str, assets: dict, georef=None, bands=None, datetime_utc=None, created_utc=None,
         scene: dict | None = None, version: str | None = None, fmt: str | None = None,
         properties: dict | None = None) -> dict:
    """The STAC Item document. assets: {key: {"href": relative file name, "roles": [...], "title": ...,
    optional "bands": True (carries eo:bands), "georef": True (carries the proj: fields),
    "type": media type (else from the suffix)}}."""
    props = {}
    if datetime_utc:
        props["datetime"] = datetime_utc
        props["ssmc:datetime_source"] = "the scene's sun time ([sun] time_utc)"
    else:
        props["datetime"] = created_utc
        props["ssmc:datetime_source"] = ("the render's creation time: the scene gives the sun by angles, "
                                         "no sun time")
    if created_utc:
        props["created"] = created_utc
    exts = []
    if bands and any(a.get("bands") for a in assets.values()):
        # the eo schema allows eo:bands in the properties only when an asset carries them too
        props["eo:bands"] = eo_bands(bands)
        exts.append(EO)
    proj = {}
    if georef is not None and georef.epsg is None:
        georef = None           # local metres, no CRS: no WGS84 footprint, no proj: fields
    if georef is not None:
        proj = {"proj:code": f"EPSG:{georef.epsg}", "proj:shape": [int(v) for v in georef.shape],
                "proj:transform": [float(v) for v in georef.transform]}
        exts.append(PROJ)
    if scene is not None:
        props["ssmc:scene_hash"] = scene.get("hash")
        props["ssmc:scene"] = {k: scene.get(k) for k in ("name", "file") if k in scene}
    if version is not None:
        props["ssmc:version"] = version
    if fmt is not None:
        props["ssmc:format"] = fmt
    props.update(properties or {})
    out_assets = {}
    for key, a in assets.items():
        href = str(a["href"])
        suffix = href[href.rfind("."):].lower() if "." in href else ""
        d = {"href": f"./{href}", "type": a.get("type") or MEDIA.get(suffix, "application/octet-stream"),
             "roles": list(a["roles"])}
        if a.get("title"):
            d["title"] = a["title"]
        if a.get("bands") and bands:
            d["eo:bands"] = eo_bands(bands)
        if a.get("georef") and proj:
            d.update(proj)
        out_assets[key] = d
    doc = {"type": "Feature", "stac_version": STAC_VERSION, "stac_extensions": exts, "id": item_id,
           "geometry": None, "properties": props, "links": [], "assets": out_assets}
    if georef is not None:
        geom, bbox = wgs84_footprint(georef)
        doc["geometry"] = geom
        doc["bbox"] = bbox
    return doc


def item_name(json_name: str) -> str:
    """The Item's file name beside an output set's JSON: render.json -> render.stac.json."""
    stem = json_name[:-5] if json_name.lower().endswith(".json") else json_name
    return f"{stem}.stac.json"


def rfc3339(text) -> str | None:
    """An ISO-8601 time as STAC's RFC 3339 UTC ("2024-10-15T15:30:00Z"); None for None. A time
    without a zone is UTC (the scene's time_utc)."""
    if text is None:
        return None
    import datetime as dt
    t = dt.datetime.fromisoformat(str(text).strip().replace("Z", "+00:00").replace("z", "+00:00"))
    if t.tzinfo is None:
        t = t.replace(tzinfo=dt.timezone.utc)
    return t.astimezone(dt.timezone.utc).strftime("%Y-%m-%dT%H:%M:%S") + (
        f".{t.microsecond:06d}" if t.microsecond else "") + "Z"
