"""Tiled render on Dask (core.scale.scaleout, issue #19): 1 vs 2 workers, memory per tile, DEM reads by
window, and a projection for 100 km x 100 km at 1 m.

    python benchmarks/bench_scaleout.py [--n 160] [--dem-n 8192]

1. Wall time of the same tiled job (tests/scaleout_scene.py scene, n x n px of 1 m, 2 x 2 tiles,
   3 bands, 4 samples) on a LocalCluster of 1 and of 2 workers, run one after the other in this
   process (fresh output folders; the ratio is the number to compare on a loaded machine).
2. Peak RSS of each tile's bpy process (blender.tile_render, ru_maxrss) for tiles of n/4, n/2 and
   n px (grids 4x4 is too many for a quick run: n/2 from run 1, n/4 from an (n/2)-px scene 2 x 2,
   n from a 1 x 1 job).
3. DEM reads by window: peak numpy memory (tracemalloc) of the planner's scan (core.scale.scaleout
   .scan_dem) and of one tile's window read against reading the whole DEM (core.terrain.dem.read_dem), for a
   dem-n x dem-n float32 GeoTIFF in 256 x 256 tiles: the DEM is 4x the per-process DEM budget
   (budget = dem-n^2 / 4 samples: read_dem with max_samples=budget refuses it; scan and window
   stay under the budget).
4. Projection for 100 km x 100 km at 1 m (10^10 px) from the measured per-tile seconds (assumptions
   printed and saved).
5. (`--part budget`, added to the saved JSON) A render whose DEM is 4x the DEM budget of every
   process: the scene of part 1 with a quarter of the relief (halo 8.5 m), 4 x 4 tiles on 2 workers,
   `core.scale.scaleout.run_tiled(max_dem_samples = DEM samples / 4)`: the scan and every tile's window
   are held to the budget (a larger read is refused, so the run completing is the proof), and the
   peak RSS of every tile process is measured; equal to the untiled render of the same scene.
6. (`--part area`, its own files benchmarks/results/bench_scaleout_area.{json,png}; issue #30) Wall
   time against image area, 10 bands (preset multispectral), the tests/scaleout_scene.py scene at
   1 m (2.6 m relief), each point a fresh process: the raster method untiled (`render`, method auto:
   no Blender), the raster method tiled (`raster_tiled`: raster_tiled_job below, `render --tiles` with
   method raster through the core, k x k tiles of at most 2048 px on a LocalCluster of 2 workers), the untiled Cycles
   deferred render (`render`, method deferred, 4 samples) and the tiled Cycles path (`render --tiles
   2x2 --local-workers 2`), side by side on this machine; the peak RSS of each process (the job's or
   driver's, and per worker: each tile's bpy process for the tiled Cycles path, each Dask worker
   process for the tiled raster job). A render is killed (its point kept as "killed", not measured)
   where the machine's MemAvailable falls under MEM_FLOOR_MB. The areas of 1 / 4 / 16 / 64 Mpx not
   measured are extrapolated by the least-squares line t = a + b x px fitted per method over its
   measured points (`table_1_to_64_mpx`: "measured" true / false; the chart: dots / crosses). Then the
   projection for 100 km x 100 km at 1 m (10^10 px) in core-hours from the raster method's fitted
   cost per pixel, at 10 bands and at 224 bands (the 224-band cost per pixel measured at one size).
   `--methods raster` measures only those methods and reuses the others' runs from the earlier
   results file; `--sizes raster=4096 tiled=1024,2048` measures only those sizes of those methods and
   keeps the earlier file's points of their other sizes; every point records its run's UTC date and
   1-minute load average (before, after).
7. (`--part pipeline [--n 2048] [--repeats 2]`, its own file benchmarks/results/bench_scaleout_pipeline.json;
   issue #30 item 1) The raster method's whole pipeline of one tile: CPU seconds (user + system) of
   a fresh `render` process of n x n posts of 1 m (default 2048), 10 bands, on the low-relief test
   scene and on a 300 m relief fractal, noise off and on (MTF 0.3); the best of the repeats. Then the
   projection for 100 km x 100 km at 1 m in core-hours, with every tile's halo counted (assumptions
   in the JSON). `--preset hyperspectral`: 224 bands, the 300 m case only, in
   benchmarks/results/bench_scaleout_pipeline_hyperspectral.json. `--products all,cog,cog_zstd`
   (the default): every case with the default outputs (EXR, preview, COG, ENVI), with
   [output] products = ["cog"] (the map product alone), and with that and cog_compression "zstd".
8. (`--part mountain`, its own file benchmarks/results/bench_scaleout_mountain.json; issue #30) A
   mountain (1.65 km relief, 680 x 680 posts of 100 m) through the tiled Cycles path: 4 x 4 tiles on
   a LocalCluster of 2 workers, one SIGKILLed mid-tile, against the untiled deferred render, noise
   off and on; every EXR channel compared; the halo in posts; the sky horizons against brute force.
Writes benchmarks/results/bench_scaleout.{json,png}.
"""
from __future__ import annotations

from benchlib import pyplot, write_png, write_results  # results JSON with commit, command and machine (benchlib)
import argparse
import io
import json
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import time
import tracemalloc
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from tests.scaleout_scene import make_scene, progress_runs  # noqa: E402

OUT = ROOT / "benchmarks" / "results"


def _job(scene, out, grid, workers):
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    t = time.perf_counter()
    p = subprocess.run([sys.executable, "-m", "ssmc_addon", "render", str(scene), "--out", str(out),
                        "--tiles", grid, "--local-workers", str(workers)], capture_output=True, text=True,
                       env=env)
    wall = time.perf_counter() - t
    if p.returncode != 0:
        raise SystemExit(f"tiled job failed: {p.stderr[-2000:]}")
    prog = progress_runs(out)[-1][1]              # this run's progress file (tiles/progress/run-*.json)
    tiles = list(prog["tiles"].values())
    return {"grid": grid, "workers": workers, "wall_s": round(wall, 2),
            "tile_s": [t["seconds"] for t in tiles], "tile_peak_rss_mb": [t["peak_rss_mb"] for t in tiles]}


def dem_memory(dem_n, tmp):
    from ssmc_addon.core.terrain.dem import read_dem
    from ssmc_addon.core.terrain.rasters import write_geotiff
    from ssmc_addon.core.scale.scaleout import read_dem_window, scan_dem
    from ssmc_addon.errors import SSMCInputError
    y, x = np.mgrid[0:dem_n, 0:dem_n].astype(np.float32)
    z = (100 + 20 * np.sin(x / 300.0) * np.cos(y / 410.0)).astype(np.float32)
    del x, y
    path = Path(tmp) / "big_dem.tif"
    write_geotiff(path, z, x_ul=500000.0, y_ul=4000000.0, sx=1.0, sy=1.0, epsg=32616, tile=(256, 256),
                  compression="zlib")
    del z
    budget = dem_n * dem_n // 4
    res = {"dem_px": [dem_n, dem_n], "file_mb": round(path.stat().st_size / 2**20, 1),
           "budget_samples": budget, "budget_mb_float64": round(budget * 8 / 2**20, 1)}
    try:
        read_dem(path, max_samples=budget)
        res["whole_read_refused"] = False
    except SSMCInputError as exc:
        res["whole_read_refused"] = True
        res["whole_read_error"] = str(exc)[:160]

    def peak(fn):
        tracemalloc.start()
        t = time.perf_counter()
        fn()
        s = time.perf_counter() - t
        _cur, pk = tracemalloc.get_traced_memory()
        tracemalloc.stop()
        return round(pk / 2**20, 1), round(s, 2)
    res["scan_peak_mb"], res["scan_s"] = peak(lambda: scan_dem(path, max_samples=budget // 8))
    w = dem_n // 4
    res["window_px"] = [w + 60, w + 60]
    res["window_peak_mb"], res["window_s"] = peak(lambda: read_dem_window(path, (0, w + 60, 0, w + 60)))
    res["whole_peak_mb"], res["whole_s"] = peak(lambda: read_dem(path))
    return res


def projection(per_tile_s, tile_px, halo_m, workers_list=(16, 64, 256)):
    """Time and cost for 100 km x 100 km at 1 m from the measured seconds of one tile."""
    area_px = 100_000 ** 2
    tiles_1k = area_px / 1024 ** 2
    # cost of a tile scales with its pixels + halo pixels (the mesh and horizon search) at fixed
    # samples/bands; the per-tile start-up (bpy import, scene build) measured in the small tiles
    per_px = per_tile_s["per_px_s"]
    start = per_tile_s["start_s"]
    halo_factor = ((1024 + 2 * halo_m) / 1024) ** 2
    t_tile = start + per_px * 1024 ** 2 * halo_factor
    out = {"area": "100 km x 100 km at 1 m = 1e10 px", "tile_px": 1024, "tiles": int(round(tiles_1k)),
           "seconds_per_1024_tile_one_core": round(t_tile, 1), "halo_m": halo_m,
           "core_hours": round(tiles_1k * t_tile / 3600, 1),
           "assumptions": [
               "per-tile time = start-up + per-pixel cost x (tile + halo) pixels, both fitted to the "
               "measured tiles of this run (2-core machine, shared: pessimistic)",
               "3 bands, 4 samples/px (2x2 point samples), deferred method, max_bounces 0; more bands "
               "add the core's band arithmetic (bench_deferred), not Cycles time",
               f"halo {halo_m:.0f} m (this scene's 2.6 m relief); a real 1 m DEM with 100 m relief "
               "needs ~1 km of halo for the sky search: 1024 px tiles would then cost ~9x; use "
               "4096 px tiles (halo overhead 2.2x) or coarsen the sky-view search",
               "workers: 1 core each, no I/O contention; cloud price 0.04 USD per core-hour (spot)",
               "mosaic: at most 16384^2 px per job ([camera] resolution): ~37 jobs, each a streamed "
               "GeoTIFF (core.scale.scaleout.write_geotiff_streamed) plus its tiles"]}
    out["by_workers"] = {str(k): {"hours": round(tiles_1k * t_tile / 3600 / k, 2),
                                  "usd": round(tiles_1k * t_tile / 3600 * 0.04, 0)} for k in workers_list}
    return out


def budget_render(n, tmp):
    """Part 5 (module doc)."""
    from ssmc_addon.core.terrain.dem import read_dem
    from ssmc_addon.core.files.outputs import read_exr
    from ssmc_addon.core.scale.scaleout import run_tiled
    from ssmc_addon.errors import SSMCInputError
    scene = make_scene(tmp / "flat", n=n, relief=0.25)
    budget = n * n // 4
    try:
        read_dem(tmp / "flat" / "dem.tif", max_samples=budget)
        refused = False
    except SSMCInputError:
        refused = True
    t = time.perf_counter()
    run_tiled(scene, tmp / "flat_out", "4x4", local_workers=2, max_dem_samples=budget)
    wall = time.perf_counter() - t
    meta = json.loads((tmp / "flat_out" / "render.json").read_text())
    prog, plan = meta["tiled"]["progress"], meta["tiled"]["plan"]
    windows = [(w[1] - w[0]) * (w[3] - w[2]) for w in (t["dem_window"] for t in plan["tiles"])]
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    p = subprocess.run([sys.executable, "-m", "ssmc_addon", "render", str(scene), "--out", str(tmp / "flat_full")],
                       capture_output=True, text=True, env=env)
    if p.returncode != 0:
        raise SystemExit(p.stderr[-2000:])
    a, _h, _m = read_exr(tmp / "flat_full" / "radiance.exr")
    b, _h, _m = read_exr(tmp / "flat_out" / "radiance.exr")
    worst = max(float(np.nanmax(np.abs(a[k].astype(float) - b[k]) / np.maximum(np.abs(a[k]), 1e-30)))
                for k in a if k.startswith("radiance."))
    return {"dem_samples": n * n, "budget_samples": budget, "whole_read_refused_at_budget": refused,
            "largest_window_samples": max(windows), "tiles": len(windows), "halo_m": plan["halo_m"],
            "wall_s": round(wall, 1), "tile_peak_rss_mb": sorted(t["peak_rss_mb"] for t in prog["tiles"].values()),
            "max_rel_diff_vs_untiled": worst}


_RSS_LAUNCH = ("import resource, runpy, sys\n"
               "sys.argv = ['ssmc_addon'] + sys.argv[1:]\n"
               "try:\n    runpy.run_module('ssmc_addon', run_name='__main__')\n"
               "finally:\n    print('SSMC_PEAK_RSS_MB', resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0,"
               " file=sys.stderr)\n")


def _area_scene(tmp, n, method, bands="multispectral"):
    scene = make_scene(tmp / f"{method}-{n}-{bands}", n=n, tile=(256, 256), extra=f'method = "{method}"\n')
    scene.write_text(scene.read_text().replace('preset = "rgb"', f'preset = "{bands}"'), encoding="utf-8")
    return scene


#: part 6: a render process is SIGKILLed (its point recorded as not measured) when the machine's
#: MemAvailable falls under this (MB): the machine is shared, and an untiled render that does not fit
#: must not take the others' memory
MEM_FLOOR_MB = 3072


def _mem_available_mb():
    with open("/proc/meminfo") as f:
        for line in f:
            if line.startswith("MemAvailable:"):
                return int(line.split()[1]) / 1024.0
    return float("inf")


def _run_watched(cmd, env):
    """(returncode, stdout, stderr, wall s, killed (None or why), the process's last VmHWM (MB)) of `cmd`
    in its own session, SIGKILLed (its session: only what it started) where the machine's MemAvailable
    falls under MEM_FLOOR_MB."""
    import threading
    t = time.perf_counter()
    p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env,
                         start_new_session=True)
    got = {}
    readers = [threading.Thread(target=lambda k, f: got.__setitem__(k, f.read()), args=(k, f), daemon=True)
               for k, f in (("out", p.stdout), ("err", p.stderr))]
    for th in readers:
        th.start()
    killed, hwm = None, None
    while p.poll() is None:
        try:
            with open(f"/proc/{p.pid}/status") as f:
                hwm = next((int(line.split()[1]) / 1024.0 for line in f if line.startswith("VmHWM:")), hwm)
        except OSError:
            pass
        if killed is None and _mem_available_mb() < MEM_FLOOR_MB:
            killed = f"MemAvailable under {MEM_FLOOR_MB} MB after {time.perf_counter() - t:.0f} s"
            os.killpg(p.pid, 9)
        time.sleep(0.5)
    wall = time.perf_counter() - t
    for th in readers:
        th.join()
    return p.returncode, got.get("out", ""), got.get("err", ""), wall, killed, hwm


def _timed_render(scene, out, *extra):
    """Wall s and peak RSS (MB) of one `render` process (the CLI run in-process by a launcher that
    prints its ru_maxrss), plus the tiled job's per-tile peak RSS. The process is killed where
    MemAvailable falls under MEM_FLOOR_MB (_run_watched): then "killed" says so and the record has the
    process's last VmHWM (MB)."""
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    rc, _out, err, wall, killed, hwm = _run_watched(
        [sys.executable, "-c", _RSS_LAUNCH, "render", str(scene), "--out", str(out), *extra], env)
    if killed is not None:
        shutil.rmtree(out, ignore_errors=True)
        return {"wall_s": round(wall, 2), "peak_rss_mb": round(hwm, 1) if hwm else None, "method": None,
                "killed": killed}
    if rc != 0:
        raise SystemExit(f"render failed: {err[-2000:]}")
    rss = [float(line.split()[1]) for line in err.splitlines() if line.startswith("SSMC_PEAK_RSS_MB")]
    meta = json.loads((Path(out) / "render.json").read_text())
    rec = {"wall_s": round(wall, 2), "peak_rss_mb": round(rss[-1], 1) if rss else None,
           "method": meta["render"].get("method")}
    if "tiled" in meta:
        rec["tile_peak_rss_mb"] = [t["peak_rss_mb"] for t in meta["tiled"]["progress"]["tiles"].values()]
        rec["tile_s"] = [t["seconds"] for t in meta["tiled"]["progress"]["tiles"].values()]
    shutil.rmtree(out, ignore_errors=True)
    return rec


# --- part 6's tiled raster job: `render --tiles` with the raster method (core.scale.rastertiles) ---
#
# The raster method tiled: core.scale.rastertiles.run_tiled (scaleout.run_tiled with the raster tiles) on the scene with [render] method "raster"
# (core.scale.rastertiles, as `render --tiles` runs it): the driver scans the DEM by windows once and computes
# the area's horizons from the pyramid level gathered during that scan (never the whole DEM); each tile is one
# task in a worker process that reads its own DEM and class-map window (its posts + the halo), renders
# it and commits its tile folder (EXR + render.json); then the mosaic (EXR, COG, ... or, over 4096^2 px,
# the streamed GeoTIFF) as every tiled render.

RASTER_TILE_MAX = 2048          # posts a side of one raster tile (4 Mpx): grid k x k, k = max(2, ceil(n / 2048))


def raster_tiled_job(scene, out, workers=2) -> dict:
    """The tiled raster job of `scene` (the comment above) into the folder `out`, through the core
    (core.scale.scaleout.run_tiled). Returns the plan, per-tile seconds, per-worker peak RSS (MB) and
    the driver's peak RSS (MB)."""
    import resource

    from ssmc_addon.core.render.scene import load_scene
    from ssmc_addon.core.scale.rastertiles import run_tiled     # scaleout.run_tiled + the raster tiles
    sc = load_scene(scene, overrides={"render": {"allow_large": True}})    # only its size: the run is budgeted per tile
    n = max(sc["camera"]["resolution"])
    k = max(2, -(-n // RASTER_TILE_MAX))
    while n % k:                                  # the grid must divide the image
        k += 1
    ov = {"render": {"method": "raster", "allow_large": True}}
    paths = run_tiled(scene, out, f"{k}x{k}", local_workers=workers, overrides=ov, stream=io.StringIO())
    meta = json.loads(Path(paths["json"]).read_text(encoding="utf-8"))
    plan, prog = meta["tiled"]["plan"], progress_runs(out)[-1][1]
    per_worker = {}
    for t in prog["tiles"].values():
        if t.get("worker_pid") is not None:
            per_worker[t["worker_pid"]] = max(per_worker.get(t["worker_pid"], 0.0), t["peak_rss_mb"] or 0.0)
    return {"grid": f"{k}x{k}", "tile_px": plan["tile_px"][0], "halo_posts": round(plan["halo_m"] / plan["gsd_m"]),
            "far_field": plan["halo_parts"]["far_field"],
            "tile_s": [prog["tiles"][t["key"]]["seconds"] for t in plan["tiles"] if t["key"] in prog["tiles"]],
            "worker_peak_rss_mb": sorted(per_worker.values()), "tiles_per_worker": len(plan["tiles"]) / max(len(per_worker), 1),
            "driver_peak_rss_mb": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0, 1),
            "outputs": sorted(Path(v).name for v in paths.values())}


def _timed_raster_tiled(scene, out, workers=2):
    """Wall s of a fresh process running raster_tiled_job (the workers import this module), its record."""
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(ROOT), str(ROOT / "benchmarks")]))
    code = ("import json, sys\nimport bench_scaleout as b\n"
            "print('SSMC_RASTER_TILED', json.dumps(b.raster_tiled_job(sys.argv[1], sys.argv[2], int(sys.argv[3]))))\n")
    rc, out_s, err, wall, killed, hwm = _run_watched([sys.executable, "-c", code, str(scene), str(out), str(workers)],
                                                     env)
    shutil.rmtree(out, ignore_errors=True)
    if killed is not None:
        return {"wall_s": round(wall, 2), "peak_rss_mb": round(hwm, 1) if hwm else None, "method": None,
                "killed": killed}
    if rc != 0:
        raise SystemExit(f"tiled raster job failed: {err[-2000:]}")
    rec = json.loads(next(line.split(" ", 1)[1] for line in out_s.splitlines()
                          if line.startswith("SSMC_RASTER_TILED ")))
    rec.update(wall_s=round(wall, 2), peak_rss_mb=rec["driver_peak_rss_mb"], method="raster",
               tile_peak_rss_mb=rec["worker_peak_rss_mb"])
    return rec


def _fit(points):
    """Least-squares t = a + b px over [(px, t)] (a >= 0 clipped to 0 where negative)."""
    px = np.array([p for p, _ in points], float)
    ts = np.array([t for _, t in points], float)
    (a, b), *_ = np.linalg.lstsq(np.stack([np.ones_like(px), px], axis=1), ts, rcond=None)
    return {"a_s": float(max(a, 0.0)), "b_s_per_px": float(b), "points": len(points)}


#: part 6's methods: their default sizes (px a side; `--quick`: the second list) and chart labels
AREA_METHODS = {"raster": ([512, 1024, 2048], [256, 512]),
                "raster_tiled": ([1024, 2048, 4096, 8192], [512]),
                "deferred": ([256, 512, 1024], [128, 256]),
                "tiled": ([256, 512], [128])}
AREA_LABELS = {"raster": "raster method, untiled (no Blender)",
               "raster_tiled": "raster method, tiled (tiles of <= 2048 px, 2 workers)",
               "deferred": "untiled Cycles deferred", "tiled": "tiled Cycles (2x2, 2 workers)"}


def parse_sizes(items) -> dict:
    """--sizes METHOD=N[,N...] ... -> {method: [N, ...]} (px a side)."""
    out = {}
    for it in items or ():
        m, _, ns = it.partition("=")
        if m not in AREA_METHODS or not ns:
            raise SystemExit(f"--sizes {it!r}: expected METHOD=N[,N...] with METHOD one of {', '.join(AREA_METHODS)}")
        try:
            out[m] = [int(v) for v in ns.split(",") if v.strip()]
        except ValueError:
            raise SystemExit(f"--sizes {it!r}: N must be integers (px a side)") from None
        if not out[m] or min(out[m]) < 16:
            raise SystemExit(f"--sizes {it!r}: N must be >= 16 px")
    return out


def _previous_runs(previous, m):
    """The earlier results file's runs of method m, each with the UTC date of the run that measured it."""
    if not previous or m not in previous["results"].get("runs", {}):
        return []
    res = previous["results"]
    when = (res.get("reused", {}).get(m) or {}).get("created") or previous["meta"].get("created")
    return [dict(r, run_utc=r.get("run_utc") or when, measured=r.get("measured", True))
            for r in res["runs"][m]]


def area_chart(tmp, quick=False, methods=("raster", "deferred", "tiled"), previous=None, sizes_now=None):
    """Part 6 (module doc). methods: the ones measured now; the others' runs are taken from
    `previous` (the results of an earlier run, bench_scaleout_area.json: the Cycles paths' minutes
    need not be re-spent when only the raster method changed), marked in "reused". sizes_now
    ({method: [px a side]}, --sizes): measure only these sizes of those methods and keep the earlier
    run's points of the other sizes (a run adds points without redoing the others)."""
    sizes_now = sizes_now or {}
    runs, reused, sizes = {}, {}, {}
    for m, (full, small) in AREA_METHODS.items():
        prev = _previous_runs(previous, m)
        if m in methods:
            ns = sizes_now.get(m) or (small if quick else full)
            kept = [r for r in prev if r["n"] not in ns] if m in sizes_now else []
        else:
            ns, kept = [], prev
            if not prev:
                print(f"area: {m} not measured now and no earlier run of it: left out", flush=True)
                continue
        if kept:
            reused[m] = {"points_px_a_side": [r["n"] for r in kept], "run_utc": sorted({r["run_utc"] for r in kept}),
                         "created": previous["meta"].get("created"), "command": previous["meta"].get("command")}
        runs[m] = list(kept)
        # the largest first: the longest measurement starts while the machine is freshest
        for n in sorted(ns, reverse=True):
            print(f"area: {m} {n}x{n} px ...", flush=True)
            load0 = os.getloadavg()[0]
            if m == "raster_tiled":
                rec = _timed_raster_tiled(_area_scene(tmp, n, "auto"), tmp / f"o-{m}-{n}")
            else:
                meth = "auto" if m == "raster" else "deferred"
                # --allow-large: the size budget (8 GiB estimated peak) refuses 16 Mpx with 10 bands, untiled
                # and tiled alike; the flag changes no work, only lets the measurement run (and be killed at
                # MEM_FLOOR_MB)
                extra = ("--tiles", "2x2", "--local-workers", "2", "--allow-large") if m == "tiled" else ("--allow-large",)
                rec = _timed_render(_area_scene(tmp, n, meth), tmp / f"o-{m}-{n}", *extra)
            rec.update(n=n, px=n * n, measured=rec.get("killed") is None,
                       run_utc=time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
                       load_1min=[round(load0, 2), round(os.getloadavg()[0], 2)])
            shutil.rmtree(tmp / f"{'auto' if m.startswith('raster') else 'deferred'}-{n}-multispectral",
                          ignore_errors=True)
            runs[m].append(rec)
            print(f"  {rec['wall_s']} s, peak RSS {rec['peak_rss_mb']} MB ({rec['method']})"
                  + (f", per worker {rec['tile_peak_rss_mb']} MB" if "tile_peak_rss_mb" in rec else "")
                  + (f"; KILLED: {rec['killed']}" if rec.get("killed") else ""), flush=True)
        runs[m].sort(key=lambda r: r["px"])
        sizes[m] = [r["n"] for r in runs[m]]
    if "raster" in methods and "raster" not in sizes_now:
        n224 = sizes["raster"][1] if len(sizes["raster"]) > 1 else sizes["raster"][0]
        print(f"area: raster {n224}x{n224} px, 224 bands ...", flush=True)
        h = _timed_render(_area_scene(tmp, n224, "auto", "hyperspectral"), tmp / "o-h")
        h.update(n=n224, px=n224 * n224, bands=224, run_utc=time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()))
    else:
        h = dict(previous["results"]["hyperspectral_224"])
        h.setdefault("run_utc", (previous["results"].get("reused", {}).get("raster") or {}).get("created")
                     or previous["meta"].get("created"))
        n224 = h["n"]
    fit_runs = {m: [r for r in rs if r.get("measured", True)] for m, rs in runs.items()}
    fits = {m: _fit([(r["px"], r["wall_s"]) for r in rs]) for m, rs in fit_runs.items() if len(rs) >= 2}
    areas = [1 << 20, 1 << 22, 1 << 24, 1 << 26]             # 1, 4, 16, 64 Mpx
    table = {}
    for m, rs in fit_runs.items():
        table[m] = []
        for a in areas:
            r = next((r for r in rs if r["px"] == a), None)
            if r is not None:
                row = {"px": a, "wall_s": r["wall_s"], "measured": True, "peak_rss_mb": r["peak_rss_mb"],
                       "run_utc": r["run_utc"]}
                if "tile_peak_rss_mb" in r:
                    row["per_worker_peak_rss_mb"] = max(r["tile_peak_rss_mb"])
            elif m in fits:
                row = {"px": a, "wall_s": round(fits[m]["a_s"] + fits[m]["b_s_per_px"] * a, 1), "measured": False}
            else:
                continue
            table[m].append(row)
    r10 = next(r for r in runs["raster"] if r["n"] == n224)
    per10 = fits["raster"]["b_s_per_px"]
    per224 = per10 * (h["wall_s"] - fits["raster"]["a_s"]) / max(r10["wall_s"] - fits["raster"]["a_s"], 1e-9)
    total_px = 1e10
    proj = {"area": "100 km x 100 km at 1 m = 1e10 px",
            "core_hours_10_bands": round(total_px * per10 / 3600, 1),
            "core_hours_224_bands": round(total_px * per224 / 3600, 1),
            "target_10_bands_core_hours": 10.0,
            "per_px_s_10_bands": per10, "per_px_s_224_bands": per224,
            "assumptions": [
                "the raster method (no Blender process): the fitted cost per pixel b of t = a + b px over "
                f"the measured sizes {sizes['raster']} px a side (one process, one thread, numpy, this "
                "2-core machine shared with other work: pessimistic); the start-up a is paid once per task "
                "and left out (tasks of >= 4 Mpx make it < 5 %)",
                "224 bands: b scaled by the ratio of the 224-band to the 10-band wall time (minus a) at "
                f"{n224} px a side, measured once",
                "the test scene's relief (2.6 m): the horizon search and halo of a mountain DEM add the "
                "far-field pyramid once and a halo of NEAR_POSTS per block (core.render.raster), not measured here",
                "the area cut into tasks of >= 4 Mpx (e.g. 2048^2 px), each a raster render of its window "
                "plus halo (a tiled raster job: `render --tiles` with method raster, core.scale.rastertiles); the halo's extra pixels (NEAR_POSTS + 2 "
                "posts a side: a few % at 2048 px) and the mosaic writing are not counted",
                "no noise ([sensor.noise] off), no DN; the DEM and outputs on a shared file system without "
                "contention; core-hours = one core per task, one thread each"]}
    return {"sizes": sizes, "runs": runs, "hyperspectral_224": h, "fits": fits, "table_1_to_64_mpx": table,
            "projection": proj, "reused": reused,
            "products": "the default [output] products (EXR, preview, COG; the same outputs for every method)"}


# --- part 7: the raster method's whole pipeline per tile, CPU seconds per pixel (issue #30 item 1) ---

_CPU_LAUNCH = ("import resource, runpy, sys, time\n"
               "sys.argv = ['ssmc_addon'] + sys.argv[1:]\n"
               "try:\n    runpy.run_module('ssmc_addon', run_name='__main__')\n"
               "finally:\n    r = resource.getrusage(resource.RUSAGE_SELF)\n"
               "    print('SSMC_CPU_S', r.ru_utime + r.ru_stime, 'SSMC_PEAK_RSS_MB', r.ru_maxrss / 1024.0,"
               " file=sys.stderr)\n")

#: posts of overlap a tile of the raster method reads around itself (core.render.raster.halo_posts of the
#: near field: NEAR_POSTS + 2); the projection counts every tile's halo as rendered pixels
PIPELINE_TILE = 2048


#: [output] settings of the pipeline's cases: "all" (the default: EXR, preview, COG, ENVI for >= 11
#: bands), "cog" (the map product alone: the COG, render.json and the STAC Item) and "cog_zstd" (the
#: same with cog_compression "zstd")
PIPELINE_PRODUCTS = {"all": "", "cog": 'products = ["cog"]\n',
                     "cog_zstd": 'products = ["cog"]\ncog_compression = "zstd"\n'}


def _pipeline_scene(tmp, n, dem, noise, preset="multispectral", products="all"):
    """A 10-band (preset multispectral; `preset` hyperspectral: 224 bands) nadir raster scene of n x n posts of 1 m: `dem` "low" (the
    tests/scaleout_scene.py hills, 2.6 m relief) or "hills300" (tools/make_synthetic_scene.fractal_dem,
    300 m relief, seed 30, beta 3.6), sun 35 deg high (azimuth 150), [sensor.noise] on or off."""
    from ssmc_addon.core.terrain.rasters import write_geotiff
    folder = tmp / f"p-{dem}-{n}-{int(noise)}-{preset}-{products}"
    out_cfg = PIPELINE_PRODUCTS[products]
    extra = 'method = "auto"\n' + (f"[output]\n{out_cfg}" if out_cfg else "")
    scene = make_scene(folder, n=n, tile=(256, 256), extra=extra)
    if dem == "hills300":
        import importlib.util
        spec = importlib.util.spec_from_file_location("mss", ROOT / "tools" / "make_synthetic_scene.py")
        mod = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(mod)
        z = 100.0 + mod.fractal_dem(n, 300.0, 30, 3.6)
        write_geotiff(folder / "dem.tif", z.astype(np.float32), x_ul=500000.0, y_ul=4000000.0, sx=1.0, sy=1.0,
                      epsg=32616, tile=(256, 256), compression="zlib")
    text = scene.read_text().replace('preset = "rgb"', f'preset = "{preset}"')
    text = text.replace("azimuth_deg = 80.0", "azimuth_deg = 150.0").replace("elevation_deg = 15.0",
                                                                          "elevation_deg = 35.0")
    if noise:
        text += "[sensor.noise]\nenabled = true\nmtf_nyquist = 0.3\n"
    scene.write_text(text, encoding="utf-8")
    return scene


def _pipeline_run(scene, out, pythonpath):
    env = dict(os.environ, PYTHONPATH=str(pythonpath))
    t = time.perf_counter()
    p = subprocess.run([sys.executable, "-c", _CPU_LAUNCH, "render", str(scene), "--out", str(out)],
                       capture_output=True, text=True, env=env, cwd=str(pythonpath))   # -c puts the cwd first
    wall = time.perf_counter() - t
    if p.returncode != 0:
        raise SystemExit(f"render failed: {p.stderr[-2000:]}")
    line = next(ln for ln in p.stderr.splitlines() if ln.startswith("SSMC_CPU_S"))
    cpu, rss = float(line.split()[1]), float(line.split()[3])
    meta = json.loads((Path(out) / "render.json").read_text())
    info = meta["render"]["passes"][0]["raster"] if meta["render"].get("passes") else {}
    shutil.rmtree(out, ignore_errors=True)
    return {"wall_s": round(wall, 2), "cpu_s": round(cpu, 2), "peak_rss_mb": round(rss, 1),
            "core_seconds": info.get("seconds"), "halo_posts": info.get("halo_posts"),
            "far_field": info.get("far_field"), "method": meta["render"].get("method")}


def pipeline(tmp, n=PIPELINE_TILE, repeats=2, pythonpath=ROOT, preset="multispectral",
             products=("all", "cog", "cog_zstd")):
    """Part 7 (module doc): the best of `repeats` fresh `render` processes per case; CPU s per px.
    preset "hyperspectral" (224 bands): the 300 m case without noise only. products: the
    PIPELINE_PRODUCTS variants run for every case."""
    cases = [("low", False), ("hills300", False), ("hills300", True)]
    if preset != "multispectral":
        cases = [("hills300", False)]
    rows = []
    for (dem, noise), prod in [(c, p) for c in cases for p in products]:
        scene = _pipeline_scene(tmp, n, dem, noise, preset, prod)
        recs = [_pipeline_run(scene, tmp / f"o-{dem}-{int(noise)}-{prod}-{k}", pythonpath) for k in range(repeats)]
        best = min(recs, key=lambda r: r["cpu_s"])
        best.update(dem=dem, noise=noise, n=n, preset=preset, products=prod, px=n * n,
                    cpu_s_all=[r["cpu_s"] for r in recs],
                    cpu_s_per_px=best["cpu_s"] / (n * n), px_per_cpu_s=round(n * n / best["cpu_s"]))
        rows.append(best)
        print(f"pipeline {dem} noise {'on' if noise else 'off'} products {prod} {n}x{n} px, {preset}: CPU {best['cpu_s']} s "
              f"(runs {best['cpu_s_all']}), wall {best['wall_s']} s, render core {best['core_seconds']} s, "
              f"{best['px_per_cpu_s']:,} px per CPU-s, peak RSS {best['peak_rss_mb']} MB", flush=True)
    halo = rows[-1]["halo_posts"] or 258           # the 300 m case: the near field + 2
    over = ((n + 2 * halo) / n) ** 2
    proj = {}
    for r in rows:
        key = f"{r['dem']}_noise_{'on' if r['noise'] else 'off'}_products_{r['products']}"
        nbs = "10_bands" if preset == "multispectral" else "224_bands"
        proj[key] = {f"core_hours_{nbs}": round(1e10 * r["cpu_s_per_px"] / 3600, 1),
                     f"core_hours_{nbs}_if_the_halo_were_rendered": round(1e10 * r["cpu_s_per_px"] * over / 3600, 1)}
    return {"tile_px": n, "rows": rows, "halo_posts": halo, "halo_overhead": round(over, 3),
            "projection_1e10_px": proj, "target_core_hours_10_bands": 10.0,
            "assumptions": [
                f"100 km x 100 km at 1 m = 1e10 px cut into tiles of {n} x {n} px, each one process of the "
                "raster method (method auto) on its window plus a halo of halo_posts posts a side, the halo "
                "read but not rendered (core.render.raster.raster_geometry(inner=), as a Dask block does): the "
                f"measured process renders the tile alone (a rendered halo would cost x{over:.2f}, also "
                "given); the halo's DEM read, the far-field pyramid of the whole area (computed once, 1/64 "
                "of the posts) and the mosaic of the tiles' outputs are not counted",
                "CPU seconds (user + system) of the whole process: Python start-up and imports, scene load, DEM "
                "read, normals, horizons, sky view, 10 bands, noise where on, the outputs written: products "
                "'all' = EXR + COG + preview (+ ENVI cube at >= 11 bands) + STAC + render.json, products 'cog' = "
                "the COG + STAC + render.json ([output] products = [\"cog\"]: the map product alone), products "
                "'cog_zstd' = the same with [output] cog_compression = \"zstd\"; one thread; the best of the repeats (this 2-core machine is shared with other work: "
                "CPU time is inflated by contention too, less than wall time)",
                "the DEM: 'low' = the tests/scaleout_scene.py hills (2.6 m relief: short searches), 'hills300' = "
                "a 300 m relief fractal (the sky search 1.4 km, the far field on); a mountain adds only "
                "far-field reads (the halo stays NEAR_POSTS + 2)"]}


def _pipeline_main(args, tmp):
    prods = tuple(p.strip() for p in args.products.split(",") if p.strip())
    if any(p not in PIPELINE_PRODUCTS for p in prods):
        raise SystemExit(f"--products: expected some of {', '.join(PIPELINE_PRODUCTS)}")
    res = pipeline(tmp, n=args.n if args.n != 160 else PIPELINE_TILE, repeats=args.repeats, preset=args.preset,
                   products=prods)
    meta = {"command": "python benchmarks/bench_scaleout.py " + " ".join(sys.argv[1:]), "platform": platform.platform(),
            "cpus": os.cpu_count(), "load_average": list(os.getloadavg())}
    name = "bench_scaleout_pipeline.json" if args.preset == "multispectral" else f"bench_scaleout_pipeline_{args.preset}.json"
    write_results(OUT / name, {"meta": meta, "results": res})
    print(json.dumps(res["projection_1e10_px"], indent=1))
    print(f"wrote {OUT / name}")
    return 0


# --- part 8: a mountain through the tiled Cycles path, 4 x 4 tiles, one worker killed (issue #30) ---

MOUNTAIN_N, MOUNTAIN_DX = 680, 100.0        # 68 km at 100 m posts: 4 x 4 tiles of 17 km hold the halo


def _mountain_scene(folder, noise):
    """Two peaks and a ridge, 1.65 km of relief, on 680 x 680 posts of 100 m (EPSG:32616); sun 35 deg
    high from azimuth 120; 3 bands (rgb), 4 samples, method deferred; noise (seed 3, SNR 80, read
    noise 4 e-, PSF MTF 0.3) on or off. The sky search is 10 x relief (16.4 km) and a tile must hold
    the halo: with 4 x 4 tiles the grid's side must be >= 40 x relief + 8 posts."""
    from tests.scaleout_scene import write_scene
    n, dx = MOUNTAIN_N, MOUNTAIN_DX
    y, x = np.mgrid[0:n, 0:n].astype(float) * dx
    z = (1650.0 * np.exp(-(((x - 24000) / 9000) ** 2 + ((y - 30000) / 7000) ** 2))
         + 900.0 * np.exp(-(((x - 44000) / 6000) ** 2 + ((y - 20000) / 9000) ** 2))
         + 300.0 * np.exp(-(((x - y) / 2500) ** 2)) + 200.0)
    extra = ("[sensor.noise]\nenabled = true\nseed = 3\nsnr = 80.0\nread_noise_e = 4.0\nmtf_nyquist = 0.3\n"
             if noise else "")
    scene = write_scene(folder, z, np.where(x < 32000, 4, 5), name="mountain-tiles", azimuth_deg=120.0,
                        elevation_deg=35.0, spacing_m=dx, samples=4, tile=(256, 256),
                        extra='method = "deferred"\n' + extra)
    return scene, z


def _horizon_error(z, dx, sky_m, n_posts=120, seed=1):
    """The tiled path's sky horizons (the full-resolution march of skyview.horizon_tan: SKY_AZIMUTHS
    sectors, growth SKY_GROWTH, the plan's search distance) against brute force (scipy's bilinear
    interpolation in 1/4-cell steps from 1 cell out; tests/core/test_raster_render._brute_tan) at
    n_posts random posts: |dh| p50 / p99 / max (deg) and V_d's max difference."""
    from ssmc_addon.core.terrain import skyview
    from tests.core.test_raster_render import _brute_tan
    rng = np.random.default_rng(seed)
    rows, cols = rng.integers(0, z.shape[0], n_posts), rng.integers(0, z.shape[1], n_posts)
    phis = skyview.azimuths(skyview.SKY_AZIMUTHS)
    got = skyview.horizon_tan(z, dx, phis, max_distance_m=sky_m, growth=skyview.SKY_GROWTH)[:, rows, cols]
    # brute force over the same search distance (the halo's premise: terrain beyond it is cut off)
    brute = []
    for phi in phis:
        t = _brute_tan(z, dx, rows, cols, phi, step=0.25)
        brute.append(t)
    brute = np.stack(brute)
    e = np.degrees(np.abs(np.arctan(got) - np.arctan(brute)))
    nrm = skyview.facet_normals(z, dx)[rows, cols]
    dv = np.abs(skyview.view_factor(np.arctan(got), phis, nrm) - skyview.view_factor(np.arctan(brute), phis, nrm))
    return {"posts": n_posts, "sectors": int(phis.size), "p50_deg": float(np.percentile(e, 50)),
            "p99_deg": float(np.percentile(e, 99)), "max_deg": float(e.max()), "v_d_max_abs": float(dv.max()),
            "note": "brute force searches the whole grid, the march stops at the sky search distance "
                    "(1 % of V_d by construction)"}


def mountain(tmp):
    """Part 8 (module doc): noise off and on, the untiled deferred render and 4 x 4 tiles on a
    LocalCluster of 2 workers with one SIGKILLed mid-tile; every EXR channel compared."""
    from ssmc_addon.core.files.outputs import read_exr
    from ssmc_addon.core.scale.scaleout import plan_tiles
    from ssmc_addon.core.render.scene import load_scene
    from tests.scaleout_scene import run_killing_one_worker
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    res = {"grid_posts": [MOUNTAIN_N, MOUNTAIN_N], "spacing_m": MOUNTAIN_DX, "runs": []}
    for noise in (False, True):
        scene, z = _mountain_scene(tmp / f"m{int(noise)}", noise)
        plan = plan_tiles(load_scene(scene), (4, 4))
        res.update(relief_m=float(np.ptp(z)), halo_m=plan.halo_m, halo_posts=plan.halo_m / MOUNTAIN_DX,
                   halo_parts=plan.halo_parts, tile_px=MOUNTAIN_N // 4,
                   largest_window_posts=max((t.window[1] - t.window[0]) * (t.window[3] - t.window[2])
                                            for t in plan.tiles))
        t = time.perf_counter()
        whole = subprocess.run([sys.executable, "-m", "ssmc_addon", "render", str(scene), "--out",
                                str(tmp / f"w{int(noise)}")], capture_output=True, text=True, env=env, cwd=ROOT)
        t_whole = time.perf_counter() - t
        if whole.returncode != 0:
            raise SystemExit(f"untiled render failed: {whole.stderr[-2000:]}")
        out = tmp / f"t{int(noise)}"
        t = time.perf_counter()
        job, killed, killed_key = run_killing_one_worker(
            [sys.executable, "-m", "ssmc_addon", "render", str(scene), "--out", str(out), "--tiles", "4x4",
             "--local-workers", "2"], out, env, timeout=3600)
        t_tiled = time.perf_counter() - t
        if job.returncode != 0:
            raise SystemExit(f"tiled render failed: {job.stderr[-2000:]}")
        a, _h, _m = read_exr(tmp / f"w{int(noise)}" / "radiance.exr")
        b, _h, _m = read_exr(out / "radiance.exr")
        diff = {k: float(np.nanmax(np.abs(a[k].astype(float) - b[k].astype(float)))) if a[k].size else 0.0
                for k in sorted(a)}
        equal = all(np.array_equal(a[k], b[k], equal_nan=True) for k in a) and sorted(a) == sorted(b)
        with np.errstate(invalid="ignore", divide="ignore"):
            rel = max(float(np.nanmax(np.abs(a[k].astype(float) - b[k].astype(float)) / np.abs(a[k].astype(float))))
                      for k in a if k.startswith("radiance."))
        prog = progress_runs(out)[-1][1]
        rec = {"noise": noise, "untiled_wall_s": round(t_whole, 1), "tiled_wall_s": round(t_tiled, 1),
               "killed_worker_pid": killed, "killed_tile": killed_key, "failed_attempts": prog.get("failed_attempts"),
               "channels": len(a), "bit_equal_all_channels": bool(equal), "max_abs_diff": max(diff.values()),
               "max_abs_diff_per_channel": diff, "radiance_max_rel_diff": rel,
               "unequal_channels": sorted(k for k in a if not np.array_equal(a[k], b[k], equal_nan=True))}
        res["runs"].append(rec)
        print(f"mountain noise {'on' if noise else 'off'}: untiled {rec['untiled_wall_s']} s, 4x4 tiled "
              f"{rec['tiled_wall_s']} s (worker {killed} killed, failed attempts {rec['failed_attempts']}); "
              f"{len(a)} channels bit-equal: {equal} (radiance max relative difference {rel:.3g})", flush=True)
        shutil.rmtree(out, ignore_errors=True)
        shutil.rmtree(tmp / f"w{int(noise)}", ignore_errors=True)
    res["horizon_vs_brute_force"] = _horizon_error(z, MOUNTAIN_DX, res["halo_parts"]["sky_search_m"])
    print(f"mountain: relief {res['relief_m']:.0f} m, halo {res['halo_m']:.0f} m = {res['halo_posts']:.0f} posts "
          f"(tiles of {res['tile_px']} px), horizons vs brute force {res['horizon_vs_brute_force']}", flush=True)
    return res


def _mountain_main(args, tmp):
    res = mountain(tmp)
    meta = {"command": "python benchmarks/bench_scaleout.py " + " ".join(sys.argv[1:]), "platform": platform.platform(),
            "cpus": os.cpu_count(), "load_average": list(os.getloadavg())}
    write_results(OUT / "bench_scaleout_mountain.json", {"meta": meta, "results": res})
    print(f"wrote {OUT / 'bench_scaleout_mountain.json'}")
    return 0


def _area_main(args, tmp):
    methods = tuple(m.strip() for m in args.methods.split(",") if m.strip())
    bad = [m for m in methods if m not in AREA_METHODS]
    if bad:
        raise SystemExit(f"--methods: unknown {', '.join(bad)} (known: {', '.join(AREA_METHODS)})")
    sizes_now = parse_sizes(args.sizes)
    if set(sizes_now) - set(methods):
        raise SystemExit(f"--sizes names {', '.join(sorted(set(sizes_now) - set(methods)))}, not in --methods")
    prev_path = OUT / "bench_scaleout_area.json"
    previous = json.loads(prev_path.read_text()) if prev_path.is_file() else None
    res = area_chart(tmp, quick=args.quick, methods=methods, previous=previous, sizes_now=sizes_now)
    print(json.dumps(res["projection"], indent=1))
    meta = {"command": "python benchmarks/bench_scaleout.py " + " ".join(sys.argv[1:]),
            "machine": platform.platform(), "cpus": os.cpu_count(), "python": sys.version.split()[0],
            "load_average": list(os.getloadavg()), "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}
    write_results(OUT / "bench_scaleout_area.json", {"meta": meta, "results": res})
    plt = pyplot()
    fig, ax = plt.subplots(1, 2, figsize=(11, 4.5))
    xs = np.geomspace(min(r["px"] for rs in res["runs"].values() for r in rs), 1 << 26, 50)
    for m, rs in res["runs"].items():
        ok = [r for r in rs if r.get("measured", True)]
        line, = ax[0].plot([r["px"] / 1e6 for r in ok], [r["wall_s"] for r in ok], "o", label=AREA_LABELS[m] + ": measured")
        c = line.get_color()
        f = res["fits"].get(m)
        if f:
            ax[0].plot(xs / 1e6, f["a_s"] + f["b_s_per_px"] * xs, "--", color=c, lw=1)
            ext = [t for t in res["table_1_to_64_mpx"].get(m, []) if not t["measured"]]
            ax[0].plot([t["px"] / 1e6 for t in ext], [t["wall_s"] for t in ext], "x", color=c, ms=8, mew=1.5)
        for r in rs:
            if r.get("killed"):
                ax[0].annotate("killed: memory", (r["px"] / 1e6, r["wall_s"]), color=c, fontsize=7)
        ax[1].plot([r["px"] / 1e6 for r in ok], [r["peak_rss_mb"] for r in ok], "o-", color=c,
                   label=AREA_LABELS[m] + (": job / driver process" if m.endswith("tiled") else ""))
        if m.endswith("tiled"):
            ax[1].plot([r["px"] / 1e6 for r in ok], [max(r["tile_peak_rss_mb"]) for r in ok], "s:", color=c,
                       label=AREA_LABELS[m].split(" (")[0] + ": per worker" + (" (tile bpy process)" if m == "tiled" else ""))
    ax[0].plot([], [], "kx", label="extrapolated (fit t = a + b px, dashed)")
    for a in (1, 4, 16, 64):
        ax[0].axvline(a, color="0.85", lw=0.8)
    ax[0].set(xscale="log", yscale="log", xlabel="image area (Mpx, 10 bands)", ylabel="wall time (s)",
              title="wall time: measured (dots), extrapolated (crosses)")
    ax[1].set(xscale="log", yscale="log", xlabel="image area (Mpx)", ylabel="peak RSS (MB)",
              title="memory per process (measured)")
    ax[0].legend(fontsize=6)
    ax[1].legend(fontsize=6)
    fig.tight_layout()
    write_png(OUT / "bench_scaleout_area.png", fig, dpi=110)
    print(f"wrote {OUT / 'bench_scaleout_area.json'} and {OUT / 'bench_scaleout_area.png'}")
    return 0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=160, help="image / DEM side of the tiled job (px = m)")
    ap.add_argument("--dem-n", type=int, default=8192, help="side of the DEM for the window-read test")
    ap.add_argument("--part", choices=("all", "budget", "area", "pipeline", "mountain"), default="all",
                    help="budget: only part 5, added to the saved results; area: part 6, its own files; "
                         "pipeline: part 7, mountain: part 8, their own files")
    ap.add_argument("--repeats", type=int, default=2, help="pipeline: fresh processes per case (the best counts)")
    ap.add_argument("--quick", action="store_true", help="area: smaller sizes (a smoke run)")
    ap.add_argument("--methods", default="raster,raster_tiled,deferred,tiled",
                    help="area: the methods measured now (comma-separated: raster, raster_tiled, deferred, tiled); "
                         "the others' runs are reused from the earlier benchmarks/results/bench_scaleout_area.json "
                         "(recorded as 'reused')")
    ap.add_argument("--sizes", nargs="+", default=None, metavar="METHOD=N[,N...]",
                    help="area: measure only these sizes (px a side) of these methods (each also in --methods) "
                         "and keep the earlier results file's points of their other sizes")
    ap.add_argument("--products", default="all,cog,cog_zstd",
                    help="pipeline: the [output] variants run for every case (comma-separated): all (EXR, preview, "
                         "COG, ENVI), cog (the COG alone), cog_zstd (the COG alone, ZSTD)")
    ap.add_argument("--preset", choices=("multispectral", "hyperspectral"), default="multispectral",
                    help="pipeline: the band preset (hyperspectral: 224 bands, the 300 m case only, its own "
                         "results file)")
    args = ap.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="ssmc_bench_scaleout_"))
    if args.part in ("pipeline", "mountain"):
        try:
            return (_pipeline_main if args.part == "pipeline" else _mountain_main)(args, tmp)
        finally:
            shutil.rmtree(tmp, ignore_errors=True)
    if args.part == "area":
        try:
            return _area_main(args, tmp)
        finally:
            shutil.rmtree(tmp, ignore_errors=True)
    if args.part == "budget":
        try:
            res = budget_render(args.n, tmp)
        finally:
            shutil.rmtree(tmp, ignore_errors=True)
        print(json.dumps(res, indent=1))
        doc = json.loads((OUT / "bench_scaleout.json").read_text())
        doc["results"]["dem_budget_render"] = res
        doc["meta"]["command_budget"] = "python benchmarks/bench_scaleout.py " + " ".join(sys.argv[1:])
        write_results(OUT / "bench_scaleout.json", doc)
        return 0
    try:
        scene = make_scene(tmp / "s", n=args.n)
        runs = []
        for workers in (1, 2):
            print(f"tiled job {args.n}x{args.n} px, 2x2 tiles, {workers} worker(s) ...", flush=True)
            runs.append(_job(scene, tmp / f"out{workers}", "2x2", workers))
            print(f"  {runs[-1]['wall_s']} s; tiles {runs[-1]['tile_s']} s", flush=True)
        small = make_scene(tmp / "small", n=args.n // 2)
        mem = [_job(small, tmp / "o_small", "2x2", 2), runs[1], _job(scene, tmp / "o_one", "1x1", 1)]
        sizes = [args.n // 4, args.n // 2, args.n]
        rss = [{"tile_px": s, "peak_rss_mb": max(m["tile_peak_rss_mb"]), "tile_s": round(float(np.median(m["tile_s"])), 2)}
               for s, m in zip(sizes, mem)]
        for r in rss:
            print(f"  tile {r['tile_px']} px: peak RSS {r['peak_rss_mb']} MB, {r['tile_s']} s", flush=True)
        print(f"DEM window reads on a {args.dem_n}^2 DEM ...", flush=True)
        dm = dem_memory(args.dem_n, tmp)
        print("  " + json.dumps(dm), flush=True)
        # fit start-up + per-pixel cost to the three tile sizes (least squares over px incl. halo)
        halo = json.loads((tmp / "out2" / "render.json").read_text())["tiled"]["plan"]["halo_m"]
        px = np.array([min(s + 2 * halo, args.n) ** 2 for s in sizes], float)
        ts = np.array([r["tile_s"] for r in rss])
        A = np.stack([np.ones_like(px), px], axis=1)
        (start, per_px), *_ = np.linalg.lstsq(A, ts, rcond=None)
        per = {"start_s": float(max(start, 0.0)), "per_px_s": float(max(per_px, 1e-9))}
        proj = projection(per, 1024, halo)
        print("projection: " + json.dumps(proj, indent=1), flush=True)
        results = {"workers": runs, "speedup_2_vs_1": round(runs[0]["wall_s"] / runs[1]["wall_s"], 2),
                   "memory_per_tile": rss, "dem_window": dm, "fit": per, "projection": proj}
        meta = {"command": "python benchmarks/bench_scaleout.py " + " ".join(sys.argv[1:]),
                "machine": platform.platform(), "cpus": os.cpu_count(), "python": sys.version.split()[0],
                "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}
        OUT.mkdir(parents=True, exist_ok=True)
        write_results(OUT / "bench_scaleout.json", {"meta": meta, "results": results})
        plt = pyplot()
        fig, ax = plt.subplots(1, 2, figsize=(9, 3.5))
        ax[0].bar(["1 worker", "2 workers"], [r["wall_s"] for r in runs])
        ax[0].set_ylabel("wall s (2x2 tiles)")
        ax[0].set_title(f"{args.n}x{args.n} px tiled job")
        ax[1].plot([r["tile_px"] for r in rss], [r["peak_rss_mb"] for r in rss], "o-")
        ax[1].set_xlabel("tile side (px)")
        ax[1].set_ylabel("peak RSS per tile process (MB)")
        fig.tight_layout()
        write_png(OUT / "bench_scaleout.png", fig, dpi=110)
        print(f"wrote {OUT / 'bench_scaleout.json'} and {OUT / 'bench_scaleout.png'}")
        print(f"speed-up 2 vs 1 workers: {results['speedup_2_vs_1']}x")
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
