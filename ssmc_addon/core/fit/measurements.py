"""Bidirectional reflectance measurements for fitting (bpy-free). See docs/fitting.md.

A measurement file is CSV, parsed (never executed), in one of two layouts:

* **long** (one value per row): columns `i_deg`, `e_deg`, `psi_deg` *or* `phase_deg`, `band` and/or
  `wavelength_um`, `value`, optional `sigma` (1-sigma, same unit as value), optional `quantity`
  (constant over the file) and, for radiance, `irradiance_w_m2_um` (J of that row's band).
* **wide** (one geometry per row, one column per band): geometry columns as above plus value columns
  `<KIND>_<band>` (KIND one of BRF/REFF, RADF, BRDF, R, RAD; e.g. `BRF_450nm`), optional
  `sigma_<band>` and, for radiance, `J_<band>`. The goniometer files in `../shared/data/gonio/`
  (`i_deg, view_azimuth_cmd_deg, view_zenith_cmd_deg, BRF_<n>nm`) are this layout: the source
  azimuth is 0, so the view azimuth is the relative azimuth psi (0 = backscatter, viewer on the
  source side; 180 = forward) and the view zenith is e.

Header lines starting with `#` carry metadata as `# key: value` (`quantity`, `sample`,
`irradiance_w_m2_um` as a comma list in band order for wide radiance files, anything else is kept
as free metadata).

Quantities (architecture.md "Units and names"; notes section 1), all converted to the reflectance
factor REFF (BRF, unitless) for fitting, with sigma converted by the same factor:

| quantity           | meaning                         | unit                 | REFF =            |
| ------------------ | ------------------------------- | -------------------- | ----------------- |
| `reff`             | reflectance factor, BRF         | 1                    | x                 |
| `radiance_factor`  | RADF = pi r (I/F)               | 1                    | x / mu0           |
| `brdf`             | r / mu0                         | sr^-1                | pi x              |
| `r`                | Hapke bidirectional reflectance | sr^-1                | pi x / mu0        |
| `radiance`         | I = J r                         | W m^-2 sr^-1 um^-1   | pi x / (J mu0)    |

Validation: angles are degrees; incidence and emission must lie in [0, 90) (90 or more is below the
horizon or grazing, where REFF is undefined), the phase angle in [0, 180], azimuths are wrapped to
[0, 360); a missing/NaN value drops that value and is reported in `Measurements.flags`; NaN or
non-numeric angles, infinite or negative values, non-positive sigma, an empty file and a file with
no usable value raise `SSMCInputError` naming the file, the row (line number) and the column.
"""
from __future__ import annotations

import hashlib
import math
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ...errors import SSMCInputError
from ..files.textread import csv_cells

QUANTITIES = ("reff", "radiance_factor", "brdf", "r", "radiance")
QUANTITY_UNITS = {"reff": "1", "radiance_factor": "1", "brdf": "sr^-1", "r": "sr^-1",
                  "radiance": "W m^-2 sr^-1 um^-1"}
_QUANTITY_ALIASES = {
    "reff": "reff", "brf": "reff", "reflectance_factor": "reff", "rf": "reff", "hdrf": "reff",
    "radf": "radiance_factor", "radiance_factor": "radiance_factor", "i/f": "radiance_factor",
    "brdf": "brdf", "r": "r", "bidirectional_reflectance": "r",
    "rad": "radiance", "radiance": "radiance", "l": "radiance",
}
# wide-layout value-column prefixes -> quantity
_WIDE_PREFIX = {"brf": "reff", "reff": "reff", "radf": "radiance_factor", "brdf": "brdf",
                "r": "r", "rad": "radiance", "l": "radiance"}
_COL_ALIASES = {
    "i_deg": ("i_deg", "i", "incidence_deg", "sza_deg", "source_zenith_deg"),
    "e_deg": ("e_deg", "e", "emission_deg", "vza_deg", "view_zenith_deg", "view_zenith_cmd_deg"),
    "psi_deg": ("psi_deg", "psi", "relative_azimuth_deg", "raa_deg", "view_azimuth_cmd_deg",
                "view_azimuth_deg"),
    "phase_deg": ("phase_deg", "g_deg", "phase", "g"),
}
_WAVELENGTH_IN_NAME = re.compile(r"^(\d+(?:\.\d+)?)\s*(nm|um|µm)$", re.IGNORECASE)


@dataclass(frozen=True)
class Measurements:
    """Measured values on a (geometry x band) grid.

    Geometry arrays have shape (m,), value arrays (m, nb) (band axis last, architecture.md).
    `values` are in `quantity` units as read; `reff()` converts to the reflectance factor.
    `mask` is True where a value exists (long files need not have every band at every geometry;
    NaN values are masked and listed in `flags`).
    """
    i_deg: np.ndarray
    e_deg: np.ndarray
    psi_deg: np.ndarray
    bands: tuple
    wavelength_um: np.ndarray           # (nb,), NaN where the band name gives none
    values: np.ndarray                  # (m, nb), NaN where masked
    mask: np.ndarray                    # (m, nb) bool
    quantity: str = "reff"
    sigma: np.ndarray | None = None     # (m, nb) 1-sigma in `quantity` units, or None
    irradiance: np.ndarray | None = None  # (m, nb) J in W m^-2 um^-1 (radiance only)
    source: str | None = None
    sha256: str | None = None
    lines: np.ndarray | None = None     # (m,) file line number of each geometry's first row
    layout: str = "long"
    metadata: dict = field(default_factory=dict)
    flags: tuple = ()                   # plain-words notes on what was dropped or suspicious
    warnings: tuple = ()                # plain-words notes the fit reports as warnings (data:warning)
    parts: tuple = ()                   # combined files: ((source, sha256, quantity), ...) (`combine`)
    part: np.ndarray | None = None      # (m,) index into `parts` of each geometry's file

    @property
    def n_geometries(self) -> int:
        return int(self.i_deg.shape[0])

    @property
    def n_bands(self) -> int:
        return len(self.bands)

    @property
    def n_values(self) -> int:
        return int(self.mask.sum())

    def _to_reff_factor(self) -> np.ndarray:
        """(m, nb) factor f with REFF = f * value (table in the module docstring)."""
        mu0 = np.cos(np.radians(self.i_deg))[:, None] * np.ones((1, self.n_bands))
        q = self.quantity
        if q == "reff":
            return np.ones_like(mu0)
        if q == "radiance_factor":
            return 1.0 / mu0
        if q == "brdf":
            return np.full_like(mu0, math.pi)
        if q == "r":
            return math.pi / mu0
        if q == "radiance":
            return math.pi / (self.irradiance * mu0)
        raise SSMCInputError(f"unknown quantity '{q}' (expected one of {', '.join(QUANTITIES)})",
                             file=self.source, field="quantity")

    def reff(self) -> tuple[np.ndarray, np.ndarray | None]:
        """(values, sigma) as reflectance factor REFF (unitless), NaN where masked."""
        f = self._to_reff_factor()
        vals = np.where(self.mask, self.values * f, np.nan)
        sig = None if self.sigma is None else np.where(self.mask, self.sigma * f, np.nan)
        return vals, sig

    def phase_deg(self) -> np.ndarray:
        """Phase angle g in degrees per geometry (paper Eq. 1), computed stably via atan2."""
        return phase_angle_deg(self.i_deg, self.e_deg, self.psi_deg)

    def subset(self, keep: np.ndarray, note: str | None = None) -> "Measurements":
        """A copy keeping geometries where `keep` (bool (m,)) is True."""
        keep = np.asarray(keep, bool)
        def take(a):
            return None if a is None else a[keep]
        flags = self.flags + ((note,) if note else ())
        return Measurements(
            i_deg=self.i_deg[keep], e_deg=self.e_deg[keep], psi_deg=self.psi_deg[keep],
            bands=self.bands, wavelength_um=self.wavelength_um, values=self.values[keep],
            mask=self.mask[keep], quantity=self.quantity, sigma=take(self.sigma),
            irradiance=take(self.irradiance), source=self.source, sha256=self.sha256,
            lines=take(self.lines), layout=self.layout, metadata=dict(self.metadata), flags=flags,
            warnings=self.warnings, parts=self.parts, part=take(self.part))

    def duplicate_rows(self) -> list[tuple[int, int]]:
        """(row, earlier row) pairs of rows that copy an earlier row exactly: the same i, e, psi
        and the same value (and sigma) in every band. True repeat measurements differ by their
        noise; an identical row is a copy, and counting it twice shrinks every sigma."""
        seen: dict = {}
        out = []
        for k in range(self.n_geometries):
            vals = tuple(np.round(np.where(self.mask[k], self.values[k], np.inf), 12).tolist())
            sig = () if self.sigma is None else tuple(np.round(np.nan_to_num(self.sigma[k], nan=-1.0), 12).tolist())
            key = (round(float(self.i_deg[k]), 9), round(float(self.e_deg[k]), 9),
                   round(float(self.psi_deg[k]), 9), vals, sig)
            if key in seen:
                out.append((k, seen[key]))
            else:
                seen[key] = k
        return out

    def repeat_groups(self, tol_deg: float = 0.05) -> list[np.ndarray]:
        """Groups (index arrays, size >= 2) of geometries that are physically identical.

        Two rows are the same geometry when i, e and the phase angle g agree to `tol_deg`: at
        e = 0 (or i = 0) the azimuth is undefined, so nadir views at different commanded azimuths
        are one geometry (the smooth model depends on i, e, g only).
        """
        g = self.phase_deg()
        key = np.round(np.stack([self.i_deg, self.e_deg, g], axis=1) / tol_deg).astype(np.int64)
        _, inverse, counts = np.unique(key, axis=0, return_inverse=True, return_counts=True)
        inverse = np.asarray(inverse).reshape(-1)
        return [np.flatnonzero(inverse == k) for k in np.flatnonzero(counts >= 2)]

    def describe_geometry(self) -> dict:
        """Coverage numbers used by the fit diagnostics (degrees)."""
        g = self.phase_deg()
        return {
            "n_geometries": self.n_geometries,
            "n_distinct_geometries": _n_distinct(self.i_deg, self.e_deg, g),
            "incidence_deg": sorted({round(float(x), 3) for x in self.i_deg}),
            "emission_range_deg": [float(self.e_deg.min()), float(self.e_deg.max())],
            "phase_range_deg": [float(g.min()), float(g.max())],
            "n_phase_below_5deg": int(len({round(float(x), 2) for x in g[g < 5.0]})),
            "n_geometries_phase_above_100deg": int((g >= 100.0 - 1e-9).sum()),
        }


def phase_angle_deg(i_deg, e_deg, psi_deg) -> np.ndarray:
    """g (degrees) from i, e, psi (degrees): atan2(|a x b|, a . b) of the unit vectors (paper Eq. 1)."""
    i, e, p = (np.radians(np.asarray(x, float)) for x in (i_deg, e_deg, psi_deg))
    sun = np.stack([np.sin(i), np.zeros_like(i), np.cos(i)], axis=-1)
    view = np.stack([np.sin(e) * np.cos(p), np.sin(e) * np.sin(p), np.cos(e)], axis=-1)
    cross = np.linalg.norm(np.cross(sun, view), axis=-1)
    return np.degrees(np.arctan2(cross, np.sum(sun * view, axis=-1)))


def _n_distinct(i, e, g, tol=0.05) -> int:
    key = np.round(np.stack([i, e, g], axis=1) / tol).astype(np.int64)
    return int(np.unique(key, axis=0).shape[0])


def normalise_quantity(name: str, *, file=None, entry=None, field="quantity") -> str:
    q = _QUANTITY_ALIASES.get(str(name).strip().lower())
    if q is None:
        raise SSMCInputError(f"unknown quantity '{name}' (expected one of {', '.join(QUANTITIES)}: "
                             "reff = reflectance factor/BRF, radiance_factor = pi r, brdf = r/mu0 "
                             "in sr^-1, r in sr^-1, radiance in W m^-2 sr^-1 um^-1 with J)",
                             file=file, entry=entry, field=field)
    return q


def wavelength_from_band(name: str) -> float:
    """Wavelength in um from a band name such as '450nm', '0.45um'; NaN when it has none."""
    m = _WAVELENGTH_IN_NAME.match(name.strip())
    if not m:
        return float("nan")
    v = float(m.group(1))
    return v / 1000.0 if m.group(2).lower() == "nm" else v


# --------------------------------------------------------------------------------------------
# reading

def read_measurements(path, *, quantity: str | None = None, percent: bool = False) -> Measurements:
    """Read a measurement CSV (layouts in the module docstring). `quantity` overrides the file's.
    A file whose median reflectance factor exceeds MAX_MEDIAN_REFF (values in percent) is refused;
    `percent=True` divides the values (and sigma) by 100."""
    path = Path(path)
    src = str(path)
    if not path.exists():
        raise SSMCInputError("measurement file not found", file=src)
    from ..files.textread import MAX_TEXT_BYTES, decode_text, read_bytes_bounded
    raw = read_bytes_bounded(path, max_bytes=MAX_TEXT_BYTES, field=None, what="measurement CSV")
    text = decode_text(raw, file=src, field=None, what="measurement CSV")   # NUL anywhere, UTF-16, bad UTF-8
    sha = hashlib.sha256(raw).hexdigest()

    meta: dict = {}
    data_lines: list[tuple[int, str]] = []
    for lineno, line in enumerate(text.splitlines(), start=1):
        s = line.strip()
        if not s:
            continue
        if s.startswith("#"):
            body = s.lstrip("#").strip()
            m = re.match(r"^([A-Za-z_][A-Za-z0-9_ ]*?)\s*[:=]\s*(.*)$", body)
            if m:
                meta[m.group(1).strip().lower().replace(" ", "_")] = m.group(2).strip()
            continue
        data_lines.append((lineno, line))
    if not data_lines:
        raise SSMCInputError("empty measurement file (no header row and no data)", file=src)
    header_lineno, header_line = data_lines[0]
    header = [h.strip() for h in csv_cells(header_line, file=src, entry=f"line {header_lineno}")]
    if len(data_lines) < 2:
        raise SSMCInputError("measurement file has a header but no data rows", file=src,
                             entry=f"line {header_lineno}")
    lower = [h.lower() for h in header]
    if len(set(lower)) != len(lower):
        dup = sorted({h for h in lower if lower.count(h) > 1})
        raise SSMCInputError(f"duplicate column name(s) {dup}", file=src, entry=f"line {header_lineno}")
    rows: list[tuple[int, list[str]]] = []
    for lineno, line in data_lines[1:]:
        cells = [c.strip() for c in csv_cells(line, file=src, entry=f"line {lineno}")]
        if len(cells) != len(header):
            raise SSMCInputError(f"{len(cells)} columns, header has {len(header)}", file=src,
                                 entry=f"line {lineno}")
        rows.append((lineno, cells))

    q_meta = quantity if quantity is not None else meta.get("quantity")
    if "value" in lower:
        meas = _read_long(src, sha, header, lower, rows, meta, q_meta)
    else:
        meas = _read_wide(src, sha, header, lower, rows, meta, q_meta)
    return _check_scale(meas, percent)


def _find(lower: list[str], key: str) -> int | None:
    for alias in _COL_ALIASES[key]:
        if alias in lower:
            return lower.index(alias)
    return None


def _num(cell: str, *, src, lineno, col, allow_nan=False) -> float:
    if cell == "" or cell.lower() in ("nan", "na", "n/a", "null", "none", "-"):
        if allow_nan:
            return float("nan")
        raise SSMCInputError("missing number", file=src, entry=f"line {lineno}", field=col)
    try:
        v = float(cell)
    except ValueError:
        raise SSMCInputError(f"'{cell}' is not a number", file=src, entry=f"line {lineno}",
                             field=col) from None
    if math.isnan(v) and not allow_nan:
        raise SSMCInputError("NaN is not allowed here", file=src, entry=f"line {lineno}", field=col)
    return v


def _geometry(src, header, lower, rows):
    """Parse and validate i, e, psi (from psi or phase) per row -> arrays in degrees."""
    ci, ce = _find(lower, "i_deg"), _find(lower, "e_deg")
    cp, cg = _find(lower, "psi_deg"), _find(lower, "phase_deg")
    missing = [n for n, c in (("i_deg", ci), ("e_deg", ce)) if c is None]
    if cp is None and cg is None:
        missing.append("psi_deg or phase_deg")
    if missing:
        raise SSMCInputError(f"missing geometry column(s): {', '.join(missing)} (columns found: "
                             f"{', '.join(header)})", file=src, field=missing[0])
    i = np.empty(len(rows)); e = np.empty(len(rows)); psi = np.empty(len(rows))
    for k, (lineno, cells) in enumerate(rows):
        vi = _num(cells[ci], src=src, lineno=lineno, col=header[ci])
        ve = _num(cells[ce], src=src, lineno=lineno, col=header[ce])
        for v, col in ((vi, header[ci]), (ve, header[ce])):
            if not (0.0 <= v < 90.0):
                raise SSMCInputError(f"{v:g} deg is outside [0, 90) degrees (zenith angles are "
                                     "degrees; 90 or more is at or below the horizon)",
                                     file=src, entry=f"line {lineno}", field=col)
        if cp is not None:
            vp = _num(cells[cp], src=src, lineno=lineno, col=header[cp])
            if not math.isfinite(vp):
                raise SSMCInputError("azimuth must be finite", file=src, entry=f"line {lineno}",
                                     field=header[cp])
            vp = _wrap360(vp)
            if cg is not None:  # both given: they must agree (paper Eq. 1)
                vg = _num(cells[cg], src=src, lineno=lineno, col=header[cg])
                g_calc = float(phase_angle_deg(vi, ve, vp))
                if abs(g_calc - vg) > 0.5:
                    raise SSMCInputError(f"phase angle {vg:g} deg disagrees with i, e, psi "
                                         f"(Eq. 1 gives {g_calc:.3f} deg)", file=src,
                                         entry=f"line {lineno}", field=header[cg])
        else:
            vg = _num(cells[cg], src=src, lineno=lineno, col=header[cg])
            vp = _psi_from_phase(vi, ve, vg, src=src, lineno=lineno, col=header[cg])
        i[k], e[k], psi[k] = vi, ve, vp
    return i, e, psi


def _wrap360(a):
    """Azimuth(s) into [0, 360): x % 360 can round to 360.0 for tiny negative x."""
    w = np.mod(a, 360.0)
    w = np.where(w >= 360.0, 0.0, w)
    return float(w) if np.ndim(w) == 0 else w


def _psi_from_phase(i_deg, e_deg, g_deg, *, src, lineno, col) -> float:
    """psi in [0, 180] from cos g = cos i cos e + sin i sin e cos psi (paper Eq. 1)."""
    if not (0.0 <= g_deg <= 180.0):
        raise SSMCInputError(f"phase angle {g_deg:g} deg is outside [0, 180]", file=src,
                             entry=f"line {lineno}", field=col)
    lo, hi = abs(i_deg - e_deg), i_deg + e_deg
    if not (lo - 1e-6 <= g_deg <= hi + 1e-6):
        raise SSMCInputError(f"phase angle {g_deg:g} deg is impossible for i = {i_deg:g}, "
                             f"e = {e_deg:g} (must lie in [|i - e|, i + e] = [{lo:g}, {hi:g}])",
                             file=src, entry=f"line {lineno}", field=col)
    si, se = math.sin(math.radians(i_deg)), math.sin(math.radians(e_deg))
    if si * se < 1e-12:
        return 0.0  # azimuth undefined at i = 0 or e = 0
    c = (math.cos(math.radians(g_deg)) - math.cos(math.radians(i_deg)) * math.cos(math.radians(e_deg))) / (si * se)
    return math.degrees(math.acos(min(1.0, max(-1.0, c))))


def _check_value(v, *, src, lineno, col, what="value"):
    if math.isnan(v):
        return
    if math.isinf(v):
        raise SSMCInputError(f"{what} is infinite", file=src, entry=f"line {lineno}", field=col)


#: Largest reflectance factor (REFF, unitless) a measurement may hold. The model's REFF grows like
#: 1/mu0 towards grazing: within the fit's parameter ranges (core.fit.fit_model.DEFAULT_BOUNDS: s <= 50
#: normalised, n <= 3) it reaches 3.1e8 at i = e = 89.99 deg in the mirror geometry (measured with
#: hapke.evaluate), so 1e12 refuses no value a surface can give at a measurable angle, while a
#: value like 1e308 (a unit or file error) would overflow the fit's sums of squares.
MAX_VALUE_REFF = 1e12


def _too_large(vals, i_deg, jarr, q, *, src, line_of, col_of):
    """Refuse a value whose reflectance factor exceeds MAX_VALUE_REFF, naming its line and column
    (the fit would otherwise fail with "did not converge"). vals (m, nb) in quantity `q`."""
    mu0 = np.cos(np.radians(np.asarray(i_deg, float)))[:, None]
    factor = {"reff": 1.0, "radiance_factor": 1.0 / mu0, "brdf": math.pi, "r": math.pi / mu0}
    with np.errstate(over="ignore", invalid="ignore", divide="ignore"):
        f = factor[q] if q in factor else math.pi / (np.asarray(jarr, float) * mu0)
        reff = np.abs(np.asarray(vals, float) * f)
    big = np.argwhere(np.isfinite(np.asarray(vals, float)) & (reff > MAX_VALUE_REFF))
    if big.size:
        k, b = (int(x) for x in big[0])
        raise SSMCInputError(f"value {float(vals[k, b]):g} ({q}; reflectance factor {float(reff[k, b]):.3g}) is "
                             f"beyond the largest reflectance factor a surface gives at a measurable angle "
                             f"({MAX_VALUE_REFF:g}): a unit or file error", file=src,
                             entry=f"line {line_of(k, b)}", field=col_of(b))


#: A negative value is instrument noise near zero (kept, with a warning) when it lies within 3 sigma
#: of zero (sigma given) or, without sigma, within this fraction of its band's largest value.
NEGATIVE_NOISE_FRACTION = 0.01


def _negatives(vals, sig, *, src, line_of, col_of) -> list[str]:
    """Judge the negative values of (m, nb) `vals`: within the noise (3 sigma, or without sigma
    NEGATIVE_NOISE_FRACTION of the band's largest value) they are kept as measured (clipping
    them would bias the fit) and listed in the returned warning; a gross one is an error naming
    the file, line and column. line_of(k, b) and col_of(b) name a value's line and column."""
    neg = np.argwhere(np.isfinite(vals) & (vals < 0.0))
    if not neg.size:
        return []
    with np.errstate(invalid="ignore"):
        top = np.nanmax(np.where(np.isfinite(vals), vals, -np.inf), axis=0)
    kept = []
    for k, b in neg:
        v = float(vals[k, b])
        if sig is not None and np.isfinite(sig[k, b]):
            tol, how = 3.0 * float(sig[k, b]), f"3 sigma = {3.0 * float(sig[k, b]):.3g}"
        else:
            tol = NEGATIVE_NOISE_FRACTION * max(float(top[b]), 0.0)
            how = f"{NEGATIVE_NOISE_FRACTION:.0%} of the band's largest value {float(top[b]):.4g}"
        if -v > tol:
            raise SSMCInputError(f"negative value {v:g}, beyond the noise ({how}): reflectance "
                                 "quantities and radiance cannot be negative (remove the row, or fix "
                                 "its calibration/dark offset)", file=src, entry=f"line {line_of(k, b)}",
                                 field=col_of(b))
        kept.append(f"line {line_of(k, b)} {col_of(b)} = {v:g}")
    return [f"{len(kept)} slightly negative value(s) kept as measured (within the noise near zero: "
            f"3 sigma, or {NEGATIVE_NOISE_FRACTION:.0%} of the band's largest value without sigma; "
            f"clipping would bias the fit): {_compact(kept, 6)}"]


#: A reflectance factor of a natural surface stays below ~1.5 except in a specular or hot-spot
#: peak; a file whose median REFF exceeds this is in percent or in the wrong quantity.
MAX_MEDIAN_REFF = 1.5


def _check_scale(meas: "Measurements", percent: bool) -> "Measurements":
    """Refuse reflectance given in percent (median REFF > MAX_MEDIAN_REFF), naming the file; with
    `percent=True` divide values and sigma by 100 (said in the flags)."""
    import dataclasses
    if percent:
        if meas.quantity not in ("reff", "radiance_factor"):
            raise SSMCInputError(f"percent applies to a dimensionless reflectance (reff or "
                                 f"radiance_factor), not '{meas.quantity}'", file=meas.source,
                                 field="quantity")
        meas = dataclasses.replace(
            meas, values=meas.values / 100.0, sigma=None if meas.sigma is None else meas.sigma / 100.0,
            flags=meas.flags + ("values given in percent: divided by 100",))
    y = meas.reff()[0]
    med = float(np.nanmedian(y[meas.mask]))
    if med > MAX_MEDIAN_REFF:
        hint = ("they look like percent (0-100): divide them by 100 or read them with percent=True "
                "(the fit command's --percent)" if meas.quantity in ("reff", "radiance_factor") and not percent
                else "check the quantity and unit of the values")
        raise SSMCInputError(f"median reflectance factor {med:.3g} (largest {float(np.nanmax(y)):.3g}): a "
                             f"natural surface has REFF below ~{MAX_MEDIAN_REFF:g}; {hint}", file=meas.source,
                             field="value")
    return meas


def _check_sigma(v, *, src, lineno, col):
    if not (math.isfinite(v) and v > 0.0):
        raise SSMCInputError(f"sigma must be a positive finite number (got {v:g})", file=src,
                             entry=f"line {lineno}", field=col)


def _read_long(src, sha, header, lower, rows, meta, q_meta) -> Measurements:
    i, e, psi = _geometry(src, header, lower, rows)
    cv = lower.index("value")
    cb = lower.index("band") if "band" in lower else None
    cw = next((lower.index(n) for n in ("wavelength_um", "wavelength") if n in lower), None)
    cwn = lower.index("wavelength_nm") if "wavelength_nm" in lower else None
    if cb is None and cw is None and cwn is None:
        raise SSMCInputError("a long-layout file needs a 'band' and/or 'wavelength_um' column",
                             file=src, field="band")
    cs = lower.index("sigma") if "sigma" in lower else None
    cq = lower.index("quantity") if "quantity" in lower else None
    cj = next((lower.index(n) for n in ("irradiance_w_m2_um", "irradiance", "j") if n in lower), None)

    # quantity: column (constant) or header or argument
    q = None
    if q_meta is not None:
        q = normalise_quantity(q_meta, file=src, field="quantity")
    if cq is not None:
        qs = {normalise_quantity(cells[cq], file=src, entry=f"line {ln}", field=header[cq])
              for ln, cells in rows}
        if len(qs) > 1:
            raise SSMCInputError(f"mixed quantities {sorted(qs)} in one file; split it",
                                 file=src, field=header[cq])
        qcol = qs.pop()
        if q is not None and qcol != q:
            raise SSMCInputError(f"quantity column says '{qcol}', header/argument says '{q}'",
                                 file=src, field=header[cq])
        q = qcol
    if q is None:
        raise SSMCInputError("the quantity is not stated: add a '# quantity: reff' header line "
                             "(reff|radiance_factor|brdf|r|radiance) or a 'quantity' column",
                             file=src, field="quantity")
    if q == "radiance" and cj is None:
        raise SSMCInputError("radiance needs the irradiance J of each row (column "
                             "'irradiance_w_m2_um', W m^-2 um^-1)", file=src, field="irradiance_w_m2_um")

    band_names: list[str] = []
    band_wl: dict[str, float] = {}
    per_row = []
    for (lineno, cells), gi in zip(rows, range(len(rows))):
        wl = float("nan")
        if cw is not None:
            wl = _num(cells[cw], src=src, lineno=lineno, col=header[cw])
        elif cwn is not None:
            wl = _num(cells[cwn], src=src, lineno=lineno, col=header[cwn]) / 1000.0
        if cw is not None or cwn is not None:
            if not (math.isfinite(wl) and wl > 0):
                raise SSMCInputError(f"wavelength must be positive (got {wl:g})", file=src,
                                     entry=f"line {lineno}", field=header[cw if cw is not None else cwn])
        name = cells[cb] if cb is not None else f"{wl * 1000:g}nm"
        if not name:
            raise SSMCInputError("empty band name", file=src, entry=f"line {lineno}", field=header[cb])
        if name not in band_wl:
            band_names.append(name)
            band_wl[name] = wl if math.isfinite(wl) else wavelength_from_band(name)
        elif math.isfinite(wl) and math.isfinite(band_wl[name]) and abs(band_wl[name] - wl) > 1e-9:
            raise SSMCInputError(f"band '{name}' has two wavelengths ({band_wl[name]:g} and {wl:g} um)",
                                 file=src, entry=f"line {lineno}", field=header[cw if cw is not None else cwn])
        v = _num(cells[cv], src=src, lineno=lineno, col=header[cv], allow_nan=True)
        _check_value(v, src=src, lineno=lineno, col=header[cv])
        s = float("nan")
        if cs is not None and not math.isnan(v):
            s = _num(cells[cs], src=src, lineno=lineno, col=header[cs])
            _check_sigma(s, src=src, lineno=lineno, col=header[cs])
        jv = float("nan")
        if q == "radiance":
            jv = _num(cells[cj], src=src, lineno=lineno, col=header[cj])
            if not (math.isfinite(jv) and jv > 0):
                raise SSMCInputError(f"irradiance J must be positive (got {jv:g} W m^-2 um^-1)",
                                     file=src, entry=f"line {lineno}", field=header[cj])
        per_row.append((lineno, name, v, s, jv))

    # pivot: geometry key -> index (rows at exactly the same i, e, psi share a geometry unless that
    # band is already filled there, in which case the row is a repeat and gets its own geometry)
    geo_index: dict = {}
    geoms: list[tuple[float, float, float, int]] = []
    cells_out: dict[tuple[int, int], tuple] = {}
    bidx = {b: k for k, b in enumerate(band_names)}
    for k, (lineno, name, v, s, jv) in enumerate(per_row):
        key0 = (round(i[k], 6), round(e[k], 6), round(psi[k], 6))
        rep = 0
        while True:
            gk = geo_index.get(key0 + (rep,))
            if gk is None:
                gk = len(geoms)
                geo_index[key0 + (rep,)] = gk
                geoms.append((i[k], e[k], psi[k], lineno))
                break
            if (gk, bidx[name]) not in cells_out:
                break
            rep += 1
        cells_out[(gk, bidx[name])] = (v, s, jv, lineno)

    m, nb = len(geoms), len(band_names)
    vals = np.full((m, nb), np.nan)
    sig = np.full((m, nb), np.nan) if cs is not None else None
    jarr = np.full((m, nb), np.nan) if q == "radiance" else None
    nan_lines = []
    for (gk, bk), (v, s, jv, lineno) in cells_out.items():
        vals[gk, bk] = v
        if math.isnan(v):
            nan_lines.append(lineno)
        if sig is not None:
            sig[gk, bk] = s
        if jarr is not None:
            jarr[gk, bk] = jv
    vline = {k: ln for k, (_, _, _, ln) in cells_out.items()}
    _too_large(vals, [g[0] for g in geoms], jarr, q, src=src, line_of=lambda k, b: vline[(int(k), int(b))],
               col_of=lambda b: f"{header[cv]} (band {band_names[b]})")
    warn = _negatives(vals, sig, src=src, line_of=lambda k, b: vline[(int(k), int(b))],
                      col_of=lambda b: f"{header[cv]} (band {band_names[b]})")
    flags = []
    if nan_lines:
        flags.append(f"{len(nan_lines)} value(s) missing/NaN and left out of the fit "
                     f"(lines {_compact(sorted(nan_lines))})")
    n_absent = int(m * nb - len(cells_out))
    if n_absent:
        flags.append(f"{n_absent} (geometry, band) combination(s) not measured")
    ga = np.array(geoms, dtype=float)
    return _finish(src, sha, "long", ga[:, 0], ga[:, 1], ga[:, 2], tuple(band_names),
                   np.array([band_wl[b] for b in band_names]), vals, sig, jarr, q,
                   ga[:, 3].astype(int), meta, flags, warn)


def _read_wide(src, sha, header, lower, rows, meta, q_meta) -> Measurements:
    i, e, psi = _geometry(src, header, lower, rows)
    geo_cols = {c for key in _COL_ALIASES for c in [_find(lower, key)] if c is not None}
    value_cols: list[tuple[int, str, str]] = []   # (column, band, quantity)
    sigma_cols: dict[str, int] = {}
    j_cols: dict[str, int] = {}
    ignored = []
    for c, name in enumerate(header):
        if c in geo_cols:
            continue
        if "_" not in name:
            ignored.append(name)
            continue
        prefix, band = name.split("_", 1)
        p = prefix.lower()
        if p == "sigma":
            sigma_cols[band] = c
        elif p == "j":
            j_cols[band] = c
        elif p in _WIDE_PREFIX:
            value_cols.append((c, band, _WIDE_PREFIX[p]))
        else:
            ignored.append(name)
    if not value_cols:
        raise SSMCInputError("no value columns: expected a 'value' column (long layout) or "
                             "columns named <KIND>_<band> such as BRF_450nm (wide layout; KIND "
                             "one of BRF, REFF, RADF, BRDF, R, RAD)", file=src, field="value")
    qs = {q for _, _, q in value_cols}
    if len(qs) > 1:
        raise SSMCInputError(f"mixed quantities {sorted(qs)} among the value columns", file=src,
                             field=header[value_cols[0][0]])
    q = qs.pop()
    if q_meta is not None:
        qm = normalise_quantity(q_meta, file=src, field="quantity")
        if qm != q:
            raise SSMCInputError(f"value columns say '{q}' but the header/argument says '{qm}'",
                                 file=src, field="quantity")
    bands = tuple(b for _, b, _ in value_cols)
    if len(set(bands)) != len(bands):
        raise SSMCInputError("duplicate band names among value columns", file=src)
    for b in list(sigma_cols) + list(j_cols):
        if b not in bands:
            raise SSMCInputError(f"column for band '{b}' has no matching value column", file=src,
                                 field=header[sigma_cols.get(b, j_cols.get(b))])
    m, nb = len(rows), len(bands)
    vals = np.full((m, nb), np.nan)
    sig = np.full((m, nb), np.nan) if sigma_cols else None
    if sig is not None and len(sigma_cols) != nb:
        raise SSMCInputError(f"sigma columns for some bands only ({sorted(sigma_cols)}); give all or none",
                             file=src, field="sigma")
    jarr = None
    if q == "radiance":
        if j_cols and len(j_cols) == nb:
            jarr = np.full((m, nb), np.nan)
        elif "irradiance_w_m2_um" in meta:
            try:
                jl = [float(x) for x in meta["irradiance_w_m2_um"].replace(";", ",").split(",")]
            except ValueError:
                raise SSMCInputError("header 'irradiance_w_m2_um' must be a comma list of numbers",
                                     file=src, field="irradiance_w_m2_um") from None
            if len(jl) != nb or not all(math.isfinite(x) and x > 0 for x in jl):
                raise SSMCInputError(f"header 'irradiance_w_m2_um' needs {nb} positive values (one "
                                     "per band, W m^-2 um^-1)", file=src, field="irradiance_w_m2_um")
            jarr = np.tile(np.array(jl), (m, 1))
        else:
            raise SSMCInputError("radiance needs the irradiance J: columns J_<band> or a header "
                                 "'# irradiance_w_m2_um: J1, J2, ...' (W m^-2 um^-1)", file=src,
                                 field="irradiance_w_m2_um")
    nan_lines = []
    for k, (lineno, cells) in enumerate(rows):
        for bk, (c, band, _) in enumerate(value_cols):
            v = _num(cells[c], src=src, lineno=lineno, col=header[c], allow_nan=True)
            _check_value(v, src=src, lineno=lineno, col=header[c])
            vals[k, bk] = v
            if math.isnan(v):
                nan_lines.append(lineno)
                continue
            if sig is not None:
                cs = sigma_cols[band]
                s = _num(cells[cs], src=src, lineno=lineno, col=header[cs])
                _check_sigma(s, src=src, lineno=lineno, col=header[cs])
                sig[k, bk] = s
            if jarr is not None and j_cols:
                cj = j_cols[band]
                jv = _num(cells[cj], src=src, lineno=lineno, col=header[cj])
                if not (math.isfinite(jv) and jv > 0):
                    raise SSMCInputError(f"irradiance J must be positive (got {jv:g})", file=src,
                                         entry=f"line {lineno}", field=header[cj])
                jarr[k, bk] = jv
    _too_large(vals, i, jarr, q, src=src, line_of=lambda k, b: rows[int(k)][0],
               col_of=lambda b: header[value_cols[int(b)][0]])
    warn = _negatives(vals, sig, src=src, line_of=lambda k, b: rows[int(k)][0],
                      col_of=lambda b: header[value_cols[int(b)][0]])
    flags = []
    if nan_lines:
        flags.append(f"{len(nan_lines)} value(s) missing/NaN and left out of the fit "
                     f"(lines {_compact(sorted(set(nan_lines)))})")
    if ignored:
        flags.append(f"columns ignored (not geometry, value, sigma or J): {', '.join(ignored)}")
    wl = np.array([wavelength_from_band(b) for b in bands])
    return _finish(src, sha, "wide", i, e, psi, bands, wl, vals, sig, jarr, q,
                   np.array([ln for ln, _ in rows]), meta, flags, warn)


def _finish(src, sha, layout, i, e, psi, bands, wl, vals, sig, jarr, q, lines, meta, flags, warn=()):
    mask = np.isfinite(vals)
    if not mask.any():
        raise SSMCInputError("no usable value in the file (all values missing or NaN)", file=src,
                             field="value")
    # geometries with no value at all are dropped (and said)
    keep = mask.any(axis=1)
    if not keep.all():
        flags.append(f"{int((~keep).sum())} row(s) with no value in any band dropped "
                     f"(lines {_compact(sorted(int(x) for x in lines[~keep]))})")
    if float(np.max(np.concatenate([i, e]))) <= math.pi / 2 + 1e-9 and float(np.max(i)) > 0.0 \
            and float(np.max(psi)) <= 2 * math.pi + 1e-9 and len(i) > 2:
        flags.append("all angles are below 1.58: they look like radians, but angles must be degrees")
    def k_(a):
        return None if a is None else a[keep]
    return Measurements(
        i_deg=i[keep], e_deg=e[keep], psi_deg=psi[keep], bands=tuple(bands),
        wavelength_um=np.asarray(wl, float), values=vals[keep], mask=mask[keep], quantity=q,
        sigma=k_(sig), irradiance=k_(jarr), source=src, sha256=sha, lines=np.asarray(lines)[keep],
        layout=layout, metadata=meta, flags=tuple(flags), warnings=tuple(warn))


def combine(measurements) -> Measurements:
    """One data set from several files (e.g. one per incidence angle) for one joint fit: the
    values of each converted to the reflectance factor REFF (sigma too), geometries stacked, the
    bands required to be the same (names, in the same order). `parts` lists each file (source,
    sha256, quantity) and `part` the file of each geometry; `source` names them all and `sha256`
    is the hash of their hashes. One file comes back as it is."""
    ms = list(measurements)
    if not ms:
        raise SSMCInputError("no measurement file given", field="measurements")
    if len(ms) == 1:
        return ms[0]
    first = ms[0]
    for m in ms[1:]:
        if tuple(m.bands) != tuple(first.bands):
            raise SSMCInputError(f"bands {list(m.bands)} differ from those of {first.source} "
                                 f"({list(first.bands)}): files fitted together need the same bands",
                                 file=m.source, field="bands")
    vals, sigs, flags, warns = [], [], [], []
    any_sigma = any(m.sigma is not None for m in ms)
    if any_sigma and not all(m.sigma is not None for m in ms):
        missing = next(m for m in ms if m.sigma is None)
        raise SSMCInputError("some files give sigma and this one does not: give sigma in all files "
                             "or none (a weighted and an unweighted set cannot share one fit)",
                             file=missing.source, field="sigma")
    for m in ms:
        y, sg = m.reff()
        vals.append(y)
        sigs.append(sg)
        name = Path(m.source).name if m.source else "arrays"
        flags += [f"{name}: {f}" for f in m.flags]
        warns += [f"{name}: {w}" for w in m.warnings]
    cat = np.concatenate
    parts = tuple((m.source, m.sha256, m.quantity) for m in ms)
    sha = hashlib.sha256(";".join(str(m.sha256) for m in ms).encode()).hexdigest()
    return Measurements(
        i_deg=cat([m.i_deg for m in ms]), e_deg=cat([m.e_deg for m in ms]),
        psi_deg=cat([m.psi_deg for m in ms]), bands=first.bands, wavelength_um=first.wavelength_um,
        values=cat(vals), mask=cat([m.mask for m in ms]), quantity="reff",
        sigma=cat(sigs) if any_sigma else None, irradiance=None,
        source=" + ".join(str(m.source) for m in ms), sha256=sha,
        lines=cat([np.asarray(m.lines) for m in ms]), layout="combined",
        metadata={"files": [str(m.source) for m in ms]}, flags=tuple(flags), warnings=tuple(warns),
        parts=parts, part=cat([np.full(m.n_geometries, k) for k, m in enumerate(ms)]))


def _compact(nums: list[int], limit: int = 12) -> str:
    s = ", ".join(str(n) for n in nums[:limit])
    return s + (f", ... ({len(nums)} in all)" if len(nums) > limit else "")


def from_arrays(i_deg, e_deg, psi_deg, values, *, bands=None, wavelength_um=None, sigma=None,
                quantity="reff", irradiance=None, source="<arrays>") -> Measurements:
    """Measurements from arrays (synthetic data, tests, Blender): values (m, nb) in `quantity`.

    Validated like a file: angles in degrees within [0, 90), finite non-negative values (NaN =
    missing), positive sigma.
    """
    i = np.atleast_1d(np.asarray(i_deg, float)); e = np.atleast_1d(np.asarray(e_deg, float))
    psi = np.atleast_1d(np.asarray(psi_deg, float))
    i, e, psi = np.broadcast_arrays(i, e, psi)
    i, e, psi = i.copy(), e.copy(), _wrap360(psi.copy())
    vals = np.asarray(values, float)
    if vals.ndim == 1:
        vals = vals[:, None]
    if vals.shape[0] != i.shape[0]:
        raise SSMCInputError(f"values have {vals.shape[0]} rows for {i.shape[0]} geometries",
                             file=source, field="value")
    nb = vals.shape[1]
    for name, a in (("i_deg", i), ("e_deg", e)):
        bad = np.flatnonzero(~(np.isfinite(a) & (a >= 0) & (a < 90)))
        if bad.size:
            raise SSMCInputError(f"{a[bad[0]]:g} deg is outside [0, 90) degrees", file=source,
                                 entry=f"row {bad[0]}", field=name)
    bad = np.flatnonzero(~np.isfinite(psi))
    if bad.size:
        raise SSMCInputError("azimuth must be finite", file=source, entry=f"row {bad[0]}", field="psi_deg")
    bad = np.argwhere(np.isinf(vals) | (vals < 0))
    if bad.size:
        r, c = bad[0]
        raise SSMCInputError(f"value {vals[r, c]:g} must be finite and non-negative", file=source,
                             entry=f"row {r}", field=f"value[{c}]")
    q = normalise_quantity(quantity, file=source)
    sig = None if sigma is None else np.broadcast_to(np.asarray(sigma, float), vals.shape).copy()
    if sig is not None:
        badm = np.isfinite(vals) & ~(np.isfinite(sig) & (sig > 0))
        if badm.any():
            r, c = np.argwhere(badm)[0]
            raise SSMCInputError("sigma must be positive and finite", file=source,
                                 entry=f"row {r}", field=f"sigma[{c}]")
    jarr = None
    if q == "radiance":
        if irradiance is None:
            raise SSMCInputError("radiance needs the irradiance J (W m^-2 um^-1)", file=source,
                                 field="irradiance")
        jarr = np.broadcast_to(np.asarray(irradiance, float), vals.shape).copy()
        if not (np.isfinite(jarr) & (jarr > 0)).all():
            raise SSMCInputError("irradiance J must be positive", file=source, field="irradiance")
    if bands is None:
        bands = tuple(f"band{k + 1}" for k in range(nb))
    if len(bands) != nb:
        raise SSMCInputError(f"{len(bands)} band names for {nb} value columns", file=source, field="bands")
    wl = (np.array([wavelength_from_band(b) for b in bands]) if wavelength_um is None
          else np.asarray(wavelength_um, float))
    return _finish(source, None, "arrays", i, e, psi, tuple(bands), wl, vals, sig, jarr, q,
                   np.arange(i.shape[0]), {}, [])
