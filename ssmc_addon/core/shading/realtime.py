"""Real-time mapping of SSMC materials (paper Section 4): OpenGL / Phong and Principled parameters.

bpy-free. Everything here is per band (last axis), in the core's units (docs/architecture.md):
reflectances r in sr^-1 (radiance per unit collimated irradiance J, notes §1), radiance in
W m^-2 sr^-1 um^-1 when J is in W m^-2 um^-1.

What the paper's OpenGL equation (Eq. 3) becomes here, with J_d = J_s = J the sun's irradiance
on a plane facing it and J_a = E_sky the sky irradiance on a horizontal plane:

    r_phong(i, e, g) = rho_d max(l.n, 0) + rho_s [max(h.n, 0)]^zeta          (Eq. 3 / J, sr^-1)
    ambient radiance = rho_a E_sky

``h.n = cos theta`` is the cosine of the specular facet's tilt (the half vector of sun and view;
notes §4), the same theta as Shepard's P(theta) -- so Eq. 4.3-1 maps s to zeta directly. This is
the Blinn form of the specular term that OpenGL's fixed-function pipeline and VRML use.

Three parameter sets per band:

- ``mapped`` (paper Sec. 4.2-4.4): rho_d = r_d(i_ref, e_ref, psi_ref) / mu0_ref (Eq. 4.4-1 over
  max(l.n, 0)); rho_s = r_s at the sun's mirror geometry (i = e = i_ref, psi = 180 deg, theta = 0,
  so rho_s = R(j = i_ref) P(0) / (4 mu) with the core's masking: Eq. 4.3-2/4.3-3); zeta = s / 0.34
  (Eq. 4.3-1); rho_a = r_hd(mu_ref) / pi (Sec. 4.2: hemispherical-directional reflectance; the
  1/pi turns a uniform sky of irradiance E_sky into its radiance E_sky / pi), by `r_hd`: rules
  centred on each lobe, refined until they agree to RHD_RTOL = 1e-6 (error stated as
  ``rho_a_abs_err``, sr^-1).
- ``phong_fit``: rho_d, rho_s >= 0 per band and one zeta in ``ZETA_RANGE`` (OpenGL's
  GL_SHININESS range) fitted by least squares to the Hapke-Shepard r over ``geometry_set()``.
- ``principled``: a Lambertian base colour plus a GGX specular lobe with the entry's Fresnel
  (Blender's Principled BSDF: base colour, roughness, IOR, specular IOR level), fitted the same
  way. Model: r = mu0 base / pi + 2 level D_GGX(theta; alpha = roughness^2) G1(mu0) G1(mu)
  F(g/2; n) / (4 mu) (Walter et al. 2007, Eqs. 20, 33-34); level 0.5 leaves F as the IOR gives
  it (Blender's convention). Blender's energy-conserving layering (diffuse scaled by one minus
  the specular albedo) and multiple-scattering GGX are not modelled: the rendered difference is
  measured (benchmarks/bench_realtime.py).

Errors (``errors``): relative RMS difference sqrt(mean (r_model - r_hs)^2) / sqrt(mean r_hs^2)
and relative bias mean(r_model - r_hs) / mean(r_hs), per band, over the whole set ("overall"),
the hot spot (g < ``HOT_SPOT_DEG``) and the grazing region (i or e >= ``GRAZING_DEG``).

The gamma step (Eq. 4.1-2 linearised, Eqs. 4.1-3 to 4.1-7): ``gamma_step`` and
``colour_parameters``. The Eq. 4.3-1 claim: ``eq431_claim``.
"""
from __future__ import annotations

import dataclasses
import functools
import math

import numpy as np

from ...errors import SSMCInputError
from ..physics import hapke
from ..physics.geometry import MU_MIN, Geometry, geometry_from_angles, horizon_guard
from ..physics.params import HapkeParams

#: The geometry set of every fit and error (degrees): i, e on 0..80 step 5, psi on 0..180 step 15.
GEOMETRY_STEP_DEG = 5.0
GEOMETRY_MAX_DEG = 80.0
PSI_STEP_DEG = 15.0
HOT_SPOT_DEG = 10.0          # hot-spot region: phase angle g < 10 deg (issue #17)
#: 55 geometries of the set have g = 10 deg exactly (i = 0, e = 10; e = i +- 10, psi = 0; ...),
#: computed as 10 -+ 7e-15 deg depending on the numpy build: they are outside the hot spot on
#: every series (g < HOT_SPOT_DEG - REGION_SLACK_DEG), so both series count 129, not 137 or 138.
REGION_SLACK_DEG = 1e-9
GRAZING_DEG = 70.0           # grazing region: i >= 70 or e >= 70 deg
REGIONS = ("overall", "hot_spot", "grazing")
#: Shininess range of the fit: OpenGL's GL_SHININESS accepts [0, 128] (OpenGL 1.x spec, glMaterial).
ZETA_RANGE = (1.0, 128.0)
#: Principled roughness range of the fit (alpha = roughness^2; below 0.05 the GGX peak is
#: narrower than the 5-degree geometry grid resolves).
ROUGHNESS_RANGE = (0.05, 1.0)
#: Largest Specular IOR Level of the fit: 0.5 (the plain Fresnel of the IOR) is the most glTF 2.0
#: carries (KHR_materials_specular specularFactor = 2 level <= 1; Blender's exporter clips, measured:
#: 1.0 re-imports as 0.5), so the viewport and the exported world map show the same material.
#: 1e-4 below 0.5: at exactly 0.5 the exporter omits KHR_materials_specular and with it the IOR
#: (KHR_materials_ior is written only beside it), and the file would read back glTF's IOR 1.5.
MAX_SPECULAR_LEVEL = 0.5 - 1e-4
#: Eq. 4.3-1's coefficient: exp(-0.34 zeta tan theta) ~ cos(theta)^zeta.
EQ431_COEFF = 0.34
#: The reference geometry of the mapping (degrees): the paper's measurements had the sun at 45 deg
#: elevation (Sec. 3.2.1); the sensor looks at nadir.
DEFAULT_SUN_I_DEG = 45.0
DEFAULT_VIEW_E_DEG = 0.0
#: Default sensor/monitor gamma of the gamma step: 1/2.2 (display encoding). A scene's [dn] gamma
#: defaults to 1, for which the linearisation is exact.
DEFAULT_GAMMA = 1.0 / 2.2
#: Largest gamma of Eq. 4.1-2 accepted: at gamma = 10 mid-grey (x = 0.5) is already
#: 255 x 0.5^10 = 0.25 DN (a black image; display and sensor gammas are 0.3-3), and far beyond it
#: the colour scale's arithmetic overflows (255 (1 - gamma) at gamma = 1e308 is -inf, the JSON NaN).
MAX_GAMMA = 10.0
#: Narrowest radiance range (W m^-2 sr^-1 um^-1) the gamma step scales to 0-255: below it a
#: surface counts as black (far below any sensor's noise); keeps the slope finite.
MIN_RADIANCE_SPAN = 1e-9
#: Smallest expansion point x_av = (I_av - I_min)/(I_sat - I_min) (the tangent is vertical at 0).
MIN_X_AV = 1e-6


# ============================================================================================
# The geometry set
# ============================================================================================

@dataclasses.dataclass(frozen=True)
class GeometrySet:
    """Sun / view geometries (degrees, flat arrays) with their core Geometry and region masks."""
    i_deg: np.ndarray
    e_deg: np.ndarray
    psi_deg: np.ndarray
    geom: Geometry
    g_deg: np.ndarray
    regions: dict

    @property
    def size(self) -> int:
        return int(self.i_deg.size)

    def describe(self) -> str:
        return (f"i, e = 0..{GEOMETRY_MAX_DEG:g} deg step {GEOMETRY_STEP_DEG:g}, psi = 0..180 deg step "
                f"{PSI_STEP_DEG:g} ({self.size} geometries); hot spot g < {HOT_SPOT_DEG:g} deg "
                f"({int(self.regions['hot_spot'].sum())}), grazing i or e >= {GRAZING_DEG:g} deg "
                f"({int(self.regions['grazing'].sum())})")


@functools.lru_cache(maxsize=1)
def geometry_set() -> GeometrySet:
    """The documented geometry set: a full grid of i, e, psi (module constants)."""
    ang = np.arange(0.0, GEOMETRY_MAX_DEG + 1e-9, GEOMETRY_STEP_DEG)
    psi = np.arange(0.0, 180.0 + 1e-9, PSI_STEP_DEG)
    I, E, P = (a.ravel() for a in np.meshgrid(ang, ang, psi, indexing="ij"))
    geom = geometry_from_angles(I, E, P)
    g_deg = np.degrees(np.asarray(geom.g))
    regions = {"overall": np.ones(I.shape, bool), "hot_spot": g_deg < HOT_SPOT_DEG - REGION_SLACK_DEG,
               "grazing": (I >= GRAZING_DEG) | (E >= GRAZING_DEG)}
    for a in (I, E, P, g_deg, *regions.values()):
        a.setflags(write=False)
    return GeometrySet(I, E, P, geom, g_deg, regions)


def hapke_r(params: HapkeParams, geom: Geometry, h_function: str = "exact") -> np.ndarray:
    """Hapke-Shepard reflected r = r_d + r_s (sr^-1), (..., nb) (paper Eq. 2 without thermal / J)."""
    t = hapke.evaluate(params, geom, h_function=h_function, quantity="r")
    return t.diffuse + t.specular


# ============================================================================================
# The two real-time models
# ============================================================================================

def phong_r(rho_d, rho_s, zeta, geom: Geometry) -> np.ndarray:
    """Eq. 3 divided by J: rho_d max(l.n, 0) + rho_s max(h.n, 0)^zeta (sr^-1), (..., nb).
    rho_d, rho_s (nb,) in sr^-1; zeta >= 0 (one value); 0 where the sun or the viewer is below
    the horizon (as the core, hapke.visible)."""
    mu0 = np.asarray(geom.mu0, dtype=np.float64)[..., None]
    spec = _phong_lobe(geom, zeta)[..., None]
    r = np.asarray(rho_d, float) * mu0 + np.asarray(rho_s, float) * spec
    return np.where(hapke.visible(geom)[..., None], r, 0.0)


def _phong_lobe(geom, zeta):
    return hapke.facet_tilt_cos(geom) ** float(zeta)          # Eq. 3: [max(s.n, 0)]^zeta, s = h


def principled_r(base, level, roughness, ior, geom: Geometry) -> np.ndarray:
    """The Principled model of the module doc (sr^-1), (..., nb): base (nb,) colour in [0, 1],
    level (nb,) Specular IOR Level, roughness (one value), ior (one value >= 1)."""
    mu0 = np.asarray(geom.mu0, dtype=np.float64)[..., None]
    lobe = _ggx_lobe(geom, float(roughness), float(ior))[..., None]
    r = mu0 * np.asarray(base, float) / math.pi + 2.0 * np.asarray(level, float) * lobe
    return np.where(hapke.visible(geom)[..., None], r, 0.0)


def _ggx_lobe(geom, roughness, ior):
    """D G F / (4 mu) (sr^-1 per unit collimated irradiance, i.e. mu0 x BRDF), (...,)."""
    a2 = max(roughness, 1e-4) ** 4                              # alpha = roughness^2 (Blender)
    c = np.clip(hapke.facet_tilt_cos(geom), 1e-9, 1.0)
    t2 = (1.0 - c * c) / (c * c)
    D = a2 / (math.pi * c ** 4 * (a2 + t2) ** 2)               # Walter et al. 2007 Eq. 33 (GGX)

    def g1(m):
        m = np.clip(np.asarray(m, dtype=np.float64), 1e-9, 1.0)
        return 2.0 / (1.0 + np.sqrt(1.0 + a2 * (1.0 - m * m) / (m * m)))   # Walter Eq. 34

    F = hapke.fresnel(np.cos(0.5 * np.asarray(geom.g)), ior)   # notes §4: facet incidence g/2
    mu = np.clip(np.asarray(geom.mu, dtype=np.float64), 1e-9, 1.0)
    return D * g1(geom.mu0) * g1(geom.mu) * F / (4.0 * mu)     # Walter Eq. 20 x mu0


# ============================================================================================
# Fitting: non-negative linear least squares per band, a 1-D search for the lobe's width
# ============================================================================================

def _box_lsq2(A, T, upper):
    """min ||A c_b - T_b||^2 over 0 <= c <= upper for every column b: A (n, 2), T (n, nb).
    Exact for two unknowns: the interior solution if feasible, otherwise the best of the four
    edges (one unknown at a bound, the other clipped to its box). Returns (c (2, nb), ssr)."""
    M = A.T @ A                                   # (2, 2)
    v = A.T @ T                                   # (2, nb)
    tt = np.sum(T * T, axis=0)
    ub = np.asarray(upper, float)

    def ssr(c):
        return tt - 2.0 * np.sum(c * v, axis=0) + np.einsum("ib,ij,jb->b", c, M, c)

    cands = []
    det = M[0, 0] * M[1, 1] - M[0, 1] ** 2
    if det > 1e-300 * max(M[0, 0] * M[1, 1], 1e-300):
        c = np.linalg.solve(M, v)
        feas = np.all((c >= 0.0) & (c <= ub[:, None]), axis=0)
        cands.append((c, np.where(feas, ssr(c), np.inf)))
    for fix in (0, 1):
        free = 1 - fix
        for val in (0.0, ub[fix]):
            if not np.isfinite(val):
                continue
            c = np.empty_like(v)
            c[fix] = val
            c[free] = np.clip((v[free] - M[free, fix] * val) / max(M[free, free], 1e-300), 0.0, ub[free])
            cands.append((c, ssr(c)))
    best_c, best_s = cands[0]
    best_c, best_s = best_c.copy(), best_s.copy()
    for c, sv in cands[1:]:
        better = sv < best_s
        best_c[:, better], best_s[better] = c[:, better], sv[better]
    return best_c, float(np.sum(np.maximum(best_s, 0.0)))


def _fit_two_term(base_col, lobe_of, x_range, target, log_x: bool, upper=(np.inf, np.inf)):
    """target (n, nb) ~ a_b base_col + k_b lobe_of(x), 0 <= (a, k) <= upper per band, one x in
    x_range. Returns (a (nb,), k (nb,), x, ssr). Grid over x (log or linear), then bounded
    refinement (scipy minimize_scalar); the linear part exactly (`_box_lsq2`)."""
    from scipy.optimize import minimize_scalar

    def solve(x):
        return _box_lsq2(np.stack([base_col, lobe_of(x)], axis=1), target, upper)

    lo, hi = x_range
    to_x = (lambda u: math.exp(u)) if log_x else (lambda u: u)
    ulo, uhi = (math.log(lo), math.log(hi)) if log_x else (lo, hi)
    grid = np.linspace(ulo, uhi, 41)
    ssrs = [solve(to_x(u))[1] for u in grid]
    k = int(np.argmin(ssrs))
    a, b = grid[max(k - 1, 0)], grid[min(k + 1, grid.size - 1)]
    if b > a:
        res = minimize_scalar(lambda u: solve(to_x(u))[1], bounds=(a, b), method="bounded",
                              options={"xatol": 1e-4})
        u = float(res.x) if res.fun <= ssrs[k] else float(grid[k])
    else:
        u = float(grid[k])
    coef, ssr = solve(to_x(u))
    return coef[0], coef[1], to_x(u), ssr


def errors(model_r, hs_r, gset: GeometrySet | None = None) -> dict:
    """Error of a model against the Hapke-Shepard r over the regions (module doc), per band:
    {region: {"rms_rel": [...], "bias_rel": [...], "max_abs": [...] (sr^-1), "n": count}}.
    rms_rel / bias_rel are None in a band where the reference is 0 there (a black surface)."""
    gset = gset or geometry_set()
    model_r, hs_r = np.asarray(model_r, float), np.asarray(hs_r, float)
    out = {}
    for name in REGIONS:
        m = gset.regions[name]
        d, ref = model_r[m] - hs_r[m], hs_r[m]
        rms_ref = np.sqrt(np.mean(ref * ref, axis=0))
        mean_ref = np.mean(ref, axis=0)
        ok = rms_ref > 1e-12
        rms = np.sqrt(np.mean(d * d, axis=0)) / np.where(ok, rms_ref, 1.0)
        bias = np.mean(d, axis=0) / np.where(mean_ref > 1e-12, mean_ref, 1.0)
        out[name] = {"rms_rel": [float(v) if k else None for v, k in zip(rms, ok)],
                     "bias_rel": [float(v) if k else None for v, k in zip(bias, mean_ref > 1e-12)],
                     "max_abs": [float(v) for v in np.max(np.abs(d), axis=0)], "n": int(m.sum())}
    return out


# ============================================================================================
# The mapping
# ============================================================================================

@dataclasses.dataclass(frozen=True)
class Reference:
    """The reference sun / view geometry of the mapping (degrees)."""
    sun_i_deg: float = DEFAULT_SUN_I_DEG
    view_e_deg: float = DEFAULT_VIEW_E_DEG
    view_psi_deg: float = 0.0

    def __post_init__(self):
        for name, v, hi in (("sun_i_deg", self.sun_i_deg, 89.0), ("view_e_deg", self.view_e_deg, 89.0)):
            if not (isinstance(v, (int, float)) and math.isfinite(v) and 0.0 <= v <= hi):
                raise SSMCInputError(f"{name} = {v!r} must be in [0, {hi:g}] deg", field=name)
        if not math.isfinite(self.view_psi_deg):
            raise SSMCInputError(f"view_psi_deg = {self.view_psi_deg!r} is not finite", field="view_psi_deg")


def mapped_phong(params: HapkeParams, ref: Reference = Reference(), h_function: str = "exact") -> dict:
    """The paper's linearised OpenGL parameters per band (module doc, Sec. 4.2-4.4), sr^-1."""
    g_ref = geometry_from_angles(np.array([ref.sun_i_deg]), np.array([ref.view_e_deg]), np.array([ref.view_psi_deg]))
    mu0 = float(g_ref.mu0[0])
    rho_d = hapke.diffuse_r(params, g_ref, h_function)[0] / mu0        # Eq. 4.4-1 / max(l.n, 0)
    if params.s is None:
        rho_s, zeta = np.zeros(params.nbands), 0.0
    else:
        g_mir = geometry_from_angles(np.array([ref.sun_i_deg]), np.array([ref.sun_i_deg]), np.array([180.0]))
        rho_s = hapke.specular_r(params, g_mir)[0]                     # Eq. 4.3-2 at theta = 0: R/(4 mu)
        zeta = params.s / EQ431_COEFF                                   # Eq. 4.3-1: s = 0.34 zeta
    mu_ref = math.cos(math.radians(ref.view_e_deg))
    q, q_err = r_hd(params, np.array([mu_ref]), h_function)                                # Sec. 4.2
    return {"rho_a": q[0] / math.pi, "rho_d": rho_d, "rho_s": rho_s, "zeta": float(zeta),
            "rho_a_abs_err": q_err[0] / math.pi}


# --------------------------------------------------------------------------------------------
# r_hd(mu) by a rule that converges on narrow lobes (issue #25 item 20)
# --------------------------------------------------------------------------------------------

#: Relative accuracy of `r_hd` (and so of rho_a and the ambient error): rules are doubled until two
#: successive estimates agree to this in every band.
RHD_RTOL = 1e-6
#: First and largest rule of `r_hd`: nodes per polar and per azimuthal axis of each lobe's sphere.
RHD_N_START = 24
RHD_N_MAX = 768
#: `r_hd` computes a mu below this as 0 (the view on the horizon): r_hd changes by O(mu) there, far
#: below RHD_RTOL, while a subnormal mu (5e-324) overflowed the BRDF's 1 / (mu0 + mu) into NaN.
#: The one guard of the reflectance terms (core.physics.geometry.MU_MIN, `horizon_guard`).
RHD_MU_MIN = MU_MIN


#: Below this grading scale (rad) `_beta_rule` puts the horizon's jump on its split at pi/2.
BETA_EPS_MIN = 1e-15


def _beta_rule(n, eps):
    """2 n nodes and weights (rad) of the beta integral over [0, pi] of `_pole_rule`: split at pi/2 and
    graded towards it on the scale eps = tan(elevation of the pole). The horizon along the great
    circle at beta, alpha_max = pi/2 - atan(cos(beta) / eps), jumps from ~0 to ~pi within
    |beta - pi/2| ~ eps: for a pole near the horizon (eps << 1) a plain Gauss rule in beta converges
    only algebraically there (r_hd of the glint entry 903 at mu = 1e-3 did not reach 1e-6 with 768
    nodes, and at mu = 1e-4 it stopped 5e-6 off its reference with a stated error of 1.1e-7). Each half
    is Gauss-Legendre in s in [0, 1] with |beta - pi/2| = eps sinh(A s), A = asinh((pi/2) / eps) (the
    sinh map for a near-singular point at an end), plain (linear) when eps >= pi/2 or eps <
    BETA_EPS_MIN = 1e-15 (the jump then falls on the split to within eps rad, a part of the
    integral of that order; sinh would overflow for the smallest eps: mu = 5e-324 was drawn)."""
    y, w = np.polynomial.legendre.leggauss(n)
    s, ws = 0.5 * (y + 1.0), 0.5 * w
    half = 0.5 * np.pi
    if eps < BETA_EPS_MIN or eps >= half:
        u, wu = half * s, half * ws
    else:
        a = math.asinh(half / eps)
        u, wu = eps * np.sinh(a * s), ws * eps * a * np.cosh(a * s)
    return np.concatenate([half - u, half + u]), np.concatenate([wu, wu])


def _pole_rule(pole, n):
    """Directions over the upper hemisphere with weights (sr), in polar coordinates (alpha, beta)
    around `pole` (a unit vector in the x-z plane, pole_z >= 0): Gauss-Legendre in beta over
    [0, pi] (x2: the integrands are mirror-symmetric about the x-z plane) and in alpha over
    [0, alpha_max(beta)], the horizon along that great circle, weight sin(alpha). A lobe peaked at
    the pole (a cusp exp(-k alpha) on the sphere) is a smooth function of alpha here, so the rule
    converges fast; the horizon (where the integrand vanishes with mu0) is an end of the alpha
    range; beta by `_beta_rule` (n nodes in all, graded where the horizon jumps). Returns dirs (m, 3)
    and weights (m,)."""
    px, pz = float(pole[0]), float(pole[2])
    t1 = np.array([pz, 0.0, -px]) if pz < 1.0 else np.array([1.0, 0.0, 0.0])   # in the x-z plane, _|_ pole
    if t1[2] > 0.0 or (t1[2] == 0.0 and t1[0] < 0.0):
        t1 = -t1
    t2 = np.array([0.0, 1.0, 0.0])
    beta, wbeta = _beta_rule(max(n // 2, 1), pz / abs(px) if px != 0.0 else math.inf)
    wbeta = 2.0 * wbeta                                                 # x2 for the mirror half
    a_z = np.cos(beta) * t1[2]                                          # z of the tangent direction
    amax = np.arctan2(a_z, pz) + 0.5 * np.pi                            # d_z = pz cos(alpha) + a_z sin(alpha) > 0
    ya, wa = np.polynomial.legendre.leggauss(n)
    alpha = 0.5 * amax[:, None] * (ya[None, :] + 1.0)                   # (n_beta, n_alpha)
    w = (wbeta * 0.5 * amax)[:, None] * wa[None, :] * np.sin(alpha)
    tang = np.cos(beta)[:, None, None] * t1 + np.sin(beta)[:, None, None] * t2   # (n_beta, 1, 3)
    d = np.cos(alpha)[..., None] * np.asarray(pole, float) + np.sin(alpha)[..., None] * tang
    return d.reshape(-1, 3), w.ravel()


def _rhd_once(params, mu, h_function, n):
    """r_hd at each mu (..., nb) with the n x n pole rules: the diffuse term around the view (its
    opposition peak is at the sun = view direction), the specular term around the view's mirror
    direction (where its facet tilt is 0)."""
    from ..physics.geometry import geometry_from_vectors
    out = np.zeros((mu.size, params.nbands))
    for k, m in enumerate(mu):
        se = math.sqrt(max(1.0 - m * m, 0.0))
        view = np.array([se, 0.0, m])
        for pole, term in ((view, "diffuse"), (np.array([-se, 0.0, m]), "specular")):
            if term == "specular" and params.s is None:
                continue
            d, w = _pole_rule(pole, n)
            geom = geometry_from_vectors(np.array([0.0, 0.0, 1.0]), d, np.broadcast_to(view, d.shape))
            if term == "diffuse":
                f = hapke.diffuse_brdf(params, geom, h_function, continued=True)
            else:
                f = hapke.specular_brdf(params, geom, continued=True)
            out[k] += np.sum(f * (np.asarray(geom.mu0) * w)[:, None], axis=0)   # Int f mu0 d omega_i
    return out


def r_hd(params: HapkeParams, mu, h_function: str = "exact", *, rtol: float = RHD_RTOL):
    """Hemispherical-directional reflectance r_hd(mu) (dimensionless), (..., nb), with its error
    (paper Sec. 4.2; the quantity of `hapke.hemispherical_directional_r`, whose fixed 64 x 64 rule
    is 1.01 % low for the glint entry 903 and 2.5e-4 for the backscatterer 902 at nadir).

    Pole-centred Gauss rules (`_pole_rule`) doubled from RHD_N_START until two successive
    estimates agree to `rtol` relative in every band and mu (at most RHD_N_MAX). Returns
    (value, abs_err): the finer estimate and |finer - coarser| per element (an upper estimate of
    the finer one's error, since the rule converges faster than linearly). Where RHD_N_MAX does
    not reach `rtol` (not seen for the bundled entries over mu in [0, 1]:
    tests/core/test_hard5_rhd.py) it returns the same, the finest estimate with that last change as
    its error (abs_err > rtol * value says so; realtime_mapping records it as rho_a_abs_err),
    never an exception on a valid entry. mu is clipped to [0, 1]; below RHD_MU_MIN it is 0."""
    mu = horizon_guard(mu)
    flat = mu.ravel()
    n = RHD_N_START
    prev = _rhd_once(params, flat, h_function, n)
    cur, err = prev.copy(), np.full_like(prev, np.inf)
    todo = np.arange(flat.size)            # each mu is refined until it has converged
    while todo.size and n < RHD_N_MAX:
        n *= 2
        new = _rhd_once(params, flat[todo], h_function, n)
        cur[todo], err[todo] = new, np.abs(new - prev[todo])
        prev[todo] = new
        todo = todo[~np.all(err[todo] <= rtol * np.abs(cur[todo]), axis=1)]
    return cur.reshape(mu.shape + (params.nbands,)), err.reshape(mu.shape + (params.nbands,))


def fit_phong(hs_r, gset: GeometrySet | None = None) -> dict:
    """Least-squares Phong (Eq. 3) fit: rho_d, rho_s >= 0 per band, zeta in ZETA_RANGE (sr^-1)."""
    gset = gset or geometry_set()
    mu0 = np.asarray(gset.geom.mu0, float)
    rho_d, rho_s, zeta, _ = _fit_two_term(mu0, lambda z: _phong_lobe(gset.geom, z), ZETA_RANGE,
                                          np.asarray(hs_r, float), log_x=True)
    return {"rho_d": rho_d, "rho_s": rho_s, "zeta": float(zeta)}


def fit_principled(hs_r, ior: float, gset: GeometrySet | None = None) -> dict:
    """Least-squares fit of the Principled model (module doc): base colour in [0, 1] and Specular
    IOR Level in [0, MAX_SPECULAR_LEVEL] per band, one roughness in ROUGHNESS_RANGE; ior fixed (the entry's n)."""
    gset = gset or geometry_set()
    mu0 = np.asarray(gset.geom.mu0, float) / math.pi
    base, k, rough, _ = _fit_two_term(mu0, lambda a: 2.0 * _ggx_lobe(gset.geom, a, ior), ROUGHNESS_RANGE,
                                      np.asarray(hs_r, float), log_x=False, upper=(1.0, MAX_SPECULAR_LEVEL))
    return {"base_color": base, "specular_ior_level": k, "roughness": float(rough), "ior": float(ior)}


def ambient_error(params: HapkeParams, rho_a, h_function: str = "exact") -> list:
    """Relative RMS error of a constant ambient rho_a against r_hd(mu)/pi over the view angles of
    the geometry set (e = 0..80 deg), per band."""
    e = np.arange(0.0, GEOMETRY_MAX_DEG + 1e-9, GEOMETRY_STEP_DEG)
    q = r_hd(params, np.cos(np.radians(e)), h_function)[0] / math.pi
    d = np.asarray(rho_a)[None, :] - q
    ref = np.sqrt(np.mean(q * q, axis=0))
    return [float(v) if r > 1e-12 else None for v, r in zip(np.sqrt(np.mean(d * d, axis=0)) / np.where(ref > 1e-12, ref, 1.0), ref)]


# ============================================================================================
# The gamma step (paper Eq. 4.1-2, linearised in Eqs. 4.1-3 to 4.1-7)
# ============================================================================================

def dn_exact(radiance, i_min, i_sat, gamma):
    """Eq. 4.1-2 without rounding: 255 [(I - I_min)/(I_sat - I_min)]^gamma, clipped to [0, 255]."""
    x = (np.clip(np.asarray(radiance, float), i_min, i_sat) - i_min) / (np.asarray(i_sat) - i_min)
    return 255.0 * x ** gamma


def dn_linear(radiance, i_min, i_sat, gamma, i_av):
    """Eq. 4.1-3: the tangent of Eq. 4.1-2 at I_av, 255 [x_av^g + g x_av^(g-1) (x - x_av)],
    clipped to [0, 255] like the display."""
    span = np.asarray(i_sat, float) - i_min
    x = (np.asarray(radiance, float) - i_min) / span
    xa = (np.asarray(i_av, float) - i_min) / span
    return np.clip(255.0 * (xa ** gamma + gamma * xa ** (gamma - 1.0) * (x - xa)), 0.0, 255.0)


def gamma_step(radiance_samples, *, i_min=0.0, i_sat=None, gamma=DEFAULT_GAMMA, i_av=None) -> dict:
    """The linearised colour scale of Eqs. 4.1-3 to 4.1-6 and its error, per band.

    radiance_samples (n, nb) W m^-2 sr^-1 um^-1: the scene's radiances (e.g. J r over the
    geometry set). i_sat (nb,) defaults to their maximum, i_av to their mean (the expansion
    point). Returns per band: ``slope_dn`` = 255 gamma x_av^(gamma-1) / (I_sat - I_min)
    (DN per W m^-2 sr^-1 um^-1, the factor of Eq. 4.1-6), ``offset_dn`` = 255 (1 - gamma) x_av^gamma
    (the linear curve's value at I_min: the Delta-variable shift from Eq. 4.1-5 to 4.1-6), and the
    error of the linear curve against Eq. 4.1-2: max and RMS in DN over the samples and the maximum
    over the whole radiance range [min, max] of the samples (1001 points).
    """
    L = np.asarray(radiance_samples, float)
    if L.ndim != 2 or L.shape[0] < 1:
        raise SSMCInputError("radiance samples must be (n, nbands)", field="radiance")
    if not (isinstance(gamma, (int, float)) and math.isfinite(gamma) and 0 < gamma <= MAX_GAMMA):
        raise SSMCInputError(f"gamma = {gamma!r} must be in (0, {MAX_GAMMA:g}] (module constant MAX_GAMMA)",
                             field="gamma")
    i_sat = np.max(L, axis=0) if i_sat is None else np.broadcast_to(np.asarray(i_sat, float), L.shape[1:])
    i_av = np.mean(L, axis=0) if i_av is None else np.broadcast_to(np.asarray(i_av, float), L.shape[1:])
    if not np.all(i_sat > i_min):
        raise SSMCInputError(f"I_sat {np.round(i_sat, 6).tolist()} must exceed I_min = {i_min}", field="i_sat")
    if not np.all(i_av > i_min):
        raise SSMCInputError(f"the expansion point I_av {np.round(i_av, 6).tolist()} must exceed I_min = {i_min}",
                             field="i_av")
    span = i_sat - i_min
    if not np.all(span >= MIN_RADIANCE_SPAN):
        raise SSMCInputError(f"I_sat - I_min = {np.min(span):.3g} is below {MIN_RADIANCE_SPAN:g} W m^-2 sr^-1 um^-1: "
                             "no colour scale", field="i_sat")
    xa = (i_av - i_min) / span
    if not np.all(xa >= MIN_X_AV):
        raise SSMCInputError(f"the expansion point x_av = {np.min(xa):.3g} is below {MIN_X_AV:g} of the range "
                             "(the tangent of Eq. 4.1-2 is vertical there)", field="i_av")
    slope = 255.0 * gamma * xa ** (gamma - 1.0) / span                  # Eq. 4.1-6 factor
    offset = 255.0 * (1.0 - gamma) * xa ** gamma
    d = dn_linear(L, i_min, i_sat, gamma, i_av) - dn_exact(L, i_min, i_sat, gamma)
    grid = np.linspace(np.min(L, axis=0), np.max(L, axis=0), 1001)
    dg = dn_linear(grid, i_min, i_sat, gamma, i_av) - dn_exact(grid, i_min, i_sat, gamma)
    return {"gamma": float(gamma), "i_min": float(i_min), "i_sat": i_sat.tolist(), "i_av": i_av.tolist(),
            "x_av": xa.tolist(), "slope_dn": slope.tolist(), "offset_dn": offset.tolist(),
            "max_err_dn": np.max(np.abs(d), axis=0).tolist(), "rms_err_dn": np.sqrt(np.mean(d * d, axis=0)).tolist(),
            "max_err_dn_range": np.max(np.abs(dg), axis=0).tolist(),
            "radiance_range": [np.min(L, axis=0).tolist(), np.max(L, axis=0).tolist()]}


def colour_parameters(rho: dict, step: dict, emission=None) -> dict:
    """Eq. 4.1-7: the 0-255 OpenGL colour parameters mu_x = 255 gamma x_av^(gamma-1) rho_x per band
    (lights then enter as J_x / (I_sat - I_min), in sr), and mu_e = slope_dn I_e for an emitted
    radiance I_e (W m^-2 sr^-1 um^-1; 0 if None)."""
    span = np.asarray(step["i_sat"]) - step["i_min"]
    scale = np.asarray(step["slope_dn"]) * span                          # 255 gamma x_av^(gamma-1)
    out = {f"mu_{k[4:]}": (scale * np.asarray(rho[k])).tolist() for k in ("rho_a", "rho_d", "rho_s") if k in rho}
    out["mu_e"] = (np.asarray(step["slope_dn"]) * (0.0 if emission is None else np.asarray(emission))).tolist()
    out["zeta"] = rho["zeta"]
    return out


# ============================================================================================
# Everything for one entry
# ============================================================================================

def resolve_bands(bands):
    """A band set from a preset name (core.sensing.sensor), a BandSet, or None (rgb)."""
    from ..sensing import sensor
    if bands is None or isinstance(bands, str):
        return sensor.to_bandset(sensor.preset_specs(bands or "rgb"))
    return bands


def entry_params(entry, bands):
    """HapkeParams of a library Entry over `bands`, or HapkeParams given directly (as they are)."""
    if isinstance(entry, HapkeParams):
        return entry
    return entry.params(bands)


def realtime_mapping(entry, bands="rgb", *, ref: Reference = Reference(), h_function: str = "exact",
                     gamma: float = DEFAULT_GAMMA, i_min: float = 0.0, i_sat=None, irradiance=None) -> dict:
    """The real-time mapping of one material (what `realtime CODE` prints, what blender.realtime
    builds, the cheap rung of a speed/accuracy chart). JSON-able dict:

    ``bands`` (names, centre um), ``geometry_set`` (description), ``reference`` (degrees),
    ``mapped`` / ``phong_fit``: rho_a, rho_d, rho_s (sr^-1, per band), zeta, ``errors`` (module doc)
    and ``colour`` (Eq. 4.1-7, 0-255); ``principled``: base_color, specular_ior_level (per band),
    roughness, ior, errors; ``ambient_error`` (rms_rel per band); ``gamma_step`` (None, and the
    colours None, for a black surface whose radiance never exceeds I_min).
    `irradiance` (nb,) W m^-2 um^-1: J for the gamma step's radiances (default ASTM G173 direct
    per band, core.physics.illumination); `i_sat` defaults to the largest radiance over the set.
    """
    bset = resolve_bands(bands)
    params = entry_params(entry, bset)
    if params.nbands != len(bset):
        raise SSMCInputError(f"{params.nbands} parameter bands for {len(bset)} sensor bands", field="bands")
    gset = geometry_set()
    hs = hapke_r(params, gset.geom, h_function)
    mapped = mapped_phong(params, ref, h_function)
    fit = fit_phong(hs, gset)
    fit["rho_a"] = mapped["rho_a"]                # no direct-sun information about the ambient term
    ior = float(np.mean(params.n))
    pr = fit_principled(hs, ior, gset)
    if irradiance is None:
        from ..physics.illumination import band_illumination
        irradiance = band_illumination(bset).direct
    J = np.broadcast_to(np.asarray(irradiance, float), (params.nbands,))
    top = float(np.max(hs * J))
    if top - i_min >= MIN_RADIANCE_SPAN or i_sat is not None:
        step = gamma_step(hs * J, i_min=i_min, i_sat=i_sat, gamma=gamma)
    elif top < MIN_RADIANCE_SPAN:   # a black surface: no radiance of the set above MIN_RADIANCE_SPAN
        step = None
    else:                           # a surface that reflects, all of it below the chosen I_min
        raise SSMCInputError(f"I_min = {i_min:g} W m^-2 sr^-1 um^-1 is at or above the largest radiance of this "
                             f"entry over the geometry set ({top:.4g} W m^-2 sr^-1 um^-1 under the irradiance "
                             "J): no colour scale; choose an I_min below it", field="i_min")
    I_e = None
    if params.temperature_k is not None:
        I_e = hapke.thermal_radiance(params, np.array([math.cos(math.radians(ref.view_e_deg))]),
                                     params.temperature_k, np.asarray(bset.centers_um), h_function=h_function)[0]

    def block(p, model):
        d = {k: (np.asarray(v).tolist() if k != "zeta" else v) for k, v in p.items()}
        d["errors"] = errors(model, hs, gset)
        return d

    out = {"code": getattr(entry, "code", None), "name": getattr(entry, "name", None),
           "class": getattr(entry, "klass", None),
           "bands": [{"name": b.name, "center_um": float(b.center_um)} for b in bset],
           "h_function": h_function, "geometry_set": gset.describe(),
           "reference": dataclasses.asdict(ref), "unit": "sr^-1 (r = I/J; rho_a per unit sky irradiance)",
           "mapped": block(mapped, phong_r(mapped["rho_d"], mapped["rho_s"], mapped["zeta"], gset.geom)),
           "phong_fit": block(fit, phong_r(fit["rho_d"], fit["rho_s"], fit["zeta"], gset.geom)),
           "principled": block(pr, principled_r(pr["base_color"], pr["specular_ior_level"], pr["roughness"],
                                                pr["ior"], gset.geom)),
           "ambient_error": ambient_error(params, mapped["rho_a"], h_function),
           "irradiance": J.tolist(), "gamma_step": step}
    out["mapped"]["colour"] = colour_parameters(mapped, step, I_e) if step else None
    out["phong_fit"]["colour"] = colour_parameters(fit, step, I_e) if step else None
    return out


def principled_rgb(result: dict) -> dict:
    """Principled BSDF inputs from a `realtime_mapping` result over three bands: colours in
    (R, G, B) order (bands sorted by centre wavelength, longest first; each in [0, 1] by the fit's
    bounds), one Specular IOR Level (the band mean: the socket is not a colour), roughness, IOR."""
    if len(result["bands"]) != 3:
        raise SSMCInputError(f"a Principled colour needs 3 bands, got {len(result['bands'])}", field="bands")
    order = np.argsort([-b["center_um"] for b in result["bands"]])
    p = result["principled"]
    base = np.asarray(p["base_color"])[order]
    return {"base_color": [float(v) for v in base],
            "specular_ior_level": float(np.mean(p["specular_ior_level"])),
            "roughness": float(p["roughness"]), "ior": float(p["ior"])}


# ============================================================================================
# The claim behind Eq. 4.3-1
# ============================================================================================

def eq431_difference(zeta, theta_rad, coeff: float = EQ431_COEFF):
    """cos(theta)^zeta - exp(-coeff zeta tan theta), both 1 at theta = 0 (Eq. 4.3-1), broadcast."""
    z = np.asarray(zeta, float)
    t = np.asarray(theta_rad, float)
    return np.cos(t) ** z - np.exp(-coeff * z * np.tan(t))


#: theta grid of the Eq. 4.3-1 maximum (points on [0, 90] deg, the last dropped) before its refinement
EQ431_N_THETA = 4001


def eq431_max_difference(zeta: float, coeff: float = EQ431_COEFF, n_theta: int = EQ431_N_THETA) -> float:
    """max over theta in [0, 90) deg of |cos(theta)^zeta - exp(-coeff zeta tan theta)| (Eq. 4.3-1),
    to ~1e-12: the largest grid value, each local maximum of the grid refined by a bounded scalar
    search between its neighbours (the difference can have two lobes of opposite sign)."""
    from scipy.optimize import minimize_scalar
    th = np.linspace(0.0, 0.5 * math.pi, n_theta)[:-1]
    d = np.abs(eq431_difference(zeta, th, coeff))
    best = float(d.max())
    peaks = np.flatnonzero((d[1:-1] >= d[:-2]) & (d[1:-1] >= d[2:])) + 1
    for k in peaks[np.argsort(d[peaks])[::-1][:4]]:
        res = minimize_scalar(lambda t: -abs(float(eq431_difference(zeta, t, coeff))),
                              bounds=(th[k - 1], th[k + 1]), method="bounded", options={"xatol": 1e-13})
        best = max(best, -float(res.fun))
    return best


def eq431_zeta_interval(tol: float, coeff: float = EQ431_COEFF, span=(0.25, 1000.0), xtol: float = 1e-10):
    """The zetas whose whole lobe agrees within `tol` (Eq. 4.3-1): the interval [lo, hi] around the
    best zeta where eq431_max_difference <= tol, its ends found by root finding (scipy brentq on
    eq431_max_difference(zeta) - tol, to `xtol`) from a log grid of 81 zetas over `span`; None
    when even the best zeta errs by more than tol. An end that reaches `span` is that end."""
    from scipy.optimize import brentq, minimize_scalar
    grid = np.geomspace(span[0], span[1], 81)
    m = np.array([eq431_max_difference(z, coeff) for z in grid])
    k = int(np.argmin(m))
    a, b = math.log(grid[max(k - 1, 0)]), math.log(grid[min(k + 1, grid.size - 1)])
    res = minimize_scalar(lambda u: eq431_max_difference(math.exp(u), coeff), bounds=(a, b), method="bounded",
                          options={"xatol": 1e-10})
    z_best, m_best = (math.exp(res.x), float(res.fun)) if res.fun <= m[k] else (float(grid[k]), float(m[k]))
    if m_best > tol:
        return None
    f = lambda z: eq431_max_difference(z, coeff) - tol   # noqa: E731
    left = [j for j in range(grid.size) if grid[j] < z_best and m[j] > tol]
    right = [j for j in range(grid.size) if grid[j] > z_best and m[j] > tol]
    lo = brentq(f, grid[left[-1]], z_best, xtol=xtol) if left else float(grid[0])
    hi = brentq(f, z_best, grid[right[0]], xtol=xtol) if right else float(grid[-1])
    return [float(lo), float(hi)]


def eq431_claim(tol: float = 0.05, zetas=None, n_theta: int = EQ431_N_THETA, coeff: float = EQ431_COEFF) -> dict:
    """Where "to within a few percent" holds (Eq. 4.3-1): absolute difference of the two lobes (both
    peak at 1) against `tol`, over theta in [0, 90) deg.

    Returns zetas, ``max_diff`` (over theta) per zeta, ``theta_ok_deg`` (largest theta such that the
    difference stays <= tol on [0, theta]), ``zeta_ok`` (the zetas whose whole lobe agrees) and
    ``zeta_range`` [min, max] of those (None if none), ``best_coeff`` per zeta (the coefficient
    minimising the max difference, grid 0.02..1.5) with its max difference. ``zeta_range`` comes
    from root finding (`eq431_zeta_interval`), not from the zeta grid: a grid only brackets the ends
    (the 81-point grid gave 1.07-1.18 for 7 %, the roots are 0.976-1.280)."""
    zetas = np.geomspace(0.25, 1000.0, 81) if zetas is None else np.asarray(zetas, float)
    th = np.linspace(0.0, 0.5 * math.pi, n_theta)[:-1]
    d = np.abs(eq431_difference(zetas[:, None], th[None, :], coeff))
    bad = d > tol
    first = np.where(bad.any(axis=1), np.argmax(bad, axis=1), th.size)
    theta_ok = np.degrees(np.where(first > 0, th[np.maximum(first - 1, 0)], 0.0))
    theta_ok = np.where(first == th.size, 90.0, theta_ok)
    ok = ~bad.any(axis=1)
    cs = np.linspace(0.02, 1.5, 149)
    best = np.empty((zetas.size, 2))
    for k, z in enumerate(zetas):
        m = np.max(np.abs(eq431_difference(z, th[None, :], cs[:, None])), axis=1)
        best[k] = cs[np.argmin(m)], m.min()
    return {"tol": tol, "coeff": coeff, "zetas": zetas.tolist(), "max_diff": d.max(axis=1).tolist(),
            "theta_ok_deg": theta_ok.tolist(), "zeta_ok": zetas[ok].tolist(),
            "zeta_range": eq431_zeta_interval(tol, coeff),
            "best_coeff": best[:, 0].tolist(), "best_coeff_max_diff": best[:, 1].tolist()}


# ============================================================================================
# The table of every bundled entry (docs/realtime.md, `realtime --table`)
# ============================================================================================

TABLE_BEGIN = "<!-- realtime-table:begin -->"
TABLE_END = "<!-- realtime-table:end -->"


def _worst(block, region):
    v = [x for x in block["errors"][region]["rms_rel"] if x is not None]
    return "n/a" if not v else f"{100.0 * max(v):.0f}"


def markdown_table(results: list, command: str) -> str:
    """The error table (worst band, relative RMS in %) of `realtime_mapping` results, and the
    Eq. 4.3-1 claim, as markdown between TABLE_BEGIN / TABLE_END."""
    if not results:
        raise SSMCInputError("no entries to tabulate", field="entries")
    r0 = results[0]
    lines = [TABLE_BEGIN, "",
             f"Made by `{command}`. Bands: {', '.join(b['name'] for b in r0['bands'])}; reference sun i = "
             f"{r0['reference']['sun_i_deg']:g} deg, view e = {r0['reference']['view_e_deg']:g} deg; geometry set: "
             f"{r0['geometry_set']}. Each cell: relative RMS error (%) of r against the Hapke-Shepard r, worst "
             "band, overall / hot spot / grazing. zeta: fitted shininess; rough.: fitted Principled roughness; "
             "ambient: a constant rho_a against r_hd(mu)/pi.", "",
             "| code | name | class | mapped (paper) | Phong fit | zeta | Principled fit | rough. | ambient |",
             "|---:|---|---|---|---|---:|---|---:|---:|"]
    for r in results:
        cells = [" / ".join(_worst(r[k], g) for g in REGIONS) for k in ("mapped", "phong_fit", "principled")]
        amb = [x for x in r["ambient_error"] if x is not None]
        lines.append(f"| {r['code']} | {r['name']} | {r['class']} | {cells[0]} | {cells[1]} | "
                     f"{r['phong_fit']['zeta']:.3g} | {cells[2]} | {r['principled']['roughness']:.2f} | "
                     f"{'n/a' if not amb else f'{100 * max(amb):.0f}'} |")
    c5, c7 = eq431_claim(0.05), eq431_claim(0.07)
    pts = eq431_claim(0.05, zetas=[0.5, 1.0, 2.0, 5.0, 10.0, 30.0, 100.0, 128.0])
    fmt = lambda rng: "none" if rng is None else f"{rng[0]:.3f}-{rng[1]:.3f}"   # noqa: E731
    lines += ["", "Eq. 4.3-1, [cos theta]^zeta against exp(-0.34 zeta tan theta) (absolute difference, both "
              f"peak at 1, theta in [0, 90) deg): the whole lobe agrees within 5 % for zeta in {fmt(c5['zeta_range'])}, "
              f"within 7 % for zeta in {fmt(c7['zeta_range'])} (ends by root finding).", "",
              "| zeta | max difference | agrees within 5 % up to theta (deg) | best coefficient (its max difference) |",
              "|---:|---:|---:|---:|"]
    for z, m, t, b, bm in zip(pts["zetas"], pts["max_diff"], pts["theta_ok_deg"], pts["best_coeff"],
                              pts["best_coeff_max_diff"]):
        lines.append(f"| {z:g} | {m:.3f} | {t:.1f} | {b:.2f} ({bm:.3f}) |")
    lines += ["", TABLE_END]
    return "\n".join(lines) + "\n"


def write_table(path, *, bands="rgb", progress=None, library=None, **options):
    """Map every bundled entry (`realtime_mapping(entry, bands, **options)`) and write the table
    into `path` (markdown, atomically): between the markers if the file has them, else a new
    file. Returns the path."""
    from pathlib import Path
    from ..files.atomic import atomic_write_text
    from ..materials.library import load_library
    p = Path(path)
    text = None
    if p.exists():               # checked before the (slow) mapping: nothing is computed in vain
        from ..files.textread import read_text
        text = read_text(p, field="--table", what="Markdown table file")
        if TABLE_BEGIN not in text or TABLE_END not in text:
            raise SSMCInputError(f"has no {TABLE_BEGIN} / {TABLE_END} markers; refusing to overwrite it",
                                 file=str(p), field="--table")
    lib = library or load_library(include_bundled=True, env=False)
    results = []
    for k, entry in enumerate(sorted(lib, key=lambda e: e.code)):
        if progress is not None:
            progress(f"[{k + 1}/{len(lib)}] {entry.code} {entry.name}")
        results.append(realtime_mapping(entry, bands, **options))
    command = "python -m ssmc_addon realtime --table " + (p.name if p.is_absolute() else str(path))
    if bands != "rgb":
        command += f" --bands {bands}"
    table = markdown_table(results, command)
    if text is not None:
        a, b = text.index(TABLE_BEGIN), text.index(TABLE_END) + len(TABLE_END)
        table = text[:a] + table.rstrip("\n") + text[b:]
    atomic_write_text(p, table)
    return p
