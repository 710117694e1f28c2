"""Extract the ASTM G173-03 reference solar spectra from pvlib's data/ASTMG173.csv into
ssmc_addon/data/astm_g173.csv (reproducible: same pvlib file -> byte-identical output).

    .venv/bin/python tools/extract_astm_g173.py [--out PATH]

Output: a '#'-commented header (source, sha256 of the source file, licence, units, columns), then
`wavelength_um,extraterrestrial,global_tilt,direct_circumsolar` with irradiances converted from
W m^-2 nm^-1 to W m^-2 um^-1 (x1000) and wavelengths from nm to um (/1000). Values are copied,
not resampled. ASTM G173 is SMARTS 2.9.2 output for the U.S. 1976 standard atmosphere, AM1.5
(sun zenith 48.19 deg), receiving surface tilted 37 deg towards the sun; pvlib redistributes the
table under BSD-3-Clause (pvlib-python, (c) pvlib python Developers). Locating pvlib's file (not
importing pvlib), its version and sha256, and the command line (atomic write) are
tools/datasource.py's (shared with tools/extract_spectrl2.py and tools/derive_srf.py).
"""
from __future__ import annotations

import csv
import io
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from datasource import ROOT, main as _main, package_file  # noqa: E402

OUT = ROOT / "ssmc_addon" / "data" / "astm_g173.csv"


def extract() -> str:
    src = package_file("pvlib", "data/ASTMG173.csv")
    rows = list(csv.reader(io.StringIO(src.path.read_bytes().decode("utf-8"))))
    header = [h.strip().lower() for h in rows[1]]
    if header != ["wavelength", "extraterrestrial", "global", "direct"]:
        raise SystemExit(f"{src.path}: unexpected columns {rows[1]!r}")
    out = io.StringIO()
    out.write("# ASTM G173-03 reference solar spectral irradiance (SMARTS 2.9.2, AM1.5, US 1976 atmosphere,\n")
    out.write("# sun zenith 48.19 deg, receiving surface tilted 37 deg towards the sun).\n")
    out.write(f"# source: pvlib-python {src.version} data/ASTMG173.csv, sha256 {src.sha256}\n")
    out.write("# licence: pvlib-python redistributes this table under BSD-3-Clause; ASTM G173 values are\n")
    out.write("#   a published standard table (NREL, https://www.nrel.gov/grid/solar-resource/spectra-am1.5.html).\n")
    out.write("# made by: tools/extract_astm_g173.py (values copied; nm -> um, W m^-2 nm^-1 -> W m^-2 um^-1)\n")
    out.write("# columns: wavelength_um; extraterrestrial, global_tilt (37 deg tilt, hemispherical),\n")
    out.write("#   direct_circumsolar (normal incidence, 2.5 deg half-angle): W m^-2 um^-1\n")
    out.write("wavelength_um,extraterrestrial,global_tilt,direct_circumsolar\n")
    for r in rows[2:]:
        if not r or not r[0].strip():
            continue
        wl_nm, et, gl, dr = (float(x) for x in r[:4])
        out.write(f"{wl_nm / 1000.0:.6g},{et * 1000.0:.6g},{gl * 1000.0:.6g},{dr * 1000.0:.6g}\n")
    return out.getvalue()


def main(argv=None) -> int:
    return _main(argv, doc=__doc__, default_out=OUT, make=extract,
                 describe=lambda t: f"{t.count(chr(10))} lines")


if __name__ == "__main__":
    sys.exit(main())
