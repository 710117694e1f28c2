"""Issue #16 item 1: the sensor noise and spatial model (core.sensing.noise) and its scene keys."""
from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from ssmc_addon.core.sensing import noise
from ssmc_addon.core.render import scene as sc
from ssmc_addon.core.files.paths import SCENES_DIR
from ssmc_addon.core.sensing.sensor import preset_specs, to_bandset
from ssmc_addon.errors import SSMCInputError

BANDS = to_bandset(preset_specs("rgb"))
J = np.array([1500.0, 1800.0, 1600.0])     # W m^-2 um^-1


def model(**kw):
    return noise.model_for({"enabled": True, **kw}, BANDS, J)


def test_noise_off_by_default_returns_the_radiance_unchanged():
    L = np.full((4, 5, 3), 100.0)
    m = noise.model_for(None, BANDS, J)
    assert m["enabled"] is False
    assert np.array_equal(noise.apply(L, m), L)


def test_noise_off_needs_nothing_from_the_bands():
    """Off, the model is not resolved: a thermal band (no direct sun, J = 0) does not make the
    default reference radiance J/pi invalid (regression: every thermal render failed)."""
    thermal = to_bandset(preset_specs("thermal"))
    assert noise.model_for(None, thermal, np.zeros(len(thermal)))["enabled"] is False


def test_noise_on_a_band_without_sun_needs_a_reference_radiance():
    thermal = to_bandset(preset_specs("thermal"))
    with pytest.raises(SSMCInputError) as e:
        noise.model_for({"enabled": True}, thermal, np.zeros(len(thermal)))
    assert e.value.field == "reference_radiance_w_m2_sr_um" and "J/pi is 0" in e.value.message
    m = noise.model_for({"enabled": True, "reference_radiance_w_m2_sr_um": 9.0}, thermal, np.zeros(len(thermal)))
    assert m["enabled"] and m["reference_radiance_w_m2_sr_um"] == [9.0] * len(thermal)


def test_noise_is_seeded():
    L = np.full((16, 16, 3), 80.0)
    a = noise.apply(L, model(seed=3))
    b = noise.apply(L, model(seed=3))
    c = noise.apply(L, model(seed=4))
    assert np.array_equal(a, b) and not np.array_equal(a, c)


def test_noise_snr_holds_at_the_reference_radiance():
    """SNR 50 at J/pi: the sample SNR of 40000 pixels at L_ref is 50 within its own sampling error
    (relative sd of a sample sd: 1/sqrt(2 n) = 0.35 %; 5 sigma)."""
    ref = J / math.pi
    L = np.broadcast_to(ref, (200, 200, 3))
    y = noise.apply(L, model(snr=50.0))
    snr = y.reshape(-1, 3).mean(0) / y.reshape(-1, 3).std(0)
    assert np.allclose(snr, 50.0, rtol=5 / math.sqrt(2 * 40000))
    assert np.allclose(y.reshape(-1, 3).mean(0), ref, rtol=5 / 50 / 200)


def test_noise_variance_matches_the_samples_with_read_noise_and_quantisation():
    dn = {"i_min_w_m2_sr_um": 0.0, "i_sat_w_m2_sr_um": 600.0, "gamma": 1.0, "bits": 8}
    m = noise.model_for({"enabled": True, "snr": 30.0, "read_noise_e": 20.0, "quantise": True}, BANDS, J, dn=dn)
    L = np.broadcast_to(np.array([100.0, 150.0, 50.0]), (300, 300, 3))
    y = noise.apply(L, m)
    v = noise.variance(L[0, 0], m)
    n = 90000
    assert np.allclose(y.reshape(-1, 3).var(0), v, rtol=6 * math.sqrt(2 / n) + 0.02)   # 2 %: Sheppard's step^2/12
    step = 600.0 / 255
    assert np.allclose(np.round(y / step) * step, y)          # on the DN levels


def test_noise_photon_model_electrons():
    """k = (pi D^2/4) IFOV^2 dlambda t QE lambda / (h c): 10 cm aperture, 20 urad, 60 nm, 1 ms, QE 0.5."""
    m = model(model="photon", aperture_diameter_m=0.1, ifov_urad=20.0, integration_time_s=1e-3,
              quantum_efficiency=0.5)
    b = BANDS[1]
    k = math.pi * 0.01 / 4 * (20e-6) ** 2 * b.fwhm_um * 1e-3 * 0.5 * b.center_um * 1e-6 / (
        noise.H_PLANCK * noise.C_LIGHT)
    assert math.isclose(m["electrons_per_radiance"][1], k, rel_tol=1e-12)


def test_noise_psf_sigma_gives_the_mtf_at_nyquist():
    """A Nyquist pattern (-1)^x through the PSF keeps MTF_N of its amplitude away from the borders
    (5e-3: the edge-padded border leaks in through the band-limited kernel's Nyquist component,
    measured 1.6e-3 at 64 px), a constant image stays constant, an impulse keeps its sum."""
    x = np.broadcast_to((-1.0) ** np.arange(64), (40, 64))
    for mtf in (0.6, 0.3, 0.05):
        y = noise.blur(x, noise.psf_sigma_px(mtf))
        assert np.allclose(y[:, 16:48] * x[:, 16:48], mtf, atol=5e-3)
    assert np.allclose(noise.blur(np.full((9, 7), 3.0), 0.7), 3.0)
    d = np.zeros((33, 33))
    d[16, 16] = 1.0
    assert math.isclose(noise.blur(d, 0.8).sum(), 1.0, rel_tol=1e-3)   # ringing cropped with the pad: 1.3e-4


def test_noise_only_on_the_named_bands():
    L = np.full((8, 8, 3), 100.0)
    y = noise.apply(L, model(bands=["green"]))
    assert np.array_equal(y[..., 0], L[..., 0]) and np.array_equal(y[..., 2], L[..., 2])
    assert not np.array_equal(y[..., 1], L[..., 1])


@settings(max_examples=50, deadline=None)
@given(L=st.floats(0.0, 1e4), snr=st.floats(1.0, 1e4), read=st.floats(0.0, 1e3))
def test_noise_variance_is_finite_and_positive(L, snr, read):
    m = model(snr=snr, read_noise_e=read)
    v = noise.variance(np.full(3, L), m)
    assert np.all(np.isfinite(v)) and np.all(v >= 0)
    y = noise.apply(np.full((2, 2, 3), L), m)
    assert np.all(np.isfinite(y)) and np.all(y >= -10 * (read / np.asarray(m["electrons_per_radiance"])).max() - 1e-9)


@pytest.mark.parametrize("keys, field", [
    ({"bands": ["nir"]}, "bands"),
    ({"model": "photon"}, "aperture_diameter_m"),
    ({"snr": [10.0, 20.0]}, "snr"),
    ({"snr": -1.0}, "snr"),
    ({"mtf_nyquist": 1.5}, "mtf_nyquist"),
    ({"colour": 1}, "colour"),
])
def test_noise_bad_scene_keys_name_the_field(keys, field):
    raw = {"terrain": {"default_code": 4}, "sensor": {"preset": "rgb", "noise": {"enabled": True, **keys}}}
    with pytest.raises(SSMCInputError) as ei:
        sc.validate_scene(raw, file="s.toml")
    assert ei.value.field == field and "sensor.noise" in str(ei.value)


def test_noise_off_keeps_the_scene_hash():
    a = sc.load_scene(SCENES_DIR / "example.toml")
    b = sc.load_scene(SCENES_DIR / "example.toml", overrides={"sensor": {"noise": {"seed": 5}}})
    c = sc.load_scene(SCENES_DIR / "example.toml", overrides={"sensor": {"noise": {"enabled": True}}})
    assert a.hash == b.hash != c.hash
