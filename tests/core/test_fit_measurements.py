"""Measurement CSV reader (core.fit.measurements): layouts, unit conversion, validation errors."""
import math

import numpy as np
import pytest

from ssmc_addon.core.fit.measurements import from_arrays, phase_angle_deg, read_measurements
from ssmc_addon.errors import SSMCInputError


def _write(tmp_path, text, name="m.csv"):
    p = tmp_path / name
    p.write_text(text)
    return p


def test_gonio_files_read_as_wide_reff(shared_dir):
    for name in ("BC03-01_run1_dry_i40_extract.csv", "sp2_run1_dry_i40_extract.csv"):
        m = read_measurements(shared_dir / "data" / "gonio" / name)
        assert m.n_geometries == 39 and m.n_bands == 8 and m.quantity == "reff"
        assert m.layout == "wide" and len(m.sha256) == 64
        np.testing.assert_allclose(m.wavelength_um[[0, -1]], [0.45, 2.2])
        assert set(np.unique(m.i_deg)) == {40.0}
        # view azimuth 0 = backscatter: e = 40, psi = 0 is the hot spot (g = 0)
        g = m.phase_deg()
        assert g.min() == pytest.approx(0.0, abs=1e-6) and g.max() == pytest.approx(100.0, abs=1e-6)
        # the ten nadir rows are one physical geometry (azimuth undefined at e = 0)
        groups = m.repeat_groups()
        assert max(len(gr) for gr in groups) == 10


def test_phase_angle_matches_eq1():
    i, e, psi = np.array([30.0, 60, 45, 0]), np.array([30.0, 45, 60, 20]), np.array([0.0, 180, 90, 77])
    ref = np.degrees(np.arccos(np.cos(np.radians(i)) * np.cos(np.radians(e))
                               + np.sin(np.radians(i)) * np.sin(np.radians(e)) * np.cos(np.radians(psi))))
    np.testing.assert_allclose(phase_angle_deg(i, e, psi), ref, atol=1e-9)


def test_long_layout_with_phase_sigma_and_quantities(tmp_path):
    # phase instead of psi; BRDF in sr^-1 -> REFF = pi * BRDF
    p = _write(tmp_path, "# quantity: brdf\n# sample: test\n"
               "i_deg,e_deg,phase_deg,band,wavelength_um,value,sigma\n"
               "30,30,0,red,0.65,0.1,0.001\n30,30,0,nir,0.85,0.2,0.002\n"
               "30,30,60,red,0.65,0.05,0.001\n30,0,30,nir,0.85,0.15,0.002\n")
    m = read_measurements(p)
    assert m.bands == ("red", "nir") and m.quantity == "brdf" and m.layout == "long"
    assert m.n_geometries == 3 and m.mask.sum() == 4
    np.testing.assert_allclose(m.phase_deg(), [0, 60, 30], atol=1e-5)  # acos near 1: ~1e-7 deg
    reff, sig = m.reff()
    assert reff[0, 0] == pytest.approx(math.pi * 0.1) and sig[0, 1] == pytest.approx(math.pi * 0.002)
    assert np.isnan(reff[1, 1])  # not measured
    assert m.metadata["sample"] == "test"


@pytest.mark.parametrize("qty,value,expect", [
    ("reff", 0.3, 0.3),
    ("radiance_factor", 0.3, 0.3 / math.cos(math.radians(60))),
    ("r", 0.05, math.pi * 0.05 / math.cos(math.radians(60))),
    ("radiance", 100.0, math.pi * 100.0 / (1500.0 * math.cos(math.radians(60)))),
])
def test_quantity_conversions_to_reff(tmp_path, qty, value, expect):
    extra = ",irradiance_w_m2_um" if qty == "radiance" else ""
    extra_v = ",1500" if qty == "radiance" else ""
    p = _write(tmp_path, f"i_deg,e_deg,psi_deg,band,value,quantity{extra}\n60,10,0,b1,{value},{qty}{extra_v}\n")
    reff, _ = read_measurements(p).reff()
    assert reff[0, 0] == pytest.approx(expect, rel=1e-12)


def test_nan_values_are_dropped_and_flagged(tmp_path):
    p = _write(tmp_path, "i_deg,e_deg,psi_deg,BRF_500nm,BRF_600nm\n40,0,0,0.1,NaN\n40,20,0,nan,\n40,40,0,0.2,0.3\n")
    m = read_measurements(p)
    assert m.n_geometries == 2 and m.mask.sum() == 3
    assert any("NaN" in f for f in m.flags) and any("dropped" in f and "3" in f for f in m.flags)


@pytest.mark.parametrize("text,field,words", [
    ("", None, "empty"),
    ("# only a comment\n", None, "empty"),
    ("i_deg,e_deg,psi_deg,BRF_500nm\n", None, "no data"),
    ("i_deg,e_deg,psi_deg,BRF_500nm\n95,0,0,0.1\n", "i_deg", "[0, 90)"),
    ("i_deg,e_deg,psi_deg,BRF_500nm\n40,90,0,0.1\n", "e_deg", "[0, 90)"),
    ("i_deg,e_deg,psi_deg,BRF_500nm\n40,nan,0,0.1\n", "e_deg", "missing"),
    ("i_deg,e_deg,psi_deg,BRF_500nm\n40,10,0,-0.02\n", "BRF_500nm", "negative"),
    ("i_deg,e_deg,psi_deg,BRF_500nm\n40,10,0,inf\n", "BRF_500nm", "infinite"),
    ("i_deg,e_deg,psi_deg,BRF_500nm\n40,10,0,abc\n", "BRF_500nm", "not a number"),
    ("i_deg,e_deg,psi_deg,BRF_500nm\n40,10,0,nan\n", "value", "no usable"),
    ("i_deg,e_deg,psi_deg,BRF_500nm,sigma_500nm\n40,10,0,0.1,0\n", "sigma_500nm", "positive"),
    ("i_deg,e_deg,BRF_500nm\n40,10,0.1\n", "psi_deg or phase_deg", "missing geometry"),
    ("i_deg,e_deg,phase_deg,band,value,quantity\n40,10,70,b,0.1,reff\n", "phase_deg", "impossible"),
    ("i_deg,e_deg,psi_deg,band,value\n40,10,0,b,0.1\n", "quantity", "not stated"),
    ("i_deg,e_deg,psi_deg,band,value,quantity\n40,10,0,b,0.1,albedo\n", "quantity", "unknown quantity"),
    ("i_deg,e_deg,psi_deg,band,value,quantity\n40,10,0,b,0.1,radiance\n", "irradiance_w_m2_um", "irradiance"),
    ("i_deg,e_deg,psi_deg,foo\n40,10,0,1\n", "value", "no value columns"),
    ("i_deg,e_deg,psi_deg,BRF_500nm\n40,10,0\n", None, "columns"),
])
def test_bad_files_raise_clear_errors(tmp_path, text, field, words):
    p = _write(tmp_path, text)
    with pytest.raises(SSMCInputError) as exc:
        read_measurements(p)
    assert exc.value.file == str(p)
    assert exc.value.field == field
    assert words in str(exc.value)
    if "\n" in text.strip() and field not in (None, "value", "quantity", "psi_deg or phase_deg", "irradiance_w_m2_um"):
        assert exc.value.entry == "line 2"


def test_binary_and_missing_files(tmp_path):
    p = tmp_path / "g.csv"
    p.write_bytes(b"\x00\x01\x02garbage")
    with pytest.raises(SSMCInputError, match="binary"):
        read_measurements(p)
    with pytest.raises(SSMCInputError, match="not found"):
        read_measurements(tmp_path / "nope.csv")


def test_from_arrays_validates():
    with pytest.raises(SSMCInputError, match=r"\[0, 90\)"):
        from_arrays([100.0], [0.0], [0.0], [[0.1]])
    with pytest.raises(SSMCInputError, match="non-negative"):
        from_arrays([10.0], [0.0], [0.0], [[-0.1]])
    m = from_arrays([10.0, 20.0], [0.0, 30.0], [-30.0, 400.0], [[0.1], [0.2]])
    np.testing.assert_allclose(m.psi_deg, [330.0, 40.0])
