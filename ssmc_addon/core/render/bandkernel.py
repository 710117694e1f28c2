"""Fast band arithmetic of the Hapke-Shepard model for many samples x many bands (bpy-free, numpy).

Light transport of the paper's Eq. 2 without terrain interreflection does not depend on the band
(which facet is seen, sun visibility, sky view); only the reflectance does. This module evaluates
`core.physics.hapke` for n samples x nb bands with every band-independent factor computed ONCE per
sample and reused across the bands:

- per sample (and per material, since they depend on its scalar parameters h, theta_bar, s,
  specular options): the cosines mu0, mu, the phase angle, the opposition shape h/(h + tan(g/2))
  (B = b0 x that, paper Eq. 2), the Hapke 1984 roughness factors mu0e, mue, S (notes §3,
  `hapke.roughness_shadowing`), the geometric factor mu0e/(mu0e+mue) S / (4 pi mu0), the phase
  function when xi (or b, c) is the same in every band, the whole Shepard specular BRDF when n is
  the same in every band (`hapke.specular_brdf` of a one-band copy: Fresnel, slope probability,
  Smith masking), and the exact-H table index and weight of each H argument;
- per sample and band: only the w-dependent arithmetic, H from per-band columns of the exact table
  (the same columns and linear interpolation as `hfunc.H_bands`, gathered as table rows), and the
  per-band parameters (b0, xi / b, c, n when they vary).

The result equals `core.physics.hapke.evaluate` to rounding (tested to 1e-12 relative over random
geometries and materials, every H choice and the notes' §5 stability rows), except that facets
turned away from the viewer (mu <= 0) or from the sun (mu0 <= 0) give 0 for every reflected
term in every quantity (docs/physics.md; issue #12 item 16).

`band_radiance` adds what a deferred render needs: per-sample radiance
L = J r(i, e, psi) vis + E_sky q(mu) V_d + thermal (W m^-2 sr^-1 um^-1), with the same sky
physics as the shaders (docs/shaders.md: q = r_hd(mu)/pi for a uniform sky) and the sky-view
factor V_d (`core.terrain.skyview`) in place of ambient occlusion. q comes from `sky_table` (exact r_hd of
`hapke.hemispherical_directional_r` at nodes in sqrt(mu), interpolated; error documented there).

Throughput: benchmarks/bench_bandkernel.py (side by side with core.physics.hapke.evaluate). Pure numpy;
no compiled code.
"""
from __future__ import annotations

import dataclasses
import functools
import math
import types

import numpy as np

from ...errors import SSMCInputError
from ..physics import hapke, hfunc
from ..physics.geometry import Geometry, _from_cos_and_vectors, geometry_from_vectors
from ..physics.params import HapkeParams

__all__ = ["evaluate", "brdf_bands", "band_radiance", "Blocking", "sky_table", "SkyTable", "TERMS", "BLOCK_ELEMENTS",
           "SKY_TABLE_NODES", "SKY_TABLE_MAX_ERROR", "SKY_QUADRATURE_TOL", "SKY_QUADRATURE_MAX", "sky_factor"]

#: Terms band_radiance can include.
TERMS = ("diffuse", "specular", "thermal", "sky")

#: float64 elements per inner block (rows = BLOCK_ELEMENTS // nb samples, 16..4096): the block's
#: few scratch arrays (128 KiB each) stay in the cache while every band-dependent step runs.
BLOCK_ELEMENTS = 16384
#: The same for band_radiance's blocks of mixed materials (`_stacked_rows`; rows a multiple of the
#: samples per pixel): larger, as fewer numpy calls per sample-band outweigh the cache there
#: (`python benchmarks/bench_bandkernel.py --mixed-only`: 4 materials, 224 bands, 1 thread: 0.21 s
#: at 65536 against 0.26 s at 16384; 0.15 s on 2 threads; the per-material path 0.27 s).
STACK_BLOCK_ELEMENTS = 65536
#: band_radiance's Blocking(arithmetic=...): the float type of the band-dependent steps
PRECISIONS = {"float64": np.float64, "float32": np.float32}
#: Stated bound on |L_float32 - L_float64| / max(L_float64 of the sample's bands) (tests/core/test_bandkernel.py)
PRECISION_FLOAT32_RTOL = 2e-6

_FOUR_PI = 4.0 * math.pi


# ============================================================================================
# Per-material constants (band-dependent, sample-independent)
# ============================================================================================

@functools.lru_cache(maxsize=16)
def _exact_rows(gammas: tuple) -> np.ndarray:
    """(NFINE, nb) exact-H table: column b is hfunc's fine column for gamma_b (same nodes, same
    values), laid out as rows so that one gather fetches every band of a sample."""
    return hfunc.exact_rows(gammas)


class _Material:
    """Band constants of one HapkeParams for one H method."""

    def __init__(self, params: HapkeParams, h_function: str):
        hapke._check_h(h_function)
        self.params = params
        self.h_function = h_function
        self.nb = params.nbands
        w = params.w
        self.w = w
        self.wq = w / _FOUR_PI
        self.b0 = params.b0_effective
        self.h = float(params.h)
        if not params.uniform_theta_bar:
            # the public entry points split such a material into its bands' roughness groups
            # (_roughness_groups) before they get here; one mean slope per material from here on
            raise SSMCInputError(f"a mean slope per band ({params.theta_bar_band_deg.tolist()} deg) reached the "
                                 "one-roughness band constants", field="theta_bar_band_deg")
        self.theta_bar = math.radians(float(params.theta_bar_per_band[0]))
        gam = hfunc.gamma_of_w(w)
        self.gamma = gam
        if h_function == "exact":
            self.htab = _exact_rows(tuple(float(g) for g in gam))
        elif h_function == "hapke2002":
            r0 = (1.0 - gam) / (1.0 + gam)
            wc = np.clip(w, 0.0, 1.0)
            self.wr0 = wc * r0
            self.w_half = 0.5 * wc
        # phase function: once per sample when the same in every band
        if params.phase == "hg1":
            self.phase_uniform = bool(np.all(params.xi == params.xi[0]))
        else:
            self.phase_uniform = bool(np.all(params.b == params.b[0]) and np.all(params.c == params.c[0]))
        self.phase1 = _one_band(params) if self.phase_uniform else None
        # specular: once per sample when n is the same in every band
        self.has_spec = params.s is not None
        self.spec_uniform = self.has_spec and bool(np.all(params.n == params.n[0]))
        self.spec1 = _one_band(params) if self.spec_uniform else None

    # ---- H for every band at per-sample cosines x (m,) -> (m, nb)
    def h_index(self, x):
        if self.h_function == "exact":
            return hfunc._linear_index(x)
        return np.clip(np.asarray(x, dtype=np.float64), 0.0, None)

    def H(self, idx, out, tmp):
        """H(x, w_b) into out (m, nb); idx from h_index (m,) (table index and weight, or x)."""
        if self.h_function == "exact":
            return _interp_rows(self.htab, idx[0], idx[1], out, tmp)
        x = idx[:, None]
        if self.h_function == "hapke1981":
            # Paper Eq. 2 definitions: H = (1 + 2x)/(1 + 2 gamma x)
            np.multiply(x, 2.0 * self.gamma, out=tmp)
            tmp += 1.0
            np.divide(1.0 + 2.0 * x, tmp, out=out)
            return out
        # Hapke (2002) Eq. 13 (notes §2): 1/(1 - w x (r0 + (1 - 2 r0 x)/2 ln((1 + x)/x))), H(0) = 1,
        # regrouped as 1 / (1 - (w r0) [x (1 - x L)] - (w/2) [x L]), L = ln((1 + x)/x): the brackets
        # are per sample, w r0 and w/2 per band (two outer products instead of eight passes)
        pos = idx > 1e-300
        xs = np.where(pos, idx, 1.0)
        xl = xs * np.log1p(1.0 / xs)
        np.multiply((xs - xs * xl)[:, None], self.wr0, out=tmp)
        np.multiply(xl[:, None], self.w_half, out=out)
        tmp += out
        np.subtract(1.0, tmp, out=tmp)
        np.divide(1.0, tmp, out=out)
        if not np.all(pos):
            out[~pos] = 1.0
        return out


def _interp_rows(tab, k, t, out, tmp):
    """Rows k of a table interpolated linearly towards rows k + 1 with weights t (m,) into out
    (m, nb): c0 + t (c1 - c0), as hfunc's exact H (tmp: scratch of out's shape)."""
    np.take(tab, k, axis=0, out=out, mode="clip")                 # c0 = col[k]
    np.take(tab, k + 1, axis=0, out=tmp, mode="clip")             # col[k + 1]
    tmp -= out
    tmp *= t[:, None]
    out += tmp
    return out


def _one_band(params: HapkeParams) -> HapkeParams:
    """A one-band copy (first band's per-band values) for the band-independent per-sample parts."""
    def first(v):
        return None if v is None else np.asarray(v)[:1]
    return dataclasses.replace(params, w=params.w[:1], b0=first(params.b0), xi=first(params.xi),
                               b=first(params.b), c=first(params.c), n=params.n[:1],
                               theta_bar_band_deg=first(params.theta_bar_band_deg))


@functools.lru_cache(maxsize=16)
def _material(params: HapkeParams, h_function: str) -> _Material:
    return _Material(params, h_function)


def _roughness_groups(materials) -> list | None:
    """None when every material holds one mean slope in all its bands; else the band index arrays
    (in band order) over which every material's mean slope (HapkeParams.theta_bar_per_band) is
    constant: each is evaluated as materials of one roughness and the bands put back in place (the
    bands are independent in the model: only w and the per-band parameters differ)."""
    mats = list(materials)
    if all(p.uniform_theta_bar for p in mats):
        return None
    key = np.stack([p.theta_bar_per_band for p in mats], 0)
    groups: dict = {}
    for b in range(key.shape[1]):
        groups.setdefault(tuple(key[:, b].tolist()), []).append(b)
    return [np.asarray(v, dtype=np.int64) for v in groups.values()]


def _one_roughness(params: HapkeParams, idx) -> HapkeParams:
    """params restricted to the bands idx, over which its mean slope is one value."""
    (_, sub), = params.bands_subset(idx).band_groups()
    return sub


def _last_axis(v, idx, nb):
    """v's values of the bands idx when its last axis is the band axis (else v as given)."""
    if v is None:
        return None
    a = np.asarray(v)
    return a[..., idx] if a.ndim >= 1 and a.shape[-1] == nb else v


# ============================================================================================
# Per-sample factors (band-independent)
# ============================================================================================

@dataclasses.dataclass
class _Factors:
    K: np.ndarray            # (m,) geometric factor of the diffuse BRDF, 0 where masked
    i0: object               # H index of the incidence argument (mu0 or mu0e)
    i1: object               # H index of the emission argument (mu or mue)
    imu: object              # H index of mu for the thermal term (i1 itself when smooth)
    p: np.ndarray | None     # (m,) phase function (uniform phase) or None
    hb: np.ndarray           # (m,) opposition shape h/(h + tan(g/2)) (B = b0 hb)
    spec: np.ndarray | None  # (m,) specular BRDF (uniform n), 0 where masked
    lit: np.ndarray          # (m,) bool: mu0 > 0 and mu > 0


def _factors(mat: _Material, geom: Geometry, need_thermal: bool) -> _Factors:
    # the reflected terms see the cosines through the guard of hapke.diffuse_brdf / specular_brdf
    # (below geometry.MU_MIN: 0; a subnormal cosine overflowed 1 / (mu0 + mu)); the thermal term
    # (imu) keeps mu as given, as hapke.thermal_radiance
    mu_raw = np.asarray(geom.mu, dtype=np.float64)
    geom = geom.horizon_guarded()
    mu0 = geom.mu0
    mu = geom.mu
    lit = (mu0 > 0.0) & (mu > 0.0)
    params = mat.params
    if mat.theta_bar <= 0.0:
        s = mu0 + mu
        # Paper Eq. 2 / mu0: f = (w/4pi) / (mu0 + mu) [...]; 0 where the facet is turned away
        K = np.where(lit, 1.0 / np.where(lit, s, 1.0), 0.0) / _FOUR_PI
        i0 = mat.h_index(mu0)
        i1 = mat.h_index(mu)
        imu = i1 if not need_thermal or np.array_equal(mu, mu_raw) else mat.h_index(mu_raw)
    else:
        rough = hapke.roughness_shadowing(geom, mat.theta_bar)
        se = rough.mu0e + rough.mue
        frac = np.where(se > 0.0, rough.mu0e / np.where(se > 0.0, se, 1.0), 0.0)
        # Notes §3 (Hapke 1984): f = (w/4pi) mu0e/(mu0e+mue) (S/mu0) [...]
        K = np.where(lit, frac * rough.S_over_mu0, 0.0) / _FOUR_PI
        i0 = mat.h_index(rough.mu0e)
        i1 = mat.h_index(rough.mue)
        imu = mat.h_index(mu_raw) if need_thermal else None
    if mat.phase_uniform:
        p = hapke.phase_function(geom.cos_g, mat.phase1)[..., 0]
    else:
        p = None
    if params.h <= 0.0:
        hb = np.zeros_like(mu0)
    else:
        # paper Eq. 2: B = b0 h / (h + tan(g/2)) = b0 x hb
        hb = params.h / (params.h + np.tan(0.5 * np.clip(np.asarray(geom.g, dtype=np.float64), 0.0, np.pi)))
    spec = None
    if mat.spec_uniform:
        spec = np.where(lit, hapke.specular_brdf(mat.spec1, geom)[..., 0], 0.0)
    return _Factors(K=K, i0=i0, i1=i1, imu=imu, p=p, hb=hb, spec=spec, lit=lit)


def _rows(idx, a, b):
    if isinstance(idx, tuple):
        return idx[0][a:b], idx[1][a:b]
    return idx[a:b]


def _hg_rows(a, cg, out, tmp):
    """One Henyey-Greenstein lobe into out (m, nb): the same operations, in the same order, as
    hapke._hg (textbook form; the cancellation-free one below hapke.HG_STABLE_BELOW; paper Eq. 2),
    so the two agree bit for bit."""
    a = np.asarray(a, dtype=np.float64)     # scalar or per band (nb,)
    np.multiply(cg, 2.0 * a, out=tmp)
    tmp += 1.0
    tmp += a * a
    near = None
    if np.any((1.0 - np.abs(a)) ** 2 < hapke.HG_STABLE_BELOW):
        near = tmp < hapke.HG_STABLE_BELOW
    np.power(tmp, 1.5, out=tmp)
    np.divide(1.0 - a * a, tmp, out=out)
    if near is not None and near.any():
        out[near] = hapke._hg_stable(np.broadcast_to(a, out.shape)[near], np.broadcast_to(cg, out.shape)[near])
    return out


def _phase_rows(mat: _Material, cos_g, out, tmp):
    """Per-band phase function p (m, nb) into out (paper Eq. 2 hg1; Hapke 2012 Eq. 6.18 dhg)."""
    params = mat.params
    cg = cos_g[:, None]
    if params.phase == "hg1":
        return _hg_rows(params.xi, cg, out, tmp)
    b, c = params.b, params.c
    _hg_rows(-b, cg, out, tmp)
    out *= 0.5 * (1.0 + c)
    fwd = np.empty_like(out)
    _hg_rows(b, cg, fwd, tmp)
    fwd *= 0.5 * (1.0 - c)
    out += fwd
    return out


def _diffuse_inner_rows(mat: _Material, fac: _Factors, cos_g, a, b, out, t1, t2, t3):
    """[p(g)(1 + B(g)) + H(mu0e) H(mue) - 1] of rows a:b into out (m, nb) (f_d = (w/4pi) K x that);
    t1, t2, t3 scratch of the same shape. On return t1 holds H of the emission argument (mu, or
    mue when rough)."""
    mat.H(_rows(fac.i0, a, b), out, t1)                    # H(mu0e)
    mat.H(_rows(fac.i1, a, b), t1, t2)                     # H(mue)
    out *= t1                                              # H(mu0e) H(mue)
    hb = fac.hb[a:b, None]
    if fac.p is not None:
        p = fac.p[a:b, None]
        # p (1 + b0 hb) + HH - 1 = HH + (p - 1) + (p hb) b0
        np.multiply(p * hb, mat.b0, out=t2)
        out += t2
        out += p - 1.0
    else:
        _phase_rows(mat, cos_g[a:b], t2, t3)
        np.multiply(hb, mat.b0, out=t3)
        t3 += 1.0
        t2 *= t3                                           # p (1 + B)
        out += t2
        out -= 1.0
    return out


def _diffuse_rows(mat: _Material, fac: _Factors, cos_g, a, b, out, t1, t2, t3):
    """Diffuse BRDF f_d (sr^-1) of rows a:b into out (m, nb) (see _diffuse_inner_rows)."""
    _diffuse_inner_rows(mat, fac, cos_g, a, b, out, t1, t2, t3)
    # x (w/4pi) x geometric factor (0 where masked)
    out *= fac.K[a:b, None]
    out *= mat.w
    return out


# ============================================================================================
# evaluate(): the drop-in fast equivalent of core.physics.hapke.evaluate
# ============================================================================================

def _flat_geometry(geom: Geometry):
    shape = np.shape(geom.mu0)
    flat = Geometry(*(np.broadcast_to(np.asarray(getattr(geom, f.name), dtype=np.float64), shape).reshape(-1)
                      for f in dataclasses.fields(geom)))
    return shape, flat


def brdf_bands(params: HapkeParams, geom: Geometry, *, h_function: str = "exact", rows: int | None = None,
               progress=None):
    """(f_d, f_s): diffuse (with opposition and roughness) and specular BRDFs (sr^-1), each (..., nb),
    equal to `hapke.diffuse_brdf` / `hapke.specular_brdf` (0 where mu0 <= 0 or mu <= 0)."""
    groups = _roughness_groups([params])
    if groups is not None:
        parts = [(idx, brdf_bands(_one_roughness(params, idx), geom, h_function=h_function, rows=rows))
                 for idx in groups]
        fd = np.empty(parts[0][1][0].shape[:-1] + (params.nbands,))
        fs = np.empty_like(fd)
        for idx, (a, b) in parts:
            fd[..., idx], fs[..., idx] = a, b
        return fd, fs
    mat = _material(params, h_function)
    shape, g = _flat_geometry(geom)
    n, nb = g.mu0.shape[0], mat.nb
    fd = np.empty((n, nb))
    fs = np.zeros((n, nb))
    _brdf_into(mat, g, fd, fs, rows, progress)
    return fd.reshape(shape + (nb,)), fs.reshape(shape + (nb,))


def _diffuse_into(mat, fac, g, fd, rows=None, progress=None):
    """The diffuse BRDF of every sample into fd (n, nb), block by block."""
    n, nb = fd.shape
    m = _block_rows(nb, rows)
    t1, t2, t3 = (np.empty((m, nb)) for _ in range(3))
    cos_g = np.asarray(g.cos_g, dtype=np.float64)
    for a in range(0, n, m):
        b = min(n, a + m)
        k = b - a
        _diffuse_rows(mat, fac, cos_g, a, b, fd[a:b], t1[:k], t2[:k], t3[:k])
        if progress is not None:
            progress(b / n)


def _brdf_into(mat, g, fd, fs, rows, progress, need_thermal=False):
    fac = _factors(mat, g, need_thermal)
    _diffuse_into(mat, fac, g, fd, rows, progress)
    if mat.has_spec:
        if fac.spec is not None:
            fs[...] = fac.spec[:, None]
        else:
            fs[...] = np.where(fac.lit[:, None], hapke.specular_brdf(mat.params, g), 0.0)
    return fac


def _block_rows(nb, rows):
    if rows is None:
        rows = max(16, min(4096, BLOCK_ELEMENTS // max(nb, 1)))
    if isinstance(rows, bool) or not isinstance(rows, (int, np.integer)) or rows < 1:
        raise SSMCInputError(f"rows = {rows!r} must be a positive integer", field="rows")
    return int(rows)


def evaluate(params: HapkeParams, geom: Geometry, *, h_function: str = "exact", quantity: str = "r",
             irradiance=None, temperature_k=None, wavelength_um=None, planck=None, rows: int | None = None,
             progress=None) -> hapke.Terms:
    """`core.physics.hapke.evaluate` (same arguments, same Terms), with the band-independent factors computed
    once per sample. Reflected terms are 0 where mu0 <= 0 or mu <= 0 in every quantity."""
    hapke._check_h(h_function)
    if quantity not in hapke.QUANTITIES:
        raise SSMCInputError(f"unknown quantity {quantity!r}; expected one of {', '.join(hapke.QUANTITIES)}",
                             field="quantity")
    if temperature_k is not None and quantity != "radiance":
        raise SSMCInputError("thermal emission is a radiance: use quantity 'radiance' with a temperature",
                             field="temperature")
    groups = _roughness_groups([params])
    if groups is not None:
        nb = params.nbands
        parts = [(idx, evaluate(_one_roughness(params, idx), geom, h_function=h_function, quantity=quantity,
                                irradiance=_last_axis(irradiance, idx, nb), temperature_k=temperature_k,
                                wavelength_um=_last_axis(wavelength_um, idx, nb), planck=_last_axis(planck, idx, nb),
                                rows=rows)) for idx in groups]
        t0 = parts[0][1]
        arrs = {}
        for name in ("diffuse", "specular", "thermal", "total"):
            a = np.empty(np.shape(getattr(t0, name))[:-1] + (nb,))
            for idx, t in parts:
                a[..., idx] = getattr(t, name)
            arrs[name] = a
        return hapke.Terms(**arrs, quantity=quantity, unit=t0.unit, h_function=h_function, included=t0.included)
    mat = _material(params, h_function)
    nb = mat.nb
    shape, g = _flat_geometry(geom)
    n = g.mu0.shape[0]
    t = temperature_k if temperature_k is not None else params.temperature_k
    thermal_on = quantity == "radiance" and t is not None
    if thermal_on and planck is None and wavelength_um is None:
        raise SSMCInputError("thermal emission needs --wavelength / wavelength_um (one per band, um)",
                             field="wavelength_um")
    fd = np.empty((n, nb))
    fs = np.zeros((n, nb))
    fac = _brdf_into(mat, g, fd, fs, rows, progress, need_thermal=thermal_on)
    scale = hapke.brdf_scale(quantity, g.mu0[:, None], irradiance, nb)
    fd *= scale
    fs *= scale
    thermal = np.zeros_like(fd)
    included = ["diffuse"] + (["specular"] if mat.has_spec else [])
    if thermal_on:
        b = _planck_bands(mat, t, wavelength_um, planck)
        if b.ndim > 1:     # per-sample band radiances (or temperatures): the geometry's shape
            b = np.broadcast_to(b, shape + (nb,)).reshape(n, nb)
        thermal = _thermal(mat, fac, g, None, None, b, rows)
        included.append("thermal")
    total = fd + fs + thermal
    rs = shape + (nb,)
    return hapke.Terms(diffuse=fd.reshape(rs), specular=fs.reshape(rs), thermal=thermal.reshape(rs),
                       total=total.reshape(rs), quantity=quantity, unit=hapke.QUANTITY_UNITS[quantity],
                       h_function=h_function, included=tuple(included))


def _planck_bands(mat, t, wavelength_um, planck):
    if planck is not None:
        return np.asarray(planck, dtype=np.float64)
    wl = np.atleast_1d(np.asarray(wavelength_um, dtype=np.float64))
    if wl.shape[-1] != mat.nb:
        raise SSMCInputError(f"{wl.shape[-1]} wavelengths given for {mat.nb} bands", field="wavelength_um")
    return hapke.planck_radiance(wl, np.asarray(t, dtype=np.float64)[..., None])


def _thermal(mat, fac, g, t, wavelength_um, planck, rows):
    """gamma H(mu) B_lambda(T) (notes §2), (n, nb)."""
    n, nb = g.mu0.shape[0], mat.nb
    b = _planck_bands(mat, t, wavelength_um, planck)
    out = np.empty((n, nb))
    m = _block_rows(nb, rows)
    tmp = np.empty((m, nb))
    for a in range(0, n, m):
        e = min(n, a + m)
        mat.H(_rows(fac.imu, a, e), out[a:e], tmp[:e - a])
    out *= mat.gamma
    out *= (g.mu > 0.0)[:, None]      # 0 where mu <= 0, as hapke.thermal_radiance
    return out * b if b.ndim > 1 else _mul_inplace(out, b)


def _mul_inplace(a, b):
    a *= b
    return a


# ============================================================================================
# Sky: q(mu) = r_hd(mu)/pi tables
# ============================================================================================

#: Nodes of the sky table in t = sqrt(mu) (uniform); cubic Lagrange interpolation between them.
SKY_TABLE_NODES = 65
#: Stated bound on |q_table - q_direct| / max(q) over mu in (0, 1] (tests/core/test_bandkernel.py;
#: measured 4.4e-5 just above mu = 0, where r_hd has H's mu ln mu term, and 1-3e-5 elsewhere, the
#: level of the 64 x 64 quadrature's own error near mu = 1 with an opposition peak; 129 nodes
#: give 1.3e-5). The shader path's degree-6 polynomial is ~1e-4 absolute. This is the
#: interpolation's share; the quadrature's own share is SKY_QUADRATURE_TOL (below).
SKY_TABLE_MAX_ERROR = 5e-5
#: Stated tolerance of the quadrature behind the sky table (`sky_factor`), relative to max q of the
#: band: at every node the n x n rule is doubled until it and the rule of half its size agree to
#: SKY_QUADRATURE_TOL x max q (the difference, an upper estimate of the finer rule's error where
#: the rule converges faster than linearly, is kept as `SkyTable.quadrature["error_estimate"]`).
#: A fixed rule was 23 % off for the glint entry 903 at 32 x 32 (2.6 % at 64 x 64; the grazing
#: view, where its specular lobe sits on the horizon), <= 1e-4 for smooth entries.
SKY_QUADRATURE_TOL = 1e-3
#: Bounded cost: the largest rule (n x n directions) a node is refined to. A node that has not
#: converged there keeps the finest estimate and the table says so (`quadrature["converged"]`).
SKY_QUADRATURE_MAX = 512

_SKY_FINE = 1025


@dataclasses.dataclass(frozen=True)
class SkyTable:
    """q(mu) = r_hd(mu)/pi (dimensionless; I_sky = E_sky q(mu) V_d) on a fine uniform grid in
    t = sqrt(mu): `fine` (_SKY_FINE, nb), linear interpolation at run time (its own error
    against the cubic interpolant: 4.6e-7 of max q measured, well inside SKY_TABLE_MAX_ERROR)."""
    fine: np.ndarray
    h_function: str
    slope: np.ndarray | None = None      # fine[k + 1] - fine[k] (one gather fewer per lookup)
    #: how the node values were integrated (`sky_factor`): tol, the largest rule used, the error
    #: estimate per band (absolute, q units: max over the nodes), converged (every node within tol)
    quadrature: dict | None = dataclasses.field(default=None, compare=False)

    def __post_init__(self):
        if self.slope is None:
            slope = np.zeros_like(self.fine)
            slope[:-1] = self.fine[1:] - self.fine[:-1]
            object.__setattr__(self, "slope", slope)

    def __call__(self, mu):
        """q at cosines mu (m,) -> (m, nb)."""
        m = np.asarray(mu, dtype=np.float64)
        out = np.empty(m.shape + (self.fine.shape[1],))
        tmp = np.empty_like(out)
        return _sky_rows(self, _sky_index(m), out, tmp)


def _sky_index(mu):
    pos = np.sqrt(np.clip(mu, 0.0, 1.0)) * (_SKY_FINE - 1)
    k = np.minimum(pos.astype(np.intp), _SKY_FINE - 2)
    return k, pos - k


def _sky_rows(tab: SkyTable, idx, out, tmp):
    return _slope_rows(tab.fine, tab.slope, idx[0], idx[1], out, tmp)


def _slope_rows(fine, slope, k, t, out, tmp):
    """fine[k] + t slope[k] into out (m, nb): linear interpolation on a table with its slopes."""
    np.take(fine, k, axis=0, out=out, mode="clip")
    np.take(slope, k, axis=0, out=tmp, mode="clip")
    tmp *= t[:, None]
    out += tmp
    return out


def _hemi_r_hd(params: HapkeParams, mu, h_function, n_mu=64, n_psi=64, progress=None, part="all"):
    """r_hd(mu) (dimensionless, (len(mu), nb)) by the quadrature of hapke.hemispherical_directional_r
    (same rule, same geometry), the BRDF from this module's kernel (equal to rounding).
    part: "all" (diffuse + specular), "diffuse" or "specular" alone (their sum is "all" to rounding;
    the specular term depends on neither w nor the roughness, paper Eq. 2 second term)."""
    groups = _roughness_groups([params])
    if groups is not None:
        out = np.empty((np.size(mu), params.nbands))
        for idx in groups:
            out[:, idx] = _hemi_r_hd(_one_roughness(params, idx), mu, h_function, n_mu, n_psi, part=part)
        return out
    mv, wmu, psi, wpsi = hapke._hemi_rule(int(n_mu), int(n_psi))
    MV, PS = np.meshgrid(mv, psi, indexing="ij")
    W = (wmu[:, None] * wpsi[None, :])
    mu = np.clip(np.asarray(mu, dtype=np.float64).ravel(), 0.0, 1.0)
    out = np.empty((mu.size, params.nbands))
    mat = _material(params, h_function)
    wq = (MV * W).ravel()                    # weight x cos(theta_i) of each sky direction
    nq = wq.size
    per = max(1, 8192 // nq)                 # mu values per block
    # smooth surface, one phase function for every band: the band-dependent part of the sum over
    # the rule factorises (paper Eq. 2: f = w K [H(mu0) H(mu) + (p - 1) + b0 p hb], K and p, hb per
    # direction, H(mu) per mu value, H(mu0) only at the rule's n_mu incidence cosines), so
    # Int f mu0 d omega = w [H(mu) (A @ H(mu_i)) + sum wq K (p - 1) + b0 sum wq K p hb], A the
    # psi-sums of wq K: no (directions x bands) array (224 bands: ~1 ms a mu value instead of ~20);
    # equal to the direction-by-direction sum to rounding (tests/core/test_bandkernel.py)
    separable = mat.theta_bar <= 0.0 and mat.phase_uniform
    if separable:
        n_i = mv.size
        h_i = mat.H(mat.h_index(mv), np.empty((n_i, mat.nb)), np.empty((n_i, mat.nb)))   # H(mu_i) per band
        b0 = np.broadcast_to(np.asarray(mat.b0, dtype=np.float64), (mat.nb,))
        per = max(1, 262144 // nq)
    for a in range(0, mu.size, per):
        mf = mu[a:a + per][:, None, None] * np.ones_like(MV)
        k = mf.shape[0]
        mvar = np.broadcast_to(MV, mf.shape)
        ps = np.broadcast_to(PS, mf.shape)
        mu0, mue = mvar, mf
        si = np.sqrt(np.maximum(1 - mu0 ** 2, 0.0))
        se = np.sqrt(np.maximum(1 - mue ** 2, 0.0))
        to_sun = np.stack([si, np.zeros_like(si), mu0], axis=-1)
        to_view = np.stack([se * np.cos(ps), se * np.sin(ps), mue], axis=-1)
        geom = _from_cos_and_vectors(mu0, mue, to_sun, to_view, np.where((si < 1e-12) | (se < 1e-12), 0.0, ps))
        _, g = _flat_geometry(geom)
        if part == "specular":
            res = np.zeros((k, mat.nb))
            if mat.has_spec:
                lit = (np.asarray(g.mu0) > 0.0) & (np.asarray(g.mu) > 0.0)
                if mat.spec_uniform:      # as _factors' spec: the same specular BRDF in every band
                    fs1 = np.where(lit, hapke.specular_brdf(mat.spec1, g)[..., 0], 0.0)
                    res += (fs1.reshape(k, nq) @ wq)[:, None]
                else:
                    fs = np.where(lit[..., None], hapke.specular_brdf(mat.params, g), 0.0)
                    res += np.matmul(wq, fs.reshape(k, nq, mat.nb))
            out[a:a + per] = res
            if progress is not None:
                progress(min(1.0, (a + per) / mu.size))
            continue
        fac = _factors(mat, g, False)
        if separable:
            wk = (fac.K.reshape(k, nq) * wq).reshape(k, mv.size, -1)           # wq K per direction
            h_mu = mat.H(mat.h_index(mu[a:a + per]), np.empty((k, mat.nb)), np.empty((k, mat.nb)))
            res = (wk.sum(axis=2) @ h_i) * h_mu                                # H(mu) sum wq K H(mu0)
            res += (wk * (fac.p.reshape(wk.shape) - 1.0)).sum(axis=(1, 2))[:, None]
            res += (wk * (fac.p * fac.hb).reshape(wk.shape)).sum(axis=(1, 2))[:, None] * b0
            res *= mat.w
        else:
            fd = np.empty((g.mu0.size, mat.nb))
            _diffuse_into(mat, fac, g, fd)
            # Int f cos(theta_i) d omega_i as the weighted sum over the rule (BLAS), per mu value
            res = np.matmul(wq, fd.reshape(k, nq, mat.nb))
        if mat.has_spec and part == "all":
            if fac.spec is not None:          # the same specular BRDF in every band
                res += (fac.spec.reshape(k, nq) @ wq)[:, None]
            else:
                fs = np.where(fac.lit[:, None], hapke.specular_brdf(mat.params, g), 0.0)
                res += np.matmul(wq, fs.reshape(k, nq, mat.nb))
        out[a:a + per] = res
        if progress is not None:
            progress(min(1.0, (a + per) / mu.size))
    return out


_SKY_CACHE: dict = {}
_SPEC_SKY_CACHE: dict = {}     # sky_factor's specular part, keyed by what it depends on
_SKY_CACHE_SIZE = 16


def sky_factor(params: HapkeParams, mu, h_function: str = "exact", *, n_mu: int = 64, n_psi: int = 64,
               tol: float = SKY_QUADRATURE_TOL, n_max: int = SKY_QUADRATURE_MAX, progress=None):
    """q(mu) = r_hd(mu)/pi (dimensionless, (m, nb)) by a converging rule (`_hemi_r_hd`'s Gauss
    rule in mu0 = u^2 x psi): the n_mu x n_psi rule and the one of half its size at every mu; where
    they differ by more than tol x max q of the band (max over these mu), both sizes are doubled at
    that mu and at its neighbours in mu, until they agree or the rule would exceed n_max x n_max.
    (The neighbours: two rules that miss a narrow lobe can agree by accident at one mu -- measured
    on 903 at mu = 0.07: 32 and 64 agreed to 6e-4 with 64 1.6e-3 off -- not at three in a row.)
    A material with a specular term has its diffuse and specular parts converged apart, each to
    tol/2 of its own max q (see the body). Returns (q, error estimate (m, nb): |q_n - q_n'| of the
    last doubling (summed over the parts), n (m,): the largest rule size used per mu, converged:
    every mu within tol)."""
    mu_in = np.clip(np.asarray(mu, dtype=np.float64).ravel(), 0.0, 1.0)
    order = np.argsort(mu_in, kind="stable")
    mu = mu_in[order]
    tol = float(tol)
    if not (math.isfinite(tol) and tol > 0):
        raise SSMCInputError(f"must be a positive number, got {tol!r}", field="tol")
    n_mu, n_psi, n_max = int(n_mu), int(n_psi), int(n_max)
    if params.s is None:
        q, err, used, converged = _converging_rule(params, mu, h_function, n_mu, n_psi, tol, n_max, "all", progress)
    else:
        # diffuse and specular parts apart, each to tol/2 of its own max q (both >= 0, so the sum is
        # within tol x max q of the total): the smooth diffuse part stays at the caller's rule, only the
        # narrow specular lobe is refined, and that part, independent of w and roughness (paper Eq. 2
        # second term), is cached across materials differing only in those (w retrieval's w grid)
        qd, ed, ud, cd = _converging_rule(params, mu, h_function, n_mu, n_psi, 0.5 * tol, n_max, "diffuse",
                                          None if progress is None else (lambda f: progress(0.5 * f)))
        key = (float(params.s), np.asarray(params.n, np.float64).tobytes(), params.specular_norm,
               params.specular_masking, params.nbands, mu.tobytes(), n_mu, n_psi, 0.5 * tol, n_max)
        hit = _SPEC_SKY_CACHE.get(key)
        if hit is None:
            hit = _converging_rule(params, mu, h_function, n_mu, n_psi, 0.5 * tol, n_max, "specular", None)
            if len(_SPEC_SKY_CACHE) >= _SKY_CACHE_SIZE:
                _SPEC_SKY_CACHE.pop(next(iter(_SPEC_SKY_CACHE)))
            _SPEC_SKY_CACHE[key] = hit
        qs, es, us, cs = hit
        q, err, used, converged = qd + qs, ed + es, np.maximum(ud, us), cd and cs
    if progress is not None:
        progress(1.0)
    back = np.empty_like(order)
    back[order] = np.arange(order.size)
    return q[back], err[back], used[back], converged


def _converging_rule(params, mu, h_function, n_mu, n_psi, tol, n_max, part, progress):
    """`sky_factor`'s refinement of one part ("all", "diffuse", "specular") of q at sorted mu."""
    coarse = _hemi_r_hd(params, mu, h_function, max(n_mu // 2, 1), max(n_psi // 2, 1), part=part) / math.pi
    q = _hemi_r_hd(params, mu, h_function, n_mu, n_psi,
                   None if progress is None else (lambda f: progress(0.8 * f)), part=part) / math.pi
    err = np.abs(q - coarse)
    used = np.full(mu.size, max(n_mu, n_psi))
    scale = np.max(np.abs(q), axis=0) if q.size else np.zeros(params.nbands)

    def pending(idx):
        bad = idx[np.any(err[idx] > tol * scale, axis=1)]
        return np.unique(np.clip(np.concatenate([bad - 1, bad, bad + 1]), 0, mu.size - 1)), bad.size

    todo, n_bad = pending(np.arange(mu.size))
    while n_bad and 2 * max(n_mu, n_psi) <= n_max:
        n_mu, n_psi = 2 * n_mu, 2 * n_psi
        new = _hemi_r_hd(params, mu[todo], h_function, n_mu, n_psi, part=part) / math.pi
        err[todo] = np.abs(new - q[todo])
        q[todo] = new
        used[todo] = max(n_mu, n_psi)
        scale = np.max(np.abs(q), axis=0)
        todo, n_bad = pending(todo)
    if progress is not None:
        progress(1.0)
    return q, err, used, not n_bad


def _sky_table_cached(params: HapkeParams, h_function: str, n_mu: int, n_psi: int, progress=None) -> SkyTable:
    key = (params, h_function, n_mu, n_psi)
    tab = _SKY_CACHE.get(key)
    if tab is None:
        tab = _sky_table_build(params, h_function, n_mu, n_psi, progress)
        if len(_SKY_CACHE) >= _SKY_CACHE_SIZE:
            _SKY_CACHE.pop(next(iter(_SKY_CACHE)))
        _SKY_CACHE[key] = tab
    return tab


def _sky_table_build(params: HapkeParams, h_function: str, n_mu: int, n_psi: int, progress=None) -> SkyTable:
    t = np.linspace(0.0, 1.0, SKY_TABLE_NODES)
    # uniform sky radiance L = E_sky / pi: I = r_hd(mu) L = E_sky q(mu), q = r_hd/pi (paper §4.2);
    # the node at mu = 0 holds the grazing limit (taken at mu = 1e-12: r_hd - r_hd(0) ~ mu ln mu),
    # not the 0 of a facet seen exactly edge-on, so that interpolation near mu = 0 is right
    # (nodes, nb), the rule refined per node until it meets SKY_QUADRATURE_TOL (sky_factor)
    q, err, used, converged = sky_factor(params, np.maximum(t * t, 1e-12), h_function, n_mu=n_mu, n_psi=n_psi,
                                         progress=progress)
    i0, ws = hfunc._lagrange4(np.linspace(0.0, 1.0, _SKY_FINE), SKY_TABLE_NODES)
    fine = sum(wk[:, None] * q[i0 + k] for k, wk in enumerate(ws))
    fine = np.ascontiguousarray(fine)
    fine.setflags(write=False)
    quad = {"tol": SKY_QUADRATURE_TOL, "rule_start": [int(n_mu), int(n_psi)], "rule_max": int(used.max()),
            "error_estimate": [float(v) for v in err.max(axis=0)], "converged": bool(converged)}
    return SkyTable(fine=fine, h_function=h_function, quadrature=quad)


def sky_table(params: HapkeParams, h_function: str = "exact", *, n_mu: int = 64, n_psi: int = 64,
              progress=None) -> SkyTable:
    """The sky factor q(mu) = r_hd(mu)/pi of a material for every band (cached per material).

    r_hd (`hapke.hemispherical_directional_r`'s quadrature, starting from its n_mu x n_psi rule and
    refined per node until it meets SKY_QUADRATURE_TOL: `sky_factor`) at SKY_TABLE_NODES nodes
    uniform in t = sqrt(mu), 4-point Lagrange interpolation onto a 1025-node grid in t, linear at
    run time. Error: interpolation <= SKY_TABLE_MAX_ERROR x max q over mu in (0, 1] (tested; the
    node at mu = 0 holds the grazing limit) plus the quadrature's, <= SKY_QUADRATURE_TOL x max q
    when `quadrature["converged"]` (tested against an independent quadrature on the glint entry
    903 and held-out entries; a fixed 32 x 32 rule was 23 % off for 903). Smooth materials keep
    the caller's rule (its half-size check costs a quarter more); a narrow lobe is refined at the
    nodes that need it, at most SKY_QUADRATURE_MAX x SKY_QUADRATURE_MAX.
    progress(fraction) is called while a new table is computed (224 bands: ~0.35 CPU-s with a 32 x 32
    rule, ~2.7 with the default 64 x 64).
    """
    hapke._check_h(h_function)
    return _sky_table_cached(params, h_function, int(n_mu), int(n_psi), progress)


# ============================================================================================
# band_radiance(): per-sample, per-band radiance for the deferred render
# ============================================================================================

def _unit_rows(v, n, name):
    a = np.asarray(v, dtype=np.float64)
    if a.shape == (3,):
        a = np.broadcast_to(a, (n, 3))
    if a.shape != (n, 3) or not np.all(np.isfinite(a)):
        raise SSMCInputError(f"{name} must be finite (3,) or ({n}, 3) vectors, got shape {a.shape}", field=name)
    return a


def _per_sample(v, n, name, default):
    if v is None:
        return np.full(n, default)
    a = np.asarray(v, dtype=np.float64).reshape(-1)
    if a.shape != (n,) or not np.all(np.isfinite(a)) or np.any(a < 0) or np.any(a > 1):
        raise SSMCInputError(f"{name} must be ({n},) values in [0, 1]", field=name)
    return a


@dataclasses.dataclass(frozen=True)
class Blocking:
    """How band_radiance cuts and runs its work (the result does not depend on it, except
    `arithmetic`, within PRECISION_FLOAT32_RTOL).

    chunk_samples: samples per outer chunk, the unit of work of one thread and of one progress
      call (rounded down to a multiple of samples_per_pixel, at least one pixel; with threads > 1
      cut so that every thread gets at least one chunk of equal size). Was `chunk`.
    block_rows: samples per inner block, whose scratch arrays of block_rows x nb values (8 bytes
      each in float64, 4 in float32) stay in the CPU cache while every band-dependent step runs;
      None: BLOCK_ELEMENTS // nb (16..4096; 128 KiB per array), STACK_BLOCK_ELEMENTS // nb for
      blocks of mixed materials. Was `rows`.
    threads: worker threads over the chunks (numpy releases the GIL in its loops).
    arithmetic: the float type of the band-dependent steps, "float64" (the core's) or "float32"
      (tables, per-band vectors and blocks in float32: half the memory traffic; relative rounding
      of the result ~1e-7, PRECISION_FLOAT32_RTOL, the resolution of the float32 EXR that stores
      it). It applies where every material of the call can be stacked (`_stackable`); others stay
      float64. Was `precision`.
    """
    chunk_samples: int = 8192
    block_rows: int | None = None
    threads: int = 1
    arithmetic: str = "float64"

    def checked(self) -> "Blocking":
        if self.arithmetic not in PRECISIONS:
            raise SSMCInputError(f"arithmetic {self.arithmetic!r}: expected one of {', '.join(PRECISIONS)}",
                                 field="blocking.arithmetic")
        t = self.threads
        if isinstance(t, bool) or not isinstance(t, (int, np.integer)) or t < 1:
            raise SSMCInputError(f"threads = {t!r} must be a positive integer", field="blocking.threads")
        return self


@dataclasses.dataclass
class _RadianceInputs:
    """band_radiance's per-sample inputs, checked: n samples in pixels of k, nb bands."""
    codes: np.ndarray        # (n,) integer SSMC codes, < 0 background
    normal: np.ndarray       # (n, 3)
    to_sun: np.ndarray       # (n, 3)
    to_view: np.ndarray      # (n, 3)
    vis: np.ndarray          # (n,) sun visibility 0..1
    svf: np.ndarray          # (n,) sky-view factor 0..1
    direct: np.ndarray       # (nb,) J, W m^-2 um^-1
    esky: np.ndarray         # (nb,) E_sky, W m^-2 um^-1
    terms: tuple
    n: int
    nb: int
    k: int                   # samples per pixel


def _radiance_inputs(codes, normal, to_sun, to_view, vis, svf, bands, illumination, h_function, terms,
                     samples_per_pixel) -> _RadianceInputs:
    """band_radiance's inputs checked and broadcast (SSMCInputError naming the argument)."""
    terms = tuple(terms)
    for t in terms:
        if t not in TERMS:
            raise SSMCInputError(f"unknown term {t!r}; expected some of {', '.join(TERMS)}", field="terms")
    hapke._check_h(h_function)
    codes = np.asarray(codes).reshape(-1)
    if codes.dtype.kind not in "iu":
        raise SSMCInputError("codes must be integers (negative: background)", field="codes")
    n = codes.shape[0]
    nb = len(bands)
    direct = np.asarray(illumination.direct, dtype=np.float64).reshape(-1)
    esky = np.asarray(illumination.sky, dtype=np.float64).reshape(-1)
    inp = _RadianceInputs(codes=codes, normal=_unit_rows(normal, n, "normal"), to_sun=_unit_rows(to_sun, n, "to_sun"),
                          to_view=_unit_rows(to_view, n, "to_view"), vis=_per_sample(vis, n, "vis", 1.0),
                          svf=_per_sample(svf, n, "svf", 1.0), direct=direct, esky=esky, terms=terms, n=n, nb=nb,
                          k=int(samples_per_pixel))
    if direct.shape != (nb,) or esky.shape != (nb,):
        raise SSMCInputError(f"illumination has {direct.shape[0]} direct / {esky.shape[0]} sky values for {nb} bands",
                             field="illumination")
    if inp.k < 1 or n % inp.k:
        raise SSMCInputError(f"{n} samples are not a whole number of pixels of {inp.k} samples",
                             field="samples_per_pixel")
    return inp


def _chunk_samples(n, k, blocking: Blocking) -> int:
    """Samples per outer chunk: a whole number of pixels; with threads, at least one chunk per
    thread, of equal size (the result does not depend on the chunks)."""
    chunk = max(k, (int(blocking.chunk_samples) // k) * k)
    if blocking.threads > 1:
        per_thread = -(-n // int(blocking.threads))
        chunk = min(chunk, max(k, -(-per_thread // k) * k))
    return chunk


def _radiance_materials(materials_by_code, present, inp: _RadianceInputs, bands, h_function, temperature_k,
                        sky_tables):
    """Per present code: the material's band constants, its Planck radiance (thermal term, W m^-2
    sr^-1 um^-1 per band) and its sky table (sky term). -> (mats, planck, sky_tabs) dicts by code."""
    wl = np.array([float(b.center_um) for b in bands])
    mats, planck, sky_tabs = {}, {}, {}
    for c in present:
        p = materials_by_code.get(c)
        if p is None:
            raise SSMCInputError(f"SSMC code {c} has no material", entry=str(c), field="code")
        if p.nbands != inp.nb:
            raise SSMCInputError(f"material {c} has {p.nbands} bands, the sensor {inp.nb}", entry=str(c), field="bands")
        mats[c] = _material(p, h_function)
        t = temperature_k if temperature_k is not None else p.temperature_k
        if "thermal" in inp.terms and t is not None:
            planck[c] = hapke.planck_radiance(wl, float(t))
        if "sky" in inp.terms and np.any(inp.esky > 0):
            sky_tabs[c] = (sky_tables or {}).get(c) or sky_table(p, h_function)
    return mats, planck, sky_tabs


def _stacked_chunk(inp: _RadianceInputs, stack: "_MaterialStack", mat_row, block_rows, out):
    """Evaluator of one chunk [a, b) when every material stacks: blocks may mix materials."""
    k = inp.k

    def one_chunk(a, b):
        dst = out[a // k:b // k]
        f64_dst = dst if out.dtype == np.float64 else np.empty(dst.shape)   # _stacked_rows writes float64
        _stacked_rows(stack, mat_row[a:b], inp.normal[a:b], inp.to_sun[a:b], inp.to_view[a:b], inp.vis[a:b],
                      inp.svf[a:b], inp.terms, k, block_rows, f64_dst)
        if f64_dst is not dst:
            dst[...] = f64_dst
    return one_chunk


def _per_material_chunk(inp: _RadianceInputs, present, mats, planck, sky_tabs, block_rows, out):
    """Evaluator of one chunk [a, b), one material at a time (gathered rows, or the whole chunk
    when it holds one material), then the pixel mean."""
    k, nb, codes = inp.k, inp.nb, inp.codes

    def rows_of(c, r):
        return _radiance_rows(mats[c], inp.normal[r], inp.to_sun[r], inp.to_view[r], inp.vis[r], inp.svf[r],
                              inp.direct, inp.esky, planck.get(c), sky_tabs.get(c), inp.terms, block_rows)

    def one_chunk(a, b):
        cc = codes[a:b]
        c0 = int(cc[0])
        if c0 >= 0 and np.all(cc == c0):
            # one material in the whole chunk: no gather/scatter of rows
            direct_out = out[a:b] if (k == 1 and out.dtype == np.float64) else None
            L = _radiance_rows(mats[c0], inp.normal[a:b], inp.to_sun[a:b], inp.to_view[a:b], inp.vis[a:b],
                               inp.svf[a:b], inp.direct, inp.esky, planck.get(c0), sky_tabs.get(c0), inp.terms,
                               block_rows, out=direct_out)
            if direct_out is not None:
                return
        else:
            L = np.zeros((b - a, nb))
            for c in present:
                sel = np.nonzero(cc == c)[0]
                if sel.size == 0:
                    continue
                L[sel] = rows_of(c, a + sel)
        if k == 1:
            out[a:b] = L
        else:
            out[a // k:b // k] = L.reshape(-1, k, nb).mean(axis=1)
    return one_chunk


def _run_chunks(one_chunk, n, chunk, threads, progress):
    """one_chunk(a, b) over [0, n) in chunks, on `threads` worker threads; progress(fraction) after
    each chunk, in order."""
    def run(a):
        b = min(n, a + chunk)
        one_chunk(a, b)
        return b

    starts = range(0, n, chunk)
    if threads == 1 or len(starts) == 1:
        done = map(run, starts)
    else:
        from concurrent.futures import ThreadPoolExecutor
        pool = ThreadPoolExecutor(max_workers=int(threads))
        done = pool.map(run, starts)
    try:
        for b in done:
            if progress is not None:
                progress(b / n)
    finally:
        if threads > 1 and len(starts) > 1:
            pool.shutdown(wait=True)


def band_radiance(materials_by_code: dict, codes, normal, to_sun, to_view, vis, svf, bands, illumination, *,
                  h_function: str = "exact", terms=TERMS, temperature_k=None, samples_per_pixel: int = 1,
                  sky_tables: dict | None = None, blocking: Blocking = Blocking(), out_dtype=np.float64,
                  progress=None, out: np.ndarray | None = None) -> np.ndarray:
    """Ground-leaving radiance (W m^-2 sr^-1 um^-1) per sample (or pixel) and band.

    L = J r(i, e, psi) vis + E_sky q(mu) V_d + gamma H(mu) B_lambda(T)   (paper Eq. 2; notes §2;
    docs/shaders.md sky term with V_d in place of ambient occlusion).

    materials_by_code: {code: HapkeParams over the nb bands}; codes (n,) integers (< 0:
    background, radiance 0); normal (n, 3) facet normals; to_sun (3,) or (n, 3), to_view (n, 3)
    directions from the surface (world frame; need not be unit); vis (n,) sun visibility in [0, 1]
    (cast shadow; None = 1); svf (n,) sky-view factor V_d in [0, 1] (None = 1, unoccluded);
    bands: core.physics.spectral.BandSet (band centres: the thermal term's wavelengths, as the shaders);
    illumination: core.physics.illumination.BandIllumination (`direct` J facing the sun, `sky` E_sky on a
    horizontal plane, W m^-2 um^-1). temperature_k: overrides every material's (None: each
    entry's own; no temperature: no thermal term). terms: subset of TERMS. samples_per_pixel: k;
    consecutive groups of k samples are averaged (radiance, not geometry) -> (n / k, nb).
    sky_tables: {code: SkyTable} (default `sky_table` per material). blocking: `Blocking`
    (samples per chunk, samples per cache block, threads, float32 or float64 band arithmetic).
    out_dtype: the float type of the result (was `dtype`). progress(fraction) after each chunk.
    out: an (n / k, nb) array of `out_dtype` to write into (e.g. rows of the caller's image; every
    row is written) instead of a new one.

    Three evaluation paths, the same numbers: every material stackable (exact H, one phase
    function and specular exponent for all bands: `_stackable`): blocks that mix materials
    (`_stacked_rows`); else per chunk, the whole chunk of one material at once, or each
    material's rows gathered (`_radiance_rows`).
    """
    blocking = blocking.checked()
    inp = _radiance_inputs(codes, normal, to_sun, to_view, vis, svf, bands, illumination, h_function, terms,
                           samples_per_pixel)
    n, nb, k = inp.n, inp.nb, inp.k
    present0 = [int(c) for c in np.unique(inp.codes) if c >= 0 and int(c) in materials_by_code]
    groups = _roughness_groups([materials_by_code[c] for c in present0])
    if groups is not None:
        # a material with a mean slope per band: the bands in groups of one roughness per material
        from ..physics.spectral import BandSet
        if out is None:
            out = np.zeros((n // k, nb), dtype=out_dtype)
        elif out.shape != (n // k, nb) or out.dtype != np.dtype(out_dtype):
            raise SSMCInputError(f"out must be a ({n // k}, {nb}) {np.dtype(out_dtype)} array, got {out.shape} "
                                 f"{out.dtype}", field="out")
        for idx in groups:
            sub = {c: _one_roughness(materials_by_code[c], idx) for c in present0}
            tabs = None
            if sky_tables:
                tabs = {c: SkyTable(fine=np.ascontiguousarray(t.fine[:, idx]), h_function=t.h_function)
                        for c, t in sky_tables.items() if c in sub and t is not None}
            il = types.SimpleNamespace(direct=inp.direct[idx], sky=inp.esky[idx])
            out[:, idx] = band_radiance(sub, inp.codes, inp.normal, inp.to_sun, inp.to_view, inp.vis, inp.svf,
                                        BandSet([bands[int(b)] for b in idx]), il, h_function=h_function,
                                        terms=terms, temperature_k=temperature_k, samples_per_pixel=k,
                                        sky_tables=tabs, blocking=blocking, out_dtype=out_dtype)
        if progress is not None:
            progress(1.0)
        return out
    chunk = _chunk_samples(n, k, blocking)
    present = [int(c) for c in np.unique(inp.codes) if c >= 0]
    mats, planck, sky_tabs = _radiance_materials(materials_by_code, present, inp, bands, h_function,
                                                 temperature_k, sky_tables)
    if out is None:
        out = np.zeros((n // k, nb), dtype=out_dtype)
    elif out.shape != (n // k, nb) or out.dtype != np.dtype(out_dtype):
        raise SSMCInputError(f"out must be a ({n // k}, {nb}) {np.dtype(out_dtype)} array, got {out.shape} "
                             f"{out.dtype}", field="out")
    if present and all(_stackable(mats[c]) for c in present):
        # every material's band work is gathers and per-band vectors: blocks may mix materials
        stack = _MaterialStack([mats[c] for c in present], inp.direct, inp.esky, [planck.get(c) for c in present],
                               [sky_tabs[c] for c in present] if sky_tabs else None,
                               ftype=PRECISIONS[blocking.arithmetic])
        pa = np.asarray(present)
        j = np.minimum(np.searchsorted(pa, inp.codes), pa.size - 1)
        mat_row = np.where(pa[j] == inp.codes, j, -1)          # per sample: the material's stack row, -1 background
        one_chunk = _stacked_chunk(inp, stack, mat_row, blocking.block_rows, out)
    else:
        one_chunk = _per_material_chunk(inp, present, mats, planck, sky_tabs, blocking.block_rows, out)
    _run_chunks(one_chunk, n, chunk, blocking.threads, progress)
    return out


def _radiance_rows(mat, normal, to_sun, to_view, vis, svf, direct, esky, planck, sky_tab, terms, rows, out=None):
    """Radiance (m, nb) of m samples of one material, block by block (blocks of rows stay in the
    cache: every term is added to the block before the next block starts); into `out` if given."""
    g = geometry_from_vectors(normal, to_sun, to_view)
    m, nb = g.mu0.shape[0], mat.nb
    L = np.empty((m, nb)) if out is None else out
    want_d, want_s = "diffuse" in terms, "specular" in terms and mat.has_spec
    need_th = planck is not None
    fac = _factors(mat, g, need_th)
    fs_full = None
    if want_s and fac.spec is None:          # n varies per band: the full specular BRDF
        fs_full = np.where(fac.lit[:, None], hapke.specular_brdf(mat.params, g), 0.0)
    sun = g.mu0 * vis                        # direct sun: I = J r vis = J mu0 f vis
    spec = fac.spec * sun if (want_s and fac.spec is not None) else None
    ksun = fac.K * sun
    wj = mat.w * direct
    th = mat.gamma * planck if need_th else None
    th_seen = (g.mu > 0.0)[:, None] if need_th else None   # no emission seen edge-on / behind (hapke.thermal_radiance)
    sky_w = np.where(g.mu > 0.0, svf, 0.0) if sky_tab is not None else None      # 0 seen edge-on / behind
    sky_idx = _sky_index(g.mu) if sky_tab is not None else None
    smooth_h = mat.theta_bar <= 0.0
    blk = _block_rows(nb, rows)
    t1, t2, t3 = (np.empty((blk, nb)) for _ in range(3))
    cos_g = np.asarray(g.cos_g, dtype=np.float64)
    for a in range(0, m, blk):
        b = min(m, a + blk)
        k = b - a
        out, s1, s2, s3 = L[a:b], t1[:k], t2[:k], t3[:k]
        h_mu_ready = False
        if want_d:
            # J (w/4pi) K [...] mu0 vis: per-sample and per-band factors applied once each
            _diffuse_inner_rows(mat, fac, cos_g, a, b, out, s1, s2, s3)
            out *= ksun[a:b, None]
            out *= wj
            h_mu_ready = smooth_h                          # s1 holds H(mu) (mue = mu when smooth)
        else:
            out[...] = 0.0
        if spec is not None:
            np.multiply(spec[a:b, None], direct, out=s2)
            out += s2
        elif fs_full is not None:
            out += fs_full[a:b] * sun[a:b, None] * direct
        if need_th:
            # thermal: gamma H(mu) B_lambda(T) (notes §2)
            if not h_mu_ready:
                mat.H(_rows(fac.imu, a, b), s1, s2)
            s1 *= th
            s1 *= th_seen[a:b]
            out += s1
        if sky_tab is not None:
            # sky: E_sky q(mu) V_d (docs/shaders.md, V_d in place of AO)
            _sky_rows(sky_tab, (sky_idx[0][a:b], sky_idx[1][a:b]), s1, s2)
            s1 *= sky_w[a:b, None]
            s1 *= esky
            out += s1
    return L


# ============================================================================================
# band_radiance over rows of several materials: one gather per step from stacked tables
# ============================================================================================

def _stackable(mat: _Material) -> bool:
    """Materials whose band-dependent work is table gathers and per-band vectors only (exact H,
    one phase function and one specular exponent for every band): their rows can be mixed in one
    block (`_MaterialStack`). Others go through `_radiance_rows`, one material at a time."""
    return mat.h_function == "exact" and mat.phase_uniform and (not mat.has_spec or mat.spec_uniform)


_STACK_CACHE: list = []      # [(key, materials, sky tables, _StackTables)], most recent last (at most 2)


@dataclasses.dataclass
class _StackTables:
    htab: np.ndarray         # (nm NFINE, nb): material j's exact-H rows at j NFINE (same values as _exact_rows)
    sky: np.ndarray | None   # (nm _SKY_FINE, nb) q(mu) rows, material j at j _SKY_FINE
    sky_slope: np.ndarray | None


def _stack_tables(mats: tuple, skyts: tuple | None, ftype=np.float64) -> _StackTables:
    """The stacked tables of `mats` (and their sky tables), kept for the next call with the same
    objects (shade calls band_radiance once per band of image rows). The cache holds references to
    the keys' objects, so an id is never reused while its entry lives."""
    key = (tuple(id(m) for m in mats), None if skyts is None else tuple(id(s) for s in skyts), np.dtype(ftype).str)
    for k, _m, _s, tab in _STACK_CACHE:
        if k == key:
            return tab
    htab = np.concatenate([m.htab for m in mats], axis=0, dtype=ftype)
    sky = slope = None
    if skyts is not None:
        sky = np.concatenate([s.fine for s in skyts], axis=0, dtype=ftype)
        slope = np.concatenate([s.slope for s in skyts], axis=0, dtype=ftype)
    tab = _StackTables(htab=htab, sky=sky, sky_slope=slope)
    _STACK_CACHE.append((key, mats, skyts, tab))
    del _STACK_CACHE[:-2]
    return tab


class _MaterialStack:
    """Per-band vectors of the materials of one band_radiance call, one row per material (the
    per-sample material index selects the row), and the stacked tables."""

    def __init__(self, mats: list, direct, esky, planck: list, skyts: list | None, ftype=np.float64):
        nb = mats[0].nb
        ft = np.dtype(ftype)
        self.ftype = ft
        self.mats = mats
        self.nb = nb
        self.tables = _stack_tables(tuple(mats), None if skyts is None else tuple(skyts), ft)
        self.wj = np.stack([m.w * direct for m in mats]).astype(ft, copy=False)          # J w per band
        self.b0 = np.stack([np.broadcast_to(np.asarray(m.b0, dtype=np.float64), (nb,)) for m in mats]).astype(ft, copy=False)
        self.has_spec = np.array([m.has_spec for m in mats])
        self.has_th = np.array([pl is not None for pl in planck])
        self.th = np.stack([m.gamma * pl if pl is not None else np.zeros(nb)
                            for m, pl in zip(mats, planck)]).astype(ft, copy=False)
        self.esky = np.asarray(esky, dtype=ft)
        self.direct = np.asarray(direct, dtype=ft)


@dataclasses.dataclass
class _StackedFactors:
    """The per-sample factors of m samples of stacked materials (each from its own material's
    `_factors`), in the band arithmetic's float type where they multiply band rows."""
    ksun: np.ndarray                 # (m,) K mu0 vis
    ph: np.ndarray                   # (m,) p(g) B-shape (times b0 per band)
    pm1: np.ndarray                  # (m,) p(g) - 1
    k0: np.ndarray                   # (m,) stacked exact-H table row of H(mu0e), and its weight t0
    t0: np.ndarray
    k1: np.ndarray                   # (m,) the same for H(mue)
    t1: np.ndarray
    kmu: np.ndarray | None           # (m,) the same for H(mu) (thermal term), None without it
    tmu: np.ndarray | None
    spec: np.ndarray | None          # (m,) specular BRDF mu0 vis, None without the term
    th_seen: np.ndarray | None       # (m, 1) thermal emission seen (mu > 0, not background)
    sky_w: np.ndarray | None         # (m,) V_d where seen, 0 behind or background; None without sky
    sky_k: np.ndarray | None         # (m,) stacked sky-table row and weight
    sky_t: np.ndarray | None
    bg: np.ndarray                   # (m,) background samples


def _stacked_factors(st: "_MaterialStack", mat_row, g: Geometry, vis, svf, want_s, need_th) -> _StackedFactors:
    """Per material present: `_factors` of its samples (1-D), scattered into per-sample arrays
    whose table indices point at the material's rows of the stacked tables."""
    m = mat_row.shape[0]
    mu0 = np.asarray(g.mu0, dtype=np.float64)
    mu = np.asarray(g.mu, dtype=np.float64)
    K = np.zeros(m)
    p = np.ones(m)
    hb = np.zeros(m)
    spec = np.zeros(m) if want_s else None
    nfine = hfunc._NFINE
    k0, t0 = np.zeros(m, dtype=np.intp), np.zeros(m)
    k1, t1 = np.zeros(m, dtype=np.intp), np.zeros(m)
    kmu, tmu = (np.zeros(m, dtype=np.intp), np.zeros(m)) if need_th else (None, None)
    fields = [f.name for f in dataclasses.fields(Geometry)]
    present = np.unique(mat_row[mat_row >= 0])
    for j in present.tolist():
        sel = np.nonzero(mat_row == j)[0]
        whole = sel.size == m
        sub = g if whole else Geometry(*(np.asarray(getattr(g, f))[sel] for f in fields))
        mat = st.mats[j]
        fac = _factors(mat, sub, need_th and bool(st.has_th[j]))
        rows_ = slice(None) if whole else sel
        K[rows_] = fac.K
        p[rows_] = fac.p
        hb[rows_] = fac.hb
        k0[rows_], t0[rows_] = fac.i0[0] + j * nfine, fac.i0[1]
        k1[rows_], t1[rows_] = fac.i1[0] + j * nfine, fac.i1[1]
        if kmu is not None and fac.imu is not None:
            kmu[rows_], tmu[rows_] = fac.imu[0] + j * nfine, fac.imu[1]
        if spec is not None and fac.spec is not None:
            spec[rows_] = fac.spec
    bg = mat_row < 0
    ft = st.ftype
    sun = mu0 * vis                         # direct sun: I = J r vis = J mu0 f vis
    if tmu is not None:
        tmu = tmu.astype(ft, copy=False)
    if spec is not None:
        spec *= sun
        spec = spec.astype(ft, copy=False)
    th_seen = ((mu > 0.0) & ~bg)[:, None] if need_th else None    # no emission seen edge-on / behind
    sky_w = sk = stt = None
    if st.tables.sky is not None:
        sky_w = np.where((mu > 0.0) & ~bg, svf, 0.0).astype(ft, copy=False)   # 0 seen edge-on / behind
        sk, stt = _sky_index(mu)
        stt = stt.astype(ft, copy=False)
        sk = sk + np.where(bg, 0, mat_row) * _SKY_FINE
    return _StackedFactors(ksun=(K * sun).astype(ft, copy=False), ph=(p * hb).astype(ft, copy=False),
                           pm1=(p - 1.0).astype(ft, copy=False), k0=k0, t0=t0.astype(ft, copy=False), k1=k1,
                           t1=t1.astype(ft, copy=False), kmu=kmu, tmu=tmu, spec=spec, th_seen=th_seen,
                           sky_w=sky_w, sky_k=sk, sky_t=stt, bg=bg)


def _stacked_rows(st: "_MaterialStack", mat_row, normal, to_sun, to_view, vis, svf, terms, k, rows, out):
    """Radiance of m samples of the stacked materials (mat_row (m,): the material's row of the
    stack, < 0 background: 0), averaged over consecutive groups of k samples into out (m / k, nb)
    float64, block by block (rows: samples per block, None: STACK_BLOCK_ELEMENTS // nb).

    The same operations, in the same order, on the same values as `_radiance_rows` (per material)
    followed by band_radiance's pixel mean, so the two agree bit for bit: the per-sample factors
    are computed per material (1-D, `_stacked_factors`), every band-dependent step is one pass over
    a block that may mix materials (a gather of the material's row where it does), and no array
    larger than a block is made."""
    g = geometry_from_vectors(normal, to_sun, to_view)
    m, nb = mat_row.shape[0], st.nb
    want_d = "diffuse" in terms
    want_s = "specular" in terms and bool(st.has_spec.any())
    need_th = bool(st.has_th.any())
    f = _stacked_factors(st, mat_row, g, vis, svf, want_s, need_th)
    ft = st.ftype
    htab = st.tables.htab
    blk = max(k, (_block_rows(nb, rows if rows is not None else max(16, STACK_BLOCK_ELEMENTS // max(nb, 1))) // k) * k)
    s0, s1, s2 = (np.empty((blk, nb), dtype=ft) for _ in range(3))
    px = np.empty((blk // k, nb), dtype=ft) if (k > 1 and ft != np.float64) else None
    for a in range(0, m, blk):
        b = min(m, a + blk)
        n_ = b - a
        cb = mat_row[a:b]
        lo, hi = int(cb.min()), int(cb.max())
        o = out[a // k:b // k]
        if hi < 0:
            o[...] = 0.0
            continue
        one = lo == hi                       # one material in the block: broadcast its row
        L, u, v = s0[:n_], s1[:n_], s2[:n_]

        def gathered(tab, dst):
            if one:
                return tab[lo]
            np.take(tab, cb, axis=0, out=dst, mode="clip")
            return dst

        if want_d:
            # J (w/4pi) K [p(g)(1 + B(g)) + H(mu0e) H(mue) - 1] mu0 vis (paper Eq. 2; _diffuse_inner_rows)
            _interp_rows(htab, f.k0[a:b], f.t0[a:b], L, u)              # H(mu0e)
            _interp_rows(htab, f.k1[a:b], f.t1[a:b], u, v)              # H(mue)
            L *= u
            if one:
                np.multiply(f.ph[a:b, None], st.b0[lo], out=v)
            else:
                np.take(st.b0, cb, axis=0, out=v, mode="clip")
                v *= f.ph[a:b, None]
            L += v
            L += f.pm1[a:b, None]
            L *= f.ksun[a:b, None]
            L *= gathered(st.wj, v)
        else:
            L[...] = 0.0
        if f.spec is not None:
            np.multiply(f.spec[a:b, None], st.direct, out=v)
            L += v
        if need_th and bool(st.has_th[cb[cb >= 0]].any()):
            # thermal: gamma H(mu) B_lambda(T) (notes §2)
            _interp_rows(htab, f.kmu[a:b], f.tmu[a:b], u, v)            # H(mu)
            u *= gathered(st.th, v)
            u *= f.th_seen[a:b]
            L += u
        if f.sky_w is not None:
            # sky: E_sky q(mu) V_d (docs/shaders.md, V_d in place of AO)
            _slope_rows(st.tables.sky, st.tables.sky_slope, f.sky_k[a:b], f.sky_t[a:b], u, v)
            u *= f.sky_w[a:b, None]
            u *= st.esky
            L += u
        if lo < 0:
            L[f.bg[a:b]] = 0.0
        if k == 1:
            o[...] = L
        elif px is None:
            np.add.reduce(L.reshape(-1, k, nb), axis=1, out=o)       # the pixel mean, as ndarray.mean
            o /= k
        else:
            q = px[:n_ // k]
            np.add.reduce(L.reshape(-1, k, nb), axis=1, out=q)
            q /= k
            o[...] = q
    return out
