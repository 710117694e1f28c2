"""Issue #30 item 4: noise that tiles. core.sensing.noise draws every pixel's noise from a counter-based
generator keyed by (seed, band, global row, global column) and applies the PSF as a finite kernel,
so a window of the image with the PSF's halo gives the untiled image's noisy pixels bit for bit;
core.scale.scaleout renders that halo around each tile."""
from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import stats

from ssmc_addon.core.sensing import noise
from ssmc_addon.core.sensing.sensor import preset_specs, to_bandset
from tests.core.test_noisespeed_poisson import _chi2_p

BANDS = to_bandset(preset_specs("rgb"))
J = np.array([1500.0, 1800.0, 1600.0])     # W m^-2 um^-1


def _model(**kw):
    return noise.model_for({"enabled": True, **kw}, BANDS, J)


def _image(ny=70, nx=90):
    """Radiance W m^-2 sr^-1 um^-1 from 0 to 600 (means of 0 to ~2e4 electrons at SNR 30, the
    inversion, PTRS and every branch between), a patch of NaN (no terrain) and exact zeros."""
    L = np.random.default_rng(0).uniform(0.0, 600.0, (ny, nx, 3))
    L[:, :6] *= 1e-3                      # means below 10 electrons: the inversion branch
    L[5:9, 5:9] = np.nan
    L[60:, 80:] = 0.0
    return L


def test_pixel_words_are_a_function_of_the_global_pixel_only():
    whole = noise.pixel_words(7, 2, 0, 0, (12, 40))
    for r0, c0, h, w in [(0, 0, 5, 7), (3, 11, 9, 29), (11, 39, 1, 1), (4, 1, 8, 2)]:
        np.testing.assert_array_equal(noise.pixel_words(7, 2, r0, c0, (h, w)), whole[r0:r0 + h, c0:c0 + w])
    assert not np.array_equal(noise.pixel_words(8, 2, 0, 0, (12, 40)), whole)      # seed
    assert not np.array_equal(noise.pixel_words(7, 1, 0, 0, (12, 40)), whole)      # band
    # every word of every pixel distinct (no two pixels share a counter)
    assert np.unique(whole).size == whole.size


@pytest.mark.parametrize("keys", [
    {"snr": 30.0, "read_noise_e": 5.0, "mtf_nyquist": 0.3},
    {"snr": 30.0, "mtf_nyquist": 0.9},
    {"snr": 30.0, "read_noise_e": 2.0},
    {"snr": 30.0, "read_noise_e": 20.0, "quantise": True, "mtf_nyquist": 0.05},
])
def test_a_window_with_the_psf_halo_equals_the_whole_image(keys):
    dn = {"i_min_w_m2_sr_um": 0.0, "i_sat_w_m2_sr_um": 600.0, "gamma": 1.0, "bits": 8}
    m = noise.model_for({"enabled": True, **keys}, BANDS, J, dn=dn)
    L = _image()
    ny, nx = L.shape[:2]
    whole = noise.apply(L, m)
    R = noise.psf_radius_px(m["psf_sigma_px"]) if m["psf_sigma_px"] else 0
    for r0, r1, c0, c1 in [(0, 35, 0, 45), (35, 70, 45, 90), (10, 40, 20, 70), (0, 70, 30, 60)]:
        a0, a1, b0, b1 = max(0, r0 - R), min(ny, r1 + R), max(0, c0 - R), min(nx, c1 + R)
        part = noise.apply(L[a0:a1, b0:b1], m, origin=(a0, b0))[r0 - a0:r1 - a0, c0 - b0:c1 - b0]
        np.testing.assert_array_equal(part, whole[r0:r1, c0:c1])
    if R:   # the halo is needed: without it the PSF stops at the window's edge
        part = noise.apply(L[10:40, 20:70], m, origin=(10, 20))
        assert not np.array_equal(part, whole[10:40, 20:70])
    # the draws are at the global coordinates: the same window drawn as if at (0, 0) differs
    assert not np.array_equal(noise.apply(L[35:70, 45:90], m), whole[35:70, 45:90])


@pytest.mark.parametrize("lam", [0.7, 4.0, 9.99, 10.0, 11.5, 37.0, 2500.0])
def test_shot_noise_counts_follow_the_poisson_pmf(lam):
    """40000 draws at one mean against scipy's Poisson pmf: chi-square over bins of >= 50 expected
    counts (the draws are fixed by the seed, so the test is deterministic; p > 1e-3), and the sample
    mean within 5 standard errors."""
    n = 40000
    w = noise.pixel_words(11, 0, 3, 0, (1, n))[0]
    k = noise.poisson_from_words(np.full(n, lam), w)
    assert np.array_equal(k, np.round(k)) and k.min() >= 0
    assert abs(k.mean() - lam) < 5 * math.sqrt(lam / n)
    assert _chi2_p(k, lam) > 1e-3       # bins of consecutive counts holding >= 50 expected draws


@pytest.mark.parametrize("mtf", [0.9, 0.6, 0.3, 0.05, 1e-6])
def test_psf_kernel_response(mtf):
    """The finite kernel's response is exactly 1 at f = 0 and MTF_N at Nyquist, and within 1e-2 of
    the Gaussian transfer function exp(-2 pi^2 sigma^2 f^2) between (docs: 8.6e-3 at 0.3)."""
    s = noise.psf_sigma_px(mtf)
    k = np.asarray(noise.psf_kernel(s))
    assert k.size == 2 * noise.psf_radius_px(s) + 1 and np.allclose(k, k[::-1], rtol=0, atol=0)
    f = np.linspace(0.0, 0.5, 1001)
    r = noise.psf_response(s, f)
    assert r[0] == pytest.approx(1.0, abs=1e-14) and r[-1] == pytest.approx(mtf, abs=1e-14)
    assert np.abs(r - np.exp(-2 * math.pi ** 2 * s * s * f * f)).max() < 1e-2
    x = np.broadcast_to((-1.0) ** np.arange(96), (40, 96))     # a Nyquist pattern keeps MTF_N
    y = noise.blur(x, s)
    assert np.allclose(y[:, 20:76] * x[:, 20:76], mtf, rtol=0, atol=1e-12)


def test_plan_renders_the_psf_halo_around_each_tile(tmp_path):
    """[sensor.noise] with mtf_nyquist: each tile renders its pixels + psf_radius_px (16 px here),
    clipped at the image's edges, draws the noise at those global coordinates and keeps its own."""
    from ssmc_addon.core.scale import scaleout as S
    from ssmc_addon.core.render.scene import load_scene
    from tests.scaleout_scene import make_scene
    scene = make_scene(tmp_path, extra="[sensor.noise]\nenabled = true\nsnr = 40.0\nmtf_nyquist = 0.3\n")
    sc = load_scene(scene)
    plan = S.plan_tiles(sc, (2, 2))
    assert plan.psf_halo_px == 16
    by = {(t.ix, t.iy): t for t in plan.tiles}
    assert by[(0, 0)].render_px == (0, 0, 56, 56) and by[(1, 1)].render_px == (24, 24, 56, 56)
    assert by[(1, 0)].render_px == (24, 0, 56, 56)
    spec = S.tile_spec(plan, by[(1, 0)], scene, {}, tmp_path / "tiles")
    assert spec["resolution"] == [56, 56] and spec["noise_origin"] == [0, 24] and spec["crop"] == [0, 16, 40, 40]
    # the rendered centre: 56 px from column 24 -> centre at column 52 of 80: 12 m east of the image's
    assert spec["camera_bounds"][0][0] - plan.bounds[0][0] == pytest.approx(12.0, abs=1e-6)
    off = S.plan_tiles(load_scene(make_scene(tmp_path / "off")), (2, 2))
    assert off.psf_halo_px == 0 and all(t.render_px == t.px for t in off.tiles)
    assert S.tile_spec(off, off.tiles[0], scene, {}, tmp_path / "tiles")["crop"] is None


def test_poisson_inversion_is_scipys_quantile():
    """The CDF inversion (small means and PTRS's rare fallback) against scipy.stats.poisson.ppf, the
    independent quantile, at 20000 random (u, lam), lam up to 3000 and 0."""
    from ssmc_addon.core.sensing.noise import _poisson_invert
    rng = np.random.default_rng(3)
    u, lam = rng.random(20000), rng.uniform(0.0, 3000.0, 20000)
    lam[:50] = 0.0
    lam[50:2000] = rng.uniform(0.0, 12.0, 1950)
    np.testing.assert_array_equal(_poisson_invert(u, lam), stats.poisson.ppf(u, lam))
    from ssmc_addon.core.sensing.noise import _poisson_quantile
    np.testing.assert_array_equal(_poisson_quantile(u, lam), stats.poisson.ppf(u, lam))
    # PTRS's fallback at huge means (the pmf recursion hung there): the quantile's definition,
    # CDF(k - 1) < u <= CDF(k), with scipy's CDF (its ppf fails to NaN up there)
    from scipy.special import pdtr
    big = np.geomspace(1e4, 5e14, 2000)
    k = _poisson_quantile(u[:2000], big)
    assert np.all(pdtr(k, big) >= u[:2000]) and np.all(pdtr(k - 1.0, big) < u[:2000])
