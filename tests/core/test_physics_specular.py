"""Shepard specular term (notes §4): Fresnel, facet tilt, P normalisation, grazing treatments, Smith masking."""
import math

import numpy as np
import pytest
from scipy import special
from scipy.integrate import quad

from ssmc_addon.core.physics import hapke
from ssmc_addon.core.physics.geometry import geometry_from_angles
from ssmc_addon.core.physics.params import HapkeParams

pytestmark = pytest.mark.core


def test_fresnel_cosine_form_equals_paper_form_and_limit():
    n = 1.5
    j = np.radians(np.linspace(0.5, 89.5, 200))
    beta = np.arcsin(np.sin(j) / n)
    paper = 0.5 * (np.sin(j - beta) ** 2 / np.sin(j + beta) ** 2 + np.tan(j - beta) ** 2 / np.tan(j + beta) ** 2)
    np.testing.assert_allclose(hapke.fresnel(np.cos(j), n), paper, rtol=1e-12)
    assert abs(hapke.fresnel(1.0, 1.5) - 0.04) < 1e-15             # j = 0: ((n-1)/(n+1))^2
    assert abs(hapke.fresnel(0.0, 1.5) - 1.0) < 1e-15              # grazing facet incidence
    assert hapke.fresnel(0.7, 1.0) == 0.0                          # n = 1: no interface


def test_facet_tilt_is_half_vector_tilt():
    # Mirror geometry (i = e, psi = 180): facet normal = surface normal, theta = 0.
    for a in (0.0, 20.0, 60.0, 89.0):
        assert abs(hapke.facet_tilt_cos(geometry_from_angles(a, a, 180.0)) - 1.0) < 1e-12
    rng = np.random.default_rng(1)
    i, e, psi = rng.uniform(0, 90, 500), rng.uniform(0, 90, 500), rng.uniform(0, 360, 500)
    g = geometry_from_angles(i, e, psi)
    from ssmc_addon.core.physics.geometry import angles_to_vectors
    s, v = angles_to_vectors(i, e, psi)
    hv = (s + v) / np.linalg.norm(s + v, axis=-1, keepdims=True)
    np.testing.assert_allclose(hapke.facet_tilt_cos(g), hv[:, 2], atol=1e-12)
    # i = e = 90, psi = 180 (g = 180): defined, the limit along the mirror path (theta = 0)
    c = hapke.facet_tilt_cos(geometry_from_angles(90.0, 90.0, 180.0))
    assert np.isfinite(c) and 0.0 <= c <= 1.0


@pytest.mark.parametrize("s,N", [(0.5, 1.7899), (1, 1.1893), (2, 0.6345), (5, 0.1863), (10, 0.0568), (20, 0.0153)])
def test_slope_probability_normalisation(s, N):
    # notes §4: N(s) = 2 pi Int exp(-s tan t) cos t sin t dt (paper P, not normalised); the
    # "normalised" D integrates to 1 over projected solid angle.
    f = lambda t, norm: float(hapke.slope_probability(np.cos(t), s, norm)) * np.cos(t) * np.sin(t)  # noqa: E731
    assert abs(2 * np.pi * quad(f, 0, np.pi / 2, args=("paper",), limit=200)[0] - N) < 5e-5
    assert abs(2 * np.pi * quad(f, 0, np.pi / 2, args=("normalised",), limit=200)[0] - 1.0) < 1e-9


@pytest.mark.parametrize("e,IJ", [(80.0, 0.56), (89.0, 12.9), (89.9, 142.0)])
def test_paper_mirror_divergence_values(e, IJ):
    # notes §4: at the mirror geometry I/J = R/(4 mu) = 0.56 (80), 12.9 (89), 142 (89.9), n = 1.5.
    p = HapkeParams(w=0.5, h=0.1, s=5.0, n=1.5, specular_masking="paper")
    r = hapke.specular_r(p, geometry_from_angles(e, e, 180.0))[0]
    assert abs(r - IJ) / IJ < 0.01
    # floor: finite at e = 90 and bounded by R P / (4 * floor)
    r90 = hapke.specular_r(p, geometry_from_angles(90.0, 90.0, 180.0))[0]
    assert np.isfinite(r90) and r90 <= 1.0 / (4 * hapke.SPECULAR_MU_FLOOR)


def _smith_lambda_direct(mu, s):
    a = mu / math.sqrt(1 - mu * mu)
    p1 = lambda q: (s * s / math.pi) * q * special.k1(s * q)  # noqa: E731  marginal slope density
    v, _ = quad(lambda q: (q - a) * p1(q), a, np.inf, limit=200)
    return v / a


@pytest.mark.parametrize("mu", [0.02, 0.2, 0.5, 0.9])
@pytest.mark.parametrize("s", [0.5, 3.0, 20.0])
def test_smith_lambda_against_definition(mu, s):
    # Lambda from its defining integral over the 1-D marginal of (s^2/2pi) exp(-s|m|); F(b) is
    # linearly interpolated on a 4097-node grid (error < 1e-7) and Lambda = F/b.
    ref = _smith_lambda_direct(mu, s)
    b = s * mu / math.sqrt(1 - mu * mu)
    assert abs(float(hapke.smith_lambda(mu, s)) - ref) <= 1e-7 / b + 1e-9 * ref


def test_smith_masking_bounds_grazing_and_keeps_mirror_peak():
    p = HapkeParams(w=0.5, h=0.1, s=5.0, n=1.5)   # default masking "smith"
    pp = p.replace(specular_masking="paper")
    # away from grazing the masking is ~1: same as the paper's term to < 1 %
    g = geometry_from_angles(30.0, 30.0, 180.0)
    assert abs(hapke.specular_r(p, g)[0] / hapke.specular_r(pp, g)[0] - 1) < 0.01
    # grazing view: finite and tends to R P pi s / 8 (G2 ~ pi s mu / 2)
    for e in (89.0, 89.9, 89.999, 90.0):
        r = hapke.specular_r(p, geometry_from_angles(e, e, 180.0))[0]
        assert np.isfinite(r) and r < 1.0
    i = 40.0
    g = geometry_from_angles(i, 90.0, 180.0)
    R = hapke.fresnel(np.cos(g.g / 2), 1.5)
    P = hapke.slope_probability(hapke.facet_tilt_cos(g), 5.0)
    # at mu = 0: Q = mu0 F(0)/s = 2 mu0/(pi s), so r_s = mu0 R P / (4 Q) = R P pi s / 8 exactly:
    # the horizon limit (continued); the facet seen edge-on reflects nothing (cos 90 deg = 6e-17 is
    # below geometry.MU_MIN: the horizon, docs/physics.md "Visibility")
    lim = g.mu0[..., None] * hapke.specular_brdf(p, g, continued=True)
    assert abs(lim[0] - R * P * math.pi * 5.0 / 8) < 1e-12
    assert np.all(hapke.specular_r(p, g) == 0.0)
    # s = 0 has no normalisable slope density: Smith masking hides every facet (documented)
    assert np.all(hapke.specular_r(p.replace(s=0.0), geometry_from_angles(30.0, 20.0, 180.0)) == 0)


@pytest.mark.parametrize("masking", ["smith", "paper"])
@pytest.mark.parametrize("norm", ["paper", "normalised"])
def test_specular_reciprocity_and_shape(masking, norm):
    p = HapkeParams(w=[0.4, 0.6, 0.8], h=0.1, s=3.0, n=[1.4, 1.5, 1.6], specular_norm=norm, specular_masking=masking)
    rng = np.random.default_rng(4)
    i, e, psi = rng.uniform(0, 90, 1000), rng.uniform(0, 90, 1000), rng.uniform(0, 180, 1000)
    f = hapke.specular_brdf(p, geometry_from_angles(i, e, psi))
    f2 = hapke.specular_brdf(p, geometry_from_angles(e, i, psi))
    assert f.shape == (1000, 3) and np.all(np.isfinite(f)) and np.all(f >= 0)
    np.testing.assert_allclose(f, f2, rtol=1e-12, atol=0)
    assert np.all(hapke.specular_brdf(p.replace(s=None), geometry_from_angles(i, e, psi)) == 0)
