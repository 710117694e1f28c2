"""bench_imagery: issue #28 on the real Landsat 5 TM scene (../shared/data/landsat5_tm_224063).

1. Fit time of one class of 50,000 sunlit pixels x 6 bands (the forest stratum of the scene,
   NDVI > 0.8; core.fit.imagefit.fit_class with its default settings: 2 sky passes, 3 starts, w and
   theta_bar per band after the joint fit), the median and minimum of --repeats runs, wall and CPU
   seconds (target: < 30 s on the 2-core machine), and one run with one shape for all bands;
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

Writes benchmarks/results/bench_imagery.json (benchlib.write_results: commit, command, machine)
and prints the markdown table of docs/imagery.md.
Run: python benchmarks/bench_imagery.py [--repeats N] [--terrain-irradiance]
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
    fit = {"pixels": N_CLASS, "bands": len(names), "bins": fit_runs[0]["bins"], "runs": fit_runs,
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
