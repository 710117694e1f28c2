"""Issue #28: the class fit is self-consistent in its sky factor (core.fit.imagefit.fit_class, SkyGrid).

The observed REFF of a class depends on the sky factor q(mu) of the material being fitted (module
doc of core.fit.imagefit). The fit of before alternated "q from the last parameters, fit with q held"
and returned parameters fitted on another q than their own (on the shared forest the passes did not
settle: docs/imagery.md section 2). Now q follows the parameters inside the objective (interpolated
from a per-class grid): the returned parameters are a minimum of the chi-square on the data made with
their own q. Synthetic classes from tests/core/test_imginv_learn.terrain_image: radiance made by the
classifier's forward model (core.classification.classify.predict_hapke) with the true material's own
sky factor, so the truth is where that objective is lowest for noise-free data (up to the geometry
binning), and any minimum must be at or below the truth's chi-square."""
from __future__ import annotations

import math

import numpy as np
import pytest

from ssmc_addon.core.fit import imagefit as F
from ssmc_addon.core.physics.hapke import phase_function
from tests.core.test_imginv_learn import NAMES, TRUE, terrain_image


def _mu(img, lit):
    return np.cos(np.radians(np.asarray(img.emission_deg, np.float64).reshape(-1)[lit]))


def _own_chi2(img, lit, params):
    """chi-square of `params` on the data made with their own q (the direct sky table, _sky_q)."""
    return F.class_chi2(img, lit, params, F._sky_q(img, params, _mu(img, lit)))


@pytest.fixture(scope="module", autouse=True)
def self_consistent():
    """The self-consistent fit (not fit_class's default yet: core.fit.imagefit.SELF_CONSISTENT_SKY)."""
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(F, "SELF_CONSISTENT_SKY", True)
        yield


@pytest.fixture(scope="module", params=[0.0, 0.03], ids=["noise-free", "3%-scatter"])
def fitted(request, self_consistent):
    img = terrain_image(scatter=request.param)
    idx = np.flatnonzero(img.valid.reshape(-1))
    return request.param, img, F.sunlit(img, idx), F.fit_class(img, idx, name="synthetic", shape_per_band=False)


def test_imgsky8_returned_fit_is_made_with_its_own_sky_factor(fitted):
    _, img, lit, cf = fitted
    own = F._sky_q(img, cf.params, _mu(img, lit))
    # the data the returned parameters were scored on are those of their own q (today's main: the
    # previous pass's q, a different array)
    np.testing.assert_allclose(cf.sky_q, own, rtol=1e-12, atol=0)
    np.testing.assert_allclose(cf.sky_q_own, own, rtol=1e-12, atol=0)
    last = cf.passes[-1]
    assert last["chi2_own_sky"] == pytest.approx(_own_chi2(img, lit, cf.params), rel=1e-9)
    assert last["chi2_fitted_sky"] == last["chi2_own_sky"]


def test_imgsky8_own_sky_chi2_is_no_higher_than_the_truths(fitted):
    # a minimum of the own-sky objective lies at or below the truth's value on it (data made by the truth)
    _, img, lit, cf = fitted
    assert cf.passes[-1]["chi2_own_sky"] <= _own_chi2(img, lit, TRUE)


def test_imgsky8_recovers_the_parameters_within_their_uncertainty():
    img = terrain_image(scatter=0.03)
    idx = np.flatnonzero(img.valid.reshape(-1))
    cf = F.fit_class(img, idx, name="synthetic", shape_per_band=False)
    r = cf.result                       # the record fit's 1-sigma (core.fit.fitting) at the own sky factor
    for k, b in enumerate(NAMES):
        assert abs(cf.params.w[k] - TRUE.w[k]) < 4 * r.uncertainty(f"w[{b}]"), b
    assert abs(cf.params.theta_bar_deg - 20.0) < 4 * r.uncertainty("theta_bar_deg")
    # nadir view: the data fix p(40 deg), not xi (tests/core/test_imginv_learn.py)
    cg = np.array([math.cos(math.radians(40.0))])

    def p_of(xi):
        return float(np.asarray(phase_function(cg, TRUE.replace(xi=np.full(6, xi)))).reshape(-1)[0])
    xi = float(np.ravel(cf.params.xi)[0])
    slope = abs(p_of(xi + 1e-4) - p_of(xi - 1e-4)) / 2e-4
    assert abs(p_of(xi) - p_of(-0.3)) < 4 * slope * r.uncertainty("xi")


def test_imgsky8_shape_per_band_is_self_consistent_too():
    img = terrain_image(scatter=0.03)
    idx = np.flatnonzero(img.valid.reshape(-1))
    lit = F.sunlit(img, idx)
    cf = F.fit_class(img, idx, name="synthetic", shape_per_band=True)
    np.testing.assert_allclose(cf.sky_q, F._sky_q(img, cf.params, _mu(img, lit)), rtol=1e-12, atol=0)
    assert cf.passes[-1]["chi2_own_sky"] <= _own_chi2(img, lit, TRUE)


def test_imgsky8_grid_interpolation_error_at_random_parameters():
    img = terrain_image(n=(20, 30))
    lit = F.sunlit(img, np.flatnonzero(img.valid.reshape(-1)))
    mu = _mu(img, lit)
    grid = F.SkyGrid(img, mu, h=0.1, b0=0.0)
    chk = grid.error_check(img, mu, len(NAMES), n_points=12, seed=3)
    assert chk["max_relative_error"] <= F.SKY_GRID_MAX_ERROR, chk
    # and at a grid node the table is the direct quadrature (no interpolation): within the sky table's
    # own interpolation in mu (SKY_TABLE_MAX_ERROR) and the two quadratures' tolerance (SKY_QUADRATURE_TOL
    # each: both rules refined until they meet it), relative to the band's largest q
    from ssmc_addon.core.physics.params import HapkeParams
    from ssmc_addon.core.render.bandkernel import SKY_QUADRATURE_TOL, SKY_TABLE_MAX_ERROR
    w = grid.w_nodes[[2, 5, 7, 9, 10, 11]]
    p = HapkeParams(w=w, h=0.1, b0=np.zeros(6), xi=float(grid.xi_nodes[4]), theta_bar_deg=float(grid.t_nodes[3]))
    qn = grid.q_nodes(w, grid.xi_nodes[4], grid.t_nodes[3])
    direct = F._sky_q(img, p, grid.mu_nodes)
    assert np.all(np.abs(qn - direct).max(axis=0) <= (SKY_TABLE_MAX_ERROR + 2 * SKY_QUADRATURE_TOL) * np.abs(direct).max(axis=0))
