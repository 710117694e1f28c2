"""Inverse Hapke-Shepard model: fit intrinsic parameters to measured reflectance (bpy-free).

The paper's inverse model (Baer et al. 2000, Section 2): from measured radiance and known input
energy compute the intrinsic parameters of an SSMC entry. The forward model is the physics core
(`core.hapke.evaluate`, paper Eq. 2 with the notes' conventions), evaluated as reflectance factor
REFF = pi r / mu0 (unitless); measurements in any quantity are converted to REFF first
(`core.measurements`).

Parameters: w per band; the shape parameters shared by all bands: b0 (per band, shared, or the
paper's exp(-w/2)), h, the phase function (xi of the paper's single-lobe p(g), or the double
Henyey-Greenstein (b, c)), optionally theta-bar (Hapke 1984 roughness), n and s (Shepard specular)
and a nuisance azimuth offset of the instrument. Solved with `scipy.optimize.least_squares`
(trust-region reflective, bounds) from several Latin-hypercube starts, best kept; optional robust
loss; 1-sigma uncertainties and correlations from the Jacobian at the optimum; plain-words
diagnostics following notes section 6. See docs/fitting.md.
"""
from __future__ import annotations

import copy
import dataclasses
import functools
import math
import time
import types
from dataclasses import asdict, dataclass, field

import numpy as np

from ..errors import SSMCInputError
from . import bandkernel, hapke, hfunc, paramspec
from .hfunc import H_METHODS
from .measurements import Measurements

H_FUNCTIONS = H_METHODS                 # core.hfunc declares the names
LOSSES = ("linear", "soft_l1", "huber", "cauchy", "arctan")
PHASES = paramspec.choices("phase")
B0_MODES = ("paper", "shared", "per_band")

# the instrument's azimuth offset: a nuisance parameter of the fit, not a material parameter
PSI_OFFSET = paramspec.FitSpec((-60.0, 60.0), (-20.0, 20.0))
# Allowed range of each parameter in a fit (core.paramspec FitSpec.bounds): physical bounds of the
# core (notes section 5: w <= 1 - eps since d gamma/dw is infinite at 1; |xi| < 1; h > 0) narrowed
# to what published fits use.
DEFAULT_BOUNDS = {**{s.name: s.fit.bounds for s in paramspec.PARAMS.values() if s.fit is not None},
                  "psi_offset_deg": PSI_OFFSET.bounds}
# where the multistart draws its starts (inside the bounds; typical of natural surfaces)
START_RANGES = {**{s.name: s.fit.start for s in paramspec.PARAMS.values()
                   if s.fit is not None and s.fit.start is not None},
                "psi_offset_deg": PSI_OFFSET.start}
# unit of each fitted parameter (the report's "unit"; was UNITS, renamed: hapke.QUANTITY_UNITS is
# the unit of an output quantity)
PARAM_UNITS = {**{k: paramspec.spec(k).unit for k in DEFAULT_BOUNDS if k in paramspec.PARAMS},
               "psi_offset_deg": "deg"}
CORRELATION_WARN = 0.95
#: The most bands one fit takes. The fit is joint (w per band and the shared shape parameters), with
#: a dense Jacobian (values x parameters) and a covariance from its SVD; the report and the entry
#: carry the parameters' correlation matrix, (bands + shape)^2 numbers, which must fit the library's
#: entry size limit (library.MAX_FILE_BYTES, 4 MiB: about 400 parameters). Checked before fitting.
MAX_FIT_BANDS = 256
#: The most memory the dense Jacobian of the fit (values x parameters x 8 bytes) may take.
MAX_JACOBIAN_BYTES = 1 << 30
POORLY_CONSTRAINED_FRACTION = 0.25   # 1-sigma larger than this fraction of the allowed range
#: A parameter this close to a bound (fraction of its allowed range) is at the bound: a two-sided
#: 1-sigma would cross it (b0 = 2.998 of [0, 3] is a limit, not a measurement).
AT_BOUND_FRACTION = 1e-3
#: Starts whose misfit is within this factor of the best are "as good" for the stability checks of
#: the azimuth offset and the second-optimum report.
NEAR_BEST_COST = 1.05


@dataclass(frozen=True)
class FitSettings:
    """How to fit. Defaults: exact H, the paper's single-lobe phase function, one b0 for all bands."""
    h_function: str = "exact"
    phase: str = paramspec.spec("phase").default
    b0: str = "shared"                   # "paper" = exp(-w/2) per band (not fitted)
    fit_theta_bar: bool = False
    specular: bool = False               # fit n and s of the Shepard term
    azimuth_offset: bool = False         # fit a shared offset (deg) added to every azimuth
    loss: str = "linear"                 # scipy least_squares loss
    f_scale: float | None = None         # robust-loss scale (weighted-residual units); None = MAD
    n_starts: int = 8
    seed: int = 0
    use_sigma: bool = True               # weight by 1/sigma where the file gives sigma
    outliers: str = "flag"               # "flag" | "drop" (refit without rows flagged as outliers)
    outlier_threshold: float = 5.0       # robust z-score (MAD-based) beyond which a value is an outlier
    fixed: tuple = ()                    # ((name, value), ...): parameters held at a value
    bounds: tuple = ()                   # ((name, lo, hi), ...): overrides of DEFAULT_BOUNDS
    max_nfev: int = 400
    uncertainty: str = "linear"          # "linear" (Jacobian) or "bootstrap" (also resampled geometries)
    n_bootstrap: int = 100               # bootstrap refits (uncertainty="bootstrap")
    compare_models: bool = False         # also fit hg1/dhg x roughness on/off x specular on/off (AIC, BIC)
    jacobian: str = "grouped"            # "grouped": b0, h, xi in closed form, the rest by grouped
                                         # finite differences; "grouped_fd": all by grouped finite
                                         # differences; or scipy's dense "2-point"
    tr_solver: str = "auto"              # least_squares trust-region solver: "exact" (SVD of J),
                                         # "lsmr" (iterative), "auto" = lsmr above 2000 residuals

    def validate(self) -> "FitSettings":
        def bad(field_, msg):
            raise SSMCInputError(msg, entry="fit settings", field=field_)
        if self.h_function not in H_FUNCTIONS:
            bad("h_function", f"'{self.h_function}' is not one of {', '.join(H_FUNCTIONS)}")
        if self.phase not in PHASES:
            bad("phase", f"'{self.phase}' is not one of {', '.join(PHASES)}")
        if self.b0 not in B0_MODES:
            bad("b0", f"'{self.b0}' is not one of {', '.join(B0_MODES)}")
        if self.loss not in LOSSES:
            bad("loss", f"'{self.loss}' is not one of {', '.join(LOSSES)}")
        if self.outliers not in ("flag", "drop"):
            bad("outliers", f"'{self.outliers}' is not 'flag' or 'drop'")
        if not (isinstance(self.n_starts, int) and 1 <= self.n_starts <= 256):
            bad("n_starts", f"{self.n_starts!r} must be an integer in [1, 256]")
        if self.f_scale is not None and not (self.f_scale > 0 and math.isfinite(self.f_scale)):
            bad("f_scale", f"{self.f_scale!r} must be positive")
        if not (self.outlier_threshold > 0):
            bad("outlier_threshold", "must be positive")
        if self.tr_solver not in ("auto", "exact", "lsmr"):
            bad("tr_solver", f"'{self.tr_solver}' is not auto, exact or lsmr")
        if self.jacobian not in ("grouped", "grouped_fd", "2-point"):
            bad("jacobian", f"'{self.jacobian}' is not 'grouped', 'grouped_fd' or '2-point'")
        if not (isinstance(self.max_nfev, int) and self.max_nfev >= 10):
            bad("max_nfev", "must be an integer >= 10")
        if self.uncertainty not in ("linear", "bootstrap"):
            bad("uncertainty", f"'{self.uncertainty}' is not 'linear' or 'bootstrap'")
        if not (isinstance(self.n_bootstrap, int) and 10 <= self.n_bootstrap <= 10000):
            bad("n_bootstrap", f"{self.n_bootstrap!r} must be an integer in [10, 10000]")
        names = set(DEFAULT_BOUNDS)
        for name, value in self.fixed:
            if name not in names or name == "w":
                bad("fixed", f"cannot fix '{name}' (one of {', '.join(sorted(names - {'w'}))})")
            lo, hi = DEFAULT_BOUNDS[name]
            if not (lo <= value <= hi):
                bad("fixed", f"{name} = {value} is outside [{lo}, {hi}]")
        held = dict(self.fixed)
        for name, lo, hi in self.bounds:
            if name in held:
                bad("fixed, bounds", f"'{name}' is both held fixed ({name} = {held[name]:g}) and bounded "
                                     f"([{lo:g}, {hi:g}]): a fixed parameter is not fitted, so its bound would "
                                     "be ignored; give one or the other")
            if name not in names:
                bad("bounds", f"unknown parameter '{name}'")
            plo, phi = DEFAULT_BOUNDS[name]
            if not (plo <= lo < hi <= phi):
                bad("bounds", f"{name}: [{lo}, {hi}] must be an interval inside [{plo}, {phi}]")
        return self

    def to_dict(self) -> dict:
        d = asdict(self)
        d["fixed"] = {k: v for k, v in self.fixed}
        d["bounds"] = {k: [lo, hi] for k, lo, hi in self.bounds}
        return d


@dataclass
class Diagnostic:
    code: str               # machine-readable kind (see docs/fitting.md)
    severity: str           # "info" | "warning" | "error"
    message: str            # plain words
    parameters: tuple = ()

    def to_dict(self):
        return {"code": self.code, "severity": self.severity, "message": self.message,
                "parameters": list(self.parameters)}


@dataclass
class FitResult:
    """A fit: parameters (value, 1-sigma), correlation, residuals, RMSE, diagnostics."""
    ok: bool
    names: list                      # free-parameter names, e.g. "w[450nm]", "h"
    values: np.ndarray               # (p,)
    sigma: np.ndarray                # (p,) 1-sigma; inf = not constrained, nan = at a bound
    correlation: np.ndarray          # (p, p)
    bounds: list                     # [(lo, hi)] per free parameter
    fixed: dict                      # name -> value of parameters not fitted
    bands: tuple
    wavelength_um: np.ndarray
    measured: np.ndarray             # (m, nb) REFF, NaN where missing
    modelled: np.ndarray             # (m, nb) REFF at the optimum
    sigma_data: np.ndarray           # (m, nb) weights' sigma used (REFF), 1 where unweighted
    used: np.ndarray                 # (m, nb) bool: values in the fit (not missing, not dropped)
    i_deg: np.ndarray
    e_deg: np.ndarray
    psi_deg: np.ndarray
    lines: np.ndarray
    rmse: float                      # REFF units, over used values
    rmse_per_band: np.ndarray
    chi2_reduced: float
    lambertian: dict                 # albedo per band, rmse, bic of the Lambertian fit
    bic: float
    starts: list                     # per start: cost, values, status
    diagnostics: list
    outlier_lines: list
    settings: FitSettings
    source: str | None
    sha256: str | None
    quantity_in_file: str
    elapsed_s: float
    geometry: dict
    n_values: int
    flags: tuple = ()
    extra: dict = field(default_factory=dict)

    # ---- convenience
    def param(self, name: str) -> float:
        if name in self.names:
            return float(self.values[self.names.index(name)])
        if name in self.fixed:
            return float(self.fixed[name])
        raise KeyError(name)

    def uncertainty(self, name: str) -> float:
        """1-sigma of a fitted parameter; NaN for a parameter held fixed (not fitted)."""
        return float(self.sigma[self.names.index(name)]) if name in self.names else float("nan")

    def flagged(self, code: str | None = None, parameter: str | None = None) -> list:
        return [d for d in self.diagnostics
                if (code is None or d.code == code)
                and (parameter is None or parameter in d.parameters)]

    def identifiable(self, name: str) -> bool:
        """True unless a diagnostic says the data or geometry cannot constrain `name`."""
        kinds = ("unconstrained", "poorly_constrained", "at_bound", "geometry")
        return not any(d.code.split(":")[0] in kinds for d in self.flagged(parameter=name))

    def w(self) -> np.ndarray:
        return np.array([self.param(f"w[{b}]") for b in self.bands])

    def hapke_dict(self) -> dict:
        """Parameters as a plain dict (w, b0 per band or scalar or None, h, phase...)."""
        return _params_dict(self.names, self.values, self.fixed, self.bands, self.settings)


# --------------------------------------------------------------------------------------------
# parameter layout

def _layout(bands, settings: FitSettings):
    """Free parameters (name, kind, band index or None) and fixed values."""
    fixed = dict(settings.fixed)
    if not settings.fit_theta_bar:
        fixed.setdefault("theta_bar_deg", 0.0)
    if not settings.azimuth_offset:
        fixed.setdefault("psi_offset_deg", 0.0)
    free = [(f"w[{b}]", "w", k) for k, b in enumerate(bands)]
    if settings.b0 == "per_band" and "b0" not in fixed:
        free += [(f"b0[{b}]", "b0", k) for k, b in enumerate(bands)]
    shared = []   # in the order of core.paramspec: b0, h, xi | b, c, theta_bar_deg, n, s
    for s in paramspec.PARAMS.values():
        if s.fit is None or s.name == "w" or (s.phase is not None and s.phase != settings.phase):
            continue
        if (s.fit.when == "b0" and settings.b0 != "shared") or (s.fit.when == "specular" and not settings.specular):
            continue
        shared.append(s.name)
    shared.append("psi_offset_deg")
    free += [(n, n, None) for n in shared if n not in fixed]
    return free, fixed


def _bounds_for(kind, settings):
    over = {n: (lo, hi) for n, lo, hi in settings.bounds}
    return over.get(kind, DEFAULT_BOUNDS[kind])


def _params_dict(names, values, fixed, bands, settings) -> dict:
    nb = len(bands)
    v = dict(zip(names, (float(x) for x in values)))
    get = lambda n: v[n] if n in v else fixed.get(n)
    d = {"w": [v[f"w[{b}]"] for b in bands]}
    if settings.b0 == "paper" and "b0" not in fixed:
        d["b0"] = None
    elif settings.b0 == "per_band" and "b0" not in fixed:
        d["b0"] = [v[f"b0[{b}]"] for b in bands]
    else:
        d["b0"] = get("b0")
    d["h"] = get("h")
    d["phase"] = settings.phase
    for n in paramspec.phase_params(settings.phase):
        d[n] = get(n)
    d["theta_bar_deg"] = get("theta_bar_deg") or 0.0
    if settings.specular or "n" in fixed or "s" in fixed:
        d["n"], d["s"] = get("n"), get("s")
    else:
        d["n"], d["s"] = None, None
    d["psi_offset_deg"] = get("psi_offset_deg") or 0.0
    assert len(d["w"]) == nb
    return d


# --------------------------------------------------------------------------------------------
# forward model on the physics core

class _Model:
    """REFF(i, e, psi; params) for all geometries x bands: `core.bandkernel`'s evaluation of paper
    Eq. 2 (equal to `core.hapke.evaluate` to rounding, tests/core/test_bandkernel.py) with two
    things a fit can exploit:

    - the band-independent per-geometry factors (`bandkernel._factors`: cosines, roughness
      shadowing, phase function, opposition shape, specular lobe) depend only on the shared shape
      parameters and the azimuth offset, so they are cached by those: a Jacobian column of w (or
      b0) and every w-only step reuses them;
    - the exact H (`_SparseExactMaterial`) is evaluated at the fine-table nodes the geometries use
      only, bit for bit the values of `hfunc.H_bands` (whose per-w column of 16385 nodes costs
      ~6 ms and every fit iteration changes every w: that was 3/4 of a fit's time).
    """

    def __init__(self, i_deg, e_deg, psi_deg, settings: FitSettings):
        from . import geometry as _geometry, params as _params
        self._geometry, self._params = _geometry, _params
        self.i, self.e, self.psi = (np.asarray(x, float) for x in (i_deg, e_deg, psi_deg))
        self.settings = settings
        self._geom_cache = {}
        self._fac_cache = {}
        self._h_cache = {}
        self._mat_cache = {}
        self.n_calls = 0

    def geom(self, psi_offset_deg=0.0):
        key = round(float(psi_offset_deg), 12)
        g = self._geom_cache.get(key)
        if g is None:
            if len(self._geom_cache) > 8:
                self._geom_cache.clear()
            g = self._geometry.geometry_from_angles(self.i, self.e, (self.psi + key) % 360.0)
            self._geom_cache[key] = g
        return g

    def hapke_params(self, d: dict):
        kw = dict(w=np.asarray(d["w"], float), h=float(d["h"]), phase=d["phase"],
                  theta_bar_deg=float(d["theta_bar_deg"]))
        b0 = d["b0"]
        kw["b0"] = None if b0 is None else np.broadcast_to(np.asarray(b0, float), kw["w"].shape).copy()
        for n in paramspec.phase_params(d["phase"]):
            kw[n] = float(d[n])
        if d.get("n") is not None:
            kw["n"], kw["s"] = float(d["n"]), float(d["s"])
        return self._params.HapkeParams(**kw)

    def reff(self, d: dict) -> np.ndarray:
        """(m, nb) reflectance factor (unitless)."""
        self.n_calls += 1
        mat0, fac, geom = self._shape(d)
        mat = mat0.with_albedo(d["w"], d["b0"])
        m, nb = self.i.shape[0], mat.nb
        fd = np.empty((m, nb))
        bandkernel._diffuse_into(mat, fac, geom, fd)
        # REFF = pi x BRDF (hapke.brdf_scale), each term scaled as bandkernel.evaluate does
        scale = hapke.brdf_scale("reff", np.asarray(geom.mu0, float)[:, None], None, nb)
        fd *= scale
        if not mat.has_spec:
            return fd
        fs = (fac.spec[:, None] * np.ones((1, nb)) if fac.spec is not None else
              np.where(fac.lit[:, None], hapke.specular_brdf(self.hapke_params(d), geom), 0.0))
        return fd + fs * scale

    def analytic_kinds(self, d: dict) -> frozenset:
        """The parameters whose d REFF / d parameter `derivatives` gives in closed form at `d`: b0
        (given, shared or per band), h and (hg1) xi, where the phase function is one for all bands
        (the fit's case); the others (w through H, theta-bar, the azimuth offset, dhg's b, c, n, s)
        are differenced."""
        if d["b0"] is None:
            return frozenset()
        kinds = {"b0", "h"}
        if d["phase"] == "hg1":
            kinds.add("xi")
        return frozenset(kinds)

    def derivatives(self, d: dict, kinds, steps=None) -> dict:
        """{kind: (m, nb) d REFF / d kind} at `d` in closed form from the cached factors (no model
        call: the factors of `d` are those of the residuals just evaluated). Paper Eq. 2 with
        bandkernel's factors: REFF = pi K w [H(mu0e) H(mue) - 1 + p(g) (1 + b0 hb)] (+ specular,
        which none of b0, h, xi touches), hb = h / (h + tan(g/2)); REFF is linear in b0, in hb and
        in p, so
          d/d b0 = pi K w p hb,
          d/d h  = pi K w p b0 dhb/dh,
          d/d xi = pi K w (1 + b0 hb) dp/dxi, p = (1 - xi^2) / (1 + 2 xi cos g + xi^2)^1.5 (hg1).
        With `steps` ({kind: signed step}) dhb/dh and dp/dxi are the forward-difference quotients
        (hb(h + step) - hb(h)) / step, (p(xi + step) - p(xi)) / step: then each column is the one
        the model's forward difference gives (to rounding), so the optimiser takes the same path
        as with differenced columns; without, the derivatives. For b0 per band the caller reads
        band k of the b0 column."""
        mat0, fac, geom = self._shape(d)
        if fac.p is None:
            raise ValueError("per-band phase function: no closed-form column")
        steps = steps or {}
        w = np.asarray(d["w"], float)
        nb = w.shape[0]
        b0 = np.broadcast_to(np.asarray(d["b0"], float), w.shape)
        scale = hapke.brdf_scale("reff", np.asarray(geom.mu0, float)[:, None], None, nb)
        common = (scale * fac.K)[:, None] * w[None, :]                   # pi K w, (m, nb)
        p, hb = fac.p, fac.hb
        out = {}
        if "b0" in kinds:
            out["b0"] = common * (p * hb)[:, None]
        if "h" in kinds:
            h = float(d["h"])
            t = np.tan(0.5 * np.clip(np.asarray(geom.g, float), 0.0, np.pi))
            if "h" in steps:
                st = float(steps["h"])
                h1 = h + st
                hb1 = h1 / (h1 + t) if h1 > 0.0 else np.zeros_like(t)   # paper Eq. 2, as _factors
                dhb = (hb1 - hb) / st
            else:
                dhb = t / (h + t) ** 2
            out["h"] = common * (p * dhb)[:, None] * b0[None, :]
        if "xi" in kinds:
            xi = float(d["xi"])
            c = np.asarray(geom.cos_g, float)
            if "xi" in steps:
                st = float(steps["xi"])
                x1 = xi + st
                # hapke.phase_function's hg1, the same order of operations
                p1 = (1.0 - x1 * x1) / ((c * (2.0 * x1) + 1.0) + x1 * x1) ** 1.5
                dp = (p1 - p) / st
            else:
                D = 1.0 + 2.0 * xi * c + xi * xi
                dp = -2.0 * xi * D ** -1.5 - 3.0 * (1.0 - xi * xi) * (c + xi) * D ** -2.5
            out["xi"] = common * dp[:, None] * (1.0 + hb[:, None] * b0[None, :])
        return out

    def _shape(self, d: dict):
        """(material with the shape part of `d`, bandkernel factors, geometry), cached by the
        shared parameters."""
        # everything the per-geometry factors and the material's shape part read: the shared
        # (band-independent) parameters and the azimuth offset
        psi_off = round(float(d.get("psi_offset_deg", 0.0)), 12)
        geom = self.geom(psi_off)
        phase_vals = tuple(float(d[n]) for n in paramspec.phase_params(d["phase"]))
        # level 1: what bandkernel._factors computes from the geometry (cosines, roughness
        # shadowing, specular lobe): azimuth offset, theta-bar, n, s
        key1 = (psi_off, float(d["theta_bar_deg"]), d.get("n"), d.get("s"), d["b0"] is None, d["phase"])
        # level 2: the phase function and the opposition shape on top (xi or b, c; h)
        key = key1 + (float(d["h"]), phase_vals)
        hit = self._fac_cache.get(key)
        if hit is None:
            if len(self._fac_cache) > 32:
                self._fac_cache.clear()
            base = self._fac_cache.get(key1)
            if base is None:
                mat = self._material(d, key[1:])
                base = self._fac_cache[key1] = (mat, bandkernel._factors(mat, geom, False))
            # The two factors of bandkernel._factors that h and the phase parameters change, by
            # the same core functions, on top of level 1's (whose material may carry another h and
            # phase: see _material): p(g) (paper Eq. 2, Hapke 2012 Eq. 6.18; the phase parameters
            # are shared by all bands: one band, hapke.phase_function on the fields it reads, as a
            # one-band HapkeParams holds them, without revalidating one) and h / (h + tan(g/2)) =
            # B / b0 (paper Eq. 2)
            mat1, fac1 = base
            p = None
            if fac1.p is not None:
                one = types.SimpleNamespace(phase=d["phase"], **{
                    n: np.array([float(d[n])]) for n in paramspec.phase_params(d["phase"])})
                p = hapke.phase_function(geom.cos_g, one)[..., 0]
            h = float(d["h"])
            hb = np.zeros_like(fac1.hb) if h <= 0.0 else hapke.opposition(geom.g, 1.0, h)[..., 0]
            hit = (mat1, dataclasses.replace(fac1, p=p, hb=hb))
            self._fac_cache[key] = hit
        mat0, fac = hit
        return mat0, fac, geom


    def _material(self, d: dict, mkey):
        """The material of `d`'s shape for bandkernel._factors. Validated (core.params) once per
        (n, s, b0 given, phase model): bandkernel._factors reads of the material only theta-bar,
        the phase function and h (whose factors p, hb _shape replaces) and the specular lobe, so
        without a specular lobe another theta-bar is a copy with `theta_bar` set (radians, as
        HapkeParams.theta_bar) instead of a new, revalidated material. With a specular lobe (it
        reads the parameters' theta-bar) one material per shape `mkey`."""
        skey = ("template", d.get("n"), d.get("s"), d["b0"] is None, d["phase"])
        tmpl = self._mat_cache.get(skey)
        if tmpl is None or tmpl.has_spec:
            key = skey if tmpl is None else mkey
            mat = self._mat_cache.get(key)
            if mat is None:
                if len(self._mat_cache) > 16:
                    self._mat_cache.clear()
                mat = self._mat_cache[key] = _SparseExactMaterial(self.hapke_params(d), self.settings.h_function,
                                                                  self._h_cache)
            return mat
        tb = math.radians(float(d["theta_bar_deg"]))
        if tb == tmpl.theta_bar:
            return tmpl
        mat = copy.copy(tmpl)
        mat.theta_bar = tb
        return mat


class _SparseExactMaterial(bandkernel._Material):
    """`bandkernel._Material` whose exact H reads only the fine-table nodes it is asked for, and
    whose albedo part can be replaced without rebuilding (or revalidating) the shape part.

    `hfunc.H_bands` interpolates linearly between nodes k and k + 1 of a 16385-node column per w
    (`hfunc._exact_column`: the bicubic table interpolated onto the column). Here the same column
    values are computed at the requested nodes only, with the same operations in the same order
    (so the same bits), for all bands at once; the other H methods are bandkernel's own.
    `with_albedo(w, b0)` is a copy with the band constants of other w / b0 (the shape constants:
    phase, specular, h, theta-bar, stay those of the parameters it was built from; `params` keeps
    the original w and is read for shape parameters only)."""

    def __init__(self, params, h_function, cache=None):
        # the base constructor builds a full column per band for "exact": skip it (1981 builds
        # nothing band-wise beyond gamma), then answer H from the nodes
        super().__init__(params, "hapke1981" if h_function == "exact" else h_function)
        self.h_function = h_function
        self.htab = None
        # shared by the copies: (gamma bytes, table-index bytes) -> H (m, nb); a Jacobian column
        # of a shape parameter keeps w and the H arguments, so its H is the one already computed
        self._cache = {} if cache is None else cache

    def with_albedo(self, w, b0):
        new = copy.copy(self)
        w = np.asarray(w, dtype=np.float64)
        new.w = w
        new.nb = w.shape[0]
        new.wq = w / bandkernel._FOUR_PI
        # paper Eq. 2 text: b0 = exp(-w/2) where none is given (params.HapkeParams.b0_effective)
        new.b0 = np.exp(-w / 2.0) if b0 is None else np.broadcast_to(np.asarray(b0, np.float64), w.shape)
        gam = hfunc.gamma_of_w(w)
        new.gamma = gam
        if self.h_function == "hapke2002":
            r0 = (1.0 - gam) / (1.0 + gam)
            wc = np.clip(w, 0.0, 1.0)
            new.wr0 = wc * r0
            new.w_half = 0.5 * wc
        return new

    def h_index(self, x):
        return hfunc._linear_index(x) if self.h_function == "exact" else super().h_index(x)

    def H(self, idx, out, tmp):
        if self.h_function != "exact":
            return super().H(idx, out, tmp)
        # c0 + t (c1 - c0), as hfunc.H_bands
        k, t = idx
        key = (self.gamma.tobytes(), k.tobytes(), t.tobytes())
        hit = self._cache.get(key)
        if hit is not None:
            np.copyto(out, hit)
            return out
        pkey = ("nodes", key[1])                   # the table nodes of these H arguments
        plan = self._cache.get(pkey)
        if plan is None:
            nodes, inv = np.unique(np.concatenate([k, k + 1]), return_inverse=True)
            plan = self._cache[pkey] = (_fine_stencil(nodes), inv)
        stencil, inv = plan
        ckey = ("coarse", key[0])                  # the same w for H(mu0e) and H(mue)
        coarse = self._cache.get(ckey)
        if coarse is None:
            coarse = self._cache[ckey] = _coarse_columns(self.gamma)
        vals = _fine_at(coarse, stencil)
        m = k.shape[0]
        c0 = vals[inv[:m]]
        np.subtract(vals[inv[m:]], c0, out=tmp)
        tmp *= t[:, None]
        np.add(c0, tmp, out=out)
        if len(self._cache) > 256:
            self._cache.clear()
        self._cache[key] = out.copy()
        return out


@functools.lru_cache(maxsize=1)
def _fine_weights():
    """hfunc's Lagrange stencil of the fine column nodes on the coarse v grid (as _exact_column)."""
    from . import hfunc
    return hfunc._lagrange4(np.linspace(0.0, 1.0, hfunc._NFINE), hfunc._NV)


def _coarse_columns(gammas) -> np.ndarray:
    """(nb, NV): hfunc's table interpolated in sqrt(gamma) for every band (as hfunc._exact_column)."""
    tab = hfunc._exact_table()
    i0, ws = hfunc._lagrange4(np.sqrt(np.asarray(gammas, float)), hfunc._NG)
    coarse = 0
    for k, wk in enumerate(ws):                       # the same sum, in the same order
        coarse = coarse + wk[:, None] * tab[i0 + k]
    return coarse


def _fine_stencil(nodes):
    """The Lagrange stencil of the fine-column `nodes` on the coarse v grid (start indices, the
    four weights, node 0), read once per set of H arguments (`_SparseExactMaterial.H` keeps it)."""
    iv, wv = _fine_weights()
    ivn = iv[nodes]
    return ivn, tuple(w[nodes] for w in wv), np.asarray(nodes) == 0


def _fine_at(coarse, stencil) -> np.ndarray:
    """(len(nodes), nb): the fine column (hfunc._exact_column) of every band at the stencil's nodes,
    the same sum in the same order as hfunc._exact_column."""
    ivn, (w0, w1, w2, w3), zero = stencil
    col = (w0 * coarse[:, ivn] + w1 * coarse[:, ivn + 1] + w2 * coarse[:, ivn + 2] + w3 * coarse[:, ivn + 3])
    col[:, zero] = 1.0
    return col.T


def _fine_nodes(coarse, nodes) -> np.ndarray:
    """(len(nodes), nb): the fine column (hfunc._exact_column) of every band at `nodes` only."""
    return _fine_at(coarse, _fine_stencil(nodes))


def exact_column_nodes(gammas, nodes) -> np.ndarray:
    """(len(nodes), nb): `hfunc._exact_column(gamma_b)[nodes]` for every band, bit for bit, without
    building the columns (notes section 2: exact H from the (sqrt gamma, mu^(1/4)) table)."""
    return _fine_nodes(_coarse_columns(gammas), nodes)


# --------------------------------------------------------------------------------------------
# the fit

def fit(meas: Measurements, settings: FitSettings | None = None, *, progress=None) -> FitResult:
    """Fit `meas` (any quantity; fitted as REFF). `progress(fraction, text)` is called per start.

    Raises SSMCInputError for inputs that cannot be fitted (fewer values than parameters, fewer
    distinct geometries than shape parameters, bad settings); returns a result whose diagnostics
    say what is weak or wrong otherwise (never a silent number).
    """
    settings = (settings or FitSettings()).validate()
    _check_size(meas, settings)
    t0 = time.perf_counter()
    y, sig = meas.reff()
    used = meas.mask.copy()
    if sig is None or not settings.use_sigma:
        sig_w = np.ones_like(y)
        weighted = False
    else:
        sig_w = np.where(used, sig, 1.0)
        weighted = True
    _check_degenerate(meas, settings, used)
    model = _Model(meas.i_deg, meas.e_deg, meas.psi_deg, settings)

    res = _fit_once(meas, y, sig_w, used, model, settings, weighted, progress, 0.0, 1.0)
    outlier_lines: list = []
    inv_s = np.where(used, 1.0 / sig_w, 0.0)
    zinfo: dict = {}
    out_mask = _outliers(res["resid_w"], used, settings.outlier_threshold, np.where(used, y, 0.0), inv_s,
                         info=zinfo)
    if settings.outliers == "drop" and out_mask.any():
        rows_out = out_mask.any(axis=1)
        outlier_lines = [int(x) for x in meas.lines[rows_out]]
        used2 = used & ~out_mask
        _check_degenerate(meas, settings, used2)
        if progress:
            progress(0.9, "refitting without outliers")
        res = _fit_once(meas, y, sig_w, used2, model, settings, weighted, None, 0.9, 1.0,
                        x_init=res["x"])
        used = used2
    result = _finish(meas, settings, model, res, y, sig_w, used, weighted, out_mask,
                     outlier_lines, t0, zinfo)
    result.extra["repeat_noise"] = _repeat_noise_sigma(meas, result, y, sig_w, used)
    if settings.uncertainty == "bootstrap" and result.ok:
        result.extra["bootstrap"] = _bootstrap(meas, y, sig_w, used, model, settings, weighted, res,
                                               result, progress)
        result.diagnostics += _bootstrap_diagnostics(result)
    if settings.compare_models and result.ok:
        result.extra["model_comparison"] = compare_models(meas, y, sig_w, used, settings, weighted,
                                                          result, progress)
        result.diagnostics += _comparison_diagnostics(result)
    result.elapsed_s = time.perf_counter() - t0
    if progress:
        progress(1.0, "done")
    return result


# --------------------------------------------------------------------------------------------
# uncertainty beyond the linearised sigma (issue #15 item 3)

def _bootstrap(meas, y, sig_w, used, model, settings, weighted, res, result, progress):
    """Bootstrap over geometries (Efron & Tibshirani 1993, resampling cases): draw the rows with
    replacement, refit from the optimum (one start; a row drawn c times weighs c, i.e. its sigma
    is divided by sqrt(c)), and report percentile intervals of every parameter. Catches what the
    linearised sigma misses along the degenerate directions (w-xi-b0, b0-h): asymmetric and
    bound-limited intervals."""
    rng = np.random.default_rng(settings.seed + 1)
    m = meas.n_geometries
    rows = np.flatnonzero(used.any(axis=1))
    B = settings.n_bootstrap
    draws, failed = [], 0
    for b in range(B):
        if progress and (b % max(1, B // 20) == 0):
            progress(0.9 + 0.1 * b / B, f"bootstrap {b + 1} of {B}")
        c = np.bincount(rng.choice(rows, size=rows.size, replace=True), minlength=m).astype(float)
        used_b = used & (c[:, None] > 0)
        sig_b = np.where(c[:, None] > 0, sig_w / np.sqrt(np.maximum(c, 1.0))[:, None], sig_w)
        if int(used_b.sum()) <= len(result.names) or not used_b.any(axis=0).all():
            failed += 1
            continue
        try:
            rb = _fit_once(meas, y, sig_b, used_b, model, settings, weighted, None, 0.0, 1.0,
                           x_init=res["x"])
        except SSMCInputError:
            failed += 1
            continue
        if rb["best"]["ok"]:
            draws.append(rb["x"])
        else:
            failed += 1
    X = np.array(draws) if draws else np.zeros((0, len(result.names)))
    out = {"n": int(X.shape[0]), "n_failed": failed, "names": list(result.names),
           "method": "bootstrap over geometries (rows drawn with replacement), refit from the optimum"}
    if X.shape[0] >= 10:
        q = np.percentile(X, [2.5, 16.0, 50.0, 84.0, 97.5], axis=0)
        out.update({"p2_5": q[0].tolist(), "p16": q[1].tolist(), "median": q[2].tolist(),
                    "p84": q[3].tolist(), "p97_5": q[4].tolist(), "sd": X.std(axis=0, ddof=1).tolist()})
    return out


def _bootstrap_diagnostics(result: FitResult) -> list:
    bs = result.extra.get("bootstrap") or {}
    if "p16" not in bs:
        return [Diagnostic("bootstrap", "warning",
                           f"the bootstrap gave too few refits ({bs.get('n', 0)}; {bs.get('n_failed', 0)} "
                           "failed) for intervals")]
    wide = []
    for k, n in enumerate(result.names):
        half = 0.5 * (bs["p84"][k] - bs["p16"][k])
        sd = result.sigma[k]
        if np.isfinite(sd) and sd > 0 and half > 2.0 * sd:
            wide.append(f"{n} {_fmt(bs['p16'][k])}..{_fmt(bs['p84'][k])} (linearised +- {_fmt(sd)})")
    msg = (f"bootstrap over geometries ({bs['n']} refits): 68% intervals in the report "
           "(uncertainty_bootstrap)")
    if wide:
        msg += "; wider than 2x the linearised sigma: " + "; ".join(wide)
        return [Diagnostic("bootstrap", "warning", msg + ": quote the bootstrap interval",
                           tuple(n.split(" ")[0] for n in wide))]
    return [Diagnostic("bootstrap", "info", msg + "; they agree with the linearised sigma within 2x")]


def _repeat_noise_sigma(meas, result: FitResult, y, sig_w, used):
    """Parameter 1-sigma from the scatter of repeated rows (identical i, e, psi) instead of the
    misfit: the noise of the measurement alone (pooled over bands, weighted units); None without
    repeats. The misfit-based sigma also contains model error and geometry scatter."""
    info = result.extra.get("jac_info")
    if info is None:
        return None
    key = np.round(np.stack([meas.i_deg, meas.e_deg, meas.psi_deg], 1), 6)
    _, inv = np.unique(key, axis=0, return_inverse=True)
    inv = np.asarray(inv).reshape(-1)
    z = np.where(used, y / sig_w, np.nan)
    ss, dof = 0.0, 0
    for g in np.unique(inv):
        rows = np.flatnonzero(inv == g)
        if rows.size < 2:
            continue
        zz = z[rows]
        n = np.isfinite(zz).sum(axis=0)
        ok = n >= 2
        if ok.any():
            ss += float(np.nansum((zz[:, ok] - np.nanmean(zz[:, ok], axis=0)) ** 2))
            dof += int((n[ok] - 1).sum())
    if dof < 2:
        return None
    s2_rep = ss / dof
    J, free_idx, s2 = info
    sd = np.full(len(result.names), np.nan)
    sd[free_idx] = _linear_sigma(J, s2_rep)
    return {"noise_weighted": math.sqrt(s2_rep), "dof": dof, "sigma": sd.tolist(),
            "misfit_noise_weighted": math.sqrt(s2)}


# --------------------------------------------------------------------------------------------
# model comparison (issue #15 item 6)

def _aic(chi2, n, k, weighted):
    """Akaike information criterion: chi2 + 2k with sigma, else n ln(RSS/n) + 2k (as _bic)."""
    if weighted:
        return float(chi2 + 2 * k)
    return float(n * math.log(max(chi2, 1e-300) / n) + 2 * k)


def compare_models(meas, y, sig_w, used, settings, weighted, result, progress=None) -> list:
    """Fit the model variants hg1 / dhg x roughness on / off x specular on / off on the same
    values (the result's `used`, outliers not dropped again) with the other settings of the fit,
    and tabulate k, chi2 (or RSS), RMSE, AIC and BIC; the Lambertian fit is the last row. Lower
    AIC / BIC: better supported (a difference above ~6-10 is strong, Kass & Raftery 1995)."""
    rows = []
    N = int(used.sum())
    variants = [(ph, tb, sp) for ph in PHASES for tb in (False, True) for sp in (False, True)]
    for j, (ph, tb, sp) in enumerate(variants):
        if progress:
            progress(0.9 + 0.1 * j / len(variants), f"model comparison {j + 1} of {len(variants)}")
        fixed = tuple((n, v) for n, v in settings.fixed
                      if not (n in ("theta_bar_deg",) and tb) and n in _allowed_fixed(ph, sp))
        sv = dataclasses.replace(settings, phase=ph, fit_theta_bar=tb, specular=sp, fixed=fixed,
                                 compare_models=False, uncertainty="linear", outliers="flag",
                                 n_starts=min(settings.n_starts, 4))
        label = f"{ph}{' + roughness' if tb else ''}{' + specular' if sp else ''}"
        current = (ph == settings.phase and tb == settings.fit_theta_bar and sp == settings.specular)
        try:
            model = _Model(meas.i_deg, meas.e_deg, meas.psi_deg, sv)
            r = _fit_once(meas, y, sig_w, used, model, sv, weighted, None, 0.0, 1.0)
        except SSMCInputError as exc:
            rows.append({"model": label, "current": current, "ok": False, "note": exc.message})
            continue
        k = len(r["names"])
        d = np.where(used, model.reff(r["to_dict"](r["x"])) - y, 0.0)
        chi2 = float(np.sum(d ** 2 / sig_w ** 2 * used))
        rows.append({"model": label, "current": current, "ok": bool(r["best"]["ok"]), "k": k, "n": N,
                     "chi2": chi2, "rmse": float(np.sqrt(np.sum(d ** 2) / N)),
                     "aic": _aic(chi2, N, k, weighted), "bic": _bic(chi2, N, k, weighted)})
    A, rmse_l, chi2_l = _lambert(y, sig_w, used)
    nb = len(meas.bands)
    rows.append({"model": "lambertian (REFF = A per band)", "current": False, "ok": True, "k": nb, "n": N,
                 "chi2": chi2_l, "rmse": rmse_l, "aic": _aic(chi2_l, N, nb, weighted),
                 "bic": _bic(chi2_l, N, nb, weighted)})
    ok = [r_ for r_ in rows if r_.get("ok") and "bic" in r_]
    if ok:
        bmin = min(r_["bic"] for r_ in ok)
        amin = min(r_["aic"] for r_ in ok)
        for r_ in ok:
            r_["delta_bic"] = r_["bic"] - bmin
            r_["delta_aic"] = r_["aic"] - amin
    return rows


def _allowed_fixed(phase, specular):
    names = {"b0", "h", "theta_bar_deg", "psi_offset_deg"} | set(paramspec.phase_params(phase))
    return names | ({"n", "s"} if specular else set())


def _comparison_diagnostics(result: FitResult) -> list:
    rows = [r for r in result.extra.get("model_comparison") or [] if "delta_bic" in r]
    if not rows:
        return []
    best = min(rows, key=lambda r: r["bic"])
    cur = next((r for r in rows if r["current"]), None)
    msg = (f"model comparison on the same {best['n']} values: lowest BIC {best['model']} (k = {best['k']}); "
           + "; ".join(f"{r['model']} dBIC {r['delta_bic']:.3g}" for r in sorted(rows, key=lambda r: r["bic"])))
    if cur is not None and cur["delta_bic"] > 10:
        return [Diagnostic("model_comparison", "warning",
                           msg + f": the fitted model ({cur['model']}) is {cur['delta_bic']:.3g} above the "
                           "best in BIC; the data support a different set of terms (model no more than "
                           "the data need)")]
    return [Diagnostic("model_comparison", "info", msg)]


def _check_size(meas: Measurements, settings: FitSettings):
    """Refuse, before any work, a fit larger than the documented limits (MAX_FIT_BANDS,
    MAX_JACOBIAN_BYTES), saying why and what to do."""
    nb = len(meas.bands)
    if nb > MAX_FIT_BANDS:
        raise SSMCInputError(
            f"{nb} bands: a fit takes at most {MAX_FIT_BANDS} bands (w is fitted jointly in every "
            f"band with the shared shape parameters; the dense Jacobian, its SVD and the entry's "
            f"correlation table grow as bands^2). Average the spectrum to broader bands first "
            f"(e.g. 10 nm steps: 216 bands for 350-2500 nm) or fit part of the range",
            file=meas.source, entry="bands", field="bands")
    free, _ = _layout(meas.bands, settings)
    n_res = int(meas.mask.sum())
    need = n_res * len(free) * 8
    if need > MAX_JACOBIAN_BYTES:
        raise SSMCInputError(
            f"{n_res} values x {len(free)} parameters: the fit's Jacobian would take "
            f"{need / 2 ** 30:.2f} GiB, over the limit of {MAX_JACOBIAN_BYTES / 2 ** 30:g} GiB; fit "
            f"fewer bands or geometries at a time", file=meas.source, entry="values", field="bands")


def _check_degenerate(meas: Measurements, settings: FitSettings, used):
    free, _ = _layout(meas.bands, settings)
    n_par = len(free)
    n_val = int(used.sum())
    src = meas.source
    if n_val <= n_par:
        raise SSMCInputError(f"{n_val} measured values for {n_par} free parameters: a fit needs "
                             "more values than parameters (fix some parameters or add data)",
                             file=src, field="value")
    n_shape = sum(1 for _, kind, bk in free if bk is None)
    g = meas.phase_deg()
    usedrow = used.any(axis=1)
    from .measurements import _n_distinct
    n_geo = _n_distinct(meas.i_deg[usedrow], meas.e_deg[usedrow], g[usedrow])
    if n_geo < n_shape + 1:
        raise SSMCInputError(f"only {n_geo} distinct geometr{'y' if n_geo == 1 else 'ies'} (i, e, g) "
                             f"for {n_shape} shared shape parameters: the shape of the BRDF cannot be "
                             "fitted (repeated geometry?). Measure more geometries or fix parameters",
                             file=src, field="geometry")
    for k, b in enumerate(meas.bands):
        if not used[:, k].any():
            raise SSMCInputError(f"band '{b}' has no usable value", file=src, field=b)
    y = meas.values[used]
    if not (y > 0).any():
        raise SSMCInputError("every value is zero: a black sample has w = 0 and no BRDF shape to "
                             "fit (write such an entry by hand)", file=src, field="value")


def _fit_once(meas, y, sig_w, used, model: _Model, settings, weighted, progress, p0, p1, x_init=None):
    from scipy.optimize import least_squares

    bands = meas.bands
    nb = len(bands)
    free, fixed = _layout(bands, settings)
    names = [n for n, _, _ in free]
    lo = np.array([_bounds_for(kind, settings)[0] for _, kind, _ in free])
    hi = np.array([_bounds_for(kind, settings)[1] for _, kind, _ in free])
    band_of = np.array([-1 if bk is None else bk for _, _, bk in free])
    shared_idx = np.flatnonzero(band_of < 0)
    w_idx = np.array([k for k, (_, kind, _) in enumerate(free) if kind == "w"])
    b0b_idx = np.array([k for k, (_, kind, _) in enumerate(free) if kind == "b0" and band_of[k] >= 0], int)
    yw = np.where(used, y, 0.0)
    inv_s = np.where(used, 1.0 / sig_w, 0.0)

    def to_dict(x):
        return _params_dict(names, x, fixed, bands, settings)

    last = {}

    def resid_full(x):
        # the residuals at the last x are kept: least_squares asks for the Jacobian at the point
        # whose residuals it has just evaluated (same x, same numbers)
        xb = x.tobytes()
        if last.get("x") == xb:
            return last["r"]
        r = (model.reff(to_dict(x)) - yw) * inv_s          # (m, nb), 0 where unused
        last["x"], last["r"] = xb, r
        return r

    def fun(x):
        return resid_full(x)[used]

    kind_of = [kind for _, kind, _ in free]

    def jac(x):
        # forward differences grouped by structure (w_k and b0_k only touch band k): 1 + (#shared)
        # + (1 if per-band b0) model calls instead of 1 + p. With jacobian="grouped" the columns
        # of b0, h, xi are closed-form (_Model.derivatives, from the factors of the residuals at
        # x: no model call), which leaves 1 + (#shared - 3) model calls (3 instead of 6 in the
        # recommended gonio fit).
        f0 = resid_full(x)
        J = np.zeros((f0.size, x.size))
        closed = frozenset()
        if settings.jacobian == "grouped":
            d = to_dict(x)
            closed = model.analytic_kinds(d) & set(kind_of)
            if closed:
                # the forward-difference quotients (same steps as below), so the columns are the
                # differenced ones to rounding and the optimiser's path is unchanged
                steps = {}
                for k, kind in enumerate(kind_of):
                    if kind in closed and band_of[k] < 0:
                        st = 1e-6 * max(1.0, abs(x[k]))
                        steps[kind] = -st if x[k] + st > hi[k] else st
                der = model.derivatives(d, closed, steps)
                for k, kind in enumerate(kind_of):
                    if kind in closed:
                        col = der[kind] * inv_s                  # d residual / d parameter
                        if band_of[k] >= 0:
                            c1 = np.zeros_like(col)
                            c1[:, band_of[k]] = col[:, band_of[k]]
                            col = c1
                        J[:, k] = col.reshape(-1)
        groups = ([w_idx] + ([b0b_idx] if b0b_idx.size and "b0" not in closed else [])
                  + [np.array([k]) for k in shared_idx if kind_of[k] not in closed])
        for grp in groups:
            step = 1e-6 * np.maximum(1.0, np.abs(x[grp]))
            up = x[grp] + step > hi[grp]
            step = np.where(up, -step, step)
            xp = x.copy()
            xp[grp] = x[grp] + step
            d = (resid_full(xp) - f0)
            if grp.size == 1 and band_of[grp[0]] < 0:
                J[:, grp[0]] = (d / step[0]).reshape(-1)
            else:
                for k, s in zip(grp, step):
                    col = np.zeros_like(d)
                    bk = band_of[k]
                    col[:, bk] = d[:, bk] / s
                    J[:, k] = col.reshape(-1)
        return J[used.reshape(-1)]

    # starts: Latin hypercube over the shared parameters, w by a grid search per band
    n_starts = settings.n_starts if x_init is None else 1
    starts = []
    if x_init is not None:
        starts.append(np.clip(x_init, lo, hi))
    else:
        ns = len(shared_idx)
        u = latin_hypercube(n_starts, ns, settings.seed)
        for s in range(n_starts):
            x = np.empty(len(free))
            for j, k in enumerate(shared_idx):
                kind = free[k][1]
                slo, shi = START_RANGES[kind]
                slo, shi = max(slo, lo[k]), min(shi, hi[k])
                x[k] = slo + (shi - slo) * u[s, j]
            for k in b0b_idx:
                x[k] = 0.8
            x[w_idx] = _grid_w(model, x, names, fixed, bands, settings, yw, inv_s, used, w_idx)
            starts.append(np.clip(x, lo, hi))

    jac_used = "2-point" if settings.jacobian == "2-point" else jac
    n_res = int(used.sum())
    tr_solver = settings.tr_solver if settings.tr_solver != "auto" else ("lsmr" if n_res > 2000 else "exact")
    fscale = settings.f_scale
    out = []
    best = None
    for s, x0 in enumerate(starts):
        if progress:
            progress(p0 + (p1 - p0) * s / max(1, len(starts)) * 0.9,
                     f"start {s + 1} of {len(starts)}")
        try:
            r = least_squares(fun, x0, jac=jac_used, bounds=(lo, hi), method="trf", x_scale="jac",
                              loss="linear", max_nfev=settings.max_nfev, tr_solver=tr_solver)
            if settings.loss != "linear":
                if fscale is None:
                    rr = r.fun
                    # 3 robust sigmas of the linear fit's residuals: the loss stays quadratic for
                    # ordinary scatter and turns linear (soft_l1, huber) only for gross outliers
                    fscale = max(3.0 * 1.4826 * float(np.median(np.abs(rr - np.median(rr)))), 1e-12)
                r = least_squares(fun, r.x, jac=jac_used, bounds=(lo, hi), method="trf", x_scale="jac",
                                  loss=settings.loss, f_scale=fscale, max_nfev=settings.max_nfev,
                                  tr_solver=tr_solver)
            entry = {"start": s, "x0": x0, "x": r.x, "cost": float(r.cost), "status": int(r.status),
                     "nfev": int(r.nfev), "message": str(r.message),
                     "ok": bool(r.status > 0 and np.isfinite(r.cost)),
                     "active": np.asarray(r.active_mask) != 0}
        except (FloatingPointError, ValueError) as exc:
            entry = {"start": s, "x0": x0, "x": x0, "cost": float("inf"), "status": -99,
                     "nfev": 0, "message": f"{type(exc).__name__}: {exc}", "ok": False,
                     "active": np.zeros(x0.size, bool)}
        out.append(entry)
        if entry["ok"] and (best is None or entry["cost"] < best["cost"]):
            best = entry
    if best is None:
        best = min(out, key=lambda e: e["cost"]) if out else None
    x = best["x"]
    rfull = resid_full(x)
    return {"x": x, "names": names, "lo": lo, "hi": hi, "free": free, "fixed": fixed,
            "starts": out, "best": best, "jac": jac, "fun": fun, "resid_full": resid_full, "resid_w": rfull,
            "f_scale": fscale, "to_dict": to_dict, "band_of": band_of}


def latin_hypercube(n: int, d: int, seed: int) -> np.ndarray:
    """n points in [0, 1)^d, one in each of n equal strata per dimension (McKay et al. 1979),
    reproducible from `seed` (numpy only: importing scipy.stats costs seconds)."""
    rng = np.random.default_rng(seed)
    u = np.empty((n, d))
    for j in range(d):
        u[:, j] = (rng.permutation(n) + rng.random(n)) / n
    return u


def _grid_w(model, x, names, fixed, bands, settings, yw, inv_s, used, w_idx):
    """Initial w per band: evaluate the model on a w grid (the grid as the band axis) with the
    start's shape parameters and pick, per band, the w with the least weighted squared misfit."""
    grid = np.concatenate([np.linspace(0.02, 0.9, 23), [0.93, 0.96, 0.98, 0.99]])
    nb = len(bands)
    xg = x.copy()
    d = _params_dict(names, np.where(np.isin(np.arange(x.size), w_idx), 0.5, xg), fixed, bands, settings)
    d = dict(d)
    d["w"] = grid
    if isinstance(d["b0"], list):
        d["b0"] = float(np.mean(d["b0"]))
    f = model.reff(d)                                         # (m, ngrid)
    sse = np.empty((grid.size, nb))
    for k in range(nb):
        r = (f - yw[:, [k]]) * inv_s[:, [k]]
        sse[:, k] = np.sum(np.where(used[:, [k]], r, 0.0) ** 2, axis=0)
    return grid[np.argmin(sse, axis=0)]


def _outliers(resid_w, used, threshold, y=None, inv_s=None, info=None):
    """Values whose weighted residual exceeds `threshold` robust sigmas (1.4826 MAD) and is larger
    than 1e-6 of the typical weighted value (so that rounding noise of an exact fit is no outlier).
    `info` (a dict) receives the largest robust z and its (row, band)."""
    r = resid_w[used]
    if r.size < 5:
        return np.zeros_like(used)
    mad = 1.4826 * float(np.median(np.abs(r - np.median(r))))
    floor = 0.0
    if y is not None and inv_s is not None:
        floor = 1e-6 * float(np.median(np.abs(y[used] * inv_s[used])))
    scale = max(mad, floor)
    if not scale > 0:
        return np.zeros_like(used)
    z = np.where(used, np.abs(resid_w) / scale, 0.0)
    if info is not None:
        k = np.unravel_index(int(np.argmax(z)), z.shape)
        info.update(max_robust_z=float(z[k]), max_robust_z_at=(int(k[0]), int(k[1])))
    return used & (z > threshold)


def _loss_weights(z2, loss):
    """IRLS weights rho'(z^2) of scipy's losses (z = residual / f_scale)."""
    if loss == "linear":
        return np.ones_like(z2)
    if loss == "soft_l1":
        return 1.0 / np.sqrt(1.0 + z2)
    if loss == "huber":
        return np.where(z2 <= 1.0, 1.0, 1.0 / np.sqrt(np.maximum(z2, 1e-300)))
    if loss == "cauchy":
        return 1.0 / (1.0 + z2)
    if loss == "arctan":
        return 1.0 / (1.0 + z2 ** 2)
    raise ValueError(loss)


def _central_jac(resid_full, used, x, lo, hi, free):
    """Dense central-difference Jacobian (one-sided at a bound) of resid_full(x)[used], for the
    covariance. A per-band parameter (w_k, b0_k) changes only band k's residuals, so all of one
    kind are differenced in one pair of model calls, each column read from its own band (the
    other bands' entries are exactly 0, as one parameter at a time gives them), and the shared
    ones one at a time: 2 (per-band kinds + shared) model calls instead of 2 p, the same numbers."""
    per_band: dict = {}
    groups = []
    for k, (_, kind, bk) in enumerate(free):
        if bk is None:
            groups.append([k])
        else:
            per_band.setdefault(kind, []).append(k)
    J = np.zeros((int(used.sum()), x.size))
    for grp in list(per_band.values()) + groups:
        g = np.array(grp)
        h = 1e-5 * np.maximum(1.0, np.abs(x[g]))
        a, b = np.maximum(lo[g], x[g] - h), np.minimum(hi[g], x[g] + h)
        xa, xb = x.copy(), x.copy()
        xa[g], xb[g] = a, b
        d = resid_full(xb) - resid_full(xa)                       # (m, nb)
        if free[g[0]][2] is None:
            J[:, g[0]] = (d / (b[0] - a[0]))[used]
            continue
        for j, k in enumerate(g):
            col = np.zeros_like(d)
            bk = free[k][2]
            col[:, bk] = d[:, bk] / (b[j] - a[j])
            J[:, k] = col[used]
    return J


def _finish(meas, settings, model, res, y, sig_w, used, weighted, out_mask, outlier_lines, t0,
            zinfo=None):
    x, names, lo, hi = res["x"], res["names"], res["lo"], res["hi"]
    free, fixed = res["free"], res["fixed"]
    p = x.size
    best = res["best"]
    ok = bool(best["ok"])
    resid = res["resid_w"]
    r = resid[used]
    N = int(used.sum())
    dof = max(N - p, 1)

    # Robust-loss weights at the optimum
    if settings.loss != "linear" and res["f_scale"]:
        wts = _loss_weights((r / res["f_scale"]) ** 2, settings.loss)
    else:
        wts = np.ones_like(r)
    chi2 = float(np.sum(wts * r ** 2))
    chi2_red = chi2 / dof

    # Uncertainties: cov = s^2 (J^T W J)^-1 on the parameters not at a bound (SVD pseudo-inverse)
    span = hi - lo
    # at a bound: scipy's active constraints, or within AT_BOUND_FRACTION (0.1%) of the range from a
    # bound (TRF keeps its iterates strictly inside, so a parameter pushed to a bound approaches it
    # asymptotically; and a 1-sigma interval there would cross the bound)
    at_bound = ((np.abs(x - lo) <= AT_BOUND_FRACTION * span) | (np.abs(x - hi) <= AT_BOUND_FRACTION * span)
                | np.asarray(best.get("active", np.zeros(p, bool)), bool))
    free_idx = np.flatnonzero(~at_bound)
    sigma = np.full(p, np.nan)
    corr = np.full((p, p), np.nan)
    np.fill_diagonal(corr, 1.0)
    s2 = max(1.0, chi2_red) if weighted else chi2_red
    null_params: set = set()
    jac_info = None
    if free_idx.size and ok:
        J = _central_jac(res["resid_full"], used, x, lo, hi, free)[:, free_idx] * np.sqrt(wts)[:, None]
        jac_info = (J, free_idx, s2)
        U, sv, Vt = np.linalg.svd(J, full_matrices=False)
        tol = sv.max() * max(J.shape) * np.finfo(float).eps * 1e3 if sv.size else 0.0
        good = sv > tol
        inv = np.where(good, 1.0 / np.where(good, sv, 1.0) ** 2, 0.0)
        cov = (Vt.T * inv) @ Vt * s2
        var = np.diag(cov).copy()
        for j in np.flatnonzero(~good):
            load = np.abs(Vt[j]) > 1e-3
            var[load] = np.inf
            null_params.update(free_idx[load].tolist())
        sd = np.sqrt(var)
        sigma[free_idx] = sd
        with np.errstate(invalid="ignore", divide="ignore"):
            c = cov / np.outer(np.sqrt(np.diag(cov)), np.sqrt(np.diag(cov)))
        c[~np.isfinite(c)] = np.nan
        for a, ia in enumerate(free_idx):
            for b, ib in enumerate(free_idx):
                corr[ia, ib] = c[a, b] if not (np.isinf(var[a]) or np.isinf(var[b])) else np.nan
            corr[ia, ia] = 1.0

    d = res["to_dict"](x)
    modelled = model.reff(d)
    # measured values are kept where they exist (a dropped outlier too: `used` says it was left out)
    y_used = np.where(np.isfinite(y), y, np.nan)
    diff = np.where(used, modelled - y, np.nan)
    rmse = float(np.sqrt(np.nanmean(diff ** 2)))
    with np.errstate(invalid="ignore"):
        rmse_b = np.sqrt(np.nanmean(diff ** 2, axis=0))
    # Lambertian comparison: REFF = A per band (weighted mean), RMSE and BIC on the same values;
    # when outliers are only flagged (kept in the fit), both are also compared without them
    A, rmse_l, chi2_l = _lambert(y, sig_w, used)
    wl = np.where(used, 1.0 / sig_w ** 2, 0.0)
    chi2_h = float(np.nansum(diff ** 2 * wl))
    bic_h = _bic(chi2_h, N, p, weighted)
    bic_l = _bic(chi2_l, N, len(meas.bands), weighted)
    lamb = {"albedo_reff": A.tolist(), "rmse": rmse_l, "bic": bic_l,
            "rmse_ratio_hapke_over_lambert": rmse / rmse_l if rmse_l > 0 else float("nan")}
    inl = used & ~out_mask
    if out_mask.any() and inl.sum() > p:
        Ai, rmse_li, chi2_li = _lambert(y, sig_w, inl)
        di = np.where(inl, modelled - y, 0.0)
        lamb.update({
            "inliers_rmse": rmse_li, "inliers_bic": _bic(chi2_li, int(inl.sum()), len(meas.bands), weighted),
            "hapke_inliers_rmse": float(np.sqrt(np.sum(di ** 2) / inl.sum())),
            "hapke_inliers_bic": _bic(float(np.sum(di ** 2 * wl)), int(inl.sum()), p, weighted)})

    result = FitResult(
        ok=ok, names=names, values=x.copy(), sigma=sigma, correlation=corr,
        bounds=list(zip(lo.tolist(), hi.tolist())), fixed=dict(fixed), bands=meas.bands,
        wavelength_um=meas.wavelength_um, measured=y_used, modelled=modelled,
        sigma_data=sig_w, used=used, i_deg=meas.i_deg, e_deg=meas.e_deg, psi_deg=meas.psi_deg,
        lines=meas.lines, rmse=rmse, rmse_per_band=rmse_b, chi2_reduced=chi2_red,
        lambertian=lamb, bic=bic_h,
        starts=[{"start": e["start"], "cost": e["cost"], "status": e["status"], "nfev": e["nfev"],
                 "ok": e["ok"], "message": e["message"],
                 "values": dict(zip(names, (float(v) for v in e["x"])))} for e in res["starts"]],
        diagnostics=[], outlier_lines=outlier_lines, settings=settings, source=meas.source,
        sha256=meas.sha256, quantity_in_file=meas.quantity, elapsed_s=0.0,
        geometry=meas.describe_geometry(), n_values=N, flags=meas.flags,
        extra={"f_scale": res["f_scale"], "weighted": weighted, "s2": s2,
               "model_calls": model.n_calls, "outlier_mask": out_mask, "jac_info": jac_info,
               "parts": meas.parts, "part": meas.part,
               **(zinfo or {})},
    )
    result.diagnostics = diagnose(meas, result, at_bound=at_bound, null_params=null_params,
                                  out_mask=out_mask)
    result.ok = ok and not any(d_.severity == "error" for d_ in result.diagnostics)
    result.elapsed_s = time.perf_counter() - t0
    return result


def _lambert(y, sig_w, mask):
    """Weighted least-squares REFF = A per band over `mask` -> (A, RMSE, chi2)."""
    wl = np.where(mask, 1.0 / sig_w ** 2, 0.0)
    A = np.sum(wl * np.where(mask, y, 0.0), axis=0) / np.sum(wl, axis=0)
    d = np.where(mask, A[None, :] - y, 0.0)
    return A, float(np.sqrt(np.sum(d ** 2) / mask.sum())), float(np.sum(d ** 2 * wl))


def _bic(chi2, n, k, weighted):
    """Bayesian information criterion: chi2 + k ln n with sigma, else n ln(RSS/n) + k ln n."""
    if weighted:
        return float(chi2 + k * math.log(n))
    return float(n * math.log(max(chi2, 1e-300) / n) + k * math.log(n))


def lambertian_fit(meas: Measurements) -> dict:
    """REFF = A per band by (weighted) least squares; the baseline every Hapke fit must beat."""
    y, sig = meas.reff()
    sig_w = np.ones_like(y) if sig is None else np.where(meas.mask, sig, 1.0)
    A, rmse, _ = _lambert(y, sig_w, meas.mask)
    return {"albedo_reff": A, "rmse": rmse}


# --------------------------------------------------------------------------------------------
# diagnostics in plain words (notes section 6)

def _fmt(v):
    return f"{v:.4g}"


def _kind(name: str) -> str:
    return name.split("[", 1)[0]


def diagnose(meas: Measurements, res: FitResult, *, at_bound, null_params, out_mask) -> list:
    """Plain-words diagnostics: convergence, bounds, what the geometry set cannot constrain,
    correlations, non-unique optima, outliers, features of the data (repeat scatter, asymmetry),
    misfit and the Lambertian baseline."""
    D: list[Diagnostic] = []
    names, x, sd = res.names, res.values, res.sigma
    starts_ok = [s for s in res.starts if s["ok"]]

    # -- convergence
    if not starts_ok:
        D.append(Diagnostic("failed", "error",
                            f"the optimiser did not converge from any of {len(res.starts)} starts "
                            f"({res.starts[0]['message'] if res.starts else 'no start'}); the "
                            "parameters are not a fit and must not be used"))
    # -- bounds
    for k in np.flatnonzero(at_bound):
        lo, hi = res.bounds[k]
        side = "lower" if abs(x[k] - lo) <= abs(x[k] - hi) else "upper"
        D.append(Diagnostic("at_bound", "warning",
                            f"{names[k]} = {_fmt(x[k])} sits at its {side} bound "
                            f"({_fmt(lo if side == 'lower' else hi)}): the data push it outside the "
                            "allowed range, its uncertainty is one-sided and not reported; treat the "
                            "value as a limit, not a measurement", (names[k],)))
    # -- numerically unconstrained / poorly constrained
    for k in sorted(null_params):
        D.append(Diagnostic("unconstrained", "warning",
                            f"{names[k]} is not constrained by these data: the misfit does not change "
                            "along a direction that involves it (its uncertainty is infinite)",
                            (names[k],)))
    for k, n in enumerate(names):
        if k in null_params or at_bound[k] or not np.isfinite(sd[k]):
            continue
        lo, hi = res.bounds[k]
        if sd[k] > POORLY_CONSTRAINED_FRACTION * (hi - lo):
            D.append(Diagnostic("poorly_constrained", "warning",
                                f"{n} = {_fmt(x[k])} +- {_fmt(sd[k])} (1 sigma): the uncertainty is more "
                                f"than {POORLY_CONSTRAINED_FRACTION:.0%} of its allowed range "
                                f"[{_fmt(lo)}, {_fmt(hi)}], so the data hardly constrain it", (n,)))
    # -- what the geometry set cannot constrain (notes section 6)
    geo = res.geometry
    g = meas.phase_deg()
    opp = [n for n in names if _kind(n) in ("b0", "h")]
    n_lt5 = geo["n_phase_below_5deg"]
    if opp and n_lt5 == 0:
        D.append(Diagnostic("geometry:no_opposition", "warning",
                            f"no phase angle below 5 deg (smallest {geo['phase_range_deg'][0]:.1f} deg): the "
                            "opposition peak is not sampled, so b0 and h trade off and are not "
                            "determined separately (notes section 6); consider b0 = paper or fixing h",
                            tuple(opp)))
    elif opp and n_lt5 == 1:
        D.append(Diagnostic("geometry:single_opposition", "warning",
                            "only one phase angle below 5 deg: the height of the opposition peak is "
                            "sampled at one point, its width h only through the wings; b0 and h "
                            "trade off (notes section 6)", tuple(opp)))
    phase_names = [n for n in names if n in ("xi", "b", "c")]
    n_fwd = geo["n_geometries_phase_above_100deg"]
    if phase_names and n_fwd < 3:
        D.append(Diagnostic("geometry:no_forward", "warning",
                            f"only {n_fwd} geometr{'y' if n_fwd == 1 else 'ies'} at phase angle >= 100 deg "
                            f"(largest {geo['phase_range_deg'][1]:.1f} deg): forward scattering is not "
                            "sampled, so the phase-function parameters "
                            f"({', '.join(phase_names)}) are weakly constrained (notes section 6)",
                            tuple(phase_names)))
    if "b" in names and "c" in names and (g < 30).sum() < 3:
        D.append(Diagnostic("geometry:no_backward", "warning",
                            "fewer than 3 geometries with phase angle < 30 deg: the backward lobe of "
                            "the double Henyey-Greenstein function is not sampled", ("b", "c")))
    inc = geo["incidence_deg"]
    if len(inc) == 1:
        affected = [n for n in names if n == "theta_bar_deg"]
        weak = sorted(set(phase_names if n_fwd < 3 else []) | set(opp if n_lt5 <= 1 else []))
        D.append(Diagnostic("geometry:fixed_incidence", "warning",
                            f"all measurements at one incidence (i = {inc[0]:g} deg): the dependence on "
                            "the sun angle (H(mu0) of multiple scattering, roughness shadowing) is not "
                            "sampled and phase angles are limited to g <= i + e_max = "
                            f"{inc[0] + geo['emission_range_deg'][1]:g} deg; "
                            + ("theta-bar trades off against w; " if affected else "")
                            + (f"weakly constrained: {', '.join(weak)}; " if weak else "")
                            + "predictions at other incidence angles are an extrapolation",
                            tuple(affected + weak)))
    if len(inc) > 1:
        D += _incidence_information(meas, res)
    if "theta_bar_deg" in names:
        kk = names.index("theta_bar_deg")
        cw = [res.correlation[kk, j] for j in range(len(names))
              if _kind(names[j]) == "w" and np.isfinite(res.correlation[kk, j])]
        if cw and max(abs(c) for c in cw) > 0.8:
            D.append(Diagnostic("correlation:theta_bar_w", "info",
                                f"theta-bar is correlated with the albedo w (|r| up to {max(abs(c) for c in cw):.2f}); "
                                "the notes (section 6) say even visually smooth samples fit theta-bar "
                                "of 5-16 deg, anti-correlated with albedo", ("theta_bar_deg",)))
    if "n" in names or "s" in names:
        mu0, mu = np.cos(np.radians(meas.i_deg)), np.cos(np.radians(meas.e_deg))
        tilt = np.degrees(np.arccos(np.clip((mu0 + mu) / (2 * np.cos(np.radians(g) / 2)), -1, 1)))
        if (tilt < 10).sum() < 2:
            D.append(Diagnostic("geometry:no_specular", "warning",
                                "fewer than 2 geometries near the mirror direction (facet tilt < 10 deg, "
                                "notes section 4): the Shepard specular lobe (n, s) is not sampled",
                                tuple(n for n in names if n in ("n", "s"))))
    if "psi_offset_deg" in names:
        D += _psi_offset_stability(res, at_bound, starts_ok)
        off = float(x[names.index("psi_offset_deg")])
        from .measurements import phase_angle_deg
        g_off = phase_angle_deg(meas.i_deg, meas.e_deg, (meas.psi_deg + off) % 360.0)
        k0 = int(np.argmin(g_off))
        if g_off[k0] < 0.05:
            D.append(Diagnostic("psi_offset_cusp", "info",
                                f"the fitted azimuth offset {off:.2f} deg puts line {int(meas.lines[k0])} "
                                f"(commanded psi = {meas.psi_deg[k0]:g}) on the hot spot (g = 0), where the "
                                "opposition peak has a cusp: the optimum sits on a kink of the misfit and "
                                "the offset's 1-sigma (from the local Jacobian) is only indicative",
                                ("psi_offset_deg",)))
    # -- correlations (pairs among the per-band parameters are summarised in one line)
    p = len(names)
    same = []
    for a in range(p):
        for b in range(a + 1, p):
            c = res.correlation[a, b]
            if not (np.isfinite(c) and abs(c) > CORRELATION_WARN):
                continue
            if _kind(names[a]) == _kind(names[b]) and names[a].endswith("]"):
                same.append((names[a], names[b], c))
                continue
            D.append(Diagnostic("strong_correlation", "warning",
                                f"{names[a]} and {names[b]} are {abs(c):.1%} "
                                f"{'anti-' if c < 0 else ''}correlated: the data fix a combination of "
                                "the two, not each one; quote them together", (names[a], names[b])))
    if same:
        involved = sorted({n for a, b, _ in same for n in (a, b)}, key=names.index)
        D.append(Diagnostic("strong_correlation", "warning",
                            f"{len(same)} pairs of per-band parameters are more than {CORRELATION_WARN:.0%} "
                            f"correlated (up to {max(abs(c) for *_, c in same):.1%}; {', '.join(involved)}): "
                            "they move together through a shared shape parameter; the band-to-band "
                            "shape is better known than each value", tuple(involved)))
    # -- multistart: failed or non-unique optimum
    if len(starts_ok) >= 2:
        best = min(s["cost"] for s in starts_ok)
        near = [s for s in starts_ok if s["cost"] <= best * (1 + 1e-3) + 1e-12]
        bestv = min(starts_ok, key=lambda s: s["cost"])["values"]
        differ = set()
        for s in near:
            for k, n in enumerate(names):
                lo, hi = res.bounds[k]
                thr = max(2 * (sd[k] if np.isfinite(sd[k]) else 0.0), 1e-3 * (hi - lo))
                if abs(s["values"][n] - bestv[n]) > thr:
                    differ.add(n)
        if differ:
            D.append(Diagnostic("non_unique", "warning",
                                f"{len(near)} of {len(res.starts)} starts reach the same misfit (within 0.1%) "
                                f"with different {', '.join(sorted(differ, key=names.index))}: the optimum "
                                "is not unique", tuple(sorted(differ, key=names.index))))
        D += _second_optimum(res, starts_ok, near)
        worse = [s for s in starts_ok if s["cost"] > best * 1.01 + 1e-12]
        if worse:
            D.append(Diagnostic("local_minima", "info",
                                f"{len(worse)} of {len(res.starts)} starts ended in a worse local minimum "
                                f"(misfit up to {max(s['cost'] for s in worse) / max(best, 1e-300):.3g}x the "
                                f"best); the best was reached by {len(near)} start(s)"))
    failed = [s for s in res.starts if not s["ok"]]
    if failed and starts_ok:
        D.append(Diagnostic("start_failed", "info",
                            f"{len(failed)} of {len(res.starts)} starts did not converge"))
    # -- outliers
    if out_mask is not None and out_mask.any():
        rows = np.flatnonzero(out_mask.any(axis=1))
        nb = out_mask.shape[1]
        desc = [f"line {int(meas.lines[r_])} (i={meas.i_deg[r_]:g}, e={meas.e_deg[r_]:g}, "
                f"psi={meas.psi_deg[r_]:g}) in {int(out_mask[r_].sum())} of {nb} bands" for r_ in rows[:8]]
        action = ("dropped and refitted" if res.settings.outliers == "drop"
                  else "kept; use outliers='drop' (--outliers drop) or a robust loss")
        D.append(Diagnostic("outliers", "warning",
                            f"{len(rows)} geometr{'y' if len(rows) == 1 else 'ies'} with residuals beyond "
                            f"{res.settings.outlier_threshold:g} robust sigmas (1.4826 MAD): "
                            + "; ".join(desc) + f" ({action})"))
    elif "max_robust_z" in res.extra and res.extra["max_robust_z"] > 0:
        kr, kb = res.extra["max_robust_z_at"]
        D.append(Diagnostic("outliers_none", "info",
                            f"no value beyond {res.settings.outlier_threshold:g} robust sigmas (largest "
                            f"|z| = {res.extra['max_robust_z']:.2g} at line {int(meas.lines[kr])}, band "
                            f"{meas.bands[kb]})"))
    # -- the data's own consistency: repeat scatter, azimuth asymmetry (values read, outliers out)
    y = meas.reff()[0]
    if out_mask is not None and out_mask.any():
        y = np.where(out_mask.any(axis=1)[:, None], np.nan, y)
    D += _repeat_scatter(meas, y)
    D += _asymmetry(meas, y, names)
    D += _duplicates(meas)
    for w_ in getattr(meas, "warnings", ()):
        D.append(Diagnostic("data:warning", "warning", w_))
    # -- misfit against stated sigma; Lambertian baseline
    if res.extra.get("weighted") and res.chi2_reduced > 3.0:
        D.append(Diagnostic("misfit", "warning",
                            f"reduced chi-square {res.chi2_reduced:.3g}: residuals exceed the stated sigma, "
                            "so the model misses structure or sigma is underestimated; uncertainties are "
                            f"inflated by sqrt(chi2) = {math.sqrt(res.chi2_reduced):.3g}"))
    lam = res.lambertian
    if "inliers_rmse" in lam:
        h_rmse, h_bic, l_rmse, l_bic = (lam["hapke_inliers_rmse"], lam["hapke_inliers_bic"],
                                        lam["inliers_rmse"], lam["inliers_bic"])
        which = " (without the flagged outliers)"
    else:
        h_rmse, h_bic, l_rmse, l_bic, which = res.rmse, res.bic, lam["rmse"], lam["bic"], ""
    if not (h_rmse < l_rmse and h_bic < l_bic):
        D.append(Diagnostic("no_better_than_lambert", "warning",
                            f"the Hapke fit{which} (RMSE {h_rmse:.4g}, BIC {h_bic:.4g}) is not better than a "
                            f"Lambertian REFF = A per band (RMSE {l_rmse:.4g}, BIC {l_bic:.4g}): "
                            "the data do not support the extra parameters"))
    else:
        D.append(Diagnostic("vs_lambert", "info",
                            f"RMSE{which} {h_rmse:.4g} against {l_rmse:.4g} for a Lambertian fit "
                            f"({h_rmse / l_rmse:.2f}x); BIC {h_bic:.4g} vs {l_bic:.4g}"))
    for f in meas.flags:
        D.append(Diagnostic("data:input", "info", f))
    return D


def _rel_spread(vals):
    """max over bands of (max - min) / mean across rows; NaN-safe, 0 when fewer than 2 rows."""
    ok = np.isfinite(vals)
    if (ok.sum(axis=0) < 2).all():
        return 0.0
    cols = ok.sum(axis=0) >= 2
    v = vals[:, cols]
    mean = np.nanmean(v, 0)
    pos = mean > 0.0            # a band of zeros (or noise around 0) has no relative spread
    if not pos.any():
        return 0.0
    v, mean = v[:, pos], mean[pos]
    rel = (np.nanmax(v, 0) - np.nanmin(v, 0)) / mean
    return float(np.max(rel))


def _repeat_scatter(meas: Measurements, y) -> list:
    """Rows of one physical geometry (i, e, g equal; e.g. nadir at several commanded azimuths)
    should agree to the noise; compare their spread with that of truly identical rows."""
    groups = meas.repeat_groups()
    if not groups:
        return []
    exact, geo = [], []
    for gr in groups:
        key = np.round(np.stack([meas.i_deg[gr], meas.e_deg[gr], meas.psi_deg[gr]], 1), 3)
        _, inv = np.unique(key, axis=0, return_inverse=True)
        inv = np.asarray(inv).reshape(-1)
        if inv.max() == 0:
            exact.append(_rel_spread(y[gr]))
            continue
        geo.append(_rel_spread(y[gr]))
        for u in np.unique(inv):
            sub = gr[inv == u]
            if sub.size >= 2:
                exact.append(_rel_spread(y[sub]))
    if geo and max(geo) > 0.005:
        rep = f" (identical repeat rows agree to {max(exact):.1%})" if exact else ""
        return [Diagnostic("data:repeat_scatter", "warning" if max(geo) > 0.05 else "info",
                           "views of the same geometry (e.g. nadir at different commanded azimuths) "
                           f"differ by up to {max(geo):.1%}{rep}: this is scatter the model cannot "
                           "follow (footprint heterogeneity or instrument effects) and sets a floor "
                           "under the RMSE")]
    allv = exact + geo
    return [Diagnostic("data:repeat_scatter", "info",
                       f"repeated measurements agree to {max(allv):.1%} (a noise estimate)")]


def _linear_sigma(J, s2):
    """1-sigma per column of J (s2 (J^T J)^-1, SVD pseudo-inverse); inf along a null direction."""
    U, sv, Vt = np.linalg.svd(J, full_matrices=False)
    tol = sv.max() * max(J.shape) * np.finfo(float).eps * 1e3 if sv.size else 0.0
    good = sv > tol
    var = (Vt.T ** 2) @ np.where(good, 1.0 / np.where(good, sv, 1.0) ** 2, 0.0) * s2
    for j in np.flatnonzero(~good):
        var[np.abs(Vt[j]) > 1e-3] = np.inf
    return np.sqrt(var)


def _incidence_information(meas: Measurements, res: FitResult) -> list:
    """What the extra incidence angles constrain: the linearised 1-sigma of every shared shape
    parameter from all the data against the data of each incidence alone (same Jacobian at the
    optimum, its rows of that incidence; inf = not constrained by that incidence alone)."""
    info = res.extra.get("jac_info")
    if info is None:
        return []
    J, free_idx, s2 = info
    names = [res.names[k] for k in free_idx]
    shape = [j for j, n in enumerate(names) if not n.endswith("]")]
    if not shape:
        return []
    row_inc = np.broadcast_to(np.round(meas.i_deg, 3)[:, None], res.used.shape)[res.used]
    incs = sorted(set(row_inc.tolist()))
    all_sd = _linear_sigma(J, s2)
    per = {}
    for ic in incs:
        rows = row_inc == ic
        cols = np.flatnonzero(np.abs(J[rows]).sum(axis=0) > 0)   # the parameters these rows touch
        sd = np.full(len(names), np.inf)
        if rows.sum() > cols.size:
            sd[cols] = _linear_sigma(J[rows][:, cols], s2)
        per[ic] = sd
    def f(v):
        return "inf" if not np.isfinite(v) else f"{v:.3g}"
    parts, better = [], []
    for j in shape:
        alone = " / ".join(f(per[ic][j]) for ic in incs)
        best1 = min(per[ic][j] for ic in incs)
        gain = ""
        if np.isfinite(all_sd[j]) and all_sd[j] < best1:
            better.append(names[j])
            gain = f", {best1 / all_sd[j]:.2g}x narrower than the best single incidence" if np.isfinite(best1) \
                else ", constrained only by the combination"
        parts.append(f"{names[j]} {f(all_sd[j])} ({alone}{gain})")
    msg = (f"{len(incs)} incidence angles ({', '.join(f'{ic:g}' for ic in incs)} deg): 1-sigma of the shape "
           f"parameters from all of them (and from each incidence alone): {'; '.join(parts)}")
    return [Diagnostic("incidence_information", "info", msg, tuple(better))]


#: A start whose misfit is within this factor of the best is a competing optimum when its
#: parameters are far from the best's (SECOND_OPTIMUM_SEPARATION).
SECOND_OPTIMUM_COST = 1.01
#: "Far": more than max(3 sigma, this fraction of the allowed range) in some parameter.
SECOND_OPTIMUM_SEPARATION = 0.05


def _second_optimum(res: FitResult, starts_ok, near) -> list:
    """Starts within SECOND_OPTIMUM_COST (1%) of the best misfit but far from it in parameters
    (beyond those that reach the same misfit, `non_unique`) are a real ambiguity: the data cannot
    choose between the two; report the closest in misfit with both parameter sets."""
    names = res.names
    best_s = min(starts_ok, key=lambda s: s["cost"])
    best = best_s["cost"]
    near_ids = {s["start"] for s in near}
    cands = sorted((s for s in starts_ok if s["start"] not in near_ids
                    and s["cost"] <= best * SECOND_OPTIMUM_COST + 1e-12), key=lambda s: s["cost"])
    for s in cands:
        far = []
        for k, n in enumerate(names):
            lo, hi = res.bounds[k]
            sd = res.sigma[k] if np.isfinite(res.sigma[k]) else 0.0
            if abs(s["values"][n] - best_s["values"][n]) > max(3.0 * sd, SECOND_OPTIMUM_SEPARATION * (hi - lo)):
                far.append(n)
        if far:
            pairs = ", ".join(f"{n} {_fmt(best_s['values'][n])} vs {_fmt(s['values'][n])}" for n in far)
            return [Diagnostic("second_optimum", "warning",
                               f"a second optimum: start {s['start'] + 1} reaches {s['cost'] / max(best, 1e-300):.5g}x "
                               f"the best misfit (within {SECOND_OPTIMUM_COST - 1:.0%}) with {pairs} (best vs "
                               "second): the data hardly prefer one; quote both or constrain the "
                               "parameters (more geometries, --fix, --bound)", tuple(far))]
    return []


def _psi_offset_stability(res: FitResult, at_bound, starts_ok) -> list:
    """The azimuth offset is a nuisance parameter that can absorb misfit the model cannot follow:
    warn when it sits at its bound, or when starts of nearly the same misfit (NEAR_BEST_COST) end
    at offsets further apart than max(2 sigma, 1 deg)."""
    names = res.names
    k = names.index("psi_offset_deg")
    off = float(res.values[k])
    lo, hi = res.bounds[k]
    why = ("the offset then absorbs misfit the model cannot follow (asymmetric data, a missing term) "
           "instead of measuring an alignment, and the other parameters move with it; fit it only "
           "for a known misalignment, compare with --fix psi_offset_deg=0, see docs/fitting.md")
    D = []
    if at_bound[k]:
        D.append(Diagnostic("psi_offset_at_bound", "warning",
                            f"the azimuth offset {off:.3g} deg sits at its bound ([{lo:g}, {hi:g}] deg): "
                            + why, ("psi_offset_deg",)))
    if len(starts_ok) >= 2:
        best = min(s["cost"] for s in starts_ok)
        near = [s for s in starts_ok if s["cost"] <= best * NEAR_BEST_COST + 1e-12]
        offs = [float(s["values"]["psi_offset_deg"]) for s in near]
        sd = float(res.sigma[k]) if np.isfinite(res.sigma[k]) else 0.0
        if offs and max(offs) - min(offs) > max(2.0 * sd, 1.0):
            D.append(Diagnostic("psi_offset_unstable", "warning",
                                f"{len(near)} starts within {NEAR_BEST_COST - 1:.0%} of the best misfit end at "
                                f"azimuth offsets from {min(offs):.3g} to {max(offs):.3g} deg (best {off:.3g}): "
                                + why, ("psi_offset_deg",)))
    return D


def _duplicates(meas: Measurements) -> list:
    """Rows that copy an earlier row exactly count twice in the fit and shrink every sigma."""
    dup = meas.duplicate_rows()
    if not dup:
        return []
    lines = meas.lines if meas.lines is not None else np.arange(meas.n_geometries)
    pairs = ", ".join(f"{int(lines[a])} = {int(lines[b])}" for a, b in dup[:8])
    return [Diagnostic("data:duplicate_rows", "warning",
                       f"{len(dup)} row(s) repeat an earlier row exactly (same geometry and values; lines "
                       f"{pairs}{', ...' if len(dup) > 8 else ''}): a copied row counts twice, so every "
                       "parameter's sigma shrinks as if the data were more; remove the copies (true "
                       "repeat measurements differ by their noise)")]


def _asymmetry(meas: Measurements, y, names) -> list:
    """Mirror azimuths (psi and 360 - psi) share i, e and g, so the model (smooth, or rough with
    psi folded) predicts equal values there; report how far the data are from that."""
    if not (meas.e_deg > 0).any():
        return []
    asym = []
    for k in range(meas.n_geometries):
        if meas.e_deg[k] <= 0 or meas.psi_deg[k] in (0.0, 180.0) or not np.isfinite(y[k]).any():
            continue
        mirror = np.flatnonzero((np.abs(meas.i_deg - meas.i_deg[k]) < 1e-6)
                                & (np.abs(meas.e_deg - meas.e_deg[k]) < 1e-6)
                                & (np.abs((meas.psi_deg + meas.psi_deg[k]) % 360.0) < 1e-6))
        for m_ in mirror:
            if m_ > k and np.isfinite(y[m_]).any():
                # bands where both values exist and their mean is positive (a band of zeros has no
                # relative difference)
                both = np.isfinite(y[k]) & np.isfinite(y[m_]) & (y[k] + y[m_] > 0)
                if both.any():
                    asym.append(float(np.mean(np.abs(y[k, both] - y[m_, both])
                                              / (0.5 * (y[k, both] + y[m_, both])))))
    if not asym or max(asym) <= 0.03:
        return []
    peaks = []
    for ev in np.unique(meas.e_deg[meas.e_deg > 0]):
        rows = np.flatnonzero((meas.e_deg == ev) & np.isfinite(y).any(axis=1))
        if rows.size:
            kmax = rows[np.argmax([np.nanmean(y[r_]) for r_ in rows])]
            peaks.append(f"e={ev:g}: psi={meas.psi_deg[kmax]:g}")
    off = ("; an azimuth offset is fitted" if "psi_offset_deg" in names else
           "; consider fitting an azimuth offset (azimuth_offset=True, --azimuth-offset)")
    return [Diagnostic("data:azimuth_asymmetry", "warning",
                       f"values at mirror azimuths (psi and 360 - psi, same i, e, g) differ by up to "
                       f"{max(asym):.1%} (mean {np.mean(asym):.1%}): the data are not symmetric about "
                       "the principal plane, so the effective source azimuth or the sample's level "
                       f"differ from nominal; brightest views at {', '.join(peaks)}" + off)]
