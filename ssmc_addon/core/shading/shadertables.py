"""Lookup tables baked into the shaders, and numpy twins of the shader lookups (bpy-free).

- ``h_ratio_table()``: Q[ia, ig] = H_exact(mu, w) / H_2002(mu, w) on a = sqrt(mu) = ia/(N-1),
  gamma = sqrt(1 - w) = ig/(N-1), N = ``HTABLE_SIZE``. The shader's exact H is
  H_2002(mu, w) x bilinear(Q) -- the ratio is smooth (H_2002 carries the mu ln mu behaviour and
  sqrt(mu), gamma remove the infinite slopes at mu = 0 and w = 1), so a 64 x 64 table interpolates
  to < 2e-5 relative (tests/core/test_shader_tables.py measures it against core.physics.hfunc).
- ``h_ratio_poly(w)`` (used by the shaders): the same ratio as a degree-8 polynomial in sqrt(mu)
  fitted per band -- 8 vector multiply-adds instead of 6 texture lookups, error < 5e-6.
- ``smith_f_table()``: F(b) of the Smith masking (core.physics.hapke._smith_F) on u = b/(1+b) = k/(N-1),
  N = ``SMITH_SIZE``, linear interpolation.
Both are sampled by Cycles image textures ('Linear', 'EXTEND', texel centres at (k+0.5)/N) or by
the same bilinear formula written in OSL; ``htable_numpy`` / ``smithf_numpy`` are that formula.
"""
from __future__ import annotations

import functools

import numpy as np

HTABLE_SIZE = 64
SMITH_SIZE = 1024


@functools.lru_cache(maxsize=1)
def h_ratio_table(size: int = HTABLE_SIZE) -> np.ndarray:
    from ..physics.hfunc import H
    a = np.linspace(0.0, 1.0, size)
    gam = np.linspace(0.0, 1.0, size)
    M, G = np.meshgrid(a * a, gam, indexing="ij")
    W = 1.0 - G * G
    q = H(M, W, "exact") / H(M, W, "hapke2002")
    q.setflags(write=False)
    return q


@functools.lru_cache(maxsize=1)
def smith_f_table(size: int = SMITH_SIZE) -> np.ndarray:
    from ..physics.hapke import _smith_F
    u = np.linspace(0.0, 1.0, size)
    with np.errstate(divide="ignore"):
        b = np.where(u < 1.0, u / np.where(u < 1.0, 1.0 - u, 1.0), np.inf)
    f = np.where(np.isfinite(b), _smith_F(np.where(np.isfinite(b), b, 0.0)), 0.0)
    f = np.asarray(f, dtype=np.float64)
    f.setflags(write=False)
    return f


def _lin_index(x, n):
    x = np.clip(np.asarray(x, dtype=np.float64), 0.0, 1.0) * (n - 1)
    i0 = np.clip(np.floor(x).astype(int), 0, n - 2)
    return i0, x - i0


def htable_numpy(a, gam, table=None):
    """Bilinear lookup of the ratio table at (a, gamma) exactly as the shaders do it.
    a: (...,) ; gam: (..., 3) or (3,) -> (..., 3)."""
    q = h_ratio_table() if table is None else table
    n = q.shape[0]
    a = np.asarray(a, dtype=np.float64)
    gam = np.asarray(gam, dtype=np.float64)
    a = a[..., None]                      # a is per point; gamma carries the band axis
    a, gam = np.broadcast_arrays(a, gam)
    i0, fa = _lin_index(a, n)
    j0, fg = _lin_index(gam, n)
    return ((1 - fa) * (1 - fg) * q[i0, j0] + fa * (1 - fg) * q[i0 + 1, j0]
            + (1 - fa) * fg * q[i0, j0 + 1] + fa * fg * q[i0 + 1, j0 + 1])


def smithf_numpy(u, table=None):
    f = smith_f_table() if table is None else table
    i0, fu = _lin_index(u, f.shape[0])
    return (1 - fu) * f[i0] + fu * f[i0 + 1]


def exact_h_shader(mu, w):
    """The shader's exact H: H_2002 x bilinear ratio table (numpy twin), for error statements."""
    from ..physics.hfunc import H
    mu = np.asarray(mu, dtype=np.float64)
    w = np.asarray(w, dtype=np.float64)
    mu, w = np.broadcast_arrays(mu, w)
    gam = np.sqrt(np.clip(1.0 - w, 0.0, 1.0))
    q = htable_numpy(np.sqrt(np.clip(mu, 0, 1)), gam[..., None])[..., 0]
    return H(mu, w, "hapke2002") * q


# ---- exact H as H_2002 x polynomial (what the shaders use) ---------------------------------------
HPOLY_DEGREE = 8
HPOLY_NODES = 801
#: stated bound on |H_shader / H_exact - 1| (measured 1.7e-6 in float32 over w in [0, 1])
HPOLY_BOUND = 5e-6


@functools.lru_cache(maxsize=4096)
def _hpoly_one(w: float) -> tuple:
    from numpy.polynomial import Chebyshev
    from ..physics.hfunc import H
    a = np.linspace(0.0, 1.0, HPOLY_NODES)
    q = H(a * a, w, "exact") / H(a * a, w, "hapke2002")
    ch = Chebyshev.fit(a, q, HPOLY_DEGREE, domain=[0.0, 1.0])
    pc = ch.convert(kind=np.polynomial.Polynomial, domain=[-1.0, 1.0], window=[-1.0, 1.0]).coef
    return tuple(float(c) for c in np.pad(pc, (0, HPOLY_DEGREE + 1 - len(pc))))


def h_ratio_poly(w) -> np.ndarray:
    """Coefficients (HPOLY_DEGREE + 1, nb) of Q(t) = sum c_k t^k ~ H_exact(t^2, w)/H_2002(t^2, w),
    t = sqrt(mu), per band (least squares in the Chebyshev basis on 801 nodes, then power form).
    Cached per distinct w (a band update refits in ~1 ms per new w)."""
    w = np.atleast_1d(np.asarray(w, dtype=np.float64))
    return np.stack([np.array(_hpoly_one(round(float(x), 15))) for x in w], axis=-1)


def exact_h_poly(mu, w):
    """The shader's exact H (numpy twin, float64): H_2002 x Q(sqrt(mu)) for a scalar w."""
    from ..physics.hfunc import H
    c = h_ratio_poly([float(w)])[:, 0]
    t = np.sqrt(np.clip(np.asarray(mu, dtype=np.float64), 0.0, 1.0))
    q = np.zeros_like(t)
    for ck in c[::-1]:
        q = q * t + ck
    return H(mu, float(w), "hapke2002") * q
