"""bench_imagery: issue #28 on the real Landsat 5 TM scene (../shared/data/landsat5_tm_224063).

1. Fit time of one class of 50,000 sunlit pixels x 6 bands (the forest stratum of the scene,
   NDVI > 0.8; core.fit.imagefit.fit_class with its default settings: 2 sky passes (the self-consistent
   sky factor, SkyGrid, with imagefit.SELF_CONSISTENT_SKY = True), 3 starts, w and theta_bar per band after
   the joint fit), the median and minimum of --repeats runs, wall and CPU
   seconds (target: < 30 s on the 2-core machine), and one run with one shape for all bands; the sky
   grid's interpolation error against the direct sky table at 20 random parameter points;
   and once a synthetic class of 50,000 facets with slopes uniform in 0-35 deg and any aspect (more
   distinct geometries, so more bins, than the scene's forest: the slow case).
2. This method (the scene read as the imagery command reads it: the sun at the DEM's centre, the
   DEM co-registered to the image; entries learned from the default strata, path radiance refined by the terrain,
   w per pixel, terrain-normalised reflectance) against the C-correction, Minnaert and SCS+C
   (core.sensing.topocorr; coefficients fitted on the evaluated pixels themselves) on the sunlit vegetated
   pixels (NDVI > 0.5) and on the forest stratum (NDVI > 0.8): correlation with cos(i) and the
   coefficient of variation per band, and the time of each.
3. --terrain-irradiance: only the check of the hypothesis that the forward model misses the
   irradiance reflected by the surrounding terrain (terrain_irradiance_check; docs/imagery.md
   section 6): benchmarks/results/bench_imagery_terrain.json.
4. --physics-checks: only the checks of what limits B4, B7 and the coefficients of variation
   (physics_checks; docs/imagery.md section 6, "What limits B4, B7 and the CVs"): the canopy's
   geometry, the diffuse sky's anisotropy, the adjacency radiance, the pasture fit, per-class
   against pooled, the path radiance: benchmarks/results/bench_imagery_physics.json.
5. --sky-passes: only the check of the alternating sky passes on the forest (sky_passes_check;
   docs/imagery.md section 2): benchmarks/results/bench_imagery_skypasses.json.

Writes benchmarks/results/bench_imagery.json (benchlib.write_results: commit, command, machine)
and prints the markdown table of docs/imagery.md.
Run: python benchmarks/bench_imagery.py [--repeats N] [--terrain-irradiance | --physics-checks | --sky-passes]
"""
from __future__ import annotations

from benchlib import write_results  # results JSON with commit, command and machine (benchlib)
import argparse
import statistics
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
OUT = ROOT / "benchmarks" / "results"
SCENE = ROOT.parent / "shared" / "data" / "landsat5_tm_224063"
N_CLASS = 50_000


def _timed(fn):
    w0, c0 = time.perf_counter(), time.process_time()
    r = fn()
    return r, time.perf_counter() - w0, time.process_time() - c0


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--terrain-irradiance", action="store_true",
                    help="only the check of terrain-reflected irradiance (docs/imagery.md section 6): "
                         "benchmarks/results/bench_imagery_terrain.json")
    ap.add_argument("--physics-checks", action="store_true",
                    help="only the checks of what limits B4, B7 and the CVs (docs/imagery.md section 6): "
                         "benchmarks/results/bench_imagery_physics.json (about 6 full runs of the method)")
    ap.add_argument("--cover-checks", action="store_true",
                    help="only the checks of training strata of one cover (docs/imagery.md section 6, issue #28 "
                         "lead A): benchmarks/results/bench_imagery_cover.json (one full run per scheme)")
    ap.add_argument("--canopy-law", action="store_true",
                    help="only the check of the geotropic canopy law (issue #28 lead B, docs/imagery.md section 6): "
                         "benchmarks/results/bench_imagery_canopy.json")
    ap.add_argument("--sky-passes", action="store_true",
                    help="only the check of fit_class's sky passes on the forest (docs/imagery.md section 2): "
                         "benchmarks/results/bench_imagery_skypasses.json (about 5 min)")
    ap.add_argument("--schemes", nargs="+", default=None,
                    help="with --cover-checks: the strata schemes to run (default: every one of STRATA_SCHEMES)")
    a = ap.parse_args(argv)
    from ssmc_addon.core.classification import classify as C
    from ssmc_addon.core.classification import goodness as G
    from ssmc_addon.core.fit import imagefit as F
    from ssmc_addon.core.sensing import topocorr as T
    from ssmc_addon.core.sensing.imagery import read_landsat_l1

    # as the imagery command reads it: the sun at the DEM's centre, the DEM co-registered to the image
    img, t_read, _ = _timed(lambda: read_landsat_l1(SCENE, SCENE / "srtm_dem.tif", coregister=True, sun="dem_centre"))
    if a.terrain_irradiance:
        write_results(OUT / "bench_imagery_terrain.json", terrain_irradiance_check(img))
        return
    if a.sky_passes:
        write_results(OUT / "bench_imagery_skypasses.json", sky_passes_check(img))
        return
    if a.canopy_law:
        doc = canopy_law_check(img)
        write_results(OUT / "bench_imagery_canopy.json", doc)
        print(canopy_markdown(doc))
        return
    if a.cover_checks:
        doc = cover_checks(img, a.schemes)
        write_results(OUT / "bench_imagery_cover.json", doc)
        print(cover_markdown(doc))
        return
    if a.physics_checks:
        doc = physics_checks(img)
        write_results(OUT / "bench_imagery_physics.json", doc)
        print(physics_markdown(doc))
        return
    names = list(img.bands.names)
    v, _, _ = F.ndvi(img)
    forest = F.sunlit(img, np.flatnonzero((v > 0.8).reshape(-1)))
    assert forest.size >= N_CLASS, forest.size
    idx = forest[np.linspace(0, forest.size - 1, N_CLASS).round().astype(np.int64)]
    F.fit_class(img, idx[:2000])                        # scipy, the exact-H table: loaded before timing
    fit_runs = []
    for _ in range(a.repeats):
        cf, wall, cpu = _timed(lambda: F.fit_class(img, idx, name="forest"))
        fit_runs.append({"wall_s": wall, "cpu_s": cpu, "bins": cf.n_bins, "pixels": cf.n_pixels})
    walls = [r["wall_s"] for r in fit_runs]
    # the sky factor's interpolation (core.fit.imagefit.SkyGrid) against the direct sky table at random
    # parameter points, at the class's own pixels (docs/imagery.md section 2)
    mu = np.cos(np.radians(np.asarray(img.emission_deg, np.float64).reshape(-1)[idx]))
    w0 = time.perf_counter()
    grid = F.SkyGrid(img, mu, h=dict(F.IMAGE_FIT_SETTINGS["fixed"])["h"], b0=dict(F.IMAGE_FIT_SETTINGS["fixed"])["b0"])
    grid_s = time.perf_counter() - w0
    grid_err = dict(grid.error_check(img, mu, len(names), n_points=20, seed=0), grid_s=grid_s,
                    nodes=dict(F.SKY_GRID_NODES), bound=F.SKY_GRID_MAX_ERROR)
    print(f"sky grid ({grid_s:.1f} s): interpolated q against the direct sky table at 20 random (w, xi, theta_bar): "
          f"max {grid_err['max_relative_error']:.2e}, median {grid_err['median_relative_error']:.2e} of the band's max q")
    fit = {"pixels": N_CLASS, "bands": len(names), "bins": fit_runs[0]["bins"], "runs": fit_runs, "sky_grid": grid_err,
           "wall_s_median": statistics.median(walls), "wall_s_min": min(walls),
           "cpu_s_median": statistics.median(r["cpu_s"] for r in fit_runs), "target_s": 30.0}
    print(f"fit of {N_CLASS} px x {len(names)} bands: median {fit['wall_s_median']:.1f} s wall "
          f"(min {fit['wall_s_min']:.1f} s), {fit['cpu_s_median']:.1f} CPU-s, {fit['bins']} geometry bins "
          f"(shape per band: {F.SHAPE_PER_BAND})")
    cf1, wall, cpu = _timed(lambda: F.fit_class(img, idx, name="forest", shape_per_band=False))
    fit["one_shape"] = {"wall_s": wall, "cpu_s": cpu, "note": "the same class with one shape for all bands (one run)"}
    fit["shape_per_band"] = bool(F.SHAPE_PER_BAND)
    print(f"the same with one shape for all bands: {wall:.1f} s wall, {cpu:.1f} CPU-s")
    syn = synthetic_class(img)
    cf, wall, cpu = _timed(lambda: F.fit_class(syn, np.flatnonzero(syn.valid.reshape(-1))[:N_CLASS], name="synthetic"))
    fit["synthetic_steep"] = {"wall_s": wall, "cpu_s": cpu, "bins": cf.n_bins, "pixels": cf.n_pixels,
                              "slopes_deg": [0, 35], "theta_bar_deg_fitted": cf.params.theta_bar_deg}
    print(f"synthetic class, slopes 0-35 deg: {cf.n_pixels} px, {cf.n_bins} bins, {wall:.1f} s wall, {cpu:.1f} CPU-s")

    # this method, end to end
    r = this_method(img)
    img2, fits, chk, tnr, lp, skipped = r["img"], r["fits"], r["checked"], r["tnr"], r["path_radiance"], r["skipped"]
    t_learn, t_cls, t_tnr = r["seconds"]
    ci = T.cos_incidence(img2)
    lit = T.sunlit_mask(img2)
    sets = {"vegetated (NDVI > 0.5)": lit & (v > 0.5), "forest (NDVI > 0.8)": lit & (v > 0.8)}
    table = {}
    for sname, m in sets.items():
        rows = {"uncorrected": (T.stats(T.flat_reflectance(img2), ci, m), 0.0),
                "this method (terrain-normalised REFF)": (T.stats(tnr, ci, m), t_learn + t_cls + t_tnr)}
        for meth in T.METHODS:
            (out, _), t, _ = _timed(lambda meth=meth: T.empirical(img2, mask=m))
            rows[meth] = (T.stats(out[meth], ci, m), t)
        table[sname] = {k: {"corr_cos_i": s["corr_cos_i"], "cv": s["cv"], "pixels": s["pixels"][0], "seconds": t}
                        for k, (s, t) in rows.items()}
    doc = {"meta": {"scene": str(SCENE), "bands": names, "read_s": t_read,
                    "coregistration": img.meta.get("coregistration"), "sun_used": img.meta.get("sun_used"),
                    "this_method_seconds": {"learn (3 classes, path radiance refined)": t_learn, "classify": t_cls,
                                            "w and terrain-normalised reflectance": t_tnr},
                    "path_radiance": lp, "classes": {f.name: f.n_pixels for f in fits},
                    "not_learned": skipped, "unexplained_fraction": chk.summary(img2.valid)["unexplained_fraction"],
                    "empirical_note": "coefficients fitted on the evaluated pixels themselves (per set), "
                                      "applied to rho = pi (y - L_path) / T / (J cos z_s + E_sky)"},
           "fit_50000": fit, "table": table}
    write_results(OUT / "bench_imagery.json", doc)
    print(markdown(doc))


def this_method(img, areas=None, path_iterations=None):
    """The imagery command's method on `img`: entries learned from the default strata (or `areas`),
    path radiance refined (path_iterations: core.fit.imagefit.PATH_ITERATIONS; 0 keeps the image's), the checked classification, w per pixel, the terrain-normalised
    reflectance. -> {"img" (the Image with the refined path radiance), "fits", "entries", "skipped",
    "path_radiance" (its record), "checked", "labels" (best code), "tnr", "codes" ({class: code}),
    "seconds" (learn, classify, w and tnr)}."""
    from ssmc_addon.core.classification import classify as C
    from ssmc_addon.core.classification import goodness as G
    from ssmc_addon.core.fit import imagefit as F
    from ssmc_addon.core.sensing import topocorr as T
    areas = F.threshold_strata(img) if areas is None else areas
    its = F.PATH_ITERATIONS if path_iterations is None else path_iterations
    (img2, fits, entries, skipped, lp), t_learn, _ = _timed(lambda: F.learn_with_path_radiance(
        img, areas, iterations=its, skip_unfittable=True))
    cands = C.Candidates(codes=[e["code"] for e in entries], params={e["code"]: f.params for f, e in zip(fits, entries)})
    spread = {e["code"]: f.spread for f, e in zip(fits, entries)}
    chk, t_cls, _ = _timed(lambda: G.classify_checked(img2, cands, spread=spread))
    lab = np.where(chk.best_code >= 0, chk.best_code, C.NODATA)
    res = C.Result(method="hapke", label=lab, confidence=chk.confidence, margin=chk.confidence, best_code=lab,
                   groups=[], distances=np.zeros((0, 0)), codes=list(cands.codes))

    def tnr_of():
        w, _ = C.retrieve_w(img2, cands, res)
        return T.terrain_normalised(img2, cands, lab, w)[0]
    tnr, t_tnr, _ = _timed(tnr_of)
    return {"img": img2, "fits": fits, "entries": entries, "skipped": skipped, "path_radiance": lp, "checked": chk,
            "labels": lab, "tnr": tnr, "codes": {f.name: e["code"] for f, e in zip(fits, entries)},
            "seconds": (t_learn, t_cls, t_tnr)}


# --- issue #28: is terrain-reflected irradiance the missing term? (docs/imagery.md section 6) -----------

#: side (px) of the square blocks of the jackknife: neighbouring pixels' residuals are correlated
JACKKNIFE_BLOCK_PX = 20


def surround_reflectance(img) -> np.ndarray:
    """(nb,) rho_s: the scene mean, over its valid pixels, of the terrain-aware Lambertian
    reflectance pi (y - L_path) / T / (J cos i vis + E_sky V_d) (core.fit.imagefit.lambert_rho)."""
    from ssmc_addon.core.fit import imagefit as F
    rho = F.lambert_rho(img, np.arange(img.valid.size))
    return np.nanmean(rho[img.valid.reshape(-1)], axis=0)


def terrain_irradiance(img, rho_s) -> np.ndarray:
    """(ny, nx, nb) irradiance reflected onto each pixel by the surrounding terrain, W m^-2 um^-1."""
    import math
    # E_t = (1 - V_d) rho_s (J cos z_s + E_sky): Sandmeier & Itten 1997 (IEEE TGRS 35(3)), Proy et al. 1989
    vd = np.asarray(img.sky_view, np.float64)[..., None]
    return (1.0 - vd) * rho_s * (img.direct * math.cos(math.radians(img.sun_zenith_deg)) + img.sky)


def modelled_irradiance(img) -> np.ndarray:
    """(ny, nx, nb) J cos i vis + E_sky V_d (W m^-2 um^-1): the irradiance the forward model holds."""
    from ssmc_addon.core.sensing import topocorr as T
    vis = np.asarray(img.sun_visibility, np.float64)[..., None]
    return img.direct * T.cos_incidence(img)[..., None] * vis + img.sky * np.asarray(img.sky_view, np.float64)[..., None]


def partial_slope(y, x, controls, blocks) -> tuple[float, float]:
    """The coefficient of x in the least squares y ~ 1 + controls + x (the slope of y on x with the
    controls held: Frisch-Waugh-Lovell), and its delete-one-block jackknife 1-sigma (blocks: an
    integer label per sample)."""
    X = np.column_stack([np.ones_like(x)] + list(controls) + [x])
    ub, inv = np.unique(blocks, return_inverse=True)
    k = X.shape[1]
    xtx = np.zeros((ub.size, k, k))
    xty = np.zeros((ub.size, k))
    np.add.at(xtx, inv, X[:, :, None] * X[:, None, :])
    np.add.at(xty, inv, X * y[:, None])
    full = np.linalg.solve(xtx.sum(0), xty.sum(0))[-1]
    jk = np.array([np.linalg.solve(xtx.sum(0) - xtx[j], xty.sum(0) - xty[j])[-1] for j in range(ub.size)])
    n = ub.size
    return float(full), float(np.sqrt((n - 1) / n * np.sum((jk - jk.mean()) ** 2)))


def residual_signature(img, tnr, forest, delta) -> dict:
    """Over the forest pixels: the TNR residual (TNR / class mean - 1) per band against the relative
    terrain term delta = E_t / (J cos i vis + E_sky V_d): if the model lacks the term, the TNR holds
    it (w retrieved too high by delta), so the residual's slope on delta is +1 with cos i (and the
    slope) held; its correlations with 1 - V_d and with Dozier & Frew's C_t = (1 + cos S) / 2 - V_d."""
    from ssmc_addon.core.sensing import topocorr as T
    names = list(img.bands.names)
    ci, cs = T.cos_incidence(img), T.cos_slope(img)
    vd = np.asarray(img.sky_view, np.float64)
    resid = tnr / np.nanmean(tnr[forest], axis=0) - 1.0
    m = forest & np.all(np.isfinite(resid), -1)
    rr, cc = np.mgrid[0:img.shape[0], 0:img.shape[1]]
    blocks = ((rr // JACKKNIFE_BLOCK_PX) * 10_000 + cc // JACKKNIFE_BLOCK_PX)[m]
    out = {"pixels": int(m.sum()), "blocks": int(np.unique(blocks).size), "block_px": JACKKNIFE_BLOCK_PX, "bands": {}}
    series = {b: (resid[..., k][m], delta[..., k][m]) for k, b in enumerate(names)}
    if "B3" in names and "B4" in names:
        k3, k4 = names.index("B3"), names.index("B4")
        series["B4 - B3"] = ((resid[..., k4] - resid[..., k3])[m], (delta[..., k4] - delta[..., k3])[m])
    for b, (y, x) in series.items():
        s1 = partial_slope(y, x, [ci[m]], blocks)
        s2 = partial_slope(y, x, [ci[m], cs[m]], blocks)
        out["bands"][b] = {"slope_on_delta_cos_i_held": s1, "slope_on_delta_cos_i_and_slope_held": s2,
                           "corr_1_minus_vd": float(np.corrcoef(y, 1.0 - vd[m])[0, 1]),
                           "corr_c_t": float(np.corrcoef(y, (1.0 + cs[m]) / 2.0 - vd[m])[0, 1]),
                           "corr_cos_i": float(np.corrcoef(y, ci[m])[0, 1])}
    return out


class _TerrainTermInModel:
    """An experiment, not the project's model: core.fit.imagefit's lambert_rho and observed_reff and
    core.classification.classify's predict_hapke (the fit, the classifier, the w retrieval and so the
    TNR) wrapped to hold E_t (terrain_irradiance), reflected like the sky's light: + T q(mu) E_t in
    the model radiance, q(mu) the candidate's sky factor (its sky term at unit sky irradiance)."""

    def __init__(self, e_t):
        self.e_t = np.asarray(e_t, np.float64).reshape(-1, e_t.shape[-1])

    def __enter__(self):
        import dataclasses
        import math
        from ssmc_addon.core.classification import classify as C
        from ssmc_addon.core.fit import imagefit as F
        self.saved = (F.lambert_rho, F.observed_reff, C.predict_hapke)
        lambert_rho, observed_reff, predict_hapke = self.saved
        e_t = self.e_t

        def held(img, idx):
            return modelled_irradiance(img).reshape(-1, len(img.bands))[idx]

        def lr(img, idx):
            h = held(img, idx)
            return lambert_rho(img, idx) * h / (h + e_t[idx])

        def orf(img, idx, q):
            mu0 = np.cos(np.radians(np.asarray(img.incidence_deg, np.float64).reshape(-1)[idx]))
            return observed_reff(img, idx, q) - math.pi * np.asarray(q) * e_t[idx] / (img.direct * mu0[:, None])

        def ph(img, cands, idx, tables=None):
            nb = len(img.bands)
            unit = dataclasses.replace(img, sun_visibility=np.zeros_like(img.sun_visibility),
                                       sky_view=np.ones_like(img.sky_view), direct=np.zeros(nb), sky=np.ones(nb),
                                       transmittance=np.ones(nb), path_radiance=np.zeros(nb))
            q = predict_hapke(unit, cands, idx, tables)
            return predict_hapke(img, cands, idx, tables) + img.transmittance * q * e_t[idx][:, None, :]
        F.lambert_rho, F.observed_reff, C.predict_hapke = lr, orf, ph
        return self

    def __exit__(self, *exc):
        from ssmc_addon.core.classification import classify as C
        from ssmc_addon.core.fit import imagefit as F
        F.lambert_rho, F.observed_reff, C.predict_hapke = self.saved
        return False


def _targets(r, veg) -> dict:
    """This method and the C-correction on the NDVI > 0.5 pixels `veg` and on the pixels labelled
    forest (the C-correction fitted on each set), as the imagery command's statistics."""
    from ssmc_addon.core.sensing import topocorr as T
    img, tnr = r["img"], r["tnr"]
    ci, lit = T.cos_incidence(img), T.sunlit_mask(img)
    out = {}
    for name, m in (("vegetated (NDVI > 0.5)", veg), ("forest class", lit & (r["checked"].label == r["codes"]["forest"]))):
        ec, _ = T.empirical(img, mask=m)
        out[name] = {"pixels": int(m.sum()), "tnr": T.stats(tnr, ci, m), "c_correction": T.stats(ec["c_correction"], ci, m)}
    out["path_radiance_w_m2_sr_um"] = np.asarray(img.path_radiance).tolist()
    out["theta_bar_band_deg"] = {f.name: np.asarray(f.params.theta_bar_per_band).tolist() for f in r["fits"]}
    return out


def terrain_irradiance_check(img) -> dict:
    """The hypothesis checked on the scene (docs/imagery.md section 6): the term's size per band, the
    TNR residual's signature, the correlations corrected to first order (TNR / (1 + delta), no refit),
    an injection (the term added to the scene's radiance, the model without it: how much of a term
    of this size the diagnostic and the targets see) and the term in the model (refitted, with the
    path radiance refined and with it held at the model's own)."""
    import dataclasses
    import math
    from ssmc_addon.core.fit import imagefit as F
    from ssmc_addon.core.sensing import topocorr as T
    names = list(img.bands.names)
    base = this_method(img)
    img2 = base["img"]
    v, _, _ = F.ndvi(img2)
    lit = T.sunlit_mask(img2)
    veg = lit & (v > 0.5)
    forest = lit & (base["checked"].label == base["codes"]["forest"])
    rho_s = surround_reflectance(img2)
    e_t = terrain_irradiance(img2, rho_s)
    delta = e_t / modelled_irradiance(img2)
    doc = {"rho_surround": {"choice": "scene mean of the terrain-aware Lambertian reflectance over the valid pixels "
                                      "(core.fit.imagefit.lambert_rho, the refined path radiance)",
                            "values": rho_s.tolist()},
           "equation": "E_t = (1 - V_d) rho_s (J cos z_s + E_sky) (Sandmeier & Itten 1997); delta = E_t / "
                       "(J cos i vis + E_sky V_d)",
           "delta_forest": {"mean": np.nanmean(delta[forest], 0).tolist(),
                            "p95": np.nanpercentile(delta[forest], 95, axis=0).tolist(),
                            "sd": np.nanstd(delta[forest], 0).tolist()},
           "one_minus_vd_forest": {"mean": float(np.mean(1 - img2.sky_view[forest])),
                                   "p95": float(np.percentile(1 - img2.sky_view[forest], 95))},
           "baseline": _targets(base, veg), "signature": residual_signature(img2, base["tnr"], forest, delta)}
    first = base["tnr"] / (1.0 + delta)
    ci = T.cos_incidence(img2)
    doc["first_order_no_refit"] = {"vegetated (NDVI > 0.5)": T.stats(first, ci, veg), "forest class": T.stats(first, ci, forest)}
    print("rho_s", np.round(rho_s, 4), "\ndelta over the forest: mean", np.round(doc["delta_forest"]["mean"], 4),
          "p95", np.round(doc["delta_forest"]["p95"], 4), flush=True)
    # injection: the scene's radiance plus T E_t rho / pi (rho the pixel's Lambertian reflectance), the model without it
    rho = np.clip(np.nan_to_num(F.lambert_rho(img, np.arange(img.valid.size))), 0.0, 1.0).reshape(img.radiance.shape)
    e_t0 = terrain_irradiance(img, surround_reflectance(img))
    added = np.where(img.valid[..., None], img.transmittance * e_t0 * rho / math.pi, 0.0)
    inj = this_method(dataclasses.replace(img, radiance=(img.radiance + added).astype(img.radiance.dtype)))
    f_inj = T.sunlit_mask(inj["img"]) & (inj["checked"].label == inj["codes"]["forest"])
    doc["injection"] = {"added_radiance_forest_mean_w_m2_sr_um": np.mean(added[forest], 0).tolist(),
                        **_targets(inj, veg), "signature": residual_signature(img2, inj["tnr"], f_inj, delta)}
    # the term in the model, refitted (the strata of the model without it, so the same training pixels)
    areas = F.threshold_strata(img)
    with _TerrainTermInModel(e_t0):
        doc["in_model_path_refined"] = _targets(this_method(img, areas), veg)
    held = dataclasses.replace(img, path_radiance=img2.path_radiance)
    with _TerrainTermInModel(terrain_irradiance(held, surround_reflectance(held))):
        doc["in_model_path_held"] = _targets(this_method(held, areas, path_iterations=0), veg)
    for k in ("baseline", "injection", "in_model_path_refined", "in_model_path_held"):
        print(k, {s: np.round(doc[k][s]["tnr"]["corr_cos_i"], 4).tolist() for s in ("vegetated (NDVI > 0.5)", "forest class")})
    for k in ("baseline", "injection"):
        sig = doc[k]["signature"] if k == "injection" else doc["signature"]
        print(k, "slope of the forest TNR residual on delta (cos i held; cos i and slope held):",
              {b: (round(x["slope_on_delta_cos_i_held"][0], 2), round(x["slope_on_delta_cos_i_held"][1], 2),
                   round(x["slope_on_delta_cos_i_and_slope_held"][0], 2),
                   round(x["slope_on_delta_cos_i_and_slope_held"][1], 2)) for b, x in sig["bands"].items()})
    doc["bands"] = names
    return doc


# --- issue #28: what limits B4, B7 and the coefficients of variation? (docs/imagery.md section 6) ---------

#: the adjacency experiment's environment: a Gaussian weight of this 1-sigma (m) around each pixel
#: (the scale of the aerosol's environment function, about 1 km: Tanre et al. 1981; Vermote et al. 1997)
ADJACENCY_SIGMA_M = 1000.0
#: alternations of the path-radiance refinement in the convergence check (the command: PATH_ITERATIONS)
CONVERGENCE_STEPS = 6


def canopy_exponents(rho, cos_i, cos_s, mask) -> dict:
    """Per band, least squares of ln rho = a0 + a ln cos i + b ln cos s over `mask` (rho > 0): the
    terrain response's exponents. A Lambertian facet: a = 1, b = 0; a geotropic canopy whose sunlit
    fraction goes as cos i / cos s (sun-canopy-sensor, Gu & Gillespie 1998): a = 1, b = -1; the
    C-correction's weaker response: a < 1. -> {"a": [...], "b": [...], "pixels": n}."""
    a_, b_ = [], []
    n = 0
    for b in range(rho.shape[-1]):
        ok = mask & np.isfinite(rho[..., b]) & (rho[..., b] > 0)
        X = np.column_stack([np.ones(int(ok.sum())), np.log(cos_i[ok]), np.log(cos_s[ok])])
        sol, *_ = np.linalg.lstsq(X, np.log(rho[..., b][ok]), rcond=None)
        a_.append(float(sol[1]))
        b_.append(float(sol[2]))
        n = max(n, int(ok.sum()))
    return {"a": a_, "b": b_, "pixels": n}


def model_exponents(img, params, mask) -> dict:
    """canopy_exponents of the class model itself: the radiance of `params` (core.classification.classify's
    forward model at each pixel's own geometry, sun visibility and sky view) made into the flat
    reflectance as the data are (core.sensing.topocorr.flat_reflectance), over `mask`: the terrain
    response the model can give, to set beside the data's."""
    import dataclasses
    from ssmc_addon.core.classification import classify as C
    from ssmc_addon.core.sensing import topocorr as T
    cands = C.Candidates(codes=[1], params={1: params})
    idx = np.flatnonzero(mask.reshape(-1))
    y = np.full(img.radiance.shape, np.nan).reshape(-1, len(img.bands))
    y[idx] = C.predict_hapke(img, cands, idx, C._sky_tables(cands, img.h_function))[:, 0, :]
    rho = T.flat_reflectance(dataclasses.replace(img, radiance=y.reshape(img.radiance.shape)))
    return canopy_exponents(rho, T.cos_incidence(img), T.cos_slope(img), mask)


def detrended_within(values, cos_i, labels, mask) -> np.ndarray:
    """`values` (ny, nx, nb) with each class's (labels) own least-squares trend on cos i removed over
    `mask`, its mean kept: what is left of a correlation with cos i over the pooled pixels is the
    part between the classes (their means against their mean cos i)."""
    out = np.array(values, np.float64, copy=True)
    for c in np.unique(labels[mask]):
        sel = mask & (labels == c)
        for b in range(out.shape[-1]):
            ok = sel & np.isfinite(out[..., b])
            if ok.sum() < 3:
                continue
            slope = np.polyfit(cos_i[ok], out[..., b][ok], 1)[0]
            out[..., b][ok] -= slope * (cos_i[ok] - cos_i[ok].mean())
    return out


def _spectrl2_of(img, zenith_deg, ground_albedo=None):
    """SPECTRL2 (core.sensing.atmosphere.spectrl2) with the image's own recorded inputs at `zenith_deg`."""
    from ssmc_addon.core.sensing.atmosphere import spectrl2
    md = img.meta["atmosphere"]["model"]
    return spectrl2(zenith_deg, pressure_pa=md["pressure_pa"], precipitable_water_cm=md["precipitable_water_cm"],
                    ozone_atm_cm=md["ozone_atm_cm"], aod500=md["aod500"], angstrom_alpha=md["angstrom_alpha"],
                    ground_albedo=md["ground_albedo"] if ground_albedo is None else ground_albedo,
                    distance_factor=md["earth_sun_distance_factor"],
                    scattering_albedo_400nm=md["scattering_albedo_400nm"], aerosol_asymmetry=md["aerosol_asymmetry"])


def _band_mean(img, wl, spectrum) -> np.ndarray:
    from ssmc_addon.core.physics.spectral import resample
    return np.array([float(resample(wl, spectrum, [b])[0]) for b in img.bands])


def circumsolar_split(img, e0):
    """The Image with Hay's (1979) anisotropic sky: a fraction k = J / E0 of the sky irradiance (the
    beam's transmittance, per band; e0 the band's extraterrestrial irradiance at the scene's distance,
    W m^-2 um^-1) comes from the sun's direction and goes with the direct beam (cos i), the rest is
    isotropic (V_d): J' = J + k E_sky / cos z_s, E_sky' = (1 - k) E_sky, so that
    J' cos i + E_sky' V_d = J cos i + E_sky [k cos i / cos z_s + (1 - k) V_d] and flat ground gets
    J cos z_s + E_sky as before. -> (Image, k)."""
    import dataclasses
    import math
    k = np.asarray(img.direct, np.float64) / np.asarray(e0, np.float64)
    cz = math.cos(math.radians(img.sun_zenith_deg))
    return dataclasses.replace(img, direct=img.direct + k * img.sky / cz, sky=(1.0 - k) * img.sky), k


def adjacency_radiance(img, t_diff, sigma_m=ADJACENCY_SIGMA_M) -> np.ndarray:
    """(ny, nx, nb) radiance scattered into the view path from the pixel's surroundings (W m^-2 sr^-1
    um^-1): t_d rho_env (J cos z_s + E_sky) / pi, t_d the view path's diffuse transmittance (band),
    rho_env the Gaussian-weighted (1-sigma sigma_m) mean of the flat reflectance of the valid pixels
    (core.sensing.topocorr.flat_reflectance; sigma_m <= 0: the scene mean)."""
    import math
    from scipy import ndimage
    from ssmc_addon.core.sensing import topocorr as T
    rho = np.nan_to_num(T.flat_reflectance(img))
    valid = np.asarray(img.valid, bool)
    if sigma_m <= 0:
        env = np.broadcast_to(rho[valid].mean(0), rho.shape)
    else:
        px = float(np.mean(np.abs(np.diff(np.asarray(img.position)[0, :2, 0])))) if img.position is not None else 30.0
        s = sigma_m / px
        w = ndimage.gaussian_filter(valid.astype(np.float64), s, mode="reflect")
        env = np.stack([ndimage.gaussian_filter(np.where(valid, rho[..., b], 0.0), s, mode="reflect") / w
                        for b in range(rho.shape[-1])], -1)
    eg = img.direct * math.cos(math.radians(img.sun_zenith_deg)) + img.sky
    return np.asarray(t_diff, np.float64) * env * eg / math.pi


def with_adjacency_removed(img, t_diff, sigma_m=ADJACENCY_SIGMA_M):
    """The Image with the adjacency radiance subtracted from its radiance and the dark-object path
    radiance taken again from what is left (core.sensing.atmosphere's Chavez estimate). -> (Image, L_adj)."""
    import dataclasses
    from ssmc_addon.core.sensing.atmosphere import dark_object_path_radiance, dark_object_radiance
    ladj = adjacency_radiance(img, t_diff, sigma_m)
    y = img.radiance - ladj
    lp = [dark_object_path_radiance(dark_object_radiance(y[..., b][img.valid]), img.direct[b], img.sky[b],
                                    img.sun_zenith_deg, img.transmittance[b])[0] for b in range(y.shape[-1])]
    return dataclasses.replace(img, radiance=y.astype(img.radiance.dtype), path_radiance=np.array(lp)), ladj


def path_shift_first_order(values, img, band, d) -> np.ndarray:
    """(ny, nx) band `band` of a corrected reflectance `values` had the path radiance been larger by
    d (W m^-2 sr^-1 um^-1), nothing refitted: each pixel's value scales with its ground signal
    y - L_path. An under-subtracted path radiance (d > 0 the missing part) leaves an additive d / g(i)
    that falls with the illumination g(i): a negative correlation with cos i; an over-subtracted one
    a positive correlation."""
    y = img.radiance[..., band].astype(np.float64)
    g = y - img.path_radiance[band]
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(g > 0, values[..., band] * (g - d) / g, np.nan)


def geometry_residual_sd(values, img, mask) -> list:
    """Per band over `mask`: the standard deviation of values / their mean after least squares on a
    geometry basis (1, cos i, cos^2 i, cos s, V_d, cos psi): what no smooth function of the pixel's
    geometry in that basis can remove (compared between two corrections: the excess of one over the
    other that is not a missing geometric term)."""
    from ssmc_addon.core.sensing import topocorr as T
    ci, cs = T.cos_incidence(img)[mask], T.cos_slope(img)[mask]
    vd = np.asarray(img.sky_view, np.float64)[mask]
    cp = np.cos(np.radians(np.asarray(img.azimuth_deg, np.float64)))[mask]
    X = np.column_stack([np.ones(ci.size), ci - ci.mean(), (ci - ci.mean()) ** 2, cs, vd, cp])
    out = []
    for b in range(values.shape[-1]):
        y = values[..., b][mask]
        ok = np.isfinite(y)
        y = y[ok] / y[ok].mean()
        sol, *_ = np.linalg.lstsq(X[ok], y, rcond=None)
        out.append(float(np.std(y - X[ok] @ sol)))
    return out


class _FitVariant:
    """An experiment, not the project's fit: core.fit.imagefit's bin_geometries or _fit_per_band
    replaced while the block runs. "relative_sigma": each bin's 1-sigma s_rel m_b / sqrt(n) (the
    class's pooled within-bin relative spread times the bin's mean REFF: a multiplicative spread)
    instead of one s per band; "xi_per_band": the per-band fit frees xi too (b0 = 0, h = 0.1 held)."""

    def __init__(self, kind):
        self.kind = kind

    def __enter__(self):
        import dataclasses as _dc
        from ssmc_addon.core.fit import fitting
        from ssmc_addon.core.fit import imagefit as F
        self.saved = (F.bin_geometries, F._fit_per_band)
        bin_geometries = F.bin_geometries
        if self.kind == "relative_sigma":
            def rel(i, e, psi, values, bin_deg=F.BIN_DEG):
                mi, me, mp, mv, sig, counts, s = bin_geometries(i, e, psi, values, bin_deg)
                inv, _ = F.bin_index(i, e, psi, bin_deg)
                r = np.asarray(values, np.float64) / mv[inv] - 1.0
                s_rel = np.sqrt(np.sum(r ** 2, 0) / max(1, counts.sum() - counts.size))
                return mi, me, mp, mv, s_rel[None, :] * np.abs(mv) / np.sqrt(counts)[:, None], counts, s
            F.bin_geometries = rel
        elif self.kind == "xi_per_band":
            def per_band(meas_of, res, names, settings):
                sv = _dc.replace(settings, fit_theta_bar=True)
                results = [fitting.fit(meas_of(b), sv) for b in range(len(names))]
                joint = F._params_of(res)
                own = [bool(r.ok and r.identifiable("theta_bar_deg") and r.identifiable(f"w[{names[b]}]"))
                       for b, r in enumerate(results)]
                pick = [(r if own[b] else None) for b, r in enumerate(results)]
                w = np.array([p.param(f"w[{names[b]}]") if p else float(joint.w[b]) for b, p in enumerate(pick)])
                tb = np.array([p.param("theta_bar_deg") if p else joint.theta_bar_deg for p in pick])
                xi = np.array([p.param("xi") if p else float(np.ravel(joint.xi)[0]) for p in pick])
                for b, r in enumerate(results):
                    r.extra["per_band_used"] = own[b]
                return joint.replace(w=w, theta_bar_band_deg=tb, xi=xi), results
            F._fit_per_band = per_band
        else:
            raise ValueError(self.kind)
        return self

    def __exit__(self, *exc):
        from ssmc_addon.core.fit import imagefit as F
        F.bin_geometries, F._fit_per_band = self.saved
        return False


def _class_targets(r) -> dict:
    """_targets on the NDVI > 0.5 pixels and the forest class, plus the pasture class."""
    from ssmc_addon.core.fit import imagefit as F
    from ssmc_addon.core.sensing import topocorr as T
    img = r["img"]
    v, _, _ = F.ndvi(img)
    lit = T.sunlit_mask(img)
    out = _targets(r, lit & (v > 0.5))
    if "pasture" in r["codes"]:
        m = lit & (r["checked"].label == r["codes"]["pasture"])
        ec, _ = T.empirical(img, mask=m)
        ci = T.cos_incidence(img)
        out["pasture class"] = {"pixels": int(m.sum()), "tnr": T.stats(r["tnr"], ci, m),
                                "c_correction": T.stats(ec["c_correction"], ci, m)}
    return out


def _short(t) -> dict:
    """The targets' numbers, rounded, for printing."""
    return {s: {"tnr": np.round(t[s]["tnr"]["corr_cos_i"], 4).tolist(), "tnr_cv": np.round(t[s]["tnr"]["cv"], 4).tolist(),
                "c": np.round(t[s]["c_correction"]["corr_cos_i"], 4).tolist(),
                "c_cv": np.round(t[s]["c_correction"]["cv"], 4).tolist()}
            for s in ("vegetated (NDVI > 0.5)", "forest class", "pasture class") if s in t}


def physics_checks(img) -> dict:
    """What limits B4, B7 and the CVs, each candidate of issue #28's list with its numbers (docs/imagery.md
    section 6): (a) the canopy's geometry (the terrain response's exponents per class, the SCS and
    cosine corrections per class); (b) the diffuse sky: Hay's circumsolar part with the beam, the
    adjacency radiance of the view path, each refitted; (c) the pasture fit (parameters at a bound,
    its C-correction coefficients); (d) per class against pooled (each class's own trend removed);
    (e) the path radiance: first-order sensitivity, the B4 dark object with no 1 % reflector, the
    refinement's alternation run further."""
    import dataclasses
    import math
    from ssmc_addon.core.fit import imagefit as F
    from ssmc_addon.core.sensing import topocorr as T
    names = list(img.bands.names)
    areas = F.threshold_strata(img)
    base = this_method(img, areas)
    img2 = base["img"]
    v, _, _ = F.ndvi(img2)
    ci, cs, lit = T.cos_incidence(img2), T.cos_slope(img2), T.sunlit_mask(img2)
    veg = lit & (v > 0.5)
    lab = base["checked"].label
    cls = {k: lit & (lab == c) for k, c in base["codes"].items() if k in ("forest", "pasture")}
    doc = {"bands": names, "baseline": _class_targets(base)}
    print("baseline", _short(doc["baseline"]), flush=True)
    # (a) the canopy's geometry
    rho = T.flat_reflectance(img2)
    cz = math.cos(math.radians(img2.sun_zenith_deg))
    a = {}
    for k, m in cls.items():
        ec, co = T.empirical(img2, mask=m)
        fit = next(f for f in base["fits"] if f.name == k)
        a[k] = {"exponents": canopy_exponents(rho, ci, cs, m), "model_exponents": model_exponents(img2, fit.params, m),
                "c_correction_c": co["all"]["c"],
                "scs_c": T.stats(ec["scs_c"], ci, m)["corr_cos_i"],
                "scs": T.stats(rho * (cs * cz / ci)[..., None], ci, m)["corr_cos_i"],
                "cosine": T.stats(rho * (cz / ci)[..., None], ci, m)["corr_cos_i"]}
        print(f"(a) {k}: a", np.round(a[k]["exponents"]["a"], 3), "b", np.round(a[k]["exponents"]["b"], 3),
              "model a", np.round(a[k]["model_exponents"]["a"], 3), "b", np.round(a[k]["model_exponents"]["b"], 3),
              "SCS", np.round(a[k]["scs"], 3), flush=True)
    doc["a_canopy_geometry"] = a
    # (b) the diffuse sky: circumsolar (Hay 1979), adjacency
    s = _spectrl2_of(img, img.sun_zenith_deg)
    e0 = _band_mean(img, s.wavelength_um, s.extraterrestrial)
    hay, k = circumsolar_split(img, e0)
    doc["b_circumsolar"] = {"k": k.tolist(), "e0_w_m2_um": e0.tolist(), **_class_targets(this_method(hay, areas))}
    print("(b) Hay k", np.round(k, 3), _short(doc["b_circumsolar"]), flush=True)
    sv = _spectrl2_of(img, float(img.meta.get("view", {}).get("zenith_deg", 0.0) or 0.0), ground_albedo=0.0)
    t_d = _band_mean(img, sv.wavelength_um, sv.diffuse_horizontal) / _band_mean(img, sv.wavelength_um, sv.extraterrestrial)
    adj, ladj = with_adjacency_removed(img, t_d)
    doc["b_adjacency"] = {"t_diff": t_d.tolist(), "sigma_m": ADJACENCY_SIGMA_M,
                          "l_adj_mean_w_m2_sr_um": np.mean(ladj[img.valid], 0).tolist(),
                          "dark_object_after_w_m2_sr_um": np.asarray(adj.path_radiance).tolist(),
                          **_class_targets(this_method(adj, areas))}
    print("(b) adjacency t_d", np.round(t_d, 4), "L_adj", np.round(doc["b_adjacency"]["l_adj_mean_w_m2_sr_um"], 3),
          _short(doc["b_adjacency"]), flush=True)
    # (c) the pasture fit
    c = {}
    for f in base["fits"]:
        c[f.name] = {"theta_bar_band_deg": np.asarray(f.params.theta_bar_per_band).tolist(),
                     "xi": float(np.ravel(f.params.xi)[0]),
                     "warnings": sorted({d.code for d in f.result.diagnostics if d.severity != "info"})}
    doc["c_fits"] = c
    with _FitVariant("xi_per_band"):
        doc["c_xi_per_band"] = _class_targets(this_method(img, areas))
    print("(c) xi per band", _short(doc["c_xi_per_band"]), flush=True)
    with _FitVariant("relative_sigma"):
        doc["c_relative_sigma"] = _class_targets(this_method(img, areas))
    print("(c) relative sigma", _short(doc["c_relative_sigma"]), flush=True)
    fm_ = cls["forest"] & np.all(np.isfinite(base["tnr"]), -1)
    ecf, _ = T.empirical(img2, mask=fm_)
    doc["forest_cv_geometry_basis"] = {"tnr": geometry_residual_sd(base["tnr"], img2, fm_),
                                       "c_correction": geometry_residual_sd(ecf["c_correction"], img2, fm_),
                                       "basis": "1, cos i, cos^2 i, cos s, V_d, cos psi"}
    print("forest SD after a geometry basis", {k: np.round(x, 4).tolist() for k, x in doc["forest_cv_geometry_basis"].items()
                                               if isinstance(x, list)}, flush=True)
    # (d) per class against pooled
    es, _ = T.empirical(img2, strata=base["labels"])            # as the command: the best code's strata
    fm, pm = veg & (lab == base["codes"]["forest"]), veg & (lab == base["codes"].get("pasture", -99))
    tnr = base["tnr"]
    doc["d_pooled"] = {"as is": T.stats(tnr, ci, veg)["corr_cos_i"],
                       "forest's own trend removed": T.stats(detrended_within(tnr, ci, lab, fm), ci, veg)["corr_cos_i"],
                       "pasture's own trend removed": T.stats(detrended_within(tnr, ci, lab, pm), ci, veg)["corr_cos_i"],
                       "every class's trend removed (between classes)": T.stats(detrended_within(tnr, ci, lab, veg), ci,
                                                                                 veg)["corr_cos_i"],
                       "c_correction per class (the class map)": T.stats(es["c_correction"], ci, veg),
                       "pixels": {"forest": int(fm.sum()), "pasture": int(pm.sum()), "other": int((veg & ~fm & ~pm).sum())}}
    print("(d)", {k: np.round(x, 4).tolist() for k, x in doc["d_pooled"].items() if isinstance(x, list)}, flush=True)
    # (e) the path radiance
    b4 = F.band_index(img, F.NIR_UM, "near-infrared")           # B4 on TM
    fo = {}
    for d in (-1.0, 1.0):
        sh = tnr.copy()
        sh[..., b4] = path_shift_first_order(tnr, img2, b4, d)
        fo[f"{d:+.0f}"] = {s_: T.stats(sh[..., b4:b4 + 1], ci, m)["corr_cos_i"][0]
                           for s_, m in (("vegetated (NDVI > 0.5)", veg), ("forest class", cls["forest"]))}
    dark = img.meta["atmosphere"]["dark_object"][names[b4]]
    lp = np.asarray(img2.path_radiance, np.float64).copy()
    lp[b4] = dark["l_dark_w_m2_sr_um"]
    held = this_method(dataclasses.replace(img, path_radiance=lp), areas, path_iterations=0)
    conv = this_method(img, areas, path_iterations=CONVERGENCE_STEPS)
    doc["e_path_radiance"] = {
        "band": names[b4], "dark_object": dark, "refined_w_m2_sr_um": float(img2.path_radiance[b4]),
        "first_order_per_w_m2_sr_um": fo,
        "dark_object_no_1pct_reflector": {"path_radiance_w_m2_sr_um": lp.tolist(), **_class_targets(held)},
        f"refinement_{CONVERGENCE_STEPS}_alternations": {"path_radiance_w_m2_sr_um": np.asarray(conv["img"].path_radiance).tolist(),
                                                      **_class_targets(conv)}}
    print("(e) first order", fo, "\n  L_dark", _short(doc["e_path_radiance"]["dark_object_no_1pct_reflector"]),
          f"\n  {CONVERGENCE_STEPS} alternations", np.round(conv["img"].path_radiance, 3),
          _short(doc["e_path_radiance"][f"refinement_{CONVERGENCE_STEPS}_alternations"]), flush=True)
    return doc


#: the candidates' rows of physics_markdown: (label, key path in the physics_checks document)
PHYSICS_ROWS = (("baseline (the command)", ("baseline",)),
                ("(b) Hay circumsolar sky", ("b_circumsolar",)),
                ("(b) adjacency radiance removed", ("b_adjacency",)),
                ("(c) xi per band too", ("c_xi_per_band",)),
                ("(c) multiplicative bin spread", ("c_relative_sigma",)),
                ("(e) B4 path radiance = L_dark (no 1 % reflector)", ("e_path_radiance", "dark_object_no_1pct_reflector")),
                (f"(e) refinement, {CONVERGENCE_STEPS} alternations", ("e_path_radiance",
                                                                      f"refinement_{CONVERGENCE_STEPS}_alternations")))


def physics_markdown(doc) -> str:
    """The physics_checks document as markdown tables (docs/imagery.md section 6): per set of pixels, each
    candidate's TNR correlation with cos i / CV per band, the C-correction's on the same image beneath."""
    names = doc["bands"]
    lines = []
    def at(path):
        t = doc
        for k in path:
            t = t.get(k, {}) if isinstance(t, dict) else {}
        return t
    for sname in ("vegetated (NDVI > 0.5)", "forest class", "pasture class"):
        rows = [(label, at(path)) for label, path in PHYSICS_ROWS if sname in at(path)]
        if not rows:
            continue
        lines.append(f"\n{sname}: correlation with cos(i) / CV, this method; the C-correction on the same image\n")
        lines.append("| candidate | | " + " | ".join(names) + " |")
        lines.append("|---|---|" + "---|" * len(names))
        for label, t in rows:
            for who, key in (("TNR", "tnr"), ("C", "c_correction")):
                st = t[sname][key]
                cells = [f"{c:+.4f} / {v:.4f}" for c, v in zip(st["corr_cos_i"], st["cv"])]
                lines.append(f"| {label if who == 'TNR' else ''} | {who} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


# --- issue #28 lead (A): training strata of one cover (docs/imagery.md section 6) ------------------------

def class_homogeneity(img, fit, idx) -> dict:
    """A stratum's homogeneity on its own training pixels (no evaluated statistic): the relative
    spread per band, sqrt(diag(spread)) / mean REFF (the class's trimmed REFF covariance about its
    fitted model, core.fit.imagefit.fit_class, over the mean of its sunlit pixels' terrain-aware
    Lambertian reflectance), its mean over bands, and the joint fit's reduced chi-square on the
    training bins (core.fit.fitting)."""
    from ssmc_addon.core.fit import imagefit as F
    lit = F.sunlit(img, idx)
    mean = np.nanmean(F.lambert_rho(img, lit), axis=0)
    rel = np.sqrt(np.diag(fit.spread)) / mean
    return {"sunlit_pixels": int(fit.n_pixels), "relative_spread": rel.tolist(),
            "relative_spread_mean": float(np.mean(rel)), "chi2_reduced": float(fit.result.chi2_reduced),
            "bins": int(fit.n_bins)}


#: the rule that picks a strata scheme, stated before the targets were looked at: the scheme whose
#: vegetation strata (NDVI > 0.5) have the smaller pixel-weighted mean relative spread about their own
#: class model on the training pixels (class_homogeneity); the fit's reduced chi-square on the training
#: bins recorded beside it. Kept as the default only if, in addition, no band or class gets worse.
COVER_RULE = ("the smaller pixel-weighted mean (over the vegetation strata, NDVI > 0.5) of the relative spread "
              "about the class model on the training pixels; reduced chi2 on the training bins recorded")


def _all_class_targets(r) -> dict:
    """_targets (NDVI > 0.5 and the forest class) and every learned class as labelled (the C-correction
    fitted on each set)."""
    from ssmc_addon.core.fit import imagefit as F
    from ssmc_addon.core.sensing import topocorr as T
    img = r["img"]
    v, _, _ = F.ndvi(img)
    lit = T.sunlit_mask(img)
    out = _targets(r, lit & (v > 0.5))
    ci = T.cos_incidence(img)
    for name, code in r["codes"].items():
        m = lit & (r["checked"].label == code)
        if int(m.sum()) < T.MIN_STRATUM_PIXELS:
            continue
        ec, _ = T.empirical(img, mask=m)
        out[f"{name} class"] = {"pixels": int(m.sum()), "tnr": T.stats(r["tnr"], ci, m),
                                "c_correction": T.stats(ec["c_correction"], ci, m)}
    return out


def cover_checks(img, schemes=None, held=True) -> dict:
    """Lead (A) of issue #28: each strata scheme of core.fit.imagefit.STRATA_SCHEMES learned and
    classified as the command does (and, held, each scheme but the default once more with the path
    radiance held at the default scheme's refined values: the strata's effect apart from the
    refinement's); per scheme the strata's homogeneity on their training pixels
    (class_homogeneity: the choice, COVER_RULE) and the targets (_all_class_targets)."""
    import dataclasses
    from ssmc_addon.core.fit import imagefit as F
    doc = {"bands": list(img.bands.names), "rule": COVER_RULE, "schemes": {}}
    held_lp = None
    runs = []
    for sch in (schemes or list(F.STRATA_SCHEMES)):
        runs.append((sch, sch, None))
        if sch != F.DEFAULT_STRATA and held:
            runs.append((f"{sch}, path radiance held at {F.DEFAULT_STRATA}'s", sch, "held"))
    for label, sch, how in runs:
        areas = F.threshold_strata(img, scheme=sch)
        if how == "held":
            if held_lp is None:
                held_lp = this_method(img, F.threshold_strata(img))["img"].path_radiance
            r = this_method(dataclasses.replace(img, path_radiance=np.asarray(held_lp)), areas, path_iterations=0)
        else:
            r = this_method(img, areas)
            if sch == F.DEFAULT_STRATA:
                held_lp = r["img"].path_radiance
        hom = {f.name: class_homogeneity(r["img"], f, areas.classes[f.name]) for f in r["fits"]}
        veg = [k for k, t in F.STRATA_SCHEMES[sch].items()
               if k in hom and (t[2] == "kmeans" or (isinstance(t[2], tuple) and t[2][0] >= 0.5))]
        n = sum(hom[k]["sunlit_pixels"] for k in veg)
        score = sum(hom[k]["sunlit_pixels"] * hom[k]["relative_spread_mean"] for k in veg) / max(1, n)
        doc["schemes"][label] = {"source": areas.source, "homogeneity": hom, "vegetation_relative_spread": score,
                                 "seconds": list(r["seconds"]), "targets": _all_class_targets(r)}
        print(label, "spread", round(score, 4), {k: (round(h["relative_spread_mean"], 4), round(h["chi2_reduced"], 2))
                                               for k, h in hom.items()}, flush=True)
    sc = {k: v["vegetation_relative_spread"] for k, v in doc["schemes"].items() if "held" not in k}
    doc["chosen_by_rule"] = min(sc, key=sc.get)
    return doc


def cover_markdown(doc) -> str:
    """cover_checks as markdown: the homogeneity per scheme and class, then per set of pixels the
    TNR's correlation with cos i / CV per band with the C-correction's beneath."""
    names = doc["bands"]
    lines = [f"\nrule: {doc['rule']}; chosen by it: {doc['chosen_by_rule']}\n",
             "| scheme | class | sunlit px | relative spread per band | mean | chi2/dof (training bins) |",
             "|---|---|---|---|---|---|"]
    for sch, d in doc["schemes"].items():
        for k, h in d["homogeneity"].items():
            lines.append(f"| {sch} | {k} | {h['sunlit_pixels']} | " + ", ".join(f"{x:.3f}" for x in h["relative_spread"])
                         + f" | {h['relative_spread_mean']:.4f} | {h['chi2_reduced']:.2f} |")
        lines.append(f"| {sch} | vegetation, pixel-weighted | | | {d['vegetation_relative_spread']:.4f} | |")
    sets = []
    for d in doc["schemes"].values():
        sets += [s for s in d["targets"] if isinstance(d["targets"][s], dict) and "tnr" in d["targets"][s]
                 and s not in sets]
    for sname in sets:
        lines.append(f"\n{sname}: correlation with cos(i) / CV, this method; the C-correction on the same pixels\n")
        lines.append("| scheme | | px | " + " | ".join(names) + " |")
        lines.append("|---|---|---|" + "---|" * len(names))
        for sch, d in doc["schemes"].items():
            t = d["targets"].get(sname)
            if not t:
                continue
            for who, key in (("TNR", "tnr"), ("C", "c_correction")):
                st = t[key]
                cells = [f"{c:+.4f} / {v:.4f}" for c, v in zip(st["corr_cos_i"], st["cv"])]
                lines.append(f"| {sch if who == 'TNR' else ''} | {who} | {t['pixels'] if who == 'TNR' else ''} | "
                             + " | ".join(cells) + " |")
    return "\n".join(lines)


# --- issue #28 lead (B): the reflectance law of a geotropic canopy (docs/imagery.md section 6) -------------

def canopy_geometry(geom, sun_zenith_deg, view_zenith_deg=0.0):
    """The geometry of the canopy law: a canopy whose crowns are geotropic (vertical whatever the
    slope) takes the incidence on the slope's normal for the irradiance (mu0 = cos i, as `geom`),
    the emission and the phase about the vertical: mu = cos(view zenith), g the true phase angle
    (`geom`'s: it does not depend on the frame), psi the sun-view azimuth about the vertical
    (cos psi = (cos g - cos z_s cos e_v) / (sin z_s sin e_v); 0 for a nadir view, where the law
    does not depend on it). On flat ground (i = z_s, e = e_v) it is `geom` itself."""
    import math
    from ssmc_addon.core.physics.geometry import Geometry
    mu0 = np.asarray(geom.mu0, np.float64)
    ev, zs = math.radians(view_zenith_deg), math.radians(sun_zenith_deg)
    if math.sin(ev) * math.sin(zs) > 1e-9:
        cpsi = np.clip((np.asarray(geom.cos_g) - math.cos(zs) * math.cos(ev)) / (math.sin(zs) * math.sin(ev)), -1, 1)
        psi = np.arccos(cpsi)
    else:
        psi = np.zeros_like(mu0)
    return Geometry(mu0=mu0, mu=np.full_like(mu0, math.cos(ev)), cos_g=np.asarray(geom.cos_g, np.float64),
                    sin_g=np.asarray(geom.sin_g, np.float64), g=np.asarray(geom.g, np.float64), psi=psi)


def fit_law(params0, geom, values, sigma, h_function, starts_deg=(5.0, 20.0, 35.0), theta_max_deg=45.0):
    """Least squares (scipy.optimize.least_squares, bounded) of w per band, xi and theta_bar of the
    Hapke model (core.physics.hapke.evaluate, REFF; b0, h as in params0) evaluated at `geom` (the
    true geometry, or canopy_geometry's) against the binned REFF values (m, nb) with 1-sigma sigma
    (m, nb), from each roughness start -> (best x = [w..., xi, theta_bar_deg], chi2, chi2 per band)."""
    from scipy.optimize import least_squares
    from ssmc_addon.core.physics.hapke import evaluate
    nb = values.shape[1]

    def model(x):
        p = params0.replace(w=np.asarray(x[:nb]), xi=float(x[nb]), theta_bar_deg=float(x[nb + 1]),
                            theta_bar_band_deg=None)
        return np.asarray(evaluate(p, geom, h_function=h_function, quantity="reff").total).reshape(-1, nb)
    best = None
    for t0 in starts_deg:
        x0 = np.r_[np.clip(params0.w, 1e-3, 0.99), float(np.ravel(params0.xi)[0]), t0]
        r = least_squares(lambda x: ((model(x) - values) / sigma).ravel(), x0,
                          bounds=([0.0] * nb + [-0.95, 0.0], [0.999] * nb + [0.95, theta_max_deg]))
        if best is None or r.cost < best.cost:
            best = r
    res = (model(best.x) - values) / sigma
    return best.x, float(np.sum(res ** 2)), np.sum(res ** 2, axis=0).tolist(), model(best.x)


def bin_exponents(i_deg, e_deg, reff) -> list:
    """Per band (a, b) of ln(REFF cos i) = a0 + a ln cos i + b ln cos e over geometry bins (the
    terrain response's exponents, section 6 (a), on the bins: a Lambertian facet a = 1, b = 0)."""
    ci, ce = np.cos(np.radians(i_deg)), np.cos(np.radians(e_deg))
    A = np.column_stack([np.ones_like(ci), np.log(ci), np.log(ce)])
    return [np.linalg.lstsq(A, np.log(reff[:, b] * ci), rcond=None)[0][1:].tolist() for b in range(reff.shape[1])]


def canopy_law_check(img) -> dict:
    """Lead (B): per default stratum (forest, pasture), the class's geometry bins on its training pixels
    (core.fit.imagefit.fit_class's, with the path radiance refined as the command does and the sky factor
    the class fit was made with, ClassFit.sky_q: the same data), fitted once with the Hapke law at the true geometry and once with the canopy law
    (canopy_geometry), the same parameters and starts (fit_law); the choice by BIC = chi2 + k ln(N) on the
    training bins (the same k for both: the lower chi2), never by the evaluated correlation; the
    exponents of each law against the data's (bin_exponents)."""
    import math
    from ssmc_addon.core.fit import imagefit as F
    from ssmc_addon.core.physics.geometry import geometry_from_angles
    areas = F.threshold_strata(img)
    img2, fits, _, _, _ = F.learn_with_path_radiance(img, areas, skip_unfittable=True, shape_per_band=False)
    ev = float((img2.meta.get("view") or {}).get("zenith_deg", 0.0) or 0.0)
    doc = {"bands": list(img.bands.names), "view_zenith_deg": ev, "sun_zenith_deg": img2.sun_zenith_deg,
           "path_radiance_w_m2_sr_um": np.asarray(img2.path_radiance).tolist(), "classes": {}}
    for cf in fits:
        if cf.name not in ("forest", "pasture"):
            continue
        t0 = time.perf_counter()
        lit = F.sunlit(img2, areas.classes[cf.name])
        i, e, psi = (np.asarray(a, np.float64).reshape(-1)[lit] for a in (img2.incidence_deg, img2.emission_deg,
                                                                           img2.azimuth_deg))
        reff = F.observed_reff(img2, lit, cf.sky_q)
        ok = np.all(np.isfinite(reff), 1) & np.all(reff >= 0, 1)
        mi, me, mp, mv, sig, counts, _ = F.bin_geometries(i[ok], e[ok], psi[ok], reff[ok])
        gt = geometry_from_angles(mi, me, mp)
        gc = canopy_geometry(gt, img2.sun_zenith_deg, ev)
        p0 = F._params_of(cf.result)
        xh, chi_h, band_h, mh = fit_law(p0, gt, mv, sig, img2.h_function)
        xc, chi_c, band_c, mc = fit_law(p0, gc, mv, sig, img2.h_function)
        n, k = mv.size, len(xh)
        bic = {"hapke": chi_h + k * math.log(n), "canopy": chi_c + k * math.log(n)}
        doc["classes"][cf.name] = {
            "bins": int(counts.size), "values": int(n), "parameters": int(k),
            "hapke": {"x": xh.tolist(), "chi2": chi_h, "chi2_per_band": band_h, "bic": bic["hapke"],
                      "exponents_a_b": bin_exponents(mi, me, mh)},
            "canopy": {"x": xc.tolist(), "chi2": chi_c, "chi2_per_band": band_c, "bic": bic["canopy"],
                       "exponents_a_b": bin_exponents(mi, me, mc)},
            "data_exponents_a_b": bin_exponents(mi, me, mv), "chosen": min(bic, key=bic.get),
            "fit_class": {"x": cf.result.values.tolist(), "names": list(cf.result.names),
                          "chi2_fitted_sky": cf.passes[-1]["chi2_fitted_sky"],
                          "chi2_own_sky": cf.passes[-1]["chi2_own_sky"],
                          "note": "core.fit.imagefit.fit_class's joint fit on the same bins (chi2_fitted_sky) and "
                                  "on the bins made with its parameters' own sky factor (chi2_own_sky)"},
            "seconds": time.perf_counter() - t0}
        print(cf.name, {k_: round(v, 1) for k_, v in bic.items()}, "chosen", doc["classes"][cf.name]["chosen"],
              f"| fit_law hapke theta_bar {xh[-1]:.2f} deg chi2 {chi_h:.1f}; fit_class theta_bar "
              f"{cf.result.param('theta_bar_deg'):.2f} deg chi2 {cf.passes[-1]['chi2_fitted_sky']:.1f} "
              f"(own sky {cf.passes[-1]['chi2_own_sky']:.1f})", flush=True)
    return doc


def sky_passes_check(img, name="forest", passes=6, damping=0.5, damped_passes=10):
    """The alternating sky passes (fit_class's before its self-consistent sky factor; with
    SELF_CONSISTENT_SKY False still; docs/imagery.md section 2) on one default stratum, after the path radiance
    refinement as the command does it (one shape): per pass of a run of `passes` (and of a run whose sky
    factor is damped, q <- (1 - damping) q + damping q_own after the first pass), the joint theta_bar, xi and
    the chi2 of that pass's parameters on the data they were fitted to and on the data made with their own
    sky factor (core.fit.imagefit.class_chi2); then the objective whose sky factor is the fitted material's
    own minimised directly (scipy least_squares over w, xi, theta_bar, the sky table recomputed at every
    evaluation; b0 = 0, h = 0.1) from four starts."""
    import math
    from scipy.optimize import least_squares
    from ssmc_addon.core.fit import fitting, fit_model
    from ssmc_addon.core.fit import imagefit as F
    from ssmc_addon.core.fit.measurements import from_arrays
    from ssmc_addon.core.physics.geometry import geometry_from_angles
    from ssmc_addon.core.physics.hapke import evaluate
    from ssmc_addon.core.physics.params import HapkeParams
    areas = F.threshold_strata(img)
    img2, _, _, _, _ = F.learn_with_path_radiance(img, areas, skip_unfittable=True, shape_per_band=False)
    lit = F.sunlit(img2, areas.classes[name])
    i, e, psi = (np.asarray(a, np.float64).reshape(-1)[lit] for a in (img2.incidence_deg, img2.emission_deg,
                                                                       img2.azimuth_deg))
    mu, nb, names = np.cos(np.radians(e)), len(img2.bands), tuple(img2.bands.names)
    st = fit_model.FitSettings(h_function=img2.h_function, **F.IMAGE_FIT_SETTINGS)

    def bins(q):
        reff = F.observed_reff(img2, lit, q)
        ok = np.all(np.isfinite(reff), 1) & np.all(reff >= 0, 1)
        return F.bin_geometries(i[ok], e[ok], psi[ok], reff[ok])

    def run(n, alpha):
        q, out = np.median(F.lambert_rho(img2, lit), axis=0) / math.pi, []
        for k in range(n):
            mi, me, mp, mv, sig, _, _ = bins(q)
            r = fitting.fit(from_arrays(mi, me, mp, mv, bands=names, wavelength_um=[float("nan")] * nb, sigma=sig), st)
            p = F._params_of(r)
            qo = F._sky_q(img2, p, mu)
            out.append({"pass": k + 1, "theta_bar_deg": p.theta_bar_deg, "xi": r.param("xi"),
                        "w": np.asarray(p.w).tolist(), "chi2_fitted_sky": F.class_chi2(img2, lit, p, q),
                        "chi2_own_sky": F.class_chi2(img2, lit, p, qo)})
            print(f"{name} {'damped ' if alpha < 1 else ''}pass {k + 1}: theta_bar {p.theta_bar_deg:.2f} deg, xi "
                  f"{r.param('xi'):+.3f}, chi2 {out[-1]['chi2_fitted_sky']:.1f} (own sky {out[-1]['chi2_own_sky']:.1f})",
                  flush=True)
            q = qo if (k == 0 or alpha >= 1) else (1 - alpha) * q + alpha * qo
        return out

    def par(x):
        return HapkeParams(w=np.asarray(x[:nb]), h=0.1, b0=np.zeros(nb), xi=float(x[nb]), theta_bar_deg=float(x[nb + 1]))

    def resid(x):
        p = par(x)
        mi, me, mp, mv, sig, _, _ = bins(F._sky_q(img2, p, mu))
        m = np.asarray(evaluate(p, geometry_from_angles(mi, me, mp), h_function=img2.h_function,
                                quantity="reff").total).reshape(mv.shape)
        return ((m - mv) / sig).ravel()
    doc = {"class": name, "path_radiance_w_m2_sr_um": np.asarray(img2.path_radiance).tolist(),
           "passes": run(passes, 1.0), "damping": damping, "damped": run(damped_passes, damping), "direct": []}
    first = doc["passes"]
    starts = [(first[0]["w"], first[0]["xi"], first[0]["theta_bar_deg"]), (first[1]["w"], first[1]["xi"], 17.6),
              (first[1]["w"], -0.33, 20.0), (first[1]["w"], -0.65, 20.0)]
    for w0, xi0, t0 in starts:
        w0c, c0 = time.perf_counter(), time.process_time()
        r = least_squares(resid, np.r_[w0, xi0, t0], bounds=([0.0] * nb + [-0.95, 0.0], [0.999] * nb + [0.95, 45.0]),
                          x_scale="jac")
        doc["direct"].append({"start_xi": xi0, "start_theta_bar_deg": t0, "theta_bar_deg": float(r.x[-1]),
                              "xi": float(r.x[-2]), "w": r.x[:nb].tolist(), "chi2": float(2 * r.cost),
                              "nfev": int(r.nfev), "wall_s": time.perf_counter() - w0c, "cpu_s": time.process_time() - c0})
        print(f"{name} direct from theta_bar {t0:.1f}, xi {xi0:+.2f}: theta_bar {r.x[-1]:.2f} deg, xi {r.x[-2]:+.3f}, "
              f"chi2 {2 * r.cost:.1f} ({doc['direct'][-1]['wall_s']:.0f} s wall)", flush=True)
    return doc


def canopy_markdown(doc) -> str:
    """canopy_law_check as markdown: per class and law the chi-square per band on the training bins, the
    total, BIC, roughness and the exponents a, b (data's beside)."""
    names = doc["bands"]
    lines = ["| class | law | chi2 per band (" + ", ".join(names) + ") | chi2 | BIC | theta_bar (deg) | xi | a | b |",
             "|---|---|---|---|---|---|---|---|---|"]
    for k, d in doc["classes"].items():
        for law in ("hapke", "canopy"):
            t = d[law]
            lines.append(f"| {k} ({d['bins']} bins) | {law}{' (chosen)' if d['chosen'] == law else ''} | "
                         + ", ".join(f"{x:.0f}" for x in t["chi2_per_band"]) + f" | {t['chi2']:.0f} | {t['bic']:.0f} | "
                         f"{t['x'][-1]:.1f} | {t['x'][-2]:+.3f} | " + ", ".join(f"{a:.3f}" for a, _ in t["exponents_a_b"])
                         + " | " + ", ".join(f"{b:+.3f}" for _, b in t["exponents_a_b"]) + " |")
        lines.append(f"| {k} | data | | | | | | " + ", ".join(f"{a:.3f}" for a, _ in d["data_exponents_a_b"]) + " | "
                     + ", ".join(f"{b:+.3f}" for _, b in d["data_exponents_a_b"]) + " |")
    return "\n".join(lines)


def synthetic_class(img, n=(220, 240), seed=1):
    """50,000+ facets of random slope (0-35 deg) and aspect under the scene's sun, nadir view, with the
    scene's bands and atmosphere; radiance of a known Hapke material (w, xi -0.3, theta_bar 20 deg)
    with 3 % multiplicative scatter."""
    import math
    from ssmc_addon.core.classification import classify as C
    from ssmc_addon.core.files.outputs import geometry_layers
    from ssmc_addon.core.physics.params import HapkeParams
    rng = np.random.default_rng(seed)
    slope = np.radians(rng.uniform(0, 35, n))
    asp = rng.uniform(0, 2 * np.pi, n)
    nrm = np.stack([np.sin(slope) * np.sin(asp), np.sin(slope) * np.cos(asp), np.cos(slope)], -1)
    s = np.asarray(img.meta["geometry"]["to_sun"])
    g = geometry_layers(nrm, np.zeros(n + (3,)), s, to_view=np.array([0.0, 0.0, 1.0]))
    i = g["geometry.incidence_deg"]
    syn = C.Image(radiance=np.zeros(n + (len(img.bands),)), incidence_deg=i, emission_deg=g["geometry.emission_deg"],
                  azimuth_deg=g["geometry.azimuth_deg"], sun_visibility=np.ones(n), sky_view=(1 + np.cos(slope)) / 2,
                  valid=i < 85, bands=img.bands, direct=img.direct, sky=img.sky, transmittance=img.transmittance,
                  path_radiance=img.path_radiance, noise=None, sun_zenith_deg=img.sun_zenith_deg)
    p = HapkeParams(w=[0.07, 0.12, 0.09, 0.7, 0.36, 0.17], h=0.1, b0=0.0, xi=-0.3, theta_bar_deg=20.0)
    cand = C.Candidates(codes=[1], params={1: p})
    m = C.predict_hapke(syn, cand, np.arange(i.size), C._sky_tables(cand, "exact"))[:, 0, :]
    syn.radiance = ((m - img.path_radiance) * (1 + 0.03 * rng.standard_normal(m.shape))
                    + img.path_radiance).reshape(syn.radiance.shape)
    return syn


def markdown(doc) -> str:
    names = doc["meta"]["bands"]
    lines = []
    for sname, rows in doc["table"].items():
        lines.append(f"\n{sname}, {next(iter(rows.values()))['pixels']:,} px: correlation with cos(i) / "
                     "coefficient of variation per band, seconds\n")
        lines.append("| method | " + " | ".join(names) + " | s |")
        lines.append("|---|" + "---|" * (len(names) + 1))
        for k, r in rows.items():
            cells = [f"{c:+.3f} / {v:.3f}" for c, v in zip(r["corr_cos_i"], r["cv"])]
            lines.append(f"| {k} | " + " | ".join(cells) + f" | {r['seconds']:.2f} |")
    return "\n".join(lines)


if __name__ == "__main__":
    main()
