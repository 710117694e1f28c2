"""Inverse Hapke-Shepard model: fit intrinsic parameters to measured reflectance (bpy-free).

The paper's inverse model (Baer et al. 2000, Section 2): from measured radiance and known input
energy compute the intrinsic parameters of an SSMC entry. The forward model is the physics core
(`core.physics.hapke.evaluate`, paper Eq. 2 with the notes' conventions), evaluated as reflectance factor
REFF = pi r / mu0 (unitless); measurements in any quantity are converted to REFF first
(`core.fit.measurements`).

Parameters: w per band; the shape parameters shared by all bands: b0 (per band, shared, or the
paper's exp(-w/2)), h, the phase function (xi of the paper's single-lobe p(g), or the double
Henyey-Greenstein (b, c)), optionally theta-bar (Hapke 1984 roughness), n and s (Shepard specular)
and a nuisance azimuth offset of the instrument. Solved with `scipy.optimize.least_squares`
(trust-region reflective, bounds) from several Latin-hypercube starts, best kept; optional robust
loss; 1-sigma uncertainties and correlations from the Jacobian at the optimum; plain-words
diagnostics following notes section 6. See docs/fitting.md.
"""
from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass

import numpy as np

from ...errors import SSMCInputError
from ..physics import paramspec
from .fit_diagnostics import _bootstrap_diagnostics, _comparison_diagnostics, _linear_sigma, diagnose
from .fit_model import (PHASES, START_RANGES, FitResult, FitSettings, _bounds_for, _layout, _Model,
                        _params_dict)
from .measurements import Measurements

#: The public surface of the fit: `fit` and the types and tables it takes and returns.
__all__ = [
    "fit", "lambertian_fit", "compare_models", "latin_hypercube", "MAX_FIT_BANDS", "MAX_JACOBIAN_BYTES",
    "AT_BOUND_FRACTION",
]

#: The most bands one fit takes. The fit is joint (w per band and the shared shape parameters), with
#: a dense Jacobian (values x parameters) and a covariance from its SVD; the report and the entry
#: carry the parameters' correlation matrix, (bands + shape)^2 numbers, which must fit the library's
#: entry size limit (library.MAX_FILE_BYTES, 4 MiB: about 400 parameters). Checked before fitting.
MAX_FIT_BANDS = 256
#: The most memory the dense Jacobian of the fit (values x parameters x 8 bytes) may take.
MAX_JACOBIAN_BYTES = 1 << 30
#: A parameter this close to a bound (fraction of its allowed range) is at the bound: a two-sided
#: 1-sigma would cross it (b0 = 2.998 of [0, 3] is a limit, not a measurement).
AT_BOUND_FRACTION = 1e-3


# --------------------------------------------------------------------------------------------
# the fit

def fit(meas: Measurements, settings: FitSettings | None = None, *, progress=None) -> FitResult:
    """Fit `meas` (any quantity; fitted as REFF). `progress(fraction, text)` is called per start.

    Raises SSMCInputError for inputs that cannot be fitted (fewer values than parameters, fewer
    distinct geometries than shape parameters, bad settings); returns a result whose diagnostics
    say what is weak or wrong otherwise (never a silent number).
    """
    settings = (settings or FitSettings()).validate()
    _check_size(meas, settings)
    t0 = time.perf_counter()
    y, sig = meas.reff()
    used = meas.mask.copy()
    if sig is None or not settings.use_sigma:
        sig_w = np.ones_like(y)
        weighted = False
    else:
        sig_w = np.where(used, sig, 1.0)
        weighted = True
    _check_degenerate(meas, settings, used)
    model = _Model(meas.i_deg, meas.e_deg, meas.psi_deg, settings)

    res = _fit_once(meas, y, sig_w, used, model, settings, weighted, progress, 0.0, 1.0)
    outlier_lines: list = []
    inv_s = np.where(used, 1.0 / sig_w, 0.0)
    zinfo: dict = {}
    out_mask = _outliers(res["resid_w"], used, settings.outlier_threshold, np.where(used, y, 0.0), inv_s,
                         info=zinfo)
    if settings.outliers == "drop" and out_mask.any():
        rows_out = out_mask.any(axis=1)
        outlier_lines = [int(x) for x in meas.lines[rows_out]]
        used2 = used & ~out_mask
        _check_degenerate(meas, settings, used2)
        if progress:
            progress(0.9, "refitting without outliers")
        res = _fit_once(meas, y, sig_w, used2, model, settings, weighted, None, 0.9, 1.0,
                        x_init=res["x"])
        used = used2
    result = _finish(meas, settings, model, res, y, sig_w, used, weighted, out_mask,
                     outlier_lines, t0, zinfo)
    result.extra["repeat_noise"] = _repeat_noise_sigma(meas, result, y, sig_w, used)
    if settings.uncertainty == "bootstrap" and result.ok:
        result.extra["bootstrap"] = _bootstrap(meas, y, sig_w, used, model, settings, weighted, res,
                                               result, progress)
        result.diagnostics += _bootstrap_diagnostics(result)
    if settings.compare_models and result.ok:
        result.extra["model_comparison"] = compare_models(meas, y, sig_w, used, settings, weighted,
                                                          result, progress)
        result.diagnostics += _comparison_diagnostics(result)
    result.elapsed_s = time.perf_counter() - t0
    if progress:
        progress(1.0, "done")
    return result


# --------------------------------------------------------------------------------------------
# uncertainty beyond the linearised sigma (issue #15 item 3)

def _bootstrap(meas, y, sig_w, used, model, settings, weighted, res, result, progress):
    """Bootstrap over geometries (Efron & Tibshirani 1993, resampling cases): draw the rows with
    replacement, refit from the optimum (one start; a row drawn c times weighs c, i.e. its sigma
    is divided by sqrt(c)), and report percentile intervals of every parameter. Catches what the
    linearised sigma misses along the degenerate directions (w-xi-b0, b0-h): asymmetric and
    bound-limited intervals."""
    rng = np.random.default_rng(settings.seed + 1)
    m = meas.n_geometries
    rows = np.flatnonzero(used.any(axis=1))
    B = settings.n_bootstrap
    draws, failed = [], 0
    for b in range(B):
        if progress and (b % max(1, B // 20) == 0):
            progress(0.9 + 0.1 * b / B, f"bootstrap {b + 1} of {B}")
        c = np.bincount(rng.choice(rows, size=rows.size, replace=True), minlength=m).astype(float)
        used_b = used & (c[:, None] > 0)
        sig_b = np.where(c[:, None] > 0, sig_w / np.sqrt(np.maximum(c, 1.0))[:, None], sig_w)
        if int(used_b.sum()) <= len(result.names) or not used_b.any(axis=0).all():
            failed += 1
            continue
        try:
            rb = _fit_once(meas, y, sig_b, used_b, model, settings, weighted, None, 0.0, 1.0,
                           x_init=res["x"])
        except SSMCInputError:
            failed += 1
            continue
        if rb["best"]["ok"]:
            draws.append(rb["x"])
        else:
            failed += 1
    X = np.array(draws) if draws else np.zeros((0, len(result.names)))
    out = {"n": int(X.shape[0]), "n_failed": failed, "names": list(result.names),
           "method": "bootstrap over geometries (rows drawn with replacement), refit from the optimum"}
    if X.shape[0] >= 10:
        q = np.percentile(X, [2.5, 16.0, 50.0, 84.0, 97.5], axis=0)
        out.update({"p2_5": q[0].tolist(), "p16": q[1].tolist(), "median": q[2].tolist(),
                    "p84": q[3].tolist(), "p97_5": q[4].tolist(), "sd": X.std(axis=0, ddof=1).tolist()})
    return out


def _repeat_noise_sigma(meas, result: FitResult, y, sig_w, used):
    """Parameter 1-sigma from the scatter of repeated rows (identical i, e, psi) instead of the
    misfit: the noise of the measurement alone (pooled over bands, weighted units); None without
    repeats. The misfit-based sigma also contains model error and geometry scatter."""
    info = result.extra.get("jac_info")
    if info is None:
        return None
    key = np.round(np.stack([meas.i_deg, meas.e_deg, meas.psi_deg], 1), 6)
    _, inv = np.unique(key, axis=0, return_inverse=True)
    inv = np.asarray(inv).reshape(-1)
    z = np.where(used, y / sig_w, np.nan)
    ss, dof = 0.0, 0
    for g in np.unique(inv):
        rows = np.flatnonzero(inv == g)
        if rows.size < 2:
            continue
        zz = z[rows]
        n = np.isfinite(zz).sum(axis=0)
        ok = n >= 2
        if ok.any():
            ss += float(np.nansum((zz[:, ok] - np.nanmean(zz[:, ok], axis=0)) ** 2))
            dof += int((n[ok] - 1).sum())
    if dof < 2:
        return None
    s2_rep = ss / dof
    J, free_idx, s2 = info
    sd = np.full(len(result.names), np.nan)
    sd[free_idx] = _linear_sigma(J, s2_rep)
    return {"noise_weighted": math.sqrt(s2_rep), "dof": dof, "sigma": sd.tolist(),
            "misfit_noise_weighted": math.sqrt(s2)}


# --------------------------------------------------------------------------------------------
# model comparison (issue #15 item 6)

def _aic(chi2, n, k, weighted):
    """Akaike information criterion: chi2 + 2k with sigma, else n ln(RSS/n) + 2k (as _bic)."""
    if weighted:
        return float(chi2 + 2 * k)
    return float(n * math.log(max(chi2, 1e-300) / n) + 2 * k)


def compare_models(meas, y, sig_w, used, settings, weighted, result, progress=None) -> list:
    """Fit the model variants hg1 / dhg x roughness on / off x specular on / off on the same
    values (the result's `used`, outliers not dropped again) with the other settings of the fit,
    and tabulate k, chi2 (or RSS), RMSE, AIC and BIC; the Lambertian fit is the last row. Lower
    AIC / BIC: better supported (a difference above ~6-10 is strong, Kass & Raftery 1995)."""
    rows = []
    N = int(used.sum())
    variants = [(ph, tb, sp) for ph in PHASES for tb in (False, True) for sp in (False, True)]
    for j, (ph, tb, sp) in enumerate(variants):
        if progress:
            progress(0.9 + 0.1 * j / len(variants), f"model comparison {j + 1} of {len(variants)}")
        fixed = tuple((n, v) for n, v in settings.fixed
                      if not (n in ("theta_bar_deg",) and tb) and n in _allowed_fixed(ph, sp))
        sv = dataclasses.replace(settings, phase=ph, fit_theta_bar=tb, specular=sp, fixed=fixed,
                                 compare_models=False, uncertainty="linear", outliers="flag",
                                 n_starts=min(settings.n_starts, 4))
        label = f"{ph}{' + roughness' if tb else ''}{' + specular' if sp else ''}"
        current = (ph == settings.phase and tb == settings.fit_theta_bar and sp == settings.specular)
        try:
            model = _Model(meas.i_deg, meas.e_deg, meas.psi_deg, sv)
            r = _fit_once(meas, y, sig_w, used, model, sv, weighted, None, 0.0, 1.0)
        except SSMCInputError as exc:
            rows.append({"model": label, "current": current, "ok": False, "note": exc.message})
            continue
        k = len(r["names"])
        d = np.where(used, model.reff(r["to_dict"](r["x"])) - y, 0.0)
        chi2 = float(np.sum(d ** 2 / sig_w ** 2 * used))
        rows.append({"model": label, "current": current, "ok": bool(r["best"]["ok"]), "k": k, "n": N,
                     "chi2": chi2, "rmse": float(np.sqrt(np.sum(d ** 2) / N)),
                     "aic": _aic(chi2, N, k, weighted), "bic": _bic(chi2, N, k, weighted)})
    A, rmse_l, chi2_l = _lambert(y, sig_w, used)
    nb = len(meas.bands)
    rows.append({"model": "lambertian (REFF = A per band)", "current": False, "ok": True, "k": nb, "n": N,
                 "chi2": chi2_l, "rmse": rmse_l, "aic": _aic(chi2_l, N, nb, weighted),
                 "bic": _bic(chi2_l, N, nb, weighted)})
    ok = [r_ for r_ in rows if r_.get("ok") and "bic" in r_]
    if ok:
        bmin = min(r_["bic"] for r_ in ok)
        amin = min(r_["aic"] for r_ in ok)
        for r_ in ok:
            r_["delta_bic"] = r_["bic"] - bmin
            r_["delta_aic"] = r_["aic"] - amin
    return rows


def _allowed_fixed(phase, specular):
    names = {"b0", "h", "theta_bar_deg", "psi_offset_deg"} | set(paramspec.phase_params(phase))
    return names | ({"n", "s"} if specular else set())


def _check_size(meas: Measurements, settings: FitSettings):
    """Refuse, before any work, a fit larger than the documented limits (MAX_FIT_BANDS,
    MAX_JACOBIAN_BYTES), saying why and what to do."""
    nb = len(meas.bands)
    if nb > MAX_FIT_BANDS:
        raise SSMCInputError(
            f"{nb} bands: a fit takes at most {MAX_FIT_BANDS} bands (w is fitted jointly in every "
            f"band with the shared shape parameters; the dense Jacobian, its SVD and the entry's "
            f"correlation table grow as bands^2). Average the spectrum to broader bands first "
            f"(e.g. 10 nm steps: 216 bands for 350-2500 nm) or fit part of the range",
            file=meas.source, entry="bands", field="bands")
    free, _ = _layout(meas.bands, settings)
    n_res = int(meas.mask.sum())
    need = n_res * len(free) * 8
    if need > MAX_JACOBIAN_BYTES:
        raise SSMCInputError(
            f"{n_res} values x {len(free)} parameters: the fit's Jacobian would take "
            f"{need / 2 ** 30:.2f} GiB, over the limit of {MAX_JACOBIAN_BYTES / 2 ** 30:g} GiB; fit "
            f"fewer bands or geometries at a time", file=meas.source, entry="values", field="bands")


def _check_degenerate(meas: Measurements, settings: FitSettings, used):
    free, _ = _layout(meas.bands, settings)
    n_par = len(free)
    n_val = int(used.sum())
    src = meas.source
    if n_val <= n_par:
        raise SSMCInputError(f"{n_val} measured values for {n_par} free parameters: a fit needs "
                             "more values than parameters (fix some parameters or add data)",
                             file=src, field="value")
    n_shape = sum(1 for _, kind, bk in free if bk is None)
    g = meas.phase_deg()
    usedrow = used.any(axis=1)
    from .measurements import _n_distinct
    n_geo = _n_distinct(meas.i_deg[usedrow], meas.e_deg[usedrow], g[usedrow])
    if n_geo < n_shape + 1:
        raise SSMCInputError(f"only {n_geo} distinct geometr{'y' if n_geo == 1 else 'ies'} (i, e, g) "
                             f"for {n_shape} shared shape parameters: the shape of the BRDF cannot be "
                             "fitted (repeated geometry?). Measure more geometries or fix parameters",
                             file=src, field="geometry")
    for k, b in enumerate(meas.bands):
        if not used[:, k].any():
            raise SSMCInputError(f"band '{b}' has no usable value", file=src, field=b)
    y = meas.values[used]
    if not (y > 0).any():
        raise SSMCInputError("every value is zero: a black sample has w = 0 and no BRDF shape to "
                             "fit (write such an entry by hand)", file=src, field="value")


@dataclass(frozen=True)
class _Problem:
    """The free parameters of one fit: their layout (`_layout`), bounds and index groups."""
    free: list                       # (name, kind, band index or None) per free parameter
    fixed: dict                      # name -> value of the parameters held
    names: list                      # free-parameter names, e.g. "w[450nm]", "h"
    kind_of: list                    # parameter kind per free parameter ("w", "b0", "h", ...)
    lo: np.ndarray                   # (p,) lower bounds
    hi: np.ndarray                   # (p,) upper bounds
    band_of: np.ndarray              # (p,) band index of a per-band parameter, -1 for a shared one
    shared_idx: np.ndarray           # indices of the shared parameters
    w_idx: np.ndarray                # indices of w per band
    b0b_idx: np.ndarray              # indices of b0 per band (settings.b0 = "per_band")


def _problem(bands, settings: FitSettings) -> _Problem:
    """What is fitted: the free parameters of `settings` over `bands` with their bounds."""
    free, fixed = _layout(bands, settings)
    band_of = np.array([-1 if bk is None else bk for _, _, bk in free])
    return _Problem(
        free=free, fixed=fixed, names=[n for n, _, _ in free], kind_of=[kind for _, kind, _ in free],
        lo=np.array([_bounds_for(kind, settings)[0] for _, kind, _ in free]),
        hi=np.array([_bounds_for(kind, settings)[1] for _, kind, _ in free]),
        band_of=band_of, shared_idx=np.flatnonzero(band_of < 0),
        w_idx=np.array([k for k, (_, kind, _) in enumerate(free) if kind == "w"]),
        b0b_idx=np.array([k for k, (_, kind, _) in enumerate(free) if kind == "b0" and band_of[k] >= 0], int))


class _Residuals:
    """Weighted residuals (model - y) / sigma of one fit and their Jacobian for the optimiser.
    `full(x)`: (m, nb), 0 where unused; `__call__(x)`: the used values; `jac(x)`: d residual / dx."""

    def __init__(self, model: _Model, pr: _Problem, bands, settings, yw, inv_s, used):
        self.model, self.pr, self.bands, self.settings = model, pr, bands, settings
        self.yw, self.inv_s, self.used = yw, inv_s, used
        self._last = {}

    def to_dict(self, x):
        return _params_dict(self.pr.names, x, self.pr.fixed, self.bands, self.settings)

    def full(self, x):
        # the residuals at the last x are kept: least_squares asks for the Jacobian at the point
        # whose residuals it has just evaluated (same x, same numbers)
        xb = x.tobytes()
        if self._last.get("x") == xb:
            return self._last["r"]
        r = (self.model.reff(self.to_dict(x)) - self.yw) * self.inv_s          # (m, nb), 0 where unused
        self._last["x"], self._last["r"] = xb, r
        return r

    def __call__(self, x):
        return self.full(x)[self.used]

    def jac(self, x):
        # forward differences grouped by structure (w_k and b0_k only touch band k): 1 + (#shared)
        # + (1 if per-band b0) model calls instead of 1 + p. With jacobian="grouped" the columns
        # of b0, h, xi are closed-form (_Model.derivatives, from the factors of the residuals at
        # x: no model call), which leaves 1 + (#shared - 3) model calls (3 instead of 6 in the
        # recommended gonio fit).
        pr, model, inv_s = self.pr, self.model, self.inv_s
        kind_of, band_of, hi = pr.kind_of, pr.band_of, pr.hi
        f0 = self.full(x)
        J = np.zeros((f0.size, x.size))
        closed = frozenset()
        if self.settings.jacobian == "grouped":
            d = self.to_dict(x)
            closed = model.analytic_kinds(d) & set(kind_of)
            if closed:
                # the forward-difference quotients (same steps as below), so the columns are the
                # differenced ones to rounding and the optimiser's path is unchanged
                steps = {}
                for k, kind in enumerate(kind_of):
                    if kind in closed and band_of[k] < 0:
                        st = 1e-6 * max(1.0, abs(x[k]))
                        steps[kind] = -st if x[k] + st > hi[k] else st
                der = model.derivatives(d, closed, steps)
                for k, kind in enumerate(kind_of):
                    if kind in closed:
                        col = der[kind] * inv_s                  # d residual / d parameter
                        if band_of[k] >= 0:
                            c1 = np.zeros_like(col)
                            c1[:, band_of[k]] = col[:, band_of[k]]
                            col = c1
                        J[:, k] = col.reshape(-1)
        groups = ([pr.w_idx] + ([pr.b0b_idx] if pr.b0b_idx.size and "b0" not in closed else [])
                  + [np.array([k]) for k in pr.shared_idx if kind_of[k] not in closed])
        for grp in groups:
            step = 1e-6 * np.maximum(1.0, np.abs(x[grp]))
            up = x[grp] + step > hi[grp]
            step = np.where(up, -step, step)
            xp = x.copy()
            xp[grp] = x[grp] + step
            d = (self.full(xp) - f0)
            if grp.size == 1 and band_of[grp[0]] < 0:
                J[:, grp[0]] = (d / step[0]).reshape(-1)
            else:
                for k, s in zip(grp, step):
                    col = np.zeros_like(d)
                    bk = band_of[k]
                    col[:, bk] = d[:, bk] / s
                    J[:, k] = col.reshape(-1)
        return J[self.used.reshape(-1)]


def _starts(pr: _Problem, model, bands, settings, yw, inv_s, used, x_init=None) -> list:
    """Where the optimiser starts: `x_init` (clipped to the bounds), or a Latin hypercube over the
    shared parameters (in START_RANGES within the bounds), b0 per band 0.8 and w by a grid search
    per band."""
    if x_init is not None:
        return [np.clip(x_init, pr.lo, pr.hi)]
    starts = []
    u = latin_hypercube(settings.n_starts, len(pr.shared_idx), settings.seed)
    for s in range(settings.n_starts):
        x = np.empty(len(pr.free))
        for j, k in enumerate(pr.shared_idx):
            slo, shi = START_RANGES[pr.free[k][1]]
            slo, shi = max(slo, pr.lo[k]), min(shi, pr.hi[k])
            x[k] = slo + (shi - slo) * u[s, j]
        for k in pr.b0b_idx:
            x[k] = 0.8
        x[pr.w_idx] = _grid_w(model, x, pr.names, pr.fixed, bands, settings, yw, inv_s, used, pr.w_idx)
        starts.append(np.clip(x, pr.lo, pr.hi))
    return starts


def _optimise(resid: _Residuals, starts, settings, progress, p0, p1):
    """scipy's least_squares (trust-region reflective within the bounds) from every start; with a
    robust loss the linear fit is refined with it. -> (one entry per start, the best start, the
    robust loss's f_scale)."""
    from scipy.optimize import least_squares

    lo, hi = resid.pr.lo, resid.pr.hi
    jac_used = "2-point" if settings.jacobian == "2-point" else resid.jac
    n_res = int(resid.used.sum())
    tr_solver = settings.tr_solver if settings.tr_solver != "auto" else ("lsmr" if n_res > 2000 else "exact")
    fscale = settings.f_scale
    out = []
    best = None
    for s, x0 in enumerate(starts):
        if progress:
            progress(p0 + (p1 - p0) * s / max(1, len(starts)) * 0.9,
                     f"start {s + 1} of {len(starts)}")
        try:
            r = least_squares(resid, x0, jac=jac_used, bounds=(lo, hi), method="trf", x_scale="jac",
                              loss="linear", max_nfev=settings.max_nfev, tr_solver=tr_solver)
            if settings.loss != "linear":
                if fscale is None:
                    rr = r.fun
                    # 3 robust sigmas of the linear fit's residuals: the loss stays quadratic for
                    # ordinary scatter and turns linear (soft_l1, huber) only for gross outliers
                    fscale = max(3.0 * 1.4826 * float(np.median(np.abs(rr - np.median(rr)))), 1e-12)
                r = least_squares(resid, r.x, jac=jac_used, bounds=(lo, hi), method="trf", x_scale="jac",
                                  loss=settings.loss, f_scale=fscale, max_nfev=settings.max_nfev,
                                  tr_solver=tr_solver)
            entry = {"start": s, "x0": x0, "x": r.x, "cost": float(r.cost), "status": int(r.status),
                     "nfev": int(r.nfev), "message": str(r.message),
                     "ok": bool(r.status > 0 and np.isfinite(r.cost)),
                     "active": np.asarray(r.active_mask) != 0}
        except (FloatingPointError, ValueError) as exc:
            entry = {"start": s, "x0": x0, "x": x0, "cost": float("inf"), "status": -99,
                     "nfev": 0, "message": f"{type(exc).__name__}: {exc}", "ok": False,
                     "active": np.zeros(x0.size, bool)}
        out.append(entry)
        if entry["ok"] and (best is None or entry["cost"] < best["cost"]):
            best = entry
    if best is None:
        best = min(out, key=lambda e: e["cost"]) if out else None
    return out, best, fscale


def _fit_once(meas, y, sig_w, used, model: _Model, settings, weighted, progress, p0, p1, x_init=None):
    """One multistart fit of `meas` on the values `used` with weights 1/sig_w: the best start and
    what the covariance (_finish) and the refits need (residual functions, bounds, layout)."""
    bands = meas.bands
    pr = _problem(bands, settings)
    yw = np.where(used, y, 0.0)
    inv_s = np.where(used, 1.0 / sig_w, 0.0)
    resid = _Residuals(model, pr, bands, settings, yw, inv_s, used)
    starts = _starts(pr, model, bands, settings, yw, inv_s, used, x_init)
    out, best, fscale = _optimise(resid, starts, settings, progress, p0, p1)
    x = best["x"]
    rfull = resid.full(x)
    return {"x": x, "names": pr.names, "lo": pr.lo, "hi": pr.hi, "free": pr.free, "fixed": pr.fixed,
            "starts": out, "best": best, "jac": resid.jac, "fun": resid, "resid_full": resid.full,
            "resid_w": rfull, "f_scale": fscale, "to_dict": resid.to_dict, "band_of": pr.band_of}


def latin_hypercube(n: int, d: int, seed: int) -> np.ndarray:
    """n points in [0, 1)^d, one in each of n equal strata per dimension (McKay et al. 1979),
    reproducible from `seed` (numpy only: importing scipy.stats costs seconds)."""
    rng = np.random.default_rng(seed)
    u = np.empty((n, d))
    for j in range(d):
        u[:, j] = (rng.permutation(n) + rng.random(n)) / n
    return u


def _grid_w(model, x, names, fixed, bands, settings, yw, inv_s, used, w_idx):
    """Initial w per band: evaluate the model on a w grid (the grid as the band axis) with the
    start's shape parameters and pick, per band, the w with the least weighted squared misfit."""
    grid = np.concatenate([np.linspace(0.02, 0.9, 23), [0.93, 0.96, 0.98, 0.99]])
    nb = len(bands)
    xg = x.copy()
    d = _params_dict(names, np.where(np.isin(np.arange(x.size), w_idx), 0.5, xg), fixed, bands, settings)
    d = dict(d)
    d["w"] = grid
    if isinstance(d["b0"], list):
        d["b0"] = float(np.mean(d["b0"]))
    f = model.reff(d)                                         # (m, ngrid)
    sse = np.empty((grid.size, nb))
    for k in range(nb):
        r = (f - yw[:, [k]]) * inv_s[:, [k]]
        sse[:, k] = np.sum(np.where(used[:, [k]], r, 0.0) ** 2, axis=0)
    return grid[np.argmin(sse, axis=0)]


def _outliers(resid_w, used, threshold, y=None, inv_s=None, info=None):
    """Values whose weighted residual exceeds `threshold` robust sigmas (1.4826 MAD) and is larger
    than 1e-6 of the typical weighted value (so that rounding noise of an exact fit is no outlier).
    `info` (a dict) receives the largest robust z and its (row, band)."""
    r = resid_w[used]
    if r.size < 5:
        return np.zeros_like(used)
    mad = 1.4826 * float(np.median(np.abs(r - np.median(r))))
    floor = 0.0
    if y is not None and inv_s is not None:
        floor = 1e-6 * float(np.median(np.abs(y[used] * inv_s[used])))
    scale = max(mad, floor)
    if not scale > 0:
        return np.zeros_like(used)
    z = np.where(used, np.abs(resid_w) / scale, 0.0)
    if info is not None:
        k = np.unravel_index(int(np.argmax(z)), z.shape)
        info.update(max_robust_z=float(z[k]), max_robust_z_at=(int(k[0]), int(k[1])))
    return used & (z > threshold)


def _loss_weights(z2, loss):
    """IRLS weights rho'(z^2) of scipy's losses (z = residual / f_scale)."""
    if loss == "linear":
        return np.ones_like(z2)
    if loss == "soft_l1":
        return 1.0 / np.sqrt(1.0 + z2)
    if loss == "huber":
        return np.where(z2 <= 1.0, 1.0, 1.0 / np.sqrt(np.maximum(z2, 1e-300)))
    if loss == "cauchy":
        return 1.0 / (1.0 + z2)
    if loss == "arctan":
        return 1.0 / (1.0 + z2 ** 2)
    raise ValueError(loss)


def _central_jac(resid_full, used, x, lo, hi, free):
    """Dense central-difference Jacobian (one-sided at a bound) of resid_full(x)[used], for the
    covariance. A per-band parameter (w_k, b0_k) changes only band k's residuals, so all of one
    kind are differenced in one pair of model calls, each column read from its own band (the
    other bands' entries are exactly 0, as one parameter at a time gives them), and the shared
    ones one at a time: 2 (per-band kinds + shared) model calls instead of 2 p, the same numbers."""
    per_band: dict = {}
    groups = []
    for k, (_, kind, bk) in enumerate(free):
        if bk is None:
            groups.append([k])
        else:
            per_band.setdefault(kind, []).append(k)
    J = np.zeros((int(used.sum()), x.size))
    for grp in list(per_band.values()) + groups:
        g = np.array(grp)
        h = 1e-5 * np.maximum(1.0, np.abs(x[g]))
        a, b = np.maximum(lo[g], x[g] - h), np.minimum(hi[g], x[g] + h)
        xa, xb = x.copy(), x.copy()
        xa[g], xb[g] = a, b
        d = resid_full(xb) - resid_full(xa)                       # (m, nb)
        if free[g[0]][2] is None:
            J[:, g[0]] = (d / (b[0] - a[0]))[used]
            continue
        for j, k in enumerate(g):
            col = np.zeros_like(d)
            bk = free[k][2]
            col[:, bk] = d[:, bk] / (b[j] - a[j])
            J[:, k] = col[used]
    return J


def _covariance(res, used, wts, s2, ok):
    """The parameters' 1-sigma and correlations at the optimum: cov = s2 (J^T W J)^-1 over the
    parameters not at a bound (SVD pseudo-inverse; infinite along a null direction).
    -> (at_bound (p,) bool, sigma (p,), correlation (p, p), null_params (indices),
    jac_info (J, free indices, s2) or None)."""
    x, lo, hi, free = res["x"], res["lo"], res["hi"], res["free"]
    best = res["best"]
    p = x.size
    # Uncertainties: cov = s^2 (J^T W J)^-1 on the parameters not at a bound (SVD pseudo-inverse)
    span = hi - lo
    # at a bound: scipy's active constraints, or within AT_BOUND_FRACTION (0.1%) of the range from a
    # bound (TRF keeps its iterates strictly inside, so a parameter pushed to a bound approaches it
    # asymptotically; and a 1-sigma interval there would cross the bound)
    at_bound = ((np.abs(x - lo) <= AT_BOUND_FRACTION * span) | (np.abs(x - hi) <= AT_BOUND_FRACTION * span)
                | np.asarray(best.get("active", np.zeros(p, bool)), bool))
    free_idx = np.flatnonzero(~at_bound)
    sigma = np.full(p, np.nan)
    corr = np.full((p, p), np.nan)
    np.fill_diagonal(corr, 1.0)
    null_params: set = set()
    jac_info = None
    if free_idx.size and ok:
        J = _central_jac(res["resid_full"], used, x, lo, hi, free)[:, free_idx] * np.sqrt(wts)[:, None]
        jac_info = (J, free_idx, s2)
        U, sv, Vt = np.linalg.svd(J, full_matrices=False)
        tol = sv.max() * max(J.shape) * np.finfo(float).eps * 1e3 if sv.size else 0.0
        good = sv > tol
        inv = np.where(good, 1.0 / np.where(good, sv, 1.0) ** 2, 0.0)
        cov = (Vt.T * inv) @ Vt * s2
        var = np.diag(cov).copy()
        for j in np.flatnonzero(~good):
            load = np.abs(Vt[j]) > 1e-3
            var[load] = np.inf
            null_params.update(free_idx[load].tolist())
        sd = np.sqrt(var)
        sigma[free_idx] = sd
        with np.errstate(invalid="ignore", divide="ignore"):
            c = cov / np.outer(np.sqrt(np.diag(cov)), np.sqrt(np.diag(cov)))
        c[~np.isfinite(c)] = np.nan
        for a, ia in enumerate(free_idx):
            for b, ib in enumerate(free_idx):
                corr[ia, ib] = c[a, b] if not (np.isinf(var[a]) or np.isinf(var[b])) else np.nan
            corr[ia, ia] = 1.0
    return at_bound, sigma, corr, null_params, jac_info


def _lambert_comparison(meas, y, sig_w, used, out_mask, modelled, diff, rmse, N, p, weighted):
    """Is the fit better than REFF = A per band? -> (the fit's BIC, the Lambertian fit's albedo,
    RMSE and BIC on the same values, and without the flagged outliers when they are kept)."""
    # Lambertian comparison: REFF = A per band (weighted mean), RMSE and BIC on the same values;
    # when outliers are only flagged (kept in the fit), both are also compared without them
    A, rmse_l, chi2_l = _lambert(y, sig_w, used)
    wl = np.where(used, 1.0 / sig_w ** 2, 0.0)
    chi2_h = float(np.nansum(diff ** 2 * wl))
    bic_h = _bic(chi2_h, N, p, weighted)
    bic_l = _bic(chi2_l, N, len(meas.bands), weighted)
    lamb = {"albedo_reff": A.tolist(), "rmse": rmse_l, "bic": bic_l,
            "rmse_ratio_hapke_over_lambert": rmse / rmse_l if rmse_l > 0 else float("nan")}
    inl = used & ~out_mask
    if out_mask.any() and inl.sum() > p:
        Ai, rmse_li, chi2_li = _lambert(y, sig_w, inl)
        di = np.where(inl, modelled - y, 0.0)
        lamb.update({
            "inliers_rmse": rmse_li, "inliers_bic": _bic(chi2_li, int(inl.sum()), len(meas.bands), weighted),
            "hapke_inliers_rmse": float(np.sqrt(np.sum(di ** 2) / inl.sum())),
            "hapke_inliers_bic": _bic(float(np.sum(di ** 2 * wl)), int(inl.sum()), p, weighted)})
    return bic_h, lamb


def _finish(meas, settings, model, res, y, sig_w, used, weighted, out_mask, outlier_lines, t0,
            zinfo=None):
    x, names, lo, hi = res["x"], res["names"], res["lo"], res["hi"]
    fixed = res["fixed"]
    p = x.size
    best = res["best"]
    ok = bool(best["ok"])
    resid = res["resid_w"]
    r = resid[used]
    N = int(used.sum())
    dof = max(N - p, 1)

    # Robust-loss weights at the optimum
    if settings.loss != "linear" and res["f_scale"]:
        wts = _loss_weights((r / res["f_scale"]) ** 2, settings.loss)
    else:
        wts = np.ones_like(r)
    chi2 = float(np.sum(wts * r ** 2))
    chi2_red = chi2 / dof

    s2 = max(1.0, chi2_red) if weighted else chi2_red
    at_bound, sigma, corr, null_params, jac_info = _covariance(res, used, wts, s2, ok)

    d = res["to_dict"](x)
    modelled = model.reff(d)
    # measured values are kept where they exist (a dropped outlier too: `used` says it was left out)
    y_used = np.where(np.isfinite(y), y, np.nan)
    diff = np.where(used, modelled - y, np.nan)
    rmse = float(np.sqrt(np.nanmean(diff ** 2)))
    with np.errstate(invalid="ignore"):
        rmse_b = np.sqrt(np.nanmean(diff ** 2, axis=0))
    bic_h, lamb = _lambert_comparison(meas, y, sig_w, used, out_mask, modelled, diff, rmse, N, p, weighted)

    result = FitResult(
        ok=ok, names=names, values=x.copy(), sigma=sigma, correlation=corr,
        bounds=list(zip(lo.tolist(), hi.tolist())), fixed=dict(fixed), bands=meas.bands,
        wavelength_um=meas.wavelength_um, measured=y_used, modelled=modelled,
        sigma_data=sig_w, used=used, i_deg=meas.i_deg, e_deg=meas.e_deg, psi_deg=meas.psi_deg,
        lines=meas.lines, rmse=rmse, rmse_per_band=rmse_b, chi2_reduced=chi2_red,
        lambertian=lamb, bic=bic_h,
        starts=[{"start": e["start"], "cost": e["cost"], "status": e["status"], "nfev": e["nfev"],
                 "ok": e["ok"], "message": e["message"],
                 "values": dict(zip(names, (float(v) for v in e["x"])))} for e in res["starts"]],
        diagnostics=[], outlier_lines=outlier_lines, settings=settings, source=meas.source,
        sha256=meas.sha256, quantity_in_file=meas.quantity, elapsed_s=0.0,
        geometry=meas.describe_geometry(), n_values=N, flags=meas.flags,
        extra={"f_scale": res["f_scale"], "weighted": weighted, "s2": s2,
               "model_calls": model.n_calls, "outlier_mask": out_mask, "jac_info": jac_info,
               "parts": meas.parts, "part": meas.part,
               **(zinfo or {})},
    )
    result.diagnostics = diagnose(meas, result, at_bound=at_bound, null_params=null_params,
                                  out_mask=out_mask)
    result.ok = ok and not any(d_.severity == "error" for d_ in result.diagnostics)
    result.elapsed_s = time.perf_counter() - t0
    return result


def _lambert(y, sig_w, mask):
    """Weighted least-squares REFF = A per band over `mask` -> (A, RMSE, chi2)."""
    wl = np.where(mask, 1.0 / sig_w ** 2, 0.0)
    A = np.sum(wl * np.where(mask, y, 0.0), axis=0) / np.sum(wl, axis=0)
    d = np.where(mask, A[None, :] - y, 0.0)
    return A, float(np.sqrt(np.sum(d ** 2) / mask.sum())), float(np.sum(d ** 2 * wl))


def _bic(chi2, n, k, weighted):
    """Bayesian information criterion: chi2 + k ln n with sigma, else n ln(RSS/n) + k ln n."""
    if weighted:
        return float(chi2 + k * math.log(n))
    return float(n * math.log(max(chi2, 1e-300) / n) + k * math.log(n))


def lambertian_fit(meas: Measurements) -> dict:
    """REFF = A per band by (weighted) least squares; the baseline every Hapke fit must beat."""
    y, sig = meas.reff()
    sig_w = np.ones_like(y) if sig is None else np.where(meas.mask, sig, 1.0)
    A, rmse, _ = _lambert(y, sig_w, meas.mask)
    return {"albedo_reff": A, "rmse": rmse}
