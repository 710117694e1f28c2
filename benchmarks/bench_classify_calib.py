"""Issue #25 item 22: calibration of the classifier's confidence at mixed pixels, before and after
the mixture model, on the ridged scenes of tests/core/test_classify_calibration.py (sub-pixel class
edges, oblique view, 10 bands, 16 candidates), at SNR 100 and 20; strict and group-lenient
accuracy, the two baselines (flat Lambertian, spectral angle mapper) by terrain slope class; speed
with and without mixtures.

    python benchmarks/bench_classify_calib.py [--seeds 20251225 7310] [--speed-px 4096]

Per case: accuracy (lenient / strict) over the pixels with a majority class, the reliability of
the confidence over all and over boundary pixels (footprint with more than one class): per bin the
pixels, mean confidence, accuracy; the largest |gap| over bins with >= 20 pixels; the boundary
pixels with confidence >= 0.999 and how many are right. Writes
benchmarks/results/bench_classify_calib.json with the command that made it.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from ssmc_addon.core import classify as C  # noqa: E402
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
    return {"snr": snr, "mixtures": mixtures, "seconds": round(sec, 3), "groups": r.groups,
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


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[20251225, 7310])
    args = ap.parse_args(argv)
    res = {"command": "python benchmarks/bench_classify_calib.py " + " ".join(sys.argv[1:]), "scenes": []}
    for seed in args.seeds:
        img, frac, truth, majority = T.ridged_scene(seed)
        from ssmc_addon.core.library import load_library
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
                      f"{c['seconds']:.2f} s", flush=True)
            entry["baselines"][str(snr)] = b = baselines(scene, snr)
            for name, v in b.items():
                print(f"   {name}: " + ", ".join(f"{k} {x['lenient']} / {x['strict']} ({x['pixels']} px)"
                                               for k, x in v.items() if x["pixels"]), flush=True)
        res["scenes"].append(entry)
    out = ROOT / "benchmarks" / "results" / "bench_classify_calib.json"
    out.write_text(json.dumps(res, indent=1) + "\n")
    print("wrote", out)


if __name__ == "__main__":
    main()
