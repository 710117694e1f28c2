"""Seeded held-out scenes for the accuracy estimate (issue #27): rough relief, mixed materials.

    ./ssmc py tools/make_heldout_scene.py OUT_DIR --seed S [--relief-deg 50] [--sun-elev 25]
        [--view-zenith 35] [--view-azimuth 200] [--px 48] [--codes 11,10,902,903] [--bands rgb]

Writes OUT_DIR/dem.tif, classes.tif (projected GeoTIFFs, 0.5 m posts) and scene.toml. Elevation (m):
seeded Gaussian noise smoothed at three scales (2, 4 and 8 posts), scaled so that the steepest
slope between posts is `relief_deg`; class map: seeded Voronoi cells of `codes` (mixed material
edges). The camera's GSD is 1 m, twice the DEM's post spacing, so the renderer's default mesh (1x
the camera's GSD) is a decimation of the DEM. No scene of the bounds table or of
tests/render/test_render_auto_accuracy.py is made this way; benchmarks/bench_accuracy.py and the
tests use disjoint seeds (the benchmark's are HELDOUT_SEEDS).
"""
from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402

#: seeds only the held-out benchmark uses (benchmarks/bench_accuracy.py); tests use others
HELDOUT_SEEDS = (2701, 2702, 2703, 2704, 2705)
POST_M = 0.5
GSD_M = 1.0


def _smooth(a, sigma):
    from scipy.ndimage import gaussian_filter
    return gaussian_filter(a, sigma, mode="reflect")


def make_scene(folder, *, seed: int, relief_deg: float = 50.0, sun_elevation_deg: float = 25.0,
               sun_azimuth_deg: float = 135.0, view_zenith_deg: float = 35.0, view_azimuth_deg: float = 200.0,
               px: int = 48, codes=(11, 10, 902, 903), preset: str = "rgb", name: str | None = None) -> Path:
    """The scene file in `folder` (module doc). Returns its path."""
    from ssmc_addon.core.terrain.rasters import write_geotiff
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    n = int(round(px * GSD_M / POST_M)) + 8          # the camera's footprint and a margin
    z = sum(w * _smooth(rng.normal(size=(n, n)), s) for w, s in ((1.0, 2.0), (2.0, 4.0), (4.0, 8.0)))
    gy, gx = np.gradient(z, POST_M)
    z = z * (math.tan(math.radians(relief_deg)) / float(np.hypot(gx, gy).max())) + 100.0
    k = len(codes) * 3
    cy, cx = rng.uniform(0, n, k), rng.uniform(0, n, k)
    yy, xx = np.mgrid[0:n, 0:n]
    d = (yy[..., None] - cy) ** 2 + (xx[..., None] - cx) ** 2
    cm = np.asarray(codes, np.int16)[np.argmin(d, axis=-1) % len(codes)]
    geo = dict(x_ul=500000.0, y_ul=4000000.0, sx=POST_M, sy=POST_M, epsg=32616)
    write_geotiff(folder / "dem.tif", z.astype(np.float32), **geo)
    write_geotiff(folder / "classes.tif", cm, **geo)
    (folder / "scene.toml").write_text(f"""schema = 1
name = "{name or f'heldout-{seed}'}"
description = "seeded held-out scene (tools/make_heldout_scene.py --seed {seed})"
[terrain]
dem = "dem.tif"
classmap = "classes.tif"
[sun]
azimuth_deg = {sun_azimuth_deg}
elevation_deg = {sun_elevation_deg}
[sensor]
preset = "{preset}"
[camera]
view_zenith_deg = {view_zenith_deg}
view_azimuth_deg = {view_azimuth_deg}
resolution = [{px}, {px}]
gsd_m = {GSD_M}
[render]
samples = 4
threads = 1
""", encoding="utf-8")
    return folder / "scene.toml"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("out")
    ap.add_argument("--seed", type=int, required=True)
    ap.add_argument("--relief-deg", type=float, default=50.0)
    ap.add_argument("--sun-elev", type=float, default=25.0)
    ap.add_argument("--view-zenith", type=float, default=35.0)
    ap.add_argument("--view-azimuth", type=float, default=200.0)
    ap.add_argument("--px", type=int, default=48)
    ap.add_argument("--codes", default="11,10,902,903")
    ap.add_argument("--bands", default="rgb")
    a = ap.parse_args(argv)
    p = make_scene(a.out, seed=a.seed, relief_deg=a.relief_deg, sun_elevation_deg=a.sun_elev,
                   view_zenith_deg=a.view_zenith, view_azimuth_deg=a.view_azimuth, px=a.px,
                   codes=tuple(int(c) for c in a.codes.split(",")), preset=a.bands)
    print(p)
    return 0


if __name__ == "__main__":
    sys.exit(main())
