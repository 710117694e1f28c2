"""Hapke 1984 roughness (notes §3): an independent literal implementation of both branches, limits, pitfalls."""
import math

import numpy as np
import pytest

from ssmc_addon.core.physics import hapke
from ssmc_addon.core.physics.geometry import geometry_from_angles
from ssmc_addon.core.physics.params import HapkeParams

pytestmark = pytest.mark.core


def literal(i, e, psi, tb, branch=None):
    """notes §3 written out literally with scalar math (degrees in, (mu0e, mue, S) out)."""
    i, e, psi, tb = map(math.radians, (i, e, psi, tb))
    chi = 1 / math.sqrt(1 + math.pi * math.tan(tb) ** 2)
    cot = lambda x: math.cos(x) / math.sin(x) if math.sin(x) > 0 else math.inf  # noqa: E731
    E1 = lambda x: math.exp(-(2 / math.pi) / math.tan(tb) * cot(x))           # noqa: E731
    E2 = lambda x: math.exp(-(1 / math.pi) / math.tan(tb) ** 2 * cot(x) ** 2)  # noqa: E731
    eta = lambda x: chi * (math.cos(x) + math.sin(x) * math.tan(tb) * E2(x) / (2 - E1(x)))  # noqa: E731
    f = 0.0 if psi >= math.pi else math.exp(-2 * math.tan(psi / 2))
    s2 = math.sin(psi / 2) ** 2
    mu0, mu = math.cos(i), math.cos(e)
    if branch is None:
        branch = "i<=e" if i <= e else "i>e"
    if branch == "i<=e":
        D = 2 - E1(e) - (psi / math.pi) * E1(i)
        mu0e = chi * (math.cos(i) + math.sin(i) * math.tan(tb) * (math.cos(psi) * E2(e) + s2 * E2(i)) / D)
        mue = chi * (math.cos(e) + math.sin(e) * math.tan(tb) * (E2(e) - s2 * E2(i)) / D)
        S = (mue / eta(e)) * (mu0 / eta(i)) * chi / (1 - f + f * chi * mu0 / eta(i))
    else:
        D = 2 - E1(i) - (psi / math.pi) * E1(e)
        mu0e = chi * (math.cos(i) + math.sin(i) * math.tan(tb) * (E2(i) - s2 * E2(e)) / D)
        mue = chi * (math.cos(e) + math.sin(e) * math.tan(tb) * (math.cos(psi) * E2(i) + s2 * E2(e)) / D)
        S = (mue / eta(e)) * (mu0 / eta(i)) * chi / (1 - f + f * chi * mu / eta(e))
    return mu0e, mue, S


def test_vectorised_matches_literal_both_branches():
    rng = np.random.default_rng(11)
    n = 400
    i, e = rng.uniform(1, 89, n), rng.uniform(1, 89, n)
    psi, tb = rng.uniform(0, 179.9, n), rng.uniform(0.5, 60, n)
    for k in range(n):
        g = geometry_from_angles(i[k], e[k], psi[k])
        ro = hapke.roughness_shadowing(g, math.radians(tb[k]))
        ref = literal(i[k], e[k], psi[k], tb[k])
        np.testing.assert_allclose([ro.mu0e, ro.mue, ro.S], ref, rtol=1e-12, atol=1e-15)


@pytest.mark.parametrize("tb", [1.0, 10.0, 30.0, 60.0])
def test_literal_branches_agree_at_i_equals_e(tb):
    # notes §3: both branches agree at i = e (to 1e-8); they are different formulas there.
    for ang in (5.0, 30.0, 60.0, 85.0):
        for psi in (0.0, 45.0, 120.0, 179.0):
            a = literal(ang, ang, psi, tb, "i<=e")
            b = literal(ang, ang, psi, tb, "i>e")
            np.testing.assert_allclose(a, b, rtol=0, atol=1e-8)
            g = geometry_from_angles(ang, ang, psi)
            for order in ("i<=e", "i>e"):
                ro = hapke.roughness_shadowing(g, math.radians(tb), order=order)
                np.testing.assert_allclose([ro.mu0e, ro.mue, ro.S], a, rtol=1e-12, atol=1e-15)


def test_pitfalls_psi180_and_zero_angles():
    tb = math.radians(25.0)
    chi = 1 / math.sqrt(1 + math.pi * math.tan(tb) ** 2)
    # psi = 180: f = 0 (tan 90 never evaluated), finite
    ro = hapke.roughness_shadowing(geometry_from_angles(40.0, 60.0, 180.0), tb)
    assert np.isfinite(ro.S) and np.isfinite(ro.mu0e)
    np.testing.assert_allclose(ro.S, literal(40, 60, 180, 25)[2], rtol=1e-12)
    # e = 0: S = chi mu0 / eta(i), not 1 (notes §3); psi is undefined there and irrelevant
    for i in (10.0, 45.0, 80.0):
        vals = [hapke.roughness_shadowing(geometry_from_angles(i, 0.0, psi), tb).S for psi in (0, 90, 180)]
        x = math.radians(i)
        E1 = math.exp(-(2 / math.pi) / math.tan(tb) / math.tan(x))
        E2 = math.exp(-(1 / math.pi) / math.tan(tb) ** 2 / math.tan(x) ** 2)
        eta = chi * (math.cos(x) + math.sin(x) * math.tan(tb) * E2 / (2 - E1))
        np.testing.assert_allclose(vals, chi * math.cos(x) / eta, rtol=1e-12)
    # i = 0 and grazing i = e = 90: defined and finite
    for args in ((0.0, 50.0, 30.0), (90.0, 90.0, 180.0), (90.0, 90.0, 0.0), (0.0, 0.0, 0.0), (90.0, 0.0, 0.0)):
        ro = hapke.roughness_shadowing(geometry_from_angles(*args), tb)
        assert all(np.isfinite(v) for v in (ro.mu0e, ro.mue, ro.S, ro.S_over_mu0)), args


def test_smooth_limit_theta_bar_to_zero():
    # theta_bar -> 0 tends to the smooth model; the difference shrinks roughly linearly with theta_bar.
    rng = np.random.default_rng(5)
    g = geometry_from_angles(rng.uniform(0, 85, 2000), rng.uniform(0, 85, 2000), rng.uniform(0, 180, 2000))
    base = HapkeParams(w=[0.3, 0.95], h=0.05, xi=-0.2)
    r0 = hapke.diffuse_r(base, g)
    diffs = []
    for tb in (1.0, 0.1, 0.01, 0.001):
        r = hapke.diffuse_r(base.replace(theta_bar_deg=tb), g)
        diffs.append(np.max(np.abs(r - r0) / r0))
    assert diffs[-1] < 1e-4
    assert all(b < a for a, b in zip(diffs, diffs[1:]))
    # theta_bar = 0 is exactly the paper's model (same code path, bit for bit)
    assert np.array_equal(hapke.diffuse_r(base.replace(theta_bar_deg=0.0), g), r0)


def test_shadowing_range():
    # S >= 0 everywhere. The published formula (matched literally above) is not bounded by 1: it
    # exceeds 1 by up to ~9.6 % for forward grazing views (e -> 90 deg, psi -> 180 deg; ~3 % for
    # i, e <= 60 deg at theta_bar = 45 deg), more than the notes' "~2e-5": measured here over
    # the whole domain and documented in docs/physics.md.
    rng = np.random.default_rng(2)
    n = 50000
    g = geometry_from_angles(rng.uniform(0, 90, n), rng.uniform(0, 90, n), rng.uniform(0, 180, n))
    for tb in (5.0, 20.0, 45.0, 60.0):
        S = hapke.roughness_shadowing(g, math.radians(tb)).S
        assert S.min() >= 0 and S.max() <= 1.1
    g = geometry_from_angles(rng.uniform(0, 45, n), rng.uniform(0, 45, n), rng.uniform(0, 180, n))
    assert hapke.roughness_shadowing(g, math.radians(5.0)).S.max() <= 1 + 2e-5
