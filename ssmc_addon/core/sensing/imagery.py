"""Real sensor products in (issue #28 items 1 and 7), bpy-free: a Landsat Level-1 product folder
or a surface-reflectance stack, with its DEM, to the classifier's `core.classification.classify.Image`.

Python API (stable; other modules build on it):

- `parse_mtl(path) -> dict`: a Landsat MTL text file (USGS's ODL: `GROUP = X` ... `END_GROUP = X`,
  `KEY = VALUE`, a final `END` line, NUL padding after END accepted) into nested dicts; values are
  parsed (quoted strings, numbers, dates, times), never executed.
- `read_landsat_product(folder) -> LandsatProduct`: the MTL of the folder (the one `*_MTL.txt`)
  checked and tabulated: spacecraft, sensor, scene id, acquisition date and UTC time, sun azimuth
  and elevation (deg, MTL scene centre), the Earth-Sun distance (AU: the MTL's, else core.physics.solar at
  the acquisition time), and per band (`LandsatBand`): id, file, RADIANCE_MULT / ADD (gain W m^-2
  sr^-1 um^-1 per DN, offset W m^-2 sr^-1 um^-1), QUANTIZE_CAL_MIN/MAX (DN), RADIANCE_MINIMUM/MAXIMUM,
  thermal or not. `LandsatProduct.to_dict()` is JSON-able (`product-info` prints it).
- `read_landsat_l1(folder, dem, *, atmosphere=None, bands=None, view=(0.0, 0.0), noise_dn=NOISE_DN,
  h_function="exact", resample="bilinear", dem_options=None, atmosphere_file=None, sun="product")
  -> Image`: at-sensor radiance
  L = RADIANCE_MULT x DN + RADIANCE_ADD (W m^-2 sr^-1 um^-1) of the reflective bands (default; `bands`
  a list of ids), on the DEM grid, with the DEM's per-pixel geometry (core.classification.classify.terrain_geometry),
  the bands' spectral responses (core.sensing.srf), the atmosphere (core.sensing.atmosphere: SPECTRL2 irradiance,
  view-path transmittance, dark-object path radiance; `atmosphere` a dict of its configuration,
  per-band values override) and a noise model (`noise_dn` detector noise in DN plus quantisation).
  `dem` is a path (core.terrain.dem.read_dem) or a core.terrain.dem.DEM.
- `read_reflectance_stack(path, dem, *, band_names=None, sensor=None, sun=..., date=..., scale=1.0,
  offset=0.0, nodata=None, atmosphere=None, ...) -> Image`: a multi-band GeoTIFF of surface
  reflectance factors (Sentinel-2 L2A or Landsat Level-2 bands stacked; `scale`/`offset` to turn
  stored integers into reflectance factors, e.g. 1e-4 for Sentinel-2 L2A, 2.75e-5 / -0.2 for
  Landsat Collection 2 Level-2). Band names from `band_names` or the file's GDAL band
  descriptions. The classifier works in radiance, so each reflectance factor R becomes the
  surface-leaving radiance it stands for, L = R (J cos z + E_sky) / pi with SPECTRL2's J and E_sky
  for the sun and date given, T = 1 and L_path = 0 (the product is already at the surface); the
  record says so (`Image.meta["input"]`).
- `read_sr_metadata(paths) -> dict`: a surface-reflectance product's metadata (a Landsat Collection 2
  Level-2 MTL's LEVEL2_SURFACE_REFLECTANCE_PARAMETERS; Sentinel-2 L2A MTD_MSIL2A.xml's
  BOA_QUANTIFICATION_VALUE / BOA_ADD_OFFSET and MTD_TL.xml's mean sun angles): sensor, sun (deg),
  UTC time, per-band scale / offset (reflectance factor per stored unit / added), fill value.
- `stack_band_id(sensor, name)` (SR_B4 / B4 / B04 / B8A -> core.sensing.srf's id), `on_dem_grid(shape, g, dem)`,
  `find_mtl(folder)`, `LandsatProduct.sun_check` (the MTL's sun against core.physics.solar, SUN_CHECK_DEG).

What the Image holds (core.classification.classify.Image): radiance (ny, nx, nb) float32 W m^-2 sr^-1 um^-1 on the
DEM grid (NaN: nodata), i / e / psi (deg), sun visibility, sky-view factor, valid = DEM has
elevation and every band has data, bands (core.physics.spectral.BandSet, measured responses where shipped),
direct / sky (W m^-2 um^-1), transmittance, path radiance (W m^-2 sr^-1 um^-1) per band, the noise
model, the sun zenith (deg), normal Z, position X/Y (m, local). `Image.meta` records everything
used: "format" ("landsat-l1" | "reflectance-stack"), "product" (the parsed table), "calibration"
per band, "atmosphere" (core.sensing.atmosphere.band_atmosphere's record: each value and its source),
"srf" (core.sensing.srf's record, with the bands truncated to the library's range and the warnings),
"nodata" (pixels per band), "bands_resampled" (method, CRSs, coverage), "geometry", "warnings",
and with coregister=True "coregistration".

**Co-registration of the DEM to the image** (`coregister=True`; the `imagery` command's default):
a band on the DEM's grid can still be offset from it by a fraction of a pixel (Level-1
geolocation, a half-pixel convention slip when the DEM was resampled). `estimate_dem_shift`
finds the DEM shift that maximises the correlation of the radiance with cos i on a dense
vegetated cover (shaded-relief matching) and `shift_dem` resamples the elevation by it (cubic
B-spline); the geometry is then recomputed, the record (shift in pixels and metres, the
correlations before and after) kept in meta["coregistration"]. On the shared Landsat 5 scene:
-0.35 rows, -0.72 columns (the DEM's relief lies 22 m east and 10 m south of the image's).

Checks on real input (item 7; SSMCInputError naming the file and the field, i.e. exit 2 on the
command line): an MTL without END (truncated), an unclosed or mismatched GROUP, a line that is
not KEY = VALUE, NUL bytes before END or text after it; a band whose FILE_NAME_BAND_n has no
RADIANCE_MULT_BAND_n / RADIANCE_ADD_BAND_n (or the other way round: inconsistent band count);
calibration that disagrees with the MTL's own RADIANCE_MINIMUM/MAXIMUM at QUANTIZE_CAL_MIN/MAX
beyond the printed precision; sun elevation outside (0, 90] deg; a missing band file or one that
is not a plain name in the folder; DN outside [0, QUANTIZE_CAL_MAX]; radiance after calibration
below -NEGATIVE_SIGMAS noise sigmas (core.classification.classify.check_radiance). Band nodata (the GeoTIFF's
GDAL_NODATA, and DN 0 below QUANTIZE_CAL_MIN: USGS's Level-1 fill) is honoured: those pixels are
not valid. A band raster on another grid or CRS than the DEM is resampled **bilinearly** onto the
DEM grid through PROJ (core.terrain.dem.resample_to_dem; nodata resampled as a mask: a DEM cell that any
nodata pixel contributes to is nodata), stated in meta["bands_resampled"]; `resample=None` refuses
it instead; either way a raster that does not cover every DEM cell with elevation is refused with
the covered fraction and both grids.
"""
from __future__ import annotations

import datetime as _dt
import math
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ...errors import SSMCInputError

#: an MTL is a few kB (the shared one, NUL-padded, 65,535 bytes); anything larger is not one
MAX_MTL_BYTES = 1 << 20
#: assumed detector noise of a Level-1 band, DN rms, before quantisation (not in the product;
#: the noise model's variance is (noise_dn^2 + 1/12) gain^2)
NOISE_DN = 1.0
#: electrons per DN of the notional noise model (core.sensing.noise's variance is L/k + (r/k)^2: with k =
#: E_PER_DN / gain the shot term is 1e-4 of a DN^2 at full scale, the read term (noise_dn^2 + 1/12) gain^2)
E_PER_DN = 1.0e4
#: Landsat spacecraft / sensor ids of the MTL -> core.sensing.srf sensor
SENSOR_OF = {("LANDSAT_4", "TM"): "LANDSAT_4_TM", ("LANDSAT_5", "TM"): "LANDSAT_5_TM",
             ("LANDSAT_7", "ETM"): "LANDSAT_7_ETM", ("LANDSAT_8", "OLI_TIRS"): "LANDSAT_8_OLI",
             ("LANDSAT_8", "OLI"): "LANDSAT_8_OLI", ("LANDSAT_9", "OLI_TIRS"): "LANDSAT_9_OLI",
             ("LANDSAT_9", "OLI"): "LANDSAT_9_OLI"}

#: the MTL's sun angles must agree with core.physics.solar's sun at the MTL's scene centre (the mean of its
#: CORNER_*_LAT/LON_PRODUCT) and acquisition time within this (deg): a scene is 185 km across (the
#: sun moves < 1.5 deg over it), the shared one agrees to 0.015 deg; a wrong date or hour does not
SUN_CHECK_DEG = 1.0

_KEY = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")


# --- the MTL --------------------------------------------------------------------------------------

def _mtl_value(raw: str, *, file, line_no, key):
    v = raw.strip()
    if len(v) >= 2 and v[0] == '"' and v[-1] == '"':
        return v[1:-1]
    if v.startswith('"'):
        raise SSMCInputError(f"line {line_no}: unterminated string", file=file, field=key)
    try:
        if re.fullmatch(r"[+-]?\d+", v):
            return int(v)
        return float(v)
    except ValueError:
        return v            # dates, times, bare words (DATE_ACQUIRED = 1988-08-14): kept as text


def parse_mtl(path) -> dict:
    """Nested dicts of a Landsat MTL file (module doc). Each group is a dict; `_lines` maps every
    KEY to its line number (for messages)."""
    from ..files.textread import read_bytes_bounded
    path = Path(path)
    raw = read_bytes_bounded(path, max_bytes=MAX_MTL_BYTES, field="MTL", what="Landsat MTL metadata file")
    # NUL padding after END is how USGS distributed some MTLs: accepted there, nowhere else
    m = re.search(rb"(?m)^[ \t]*END[ \t]*\r?$", raw)
    if m is None:
        raise SSMCInputError("no END line: the metadata file is truncated", file=path, field="END")
    body, tail = raw[:m.end()], raw[m.end():]
    if b"\x00" in body:
        raise SSMCInputError("NUL bytes before the END line: not an MTL text file", file=path, field="MTL")
    if tail.replace(b"\x00", b"").strip():
        raise SSMCInputError("text after the END line", file=path, field="END")
    try:
        text = body.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise SSMCInputError(f"not UTF-8 text ({exc.reason} at byte {exc.start})", file=path, field="MTL") from None
    root: dict = {"_lines": {}}
    stack = [("", root)]
    for n, line in enumerate(text.splitlines(), start=1):
        s = line.strip()
        if not s:
            continue
        if s == "END":
            break
        if "=" not in s:
            raise SSMCInputError(f"line {n}: not KEY = VALUE: {s[:60]!r}", file=path, field=f"line {n}")
        key, val = (x.strip() for x in s.split("=", 1))
        if not _KEY.match(key):
            raise SSMCInputError(f"line {n}: {key[:40]!r} is not a metadata key", file=path, field=f"line {n}")
        if key == "GROUP":
            g: dict = {"_lines": {}}
            cur = stack[-1][1]
            if val in cur:
                raise SSMCInputError(f"line {n}: GROUP {val} appears twice", file=path, field=val)
            cur[val] = g
            cur["_lines"][val] = n
            stack.append((val, g))
        elif key == "END_GROUP":
            if len(stack) == 1 or stack[-1][0] != val:
                raise SSMCInputError(f"line {n}: END_GROUP = {val} closes "
                                     f"{'no group' if len(stack) == 1 else 'GROUP ' + stack[-1][0]}",
                                     file=path, field=val)
            stack.pop()
        else:
            cur = stack[-1][1]
            if key in cur:
                raise SSMCInputError(f"line {n}: {key} appears twice in GROUP {stack[-1][0]}", file=path, field=key)
            cur[key] = _mtl_value(val, file=path, line_no=n, key=key)
            cur["_lines"][key] = n
    if len(stack) > 1:
        raise SSMCInputError(f"GROUP {stack[-1][0]} is never closed (END_GROUP missing): the metadata file "
                             "is truncated or damaged", file=path, field=stack[-1][0])
    return root


def _flat(tree, out=None, where=""):
    """{KEY: (value, group path)} over the whole tree; a key in two groups with different values
    is kept as a list of both (the caller refuses it where it matters)."""
    out = {} if out is None else out
    for k, v in tree.items():
        if k == "_lines":
            continue
        if isinstance(v, dict):
            _flat(v, out, f"{where}{k}.")
        elif k in out and out[k][0] != v:
            out[k] = (out[k][0], out[k][1], (v, f"{where}{k}"))
        else:
            out.setdefault(k, (v, f"{where}{k}"))
    return out


@dataclass
class LandsatBand:
    """One band of a Level-1 product: id ("1" .. "11", "6_VCID_1"), file name in the folder, gain
    (RADIANCE_MULT, W m^-2 sr^-1 um^-1 per DN), offset (RADIANCE_ADD, W m^-2 sr^-1 um^-1),
    QUANTIZE_CAL_MIN/MAX (DN), RADIANCE_MINIMUM/MAXIMUM (W m^-2 sr^-1 um^-1, or None), thermal."""
    band_id: str
    file: str
    gain: float
    offset: float
    qcal_min: int | None
    qcal_max: int | None
    radiance_min: float | None
    radiance_max: float | None
    thermal: bool

    @property
    def name(self):
        return f"B{self.band_id}"


@dataclass
class LandsatProduct:
    """A Level-1 product folder's metadata (module doc)."""
    folder: Path
    mtl: Path
    spacecraft: str
    sensor_id: str
    sensor: str                   # core.sensing.srf sensor name
    scene_id: str
    date: str                     # DATE_ACQUIRED, ISO
    time_utc: str                 # ISO-8601 UTC of the scene centre
    sun_azimuth_deg: float        # clockwise from north
    sun_elevation_deg: float
    earth_sun_distance_au: float
    earth_sun_distance_from: str
    bands: list = field(default_factory=list)
    raw: dict = field(default_factory=dict)
    sun_check: dict | None = None

    def band(self, band_id):
        for b in self.bands:
            if b.band_id == str(band_id):
                return b
        raise KeyError(band_id)

    @property
    def reflective(self):
        return [b for b in self.bands if not b.thermal]

    def to_dict(self) -> dict:
        return {"format": "landsat-l1", "folder": str(self.folder), "mtl": str(self.mtl),
                "spacecraft": self.spacecraft, "sensor_id": self.sensor_id, "sensor": self.sensor,
                "scene_id": self.scene_id, "date": self.date, "time_utc": self.time_utc,
                "sun": {"azimuth_deg": self.sun_azimuth_deg, "elevation_deg": self.sun_elevation_deg,
                        "source": "MTL SUN_AZIMUTH / SUN_ELEVATION (scene centre)", "check": self.sun_check},
                "earth_sun_distance_au": self.earth_sun_distance_au,
                "earth_sun_distance_from": self.earth_sun_distance_from,
                "units": {"gain": "W m^-2 sr^-1 um^-1 per DN", "offset": "W m^-2 sr^-1 um^-1",
                          "radiance": "W m^-2 sr^-1 um^-1", "qcal": "DN"},
                "bands": [{"id": b.band_id, "name": b.name, "file": b.file, "gain": b.gain, "offset": b.offset,
                           "qcal_min": b.qcal_min, "qcal_max": b.qcal_max, "radiance_min": b.radiance_min,
                           "radiance_max": b.radiance_max, "thermal": b.thermal} for b in self.bands]}


def _decimals(v) -> int:
    s = repr(float(v)) if not isinstance(v, str) else v
    if "e" in s or "E" in s:
        return 6
    return len(s.split(".")[1]) if "." in s else 0


def find_mtl(folder) -> Path:
    """The folder's one *_MTL.txt (SSMCInputError naming the folder otherwise)."""
    folder = Path(folder)
    if not folder.is_dir():
        raise SSMCInputError("not a folder (a Landsat Level-1 product folder holds the band GeoTIFFs and "
                             "the *_MTL.txt)", file=folder, field="PRODUCT")
    found = sorted(p for p in folder.iterdir() if p.name.upper().endswith("_MTL.TXT"))
    if not found:
        raise SSMCInputError("no *_MTL.txt metadata file in the product folder", file=folder, field="MTL")
    if len(found) > 1:
        raise SSMCInputError(f"{len(found)} *_MTL.txt files ({', '.join(p.name for p in found)}): one product "
                             "per folder", file=folder, field="MTL")
    return found[0]


def read_landsat_product(folder) -> LandsatProduct:
    """The metadata of a Level-1 product folder, checked (module doc)."""
    from ..classification import classify_inputs as V
    from ..files.atomic import check_plain_name
    from .srf import THERMAL
    folder = Path(folder)
    mtl = find_mtl(folder)
    tree = parse_mtl(mtl)
    flat = _flat(tree)
    F = mtl

    def get(key, *, required=True, kind=None):
        if key not in flat:
            if required:
                raise SSMCInputError("missing", file=F, field=key)
            return None
        ent = flat[key]
        if len(ent) > 2:
            raise SSMCInputError(f"{key} has two different values ({ent[0]!r} in {ent[1]}, {ent[2][0]!r} in "
                                 f"{ent[2][1]}): inconsistent metadata", file=F, field=key)
        v = ent[0]
        if kind == "number" and (isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v)):
            raise SSMCInputError(f"expected a number, got {v!r}", file=F, field=key)
        if kind == "string" and not isinstance(v, str):
            raise SSMCInputError(f"expected a string, got {v!r}", file=F, field=key)
        return v

    spacecraft = get("SPACECRAFT_ID", kind="string")
    sensor_id = get("SENSOR_ID", kind="string")
    sensor = SENSOR_OF.get((spacecraft, sensor_id))
    if sensor is None:
        raise SSMCInputError(f"{spacecraft} {sensor_id} is not a Landsat sensor this reader knows "
                             f"({', '.join(' '.join(k) for k in SENSOR_OF)})", file=F, field="SENSOR_ID")
    scene_id = get("LANDSAT_SCENE_ID", required=False) or get("LANDSAT_PRODUCT_ID", required=False) or mtl.stem
    date = str(get("DATE_ACQUIRED"))
    try:
        d = _dt.date.fromisoformat(date)
    except ValueError:
        raise SSMCInputError(f"{date!r} is not a date (YYYY-MM-DD)", file=F, field="DATE_ACQUIRED") from None
    tstr = str(get("SCENE_CENTER_TIME"))
    m = re.fullmatch(r"(\d{2}):(\d{2}):(\d{2}(?:\.\d+)?)Z?", tstr)
    if not m or int(m.group(1)) > 23 or int(m.group(2)) > 59 or float(m.group(3)) >= 61:
        raise SSMCInputError(f"{tstr!r} is not a UTC time (HH:MM:SS.sssZ)", file=F, field="SCENE_CENTER_TIME")
    sec = float(m.group(3))
    t = _dt.datetime(d.year, d.month, d.day, int(m.group(1)), int(m.group(2)), int(sec),
                     int(round((sec - int(sec)) * 1e6)) % 1000000, tzinfo=_dt.timezone.utc)
    az = V.number(get("SUN_AZIMUTH"), V.AZIMUTH, file=F, field="SUN_AZIMUTH")
    el = V.number(get("SUN_ELEVATION"), V.SUN_ELEVATION, file=F, field="SUN_ELEVATION")
    esd = get("EARTH_SUN_DISTANCE", required=False)
    if esd is not None:
        esd_v = V.number(esd, V.Num(0.95, 1.05, unit="AU"), file=F, field="EARTH_SUN_DISTANCE")
        esd_from = "MTL EARTH_SUN_DISTANCE"
    else:
        from ..physics.solar import _position, julian_day
        esd_v = float(_position(0.0, 0.0, julian_day(t), 0.0, 69.0, False).distance_au)
        esd_from = "core.physics.solar (Meeus ch. 25) at DATE_ACQUIRED + SCENE_CENTER_TIME (the MTL has no EARTH_SUN_DISTANCE)"

    corners = [get(f"CORNER_{c}_{q}_PRODUCT", required=False) for c in ("UL", "UR", "LL", "LR") for q in ("LAT", "LON")]
    sun_check = None
    if all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in corners):
        from ..physics.solar import sun_position
        lat_c, lon_c = float(np.mean(corners[0::2])), float(np.mean(corners[1::2]))
        if -90 <= lat_c <= 90 and -180 <= lon_c <= 180:
            sp = sun_position(lat_c, lon_c, t)
            daz = (float(az) - sp.azimuth_deg + 180.0) % 360.0 - 180.0
            sun_check = {"latitude_deg": lat_c, "longitude_deg": lon_c, "azimuth_deg": sp.azimuth_deg,
                         "elevation_deg": sp.elevation_deg, "d_azimuth_deg": daz,
                         "d_elevation_deg": float(el) - sp.elevation_deg,
                         "how": "core.physics.solar at the mean of the MTL's CORNER_*_PRODUCT and the acquisition time"}
            for key, diff in (("SUN_ELEVATION", sun_check["d_elevation_deg"]), ("SUN_AZIMUTH", daz)):
                if abs(diff) > SUN_CHECK_DEG:
                    raise SSMCInputError(
                        f"inconsistent metadata: {key} {float(el if key == 'SUN_ELEVATION' else az):.4f} deg, but the "
                        f"sun at the scene centre ({lat_c:.3f}, {lon_c:.3f}) deg on DATE_ACQUIRED {date} "
                        f"SCENE_CENTER_TIME {tstr} is at {sp.elevation_deg if key == 'SUN_ELEVATION' else sp.azimuth_deg:.4f} "
                        f"deg ({diff:+.3f} deg; at most {SUN_CHECK_DEG} expected)", file=F, field=key)

    # the band table: FILE_NAME_BAND_n and RADIANCE_MULT/ADD_BAND_n must name the same bands
    def ids(prefix):
        return {k[len(prefix):] for k in flat if k.startswith(prefix)}
    files = ids("FILE_NAME_BAND_")
    files = {b for b in files if b[:1].isdigit()}          # FILE_NAME_BAND_QUALITY is no band
    mult, add = ids("RADIANCE_MULT_BAND_"), ids("RADIANCE_ADD_BAND_")
    if not files:
        raise SSMCInputError("no FILE_NAME_BAND_n entries: no bands", file=F, field="FILE_NAME_BAND_1")
    for what, have in (("RADIANCE_MULT_BAND_", mult), ("RADIANCE_ADD_BAND_", add)):
        missing = sorted(files - have, key=_band_key)
        extra = sorted(have - files, key=_band_key)
        if missing or extra:
            b = (missing or extra)[0]
            raise SSMCInputError(
                f"inconsistent band count: FILE_NAME_BAND_* names {len(files)} bands "
                f"({', '.join(sorted(files, key=_band_key))}), {what}* {len(have)}"
                + (f"; no {what}{b} for band {b}" if missing else f"; {what}{b} has no FILE_NAME_BAND_{b}"),
                file=F, field=f"{what}{b}" if missing else f"FILE_NAME_BAND_{b}")
    thermal_ids = THERMAL.get(sensor, ())
    bands = []
    for b in sorted(files, key=_band_key):
        name = get(f"FILE_NAME_BAND_{b}", kind="string")
        why = check_plain_name(name)
        if why:
            raise SSMCInputError(f"names {why}: a band file is a plain name inside the product folder", file=F,
                                 field=f"FILE_NAME_BAND_{b}")
        gain = get(f"RADIANCE_MULT_BAND_{b}", kind="number")
        off = get(f"RADIANCE_ADD_BAND_{b}", kind="number")
        if not gain > 0:
            raise SSMCInputError(f"gain {gain} W m^-2 sr^-1 um^-1 per DN must be > 0", file=F,
                                 field=f"RADIANCE_MULT_BAND_{b}")
        qmin = get(f"QUANTIZE_CAL_MIN_BAND_{b}", required=False, kind=None)
        qmax = get(f"QUANTIZE_CAL_MAX_BAND_{b}", required=False, kind=None)
        lmin = get(f"RADIANCE_MINIMUM_BAND_{b}", required=False)
        lmax = get(f"RADIANCE_MAXIMUM_BAND_{b}", required=False)
        for key, v in ((f"QUANTIZE_CAL_MIN_BAND_{b}", qmin), (f"QUANTIZE_CAL_MAX_BAND_{b}", qmax)):
            if v is not None and (isinstance(v, bool) or not isinstance(v, int) or v < 0):
                raise SSMCInputError(f"expected a DN (integer >= 0), got {v!r}", file=F, field=key)
        if qmin is not None and qmax is not None and not qmin < qmax:
            raise SSMCInputError(f"QUANTIZE_CAL_MIN {qmin} must be below QUANTIZE_CAL_MAX {qmax}", file=F,
                                 field=f"QUANTIZE_CAL_MAX_BAND_{b}")
        # the MTL's own radiance range at QCAL_MIN / MAX agrees with gain and offset to the printed digits
        for q, lv, key in ((qmin, lmin, f"RADIANCE_MINIMUM_BAND_{b}"), (qmax, lmax, f"RADIANCE_MAXIMUM_BAND_{b}")):
            if q is None or lv is None:
                continue
            if isinstance(lv, bool) or not isinstance(lv, (int, float)) or not math.isfinite(lv):
                raise SSMCInputError(f"expected a number, got {lv!r}", file=F, field=key)
            tol = (0.5 * 10.0 ** -_decimals(gain) * q + 0.5 * 10.0 ** -_decimals(off)
                   + 0.5 * 10.0 ** -_decimals(lv))
            pred = gain * q + off
            if abs(pred - lv) > tol * (1 + 1e-9):
                raise SSMCInputError(
                    f"inconsistent calibration: RADIANCE_MULT_BAND_{b} x {q} + RADIANCE_ADD_BAND_{b} = {pred:.6g} "
                    f"W m^-2 sr^-1 um^-1, the MTL's {key} is {lv} (differs by {abs(pred - lv):.3g}, the printed "
                    f"digits allow {tol:.3g})", file=F, field=key)
        bands.append(LandsatBand(band_id=b, file=name, gain=float(gain), offset=float(off),
                                 qcal_min=qmin, qcal_max=qmax, radiance_min=None if lmin is None else float(lmin),
                                 radiance_max=None if lmax is None else float(lmax),
                                 thermal=b.split("_")[0] in thermal_ids))
    raw = {k: v[0] for k, v in flat.items()}
    return LandsatProduct(folder=folder, mtl=mtl, spacecraft=spacecraft, sensor_id=sensor_id, sensor=sensor,
                          scene_id=str(scene_id), date=d.isoformat(), time_utc=t.isoformat().replace("+00:00", "Z"),
                          sun_azimuth_deg=float(az), sun_elevation_deg=float(el), earth_sun_distance_au=esd_v,
                          earth_sun_distance_from=esd_from, bands=bands, raw=raw, sun_check=sun_check)


def _band_key(b):
    head = b.split("_")[0]
    return (int(head) if head.isdigit() else 999, b)


# --- rasters on the DEM grid --------------------------------------------------------------------------

def _on_dem(values, nodata_mask, g, dem, *, file, field, resample):
    """(float64 values on the DEM grid with NaN at nodata, info): values as read with their nodata
    mask and georeference `g`; bilinear through core.terrain.dem.resample_to_dem unless on the grid
    already (resample None: refused then)."""
    from ..terrain.dem import resample_to_dem
    if resample not in (None, "bilinear"):
        raise SSMCInputError(f"unknown resampling {resample!r} (bilinear or None)", field="resample")
    if resample is None and not on_dem_grid(values.shape, g, dem):
        raise SSMCInputError(f"the band is not on the DEM's grid ({g['crs']}, {values.shape[0]} x {values.shape[1]} px "
                             f"of {g['sx']:g} x {g['sy']:g}, first centre ({g['x0']:.3f}, {g['y0']:.3f}); DEM "
                             f"{dem.crs}, {dem.shape[0]} x {dem.shape[1]}, first centre "
                             f"{tuple(round(v, 3) for v in dem.georef.get('first_centre_src', ()))}); resampling "
                             "is off (resample=None): give the band on the DEM grid, or allow bilinear resampling",
                             file=file, field="georeference")
    g2 = dict(g, nodata=None)
    filled = np.where(nodata_mask, 0.0, values).astype(np.float64)
    out, info = resample_to_dem(filled, g2, dem, file=file, field=field)
    if nodata_mask.any():
        m, _ = resample_to_dem(nodata_mask.astype(np.float64), g2, dem, file=file, field=field)
        out = np.where(m > 0, np.nan, out)
    else:
        out = out.copy()
    out[~dem.valid] = np.nan
    return out, info


def on_dem_grid(shape, g, dem) -> bool:
    """True when a raster of `shape` with georeference `g` (core.terrain.rasters.read_geotiff's) is on the
    DEM's grid: same CRS (PROJ's equals; one side without a CRS: the numbers decide), same shape,
    first cell centre within 1/100 pixel and the same spacing (core.terrain.dem.resample_to_dem's test)."""
    from ..terrain.georef import parse_crs
    if tuple(shape) != tuple(dem.shape):
        return False
    if "first_centre_src" not in dem.georef:
        return True
    a, b = dem.georef.get("crs_wkt"), g.get("extra", {}).get("crs_wkt")
    if a and b and not parse_crs(a).equals(parse_crs(b), ignore_axis_order=True):
        return False
    x0, y0 = dem.georef["first_centre_src"]
    sx, sy = dem.georef["pixel_size_src"]
    return not (abs(g["x0"] - x0) > 0.01 * sx or abs(g["y0"] - y0) > 0.01 * sy
                or abs(g["sx"] - sx) > 1e-6 * sx or abs(g["sy"] - sy) > 1e-6 * sy)


def _sun_at_dem_centre(dem, time_utc):
    """core.physics.solar's sun (deg) at the DEM's centre and the acquisition time: recorded always, used
    with sun="dem_centre" (the imagery command's default); None where the DEM has no CRS PROJ knows."""
    from ..terrain.georef import crs_transformer
    from ..physics.solar import sun_position
    wkt = dem.georef.get("crs_wkt")
    if not wkt:
        return None
    try:
        lon, lat = crs_transformer(wkt, "EPSG:4326").transform(*dem.origin)
        sp = sun_position(lat, lon, time_utc)
    except Exception:            # PROJ cannot place it: nothing to record
        return None
    return {"latitude_deg": float(lat), "longitude_deg": float(lon), "azimuth_deg": sp.azimuth_deg,
            "elevation_deg": sp.elevation_deg, "how": "core.physics.solar at the DEM's centre and the acquisition time "
            "(used with sun='dem_centre'; meta['sun_used'] says which sun the geometry has)"}


def _load_dem(dem, dem_options):
    from ..terrain.dem import DEM, read_dem
    if isinstance(dem, DEM):
        return dem
    p = Path(dem)
    if not p.exists():
        raise SSMCInputError("DEM not found", file=p, field="--dem")
    return read_dem(p, **(dem_options or {}))


def _noise_model(names, gains, noise_dn):
    """core.sensing.noise-style model of a Level-1 product: sigma_b = gain_b sqrt(noise_dn^2 + 1/12)."""
    r = E_PER_DN * math.sqrt(noise_dn ** 2 + 1.0 / 12.0)
    return {"enabled": True, "model": "landsat-l1", "bands": list(names), "applied": [True] * len(names),
            "electrons_per_radiance": [E_PER_DN / g for g in gains], "read_noise_e": r, "quantise": False,
            "noise_dn": noise_dn, "dn_step_w_m2_sr_um": list(gains),
            "note": f"assumed detector noise {noise_dn} DN rms plus quantisation (1/12 DN^2), scaled by each "
                    f"band's RADIANCE_MULT; notional {E_PER_DN:g} electrons per DN (shot noise negligible)",
            "variance": "var(L) = L / k + (read_noise_e / k)^2, k = E_PER_DN / gain (W m^-2 sr^-1 um^-1)^2"}


def _finish_image(*, dem, planes, names, bandset, srf_rec, full_bands, sun_az, sun_el, view, atmosphere,
                  distance_factor, noise, h_function, source, meta, file, radiance_for_dark=True,
                  atmosphere_file=None, band_where=None):
    """Geometry, atmosphere and the Image (shared by both readers)."""
    from . import atmosphere as A
    from ..classification import classify_inputs as V
    from ..classification.classify import Image, terrain_geometry
    vz, vaz = view
    V.number(vz, V.VIEW_ZENITH, file=None, field="view.zenith_deg")
    V.number(vaz, V.AZIMUTH, file=None, field="view.azimuth_deg")
    t = terrain_geometry(dem, math.radians(sun_az), math.radians(sun_el), math.radians(vz), math.radians(vaz))
    rad = np.stack(planes, -1)
    valid = t["valid"] & np.all(np.isfinite(rad), -1)
    if not valid.any():
        if not t["valid"].any():
            raise SSMCInputError("the DEM has no valid sample", file=dem.source, field="dem")
        fin = [int(np.isfinite(rad[..., k])[t["valid"]].sum()) for k in range(rad.shape[-1])]
        k = int(np.argmin(fin))
        f, fld = band_where[k] if band_where else (file, names[k])
        raise SSMCInputError(f"no valid pixel: band {names[k]} has data in {fin[k]} of the "
                             f"{int(t['valid'].sum())} DEM cells with elevation (nodata everywhere else)",
                             file=f, field=fld)
    cfg = A.check_config(atmosphere, names, file=atmosphere_file)
    mean_z = float(np.nanmean(dem.elevation_m))
    dark = {n: rad[..., k][valid] for k, n in enumerate(names)} if radiance_for_dark else None
    rec = A.band_atmosphere(full_bands, cfg, sun_zenith_deg=90.0 - sun_el, view_zenith_deg=vz,
                            distance_factor=distance_factor, elevation_m=mean_z, radiance=dark, file=file)
    g = t["layers"]
    x, y = t["x"], t["y"]
    meta = {**meta, "atmosphere": rec, "srf": srf_rec, "dem": str(dem.source),
            "geometry": {"to_sun": t["to_sun"].tolist(), "to_view": t["to_view"].tolist(),
                         "sun_azimuth_deg": sun_az, "sun_elevation_deg": sun_el, "view_zenith_deg": vz,
                         "view_azimuth_deg": vaz, "dem_geographic": dem.geographic,
                         **({"projection_max_scale_error": dem.georef.get("projection_max_scale_error")}
                            if dem.geographic else {})},
            "warnings": list(meta.get("warnings", [])) + list(srf_rec.get("warnings", [])) + list(rec["notes"])}
    return Image(radiance=rad.astype(np.float32), incidence_deg=g["geometry.incidence_deg"].astype(np.float32),
                 emission_deg=g["geometry.emission_deg"].astype(np.float32),
                 azimuth_deg=np.nan_to_num(g["geometry.azimuth_deg"]).astype(np.float32),
                 sun_visibility=t["sun_visibility"], sky_view=np.nan_to_num(t["sky_view"], nan=1.0).astype(np.float32),
                 valid=valid, bands=bandset, direct=np.asarray(rec["direct_w_m2_um"]),
                 sky=np.asarray(rec["sky_w_m2_um"]), transmittance=np.asarray(rec["transmittance"]),
                 path_radiance=np.asarray(rec["path_radiance_w_m2_sr_um"]), noise=noise,
                 sun_zenith_deg=90.0 - sun_el, h_function=h_function,
                 normal_z=t["normals"][..., 2].astype(np.float32), position=np.stack([x, y], -1).astype(np.float32),
                 truth=None, source=str(source), meta=meta)


# --- co-registration of the DEM to the image --------------------------------------------------------

#: the largest DEM-to-image offset searched, pixels (each axis): 60 m at 30 m, twice the Landsat
#: Level-1 geolocation accuracy of the era and above any half-pixel convention slip
COREG_MAX_SHIFT_PX = 2.0
#: the pixels the offset is estimated on: sunlit, NDVI of the flat reflectance above this (one dense
#: cover, the forest stratum's threshold core.fit.imagefit.STRATA: across covers the radiance's own
#: pattern, e.g. water in the valleys, pulls the correlation's optimum away from the terrain's)
COREG_NDVI = 0.80
#: fewest such pixels (fewer: no shift is estimated, said in the record)
COREG_MIN_PIXELS = 2000
#: an estimated shift smaller than this (pixels, both axes) is not applied
COREG_MIN_SHIFT_PX = 0.05
#: resampling of the shifted DEM: cubic B-spline (scipy.ndimage order 3) of the elevation
COREG_ORDER = 3


def shift_dem(dem, shift_px, *, order=COREG_ORDER):
    """A copy of `dem` whose elevation at cell (r, c) is the DEM's at (r - dr, c - dc) (shift_px =
    (dr, dc) pixels, rows down, columns right; scipy.ndimage.shift's convention), resampled by a
    cubic B-spline (NaN samples filled from their nearest neighbour for the spline, NaN again
    after); cells whose source lies outside the grid are NaN (no elevation there). Same grid and
    georeference; the shift is recorded in georef["coregistration_shift_px"]."""
    import dataclasses

    from scipy import ndimage
    dr, dc = (float(v) for v in shift_px)
    z = np.asarray(dem.elevation_m, np.float64)
    nan = ~np.isfinite(z)
    if nan.all():
        return dem
    if nan.any():
        ii = ndimage.distance_transform_edt(nan, return_distances=False, return_indices=True)
        zf = z[tuple(ii)]
    else:
        zf = z
    out = ndimage.shift(zf, (dr, dc), order=order, mode="nearest")
    hole = ndimage.shift(nan.astype(np.float64), (dr, dc), order=1, mode="constant", cval=1.0) > 0.0
    r = np.arange(z.shape[0])[:, None] - dr
    c = np.arange(z.shape[1])[None, :] - dc
    outside = (r < 0) | (r > z.shape[0] - 1) | (c < 0) | (c > z.shape[1] - 1)
    out = np.where(hole | outside, np.nan, out)
    return dataclasses.replace(dem, elevation_m=out, georef={**dem.georef, "coregistration_shift_px": [dr, dc]})


def estimate_dem_shift(img, dem, *, ndvi_min=COREG_NDVI, max_shift_px=COREG_MAX_SHIFT_PX,
                       min_pixels=COREG_MIN_PIXELS):
    """((dr, dc) pixels, record): the shift of the DEM (shift_dem's convention) that maximises the
    mean over the bands of the correlation between the at-sensor radiance and cos i (the DEM's
    facet normals, core.terrain.skyview.facet_normals, against the sun) over the sunlit pixels of one dense
    cover (NDVI > ndvi_min of the flat reflectance, core.sensing.topocorr.flat_reflectance; none within
    ceil(max_shift_px) + 1 cells of the edge). The illumination of a slope moves the radiance of
    every band together, so the image and the DEM describe the same ground where that correlation
    peaks (shaded-relief matching). A 0.5-pixel grid over +-max_shift_px, then Nelder-Mead from its
    best node (xatol 0.01 px). A peak on the search's edge is not applied (said in the record), nor
    one below COREG_MIN_SHIFT_PX, nor one from fewer than min_pixels pixels."""
    from scipy import ndimage
    from scipy.optimize import minimize

    from ..terrain import skyview
    from ..fit.imagefit import NIR_UM, RED_UM, band_index
    from .topocorr import COS_I_MIN, flat_reflectance
    rec = {"method": "shaded-relief matching: the DEM shift (cubic B-spline) maximising the mean over bands of "
                     f"corr(radiance, cos i) on sunlit pixels with NDVI > {ndvi_min:g} "
                     "(core.sensing.imagery.estimate_dem_shift)", "max_shift_px": max_shift_px, "applied": False}
    rho = flat_reflectance(img)
    red, nir = band_index(img, RED_UM, "red"), band_index(img, NIR_UM, "near-infrared")
    with np.errstate(invalid="ignore", divide="ignore"):
        v = (rho[..., nir] - rho[..., red]) / (rho[..., nir] + rho[..., red])
    ci0 = np.cos(np.radians(img.incidence_deg.astype(np.float64)))
    m = img.valid & (img.sun_visibility >= 1.0) & (ci0 > COS_I_MIN) & (np.nan_to_num(v) > ndvi_min)
    edge = int(math.ceil(max_shift_px)) + 1
    m[:edge], m[-edge:], m[:, :edge], m[:, -edge:] = False, False, False, False
    rec["pixels"] = int(m.sum())
    if rec["pixels"] < min_pixels:
        rec["why_not"] = f"{rec['pixels']} pixels with NDVI > {ndvi_min:g} (at least {min_pixels} needed)"
        return (0.0, 0.0), rec
    z = np.asarray(dem.elevation_m, np.float64)
    zf = np.where(np.isfinite(z), z, np.nanmean(z))
    spacing = tuple(abs(float(x)) for x in dem.pixel_size_m)
    to_sun = np.asarray(img.meta["geometry"]["to_sun"], np.float64)
    rad = img.radiance[m].astype(np.float64)
    rad = (rad - rad.mean(0)) / rad.std(0)

    def corr(p):
        n = skyview.facet_normals(ndimage.shift(zf, p, order=COREG_ORDER, mode="nearest"), spacing)
        c = n[m] @ to_sun
        c = (c - c.mean()) / c.std()
        return (rad * c[:, None]).mean(0)

    nodes = np.arange(-max_shift_px, max_shift_px + 1e-9, 0.5)
    grid = [(a, b) for a in nodes for b in nodes]
    vals = [-float(corr(p).mean()) for p in grid]
    p0 = grid[int(np.argmin(vals))]
    r = minimize(lambda p: -float(corr(p).mean()), p0, method="Nelder-Mead", options={"xatol": 0.01, "fatol": 1e-7})
    dr, dc = (float(x) for x in r.x)
    sx, sy = (abs(float(x)) for x in dem.pixel_size_m)
    rec.update({"shift_px": [dr, dc], "corr_before": corr((0.0, 0.0)).tolist(), "corr_after": corr((dr, dc)).tolist(),
                "dem_sampled_offset_m": {"east": -dc * sx, "north": dr * sy},
                "note": "the DEM's elevation at each pixel is taken dem_sampled_offset_m (local metres) away from "
                        "the pixel's nominal position: the DEM's relief lies that far from the image's",
                "evaluations": int(r.nfev) + len(grid)})
    if max(abs(dr), abs(dc)) >= max_shift_px - 1e-6:
        rec["why_not"] = f"the optimum lies on the search's edge ({max_shift_px:g} px): not applied"
        return (0.0, 0.0), rec
    if max(abs(dr), abs(dc)) < COREG_MIN_SHIFT_PX:
        rec["why_not"] = f"below {COREG_MIN_SHIFT_PX} px: not applied"
        return (0.0, 0.0), rec
    rec["applied"] = True
    return (dr, dc), rec


# --- Landsat Level-1 --------------------------------------------------------------------------------

def read_landsat_l1(folder, dem, *, atmosphere=None, bands=None, view=(0.0, 0.0), noise_dn=NOISE_DN,
                    h_function="exact", resample="bilinear", dem_options=None, atmosphere_file=None,
                    sun="product", coregister=False):
    """A Landsat Level-1 product folder and its DEM -> core.classification.classify.Image (module doc).
    coregister: estimate the DEM's offset against the image (estimate_dem_shift) and, where one is
    found, redo the geometry on the shifted DEM (shift_dem); meta["coregistration"] records it.
    atmosphere_file: the file `atmosphere` was read from, named in its errors (None: none).
    sun: "product" (the MTL's SUN_AZIMUTH / SUN_ELEVATION, for the scene centre) or "dem_centre"
    (core.physics.solar at the DEM's centre and SCENE_CENTER_TIME: on the shared subset, 64 km from the
    scene centre, 0.44 deg higher and 0.48 deg further east than the MTL's)."""
    from ..classification import classify_inputs as V
    from ..classification.classify import check_radiance
    from ..terrain.rasters import read_geotiff
    from .srf import full_response_bands, sensor_bands
    prod = read_landsat_product(folder)
    F = prod.mtl
    if bands is None:
        chosen = prod.reflective
    else:
        chosen = []
        for b in bands:
            try:
                chosen.append(prod.band(str(b).lstrip("Bb")))
            except KeyError:
                raise SSMCInputError(f"the product has no band {b!r} (bands "
                                     f"{', '.join(x.band_id for x in prod.bands)})", file=F, field="bands") from None
    thermal = [b.name for b in chosen if b.thermal]
    if thermal:
        raise SSMCInputError(f"thermal band(s) {thermal}: the classifier's forward model needs reflected "
                             "sunlight", file=F, field="bands")
    if not chosen:
        raise SSMCInputError("no reflective band", file=F, field="bands")
    V.h_function(h_function, file=None, field="h_function")
    nd = V.number(noise_dn, V.Num(0.0, 255.0, unit="DN"), file=None, field="noise_dn")
    dem = _load_dem(dem, dem_options)
    bandset, srf_rec = sensor_bands(prod.sensor, [b.band_id.split("_")[0] for b in chosen], file=F)
    full = full_response_bands(bandset, srf_rec)
    names = list(bandset.names)
    planes, calib, nodata, resampled = [], {}, {}, {}
    for b, name in zip(chosen, names):
        f = prod.folder / b.file
        fld = f"FILE_NAME_BAND_{b.band_id}"
        if not f.exists():
            raise SSMCInputError(f"band file {b.file} is not in the product folder", file=F, field=fld)
        from ..files.textread import check_regular_file
        check_regular_file(f, field=fld, what="band GeoTIFF")
        dn, g = read_geotiff(f, field=fld)                     # the band's own field
        if not np.issubdtype(dn.dtype, np.integer):
            raise SSMCInputError(f"Level-1 DN must be integers, the file holds {dn.dtype}", file=f, field="image")
        dn = dn.astype(np.int64)
        mask = np.zeros(dn.shape, bool)
        how = []
        if g.get("nodata") is not None and math.isfinite(g["nodata"]):
            mask |= dn == g["nodata"]
            how.append(f"GDAL_NODATA {g['nodata']:g}")
        if b.qcal_min is not None and b.qcal_min > 0:
            mask |= dn == 0
            how.append("DN 0 (Level-1 fill, below QUANTIZE_CAL_MIN)")
        live = dn[~mask]
        if live.size and b.qcal_max is not None and (live.max() > b.qcal_max or live.min() < 0):
            bad = int(live.max()) if live.max() > b.qcal_max else int(live.min())
            raise SSMCInputError(f"DN {bad} outside 0..QUANTIZE_CAL_MAX {b.qcal_max} (the band does not go with "
                                 "this MTL)", file=f, field=f"QUANTIZE_CAL_MAX_BAND_{b.band_id}")
        L = b.gain * dn + b.offset                                           # W m^-2 sr^-1 um^-1
        out, info = _on_dem(L, mask, g, dem, file=f, field=fld, resample=resample)
        if info.get("resampled") or info.get("warning"):
            resampled[name] = info
        planes.append(out)
        calib[name] = {"gain": b.gain, "offset": b.offset, "file": str(f), "equation": "L = gain DN + offset",
                       "unit": "W m^-2 sr^-1 um^-1"}
        nodata[name] = {"pixels": int(mask.sum()), "values": how}
    noise = _noise_model(names, [b.gain for b in chosen], nd)
    sun_here = _sun_at_dem_centre(dem, prod.time_utc)
    if sun not in ("product", "dem_centre"):
        raise SSMCInputError(f"unknown sun {sun!r} (product or dem_centre)", field="sun")
    if sun == "dem_centre" and sun_here is None:
        raise SSMCInputError("the DEM has no CRS PROJ can place: the sun at its centre is unknown", file=dem.source,
                             field="sun")
    s_az, s_el = ((prod.sun_azimuth_deg, prod.sun_elevation_deg) if sun == "product"
                  else (sun_here["azimuth_deg"], sun_here["elevation_deg"]))
    finish = dict(planes=planes, names=names, bandset=bandset, srf_rec=srf_rec, full_bands=full,
                        sun_az=s_az, sun_el=s_el, view=view,
                        atmosphere=atmosphere, distance_factor=1.0 / prod.earth_sun_distance_au ** 2, noise=noise,
                        h_function=h_function, source=F, file=F, atmosphere_file=atmosphere_file,
                        band_where=[(prod.folder / b.file, f"FILE_NAME_BAND_{b.band_id}") for b in chosen],
                        meta={"format": "landsat-l1", "input": "at-sensor radiance (Level-1 DN calibrated with the "
                              "MTL's RADIANCE_MULT / RADIANCE_ADD)", "product": prod.to_dict(), "calibration": calib,
                              "sun_at_dem_centre": sun_here, "sun_used": sun,
                              "nodata": nodata, **({"bands_resampled": resampled} if resampled else {}),
                              "view": {"zenith_deg": view[0], "azimuth_deg": view[1],
                                       "note": "orthographic; Landsat looks within 7.5 deg of nadir"}})
    img = _finish_image(dem=dem, **finish)
    # negative radiance after calibration beyond the noise: a wrong offset (core.classification.classify.check_radiance)
    try:
        check_radiance(img)
    except SSMCInputError as exc:
        k = next((i for i, n in enumerate(names) if f"'{n}'" in exc.message), None)
        if k is None:
            raise SSMCInputError(exc.message, file=F, field="bands") from None
        if "negative radiance" in exc.message:
            raise SSMCInputError(f"after calibration: {exc.message}", file=F,
                                 field=f"RADIANCE_ADD_BAND_{chosen[k].band_id}") from None
        raise SSMCInputError(exc.message, file=prod.folder / chosen[k].file, field=f"FILE_NAME_BAND_{chosen[k].band_id}") from None
    if coregister:
        shift, crec = estimate_dem_shift(img, dem)
        if crec["applied"]:
            img = _finish_image(dem=shift_dem(dem, shift), **finish)
        img.meta["coregistration"] = crec
    return img


# --- surface reflectance -------------------------------------------------------------------------------

#: reflectance factors accepted after scale/offset: below -REFLECTANCE_SLACK is not a reflectance
#: (noise around 0 in dark water stays), above MAX_REFLECTANCE a unit mistake (unscaled integers)
REFLECTANCE_SLACK = 0.05
MAX_REFLECTANCE = 2.0


def stack_band_id(sensor, name) -> str:
    """core.sensing.srf's band id of a stack's band name: Landsat "B4", "SR_B4", "4" -> "4"; Sentinel-2
    "B4", "B04" -> "B04", "B8A" stays; anything else is returned as it is (core.sensing.srf refuses it)."""
    from .srf import BAND_LIMITS_UM
    lim = BAND_LIMITS_UM.get(sensor, {})
    n = str(name).strip()
    if n in lim:
        return n
    m = re.fullmatch(r"(?:SR_)?B?(\d{1,2})", n, flags=re.IGNORECASE)
    if m and sensor.startswith("LANDSAT") and str(int(m.group(1))) in lim:
        return str(int(m.group(1)))
    m = re.fullmatch(r"B?(\d{1,2}|8A)", n, flags=re.IGNORECASE)
    if m and sensor.startswith("SENTINEL"):
        g = m.group(1).upper()
        bid = "B8A" if g == "8A" else f"B{int(g):02d}"
        if bid in lim:
            return bid
    return n


def gdal_band_names(path, nb):
    """Band descriptions of a GeoTIFF's GDAL_METADATA (tag 42112, <Item name="DESCRIPTION" sample="k"
    role="description">), or None."""
    import tifffile
    try:
        with tifffile.TiffFile(path) as tif:
            tag = tif.pages[0].tags.get(42112)
            xml = None if tag is None else str(tag.value)
    except Exception:
        return None
    if not xml:
        return None
    names = {}
    for m in re.finditer(r'<Item\s+([^>]*)>([^<]*)</Item>', xml):
        attrs = dict(re.findall(r'(\w+)="([^"]*)"', m.group(1)))
        if attrs.get("role") == "description" and "sample" in attrs:
            names[int(attrs["sample"])] = m.group(2).strip()
    if len(names) == nb and all(k in names for k in range(nb)):
        return [names[k] for k in range(nb)]
    return None


# --- surface-reflectance product metadata (Landsat Collection 2 Level-2 MTL, Sentinel-2 L2A XML) ----------

#: a Sentinel-2 metadata XML is tens of kB (MTD_TL.xml with its angle grids ~600 kB); larger is not one
MAX_XML_BYTES = 8 << 20
#: Sentinel-2 SPACECRAFT_NAME -> core.sensing.srf sensor
S2_SENSOR_OF = {"Sentinel-2A": "SENTINEL_2A_MSI", "Sentinel-2B": "SENTINEL_2B_MSI"}
#: the L2A product's band order of BOA_ADD_OFFSET band_id / Spectral_Information bandId (ESA's
#: Sentinel-2 Products Specification Document, used where the file has no Spectral_Information)
S2_BAND_ORDER = ("B01", "B02", "B03", "B04", "B05", "B06", "B07", "B08", "B8A", "B09", "B10", "B11", "B12")


def _xml_root(path, field):
    """The parsed root of a small metadata XML (no DOCTYPE / entities: parsed, never expanded)."""
    import xml.etree.ElementTree as ET

    from ..files.textread import read_bytes_bounded
    raw = read_bytes_bounded(path, max_bytes=MAX_XML_BYTES, field=field, what="Sentinel-2 metadata XML")
    if b"<!DOCTYPE" in raw or b"<!ENTITY" in raw:
        raise SSMCInputError("the XML declares a DOCTYPE / ENTITY: not a Sentinel-2 metadata file (refused, "
                             "never expanded)", file=path, field=field)
    try:
        return ET.fromstring(raw)
    except ET.ParseError as exc:
        raise SSMCInputError(f"not well-formed XML ({exc}): truncated or damaged", file=path, field=field) from None


def _local(tag):
    return tag.rsplit("}", 1)[-1]


def _find_all(root, name):
    return [e for e in root.iter() if _local(e.tag) == name]


def _xml_number(path, elem, name, spec):
    from ..classification import classify_inputs as V
    txt = (elem.text or "").strip()
    try:
        v = float(txt)
    except ValueError:
        raise SSMCInputError(f"{name} {txt[:40]!r} is not a number", file=path, field=name) from None
    return V.number(v, spec, file=path, field=name)


def _mtl_group(tree, name):
    """The first group called `name` anywhere in a parse_mtl tree (None if absent)."""
    for k, v in tree.items():
        if isinstance(v, dict):
            if k == name:
                return v
            g = _mtl_group(v, name)
            if g is not None:
                return g
    return None


def read_sr_metadata(paths) -> dict:
    """What a surface-reflectance product's metadata says about its stacked bands: `paths` one or
    more of a Landsat Collection 2 Level-2 `*_MTL.txt` (SPACECRAFT_ID / SENSOR_ID, DATE_ACQUIRED +
    SCENE_CENTER_TIME, SUN_AZIMUTH / SUN_ELEVATION, and per band REFLECTANCE_MULT_BAND_n /
    REFLECTANCE_ADD_BAND_n of GROUP LEVEL2_SURFACE_REFLECTANCE_PARAMETERS: 2.75e-5 and -0.2 in
    Collection 2; the Level-1 group's TOA values of the same names are not these), a Sentinel-2 L2A
    `MTD_MSIL2A.xml` (SPACECRAFT_NAME, PRODUCT_START_TIME, BOA_QUANTIFICATION_VALUE and per band
    BOA_ADD_OFFSET: R = (stored + offset) / quantification, i.e. scale 1 / 10000 and offset -1000 /
    10000 from processing baseline 04.00; without BOA_ADD_OFFSET the offset is 0) and its tile's
    `MTD_TL.xml` (Mean_Sun_Angle ZENITH_ANGLE / AZIMUTH_ANGLE, deg). Returns {sensor, sun:
    (azimuth_deg, elevation_deg) or None, time_utc, scale: {band id: factor}, offset: {band id:
    value}, nodata (the stored fill value: 0 for both), spacecraft, scene_id, sources}. Every value
    checked; a missing or impossible one is an SSMCInputError naming the file and the field."""
    from ..classification import classify_inputs as V
    out = {"sensor": None, "sun": None, "time_utc": None, "scale": {}, "offset": {}, "nodata": None,
           "spacecraft": None, "scene_id": None, "sources": []}
    for p in paths:
        p = Path(p)
        if not p.exists():
            raise SSMCInputError("product metadata file not found", file=p, field="--metadata")
        from ..files.textread import check_regular_file
        check_regular_file(p, field="--metadata", what="product metadata")
        with open(p, "rb") as fh:
            head = fh.read(512)
        if p.name.upper().endswith("_MTL.TXT") or head.lstrip().startswith(b"GROUP"):
            _sr_metadata_mtl(p, out, V)
        elif head.lstrip().startswith(b"<"):
            _sr_metadata_s2(p, out, V)
        else:
            raise SSMCInputError("neither a Landsat *_MTL.txt nor a Sentinel-2 metadata XML", file=p,
                                 field="--metadata")
        out["sources"].append(str(p))
    return out


def _sr_metadata_mtl(p, out, V):
    tree = parse_mtl(p)
    flat = _flat(tree)

    def get(key):
        if key not in flat:
            raise SSMCInputError("missing", file=p, field=key)
        return flat[key][0]
    sp, si = str(get("SPACECRAFT_ID")), str(get("SENSOR_ID"))
    sensor = SENSOR_OF.get((sp, si))
    if sensor is None:
        raise SSMCInputError(f"{sp} {si} is not a Landsat sensor this reader knows", file=p, field="SENSOR_ID")
    grp = _mtl_group(tree, "LEVEL2_SURFACE_REFLECTANCE_PARAMETERS")
    if grp is None:
        raise SSMCInputError("no GROUP LEVEL2_SURFACE_REFLECTANCE_PARAMETERS: not a Level-2 surface-reflectance "
                             "MTL (a Level-1 folder is read as the product itself)", file=p,
                             field="LEVEL2_SURFACE_REFLECTANCE_PARAMETERS")
    mult = {k[len("REFLECTANCE_MULT_BAND_"):]: v for k, v in grp.items() if k.startswith("REFLECTANCE_MULT_BAND_")}
    add = {k[len("REFLECTANCE_ADD_BAND_"):]: v for k, v in grp.items() if k.startswith("REFLECTANCE_ADD_BAND_")}
    if not mult or set(mult) != set(add):
        b = sorted(set(mult) ^ set(add)) or ["1"]
        raise SSMCInputError(f"inconsistent band count: REFLECTANCE_MULT_BAND_* for {sorted(mult)}, "
                             f"REFLECTANCE_ADD_BAND_* for {sorted(add)}", file=p,
                             field=f"REFLECTANCE_{'ADD' if b[0] in mult else 'MULT'}_BAND_{b[0]}")
    for b in mult:
        out["scale"][b] = V.number(mult[b], V.Num(0.0, 1.0, lo_open=True), file=p, field=f"REFLECTANCE_MULT_BAND_{b}")
        out["offset"][b] = V.number(add[b], V.Num(-10.0, 10.0), file=p, field=f"REFLECTANCE_ADD_BAND_{b}")
    out["sensor"], out["spacecraft"] = sensor, sp
    out["scene_id"] = flat.get("LANDSAT_PRODUCT_ID", (p.stem,))[0]
    out["sun"] = (V.number(get("SUN_AZIMUTH"), V.AZIMUTH, file=p, field="SUN_AZIMUTH"),
                  V.number(get("SUN_ELEVATION"), V.SUN_ELEVATION, file=p, field="SUN_ELEVATION"))
    d, t = str(get("DATE_ACQUIRED")), str(get("SCENE_CENTER_TIME")).rstrip("Z")
    try:
        out["time_utc"] = _dt.datetime.fromisoformat(f"{d}T{t[:15]}").replace(tzinfo=_dt.timezone.utc)
    except ValueError:
        raise SSMCInputError(f"{d!r} {t!r} is not a date and UTC time", file=p, field="SCENE_CENTER_TIME") from None
    out["nodata"] = 0            # Collection 2 Level-2 SR fill value


def _sr_metadata_s2(p, out, V):
    root = _xml_root(p, "--metadata")
    kind = _local(root.tag)
    if "User_Product" in kind:                                  # MTD_MSIL2A.xml
        if "Level-2A" not in kind:
            raise SSMCInputError(f"{kind}: not a Level-2A (surface reflectance) product", file=p, field=kind)
        names = _find_all(root, "SPACECRAFT_NAME")
        if not names:
            raise SSMCInputError("missing", file=p, field="SPACECRAFT_NAME")
        sc = (names[0].text or "").strip()
        if sc not in S2_SENSOR_OF:
            raise SSMCInputError(f"{sc!r}: no measured responses shipped for it (known: {', '.join(S2_SENSOR_OF)})",
                                 file=p, field="SPACECRAFT_NAME")
        st = _find_all(root, "PRODUCT_START_TIME")
        if not st:
            raise SSMCInputError("missing", file=p, field="PRODUCT_START_TIME")
        from ..physics.solar import parse_utc
        try:
            out["time_utc"] = parse_utc((st[0].text or "").strip())
        except SSMCInputError as exc:
            raise SSMCInputError(exc.message, file=p, field="PRODUCT_START_TIME") from None
        q = _find_all(root, "BOA_QUANTIFICATION_VALUE")
        if not q:
            raise SSMCInputError("missing: the stored integers' scale is unknown", file=p,
                                 field="BOA_QUANTIFICATION_VALUE")
        qv = _xml_number(p, q[0], "BOA_QUANTIFICATION_VALUE", V.Num(0.0, None, lo_open=True))
        order = {}
        for e in _find_all(root, "Spectral_Information"):
            if "bandId" in e.attrib and "physicalBand" in e.attrib:
                order[e.attrib["bandId"]] = stack_band_id(S2_SENSOR_OF[sc], e.attrib["physicalBand"])
        if not order:
            order = {str(k): b for k, b in enumerate(S2_BAND_ORDER)}
        offs = {}
        for e in _find_all(root, "BOA_ADD_OFFSET"):
            bid = e.attrib.get("band_id")
            if bid not in order:
                raise SSMCInputError(f"band_id {bid!r} is not a band of the product ({', '.join(sorted(order))})",
                                     file=p, field="BOA_ADD_OFFSET")
            offs[order[bid]] = _xml_number(p, e, f"BOA_ADD_OFFSET band_id={bid}", V.Num(-1e5, 1e5))
        for b in order.values():
            out["scale"][b] = 1.0 / qv
            out["offset"][b] = offs.get(b, 0.0) / qv
        out["sensor"], out["spacecraft"] = S2_SENSOR_OF[sc], sc
        pid = _find_all(root, "PRODUCT_URI")
        out["scene_id"] = (pid[0].text or "").strip() if pid else p.parent.name
        out["nodata"] = 0        # L2A NODATA special value
    elif "Tile_ID" in kind or _find_all(root, "Mean_Sun_Angle"):  # MTD_TL.xml
        m = _find_all(root, "Mean_Sun_Angle")
        if not m:
            raise SSMCInputError("missing", file=p, field="Mean_Sun_Angle")
        zen = [e for e in m[0] if _local(e.tag) == "ZENITH_ANGLE"]
        azi = [e for e in m[0] if _local(e.tag) == "AZIMUTH_ANGLE"]
        if not zen or not azi:
            raise SSMCInputError("missing", file=p, field="Mean_Sun_Angle." + ("ZENITH_ANGLE" if not zen else
                                                                                "AZIMUTH_ANGLE"))
        z = _xml_number(p, zen[0], "Mean_Sun_Angle.ZENITH_ANGLE", V.Num(0.0, 90.0, hi_open=True, unit="deg"))
        a = _xml_number(p, azi[0], "Mean_Sun_Angle.AZIMUTH_ANGLE", V.AZIMUTH)
        out["sun"] = (a, 90.0 - z)
    else:
        raise SSMCInputError(f"XML root {kind!r}: neither MTD_MSIL2A.xml nor MTD_TL.xml", file=p, field="--metadata")


def read_reflectance_stack(path, dem, *, sun, date, band_names=None, sensor=None, scale=1.0, offset=0.0,
                           nodata=None, atmosphere=None, view=(0.0, 0.0), noise_reflectance=0.005,
                           h_function="exact", resample="bilinear", dem_options=None, atmosphere_file=None,
                           coregister=False, product=None):
    """A multi-band GeoTIFF of surface reflectance factors and its DEM -> core.classification.classify.Image
    (module doc). sun: (azimuth_deg, elevation_deg) of the acquisition; date: its ISO date or
    datetime (the Earth-Sun distance); sensor: a core.sensing.srf sensor (the bands' responses) or None
    (then band names must be core.sensing.srf band names of `sensor`...: a sensor is needed for the
    responses); noise_reflectance: 1-sigma noise of a reflectance factor (for the noise model);
    coregister: as read_landsat_l1's (estimate_dem_shift, shift_dem, meta["coregistration"]).
    scale / offset: one number for every band, or {band id: value} per band (read_sr_metadata's; a
    band it does not list is refused naming `scale`). product: {spacecraft, scene_id, time_utc,
    sources} recorded as meta["product"] (read_sr_metadata's, for the learned entries' provenance)."""
    from ..classification import classify_inputs as V
    from ..terrain.rasters import read_geotiff
    from ..physics.solar import _position, julian_day, parse_utc
    from .srf import BAND_LIMITS_UM, full_response_bands, sensor_bands
    from ..files.textread import check_regular_file
    path = Path(path)
    if not path.exists():
        raise SSMCInputError("reflectance stack not found", file=path, field="IMAGE")
    check_regular_file(path, field="IMAGE", what="GeoTIFF")
    if sensor is None:
        raise SSMCInputError(f"the stack's sensor is needed for the band responses (one of "
                             f"{', '.join(BAND_LIMITS_UM)})", file=path, field="sensor")
    az = V.number(sun[0], V.AZIMUTH, file=None, field="sun.azimuth_deg")
    el = V.number(sun[1], V.SUN_ELEVATION, file=None, field="sun.elevation_deg")
    def per_band(v, spec, fld):
        if isinstance(v, dict):
            return {str(k): V.number(x, spec, file=None, field=f"{fld}.{k}") for k, x in v.items()}
        return V.number(v, spec, file=None, field=fld)
    sc_in = per_band(scale, V.Num(0.0, None, lo_open=True), "scale")
    of_in = per_band(offset, V.Num(-10.0, 10.0), "offset")
    V.h_function(h_function, file=None, field="h_function")
    t = parse_utc(date if not isinstance(date, _dt.date) or isinstance(date, _dt.datetime)
                  else _dt.datetime(date.year, date.month, date.day, 12))
    d_au = float(_position(0.0, 0.0, julian_day(t), 0.0, 69.0, False).distance_au)
    first, g0 = read_geotiff(path, band=0)
    import tifffile
    with tifffile.TiffFile(path) as tif:
        spp = int(tif.pages[0].samplesperpixel)
    names_in = list(band_names) if band_names is not None else gdal_band_names(path, spp)
    if names_in is None:
        raise SSMCInputError(f"the stack's {spp} bands have no names (no GDAL band descriptions): give band_names",
                             file=path, field="band_names")
    if len(names_in) != spp:
        raise SSMCInputError(f"{len(names_in)} band names for {spp} bands", file=path, field="band_names")
    ids = [stack_band_id(sensor, n) for n in names_in]
    bandset, srf_rec = sensor_bands(sensor, ids, file=path)
    for what, v in (("scale", sc_in), ("offset", of_in)):
        if isinstance(v, dict):
            missing = [n for n, i in zip(names_in, ids) if i not in v]
            if missing:
                raise SSMCInputError(f"the product metadata gives no {what} for band(s) {', '.join(missing)} "
                                     f"(it lists {', '.join(sorted(v))})", file=path, field=what)
    scales = [sc_in[i] if isinstance(sc_in, dict) else sc_in for i in ids]
    offsets = [of_in[i] if isinstance(of_in, dict) else of_in for i in ids]
    full = full_response_bands(bandset, srf_rec)
    names = list(bandset.names)
    dem = _load_dem(dem, dem_options)
    planes, resampled, nd_rec = [], {}, {}
    for k, name in enumerate(names):
        arr, g = (first, g0) if k == 0 else read_geotiff(path, band=k)
        nv = nodata if nodata is not None else g.get("nodata")
        a = np.asarray(arr, np.float64)
        mask = ~np.isfinite(a)
        if nv is not None and math.isfinite(nv):
            mask |= a == nv
        sc, of = scales[k], offsets[k]
        R = a * sc + of
        live = R[~mask]
        if live.size and (live.min() < -REFLECTANCE_SLACK or live.max() > MAX_REFLECTANCE):
            bad = float(live.min()) if live.min() < -REFLECTANCE_SLACK else float(live.max())
            raise SSMCInputError(f"band {name}: reflectance factor {bad:.4g} after scale {sc:g} and offset {of:g} "
                                 f"(accepted {-REFLECTANCE_SLACK} .. {MAX_REFLECTANCE}): wrong scale or offset?",
                                 file=path, field="scale")
        out, info = _on_dem(R, mask, g, dem, file=path, field=f"band {k + 1} ({name})", resample=resample)
        if info.get("resampled") or info.get("warning"):
            resampled[name] = info
        planes.append(out)
        nd_rec[name] = {"pixels": int(mask.sum()), "value": nv}
    from . import atmosphere as A
    cfg = A.check_config({**(atmosphere or {}), "path_radiance": "none"}, names, file=atmosphere_file)
    rec = A.band_atmosphere(full, cfg, sun_zenith_deg=90.0 - el, view_zenith_deg=view[0],
                            distance_factor=1.0 / d_au ** 2, elevation_m=float(np.nanmean(dem.elevation_m)),
                            file=path)
    cz = math.cos(math.radians(90.0 - el))
    eh = np.asarray(rec["direct_w_m2_um"]) * cz + np.asarray(rec["sky_w_m2_um"])    # horizontal, W m^-2 um^-1
    planes = [p * eh[k] / math.pi for k, p in enumerate(planes)]                   # surface-leaving radiance
    over = {n: {"transmittance": 1.0, "path_radiance_w_m2_sr_um": 0.0,
                "direct_w_m2_um": rec["direct_w_m2_um"][k], "sky_w_m2_um": rec["sky_w_m2_um"][k]}
            for k, n in enumerate(names)}
    for k, n in enumerate(names):         # the user's own irradiance values, where given, stay theirs
        for key in ("direct_w_m2_um", "sky_w_m2_um"):
            if (atmosphere or {}).get("bands", {}).get(n, {}).get(key) is not None:
                over[n][key] = atmosphere["bands"][n][key]
    gains = [noise_reflectance * eh[k] / math.pi / math.sqrt(1.0 / 12.0 + 1.0) for k in range(len(names))]
    noise = _noise_model(names, gains, 1.0)
    noise["note"] = f"reflectance factor noise {noise_reflectance} (1 sigma) times (J cos z + E_sky) / pi"
    finish = dict(planes=planes, names=names, bandset=bandset, srf_rec=srf_rec, full_bands=full,
                         sun_az=az, sun_el=el, view=view, atmosphere={**(atmosphere or {}), "bands": over,
                                                                      "path_radiance": "none"},
                         distance_factor=1.0 / d_au ** 2, noise=noise, h_function=h_function, source=path, file=path,
                         radiance_for_dark=False, band_where=[(path, f"band {k + 1} ({n})") for k, n in enumerate(names)],
                         meta={"format": "reflectance-stack",
                               "input": "surface reflectance factors R (scale x stored + offset) converted to "
                                        "surface-leaving radiance L = R (J cos z + E_sky) / pi with SPECTRL2's J, "
                                        "E_sky; T = 1, L_path = 0",
                               "scale": dict(zip(names, scales)), "offset": dict(zip(names, offsets)),
                               "sensor": sensor, "date": t.isoformat(),
                               **({"product": {"sensor": sensor, **product}} if product else {}),
                               "earth_sun_distance_au": d_au, "nodata": nd_rec,
                               "horizontal_irradiance_w_m2_um": eh.tolist(),
                               **({"bands_resampled": resampled} if resampled else {})})
    given = {n: {k for k, v in ((atmosphere or {}).get("bands", {}).get(n) or {}).items() if v is not None}
             for n in names}

    def sources(im):
        # the conversion's own values passed as per-band values are not the user's: say where each came from
        src = im.meta["atmosphere"]["source"]
        for k, n in enumerate(names):
            for key, what in (("direct_w_m2_um", "spectrl2"), ("sky_w_m2_um", "spectrl2"),
                              ("transmittance", "1: surface-reflectance input (already at the surface)"),
                              ("path_radiance_w_m2_sr_um", "0: surface-reflectance input (already at the surface)")):
                src[key][k] = "given" if key in given[n] else what
        return im
    img = sources(_finish_image(dem=dem, **finish))
    if coregister:
        shift, crec = estimate_dem_shift(img, dem)
        if crec["applied"]:
            img = sources(_finish_image(dem=shift_dem(dem, shift), **finish))
        img.meta["coregistration"] = crec
    return img
