"""Extract the SPECTRL2 (Bird & Riordan 1986) coefficient table from pvlib into
ssmc_addon/data/spectrl2_bird1986.csv (reproducible: same pvlib -> byte-identical output).

    .venv/bin/python tools/extract_spectrl2.py

pvlib is a pinned test-only dependency of this project (requirements/*.txt); the shipped table lets
core.sensing.atmosphere run without it. Output: a '#'-commented header (source package, version, file,
sha256 of that file, licence, units), then `wavelength_um,extraterrestrial_w_m2_um,
water_vapour_absorption,ozone_absorption,mixed_gas_absorption` for the 122 SPECTRL2 wavelengths
(0.3-4.0 um): the extraterrestrial spectrum converted from W m^-2 nm^-1 to W m^-2 um^-1 (x1000),
wavelengths from nm to um (/1000); the absorption coefficients copied (units of Bird & Riordan 1986,
Table 1: water vapour per cm of precipitable water, ozone per atm-cm, mixed gases per air mass).
The table is Bird & Riordan (1986), J. Climate Appl. Meteor. 25: 87, Table 1 (NREL TR-215-2436);
pvlib-python carries it in pvlib/spectrum/spectrl2.py under BSD-3-Clause. Locating the file, its
version and sha256, and the command line are tools/datasource.py's (shared with tools/derive_srf.py).
"""
from __future__ import annotations

import io
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from datasource import ROOT, import_package_file, main as _main  # noqa: E402

OUT = ROOT / "ssmc_addon" / "data" / "spectrl2_bird1986.csv"


def extract() -> str:
    src, mod = import_package_file("pvlib.spectrum.spectrl2", "spectrum/spectrl2.py")
    digest = src.sha256
    c = mod._SPECTRL2_COEFFS
    out = io.StringIO()
    out.write("# SPECTRL2 coefficients: Bird & Riordan (1986), J. Climate Appl. Meteor. 25: 87, Table 1\n")
    out.write("#   (NREL TR-215-2436): extraterrestrial spectrum and absorption coefficients, 122 wavelengths.\n")
    out.write(f"# source: pvlib-python {src.version} pvlib/spectrum/spectrl2.py (_SPECTRL2_COEFFS), "
              f"sha256 {digest}\n")
    out.write("# licence: pvlib-python, BSD-3-Clause ((c) pvlib python Developers); the values are the\n")
    out.write("#   published table of Bird & Riordan (1986).\n")
    out.write("# made by: tools/extract_spectrl2.py (values copied; nm -> um, W m^-2 nm^-1 -> W m^-2 um^-1)\n")
    out.write("# units: wavelength_um um; extraterrestrial_w_m2_um W m^-2 um^-1 at 1 AU; water_vapour_absorption\n")
    out.write("#   cm^-1 (per cm of precipitable water); ozone_absorption (atm-cm)^-1; mixed_gas_absorption\n")
    out.write("#   per unit air mass\n")
    out.write("wavelength_um,extraterrestrial_w_m2_um,water_vapour_absorption,ozone_absorption,mixed_gas_absorption\n")
    for r in c:
        out.write(f"{r['wavelength'] / 1000.0:.6g},{r['spectral_irradiance_et'] * 1000.0:.9g},"
                  f"{r['water_vapor_absorption']:.9g},{r['ozone_absorption']:.9g},{r['mixed_absorption']:.9g}\n")
    return out.getvalue()


def main(argv=None) -> int:
    return _main(argv, doc=__doc__, default_out=OUT, make=extract,
                 describe=lambda t: f"{t.count(chr(10))} lines")


if __name__ == "__main__":
    sys.exit(main())
