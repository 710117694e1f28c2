"""Property tests (hypothesis) over the whole domain, and each row of the notes' §5 stability table."""
import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings, strategies as st

from ssmc_addon.core.physics import hapke
from ssmc_addon.core.physics.geometry import geometry_from_angles, phase_angle, angles_to_vectors
from ssmc_addon.core.physics.hfunc import H, H_METHODS
from ssmc_addon.core.physics.params import HapkeParams

pytestmark = pytest.mark.core
SETTINGS = dict(deadline=None, suppress_health_check=[HealthCheck.too_slow])

unit = st.floats(0.0, 1.0)
angle = st.floats(0.0, 90.0)
azimuth = st.floats(-360.0, 360.0)


@st.composite
def materials(draw):
    nb = draw(st.integers(1, 3))
    w = draw(st.lists(unit, min_size=nb, max_size=nb))
    kw = dict(w=w, h=draw(st.one_of(st.just(0.0), st.floats(1e-12, 2.0))))
    if draw(st.booleans()):
        kw["b0"] = draw(st.floats(0.0, 5.0))
    if draw(st.booleans()):
        kw["xi"] = draw(st.floats(-0.999999, 0.999999))
    else:
        kw.update(phase="dhg", b=draw(st.floats(0.0, 0.999999)), c=draw(st.floats(-1.0, 1.0)))
    kw["theta_bar_deg"] = draw(st.one_of(st.just(0.0), st.floats(1e-9, 60.0)))
    if draw(st.booleans()):
        kw["s"] = draw(st.one_of(st.just(0.0), st.one_of(st.floats(0.0, 1e4), st.floats(1e4, 1e12))))
        kw["n"] = draw(st.floats(1.0, 5.0))
        kw["specular_norm"] = draw(st.sampled_from(["paper", "normalised"]))
        kw["specular_masking"] = draw(st.sampled_from(["smith", "paper"]))
    return HapkeParams(**kw)


def geoms(draw, n=8):
    a = np.array([[draw(angle), draw(angle), draw(azimuth)] for _ in range(n)])
    # also the edges exactly
    a = np.vstack([a, [[0, 0, 0], [90, 90, 180], [90, 90, 0], [0, 90, 37], [90, 0, 180], [45, 45, 0], [89.9999, 89.9999, 180]]])
    return a


#: Relative rounding allowed in the diffuse term's reciprocity (i <-> e): the i <= e and i > e
#: branches of the roughness correction are different expressions, each a few dozen rounded
#: operations; 1e-12 (~4500 ulps) has held for every draw since the suite began.
RECIPROCITY_RTOL_BASE = 1e-12
#: ulps of relative error in the facet tilt cos(theta) = (mu0 + mu) / (2 cos(g/2)) of one side:
#: angles -> vectors (sin, cos, products: ~4), g by atan2 of a cross and a dot product (~4),
#: cos(g/2), the sum and the division (~3), the clip; ~16 per side, two sides (i, e swapped): 32;
#: x2 for the other specular factors (Fresnel at g/2, Smith masking, cos^4) that share c: 64.
TILT_ULPS = 64


def reciprocity_rtol(i_deg, e_deg, psi_deg, s, specular_fraction):
    """Per-geometry relative tolerance of BRDF reciprocity, from the conditioning (issue #25 item
    18). The specular term is exp(-s tan theta) (x a smooth factor); tan theta = sqrt(1 - c^2) / c
    from c = cos theta, so a relative error d of c becomes an absolute error of tan theta of
    d (1 + t^2) / t (t = tan theta) and a relative error of the term of s d (1 + t^2) / t: a
    shininess s amplifies rounding s-fold (the s = 140 draw that once failed at 1.003e-12), more
    where theta -> 0 (c near 1: 1 - c^2 cancels) or theta -> 90 deg. With d = TILT_ULPS eps, in the
    proportion of the specular term in the BRDF. t comes from the angles here (paper Eq. 1), not
    from the code under test."""
    i, e, psi = (np.radians(np.asarray(v, float)) for v in (i_deg, e_deg, psi_deg))
    cos_g = np.cos(i) * np.cos(e) + np.sin(i) * np.sin(e) * np.cos(psi)
    c = np.clip((np.cos(i) + np.cos(e)) / np.sqrt(np.maximum(2.0 * (1.0 + cos_g), 1e-300)), 1e-300, 1.0)
    t = np.sqrt(np.maximum(1.0 - c * c, 0.0)) / c
    d = TILT_ULPS * np.finfo(float).eps
    # absolute error of tan theta: d (1 + t^2) / t, but never more than that of sqrt(1 - c^2) / c
    # with 1 - c^2 wrong by 2 d at t -> 0 (mirror geometry): sqrt(2 d) (1 + t^2)
    with np.errstate(over="ignore", divide="ignore"):
        dt = np.minimum(d * (1.0 + t * t) / np.maximum(t, 1e-300), np.sqrt(2.0 * d) * (1.0 + t * t))
    amp = (s or 0.0) * dt
    with np.errstate(over="ignore", invalid="ignore"):
        spec = np.where(np.asarray(specular_fraction) > 0, amp[:, None] * specular_fraction, 0.0)
    return RECIPROCITY_RTOL_BASE + spec


def assert_reciprocal(f, fs, spec, spec_s, a, s):
    """f, fs: BRDF (n, nb) at (i, e, psi) and (e, i, psi); spec, spec_s their specular parts."""
    big = np.maximum(np.abs(f), np.abs(fs))
    frac = np.where(big > 0, np.maximum(np.abs(spec), np.abs(spec_s)) / np.where(big > 0, big, 1.0), 0.0)
    rtol = reciprocity_rtol(a[:, 0], a[:, 1], a[:, 2], s, np.minimum(frac, 1.0))
    with np.errstate(over="ignore"):      # an ill-conditioned geometry: rtol * big -> inf (anything goes)
        bad = ~(np.abs(f - fs) <= rtol * big + 1e-300)
    assert not bad.any(), (f"reciprocity broken at {a[np.any(bad, axis=1)][:3].tolist()}: "
                           f"relative mismatch {(np.abs(f - fs) / np.where(big > 0, big, 1.0))[bad][:3]} "
                           f"> tolerance {rtol[bad][:3]}")


def _brdf_both_ways(p, a, h_function):
    g = geometry_from_angles(a[:, 0], a[:, 1], a[:, 2])
    gs = geometry_from_angles(a[:, 1], a[:, 0], a[:, 2])
    t = hapke.evaluate(p, g, h_function=h_function, quantity="brdf")
    ts = hapke.evaluate(p, gs, h_function=h_function, quantity="brdf")
    return t.total, ts.total, t.specular, ts.specular


@settings(max_examples=150, **SETTINGS)
@given(p=materials(), h_function=st.sampled_from(H_METHODS), data=st.data())
def test_finite_nonnegative_and_reciprocal_everywhere(p, h_function, data):
    a = geoms(data.draw)
    g = geometry_from_angles(a[:, 0], a[:, 1], a[:, 2])
    with np.errstate(divide="raise", over="raise", invalid="raise"):
        for q in ("r", "brdf", "reff", "radiance"):
            t = hapke.evaluate(p, g, h_function=h_function, quantity=q, irradiance=1000.0)
            for arr in (t.diffuse, t.specular, t.thermal, t.total):
                assert arr.shape == (len(a), p.nbands)
                assert np.all(np.isfinite(arr)) and np.all(arr >= 0)
        f, fs, sp, sps = _brdf_both_ways(p, a, h_function)
    # BRDF reciprocity (i <-> e), smooth and rough, every term: to the rounding the conditioning
    # allows (reciprocity_rtol: 1e-12, plus s-fold amplified ulps in the specular part)
    assert_reciprocal(f, fs, sp, sps, a, p.s)


# the draw that failed on a fresh clone's 4.5 series (issue #25 item 18), and its neighbours
FAILED_DRAW = dict(w=0.0, h=0.1, s=140.0, n=1.5)
_GRID = np.array([[i, e, psi] for i in np.arange(0.0, 90.0, 7.3) for e in np.arange(0.0, 90.0, 6.1)
                  for psi in (0.0, 33.0, 97.0, 180.0)]
                 # near the mirror (theta -> 0), where a constant 1e-12 fails: mismatch 8.8e-12,
                 # 4.9e-12, 3.5e-12 relative (bpy 4.5 series, this code)
                 + [[76.4, 75.3, 180.3], [23.2, 23.9, -180.4], [59.0, 61.0, -180.2]])


@pytest.mark.parametrize("norm", ["paper", "normalised"])
@pytest.mark.parametrize("h_function", H_METHODS)
def test_reciprocity_at_high_shininess_within_its_conditioning(norm, h_function):
    p = HapkeParams(**FAILED_DRAW, specular_norm=norm)
    assert_reciprocal(*_brdf_both_ways(p, _GRID, h_function), _GRID, p.s)


def test_reciprocity_tolerance_catches_a_broken_term(monkeypatch):
    """The conditioning-derived tolerance still fails when reciprocity is really broken: a facet
    tilt that favours the sun's direction by 1e-10 relative (mutation of hapke.facet_tilt_cos)
    is caught at s = 140, as is the same 1e-10 asymmetry in the diffuse term's BRDF."""
    p = HapkeParams(**FAILED_DRAW)
    good = hapke.facet_tilt_cos

    def lopsided(geom):
        return np.clip(good(geom) * (1.0 + 1e-10 * (np.asarray(geom.mu0) - np.asarray(geom.mu))), 0.0, 1.0)
    monkeypatch.setattr(hapke, "facet_tilt_cos", lopsided)
    with pytest.raises(AssertionError, match="reciprocity broken"):
        assert_reciprocal(*_brdf_both_ways(p, _GRID, "hapke1981"), _GRID, p.s)
    monkeypatch.setattr(hapke, "facet_tilt_cos", good)
    pd = HapkeParams(w=0.6, h=0.1, theta_bar_deg=20.0)
    f, fs, sp, sps = _brdf_both_ways(pd, _GRID, "exact")
    mu0 = np.cos(np.radians(_GRID[:, 0]))[:, None]
    with pytest.raises(AssertionError, match="reciprocity broken"):
        assert_reciprocal(f * (1.0 + 1e-10 * mu0), fs, sp, sps, _GRID, pd.s)


@settings(max_examples=40, **SETTINGS)
@given(w=unit, mu0=st.floats(0.0, 1.0))
def test_energy_identity_property(w, mu0):
    # r_h(mu0) from numerical integration = 1 - gamma H(mu0): exact H, isotropic, no opposition/specular
    p = HapkeParams(w=w, h=0.1, b0=0.0, xi=0.0)
    rh = hapke.directional_hemispherical_r(p, mu0)
    assert abs(rh[0] - (1 - math.sqrt(1 - w) * H(mu0, w))) < 1e-6


@settings(max_examples=60, **SETTINGS)
@given(p=materials(), i=st.floats(0, 80), e=st.floats(0, 80), psi=azimuth)
def test_theta_bar_to_zero_tends_to_smooth(p, i, e, psi):
    g = geometry_from_angles(i, e, psi)
    smooth = hapke.diffuse_r(p.replace(theta_bar_deg=0.0), g)
    rough = hapke.diffuse_r(p.replace(theta_bar_deg=1e-4), g)
    assert np.all(np.abs(rough - smooth) <= 1e-4 * np.abs(smooth) + 1e-15)


@settings(max_examples=80, **SETTINGS)
@given(x=st.floats(0, 90), psi=st.floats(0, 180), tb=st.floats(0.01, 60))
def test_roughness_branches_agree_at_i_equals_e(x, psi, tb):
    g = geometry_from_angles(x, x, psi)
    a = hapke.roughness_shadowing(g, math.radians(tb), order="i<=e")
    b = hapke.roughness_shadowing(g, math.radians(tb), order="i>e")
    np.testing.assert_allclose([a.mu0e, a.mue, a.S], [b.mu0e, b.mue, b.S], rtol=0, atol=1e-8)


@settings(max_examples=60, **SETTINGS)
@given(x=unit, w=unit, method=st.sampled_from(H_METHODS))
def test_H_is_finite_and_at_least_one(x, w, method):
    v = H(x, w, method)
    assert np.isfinite(v) and v >= 1.0 - 1e-12


# ------------------------------------------------------------------------------------------
# notes §5: every row of the stability table gives a defined, finite, documented value
# ------------------------------------------------------------------------------------------

def test_row_g0_with_h0():
    p = HapkeParams(w=0.5, h=0.0, b0=1.0)
    assert hapke.opposition(0.0, 1.0, 0.0) == 0.0                              # B = 0 when h = 0
    r = hapke.diffuse_r(p, geometry_from_angles(30.0, 30.0, 0.0))
    assert np.isfinite(r).all()
    np.testing.assert_allclose(r, hapke.diffuse_r(p.replace(b0=0.0), geometry_from_angles(30.0, 30.0, 0.0)))


def test_row_g_to_180():
    g = np.array([math.pi - 1e-9, math.pi])
    B = hapke.opposition(g, np.array([1.0]), 0.05)
    assert np.all(np.isfinite(B)) and np.all(B >= 0) and np.all(B < 1e-7)     # never negative
    t = hapke.evaluate(HapkeParams(w=0.9, h=0.05, s=2.0), geometry_from_angles(90.0, 90.0, 180.0))
    assert np.isfinite(t.total).all()


def test_row_phase_angle_near_zero_is_precise():
    # g from atan2(|a x b|, a.b); at i = e: sin(g/2) = sin i sin(psi/2) exactly
    for psi in (1e-6, 1e-3, 0.1):
        g = geometry_from_angles(40.0, 40.0, psi).g
        exact = 2 * math.asin(math.sin(math.radians(40)) * math.sin(math.radians(psi) / 2))
        assert abs(g / exact - 1) < 1e-9
    s, v = angles_to_vectors(40.0, 40.0, 1e-6)
    assert phase_angle(s, v) > 0


def test_row_fresnel_at_j0():
    assert abs(hapke.fresnel(1.0, 1.5) - 0.04) < 1e-15
    r = hapke.specular_r(HapkeParams(w=0.5, h=0.1, s=5.0), geometry_from_angles(0.0, 0.0, 0.0))
    assert np.isfinite(r).all() and r[0] > 0


@pytest.mark.parametrize("masking", ["smith", "paper"])
def test_row_mu_to_zero_specular_bounded(masking):
    p = HapkeParams(w=0.5, h=0.1, s=5.0, specular_masking=masking)
    es = np.array([89.0, 89.9, 89.99, 89.9999, 90.0])
    r = hapke.specular_r(p, geometry_from_angles(es, es, 180.0))[:, 0]
    assert np.all(np.isfinite(r)) and r.max() <= 1.0 / (4 * hapke.SPECULAR_MU_FLOOR)


def test_row_x0_in_2002_H():
    assert H(0.0, 0.7, "hapke2002") == 1.0 and np.isfinite(H(1e-300, 1.0, "hapke2002"))


def test_row_w_to_1():
    p = HapkeParams(w=1.0, h=0.05, theta_bar_deg=20.0, s=1.0)
    t = hapke.evaluate(p, geometry_from_angles(np.array([0.0, 60.0, 89.0]), np.array([0.0, 30.0, 89.0]), 0.0))
    assert np.isfinite(t.total).all()
    assert abs(hapke.directional_emissivity(p, 0.5)[0]) == 0.0                   # gamma = 0: no emission


@pytest.mark.parametrize("xi", [-0.999999, 0.999999])
def test_row_xi_to_pm1(xi):
    p = HapkeParams(w=0.5, h=0.1, xi=xi)
    r = hapke.diffuse_r(p, geometry_from_angles(np.array([30.0, 60.0]), np.array([30.0, 60.0]), np.array([0.0, 180.0])))
    assert np.isfinite(r).all()
    with pytest.raises(Exception):
        HapkeParams(w=0.5, h=0.1, xi=1.0)                                      # |xi| < 1 enforced


def test_row_s0_theta_to_90():
    for norm in ("paper", "normalised"):
        P = hapke.slope_probability(np.array([0.0, 1e-300, 0.5, 1.0]), 0.0, norm)
        assert np.isfinite(P).all()
        P = hapke.slope_probability(np.array([0.0, 1e-300, 0.5, 1.0]), 1e6, norm)
        assert np.isfinite(P).all() and P[0] == 0.0


def test_row_theta_bar_to_0():
    g = geometry_from_angles(30.0, 50.0, 60.0)
    base = HapkeParams(w=0.6, h=0.1)
    vals = [hapke.diffuse_r(base.replace(theta_bar_deg=t), g)[0] for t in (1e-12, 1e-8, 1e-4)]
    assert all(np.isfinite(vals)) and all(abs(v / hapke.diffuse_r(base, g)[0] - 1) < 1e-4 for v in vals)


def edge_sweep():
    """The deterministic sweep of the domain's corners (notes section 5): one geometry grid (i, e in
    0, 1e-300, 1e-10, 1e-3, 30, 89.999999, 90 deg; psi in 0, 1e-9, 90, 179.9999999, 180, -180, 360
    deg) and, one after the other, 126 five-band materials (s: none, 0, 1e-300, 1, 1e4, 1e6, 1e12;
    theta-bar 0, 1e-300, 60 deg; h 0, 1e-300, 1e300; Smith masking with the paper's norm, the paper's
    masking with the normalised one; w 0 .. 1, b0 0 .. 100, xi -0.999999 .. 0.999999) with the H
    methods in turn. Yields (geometry, params, h method, (s, theta-bar, h, masking)); also used by
    tests/core/test_bandkernel.py."""
    import itertools
    a = [0.0, 1e-300, 1e-10, 1e-3, 30.0, 89.999999, 90.0]
    psis = [0.0, 1e-9, 90.0, 179.9999999, 180.0, -180.0, 360.0]
    I, E, S = np.meshgrid(a, a, psis, indexing="ij")
    g = geometry_from_angles(I.ravel(), E.ravel(), S.ravel())
    combos = itertools.product([None, 0.0, 1e-300, 1.0, 1e4, 1e6, 1e12], [0.0, 1e-300, 60.0], [0.0, 1e-300, 1e300],
                               [("smith", "paper"), ("paper", "normalised")])
    for k, (s, tb, h, (masking, norm)) in enumerate(combos):
        kw = dict(w=[0.0, 1e-16, 0.5, 1 - 1e-16, 1.0], h=h, b0=[0.0, 1.0, 5.0, 100.0, 1e-300],
                  xi=[-0.999999, 0.0, 0.5, 0.999999, 0.1], theta_bar_deg=tb, n=[1.0, 1.5, 10.0, 2.0, 3.0],
                  specular_masking=masking, specular_norm=norm)
        if s is not None:
            kw["s"] = s
        yield g, HapkeParams(**kw), H_METHODS[k % 3], (s, tb, h, masking)


def test_extreme_edges_grid_no_floating_point_errors():
    # Deterministic sweep of the domain's corners (subnormal, zero, grazing, 180 deg) with every
    # floating-point error except underflow raised: complements the random search above.
    n = 0
    with np.errstate(all="raise", under="ignore"):
        for g, p, hf, (s, tb, h, masking) in edge_sweep():
            n += 1
            for q in ("r", "brdf", "reff", "radiance"):
                t = hapke.evaluate(p, g, h_function=hf, quantity=q, irradiance=1e3,
                                   temperature_k=1e4 if q == "radiance" else None,
                                   wavelength_um=[0.01, 1.0, 10.0, 1e3, 1e6])
                assert np.all(np.isfinite(t.total)) and np.all(t.total >= 0), (s, tb, h, masking, hf, q)
    assert n == 7 * 3 * 3 * 2 and g.mu0.size == 7 * 7 * 7
