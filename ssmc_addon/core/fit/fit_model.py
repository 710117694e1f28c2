"""What a fit fits (bpy-free): the settings, the free-parameter layout, the forward model and the
result.

- the settings (`FitSettings`) with the allowed ranges and start ranges of every fitted parameter
  (`DEFAULT_BOUNDS`, `START_RANGES`, `PARAM_UNITS`, from `core.physics.paramspec`);
- the layout of the free parameters (w per band, b0 per band or shared, the shared shape
  parameters in the order of core.physics.paramspec, the instrument's azimuth offset) and the plain
  parameter dict of a point (`_layout`, `_params_dict`);
- the forward model REFF(i, e, psi; params) (`_Model`: `core.render.bandkernel`'s evaluation of paper
  Eq. 2 with cached factors and the exact H at the used fine-table nodes only);
- the result (`FitResult`) and its diagnostics' record (`Diagnostic`).

The optimiser driver is `core.fit.fitting` (`fit`); the plain-words diagnostics `core.fit.fit_diagnostics`.
See docs/fitting.md.
"""
from __future__ import annotations

import copy
import dataclasses
import functools
import math
import types
from dataclasses import asdict, dataclass, field

import numpy as np

from ...errors import SSMCInputError
from ..render import bandkernel
from ..physics import hapke, hfunc, paramspec
from ..physics.hfunc import H_METHODS

H_FUNCTIONS = H_METHODS                 # core.physics.hfunc declares the names
LOSSES = ("linear", "soft_l1", "huber", "cauchy", "arctan")
PHASES = paramspec.choices("phase")
B0_MODES = ("paper", "shared", "per_band")

# the instrument's azimuth offset: a nuisance parameter of the fit, not a material parameter
PSI_OFFSET = paramspec.FitSpec((-60.0, 60.0), (-20.0, 20.0))
# Allowed range of each parameter in a fit (core.physics.paramspec FitSpec.bounds): physical bounds of the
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
    shared = []   # in the order of core.physics.paramspec: b0, h, xi | b, c, theta_bar_deg, n, s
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
    """REFF(i, e, psi; params) for all geometries x bands: `core.render.bandkernel`'s evaluation of paper
    Eq. 2 (equal to `core.physics.hapke.evaluate` to rounding, tests/core/test_bandkernel.py) with two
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
        from ..physics import geometry as _geometry, params as _params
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
        """The material of `d`'s shape for bandkernel._factors. Validated (core.physics.params) once per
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
    from ..physics import hfunc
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



def _kind(name: str) -> str:
    """The parameter a free-parameter name belongs to: "w[450nm]" -> "w"."""
    return name.split("[", 1)[0]
