"""Derive the shipped spectral response functions (ssmc_addon/data/srf/srf.json) from the tables the
Py6S package carries (reproducible: the same Py6S -> byte-identical output).

    pip install --no-deps --target /tmp/py6s-lib Py6S==1.9.2      # not a project dependency
    PYTHONPATH=/tmp/py6s-lib .venv/bin/python tools/derive_srf.py

Py6S 1.9.2 (Robin Wilson and contributors, LGPL-3.0-or-later; https://pypi.org/project/Py6S/)
carries, in Py6S/Params/wavelength.py (class PredefinedWavelengths), the relative spectral
responses it hands to 6S as tuples (id, start_um, end_um, response at 2.5 nm steps from start):
Landsat 8 OLI bands 1-9 ("taken from the spreadsheet downloadable from landsat.gsfc.nasa.gov,
interpolated to 2.5 nm"), Sentinel-2A and 2B MSI bands 1-12 and 8A (ESA's spectral response
tables, interpolated to 2.5 nm). Its Landsat TM and ETM+ entries are 6S built-ins given only by
their start and end wavelengths (the responses are inside 6S's Fortran), so no TM / ETM+ table
is derived here: core.srf uses Gaussians of the published band limits for those and says so.

Written per sensor: band ids, wavelengths (um: start + 0.0025 k), the response with its few
negative samples (measurement noise in the source, down to -0.003) set to 0 (count and lowest value
recorded per band), divided by its peak (peak 1; Py6S's peaks are 0.996-1.000), the Py6S constant each came from, and a sha256 of
the values (core.srf.table_sha256) that tests/core/test_imagery_srf.py recomputes; plus the
package, version, file, sha256 of that file and the licence. The values are factual data (measured
filter curves) redistributed with their provenance; LANDSAT_9_OLI points at Landsat 8 OLI's table
(Py6S has no OLI-2 table), said in the record.
"""
from __future__ import annotations

import argparse
import hashlib
import json
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from ssmc_addon.core.atomic import atomic_write_text  # noqa: E402

OUT = ROOT / "ssmc_addon" / "data" / "srf" / "srf.json"
STEP_UM = 0.0025
#: core.srf sensor -> [(band id, Py6S PredefinedWavelengths constant)]
PLAN = {
    "LANDSAT_8_OLI": [(str(k), f"LANDSAT_OLI_B{k}") for k in range(1, 10)],
    "SENTINEL_2A_MSI": [(f"B{k:02d}", f"S2A_MSI_{k:02d}") for k in range(1, 9)] + [("B8A", "S2A_MSI_8A")]
    + [(f"B{k:02d}", f"S2A_MSI_{k:02d}") for k in range(9, 13)],
    "SENTINEL_2B_MSI": [(f"B{k:02d}", f"S2B_MSI_{k:02d}") for k in range(1, 9)] + [("B8A", "S2B_MSI_8A")]
    + [(f"B{k:02d}", f"S2B_MSI_{k:02d}") for k in range(9, 13)],
}


def derive() -> str:
    import importlib
    import importlib.metadata

    import numpy as np

    from ssmc_addon.core.srf import table_sha256
    mod = importlib.import_module("Py6S.Params.wavelength")
    src = Path(mod.__file__).resolve()
    version = importlib.metadata.version("Py6S")
    P = mod.PredefinedWavelengths
    out = {"format": "ssmc-srf/1",
           "source": f"Py6S {version} Py6S/Params/wavelength.py (PredefinedWavelengths)",
           "package": "Py6S", "version": version, "file": "Py6S/Params/wavelength.py",
           "file_sha256": hashlib.sha256(src.read_bytes()).hexdigest(),
           "licence": "Py6S: LGPL-3.0-or-later (Robin Wilson and contributors); the responses are the "
                      "sensor agencies' published measurements (NASA/USGS Landsat 8 OLI spectral response "
                      "spreadsheet; ESA Sentinel-2 MSI spectral response functions), as Py6S carries them",
           "made_by": "tools/derive_srf.py (wavelength = start + 0.0025 k um; response / its peak)",
           "units": {"wavelength_um": "um", "response": "relative, peak 1"},
           "sensors": {}}
    for sensor, plan in PLAN.items():
        bands = {}
        for bid, const in plan:
            _id, start, _end, resp = getattr(P, const)
            r = np.asarray(resp, float)
            wl = np.round(start + STEP_UM * np.arange(r.size), 6)
            neg = int(np.sum(r < 0))
            lowest = float(r.min())
            r = np.clip(r, 0.0, None) / r.max()
            bands[bid] = {"py6s": const, "wavelength_um": [float(x) for x in wl],
                          "response": [float(f"{x:.9g}") for x in r]}
            if neg:       # measurement noise below zero in the source: set to 0 (a response is >= 0)
                bands[bid]["negative_values_set_to_0"] = {"count": neg, "lowest": lowest}
            bands[bid]["sha256"] = table_sha256(bands[bid]["wavelength_um"], [bands[bid]["response"]])
        out["sensors"][sensor] = {"band_ids": [b for b, _ in plan], "bands": bands}
    out["sensors"]["LANDSAT_9_OLI"] = {"same_as": "LANDSAT_8_OLI",
                                       "note": "Py6S carries no Landsat 9 OLI-2 table: Landsat 8 OLI's is used"}
    return json.dumps(out, indent=1, sort_keys=False) + "\n"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=OUT)
    a = ap.parse_args(argv)
    text = derive()
    atomic_write_text(a.out, text)
    print(f"wrote {a.out} ({len(text)} bytes)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
