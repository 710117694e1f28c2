"""What `classify` accepts from the files it reads (issue #25 items 8, 14, 17): the values and
types of render.json, of the EXR header's ssmc_metadata, of the generic layout's JSON, of the
per-pixel geometry layers and of the radiance itself, declared here once and checked before
anything is classified or written. Every refusal is an SSMCInputError naming the file and the
JSON path of the field (`bands[3].center_um`, `noise.electrons_per_radiance[1]`, ...).

Declared ranges (units as in docs/architecture.md):
- bands (render.json and the layout): `name` a non-empty [A-Za-z0-9_-] string, unique;
  `center_um` in [core.sensing.sensor.MIN_CENTER_UM, MAX_CENTER_UM] um, `fwhm_um` > 0 and < the centre
  (core.sensing.sensor.check_band_range); `direct_w_m2_um` J in (0, MAX_IRRADIANCE] W m^-2 um^-1 (the
  classifier's noise reference is J/pi and its forward model needs direct sun: a band without
  sun, e.g. thermal, cannot be classified); `sky_w_m2_um` in [0, MAX_IRRADIANCE];
  `transmittance` T in (0, 1] (T = 0: no signal reaches the sensor); `path_radiance_w_m2_sr_um`
  in [0, MAX_IRRADIANCE].
- sun elevation (0, 90] deg (above the horizon); view zenith [0, 90) deg (the generic layout's
  orthographic view from above); azimuths [-360, 360] deg; all finite.
- the noise model as render.json records it (core.sensing.noise.model_for's dict): `applied` one
  true/false per band, `electrons_per_radiance` k finite > 0 per band, `read_noise_e` >= 0, and
  the variance it gives at 0 and at J/pi finite (> 0 at J/pi); the generic layout's `noise` is a
  `[sensor.noise]` table checked key by key as the scene's (unknown keys refused).
- `--snr` in SNR_RANGE.
- per-pixel layers: i, e, psi in [0, 180] deg (what core.files.outputs.geometry_layers writes: atan2),
  sun visibility and sky-view factor in [0, 1] (+ UNIT_SLACK).
- radiance: at-sensor radiance is L = T L_ground + L_path >= 0; a value below
  -NEGATIVE_SIGMAS noise sigmas (the noise model's variance at L = 0) is impossible.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ...errors import SSMCInputError

#: irradiance / radiance upper bound, W m^-2 um^-1 (or sr^-1): ~50x the Sun's spectral peak at
#: the top of the atmosphere (~2100 W m^-2 um^-1 at 0.45 um): beyond it a value is a unit mistake
MAX_IRRADIANCE = 1.0e5
#: --snr: below 0.01 the noise at J/pi is 100x the signal of a white surface facing the sun;
#: above 1e8 it is below the float32 rounding of the stored radiance (6e-8 relative)
SNR_RANGE = (1.0e-2, 1.0e8)
#: radiance below -NEGATIVE_SIGMAS sigma(L = 0) is refused (a Gaussian tail that far: 1e-9)
NEGATIVE_SIGMAS = 6.0
#: sun visibility and sky-view factor are means of values in [0, 1]; float32 rounding slack
UNIT_SLACK = 1.0e-6
#: the DEM georeference render.json records at render time and classify compares
DEM_GEOREF_KEYS = ("crs", "shape", "rows", "pixel_size_src", "first_centre_src", "origin_src", "pixel_size_m",
                   "z_scale", "z_offset_m", "nodata_mode")


@dataclass(frozen=True)
class Num:
    """A finite number in [lo, hi] (lo_open / hi_open: exclusive), `unit` for the messages."""
    lo: float | None = None
    hi: float | None = None
    lo_open: bool = False
    hi_open: bool = False
    unit: str = ""
    integer: bool = False


_IRR = "W m^-2 um^-1"
_RAD = "W m^-2 sr^-1 um^-1"

#: the per-band fields of render.json's `bands` and the layout's `bands` (required: True)
BAND_FIELDS = {
    "center_um": (Num(0.0, None, lo_open=True, unit="um"), True),
    "fwhm_um": (Num(0.0, None, lo_open=True, unit="um"), True),
    "direct_w_m2_um": (Num(0.0, MAX_IRRADIANCE, lo_open=True, unit=_IRR), True),
    "sky_w_m2_um": (Num(0.0, MAX_IRRADIANCE, unit=_IRR), False),
    "transmittance": (Num(0.0, 1.0, lo_open=True), False),
    "path_radiance_w_m2_sr_um": (Num(0.0, MAX_IRRADIANCE, unit=_RAD), False),
}
BAND_DEFAULTS = {"sky_w_m2_um": 0.0, "transmittance": 1.0, "path_radiance_w_m2_sr_um": 0.0}
SUN_ELEVATION = Num(0.0, 90.0, lo_open=True, unit="deg")
VIEW_ZENITH = Num(0.0, 90.0, hi_open=True, unit="deg")
AZIMUTH = Num(-360.0, 360.0, unit="deg")
#: the generic layout's keys (anything else is refused: a misspelt key would silently default)
LAYOUT_KEYS = ("format", "unit", "dem", "sun", "view", "h_function", "bands", "noise", "description")
LAYOUT_BAND_KEYS = ("name", "center_um", "fwhm_um", "file", "band", *BAND_FIELDS)
#: the per-pixel layers and their ranges (deg or 1)
LAYER_RANGES = {"geometry.incidence_deg": (0.0, 180.0, "deg"), "geometry.emission_deg": (0.0, 180.0, "deg"),
                "geometry.azimuth_deg": (0.0, 180.0, "deg"),
                "geometry.sun_visibility": (0.0, 1.0, ""), "geometry.sky_view": (0.0, 1.0, "")}


# --- values --------------------------------------------------------------------------------------

def _type_name(v):
    return {dict: "an object", list: "a list", str: "a string", bool: "true/false", type(None): "null"}.get(
        type(v), type(v).__name__)


def number(v, spec: Num, *, file, field) -> float:
    """`v` as a float checked against `spec` (a JSON number: not true/false, not a string)."""
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise SSMCInputError(f"expected a number{' in ' + spec.unit if spec.unit else ''}, got "
                             f"{_type_name(v)} {v!r}", file=file, field=field)
    if spec.integer and not isinstance(v, int):
        raise SSMCInputError(f"expected an integer, got {v!r}", file=file, field=field)
    x = float(v)
    if not math.isfinite(x):
        raise SSMCInputError(f"must be a finite number, got {v!r}", file=file, field=field)
    unit = f" {spec.unit}" if spec.unit else ""
    lo_bad = spec.lo is not None and (x < spec.lo or (spec.lo_open and x == spec.lo))
    hi_bad = spec.hi is not None and (x > spec.hi or (spec.hi_open and x == spec.hi))
    if lo_bad or hi_bad:
        lo = "" if spec.lo is None else f"{'>' if spec.lo_open else '>='} {spec.lo:g}{unit}"
        hi = "" if spec.hi is None else f"{'<' if spec.hi_open else '<='} {spec.hi:g}{unit}"
        raise SSMCInputError(f"{v!r}{unit} is out of range: must be {' and '.join(s for s in (lo, hi) if s)}",
                             file=file, field=field)
    return int(v) if spec.integer else x


def string(v, *, file, field, choices=None) -> str:
    if not isinstance(v, str):
        raise SSMCInputError(f"expected a string, got {_type_name(v)} {v!r}", file=file, field=field)
    if choices is not None and v not in choices:
        raise SSMCInputError(f"unknown value {v!r}; expected one of {', '.join(choices)}", file=file, field=field)
    return v


def boolean(v, *, file, field) -> bool:
    if not isinstance(v, bool):
        raise SSMCInputError(f"expected true/false, got {_type_name(v)} {v!r}", file=file, field=field)
    return v


def obj(v, *, file, field, keys=None) -> dict:
    """`v` must be a JSON object; with `keys`, every key must be one of them."""
    if not isinstance(v, dict):
        raise SSMCInputError(f"expected an object, got {_type_name(v)} {v!r}"[:200], file=file, field=field)
    if keys is not None:
        for k in v:
            if k not in keys:
                raise SSMCInputError(f"unknown key {k!r}; expected one of {', '.join(keys)}", file=file,
                                     field=f"{field}.{k}" if field else str(k))
    return v


def array(v, *, file, field, n=None) -> list:
    if not isinstance(v, list):
        raise SSMCInputError(f"expected a list, got {_type_name(v)} {v!r}"[:200], file=file, field=field)
    if n is not None and len(v) != n:
        raise SSMCInputError(f"has {len(v)} values, expected {n} (one per band)" if n > 2 else
                             f"has {len(v)} values, expected {n}", file=file, field=field)
    return v


def need(d, key, *, file, where=""):
    """d[key]; a missing key names its JSON path."""
    if key not in d:
        raise SSMCInputError(f"missing {where}{key}", file=file, field=f"{where}{key}")
    return d[key]


def band_name(v, k, *, file, seen) -> str:
    """Band k's name: non-empty [A-Za-z0-9_-], not used by an earlier band (`seen`: name -> index)."""
    field = f"bands[{k}].name"
    name = string(v, file=file, field=field)
    if not name or not all(ch.isalnum() or ch in "_-" for ch in name):
        raise SSMCInputError(f"band name {name!r} must be a non-empty [A-Za-z0-9_-] string", file=file, field=field)
    if name in seen:
        raise SSMCInputError(f"band name {name!r} is also bands[{seen[name]}]'s: band names must be unique",
                             file=file, field=field)
    seen[name] = k
    return name


def band_values(b, k, *, file) -> dict:
    """The BAND_FIELDS of band k (a dict already), defaults filled, centre and FWHM checked together."""
    from ..sensing.sensor import MAX_CENTER_UM, MIN_CENTER_UM
    out = {}
    for key, (spec, required) in BAND_FIELDS.items():
        f = f"bands[{k}].{key}"
        if key not in b:
            if required:
                raise SSMCInputError(f"missing bands[{k}].{key}", file=file, field=f)
            out[key] = BAND_DEFAULTS[key]
            continue
        out[key] = number(b[key], spec, file=file, field=f)
    c, w = out["center_um"], out["fwhm_um"]
    if not MIN_CENTER_UM <= c <= MAX_CENTER_UM:
        raise SSMCInputError(f"{c} um is out of range [{MIN_CENTER_UM}, {MAX_CENTER_UM}] um", file=file,
                             field=f"bands[{k}].center_um")
    if not w < c:
        raise SSMCInputError(f"FWHM {w} um must be < the band's centre {c} um", file=file, field=f"bands[{k}].fwhm_um")
    return out


def h_function(v, *, file, field) -> str:
    from ..physics.hfunc import H_METHODS
    return string(v, file=file, field=field, choices=H_METHODS)


def check_snr(snr, direct=None) -> float | None:
    """--snr: a number in SNR_RANGE; with the bands' direct irradiance J, k = SNR^2 / (J/pi) (e- per
    W m^-2 sr^-1 um^-1) must be a finite number > 0 in every band."""
    if snr is None:
        return None
    lo, hi = SNR_RANGE
    x = number(snr, Num(lo, hi), file=None, field="--snr")
    if direct is not None:
        k = x ** 2 / (np.asarray(direct, np.float64) / math.pi)
        if not np.all(np.isfinite(k) & (k > 0)):
            raise SSMCInputError(f"{snr} gives {k.tolist()} electrons per W m^-2 sr^-1 um^-1 at J/pi: "
                                 "not a finite number > 0 in every band", field="--snr")
    return x


# --- the noise model -----------------------------------------------------------------------------

def check_noise_model(model, names, direct, *, file, where="noise"):
    """The resolved noise model (core.sensing.noise.model_for's dict, as render.json records it) or None:
    an object; `enabled` true/false; if enabled: `applied` (one true/false per band),
    `electrons_per_radiance` (finite > 0 per band), `read_noise_e` (>= 0), `quantise` and its
    `dn`, `bands` (the image's band names, when given), and a variance finite at L = 0 and finite
    > 0 at L = J/pi in every band. Returns the model when enabled, else None."""
    from ..sensing import noise as nz
    if model is None:
        return None
    m = obj(model, file=file, field=where)
    if not boolean(need(m, "enabled", file=file, where=f"{where}."), file=file, field=f"{where}.enabled"):
        return None
    nb = len(names)
    ap = array(need(m, "applied", file=file, where=f"{where}."), file=file, field=f"{where}.applied", n=nb)
    for b, v in enumerate(ap):
        boolean(v, file=file, field=f"{where}.applied[{b}]")
    ks = array(need(m, "electrons_per_radiance", file=file, where=f"{where}."), file=file,
               field=f"{where}.electrons_per_radiance", n=nb)
    for b, v in enumerate(ks):
        number(v, Num(0.0, None, lo_open=True, unit="electrons per W m^-2 sr^-1 um^-1"), file=file,
               field=f"{where}.electrons_per_radiance[{b}]")
    number(need(m, "read_noise_e", file=file, where=f"{where}."), Num(0.0, None, unit="electrons"), file=file,
           field=f"{where}.read_noise_e")
    if "bands" in m and m["bands"] is not None and m["bands"] != list(names):
        raise SSMCInputError(f"{m['bands']!r} are not the image's bands {list(names)!r}"[:300], file=file,
                             field=f"{where}.bands")
    if boolean(m.get("quantise", False), file=file, field=f"{where}.quantise"):
        dn = obj(need(m, "dn", file=file, where=f"{where}."), file=file, field=f"{where}.dn")
        i_min = number(need(dn, "i_min_w_m2_sr_um", file=file, where=f"{where}.dn."), Num(0.0, None, unit=_RAD),
                       file=file, field=f"{where}.dn.i_min_w_m2_sr_um")
        sat = need(dn, "i_sat_w_m2_sr_um", file=file, where=f"{where}.dn.")
        for b, v in enumerate(array(sat, file=file, field=f"{where}.dn.i_sat_w_m2_sr_um", n=nb)
                              if isinstance(sat, list) else [sat]):
            f = f"{where}.dn.i_sat_w_m2_sr_um" + (f"[{b}]" if isinstance(sat, list) else "")
            if number(v, Num(0.0, None, lo_open=True, unit=_RAD), file=file, field=f) <= i_min:
                raise SSMCInputError(f"I_sat {v} must exceed I_min {i_min}", file=file, field=f)
        number(need(dn, "gamma", file=file, where=f"{where}.dn."), Num(0.0, None, lo_open=True), file=file,
               field=f"{where}.dn.gamma")
        number(need(dn, "bits", file=file, where=f"{where}.dn."), Num(1, 32, integer=True), file=file,
               field=f"{where}.dn.bits")
    ref = np.asarray(direct, np.float64) / math.pi
    with np.errstate(all="ignore"):
        v0 = nz.variance(np.zeros(nb), m, floor=0.0)
        v1 = nz.variance(ref, m, floor=0.0)
    apb = np.asarray(ap, bool)
    bad = apb & ~(np.isfinite(v0) & np.isfinite(v1) & (v1 > 0))
    if bad.any():
        b = int(np.flatnonzero(bad)[0])
        k = float(ks[b])
        rn = float(m["read_noise_e"])
        with np.errstate(all="ignore"):
            read_var = float((np.float64(rn) / np.float64(k)) ** 2) if rn > 0 else 0.0
        fld = f"{where}.read_noise_e" if not math.isfinite(read_var) or (rn > 0 and read_var == 0.0) else \
            f"{where}.electrons_per_radiance[{b}]"
        raise SSMCInputError(f"band {names[b]!r}: k = {k:g} electrons per W m^-2 sr^-1 um^-1 and read noise "
                             f"{rn:g} e- give a noise variance of {float(v0[b]):g} at L = 0 and {float(v1[b]):g} "
                             f"at J/pi (must be finite, and > 0 at J/pi)", file=file, field=fld)
    return m


def layout_noise(cfg, bands, direct, *, file):
    """The generic layout's `noise` (a [sensor.noise] table; `dn` a [sensor.dn] one): every key
    checked as the scene's (core.render.scene.SCHEMA; unknown keys refused), resolved with
    core.sensing.noise.model_for and the result checked with check_noise_model. None when absent/null
    or enabled = false."""
    from ..sensing import noise as nz
    from ..render.scene import SCHEMA
    if cfg is None:
        return None
    cfg = obj(cfg, file=file, field="noise", keys=(*SCHEMA["sensor.noise"], "dn"))
    clean = {}
    for key, v in cfg.items():
        if key == "dn":
            dn = obj(v, file=file, field="noise.dn", keys=tuple(SCHEMA["sensor.dn"]))
            clean["dn"] = {**{k: s.default for k, s in SCHEMA["sensor.dn"].items()},
                           **{k: _scene_value("sensor.dn", k, x, file, f"noise.dn.{k}") for k, x in dn.items()}}
            continue
        clean[key] = _scene_value("sensor.noise", key, v, file, f"noise.{key}")
    if clean.get("enabled") is False:
        return None
    dn = clean.pop("dn", None)
    try:
        model = nz.model_for({**clean, "enabled": True}, bands, direct, dn=dn, file=file)
    except SSMCInputError as exc:
        raise SSMCInputError(exc.message, file=file, field=f"noise.{exc.field}") from None
    return check_noise_model(model, list(bands.names), direct, file=file)


def _scene_value(section, key, v, file, field):
    from ..render.scene import check_override_value
    try:
        return check_override_value(section, key, v, file=file)
    except SSMCInputError as exc:
        raise SSMCInputError(exc.message, file=file, field=field) from None


# --- per-pixel data ----------------------------------------------------------------------------

def check_layers(layers: dict, *, file):
    """The per-pixel geometry layers {name: array}: finite values within LAYER_RANGES (NaN is
    'no data' and left to the reader)."""
    for name, (lo, hi, unit) in LAYER_RANGES.items():
        if name not in layers:
            continue
        a = np.asarray(layers[name])
        fin = np.isfinite(a)
        top = hi + UNIT_SLACK if not unit else hi
        bad = (~fin & ~np.isnan(a)) | (fin & ((a < lo) | (a > top)))
        if bad.any():
            vals = a[bad]
            u = f" {unit}" if unit else ""
            raise SSMCInputError(f"{int(bad.sum())} of {a.size} px outside [{lo:g}, {hi:g}]{u} "
                                 f"(e.g. {float(vals.flat[0])!r}{u})", file=file, field=name)


# --- render.json's DEM ---------------------------------------------------------------------------


def dem_record(dem, sha256=None) -> dict:
    """render.json's record of the render's DEM (scene.dem): file, sha256 and the georeference
    keys DEM_GEOREF_KEYS as read (core.terrain.dem.DEM.georef), JSON-normalised."""
    import json
    g = dem.georef or {}
    rec = {"file": str(dem.source if dem.source is not None else g.get("source_file")),
           "sha256": sha256 or g.get("sha256"),
           "georef": {k: g[k] for k in DEM_GEOREF_KEYS if k in g}}
    return json.loads(json.dumps(rec, default=lambda o: o.tolist() if hasattr(o, "tolist") else str(o)))


def render_dem(meta, *, file):
    """The render's DEM for classify's maps: (core.terrain.dem.DEM or None, why not, note).
    render.json's scene.resolved.terrain.dem is the DEM's path (null: the flat plane); its
    scene.dem record (written since issue #25) holds the sha256 and georeference at render time.
    A DEM no longer at that path: (None, why, warning) -- the classification does not need it,
    only the maps do. A DEM whose content or georeference differs from the record:
    SSMCInputError naming render.json and the field. No record (an older render.json): the DEM
    is used unverified and `note` says so."""
    import json
    from pathlib import Path

    from ..terrain.dem import read_dem
    scene = obj(meta.get("scene") or {}, file=file, field="scene")
    resolved = obj(scene.get("resolved") or {}, file=file, field="scene.resolved")
    t = obj(resolved.get("terrain") or {}, file=file, field="scene.resolved.terrain")
    path = t.get("dem")
    if path is None:
        return None, "flat calibration plane: no DEM", None
    string(path, file=file, field="scene.resolved.terrain.dem")
    rec = scene.get("dem")
    if rec is not None:
        obj(rec, file=file, field="scene.dem")
        string(need(rec, "sha256", file=file, where="scene.dem."), file=file, field="scene.dem.sha256")
    if not Path(path).is_file():
        why = f"the render's DEM {path} is not there (moved or deleted since the render)"
        return None, why, f"warning: {why}: no DEM-grid maps"
    dem = read_dem(path)
    if rec is None:
        return dem, None, ("render.json records no DEM sha256 (a render from before this check): the DEM "
                           f"{path} is used unverified")
    now = dem.georef.get("sha256")
    if now != rec["sha256"]:
        raise SSMCInputError(f"the DEM {path} changed since the render: its sha256 is {now}, render.json records "
                             f"{rec['sha256']} (the maps would be on another grid or terrain)", file=file,
                             field="scene.dem.sha256")
    was = obj(rec.get("georef") or {}, file=file, field="scene.dem.georef")
    is_ = dem_record(dem)["georef"]
    for k, v in was.items():
        if k in is_ and json.dumps(is_[k]) != json.dumps(v):
            raise SSMCInputError(f"the DEM {path} now reads as {is_[k]!r}, render.json records {v!r}", file=file,
                                 field=f"scene.dem.georef.{k}")
    return dem, None, f"the DEM {path} is the render's (sha256 and georeference as render.json records)"
