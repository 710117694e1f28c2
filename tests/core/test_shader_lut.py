"""Sensor-view tables (core/shading/shaderlut.py): the parametrisation inverts, the split specular equals
the core, the reported interpolation error bounds the error at random normals, and the tables are
finite at the parameter bounds."""
import math

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from ssmc_addon.core.physics import geometry, hapke
from ssmc_addon.core.shading import shaderlut as SL, shaderparams as SP
from ssmc_addon.core.physics.params import HapkeParams

J = (1.0, 2.0, 0.5)
ROUGH_SPEC = dict(w=[0.7, 0.4, 0.1], h=0.2, xi=0.1, theta_bar=15, n=[1.33, 1.5, 2.0], s=5)


def _setup(d, g_deg=40.0, h_function="exact", bands=None):
    p = HapkeParams.from_dict(d, nbands=3)
    b3 = SP.Bands3.from_any(bands or {"j": J})
    L = np.array([math.sin(math.radians(g_deg)), 0.0, math.cos(math.radians(g_deg))])
    V = np.array([0.0, 0.0, 1.0])
    s = SP.ShaderSettings(h_function=h_function)
    vals = SP.input_values(p, b3, L, s)
    flags, _ = SP.flags_and_pruning(p, b3, vals["sun"], s, vals)
    return p, b3, L, V, vals, flags


@pytest.mark.parametrize("g", [0.0, 1.5, 40.0, 130.0, 179.0])
def test_texel_normals_map_back_to_their_texel_centres(g):
    L = np.array([math.sin(math.radians(g)), 0.0, math.cos(math.radians(g))])
    R = SL.lut_frame(L, [0, 0, 1.0])
    assert np.allclose(R @ R.T, np.eye(3), atol=1e-12) and np.linalg.det(R) > 0.999
    n = SL.lut_normals(16, R)
    uv = SL.lut_uv(n, R)
    u = (np.arange(33) + 0.5) / 33
    v = (np.arange(16) + 0.5) / 16
    assert np.allclose(uv[..., 0], u[None, :], atol=1e-12)
    assert np.allclose(uv[..., 1], v[:, None], atol=1e-12)


def test_half_vector_and_mirror_plane_sit_on_texel_centres():
    # N = A (specular peak) at u = 0.5: a texel-centre column (odd width), so is the plane i = e
    L = np.array([math.sin(0.7), 0.0, math.cos(0.7)])
    R = SL.lut_frame(L, [0, 0, 1.0])
    uv = SL.lut_uv(SL.half_vector(R), R)
    assert uv[0] == pytest.approx(0.5)


def test_specular_split_is_the_core_specular_brdf():
    for d in (ROUGH_SPEC, dict(w=0.5, h=0.1, n=1.6, s=8, specular_norm="normalised"),
              dict(w=0.5, h=0.1, n=1.5, s=2, specular_masking="paper")):
        p = HapkeParams.from_dict(d, nbands=3)
        rng = np.random.default_rng(1)
        gm = geometry.geometry_from_angles(rng.uniform(0, 85, 500), rng.uniform(0, 85, 500), rng.uniform(0, 180, 500))
        R, tan_t, K = SL.specular_split(p, gm)
        got = R * (K * np.exp(-p.s * np.minimum(tan_t, 1e30)))[..., None]
        want = hapke.specular_brdf(p, gm)
        assert np.allclose(got, want, rtol=1e-10, atol=1e-300)


@pytest.mark.parametrize("d", [dict(w=[0.5, 0.9, 0.2], h=0.1, xi=[-0.3, 0.0, 0.3]), ROUGH_SPEC,
                               dict(w=[0.95, 0.5, 0.05], h=0.02, xi=[0.5, -0.5, 0.0], theta_bar=50, s=1, n=1.4)])
def test_reported_error_bounds_the_lookup_error_at_random_normals(d):
    p, b3, L, V, vals, flags = _setup(d)
    b = SL.bake(p, L, V, flags=flags, term="total", h_function="exact", vals=vals, height=256)
    rng = np.random.default_rng(7)
    n = rng.normal(size=(20000, 3))
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    ok = (n @ L >= SL.MU_MIN) & (n @ V >= SL.MU_MIN)
    n = n[ok]
    at = SL.core_values(p, n, L, V, flags=flags, term="total", h_function="exact")
    got = SL.shader_reff(at, b.rgba, SL.lut_uv(n, b.frame), n, b.half, b.s)
    gm = geometry.geometry_from_vectors(n, L, V)
    want = np.pi * (hapke.diffuse_brdf(p, gm, "exact") + hapke.specular_brdf(p, gm))
    rel = np.abs(got - want) / np.maximum(np.abs(want), 1e-30)
    big = np.abs(want) > 1e-5
    # the bound is the maximum over the texel-cell centres, where bilinear error peaks; a 10 %
    # margin covers random points near a cell centre of a cell not on the grid's worst row
    assert np.max(rel[big]) <= 1.1 * b.max_error_rel + 1e-12
    assert b.max_error_rel < 5e-3


def test_error_falls_with_the_square_of_the_texel_size():
    p, b3, L, V, vals, flags = _setup(dict(w=[0.5, 0.9, 0.2], h=0.1, xi=[-0.3, 0.0, 0.3]))
    e = [SL.bake(p, L, V, flags=flags, term="total", h_function="exact", vals=vals, height=h).max_error_rel
         for h in (64, 128, 256)]
    assert e[0] / e[1] > 3.0 and e[1] / e[2] > 3.0      # second order: x4 per halving (bilinear)


def test_thermal_table_is_gamma_h_b():
    p, b3, L, V, vals, flags = _setup(dict(w=[0.3, 0.6, 0.9], h=0.1, temperature=300.0),
                                      bands={"j": J, "wavelength_um": (8.0, 10.0, 12.0)})
    assert flags["THERMAL"]
    b = SL.bake(p, L, V, flags=flags, term="total", h_function="exact", vals=vals, height=64)
    mu = (np.arange(SL.THERMAL_SIZE) + 0.5) / SL.THERMAL_SIZE
    want = hapke.thermal_radiance(p, mu, 300.0, (8.0, 10.0, 12.0))
    assert np.allclose(b.emit[0], want, rtol=2e-6)
    mu_f = np.linspace(SL.MU_MIN, 1.0, 5001)                # linear lookup between the nodes
    got = SL.bilinear(b.emit, np.stack([mu_f, np.full_like(mu_f, 0.5)], axis=-1))
    want = hapke.thermal_radiance(p, mu_f, 300.0, (8.0, 10.0, 12.0))
    err = np.max(np.abs(got / want - 1))
    assert err < 1e-4 and err <= b.max_error_rel + 1e-12     # H(mu) ~ mu ln mu near 0: 3e-5 at mu = cos 88


def test_bake_to_tolerance_picks_the_smallest_table_that_meets_it():
    p, b3, L, V, vals, flags = _setup(ROUGH_SPEC)
    loose = SL.bake_to_tolerance(p, L, V, flags=flags, term="total", h_function="exact", vals=vals, tol=1e-2)
    tight = SL.bake_to_tolerance(p, L, V, flags=flags, term="total", h_function="exact", vals=vals, tol=1e-3)
    assert loose.height <= tight.height and tight.max_error_rel <= 1e-3 and loose.max_error_rel <= 1e-2
    if tight.height > SL.LUT_HEIGHTS[0]:
        smaller = SL.bake(p, L, V, flags=flags, term="total", h_function="exact", vals=vals,
                          height=SL.LUT_HEIGHTS[SL.LUT_HEIGHTS.index(tight.height) - 1])
        assert smaller.max_error_rel > 1e-3


@settings(max_examples=25, deadline=None)
@given(w=st.sampled_from([0.0, 1e-6, 0.5, 1.0]), xi=st.sampled_from([-0.99, 0.0, 0.99]),
       h=st.sampled_from([1e-4, 0.1, 1.0]), s=st.sampled_from([None, 0.0, 1.0, 1e6]),
       tb=st.sampled_from([0.0, 30.0, 60.0]), g=st.sampled_from([0.0, 1.0, 90.0, 179.9]))
def test_tables_are_finite_at_the_parameter_bounds(w, xi, h, s, tb, g):
    d = dict(w=w, xi=xi, h=h, theta_bar=tb)
    if s is not None:
        d.update(s=s, n=1.5)
    p, b3, L, V, vals, flags = _setup(d, g_deg=g)
    b = SL.bake(p, L, V, flags=flags, term="total", h_function="exact", vals=vals, height=32)
    assert np.all(np.isfinite(b.rgba)) and np.all(np.isfinite(b.error_rel))
    assert np.all(b.rgba[..., :3] >= 0)


def test_bad_directions_are_named():
    from ssmc_addon.errors import SSMCInputError
    with pytest.raises(SSMCInputError, match="to_view_world"):
        SL.lut_frame([0, 0, 1], [0, 0, 0])
