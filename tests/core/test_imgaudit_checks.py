"""Issue #28 item 7 audit, at the command (`python -m ssmc_addon imagery`; the readers' own checks
are tests/core/test_imagery_inputs.py): bad real input exits 2 with one line naming the file and
the field, and nothing is written (the output folder is not created); band nodata is honoured in
the products (class map -1, NaN in the float maps) and counted in summary.json.

Each case edits a private copy of the shared Landsat 5 TM product as a broken download or a
misplaced band would be; the expected fields are the MTL keys / the band's file, typed in here."""
from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest
import tifffile

from ssmc_addon.core.files.paths import ROOT_DIR
from ssmc_addon.core.terrain.rasters import write_geotiff

# the product copy, its MTL and the MTL edit, the band grid: those of the readers' own tests
from tests.core.test_imagery_inputs import PX, STEM, X_UL, Y_UL, _edit, _mtl, product  # noqa: F401


def _cli(*args, timeout=600):
    r = subprocess.run([sys.executable, "-m", "ssmc_addon", *map(str, args)], cwd=ROOT_DIR, capture_output=True,
                       text=True, timeout=timeout)
    return r.returncode, r.stdout, r.stderr


def _truncated(folder):
    p = _mtl(folder)
    raw = p.read_bytes()
    p.write_bytes(raw[:raw.index(b"RADIANCE_ADD_BAND_3")])


def _band_count(folder):
    _edit(folder, b"    RADIANCE_MULT_BAND_7 = 0.066\n", b"")


def _calibration(folder):
    _edit(folder, b"RADIANCE_ADD_BAND_1 = -2.19134", b"RADIANCE_ADD_BAND_1 = -12.19134")


def _negative(folder):
    p = _mtl(folder)
    raw = p.read_bytes()
    a, b = raw.index(b"  GROUP = MIN_MAX_RADIANCE"), raw.index(b"  END_GROUP = MIN_MAX_RADIANCE\n")
    p.write_bytes(raw[:a] + raw[b + len(b"  END_GROUP = MIN_MAX_RADIANCE\n"):])
    _edit(folder, b"RADIANCE_ADD_BAND_1 = -2.19134", b"RADIANCE_ADD_BAND_1 = -60.0")


def _off_dem(folder):
    f = folder / f"{STEM}_B3.TIF"
    dn = tifffile.imread(f)
    write_geotiff(f, dn.astype(np.uint8), x_ul=X_UL + 3000.0, y_ul=Y_UL, sx=PX, sy=PX, epsg=32622, nodata=255)


def _sun_date(folder):
    _edit(folder, b"DATE_ACQUIRED = 1988-08-14", b"DATE_ACQUIRED = 1988-02-14")


@pytest.mark.parametrize("case, field, file_end", [
    (_truncated, "END", "_MTL.txt"),
    (_band_count, "RADIANCE_MULT_BAND_7", "_MTL.txt"),
    (_calibration, "RADIANCE_MINIMUM_BAND_1", "_MTL.txt"),
    (_negative, "RADIANCE_ADD_BAND_1", "_MTL.txt"),
    (_off_dem, "FILE_NAME_BAND_3", "_B3.TIF"),
    (_sun_date, "SUN_ELEVATION", "_MTL.txt"),
], ids=["truncated_mtl", "inconsistent_band_count", "inconsistent_calibration", "negative_radiance",
        "band_3km_off_the_dem", "sun_inconsistent_with_date"])
def test_imgaudit_bad_product_exits_2_naming_file_and_field(product, tmp_path, case, field, file_end):
    case(product)
    out = tmp_path / "out"
    rc, so, se = _cli("imagery", product, "--dem", product / "srtm_dem.tif", "--out", out, timeout=180)
    assert rc == 2, se[-2000:]
    lines = se.strip().splitlines()
    assert len(lines) == 1, se
    assert f"{file_end}: field '{field}'" in lines[0], lines[0]
    assert not out.exists()


def test_imgaudit_band_nodata_honoured_in_the_products(product, tmp_path):
    """A 10 x 20 px block of band 3 at GDAL_NODATA 255: those pixels are nodata in every product
    (class map -1, NaN in confidence, chi-square, w, the normalised reflectance and the
    corrections) and counted in summary.json; the rest is classified."""
    f = product / f"{STEM}_B3.TIF"
    dn = tifffile.imread(f).astype(np.int64)
    dn[10:20, 30:50] = 255
    write_geotiff(f, dn.astype(np.uint8), x_ul=X_UL, y_ul=Y_UL, sx=PX, sy=PX, epsg=32622, nodata=255)
    out = tmp_path / "out"
    # nodata is a mask on the inputs: one learning pass suffices (no path-radiance refinement, a third of the time)
    rc, _so, se = _cli("imagery", product, "--dem", product / "srtm_dem.tif", "--out", out, "--no-coregister",
                       "--no-refine-path-radiance")
    assert rc == 0, se[-3000:]
    s = json.loads((out / "summary.json").read_text())
    assert s["image"]["meta"]["nodata"]["B3"]["pixels"] == 200
    cm = tifffile.imread(out / "class_map.tif")
    assert np.all(cm[10:20, 30:50] == -1)
    assert np.mean(cm[20:, :] >= 0) > 0.9
    for name in ("confidence.tif", "chi2.tif", "w_B4.tif", "tnr_B1.tif", "c_correction_B3.tif", "minnaert_B7.tif",
                 "scs_c_B2.tif"):
        a = tifffile.imread(out / name)
        assert np.all(np.isnan(a[10:20, 30:50])), name
