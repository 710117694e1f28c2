"""The raster tiles' driver memory (issue #30, noticed and left alone, item 4): the peak numpy memory
(tracemalloc) of planning a raster tiled render, `core.scale.rastertiles.plan_raster_tiles` (the DEM
scanned by windows, the area's horizons from the pyramid level read by windows of whole pyramid
rows), against what the benchmark's old driver did (`core.render.renderplan.prepare`: the whole DEM
read, then `core.render.raster.area_horizons` on the whole grid), on tests/scaleout_scene.py's scene
at n x n posts of 1 m (relief ~80 m: both far fields on); and that the two far fields are equal.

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
from ssmc_addon.core.scale.rastertiles import plan_raster_tiles  # noqa: E402
from tests.scaleout_scene import make_scene  # noqa: E402


def _peak(fn):
    tracemalloc.start()
    t = time.perf_counter()
    out = fn()
    s = time.perf_counter() - t
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    return out, round(peak / 1e6, 1), round(s, 2)


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--n", type=int, default=4096)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        scene = make_scene(Path(tmp) / "s", n=args.n, relief=40.0, tile=(256, 256), extra='method = "raster"\n')
        sc = load_scene(scene, overrides={"render": {"allow_large": True}})
        (plan, area), p_new, s_new = _peak(lambda: plan_raster_tiles(sc, "AUTO"))

        def whole():
            prep = prepare(sc)
            g, _c, _f = raster.raster_grid(prep.dem, prep.classmap, 1.0)
            return raster.area_horizons(g.elevation_m, 1.0, to_sun=prep.to_sun, to_view=prep.to_view, sky=True,
                                        sun_angle_deg=sc["sun"]["angle_deg"])
        ref, p_old, s_old = _peak(whole)
    equal = set(area.far) == set(ref.far) and all(
        np.array_equal(area.far[k].obstacle_z, ref.far[k].obstacle_z, equal_nan=True)
        and np.array_equal(area.far[k].obstacle_d, ref.far[k].obstacle_d, equal_nan=True) for k in ref.far)
    doc = {"posts": args.n ** 2, "dem_float32_mb": round(args.n ** 2 * 4 / 1e6, 1), "grid": list(plan.grid),
           "far_fields": sorted(area.far), "far_fields_equal": bool(equal),
           "by_windows": {"peak_numpy_mb": p_new, "seconds": s_new,
                          "what": "plan_raster_tiles: scan_dem by windows + area_by_windows (pyramid level by rows)"},
           "whole_read": {"peak_numpy_mb": p_old, "seconds": s_old,
                          "what": "prepare (the whole DEM) + raster_grid + area_horizons on the whole grid"}}
    print(doc)
    write_results(ROOT / "benchmarks" / "results" / "bench_rastertiles_driver.json", doc)
    return 0 if equal else 1


if __name__ == "__main__":
    sys.exit(main())
