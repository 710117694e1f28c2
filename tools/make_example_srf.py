"""Write scenes/srf/oli_like_vnir.csv, the spectral-response-table example of scenes/example_srf.toml
(reproducible: byte-identical output on every run).

    .venv/bin/python tools/make_example_srf.py

The four responses are SYNTHETIC: flat tops with 8 nm cosine-tapered edges centred on the nominal
Landsat 8 OLI band edges (USGS Landsat 8 Data Users Handbook v5, 2019, Table 1-1) and a 10 % tilt
across the passband. They illustrate the format read by core.sensing.sensor.read_srf_table; they are not
the measured OLI relative spectral responses.
"""
from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from ssmc_addon.core.files.atomic import atomic_write_text  # noqa: E402

OUT = ROOT / "scenes" / "srf" / "oli_like_vnir.csv"
#: nominal OLI band edges, um (USGS Landsat 8 Data Users Handbook v5, 2019, Table 1-1)
EDGES = {"OLI_B2": (0.452, 0.512), "OLI_B3": (0.533, 0.590), "OLI_B4": (0.636, 0.673), "OLI_B5": (0.851, 0.879)}
TAPER_UM = 0.008


def responses(wl):
    def ramp(x, edge, up):
        u = np.clip((x - (edge - TAPER_UM / 2)) / TAPER_UM, 0, 1)
        r = 0.5 - 0.5 * np.cos(np.pi * u)
        return r if up else 1 - r
    out = {}
    for name, (a, b) in EDGES.items():
        r = np.minimum(ramp(wl, a, True), ramp(wl, b, False))
        out[name] = r * (0.9 + 0.1 * np.clip((wl - a) / (b - a), 0, 1))    # 0.9 at the blue edge, 1 at the red
    return out


def main() -> int:
    wl = np.round(np.arange(0.430, 0.9001, 0.002), 3)
    cols = responses(wl)
    lines = ["# Example spectral-response table for scenes/example_srf.toml (core.sensing.sensor.read_srf_table).",
             "# SYNTHETIC shapes: flat-topped responses with 8 nm cosine-tapered edges centred on the nominal",
             "# Landsat 8 OLI band edges (USGS Landsat 8 Data Users Handbook v5, 2019, Table 1-1: B2 0.452-0.512,",
             "# B3 0.533-0.590, B4 0.636-0.673, B5 0.851-0.879 um) and a 10 % tilt across the passband.",
             "# They are NOT the measured OLI relative spectral responses; they show the format: a header",
             "# 'wavelength_um,<band>,...', one row per wavelength (um, increasing), responses >= 0 (any scale,",
             "# peak-normalised on reading). Written by tools/make_example_srf.py.",
             "wavelength_um," + ",".join(EDGES)]
    for k, w in enumerate(wl):
        lines.append(f"{w:.3f}," + ",".join(f"{cols[n][k]:.5f}" for n in EDGES))
    OUT.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(OUT, "\n".join(lines) + "\n")
    print(f"wrote {OUT} ({len(wl)} wavelengths, {len(EDGES)} bands)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
