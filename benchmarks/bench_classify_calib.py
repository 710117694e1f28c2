"""Issue #25 item 22: calibration of the classifier's confidence at mixed pixels, before and after
the mixture model, on the ridged scenes of tests/core/test_classify_calibration.py (sub-pixel class
edges, oblique view, 10 bands, 16 candidates), at SNR 100 and 20; strict and group-lenient
accuracy, the two baselines (flat Lambertian, spectral angle mapper) by terrain slope class; speed
with and without mixtures.

    python benchmarks/bench_classify_calib.py [--seeds 20251225 7310] [--speed-side 128]

Per case: accuracy (lenient / strict) over the pixels with a majority class, the reliability of
the confidence over all and over boundary pixels (footprint with more than one class): per bin the
pixels, mean confidence, accuracy; the largest |gap| over bins with >= 20 pixels; the boundary
pixels with confidence >= 0.999 and how many are right. Writes
benchmarks/results/bench_classify_calib.json with the command that made it.
"""
from __future__ import annotations

import argparse
from benchlib import write_results  # results JSON with commit, command and machine (benchlib)
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from ssmc_addon.core.classification import classify as C  # noqa: E402
from tests.core import test_classify_calibration as T  # noqa: E402


def _rel(conf, right, sel):
    rows, gap = [], 0.0
    for k, (lo, hi) in enumerate(zip(T.BINS[:-1], T.BINS[1:])):
        s = sel & (conf >= lo) & ((conf <= hi) if k == len(T.BINS) - 2 else (conf < hi))
        n = int(s.sum())
        if n:
            mc, acc = float(conf[s].mean()), float(right[s].mean())
            rows.append({"bin": [lo, hi], "pixels": n, "mean_confidence": round(mc, 4), "accuracy": round(acc, 4)})
            if n >= 20:
                gap = max(gap, abs(acc - mc))
    return rows, round(gap, 4)


def case(scene, snr, mixtures):
    img, frac, truth, majority, cands, tables, _clean = scene
    img = T._noisy(scene, snr)
    t = time.perf_counter()
    r = C.classify(img, cands, tables=tables, mixtures=mixtures)
    sec = time.perf_counter() - t
    right = T._right(r, truth)
    use = img.valid & majority
    bnd = use & (frac.max(-1) < 1.0)
    conf = np.asarray(r.confidence, float)
    rel_all, gap_all = _rel(conf, right, use)
    rel_b, gap_b = _rel(conf, right, bnd)
    top = bnd & (conf >= 0.999)
    rep = C.accuracy_report(img, r, np.where(use, truth, C.NODATA))
    fails, _rows = T._calibration_failures(r, img, frac, truth, majority)
    return {"calibration_check_failures": [list(f) for f in fails],"snr": snr, "mixtures": mixtures, "seconds": round(sec, 3), "groups": r.groups,
            "pixels": int(use.sum()), "boundary_pixels": int(bnd.sum()),
            "lenient": round(rep["all"]["overall_accuracy"], 4), "strict": round(rep["all"]["strict_accuracy"], 4),
            "mixture_prior": None if r.priors is None else round(r.priors["mixture"], 4),
            "max_gap_all": gap_all, "max_gap_boundary": gap_b,
            "boundary_conf_ge_0999": {"pixels": int(top.sum()), "right": int(right[top].sum())},
            "reliability_all": rel_all, "reliability_boundary": rel_b}


def baselines(scene, snr):
    img, frac, truth, majority, cands, tables, _clean = scene
    img = T._noisy(scene, snr)
    tr = np.where(img.valid & majority, truth, C.NODATA)
    out = {}
    for name, r in (("hapke", C.classify(img, cands, tables=tables)),
                    ("lambert", C.classify(img, cands, method="lambert")),
                    ("sam", C.classify_sam(img, cands, tables=tables))):
        rep = C.accuracy_report(img, r, tr)
        out[name] = {k: {"pixels": v["pixels"], "lenient": round(v["overall_accuracy"], 4) if v["pixels"] else None,
                         "strict": round(v["strict_accuracy"], 4) if v["pixels"] else None} for k, v in rep.items()}
    return out


def speed(side):
    """Pixels per second with and without mixtures (groups and priors decided before the clock),
    the EM priors' time, SAM: a side x side image of the forward model at random geometries (the
    speed image of tests.core.test_classify_core.make_image), 10 bands x 16 candidates, SNR 100."""
    from ssmc_addon.core.sensing import noise
    from ssmc_addon.core.materials.library import load_library
    from tests.core.test_classify_core import fill, make_image
    img = make_image(n=(side, side), seed=3)
    cands, _ = C.candidates_from_library(load_library(), img.bands)
    tables = C._sky_tables(cands, img.h_function)
    truth = np.asarray(cands.codes)[np.random.default_rng(1).integers(0, len(cands.codes), img.shape)]
    fill(img, cands, truth)
    img.radiance = noise.apply(img.radiance, noise.model_for({"enabled": True, "snr": 100.0}, img.bands, img.direct))
    t = time.perf_counter()
    pr = C.decide_priors(img, cands, snr=100.0, tables=tables)
    t_em = time.perf_counter() - t
    g = C.decide_groups(img, cands, snr=100.0, tables=tables)
    out = {"pixels": int(img.valid.sum()), "candidates": len(cands.codes), "bands": len(img.bands),
           "em_seconds": round(t_em, 3), "em_iterations": pr["iterations"]}
    for mix in (False, True):
        t = time.perf_counter()
        C.classify(img, cands, snr=100.0, tables=tables, groups=g, priors=pr, mixtures=mix)
        out[f"px_per_s_mixtures_{mix}"] = round(img.valid.sum() / (time.perf_counter() - t))
    t = time.perf_counter()
    C.classify_sam(img, cands, tables=tables)
    out["px_per_s_sam"] = round(img.valid.sum() / (time.perf_counter() - t))
    out["load_average"] = [round(x, 2) for x in __import__("os").getloadavg()]
    return out


def _cost_one(img, cands, tables, snr, mixtures):
    """(seconds, peak MiB) of one whole classify call (groups and priors included): the time without
    tracing, then the peak of the traced allocations (tracemalloc: numpy's buffers included) of a
    second, identical call."""
    import tracemalloc
    t = time.perf_counter()
    C.classify(img, cands, snr=snr, tables=tables, mixtures=mixtures)
    sec = time.perf_counter() - t
    tracemalloc.start()
    C.classify(img, cands, snr=snr, tables=tables, mixtures=mixtures)
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    return round(sec, 3), round(peak / 2 ** 20, 1)


def cost(demo_exr, n_cands=(4, 8, 16), n_cands_scene=(4, 8, 16, 32)):
    """Time and peak traced memory of classify with mixtures off and on, side by side: the first
    calibration scene (SNR 100, noise seed 1100; n_cands_scene) and the demo render `demo_exr`
    (`./ssmc demo`; it has no noise model: --snr 100; n_cands), with the first n of the 16 library
    candidates (the pairs grow as n (n - 1) / 2); beyond 16 the library's entries again under codes
    20000 + code (same parameters: the memory and work of n candidates, not their accuracy)."""
    from ssmc_addon.core.materials.library import load_library
    lib = load_library()
    out = []
    cases = [("calibration scene 20251225", None)]
    if demo_exr:
        cases.append(("demo (" + str(demo_exr) + ")", demo_exr))
    for name, path in cases:
        if path is None:
            img, frac, truth, majority = T.ridged_scene(20251225)
            cands_all, _ = C.candidates_from_library(lib, img.bands)
            tables = C._sky_tables(cands_all, img.h_function)
            m = C.predict_hapke(img, cands_all, np.arange(truth.size), tables)
            cols = [cands_all.codes.index(c) for c in T.SCENE_CODES]
            clean = np.einsum("pk,pkb->pb", frac.reshape(-1, len(T.SCENE_CODES)), m[:, cols]).reshape(img.radiance.shape)
            img = T._noisy((img, frac, truth, majority, cands_all, tables, clean), 100.0)
            snr = None
        else:
            img = C.read_render(path)
            cands_all, _ = C.candidates_from_library(lib, img.bands)
            snr = 100.0
        for n in (n_cands_scene if path is None else n_cands):
            pool = dict(cands_all.params)
            pool.update({20000 + c: p for c, p in cands_all.params.items()})
            codes = sorted(pool)[:n] if n > len(cands_all.codes) else cands_all.codes[:n]
            cands = C.Candidates(codes=codes, params={c: pool[c] for c in codes})
            tables = C._sky_tables(cands, img.h_function) if np.any(img.sky > 0) else None
            row = {"image": name, "valid_px": int(img.valid.sum()), "bands": len(img.bands), "candidates": n,
                   "pairs": n * (n - 1) // 2}
            for mix in (False, True):
                sec, mib = _cost_one(img, cands, tables, snr, mix)
                row[f"seconds_mixtures_{mix}"], row[f"peak_mib_mixtures_{mix}"] = sec, mib
            out.append(row)
            print("cost:", row, flush=True)
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[20251225, 7310])
    ap.add_argument("--speed-side", type=int, default=128, help="side (px) of the speed image; 0: no speed run")
    ap.add_argument("--cost-only", action="store_true", help="only the time / peak memory table (cost)")
    ap.add_argument("--demo", default=None, metavar="EXR",
                    help="the demo render's radiance.exr (./ssmc demo --out DIR) for the cost table")
    args = ap.parse_args(argv)
    res = {"command": "python benchmarks/bench_classify_calib.py " + " ".join(sys.argv[1:]), "scenes": []}
    if args.cost_only:
        res["cost"] = cost(args.demo)
        res["load_average"] = [round(x, 2) for x in __import__("os").getloadavg()]
        write_results(ROOT / "benchmarks" / "results" / "bench_classify_calib_cost.json", res)
        return
    for seed in args.seeds:
        img, frac, truth, majority = T.ridged_scene(seed)
        from ssmc_addon.core.materials.library import load_library
        cands, _ = C.candidates_from_library(load_library(), img.bands)
        tables = C._sky_tables(cands, img.h_function)
        m = C.predict_hapke(img, cands, np.arange(truth.size), tables)
        cols = [cands.codes.index(c) for c in T.SCENE_CODES]
        clean = np.einsum("pk,pkb->pb", frac.reshape(-1, len(T.SCENE_CODES)), m[:, cols]).reshape(img.radiance.shape)
        scene = (img, frac, truth, majority, cands, tables, clean)
        entry = {"seed": seed, "valid_px": int(img.valid.sum()), "cases": [], "baselines": {}}
        for snr in (100.0, 20.0):
            for mix in (False, True):
                c = case(scene, snr, mix)
                entry["cases"].append(c)
                print(f"seed {seed} SNR {snr:g} mixtures {mix}: lenient {c['lenient']:.3f} strict {c['strict']:.3f} "
                      f"max gap all {c['max_gap_all']:.3f} boundary {c['max_gap_boundary']:.3f}; boundary conf>=0.999 "
                      f"{c['boundary_conf_ge_0999']['right']}/{c['boundary_conf_ge_0999']['pixels']} right; "
                      f"test check failures {len(c['calibration_check_failures'])}; "
                      f"{c['seconds']:.2f} s", flush=True)
            entry["baselines"][str(snr)] = b = baselines(scene, snr)
            for name, v in b.items():
                print(f"   {name}: " + ", ".join(f"{k} {x['lenient']} / {x['strict']} ({x['pixels']} px)"
                                               for k, x in v.items() if x["pixels"]), flush=True)
        res["scenes"].append(entry)
    if args.speed_side:
        res["speed"] = sp = speed(args.speed_side)
        print("speed:", sp, flush=True)
    out = ROOT / "benchmarks" / "results" / "bench_classify_calib.json"
    write_results(out, res)
    print("wrote", out)


if __name__ == "__main__":
    main()
