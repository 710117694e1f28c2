"""Spectral bands and resampling of tabulated spectra (w(lambda), reflectance, irradiance) to bands.

Quantities: wavelengths in micrometres (um); the tabulated quantity keeps its own unit (w is
unitless, irradiance W m^-2 um^-1, ...); a band value is the response-weighted mean of it.

- ``Band(name, center_um, fwhm_um, srf=None)``: a band with a Gaussian spectral response of the
  given full width at half maximum, or a tabulated relative spectral response ``srf = (wl_um,
  response)`` (then ``center_um`` / ``fwhm_um`` are descriptive; ``Band.from_srf`` computes them).
- ``BandSet``: an ordered, name-unique sequence of bands (the band axis is the last axis everywhere).
- ``band_average(wl_um, values, band, weight=None)`` and ``resample(wl_um, values, bands, weight=None)
  -> (nb,)`` (values may carry leading axes: ``(..., nwl) -> (..., nb)``).

Definition (docs/library.md, "Spectral resampling"): with R(lambda) the band's relative response and
v(lambda) the tabulated values linearly interpolated between samples,

    v_band = Int v(l) R(l) W(l) dl / Int R(l) W(l) dl

over the part of the response that the table covers, W being an optional weighting spectrum (e.g.
the solar irradiance, so that the band value is irradiance-weighted), both linearly interpolated
too. Integrals use Simpson's rule on each interval of the union of the table's wavelengths, the
response's wavelengths (tabulated) or a fine grid of the Gaussian (FWHM/20 steps over centre +- 3
FWHM, where the Gaussian is below 2e-11 of its peak) and the weight's wavelengths, from the factors
at the interval's ends and midpoint (`_simpson_pieces`): exact for piecewise-linear responses and
weights (the product is a cubic between nodes; the trapezoid was 4.6e-3 relative off in the 1.38 um
water band, hardening round 6).
The table is never extrapolated: if more than ``max_outside`` (default 1%) of the band's response
lies outside the table, ``SSMCInputError`` names the band; below that the average is taken over the
covered part. A one-sample table (a constant) is returned as is for every band.
The integration grid and response of a band on a table's wavelengths are cached (`_band_grid`):
a 224-band render resamples several library spectra and the solar spectrum to the same bands.
"""
from __future__ import annotations

import hashlib
import math
from dataclasses import dataclass, field
from typing import Iterable, Iterator, Sequence

import numpy as np

from ...errors import SSMCInputError

# numpy >= 2 has trapezoid; numpy 1.26 (Blender 4.5 LTS) only trapz
_trapz = getattr(np, "trapezoid", None) or np.trapz

__all__ = ["Band", "BandSet", "band_average", "resample", "gaussian_response", "FWHM_TO_SIGMA"]

FWHM_TO_SIGMA = 1.0 / (2.0 * math.sqrt(2.0 * math.log(2.0)))  # sigma = FWHM / 2.3548
_GAUSS_HALF_SPAN_FWHM = 3.0    # response support: centre +- 3 FWHM (= +- 7.06 sigma)
_GAUSS_STEPS_PER_FWHM = 20


def gaussian_response(wl_um, center_um: float, fwhm_um: float) -> np.ndarray:
    """Relative response (peak 1) of a Gaussian band at ``wl_um``."""
    sigma = fwhm_um * FWHM_TO_SIGMA
    x = (np.asarray(wl_um, dtype=float) - center_um) / sigma
    return np.exp(-0.5 * x * x)


def _as_float(value, what: str, band: str | None) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise SSMCInputError(f"{what} must be a number, got {value!r}", entry=band, field=what) from None
    if not math.isfinite(v):
        raise SSMCInputError(f"{what} must be finite, got {v}", entry=band, field=what)
    return v


@dataclass(frozen=True)
class Band:
    """One spectral band. ``center_um``/``fwhm_um`` in micrometres; ``srf`` optional tabulated
    relative response ``(wl_um, response)`` (response >= 0, any scale)."""

    name: str
    center_um: float
    fwhm_um: float
    srf: tuple | None = field(default=None, compare=False)

    def __post_init__(self):
        if not isinstance(self.name, str) or not self.name.strip():
            raise SSMCInputError(f"band name must be a non-empty string, got {self.name!r}", field="name")
        c = _as_float(self.center_um, "center_um", self.name)
        f = _as_float(self.fwhm_um, "fwhm_um", self.name)
        if c <= 0:
            raise SSMCInputError(f"center_um must be > 0 um, got {c}", entry=self.name, field="center_um")
        if f <= 0:
            raise SSMCInputError(f"fwhm_um must be > 0 um, got {f}", entry=self.name, field="fwhm_um")
        object.__setattr__(self, "center_um", c)
        object.__setattr__(self, "fwhm_um", f)
        if self.srf is not None:
            object.__setattr__(self, "srf", _check_srf(self.srf, self.name))

    @classmethod
    def from_srf(cls, name: str, wl_um, response) -> "Band":
        """A band from a tabulated response; centre = response-weighted mean wavelength, FWHM =
        width of the region where the response is >= half its peak (both descriptive)."""
        wl, r = _check_srf((wl_um, response), name)
        area = _trapz(r, wl)
        center = float(_trapz(r * wl, wl) / area)
        above = wl[r >= 0.5 * r.max()]
        fwhm = float(above[-1] - above[0]) if above.size > 1 else float(np.min(np.diff(wl)))
        return cls(name, center, max(fwhm, 1e-9), srf=(wl, r))

    @property
    def is_tabulated(self) -> bool:
        return self.srf is not None

    def support_um(self) -> tuple[float, float]:
        """Wavelength interval outside which the response is zero (tabulated) or < 2e-11 (Gaussian)."""
        if self.srf is not None:
            return float(self.srf[0][0]), float(self.srf[0][-1])
        half = _GAUSS_HALF_SPAN_FWHM * self.fwhm_um
        return self.center_um - half, self.center_um + half

    def response_grid(self) -> tuple[np.ndarray, np.ndarray]:
        """(wl_um, relative response) sampled finely enough for the trapezoid rule."""
        if self.srf is not None:
            return self.srf
        lo, hi = self.support_um()
        n = int(2 * _GAUSS_HALF_SPAN_FWHM * _GAUSS_STEPS_PER_FWHM) + 1
        wl = np.linspace(lo, hi, n)
        return wl, gaussian_response(wl, self.center_um, self.fwhm_um)

    def response(self, wl_um) -> np.ndarray:
        wl_um = np.asarray(wl_um, dtype=float)
        if self.srf is None:
            out = gaussian_response(wl_um, self.center_um, self.fwhm_um)
            lo, hi = self.support_um()
            return np.where((wl_um >= lo) & (wl_um <= hi), out, 0.0)
        return np.interp(wl_um, self.srf[0], self.srf[1], left=0.0, right=0.0)

    def to_dict(self) -> dict:
        d = {"name": self.name, "center_um": self.center_um, "fwhm_um": self.fwhm_um}
        if self.srf is not None:
            d["srf_wavelength_um"] = [float(x) for x in self.srf[0]]
            d["srf_response"] = [float(x) for x in self.srf[1]]
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "Band":
        if not isinstance(d, dict):
            raise SSMCInputError(f"a band must be a table/dict, got {type(d).__name__}")
        unknown = set(d) - {"name", "center_um", "fwhm_um", "srf_wavelength_um", "srf_response"}
        name = d.get("name")
        if unknown:
            raise SSMCInputError(f"unknown key(s) {sorted(unknown)} in band", entry=name, field=sorted(unknown)[0])
        if ("srf_wavelength_um" in d) != ("srf_response" in d):
            raise SSMCInputError("srf_wavelength_um and srf_response go together", entry=name,
                                 field="srf_response")
        if "srf_wavelength_um" in d:
            if "center_um" not in d:
                return cls.from_srf(name, d["srf_wavelength_um"], d["srf_response"])
            srf = (d["srf_wavelength_um"], d["srf_response"])
        else:
            srf = None
        for k in ("center_um", "fwhm_um"):
            if k not in d:
                raise SSMCInputError(f"missing required key '{k}'", entry=name, field=k)
        return cls(name, d["center_um"], d["fwhm_um"], srf=srf)


def _check_srf(srf, name) -> tuple[np.ndarray, np.ndarray]:
    try:
        wl, r = srf
        wl = np.asarray(wl, dtype=float)
        r = np.asarray(r, dtype=float)
    except (TypeError, ValueError):
        raise SSMCInputError("srf must be a pair (wavelength_um, response) of numeric arrays",
                             entry=name, field="srf") from None
    if wl.ndim != 1 or r.shape != wl.shape or wl.size < 2:
        raise SSMCInputError(f"srf arrays must be 1-D, equal length >= 2 (got {wl.shape} and {r.shape})",
                             entry=name, field="srf")
    if not (np.all(np.isfinite(wl)) and np.all(np.isfinite(r))):
        raise SSMCInputError("srf contains NaN or Inf", entry=name, field="srf")
    if np.any(np.diff(wl) <= 0):
        k = int(np.argmax(np.diff(wl) <= 0))
        raise SSMCInputError(f"srf wavelengths must be strictly increasing (index {k + 1}: "
                             f"{wl[k + 1]} after {wl[k]})", entry=name, field="srf_wavelength_um")
    if wl[0] <= 0:
        raise SSMCInputError("srf wavelengths must be > 0 um", entry=name, field="srf_wavelength_um")
    if np.any(r < 0):
        raise SSMCInputError("srf response must be >= 0", entry=name, field="srf_response")
    if _trapz(r, wl) <= 0:
        raise SSMCInputError("srf response integrates to zero", entry=name, field="srf_response")
    wl.setflags(write=False)
    r.setflags(write=False)
    return wl, r


class BandSet(Sequence):
    """An ordered sequence of uniquely named bands; the band axis is the last axis of results."""

    def __init__(self, bands: Iterable[Band], name: str | None = None):
        bands = tuple(bands)
        if not bands:
            raise SSMCInputError("a band set needs at least one band", entry=name, field="bands")
        seen = set()
        for b in bands:
            if not isinstance(b, Band):
                raise SSMCInputError(f"not a Band: {b!r}", entry=name, field="bands")
            if b.name in seen:
                raise SSMCInputError(f"duplicate band name '{b.name}'", entry=name, field="bands")
            seen.add(b.name)
        self._bands = bands
        self.name = name

    @classmethod
    def gaussian(cls, centers_um, fwhm_um, names=None, name=None) -> "BandSet":
        """Gaussian bands from centres and FWHMs (a scalar FWHM applies to all), um."""
        centers = np.atleast_1d(np.asarray(centers_um, dtype=float))
        fwhm = np.broadcast_to(np.asarray(fwhm_um, dtype=float), centers.shape)
        if names is None:
            names = [f"b{k + 1}" for k in range(centers.size)]
        names = list(names)
        if len(names) != centers.size:
            raise SSMCInputError(f"{len(names)} names for {centers.size} bands", entry=name, field="names")
        return cls((Band(n, float(c), float(f)) for n, c, f in zip(names, centers, fwhm)), name=name)

    @classmethod
    def from_dict(cls, d) -> "BandSet":
        if isinstance(d, dict):
            name = d.get("name")
            bands = d.get("bands")
        else:
            name, bands = None, d
        if not isinstance(bands, (list, tuple)):
            raise SSMCInputError("a band set needs a list 'bands'", entry=name, field="bands")
        return cls((Band.from_dict(b) for b in bands), name=name)

    def to_dict(self) -> dict:
        d = {"bands": [b.to_dict() for b in self._bands]}
        if self.name is not None:
            d["name"] = self.name
        return d

    def __getitem__(self, k):
        if isinstance(k, str):
            for b in self._bands:
                if b.name == k:
                    return b
            raise KeyError(k)
        if isinstance(k, slice):
            return BandSet(self._bands[k], name=self.name)
        return self._bands[k]

    def __len__(self) -> int:
        return len(self._bands)

    def __iter__(self) -> Iterator[Band]:
        return iter(self._bands)

    def __eq__(self, other) -> bool:
        return isinstance(other, BandSet) and self._bands == other._bands

    def __hash__(self):
        return hash(self._bands)

    def __repr__(self) -> str:
        inner = ", ".join(f"{b.name}@{b.center_um:g}um" for b in self._bands)
        return f"BandSet({self.name!r}: {inner})"

    @property
    def names(self) -> list[str]:
        return [b.name for b in self._bands]

    @property
    def centers_um(self) -> np.ndarray:
        return np.array([b.center_um for b in self._bands])

    @property
    def fwhm_um(self) -> np.ndarray:
        return np.array([b.fwhm_um for b in self._bands])


def _check_table(wl_um, values, what="values"):
    wl = np.asarray(wl_um, dtype=float)
    v = np.asarray(values, dtype=float)
    if wl.ndim != 1 or wl.size < 1:
        raise SSMCInputError("wavelength table must be a non-empty 1-D array", field="wavelength_um")
    if v.shape[-1:] != wl.shape:
        raise SSMCInputError(f"{what} last axis ({v.shape}) does not match the {wl.size} wavelengths",
                             field=what)
    if not np.all(np.isfinite(wl)):
        raise SSMCInputError("wavelengths contain NaN or Inf", field="wavelength_um")
    if not np.all(np.isfinite(v)):
        raise SSMCInputError(f"{what} contain NaN or Inf", field=what)
    if wl.size > 1 and np.any(np.diff(wl) <= 0):
        k = int(np.argmax(np.diff(wl) <= 0))
        raise SSMCInputError(f"wavelengths must be strictly increasing (index {k + 1}: {wl[k + 1]} "
                             f"after {wl[k]})", field="wavelength_um")
    return wl, v


def band_average(wl_um, values, band: Band, weight=None, *, max_outside: float = 0.01) -> np.ndarray:
    """Response-weighted mean of a tabulated spectrum over one band (see the module docstring).

    ``values`` has shape ``(..., nwl)``; returns shape ``(...)``. ``weight`` is an optional
    ``(wl_um, W)`` weighting spectrum (e.g. solar irradiance, W m^-2 um^-1), linearly interpolated.
    """
    wl, v = _check_table(wl_um, values)
    return _band_average(wl, v, band, weight, max_outside)


def _band_average(wl, v, band: Band, weight, max_outside):
    """band_average of a checked table (wl, v)."""
    if wl.size == 1:
        return v[..., 0].copy()
    lo, hi = band.support_um()
    total, g_in, r_in, covered, r_mid = _band_grid(band, wl)
    if total <= 0:
        raise SSMCInputError("band response integrates to zero", entry=band.name, field="response")
    outside = 1.0 - covered / total
    if outside > max_outside:
        raise SSMCInputError(
            f"band '{band.name}' ({lo:g}-{hi:g} um) has {100 * outside:.1f}% of its response outside the "
            f"tabulated range {wl[0]:g}-{wl[-1]:g} um (limit {100 * max_outside:g}%); the table is never "
            f"extrapolated", entry=band.name, field="wavelength_um")
    if weight is not None:
        wwl, wv = _check_table(weight[0], weight[1], "weight")
        if np.any(wv < 0):
            raise SSMCInputError("weighting spectrum must be >= 0", entry=band.name, field="weight")
        if g_in[0] < wwl[0] - 1e-12 or g_in[-1] > wwl[-1] + 1e-12:
            raise SSMCInputError(f"weighting spectrum ({wwl[0]:g}-{wwl[-1]:g} um) does not cover band "
                                 f"'{band.name}' ({g_in[0]:g}-{g_in[-1]:g} um)", entry=band.name,
                                 field="weight")
        # the weight's own knots join the grid, so that R W is exact between nodes too
        knots = wwl[(wwl > g_in[0]) & (wwl < g_in[-1])]
        if knots.size and not np.all(np.isin(knots, g_in)):
            g_in = np.union1d(g_in, knots)
            r_in, r_mid = band.response(g_in), band.response(_midpoints(g_in))
        r_in = r_in * np.interp(g_in, wwl, wv)
        r_mid = r_mid * np.interp(_midpoints(g_in), wwl, wv)
        covered = _simpson_pieces(g_in, r_in, r_mid)
        if covered <= 0:
            raise SSMCInputError("band response times weight integrates to zero", entry=band.name,
                                 field="weight")
    # the table linearly interpolated (every leading row) at the nodes and the midpoints: the
    # product v R (W) is then integrated exactly between nodes for piecewise-linear R and W
    flat = v.reshape(-1, wl.size)
    mids = _midpoints(g_in)
    vi = np.stack([np.interp(g_in, wl, row) for row in flat])
    vm = np.stack([np.interp(mids, wl, row) for row in flat])
    out = _simpson_pieces(g_in, vi * r_in, vm * r_mid) / covered
    return out.reshape(v.shape[:-1])


def resample(wl_um, values, bands: BandSet | Sequence[Band], weight=None, *,
             max_outside: float = 0.01) -> np.ndarray:
    """Resample a tabulated spectrum ``values`` (..., nwl) at ``wl_um`` (um) to ``bands`` -> (..., nb)."""
    if isinstance(bands, Band):
        bands = [bands]
    wl, v = _check_table(wl_um, values)          # once for every band
    out = [_band_average(wl, v, b, weight, max_outside) for b in bands]
    return np.stack(out, axis=-1)


_GRID_CACHE: dict = {}
_GRID_CACHE_SIZE = 4096


def _simpson_pieces(x, y, y_mid):
    """Int y dx over the grid x (n,) from y at the nodes (..., n) and at the interval midpoints
    (..., n-1): Simpson's rule on each interval, exact where y is a polynomial of degree <= 3 between
    nodes (a product of up to three piecewise-linear functions whose knots are all nodes)."""
    h = np.diff(x)
    return np.sum(h * (y[..., :-1] + 4.0 * y_mid + y[..., 1:]), axis=-1) / 6.0


def _midpoints(x):
    return 0.5 * (x[:-1] + x[1:])


def _band_grid(band: Band, wl: np.ndarray):
    """(total, g_in, r_in, covered, r_mid) of a band on a table's wavelengths wl (band_average:
    the integration grid, the response on it and at its interval midpoints, Int R over the whole
    response and over the part the table covers). Cached per (response, wavelengths) -- keyed by the band's centre and FWHM
    (Gaussian) or its tabulated response, and a 128-bit digest of wl: a 224-band sensor resamples
    every library entry and the solar spectrum to the same bands, and none of this depends on the
    values or the weight. The arrays are read-only; the results are those computed afresh, bit
    for bit."""
    h = hashlib.blake2b(np.ascontiguousarray(wl).tobytes(), digest_size=16)
    if band.srf is not None:
        h.update(b"srf")
        h.update(np.ascontiguousarray(band.srf[0]).tobytes())
        h.update(b"response")
        h.update(np.ascontiguousarray(band.srf[1]).tobytes())
    key = (band.center_um, band.fwhm_um, band.srf is not None, wl.size, h.digest())
    hit = _GRID_CACHE.get(key)
    if hit is None:
        rwl, _ = band.response_grid()
        lo, hi = band.support_um()
        grid = np.union1d(rwl, wl[(wl > lo) & (wl < hi)])
        r = band.response(grid)
        total = _simpson_pieces(grid, r, band.response(_midpoints(grid)))
        inside = (grid >= wl[0]) & (grid <= wl[-1])
        g_in, r_in = grid[inside], r[inside]
        r_mid = band.response(_midpoints(g_in))
        covered = _simpson_pieces(g_in, r_in, r_mid) if g_in.size > 1 else 0.0
        for a in (g_in, r_in, r_mid):
            a.setflags(write=False)
        hit = (total, g_in, r_in, covered, r_mid)
        if len(_GRID_CACHE) >= _GRID_CACHE_SIZE:
            _GRID_CACHE.pop(next(iter(_GRID_CACHE)))
        _GRID_CACHE[key] = hit
    return hit
