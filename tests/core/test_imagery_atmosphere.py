"""Issue #28 item 3: the atmosphere for real images (core.sensing.atmosphere). SPECTRL2's direct and diffuse
spectra against pvlib's implementation (the test oracle), the view-path transmittance against
Bird & Riordan's equations evaluated by hand, Chavez's dark-object path radiance against a
hand-derived value, and the configuration's refusals of physically impossible values."""
from __future__ import annotations

import math

import numpy as np
import pytest

from ssmc_addon.core.sensing import atmosphere as A
from ssmc_addon.core.physics.spectral import Band, BandSet, resample
from ssmc_addon.errors import SSMCInputError

import pvlib  # pinned test dependency (requirements/*.txt): missing fails, never skips

#: (zenith deg, day of year, pressure Pa, water cm, ozone atm-cm, tau500, alpha, albedo)
CASES = [(40.24, 227, 100000.0, 1.42, 0.3438, 0.084, 1.14, 0.2),
         (70.0, 10, 90000.0, 4.0, 0.25, 0.4, 1.3, 0.05),
         (0.0, 180, 101325.0, 0.1, 0.5, 0.0, 1.14, 0.9),
         (85.0, 355, 70000.0, 2.0, 0.3, 1.2, 0.5, 0.3)]


def _pvlib(z, doy, p, pw, oz, tau, alpha, alb):
    am = pvlib.atmosphere.get_relative_airmass(z, "kastenyoung1989")
    r = pvlib.spectrum.spectrl2(z, z, 0.0, alb, p, am, pw, oz, tau, dayofyear=doy, alpha=alpha)
    return (np.asarray(r["wavelength"]) / 1000.0, np.asarray(r["dni"]).ravel() * 1000.0,
            np.asarray(r["dhi"]).ravel() * 1000.0, np.asarray(r["dni_extra"]).ravel() * 1000.0)


@pytest.mark.parametrize("case", CASES)
def test_spectrl2_equals_pvlib(case):
    """Same equations in float64: equal to rounding (1e-12 relative: a few hundred operations of
    2.2e-16 each); W m^-2 nm^-1 -> W m^-2 um^-1."""
    z, doy, p, pw, oz, tau, alpha, alb = case
    wl, dni, dhi, et = _pvlib(*case)
    c = A.spectrl2(z, pressure_pa=p, precipitable_water_cm=pw, ozone_atm_cm=oz, aod500=tau, angstrom_alpha=alpha,
                   ground_albedo=alb, dayofyear=doy)
    np.testing.assert_allclose(c.wavelength_um, wl, rtol=1e-15)
    np.testing.assert_allclose(c.direct_normal, dni, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(c.diffuse_horizontal, dhi, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(c.extraterrestrial, et, rtol=1e-12)
    assert c.inputs["relative_airmass"] == pytest.approx(pvlib.atmosphere.get_relative_airmass(z, "kastenyoung1989"),
                                                         rel=1e-14)


def test_band_irradiance_is_the_spectrum_over_the_response():
    """band_atmosphere's J and E_sky: pvlib's spectra averaged over each band's response."""
    bands = BandSet([Band("b", 0.55, 0.06), Band("n", 0.86, 0.04), Band("s", 2.2, 0.2)])
    cfg = A.check_config({"pressure_pa": 95000.0, "bands": {"s": {"path_radiance_w_m2_sr_um": 0.1}}},
                         bands.names)
    radiance = {"b": np.full(100, 50.0), "n": np.full(100, 10.0)}
    rec = A.band_atmosphere(bands, cfg, sun_zenith_deg=35.0, dayofyear=100, radiance=radiance)
    wl, dni, dhi, _ = _pvlib(35.0, 100, 95000.0, 1.42, 0.3438, 0.084, 1.14, 0.2)
    np.testing.assert_allclose(rec["direct_w_m2_um"], resample(wl, dni, bands), rtol=1e-12)
    np.testing.assert_allclose(rec["sky_w_m2_um"], resample(wl, dhi, bands), rtol=1e-12)
    assert rec["source"]["path_radiance_w_m2_sr_um"] == ["dark_object", "dark_object", "given"]
    assert rec["model"]["pressure_from"] == "given"


def test_view_path_transmittance_by_hand():
    """Monochromatic at 0.5 um, nadir, no aerosol, water vapour or ozone: only Rayleigh (and mixed
    gases, whose coefficient is 0 at 0.5 um in Bird & Riordan's table): T = exp(-m p/101300 /
    (0.5^4 (115.6406 - 1.3366 / 0.5^2))), m = Kasten & Young's air mass at 0 deg."""
    wl, T = A.beam_transmittance(0.0, pressure_pa=101325.0, precipitable_water_cm=0.0, ozone_atm_cm=0.0, aod500=0.0)
    k = int(np.flatnonzero(np.isclose(wl, 0.5))[0])
    m = 1.0 / (1.0 + 0.50572 * 96.07995 ** -1.6364)
    want = math.exp(-m * 101325.0 / 101300.0 / (0.5 ** 4 * (115.6406 - 1.3366 / 0.25)))
    assert T[k] == pytest.approx(want, rel=1e-13)
    # a slant path transmits less; aerosol transmits less
    _, T30 = A.beam_transmittance(30.0, pressure_pa=101325.0, precipitable_water_cm=0.0, ozone_atm_cm=0.0, aod500=0.0)
    _, Ta = A.beam_transmittance(0.0, pressure_pa=101325.0, precipitable_water_cm=0.0, ozone_atm_cm=0.0, aod500=0.3)
    assert T30[k] < T[k] and Ta[k] == pytest.approx(want * math.exp(-0.3 * m), rel=1e-12)


def test_dark_object_by_hand():
    """20000 valid pixels: one dead pixel at 0.5, the rest at 2.0 and above. k = ceil(1e-4 x 20000) = 2:
    L_dark = 2.0 (the dead pixel does not set it). With J = 1000 W m^-2 um^-1, E_sky = 100, sun zenith
    60 deg, T = 0.9: L_1% = 0.01 x 0.9 x (1000 x 0.5 + 100) / pi = 5.4 / pi = 1.718873385...,
    L_path = 2.0 - 5.4 / pi = 0.281126614..."""
    v = np.concatenate([[0.5], np.full(9999, 2.0), np.linspace(2.0, 40.0, 10000)])
    assert A.dark_object_radiance(v) == 2.0
    lp, l1 = A.dark_object_path_radiance(2.0, 1000.0, 100.0, 60.0, 0.9)
    assert l1 == pytest.approx(5.4 / math.pi, rel=1e-14)
    assert lp == pytest.approx(2.0 - 5.4 / math.pi, rel=1e-13)
    # NaN (nodata) is no dark object
    assert A.dark_object_radiance(np.concatenate([v, [np.nan] * 5])) == 2.0
    # darker than a 1 % reflector: no negative path radiance, 0
    assert A.dark_object_path_radiance(1.0, 1000.0, 100.0, 60.0, 0.9)[0] == 0.0


def test_dark_object_in_band_atmosphere_is_recorded():
    bands = BandSet([Band("r", 0.65, 0.05)])
    cfg = A.check_config(None, bands.names)
    v = np.concatenate([np.full(5, 6.0), np.full(10000, 30.0)])
    rec = A.band_atmosphere(bands, cfg, sun_zenith_deg=30.0, dayofyear=200, radiance={"r": v})
    J, E, T = rec["direct_w_m2_um"][0], rec["sky_w_m2_um"][0], rec["transmittance"][0]
    want = 6.0 - 0.01 * T * (J * math.cos(math.radians(30.0)) + E) / math.pi
    assert rec["path_radiance_w_m2_sr_um"][0] == pytest.approx(want, rel=1e-12)
    assert want > 0 and rec["dark_object"]["r"]["l_dark_w_m2_sr_um"] == 6.0
    dark = A.band_atmosphere(bands, cfg, sun_zenith_deg=30.0, dayofyear=200, radiance={"r": np.full(100, 0.01)})
    assert dark["path_radiance_w_m2_sr_um"] == [0.0] and "band r" in dark["notes"][0]


@pytest.mark.parametrize("cfg,field", [
    ({"bands": {"b": {"transmittance": 1.7}}}, "atmosphere.bands.b.transmittance"),
    ({"bands": {"b": {"path_radiance_w_m2_sr_um": -0.5}}}, "atmosphere.bands.b.path_radiance_w_m2_sr_um"),
    ({"bands": {"b": {"direct_w_m2_um": -1.0}}}, "atmosphere.bands.b.direct_w_m2_um"),
    ({"bands": {"b": {"transmitance": 0.9}}}, "atmosphere.bands.b.transmitance"),
    ({"bands": {"x": {"transmittance": 0.9}}}, "atmosphere.bands.x"),
    ({"aod500": 9.0}, "atmosphere.aod500"),
    ({"precipitable_water_cm": -1.0}, "atmosphere.precipitable_water_cm"),
    ({"ground_albedo": 1.5}, "atmosphere.ground_albedo"),
    ({"pressure_pa": 5.0}, "atmosphere.pressure_pa"),
    ({"path_radiance": "guess"}, "atmosphere.path_radiance"),
    ({"turbidity": 0.1}, "atmosphere.turbidity"),
    ({"aod500": float("nan")}, "atmosphere.aod500"),
])
def test_impossible_values_refused(cfg, field):
    with pytest.raises(SSMCInputError) as ei:
        A.check_config(cfg, ["b"], file="atm.json")
    assert ei.value.field == field and ei.value.file == "atm.json", str(ei.value)
