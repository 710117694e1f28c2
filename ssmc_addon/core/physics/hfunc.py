"""Chandrasekhar's H-function for isotropic scatterers: exact and the two Hapke approximations.

`H(x, w, method)` is dimensionless; `x` is a direction cosine (mu0 or mu) in [0, 1], `w` the
single-scattering albedo in [0, 1]. Arrays broadcast (numpy rules); results are float64.

Methods (notes §2, paper Eq. 2):
- ``"hapke1981"`` - the paper's approximation ``(1 + 2x) / (1 + 2 gamma x)``, gamma = sqrt(1 - w);
  max relative error 3.85-4.03 % (notes §2 table).
- ``"hapke2002"`` - ``1 / (1 - w x (r0 + (1 - 2 r0 x)/2 ln((1 + x)/x)))``, r0 = (1-gamma)/(1+gamma);
  max relative error <= 0.97 %; H(0) = 1 returned explicitly (0 * inf otherwise).
- ``"exact"`` - Chandrasekhar's integral (notes §2)
  ``ln H(mu) = -(mu/pi) Int_0^{pi/2} ln(1 - w t cot t) / (cos^2 t + mu^2 sin^2 t) dt``,
  evaluated once on a 97 x 129 grid in (q = gamma^(1/2), v = mu^(1/4)) by composite
  Gauss-Legendre quadrature (`H_exact_quadrature`, 1e-11 against scipy's adaptive quad) and
  interpolated with 4-point Lagrange polynomials in each variable. The tabulation variables make
  H smooth: gamma = sqrt(1-w) removes the infinite dH/dw at w = 1, mu^(1/4) the mu ln(mu) term
  at mu = 0. For a scalar w (and per band in `H_bands`, the path `core.physics.hapke` uses) the table is
  first interpolated onto a fine 16385-node v column for that w (cached, ~1 ms) and then
  interpolated linearly: 12 M evaluations/s. Error against the direct quadrature over the whole
  domain (tests/core/test_physics_hfunc.py, 10 000 random points biased to the edges): 4.4e-8
  (array w, bicubic) and 2.3e-8 (scalar w); stated bound ``EXACT_MAX_ABS_ERROR`` = 1e-7
  absolute (H >= 1, so also relative). The table (~0.4 s) is built on first use and cached.
"""
from __future__ import annotations

import functools

import numpy as np

__all__ = ["H", "H_bands", "H_pointwise", "H_METHODS", "H_CHOICES", "H_exact_quadrature", "EXACT_MAX_ABS_ERROR",
           "gamma_of_w"]

H_METHODS = ("hapke1981", "hapke2002", "exact")

#: Stated bound on |H_table - H_quadrature| over x in [0,1], w in [0,1] (tested, see module doc).
EXACT_MAX_ABS_ERROR = 1e-7

#: method -> (label, description), in the order a menu offers them (exact first: the default).
#: The one description of each method every interface shows (the Blender layer's menus read it).
H_CHOICES = {
    "exact": ("Exact", "Chandrasekhar's integral (notes §2): the core's table within "
              f"{EXACT_MAX_ABS_ERROR:g}; the shaders' H_2002 x fitted correction within 5e-6"),
    "hapke2002": ("Hapke 2002", "Hapke (2002) approximation, max relative error 0.97%"),
    "hapke1981": ("Hapke 1981 (paper)", "The paper's (1 + 2x) / (1 + 2 gamma x), max relative error 4.0%"),
}
assert set(H_CHOICES) == set(H_METHODS)

# Table resolution: q = sqrt(gamma) in [0, 1] with _NG nodes, v = mu^(1/4) in [0, 1] with _NV nodes.
_NG = 97
_NV = 129


def gamma_of_w(w):
    """Albedo factor gamma = sqrt(1 - w) (paper Eq. 2 definitions), w clipped into [0, 1]."""
    return np.sqrt(np.clip(1.0 - np.asarray(w, dtype=np.float64), 0.0, 1.0))


# --------------------------------------------------------------------------------------------
# Approximations (paper Eq. 2; Hapke 2002)
# --------------------------------------------------------------------------------------------

def _h1981(x, w):
    # Paper Eq. 2 definitions: H(x) = (1 + 2x) / (1 + 2 gamma x).
    g = gamma_of_w(w)
    return (1.0 + 2.0 * x) / (1.0 + 2.0 * g * x)


def _h2002(x, w):
    # Hapke (2002) Icarus 157, Eq. 13 (notes §2); H(0) = 1 explicitly (0 * inf in the log term).
    w = np.clip(np.asarray(w, dtype=np.float64), 0.0, 1.0)
    g = np.sqrt(1.0 - w)
    r0 = (1.0 - g) / (1.0 + g)
    x, w, r0 = np.broadcast_arrays(x, w, r0)
    pos = x > 1e-300  # below, x ln(1/x) < 1e-297: H = 1 to double precision (and 1/x would overflow)
    xs = np.where(pos, x, 1.0)
    lg = np.log1p(1.0 / xs)  # ln((1 + x)/x)
    den = 1.0 - w * xs * (r0 + 0.5 * (1.0 - 2.0 * r0 * xs) * lg)
    return np.where(pos, 1.0 / den, 1.0)


# --------------------------------------------------------------------------------------------
# Exact H: quadrature (reference, any shape) and table (fast)
# --------------------------------------------------------------------------------------------

@functools.lru_cache(maxsize=1)
def _quad_rule():
    """Gauss-Legendre nodes/weights on [0, 1] and the t-panel boundaries of the exact-H quadrature.

    t panels: 12 uniform panels on [0, pi/2], the first refined geometrically towards t = 0
    (28 halvings) where ln(1 - w t cot t) ~ ln(gamma^2 + t^2/3) is (near-)singular as w -> 1.
    """
    k, m = 12, 28
    w0 = (np.pi / 2) / k
    tb = np.concatenate([[0.0], w0 * 2.0 ** -np.arange(m, 0, -1), w0 * np.arange(1, k)])
    y, wy = np.polynomial.legendre.leggauss(8)
    return tb, 0.5 * (y + 1.0), 0.5 * wy


_N_LOG_PANELS = 20  # log-uniform s panels from the image of t = 11 pi/24 up to s = pi/2


def _L_of_t(t, w):
    """ln(1 - w t cot t) for t in [0, pi/2] (notes §2), series near t = 0, exact 0 at t = pi/2."""
    small = t < 1e-2
    ts = np.where(small, 1.0, t)
    t2 = t * t
    series = t2 / 3.0 + t2 * t2 / 45.0 + 2.0 * t2 ** 3 / 945.0  # 1 - t cot t near 0 (notes §2)
    one_minus_tcot = np.where(small, series, 1.0 - ts / np.tan(ts))
    # 1 - w t cot t = (1 - w) t cot t + (1 - t cot t): both parts >= 0, no cancellation as w -> 1.
    arg = (1.0 - w) * (1.0 - one_minus_tcot) + one_minus_tcot
    # At t = 0 with w = 1 arg is 0: the log singularity is integrable and no GL node sits there.
    return np.log(np.maximum(arg, 1e-300))


def H_exact_quadrature(x, w):
    """Exact H by direct quadrature of the notes' §2 integral (slow reference; any shapes).

    Substituting tan s = mu tan t turns the kernel mu/(cos^2 t + mu^2 sin^2 t) dt into ds, so
    ln H = -(1/pi) Int_0^{pi/2} ln(1 - w t(s) cot t(s)) ds, t(s) = atan2(sin s, mu cos s).
    Panels in s: the images of the t panels of `_quad_rule` (resolving the transition at s ~ mu and
    the w -> 1 singularity), then log-uniform panels up to pi/2 (the mu/s tail that makes the
    mu ln mu term). 8-point Gauss-Legendre per panel; agrees with scipy.integrate.quad to 1e-10.
    """
    x, w = np.broadcast_arrays(np.asarray(x, dtype=np.float64), np.asarray(w, dtype=np.float64))
    shape = x.shape
    xf = np.clip(x.ravel(), 0.0, 1.0)
    wf = np.clip(w.ravel(), 0.0, 1.0)
    out = np.ones_like(xf)
    tb, y, wy = _quad_rule()
    idx = np.nonzero(xf > 0.0)[0]
    frac = np.linspace(0.0, 1.0, _N_LOG_PANELS + 1)[1:]
    for start in range(0, idx.size, 2048):
        sel = idx[start:start + 2048]
        mu = xf[sel][:, None]
        ww = wf[sel][:, None, None]
        sb = np.arctan(mu * np.tan(tb))                          # images of the t boundaries
        s_last = sb[:, -1:]
        slog = s_last * (np.pi / 2 / s_last) ** frac             # log-uniform up to pi/2
        slog[:, -1] = np.pi / 2
        sb = np.concatenate([sb, slog], axis=1)
        a = sb[:, :-1][:, :, None]
        b = sb[:, 1:][:, :, None]
        s = a + (b - a) * y                                      # (M, panels, nodes)
        t = np.arctan2(np.sin(s), mu[:, :, None] * np.cos(s))
        val = np.sum(_L_of_t(t, ww) * wy * (b - a), axis=(1, 2))
        out[sel] = np.exp(-val / np.pi)
    return out.reshape(shape)


@functools.lru_cache(maxsize=1)
def _exact_table():
    """H on the (q = sqrt(gamma), v = mu^(1/4)) grid, shape (_NG, _NV)."""
    q = np.linspace(0.0, 1.0, _NG)   # q = sqrt(gamma)
    v = np.linspace(0.0, 1.0, _NV)   # v = mu^(1/4)
    Q, V = np.meshgrid(q, v, indexing="ij")
    tab = H_exact_quadrature((V * V) ** 2, 1.0 - Q ** 4)
    tab.setflags(write=False)
    return tab


def _lagrange4(u, n):
    """Stencil start index and 4-point Lagrange weights for a uniform grid of n nodes on [0, 1]."""
    pos = u * (n - 1)
    i0 = np.clip(np.floor(pos).astype(np.intp) - 1, 0, n - 4)
    t = pos - i0  # in [0, 3]; nodes at 0, 1, 2, 3
    w0 = -(t - 1.0) * (t - 2.0) * (t - 3.0) / 6.0
    w1 = t * (t - 2.0) * (t - 3.0) / 2.0
    w2 = -t * (t - 1.0) * (t - 3.0) / 2.0
    w3 = t * (t - 1.0) * (t - 2.0) / 6.0
    return i0, (w0, w1, w2, w3)


_NFINE = 16385  # fine v grid of the per-w columns (linear interpolation at run time)


@functools.lru_cache(maxsize=1)
def _fine_stencil():
    """The fine v grid's 4-point Lagrange stencil on the table's _NV nodes (gamma-independent)."""
    return _lagrange4(np.linspace(0.0, 1.0, _NFINE), _NV)


def exact_rows(gammas) -> np.ndarray:
    """(_NFINE, len(gammas)) C-contiguous: column b is H on the fine v grid for gammas[b]
    (`_exact_column`): the table's 4-point Lagrange interpolation in q = sqrt(gamma), then in v,
    for every gamma at once (224 bands in ~0.05 s instead of 224 separate columns, ~0.2 s)."""
    tab = _exact_table()
    g = np.asarray(gammas, dtype=np.float64).reshape(-1)
    coarse = np.empty((_NV, g.size))
    for b, gb in enumerate(g.tolist()):        # (_NV,) per gamma
        i0, ws = _lagrange4(np.sqrt(np.asarray(gb)), _NG)
        coarse[:, b] = sum(wk * tab[int(i0) + k] for k, wk in enumerate(ws))
    iv, wv = _fine_stencil()
    out = np.empty((_NFINE, g.size))
    tmp = np.empty((256, g.size))
    for a in range(0, _NFINE, 256):            # blocks of fine rows: the temporaries stay in the cache
        b = min(_NFINE, a + 256)
        o, t = out[a:b], tmp[:b - a]
        np.multiply(wv[0][a:b, None], coarse[iv[a:b]], out=o)
        for k in (1, 2, 3):
            np.multiply(wv[k][a:b, None], coarse[iv[a:b] + k], out=t)
            o += t
    out[0] = 1.0
    return out


@functools.lru_cache(maxsize=64)
def _exact_column(gamma: float):
    """H on a fine uniform v = mu^(1/4) grid (_NFINE nodes) for one gamma: bicubic interpolation
    of the table (<= 5e-8), then linear interpolation at run time (<= 2e-8 on this grid)."""
    col = np.ascontiguousarray(exact_rows([gamma])[:, 0])
    col.setflags(write=False)
    return col


def _linear_index(x):
    """Index and fraction on the fine v grid for cosines x (clipped into [0, 1])."""
    pos = np.sqrt(np.sqrt(np.clip(x, 0.0, 1.0))) * (_NFINE - 1)
    k = np.minimum(pos.astype(np.intp), _NFINE - 2)
    return k, pos - k


def _hexact(x, w):
    x = np.asarray(x, dtype=np.float64)
    w = np.asarray(w, dtype=np.float64)
    if w.size == 1:
        col = _exact_column(float(gamma_of_w(w.reshape(()))))
        k, t = _linear_index(x)
        c0 = col[k]
        out = c0 + t * (col[k + 1] - c0)
        shape = np.broadcast_shapes(x.shape, w.shape)
        return out if out.shape == shape else np.broadcast_to(out, shape).copy()
    if w.size <= 64:
        # few distinct albedos (per-band w): the cached fine columns, as for scalar w (same values
        # as H_bands, bit for bit)
        uw, inv = np.unique(w, return_inverse=True)
        shape = np.broadcast_shapes(x.shape, w.shape)
        xb = np.broadcast_to(x, shape)
        ib = np.broadcast_to(inv.reshape(w.shape), shape)
        k, t = _linear_index(xb)
        out = np.empty(shape)
        for j, wj in enumerate(uw.tolist()):
            col = _exact_column(float(gamma_of_w(wj)))
            m = ib == j
            c0 = col[k[m]]
            out[m] = c0 + t[m] * (col[k[m] + 1] - c0)
        return out
    return _hexact_points(x, w)


def _hexact_points(x, w):
    """Exact H at (x, w) pairs by the table's bicubic interpolation itself (<= 5e-8), no fine
    columns: ~1 us a point whatever the number of distinct albedos."""
    x = np.asarray(x, dtype=np.float64)
    w = np.asarray(w, dtype=np.float64)
    v = np.sqrt(np.sqrt(np.clip(x, 0.0, 1.0)))  # table variable mu^(1/4)
    iv, wv = _lagrange4(v, _NV)
    tab = _exact_table()
    ig, wg = _lagrange4(np.sqrt(gamma_of_w(w)), _NG)
    iv, ig = np.broadcast_arrays(iv, ig)
    out = 0.0
    for a in range(4):
        row = ig + a
        inner = (wv[0] * tab[row, iv] + wv[1] * tab[row, iv + 1]
                 + wv[2] * tab[row, iv + 2] + wv[3] * tab[row, iv + 3])
        out = out + wg[a] * inner
    return np.where(x <= 0.0, 1.0, out)  # H(0) = 1 exactly (Lagrange weights sum to 1 only to rounding)


def H_bands(x, w, method: str = "exact"):
    """H for every band: x (...,) direction cosines, w (nb,) albedos -> (..., nb).

    Faster than `H(x[..., None], w)` for the exact method: the interpolation weights in x are
    computed once and applied to one cached column per band.
    """
    x = np.asarray(x, dtype=np.float64)
    w = np.atleast_1d(np.asarray(w, dtype=np.float64))
    if method != "exact":
        return H(x[..., None], w, method)
    k, t = _linear_index(x)
    out = np.empty(x.shape + (w.shape[0],))
    for b, wb in enumerate(w):
        col = _exact_column(float(gamma_of_w(wb)))
        c0 = col[k]
        out[..., b] = c0 + t * (col[k + 1] - c0)
    return out


def H_pointwise(x, w):
    """Exact H(x, w) (dimensionless) for few cosines per albedo with many distinct albedos (a
    bisection on w: library.invert_w): the table's bicubic interpolation at each pair (<= 5e-8 of
    H, as `H`), where `H` would build a fine column (~2 ms) per new albedo. Broadcasts."""
    return _hexact_points(x, w)


def H(x, w, method: str = "exact"):
    """Chandrasekhar H-function H(x, w) (dimensionless, >= 1) for isotropic scattering.

    x: direction cosine(s) in [0, 1] (values outside are clipped for "exact"; negative x is not
    physical). w: single-scattering albedo(s) in [0, 1]. method: one of `H_METHODS` (notes §2).
    """
    if method == "exact":
        return _hexact(x, w)
    x = np.asarray(x, dtype=np.float64)
    if method == "hapke1981":
        return _h1981(np.maximum(x, 0.0), w)
    if method == "hapke2002":
        return _h2002(np.maximum(x, 0.0), w)
    from ...errors import SSMCInputError
    raise SSMCInputError(f"unknown H-function method {method!r}; expected one of {', '.join(H_METHODS)}",
                         field="h_function")
