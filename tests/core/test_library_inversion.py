"""w <- r_h inversion: r_h(mu0) = 1 - gamma H(mu0) with the exact H (notes section 2)."""
from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from ssmc_addon.core.materials.library import MU0_LAB_DEFAULT, invert_w, r_h
from ssmc_addon.errors import SSMCInputError


@pytest.mark.parametrize("mu0", [0.02, 0.2, 0.5, MU0_LAB_DEFAULT, 1.0, "hemispherical"])
def test_round_trip_w_to_rh_to_w_1e9(mu0):
    """w -> r_h -> w to 1e-9 over w in [0, 0.999] (issue #4). r_h is strictly decreasing in gamma;
    54 halvings fix gamma to 6e-17, so w = 1 - gamma^2 is exact to ~1e-16 plus the rounding of
    r_h (~1e-16) amplified by dw/dr_h (<= ~4): ~1e-15 (measured <= 3.5e-15). 1e-9 is the
    requirement; 1e-12 is asserted as well to catch a regression in conditioning."""
    w = np.linspace(0.0, 0.999, 4001)
    r = r_h(w, mu0)
    assert np.all(np.diff(r) > 0)
    back = invert_w(r, mu0)
    assert np.max(np.abs(back - w)) < 1e-9
    assert np.max(np.abs(back - w)) < 1e-12


def test_reference_values_from_the_notes_table():
    # notes section 2, exact H table: H(mu=1, w=0.5) = 1.251260, H(0.5, 0.9) = 1.556034 (6 decimals)
    assert r_h(0.5, 1.0) == pytest.approx(1 - math.sqrt(0.5) * 1.251260, abs=1e-6)
    assert r_h(0.9, 0.5) == pytest.approx(1 - math.sqrt(0.1) * 1.556034, abs=1e-6)
    assert r_h(0.0, 0.3) == 0.0 and r_h(1.0, 0.3) == 1.0


def test_limits_and_scalar_and_broadcast():
    assert invert_w(0.0) == 0.0 and invert_w(1.0) == 1.0
    assert isinstance(invert_w(0.3), float)
    out = invert_w(np.array([[0.1], [0.2]]), np.array([0.5, 1.0]))
    assert out.shape == (2, 2)
    # the shortcut r0 = (1-gamma)/(1+gamma) is not the inversion (notes: off by 3-21 %)
    w = invert_w(0.2, 1.0)
    g = math.sqrt(1 - w)
    assert abs((1 - g) / (1 + g) - 0.2) > 0.005


@pytest.mark.parametrize("bad", [-0.01, 1.01, float("nan"), float("inf")])
def test_bad_reflectance_is_an_input_error(bad):
    with pytest.raises(SSMCInputError) as ei:
        invert_w(bad)
    assert ei.value.field == "reflectance"


@pytest.mark.parametrize("mu0", [0.0, -0.5, 1.5, "sideways"])
def test_bad_mu0_is_an_input_error(mu0):
    with pytest.raises(SSMCInputError) as ei:
        r_h(0.5, mu0)
    assert ei.value.field == "mu0"


@settings(max_examples=100, deadline=None)
@given(st.floats(0.0, 1.0), st.floats(0.01, 1.0))
def test_inversion_property(rh, mu0):
    """Any reflectance in [0, 1] inverts to a finite w in [0, 1] that reproduces it.

    Tolerance: w is a float64, so near w = 1 gamma = sqrt(1 - w) moves in steps of
    dgamma = ulp/(2 gamma) (ulp = 1.1e-16 at 1), or sqrt(ulp) = 1.05e-8 for the last float below 1;
    r_h(w) therefore moves in steps of H(mu0) dgamma <= 2.91 dgamma. Where one step exceeds 1e-9
    (r_h > 1 - 5e-7) the bound is 1.5 such steps (the float resolution, not the inversion)."""
    w = invert_w(rh, mu0)
    assert 0.0 <= w <= 1.0 and math.isfinite(w)
    ulp = 1.1102230246251565e-16
    gamma = math.sqrt(max(1.0 - w, 0.0))
    dgamma = math.sqrt(ulp) if gamma < 2 * math.sqrt(ulp) else ulp / (2 * gamma)
    tol = max(1e-9, 1.5 * 2.91 * dgamma)
    assert r_h(w, mu0) == pytest.approx(rh, abs=tol)


@settings(max_examples=50, deadline=None)
@given(st.floats(0.0, 1.0), st.floats(0.05, 1.0), st.floats(0.05, 1.0))
def test_more_oblique_sun_reflects_more(w, mu_a, mu_b):
    """r_h decreases with mu0 (H increases with mu): the same reflectance means a lower w when it
    is assumed to be measured at a more oblique sun -- the direction of the mu0 uncertainty."""
    lo, hi = sorted((mu_a, mu_b))
    assert r_h(w, lo) >= r_h(w, hi) - 1e-12
