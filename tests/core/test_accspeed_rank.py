"""core.render.accuracy.order_statistic_rank without scipy.stats (issue #27 round 8): its binomial
tail is scipy.special.bdtrc; the ranks must be those of the distribution-free rule computed with
scipy.stats.binom.sf (the reference here, an independent implementation: Boost's binomial), for
every n the pilot can see at the percentiles the render uses, and the render path must not import
scipy.stats (it cost ~0.5 CPU-s a process)."""
import subprocess
import sys

import numpy as np
import pytest

from ssmc_addon.core.render import accuracy as A


def _rank_stats(n, percentile, confidence):
    from scipy.stats import binom
    j = np.arange(1, n + 1)
    ok = binom.sf(j - 1, n, percentile / 100.0) <= 1.0 - confidence
    return int(j[np.argmax(ok)]) if ok.any() else None


@pytest.mark.parametrize("percentile", [99.0, 99.1, A.PART_PERCENTILE, A.pilot_percentile(A.PART_PERCENTILE), 95.0])
def test_accspeed_rank_matches_binom_sf_every_n_to_3000(percentile):
    got = [A.order_statistic_rank(n, percentile) for n in range(0, 3001)]
    want = [None] + [_rank_stats(n, percentile, A.PILOT_CONFIDENCE) for n in range(1, 3001)]
    assert got == want
    # the threshold is reached: the largest n without a rank is log(0.05) / log(p) rounded down
    first = next(n for n, j in enumerate(got) if j is not None)
    assert first == int(np.ceil(np.log(1.0 - A.PILOT_CONFIDENCE) / np.log(percentile / 100.0)))


def test_accspeed_rank_matches_binom_sf_large_n():
    for n in np.unique(np.geomspace(3000, 1_000_000, 25).astype(int)):
        for q in (99.0, 99.1):
            assert A.order_statistic_rank(int(n), q) == _rank_stats(int(n), q, A.PILOT_CONFIDENCE)


def test_accspeed_pilot_need_known_values():
    # n >= log(0.05) / log(p) with the largest order statistic: 299 at the 99th, 332 at the 99.1th
    # (1 - 0.99^299 = 0.9505, 1 - 0.99^298 = 0.9500: just under 0.95)
    assert A.pilot_need(99.0) == 299 and A.pilot_need(99.1) == 332
    assert 1.0 - 0.99 ** 299 >= 0.95 > 1.0 - 0.99 ** 298


def test_accspeed_estimate_path_does_not_import_scipy_stats():
    code = ("import sys, numpy as np\n"
            "from ssmc_addon.core.render import accuracy as A\n"
            "A.pilot_rows(48, 48, 1.0, percentile=A.pilot_percentile(), k=2)\n"
            "A.quantile_upper_bound(np.random.default_rng(0).random((400, 3)), 99.1)\n"
            "A.sampling_quantile(np.full((50, 3), 0.01), np.full(50, 4))\n"
            "print('scipy.stats' in sys.modules)\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                         cwd=str(__import__('pathlib').Path(A.__file__).resolve().parents[3]))
    assert out.stdout.strip() == "False"
