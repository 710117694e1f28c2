"""Hardening round 6, item 4: the BRDF terms at subnormal cosines.

What was wrong: `hapke.diffuse_brdf` divides by mu0 + mu and `specular_brdf` by Smith's Q; with a
subnormal cosine (mu0 = mu = 5e-324) the sum is subnormal and the quotient overflows: inf for the
diffuse term of every bundled entry, NaN for the specular term of entry 8 (and the same in
core.render.bandkernel). `realtime.r_hd` already computed a mu below 1e-12 as 0. Now one guard
(core.physics.geometry.MU_MIN / `horizon_guard` / `Geometry.horizon_guarded`) serves all three.

Properties over mu0, mu in [0, 1] with 0, subnormals and the guard's edge drawn on purpose, for
every bundled library entry: finite, >= 0, reciprocal (i <-> e; the tolerance of
tests/core/test_physics_properties.py, from the conditioning), visible or continued. The swapped
geometry is built from the swapped vectors (not with `Geometry.swapped`)."""
import math

import numpy as np
import pytest
from hypothesis import HealthCheck, example, given, settings, strategies as st

from ssmc_addon.core.materials.library import load_library
from ssmc_addon.core.physics import hapke
from ssmc_addon.core.physics.geometry import MU_MIN, geometry_from_vectors
from ssmc_addon.core.physics.params import HapkeParams
from ssmc_addon.core.render import bandkernel
from ssmc_addon.core.shading import realtime as rt
from tests.core.test_physics_properties import assert_reciprocal

pytestmark = pytest.mark.core

LIB = load_library(include_bundled=True, env=False)
CODES = sorted(LIB.codes())
BANDS = rt.resolve_bands("rgb")
#: every bundled entry (all have theta_bar = 0), and the roughness branch, which the guard's exact
#: zeros reach too: theta_bar -> 0 (eta(0) ~ tan(theta_bar) underflows), 20 and 60 deg with specular
MATERIALS = {f"entry{c}": LIB.get(c).params(BANDS) for c in CODES}
MATERIALS.update({
    "rough1e-300": HapkeParams(w=[0.0, 0.5, 1.0], h=0.1, theta_bar_deg=1e-300),
    "rough20": HapkeParams(w=[0.2, 0.6, 0.95], h=0.06, theta_bar_deg=20.0, xi=-0.3),
    "rough60_specular": HapkeParams(w=[0.3, 0.6, 0.9], h=0.2, theta_bar_deg=60.0, s=40.0, n=1.5),
})
SUBNORMAL_MAX = 2.2250738585072014e-308        # the smallest normal double
cosine = st.one_of(st.just(0.0), st.just(5e-324), st.floats(5e-324, SUBNORMAL_MAX),
                   st.floats(0.0, 1e-10), st.sampled_from([MU_MIN, 2 * MU_MIN, 1e-300, 1.0]),
                   st.floats(0.0, 1.0))
azimuth = st.floats(0.0, 180.0)
CORNERS = [(5e-324, 5e-324), (5e-324, 0.0), (1e-310, 1e-320), (5e-324, 0.5), (0.5, 5e-324),
           (0.0, 0.0), (1e-300, 1e-300), (MU_MIN, MU_MIN)]


def _vectors(mu0, mu, psi_deg):
    mu0, mu = np.asarray(mu0, float), np.asarray(mu, float)
    psi = np.radians(np.asarray(psi_deg, float))
    si, se = np.sqrt(1.0 - mu0 * mu0), np.sqrt(1.0 - mu * mu)
    to_sun = np.stack([si, np.zeros_like(si), mu0], axis=-1)
    to_view = np.stack([se * np.cos(psi), se * np.sin(psi), mu], axis=-1)
    return to_sun, to_view


def _both_ways(p, mu0, mu, psi_deg, *, continued):
    to_sun, to_view = _vectors(mu0, mu, psi_deg)
    up = np.array([0.0, 0.0, 1.0])
    g = geometry_from_vectors(up, to_sun, to_view)
    gs = geometry_from_vectors(up, to_view, to_sun)          # sun and viewer exchanged
    with np.errstate(divide="raise", over="raise", invalid="raise"):
        fd, fds = (hapke.diffuse_brdf(p, x, "exact", continued=continued) for x in (g, gs))
        fsp, fsps = (hapke.specular_brdf(p, x, continued=continued) for x in (g, gs))
    return p, g, fd, fds, fsp, fsps


def _check(name, mu0, mu, psi_deg, continued):
    p, g, fd, fds, fsp, fsps = _both_ways(MATERIALS[name], mu0, mu, psi_deg, continued=continued)
    for arr in (fd, fds, fsp, fsps):
        assert np.all(np.isfinite(arr)) and np.all(arr >= 0.0), (name, mu0, mu, arr)
    a = np.stack([np.degrees(np.arccos(np.asarray(mu0, float))), np.degrees(np.arccos(np.asarray(mu, float))),
                  np.asarray(psi_deg, float)], axis=-1)
    assert_reciprocal(fd + fsp, fds + fsps, fsp, fsps, a, p.s)
    if not continued:   # the masked values: 0 unless both cosines reach the guard
        hidden = (np.asarray(mu0) < MU_MIN) | (np.asarray(mu) < MU_MIN)
        assert np.all(fd[hidden] == 0.0) and np.all(fsp[hidden] == 0.0)


@pytest.mark.parametrize("name", MATERIALS)
@pytest.mark.parametrize("continued", [False, True])
def test_hard6_subnormal_corners_are_finite_for_every_entry(name, continued):
    """main: inf (diffuse, every entry) and NaN (specular, entry 8) at mu0 = mu = 5e-324."""
    mu0, mu = (np.array(v) for v in zip(*CORNERS))
    _check(name, mu0, mu, np.full(mu0.shape, 37.0), continued)


@pytest.mark.parametrize("name", MATERIALS)
@settings(max_examples=30, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(mu0=st.lists(cosine, min_size=8, max_size=8), mu=st.lists(cosine, min_size=8, max_size=8),
       psi=st.lists(azimuth, min_size=8, max_size=8), continued=st.booleans())
@example(mu0=[5e-324] * 8, mu=[5e-324] * 8, psi=[0.0] * 8, continued=False)
def test_hard6_brdf_terms_finite_nonnegative_reciprocal(name, mu0, mu, psi, continued):
    _check(name, np.array(mu0), np.array(mu), np.array(psi), continued)


@pytest.mark.parametrize("name", MATERIALS)
def test_hard6_bandkernel_equals_hapke_at_the_corners(name):
    """The band kernel's own 1 / (mu0 + mu) sees the same guard: equal to hapke.evaluate (its
    stated 1e-12) and finite at the subnormal corners, thermal term included."""
    p = MATERIALS[name]
    mu0, mu = (np.array(v) for v in zip(*CORNERS))
    to_sun, to_view = _vectors(mu0, mu, np.full(mu0.shape, 80.0))
    g = geometry_from_vectors(np.array([0.0, 0.0, 1.0]), to_sun, to_view)
    kw = dict(quantity="radiance", irradiance=1000.0, temperature_k=300.0, wavelength_um=[0.5, 1.0, 10.0])
    with np.errstate(divide="raise", over="raise", invalid="raise"):
        ref = hapke.evaluate(p, g, **kw)
        got = bandkernel.evaluate(p, g, **kw)
    for name in ("diffuse", "specular", "thermal", "total"):
        a, b = getattr(ref, name), getattr(got, name)
        assert np.all(np.isfinite(b)) and np.all(b >= 0.0)
        np.testing.assert_allclose(b, a, rtol=1e-12, atol=0.0, err_msg=name)


def test_hard6_rhd_uses_the_same_guard():
    """r_hd at a subnormal view is its value on the horizon (the guard it shares), finite."""
    p = LIB.get(8).params(BANDS)
    v, err = rt.r_hd(p, np.array([5e-324, 0.0, 0.5 * MU_MIN]))
    assert np.all(np.isfinite(v)) and np.array_equal(v[0], v[1]) and np.array_equal(v[2], v[1])
    assert rt.RHD_MU_MIN == MU_MIN and math.isfinite(float(err[0, 0]))
