"""Sensor-view reflectance tables: the Hapke-Shepard model baked over surface normals (bpy-free).

For a sensor at infinity (orthographic camera: one view direction V for every pixel) and one sun
direction L per pass, everything the direct-sun shader computes is a function of the surface
normal N alone: reff(N) = pi BRDF(N; L, V) (reflectance factor, 1), and the emission terms
gamma H(mu) B_lambda(T) and E_sky r_hd(mu)/pi (radiance, W m^-2 sr^-1 um^-1). This module
tabulates them **with the core** (``core.physics.hapke`` is the oracle: the table values are its values)
on a grid of normals, and says how well Cycles' bilinear lookup reproduces the core between grid
points (``interpolation_error``). The Blender half is ``blender/materials.py`` (method "lut").

Parametrisation (stereographic, conformal): frame rows (t1, t2, A), A = (L + V)/|L + V|;
m = R (N + A) = (N.t1, N.t2, 1 + N.A); (x, y) = (m1, m2)/m3; texture (u, v) = (0.5 + x/2,
0.5 + y/2). The unit square covers every normal with N.A >= -1/3 (angle to A up to 109.5 deg):
all normals that see both the sun and the sensor (N.L > 0 and N.V > 0 imply N.A > 0), with
margin. Angular texel size: 4/res rad at N = A (the specular peak), 2/res at the rim (grazing),
so grazing geometries get the finest sampling. Texel (i, j) centre is at u = (i + 0.5)/res,
v = (j + 0.5)/res, as Cycles' 'Linear' + 'EXTEND' image lookup samples it.

What the table does not represent (docs/shaders.md): a view direction other than V (perspective
cameras; indirect bounces, which use the reflectance of the sensor view as the Lambertian albedo
of the bounce), and features narrower than a texel (a Shepard lobe with s >~ 100); the builder
measures the error and falls back to the analytic node group when it exceeds the tolerance.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ...errors import SSMCInputError

#: Table heights tried in order (texels; width 2 h + 1) until the interpolation error is under the
#: tolerance; h = 1024 is a 2049 x 1024 RGBA float32 image, 32 MiB.
LUT_HEIGHTS = (128, 256, 512, 1024)

#: Thermal emission depends on mu = N.V only: a 1-D table on mu = (k + 0.5)/THERMAL_SIZE.
THERMAL_SIZE = 4096


def _unit(v, name):
    a = np.asarray(v, dtype=np.float64).reshape(3)
    n = float(np.linalg.norm(a))
    if not (n > 0.0 and math.isfinite(n)):
        raise SSMCInputError(f"{name} {a.tolist()} is not a nonzero finite vector", field=name)
    return a / n


def lut_frame(to_sun, to_view) -> np.ndarray:
    """Rotation R (3 x 3) whose rows (-t1, A, t2) are the axes of the table's sphere map:
    A = (L + V)/|L + V| the half vector, t1 in the L-V plane towards L, t2 = A x t1 (the pole).
    For g = 180 deg (L = -V: nothing is both lit and seen) A = L; for g = 0 t1 is any tangent."""
    L = _unit(to_sun, "to_sun_world")
    V = _unit(to_view, "to_view_world")
    h = L + V
    A = h / np.linalg.norm(h) if np.linalg.norm(h) > 1e-9 else L
    t = L - float(L @ A) * A
    if np.linalg.norm(t) < 1e-9:                      # L = V (g = 0): any tangent
        t = np.cross(A, [1.0, 0.0, 0.0] if abs(A[0]) < 0.9 else [0.0, 1.0, 0.0])
    t1 = t / np.linalg.norm(t)
    t2 = np.cross(A, t1)
    return np.stack([-t1, A, t2])


def half_vector(R) -> np.ndarray:
    return np.asarray(R)[1]


def lut_uv(normals, R) -> np.ndarray:
    """Texture coordinates (..., 2) of unit normals (..., 3), as Cycles computes them: the Mapping
    node gives 0.5 + R N / 2, the image node's 'Sphere' projection maps c = R N to
    u = 0.5 - atan2(c_x, c_y) / 2 pi, v = 1 - acos(c_z) / pi (Cycles map_to_sphere)."""
    c = np.asarray(normals, dtype=np.float64) @ np.asarray(R).T
    u = 0.5 - np.arctan2(c[..., 0], c[..., 1]) / (2.0 * np.pi)
    v = 1.0 - np.arccos(np.clip(c[..., 2] / np.linalg.norm(c, axis=-1), -1.0, 1.0)) / np.pi
    return np.stack([u, v], axis=-1)


def lut_normals(height: int, R, *, corners: bool = False) -> np.ndarray:
    """Unit normals (height, 2 height + 1, 3) at the texel centres [j (v), i (u)], or with corners
    at the points u = i/W, v = j/H between them (where bilinear interpolation is worst).
    u = 0.5 (the plane i = e, where Hapke's two roughness branches meet) is a column of centres."""
    W, H = 2 * height + 1, height
    if corners:
        u, v = np.arange(W + 1) / W, np.arange(H + 1) / H
    else:
        u, v = (np.arange(W) + 0.5) / W, (np.arange(H) + 0.5) / H
    phi, theta = np.meshgrid(2.0 * np.pi * (u - 0.5), np.pi * (1.0 - v), indexing="xy")
    # c = R N = (-sin th sin phi, sin th cos phi, cos th) inverts the map above
    c = np.stack([-np.sin(theta) * np.sin(phi), np.sin(theta) * np.cos(phi), np.cos(theta)], axis=-1)
    return c @ np.asarray(R)


def bilinear(table, uv) -> np.ndarray:
    """Cycles' 'Linear' + 'EXTEND' lookup of table[j, i, c] at texture coordinates uv (..., 2)."""
    t = np.asarray(table, dtype=np.float64)
    ny, nx = t.shape[:2]
    x = np.asarray(uv[..., 0], dtype=np.float64) * nx - 0.5
    y = np.asarray(uv[..., 1], dtype=np.float64) * ny - 0.5
    ix, iy = np.floor(x), np.floor(y)
    fx, fy = (x - ix)[..., None], (y - iy)[..., None]
    ix0 = np.clip(ix, 0, nx - 1).astype(int)
    ix1 = np.clip(ix + 1, 0, nx - 1).astype(int)
    iy0 = np.clip(iy, 0, ny - 1).astype(int)
    iy1 = np.clip(iy + 1, 0, ny - 1).astype(int)
    return ((1 - fy) * ((1 - fx) * t[iy0, ix0] + fx * t[iy0, ix1])
            + fy * ((1 - fx) * t[iy1, ix0] + fx * t[iy1, ix1]))


def params_for_flags(params, flags):
    """The parameters whose core evaluation is what the node program computes with these flags
    (a term left out by pruning is evaluated as absent)."""
    p = params
    if not flags.get("OPPOSITION"):
        p = p.replace(h=0.0)
    if not flags.get("ROUGH") and (p.theta_bar_deg or p.theta_bar_band_deg is not None):
        p = p.replace(theta_bar_deg=0.0, theta_bar_band_deg=None)
    if not flags.get("SPECULAR") and p.s is not None:
        p = p.replace(s=None)
    return p


#: The error bound is taken where the sun and the sensor are both at most 88 deg from the facet
#: normal (mu0, mu >= cos 88 deg): nearer the horizon the BRDF's own grazing behaviour (the
#: 1/(mu0 + mu) of paper Eq. 2, the paper masking floor) is steeper than any table resolves.
MU_MIN = math.cos(math.radians(88.0))

#: exp(-s tan theta) below e^-SPEC_EXP_CUT is taken as 0 (the table's K is set to 0 there).
SPEC_EXP_CUT = 80.0


def specular_split(params, geom, *, continued: bool = False):
    """(R, tan_theta, K) with the core's specular BRDF f_s = R K exp(-s tan theta) (sr^-1):
    R (..., nb) = Fresnel at j = g/2 (notes §4; one value per band for a fixed sun and view),
    tan_theta (...) the facet tilt, K (...) the smooth rest (masking 1/(4Q) or the paper's floored
    1/(4 mu mu0), and the normalised slope law's s^2/(2 pi cos^4)), band-independent. K is
    obtained from the core's f_s itself (f_s / (R exp(-s tan))), so the split is the core
    (``continued`` as in `hapke.specular_brdf`: the formula's value where mu0 or mu is 0)."""
    from ..physics import hapke
    c = hapke.facet_tilt_cos(geom)
    cs = np.where(c > 0, c, 1.0)
    tan_t = np.where(c > 0, np.sqrt(np.maximum(1.0 - cs * cs, 0.0)) / cs, 1e30)
    R = hapke.fresnel(np.cos(0.5 * np.asarray(geom.g, dtype=np.float64))[..., None], params.n)
    if params.s is None:
        return R, tan_t, np.zeros(np.shape(c))
    arg = float(params.s) * tan_t
    fs = hapke.specular_brdf(params, geom, continued=continued)[..., 0]
    r0 = R[..., 0]
    ok = (arg < SPEC_EXP_CUT) & (r0 > 0)
    K = np.where(ok, fs / np.where(ok, r0 * np.exp(-np.minimum(arg, SPEC_EXP_CUT)), 1.0), 0.0)
    return R, tan_t, K


@dataclass
class LutValues:
    """Core values at a set of normals: diffuse (..., 3) = pi f_d wired to the Diffuse closure
    (reflectance factor, 0 when the term is not wired), spec_k (...) = pi K of
    `specular_split` (0 when not wired), mu0 and mu (...), and fresnel (3,): R(g/2) per band,
    a constant of the pass (0 when the specular term is not wired)."""
    diffuse: np.ndarray
    spec_k: np.ndarray
    mu0: np.ndarray
    mu: np.ndarray
    fresnel: np.ndarray


def wanted(flags, term):
    """Which parts a term selection wires: (diffuse, specular, thermal)."""
    return (term in ("total", "diffuse"), term in ("total", "specular") and bool(flags.get("SPECULAR")),
            term in ("total", "thermal") and bool(flags.get("THERMAL")))


def wanted_sky(flags, term) -> bool:
    return term in ("total", "sky") and bool(flags.get("SKY"))


def _sky(params, h_function, vals, mu):
    """E_sky q(mu) (W m^-2 sr^-1 um^-1) with q = r_hd(mu)/pi as the analytic group computes it: the
    degree-6 polynomial in sqrt(mu) fitted to core.physics.hapke.hemispherical_directional_r
    (shaderparams.sky_fit, error ~1e-4 absolute); the shader multiplies by ambient occlusion."""
    from .shaderparams import sky_fit
    coef, _ = sky_fit(params, h_function)
    t = np.sqrt(np.clip(np.asarray(mu, dtype=np.float64), 0.0, 1.0))[..., None]
    q = sum(coef[k] * t ** k for k in range(coef.shape[0]))
    return np.asarray(vals["e_sky"], float) * q


def core_values(params, normals, to_sun, to_view, *, flags, term, h_function) -> LutValues:
    """The core's direct-sun quantities the table shader outputs, at unit `normals` (..., 3);
    each term is evaluated only when the selection wires it.

    The values are the core's formula **continued** across the horizons (``continued=True``:
    where N.L <= 0 or N.V <= 0 the value at mu0 = 0 / mu = 0 instead of the masked 0), on purpose:
    the table is interpolated, so a 0 there would pull the texels next to the horizon towards 0;
    Cycles' Diffuse closure gives 0 on the facet's night side itself, and a shading normal turned
    away from the sensor gets the value continued from the visible side (docs/shaders.md). Only
    where N.L > 0 and N.V > 0 are these values what `hapke.evaluate` returns."""
    from ..physics import hapke
    from ..physics.geometry import geometry_from_vectors
    shape = np.shape(normals)[:-1]
    N = np.asarray(normals, dtype=np.float64).reshape(-1, 3)
    geom = geometry_from_vectors(N, np.broadcast_to(to_sun, N.shape), np.broadcast_to(to_view, N.shape))
    p = params_for_flags(params, flags)
    want_d, want_s, _want_t = wanted(flags, term)
    diffuse = np.zeros(shape + (3,))
    spec_k = np.zeros(shape)
    fresnel = np.zeros(3)
    if want_d:
        diffuse = (np.pi * hapke.diffuse_brdf(p, geom, h_function, continued=True)).reshape(shape + (3,))
    if want_s:
        R, _tan, K = specular_split(p, geom, continued=True)
        spec_k = (np.pi * K).reshape(shape)
        fresnel = np.asarray(R).reshape(-1, 3)[0]
    return LutValues(diffuse, spec_k, np.asarray(geom.mu0).reshape(shape), np.asarray(geom.mu).reshape(shape),
                     fresnel)


def _thermal(params, flags, h_function, vals, mu):
    """gamma H(mu) B_lambda(T) (notes §2), W m^-2 sr^-1 um^-1, at cosines mu (...)."""
    from ..physics import hapke
    return hapke.thermal_radiance(params_for_flags(params, flags), mu, 1.0,
                                  planck=np.asarray(vals["planck"], float), h_function=h_function)


def shader_reff(values: LutValues, table_rgba, uv, normals, half, s):
    """What the table shader computes for reff: (rgb + R x (alpha x exp(-s tan theta))) / (N.A),
    tan theta = |N x A| / (N.A). The table holds pi f (N.A): f ~ 1/(mu0 + mu) diverges where the
    sun and the sensor both graze the facet, (mu0 + mu) = 2 cos(g/2) N.A keeps it bounded."""
    t = bilinear(table_rgba, uv)
    N = np.asarray(normals, dtype=np.float64)
    d = np.maximum(N @ half, 1e-30)
    tan_t = np.linalg.norm(np.cross(N, half), axis=-1) / d
    e = np.exp(-float(s) * tan_t) if s else np.ones(np.shape(tan_t))
    return (t[..., :3] + values.fresnel * (t[..., 3] * e)[..., None]) / d[..., None]


@dataclass
class LutBake:
    """Tables [v, u, channel] and the measured interpolation error.

    rgba (H, 2H+1, 4): rgb = pi f_d (N.A), alpha = pi K (N.A) (specular); emit (1, THERMAL_SIZE, 3)
    thermal radiance on mu = (k + 0.5)/THERMAL_SIZE, or None.
    error_rel: per band, the largest relative error of the looked-up reff (and emitted radiance)
    against the core at the texel corners where mu0, mu >= MU_MIN (i, e <= 88 deg).
    fresnel (3,), half (3,), s: the constants the shader multiplies in."""
    height: int
    frame: np.ndarray
    rgba: np.ndarray
    emit: np.ndarray | None
    error_rel: np.ndarray
    fresnel: np.ndarray
    half: np.ndarray
    s: float
    specular: bool
    view: np.ndarray
    sky: np.ndarray | None = None      # (1, THERMAL_SIZE, 3): E_sky q(mu), x AO in the shader

    @property
    def max_error_rel(self) -> float:
        return float(np.max(self.error_rel))

    @property
    def nbytes(self) -> int:
        return int(self.rgba.nbytes + (0 if self.emit is None else self.emit.nbytes * 4 // 3))


def tan_facet(normals, half):
    """tan of the facet tilt, |N x A| / (N . A), as the shader computes it (N.A floored at 1e-30)."""
    N = np.asarray(normals, dtype=np.float64)
    return np.linalg.norm(np.cross(N, half), axis=-1) / np.maximum(N @ half, 1e-30)


def _table_1d(fn, floor_rel=0.0):
    """A 1-D table of fn(mu) (..., 3) on mu = (k + 0.5)/THERMAL_SIZE, shape (1, THERMAL_SIZE, 3),
    and its linear-lookup error (relative, per band) between the nodes for mu >= MU_MIN, with
    relative errors taken against max(|fn|, floor_rel x the band's largest |fn|)."""
    table = fn((np.arange(THERMAL_SIZE) + 0.5) / THERMAL_SIZE)[None]
    mu_f = np.linspace(MU_MIN, 1.0, 20001)
    want = fn(mu_f)
    got = bilinear(table, np.stack([mu_f, np.full_like(mu_f, 0.5)], axis=-1))
    floor = np.maximum(floor_rel * np.max(np.abs(want), axis=0), 1e-300)
    return table, np.max(np.abs(got - want) / np.maximum(np.abs(want), floor), axis=0)


def bake(params, to_sun, to_view, *, flags, term, h_function, vals, height) -> LutBake:
    """Tabulate the core at the texel centres; measure the lookup error at the texel corners."""
    L = _unit(to_sun, "to_sun_world")
    V = _unit(to_view, "to_view_world")
    R = lut_frame(L, V)
    A = half_vector(R)
    kw = dict(flags=flags, term=term, h_function=h_function)
    want_d, want_s, want_t = wanted(flags, term)
    n_at = lut_normals(height, R)
    W = n_at.shape[1]
    # only |phi| <= 90 deg (+2 texels) can be lit and seen (N.A > 0); N.A <= 0 stores 0 (d = 0)
    cols = np.nonzero(np.abs(2.0 * np.pi * ((np.arange(W) + 0.5) / W - 0.5)) <= np.pi / 2 + 4.0 * np.pi / W)[0]
    c0, c1 = int(cols[0]), int(cols[-1]) + 1
    at = core_values(params, n_at[:, c0:c1], L, V, **kw)
    d = np.maximum(n_at[:, c0:c1] @ A, 0.0)[..., None]            # N.A = (mu0 + mu) / (2 cos(g/2))
    rgba = np.zeros(n_at.shape[:2] + (4,))
    rgba[:, c0:c1] = np.concatenate([at.diffuse * d, at.spec_k[..., None] * d], axis=-1)
    s = float(params_for_flags(params, flags).s or 0.0) if want_s else 0.0
    err = np.zeros(3)
    if want_d or want_s:
        nc = lut_normals(height, R, corners=True)[:, c0:c1 + 1]
        ref = core_values(params, nc, L, V, **kw)
        seen = (ref.mu0 >= MU_MIN) & (ref.mu >= MU_MIN)
        got = shader_reff(at, rgba, lut_uv(nc, R), nc, A, s)
        want = ref.diffuse + (ref.fresnel * (ref.spec_k * np.exp(-s * np.minimum(tan_facet(nc, A), 1e30)))[..., None]
                              if want_s else 0.0)
        rel = np.abs(got - want) / np.maximum(np.abs(want), 1e-30)
        err = np.maximum(err, np.max(np.where(seen[..., None] & (np.abs(want) > 1e-5), rel, 0.0).reshape(-1, 3), axis=0))
    emit = sky = None
    if want_t:   # thermal: gamma H(mu) B(T) on a 1-D mu grid (seen wherever N.V > 0, lit or not)
        emit, e = _table_1d(lambda mu: _thermal(params, flags, h_function, vals, mu))
        err = np.maximum(err, e)
    if wanted_sky(flags, term):
        sky, e = _table_1d(lambda mu: _sky(params, h_function, vals, mu), floor_rel=1e-6)
        err = np.maximum(err, e)
    f32 = (lambda a: None if a is None else a.astype(np.float32))
    return LutBake(height, R, rgba.astype(np.float32), f32(emit), err, at.fresnel, A, s, want_s, V, f32(sky))


def bake_to_tolerance(params, to_sun, to_view, *, flags, term, h_function, vals, tol,
                      heights=LUT_HEIGHTS) -> LutBake:
    """The smallest table in `heights` whose interpolation error is <= tol (relative); the
    largest one tried when none is (the caller compares max_error_rel with tol)."""
    b = None
    for h in heights:
        b = bake(params, to_sun, to_view, flags=flags, term=term, h_function=h_function,
                 vals=vals, height=h)
        if b.max_error_rel <= tol:
            break
    return b
