"""Paper Eq. 2 against the notes' §2 reference values, for all three H-functions, and the energy identity."""
import numpy as np
import pytest

from ssmc_addon.core.physics import hapke
from ssmc_addon.core.physics.geometry import geometry_from_angles
from ssmc_addon.core.physics.hfunc import H
from ssmc_addon.core.physics.params import HapkeParams

pytestmark = pytest.mark.core

# notes §2: (i, e, psi deg), (w, xi, h), r (sr^-1) for 1981 / 2002 / exact H; theta_bar = 0, b0 = exp(-w/2)
REF = [
    ((30, 0, 0), (0.5, 0.0, 0.1), (0.03208763, 0.03243047, 0.03251747)),
    ((30, 30, 0), (0.5, 0.0, 0.1), (0.04549555, 0.04589874, 0.04599326)),
    ((60, 45, 180), (0.9, -0.3, 0.05), (0.06541493, 0.06722741, 0.06839855)),
    ((45, 60, 90), (0.2, 0.3, 0.2), (0.00803773, 0.00812846, 0.00813300)),
]


@pytest.mark.parametrize("geom_deg,par,vals", REF)
@pytest.mark.parametrize("k,method", list(enumerate(["hapke1981", "hapke2002", "exact"])))
def test_eq2_reference_values(geom_deg, par, vals, k, method):
    # Reference printed to 8 decimals (rounding +-5e-9); exact-H interpolation adds <= ~1e-8: 1e-7 holds.
    w, xi, h = par
    p = HapkeParams(w=w, xi=xi, h=h)
    g = geometry_from_angles(*geom_deg)
    r = hapke.diffuse_r(p, g, method)
    assert r.shape == (1,)
    assert abs(float(r[0]) - vals[k]) < 1e-7
    t = hapke.evaluate(p, g, h_function=method, quantity="r")
    assert abs(float(t.total[0]) - vals[k]) < 1e-7 and t.unit == "sr^-1"


def test_quantities_are_consistent():
    p = HapkeParams(w=[0.5, 0.9], xi=-0.2, h=0.06, s=4.0, n=1.5)
    g = geometry_from_angles(np.array([30.0, 60.0]), np.array([10.0, 45.0]), np.array([0.0, 120.0]))
    r = hapke.evaluate(p, g, quantity="r").total
    f = hapke.evaluate(p, g, quantity="brdf").total
    reff = hapke.evaluate(p, g, quantity="reff").total
    J = np.array([1500.0, 900.0])
    rad = hapke.evaluate(p, g, quantity="radiance", irradiance=J).total
    mu0 = g.mu0[:, None]
    np.testing.assert_allclose(f, r / mu0, rtol=1e-14)
    np.testing.assert_allclose(reff, np.pi * r / mu0, rtol=1e-14)
    np.testing.assert_allclose(rad, J * r, rtol=1e-14)
    np.testing.assert_allclose(hapke.to_quantity(r, g.mu0, "reff"), reff, rtol=1e-14)


def test_energy_identity_exact_h():
    # r_h(mu0) = 1 - gamma H(mu0) (notes §2): isotropic, no opposition (b0 = 0), no specular.
    # GL quadrature (64 x 64) is converged to ~1e-8 here, so 1e-6 is a safe bound.
    p = HapkeParams(w=[0.1, 0.5, 0.9, 0.99, 1.0], xi=0.0, h=0.1, b0=0.0)
    mu0 = np.array([0.02, 0.1, 0.3, 0.6, 1.0])
    rh = hapke.directional_hemispherical_r(p, mu0)
    expect = 1 - np.sqrt(1 - p.w) * H(mu0[:, None], p.w)
    np.testing.assert_allclose(rh, expect, atol=1e-6)
    # reciprocity: the sky (hemispherical-directional) factor equals the albedo at the same cosine
    np.testing.assert_allclose(hapke.hemispherical_directional_r(p, mu0), rh, atol=1e-12)


def test_chunked_evaluate_equals_whole(monkeypatch):
    # evaluate() chunks large geometry arrays to bound memory; results must be identical.
    rng = np.random.default_rng(9)
    shape = (37, 29)
    g = geometry_from_angles(rng.uniform(0, 90, shape), rng.uniform(0, 90, shape), rng.uniform(0, 180, shape))
    p = HapkeParams(w=[0.3, 0.7, 0.95], h=0.05, xi=-0.2, theta_bar_deg=15.0, s=4.0)
    whole = hapke.evaluate(p, g, quantity="reff")
    monkeypatch.setattr(hapke, "EVAL_CHUNK", 100)
    parts = hapke.evaluate(p, g, quantity="reff")
    assert parts.total.shape == shape + (3,)
    for f in ("diffuse", "specular", "total"):
        assert np.array_equal(getattr(parts, f), getattr(whole, f))


def test_hemispherical_progress_callback():
    seen = []
    p = HapkeParams(w=0.5, h=0.1)
    hapke.hemispherical_directional_r(p, np.linspace(0, 1, 40), progress=seen.append)
    assert seen and seen[-1] == 1.0 and all(b >= a for a, b in zip(seen, seen[1:]))


def test_phase_functions_normalised_and_dhg_limits():
    from scipy.integrate import quad
    for kw in (dict(xi=0.0), dict(xi=0.6), dict(xi=-0.8), dict(phase="dhg", b=0.4, c=0.3), dict(phase="dhg", b=0.9, c=-0.7)):
        p = HapkeParams(w=0.5, h=0.1, **kw)
        # (1/4pi) Int p d omega = (1/2) Int_{-1}^{1} p(cos g) d cos g = 1
        val = 0.5 * quad(lambda c: float(hapke.phase_function(c, p)[0]), -1, 1, limit=200)[0]
        assert abs(val - 1) < 1e-8, kw
    cg = np.linspace(-1, 1, 101)
    # notes §1: the double HG with b = |xi| and c = -1 (xi > 0) or +1 (xi < 0) is the paper's p(g)
    for xi, c in ((0.3, -1.0), (-0.3, 1.0)):
        a = hapke.phase_function(cg, HapkeParams(w=0.5, h=0.1, xi=xi))
        b = hapke.phase_function(cg, HapkeParams(w=0.5, h=0.1, phase="dhg", b=abs(xi), c=c))
        np.testing.assert_allclose(a, b, rtol=1e-14)
    # xi > 0 is forward scattering: p(180 deg) > p(0)
    p = HapkeParams(w=0.5, h=0.1, xi=0.3)
    assert hapke.phase_function(-1.0, p)[0] > hapke.phase_function(1.0, p)[0]


def test_opposition_definition():
    b0 = np.array([0.8, 1.0])
    np.testing.assert_allclose(hapke.opposition(0.0, b0, 0.05), b0)                  # B(0) = b0
    g = np.radians(20.0)
    np.testing.assert_allclose(hapke.opposition(g, b0, 0.05), b0 / (1 + np.tan(g / 2) / 0.05), rtol=1e-15)
    p = HapkeParams(w=[0.2, 0.9], h=0.05)
    np.testing.assert_allclose(p.b0_effective, np.exp(-p.w / 2))                     # paper default
