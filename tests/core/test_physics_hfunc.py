"""H-function tests against the notes' §2 tables (exact table to 1e-6, approximation error bounds)."""
import functools

import numpy as np
import pytest
from scipy.integrate import quad

from ssmc_addon.core.physics import hfunc
from ssmc_addon.core.physics.hfunc import H, H_exact_quadrature, EXACT_MAX_ABS_ERROR
from ssmc_addon.errors import SSMCInputError

pytestmark = pytest.mark.core

MUS = np.array([0, 0.05, 0.1, 0.2, 0.5, 0.8, 1.0])
# notes §2, exact H(mu, w), *computed* (6 decimals)
TABLE = {
    0.1: [1, 1.007809, 1.012378, 1.018644, 1.028922, 1.034365, 1.036816],
    0.5: [1, 1.044265, 1.072369, 1.113461, 1.187735, 1.230885, 1.251260],
    0.9: [1, 1.099678, 1.172143, 1.291434, 1.556034, 1.747402, 1.850099],
    0.99: [1, 1.126071, 1.224875, 1.399767, 1.848601, 2.237004, 2.472793],
    1.0: [1, 1.136575, 1.247350, 1.450351, 2.012779, 2.552704, 2.907811],
}
# notes §2: max relative error over mu in [0, 1], in percent, as printed there
STATED = {
    "hapke1981": {0.1: "0.38", 0.5: "2.03", 0.9: "3.85", 0.95: "4.03", 0.99: "4.03", 1.0: "3.83"},
    "hapke2002": {0.1: "0.005", 0.5: "0.17", 0.9: "0.76", 0.95: "0.90", 0.99: "0.97", 1.0: "0.77"},
}


@pytest.mark.parametrize("w", sorted(TABLE))
@pytest.mark.parametrize("fn", [H, lambda x, w, m="exact": H_exact_quadrature(x, w)], ids=["table", "quadrature"])
def test_exact_matches_notes_table(w, fn):
    # The notes print 6 decimals: rounding is +-5e-7; our interpolation adds <= 1e-7, so 1e-6 holds.
    got = fn(MUS, w)
    np.testing.assert_allclose(got, TABLE[w], rtol=0, atol=1e-6)


def _lnH_scipy(mu, w):
    """Independent reference: scipy adaptive quad of the notes' §2 integral in the original variable."""
    def f(t):
        omt = t * t / 3 + t ** 4 / 45 + 2 * t ** 6 / 945 if t < 1e-3 else 1 - t / np.tan(t)
        return np.log((1 - w) * (1 - omt) + omt) / (np.cos(t) ** 2 + mu * mu * np.sin(t) ** 2)
    pts = sorted({1e-8, 1e-6, 1e-4, 1e-2, np.pi / 2 - mu if mu < 1 else 1.0})
    v, _ = quad(f, 0, np.pi / 2, points=pts, limit=500, epsabs=1e-13, epsrel=1e-12)
    return np.exp(-mu / np.pi * v)


def test_quadrature_against_scipy_quad():
    rng = np.random.default_rng(7)
    pts = [(rng.uniform() ** 3, 1 - rng.uniform() ** 4) for _ in range(60)]
    pts += [(1e-4, 1.0), (1e-3, 1 - 1e-7), (0.02, 1.0), (1.0, 1.0), (0.5, 1 - 1e-6), (1.0, 0.0)]
    for mu, w in pts:
        assert abs(H_exact_quadrature(mu, w) - _lnH_scipy(mu, w)) < 1e-10, (mu, w)


def test_table_interpolation_error_bound_whole_domain():
    # The stated bound EXACT_MAX_ABS_ERROR, measured against the direct quadrature on random points
    # biased to the edges (mu -> 0 where H has mu ln mu, w -> 1 where dH/dw is infinite).
    rng = np.random.default_rng(3)
    x = np.concatenate([rng.uniform(size=8000) ** 2, rng.uniform(size=2000) * 1e-3, [0.0, 1.0, 1e-12]])
    w = np.concatenate([1 - rng.uniform(size=8000) ** 2, rng.uniform(size=2000), [1.0, 1.0, 0.0]])
    err = np.abs(H(x, w) - H_exact_quadrature(x, w))
    assert err.max() < EXACT_MAX_ABS_ERROR
    # scalar-w path (one cached column per w) obeys the same bound
    for ww in (0.0, 0.3, 0.9, 0.999, 1 - 1e-9, 1.0):
        assert np.abs(H(x, ww) - H_exact_quadrature(x, ww)).max() < EXACT_MAX_ABS_ERROR


# Dense mu grid for the maximum error (the error is smooth in mu: 2e-4 spacing finds its maximum
# to ~1e-8 relative), and the exact reference on it computed once for both methods.
_MU_DENSE = np.concatenate([np.linspace(0, 1, 5001), np.geomspace(1e-8, 1e-2, 500)])


@functools.lru_cache(maxsize=None)
def _exact_dense(w):
    return H_exact_quadrature(_MU_DENSE, w)


@pytest.mark.parametrize("method", ["hapke1981", "hapke2002"])
def test_approximations_within_and_not_better_than_stated(method):
    # Measured max relative error must equal the notes' printed value to within one unit of its
    # last printed digit (the notes round; 0.96496 % is printed as 0.97): so it is within the
    # stated bound and not better than it (a wrong formula, or an accidentally-exact one, fails).
    mu = _MU_DENSE
    for w, stated in STATED[method].items():
        rel = np.max(np.abs(H(mu, w, method) / _exact_dense(w) - 1)) * 100
        decimals = len(stated.split(".")[1])
        assert abs(rel - float(stated)) <= 10 ** -decimals + 1e-12, (method, w, rel, stated)


@pytest.mark.parametrize("method", hfunc.H_METHODS)
def test_limits_and_shapes(method):
    assert np.all(H(np.zeros(5), np.linspace(0, 1, 5), method) == 1.0)     # H(0) = 1
    np.testing.assert_allclose(H(np.linspace(0, 1, 7), 0.0, method), 1.0, atol=1e-12)  # w = 0
    out = H(np.linspace(0, 1, 12).reshape(4, 3), np.array([0.2, 0.6, 1.0]), method)
    assert out.shape == (4, 3) and np.all(np.isfinite(out)) and np.all(out >= 1.0 - 1e-12)
    # monotone in mu and in w
    mu = np.linspace(0, 1, 101)
    assert np.all(np.diff(H(mu, 1.0, method)) > 0)
    assert np.all(np.diff(H(0.5, np.linspace(0, 1, 101), method)) > 0)


def test_exact_w1_value_at_mu1():
    # Chandrasekhar's conservative H(1) = 2.9078 (notes table 2.907811)
    assert abs(H(1.0, 1.0) - 2.907811) < 1e-6


def test_unknown_method_is_input_error():
    with pytest.raises(SSMCInputError, match="h_function"):
        H(0.5, 0.5, "hapke1984")


def test_pointwise_exact_h_against_the_quadrature():
    """hfunc.H_pointwise (library.invert_w's H: new albedos every bisection step) is within the exact
    method's stated error of the independent quadrature at seeded (mu, w) pairs, grazing and w -> 1
    included, and within that of H itself."""
    from ssmc_addon.core.physics.hfunc import EXACT_MAX_ABS_ERROR, H_exact_quadrature, H_pointwise
    rng = np.random.default_rng(20261224)
    mu = np.concatenate([rng.uniform(0, 1, 400), [0.0, 1e-9, 1e-4, 1.0]])
    w = np.concatenate([rng.uniform(0, 1, 400), [1.0, 0.999999, 0.5, 0.0]])
    got = H_pointwise(mu, w)
    assert np.all(np.abs(got - H_exact_quadrature(mu, w)) <= EXACT_MAX_ABS_ERROR)
    assert np.all(np.abs(got - H(mu, w)) <= 2 * EXACT_MAX_ABS_ERROR)
    assert H_pointwise(0.0, 0.7) == 1.0
