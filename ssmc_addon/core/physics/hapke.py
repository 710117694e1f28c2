"""The Hapke-Shepard rendering equation (Baer et al. 2000, Eq. 2), term by term, in numpy.

    I = J (w/4pi) mu0/(mu0+mu) [p(g)(1 + B(g)) + H(mu0)H(mu) - 1]      diffuse (+ opposition)
      + J R(g/2) P(theta) / (4 mu)                                       Shepard specular
      + gamma H(mu) B_lambda(T)                                          thermal (notes §2)

Quantities and units (notes §1, docs/architecture.md): `r` bidirectional reflectance (sr^-1,
radiance per unit collimated irradiance J measured perpendicular to the beam); `brdf = r/mu0`
(sr^-1); `reff = pi r / mu0` (reflectance factor, unitless); radiance `I = J r`
(W m^-2 sr^-1 um^-1 for J in W m^-2 um^-1). Internally every reflected term is computed as a
BRDF (so no division by mu0 is ever needed) and converted: r = mu0 f, reff = pi f, I = J mu0 f.

Shapes: geometry arrays (...,) and per-band parameters (nb,) -> results (..., nb).
Every formula's source is cited in a one-line comment; docs/physics.md lists them all together
with the stability treatments of notes §5.
"""
from __future__ import annotations

import dataclasses
import functools
import math

import numpy as np

from ...errors import SSMCInputError
from .geometry import Geometry, _from_cos_and_vectors, horizon_guard
from .hfunc import H_bands, H_METHODS
from .params import HapkeParams

__all__ = [
    "Terms", "QUANTITIES", "QUANTITY_UNITS", "visible", "phase_function", "opposition", "diffuse_r", "diffuse_brdf",
    "Roughness", "roughness_shadowing", "fresnel", "facet_tilt_cos", "slope_probability",
    "smith_lambda", "specular_r", "specular_brdf", "planck_radiance", "band_planck_radiance",
    "thermal_radiance", "directional_emissivity", "hemispherical_directional_r",
    "directional_hemispherical_r", "evaluate", "to_quantity", "brdf_scale", "SPECULAR_MU_FLOOR", "EVAL_CHUNK",
]

QUANTITIES = ("r", "brdf", "reff", "radiance")
# unit of each output quantity (renamed from UNITS: fit_model.PARAM_UNITS is the unit of a parameter)
QUANTITY_UNITS = {"r": "sr^-1", "brdf": "sr^-1", "reff": "1", "radiance": "W m^-2 sr^-1 um^-1"}

#: specular_masking="paper": the 1/(4 mu) of Eq. 2 uses max(mu, floor) (and mu0 likewise in the
#: BRDF), so r_spec <= R P / 4e-3 sr^-1; the floor is cos(89.94 deg).
SPECULAR_MU_FLOOR = 1e-3

# Planck constants (CODATA 2018, exact SI): c1 = 2 h c^2 (W m^2 sr^-1), c2 = h c / k (m K).
_C1 = 2.0 * 6.62607015e-34 * 299792458.0 ** 2
_C2 = 6.62607015e-34 * 299792458.0 / 1.380649e-23


# ============================================================================================
# Results
# ============================================================================================

@dataclasses.dataclass(frozen=True)
class Terms:
    """Per-term and total results, each (..., nb) in `unit`.

    diffuse includes the opposition effect (and Hapke 1984 roughness when theta_bar > 0);
    specular is zero when the material has no s; thermal is zero unless quantity == "radiance"
    and a temperature is given. `included` names the terms that are part of the model here.
    """

    diffuse: np.ndarray
    specular: np.ndarray
    thermal: np.ndarray
    total: np.ndarray
    quantity: str
    unit: str
    h_function: str = "exact"
    included: tuple = ("diffuse",)


# ============================================================================================
# Diffuse term
# ============================================================================================

#: Henyey-Greenstein denominators below this are evaluated in the cancellation-free form (_hg):
#: the textbook sum 1 + 2 a cos g + a^2 has a relative rounding error of about 2e-16 / value, so it
#: is kept (bit for bit as before) down to here, where that error is 2e-10.
HG_STABLE_BELOW = 1e-6


def _hg_stable(a, cg):
    """(1 - a)(1 + a) / [(1 - |a|)^2 + 2|a|(1 + sign(a) cos g)]^(3/2): the lobe near its pole."""
    aa = np.abs(a)
    om = 1.0 - aa
    return (1.0 - a) * (1.0 + a) / ((1.0 + np.sign(a) * cg) * (2.0 * aa) + om * om) ** 1.5


def _hg(a, cg):
    """Henyey-Greenstein lobe (1 - a^2)/(1 + 2 a cos g + a^2)^(3/2), dimensionless (paper Eq. 2).

    The textbook form, except where its denominator is below HG_STABLE_BELOW (|a| > 0.999 near
    the lobe's peak): there the sum cancels (at |a| = 1 - 1e-9, g at the peak, it rounds to 0 and
    the lobe to Inf) and _hg_stable, a sum of non-negative terms >= (1 - |a|)^2 > 0, is used.
    """
    a = np.asarray(a, dtype=np.float64)
    den = 1.0 + 2.0 * a * cg + a * a
    p = (1.0 - a * a) / den ** 1.5
    if np.any((1.0 - np.abs(a)) ** 2 < HG_STABLE_BELOW):       # only a lobe that close to its pole
        near = den < HG_STABLE_BELOW
        if np.any(near):
            shape = np.broadcast_shapes(np.shape(a), np.shape(cg))
            p = np.array(np.broadcast_to(p, shape))
            p[near] = _hg_stable(np.broadcast_to(a, shape)[near], np.broadcast_to(cg, shape)[near])
    return p


def phase_function(cos_g, params: HapkeParams):
    """Single-particle phase function p(g) (dimensionless, 4pi-normalised), shape (..., nb).

    "hg1": paper Eq. 2, p = (1 - xi^2)/(1 + 2 xi cos g + xi^2)^(3/2) (xi > 0 forward).
    "dhg": Hapke 2012 double Henyey-Greenstein,
    p = (1+c)/2 (1-b^2)/(1 - 2b cos g + b^2)^(3/2) + (1-c)/2 (1-b^2)/(1 + 2b cos g + b^2)^(3/2).
    Finite for |xi| < 1 and b < 1 (validated by HapkeParams): min denominator (1 - |xi|)^2.
    """
    cg = np.asarray(cos_g, dtype=np.float64)[..., None]
    if params.phase == "hg1":
        # Paper Eq. 2 (p(g) definition), in the cancellation-free form of _hg.
        return _hg(params.xi, cg)
    b, c = params.b, params.c
    # Hapke (2012) Eq. 6.18: double Henyey-Greenstein.
    back = _hg(-b, cg)
    fwd = _hg(b, cg)
    return 0.5 * (1.0 + c) * back + 0.5 * (1.0 - c) * fwd


def opposition(g, b0, h):
    """Shadow-hiding opposition B(g) = b0 / (1 + tan(g/2)/h) (paper Eq. 2), dimensionless.

    g radians (..., ) broadcast against b0 (nb,). h = 0 gives B = 0 (no opposition effect; the
    h -> 0 limit for g > 0 and the documented value at g = 0, notes §5). tan(g/2) in float64 is
    finite up to g = pi (1.6e16), so B -> 0+ there and never turns negative.
    """
    g = np.asarray(g, dtype=np.float64)[..., None]
    b0 = np.asarray(b0, dtype=np.float64)
    if h <= 0.0:
        return np.zeros(np.broadcast_shapes(g.shape, b0.shape))
    # Paper Eq. 2: b0 / (1 + (1/h) tan(g/2)) written as b0 h / (h + tan(g/2)).
    return b0 * h / (h + np.tan(0.5 * np.clip(g, 0.0, np.pi)))


def _h_bands(x, w, method):
    """H(x, w_b) for every band: x (...,), w (nb,) -> (..., nb)."""
    return H_bands(x, w, method)


def _check_h(h_function):
    if h_function not in H_METHODS:
        raise SSMCInputError(f"unknown H-function {h_function!r}; expected one of {', '.join(H_METHODS)}",
                             field="h_function")


def visible(geom: Geometry) -> np.ndarray:
    """True where the facet is lit (mu0 > 0) and seen (mu > 0), (...). Geometry sets a cosine below
    zero (sun below the facet's horizon, facet turned away from the viewer) to 0; there every
    reflected term is 0 (docs/physics.md, "Visibility"). A cosine below `geometry.MU_MIN` (1e-12,
    e.g. cos(90 deg) = 6.1e-17 in floating point) counts as 0, the guard of the BRDFs."""
    return (horizon_guard(geom.mu0) > 0.0) & (horizon_guard(geom.mu) > 0.0)


def _masked(f, geom: Geometry, continued: bool):
    """f (..., nb) set to 0 where the facet is not both lit and seen, unless ``continued``."""
    if continued:
        return f
    return np.where(visible(geom)[..., None], f, 0.0)


def diffuse_brdf(params: HapkeParams, geom: Geometry, h_function: str = "exact", *, continued: bool = False):
    """Diffuse BRDF f_d = r_d / mu0 (sr^-1), (..., nb): paper Eq. 2 first term, with opposition,
    and with Hapke 1984 roughness when theta_bar > 0 (theta_bar = 0 is exactly the paper's model).

    0 where the facet is not lit or not seen (mu0 = 0 or mu = 0, `visible`). ``continued=True``
    returns the formula's value there instead (its limit at the horizon), for tables that are
    interpolated across it (core.shading.shaderlut) and for hemispherical integrals at a horizon cosine.
    Where mu0 + mu = 0 the formula's value is 0 (no light in and no projected area out). A cosine
    below `geometry.MU_MIN` (1e-12) is taken as 0 (`Geometry.horizon_guarded`; a subnormal one gave inf).
    """
    geom = geom.horizon_guarded()
    return _masked(_diffuse_brdf(params, geom, h_function), geom, continued)


def _diffuse_brdf(params: HapkeParams, geom: Geometry, h_function: str):
    _check_h(h_function)
    if params.theta_bar_band_deg is not None:
        # a mean slope per band (HapkeParams.theta_bar_band_deg): each group of bands with one
        # theta_bar evaluated as its own material (the bands are independent in Eq. 2)
        groups = params.band_groups()
        parts = [(idx, _diffuse_brdf(sub, geom, h_function)) for idx, sub in groups]
        out = np.empty(parts[0][1].shape[:-1] + (params.nbands,), dtype=np.float64)
        for idx, f in parts:
            out[..., idx] = f
        return out
    w = params.w
    p = phase_function(geom.cos_g, params)
    bg = opposition(geom.g, params.b0_effective, params.h)
    single = p * (1.0 + bg)
    if params.theta_bar_deg == 0.0:
        mu0 = np.asarray(geom.mu0, dtype=np.float64)
        mu = np.asarray(geom.mu, dtype=np.float64)
        hh = _h_bands(mu0, w, h_function) * _h_bands(mu, w, h_function)
        s = (mu0 + mu)[..., None]
        # Paper Eq. 2 / mu0: f = (w/4pi) / (mu0 + mu) [p(1+B) + H(mu0)H(mu) - 1].
        return np.where(s > 0.0, (w / (4.0 * np.pi)) * (single + hh - 1.0) / np.where(s > 0.0, s, 1.0), 0.0)
    rough = roughness_shadowing(geom, params.theta_bar)
    hh = _h_bands(rough.mu0e, w, h_function) * _h_bands(rough.mue, w, h_function)
    se = rough.mu0e + rough.mue
    frac = np.where(se > 0.0, rough.mu0e / np.where(se > 0.0, se, 1.0), 0.0)
    # Notes §3 (Hapke 1984): r = (w/4pi) mu0e/(mu0e+mue) [p(1+B) + H(mu0e)H(mue) - 1] S; f = r/mu0.
    return (w / (4.0 * np.pi)) * (frac * rough.S_over_mu0)[..., None] * (single + hh - 1.0)


def diffuse_r(params: HapkeParams, geom: Geometry, h_function: str = "exact"):
    """Diffuse bidirectional reflectance r_d (sr^-1), (..., nb) (paper Eq. 2 first term / J)."""
    return np.asarray(geom.mu0)[..., None] * diffuse_brdf(params, geom, h_function)


# ============================================================================================
# Hapke 1984 macroscopic roughness (notes §3)
# ============================================================================================

@dataclasses.dataclass(frozen=True)
class Roughness:
    """Hapke 1984 effective cosines mu0e, mue and shadowing S (and S/mu0, finite at mu0 = 0)."""

    mu0e: np.ndarray
    mue: np.ndarray
    S: np.ndarray
    S_over_mu0: np.ndarray


def _rough_core(theta_bar, cs, ss, cl, sl, psi):
    """Hapke 1984 with the smaller angle x_s (cos cs, sin ss) and the larger x_l (cl, sl).

    Returns (m_s, m_l, eta_s, eta_l, chi, den): effective cosines of the two directions, the
    eta(x) of each, chi, and the last denominator 1 - f + f chi cos(x_s)/eta(x_s) (notes §3).
    """
    tb = float(theta_bar)
    tan_tb = math.tan(tb)
    cot_tb = min(1.0 / tan_tb, 1e100)   # theta_bar -> 0: E1, E2 -> 0 already far before this
    chi = 1.0 / math.sqrt(1.0 + math.pi * tan_tb * tan_tb)      # notes §3: chi(theta_bar)

    def e12(c, s):
        # cot x with cot(0) -> "infinite" (E1 = E2 = 0 there), no overflow: clipped at 1e100.
        k = np.minimum(cot_tb * (c / np.maximum(s, 1e-150)), 1e100)
        return np.exp(-(2.0 / math.pi) * k), np.exp(-(1.0 / math.pi) * k * k)   # notes §3: E1, E2

    e1s, e2s = e12(cs, ss)
    e1l, e2l = e12(cl, sl)
    eta_s = chi * (cs + ss * tan_tb * e2s / (2.0 - e1s))        # notes §3: eta(x)
    eta_l = chi * (cl + sl * tan_tb * e2l / (2.0 - e1l))
    cpsi = np.cos(psi)
    sin2 = 0.5 * (1.0 - cpsi)                                    # sin^2(psi/2)
    d = 2.0 - e1l - (psi / math.pi) * e1s                        # notes §3: D (case x_s <= x_l)
    # D = 0 only at i = e = 90 deg, psi = 180 deg, where both numerators vanish too: the limit
    # along i = e is 0, used there.
    dpos = d > 0.0
    inv_d = np.where(dpos, 1.0 / np.where(dpos, d, 1.0), 0.0)
    m_s = chi * (cs + ss * tan_tb * (cpsi * e2l + sin2 * e2s) * inv_d)
    m_l = chi * (cl + sl * tan_tb * (e2l - sin2 * e2s) * inv_d)
    psi_c = np.minimum(psi, math.pi * (1.0 - 1e-12))
    f = np.where(psi >= math.pi, 0.0, np.exp(-2.0 * np.tan(0.5 * psi_c)))  # f(psi); f(180) = 0
    den = 1.0 - f + f * chi * cs / eta_s
    return m_s, m_l, eta_s, eta_l, chi, den


def roughness_shadowing(geom: Geometry, theta_bar: float, *, order: str | None = None) -> Roughness:
    """Hapke 1984 roughness correction for mean slope theta_bar (radians), arrays (...,).

    Both branches of notes §3 (i <= e and i > e) are evaluated by ordering the two directions;
    `order` ("i<=e" or "i>e") forces one branch (tests show they agree at i = e). psi is 0 where
    i or e is 0 (Geometry does that). theta_bar = 0 returns the smooth identity (mu0e = mu0,
    mue = mu, S = 1).
    """
    mu0 = np.asarray(geom.mu0, dtype=np.float64)
    mu = np.asarray(geom.mu, dtype=np.float64)
    if theta_bar <= 0.0:
        one = np.ones_like(mu0)
        s_over = np.where(mu0 > 0, 1.0 / np.where(mu0 > 0, mu0, 1.0), 0.0)
        return Roughness(mu0.copy(), mu.copy(), one, s_over)
    si, se = geom.sin_i, geom.sin_e
    psi = np.asarray(geom.psi, dtype=np.float64)
    if order is None:
        i_le_e = mu0 >= mu
    else:
        i_le_e = np.full(mu0.shape, order == "i<=e")
    if order is None:   # the smaller angle has the larger cosine and the smaller sine
        cs, cl = np.maximum(mu0, mu), np.minimum(mu0, mu)
        ss, sl = np.minimum(si, se), np.maximum(si, se)
    else:
        cs, ss = np.where(i_le_e, mu0, mu), np.where(i_le_e, si, se)
        cl, sl = np.where(i_le_e, mu, mu0), np.where(i_le_e, se, si)
    m_s, m_l, eta_s, eta_l, chi, den = _rough_core(theta_bar, cs, ss, cl, sl, psi)
    mu0e = np.where(i_le_e, m_s, m_l)
    mue = np.where(i_le_e, m_l, m_s)
    eta_i = np.where(i_le_e, eta_s, eta_l)
    eta_e = np.where(i_le_e, eta_l, eta_s)
    # Notes §3: S = (mue/eta(e)) (mu0/eta(i)) chi / (1 - f + f chi cos(x_s)/eta(x_s)).
    # eta(e) eta(i) underflows to 0 only with both cosines 0 (the horizon, `Geometry.horizon_guarded`)
    # and theta_bar -> 0 (eta ~ tan(theta_bar) there): no light in, no area out, 0 as the smooth model
    eta2 = eta_e * eta_i
    ok = (den > 0.0) & (eta2 > 0.0)
    s_over = np.where(ok, mue / np.where(ok, eta2, 1.0) * chi / np.where(ok, den, 1.0), 0.0)
    return Roughness(mu0e, mue, mu0 * s_over, s_over)


# ============================================================================================
# Shepard specular term (notes §4)
# ============================================================================================

def fresnel(cos_j, n):
    """Unpolarised Fresnel power reflectance R(j) (dimensionless), cosine form (notes §4).

    Rs = ((cos j - n cos t)/(cos j + n cos t))^2, Rp = ((cos t - n cos j)/(cos t + n cos j))^2,
    sin t = sin j / n; equal to the paper's sin/tan form and defined at j = 0 ((n-1)/(n+1))^2.
    n >= 1 (no total internal reflection). Broadcasts cos_j against n.
    """
    cj = np.clip(np.asarray(cos_j, dtype=np.float64), 0.0, 1.0)
    n = np.asarray(n, dtype=np.float64)
    ct = np.sqrt(np.maximum(1.0 - (1.0 - cj * cj) / (n * n), 0.0))
    rs = ((cj - n * ct) / (cj + n * ct)) ** 2                    # notes §4 (paper Eq. 2 R, cosine form)
    rp = ((ct - n * cj) / (ct + n * cj)) ** 2
    return 0.5 * (rs + rp)


def facet_tilt_cos(geom: Geometry):
    """cos(theta) of the specular facet's tilt: (mu0 + mu) / (2 cos(g/2)) (notes §4), in [0, 1].

    The facet normal is the half vector; where cos(g/2) = 0 (g = 180 deg, both directions on the
    horizon) the tilt is 90 deg (cos = 0).
    """
    chalf = np.cos(0.5 * np.asarray(geom.g, dtype=np.float64))
    num = np.asarray(geom.mu0) + np.asarray(geom.mu)
    return np.clip(np.where(chalf > 1e-300, num / (2.0 * np.where(chalf > 1e-300, chalf, 1.0)), 0.0), 0.0, 1.0)


def slope_probability(cos_theta, s, norm: str = "paper"):
    """Shepard slope probability (sr^-1) at facet tilt theta, (...,).

    "paper": P = exp(-s tan theta) (paper Eq. 2 / Shepard eq. 16 with the negative sign, notes §4;
    not normalised: its projected integral N(s) is 1.79 at s = 0.5, 0.0153 at s = 20).
    "normalised": D = (s^2 / 2pi) exp(-s tan theta) / cos^4 theta, with Int D cos theta dw = 1
    (the 2-D slope density (s^2/2pi) exp(-s |slope|) as a facet distribution). s = 0 gives
    P = 1 (paper) and D = 0 (normalised); theta -> 90 deg gives 0 for s > 0 (no 0 * inf).
    """
    c = np.clip(np.asarray(cos_theta, dtype=np.float64), 0.0, 1.0)
    s = float(s)
    if s == 0.0:
        return np.ones_like(c) if norm == "paper" else np.zeros_like(c)
    cpos = c > 0.0
    cs = np.where(cpos, c, 1.0)
    tan_t = np.sqrt(np.maximum(1.0 - cs * cs, 0.0)) / cs
    arg = np.where(cpos, s * np.minimum(tan_t, 1e300 / max(s, 1.0)), np.inf)
    if norm == "paper":
        return np.exp(-arg)                                       # notes §4: P = exp(-s tan theta)
    # notes §4: D = (s^2/2pi) exp(-s tan theta)/cos^4 theta, in log form (no 0 * inf at theta -> 90).
    expo = 2.0 * math.log(s) - math.log(2.0 * math.pi) - arg - 4.0 * np.log(cs)
    return np.where(cpos, np.exp(np.minimum(expo, 700.0)), 0.0)


@functools.lru_cache(maxsize=1)
def _smith_F_table():
    """F(b) = (1/pi) Int_b^inf (x - b) x K1(x) dx on u = b/(1+b), for the Smith masking of the
    exponential slope density: Lambda(mu) = F(b)/b with b = s mu / sqrt(1 - mu^2)."""
    from scipy import special
    u = np.linspace(0.0, 1.0, 4097)[:-1]
    b = u / (1.0 - u)
    b = np.minimum(b, 40.0)
    bs = np.where(b > 0, b, 1.0)
    k0 = special.k0(bs)
    k2 = special.kv(2, bs)
    tail_k0 = np.pi / 2.0 - special.iti0k0(bs)[1]                  # Int_b^inf K0
    # Int_b^inf x^2 K1 = b^2 K2(b); Int_b^inf x K1 = b K0(b) + Int_b^inf K0.
    F = (bs * bs * k2 - bs * (bs * k0 + tail_k0)) / np.pi
    F = np.where(b > 0, F, 2.0 / np.pi)
    F = np.where(b >= 40.0, 0.0, np.maximum(F, 0.0))
    uu = np.append(u, 1.0)
    FF = np.append(F, 0.0)
    uu.setflags(write=False)
    FF.setflags(write=False)
    return uu, FF


def _smith_F(b):
    """F(b) by linear interpolation on the uniform u = b/(1+b) grid (error < 1e-7)."""
    uu, FF = _smith_F_table()
    b = np.asarray(b, dtype=np.float64)
    pos = (b / (1.0 + b)) * (uu.size - 1)
    k = np.minimum(pos.astype(np.intp), uu.size - 2)
    t = pos - k
    return FF[k] + t * (FF[k + 1] - FF[k])


def smith_lambda(mu, s):
    """Smith's Lambda(mu) for Shepard's slope density (s^2/2pi) exp(-s |slope|) (dimensionless).

    Lambda = (1/a) Int_a^inf (q - a) p1(q) dq, a = cot(theta_v), p1 the 1-D marginal slope density
    (s^2/pi)|q| K1(s|q|) (Heitz 2014 Eq. 72); reduces to F(b)/b with b = s a. Infinite at mu = 0
    (returned as 1e300), 0 at mu = 1.
    """
    mu = np.clip(np.asarray(mu, dtype=np.float64), 0.0, 1.0)
    sin = np.sqrt(np.maximum(1.0 - mu * mu, 0.0))
    b = s * np.minimum(mu / np.maximum(sin, 1e-300), 1e150)
    return np.where(b > 0.0, _smith_F(b) / np.maximum(b, 1e-300), 1e300)


def specular_brdf(params: HapkeParams, geom: Geometry, *, continued: bool = False):
    """Shepard specular BRDF f_s = r_s / mu0 (sr^-1), (..., nb); zeros if params.s is None, and
    0 where the facet is not both lit and seen unless ``continued`` (as `diffuse_brdf`).

    Paper Eq. 2: r_s = R(g/2) P(theta) / (4 mu). Grazing treatment (notes §4-5, docs/physics.md):
    - "smith" (default): times the height-correlated Smith masking-shadowing
      G2 = 1/(1 + Lambda(mu) + Lambda(mu0)) of the same exponential slope density, written as
      f = R P / (4 Q), Q = mu mu0 + (mu F(b_i) sin i + mu0 F(b_e) sin e)/s, finite for mu -> 0
      (r_s -> R P pi s / 8) and reciprocal; s = 0 (no normalisable slope density) gives 0.
    - "paper": no masking, mu and mu0 floored at SPECULAR_MU_FLOOR (bounds the 1/mu divergence).
    A cosine below `geometry.MU_MIN` is taken as 0, as in `diffuse_brdf` (a subnormal one gave NaN).
    """
    geom = geom.horizon_guarded()
    return _masked(_specular_brdf(params, geom), geom, continued)


def _specular_brdf(params: HapkeParams, geom: Geometry):
    nb = params.nbands
    shape = np.shape(geom.mu0) + (nb,)
    if params.s is None:
        return np.zeros(shape)
    s = params.s
    mu0 = np.asarray(geom.mu0, dtype=np.float64)
    mu = np.asarray(geom.mu, dtype=np.float64)
    cj = np.cos(0.5 * np.asarray(geom.g, dtype=np.float64))     # notes §4: facet incidence j = g/2
    if np.all(params.n == params.n[0]):
        R = fresnel(cj, params.n[0])[..., None]                    # same n in every band: once
    else:
        R = fresnel(cj[..., None], params.n)
    P = slope_probability(facet_tilt_cos(geom), s, params.specular_norm)
    if params.specular_masking == "paper":
        # Paper Eq. 2 second term / (J mu0), 1/mu bounded by the documented floor.
        q = 4.0 * np.maximum(mu, SPECULAR_MU_FLOOR) * np.maximum(mu0, SPECULAR_MU_FLOOR)
        return np.broadcast_to(R * (P / q)[..., None], shape).copy()
    if s < 1e-100:   # s = 0 (and subnormal s, where 1/s overflows): every facet masked
        return np.zeros(shape)
    si, se = geom.sin_i, geom.sin_e
    # b = s cot(theta): cot clipped at 1e150 (F(b) = 0 for b >= 40 anyway), no overflow at mu = 1
    Fi = _smith_F(s * np.minimum(mu0 / np.maximum(si, 1e-300), 1e150))
    Fe = _smith_F(s * np.minimum(mu / np.maximum(se, 1e-300), 1e150))
    Q = mu * mu0 + (mu * Fi * si + mu0 * Fe * se) / s
    inv = np.where(Q > 0.0, 1.0 / np.where(Q > 0.0, 4.0 * Q, 1.0), 0.0)
    # Paper Eq. 2 second term x Smith G2, divided by mu0: f = R P G2 / (4 mu mu0) = R P / (4 Q).
    return np.broadcast_to(R * (P * inv)[..., None], shape).copy()


def specular_r(params: HapkeParams, geom: Geometry):
    """Shepard specular bidirectional reflectance r_s (sr^-1), (..., nb) (paper Eq. 2 second term / J)."""
    return np.asarray(geom.mu0)[..., None] * specular_brdf(params, geom)


# ============================================================================================
# Thermal emission (notes §2)
# ============================================================================================

def planck_radiance(wl_um, temperature_k):
    """Planck spectral radiance B_lambda(T) in W m^-2 sr^-1 um^-1; wl in um, T in K (broadcast).

    B = c1 / lambda^5 / (exp(c2/(lambda T)) - 1), c1 = 2hc^2, c2 = hc/k, written as
    c1 lambda^-5 exp(-x)/(1 - exp(-x)) so that no overflow happens at large x = c2/(lambda T).
    """
    wl = np.asarray(wl_um, dtype=np.float64)
    t = np.asarray(temperature_k, dtype=np.float64)
    if np.any(~np.isfinite(wl)) or np.any(wl <= 0):
        raise SSMCInputError("wavelengths must be finite and > 0 um", field="wavelength_um")
    if np.any(~np.isfinite(t)) or np.any(t <= 0):
        raise SSMCInputError("temperatures must be finite and > 0 K", field="temperature")
    lam = wl * 1e-6
    x = _C2 / (lam * t)
    # Planck's law per metre of wavelength, x 1e-6 -> per micrometre.
    return _C1 * lam ** -5 * np.exp(-x) / (-np.expm1(-x)) * 1e-6


def _trapz(y, x, axis=-1):
    y = np.moveaxis(np.asarray(y, dtype=np.float64), axis, -1)
    x = np.asarray(x, dtype=np.float64)
    return np.sum(0.5 * (y[..., 1:] + y[..., :-1]) * np.diff(x), axis=-1)


def band_planck_radiance(band_wavelengths_um, temperature_k, band_weights=None):
    """Band-averaged Planck radiance (W m^-2 sr^-1 um^-1), one value per band -> (..., nb).

    band_wavelengths_um: a sequence of nb 1-D arrays (the band's wavelength samples, um,
    increasing); band_weights: matching spectral response arrays (None = flat). The average is
    Int B srf dlambda / Int srf dlambda (trapezoid rule). temperature_k broadcasts (...,).
    """
    t = np.asarray(temperature_k, dtype=np.float64)
    out = []
    for k, wl in enumerate(band_wavelengths_um):
        wl = np.asarray(wl, dtype=np.float64).ravel()
        if wl.size < 2 or np.any(np.diff(wl) <= 0):
            raise SSMCInputError(f"band {k}: needs >= 2 increasing wavelength samples", field="wavelength_um")
        srf = np.ones_like(wl) if band_weights is None else np.asarray(band_weights[k], dtype=np.float64).ravel()
        if srf.shape != wl.shape or np.any(srf < 0) or not np.any(srf > 0):
            raise SSMCInputError(f"band {k}: response must match the wavelengths, be >= 0 and not all 0",
                                 field="band_weights")
        b = planck_radiance(wl, t[..., None])
        out.append(_trapz(b * srf, wl) / _trapz(srf, wl))
    return np.stack(out, axis=-1)


def directional_emissivity(params: HapkeParams, mu, h_function: str = "exact"):
    """Directional emissivity eps(mu) = gamma H(mu) (Kirchhoff with r_h = 1 - gamma H, notes §2)."""
    _check_h(h_function)
    gam = np.sqrt(1.0 - params.w)
    return gam * _h_bands(np.clip(np.asarray(mu, dtype=np.float64), 0.0, 1.0), params.w, h_function)


def thermal_radiance(params: HapkeParams, mu, temperature_k, wavelength_um=None, *,
                     h_function: str = "exact", planck=None):
    """Thermal radiance gamma H(mu) B_lambda(T) (W m^-2 sr^-1 um^-1), (..., nb) (notes §2).

    The paper's (gamma/pi) H(mu) U(lambda, T) is a radiance when U is the Planck spectral exitance
    pi B_lambda. Give either wavelength_um (nb,) band centres (spectral evaluation) or planck,
    precomputed band radiances (..., nb), e.g. from `band_planck_radiance` (band-averaged).
    Hapke 1984 roughness is not applied to emission (the paper's term). 0 where mu = 0 (a viewer
    behind the facet: Geometry clips its negative cosine to 0).
    """
    mu = np.asarray(mu, dtype=np.float64)
    eps = directional_emissivity(params, mu, h_function) * (mu > 0.0)[..., None]
    if planck is None:
        if wavelength_um is None:
            raise SSMCInputError("thermal emission needs a wavelength per band (um)", field="wavelength_um")
        wl = np.atleast_1d(np.asarray(wavelength_um, dtype=np.float64))
        if wl.shape[-1] != params.nbands:
            raise SSMCInputError(f"{wl.shape[-1]} wavelengths given for {params.nbands} bands", field="wavelength_um")
        planck = planck_radiance(wl, np.asarray(temperature_k, dtype=np.float64)[..., None])
    return eps * planck


# ============================================================================================
# Hemispherical integrals: sky (ambient) light and albedo (paper §4.2)
# ============================================================================================

@functools.lru_cache(maxsize=8)
def _hemi_rule(n_mu: int, n_psi: int):
    y, wy = np.polynomial.legendre.leggauss(n_mu)
    u = 0.5 * (y + 1.0)
    mu_var = u * u                       # mu = u^2 clusters nodes at the horizon (mu ln mu in H)
    wmu = 0.5 * wy * 2.0 * u             # d mu = 2u du
    z, wz = np.polynomial.legendre.leggauss(n_psi)
    psi = 0.5 * np.pi * (z + 1.0)
    wpsi = 0.5 * np.pi * wz * 2.0        # psi in [0, pi], x 2 for the mirror half
    return mu_var, wmu, psi, wpsi


def _hemi_integral(params, mu_fixed, h_function, n_mu, n_psi, fixed_is_view, terms, progress=None):
    _check_h(h_function)
    mu_fixed = np.clip(np.asarray(mu_fixed, dtype=np.float64), 0.0, 1.0)
    shape = mu_fixed.shape
    flat = mu_fixed.ravel()
    mv, wmu, psi, wpsi = _hemi_rule(int(n_mu), int(n_psi))
    out = np.empty((flat.size, params.nbands))
    MV, PS = np.meshgrid(mv, psi, indexing="ij")
    W = (wmu[:, None] * wpsi[None, :])
    chunk = max(1, 65536 // MV.size)
    for a in range(0, flat.size, chunk):
        mf = flat[a:a + chunk][:, None, None] * np.ones_like(MV)
        mvar = np.broadcast_to(MV, mf.shape)
        ps = np.broadcast_to(PS, mf.shape)
        mu0, mu = (mvar, mf) if fixed_is_view else (mf, mvar)
        si = np.sqrt(np.maximum(1 - mu0 ** 2, 0.0))
        se = np.sqrt(np.maximum(1 - mu ** 2, 0.0))
        to_sun = np.stack([si, np.zeros_like(si), mu0], axis=-1)
        to_view = np.stack([se * np.cos(ps), se * np.sin(ps), mu], axis=-1)
        geom = _from_cos_and_vectors(mu0, mu, to_sun, to_view, np.where((si < 1e-12) | (se < 1e-12), 0.0, ps))
        f = np.zeros(mf.shape + (params.nbands,))
        # continued: a horizon cosine of the fixed direction (mu = 0) gives the integral's limit
        if "diffuse" in terms:
            f = f + diffuse_brdf(params, geom, h_function, continued=True)
        if "specular" in terms:
            f = f + specular_brdf(params, geom, continued=True)
        # Int f cos(theta_var) d omega_var = Int_0^1 Int_0^2pi f mu_var dpsi dmu_var.
        out[a:a + chunk] = np.sum(f * (mvar * W)[..., None], axis=(1, 2))
        if progress is not None:
            progress(min(1.0, (a + chunk) / flat.size))
    return out.reshape(shape + (params.nbands,))


def hemispherical_directional_r(params: HapkeParams, mu, h_function: str = "exact", *,
                                n_mu: int = 64, n_psi: int = 64, terms=("diffuse", "specular"), progress=None):
    """Hemispherical-directional reflectance r_hd(mu) (dimensionless), (..., nb) (paper §4.2).

    r_hd(e) = Int r(i, e, psi) d omega_i over the sky hemisphere (Hapke's r_hd, Eq. 10.19 of
    Hapke 1993). Under a uniform sky radiance L_sky the reflected radiance is r_hd * L_sky, so
    this is the radiance factor a shader bakes for the ambient/sky term (a function of mu only;
    tabulate it on mu and interpolate). Gauss-Legendre in mu_0 = u^2 (n_mu) x psi (n_psi):
    1e-7 for smooth surfaces without opposition; a narrow opposition peak (small h) or a sharp
    specular lobe (large s) is resolved less well: raise n_mu / n_psi for those.
    `progress(fraction)` is called after each block of mu values (16 mu per block at 64 x 64).
    """
    return _hemi_integral(params, mu, h_function, n_mu, n_psi, True, terms, progress)


def directional_hemispherical_r(params: HapkeParams, mu0, h_function: str = "exact", *,
                                n_mu: int = 64, n_psi: int = 64, terms=("diffuse", "specular"), progress=None):
    """Directional-hemispherical reflectance (albedo) r_h(mu0) = (1/mu0) Int r mu d omega_e, (..., nb).

    Equals 1 - gamma H(mu0) with exact H, isotropic scattering, no opposition or specular
    (notes §2); by reciprocity r_h(x) = r_hd(x).
    """
    return _hemi_integral(params, mu0, h_function, n_mu, n_psi, False, terms, progress)


# ============================================================================================
# Everything together
# ============================================================================================

def to_quantity(r, mu0, quantity: str, irradiance=None):
    """Convert a bidirectional reflectance r (sr^-1, (..., nb)) to `quantity` (notes §1).

    brdf = r/mu0, reff = pi r/mu0 (0 where mu0 = 0, where r is 0 too), radiance = J r.
    """
    r = np.asarray(r, dtype=np.float64)
    m = np.asarray(mu0, dtype=np.float64)[..., None]
    if quantity == "r":
        return r
    if quantity in ("brdf", "reff"):
        f = np.where(m > 0, r / np.where(m > 0, m, 1.0), 0.0)
        return f if quantity == "brdf" else np.pi * f
    if quantity == "radiance":
        return _irradiance(irradiance, r.shape[-1]) * r
    raise SSMCInputError(f"unknown quantity {quantity!r}; expected one of {', '.join(QUANTITIES)}", field="quantity")


def brdf_scale(quantity: str, mu0, irradiance, nb: int):
    """Factor that turns a BRDF f (sr^-1) into `quantity` (notes §1): brdf 1, reff pi, r mu0,
    radiance J mu0 (J per band, W m^-2 um^-1). `mu0` (..., 1); `quantity` already checked."""
    if quantity == "brdf":
        return 1.0
    if quantity == "reff":
        return np.pi
    if quantity == "r":
        return mu0
    return _irradiance(irradiance, nb) * mu0


def _irradiance(j, nb):
    if j is None:
        raise SSMCInputError("quantity 'radiance' needs the irradiance J per band (W m^-2 um^-1)",
                             field="irradiance")
    j = np.asarray(j, dtype=np.float64)
    if j.ndim >= 1 and j.shape[-1] not in (1, nb):
        raise SSMCInputError(f"{j.shape[-1]} irradiance values given for {nb} bands", field="irradiance")
    if not np.all(np.isfinite(j)) or np.any(j < 0):
        raise SSMCInputError("irradiance must be finite and >= 0 (W m^-2 um^-1)", field="irradiance")
    return j


#: evaluate() computes the BRDFs in chunks of this many geometries, so the temporaries do not grow
#: with the terrain size (benchmarks/bench_physics.py measures the peak: 171 MiB chunked against
#: 238 MiB in one block for 10^6 geometries x 3 bands, outputs included).
EVAL_CHUNK = 1 << 19


def _brdfs_chunked(params, geom, h_function):
    shape = np.shape(geom.mu0)
    n = int(np.prod(shape))
    if n <= EVAL_CHUNK:
        return diffuse_brdf(params, geom, h_function), specular_brdf(params, geom)
    flat = Geometry(*(np.broadcast_to(np.asarray(getattr(geom, f.name), dtype=np.float64), shape).reshape(-1)
                      for f in dataclasses.fields(geom)))
    fd = np.empty((n, params.nbands))
    fs = np.empty((n, params.nbands))
    for a in range(0, n, EVAL_CHUNK):
        part = flat[a:a + EVAL_CHUNK]
        fd[a:a + EVAL_CHUNK] = diffuse_brdf(params, part, h_function)
        fs[a:a + EVAL_CHUNK] = specular_brdf(params, part)
    return fd.reshape(shape + (params.nbands,)), fs.reshape(shape + (params.nbands,))


def evaluate(params: HapkeParams, geom: Geometry, *, h_function: str = "exact", quantity: str = "r",
             irradiance=None, temperature_k=None, wavelength_um=None, planck=None) -> Terms:
    """Evaluate paper Eq. 2 term by term at `geom` for every band -> Terms, each (..., nb).

    quantity: "r" (sr^-1), "brdf" (sr^-1), "reff" (1) or "radiance" (W m^-2 sr^-1 um^-1, needs
    irradiance J per band in W m^-2 um^-1). Thermal emission (radiance only) is included when a
    temperature is given (argument, else params.temperature_k) together with wavelength_um (nb,)
    band centres (spectral) or planck, band radiances from `band_planck_radiance` (band-averaged).
    Every quantity and every term is 0 where the facet is not lit and seen (`visible`: the
    reflected terms) or not seen (mu = 0: the thermal term), docs/physics.md "Visibility".
    """
    _check_h(h_function)
    if quantity not in QUANTITIES:
        raise SSMCInputError(f"unknown quantity {quantity!r}; expected one of {', '.join(QUANTITIES)}",
                             field="quantity")
    if temperature_k is not None and quantity != "radiance":
        raise SSMCInputError("thermal emission is a radiance: use quantity 'radiance' with a temperature",
                             field="temperature")
    nb = params.nbands
    fd, fs = _brdfs_chunked(params, geom, h_function)
    included = ["diffuse"] + (["specular"] if params.s is not None else [])
    scale = brdf_scale(quantity, np.asarray(geom.mu0, dtype=np.float64)[..., None], irradiance, nb)
    diffuse = fd * scale
    specular = fs * scale
    thermal = np.zeros_like(diffuse)
    t = temperature_k if temperature_k is not None else params.temperature_k
    if quantity == "radiance" and t is not None:
        if planck is None and wavelength_um is None:
            raise SSMCInputError("thermal emission needs --wavelength / wavelength_um (one per band, um)",
                                 field="wavelength_um")
        th = thermal_radiance(params, geom.mu, t, wavelength_um, h_function=h_function, planck=planck)
        thermal = np.broadcast_to(th, np.broadcast_shapes(th.shape, diffuse.shape)).astype(np.float64)
        included.append("thermal")
    total = diffuse + specular + thermal
    return Terms(diffuse=diffuse, specular=specular, thermal=thermal, total=total, quantity=quantity,
                 unit=QUANTITY_UNITS[quantity], h_function=h_function, included=tuple(included))
