"""Failure maps (issue #14 item 2): where each approximation of the project departs from its
reference, computed by the core (numpy only, no bpy). Each `*_map` returns a plain dict of
lists/floats (JSON-ready: the numbers behind the chart, benchmarks/bench_failuremaps.py draws them)
with the grid, the error field and a `region` summary -- the documented region (docs/benchmarks.md)
that tests/core/test_failure_maps.py checks.

Maps:
- `h_map`: each H approximation (Hapke 1981 Eq. 8.57, Hapke 2002 Eq. 13; notes §2) against the
  exact Chandrasekhar H (`core.physics.hfunc`, <= 1e-7) over (w, mu): relative error, and where it exceeds
  0.1 %, 1 %, 5 %.
- `energy_map`: directional-hemispherical reflectance r_h(mu0) (albedo, 1) of a conservative
  (w = 1) rough surface over (i, theta_bar) -- Hapke 1984's roughness correction -- and of the
  specular term alone over (i, s) for both masking variants ("paper", "smith"): where r_h > 1
  (energy not conserved) or non-finite.
- `roughness_map`: Hapke 1984's rough Lambertian (A/pi) mu0e S against a brute-force facet ensemble
  (`roughness_bruteforce`: a periodic Gaussian random heightfield of the same mean slope, every
  facet lit and seen or not by ray marching) over (theta_bar, i, e, psi).
- `lut_map`: the table method's bilinear interpolation error (core.shading.shaderlut) against the core
  over the normals a pass can see, binned by min(mu0, mu) (the horizon) and by position on the
  table's sphere map.
- `decimation_map`: the mesh at k x the DEM spacing (core.terrain.dem.decimate) against full resolution:
  relative error of mu0 (a Lambertian facet's radiance) per slope bin.
- `stability_table`: every parameter at each of its bounds (core.physics.paramspec) x grazing geometries x
  every H choice: the count of NaN, Inf and negative values of core.physics.hapke.evaluate (must be 0).
"""
from __future__ import annotations

import math

import numpy as np

from ..physics import hapke, hfunc
from ..physics.geometry import geometry_from_angles, geometry_from_vectors
from ..physics.params import HapkeParams

H_THRESHOLDS = (1e-3, 1e-2, 5e-2)


def _l(a):
    return np.asarray(a, float).tolist()


def h_map(method: str, *, n_w: int = 101, n_mu: int = 101) -> dict:
    """Relative error |H_method - H_exact| / H_exact over w in [0, 1] x mu in [0, 1] (notes §2)."""
    w = np.linspace(0.0, 1.0, n_w)
    mu = np.linspace(0.0, 1.0, n_mu)
    W, M = np.meshgrid(w, mu, indexing="ij")
    exact = hfunc.H(M, W, "exact")
    approx = hfunc.H(M, W, method)
    rel = np.abs(approx - exact) / exact
    region = {}
    for t in H_THRESHOLDS:
        over = rel > t
        region[f"{t:g}"] = {"fraction": float(over.mean()),
                            "w_min": float(W[over].min()) if over.any() else None,
                            "mu_min": float(M[over].min()) if over.any() else None}
    k = np.unravel_index(np.argmax(rel), rel.shape)
    return {"method": method, "w": _l(w), "mu": _l(mu), "rel_error": _l(rel), "max": float(rel.max()),
            "argmax": {"w": float(W[k]), "mu": float(M[k])}, "thresholds": list(H_THRESHOLDS), "region": region}


def energy_map(*, n_i: int = 19, n_theta: int = 13, n_s: int = 8, quad: int = 48) -> dict:
    """Albedo r_h(mu0) (1, Gauss quadrature `quad` x `quad` over the emission hemisphere) of
    (a) the diffuse term with w = 1, isotropic, no opposition, over incidence i (deg, to 89.5) x
    theta_bar (deg, 0..60, Hapke 1984); (b) the specular term alone (w = 0, n = 1.5) over i x s for
    "paper" and "smith" masking. Energy is conserved where r_h <= 1 (+ the quadrature's error,
    `tol`, from the smooth w = 1 case where r_h = 1 exactly)."""
    i_deg = np.concatenate([np.linspace(0.0, 85.0, n_i - 2), [88.0, 89.5]])
    mu0 = np.cos(np.radians(i_deg))
    theta = np.linspace(0.0, 60.0, n_theta)
    rough = np.empty((n_theta, n_i))
    for a, tb in enumerate(theta):
        p = HapkeParams.from_dict(dict(w=[1.0], h=0.0, xi=0.0, theta_bar=float(tb)))
        rough[a] = hapke.directional_hemispherical_r(p, mu0, "exact", n_mu=quad, n_psi=quad,
                                                     terms=("diffuse",))[..., 0]
    tol = float(np.max(np.abs(rough[0] - 1.0)))       # theta_bar 0, w 1: r_h = 1 (notes §2)
    s_vals = np.geomspace(0.5, 50.0, n_s)
    spec = {}
    for masking in ("paper", "smith"):
        out = np.empty((n_s, n_i))
        for a, s in enumerate(s_vals):
            p = HapkeParams.from_dict(dict(w=[0.0], h=0.0, xi=0.0, n=1.5, s=float(s), specular_masking=masking))
            out[a] = hapke.directional_hemispherical_r(p, mu0, "exact", n_mu=quad, n_psi=quad,
                                                       terms=("specular",))[..., 0]
        spec[masking] = out
    limit = 1.0 + max(tol, 1e-6)

    def summary(a, axis_vals, axis_name):
        bad = ~np.isfinite(a) | (a > limit)
        rows = [float(v) for v, b in zip(axis_vals, bad.any(axis=1)) if b]
        cols = i_deg[bad.any(axis=0)]
        return {"violations": int(bad.sum()), "nonfinite": int((~np.isfinite(a)).sum()),
                "max_r_h": float(np.nanmax(a)), f"{axis_name}_violating": rows,
                "i_min_violating_deg": float(cols.min()) if cols.size else None}
    return {"i_deg": _l(i_deg), "theta_bar_deg": _l(theta), "s": _l(s_vals), "quadrature": quad, "tol": tol,
            "roughness_r_h": _l(rough), "specular_r_h": {k: _l(v) for k, v in spec.items()},
            "masking_difference": _l(np.abs(spec["paper"] - spec["smith"])),
            "region": {"roughness": summary(rough, theta, "theta_bar"),
                       **{f"specular_{k}": summary(v, s_vals, "s") for k, v in spec.items()}}}


def _gaussian_surface(theta_bar_deg, n, corr, seed):
    """Periodic Gaussian random heightfield (cell units, correlation length ~corr cells) and its
    spectral gradients, scaled to Hapke's mean slope tan(theta_bar) = (2/pi) <tan theta> (Hapke
    1984): Rayleigh slopes of per-axis deviation sigma have <tan theta> = sigma sqrt(pi/2), so
    sigma = tan(theta_bar) sqrt(pi/2)."""
    rng = np.random.default_rng(seed)
    k = np.fft.fftfreq(n)
    spec = np.fft.fft2(rng.normal(size=(n, n))) * np.exp(-((math.pi * corr) ** 2) * (k[:, None] ** 2 + k[None, :] ** 2))
    ik = 2j * math.pi * k
    z = np.real(np.fft.ifft2(spec))
    gx = np.real(np.fft.ifft2(spec * ik[None, :]))
    gy = np.real(np.fft.ifft2(spec * ik[:, None]))
    scale = math.tan(math.radians(theta_bar_deg)) * math.sqrt(math.pi / 2.0) / math.sqrt(0.5 * (gx.var() + gy.var()))
    return z * scale, gx * scale, gy * scale


def _clear(z, d, tan_el):
    """Posts whose ray towards the horizontal unit direction d, rising at tan_el, clears the
    periodic surface z (bilinear, half-cell steps up to the relief's reach)."""
    n = z.shape[0]
    ys, xs = np.mgrid[0:n, 0:n].astype(float)
    ok = np.ones(z.shape, bool)
    reach = (z.max() - z.min()) / max(tan_el, 1e-9)
    for t in np.arange(0.5, min(reach, 2.0 * n) + 0.5, 0.5):
        x = (xs + t * d[0]) % n
        y = (ys + t * d[1]) % n
        x0, y0 = np.floor(x).astype(int), np.floor(y).astype(int)
        fx, fy = x - x0, y - y0
        x1, y1 = (x0 + 1) % n, (y0 + 1) % n
        zz = (z[y0, x0] * (1 - fx) * (1 - fy) + z[y0, x1] * fx * (1 - fy) + z[y1, x0] * (1 - fx) * fy
              + z[y1, x1] * fx * fy)
        ok &= zz <= z + t * tan_el
    return ok


def roughness_bruteforce(theta_bar_deg, i_deg, e_deg, psi_deg, *, n=192, corr=6.0, seed=0) -> float:
    """r / A (sr^-1) of a rough surface of Lambertian facets (albedo A): the radiance of every facet
    (A/pi) J mu0_f, counted where it is lit (mu0_f > 0, ray to the sun clear) and seen (mu_f > 0,
    ray to the sensor clear), weighted by its projected area mu_f / n_z, over the horizontal area's
    projection cos e (notes §3's quantity, brute force)."""
    z, gx, gy = _gaussian_surface(theta_bar_deg, n, corr, seed)
    nrm = np.stack([-gx, -gy, np.ones_like(gx)], axis=-1)
    nz = 1.0 / np.linalg.norm(nrm, axis=-1)
    nrm = nrm * nz[..., None]
    i, e, p = (math.radians(v) for v in (i_deg, e_deg, psi_deg))
    L = np.array([math.sin(i), 0.0, math.cos(i)])
    V = np.array([math.sin(e) * math.cos(p), math.sin(e) * math.sin(p), math.cos(e)])

    def seen(D):
        h = math.hypot(D[0], D[1])
        mu = nrm @ D
        return (mu > 0) & (_clear(z, D[:2] / h, D[2] / h) if h > 1e-12 else True), mu
    vis_l, mu0f = seen(L)
    vis_v, muf = seen(V)
    return float(np.sum(np.where(vis_l & vis_v, mu0f * muf / nz, 0.0)) / (n * n * math.cos(e)) / math.pi)


#: geometries of the roughness map (i, e, psi deg): single-direction cases, back- and forward scattering
ROUGH_GEOMS = [(30.0, 0.0, 0.0), (75.0, 0.0, 0.0), (0.0, 80.0, 0.0), (60.0, 30.0, 0.0), (80.0, 60.0, 90.0),
               (60.0, 60.0, 180.0), (85.0, 30.0, 180.0)]


def roughness_map(theta_bars=(10.0, 20.0, 30.0), geoms=None, *, n=192) -> dict:
    """Hapke 1984 (core.physics.hapke.roughness_shadowing: r/A = mu0e S / pi for Lambertian facets)
    against `roughness_bruteforce`; departure = Hapke / brute force - 1."""
    geoms = ROUGH_GEOMS if geoms is None else geoms
    rows = []
    for tb in theta_bars:
        for (i, e, p) in geoms:
            g = geometry_from_angles(np.array(i), np.array(e), np.array(p))
            R = hapke.roughness_shadowing(g, math.radians(tb))
            model = float(R.mu0e) * float(R.S) / math.pi
            brute = roughness_bruteforce(tb, i, e, p, n=n)
            rows.append({"theta_bar_deg": tb, "i": i, "e": e, "psi": p, "hapke": model, "brute_force": brute,
                         "smooth": math.cos(math.radians(i)) / math.pi, "departure": model / brute - 1.0})
    return {"rows": rows, "grid": n}


#: a material with every term of the table (diffuse, opposition, roughness, specular)
LUT_MATERIAL = dict(w=[0.7, 0.4, 0.1], h=0.2, xi=0.1, theta_bar=15, n=[1.33, 1.5, 2.0], s=5)


def lut_map(*, height: int = 128, g_deg: float = 40.0, n: int = 60000, seed: int = 7,
            material: dict | None = None) -> dict:
    """The lut method's lookup error (relative, reflectance factor) against the core at `n` random
    normals that see the sun and the sensor (core.shading.shaderlut.MU_MIN), for a table of `height`
    texels, sun at phase angle g from a nadir sensor: per bin of min(mu0, mu) (towards the
    horizon) and the maximum the bake reports (texel corners)."""
    from ..shading import shaderlut as SL
    from ..shading import shaderparams as SP
    p = HapkeParams.from_dict(material or LUT_MATERIAL, nbands=3)
    b3 = SP.Bands3.from_any({"j": (1.0, 2.0, 0.5)})
    L = np.array([math.sin(math.radians(g_deg)), 0.0, math.cos(math.radians(g_deg))])
    V = np.array([0.0, 0.0, 1.0])
    st = SP.ShaderSettings(h_function="exact")
    vals = SP.input_values(p, b3, L, st)
    flags, _ = SP.flags_and_pruning(p, b3, vals["sun"], st, vals)
    b = SL.bake(p, L, V, flags=flags, term="total", h_function="exact", vals=vals, height=height)
    rng = np.random.default_rng(seed)
    nrm = rng.normal(size=(n, 3))
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
    nrm = nrm[(nrm @ L >= SL.MU_MIN) & (nrm @ V >= SL.MU_MIN)]
    at = SL.core_values(p, nrm, L, V, flags=flags, term="total", h_function="exact")
    got = SL.shader_reff(at, b.rgba, SL.lut_uv(nrm, b.frame), nrm, b.half, b.s)
    gm = geometry_from_vectors(nrm, L, V)
    want = np.pi * (hapke.diffuse_brdf(p, gm, "exact") + hapke.specular_brdf(p, gm))
    rel = np.max(np.abs(got - want) / np.maximum(np.abs(want), 1e-30), axis=-1)
    rel = np.where(np.max(np.abs(want), axis=-1) > 1e-5, rel, 0.0)
    m = np.minimum(nrm @ L, nrm @ V)
    edges = np.array([SL.MU_MIN, 0.05, 0.1, 0.2, 0.35, 0.5, 0.7, 1.0])
    idx = np.clip(np.digitize(m, edges) - 1, 0, len(edges) - 2)
    p99 = [float(np.percentile(rel[idx == k], 99)) if np.any(idx == k) else None for k in range(len(edges) - 1)]
    mx = [float(rel[idx == k].max()) if np.any(idx == k) else None for k in range(len(edges) - 1)]
    uv = SL.lut_uv(nrm, b.frame)
    return {"height": height, "g_deg": g_deg, "mu_edges": _l(edges), "p99_per_bin": p99, "max_per_bin": mx,
            "reported_max": float(b.max_error_rel), "max": float(rel.max()), "p99": float(np.percentile(rel, 99)),
            "u": _l(uv[:, 0]), "v": _l(uv[:, 1]), "rel_error": _l(rel), "min_mu": _l(m)}


def synthetic_hill(n: int = 257, spacing_m: float = 10.0, relief_m: float = 400.0) -> np.ndarray:
    """A Gaussian hill with ridges (m): slopes from 0 to ~70 deg on one grid."""
    x = (np.arange(n) - (n - 1) / 2) * spacing_m
    X, Y = np.meshgrid(x, x)
    r = n * spacing_m / 6.0
    return relief_m * np.exp(-(X**2 + Y**2) / (2 * r * r)) + 0.08 * relief_m * np.sin(X / 60.0) * np.cos(Y / 90.0)


def decimation_map(factors=(2, 4), *, z=None, spacing_m: float = 10.0, sun_zenith_deg: float = 40.0) -> dict:
    """Relative error of mu0 = N.L (the radiance of a Lambertian facet; the Hapke terms follow the
    same normals) when the DEM is sampled every k-th post (core.terrain.dem.decimate's grid) against the
    full-resolution normals at the same posts, per slope bin (deg) of the full-resolution surface."""
    from ..terrain.skyview import facet_normals
    z = synthetic_hill() if z is None else np.asarray(z, float)
    s = math.radians(sun_zenith_deg)
    L = np.array([math.sin(s) * 0.7071, math.sin(s) * 0.7071, math.cos(s)])
    full = facet_normals(z, (spacing_m, spacing_m))
    slope_edges = np.arange(0.0, 75.0, 5.0)
    out = {"slope_edges_deg": _l(slope_edges), "sun_zenith_deg": sun_zenith_deg, "factors": list(factors),
           "spacing_m": spacing_m, "p99": {}, "median": {}, "count": {}}
    for k in factors:
        zc = z[::k, ::k]
        coarse = facet_normals(zc, (spacing_m * k, spacing_m * k))
        ref = full[::k, ::k]
        mu_ref = ref @ L
        mu_c = coarse @ L
        slope = np.degrees(np.arccos(np.clip(ref[..., 2], -1, 1)))
        ok = mu_ref > 0.1                       # lit facets (relative error of a shadowed one is 0/0)
        rel = np.abs(mu_c - mu_ref) / np.maximum(mu_ref, 1e-12)
        idx = np.digitize(slope, slope_edges) - 1
        p99, med, cnt = [], [], []
        for b in range(len(slope_edges) - 1):
            sel = ok & (idx == b)
            cnt.append(int(sel.sum()))
            p99.append(float(np.percentile(rel[sel], 99)) if sel.sum() >= 20 else None)
            med.append(float(np.median(rel[sel])) if sel.sum() >= 20 else None)
        out["p99"][str(k)], out["median"][str(k)], out["count"][str(k)] = p99, med, cnt
    return out


#: grazing and singular geometries of the stability sweep (i, e, psi deg)
GRAZING = [(0.0, 0.0, 0.0), (89.9, 89.9, 0.0), (89.9, 89.9, 180.0), (90.0, 0.0, 0.0), (0.0, 90.0, 0.0),
           (90.0, 90.0, 0.0), (89.99, 0.01, 90.0), (45.0, 45.0, 0.0), (60.0, 89.999, 180.0), (1e-6, 1e-6, 0.0),
           (85.0, 85.0, 179.999), (30.0, 89.0, 0.0)]

BASE = dict(w=0.5, h=0.06, xi=-0.2, theta_bar=20.0, n=1.5, s=5.0)


def _bound_values(name, default):
    """Values at and just inside each end of a parameter's bound (core.physics.paramspec)."""
    from ..physics.paramspec import bound
    bd = bound(name)
    vals = []
    for end, is_open, sign in ((bd.lo, bd.lo_open, 1.0), (bd.hi, bd.hi_open, -1.0)):
        if end is None:
            continue
        eps = max(abs(end), 1.0) * 1e-9
        vals.append(end + sign * eps if is_open else end)
        vals.append(end + sign * 1e-3 * max(abs(end), 1.0))
    return vals or [default]


def stability_table() -> dict:
    """NaN / Inf / negative counts of core.physics.hapke.evaluate (total, r sr^-1) with each parameter at
    each bound, every other at BASE, over GRAZING x every H choice (and both masking variants,
    both phase functions). Rows: parameter -> counts; totals."""
    i, e, psi = (np.array(v) for v in zip(*GRAZING))
    geom = geometry_from_angles(i, e, psi)
    rows = []
    cases = []
    for name in ("w", "h", "xi", "theta_bar", "n", "s"):
        for v in _bound_values("theta_bar_deg" if name == "theta_bar" else name, BASE[name]):
            cases.append((name, v, dict(BASE, **{name: v})))
    for name in ("b", "c"):
        for v in _bound_values(name, 0.3):
            d = {k: BASE[k] for k in ("w", "h", "theta_bar", "n", "s")}
            d.update(b=0.3, c=0.2)
            d[name] = v
            cases.append((name, v, d))
    for masking in ("paper", "smith"):
        cases.append(("specular_masking", masking, dict(BASE, specular_masking=masking)))
    cases.append(("w", "1 (b0 1)", dict(BASE, w=1.0, b0=1.0)))
    total = {"nan": 0, "inf": 0, "negative": 0, "evaluations": 0}
    for name, v, d in cases:
        p = HapkeParams.from_dict(d, nbands=1)
        for h in hfunc.H_METHODS:
            with np.errstate(all="ignore"):        # counted below, not warned
                t = hapke.evaluate(p, geom, h_function=h, quantity="r").total
            c = {"nan": int(np.isnan(t).sum()), "inf": int(np.isinf(t).sum()),
                 "negative": int((t < 0).sum()), "evaluations": int(t.size)}
            rows.append({"param": name, "value": v if isinstance(v, str) else float(v), "h_function": h, **c})
            for key in total:
                total[key] += c[key]
    return {"geometries": [list(g) for g in GRAZING], "rows": rows, "total": total}
