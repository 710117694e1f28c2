"""One band average of the illumination (hardening round 4, item 3).

core.physics.illumination.band_illumination (ASTM G173) and core.sensing.atmosphere.band_atmosphere
(SPECTRL2) each averaged a direct-normal and a horizontal-diffuse spectrum over every band with
their own calls. Their quadratures were compared: both were core.physics.spectral.resample (the
trapezoid rule on the union of the response grid and the table's wavelengths), so the difference
between them is 0 and both now call illumination.band_irradiance. Given the same spectrum, the
two callers give the same numbers bit for bit.
"""
import numpy as np
import pytest

from ssmc_addon.core.physics import illumination as il
from ssmc_addon.core.physics.spectral import Band, BandSet, resample
from ssmc_addon.core.sensing import atmosphere as A

BANDS = BandSet([Band("b", 0.48, 0.06), Band("g", 0.56, 0.035), Band("n", 0.865, 0.03),
                 Band("w", 1.375, 0.01), Band("s", 2.2, 0.18)])


def _g173_as_spectrl2(monkeypatch):
    wl, et, _gt, dn, dh = il.load_g173()

    def fake(zenith_deg, **kw):
        return A.ClearSky(wavelength_um=wl, direct_normal=dn, diffuse_horizontal=dh, extraterrestrial=et,
                          zenith_deg=float(zenith_deg), inputs={"fake": "ASTM G173 spectra"})
    monkeypatch.setattr(A, "spectrl2", fake)
    # (the view path's transmittance on the same wavelengths: not part of the comparison)
    monkeypatch.setattr(A, "beam_transmittance", lambda zenith_deg, **kw: (wl, np.ones_like(wl)))


def test_both_callers_give_the_same_numbers_for_the_same_spectrum(monkeypatch):
    _g173_as_spectrl2(monkeypatch)
    cfg = A.check_config({"path_radiance": "none"}, BANDS.names)
    rec = A.band_atmosphere(BANDS, cfg, sun_zenith_deg=48.19, dayofyear=81)
    g = il.band_illumination(BANDS)
    assert rec["direct_w_m2_um"] == [float(v) for v in g.direct]      # bit for bit
    assert rec["sky_w_m2_um"] == [float(v) for v in g.sky]


def test_band_atmosphere_uses_the_one_band_average(monkeypatch):
    calls = []

    def sentinel(wl, dn, dh, band):
        calls.append(band.name)
        return 100.0 + len(calls), 10.0 + len(calls)
    monkeypatch.setattr(il, "band_irradiance", sentinel)
    cfg = A.check_config({"path_radiance": "none"}, BANDS.names)
    rec = A.band_atmosphere(BANDS, cfg, sun_zenith_deg=30.0, dayofyear=100)
    assert calls == list(BANDS.names)
    assert rec["direct_w_m2_um"] == [101.0, 102.0, 103.0, 104.0, 105.0]
    assert rec["sky_w_m2_um"] == [11.0, 12.0, 13.0, 14.0, 15.0]
    calls.clear()
    g = il.band_illumination(BANDS)
    assert calls == list(BANDS.names) and list(g.direct) == [101.0, 102.0, 103.0, 104.0, 105.0]


@pytest.mark.parametrize("b", list(BANDS), ids=lambda b: b.name)
def test_band_irradiance_is_each_spectrum_resampled_alone(b):
    sky = A.spectrl2(40.0, dayofyear=200)
    j, e = il.band_irradiance(sky.wavelength_um, sky.direct_normal, sky.diffuse_horizontal, b)
    assert j == float(resample(sky.wavelength_um, sky.direct_normal, [b])[0])
    assert e == float(resample(sky.wavelength_um, sky.diffuse_horizontal, [b])[0])
