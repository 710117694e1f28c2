"""The 4-sample pilot of `[render] accuracy` (issue #27 round 6; core.render.accuracy.pilot_bounds,
pilot_percentile, pilot_need, pilot_hopeless, pilot_rows): the strips' reference is a 2 x 2 grid mean
whose own error is carried per pixel (z standard errors, tail PILOT_REF_TAIL) and whose tail is
carried into the order statistic's percentile. Synthetic pixels with a known true mean (seed 604117,
drawn with `secrets.randbelow(10**6)` for this file): the bound on the p99 of the true 1-sample
error covers it at the stated confidence, and does not where the reference's error is dropped."""
import math

import numpy as np
import pytest
from scipy.special import ndtri

from ssmc_addon.core.render import accuracy as A


def test_pilot_percentile_and_need_known_answers():
    # P(e > t) <= P(u > t) + P(e > u): 1 % of the true errors at most = 0.9 % of the bounds + 0.1 %
    assert A.pilot_percentile(99.0, 0.001) == pytest.approx(99.1, abs=1e-12)
    assert A.pilot_percentile(99.5, 0.001) == pytest.approx(99.6, abs=1e-12)
    # the largest of n bounds the p99.1 at 95 % once 0.991^n <= 0.05: n = 332 (0.991^331 = 0.05028,
    # 0.991^332 = 0.04983); the p99: 299 (as round 3)
    assert 0.991 ** 331 > 0.05 > 0.991 ** 332
    assert A.pilot_need(99.1) == 332 and A.pilot_need(99.0) == 299
    # the strips' bound: z = 3.2905 (the normal's 0.9995 point) for the 0.1 % two-sided tail
    b = A.pilot_bounds(np.array([[[11.0]]]), np.array([[[10.0]]]), np.array([[[0.1]]]), [0.0])
    assert b[0, 0, 0] == pytest.approx((1.0 + 3.2905267314918945 * 0.1) / 10.0, rel=1e-9)


def test_pilot_rows_at_4_samples_fit_a_48_px_image():
    # 48 x 48, all covered: h_min = ceil(1.25 x 332 / (4 x 48)) = 3 rows a strip, 48 // (4 x 4) = 3
    # affordable: 12 rows x 48 x 4 = 2304 point samples = the 1-sample image's 48 x 48
    rows = A.pilot_rows(48, 48, 1.0)
    assert len(rows) == 12 and len(rows) * 48 * 4 == 48 * 48 and A.pilot_height_cap(48, 2) == 3
    assert [r // 12 for r in rows] == [0] * 3 + [1] * 3 + [2] * 3 + [3] * 3
    # 44 px: 3 rows needed (ceil(415 / 176) = 3), 44 // 16 = 2 affordable: none
    assert A.pilot_rows(44, 44, 1.0) is None
    # at round 3's 16-sample strips the same 48 px image had none
    assert A.pilot_rows(48, 48, 1.0, k=4, need=299) is None
    # 128 x 128 at 75 %: h_min = ceil(1.25 x 332 / (4 x 128 x 0.75)) = ceil(1.08) = 2 rows a strip;
    # `height` overrides it within the cap 128 // 16 = 8
    assert len(A.pilot_rows(128, 128, 0.75)) == 8
    assert A.pilot_height_cap(128, 2) == 8 and len(A.pilot_rows(128, 128, 1.0, height=8)) == 32
    assert A.pilot_rows(128, 128, 1.0, height=9) is None
    # 16-sample strips from 104 px: h_min = ceil(415 / (4 x 104)) = 1 <= 104 // 64 = 1; at 103 px
    # ceil(415 / 412) = 2 > 1
    assert A.pilot_rows(104, 104, 1.0, k=4) is not None and A.pilot_rows(103, 103, 1.0, k=4) is None


def test_pilot_hopeless_counts_what_the_remaining_pixels_cannot_absorb():
    # n_max 500 at the p99: rank 499, so at most 1 of the 500 may be above the share
    j = A.order_statistic_rank(500)
    assert j == 499
    u = np.zeros((100, 2))
    u[0, 1] = 1.0
    assert not A.pilot_hopeless(u, 0.5, 500, 99.0)           # 1 above: the 499th may still be below
    u[1, 1] = 1.0
    assert A.pilot_hopeless(u, 0.5, 500, 99.0)               # 2 above: the 499th smallest is above
    # and what it predicts is what the full order statistic gives: 400 more pixels of 0
    full = np.vstack([u, np.zeros((400, 2))])
    assert A.quantile_upper_bound(full, 99.0)[1] > 0.5
    assert A.pilot_hopeless(np.zeros((5, 1)), 0.5, 100, 99.0)  # 100 can never give a rank


def _synthetic(rng, n):
    """n pixels: true mean mu; a 4-sample mean m4 whose error is a normal of the standard error s4 it
    reports; a 1-sample value x1 that errs as m4 does plus a small part of its own -- the case where
    the reference's own error is what makes the 1-sample value look right (|x1 - m4| small where
    both err alike: a feature both sample grids miss)."""
    mu = rng.uniform(1.0, 2.0, n)
    s4 = mu * rng.lognormal(-4.0, 0.5, n)                                   # the 4-sample mean's sem
    m4 = mu + s4 * rng.standard_normal(n)
    x1 = m4 + mu * rng.lognormal(-6.0, 0.5, n) * rng.choice([-1.0, 1.0], n)
    return mu, x1, m4, s4


def test_pilot_bound_covers_the_true_p99_and_fails_without_the_reference_error():
    """4000 trials of a 332-pixel pilot from a population of 20 000 synthetic pixels whose true
    1-sample errors |x1 - mu| / mu are known: the bound (quantile_upper_bound of pilot_bounds at
    pilot_percentile) is at least the population's true p99 in >= 95 % of trials; with the reference
    taken as exact (|x1 - m4| alone, the percentile 99) it covers in almost none."""
    rng = np.random.default_rng(604117)
    mu, x1, m4, s4 = _synthetic(rng, 20000)
    true = np.abs(x1 - mu) / mu
    q99 = float(np.percentile(true, 99.0, method="higher"))
    n = A.pilot_need(A.pilot_percentile())
    trials = 4000
    hit, hit_naive = 0, 0
    for _ in range(trials):
        idx = rng.choice(mu.size, n, replace=False)
        u = A.pilot_bounds(x1[idx, None], m4[idx, None], s4[idx, None], [0.0])
        hit += bool(A.quantile_upper_bound(u, A.pilot_percentile())[0] >= q99)
        naive = np.abs(x1[idx] - m4[idx]) / m4[idx]
        hit_naive += bool(A.quantile_upper_bound(naive[:, None], 99.0)[0] >= q99)
    # the binomial coverage of the rank is 0.95 or more; 3 standard deviations of 4000 trials below it
    assert hit / trials >= 0.95 - 3.0 * math.sqrt(0.95 * 0.05 / trials), hit / trials
    assert hit_naive / trials < 0.5, hit_naive / trials


def test_pilot_bound_covers_where_the_reference_is_exact_and_the_tail_is_carried():
    """With m4 = mu (the reference exact, s4 reported 0) the bound is the plain order statistic of the
    true errors at the p99.1: its coverage of the p99 is at least the p99's own binomial coverage
    (the percentile's tail only makes it larger) -- and the rank it uses is that of the p99.1."""
    rng = np.random.default_rng(604117 + 1)
    mu = rng.uniform(1.0, 2.0, 20000)
    x1 = mu * (1.0 + rng.lognormal(-4.0, 0.8, mu.size) * rng.choice([-1.0, 1.0], mu.size))
    true = np.abs(x1 - mu) / mu
    q99 = float(np.percentile(true, 99.0, method="higher"))
    n = A.pilot_need(A.pilot_percentile())
    trials = 2000
    hit = 0
    for _ in range(trials):
        idx = rng.choice(mu.size, n, replace=False)
        u = A.pilot_bounds(x1[idx, None], mu[idx, None], np.zeros((n, 1)), [0.0])
        np.testing.assert_allclose(u[:, 0], true[idx], rtol=1e-12)
        hit += bool(A.quantile_upper_bound(u, A.pilot_percentile())[0] >= q99)
    assert A.order_statistic_rank(n, A.pilot_percentile()) == n
    assert hit / trials >= 0.95 - 3.0 * math.sqrt(0.95 * 0.05 / trials)
    z = float(ndtri(1.0 - A.PILOT_REF_TAIL / 2.0))
    assert z == pytest.approx(3.2905267, rel=1e-6)


def test_pilot_unlikely_extrapolates_the_rate_and_is_implied_by_hopeless():
    # n_max 500 at the p99: rank 499, at most 1 of 500 above. 1 above in the first 100: 5 expected in
    # 500 > 1 -- unlikely, not yet hopeless; none above: neither; 1 above in 499: 1.002 > 1 unlikely
    u = np.zeros((100, 1))
    assert not A.pilot_unlikely(u, 0.5, 500, 99.0) and not A.pilot_hopeless(u, 0.5, 500, 99.0)
    u[3] = 1.0
    assert A.pilot_unlikely(u, 0.5, 500, 99.0) and not A.pilot_hopeless(u, 0.5, 500, 99.0)
    w = np.zeros((499, 1))
    w[0] = 1.0
    assert A.pilot_unlikely(w, 0.5, 500, 99.0)
    w = np.zeros((500, 1))
    w[0] = 1.0
    assert not A.pilot_unlikely(w, 0.5, 500, 99.0)          # 1 in 500: the rank allows it
    assert A.quantile_upper_bound(w, 99.0)[0] == 0.0         # and the bound is indeed below 0.5
    # wherever hopeless, also unlikely (rate >= count)
    rng = np.random.default_rng(604117 + 2)
    for _ in range(200):
        n = int(rng.integers(1, 400))
        v = rng.random((n, 2)) * rng.random()
        if A.pilot_hopeless(v, 0.5, 400, 99.0):
            assert A.pilot_unlikely(v, 0.5, 400, 99.0)
