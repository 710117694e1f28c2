"""Importers: reflectance spectra (CSV, ENVI spectral library .sli/.hdr) -> new library entries.

A reflectance spectrum becomes w(lambda) by the exact inversion of ``r_h(mu0) = 1 - gamma H(mu0)``
(notes section 2; `core.materials.library.invert_w`) at an assumed ``mu0`` (default cos 45 deg,
`library.MU0_LAB_DEFAULT`; docs/library.md "Which mu0"). The stated uncertainty of w per sample is
half the spread of the w obtained over ``mu0`` in [cos 60 deg, cos 20 deg] (the range of solar
zeniths of daylight field spectra), so the unknown illumination geometry is carried as an
uncertainty rather than hidden.

- ``read_csv_spectrum(path, wavelength_unit=None, scale=None) -> Spectrum``
- ``read_envi_sli(path) -> SpectralLibraryFile`` (ENVI "Spectral Library" header + binary data)
- ``spectrum_to_w(spectrum, grid_um=None, mu0=...) -> dict`` (w table, uncertainty, notes)
- ``entry_from_spectrum(spectrum, code=, name=, klass=, template=None, ...) -> dict`` (schema v1)
"""
from __future__ import annotations

import math
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ...errors import SSMCInputError
from ..physics.spectral import BandSet, resample
from ..files.textread import (MAX_TEXT_BYTES, check_regular_file, csv_cells, decode_text, read_bytes_bounded,
                              sha256_file)

__all__ = ["Spectrum", "SpectralLibraryFile", "read_csv_spectrum", "read_envi_sli", "spectrum_to_w", "grid_count",
           "entry_from_spectrum", "MU0_UNCERTAINTY_RANGE", "DEFAULT_STEP_UM"]

MU0_UNCERTAINTY_RANGE = (math.cos(math.radians(60.0)), math.cos(math.radians(20.0)))
DEFAULT_STEP_UM = 0.05          # "tens of wavelengths per entry": 0.40-2.40 um -> 41 samples
CLIP_TOLERANCE = 0.02           # reflectances within 0.02 outside [0, 1] are clipped (noise)


@dataclass
class Spectrum:
    """A reflectance spectrum: wavelengths (um, increasing) and unitless reflectance in [0, 1]."""

    wavelength_um: np.ndarray
    reflectance: np.ndarray
    name: str
    source_file: Path | None = None
    notes: list[str] = field(default_factory=list)


@dataclass
class SpectralLibraryFile:
    names: list[str]
    wavelength_um: np.ndarray
    spectra: np.ndarray          # (n_spectra, n_wavelengths), scale factor applied
    header: dict
    file: Path
    notes: list[str] = field(default_factory=list)

    def index_of(self, name_or_index) -> int:
        if isinstance(name_or_index, (int, np.integer)) and not isinstance(name_or_index, bool):
            k = int(name_or_index)
            if not 0 <= k < len(self.names):
                raise SSMCInputError(f"spectrum index {k} out of range 0..{len(self.names) - 1}",
                                     file=self.file, entry=k, field="spectrum")
            return k
        s = str(name_or_index)
        if s in self.names:
            return self.names.index(s)
        if s.isdigit():
            return self.index_of(int(s))
        close = [n for n in self.names if s.lower() in n.lower()][:5]
        raise SSMCInputError(f"no spectrum named {s!r}" + (f" (similar: {close})" if close else ""),
                             file=self.file, entry=s, field="spectra names")

    def spectrum(self, name_or_index) -> Spectrum:
        k = self.index_of(name_or_index)
        return Spectrum(self.wavelength_um.copy(), self.spectra[k].copy(), self.names[k], self.file,
                        list(self.notes))


# ----------------------------------------------------------------------------- validation helpers
def _finish(wl, refl, name, file, notes, scale, *, row_offset=0) -> Spectrum:
    wl = np.asarray(wl, dtype=float)
    refl = np.asarray(refl, dtype=float)
    if wl.size < 2:
        raise SSMCInputError(f"needs at least 2 samples, got {wl.size}", file=file, entry=name,
                             field="wavelength")
    bad = ~np.isfinite(refl)
    if bad.any():
        k = int(np.argmax(bad))
        raise SSMCInputError(f"reflectance is not a finite number at sample {k + row_offset} "
                             f"({wl[k]:g} um)", file=file, entry=name, field="reflectance")
    nonpos = ~(np.isfinite(wl) & (wl > 0))
    if nonpos.any():                 # a wavelength is a length: finite and > 0 (was reported as band 'b1')
        k = int(np.argmax(nonpos))
        raise SSMCInputError(f"wavelength {wl[k]:g} um at sample {k + row_offset} is not a finite number > 0",
                             file=file, entry=name, field="wavelength")
    d = np.diff(wl)
    if np.any(d <= 0):
        k = int(np.argmax(d <= 0))
        raise SSMCInputError(f"wavelengths must be strictly increasing: {wl[k + 1]:g} um after "
                             f"{wl[k]:g} um (sample {k + 1 + row_offset})", file=file, entry=name,
                             field="wavelength")
    if scale is not None:
        if not (math.isfinite(scale) and scale > 0):
            raise SSMCInputError(f"the reflectance scale must be a finite number > 0, got {scale!r}", file=file,
                                 entry=name, field="--scale")
        refl = refl * scale
        notes.append(f"reflectance multiplied by {scale:g}")
    lo, hi = float(refl.min()), float(refl.max())
    if hi > 1.0 + CLIP_TOLERANCE or lo < -CLIP_TOLERANCE:
        hint = " (percent? pass scale=0.01 / --scale 0.01)" if hi > 1.5 else ""
        raise SSMCInputError(f"reflectance must be in [0, 1]; found {lo:g}..{hi:g}{hint}", file=file,
                             entry=name, field="reflectance")
    n_clip = int(np.sum((refl < 0) | (refl > 1)))
    if n_clip:
        refl = np.clip(refl, 0.0, 1.0)
        notes.append(f"{n_clip} sample(s) within {CLIP_TOLERANCE} outside [0, 1] clipped (noise)")
    return Spectrum(wl, refl, name, file, notes)


def _unit_factor(unit: str | None, wl, file, name, notes, where) -> float:
    if unit is not None:
        u = unit.strip().lower()
        if u in ("um", "µm", "micrometers", "micrometres", "micron", "microns", "micrometer"):
            return 1.0
        if u in ("nm", "nanometers", "nanometres", "nanometer"):
            return 1e-3
        raise SSMCInputError(f"unknown wavelength unit {unit!r} (um or nm)", file=file, entry=name,
                             field="wavelength unit")
    mx = float(np.nanmax(wl))
    if mx > 100.0:
        notes.append(f"wavelength unit not stated ({where}); values up to {mx:g} read as nm")
        return 1e-3
    notes.append(f"wavelength unit not stated ({where}); values up to {mx:g} read as um")
    return 1.0


# ----------------------------------------------------------------------------- CSV
def read_csv_spectrum(path, wavelength_unit: str | None = None, scale: float | None = None,
                      name: str | None = None) -> Spectrum:
    """Read a two-column CSV (wavelength, reflectance); comma, semicolon, tab or space separated;
    an optional header row (its first cell may name the unit: ``wavelength_nm``, ``wl (um)``);
    ``#`` comment lines. ``scale`` multiplies the reflectance (0.01 for percent)."""
    path = Path(path)
    name = name or path.stem
    raw = read_bytes_bounded(path, max_bytes=MAX_TEXT_BYTES, entry=name, what="spectrum CSV")
    text = decode_text(raw, file=path, entry=name, field="(file)", what="spectrum CSV")   # NUL, UTF-16, ...
    lines = [(k + 1, ln) for k, ln in enumerate(text.splitlines())
             if ln.strip() and not ln.lstrip().startswith("#")]
    if not lines:
        raise SSMCInputError("no data rows", file=path, entry=name, field="(file)")
    sample = "\n".join(ln for _, ln in lines[:5])
    delim = ";" if ";" in sample else "\t" if "\t" in sample else "," if "," in sample else None
    rows = []
    for lineno, ln in lines:
        cells = (csv_cells(ln, file=path, entry=name, field=f"line {lineno}", delimiter=delim)
                 if delim else ln.split())
        rows.append((lineno, [c.strip() for c in cells if c.strip() != ""]))
    header_unit = None
    header_note = None

    def is_num(s):
        try:
            float(s)
            return True
        except ValueError:
            return False

    if rows and rows[0][1] and not is_num(rows[0][1][0]):
        head = rows[0][1]
        h0 = head[0].lower()
        m = re.search(r"(?<![a-z])(nm|um|µm|micro\w*|nano\w*)(?![a-z])", h0)
        if m:
            header_unit = "nm" if m.group(1).startswith(("nm", "nano")) else "um"
        header_note = f"header {head}"
        rows = rows[1:]
    wl, refl = [], []
    for lineno, cells in rows:
        if len(cells) != 2:           # a third column (a second spectrum, a sigma) is never dropped silently
            raise SSMCInputError(f"line {lineno}: expected 2 columns (wavelength, reflectance), got "
                                 f"{len(cells)}", file=path, entry=name, field=f"line {lineno}")
        try:
            a, b = float(cells[0]), float(cells[1])
        except ValueError:
            raise SSMCInputError(f"line {lineno}: not numbers: {cells[:2]}", file=path, entry=name,
                                 field=f"line {lineno}") from None
        wl.append(a)
        refl.append(b)
    if not wl:
        raise SSMCInputError("no data rows", file=path, entry=name, field="(file)")
    notes = [f"CSV {path.name} sha256 {sha256_file(path)[:16]}"] + ([header_note] if header_note else [])
    wl = np.asarray(wl)
    if wavelength_unit is not None and header_unit is not None and wavelength_unit != header_unit:
        notes.append(f"unit {wavelength_unit} given overrides header unit {header_unit}")
    f = _unit_factor(wavelength_unit or header_unit, wl, path, name, notes, "CSV header")
    return _finish(wl * f, refl, name, path, notes, scale, row_offset=1)


# ----------------------------------------------------------------------------- ENVI .sli
_ENVI_DTYPES = {1: "u1", 2: "i2", 3: "i4", 4: "f4", 5: "f8", 12: "u2", 13: "u4", 14: "i8", 15: "u8"}


def parse_envi_header(text: str, file=None) -> dict:
    """ENVI header -> dict (lower-case keys; {...} values as lists of stripped strings)."""
    if not text.lstrip().startswith("ENVI"):
        raise SSMCInputError("not an ENVI header (first line must be 'ENVI')", file=file, entry="?",
                             field="(header)")
    out: dict = {}
    body = text.lstrip()[4:]
    pos, n = 0, len(body)
    key_re = re.compile(r"\s*([^=\n]+?)\s*=\s*")
    while pos < n:
        nl = body.find("\n", pos)
        line_end = n if nl < 0 else nl
        if not body[pos:line_end].strip() or body[pos:line_end].lstrip().startswith(";"):
            pos = line_end + 1
            continue
        m = key_re.match(body, pos)
        if not m or "\n" in m.group(0).rstrip():
            bad = body[pos:line_end].strip()
            raise SSMCInputError(f"malformed header line {bad[:60]!r}", file=file, entry="?",
                                 field="(header)")
        key = m.group(1).strip().lower()
        pos = m.end()
        if pos < n and body[pos] == "{":
            end = body.find("}", pos)
            if end < 0:
                raise SSMCInputError(f"unterminated {{ in header value of '{key}'", file=file, entry="?",
                                     field=key)
            inner = body[pos + 1:end]
            out[key] = [s.strip() for s in inner.split(",")] if inner.strip() else []
            pos = end + 1
        else:
            nl = body.find("\n", pos)
            end = n if nl < 0 else nl
            out[key] = body[pos:end].strip()
            pos = end + 1
    return out


def _hdr_int(h, key, file, default=None):
    if key not in h:
        if default is not None:
            return default
        raise SSMCInputError(f"missing header key '{key}'", file=file, entry="?", field=key)
    try:
        return int(h[key])
    except (TypeError, ValueError):
        raise SSMCInputError(f"header key '{key}' must be an integer, got {h[key]!r}", file=file,
                             entry="?", field=key) from None


def read_envi_sli(path) -> SpectralLibraryFile:
    """Read an ENVI spectral library: ``X.sli`` with header ``X.sli.hdr`` or ``X.hdr`` (either
    path may be given). Each of ``lines`` spectra has ``samples`` wavelengths (``bands = 1``)."""
    path = Path(path)
    if path.suffix.lower() == ".hdr":
        hdr = path
        data = path.with_suffix("") if path.with_suffix("").suffix else path.with_suffix(".sli")
    else:
        data = path
        hdr = Path(str(path) + ".hdr")
        if not hdr.exists():
            hdr = path.with_suffix(".hdr")
    for p, what in ((hdr, "header"), (data, "data file")):
        if not p.exists():
            raise SSMCInputError(f"ENVI {what} not found", file=p, entry="?", field="(file)")
    check_regular_file(data, entry="?", what="ENVI spectral library data file")
    try:
        htext = read_bytes_bounded(hdr, max_bytes=MAX_TEXT_BYTES, entry="?", field="(header)",
                                   what="ENVI header").decode("utf-8", errors="strict")
    except UnicodeDecodeError:
        raise SSMCInputError("header is not text", file=hdr, entry="?", field="(header)") from None
    h = parse_envi_header(htext, hdr)
    ftype = h.get("file type", "")
    notes = [f"ENVI {data.name} sha256 {sha256_file(data)[:16]}"]
    if "spectral library" not in ftype.lower():
        raise SSMCInputError(f"file type is {ftype!r}, expected 'ENVI Spectral Library'", file=hdr,
                             entry="?", field="file type")
    samples = _hdr_int(h, "samples", hdr)
    lines = _hdr_int(h, "lines", hdr)
    bands = _hdr_int(h, "bands", hdr, 1)
    if bands != 1:
        raise SSMCInputError(f"a spectral library has bands = 1, got {bands}", file=hdr, entry="?",
                             field="bands")
    dt = _hdr_int(h, "data type", hdr)
    if dt not in _ENVI_DTYPES:
        raise SSMCInputError(f"unsupported data type {dt} (supported: {sorted(_ENVI_DTYPES)})", file=hdr,
                             entry="?", field="data type")
    order = _hdr_int(h, "byte order", hdr, 0)
    if order not in (0, 1):
        raise SSMCInputError(f"byte order must be 0 or 1, got {order}", file=hdr, entry="?",
                             field="byte order")
    offset = _hdr_int(h, "header offset", hdr, 0)
    if samples < 2 or lines < 1 or offset < 0:
        raise SSMCInputError(f"bad dimensions samples={samples} lines={lines} offset={offset}", file=hdr,
                             entry="?", field="samples")
    wl_raw = h.get("wavelength")
    if not isinstance(wl_raw, list) or len(wl_raw) != samples:
        raise SSMCInputError(f"'wavelength' must list {samples} values (one per sample), got "
                             f"{len(wl_raw) if isinstance(wl_raw, list) else wl_raw!r}", file=hdr,
                             entry="?", field="wavelength")
    try:
        wl = np.array([float(x) for x in wl_raw])
    except ValueError:
        raise SSMCInputError("'wavelength' values must be numbers", file=hdr, entry="?",
                             field="wavelength") from None
    names = h.get("spectra names")
    if names is None:
        names = [f"spectrum_{k}" for k in range(lines)]
    if not isinstance(names, list) or len(names) != lines:
        raise SSMCInputError(f"'spectra names' must list {lines} names", file=hdr, entry="?",
                             field="spectra names")
    dtype = np.dtype(_ENVI_DTYPES[dt]).newbyteorder("<" if order == 0 else ">")
    need = offset + samples * lines * dtype.itemsize
    size = data.stat().st_size
    if size < need:
        raise SSMCInputError(f"data file has {size} bytes, header needs {need} (truncated?)", file=data,
                             entry="?", field="(file)")
    arr = np.fromfile(data, dtype=dtype, count=samples * lines, offset=offset).astype(float)
    arr = arr.reshape(lines, samples)
    sf = h.get("reflectance scale factor")
    if sf not in (None, ""):
        try:
            sf = float(sf)
        except ValueError:
            raise SSMCInputError(f"'reflectance scale factor' must be a number, got {sf!r}", file=hdr,
                                 entry="?", field="reflectance scale factor") from None
        if not sf > 0:
            raise SSMCInputError("'reflectance scale factor' must be > 0", file=hdr, entry="?",
                                 field="reflectance scale factor")
        arr = arr / sf
        notes.append(f"divided by reflectance scale factor {sf:g}")
    f = _unit_factor(_envi_unit(h.get("wavelength units")), wl, hdr, "?", notes, "header")
    return SpectralLibraryFile(list(names), wl * f, arr, h, data, notes)


def _envi_unit(u):
    if u in (None, "", "Unknown", "unknown"):
        return None
    u = str(u).strip().lower()
    return "um" if u.startswith("micro") else "nm" if u.startswith("nano") else u


# ----------------------------------------------------------------------------- spectrum -> w
def grid_count(wl_um, step_um, *, file=None, entry=None, field="step_um") -> int:
    """Number of grid wavelengths (multiples of ``step_um``) inside the spectrum's range, checked
    before any grid is built: ``step_um`` finite and > 0, at most `library_schema.MAX_TABLE`
    samples (the longest table an entry holds), at least 2."""
    from .library_schema import MAX_TABLE
    try:
        step = float(step_um)
    except (TypeError, ValueError):
        step = float("nan")
    if not (math.isfinite(step) and step > 0.0):
        raise SSMCInputError(f"the wavelength step must be a finite number > 0 um, got {step_um!r}",
                             file=file, entry=entry, field=field)
    lo_um, hi_um = float(wl_um[0]), float(wl_um[-1])
    span = (hi_um - lo_um) / step           # finite: lo, hi are checked wavelengths, step > 0
    if span > MAX_TABLE - 1:
        raise SSMCInputError(f"a {step:g} um step over {lo_um:g}-{hi_um:g} um gives about {span:.3g} "
                             f"samples; an entry's table holds at most {MAX_TABLE} "
                             f"(a step of at least {(hi_um - lo_um) / (MAX_TABLE - 1):.3g} um)",
                             file=file, entry=entry, field=field)
    lo = math.ceil(lo_um / step - 1e-9)
    hi = math.floor(hi_um / step + 1e-9)
    n = hi - lo + 1
    if n < 2:
        raise SSMCInputError(f"spectrum {lo_um:g}-{hi_um:g} um too short for a {step:g} um grid",
                             file=file, entry=entry, field="wavelength")
    return n


def default_grid(wl_um: np.ndarray, step_um: float = DEFAULT_STEP_UM) -> np.ndarray:
    """Multiples of ``step_um`` inside the spectrum's range (e.g. 0.40, 0.45, ..., 2.45 um)."""
    n = grid_count(wl_um, step_um)
    lo = math.ceil(wl_um[0] / step_um - 1e-9) * step_um
    return np.round(lo + step_um * np.arange(n), 6)


def resample_to_grid(wl_um, values, grid_um, fwhm_um) -> np.ndarray:
    """Gaussian bands of FWHM ``fwhm_um`` at ``grid_um``; near the ends of the table a band narrows
    to (distance to the end) / 1.2 so that < 1% of it falls outside, down to plain linear
    interpolation at the very end (no extrapolation)."""
    wl = np.asarray(wl_um, dtype=float)
    out = np.empty(len(grid_um))
    for k, g in enumerate(grid_um):
        if g < wl[0] - 1e-9 or g > wl[-1] + 1e-9:
            raise SSMCInputError(f"grid wavelength {g:g} um outside the spectrum {wl[0]:g}-{wl[-1]:g} um",
                                 field="wavelength")
        f = min(fwhm_um, (min(g - wl[0], wl[-1] - g)) / 1.2)
        if f < 1e-4:
            out[k] = np.interp(g, wl, values)
        else:
            out[k] = resample(wl, values, BandSet.gaussian([g], f), max_outside=0.01)[0]
    return out


def spectrum_to_w(spec: Spectrum, grid_um=None, mu0=None, *, step_um: float = DEFAULT_STEP_UM,
                  decimals: int = 5) -> dict:
    """Resample a reflectance spectrum to ``grid_um`` (Gaussian bands, FWHM = grid step; core.physics.spectral)
    and invert to w at ``mu0``. Returns {wavelength_um, w, r_h, uncertainty, notes}."""
    from .library import MU0_LAB_DEFAULT, invert_w
    mu0 = MU0_LAB_DEFAULT if mu0 is None else mu0
    wl, refl = spec.wavelength_um, spec.reflectance
    grid = default_grid(wl, step_um) if grid_um is None else np.asarray(grid_um, dtype=float)
    fwhm = float(np.min(np.diff(grid))) if grid.size > 1 else step_um
    notes = list(spec.notes)
    # gaps in the source (e.g. removed water-vapour bands) are bridged by linear interpolation
    d = np.diff(wl)
    typical = float(np.median(d))
    gaps = [(wl[k], wl[k + 1]) for k in np.nonzero(d > 3 * typical)[0]]
    in_gap = [float(g) for g in grid if any(a < g < b for a, b in gaps)]
    if gaps:
        notes.append("source gaps " + ", ".join(f"{a:g}-{b:g} um" for a, b in gaps)
                     + " bridged by linear interpolation" + (f" (grid points {in_gap})" if in_gap else ""))
    r = np.clip(resample_to_grid(wl, refl, grid, fwhm), 0.0, 1.0)
    w = invert_w(r, mu0)
    w_lo = invert_w(r, MU0_UNCERTAINTY_RANGE[0])
    w_hi = invert_w(r, MU0_UNCERTAINTY_RANGE[1])
    unc = 0.5 * np.abs(np.asarray(w_hi) - np.asarray(w_lo))
    q = 10.0 ** -decimals
    return {"wavelength_um": [round(float(x), 6) for x in grid],
            "w": [round(float(x), decimals) for x in np.clip(w, 0, 1)],
            "r_h": [round(float(x), decimals) for x in r],
            "uncertainty": [round(max(float(x), q), decimals) for x in unc],
            "notes": notes, "fwhm_um": fwhm}


NOMINAL_DEFAULTS = {
    "h": (0.06, "typical opposition width of particulate soils in Hapke fits (0.03-0.1); the "
                "spectrum carries no angular information"),
    "xi": (-0.1, "mildly backscattering particles, typical of natural surfaces; a reflectance "
                 "spectrum carries no angular information"),
    "theta_bar_deg": (0.0, "0 reproduces the paper's Eq. 2 (no macroscopic roughness); a fit to "
                           "angular data should replace it"),
}


def entry_from_spectrum(spec: Spectrum, *, code: int, name: str, klass: str, template=None,
                        mu0=None, grid_um=None, step_um: float = DEFAULT_STEP_UM, source: str | None = None,
                        licence: str | None = None, reference: str | None = None,
                        description: str = "") -> dict:
    """A schema-v1 entry dict whose w(lambda) is inverted from ``spec``; the other parameters are
    copied from ``template`` (an `Entry`, with their provenance) or set to documented nominal values."""
    from .library import MU0_LAB_DEFAULT
    mu0v = MU0_LAB_DEFAULT if mu0 is None else mu0
    res = spectrum_to_w(spec, grid_um, mu0v, step_um=step_um)
    mu0_txt = (f"mu0 = {mu0v:.6g} (i = {math.degrees(math.acos(mu0v)):.4g} deg)"
               if not isinstance(mu0v, str) else "the bihemispherical albedo")
    method = (f"reflectance resampled to Gaussian bands (FWHM {res['fwhm_um']:g} um, narrower at the "
              f"ends of the source range) at the listed "
              f"wavelengths, then exact inversion of r_h(mu0) = 1 - gamma H(mu0) (exact Chandrasekhar "
              f"H; notes section 2) at {mu0_txt}, the reflectance read as directional-hemispherical; "
              f"uncertainty = half the spread of w for mu0 in [cos 60, cos 20 deg]")
    if res["notes"]:
        method += ". " + "; ".join(res["notes"])
    prov_w = {"source": source or f"spectrum '{spec.name}' from {spec.source_file}", "method": method,
              "nominal": False, "uncertainty": res["uncertainty"]}
    if licence:
        prov_w["licence"] = licence
    if reference:
        prov_w["reference"] = reference
    params: dict = {"w": {"wavelength_um": res["wavelength_um"], "value": res["w"]}}
    prov: dict = {"w": prov_w}
    if template is not None:
        tp = template.raw_params
        for k, v in tp.items():
            if k in ("w",):
                continue
            if k == "b0" and isinstance(v, dict):
                continue  # a spectral b0 belongs to the template's own w
            params[k] = v
        for k, p in template.provenance.items():
            if k in params and k != "w":
                p = dict(p)
                p["method"] = f"copied from library entry {template.code} ('{template.name}'): {p['method']}"
                prov[k] = p
        for k in ("temperature_k",):
            if k in template.thermal:
                prov[k] = dict(template.provenance[k])
    else:
        params.update({"h": NOMINAL_DEFAULTS["h"][0], "phase": "hg1", "xi": NOMINAL_DEFAULTS["xi"][0],
                       "theta_bar_deg": NOMINAL_DEFAULTS["theta_bar_deg"][0]})
        for k in ("h", "xi", "theta_bar_deg"):
            prov[k] = {"source": "importer default (ssmc_addon.core.materials.importers)", "method": "nominal",
                       "nominal": True, "reasoning": NOMINAL_DEFAULTS[k][1]}
    doc = {"schema_version": 1, "code": int(code), "name": name, "class": klass,
           "description": description, "params": params}
    if template is not None and template.thermal:
        doc["thermal"] = dict(template.thermal)
    doc["provenance"] = prov
    doc["metadata"] = {"importer": "ssmc_addon.core.materials.importers", "mu0": mu0v, "r_h": res["r_h"]}
    return doc
