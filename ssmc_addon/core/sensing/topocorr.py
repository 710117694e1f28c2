"""Terrain-normalised reflectance and the empirical topographic corrections beside it (issue #28
item 6; bpy-free).

**Terrain-normalised reflectance** (this method): the reflectance factor REFF = pi r / mu0
(unitless; direct sun, no sky) each pixel would have on flat ground under a stated reference
geometry (default: the scene's own sun zenith, nadir view): per pixel, w per band is retrieved for
the pixel's class with the class's shape parameters (core.classification.classify.retrieve_w: the full forward
model at the pixel's own i, e, psi, sun visibility and sky view), then the class's model is
evaluated at the reference geometry (core.physics.hapke.evaluate on a grid of W_GRID_N values of w per
band, interpolated linearly in w: the REFF at a fixed geometry is smooth and monotonic in w).

**The empirical corrections** act on the flat-terrain surface reflectance (what they are applied
to in practice: atmosphere removed, terrain ignored)

    rho = pi (y - L_path) / T / (J cos z_s + E_sky)                    (unitless)

with cos i the local incidence, z_s the sun zenith, s the slope (deg), per band b:

- C-correction (Teillet, Guindon and Goodenough 1982): regress rho = a + m cos i over the
  pixels of a stratum, c = a / m; rho_C = rho (cos z_s + c) / (cos i + c).
- Minnaert with slope (Smith, Lin and Ranson 1980; Colby 1991): regress
  ln(rho cos s) = ln rho_n + k ln(cos i cos s); rho_M = rho cos s (cos z_s / (cos i cos s))^k.
- SCS+C (Soenen, Peddle and Coburn 2005): rho_SCS+C = rho (cos s cos z_s + c) / (cos i + c),
  c from the C-correction's regression.

The coefficients are fitted per stratum (the class map's labels, or a given mask) over its
sunlit pixels (sun visibility 1, cos i > COS_I_MIN); pixels not sunlit get NaN from Minnaert and
the C-based corrections where cos i + c <= 0.
"""
from __future__ import annotations

import math

import numpy as np

#: pixels with cos i at or below this are left out of the regressions (and NaN for Minnaert)
COS_I_MIN = 0.05
#: the w grid of the reference-geometry evaluation
W_GRID_N = 512
#: the fewest pixels a stratum's regression is fitted from (fewer: the corrections are NaN there)
MIN_STRATUM_PIXELS = 50
METHODS = ("c_correction", "minnaert", "scs_c")


def flat_reflectance(img) -> np.ndarray:
    """(ny, nx, nb) rho = pi (y - L_path) / T / (J cos z_s + E_sky) (module doc), NaN off the valid pixels."""
    mu_s = math.cos(math.radians(img.sun_zenith_deg))
    rho = math.pi * (img.radiance.astype(np.float64) - img.path_radiance) / img.transmittance \
        / (img.direct * mu_s + img.sky)
    return np.where(img.valid[..., None], rho, np.nan)


def cos_incidence(img) -> np.ndarray:
    return np.cos(np.radians(img.incidence_deg.astype(np.float64)))


def cos_slope(img) -> np.ndarray:
    return np.clip(np.nan_to_num(img.normal_z.astype(np.float64), nan=1.0), 0.0, 1.0)


def sunlit_mask(img) -> np.ndarray:
    return img.valid & (img.sun_visibility >= 1.0) & (cos_incidence(img) > COS_I_MIN)


def coefficients(rho, cos_i, cos_s, mask) -> dict:
    """Per band, over the pixels of `mask`: {"c": c, "a": a, "m": m, "k": Minnaert k, "n": pixels}."""
    r = rho[mask]
    ci = cos_i[mask]
    cs = cos_s[mask]
    nb = r.shape[-1]
    out = {"a": [], "m": [], "c": [], "k": [], "n": int(mask.sum())}
    for b in range(nb):
        x = r[:, b]
        ok = np.isfinite(x)
        m, a = np.polyfit(ci[ok], x[ok], 1)
        out["a"].append(float(a))
        out["m"].append(float(m))
        out["c"].append(float(a / m) if m != 0 else float("inf"))
        pos = ok & (x > 0)
        k, _ = np.polyfit(np.log(ci[pos] * cs[pos]), np.log(x[pos] * cs[pos]), 1)
        out["k"].append(float(k))
    return out


def apply(method, rho, cos_i, cos_s, cos_z, coef, mask=None) -> np.ndarray:
    """One empirical correction (METHODS) of rho (n, nb) with the stratum's coefficients."""
    ci = cos_i[..., None]
    cs = cos_s[..., None]
    with np.errstate(divide="ignore", invalid="ignore"):
        if method == "c_correction":
            c = np.asarray(coef["c"])
            out = rho * (cos_z + c) / (ci + c)
            out = np.where(ci + c > 0, out, np.nan)
        elif method == "scs_c":
            c = np.asarray(coef["c"])
            out = rho * (cs * cos_z + c) / (ci + c)
            out = np.where(ci + c > 0, out, np.nan)
        elif method == "minnaert":
            k = np.asarray(coef["k"])
            out = rho * cs * (cos_z / (ci * cs)) ** k
            out = np.where(ci > COS_I_MIN, out, np.nan)
        else:
            raise ValueError(method)
    return out


def empirical(img, strata=None, *, mask=None) -> tuple[dict, dict]:
    """({method: (ny, nx, nb) corrected reflectance}, {stratum: coefficients}). strata: (ny, nx)
    integer labels (each label's sunlit pixels fit its coefficients; labels < 0 and strata with
    fewer than MIN_STRATUM_PIXELS sunlit pixels are left NaN), or None with `mask`: one stratum,
    the coefficients fitted over `mask`'s sunlit pixels and applied everywhere valid."""
    rho = flat_reflectance(img)
    ci, cs = cos_incidence(img), cos_slope(img)
    cz = math.cos(math.radians(img.sun_zenith_deg))
    lit = sunlit_mask(img)
    out = {m: np.full(rho.shape, np.nan) for m in METHODS}
    coefs = {}
    if strata is None:
        groups = {"all": (lit & (mask if mask is not None else True), img.valid)}
    else:
        groups = {int(s): (lit & (strata == s), img.valid & (strata == s)) for s in np.unique(strata[img.valid])
                  if s >= 0}
    for s, (fit_mask, apply_mask) in groups.items():
        if int(fit_mask.sum()) < MIN_STRATUM_PIXELS:
            continue
        co = coefficients(rho, ci, cs, fit_mask)
        coefs[s] = co
        for m in METHODS:
            out[m][apply_mask] = apply(m, rho[apply_mask], ci[apply_mask], cs[apply_mask], cz, co)
    return out, coefs


def terrain_normalised(img, cands, labels, w, *, reference=None) -> tuple[np.ndarray, dict]:
    """(ny, nx, nb) terrain-normalised REFF (module doc) from per-pixel w (ny, nx, nb; NaN where not
    retrieved) of each pixel's code `labels` (ny, nx; codes of `cands`, others NaN), and the
    reference geometry record. reference: {"incidence_deg", "emission_deg", "azimuth_deg"}
    (default: the scene's sun zenith, nadir view)."""
    from ..physics.geometry import geometry_from_angles
    from ..physics.hapke import evaluate
    ref = {"incidence_deg": float(img.sun_zenith_deg), "emission_deg": 0.0, "azimuth_deg": 0.0,
           **(reference or {})}
    g = geometry_from_angles(np.array([ref["incidence_deg"]]), np.array([ref["emission_deg"]]),
                             np.array([ref["azimuth_deg"]]))
    nb = len(img.bands)
    wg = np.linspace(0.0, 0.999, W_GRID_N)
    out = np.full(w.shape, np.nan)
    for c in cands.codes:
        sel = labels == c
        if not sel.any():
            continue
        p = cands.params[c]
        tab = np.array([np.asarray(evaluate(p.replace(w=np.full(nb, x)), g, h_function=img.h_function,
                                            quantity="reff").total).reshape(-1) for x in wg])
        ww = w[sel]
        out[sel] = np.stack([np.where(np.isfinite(ww[:, b]), np.interp(np.nan_to_num(ww[:, b]), wg, tab[:, b]), np.nan)
                             for b in range(nb)], -1)
    rec = {**ref, "quantity": "REFF = pi r / mu0 (bidirectional reflectance factor, direct sun only), unitless",
           "note": "the reflectance factor each pixel would have on flat ground at this geometry (its class's "
                   "shape parameters, its own retrieved w)"}
    return out, rec


def stats(values, cos_i, mask) -> dict:
    """Per band over `mask` (finite values only): Pearson correlation with cos i, coefficient of
    variation std/mean, mean, pixels."""
    v = values[mask]
    c = cos_i[mask]
    out = {"corr_cos_i": [], "cv": [], "mean": [], "pixels": []}
    for b in range(v.shape[-1]):
        ok = np.isfinite(v[:, b]) & np.isfinite(c)
        x = v[ok, b]
        out["corr_cos_i"].append(float(np.corrcoef(c[ok], x)[0, 1]) if ok.sum() > 2 else float("nan"))
        out["cv"].append(float(np.std(x) / np.mean(x)) if ok.sum() > 2 else float("nan"))
        out["mean"].append(float(np.mean(x)) if ok.any() else float("nan"))
        out["pixels"].append(int(ok.sum()))
    return out
