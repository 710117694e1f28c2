"""Interpolation error of the tables baked into the shaders, measured against the core.

Exact H in the shader = H_2002(mu, w) x bilinear(ratio table 64 x 64 on (sqrt(mu), gamma)).
Stated bound (docs/shaders.md): 2e-5 relative over mu, w in [0, 1] (measured max 1.45e-5 on 200k
random points biased to the edges + the w = 1 and mu = 0 edges); the core's exact H itself is good
to 1e-7, so the comparison resolves it.
"""
import numpy as np

from ssmc_addon.core.physics import hapke, hfunc
from ssmc_addon.core.shading import shadertables

H_TABLE_BOUND = 2e-5


def test_exact_h_table_interpolation_error_is_under_stated_bound():
    rng = np.random.default_rng(0)
    mu = np.concatenate([rng.random(200000) ** 2, np.linspace(0, 1, 2001), np.zeros(101), np.ones(101)])
    w = np.concatenate([1 - rng.random(200000) ** 2, np.ones(2001), np.linspace(0, 1, 101), np.linspace(0, 1, 101)])
    err = np.abs(shadertables.exact_h_shader(mu, w) / hfunc.H(mu, w, "exact") - 1)
    assert err.max() < H_TABLE_BOUND
    # and the table is not trivially exact: the approximation it corrects is off by up to ~1 %
    assert np.abs(hfunc.H(mu, w, "hapke2002") / hfunc.H(mu, w, "exact") - 1).max() > 5e-3


def test_exact_h_table_hits_grid_nodes_exactly():
    q = shadertables.h_ratio_table()
    n = q.shape[0]
    k = np.arange(n) / (n - 1)
    got = shadertables.htable_numpy(k, np.broadcast_to(k[:, None], (n, 1)))[:, 0]
    np.testing.assert_allclose(got, np.diag(q), rtol=1e-14)


def test_smith_table_matches_core_masking():
    b = np.concatenate([np.geomspace(1e-4, 1e3, 5000), [0.0]])
    got = shadertables.smithf_numpy(b / (1 + b))
    want = hapke._smith_F(b)
    assert np.max(np.abs(got - want)) < 2e-4 * (2 / np.pi)


def test_exact_h_polynomial_used_by_the_shaders_is_under_its_bound():
    """The shaders' exact H = H_2002 x degree-8 polynomial in sqrt(mu) per band; bound 5e-6."""
    mu = np.concatenate([np.linspace(0, 1, 4001), np.random.default_rng(1).random(4000) ** 4])
    worst = 0.0
    for w in np.concatenate([np.linspace(0, 0.99, 34), [0.995, 0.999, 1.0]]):
        got = shadertables.exact_h_poly(mu, w)
        worst = max(worst, float(np.max(np.abs(got / hfunc.H(mu, w, "exact") - 1))))
    assert worst < shadertables.HPOLY_BOUND
    # float32 Horner (as Cycles evaluates it) stays within the bound too
    c = shadertables.h_ratio_poly([1.0])[:, 0].astype(np.float32)
    t = np.sqrt(mu).astype(np.float32)
    q = np.zeros_like(t)
    for ck in c[::-1]:
        q = q * t + ck
    ref = hfunc.H(mu, 1.0, "exact") / hfunc.H(mu, 1.0, "hapke2002")
    assert np.max(np.abs(q / ref - 1)) < shadertables.HPOLY_BOUND
