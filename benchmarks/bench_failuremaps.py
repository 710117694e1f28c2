"""Failure maps (issue #14 item 2): where each approximation departs from its reference (core.render.failuremaps).

Charts: H approximations against exact Chandrasekhar H over (w, mu) with the 0.1 % / 1 % / 5 %
contours; Hapke 1984 roughness against a ray-marched Gaussian facet ensemble; the albedo r_h of Hapke 1984
roughness (w = 1) over (i, theta_bar) and of the specular
term over (i, s) for "paper" and "smith" masking (r_h > 1: energy not conserved); the lut
method's lookup error by min(mu0, mu); the DEM decimation error by slope; and the stability sweep
(NaN / Inf / negative counts) as a table. No Blender: numpy + matplotlib, ~10 s.

Usage: ./ssmc bench failuremaps   (or .venv/bin/python benchmarks/bench_failuremaps.py [--quick])
Writes benchmarks/results/bench_failuremaps.json and bench_failuremaps.png (+ the command line).
"""
from __future__ import annotations

from benchlib import write_png, write_results  # results JSON with commit, command and machine (benchlib)
import argparse
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
RESULTS = ROOT / "benchmarks" / "results"


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="coarser grids")
    ap.add_argument("--out", default=str(RESULTS))
    args = ap.parse_args(argv)
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from ssmc_addon.core.render import failuremaps as F
    t0 = time.perf_counter()
    n = 41 if args.quick else 101
    cmd = "python benchmarks/bench_failuremaps.py" + (" --quick" if args.quick else "")
    print("failure maps: H approximations", flush=True)
    hm = {m: F.h_map(m, n_w=n, n_mu=n) for m in ("hapke1981", "hapke2002")}
    print("failure maps: energy (roughness, specular masking)", flush=True)
    em = F.energy_map(quad=32 if args.quick else 48)
    print("failure maps: lut lookup, decimation, stability sweep", flush=True)
    lm = {h: F.lut_map(height=h) for h in (128, 256)}
    dm = F.decimation_map((2, 4))
    st = F.stability_table()
    print("failure maps: roughness against a brute-force facet ensemble", flush=True)
    rm = F.roughness_map((10.0, 20.0, 30.0), n=96 if args.quick else 128)
    fig, ax = plt.subplots(2, 5, figsize=(25, 9))
    a = ax[0, 4]
    labels = [f"i{g[0]:.0f} e{g[1]:.0f} psi{g[2]:.0f}" for g in F.ROUGH_GEOMS]
    for j, tb in enumerate((10.0, 20.0, 30.0)):
        dep = [r["departure"] for r in rm["rows"] if r["theta_bar_deg"] == tb]
        a.bar(np.arange(len(dep)) + 0.27 * (j - 1), dep, width=0.27, label=f"theta_bar {tb:.0f}")
    a.axhline(0.0, c="k", lw=0.8)
    a.set_xticks(range(len(labels)))
    a.set_xticklabels(labels, rotation=45, fontsize=6)
    a.set_ylabel("Hapke 1984 / brute force - 1")
    a.set_title(f"roughness: Hapke 1984 vs ray-marched Gaussian facets ({rm['grid']}^2)", fontsize=8)
    a.legend(fontsize=7)
    ax[1, 4].axis("off")
    for a, (m, d) in zip(ax[0, :2], hm.items()):
        rel = np.array(d["rel_error"])
        im = a.pcolormesh(d["mu"], d["w"], np.log10(np.maximum(rel, 1e-9)), shading="auto", cmap="viridis")
        a.contour(d["mu"], d["w"], rel, levels=list(F.H_THRESHOLDS), colors=["w", "orange", "r"], linewidths=1)
        a.set_xlabel("mu")
        a.set_ylabel("w")
        a.set_title(f"H {m} vs exact: log10 relative error (max {d['max']:.2%})\ncontours 0.1 %, 1 %, 5 %", fontsize=8)
        fig.colorbar(im, ax=a)
    a = ax[0, 2]
    im = a.pcolormesh(em["i_deg"], em["theta_bar_deg"], np.array(em["roughness_r_h"]), shading="auto", cmap="magma")
    a.set_xlabel("incidence i (deg)")
    a.set_ylabel("theta_bar (deg)")
    a.set_title(f"Hapke 1984 roughness, w = 1: albedo r_h (max {em['region']['roughness']['max_r_h']:.6f})", fontsize=8)
    fig.colorbar(im, ax=a)
    a = ax[0, 3]
    for k, ls in (("paper", "-"), ("smith", "--")):
        arr = np.array(em["specular_r_h"][k])
        for j, s in enumerate(em["s"]):
            a.semilogy(em["i_deg"], np.maximum(arr[j], 1e-12), ls, c=f"C{j}", lw=1,
                       label=f"s {s:.2g}" if k == "paper" else None)
    a.axhline(1.0, c="k", lw=0.8)
    a.set_xlabel("incidence i (deg)")
    a.set_ylabel("specular albedo r_h")
    a.set_title("specular term: paper masking (solid) vs Smith (dashed); > 1: energy not conserved", fontsize=8)
    a.legend(fontsize=6)
    a = ax[1, 0]
    for h, d in lm.items():
        mid = 0.5 * (np.array(d["mu_edges"][:-1]) + np.array(d["mu_edges"][1:]))
        a.loglog(mid, d["p99_per_bin"], "o-", label=f"table {h}: p99")
        a.loglog(mid, d["max_per_bin"], "x--", label=f"table {h}: max")
    a.set_xlabel("min(mu0, mu) of the normal")
    a.set_ylabel("relative error of the lookup (reflectance factor)")
    a.set_title("lut method: interpolation error towards the horizon", fontsize=8)
    a.legend(fontsize=7)
    a = ax[1, 1]
    d = lm[128]
    sc = a.scatter(d["u"][::5], d["v"][::5], c=np.log10(np.maximum(d["rel_error"][::5], 1e-8)), s=2, cmap="viridis")
    a.set_aspect("equal")
    a.set_title("lut 128: log10 error over the table's sphere map (u, v)", fontsize=8)
    fig.colorbar(sc, ax=a)
    a = ax[1, 2]
    mid = 0.5 * (np.array(dm["slope_edges_deg"][:-1]) + np.array(dm["slope_edges_deg"][1:]))
    for k in ("2", "4"):
        y = np.array([np.nan if v is None else v for v in dm["p99"][k]])
        a.semilogy(mid, y, "o-", label=f"{k}x posts: p99")
    a.set_xlabel("slope (deg)")
    a.set_ylabel("relative error of mu0 (Lambertian radiance)")
    a.set_title("DEM decimation against full resolution, by slope (synthetic hill)", fontsize=8)
    a.legend(fontsize=7)
    a = ax[1, 3]
    a.axis("off")
    bad = [r for r in st["rows"] if r["nan"] or r["inf"] or r["negative"]]
    lines = [f"stability sweep: {st['total']['evaluations']} evaluations",
             f"{len(st['geometries'])} grazing geometries x {len(st['rows'])} (parameter bound, H) rows",
             f"NaN {st['total']['nan']}, Inf {st['total']['inf']}, negative {st['total']['negative']}", ""]
    lines += [f"{r['param']} = {r['value']} ({r['h_function']}): Inf {r['inf']}" for r in bad[:12]]
    a.text(0, 1, "\n".join(lines), va="top", family="monospace", fontsize=7)
    fig.suptitle(cmd, fontsize=8)
    fig.tight_layout()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    write_png(out / "bench_failuremaps.png", fig, dpi=110)
    small = {"h": {m: {k: v for k, v in d.items() if k != "rel_error"} for m, d in hm.items()},
             "energy": {k: v for k, v in em.items()},
             "lut": {h: {k: v for k, v in d.items() if k not in ("u", "v", "rel_error", "min_mu")} for h, d in lm.items()},
             "decimation": dm, "stability": st, "roughness": rm, "command": cmd, "seconds": time.perf_counter() - t0}
    write_results(out / "bench_failuremaps.json", small)
    for m, d in hm.items():
        print(f"  H {m}: max {d['max']:.3%} at w {d['argmax']['w']:.2f} mu {d['argmax']['mu']:.2f}; "
              + ", ".join(f"> {float(t):.1%}: {v['fraction']:.1%} of (w, mu)" for t, v in d["region"].items()))
    for k, v in em["region"].items():
        print(f"  energy {k}: max r_h {v['max_r_h']:.4g}, violations {v['violations']}, "
              f"from i {v['i_min_violating_deg']}")
    for r in rm["rows"]:
        print(f"  roughness theta_bar {r['theta_bar_deg']:.0f} i {r['i']:.0f} e {r['e']:.0f} psi {r['psi']:.0f}: "
              f"Hapke {r['hapke']:.4f} brute force {r['brute_force']:.4f} ({r['departure']:+.1%})")
    for h, d in lm.items():
        print(f"  lut {h}: max {d['max']:.2e} (bake reports {d['reported_max']:.2e}); p99 per min(mu0, mu) bin "
              + ", ".join(f"{x:.1e}" for x in d["p99_per_bin"]))
    for k in ("2", "4"):
        print(f"  decimation {k}x: p99 by slope " + ", ".join("-" if v is None else f"{v:.1e}" for v in dm["p99"][k]))
    print(f"  stability: {st['total']}; non-zero rows: "
          + "; ".join(f"{r['param']}={r['value']} {r['h_function']} Inf {r['inf']}" for r in bad))
    print(f"failure maps: {time.perf_counter() - t0:.1f} s; wrote {out / 'bench_failuremaps.json'} and .png")
    return 0


if __name__ == "__main__":
    sys.exit(main())
