"""The raster render method (core.render.raster, no Blender): throughput and memory, and the far-field
horizon error against the full-resolution march (issue #30 items 1 and 2).

    python benchmarks/bench_raster.py [--sizes 512 1024 2048] [--block 1024] [--quick]

Throughput: for each size N, an N x N seeded fractal DEM of 1 m posts and 300 m relief
(tools/make_synthetic_scene.fractal_dem), four SSMC codes, the 10-band multispectral preset, sun
35 deg high, nadir, sky on; `core.render.raster.render_raster` in a fresh Python process per point (so
the peak resident memory is the point's own), numpy (one call) and Dask (blocks of --block posts,
map_overlap, 1 thread). Reported: wall and CPU seconds of the render call, Mpx per CPU-second,
peak RSS (MiB), the halo (posts) and the far fields used.
Horizons: on a 512 x 512 fractal of 30 m posts and 2 km relief, 16 azimuths searched to the grid's
diagonal: the near field + pyramid far field (core.terrain.skyview.far_field) against the full-resolution
march for near fields of 64/128/256 posts and pyramid factors 4/8/16: |dh| p99 and max (deg),
mean (signed), and the time of each.
Writes benchmarks/results/bench_raster.json (benchlib.write_results: commit, command, machine).
"""
from __future__ import annotations

from benchlib import write_results  # results JSON with commit, command and machine (benchlib)
import argparse
import importlib.util
import json
import math
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
OUT = ROOT / "benchmarks" / "results"
sys.path.insert(0, str(ROOT))


def fractal(n, relief, seed=30, beta=3.2):
    spec = importlib.util.spec_from_file_location("make_synthetic_scene", ROOT / "tools" / "make_synthetic_scene.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod.fractal_dem(n, relief, seed, beta)


_POINT = r"""
import json, resource, sys, time
import numpy as np
sys.path.insert(0, sys.argv[1])
sys.path.insert(0, sys.argv[1] + "/benchmarks")
from bench_raster import fractal
from ssmc_addon.core.render import raster
from ssmc_addon.core.physics.geometry import sun_vector, view_vector
from ssmc_addon.core.materials.library import load_library
from ssmc_addon.core.sensing.sensor import preset_specs, to_bandset
n, block = int(sys.argv[2]), int(sys.argv[3])
bands = to_bandset(preset_specs("multispectral"))
lib = load_library()
params = {c: lib.get(c).params(bands) for c in (3, 4, 6, 11)}
z = fractal(n, 300.0, beta=3.6)
codes = np.choose((z / 80).astype(int) % 4, [3, 4, 6, 11])
direct, sky = np.linspace(1500.0, 300.0, 10), np.linspace(300.0, 20.0, 10)
t, c = time.perf_counter(), time.process_time()
r = raster.render_raster(z, codes, 1.0, params, bands=bands, direct=direct, sky=sky, to_sun=sun_vector(150.0, 35.0),
                         to_view=view_vector(0.0, 0.0), threads=1, chunks=block or None)
wall, cpu = time.perf_counter() - t, time.process_time() - c
print(json.dumps({"n": n, "block": block or None, "wall_s": wall, "cpu_s": cpu, "mpx_per_cpu_s": n * n / 1e6 / cpu,
                  "peak_rss_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0,
                  "arrays": r.info["arrays"], "blocks": r.info["blocks"], "halo_posts": r.info["halo_posts"],
                  "far_field": r.info["far_field"]}))
"""


def throughput(sizes, block):
    rows = []
    for n in sizes:
        for b in (0, block):
            if b and b >= n:
                continue
            out = subprocess.run([sys.executable, "-c", _POINT, str(ROOT), str(n), str(b)], capture_output=True,
                                 text=True, check=True, cwd=ROOT)
            row = json.loads(out.stdout.strip().splitlines()[-1])
            print(f"{n} x {n} posts, {row['arrays']} ({row['blocks']} block(s), halo {row['halo_posts']} posts): "
                  f"wall {row['wall_s']:.1f} s, CPU {row['cpu_s']:.1f} s, {row['mpx_per_cpu_s']:.3f} Mpx per CPU-s, "
                  f"peak RSS {row['peak_rss_mib']:.0f} MiB", flush=True)
            rows.append(row)
    return rows


def horizons(quick):
    import numpy as np
    from ssmc_addon.core.terrain import skyview
    n, dx = (256, 30.0) if quick else (512, 30.0)
    z = fractal(n, 2000.0)
    phis = skyview.azimuths(16)
    dmax = skyview.default_max_distance_m(z.shape, dx)
    t = time.perf_counter()
    full = np.arctan(skyview.horizon_tan(z, dx, phis, max_distance_m=dmax, growth=0.0))
    t_full = time.perf_counter() - t
    rows = []
    for near in ((64, 128) if quick else (64, 128, 256)):
        for f in (4, 8, 16):
            t = time.perf_counter()
            ff = skyview.far_field(z, dx, phis, max_distance_m=dmax, near_m=near * dx, factor=f)
            got = np.arctan(skyview.horizon_tan(z, dx, phis, max_distance_m=dmax, growth=0.0, far=ff))
            sec = time.perf_counter() - t
            e = np.degrees(got - full)
            rows.append({"near_posts": near, "factor": f, "p99_deg": float(np.percentile(np.abs(e), 99)),
                         "max_deg": float(np.abs(e).max()), "mean_deg": float(e.mean()), "seconds": sec,
                         "full_seconds": t_full})
            print(f"near {near} posts, pyramid x{f}: |dh| p99 {rows[-1]['p99_deg']:.3f} deg, max "
                  f"{rows[-1]['max_deg']:.3f} deg, mean {rows[-1]['mean_deg']:+.3f} deg; {sec:.1f} s "
                  f"(full march {t_full:.1f} s)", flush=True)
    return {"grid": [n, n], "spacing_m": dx, "relief_m": float(np.ptp(z)), "azimuths": 16, "rows": rows}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[512, 1024, 2048])
    ap.add_argument("--block", type=int, default=1024)
    ap.add_argument("--quick", action="store_true", help="sizes 256 512, a 256 x 256 horizon grid")
    a = ap.parse_args(argv)
    sizes = [256, 512] if a.quick else a.sizes
    block = min(a.block, 256) if a.quick else a.block
    doc = {"throughput": throughput(sizes, block), "horizons": horizons(a.quick),
           "units": {"cpu_s": "s", "peak_rss_mib": "MiB", "p99_deg": "deg"}}
    OUT.mkdir(parents=True, exist_ok=True)
    path = write_results(OUT / ("bench_raster_quick.json" if a.quick else "bench_raster.json"), doc)
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
