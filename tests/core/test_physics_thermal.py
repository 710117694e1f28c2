"""Thermal emission (notes §2): Planck radiance, gamma H(mu) B, Kirchhoff, band averages."""
import numpy as np
import pytest

from ssmc_addon.core.physics import hapke
from ssmc_addon.core.physics.geometry import geometry_from_angles
from ssmc_addon.core.physics.hfunc import H
from ssmc_addon.core.physics.params import HapkeParams
from ssmc_addon.errors import SSMCInputError

pytestmark = pytest.mark.core
SIGMA = 5.670374419e-8   # Stefan-Boltzmann, W m^-2 K^-4 (CODATA 2018, exact from h, c, k)


def test_planck_known_values():
    # B_lambda(10 um, 300 K) = 9.9240 W m^-2 sr^-1 um^-1 (textbook value)
    assert abs(hapke.planck_radiance(10.0, 300.0) - 9.92403) < 1e-4
    # Wien: peak at 2897.771955 / T um
    wl = np.linspace(8.0, 12.0, 400001)
    assert abs(wl[np.argmax(hapke.planck_radiance(wl, 300.0))] - 2897.771955 / 300) < 2e-5


@pytest.mark.parametrize("T", [250.0, 300.0, 1000.0, 5778.0])
def test_planck_integrates_to_stefan_boltzmann(T):
    # pi Int B dlambda = sigma T^4; log-spaced trapezoid over 0.01 .. 1e5 um: error < 1e-6 relative
    wl = np.geomspace(1e-2, 1e5, 400001)
    b = hapke.planck_radiance(wl, T)
    total = np.pi * np.sum(0.5 * (b[1:] + b[:-1]) * np.diff(wl))
    assert abs(total / (SIGMA * T ** 4) - 1) < 1e-6


def test_planck_no_overflow_and_validation():
    b = hapke.planck_radiance(np.array([0.05, 0.3, 1e4]), np.array([[3.0], [50.0], [1e5]]))
    assert np.all(np.isfinite(b)) and np.all(b >= 0) and b[0, 0] == 0.0
    with pytest.raises(SSMCInputError, match="wavelength"):
        hapke.planck_radiance(0.0, 300)
    with pytest.raises(SSMCInputError, match="temperature"):
        hapke.planck_radiance(10.0, -1)


def test_thermal_is_gamma_H_B_and_kirchhoff():
    p = HapkeParams(w=[0.2, 0.9], h=0.1, b0=0.0)
    mu = np.array([0.05, 0.5, 1.0])
    g = geometry_from_angles(30.0, np.degrees(np.arccos(mu)), 0.0)
    t = hapke.evaluate(p, g, quantity="radiance", irradiance=0.0, temperature_k=300.0, wavelength_um=[8.0, 11.0])
    expect = np.sqrt(1 - p.w) * H(g.mu[:, None], p.w) * hapke.planck_radiance(np.array([8.0, 11.0]), 300.0)
    np.testing.assert_allclose(t.thermal, expect, rtol=1e-14)
    assert t.unit == "W m^-2 sr^-1 um^-1" and "thermal" in t.included
    np.testing.assert_allclose(t.total, t.thermal)            # J = 0: emission only
    # Kirchhoff: emissivity + directional-hemispherical reflectance = 1 (exact H, isotropic, no opposition)
    eps = hapke.directional_emissivity(p, mu)
    rh = hapke.directional_hemispherical_r(p, mu)
    np.testing.assert_allclose(eps + rh, 1.0, atol=1e-6)


def test_band_averaged_planck():
    wl = [np.linspace(10.0, 10.0 + 1e-6, 3), np.linspace(8.0, 12.0, 4001)]
    b = hapke.band_planck_radiance(wl, 300.0)
    assert abs(b[0] - hapke.planck_radiance(10.0 + 0.5e-6, 300.0)) < 1e-9   # mid-band of a 1e-6 um band
    ref = np.mean(hapke.planck_radiance(np.linspace(8.0, 12.0, 4001), 300.0))
    assert abs(b[1] - ref) / ref < 1e-4
    # through evaluate with precomputed band radiances
    p = HapkeParams(w=[0.5, 0.5], h=0.1, temperature_k=300.0)
    t = hapke.evaluate(p, geometry_from_angles(0.0, 0.0, 0.0), quantity="radiance", irradiance=[0, 0], planck=b)
    np.testing.assert_allclose(t.thermal, np.sqrt(0.5) * H(1.0, 0.5) * b, rtol=1e-14)
    with pytest.raises(SSMCInputError):
        hapke.band_planck_radiance([np.array([10.0])], 300.0)


def test_thermal_needs_radiance_and_wavelength():
    p = HapkeParams(w=0.5, h=0.1)
    g = geometry_from_angles(0.0, 0.0, 0.0)
    with pytest.raises(SSMCInputError, match="radiance"):
        hapke.evaluate(p, g, quantity="r", temperature_k=300.0)
    with pytest.raises(SSMCInputError, match="wavelength"):
        hapke.evaluate(p, g, quantity="radiance", irradiance=1.0, temperature_k=300.0)
    with pytest.raises(SSMCInputError, match="irradiance"):
        hapke.evaluate(p, g, quantity="radiance")
