"""bench_fit: time of a full fit (8 Latin-hypercube starts, best kept, uncertainties and diagnostics)
for 39 geometries x 8 bands (the real goniometer file) and 1000 geometries x 8 bands (synthetic),
per H-function, with and without fitted roughness; and, side by side in one run (alternating
order, median of repeats): the grouped finite-difference Jacobian against scipy's dense
'2-point', and the trust-region solver 'auto' (LSMR above 2000 residuals) against 'exact' (SVD).

Writes benchmarks/results/bench_fit.{json,png} with the command that made them.
Run: python benchmarks/bench_fit.py [--repeats N] [--quick]
"""
from __future__ import annotations

import argparse
import json
import platform
import statistics
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
OUT = ROOT / "benchmarks" / "results"
GONIO = ROOT.parent / "shared" / "data" / "gonio" / "BC03-01_run1_dry_i40_extract.csv"


def synthetic(n, nb=8, seed=7):
    from ssmc_addon.core.geometry import geometry_from_angles
    from ssmc_addon.core.hapke import evaluate
    from ssmc_addon.core.measurements import from_arrays
    from ssmc_addon.core.params import HapkeParams
    rng = np.random.default_rng(seed)
    i, e, psi = rng.uniform(0, 75, n), rng.uniform(0, 80, n), rng.uniform(0, 180, n)
    p = HapkeParams(w=np.linspace(0.3, 0.9, nb), b0=[0.8] * nb, h=0.08, xi=-0.2, theta_bar_deg=12.0)
    y = evaluate(p, geometry_from_angles(i, e, psi), quantity="reff").total
    sig = 0.01 * y
    return from_arrays(i, e, psi, y + sig * rng.standard_normal(y.shape), sigma=sig,
                       bands=tuple(f"{int(x)}nm" for x in np.linspace(450, 2200, nb)))


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--quick", action="store_true", help="1 repeat, fewer configurations")
    args = ap.parse_args()
    from ssmc_addon.core import fitting
    from ssmc_addon.core.measurements import read_measurements

    reps = 1 if args.quick else args.repeats
    datasets = {"39x8 (gonio BC03-01)": read_measurements(GONIO), "1000x8 (synthetic)": synthetic(1000)}
    configs = {
        "exact": dict(h_function="exact"),
        "exact, SVD solver": dict(h_function="exact", tr_solver="exact"),
        "exact, dense jac": dict(h_function="exact", jacobian="2-point"),
        "hapke2002": dict(h_function="hapke2002"),
        "hapke2002, dense jac": dict(h_function="hapke2002", jacobian="2-point"),
        "exact + theta-bar": dict(h_function="exact", fit_theta_bar=True),
    }
    if args.quick:
        configs.pop("exact + theta-bar")
    results = {}
    for dname, meas in datasets.items():
        times = {c: [] for c in configs}
        cpu = {}
        info = {}
        for rep in range(reps):
            order = list(configs) if rep % 2 == 0 else list(reversed(configs))
            for c in order:
                s = fitting.FitSettings(n_starts=8, **configs[c])
                t0, c0 = time.perf_counter(), time.process_time()
                r = fitting.fit(meas, s)
                times[c].append(time.perf_counter() - t0)
                cpu.setdefault(c, []).append(time.process_time() - c0)
                info[c] = {"model_calls": r.extra["model_calls"], "rmse": r.rmse,
                           "nfev_total": int(sum(st["nfev"] for st in r.starts)), "ok": r.ok}
        results[dname] = {}
        for c in configs:
            med = statistics.median(times[c])
            cmed = statistics.median(cpu[c])
            results[dname][c] = {"median_s": med, "all_s": times[c], "cpu_median_s": cmed,
                                 "cpu_all_s": cpu[c], **info[c]}
            print(f"{dname:22s} {c:22s} wall {med:7.3f} s  cpu {cmed:7.3f} s  "
                  f"({info[c]['model_calls']:5d} model calls, RMSE {info[c]['rmse']:.4g})", flush=True)
        R = results[dname]
        ratios = {"dense_jac_over_grouped_exactH": R["exact, dense jac"]["median_s"] / R["exact"]["median_s"],
                  "dense_jac_over_grouped_2002H": R["hapke2002, dense jac"]["median_s"] / R["hapke2002"]["median_s"],
                  "svd_over_auto_solver": R["exact, SVD solver"]["median_s"] / R["exact"]["median_s"]}
        results[dname]["ratios_wall"] = ratios
        for k, v in ratios.items():
            print(f"{dname:22s} {k}: {v:.2f}x", flush=True)
    cmd = "python benchmarks/bench_fit.py" + (" --quick" if args.quick else f" --repeats {reps}")
    meta = {"command": cmd, "repeats": reps, "n_starts": 8, "python": sys.version.split()[0],
            "numpy": np.__version__, "platform": platform.platform(), "machine": platform.machine(),
            "date_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
            "note": "wall time of fitting.fit (all starts + covariance + diagnostics); the machine is "
                    "shared, so compare ratios within one run"}
    OUT.mkdir(parents=True, exist_ok=True)
    (OUT / "bench_fit.json").write_text(json.dumps({"meta": meta, "results": results}, indent=1) + "\n")

    import matplotlib
    matplotlib.use("Agg")
    from matplotlib.figure import Figure
    fig = Figure(figsize=(9, 4.5), layout="constrained")
    ax = fig.subplots()
    names = list(configs)
    width = 0.8 / len(datasets)
    for k, dname in enumerate(datasets):
        vals = [results[dname][c]["median_s"] for c in names]
        bars = ax.bar([j + k * width for j in range(len(names))], vals, width, label=dname)
        ax.bar_label(bars, fmt="%.2f s", fontsize=7)
    ax.set_xticks([j + width * (len(datasets) - 1) / 2 for j in range(len(names))], names, fontsize=8)
    ax.set_ylabel("fit time, 8 starts (wall s, median)")
    ax.set_yscale("log")
    ax.set_title("SSMC fit time (geometries x bands)")
    ax.legend()
    fig.text(0.01, 0.005, cmd, fontsize=6)
    fig.savefig(OUT / "bench_fit.png", dpi=120)
    print(f"wrote {OUT / 'bench_fit.json'} and {OUT / 'bench_fit.png'}")


if __name__ == "__main__":
    main()
