"""Write the small synthetic terrain of scenes/synthetic/ (analytic, so tests can check it exactly).

    ./ssmc py tools/make_synthetic_scene.py [--out scenes/synthetic] [--check]

Grid: 64 rows x 96 columns at 1 m (ESRI ASCII, local projected metres, lower-left corner 0, 0).
Elevation (m): a Gaussian hill of 12 m height and 10 m standard deviation centred at (x, y) =
(64, 32) m, on a plane that falls 0.25 m per metre towards the east in the western part
(x < 32 m: z = 0.25 (32 - x)), flat elsewhere: so the scene has a flat calibration area, a tilted
plane with a known normal (facing east, slope atan(0.25) = 14.04 deg) and curved terrain.
Class map (SSMC codes of the bundled library, looked up by name): the tilted plane
"Test: near-Lambertian", the flat ground "Playa" north of y = 32 m and "Test: strong backscatterer"
south of it, the hill (z >= 2 m) "Test: mirror-like glint", its top (z >= 10 m)
"Test: black body". `classes.json` is the legend.
"""
from __future__ import annotations

import argparse
import json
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

NY, NX, CELL = 64, 96, 1.0
NAMES = {"plane": "Test: near-Lambertian", "north": "Playa", "south": "Test: strong backscatterer",
         "hill": "Test: mirror-like glint", "top": "Test: black body"}


def elevation():
    x = (np.arange(NX) + 0.5) * CELL                    # cell centres, east
    y = (NY - 0.5 - np.arange(NY)) * CELL               # rows north -> south
    X, Y = np.meshgrid(x, y)
    z = 12.0 * np.exp(-((X - 64.0) ** 2 + (Y - 32.0) ** 2) / (2 * 10.0 ** 2))
    z = z + np.where(X < 32.0, 0.25 * (32.0 - X), 0.0)
    return X, Y, z


def fractal_dem(n: int = 320, relief_m: float = 2000.0, seed: int = 30, beta: float = 3.2) -> np.ndarray:
    """A seeded mountain DEM (issue #30: relief >= 1.5 km for the horizon tests and benchmarks):
    spectral synthesis, amplitude ~ k^(-beta/2) (power spectrum k^-beta) with random phases from
    numpy's default_rng(seed), scaled to [0, relief_m] metres on an n x n grid (periodic)."""
    rng = np.random.default_rng(seed)
    k = np.hypot(*np.meshgrid(np.fft.fftfreq(n), np.fft.fftfreq(n)))
    k[0, 0] = 1.0
    amp = k ** (-beta / 2.0)
    amp[0, 0] = 0.0
    z = np.real(np.fft.ifft2(amp * np.exp(2j * np.pi * rng.random((n, n)))))
    return (z - z.min()) / np.ptp(z) * relief_m


def build(out: Path):
    from ssmc_addon.core.materials.library import load_library
    lib = load_library()
    codes = {k: lib.by_name(n).code for k, n in NAMES.items()}
    X, Y, z = elevation()
    cm = np.where(Y >= 32.0, codes["north"], codes["south"])
    cm = np.where(X < 32.0, codes["plane"], cm)
    cm = np.where(z - np.where(X < 32.0, 0.25 * (32.0 - X), 0.0) >= 2.0, codes["hill"], cm)
    cm = np.where(z >= 10.0, codes["top"], cm)
    out.mkdir(parents=True, exist_ok=True)
    rasters.write_asc(out / "dem.asc", z, xllcorner=0.0, yllcorner=0.0, cellsize=CELL, fmt="%.6f")
    rasters.write_asc(out / "classmap.asc", cm, xllcorner=0.0, yllcorner=0.0, cellsize=CELL, fmt="%d")
    vals, cnt = np.unique(cm, return_counts=True)
    n = dict(zip(vals.tolist(), cnt.tolist()))
    legend = {"schema": 1, "description": __doc__.split("\n\n")[2].replace("\n", " "),
              "classes": [{"code": codes[k], "name": nm, "pixels": int(n.get(codes[k], 0))}
                          for k, nm in NAMES.items()],
              "grid": {"shape": [NY, NX], "cell_m": CELL, "crs": "LOCAL (projected metres)"},
              "command": "./ssmc py tools/make_synthetic_scene.py"}
    atomic_write_text(out / "classes.json", json.dumps(legend, indent=2) + "\n")
    return legend


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=str(ROOT / "scenes" / "synthetic"))
    ap.add_argument("--check", action="store_true", help="compare with a fresh build")
    a = ap.parse_args(argv)
    if a.check:
        with tempfile.TemporaryDirectory() as tmp:
            build(Path(tmp))
            bad = [f for f in ("dem.asc", "classmap.asc", "classes.json")
                   if (Path(tmp) / f).read_bytes() != (Path(a.out) / f).read_bytes()]
        print("differs: " + ", ".join(bad) if bad else f"{a.out}: identical to a fresh build")
        return 1 if bad else 0
    for c in build(Path(a.out))["classes"]:
        print(f"code {c['code']:4d}  {c['name']:28s} {c['pixels']:6d} px")
    return 0


if __name__ == "__main__":
    sys.exit(main())
