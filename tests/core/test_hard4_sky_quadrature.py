"""The sky factor q(mu) = r_hd(mu)/pi by a converging rule (hardening round 4, item 2).

core.render.bandkernel.sky_table and core.shading.shaderparams.sky_fit integrated r_hd with a
fixed Gauss rule; for the glint entry 903 (a Shepard lobe of s = 40) the deferred render's
32 x 32 table was 23 % off at grazing view (2.6 % at 64 x 64). Now the rule is refined per node
until two rules agree to SKY_QUADRATURE_TOL x max q (at most SKY_QUADRATURE_MAX).

The reference here is an independent quadrature written for this test: r_hd(mu) = Int f cos(i)
d omega_i in (theta_i, psi) with Gauss-Legendre panels graded geometrically towards the two
places the integrand is sharp (the specular lobe at theta_i = e, psi = 180 deg; the opposition
peak at theta_i = e, psi = 0), f from core.physics.hapke's BRDF (the integrand is not what is
under test; the integration is). It agrees with itself under a finer grading to < 1e-9 relative
(checked below) and with core.shading.realtime.r_hd (pole-centred rules) to 5e-6.
"""
import math

import numpy as np
import pytest

from ssmc_addon.core.materials.library import cached_library
from ssmc_addon.core.physics import hapke
from ssmc_addon.core.physics.geometry import geometry_from_angles
from ssmc_addon.core.physics.params import HapkeParams
from ssmc_addon.core.render import bandkernel as bk
from ssmc_addon.core.render.deferred import SKY_QUADRATURE
from ssmc_addon.core.shading import shaderparams


def _graded(a, b, centres, levels, n):
    """Gauss-Legendre nodes and weights on [a, b], panels halving towards each centre."""
    cuts = {a, b}
    for c in centres:
        cuts.add(c)
        for k in range(levels):
            for x in (c - (b - a) * 0.5 ** k, c + (b - a) * 0.5 ** k):
                if a < x < b:
                    cuts.add(x)
    cuts = np.array(sorted(cuts))
    y, w = np.polynomial.legendre.leggauss(n)
    lo, hi = cuts[:-1, None], cuts[1:, None]
    return ((hi - lo) * 0.5 * (y + 1.0) + lo).ravel(), ((hi - lo) * 0.5 * w).ravel()


def q_direct(params, mu, levels=22, n=10):
    """r_hd(mu)/pi (nb,): the graded product rule of the module doc (psi over [0, pi], x 2)."""
    e = math.acos(min(max(mu, 0.0), 1.0))
    th, wth = _graded(0.0, 0.5 * math.pi, [e], levels, n)
    ps, wps = _graded(0.0, math.pi, [0.0, math.pi], levels, n)
    T, P = np.meshgrid(th, ps, indexing="ij")
    W = (wth[:, None] * wps[None, :] * np.cos(T) * np.sin(T) * 2.0).ravel()
    g = geometry_from_angles(np.degrees(T).ravel(), np.full(T.size, math.degrees(e)), np.degrees(P).ravel())
    f = hapke.diffuse_brdf(params, g) + hapke.specular_brdf(params, g)
    return np.sum(f * W[:, None], axis=0) / math.pi


#: mu values: grazing (where 903's lobe sits on the horizon), between the table's nodes, nadir
T_CHECK = np.concatenate([[1e-2, 0.03, 0.1], np.random.default_rng(5).uniform(0, 1, 5),
                          (np.arange(64) + 0.5)[::9] / 64, [1.0]])
MU_CHECK = T_CHECK ** 2


def _entry(code):
    return cached_library().get(code).params()


def _table_error(params, n):
    bk._SKY_CACHE.clear(); bk._SPEC_SKY_CACHE.clear()
    tab = bk.sky_table(params, n_mu=n, n_psi=n)
    ref = np.array([q_direct(params, m) for m in MU_CHECK])
    return np.max(np.abs(tab(MU_CHECK) - ref), axis=0) / np.max(ref, axis=0), tab


def test_the_reference_quadrature_has_converged():
    p = _entry(903)
    for mu in (1e-4, 0.05, 0.6):
        a, b = q_direct(p, mu), q_direct(p, mu, levels=30, n=16)
        assert np.all(np.abs(a - b) <= 1e-9 * np.abs(b))


def test_the_fixed_rule_was_off_for_903():
    """What the issue measured, against the independent reference: the old fixed rules (the
    table's node values with no refinement) are off by far more than the stated tolerance."""
    p = _entry(903)
    mu = np.array([1e-12, 0.0049, 0.07])
    ref = np.array([q_direct(p, m) for m in mu])
    q32 = bk._hemi_r_hd(p, mu, "exact", 32, 32) / math.pi
    assert np.max(np.abs(q32 - ref)) / ref.max() > 0.1


@pytest.mark.parametrize("n", [SKY_QUADRATURE, 64])
def test_903_sky_table_meets_the_stated_tolerance(n):
    err, tab = _table_error(_entry(903), n)
    assert np.all(err <= bk.SKY_QUADRATURE_TOL + bk.SKY_TABLE_MAX_ERROR), err
    assert tab.quadrature["converged"]
    assert tab.quadrature["rule_max"] > n            # it had to refine


#: held out: not looked at while the rule was designed (903 was, and 902, 4, 12 were measured)
HELD_OUT = {
    "entry 1": lambda: _entry(1),
    "entry 7": lambda: _entry(7),
    "entry 11": lambda: _entry(11),
    "glint n 1.5-1.7, s 25": lambda: HapkeParams(w=[0.05, 0.3], h=0.1, n=[1.5, 1.7], s=25.0,
                                                  specular_norm="normalised"),
    "narrow opposition + rough": lambda: HapkeParams(w=[0.3, 0.9], h=0.01, b0=1.0, xi=0.2,
                                                      theta_bar_deg=15.0),
}


@pytest.mark.parametrize("name", sorted(HELD_OUT))
def test_held_out_sky_tables_meet_the_stated_tolerance(name):
    err, tab = _table_error(HELD_OUT[name](), SKY_QUADRATURE)
    assert np.all(err <= bk.SKY_QUADRATURE_TOL + bk.SKY_TABLE_MAX_ERROR), err
    assert tab.quadrature["converged"]


def test_smooth_materials_keep_the_callers_rule():
    """No refinement (and the same node values as before) where the caller's rule already meets
    the tolerance: a Lambertian-like entry at the deferred render's 32 x 32."""
    p = _entry(1)
    bk._SKY_CACHE.clear(); bk._SPEC_SKY_CACHE.clear()
    tab = bk.sky_table(p, n_mu=SKY_QUADRATURE, n_psi=SKY_QUADRATURE)
    assert tab.quadrature["rule_max"] == SKY_QUADRATURE


def test_sky_factor_refuses_a_bad_tolerance():
    from ssmc_addon.errors import SSMCInputError
    with pytest.raises(SSMCInputError) as e:
        bk.sky_factor(_entry(1), [0.5], tol=0.0)
    assert e.value.field == "tol"


def test_unconverged_rule_is_reported_not_hidden():
    """A cap too small for 903's lobe: the table says it has not converged and carries the estimate."""
    q, err, used, converged = bk.sky_factor(_entry(903), np.array([1e-12, 0.3]), n_mu=16, n_psi=16, n_max=32)
    assert not converged
    assert used.max() == 32
    assert err[0, 0] > bk.SKY_QUADRATURE_TOL * np.max(q)


def test_sky_fit_of_903_is_fitted_to_the_converged_q_and_bounds_its_error():
    """The shader path's polynomial: its stated error bounds the difference from the independent
    reference (it was fitted to a 64 x 64 rule 2.6 % off at grazing view)."""
    p = _entry(903)
    coef, err = shaderparams.sky_fit(p)
    t = T_CHECK
    poly = np.vander(t, shaderparams.SKY_DEGREE + 1, increasing=True) @ coef
    ref = np.array([q_direct(p, m) for m in MU_CHECK])
    assert np.max(np.abs(poly - ref)) <= err


def test_diffuse_and_specular_parts_sum_to_the_whole():
    """`_hemi_r_hd`'s parts: diffuse + specular equals the combined sum to rounding at one rule, for
    a band-uniform and a per-band refractive index, rough and smooth."""
    mu = np.array([1e-12, 0.01, 0.2, 0.7, 1.0])
    for p in (_entry(903), HELD_OUT["glint n 1.5-1.7, s 25"](),
              HapkeParams(w=[0.4, 0.6], h=0.05, n=[1.33, 1.33], s=8.0, theta_bar_deg=20.0, specular_norm="normalised")):
        whole = bk._hemi_r_hd(p, mu, "exact", 24, 24)
        parts = bk._hemi_r_hd(p, mu, "exact", 24, 24, part="diffuse") + bk._hemi_r_hd(p, mu, "exact", 24, 24,
                                                                                       part="specular")
        assert np.allclose(parts, whole, rtol=1e-12, atol=1e-15)
        assert np.all(bk._hemi_r_hd(p, mu, "exact", 24, 24, part="specular") >= 0.0)


def test_a_w_grid_refines_the_specular_lobe_once(monkeypatch):
    """w retrieval builds one sky table per w of its grid: the specular part (independent of w) is
    refined once, and every table still meets the stated tolerance against the independent reference."""
    base = _entry(903)
    calls = []
    real = bk._hemi_r_hd

    def counting(*a, **k):
        calls.append(k.get("part", "all"))
        return real(*a, **k)

    monkeypatch.setattr(bk, "_hemi_r_hd", counting)
    bk._SKY_CACHE.clear(); bk._SPEC_SKY_CACHE.clear()
    for w in (0.05, 0.95):
        p = base.replace(w=np.full(base.nbands, w))
        tab = bk.sky_table(p, n_mu=SKY_QUADRATURE, n_psi=SKY_QUADRATURE)
        ref = np.array([q_direct(p, m) for m in MU_CHECK])
        err = np.max(np.abs(tab(MU_CHECK) - ref), axis=0) / np.max(ref, axis=0)
        assert np.all(err <= bk.SKY_QUADRATURE_TOL + bk.SKY_TABLE_MAX_ERROR), (w, err)
        assert tab.quadrature["converged"]
    n_spec = calls.count("specular")
    assert n_spec >= 3 and calls.count("all") == 0       # refined (coarse, base, doublings): once
    bk._SKY_CACHE.clear()
    bk.sky_table(base.replace(w=np.full(base.nbands, 0.3)), n_mu=SKY_QUADRATURE, n_psi=SKY_QUADRATURE)
    assert calls.count("specular") == n_spec             # a third w: no new specular work
