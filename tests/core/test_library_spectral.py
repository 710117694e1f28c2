"""core.physics.spectral: bands, band sets and resampling of tabulated spectra."""
from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from ssmc_addon.core.physics.spectral import Band, BandSet, band_average, resample
from ssmc_addon.errors import SSMCInputError

WL = np.linspace(0.4, 2.4, 41)


def test_constant_spectrum_gives_the_constant():
    bands = BandSet.gaussian([0.5, 1.0, 2.0], 0.1)
    out = resample(WL, np.full(WL.size, 0.37), bands)
    np.testing.assert_allclose(out, 0.37, rtol=0, atol=1e-14)


def test_linear_spectrum_gives_value_at_centre():
    # a symmetric response averages a linear function to its value at the centre; the trapezoid
    # rule on a grid of FWHM/20 steps is exact for the linear part up to rounding -> 1e-12
    v = 0.1 + 0.2 * WL
    bands = BandSet.gaussian([0.7, 1.3], [0.05, 0.2])
    np.testing.assert_allclose(resample(WL, v, bands), 0.1 + 0.2 * np.array([0.7, 1.3]), atol=1e-12)


def test_narrow_band_is_point_value_and_leading_axes():
    v = np.stack([np.sin(3 * WL) ** 2, np.cos(WL)])
    b = BandSet.gaussian([1.234], 1e-4)
    out = resample(WL, v, b)
    assert out.shape == (2, 1)
    np.testing.assert_allclose(out[:, 0], [np.interp(1.234, WL, v[0]), np.interp(1.234, WL, v[1])],
                               atol=1e-9)


def test_tabulated_boxcar_srf_is_the_mean_over_the_box():
    wl_fine = np.linspace(0.4, 2.4, 2001)
    v = wl_fine ** 2
    box = Band.from_srf("box", [0.999, 1.0, 1.5, 1.501], [0, 1, 1, 0])
    # exact mean of l^2 over [1, 1.5] is (1.5^3 - 1)/(3*0.5) = 1.58333; the ramps of 1 nm add < 1e-3
    assert box.center_um == pytest.approx(1.25, abs=1e-3)
    assert band_average(wl_fine, v, box) == pytest.approx((1.5 ** 3 - 1) / 1.5, abs=2e-3)


def test_weighting_spectrum():
    v = np.where(WL < 1.0, 0.2, 0.8)
    band = Band("wide", 1.0, 0.4)
    unweighted = band_average(WL, v, band)
    heavy_blue = band_average(WL, v, band, weight=(WL, np.where(WL < 1.0, 10.0, 1.0)))
    assert heavy_blue < unweighted


def test_out_of_range_band_is_refused_not_extrapolated():
    with pytest.raises(SSMCInputError, match="outside the tabulated range") as ei:
        resample(WL, np.ones_like(WL), BandSet.gaussian([0.42], 0.1, names=["blue"]))
    assert ei.value.entry == "blue"
    # a band whose negligible tail falls outside is fine
    resample(WL, np.ones_like(WL), BandSet.gaussian([0.5], 0.05))


@pytest.mark.parametrize("kwargs, field", [
    (dict(name="", center_um=0.5, fwhm_um=0.1), "name"),
    (dict(name="a", center_um=-0.5, fwhm_um=0.1), "center_um"),
    (dict(name="a", center_um=0.5, fwhm_um=0.0), "fwhm_um"),
    (dict(name="a", center_um=float("nan"), fwhm_um=0.1), "center_um"),
    (dict(name="a", center_um=0.5, fwhm_um=0.1, srf=([0.5, 0.4], [1, 1])), "srf_wavelength_um"),
    (dict(name="a", center_um=0.5, fwhm_um=0.1, srf=([0.4, 0.5], [-1, 1])), "srf_response"),
])
def test_band_validation(kwargs, field):
    with pytest.raises(SSMCInputError) as ei:
        Band(**kwargs)
    assert ei.value.field == field


def test_bandset_names_roundtrip_and_duplicates():
    bs = BandSet.gaussian([0.45, 0.55, 0.65], 0.05, names=["B", "G", "R"], name="rgb")
    assert bs.names == ["B", "G", "R"] and bs["G"].center_um == 0.55 and len(bs) == 3
    assert BandSet.from_dict(bs.to_dict()) == bs
    srfb = Band.from_srf("t", [0.5, 0.6, 0.7], [0, 1, 0])
    assert Band.from_dict(srfb.to_dict()).srf[1].tolist() == [0, 1, 0]
    with pytest.raises(SSMCInputError, match="duplicate band name"):
        BandSet([Band("a", 0.5, 0.1), Band("a", 0.6, 0.1)])
    with pytest.raises(SSMCInputError, match="unknown key"):
        Band.from_dict({"name": "a", "center_um": 0.5, "fwhm_um": 0.1, "fwhm": 2})


def test_unsorted_table_refused():
    with pytest.raises(SSMCInputError, match="strictly increasing"):
        resample([0.5, 0.4, 0.6], [1, 2, 3], BandSet.gaussian([0.5], 0.01))


@settings(max_examples=60, deadline=None)
@given(st.lists(st.floats(0, 1), min_size=41, max_size=41),
       st.floats(0.45, 2.35), st.floats(0.001, 0.03))
def test_band_value_is_a_convex_mean(vals, center, fwhm):
    """A band average is a weighted mean: finite and inside [min, max] of the table."""
    v = np.array(vals)
    out = resample(WL, v, BandSet.gaussian([center], fwhm))
    assert np.all(np.isfinite(out))
    assert v.min() - 1e-12 <= out[0] <= v.max() + 1e-12
