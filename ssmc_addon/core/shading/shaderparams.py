"""Bpy-free half of the shader builder: settings, band values, program inputs, term flags and
pruning (used by blender/materials.py, and by tests and benchmarks without Blender).

``input_values(params, bands3, to_sun)`` gives every shading-program input in physical units;
``flags_and_pruning(...)`` decides which terms the program is compiled with and why the others
were left out (with the bound on the error that causes; see ``pruning_bounds``);
``program_for(flags)`` compiles nodes/groups/hapke_shepard.ssmc with those flags (cached).
"""
from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ...errors import SSMCInputError
from ..physics import paramspec
from ..files import paths
from ..physics.hfunc import H_METHODS
from .shaderexpr import Program, load_program

PROGRAM_FILE = paths.NODES_DIR / "groups" / "hapke_shepard.ssmc"
METHODS = ("svm", "osl", "lut")
H_FUNCTIONS = H_METHODS                 # core.physics.hfunc declares the names
PHASES = paramspec.choices("phase")     # core.physics.paramspec declares the phase functions
#: material parameter -> the program input that carries it (core.physics.paramspec.ParamSpec.shader_input;
#: per band -> a `band` input, scalar -> a `float` input; tests/core/test_structure_paramspec.py)
PARAM_INPUTS = {s.name: s.shader_input for s in paramspec.PARAMS.values() if s.shader_input}
TERMS = ("total", "diffuse", "specular", "thermal", "sky")
#: what multiplies the sky term E_sky q(mu): "ao" Cycles' ambient occlusion (noisy, ~8% low on a
#: 60 deg slope) or "dem" the terrain's sky-view factor V_d (core.terrain.skyview), read by an Attribute
#: node from the mesh's POINT attribute SKY_VIEW_ATTRIBUTE (blender.render writes it)
from ..render.rendermethods import SHADER_SKY_VIEW, SKY_VIEWS  # noqa: E402  (the registry's)
SKY_VIEW_ATTRIBUTE = "ssmc_sky_view"


# ---- settings and bands -----------------------------------------------------------------------
@dataclass(frozen=True)
class ShaderSettings:
    """How materials are built. ``prune_tol``: a term is left out when its largest possible
    radiance in this scene is at most ``prune_tol * J / pi`` in every band (J/pi = radiance of a
    white Lambertian surface facing the sun); 0 keeps every term that is not exactly zero.
    ``term`` wires a single term to the closures (tests, diagnostics); "total" = Eq. 2.
    ``force_rebuild`` rebuilds a shared node group even when it is already current.
    ``lut_tol``: method "lut" (sensor-view table, core/shading/shaderlut.py) is used only when the table's
    measured interpolation error is at most this (relative); otherwise the analytic SVM group."""
    method: str = "svm"
    h_function: str = "exact"
    prune_tol: float = 0.0
    sky: bool = False
    term: str = "total"
    ao_samples: int = 16
    force_rebuild: bool = False
    lut_tol: float = 1e-3
    sky_view: str = SHADER_SKY_VIEW

    def __post_init__(self):
        if self.method not in METHODS:
            raise SSMCInputError(f"shader method {self.method!r} is not one of {METHODS}", field="shader_method")
        if self.h_function not in H_FUNCTIONS:
            raise SSMCInputError(f"H function {self.h_function!r} is not one of {H_FUNCTIONS}", field="h_function")
        if not (self.prune_tol >= 0.0 and math.isfinite(self.prune_tol)):
            raise SSMCInputError(f"prune tolerance {self.prune_tol!r} must be finite and >= 0", field="prune_tolerance")
        if not (self.lut_tol > 0.0 and math.isfinite(self.lut_tol)):
            raise SSMCInputError(f"table tolerance {self.lut_tol!r} must be finite and > 0", field="lut_tolerance")
        if self.sky_view not in SKY_VIEWS:
            raise SSMCInputError(f"sky view {self.sky_view!r} is not one of {SKY_VIEWS}", field="sky_view")
        if self.term not in TERMS:
            raise SSMCInputError(f"term {self.term!r} is not one of {TERMS}", field="term")

    @classmethod
    def from_any(cls, s) -> "ShaderSettings":
        if s is None:
            return cls()
        if isinstance(s, cls):
            return s
        if isinstance(s, dict):
            d = dict(s)
            if "prune_tolerance" in d:
                d["prune_tol"] = d.pop("prune_tolerance")
            if "shader_method" in d:
                d["method"] = d.pop("shader_method")
            if "lut_tolerance" in d:
                d["lut_tol"] = d.pop("lut_tolerance")
            return cls(**d)
        # scene.ssmc PropertyGroup (blender/props.py)
        return cls(method=str(s.shader_method).lower(), h_function=str(s.h_function),
                   prune_tol=float(s.prune_tolerance), sky=bool(getattr(s, "sky_term", False)),
                   ao_samples=int(getattr(s, "ao_samples", 16)),
                   lut_tol=float(getattr(s, "lut_tolerance", 1e-3)))


@dataclass(frozen=True)
class Bands3:
    """Three bands rendered in one Cycles pass (R, G, B)."""
    j: tuple = (1.0, 1.0, 1.0)                 # direct-sun irradiance, W m^-2 um^-1 (normal to beam)
    e_sky: tuple = (0.0, 0.0, 0.0)             # sky irradiance on a horizontal plane, W m^-2 um^-1
    wavelength_um: tuple = (0.65, 0.55, 0.45)  # band centres, um (thermal term)
    temperature_k: Any = None                  # surface temperature, K (None: the entry's)
    names: tuple = ("R", "G", "B")

    @classmethod
    def from_any(cls, b) -> "Bands3":
        if isinstance(b, cls):
            return b
        if b is None:
            return cls()
        get = (lambda k, d=None: b.get(k, d)) if isinstance(b, dict) else (lambda k, d=None: getattr(b, k, d))
        j = get("j", get("irradiance", None))
        if j is None:
            raise SSMCInputError("bands3 needs the direct irradiance 'j' (W m^-2 um^-1) per channel", field="j")
        kw = dict(j=_vec3(j, "j"), e_sky=_vec3(get("e_sky", get("sky", (0.0, 0.0, 0.0))), "e_sky"),
                  wavelength_um=_vec3(get("wavelength_um", (0.65, 0.55, 0.45)), "wavelength_um"),
                  temperature_k=get("temperature_k", None))
        names = get("names", None)
        if names is not None:
            kw["names"] = tuple(str(n) for n in names)
        return cls(**kw)


def _vec3(v, name) -> tuple:
    a = np.asarray(v, dtype=float).reshape(-1)
    if a.size == 1:
        a = np.repeat(a, 3)
    if a.size != 3 or not np.all(np.isfinite(a)):
        raise SSMCInputError(f"needs 3 finite values (one per channel), got {v!r}", field=name)
    return tuple(float(x) for x in a)


def sun_lamp_color_strength(bands3) -> tuple:
    """Sun lamp colour and strength delivering J per channel (Cycles: irradiance = strength x colour)."""
    j = np.asarray(Bands3.from_any(bands3).j, float)
    m = float(j.max())
    if m <= 0:
        return (1.0, 1.0, 1.0), 0.0
    return tuple(float(x) for x in j / m), m


# ---- build report -----------------------------------------------------------------------------
@dataclass
class PrunedTerm:
    term: str
    bound: tuple          # largest radiance the term can add, per band, W m^-2 sr^-1 um^-1
    bound_rel: float      # max over bands of bound / (J/pi)
    reason: str
    by_tolerance: bool = False   # True: left out because bound <= prune_tol; False: exactly zero


@dataclass
class BuildReport:
    material: str
    method: str
    h_function: str
    group: str | None = None
    terms: list = field(default_factory=list)       # terms built
    pruned: list = field(default_factory=list)      # PrunedTerm
    node_count: int = 0
    flags: dict = field(default_factory=dict)
    notes: list = field(default_factory=list)
    table_size: tuple | None = None       # method "lut": (width, height) texels of the table
    table_error: float | None = None      # method "lut": measured interpolation error (relative)

    @property
    def error_bound(self) -> tuple:
        """Sum of the pruned terms' bounds per band (W m^-2 sr^-1 um^-1)."""
        tot = np.zeros(3)
        for p in self.pruned:
            tot += np.asarray(p.bound, float)
        return tuple(float(x) for x in tot)

    def summary(self) -> str:
        s = (f"{self.material}: {self.method.upper()} H={self.h_function} terms={'+'.join(self.terms)} "
             f"nodes={self.node_count}")
        if self.table_size:
            s += (f"; table {self.table_size[0]}x{self.table_size[1]}, interpolation error <= "
                  f"{self.table_error:.2g} (relative, i, e <= 88 deg)")
        for n in self.notes:
            s += f"; {n}"
        if self.pruned:
            s += "; left out " + ", ".join(f"{p.term} (<= {p.bound_rel:.2g} J/pi: {p.reason})" for p in self.pruned)
        return s


# ---- parameters -------------------------------------------------------------------------------
def _band_array(params, name, default=None):
    v = getattr(params, name, None)
    if v is None:
        return None if default is None else np.full(3, float(default))
    a = np.asarray(v, dtype=float).reshape(-1)
    if a.size == 1:
        a = np.repeat(a, 3)
    if a.size != 3:
        raise SSMCInputError(f"needs 3 bands (one per RGB channel) for a Cycles pass, got {a.size}", field=name)
    return a


def _scalar(params, name, default=None):
    v = getattr(params, name, None)
    if v is None:
        return default
    a = np.asarray(v, dtype=float).reshape(-1)
    if a.size > 1 and not np.allclose(a, a[0], rtol=0, atol=0):
        raise SSMCInputError(f"varies across bands ({a.tolist()}); the shader takes one value per material",
                             field=name)
    return float(a[0])


def _theta_bar_deg(params) -> float:
    """The one mean slope (deg) the shading program holds: theta_bar_deg, or, for a material with a
    mean slope per band (theta_bar_band_deg, an entry learned from an image), that table's value
    where it is the same in every shaded band (one band rendered, or equal values); a table that
    varies across the bands is refused naming the field (no value would be right for all three)."""
    if getattr(params, "theta_bar_band_deg", None) is not None:
        return _scalar(params, "theta_bar_band_deg", 0.0) or 0.0
    return _scalar(params, "theta_bar_deg", 0.0) or 0.0


def _phase_kind(params) -> str:
    default = paramspec.spec("phase").default
    ph = str(getattr(params, "phase", default) or default).lower()
    if ph not in PHASES:
        raise SSMCInputError(f"phase function {ph!r} not supported by the shader ({', '.join(PHASES)})",
                             field="phase")
    return ph


# values used where `params` (any object with HapkeParams' attributes) lacks one: the program's
# input defaults, except s (0: no specular lobe)
_FALLBACK = {"h": 0.1, "n": 1.5, "s": 0.0, "xi": 0.0, "b": 0.2, "c": 0.0}


def _param_input(params, name, default=None):
    """A material parameter as its program input: one value per channel for a per-band parameter,
    one number for a scalar one (core.physics.paramspec)."""
    return (_band_array if paramspec.spec(name).per_band else _scalar)(params, name, default)


def _b0(params, w):
    b0 = _band_array(params, "b0")
    return np.exp(-w / 2.0) if b0 is None else b0   # paper default b0 = exp(-w/2)


def _temperature(params, bands3):
    t = bands3.temperature_k
    if t is None:
        t = getattr(params, "temperature_k", None)
    if t is None:
        return None
    a = np.asarray(t, float).reshape(-1)
    return np.repeat(a, 3) if a.size == 1 else a


def planck_band_radiance(wavelength_um, temperature_k):
    """B_lambda(T) per channel, W m^-2 sr^-1 um^-1 (core.physics.hapke.planck_radiance)."""
    from ..physics import hapke
    return np.asarray(hapke.planck_radiance(np.asarray(wavelength_um, float), np.asarray(temperature_k, float)),
                      dtype=float).reshape(3)


def input_values(params, bands3, to_sun_world, settings=None) -> dict:
    """Values of the shading program's inputs for these params / bands / sun (all physical).
    With ``settings.sky`` and a nonzero sky irradiance the sky polynomial is fitted too."""
    bands3 = Bands3.from_any(bands3)
    settings = ShaderSettings.from_any(settings)
    w = _band_array(params, "w")
    if w is None:
        raise SSMCInputError("HapkeParams has no w", field="w")
    gam = np.sqrt(np.clip(1.0 - w, 0.0, 1.0))
    I = PARAM_INPUTS
    vals = {
        I["w"]: w, "gam": gam, "r0": (1.0 - gam) / (1.0 + gam), I["b0"]: _b0(params, w),
        I["h"]: _param_input(params, "h", _FALLBACK["h"]),
        I["n"]: _param_input(params, "n", _FALLBACK["n"]),
        I["s"]: _param_input(params, "s", _FALLBACK["s"]) or 0.0,
        "e_sky": np.asarray(bands3.e_sky, float),
    }
    for name in paramspec.phase_params(_phase_kind(params)):   # xi, or b and c
        vals[I[name]] = _param_input(params, name, _FALLBACK[name])
    tb = math.radians(_theta_bar_deg(params))
    if tb > 0:
        vals["chi"] = 1.0 / math.sqrt(1.0 + math.pi * math.tan(tb) ** 2)   # notes §3
        vals["tan_tb"] = math.tan(tb)
        vals["cot_tb"] = 1.0 / math.tan(tb)
    s = vals["s_sm"]
    if str(getattr(params, "specular_norm", "paper")) == "normalised":
        vals["spec_norm_k"] = s * s / (2.0 * math.pi)                       # notes §4
    t = _temperature(params, bands3)
    vals["planck"] = np.zeros(3) if t is None else planck_band_radiance(bands3.wavelength_um, t)
    if settings.h_function == "exact":
        from .shadertables import h_ratio_poly
        coef = h_ratio_poly(w)
        for k in range(coef.shape[0]):
            vals[f"hq_c{k}"] = coef[k]
    if settings.sky and np.any(np.asarray(bands3.e_sky) > 0):
        coef, _err = sky_fit(params, settings.h_function)
        for k in range(SKY_DEGREE + 1):
            vals[f"sky_c{k}"] = coef[k]
    if to_sun_world is not None:
        sun = np.asarray(to_sun_world, float).reshape(3)
        ln = float(np.linalg.norm(sun))
        if not ln > 0 or not math.isfinite(ln):
            raise SSMCInputError(f"sun direction {sun.tolist()} is not a nonzero finite vector", field="to_sun_world")
        vals["sun"] = sun / ln
    return vals


# ---- program and H table ------------------------------------------------------------------------
@functools.lru_cache(maxsize=64)
def _program(flag_items: tuple) -> Program:
    return load_program(PROGRAM_FILE, dict(flag_items))


def program_for(flags: dict) -> Program:
    return _program(tuple(sorted(flags.items())))


# ---- flags and pruning ------------------------------------------------------------------------
def flags_and_pruning(params, bands3, sun, settings: ShaderSettings, vals):
    j = np.asarray(bands3.j, float)
    scale = np.where(j > 0, j / math.pi, 1.0)          # radiance of a white Lambertian facing the sun
    pruned: list[PrunedTerm] = []
    tb = _theta_bar_deg(params)
    s = getattr(params, "s", None)
    t = _temperature(params, bands3)
    masking = str(getattr(params, "specular_masking", "smith"))
    flags = {"H": settings.h_function, "PHASE": _phase_kind(params),
             "SPEC_NORM": "normalised" if str(getattr(params, "specular_norm", "paper")) == "normalised" else "paper",
             "OPPOSITION": bool(np.any(vals["b0"] != 0)) and vals["h"] > 0, "ROUGH": tb > 0,
             "MASKING": masking,
             "SPECULAR": s is not None and not (float(s) == 0.0 and masking == "smith"),
             "THERMAL": t is not None and bool(np.any(vals["planck"] > 0)),
             "SKY": bool(settings.sky and np.any(np.asarray(bands3.e_sky) > 0)),
             "AO_SAMPLES": int(settings.ao_samples), "SKY_VIEW": settings.sky_view}
    if not flags["OPPOSITION"]:
        pruned.append(PrunedTerm("opposition", (0.0, 0.0, 0.0), 0.0, "b0 = 0 or h = 0: exactly zero"))
    if not flags["ROUGH"]:
        pruned.append(PrunedTerm("roughness", (0.0, 0.0, 0.0), 0.0, "theta_bar = 0: the smooth model is exact"))
    if t is None:
        pruned.append(PrunedTerm("thermal", (0.0, 0.0, 0.0), 0.0, "no temperature"))
    if s is not None and not flags["SPECULAR"]:
        pruned.append(PrunedTerm("specular", (0.0, 0.0, 0.0), 0.0,
                                 "s = 0 with Smith masking: no slope density, exactly zero (core)"))
    if settings.prune_tol > 0:
        for term, bound, reason in term_bounds(params, bands3, vals, flags, settings):
            rel = float(np.max(np.asarray(bound) / scale))
            if rel <= settings.prune_tol:
                flags[{"opposition": "OPPOSITION", "roughness": "ROUGH", "specular": "SPECULAR",
                       "thermal": "THERMAL"}[term]] = False
                pruned.append(PrunedTerm(term, tuple(float(b) for b in bound), rel, reason, True))
    return flags, pruned


def terms_of(flags) -> list:
    out = ["diffuse"]
    for k, name in (("OPPOSITION", "opposition"), ("ROUGH", "roughness"), ("SPECULAR", "specular"),
                    ("THERMAL", "thermal"), ("SKY", "sky")):
        if flags.get(k):
            out.append(name)
    return out




# ---- sky term ---------------------------------------------------------------------------------
SKY_DEGREE = 6
SKY_NODES = 41


@functools.lru_cache(maxsize=256)
def _sky_fit_cached(params, h_function):
    from ..render.bandkernel import SKY_TABLE_MAX_ERROR, sky_table
    t = np.linspace(0.0, 1.0, SKY_NODES)
    tt = np.linspace(0.0, 1.0, 201)
    # uniform sky radiance L = E_sky / pi: I = r_hd(mu) L = E_sky q(mu), q = r_hd / pi (paper §4.2),
    # from the core's sky table (one definition of q: its quadrature refined until it meets
    # bandkernel.SKY_QUADRATURE_TOL; a fixed 64 x 64 rule was 2.6 % off for the glint entry 903)
    tab = sky_table(params, h_function)
    q, qt = tab(t * t), tab(tt * tt)
    A = np.vander(t, SKY_DEGREE + 1, increasing=True)
    coef, *_ = np.linalg.lstsq(A, q, rcond=None)           # (degree+1, nb)
    qf = np.vander(tt, SKY_DEGREE + 1, increasing=True) @ coef
    # against the table, plus the table's own error: interpolation (stated) + quadrature (estimated)
    own = SKY_TABLE_MAX_ERROR * np.max(np.abs(qt), axis=0) + np.asarray(tab.quadrature["error_estimate"])
    err = float(np.max(np.max(np.abs(qf - qt), axis=0) + own))
    return coef, err


def sky_fit(params, h_function="exact"):
    """Polynomial q(mu) ~ sum_k c_k mu^(k/2), q = r_hd(mu)/pi (core.render.bandkernel.sky_table:
    the quadrature of core.physics.hapke.hemispherical_directional_r refined until it meets
    bandkernel.SKY_QUADRATURE_TOL), least squares on SKY_NODES nodes in sqrt(mu). Returns
    (coef (SKY_DEGREE+1, 3), bound on |error| of q: the largest difference from the table on a
    201-point check grid plus the table's interpolation bound and quadrature error estimate).
    I_sky = E_sky q(mu) for a uniform, unoccluded sky."""
    return _sky_fit_cached(params, h_function)


# ---- pruning bounds -----------------------------------------------------------------------------
#: Geometry grid over which term bounds are taken (degrees): i, e in 0..89, psi 0..180.
BOUND_GRID_I = tuple(float(x) for x in list(range(0, 89, 2)) + [89.0])
BOUND_GRID_PSI = tuple(float(x) for x in range(0, 181, 10))


@functools.lru_cache(maxsize=1)
def _bound_geometry():
    from ..physics.geometry import geometry_from_angles
    I, E, P = np.meshgrid(BOUND_GRID_I, BOUND_GRID_I, BOUND_GRID_PSI, indexing="ij")
    return geometry_from_angles(I.ravel(), E.ravel(), P.ravel())


def term_bounds(params, bands3, vals, flags, settings):
    """[(term, bound per band in W m^-2 sr^-1 um^-1, how)] for every term that is on in ``flags``
    and could be left out: the largest radiance the term adds over the geometry grid (i, e in
    0-89 deg, psi 0-180 deg; peaks at g = 0 and the mirror geometry are grid points), or the
    closed form where there is one (thermal: gamma H(1) B is the max since H increases with mu)."""
    from ..physics import hapke
    from ..physics.hfunc import H
    bands3 = Bands3.from_any(bands3)
    j = np.asarray(bands3.j, float)
    hf = settings.h_function
    out = []
    geom = _bound_geometry()
    mu0 = np.asarray(geom.mu0)[..., None]
    if flags.get("THERMAL"):
        gam = np.sqrt(np.clip(1.0 - np.asarray(params.w, float), 0, 1))
        bound = gam * H(1.0, np.asarray(params.w, float), hf) * vals["planck"]
        out.append(("thermal", bound, "gamma H(1) B_lambda(T): closed-form maximum"))
    if flags.get("SPECULAR"):
        fs = hapke.specular_brdf(params, geom)
        bound = np.max(j * mu0 * fs, axis=0)
        out.append(("specular", bound, "max of J mu0 f_spec on the geometry grid"))
    if flags.get("OPPOSITION"):
        full = hapke.diffuse_brdf(params, geom, hf)
        noop = hapke.diffuse_brdf(params.replace(h=0.0), geom, hf)
        bound = np.max(j * mu0 * np.abs(full - noop), axis=0)
        out.append(("opposition", bound, "max of J mu0 |f_d - f_d(B = 0)| on the geometry grid"))
    if flags.get("ROUGH"):
        full = hapke.diffuse_brdf(params, geom, hf) + hapke.specular_brdf(params, geom)
        smooth_p = params.replace(theta_bar_deg=0.0, theta_bar_band_deg=None)
        smooth = hapke.diffuse_brdf(smooth_p, geom, hf) + hapke.specular_brdf(smooth_p, geom)
        bound = np.max(j * mu0 * np.abs(full - smooth), axis=0)
        out.append(("roughness", bound, "max of J mu0 |f(theta_bar) - f(0)| on the geometry grid"))
    return out
