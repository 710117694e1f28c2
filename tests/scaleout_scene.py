"""A small synthetic scene for tiled renders (tests/core/test_scaleout_plan.py,
tests/render/test_scaleout_tiles.py, benchmarks/bench_scaleout.py): a projected GeoTIFF DEM stored in
16 x 16 tiles (deflate) with two Gaussian bumps whose cast shadows cross the seams of a 2 x 2 grid
(the first crosses the vertical seam at column n/2, the second the horizontal one at row n/2; sun
from azimuth 80 deg at 15 deg elevation), a GeoTIFF class map on the same grid (codes 4 | 5 west |
east, 11 in the south), 1 m spacing, the camera's pixels = the DEM samples. `write_scene` writes such a
folder from any DEM and class map (also the mountains of tests/render/test_scalemtn_tiles.py and
benchmarks/bench_scaleout.py)."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import time
from pathlib import Path

import numpy as np

from ssmc_addon.core.terrain.rasters import write_geotiff


def make_scene(folder, n: int = 80, *, samples: int = 4, extra: str = "", tile=(16, 16),
               relief: float = 1.0) -> Path:
    """The scene file in `folder` (module doc); `relief` scales the bumps (and so the halo)."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    y, x = np.mgrid[0:n, 0:n].astype(float) * (80.0 / n)       # the same relief at any size
    z = (100.0 + relief * (2.0 * np.exp(-(((x - 43) / 2.5) ** 2 + ((y - 30) / 6.0) ** 2))
                           + 1.5 * np.exp(-(((x - 25) / 3.0) ** 2 + ((y - 40) / 2.0) ** 2)) + 0.01 * x))
    cm = np.where(x < 50, 4, 5).astype(np.int16)
    cm[y > 60] = 11
    return write_scene(folder, z, cm, name="tiles-test", azimuth_deg=80.0, elevation_deg=15.0, spacing_m=1.0,
                       samples=samples, tile=tile, extra=extra)


def write_scene(folder, z, classes, *, name: str, azimuth_deg: float, elevation_deg: float, spacing_m: float,
                samples: int = 4, tile=(16, 16), extra: str = "") -> Path:
    """A scene folder for tiled renders: `z` (elevation, m; square, n x n posts of `spacing_m` m) as
    dem.tif (float32) and `classes` (SSMC codes) as classes.tif (int16), both GeoTIFFs in EPSG:32616
    with the upper-left corner at (500000, 4000000) m, stored in `tile` tiles (zlib); and scene.toml:
    sun from `azimuth_deg` at `elevation_deg` (deg), preset rgb, n x n px of `spacing_m` m (the
    camera's pixels = the posts), `samples` samples, 1 thread, then the lines `extra` (in [render]
    unless they open a table). Returns the scene file's path."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    n = z.shape[0]
    geo = dict(x_ul=500000.0, y_ul=4000000.0, sx=spacing_m, sy=spacing_m, epsg=32616, tile=tile, compression="zlib")
    write_geotiff(folder / "dem.tif", z.astype(np.float32), **geo)
    write_geotiff(folder / "classes.tif", classes.astype(np.int16), **geo)
    (folder / "scene.toml").write_text(f"""schema = 1
name = "{name}"
[terrain]
dem = "dem.tif"
classmap = "classes.tif"
[sun]
azimuth_deg = {azimuth_deg}
elevation_deg = {elevation_deg}
[sensor]
preset = "rgb"
[camera]
resolution = [{n}, {n}]
gsd_m = {spacing_m}
[render]
samples = {samples}
threads = 1
{extra}""", encoding="utf-8")
    return folder / "scene.toml"


def tile_processes(out):
    """The tile bpy processes (blender.tile_render) of the job writing into `out`."""
    import psutil
    found = []
    for p in psutil.process_iter(["pid", "ppid", "cmdline"]):
        cl = p.info.get("cmdline") or []
        if "ssmc_addon.blender.tile_render" in cl and any(str(out) in a for a in cl):
            found.append(p.info)
    return found


def run_killing_one_worker(cmd, out, env, *, timeout=600):
    """Run the tiled job `cmd` and SIGKILL the Dask worker of the first tile seen rendering (mid-tile).
    Returns (completed process-like (returncode, stdout, stderr), killed worker pid, killed tile key)."""
    job = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    killed = killed_key = None
    t0 = time.monotonic()
    while killed is None and job.poll() is None and time.monotonic() - t0 < 300:
        if tile_processes(out):
            time.sleep(0.5)                      # mid-tile: its bpy process is importing / rendering
            procs = tile_processes(out)          # one still running now
            if procs:
                killed = procs[0]["ppid"]        # the Dask worker running this tile
                killed_key = json.loads(procs[0]["cmdline"][-1])["key"]
                os.kill(killed, signal.SIGKILL)
        time.sleep(0.2)
    stdout, stderr = job.communicate(timeout=timeout)
    return subprocess.CompletedProcess(cmd, job.returncode, stdout, stderr), killed, killed_key


def progress_runs(out):
    """The tiled job's progress files (tiles/progress/run-*.json), oldest first: (name, document)."""
    d = Path(out) / "tiles" / "progress"
    return [(p.name, json.loads(p.read_text(encoding="utf-8"))) for p in sorted(d.iterdir())]


def split_dem(src, folder, grid=(2, 2), *, buffer=2, skip=(), epsg=32616, nodata=None):
    """Cut the GeoTIFF DEM `src` into grid[0] x grid[1] GeoTIFF tiles in `folder` (as lidar ships:
    each tile with `buffer` samples of overlap into its neighbours; tiles (ix, iy) in `skip` left
    out), on the source's grid. Returns the tile paths."""
    from ssmc_addon.core.terrain.rasters import read_geotiff
    z, g = read_geotiff(src)
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    ny, nx = z.shape
    N, M = grid
    out = []
    for iy in range(M):
        for ix in range(N):
            if (ix, iy) in skip:
                continue
            r0, r1 = max(0, iy * ny // M - buffer), min(ny, (iy + 1) * ny // M + buffer)
            c0, c1 = max(0, ix * nx // N - buffer), min(nx, (ix + 1) * nx // N + buffer)
            p = folder / f"dem_{ix}_{iy}.tif"
            write_geotiff(p, z[r0:r1, c0:c1], x_ul=g["x0"] - g["sx"] / 2 + c0 * g["sx"],
                          y_ul=g["y0"] + g["sy"] / 2 - r0 * g["sy"], sx=g["sx"], sy=g["sy"], epsg=epsg,
                          nodata=nodata, tile=(16, 16), compression="zlib")
            out.append(p)
    return out
