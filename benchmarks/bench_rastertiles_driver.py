"""The raster tiles' driver memory (issue #30, noticed and left alone, item 4) and DEM reads: the peak
numpy memory (tracemalloc), the DEM samples decoded (every core.terrain.rasters.read_geotiff window,
the 1 x 1 header reads left out) and the bytes the process read (/proc/self/io rchar: file reads,
the page cache included) of planning a raster tiled render, `core.scale.rastertiles.plan_raster_tiles`
(one pass: scaleout.scan_dem's row bands, the pyramid level gathered on the way, `scan_with_level`),
against the two passes it made before (`two_passes`: scaleout.scan_dem, then `area_by_windows`
reading the valid box again by windows of whole pyramid rows) and against what the benchmark's old
driver did (`core.render.renderplan.prepare`: the whole DEM read, then `core.render.raster.area_horizons`
on the whole grid), on tests/scaleout_scene.py's scene at n x n posts of 1 m (relief ~80 m: both far
fields on); and that the far fields are equal.

    python benchmarks/bench_rastertiles_driver.py [--n 4096]

Writes benchmarks/results/bench_rastertiles_driver.json."""
from __future__ import annotations

import argparse
import sys
import tempfile
import time
import tracemalloc
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from benchlib import write_results  # noqa: E402
from ssmc_addon.core.render import raster  # noqa: E402
from ssmc_addon.core.render.renderplan import prepare  # noqa: E402
from ssmc_addon.core.render.scene import load_scene  # noqa: E402
from ssmc_addon.core.scale import scaleout  # noqa: E402
from ssmc_addon.core.scale.rastertiles import area_by_windows, plan_raster_tiles, scene_vectors  # noqa: E402
from tests.scaleout_scene import make_scene  # noqa: E402


def _rchar() -> int:
    """Bytes this process has read through read() and friends (Linux /proc/self/io; -1 elsewhere)."""
    try:
        with open("/proc/self/io") as f:
            return next(int(line.split()[1]) for line in f if line.startswith("rchar:"))
    except (OSError, StopIteration):
        return -1


def _peak(fn):
    """(fn(), peak numpy MB, s, DEM samples decoded, MB read)."""
    from ssmc_addon.core.terrain import dem, rasters
    plain = rasters.read_geotiff
    samples = []

    def counted(path, *a, window=None, **kw):
        out = plain(path, *a, window=window, **kw)
        if Path(path).name == "dem.tif" and (window is None or tuple(window) != (0, 1, 0, 1)):
            samples.append(int(np.asarray(out[0]).size))          # the DEM's samples decoded (not the class map's)
        return out
    rasters.read_geotiff = dem.read_geotiff = counted
    r0 = _rchar()
    tracemalloc.start()
    t = time.perf_counter()
    try:
        out = fn()
    finally:
        s = time.perf_counter() - t
        peak = tracemalloc.get_traced_memory()[1]
        tracemalloc.stop()
        rasters.read_geotiff = dem.read_geotiff = plain
    return out, round(peak / 1e6, 1), round(s, 2), int(sum(samples)), round((_rchar() - r0) / 1e6, 1)


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--n", type=int, default=4096)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        scene = make_scene(Path(tmp) / "s", n=args.n, relief=40.0, tile=(256, 256), extra='method = "raster"\n')
        sc = load_scene(scene, overrides={"render": {"allow_large": True}})
        (plan, area), p_new, s_new, n_new, b_new = _peak(lambda: plan_raster_tiles(sc, "AUTO"))

        def two_passes():                          # plan_raster_tiles before (main 7c96ff8): scan, then the level
            info = scaleout.scan_dem(sc["terrain"]["dem"])
            to_sun, to_view, sky = scene_vectors(sc)
            return area_by_windows(info, to_sun, to_view, sky=sky, sun_angle_deg=sc["sun"]["angle_deg"])
        two, p_two, s_two, n_two, b_two = _peak(two_passes)

        def whole():
            prep = prepare(sc)
            g, _c, _f = raster.raster_grid(prep.dem, prep.classmap, 1.0)
            return raster.area_horizons(g.elevation_m, 1.0, to_sun=prep.to_sun, to_view=prep.to_view, sky=True,
                                        sun_angle_deg=sc["sun"]["angle_deg"])
        ref, p_old, s_old, n_old, b_old = _peak(whole)
        file_mb = round(Path(sc["terrain"]["dem"]).stat().st_size / 1e6, 1)

    def same(a, b):
        return set(a.far) == set(b.far) and all(
            np.array_equal(a.far[k].obstacle_z, b.far[k].obstacle_z, equal_nan=True)
            and np.array_equal(a.far[k].obstacle_d, b.far[k].obstacle_d, equal_nan=True) for k in b.far)
    equal = same(area, ref) and same(two, ref)
    doc = {"posts": args.n ** 2, "dem_float32_mb": round(args.n ** 2 * 4 / 1e6, 1), "dem_file_mb": file_mb,
           "grid": list(plan.grid), "far_fields": sorted(area.far), "far_fields_equal": bool(equal),
           "one_pass": {"peak_numpy_mb": p_new, "seconds": s_new, "dem_samples_read": n_new, "read_mb": b_new,
                        "what": "plan_raster_tiles: scan_dem's bands with the pyramid level gathered on the way "
                                "(scan_with_level), the whole plan"},
           "two_passes": {"peak_numpy_mb": p_two, "seconds": s_two, "dem_samples_read": n_two, "read_mb": b_two,
                          "what": "plan_raster_tiles before (main 7c96ff8): scan_dem, then area_by_windows (the "
                                  "valid box read again by windows of whole pyramid rows); the horizons only"},
           "whole_read": {"peak_numpy_mb": p_old, "seconds": s_old, "dem_samples_read": n_old, "read_mb": b_old,
                          "what": "prepare (the whole DEM) + raster_grid + area_horizons on the whole grid"},
           "note": "read_mb: /proc/self/io rchar (bytes read by the process, page cache included: the DEM file "
                   "is compressed, so a pass reads ~dem_file_mb); dem_samples_read: the windows decoded"}
    print(doc)
    write_results(ROOT / "benchmarks" / "results" / "bench_rastertiles_driver.json", doc)
    return 0 if equal else 1


if __name__ == "__main__":
    sys.exit(main())
