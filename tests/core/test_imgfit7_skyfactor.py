"""Issue #28: which data a class fit was made with (core.fit.imagefit.fit_class's sky passes).

The observed REFF of a class depends on the sky factor q(mu) of the material (module doc of
core.fit.imagefit): each pass fits the data made with the previous pass's q. ClassFit.sky_q is the
q the returned fit was made with (it was the q of the returned parameters, which no fit used: a
refit on it, benchmarks/bench_imagery.fit_law, then fitted other data); sky_q_own is the returned
parameters' own q; the last pass records the chi-square of the returned parameters on both data
(docs/imagery.md section 2: on the scene's forest they differ, the passes alternate between two
roughness values). These tests hold the alternating passes (SELF_CONSISTENT_SKY False, the path fit_class
still takes for settings SkyGrid does not cover); the default self-consistent fit is tested in
tests/core/test_imgsky8_selfconsistent.py."""
from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from ssmc_addon.core.fit import imagefit as F
from ssmc_addon.core.physics.geometry import geometry_from_angles
from ssmc_addon.core.physics.hapke import evaluate
from tests.core.test_imginv_learn import terrain_image


@pytest.fixture(scope="module")
def fitted():
    img = terrain_image()
    idx = np.flatnonzero(img.valid.reshape(-1))
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(F, "SELF_CONSISTENT_SKY", False)
        return img, F.sunlit(img, idx), F.fit_class(img, idx, name="synthetic", shape_per_band=False)


def _bins(img, lit, q):
    i, e, psi = (np.asarray(a, np.float64).reshape(-1)[lit] for a in (img.incidence_deg, img.emission_deg,
                                                                       img.azimuth_deg))
    reff = F.observed_reff(img, lit, q)
    ok = np.all(np.isfinite(reff), 1) & np.all(reff >= 0, 1)
    return F.bin_geometries(i[ok], e[ok], psi[ok], reff[ok])


def test_imgfit7_sky_q_is_the_one_the_returned_fit_was_made_with(fitted):
    img, lit, cf = fitted
    r = cf.result
    mi, me, mp, mv, sig, _, _ = _bins(img, lit, cf.sky_q)
    # the fit's own record of its data (core.fit.fitting's measured values and their 1-sigma)
    np.testing.assert_allclose(mi, r.i_deg, rtol=0, atol=1e-9)
    np.testing.assert_allclose(mv, r.measured, rtol=1e-9, atol=0)
    np.testing.assert_allclose(sig, r.sigma_data, rtol=1e-9, atol=0)
    # and the returned parameters' own sky factor is the one a further pass would use: not the same data
    e = np.asarray(img.emission_deg, np.float64).reshape(-1)[lit]
    np.testing.assert_allclose(cf.sky_q_own, F._sky_q(img, cf.params, np.cos(np.radians(e))), rtol=1e-12)
    assert not np.allclose(cf.sky_q_own, cf.sky_q, rtol=1e-9, atol=0)


def test_imgfit7_chi2_on_the_fitted_and_on_the_own_sky_data(fitted):
    img, lit, cf = fitted
    r, last = cf.result, cf.passes[-1]
    # one shape for all bands: the returned parameters are the joint fit's, so on its data the chi-square
    # is the fit's own weighted residual sum (core.fit.fitting's modelled against measured)
    assert last["chi2_fitted_sky"] == pytest.approx(float(np.sum(((r.modelled - r.measured) / r.sigma_data) ** 2)),
                                                    rel=1e-9)
    mi, me, mp, mv, sig, _, _ = _bins(img, lit, cf.sky_q_own)
    m = np.asarray(evaluate(cf.params, geometry_from_angles(mi, me, mp), h_function=img.h_function,
                            quantity="reff").total).reshape(mv.shape)
    assert last["chi2_own_sky"] == pytest.approx(float(np.sum(((m - mv) / sig) ** 2)), rel=1e-9)
    assert last["chi2_own_sky"] != pytest.approx(last["chi2_fitted_sky"], rel=1e-9)


def test_imgfit7_without_sky_one_pass_and_one_chi2():
    img = terrain_image()
    img = dataclasses.replace(img, sky=np.zeros(6))
    idx = np.flatnonzero(img.valid.reshape(-1))
    cf = F.fit_class(img, idx, name="no sky", shape_per_band=False)
    r = cf.result
    assert len(cf.passes) == 1 and cf.sky_q_own is None
    chi2 = float(np.sum(((r.modelled - r.measured) / r.sigma_data) ** 2))
    assert cf.passes[0]["chi2_fitted_sky"] == pytest.approx(chi2, rel=1e-9)
    assert cf.passes[0]["chi2_own_sky"] == cf.passes[0]["chi2_fitted_sky"]
