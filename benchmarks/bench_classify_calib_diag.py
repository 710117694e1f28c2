"""Issue #25 item 22, the diagnosis: which change to the mixture model, if any, the calibration of
the classifier's confidence at mixed pixels needs, on the ridged scenes of
tests/core/test_classify_calibration.py, over many noise seeds. Each variant is scored by two
checks: "truth-boundary" (the first version of the test: both Poisson-binomial tails at 1e-3 per
confidence bin over all pixels and inside the pixels whose footprint truly holds two classes) and
"data" (the test's check, tests/core/test_classify_calibration._calibration_failures: data-defined
subsets both ways and the boundary pixels' one-sided bound, here at --alpha per tail test).

    python benchmarks/bench_classify_calib_diag.py [--variants em quadrature oracle dirichlet1
        abundance cv pure] [--scenes 20251225 7310] [--noise-seeds 1100 2000 ...] [--snr 100 20]
        [--alpha 1e-3]

Variants (none is in core.classification.classify; they are the alternatives tried and left):
- em: core.classification.classify as it is (Laplace evidence, EM priors with one pixel of equal priors);
- quadrature: the mixture evidence by Gauss-Legendre quadrature in a (QUAD_NODES nodes over
  +-QUAD_WINDOW sigma_a of the Laplace peak within each half, the noise variance at each node's
  mixture radiance; the Laplace value where the window misses a half);
- oracle: the priors from the truth (each pixel's pure class, or its two largest classes' pair);
- dirichlet1: EM with a uniform Dirichlet(1) per hypothesis (Laplace's rule of succession);
- abundance: EM with a Dirichlet of strength (hypotheses) pixels towards the abundance model
  (pure pi_c, pair rho pi_i pi_j / sum);
- cv: EM with a Dirichlet alpha per hypothesis chosen from CV_GRID by 2-fold (even / odd sample
  pixel) held-out likelihood;
- pure: the pure-candidate classifier (mixtures=False).
Writes benchmarks/results/bench_classify_calib_diag.json with the command that made it.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchlib import write_results  # noqa: E402  (results JSON with commit, command and machine)

from ssmc_addon.core.classification import classify as C  # noqa: E402
from ssmc_addon.core.sensing import noise  # noqa: E402
from ssmc_addon.core.materials.library import load_library  # noqa: E402
from tests.core import test_classify_calibration as T  # noqa: E402

QUAD_NODES = 24
QUAD_WINDOW = 8.0
CV_GRID = (1e-3, 1e-2, 0.03, 0.1, 0.3, 1.0, 3.0)
VARIANTS = ("em", "quadrature", "oracle", "dirichlet1", "abundance", "cv", "pure")


def quadrature_evidence(img, y, m, snr=None):
    """mixture_log_evidence's (pairs, log evidence) by Gauss-Legendre quadrature (module doc)."""
    pairs, lap = _LAPLACE(img, y, m, snr)
    n, nc, nb = m.shape
    xg, wg = np.polynomial.legendre.leggauss(QUAD_NODES)
    vy = C._noise_variance(img, np.maximum(y, 0.0), snr)[:, None, :]
    out = []
    for i in range(nc - 1):
        mj = m[:, i + 1:, :]
        d = m[:, i:i + 1, :] - mj
        r = y[:, None, :] - mj
        with np.errstate(divide="ignore", invalid="ignore"):
            a1 = np.nan_to_num(np.clip(np.sum(r * d / vy, -1) / np.sum(d * d / vy, -1), 0.0, 1.0), nan=0.5)
        vv = C._noise_variance(img, mj + a1[..., None] * d, snr)
        S = np.sum(d * d / vv, -1)
        Ss = np.where(S < 1e-12, 1.0, S)
        au, s = np.sum(r * d / vv, -1) / Ss, 1.0 / np.sqrt(Ss)
        halves = []
        for lo, hi in ((0.5, 1.0), (0.0, 0.5)):
            a0, a9 = np.clip(au - QUAD_WINDOW * s, lo, hi), np.clip(au + QUAD_WINDOW * s, lo, hi)
            A = 0.5 * (a0 + a9)[..., None] + 0.5 * (a9 - a0)[..., None] * xg
            mm = mj[:, :, None, :] + A[..., None] * d[:, :, None, :]
            v = C._noise_variance(img, mm, snr)
            q = 0.5 * np.sum((y[:, None, None, :] - mm) ** 2 / v + np.log(v), -1)
            qm = q.min(-1, keepdims=True)
            with np.errstate(divide="ignore"):
                halves.append(np.log(np.sum(wg * np.exp(-(q - qm)), -1) * 0.5 * (a9 - a0)) - qm[..., 0])
        out.append(np.stack(halves, -1))
    ev = np.concatenate(out, axis=1)
    return pairs, np.where(np.isfinite(ev), ev, lap)


_LAPLACE = C.mixture_log_evidence


def _em(L, w0, pseudo):
    """EM of the hypothesis priors; pseudo(w) -> the Dirichlet pseudo counts (H,) at w."""
    n = L.shape[0]
    w = w0.copy()
    for _ in range(C.PRIOR_EM_ITER):
        R = w * (L.T @ (1.0 / (L @ w)))
        a = pseudo(w)
        new = (R + a) / (n + a.sum())
        done = np.max(np.abs(new - w)) < C.PRIOR_EM_TOL
        w = new
        if done:
            break
    return w


def alternative_priors(variant, img, cands, snr, frac, tables):
    """The priors dict of `variant` (module doc) for classify(priors=...)."""
    nc = len(cands.codes)
    if variant == "oracle":
        pairs = [(i, j) for i in range(nc - 1) for j in range(i + 1, nc)]
        cols = [cands.codes.index(c) for c in T.SCENE_CODES]
        pc, pp = np.full(nc, 1e-6), np.full(len(pairs), 1e-6)
        for f in frac.reshape(-1, frac.shape[-1])[img.valid.reshape(-1)]:
            o = np.argsort(-f)
            if f[o[0]] == 1.0:
                pc[cols[o[0]]] += 1
            else:
                pp[pairs.index(tuple(sorted((cols[o[0]], cols[o[1]]))))] += 1
        tot = pc.sum() + pp.sum()
        return {"pure": (pc / tot).tolist(), "pairs": (pp / tot).tolist(), "mixture": float(pp.sum() / tot)}
    s, ms, var = C._sample_model(img, cands, snr=snr, tables=tables)
    y = img.radiance.reshape(-1, len(img.bands))[s].astype(np.float64)
    q = C.nll(y, ms, var)
    pairs, ev = C.mixture_log_evidence(img, y, ms, snr)
    ll = np.concatenate([-q, np.logaddexp(ev[..., 0], ev[..., 1])], axis=1)
    L = np.exp(ll - ll.max(axis=1, keepdims=True))
    eq = C.equal_priors(nc)
    w0 = np.asarray(eq["pure"] + eq["pairs"])
    H = w0.size
    if variant == "dirichlet1":
        w = _em(L, w0, lambda w: np.ones(H))
    elif variant == "abundance":
        def pseudo(w):
            pure = w[:nc] / w[:nc].sum()
            prod = pure[pairs[:, 0]] * pure[pairs[:, 1]]
            rho = w[nc:].sum()
            return H * np.concatenate([(1 - rho) * pure, rho * prod / prod.sum()])
        w = _em(L, w0, pseudo)
    elif variant == "cv":
        folds = [np.arange(L.shape[0]) % 2 == k for k in (0, 1)]
        score = [sum(np.sum(np.log(L[folds[1 - k]] @ _em(L[folds[k]], w0, lambda w, a=a: np.full(H, a))))
                     for k in (0, 1)) for a in CV_GRID]
        a = CV_GRID[int(np.argmax(score))]
        w = _em(L, w0, lambda w: np.full(H, a))
    else:
        raise ValueError(variant)
    return {"pure": w[:nc].tolist(), "pairs": w[nc:].tolist(), "mixture": float(w[nc:].sum())}


def truth_boundary_failures(r, img, frac, truth, majority, alpha=1e-3):
    """The first version of the test's check: both tails over all pixels and the true boundary pixels."""
    right = T._right(r, truth)
    conf = np.asarray(r.confidence, float)
    use = img.valid & majority & (r.label != C.NODATA)
    fails, _rows = T._bin_failures(conf, right, {"all": use}, None, alpha)
    fb, _rows = T._bin_failures(conf, right, {"boundary": use & (frac.max(-1) < 1.0)}, None, alpha)
    return fails + fb


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=VARIANTS)
    ap.add_argument("--scenes", type=int, nargs="+", default=[20251225, 7310])
    ap.add_argument("--noise-seeds", type=int, nargs="+", default=[1100, 2000, 3000, 4000, 5000])
    ap.add_argument("--snr", type=float, nargs="+", default=[100.0, 20.0])
    ap.add_argument("--alpha", type=float, default=1e-3, help="per tail test of the data check")
    args = ap.parse_args(argv)
    res = {"command": "python benchmarks/bench_classify_calib_diag.py " + " ".join(sys.argv[1:]), "cases": [],
           "summary": {}}
    lib = load_library()
    for sc in args.scenes:
        img, frac, truth, majority = T.ridged_scene(sc)
        cands, _ = C.candidates_from_library(lib, img.bands)
        tables = C._sky_tables(cands, img.h_function)
        m = C.predict_hapke(img, cands, np.arange(truth.size), tables)
        cols = [cands.codes.index(c) for c in T.SCENE_CODES]
        clean = np.einsum("pk,pkb->pb", frac.reshape(-1, len(cols)), m[:, cols]).reshape(img.radiance.shape)
        scene = (img, frac, truth, majority, cands, tables, clean)
        for snr in args.snr:
            for ns in args.noise_seeds:
                im = T._noisy(scene, snr, ns)
                for v in args.variants:
                    t = time.perf_counter()
                    try:
                        if v == "quadrature":
                            C.mixture_log_evidence = quadrature_evidence
                        pri = alternative_priors(v, im, cands, None, frac, tables) if v in (
                            "oracle", "dirichlet1", "abundance", "cv") else None
                        r = C.classify(im, cands, tables=tables, priors=pri, mixtures=(v != "pure"))
                    finally:
                        C.mixture_log_evidence = _LAPLACE
                    sec = time.perf_counter() - t
                    old = truth_boundary_failures(r, im, frac, truth, majority)
                    new, _rows = T._calibration_failures(r, im, frac, truth, majority, args.alpha)
                    row = {"scene": sc, "snr": snr, "noise_seed": ns, "variant": v, "seconds": round(sec, 2),
                           "truth_boundary_failures": [list(f) for f in old], "data_failures": [list(f) for f in new]}
                    res["cases"].append(row)
                    sm = res["summary"].setdefault(v, {"cases": 0, "truth_boundary_failed": 0, "data_failed": 0})
                    sm["cases"] += 1
                    sm["truth_boundary_failed"] += bool(old)
                    sm["data_failed"] += bool(new)
                    print(f"{sc} SNR {snr:g} noise {ns} {v}: truth-boundary {len(old)} failed, data {len(new)} "
                          f"failed ({sec:.1f} s)", flush=True)
    for v, sm in res["summary"].items():
        print(f"{v}: cases {sm['cases']}, failing the truth-boundary check {sm['truth_boundary_failed']}, "
              f"the data check {sm['data_failed']}")
    out = ROOT / "benchmarks" / "results" / "bench_classify_calib_diag.json"
    write_results(out, res)
    print("wrote", out)


if __name__ == "__main__":
    main()
