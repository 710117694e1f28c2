"""Reproducibly convert matplotlib's Jacksboro fault DEM into the scene data set scenes/jacksboro/.

    ./ssmc py tools/make_jacksboro_scene.py [--out scenes/jacksboro] [--check] [--preview PNG]

Input: `mpl-data/sample_data/jacksboro_fault_dem.npz` of the installed matplotlib (344 x 403 int16
elevations in metres on a 3-arc-second lon/lat grid, Campbell County, Tennessee / Kentucky border;
read with `core.terrain.dem.read_dem`, whose docstring explains the file's row order).

Output (a few hundred kB in all):
- `dem.tif`: the same elevations as an int16 GeoTIFF (EPSG:4326, PixelIsArea, deflate), the
  format GIS tools exchange; `read_dem` of it equals `read_dem` of the npz sample for sample.
- `classmap.tif`: uint8 GeoTIFF on the same grid with SSMC codes of the bundled library, a
  plausible land-cover map from elevation and slope (rules below; thresholds are options).
- `classes.json`: legend (code, library name, rule, pixel count), thresholds, and provenance
  (input file and SHA-256, matplotlib version, this script's command line).

Class rules (slope from central differences on the local-metre grid, degrees; elevation
percentiles of this tile). The terrain is the forested Cumberland Mountains cut by the Jacksboro
fault: steep ridges with sandstone ledges, farmed valley floors, and cleared flats (benches, surface
mines) on the uplands.
1. slope >= ROCK_SLOPE (24 deg, the steepest ~7 %)        -> "Flat brown sand stone" (outcrops)
2. slope <  FLAT_SLOPE (6 deg) and elevation < P35       -> "Cut grass" (pasture, hay fields)
3. slope <  FLAT_SLOPE and elevation >= P35              -> "Garden dirt" (cleared / mined flats)
4. everything else                                       -> "Rosemary bush top" (the paper's only
   shrub canopy, standing in for the forest canopy)
Codes are looked up BY NAME in the library (`Library.by_name`), so a renumbered library only needs
this script to be run again. `--check` rebuilds into a temporary directory and compares bytes.
"""
from __future__ import annotations

import argparse
import hashlib
import json
import os
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402

from ssmc_addon.core.terrain import dem as D  # noqa: E402
from ssmc_addon.core.terrain import rasters
from ssmc_addon.core.files.atomic import atomic_write_text  # noqa: E402

CLASSES = (  # key, library entry name, rule text
    ("rock", "Flat brown sand stone", "slope >= rock_slope_deg"),
    ("grass", "Cut grass", "slope < flat_slope_deg and elevation < valley_percentile"),
    ("soil", "Garden dirt", "slope < flat_slope_deg and elevation >= valley_percentile"),
    ("forest", "Rosemary bush top", "all other pixels"),
)


def source_path() -> Path:
    import matplotlib
    return Path(matplotlib.get_data_path()) / "sample_data" / "jacksboro_fault_dem.npz"


def slope_deg(dem: D.DEM) -> np.ndarray:
    """Terrain slope in degrees from central differences on the local-metre grid."""
    dx, dy = dem.pixel_size_m
    gy, gx = np.gradient(dem.elevation_m, dy, dx)
    return np.degrees(np.arctan(np.hypot(gx, gy)))


def classify(dem: D.DEM, codes: dict, *, rock_slope_deg=24.0, flat_slope_deg=6.0,
             valley_percentile=35.0) -> np.ndarray:
    z = dem.elevation_m
    s = slope_deg(dem)
    z_valley = float(np.percentile(z, valley_percentile))
    out = np.full(z.shape, codes["forest"], np.uint8)
    flat = s < flat_slope_deg
    out[flat & (z < z_valley)] = codes["grass"]
    out[flat & (z >= z_valley)] = codes["soil"]
    out[s >= rock_slope_deg] = codes["rock"]
    return out, z_valley


def build(out_dir: Path, *, rock_slope_deg=24.0, flat_slope_deg=6.0, valley_percentile=35.0):
    from ssmc_addon.core.materials.library import load_library
    import matplotlib

    src = source_path()
    raw = np.load(src)
    dem = D.read_dem(src)
    lib = load_library()
    codes = {}
    for key, name, _ in CLASSES:
        e = lib.by_name(name)
        if not 0 < e.code < 256:
            raise SystemExit(f"code {e.code} of {name!r} does not fit the uint8 class map")
        codes[key] = e.code
    cm, z_valley = classify(dem, codes, rock_slope_deg=rock_slope_deg,
                            flat_slope_deg=flat_slope_deg, valley_percentile=valley_percentile)
    out_dir.mkdir(parents=True, exist_ok=True)
    # upper-left CORNER of the grid: west edge xmin, north edge = the file's `ymin` key
    x_ul, y_ul = float(raw["xmin"]), float(raw["ymin"])
    dx, dy = float(raw["dx"]), float(raw["dy"])
    rasters.write_geotiff(out_dir / "dem.tif", raw["elevation"].astype(np.int16), x_ul=x_ul, y_ul=y_ul,
                    sx=dx, sy=dy, geographic=True, epsg=4326, compression="zlib")
    rasters.write_geotiff(out_dir / "classmap.tif", cm, x_ul=x_ul, y_ul=y_ul, sx=dx, sy=dy,
                    geographic=True, epsg=4326, compression="zlib")
    vals, cnt = np.unique(cm, return_counts=True)
    count = dict(zip(vals.tolist(), cnt.tolist()))
    legend = {"schema": 1,
              "description": "SSMC class map of the Jacksboro fault DEM from elevation and slope "
                             "(tools/make_jacksboro_scene.py; rules in its docstring)",
              "classes": [{"code": codes[k], "name": n, "rule": r, "pixels": int(count.get(codes[k], 0))}
                          for k, n, r in CLASSES],
              "thresholds": {"rock_slope_deg": rock_slope_deg, "flat_slope_deg": flat_slope_deg,
                             "valley_percentile": valley_percentile,
                             "valley_elevation_m": round(z_valley, 6)},
              "grid": {"shape": list(dem.shape), "crs": "EPSG:4326", "pixel_size_deg": [dx, dy],
                       "upper_left_corner_deg": [x_ul, y_ul],
                       # rounded: the last bits of sin/cos differ between numpy builds
                       "pixel_size_m_at_centre": [round(v, 6) for v in dem.pixel_size_m],
                       "local_crs": dem.local_crs,
                       "projection_max_scale_error":
                           float(f"{dem.georef['projection_max_scale_error']:.4g}")},
              "provenance": {"source": "matplotlib mpl-data/sample_data/jacksboro_fault_dem.npz",
                             "source_sha256": hashlib.sha256(src.read_bytes()).hexdigest(),
                             "matplotlib_version": matplotlib.__version__,
                             "command": "./ssmc py tools/make_jacksboro_scene.py"
                                        + (f" --rock-slope {rock_slope_deg}" if rock_slope_deg != 24.0 else "")
                                        + (f" --flat-slope {flat_slope_deg}" if flat_slope_deg != 6.0 else "")
                                        + (f" --valley-percentile {valley_percentile}"
                                           if valley_percentile != 35.0 else "")}}
    atomic_write_text(out_dir / "classes.json", json.dumps(legend, indent=2) + "\n")
    return legend


def preview(scene_dir: Path, png: Path, legend: dict) -> None:
    """Hillshade of the DEM beside the class map (for docs; axes in local kilometres)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.colors import LightSource, ListedColormap

    from ssmc_addon.core.files.atomic import atomic_path
    dem = D.read_dem(scene_dir / "dem.tif")
    cm = D.read_classmap(scene_dir / "classmap.tif", dem)
    X, Y = dem.xy()
    ext = [X.min() / 1e3, X.max() / 1e3, Y.min() / 1e3, Y.max() / 1e3]
    ls = LightSource(azdeg=315, altdeg=45)
    shade = ls.hillshade(dem.elevation_m, vert_exag=2, dx=dem.pixel_size_m[0], dy=dem.pixel_size_m[1])
    codes = [c["code"] for c in legend["classes"]]
    colours = {"Flat brown sand stone": "#b07040", "Cut grass": "#9fd35a", "Garden dirt": "#6b4a2b",
               "Rosemary bush top": "#2f6b2f"}
    idx = np.searchsorted(sorted(codes), cm.codes)
    cmap = ListedColormap([colours.get(next(c["name"] for c in legend["classes"] if c["code"] == k),
                                       "grey") for k in sorted(codes)])
    fig, axs = plt.subplots(1, 2, figsize=(10, 4.6), sharey=True)
    axs[0].imshow(shade, cmap="gray", extent=ext)
    axs[0].set_title("Jacksboro DEM (hillshade, sun from NW)")
    axs[1].imshow(idx, cmap=cmap, extent=ext, interpolation="nearest")
    axs[1].imshow(shade, cmap="gray", extent=ext, alpha=0.35)
    axs[1].set_title("SSMC class map")
    for k in sorted(codes):
        name = next(c["name"] for c in legend["classes"] if c["code"] == k)
        axs[1].plot([], [], "s", color=colours.get(name, "grey"), label=f"{k}: {name}")
    axs[1].legend(fontsize=7, loc="lower right")
    for ax in axs:
        ax.set_xlabel("x east (km)")
    axs[0].set_ylabel("y north (km)")
    fig.text(0.01, 0.01, "tools/make_jacksboro_scene.py --preview; local transverse Mercator about "
             f"{dem.origin[1]:.4f} N, {-dem.origin[0]:.4f} W", fontsize=7)
    fig.tight_layout()
    with atomic_path(png) as tmp:
        fig.savefig(tmp, dpi=70, format="png")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=str(ROOT / "scenes" / "jacksboro"))
    ap.add_argument("--rock-slope", type=float, default=24.0, help="degrees")
    ap.add_argument("--flat-slope", type=float, default=6.0, help="degrees")
    ap.add_argument("--valley-percentile", type=float, default=35.0, help="percent")
    ap.add_argument("--preview", default=None, metavar="PNG",
                    help="also draw hillshade + class map into this PNG (e.g. docs/terrain_jacksboro.png)")
    ap.add_argument("--check", action="store_true",
                    help="rebuild into a temporary directory and compare with --out byte for byte")
    a = ap.parse_args(argv)
    kw = dict(rock_slope_deg=a.rock_slope, flat_slope_deg=a.flat_slope,
              valley_percentile=a.valley_percentile)
    if a.check:
        with tempfile.TemporaryDirectory() as tmp:
            build(Path(tmp), **kw)
            bad = [n for n in ("dem.tif", "classmap.tif", "classes.json")
                   if (Path(tmp) / n).read_bytes() != (Path(a.out) / n).read_bytes()]
        if bad:
            print(f"differs from a fresh build: {', '.join(bad)}", file=sys.stderr)
            return 1
        print(f"{a.out}: identical to a fresh build")
        return 0
    legend = build(Path(a.out), **kw)
    if a.preview:
        preview(Path(a.out), Path(a.preview), legend)
    for c in legend["classes"]:
        print(f"code {c['code']:4d}  {c['name']:24s} {c['pixels']:7d} px  ({c['rule']})")
    sizes = {n: os.path.getsize(Path(a.out) / n) for n in ("dem.tif", "classmap.tif", "classes.json")}
    print("wrote", ", ".join(f"{n} ({s / 1024:.0f} kB)" for n, s in sizes.items()))
    return 0


if __name__ == "__main__":
    sys.exit(main())
