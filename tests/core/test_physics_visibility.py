"""Visibility (issue #12 item 16): where the facet is not lit (sun below its horizon) or not seen
(turned away from the viewer), Geometry clips the cosine to 0 and every reflected quantity of the
core is 0 -- r, brdf, reff, radiance and each term of Terms; thermal emission depends on mu only
and is 0 towards a viewer behind the facet. docs/physics.md "Visibility". The shader table
(core.shading.shaderlut) keeps the formula's continuation across the horizons on purpose (docs/shaders.md).
"""
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings, strategies as st

from ssmc_addon.core.physics import hapke
from ssmc_addon.core.shading import shaderlut
from ssmc_addon.core.physics.geometry import geometry_from_vectors
from ssmc_addon.core.physics.params import HapkeParams

pytestmark = pytest.mark.core
SETTINGS = dict(deadline=None, suppress_health_check=[HealthCheck.too_slow], max_examples=60)
ISSUE = HapkeParams(w=0.5, h=0.06, xi=-0.2, n=1.5, s=5.0)
QUANTITIES = ("r", "brdf", "reff", "radiance")


def _all(params, geom, temperature=None):
    out = {}
    for q in QUANTITIES:
        kw = dict(irradiance=1000.0) if q == "radiance" else {}
        if q == "radiance" and temperature is not None:
            kw.update(temperature_k=temperature, wavelength_um=np.full(params.nbands, 10.0))
        out[q] = hapke.evaluate(params, geom, quantity=q, **kw)
    return out


def test_the_issue_example_is_zero_for_every_quantity_and_term():
    # facet normal +Z, sun 30 deg from it, viewer straight below: the facet is turned away
    g = geometry_from_vectors([0, 0, 1], [0.5, 0, 0.866], [0, 0, -1])
    for q, t in _all(ISSUE, g, temperature=300.0).items():
        for term in ("diffuse", "specular", "thermal", "total"):
            assert np.all(getattr(t, term) == 0.0), (q, term, getattr(t, term))


def test_sun_below_the_horizon_zero_reflection_but_thermal_emission_stays():
    g = geometry_from_vectors([0, 0, 1], [0.5, 0, -0.866], [0.2, 0, 0.98])
    for q, t in _all(ISSUE, g, temperature=300.0).items():
        assert np.all(t.diffuse == 0.0) and np.all(t.specular == 0.0), q
        if q == "radiance":
            assert np.all(t.thermal > 0.0) and np.all(t.total == t.thermal)   # a warm facet at night
        else:
            assert np.all(t.total == 0.0), q


unit_vec = st.tuples(*[st.floats(-1.0, 1.0)] * 3).filter(lambda v: np.linalg.norm(v) > 1e-3)


@st.composite
def materials(draw):
    nb = draw(st.integers(1, 3))
    kw = dict(w=draw(st.lists(st.floats(0.0, 1.0), min_size=nb, max_size=nb)),
              h=draw(st.one_of(st.just(0.0), st.floats(1e-6, 2.0))),
              theta_bar_deg=draw(st.one_of(st.just(0.0), st.floats(1e-6, 60.0))))
    if draw(st.booleans()):
        kw["xi"] = draw(st.floats(-0.99, 0.99))
    else:
        kw.update(phase="dhg", b=draw(st.floats(0.0, 0.99)), c=draw(st.floats(-1.0, 1.0)))
    if draw(st.booleans()):
        kw.update(s=draw(st.floats(0.0, 100.0)), n=draw(st.floats(1.0, 3.0)),
                  specular_norm=draw(st.sampled_from(["paper", "normalised"])),
                  specular_masking=draw(st.sampled_from(["smith", "paper"])))
    return HapkeParams(**kw)


@settings(**SETTINGS)
@given(p=materials(), n=unit_vec, s=unit_vec, v=unit_vec, temperature=st.floats(50.0, 1000.0))
def test_every_quantity_and_term_is_zero_unless_lit_and_seen(p, n, s, v, temperature):
    g = geometry_from_vectors(n, s, v)
    nn, ss, vv = (np.asarray(x) / np.linalg.norm(x) for x in (n, s, v))
    lit, seen = float(nn @ ss) > 0, float(nn @ vv) > 0
    for q, t in _all(p, g, temperature).items():
        for term in ("diffuse", "specular", "thermal", "total"):
            a = getattr(t, term)
            assert np.all(np.isfinite(a)) and np.all(a >= 0.0), (q, term, a)
        if not (lit and seen):
            assert np.all(t.diffuse == 0.0) and np.all(t.specular == 0.0), (q, lit, seen)
        if not seen:
            assert np.all(t.thermal == 0.0) and np.all(t.total == 0.0), q


@settings(**SETTINGS)
@given(p=materials(), n=unit_vec, s=unit_vec, v=unit_vec)
def test_masking_changes_nothing_where_the_facet_is_lit_and_seen(p, n, s, v):
    g = geometry_from_vectors(n, s, v)
    for fn in (lambda **k: hapke.diffuse_brdf(p, g, "exact", **k), lambda **k: hapke.specular_brdf(p, g, **k)):
        masked, cont = fn(), fn(continued=True)
        if hapke.visible(g):
            assert np.array_equal(masked, cont)
        else:
            assert np.all(masked == 0.0) and np.all(np.isfinite(cont))


def test_the_shader_table_keeps_the_continuation_behind_the_view():
    # a shading normal turned away from the sensor (N.V < 0) but lit: the table holds the value
    # continued from the visible side (docs/shaders.md), the evaluated core 0
    L, V = np.array([0.5, 0, 0.866]), np.array([0, 0.6, 0.8])
    N = np.array([[0.3, -0.85, 0.43]]) / np.linalg.norm([0.3, -0.85, 0.43])
    assert N[0] @ V < 0 < N[0] @ L
    p = HapkeParams(w=[0.5] * 3, h=0.06, xi=-0.2, n=1.5, s=5.0)
    flags = dict(OPPOSITION=True, ROUGH=False, SPECULAR=True, THERMAL=False, SKY=False)
    at = shaderlut.core_values(p, N, L, V, flags=flags, term="total", h_function="exact")
    g = geometry_from_vectors(N, L, V)
    cont = np.pi * hapke.diffuse_brdf(p, g, "exact", continued=True)
    assert np.all(at.diffuse > 0) and np.array_equal(at.diffuse, cont)
    assert np.all(hapke.evaluate(p, g, quantity="reff").total == 0.0)


def test_sky_factor_at_the_horizon_is_the_limit_not_zero():
    # r_hd(mu) is an integral over the sky with the view fixed: at mu = 0 it is its limit
    p = HapkeParams(w=0.6, h=0.0)
    r0, r1 = hapke.hemispherical_directional_r(p, np.array([0.0, 1e-6]))
    assert r0[0] > 0 and abs(r0[0] - r1[0]) < 1e-3
