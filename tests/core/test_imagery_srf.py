"""Issue #28 item 2: measured spectral responses shipped as data with provenance (core.srf,
ssmc_addon/data/srf/srf.json made by tools/derive_srf.py from Py6S), checked without the package:
normalisation, sampling, the sha256 of the values recorded in the provenance (recomputed here with
hashlib), band centres against the agencies' published centre wavelengths; and a band reaching past
the library's 0.40-2.45 um handled explicitly (truncated with a warning naming it), never by
silently removing candidates."""
from __future__ import annotations

import hashlib
import json

import numpy as np

_trapz = getattr(np, "trapezoid", None) or np.trapz   # numpy 1.26 (bpy 4.5) has only trapz
import pytest

from ssmc_addon.core import srf as S
from ssmc_addon.core.classify import candidates_from_library
from ssmc_addon.core.library import load_library
from ssmc_addon.core.paths import ROOT_DIR
from ssmc_addon.core.spectral import Band, BandSet
from ssmc_addon.errors import SSMCInputError

DATA = ROOT_DIR / "ssmc_addon" / "data" / "srf" / "srf.json"

#: published centre wavelengths, um: USGS Landsat 8 Data Users Handbook (OLI); ESA Sentinel-2 MSI
#: spectral response functions document (S2A and S2B "central wavelength")
CENTRES = {
    "LANDSAT_8_OLI": {"1": 0.443, "2": 0.482, "3": 0.5615, "4": 0.6545, "5": 0.865, "6": 1.6085, "7": 2.2005,
                      "8": 0.5895, "9": 1.3735},
    "SENTINEL_2A_MSI": {"B01": 0.4427, "B02": 0.4924, "B03": 0.5598, "B04": 0.6646, "B05": 0.7041, "B06": 0.7405,
                        "B07": 0.7828, "B08": 0.8328, "B8A": 0.8647, "B09": 0.9451, "B10": 1.3735, "B11": 1.6137,
                        "B12": 2.2024},
    "SENTINEL_2B_MSI": {"B01": 0.4422, "B02": 0.4921, "B03": 0.5590, "B04": 0.6649, "B05": 0.7038, "B06": 0.7391,
                        "B07": 0.7797, "B08": 0.8329, "B8A": 0.8640, "B09": 0.9432, "B10": 1.3769, "B11": 1.6104,
                        "B12": 2.1857},
}
#: a centroid from responses sampled every 2.5 nm (Py6S's grid) is known to about one sample
CENTRE_TOL_UM = 0.0025


def _doc():
    return json.loads(DATA.read_text(encoding="utf-8"))


def test_provenance_recorded():
    d = _doc()
    assert d["package"] == "Py6S" and d["version"] == "1.9.2" and d["file"] == "Py6S/Params/wavelength.py"
    assert len(d["file_sha256"]) == 64 and "LGPL" in d["licence"] and "tools/derive_srf.py" in d["made_by"]
    assert d["sensors"]["LANDSAT_9_OLI"]["same_as"] == "LANDSAT_8_OLI"


@pytest.mark.parametrize("sensor", sorted(CENTRES))
def test_tables_integrity(sensor):
    d = _doc()["sensors"][sensor]
    assert sorted(d["band_ids"]) == sorted(CENTRES[sensor])
    for bid in d["band_ids"]:
        b = d["bands"][bid]
        wl = np.asarray(b["wavelength_um"], float)
        r = np.asarray(b["response"], float)
        assert wl.shape == r.shape and wl.size >= 5
        np.testing.assert_allclose(np.diff(wl), 0.0025, atol=1e-9)              # Py6S's 2.5 nm grid
        assert r.max() == 1.0 and r.min() >= 0.0                               # peak-normalised, >= 0
        h = hashlib.sha256(wl.astype("<f8").tobytes() + r.astype("<f8").tobytes()).hexdigest()
        assert h == b["sha256"], f"{sensor} {bid}: values changed since tools/derive_srf.py wrote them"
        centre = float(_trapz(r * wl, wl) / _trapz(r, wl))
        assert abs(centre - CENTRES[sensor][bid]) <= CENTRE_TOL_UM, (sensor, bid, centre)


def test_sensor_bands_use_the_measured_tables():
    bs, rec = S.sensor_bands("SENTINEL_2A_MSI", ["B04", "B8A"])
    assert list(bs.names) == ["B04", "B8A"] and all(b.is_tabulated for b in bs)
    assert rec["bands"]["B04"]["response"].startswith("measured: Py6S 1.9.2")
    bs9, rec9 = S.sensor_bands("LANDSAT_9_OLI", ["7"])
    assert rec9["bands"]["B7"]["response"].startswith("measured") and "LANDSAT_8_OLI" in rec9["bands"]["B7"]["response"]
    tm, rtm = S.sensor_bands("LANDSAT_5_TM", ["1", "4"])
    assert not any(b.is_tabulated for b in tm) and "Gaussian" in rtm["bands"]["B1"]["response"]
    assert tm["B4"].center_um == pytest.approx(0.83) and tm["B4"].fwhm_um == pytest.approx(0.14)
    with pytest.raises(SSMCInputError) as ei:
        S.sensor_bands("LANDSAT_5_TM", ["8"])
    assert ei.value.field == "band"
    with pytest.raises(SSMCInputError):
        S.sensor_bands("SPOT_7", ["1"])


def test_band_past_the_library_range_is_explicit_not_a_silent_drop():
    """TM band 7 (2.08-2.35 um as a Gaussian): 2.0 % of its response lies beyond 2.45 um. core.spectral
    refuses such a band for every library entry (so classify used to drop every entry); core.srf
    truncates it to the library's range with a warning naming B7, and every entry resamples."""
    lib = load_library()
    untruncated = BandSet([Band("B7", 2.215, 0.27)])
    with pytest.raises(SSMCInputError):
        lib.get(lib.codes()[0]).params(untruncated)
    bs, rec = S.sensor_bands("LANDSAT_5_TM", ["1", "2", "3", "4", "5", "7"])
    assert rec["truncated"] == ["B7"]
    assert len(rec["warnings"]) == 1 and "band B7" in rec["warnings"][0] and "2.03 %" in rec["warnings"][0]
    assert rec["bands"]["B7"]["truncated_to_um"][1] == 2.45
    assert 0.019 < rec["bands"]["B7"]["fraction_outside_library"] < 0.021
    cands, skipped = candidates_from_library(lib, bs)
    assert skipped == [] and len(cands.codes) == len(lib.codes())
    # the irradiance sees the whole response again
    full = S.full_response_bands(bs, rec)
    assert full["B7"].support_um()[1] > 2.9 and full["B1"] is bs["B1"]
