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

Writes benchmarks/results/bench_imagery.json (benchlib.write_results: commit, command, machine)
and prints the markdown table of docs/imagery.md.
Run: python benchmarks/bench_imagery.py [--repeats N]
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
    a = ap.parse_args(argv)
    from ssmc_addon.core.classification import classify as C
    from ssmc_addon.core.classification import goodness as G
    from ssmc_addon.core.fit import imagefit as F
    from ssmc_addon.core.sensing import topocorr as T
    from ssmc_addon.core.sensing.imagery import read_landsat_l1

    # as the imagery command reads it: the sun at the DEM's centre, the DEM co-registered to the image
    img, t_read, _ = _timed(lambda: read_landsat_l1(SCENE, SCENE / "srtm_dem.tif", coregister=True, sun="dem_centre"))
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
    areas = F.threshold_strata(img)
    (img2, fits, entries, skipped, lp), t_learn, _ = _timed(lambda: F.learn_with_path_radiance(img, areas,
                                                                                               skip_unfittable=True))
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
