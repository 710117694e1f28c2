"""Issue #16 item 2, the generic layout: at-sensor radiance GeoTIFFs on a DEM grid with a JSON
describing bands, irradiance, atmosphere, sun and view (core.classification.classify_read.read_generic), classified by
the command's own function into a class map against the truth class map; bad input exits 2."""
from __future__ import annotations

import json
import math
import subprocess
import sys

import numpy as np
import pytest

from ssmc_addon.core.classification import classify as C
from ssmc_addon.core.classification.classify_read import read_generic
from ssmc_addon.core.render.bandkernel import band_radiance
from ssmc_addon.core.materials.library import load_library
from ssmc_addon.core.files.paths import ROOT_DIR
from ssmc_addon.core.terrain.rasters import write_geotiff
from ssmc_addon.core.sensing.sensor import preset_specs, to_bandset
from ssmc_addon.core.terrain.skyview import facet_normals

SUN = (135.0, 60.0)        # azimuth, elevation (deg): no cast shadows on this gentle terrain
VIEW = (25.0, 200.0)       # zenith, azimuth (deg)


def _vec_sun(az, el):
    az, el = math.radians(az), math.radians(el)
    return np.array([math.sin(az) * math.cos(el), math.cos(az) * math.cos(el), math.sin(el)])


def _vec_view(z, az):
    z, az = math.radians(z), math.radians(az)
    return np.array([math.sin(z) * math.sin(az), math.sin(z) * math.cos(az), math.cos(z)])


def make_layout(tmp, *, shape=(20, 24), mismatch=False):
    ny, nx = shape
    yy, xx = np.mgrid[0:ny, 0:nx].astype(float)
    z = 0.2 * xx + 3.0 * np.exp(-((xx - 16) ** 2 + (yy - 10) ** 2) / 20.0)
    codes = np.where(xx < 8, 901, np.where(yy < 10, 12, 902)).astype(np.int32)
    geo = dict(x_ul=500000.0, y_ul=4000000.0 + ny, sx=1.0, sy=1.0, epsg=32614)
    write_geotiff(tmp / "dem.tif", z.astype(np.float32), **geo)
    write_geotiff(tmp / "classes.tif", codes, **geo)
    bands = to_bandset(preset_specs("rgb"))
    lib = load_library()
    mats = {c: lib.get(c).params(bands) for c in (12, 901, 902)}
    n = facet_normals(z, (1.0, 1.0)).reshape(-1, 3)
    J, T, Lp = np.array([1500.0, 1700.0, 1600.0]), 0.9, 5.0
    import types
    il = types.SimpleNamespace(direct=J, sky=np.zeros(3))
    L = T * band_radiance(mats, codes.reshape(-1).astype(np.int64), n, _vec_sun(*SUN),
                          np.broadcast_to(_vec_view(*VIEW), n.shape), None, None, bands, il) + Lp
    L = L.reshape(ny, nx, 3)
    doc = {"format": C.GENERIC_FORMAT, "unit": "W m^-2 sr^-1 um^-1", "dem": "dem.tif",
           "sun": {"azimuth_deg": SUN[0], "elevation_deg": SUN[1]},
           "view": {"zenith_deg": VIEW[0], "azimuth_deg": VIEW[1]}, "bands": []}
    for k, b in enumerate(bands):
        arr = L[..., k] if not (mismatch and k == 1) else L[:-1, :, k]
        write_geotiff(tmp / f"L_{b.name}.tif", arr.astype(np.float32), **geo)
        doc["bands"].append({"name": b.name, "center_um": b.center_um, "fwhm_um": b.fwhm_um, "file": f"L_{b.name}.tif",
                             "direct_w_m2_um": float(J[k]), "sky_w_m2_um": 0.0, "transmittance": T,
                             "path_radiance_w_m2_sr_um": Lp})
    (tmp / "image.json").write_text(json.dumps(doc))
    return tmp / "image.json", codes


def test_classify_generic_layout_round_trip(tmp_path):
    from ssmc_addon.cli.cmd_classify import classify_file
    path, codes = make_layout(tmp_path)
    img = read_generic(path)
    assert np.all(img.sun_visibility == 1.0) and img.valid.all()
    out = tmp_path / "out"
    import io
    classify_file(path, out, codes="12,901,902,903", snr=1e4, truth=str(tmp_path / "classes.tif"), stream=io.StringIO())
    s = json.loads((out / "summary.json").read_text())
    assert s["hapke"]["accuracy"]["all"]["overall_accuracy"] == 1.0
    assert s["hapke"]["accuracy"]["all"]["pixels"] == codes.size
    from ssmc_addon.core.terrain.rasters import read_geotiff
    z, g = read_geotiff(out / "class_map.tif")
    assert np.array_equal(z, codes) and g["x0"] == 500000.5       # the DEM's georeference


@pytest.mark.parametrize("case, field", [("mismatch", "bands[1].file"), ("no_sun", "sun"), ("unit", "unit"),
                                         ("no_file", "bands[0].file")])
def test_classify_generic_bad_input_exits_2(tmp_path, case, field):
    path, _ = make_layout(tmp_path, mismatch=case == "mismatch")
    doc = json.loads(path.read_text())
    if case == "no_sun":
        doc.pop("sun")
    elif case == "unit":
        doc["unit"] = "W m^-2 sr^-1 nm^-1"
    elif case == "no_file":
        doc["bands"][0]["file"] = "missing.tif"
    path.write_text(json.dumps(doc))
    out = tmp_path / "out"
    r = subprocess.run([sys.executable, "-m", "ssmc_addon", "classify", str(path), "--out", str(out), "--snr", "100"],
                       cwd=ROOT_DIR, capture_output=True, text=True, timeout=120)
    assert r.returncode == 2, r.stderr
    assert f"'{field}'" in r.stderr.strip().splitlines()[-1] and not out.exists()
