"""Hardening round 5, item 3: core.shading.realtime.r_hd near grazing views (mu -> 0).

What was wrong: for the glint entry 903 (s = 40) at mu = 1e-3 the pole-centred rules never reached
RHD_RTOL = 1e-6 (768 x 768 nodes: largest relative change 4.5e-6) and r_hd raised RuntimeError on a
valid library entry; at mu = 1e-4 it "converged" 3.4e-6 (4.7e-6 relative) off the reference while
stating an error of 1.1e-7. The cause: for a pole near the horizon the horizon along the great
circle at beta jumps from ~0 to ~pi within |beta - pi/2| ~ tan(elevation), which a plain Gauss rule
in beta resolves only algebraically (realtime._beta_rule now grades the nodes there).

References are independent of the code under test: hapke.hemispherical_directional_r (a fixed
Gauss rule of another construction, mu0 = u^2 x psi) at 1024 x 1024, its own error taken as its
change from 512 x 512; at nadir a 1-D adaptive quadrature (scipy.integrate.quad) of
2 pi Int f(i, e = 0) cos i sin i di."""
import math

import numpy as np
import pytest
from hypothesis import HealthCheck, example, given, settings, strategies as st
from scipy.integrate import quad

from ssmc_addon.core.materials.library import load_library
from ssmc_addon.core.physics import hapke
from ssmc_addon.core.physics.geometry import geometry_from_angles
from ssmc_addon.core.shading import realtime as rt

pytestmark = pytest.mark.core

LIB = load_library(include_bundled=True, env=False)
CODES = sorted(LIB.codes())
BANDS = rt.resolve_bands("rgb")


def _params(code):
    return LIB.get(code).params(BANDS)


def _fixed_rule(p, mu):
    """(value, own error) of the fixed 1024 x 1024 rule, its error |1024 - 512| (it converges
    faster than linearly, so the change bounds the finer one's error)."""
    fine = hapke.hemispherical_directional_r(p, np.array([mu]), n_mu=1024, n_psi=1024)[0]
    coarse = hapke.hemispherical_directional_r(p, np.array([mu]), n_mu=512, n_psi=512)[0]
    return fine, np.abs(fine - coarse)


@pytest.mark.parametrize("mu", [1e-3, 1e-4])
def test_glint_near_grazing_converges_to_the_reference(mu):
    """The issue's case (1e-3: main raised) and the one main got silently wrong (1e-4)."""
    p = _params(903)
    val, err = rt.r_hd(p, np.array([mu]))                     # main: RuntimeError at 1e-3
    assert np.all(err[0] <= rt.RHD_RTOL * val[0])             # converged to the stated target
    ref, ref_err = _fixed_rule(p, mu)
    assert np.all(np.abs(val[0] - ref) <= err[0] + ref_err), (val[0], ref, err[0], ref_err)


def _nadir_reference(p, band):
    def f(i):
        g = geometry_from_angles(np.array([math.degrees(i)]), np.array([0.0]), np.array([0.0]))
        return float(hapke.evaluate(p, g, quantity="brdf").total[0, band]) * math.cos(i) * math.sin(i)
    val, err = quad(f, 0.0, 0.5 * math.pi, epsabs=0.0, epsrel=1e-11, limit=400)
    return 2.0 * math.pi * val, 2.0 * math.pi * err


@pytest.mark.parametrize("code", CODES)
def test_every_entry_at_the_ends_of_mu(code):
    """mu = 0 (view on the horizon) and mu = 1 (nadir) for every bundled entry: finite, >= 0,
    converged; at nadir equal to the adaptive quadrature within the stated errors; mu outside
    [0, 1] is clipped to the end."""
    p = _params(code)
    val, err = rt.r_hd(p, np.array([0.0, 1.0]))
    assert np.all(np.isfinite(val)) and np.all(val >= 0.0) and np.all(np.isfinite(err)) and np.all(err >= 0.0)
    assert np.all(err <= rt.RHD_RTOL * val)
    b = 1
    ref, ref_err = _nadir_reference(p, b)
    assert abs(val[1, b] - ref) <= err[1, b] + ref_err + 1e-12 * ref, (code, val[1, b], ref)
    out, _ = rt.r_hd(p, np.array([-0.5, 1.5]))
    np.testing.assert_array_equal(out, val)
    # the limit mu -> 0 is r_hd(0): at mu = 2e-12 (above RHD_MU_MIN) the same within the stated errors
    near, near_err = rt.r_hd(p, np.array([2e-12]))
    assert np.all(np.abs(near[0] - val[0]) <= near_err[0] + err[0]), (near[0], val[0])


@settings(max_examples=24, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(code=st.sampled_from(CODES), mu=st.floats(0.0, 1.0))
@example(code=1, mu=5e-324)            # drawn once: a subnormal mu overflowed the BRDF into NaN
@example(code=903, mu=1e-3)            # the case
def test_r_hd_is_finite_and_converged_over_mu(code, mu):
    """Any bundled entry, any mu in [0, 1]: no exception, no NaN / Inf, r_hd >= 0 (a reflectance),
    its error finite, >= 0 and within RHD_RTOL (never a non-converged estimate for these)."""
    val, err = rt.r_hd(_params(code), np.array([mu]))
    assert val.shape == err.shape == (1, BANDS.__len__())
    assert np.all(np.isfinite(val)) and np.all(val >= 0.0)
    assert np.all(np.isfinite(err)) and np.all(err >= 0.0)
    assert np.all(err <= rt.RHD_RTOL * val)


def test_a_rule_too_small_returns_its_estimate_and_says_so(monkeypatch):
    """Where RHD_N_MAX cannot reach the target (made so here: a single doubling), r_hd returns the
    finest estimate and that last change as its error (above the target: the caller sees it),
    never an exception."""
    monkeypatch.setattr(rt, "RHD_N_MAX", 2 * rt.RHD_N_START)
    p = _params(903)
    val, err = rt.r_hd(p, np.array([1e-3]), rtol=1e-12)
    finer = rt._rhd_once(p, np.array([1e-3]), "exact", 2 * rt.RHD_N_START)
    coarser = rt._rhd_once(p, np.array([1e-3]), "exact", rt.RHD_N_START)
    np.testing.assert_array_equal(val, finer)
    np.testing.assert_array_equal(err, np.abs(finer - coarser))
    assert np.all(err > 1e-12 * val)
