"""Sensor band sets: presets, explicit bands and spectral-response tables (bpy-free).

A band spec is a plain dict `{"name", "center_um", "fwhm_um", "srf"}` (srf = None for a Gaussian
response of that centre and full width at half maximum, or `{"wavelength_um": [...],
"response": [...]}` tabulated, peak-normalised). `to_bandset(specs)` turns specs into the library's
`core.physics.spectral.BandSet` (the one band type every module resamples with).

Presets (`PRESETS`), all Gaussian responses of the nominal centre and bandwidth (a documented
approximation of the real filter curves):
- `rgb`: visible blue/green/red, 60 nm wide (a generic colour camera; for the sRGB preview).
- `multispectral`: 10 VNIR-SWIR bands at the nominal centres/bandwidths of Sentinel-2A MSI bands
  B2-B8A, B11, B12 (ESA Sentinel-2 User Handbook, 2015, Table 1); 4 Cycles passes.
- `thermal`: one long-wave infrared band at Landsat 8 TIRS band 10 (10.895 um, 0.59 um wide).
- `hyperspectral`: 224 contiguous bands of 10 nm FWHM, AVIRIS-like (AVIRIS: 224 bands of ~10 nm
  over 0.37-2.50 um, Green et al. 1998, Remote Sens. Environ. 65: 227), centres evenly spaced from
  0.412 to 2.438 um (9.13 nm apart) so that every band lies inside the 0.40-2.45 um range the
  library entries tabulate (less than 1 % of a 10 nm Gaussian lies more than 9.9 nm beyond its
  centre: core.physics.spectral never extrapolates). Names H001..H224.
"""
from __future__ import annotations

import math
from pathlib import Path

from ...errors import SSMCInputError

#: Wavelength range any band centre must lie in, um (ASTM G173 starts at 0.28 um; LWIR ends ~20 um).
MIN_CENTER_UM = 0.28
MAX_CENTER_UM = 20.0


def _g(name, c, w):
    return {"name": name, "center_um": c, "fwhm_um": w, "srf": None}


PRESETS: dict[str, dict] = {
    "rgb": {
        "description": "visible RGB (Gaussian, 60 nm FWHM)",
        "source": "generic colour camera",
        "bands": [_g("blue", 0.465, 0.060), _g("green", 0.550, 0.060), _g("red", 0.640, 0.060)],
    },
    "multispectral": {
        "description": "10 VNIR-SWIR bands, Sentinel-2A MSI centres/bandwidths (Gaussian)",
        "source": "ESA Sentinel-2 User Handbook (2015), Table 1, Sentinel-2A nominal values",
        "bands": [_g("B02", 0.490, 0.065), _g("B03", 0.560, 0.035), _g("B04", 0.665, 0.030),
                  _g("B05", 0.705, 0.015), _g("B06", 0.740, 0.015), _g("B07", 0.783, 0.020),
                  _g("B08", 0.842, 0.115), _g("B8A", 0.865, 0.020), _g("B11", 1.610, 0.090),
                  _g("B12", 2.190, 0.180)],
    },
    "thermal": {
        "description": "one LWIR band, Landsat 8 TIRS band 10 (Gaussian)",
        "source": "USGS Landsat 8 Data Users Handbook v5 (2019), TIRS band 10: 10.60-11.19 um",
        "bands": [_g("TIR10", 10.895, 0.590)],
    },
}


#: hyperspectral preset: band count, first/last centre and FWHM (um); see the module docstring.
HYPERSPECTRAL_BANDS = 224
HYPERSPECTRAL_RANGE_UM = (0.412, 2.438)
HYPERSPECTRAL_FWHM_UM = 0.010


def _hyperspectral_bands():
    lo, hi = HYPERSPECTRAL_RANGE_UM
    n = HYPERSPECTRAL_BANDS
    return [_g(f"H{k + 1:03d}", round(lo + (hi - lo) * k / (n - 1), 6), HYPERSPECTRAL_FWHM_UM) for k in range(n)]


PRESETS["hyperspectral"] = {
    "description": "224 contiguous 10 nm bands, 0.412-2.438 um, AVIRIS-like (Gaussian)",
    "source": "AVIRIS-like: 224 bands of ~10 nm FWHM (Green et al. 1998, Remote Sens. Environ. 65: 227), "
              "placed inside the library's 0.40-2.45 um range",
    "bands": _hyperspectral_bands(),
}


def preset_specs(name: str) -> list[dict]:
    """The band specs of a preset (copies). Unknown name -> SSMCInputError naming sensor.preset."""
    if name not in PRESETS:
        raise SSMCInputError(f"unknown preset {name!r}; expected one of {', '.join(PRESETS)}",
                             entry="[sensor]", field="preset")
    return [dict(b) for b in PRESETS[name]["bands"]]


def band_spec_from_dict(d: dict, *, where: str = "bands[?]", file=None) -> dict:
    """Validate one explicit band table `{name, center_um, fwhm_um}` (um)."""
    known = {"name", "center_um", "fwhm_um"}
    for k in d:
        if k not in known:
            raise SSMCInputError(f"unknown key '{k}' (known: {', '.join(sorted(known))})",
                                 file=file, entry="[sensor]", field=f"{where}.{k}")
    for k in known:
        if k not in d:
            raise SSMCInputError("missing", file=file, entry="[sensor]", field=f"{where}.{k}")
    name = d["name"]
    if not isinstance(name, str) or not name or not all(ch.isalnum() or ch in "_-" for ch in name):
        raise SSMCInputError(f"band name {name!r} must be a non-empty [A-Za-z0-9_-] string",
                             file=file, entry="[sensor]", field=f"{where}.name")
    c, w = d["center_um"], d["fwhm_um"]
    for key, v in (("center_um", c), ("fwhm_um", w)):
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise SSMCInputError(f"expected a number in um, got {v!r}", file=file, entry="[sensor]",
                                 field=f"{where}.{key}")
    check_band_range(name, float(c), float(w), file=file, field=where)
    return {"name": name, "center_um": float(c), "fwhm_um": float(w), "srf": None}


def check_band_range(name, c, w, *, file=None, field="bands"):
    if not MIN_CENTER_UM <= c <= MAX_CENTER_UM:
        raise SSMCInputError(f"band {name!r} centre {c} um is out of range [{MIN_CENTER_UM}, {MAX_CENTER_UM}] um",
                             file=file, entry="[sensor]", field=f"{field}.center_um")
    if not 0.0 < w < c:
        raise SSMCInputError(f"band {name!r} FWHM {w} um must be > 0 and < its centre",
                             file=file, entry="[sensor]", field=f"{field}.fwhm_um")


def read_srf_table(path) -> list[dict]:
    """CSV: header `wavelength_um,<band>,<band>...`, one row per wavelength (ascending, um), responses
    >= 0 (any scale; peak-normalised here). '#' lines are comments. Centre = response-weighted mean
    wavelength, FWHM = width between the outermost half-maximum crossings."""
    path = Path(path)
    from ..files.textread import csv_cells, read_text
    text = read_text(path, field="srf_table", what="spectral response table (CSV)")   # regular, bounded
    lines = [ln for ln in text.splitlines() if ln.strip() and not ln.startswith("#")]
    rows = [csv_cells(ln, file=path, field="srf_table") for ln in lines]   # csv.Error -> SSMCInputError
    if len(rows) < 3 or len(rows[0]) < 2 or rows[0][0].strip() != "wavelength_um":
        raise SSMCInputError("expected a header 'wavelength_um,<band>,...' and at least 2 rows",
                             file=path, entry="row 1", field="wavelength_um")
    names = [h.strip() for h in rows[0][1:]]
    wl, cols = [], [[] for _ in names]
    for r_i, r in enumerate(rows[1:], start=2):
        if len(r) != len(names) + 1:
            raise SSMCInputError(f"has {len(r)} columns, header has {len(names) + 1}", file=path,
                                 entry=f"row {r_i}", field="columns")
        try:
            vals = [float(x) for x in r]
        except ValueError as exc:
            raise SSMCInputError(f"not a number: {exc}", file=path, entry=f"row {r_i}", field="value") from exc
        if wl and vals[0] <= wl[-1]:
            raise SSMCInputError("wavelengths must increase", file=path, entry=f"row {r_i}", field="wavelength_um")
        if any(not math.isfinite(v) or v < 0 for v in vals[1:]):
            raise SSMCInputError("responses must be finite and >= 0", file=path, entry=f"row {r_i}",
                                 field="response")
        wl.append(vals[0])
        for c, v in zip(cols, vals[1:]):
            c.append(v)
    specs = []
    for name, resp in zip(names, cols):
        peak = max(resp)
        if peak <= 0:
            raise SSMCInputError("response is zero everywhere", file=path, entry=f"band {name}", field=name)
        resp = [v / peak for v in resp]
        area = sum(0.5 * (resp[k] + resp[k + 1]) * (wl[k + 1] - wl[k]) for k in range(len(wl) - 1))
        mom = sum(0.5 * (resp[k] * wl[k] + resp[k + 1] * wl[k + 1]) * (wl[k + 1] - wl[k]) for k in range(len(wl) - 1))
        c = mom / area
        above = [k for k, v in enumerate(resp) if v >= 0.5]
        w = max(wl[above[-1]] - wl[above[0]], wl[1] - wl[0])
        check_band_range(name, c, w, file=path, field=f"srf_table.{name}")
        specs.append({"name": name, "center_um": c, "fwhm_um": w,
                      "srf": {"wavelength_um": wl, "response": resp}})
    return specs


def to_bandset(specs: list[dict]):
    """Band specs -> `core.physics.spectral.BandSet` (the library engineer's band type)."""
    from ..physics import spectral
    bands = []
    for s in specs:
        srf = None
        if s.get("srf") is not None:
            srf = (list(s["srf"]["wavelength_um"]), list(s["srf"]["response"]))
        bands.append(spectral.Band(s["name"], s["center_um"], s["fwhm_um"], srf=srf))
    return spectral.BandSet(bands)
