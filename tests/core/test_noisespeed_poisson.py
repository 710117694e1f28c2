"""Issue #30 (noise30 item 1): the faster shot noise of core.sensing.noise keeps its statistics.

From POISSON_NORMAL_MIN (1000) mean electrons the count is the Cornish-Fisher quantile of the
Poisson at the pixel's uniform (`poisson_cornish_fisher`), not PTRS. The stated bound: at the same
uniform it equals the exact Poisson quantile except in a fraction <= POISSON_CF_MISMATCH (5e-5) of
the draws, where it is one electron off; so its distribution is within total variation 5e-5 of
Poisson(lam). Checked against scipy (the independent reference): the exact quantile
min{k : CDF(k) >= u} (scipy.special.pdtr, equal to scipy.stats.poisson.ppf) on 10^6 stratified uniforms (a quadrature of the mismatch's measure, not a
random sample), the CDF definition with scipy.special.pdtr where scipy's ppf does not reach, and a
chi-square of the seeded draws against scipy's pmf at alpha = 1e-3. PTRS's later attempts take
their words from block 1, generated only where needed (`more=`): the same words as pixel_words'.
"""
from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import special, stats

from ssmc_addon.core.sensing import noise
from ssmc_addon.core.sensing.sensor import preset_specs, to_bandset

N_U = 1_000_000
U = (np.arange(N_U) + 0.5) / N_U          # stratified uniforms: the midpoints of 10^6 equal cells


def _poisson_quantile(u, lam):
    """The exact Poisson quantile min{k : CDF(k) >= u} of sorted-or-not u by its definition: the CDF
    (scipy.special.pdtr) tabulated over +-10 sigma (which must hold every u) and a binary search.
    Equals scipy.stats.poisson.ppf on all 10^6 uniforms at each mean below (measured) at ~1/300 of
    its time; checked against ppf on every 1000th uniform in the test."""
    sd = math.sqrt(lam)
    k = np.arange(max(0.0, math.floor(lam - 10.0 * sd)), math.ceil(lam + 10.0 * sd) + 1.0)
    cdf = special.pdtr(k, lam)
    assert cdf[0] < np.min(u) and cdf[-1] >= np.max(u)
    return k[np.searchsorted(cdf, u, side="left")]


@pytest.mark.parametrize("lam", [1000.0, 1234.5, 3000.0, 1e4, 1e5])
def test_cornish_fisher_is_scipys_quantile_but_in_the_stated_fraction(lam):
    exact = _poisson_quantile(U, lam)
    assert np.array_equal(exact[::1000], stats.poisson.ppf(U[::1000], lam))
    cf = noise.poisson_cornish_fisher(U, np.full(N_U, lam))
    d = cf - exact
    assert np.abs(d).max() <= 1.0
    frac = float((d != 0).mean())
    assert frac <= noise.POISSON_CF_MISMATCH, frac
    # below the threshold the bound does not hold (why PTRS stays there): at 100 electrons the
    # mismatch is above it
    if lam == 1000.0:
        low = noise.poisson_cornish_fisher(U, np.full(N_U, 100.0)) - _poisson_quantile(U, 100.0)
        assert float((low != 0).mean()) > noise.POISSON_CF_MISMATCH


def _within(k, u, lam, j):
    """The exact Poisson quantile of u is in k - j .. k + j: CDF(k - j - 1) < u <= CDF(k + j), by
    scipy.special.pdtr for u <= 1/2 and by its complement pdtrc on 1 - u (exact in float64 there)
    above, where the CDF itself rounds to 1."""
    low = u <= 0.5
    v = 1.0 - u
    return np.where(low, (special.pdtr(k - j - 1.0, lam) < u) & (u <= special.pdtr(k + j, lam)),
                    (special.pdtrc(k - j - 1.0, lam) > v) & (special.pdtrc(k + j, lam) <= v))


@pytest.mark.parametrize("lam", [1e7, 1e10, 1e14])
def test_cornish_fisher_at_huge_means_meets_the_cdf_definition(lam):
    """Where scipy's ppf does not reach: the exact quantile is the k with CDF(k - 1) < u <= CDF(k)
    (`_within`), on every 100th stratified uniform (|z| <= 4.3). At 1e7 and 1e10 the count is that
    k but in the stated fraction; at 1e14 within one (scipy's incomplete gamma itself is not exact
    to the count there: 0.7 % of these uniforms disagree by one; beyond |z| = 5 at such means
    pdtrc was measured 10x off at 1e10, so the far tails are checked at 1e3-1e5 below)."""
    u = U[::100]
    k = noise.poisson_cornish_fisher(u, np.full(u.size, lam))
    assert np.all(_within(k, u, lam, 1))
    if lam < 1e12:
        assert float((~_within(k, u, lam, 0)).mean()) <= noise.POISSON_CF_MISMATCH


@pytest.mark.parametrize("lam", [1000.0, 1e5])
def test_cornish_fisher_in_the_far_tails_is_within_one_electron(lam):
    """z = -8.2 .. -5 and 5 .. 8.1 (toward the ends of 53-bit uniforms; the stratified grid stops
    at |z| = 4.9): within one electron of scipy.stats.poisson.ppf (these tails hold ~6e-7 of the
    draws, inside the stated total variation)."""
    u = special.ndtr(np.concatenate([np.linspace(-8.2, -5.0, 100), np.linspace(5.0, 8.1, 100)]))
    k = noise.poisson_cornish_fisher(u, np.full(u.size, lam))
    assert np.abs(k - stats.poisson.ppf(u, lam)).max() <= 1.0


def test_cornish_fisher_at_the_uniforms_ends_is_finite():
    """The largest 53-bit uniform rounds to 1.0 in float64 (noise._uniform of an all-ones word):
    its normal quantile is clipped at that of the smallest, 2^-54 (z = 8.29), not infinite."""
    u = noise._uniform(np.array([0, 2 ** 64 - 1], dtype=np.uint64))
    assert u[1] == 1.0
    k = noise.poisson_cornish_fisher(u, np.full(2, 4000.0))
    z = float(-special.ndtri(2.0 ** -54))
    assert np.all(np.isfinite(k)) and k[0] == np.ceil(4000.0 - z * math.sqrt(4000.0) + (z * z - 1) / 6
                                                         + z * (z * z + 2) / (72 * math.sqrt(4000.0)) - 0.5)
    assert k[1] - 4000.0 == pytest.approx(z * math.sqrt(4000.0), abs=z * z / 6 + 2)


def _chi2_p(k, lam):
    """Chi-square p-value of counts k against scipy's Poisson(lam) pmf, bins of >= 50 expected."""
    n = k.size
    lo, hi = int(stats.poisson.ppf(1e-4, lam)), int(stats.poisson.isf(1e-4, lam))
    edges = [lo]
    while edges[-1] <= hi:
        e = edges[-1] + 1
        while e <= hi and n * (stats.poisson.cdf(e - 1, lam) - stats.poisson.cdf(edges[-1] - 1, lam)) < 50:
            e += 1
        edges.append(e)
    cdf = stats.poisson.cdf(np.array(edges) - 1, lam)
    expected = n * np.diff(np.concatenate([[0.0], cdf[1:-1], [1.0]]))
    counts = np.histogram(k, bins=[-np.inf, *np.array(edges[1:-1]) - 0.5, np.inf])[0]
    return stats.chi2.sf(((counts - expected) ** 2 / expected).sum(), len(expected) - 1)


@pytest.mark.parametrize("lam", [999.0, 1000.0, 4000.0, 1e5])
def test_seeded_draws_pass_a_chi_square_against_scipys_pmf(lam):
    """40000 draws of the pixels' own words (seeded, so deterministic) at alpha = 1e-3, either side
    of the threshold; mean within 5 standard errors."""
    n = 40000
    w = noise.pixel_words(17, 1, 5, 0, (1, n))[0]
    k = noise.poisson_from_words(np.full(n, lam), w)
    assert np.array_equal(k, np.round(k)) and k.min() >= 0
    assert abs(k.mean() - lam) < 5 * math.sqrt(lam / n)
    assert _chi2_p(k, lam) > 1e-3


def test_ptrs_words_of_block_one_on_demand_equal_pixel_words():
    """Block 0 alone with more= (the pixels PTRS rejected once get block 1 per row) gives the
    counts of all 8 words, at means across every branch (0 to 3000 electrons)."""
    ny, nx = 7, 300
    lam = np.random.default_rng(4).uniform(0.0, 3000.0, (ny, nx))
    lam[:, :40] = np.random.default_rng(5).uniform(10.0, 40.0, (ny, 40))     # PTRS, many rejections
    full = noise.pixel_words(3, 2, 11, 50, (ny, nx))
    assert full.shape == (ny, nx, noise.PIXEL_WORDS)
    np.testing.assert_array_equal(noise.pixel_words(3, 2, 11, 50, (ny, nx), blocks=(0,)), full[..., :4])
    np.testing.assert_array_equal(noise.pixel_words(3, 2, 11, 50, (ny, nx), blocks=(1,)), full[..., 4:])
    a = noise.poisson_from_words(lam, full)
    b = noise.poisson_from_words(lam, full[..., :4], more=noise._more_words(3, 2, 11, 50, nx))
    np.testing.assert_array_equal(a, b)
    with pytest.raises(ValueError, match="block 1"):
        noise.poisson_from_words(lam, full[..., :4])


def test_render_json_records_the_noise_version():
    bands = to_bandset(preset_specs("rgb"))
    m = noise.model_for({"enabled": True, "snr": 50.0}, bands, np.array([1500.0, 1800.0, 1600.0]))
    assert m["version"] == noise.NOISE_VERSION == 2
    assert "Cornish-Fisher" in m["draws"] and f"{noise.POISSON_NORMAL_MIN:g}" in m["draws"]


def test_apply_sample_variance_at_the_cf_branch_is_poisson():
    """A flat 300 x 300 image at 2500 electrons (the Cornish-Fisher branch) through apply with read
    noise: the sample variance of the electrons is lam + r^2 within 4 standard errors of a variance
    (sqrt(2 / n) relative for a near-normal sample), the mean lam within 4 standard errors."""
    bands = to_bandset(preset_specs("rgb"))
    J = np.array([1500.0, 1800.0, 1600.0])
    m = noise.model_for({"enabled": True, "snr": 50.0, "read_noise_e": 7.0, "seed": 23}, bands, J)
    k = np.asarray(m["electrons_per_radiance"])
    L = np.broadcast_to(J / math.pi, (300, 300, 3)).copy()        # lam = SNR^2 = 2500 electrons
    e = noise.apply(L, m) * k
    n = 300 * 300
    for b in range(3):
        lam = L[0, 0, b] * k[b]
        assert lam == pytest.approx(2500.0)
        var = lam + 7.0 ** 2
        assert abs(e[..., b].mean() - lam) < 4 * math.sqrt(var / n)
        assert abs(e[..., b].var() - var) < 4 * var * math.sqrt(2.0 / n)
