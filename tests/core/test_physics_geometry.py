"""Geometry: angles <-> vectors, stable phase angle, per-pixel geometry from normals (terrain)."""
import numpy as np
import pytest

from ssmc_addon.core.physics.geometry import (angles_to_vectors, geometry_from_angles, geometry_from_vectors,
                                              phase_angle)

pytestmark = pytest.mark.core


def _rot(axis, ang):
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(ang) * K + (1 - np.cos(ang)) * K @ K


def test_vectors_and_eq1():
    rng = np.random.default_rng(0)
    i, e, psi = rng.uniform(0, 90, 1000), rng.uniform(0, 90, 1000), rng.uniform(-360, 360, 1000)
    s, v = angles_to_vectors(i, e, psi)
    np.testing.assert_allclose(np.linalg.norm(s, axis=-1), 1, atol=1e-15)
    g = geometry_from_angles(i, e, psi)
    ri, re, rp = np.radians(i), np.radians(e), np.radians(psi)
    cosg = np.cos(ri) * np.cos(re) + np.sin(ri) * np.sin(re) * np.cos(rp)       # paper Eq. 1
    np.testing.assert_allclose(g.cos_g, cosg, atol=1e-14)
    np.testing.assert_allclose(g.cos_g ** 2 + g.sin_g ** 2, 1, atol=1e-14)
    assert np.all((g.psi >= 0) & (g.psi <= np.pi)) and np.all((g.g >= 0) & (g.g <= np.pi))
    # backscatter convention: psi = 0 puts the viewer on the sun's side (g = |i - e|)
    assert abs(np.degrees(geometry_from_angles(30.0, 20.0, 0.0).g) - 10.0) < 1e-12
    assert abs(np.degrees(geometry_from_angles(30.0, 20.0, 180.0).g) - 50.0) < 1e-12
    assert geometry_from_angles(0.0, 40.0, 77.0).psi == 0.0                        # undefined -> 0


def test_phase_angle_small_and_antiparallel():
    a = np.array([1.0, 0, 0])
    b = np.array([np.cos(1e-9), np.sin(1e-9), 0])
    assert abs(phase_angle(a, b) - 1e-9) < 1e-22
    assert abs(phase_angle(a, -a) - np.pi) < 1e-15


def test_from_vectors_flat_equals_angles():
    rng = np.random.default_rng(1)
    i, e, psi = rng.uniform(0, 89, 200), rng.uniform(0, 89, 200), rng.uniform(0, 180, 200)
    s, v = angles_to_vectors(i, e, psi)
    ga = geometry_from_angles(i, e, psi)
    gv = geometry_from_vectors(np.array([0, 0, 1.0]), 3.0 * s, v)   # lengths do not matter
    for f in ("mu0", "mu", "cos_g", "g", "psi"):
        np.testing.assert_allclose(getattr(gv, f), getattr(ga, f), atol=1e-12)


def test_from_vectors_rotated_frame_terrain_pixels():
    # A tilted facet: rotate the whole configuration; the local geometry must not change.
    rng = np.random.default_rng(2)
    i, e, psi = rng.uniform(0, 89, (8, 9)), rng.uniform(0, 89, (8, 9)), rng.uniform(0, 180, (8, 9))
    s, v = angles_to_vectors(i, e, psi)
    R = _rot([0.3, -1.0, 0.2], 0.7)
    n = np.broadcast_to(R @ np.array([0, 0, 1.0]), (8, 9, 3))
    g = geometry_from_vectors(n, s @ R.T, v @ R.T)
    ga = geometry_from_angles(i, e, psi)
    assert g.mu0.shape == (8, 9)
    for f in ("mu0", "mu", "g", "psi"):
        np.testing.assert_allclose(getattr(g, f), getattr(ga, f), atol=1e-12)


def test_from_vectors_back_facing_and_degenerate():
    n = np.array([[0, 0, 1.0], [0, 0, 1.0], [0, 0, 0.0]])
    s = np.array([[0, 0.6, -0.8], [0, 0, 1.0], [1.0, 0, 0]])      # sun below the horizon / at zenith
    v = np.array([[0, 0, 1.0], [0.6, 0, 0.8], [0, 1.0, 0]])
    g = geometry_from_vectors(n, s, v)
    assert g.mu0[0] == 0.0 and g.psi[1] == 0.0 and np.all(np.isfinite(g.g))
    assert g.mu0[2] == 0.0 and g.mu[2] == 0.0                     # zero normal: no projected area
