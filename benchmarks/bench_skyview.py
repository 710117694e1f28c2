"""Sky-view factor cost and step-growth error on the demo DEM (core.terrain.skyview).

    python benchmarks/bench_skyview.py [--azimuths 32] [--repeats 1]

The Jacksboro DEM of the demo (scenes/jacksboro/dem.tif, 344 x 403 samples of 75 x 92 m, read by
core.terrain.dem) with the whole grid searched (40 km): `horizon_angles` with step growth 0 (one cell per
step), 0.02 (default), 0.05 and 0.1, side by side in one run (wall and process CPU seconds, median
of `repeats`), the change of V_d against growth 0 (max and 99th percentile), `view_factor` alone,
and a 10 km search limit against the whole grid. Writes benchmarks/results/bench_skyview.{json,png}.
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

from ssmc_addon.core.terrain import skyview  # noqa: E402
from ssmc_addon.core.terrain.dem import read_dem  # noqa: E402
from ssmc_addon.core.files.paths import SCENES_DIR  # noqa: E402

OUT = ROOT / "benchmarks" / "results"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--azimuths", type=int, default=32)
    ap.add_argument("--repeats", type=int, default=1)
    args = ap.parse_args()
    dem = read_dem(SCENES_DIR / "jacksboro" / "dem.tif")
    z, sp = dem.elevation_m, dem.pixel_size_m
    normals = skyview.facet_normals(z, sp)
    growths = (0.0, 0.02, 0.05, 0.1)
    wall = {g: [] for g in growths}
    cpu = {g: [] for g in growths}
    vd = {}
    for _ in range(args.repeats):
        for g in growths:                         # round-robin: every setting sees the same load
            c0, t0 = time.process_time(), time.perf_counter()
            hz = skyview.horizon_angles(z, sp, n_azimuth=args.azimuths, growth=g)
            wall[g].append(time.perf_counter() - t0)
            cpu[g].append(time.process_time() - c0)
            if g not in vd:
                c0 = time.process_time()
                vd[g] = skyview.view_factor(hz.angles, hz.azimuths, normals)
                vf_cpu = time.process_time() - c0
    results = {"horizons": {}, "view_factor_cpu_s": vf_cpu}
    for g in growths:
        d = np.abs(vd[g] - vd[0.0])
        results["horizons"][str(g)] = {"wall_s": _median(wall[g]), "cpu_s": _median(cpu[g]),
                                       "max_abs_dV_vs_growth_0": float(d.max()),
                                       "p99_abs_dV_vs_growth_0": float(np.percentile(d, 99))}
        print(f"growth {g:4.2f}: horizons {_median(wall[g]):5.2f} s wall, {_median(cpu[g]):5.2f} s CPU; "
              f"V_d vs growth 0: max {d.max():.1e}, p99 {np.percentile(d, 99):.1e}", flush=True)
    print(f"view_factor: {vf_cpu:.2f} s CPU", flush=True)
    hz10 = skyview.horizon_angles(z, sp, n_azimuth=args.azimuths, max_distance_m=10000.0)
    d10 = float(np.max(np.abs(skyview.view_factor(hz10.angles, hz10.azimuths, normals) - vd[0.02])))
    results["max_abs_dV_10km_vs_whole_grid"] = d10
    results["V_d_range"] = [float(np.nanmin(vd[0.0])), float(np.nanmedian(vd[0.0])), float(np.nanmax(vd[0.0]))]
    print(f"10 km search against the whole grid (growth 0.02): max |dV_d| {d10:.1e}", flush=True)

    cmd = f"python benchmarks/bench_skyview.py --azimuths {args.azimuths} --repeats {args.repeats}"
    meta = {"command": cmd, "date_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
            "machine": platform.platform(), "cpus": os.cpu_count(), "python": platform.python_version(),
            "numpy": np.__version__, "dem": "scenes/jacksboro/dem.tif", "shape": list(z.shape),
            "pixel_size_m": list(sp), "search_m": skyview.default_max_distance_m(z.shape, sp),
            "load_average": list(os.getloadavg()),
            "note": "2 CPU cores shared with other processes: CPU seconds are the load-independent figure"}
    OUT.mkdir(parents=True, exist_ok=True)
    write_results(OUT / "bench_skyview.json", {"meta": meta, "results": results})

    plt = pyplot()
    fig, ax = plt.subplots(figsize=(6.5, 3.2))
    xs = [results["horizons"][str(g)]["cpu_s"] for g in growths]
    ys = [results["horizons"][str(g)]["max_abs_dV_vs_growth_0"] for g in growths]
    ax.plot(xs, ys, "o-")
    for g, x, y in zip(growths, xs, ys):
        ax.annotate(f"growth {g}", (x, y), fontsize=7, textcoords="offset points", xytext=(4, 4))
    ax.set_xlabel("horizon_angles CPU seconds")
    ax.set_ylabel("max |V_d - V_d(growth 0)|")
    ax.set_title(f"core.terrain.skyview on the Jacksboro DEM {z.shape[0]}x{z.shape[1]}, {args.azimuths} sectors",
                 fontsize=9)
    fig.text(0.01, 0.01, cmd, fontsize=6)
    fig.tight_layout()
    write_png(OUT / "bench_skyview.png", fig)
    print(f"wrote {OUT / 'bench_skyview.json'} and {OUT / 'bench_skyview.png'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
