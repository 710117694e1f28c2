"""Physics core throughput: evaluate() on 10^6 geometries x 3 bands, each H-function, smooth and rough.

    python benchmarks/bench_physics.py [--n 1000000] [--repeats 5]      (or: ./ssmc bench physics)

Each configuration evaluates the full model (diffuse + opposition + Shepard specular with Smith
masking, quantity "r") of one 3-band material at n random geometries (i, e in [0, 89] deg,
psi in [0, 180] deg), `repeats` rounds side by side in one process (round-robin over the configurations, so
they share the machine load); median and best are reported as geometry-band evaluations per second. Also timed: the one-off exact-H table build, and H alone
(exact vs the approximations) on 3 x 10^6 cosines, and the peak traced memory of one evaluate
with and without chunking. Writes benchmarks/results/bench_physics.{json,png}
with the command that made them.
"""
from __future__ import annotations

from benchlib import median as _median, pyplot, write_png, write_results  # results JSON with commit, command and machine (benchlib)
import argparse
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from ssmc_addon.core.physics import hapke, hfunc  # noqa: E402
from ssmc_addon.core.physics.geometry import geometry_from_angles  # noqa: E402
from ssmc_addon.core.physics.params import HapkeParams  # noqa: E402

OUT = ROOT / "benchmarks" / "results"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=1_000_000, help="number of geometries (default 10^6)")
    ap.add_argument("--repeats", type=int, default=5, help="timed rounds over all configurations (default 5)")
    args = ap.parse_args()
    n, reps = args.n, args.repeats
    rng = np.random.default_rng(0)
    g = geometry_from_angles(rng.uniform(0, 89, n), rng.uniform(0, 89, n), rng.uniform(0, 180, n))

    hfunc._exact_table.cache_clear()
    t0 = time.perf_counter()
    hfunc._exact_table()
    t_table = time.perf_counter() - t0
    print(f"exact-H table build (once per process): {t_table * 1e3:.0f} ms", flush=True)

    results = {"table_build_s": t_table, "evaluate": {}, "H_only": {}}
    base = dict(w=[0.3, 0.6, 0.9], h=0.05, xi=-0.2, s=5.0, n=1.5)
    configs = [(f"{m}, {'rough (theta_bar 20)' if tb else 'smooth'}", m, tb)
               for tb in (0.0, 20.0) for m in hfunc.H_METHODS]
    params = {label: HapkeParams(**base, theta_bar_deg=tb) for label, _, tb in configs}
    for label, method, _ in configs:
        hapke.evaluate(params[label], g[:1000], h_function=method)  # warm caches (H columns, Smith table)
    times = {label: [] for label, _, _ in configs}
    for k in range(reps):  # round-robin: every configuration sees the same machine load
        for label, method, _ in configs:
            t0 = time.perf_counter()
            hapke.evaluate(params[label], g, h_function=method)
            times[label].append(time.perf_counter() - t0)
            print(f"  round {k + 1}/{reps} {label:32s} {times[label][-1]:.3f} s", flush=True)
    for label, method, tb in configs:
        med, best = _median(times[label]), min(times[label])
        results["evaluate"][label] = {"h_function": method, "theta_bar_deg": tb, "times_s": times[label],
                                      "median_s": med, "min_s": best, "geometries_per_s": n / med,
                                      "geometry_band_evals_per_s": 3 * n / med,
                                      "geometry_band_evals_per_s_best": 3 * n / best}
        print(f"{label:34s} {3 * n / med / 1e6:6.2f} M geometry-band evaluations/s median "
              f"({3 * n / best / 1e6:.2f} best; {n / med / 1e6:.2f} M geometries/s)", flush=True)

    x = rng.uniform(0, 1, 3 * n)
    htimes = {m: [] for m in hfunc.H_METHODS}
    for _ in range(reps):
        for method in hfunc.H_METHODS:
            t0 = time.perf_counter()
            hfunc.H(x, 0.6, method)
            htimes[method].append(time.perf_counter() - t0)
    for method, ts in htimes.items():
        med = _median(ts)
        results["H_only"][method] = {"times_s": ts, "median_s": med, "evals_per_s": x.size / med}
        print(f"H alone, {method:10s}: {x.size / med / 1e6:6.1f} M evaluations/s", flush=True)

    # Peak traced memory of one evaluate (exact, rough) with the default chunking and without
    # (EVAL_CHUNK >= n), side by side: numpy allocations are traced by tracemalloc.
    import tracemalloc
    mem = {}
    p = params["exact, rough (theta_bar 20)"]
    for label, chunk in (("chunked (EVAL_CHUNK = %d)" % hapke.EVAL_CHUNK, hapke.EVAL_CHUNK), ("one block", n + 1)):
        saved = hapke.EVAL_CHUNK
        hapke.EVAL_CHUNK = chunk
        try:
            tracemalloc.start()
            out = hapke.evaluate(p, g, h_function="exact")
            mem[label] = tracemalloc.get_traced_memory()[1]
            tracemalloc.stop()
            del out
        finally:
            hapke.EVAL_CHUNK = saved
        print(f"peak traced memory, evaluate exact rough, {label}: {mem[label] / 2**20:.0f} MiB", flush=True)
    results["peak_memory_bytes"] = mem
    results["output_bytes"] = 4 * n * 3 * 8

    ex = results["evaluate"]
    ratio = {f"exact / hapke1981 time, {kind}": ex[f"exact, {kind}"]["median_s"] / ex[f"hapke1981, {kind}"]["median_s"]
             for kind in ("smooth", "rough (theta_bar 20)")}
    ratio["rough / smooth time, exact"] = ex["exact, rough (theta_bar 20)"]["median_s"] / ex["exact, smooth"]["median_s"]
    results["ratios"] = ratio
    for k, v in ratio.items():
        print(f"{k}: {v:.2f}")

    cmd = f"python benchmarks/bench_physics.py --n {n} --repeats {reps}"
    meta = {"command": cmd, "date_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
            "machine": platform.platform(), "cpus": os.cpu_count(), "python": platform.python_version(),
            "numpy": np.__version__, "n_geometries": n, "bands": 3,
            "model": "diffuse + opposition + Shepard specular (smith masking), quantity r, float64",
            "note": "2 CPU cores shared with other processes during the run: medians (and best) of round-robin runs"}
    OUT.mkdir(parents=True, exist_ok=True)
    write_results(OUT / "bench_physics.json", {"meta": meta, "results": results})

    plt = pyplot()
    fig, ax = plt.subplots(figsize=(7, 3.4))
    labels = list(ex)
    vals = [ex[lb]["geometry_band_evals_per_s"] / 1e6 for lb in labels]
    colors = ["tab:blue" if "smooth" in lb else "tab:orange" for lb in labels]
    ax.barh(range(len(labels)), vals, color=colors)
    ax.set_yticks(range(len(labels)), labels, fontsize=8)
    ax.invert_yaxis()
    ax.set_xlabel("M geometry-band evaluations / s (higher is better)")
    ax.set_title(f"core.physics.hapke.evaluate, {n:,} geometries x 3 bands (median of {reps})", fontsize=9)
    for k, v in enumerate(vals):
        ax.text(v, k, f" {v:.2f}", va="center", fontsize=7)
    fig.text(0.01, 0.01, cmd, fontsize=6)
    fig.tight_layout()
    write_png(OUT / "bench_physics.png", fig)
    print(f"wrote {OUT / 'bench_physics.json'} and {OUT / 'bench_physics.png'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
