"""The 1-sample pilot of `[render] accuracy` (issue #27 round 3; core.render.accuracy.order_statistic_rank,
quantile_upper_bound, pilot_rows, pilot_bounds): the order statistic's rank from the binomial worked
by hand, its coverage measured on drawn populations (seeds 249515 and 785234, drawn with
`secrets.randbelow(10**6)` for this file), the strips' placement and cost rule, the per-pixel bound."""
import math

import numpy as np
import pytest

from ssmc_addon.core.render import accuracy as A


def test_order_statistic_rank_known_answers():
    # the largest of n is an upper bound on the p99 at 95 % once 0.99^n <= 0.05: n >= 299
    # (0.99^298 = 0.050043, 0.99^299 = 0.049542)
    assert 0.99 ** 298 > 0.05 > 0.99 ** 299
    assert A.order_statistic_rank(298) is None
    assert A.order_statistic_rank(299) == 299
    # n = 500: P(Bin(500, 0.99) >= 500) = 0.99^500 = 0.00657 and P(>= 499) = 0.00657 + 500 * 0.01 *
    # 0.99^499 = 0.0398: both <= 0.05; P(>= 498) adds C(500, 2) 0.01^2 0.99^498 = 0.0836: over
    p499 = 0.99 ** 500 + 500 * 0.01 * 0.99 ** 499
    assert p499 <= 0.05 < p499 + math.comb(500, 2) * 0.01 ** 2 * 0.99 ** 498
    assert A.order_statistic_rank(500) == 499
    assert A.order_statistic_rank(0) is None
    # the 99.5th percentile needs n >= 598 (0.995^597 = 0.05020, 0.995^598 = 0.04995)
    assert A.order_statistic_rank(597, 99.5) is None and A.order_statistic_rank(598, 99.5) == 598
    np.testing.assert_array_equal(A.quantile_upper_bound(np.ones((10, 2))), [np.inf, np.inf])
    v = np.arange(500.0)[:, None][::-1]
    assert A.quantile_upper_bound(v)[0] == 498.0            # the 499th smallest of 0 ... 499


@pytest.mark.parametrize("n,seed", [(299, 249515), (900, 785234)])
def test_quantile_upper_bound_covers_the_p99_at_its_confidence(n, seed):
    """2000 random samples of n from a lognormal population with a known 99th percentile: the bound
    is at least it in a fraction of the samples equal to the binomial coverage 1 - P(Bin(n, 0.99) >= j)
    (>= 0.95) within 3 binomial standard deviations of 2000 trials -- neither under (a wrong rank) nor
    far over it."""
    from scipy.stats import binom, norm
    rng = np.random.default_rng(seed)
    q99 = float(np.exp(norm.ppf(0.99)))                     # lognormal(0, 1): exp(z_0.99)
    trials = 2000
    hits = sum(bool(A.quantile_upper_bound(rng.lognormal(0.0, 1.0, n))[0] >= q99) for _ in range(trials))
    j = A.order_statistic_rank(n)
    cover = 1.0 - float(binom.sf(j - 1, n, 0.99))
    assert cover >= 0.95
    assert abs(hits / trials - cover) <= 3.0 * math.sqrt(cover * (1 - cover) / trials), (hits, cover)


def test_pilot_rows_places_strips_and_refuses_where_they_cost_more_than_the_image():
    # round 3's 16-sample strips (k = 4, 299 pixels), round 6's rule (h_min = ceil(1.25 need / (4 nx
    # covered)) rows a strip within the cap ny // (4 k^2)): 128 x 128 px, 75 % covered: h_min =
    # ceil(373.75 / 384) = 1: one row in each quarter of the rows
    rows = A.pilot_rows(128, 128, 0.75, k=4, need=299)
    assert len(rows) == 4 and [r // 32 for r in rows] == [0, 1, 2, 3]
    assert rows == A.pilot_rows(128, 128, 0.75, k=4, need=299)             # seeded: the same rows every run
    # 48 x 48 at 16 samples: even fully covered h_min = ceil(373.75 / 192) = 2 > 48 // 64 = 0: none
    assert A.pilot_rows(48, 48, 1.0, k=4, need=299) is None
    # half covered 200 x 100: h_min = ceil(373.75 / 200) = 2 <= 200 // 64 = 3: 2 rows a strip
    r = A.pilot_rows(200, 100, 0.5, k=4, need=299)
    assert len(r) == 8 and all(r[i + 1] == r[i] + 1 for i in range(0, 8, 2))
    assert A.pilot_rows(100, 100, 0.0) is None


def test_pilot_bounds_known_answer():
    # m_1 = 11, m_16 = 10, its standard error 0.1, direct irradiance 0 (the floor does not apply), the
    # reference's tail 0.005 (round 3's): (|11 - 10| + 2.807034 x 0.1) / 10 = 0.12807034
    z = 2.8070337683438042                                   # the normal's 0.9975 quantile
    b = A.pilot_bounds(np.array([[[11.0]]]), np.array([[[10.0]]]), np.array([[[0.1]]]), [0.0], tail=0.005)
    assert b[0, 0, 0] == pytest.approx((1.0 + z * 0.1) / 10.0, rel=1e-12)
