"""core.physics.illumination: the shipped ASTM G173 table, its extraction and the per-band integrals."""
import subprocess
import sys

import numpy as np
import pytest

from ssmc_addon.core.physics import illumination as il
from ssmc_addon.core.files.paths import ROOT_DIR
from ssmc_addon.core.sensing.sensor import preset_specs, to_bandset

_trapz = getattr(np, "trapezoid", None) or np.trapz


def test_render_g173_integrals_match_the_notes():
    # notes §7: integrals 1347.9, 1000.4, 900.1 W/m^2 (trapezoid over the table's own samples)
    wl, et, gt, dn, dh = il.load_g173()
    assert _trapz(et, wl) == pytest.approx(1347.9, abs=0.1)
    assert _trapz(gt, wl) == pytest.approx(1000.4, abs=0.1)
    assert _trapz(dn, wl) == pytest.approx(900.1, abs=0.1)
    # horizontal diffuse: clear-sky AM1.5 broadband diffuse is of order 100 W/m^2 and never negative
    assert np.all(dh >= 0) and 60 < _trapz(dh, wl) < 160


def test_render_g173_extraction_is_reproducible(tmp_path):
    import pvlib  # noqa: F401  (pinned test dependency: missing fails, never skips)
    out = tmp_path / "g.csv"
    subprocess.run([sys.executable, str(ROOT_DIR / "tools" / "extract_astm_g173.py"), "--out", str(out)],
                   check=True, capture_output=True)
    shipped = (ROOT_DIR / "ssmc_addon" / "data" / "astm_g173.csv").read_bytes()
    assert out.read_bytes() == shipped
    assert b"licence" in shipped and b"sha256" in shipped


def test_render_band_illumination_is_a_weighted_mean():
    # A 1 nm wide band at 0.5 um equals the table value there to the table's own interpolation.
    wl, _et, _gt, dn, _dh = il.load_g173()
    from ssmc_addon.core.physics.spectral import Band
    r = il.band_illumination([Band("n", 0.5, 0.001)])
    assert r.direct[0] == pytest.approx(np.interp(0.5, wl, dn), rel=0.02)
    ms = il.band_illumination(to_bandset(preset_specs("multispectral")))
    assert np.all(ms.direct > 0) and np.all(ms.sky > 0)
    assert np.all(ms.sky < ms.direct)
    th = il.band_illumination(to_bandset(preset_specs("thermal")))
    assert th.direct[0] == 0.0 and th.notes
