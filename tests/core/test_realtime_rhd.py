"""r_hd(mu) of the real-time mapping converges on narrow lobes (issue #25 item 20): the glint entry
903 (s = 40, normalised lobe) and the strong backscatterer 902 (narrow opposition peak), checked
against independent references -- a 1-D adaptive quadrature (scipy.integrate.quad) at nadir,
where r_hd = 2 pi Int f(i) cos i sin i di, and a much finer rule of a different construction
(hapke.hemispherical_directional_r at 2048 x 2048, mu0 = u^2 x psi) at e = 40 deg."""
import math

import numpy as np
import pytest
from scipy.integrate import quad

from ssmc_addon.core.physics import hapke
from ssmc_addon.core.shading import realtime as rt
from ssmc_addon.core.physics.geometry import geometry_from_angles
from ssmc_addon.core.materials.library import load_library

pytestmark = pytest.mark.core


def _params(code):
    return load_library(include_bundled=True, env=False).get(code).params(rt.resolve_bands("rgb"))


def _nadir_reference(p, band):
    """2 pi Int_0^{pi/2} f(i, e = 0) cos i sin i di by adaptive quadrature (f the BRDF, sr^-1;
    at nadir view psi is undefined, so the azimuth integral is 2 pi)."""
    def f(i):
        g = geometry_from_angles(np.array([math.degrees(i)]), np.array([0.0]), np.array([0.0]))
        return float(hapke.evaluate(p, g, quantity="brdf").total[0, band]) * math.cos(i) * math.sin(i)
    val, err = quad(f, 0.0, 0.5 * math.pi, epsabs=0.0, epsrel=1e-11, limit=400)
    return 2.0 * math.pi * val, 2.0 * math.pi * err


@pytest.mark.parametrize("code", [902, 903])
def test_r_hd_at_nadir_matches_adaptive_quadrature(code):
    p = _params(code)
    val, err = rt.r_hd(p, np.array([1.0]))
    for b in range(p.nbands):
        ref, ref_err = _nadir_reference(p, b)
        assert err[0, b] <= rt.RHD_RTOL * val[0, b]                 # the stated error meets the target
        assert abs(val[0, b] - ref) <= err[0, b] + ref_err + 1e-12 * ref, (code, b, val[0, b], ref)
        assert abs(val[0, b] - ref) <= 1e-6 * ref                  # and is really that accurate


def test_the_fixed_64_rule_was_low_for_the_glint_and_the_backscatterer():
    """What was wrong (the numbers of the issue): 64 x 64 is 1.01 % low for 903 and 2.5e-4 for 902."""
    for code, low in ((903, 1.01e-2), (902, 2.5e-4)):
        p = _params(code)
        ref = _nadir_reference(p, 1)[0]
        old = hapke.hemispherical_directional_r(p, np.array([1.0]))[0, 1]
        assert (ref - old) / ref == pytest.approx(low, rel=0.02)


@pytest.mark.slow
@pytest.mark.parametrize("code", [902, 903])
def test_r_hd_oblique_matches_a_much_finer_rule(code):
    p = _params(code)
    mu = np.array([math.cos(math.radians(40.0))])
    val, err = rt.r_hd(p, mu)
    fine = hapke.hemispherical_directional_r(p, mu, n_mu=2048, n_psi=2048)[0]
    coarser = hapke.hemispherical_directional_r(p, mu, n_mu=1024, n_psi=1024)[0]
    fine_err = np.abs(fine - coarser)          # that rule converges ~n^-3: an upper estimate
    assert np.all(np.abs(val[0] - fine) <= err[0] + fine_err + 1e-12 * fine), (val[0], fine, fine_err)
    assert np.all(np.abs(val[0] - fine) <= 1e-6 * fine)


def test_mapping_uses_the_converged_r_hd_and_states_its_error():
    p = _params(903)
    m = rt.mapped_phong(p)
    ref = np.array([_nadir_reference(p, b)[0] for b in range(p.nbands)]) / math.pi
    np.testing.assert_allclose(m["rho_a"], ref, rtol=1e-6)
    assert np.all(np.asarray(m["rho_a_abs_err"]) <= rt.RHD_RTOL * np.asarray(m["rho_a"]))
    assert np.all(np.asarray(m["rho_a_abs_err"]) >= 0)
