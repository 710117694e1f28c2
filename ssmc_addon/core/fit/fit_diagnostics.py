"""The plain-words diagnostics of a fit (bpy-free; notes section 6): convergence, bounds, what the
geometry set cannot constrain, correlations, non-unique optima, outliers, the data's own
consistency (repeat scatter, azimuth asymmetry, duplicates), the misfit and the Lambertian
baseline; and those of the bootstrap and the model comparison. Each reads a `FitResult`
(`core.fit.fit_model`) and returns a list of `Diagnostic`s. Called by `core.fit.fitting.fit`.
See docs/fitting.md ("Diagnostics").
"""
from __future__ import annotations

import math

import numpy as np

from .fit_model import Diagnostic, FitResult, _kind
from .measurements import Measurements

CORRELATION_WARN = 0.95
POORLY_CONSTRAINED_FRACTION = 0.25   # 1-sigma larger than this fraction of the allowed range
#: Starts whose misfit is within this factor of the best are "as good" for the stability checks of
#: the azimuth offset and the second-optimum report.
NEAR_BEST_COST = 1.05


def _fmt(v):
    return f"{v:.4g}"


def diagnose(meas: Measurements, res: FitResult, *, at_bound, null_params, out_mask) -> list:
    """Plain-words diagnostics: convergence, bounds, what the geometry set cannot constrain,
    correlations, non-unique optima, outliers, features of the data (repeat scatter, asymmetry),
    misfit and the Lambertian baseline."""
    D: list[Diagnostic] = []
    starts_ok = [s for s in res.starts if s["ok"]]

    D += _convergence(res, starts_ok)
    D += _at_bounds(res, at_bound)
    D += _constraint(res, at_bound, null_params)
    D += _geometry_coverage(meas, res, at_bound, starts_ok)
    D += _correlations(res)
    D += _multistart(res, starts_ok)
    D += _outlier_report(meas, res, out_mask)
    D += _data_consistency(meas, res, out_mask)
    D += _misfit(res)
    for f in meas.flags:
        D.append(Diagnostic("data:input", "info", f))
    return D


def _convergence(res: FitResult, starts_ok) -> list:
    """Did the optimiser converge from any start?"""
    D: list[Diagnostic] = []
    if not starts_ok:
        D.append(Diagnostic("failed", "error",
                            f"the optimiser did not converge from any of {len(res.starts)} starts "
                            f"({res.starts[0]['message'] if res.starts else 'no start'}); the "
                            "parameters are not a fit and must not be used"))
    return D


def _at_bounds(res: FitResult, at_bound) -> list:
    """Which parameters sit at a bound of their allowed range?"""
    D: list[Diagnostic] = []
    names, x = res.names, res.values
    for k in np.flatnonzero(at_bound):
        lo, hi = res.bounds[k]
        side = "lower" if abs(x[k] - lo) <= abs(x[k] - hi) else "upper"
        D.append(Diagnostic("at_bound", "warning",
                            f"{names[k]} = {_fmt(x[k])} sits at its {side} bound "
                            f"({_fmt(lo if side == 'lower' else hi)}): the data push it outside the "
                            "allowed range, its uncertainty is one-sided and not reported; treat the "
                            "value as a limit, not a measurement", (names[k],)))
    return D


def _constraint(res: FitResult, at_bound, null_params) -> list:
    """Which parameters do the data not constrain (a null direction) or hardly (1-sigma over
    POORLY_CONSTRAINED_FRACTION of the range)?"""
    D: list[Diagnostic] = []
    names, x, sd = res.names, res.values, res.sigma
    for k in sorted(null_params):
        D.append(Diagnostic("unconstrained", "warning",
                            f"{names[k]} is not constrained by these data: the misfit does not change "
                            "along a direction that involves it (its uncertainty is infinite)",
                            (names[k],)))
    for k, n in enumerate(names):
        if k in null_params or at_bound[k] or not np.isfinite(sd[k]):
            continue
        lo, hi = res.bounds[k]
        if sd[k] > POORLY_CONSTRAINED_FRACTION * (hi - lo):
            D.append(Diagnostic("poorly_constrained", "warning",
                                f"{n} = {_fmt(x[k])} +- {_fmt(sd[k])} (1 sigma): the uncertainty is more "
                                f"than {POORLY_CONSTRAINED_FRACTION:.0%} of its allowed range "
                                f"[{_fmt(lo)}, {_fmt(hi)}], so the data hardly constrain it", (n,)))
    return D


def _geometry_coverage(meas: Measurements, res: FitResult, at_bound, starts_ok) -> list:
    """What can the geometry set not constrain (notes section 6): the opposition peak, forward and
    backward scattering, the sun-angle dependence, the specular lobe, the azimuth offset?"""
    D: list[Diagnostic] = []
    names, x = res.names, res.values
    geo = res.geometry
    g = meas.phase_deg()
    opp = [n for n in names if _kind(n) in ("b0", "h")]
    n_lt5 = geo["n_phase_below_5deg"]
    if opp and n_lt5 == 0:
        D.append(Diagnostic("geometry:no_opposition", "warning",
                            f"no phase angle below 5 deg (smallest {geo['phase_range_deg'][0]:.1f} deg): the "
                            "opposition peak is not sampled, so b0 and h trade off and are not "
                            "determined separately (notes section 6); consider b0 = paper or fixing h",
                            tuple(opp)))
    elif opp and n_lt5 == 1:
        D.append(Diagnostic("geometry:single_opposition", "warning",
                            "only one phase angle below 5 deg: the height of the opposition peak is "
                            "sampled at one point, its width h only through the wings; b0 and h "
                            "trade off (notes section 6)", tuple(opp)))
    phase_names = [n for n in names if n in ("xi", "b", "c")]
    n_fwd = geo["n_geometries_phase_above_100deg"]
    if phase_names and n_fwd < 3:
        D.append(Diagnostic("geometry:no_forward", "warning",
                            f"only {n_fwd} geometr{'y' if n_fwd == 1 else 'ies'} at phase angle >= 100 deg "
                            f"(largest {geo['phase_range_deg'][1]:.1f} deg): forward scattering is not "
                            "sampled, so the phase-function parameters "
                            f"({', '.join(phase_names)}) are weakly constrained (notes section 6)",
                            tuple(phase_names)))
    if "b" in names and "c" in names and (g < 30).sum() < 3:
        D.append(Diagnostic("geometry:no_backward", "warning",
                            "fewer than 3 geometries with phase angle < 30 deg: the backward lobe of "
                            "the double Henyey-Greenstein function is not sampled", ("b", "c")))
    inc = geo["incidence_deg"]
    if len(inc) == 1:
        affected = [n for n in names if n == "theta_bar_deg"]
        weak = sorted(set(phase_names if n_fwd < 3 else []) | set(opp if n_lt5 <= 1 else []))
        D.append(Diagnostic("geometry:fixed_incidence", "warning",
                            f"all measurements at one incidence (i = {inc[0]:g} deg): the dependence on "
                            "the sun angle (H(mu0) of multiple scattering, roughness shadowing) is not "
                            "sampled and phase angles are limited to g <= i + e_max = "
                            f"{inc[0] + geo['emission_range_deg'][1]:g} deg; "
                            + ("theta-bar trades off against w; " if affected else "")
                            + (f"weakly constrained: {', '.join(weak)}; " if weak else "")
                            + "predictions at other incidence angles are an extrapolation",
                            tuple(affected + weak)))
    if len(inc) > 1:
        D += _incidence_information(meas, res)
    if "theta_bar_deg" in names:
        kk = names.index("theta_bar_deg")
        cw = [res.correlation[kk, j] for j in range(len(names))
              if _kind(names[j]) == "w" and np.isfinite(res.correlation[kk, j])]
        if cw and max(abs(c) for c in cw) > 0.8:
            D.append(Diagnostic("correlation:theta_bar_w", "info",
                                f"theta-bar is correlated with the albedo w (|r| up to {max(abs(c) for c in cw):.2f}); "
                                "the notes (section 6) say even visually smooth samples fit theta-bar "
                                "of 5-16 deg, anti-correlated with albedo", ("theta_bar_deg",)))
    if "n" in names or "s" in names:
        mu0, mu = np.cos(np.radians(meas.i_deg)), np.cos(np.radians(meas.e_deg))
        tilt = np.degrees(np.arccos(np.clip((mu0 + mu) / (2 * np.cos(np.radians(g) / 2)), -1, 1)))
        if (tilt < 10).sum() < 2:
            D.append(Diagnostic("geometry:no_specular", "warning",
                                "fewer than 2 geometries near the mirror direction (facet tilt < 10 deg, "
                                "notes section 4): the Shepard specular lobe (n, s) is not sampled",
                                tuple(n for n in names if n in ("n", "s"))))
    if "psi_offset_deg" in names:
        D += _psi_offset_stability(res, at_bound, starts_ok)
        off = float(x[names.index("psi_offset_deg")])
        from .measurements import phase_angle_deg
        g_off = phase_angle_deg(meas.i_deg, meas.e_deg, (meas.psi_deg + off) % 360.0)
        k0 = int(np.argmin(g_off))
        if g_off[k0] < 0.05:
            D.append(Diagnostic("psi_offset_cusp", "info",
                                f"the fitted azimuth offset {off:.2f} deg puts line {int(meas.lines[k0])} "
                                f"(commanded psi = {meas.psi_deg[k0]:g}) on the hot spot (g = 0), where the "
                                "opposition peak has a cusp: the optimum sits on a kink of the misfit and "
                                "the offset's 1-sigma (from the local Jacobian) is only indicative",
                                ("psi_offset_deg",)))
    return D


def _correlations(res: FitResult) -> list:
    """Which parameters are correlated beyond CORRELATION_WARN (pairs among the per-band parameters
    summarised in one line)?"""
    D: list[Diagnostic] = []
    names = res.names
    p = len(names)
    same = []
    for a in range(p):
        for b in range(a + 1, p):
            c = res.correlation[a, b]
            if not (np.isfinite(c) and abs(c) > CORRELATION_WARN):
                continue
            if _kind(names[a]) == _kind(names[b]) and names[a].endswith("]"):
                same.append((names[a], names[b], c))
                continue
            D.append(Diagnostic("strong_correlation", "warning",
                                f"{names[a]} and {names[b]} are {abs(c):.1%} "
                                f"{'anti-' if c < 0 else ''}correlated: the data fix a combination of "
                                "the two, not each one; quote them together", (names[a], names[b])))
    if same:
        involved = sorted({n for a, b, _ in same for n in (a, b)}, key=names.index)
        D.append(Diagnostic("strong_correlation", "warning",
                            f"{len(same)} pairs of per-band parameters are more than {CORRELATION_WARN:.0%} "
                            f"correlated (up to {max(abs(c) for *_, c in same):.1%}; {', '.join(involved)}): "
                            "they move together through a shared shape parameter; the band-to-band "
                            "shape is better known than each value", tuple(involved)))
    return D


def _multistart(res: FitResult, starts_ok) -> list:
    """Do the starts agree: a non-unique optimum, a second optimum, worse local minima, failed starts?"""
    D: list[Diagnostic] = []
    names, sd = res.names, res.sigma
    if len(starts_ok) >= 2:
        best = min(s["cost"] for s in starts_ok)
        near = [s for s in starts_ok if s["cost"] <= best * (1 + 1e-3) + 1e-12]
        bestv = min(starts_ok, key=lambda s: s["cost"])["values"]
        differ = set()
        for s in near:
            for k, n in enumerate(names):
                lo, hi = res.bounds[k]
                thr = max(2 * (sd[k] if np.isfinite(sd[k]) else 0.0), 1e-3 * (hi - lo))
                if abs(s["values"][n] - bestv[n]) > thr:
                    differ.add(n)
        if differ:
            D.append(Diagnostic("non_unique", "warning",
                                f"{len(near)} of {len(res.starts)} starts reach the same misfit (within 0.1%) "
                                f"with different {', '.join(sorted(differ, key=names.index))}: the optimum "
                                "is not unique", tuple(sorted(differ, key=names.index))))
        D += _second_optimum(res, starts_ok, near)
        worse = [s for s in starts_ok if s["cost"] > best * 1.01 + 1e-12]
        if worse:
            D.append(Diagnostic("local_minima", "info",
                                f"{len(worse)} of {len(res.starts)} starts ended in a worse local minimum "
                                f"(misfit up to {max(s['cost'] for s in worse) / max(best, 1e-300):.3g}x the "
                                f"best); the best was reached by {len(near)} start(s)"))
    failed = [s for s in res.starts if not s["ok"]]
    if failed and starts_ok:
        D.append(Diagnostic("start_failed", "info",
                            f"{len(failed)} of {len(res.starts)} starts did not converge"))
    return D


def _outlier_report(meas: Measurements, res: FitResult, out_mask) -> list:
    """Which geometries have residuals beyond the outlier threshold (or the largest robust z)?"""
    D: list[Diagnostic] = []
    if out_mask is not None and out_mask.any():
        rows = np.flatnonzero(out_mask.any(axis=1))
        nb = out_mask.shape[1]
        desc = [f"line {int(meas.lines[r_])} (i={meas.i_deg[r_]:g}, e={meas.e_deg[r_]:g}, "
                f"psi={meas.psi_deg[r_]:g}) in {int(out_mask[r_].sum())} of {nb} bands" for r_ in rows[:8]]
        action = ("dropped and refitted" if res.settings.outliers == "drop"
                  else "kept; use outliers='drop' (--outliers drop) or a robust loss")
        D.append(Diagnostic("outliers", "warning",
                            f"{len(rows)} geometr{'y' if len(rows) == 1 else 'ies'} with residuals beyond "
                            f"{res.settings.outlier_threshold:g} robust sigmas (1.4826 MAD): "
                            + "; ".join(desc) + f" ({action})"))
    elif "max_robust_z" in res.extra and res.extra["max_robust_z"] > 0:
        kr, kb = res.extra["max_robust_z_at"]
        D.append(Diagnostic("outliers_none", "info",
                            f"no value beyond {res.settings.outlier_threshold:g} robust sigmas (largest "
                            f"|z| = {res.extra['max_robust_z']:.2g} at line {int(meas.lines[kr])}, band "
                            f"{meas.bands[kb]})"))
    return D


def _data_consistency(meas: Measurements, res: FitResult, out_mask) -> list:
    """Are the data consistent in themselves: repeat scatter, azimuth asymmetry, duplicated rows, the
    reader's warnings (values as read, outliers out)?"""
    D: list[Diagnostic] = []
    names = res.names
    y = meas.reff()[0]
    if out_mask is not None and out_mask.any():
        y = np.where(out_mask.any(axis=1)[:, None], np.nan, y)
    D += _repeat_scatter(meas, y)
    D += _asymmetry(meas, y, names)
    D += _duplicates(meas)
    for w_ in getattr(meas, "warnings", ()):
        D.append(Diagnostic("data:warning", "warning", w_))
    return D


def _misfit(res: FitResult) -> list:
    """Does the misfit exceed the stated sigma, and is the fit better than a Lambertian one?"""
    D: list[Diagnostic] = []
    if res.extra.get("weighted") and res.chi2_reduced > 3.0:
        D.append(Diagnostic("misfit", "warning",
                            f"reduced chi-square {res.chi2_reduced:.3g}: residuals exceed the stated sigma, "
                            "so the model misses structure or sigma is underestimated; uncertainties are "
                            f"inflated by sqrt(chi2) = {math.sqrt(res.chi2_reduced):.3g}"))
    lam = res.lambertian
    if "inliers_rmse" in lam:
        h_rmse, h_bic, l_rmse, l_bic = (lam["hapke_inliers_rmse"], lam["hapke_inliers_bic"],
                                        lam["inliers_rmse"], lam["inliers_bic"])
        which = " (without the flagged outliers)"
    else:
        h_rmse, h_bic, l_rmse, l_bic, which = res.rmse, res.bic, lam["rmse"], lam["bic"], ""
    if not (h_rmse < l_rmse and h_bic < l_bic):
        D.append(Diagnostic("no_better_than_lambert", "warning",
                            f"the Hapke fit{which} (RMSE {h_rmse:.4g}, BIC {h_bic:.4g}) is not better than a "
                            f"Lambertian REFF = A per band (RMSE {l_rmse:.4g}, BIC {l_bic:.4g}): "
                            "the data do not support the extra parameters"))
    else:
        D.append(Diagnostic("vs_lambert", "info",
                            f"RMSE{which} {h_rmse:.4g} against {l_rmse:.4g} for a Lambertian fit "
                            f"({h_rmse / l_rmse:.2f}x); BIC {h_bic:.4g} vs {l_bic:.4g}"))
    return D


def _rel_spread(vals):
    """max over bands of (max - min) / mean across rows; NaN-safe, 0 when fewer than 2 rows."""
    ok = np.isfinite(vals)
    if (ok.sum(axis=0) < 2).all():
        return 0.0
    cols = ok.sum(axis=0) >= 2
    v = vals[:, cols]
    mean = np.nanmean(v, 0)
    pos = mean > 0.0            # a band of zeros (or noise around 0) has no relative spread
    if not pos.any():
        return 0.0
    v, mean = v[:, pos], mean[pos]
    rel = (np.nanmax(v, 0) - np.nanmin(v, 0)) / mean
    return float(np.max(rel))


def _repeat_scatter(meas: Measurements, y) -> list:
    """Rows of one physical geometry (i, e, g equal; e.g. nadir at several commanded azimuths)
    should agree to the noise; compare their spread with that of truly identical rows."""
    groups = meas.repeat_groups()
    if not groups:
        return []
    exact, geo = [], []
    for gr in groups:
        key = np.round(np.stack([meas.i_deg[gr], meas.e_deg[gr], meas.psi_deg[gr]], 1), 3)
        _, inv = np.unique(key, axis=0, return_inverse=True)
        inv = np.asarray(inv).reshape(-1)
        if inv.max() == 0:
            exact.append(_rel_spread(y[gr]))
            continue
        geo.append(_rel_spread(y[gr]))
        for u in np.unique(inv):
            sub = gr[inv == u]
            if sub.size >= 2:
                exact.append(_rel_spread(y[sub]))
    if geo and max(geo) > 0.005:
        rep = f" (identical repeat rows agree to {max(exact):.1%})" if exact else ""
        return [Diagnostic("data:repeat_scatter", "warning" if max(geo) > 0.05 else "info",
                           "views of the same geometry (e.g. nadir at different commanded azimuths) "
                           f"differ by up to {max(geo):.1%}{rep}: this is scatter the model cannot "
                           "follow (footprint heterogeneity or instrument effects) and sets a floor "
                           "under the RMSE")]
    allv = exact + geo
    return [Diagnostic("data:repeat_scatter", "info",
                       f"repeated measurements agree to {max(allv):.1%} (a noise estimate)")]


def _linear_sigma(J, s2):
    """1-sigma per column of J (s2 (J^T J)^-1, SVD pseudo-inverse); inf along a null direction."""
    U, sv, Vt = np.linalg.svd(J, full_matrices=False)
    tol = sv.max() * max(J.shape) * np.finfo(float).eps * 1e3 if sv.size else 0.0
    good = sv > tol
    var = (Vt.T ** 2) @ np.where(good, 1.0 / np.where(good, sv, 1.0) ** 2, 0.0) * s2
    for j in np.flatnonzero(~good):
        var[np.abs(Vt[j]) > 1e-3] = np.inf
    return np.sqrt(var)


def _incidence_information(meas: Measurements, res: FitResult) -> list:
    """What the extra incidence angles constrain: the linearised 1-sigma of every shared shape
    parameter from all the data against the data of each incidence alone (same Jacobian at the
    optimum, its rows of that incidence; inf = not constrained by that incidence alone)."""
    info = res.extra.get("jac_info")
    if info is None:
        return []
    J, free_idx, s2 = info
    names = [res.names[k] for k in free_idx]
    shape = [j for j, n in enumerate(names) if not n.endswith("]")]
    if not shape:
        return []
    row_inc = np.broadcast_to(np.round(meas.i_deg, 3)[:, None], res.used.shape)[res.used]
    incs = sorted(set(row_inc.tolist()))
    all_sd = _linear_sigma(J, s2)
    per = {}
    for ic in incs:
        rows = row_inc == ic
        cols = np.flatnonzero(np.abs(J[rows]).sum(axis=0) > 0)   # the parameters these rows touch
        sd = np.full(len(names), np.inf)
        if rows.sum() > cols.size:
            sd[cols] = _linear_sigma(J[rows][:, cols], s2)
        per[ic] = sd
    def f(v):
        return "inf" if not np.isfinite(v) else f"{v:.3g}"
    parts, better = [], []
    for j in shape:
        alone = " / ".join(f(per[ic][j]) for ic in incs)
        best1 = min(per[ic][j] for ic in incs)
        gain = ""
        if np.isfinite(all_sd[j]) and all_sd[j] < best1:
            better.append(names[j])
            gain = f", {best1 / all_sd[j]:.2g}x narrower than the best single incidence" if np.isfinite(best1) \
                else ", constrained only by the combination"
        parts.append(f"{names[j]} {f(all_sd[j])} ({alone}{gain})")
    msg = (f"{len(incs)} incidence angles ({', '.join(f'{ic:g}' for ic in incs)} deg): 1-sigma of the shape "
           f"parameters from all of them (and from each incidence alone): {'; '.join(parts)}")
    return [Diagnostic("incidence_information", "info", msg, tuple(better))]


#: A start whose misfit is within this factor of the best is a competing optimum when its
#: parameters are far from the best's (SECOND_OPTIMUM_SEPARATION).
SECOND_OPTIMUM_COST = 1.01
#: "Far": more than max(3 sigma, this fraction of the allowed range) in some parameter.
SECOND_OPTIMUM_SEPARATION = 0.05


def _second_optimum(res: FitResult, starts_ok, near) -> list:
    """Starts within SECOND_OPTIMUM_COST (1%) of the best misfit but far from it in parameters
    (beyond those that reach the same misfit, `non_unique`) are a real ambiguity: the data cannot
    choose between the two; report the closest in misfit with both parameter sets."""
    names = res.names
    best_s = min(starts_ok, key=lambda s: s["cost"])
    best = best_s["cost"]
    near_ids = {s["start"] for s in near}
    cands = sorted((s for s in starts_ok if s["start"] not in near_ids
                    and s["cost"] <= best * SECOND_OPTIMUM_COST + 1e-12), key=lambda s: s["cost"])
    for s in cands:
        far = []
        for k, n in enumerate(names):
            lo, hi = res.bounds[k]
            sd = res.sigma[k] if np.isfinite(res.sigma[k]) else 0.0
            if abs(s["values"][n] - best_s["values"][n]) > max(3.0 * sd, SECOND_OPTIMUM_SEPARATION * (hi - lo)):
                far.append(n)
        if far:
            pairs = ", ".join(f"{n} {_fmt(best_s['values'][n])} vs {_fmt(s['values'][n])}" for n in far)
            return [Diagnostic("second_optimum", "warning",
                               f"a second optimum: start {s['start'] + 1} reaches {s['cost'] / max(best, 1e-300):.5g}x "
                               f"the best misfit (within {SECOND_OPTIMUM_COST - 1:.0%}) with {pairs} (best vs "
                               "second): the data hardly prefer one; quote both or constrain the "
                               "parameters (more geometries, --fix, --bound)", tuple(far))]
    return []


def _psi_offset_stability(res: FitResult, at_bound, starts_ok) -> list:
    """The azimuth offset is a nuisance parameter that can absorb misfit the model cannot follow:
    warn when it sits at its bound, or when starts of nearly the same misfit (NEAR_BEST_COST) end
    at offsets further apart than max(2 sigma, 1 deg)."""
    names = res.names
    k = names.index("psi_offset_deg")
    off = float(res.values[k])
    lo, hi = res.bounds[k]
    why = ("the offset then absorbs misfit the model cannot follow (asymmetric data, a missing term) "
           "instead of measuring an alignment, and the other parameters move with it; fit it only "
           "for a known misalignment, compare with --fix psi_offset_deg=0, see docs/fitting.md")
    D = []
    if at_bound[k]:
        D.append(Diagnostic("psi_offset_at_bound", "warning",
                            f"the azimuth offset {off:.3g} deg sits at its bound ([{lo:g}, {hi:g}] deg): "
                            + why, ("psi_offset_deg",)))
    if len(starts_ok) >= 2:
        best = min(s["cost"] for s in starts_ok)
        near = [s for s in starts_ok if s["cost"] <= best * NEAR_BEST_COST + 1e-12]
        offs = [float(s["values"]["psi_offset_deg"]) for s in near]
        sd = float(res.sigma[k]) if np.isfinite(res.sigma[k]) else 0.0
        if offs and max(offs) - min(offs) > max(2.0 * sd, 1.0):
            D.append(Diagnostic("psi_offset_unstable", "warning",
                                f"{len(near)} starts within {NEAR_BEST_COST - 1:.0%} of the best misfit end at "
                                f"azimuth offsets from {min(offs):.3g} to {max(offs):.3g} deg (best {off:.3g}): "
                                + why, ("psi_offset_deg",)))
    return D


def _duplicates(meas: Measurements) -> list:
    """Rows that copy an earlier row exactly count twice in the fit and shrink every sigma."""
    dup = meas.duplicate_rows()
    if not dup:
        return []
    lines = meas.lines if meas.lines is not None else np.arange(meas.n_geometries)
    pairs = ", ".join(f"{int(lines[a])} = {int(lines[b])}" for a, b in dup[:8])
    return [Diagnostic("data:duplicate_rows", "warning",
                       f"{len(dup)} row(s) repeat an earlier row exactly (same geometry and values; lines "
                       f"{pairs}{', ...' if len(dup) > 8 else ''}): a copied row counts twice, so every "
                       "parameter's sigma shrinks as if the data were more; remove the copies (true "
                       "repeat measurements differ by their noise)")]


def _asymmetry(meas: Measurements, y, names) -> list:
    """Mirror azimuths (psi and 360 - psi) share i, e and g, so the model (smooth, or rough with
    psi folded) predicts equal values there; report how far the data are from that."""
    if not (meas.e_deg > 0).any():
        return []
    asym = []
    for k in range(meas.n_geometries):
        if meas.e_deg[k] <= 0 or meas.psi_deg[k] in (0.0, 180.0) or not np.isfinite(y[k]).any():
            continue
        mirror = np.flatnonzero((np.abs(meas.i_deg - meas.i_deg[k]) < 1e-6)
                                & (np.abs(meas.e_deg - meas.e_deg[k]) < 1e-6)
                                & (np.abs((meas.psi_deg + meas.psi_deg[k]) % 360.0) < 1e-6))
        for m_ in mirror:
            if m_ > k and np.isfinite(y[m_]).any():
                # bands where both values exist and their mean is positive (a band of zeros has no
                # relative difference)
                both = np.isfinite(y[k]) & np.isfinite(y[m_]) & (y[k] + y[m_] > 0)
                if both.any():
                    asym.append(float(np.mean(np.abs(y[k, both] - y[m_, both])
                                              / (0.5 * (y[k, both] + y[m_, both])))))
    if not asym or max(asym) <= 0.03:
        return []
    peaks = []
    for ev in np.unique(meas.e_deg[meas.e_deg > 0]):
        rows = np.flatnonzero((meas.e_deg == ev) & np.isfinite(y).any(axis=1))
        if rows.size:
            kmax = rows[np.argmax([np.nanmean(y[r_]) for r_ in rows])]
            peaks.append(f"e={ev:g}: psi={meas.psi_deg[kmax]:g}")
    off = ("; an azimuth offset is fitted" if "psi_offset_deg" in names else
           "; consider fitting an azimuth offset (azimuth_offset=True, --azimuth-offset)")
    return [Diagnostic("data:azimuth_asymmetry", "warning",
                       f"values at mirror azimuths (psi and 360 - psi, same i, e, g) differ by up to "
                       f"{max(asym):.1%} (mean {np.mean(asym):.1%}): the data are not symmetric about "
                       "the principal plane, so the effective source azimuth or the sample's level "
                       f"differ from nominal; brightest views at {', '.join(peaks)}" + off)]


# --------------------------------------------------------------------------------------------
# the bootstrap's and the model comparison's diagnostics

def _bootstrap_diagnostics(result: FitResult) -> list:
    bs = result.extra.get("bootstrap") or {}
    if "p16" not in bs:
        return [Diagnostic("bootstrap", "warning",
                           f"the bootstrap gave too few refits ({bs.get('n', 0)}; {bs.get('n_failed', 0)} "
                           "failed) for intervals")]
    wide = []
    for k, n in enumerate(result.names):
        half = 0.5 * (bs["p84"][k] - bs["p16"][k])
        sd = result.sigma[k]
        if np.isfinite(sd) and sd > 0 and half > 2.0 * sd:
            wide.append(f"{n} {_fmt(bs['p16'][k])}..{_fmt(bs['p84'][k])} (linearised +- {_fmt(sd)})")
    msg = (f"bootstrap over geometries ({bs['n']} refits): 68% intervals in the report "
           "(uncertainty_bootstrap)")
    if wide:
        msg += "; wider than 2x the linearised sigma: " + "; ".join(wide)
        return [Diagnostic("bootstrap", "warning", msg + ": quote the bootstrap interval",
                           tuple(n.split(" ")[0] for n in wide))]
    return [Diagnostic("bootstrap", "info", msg + "; they agree with the linearised sigma within 2x")]


def _comparison_diagnostics(result: FitResult) -> list:
    rows = [r for r in result.extra.get("model_comparison") or [] if "delta_bic" in r]
    if not rows:
        return []
    best = min(rows, key=lambda r: r["bic"])
    cur = next((r for r in rows if r["current"]), None)
    msg = (f"model comparison on the same {best['n']} values: lowest BIC {best['model']} (k = {best['k']}); "
           + "; ".join(f"{r['model']} dBIC {r['delta_bic']:.3g}" for r in sorted(rows, key=lambda r: r["bic"])))
    if cur is not None and cur["delta_bic"] > 10:
        return [Diagnostic("model_comparison", "warning",
                           msg + f": the fitted model ({cur['model']}) is {cur['delta_bic']:.3g} above the "
                           "best in BIC; the data support a different set of terms (model no more than "
                           "the data need)")]
    return [Diagnostic("model_comparison", "info", msg)]
