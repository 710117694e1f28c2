"""blender.deferred.point_sampling's `jitter` (issue #27 round 7, the aliasing measurement of
benchmarks/bench_accuracy_rate.py --aliasing): the jittered points lie inside their own buffer pixels,
spread as a uniform draw there, carry their own position and SSMC code (read from AOVs: Cycles writes
its Position and Material Index passes at sample 0 only), repeat exactly from the scene's seed, and the
scene's settings come back afterwards; without `jitter` the points are the buffer pixels' centres.

Scene: tools/make_heldout_scene.py seed 2774 (disjoint from the benchmark's and the other tests'),
12 x 12 px at 1 m GSD on 0.5 m posts, a nadir orthographic view: a point sample's world x, y (m) is
its ray's, so the buffer pixel a point belongs to is known exactly (side 1/k m)."""
import sys

import numpy as np
import pytest

import bpy  # pinned (requirements/*.txt): a missing bpy fails, never skips

from ssmc_addon.blender import deferred as bdeferred  # noqa: E402
from ssmc_addon.core.files.paths import ROOT_DIR  # noqa: E402
from tests.render.test_accuracy_render import own_mesh_scene  # noqa: E402

sys.path.insert(0, str(ROOT_DIR / "tools"))
from make_heldout_scene import make_scene  # noqa: E402

K = 2
HALF_M = 0.5 / K          # half a buffer pixel (m) at 1 m GSD


def test_jittered_points_inside_their_buffer_pixels(tmp_path):
    scene = make_scene(tmp_path / "s", seed=2774, px=12, relief_deg=40.0, sun_elevation_deg=40.0,
                       view_zenith_deg=0.0, codes=(11, 10))
    _prep, bs, info, job = own_mesh_scene(scene)
    assert info["projection"] == "orthographic"
    cy = bs.cycles
    before = (cy.samples, cy.pixel_filter_type, cy.filter_width, cy.use_sample_subset, cy.sample_offset,
              len(bs.view_layers[0].aovs), len(bpy.data.materials))
    c = bdeferred.render_buffers(bs, K, sun_name=job.sun_name)
    j = bdeferred.render_buffers(bs, K, sun_name=job.sun_name, jitter=1.0)
    j2 = bdeferred.render_buffers(bs, K, sun_name=job.sun_name, jitter=1.0)
    assert (cy.samples, cy.pixel_filter_type, cy.filter_width, cy.use_sample_subset, cy.sample_offset,
            len(bs.view_layers[0].aovs), len(bpy.data.materials)) == before
    cov = (c.alpha > 0.5) & (j.alpha > 0.5)
    assert cov.mean() > 0.9
    # the centre grid: neighbouring points exactly one buffer pixel (1/K m) apart in x and in y
    np.testing.assert_allclose(np.diff(c.position[..., 0], axis=1)[cov[:, 1:] & cov[:, :-1]], 2 * HALF_M, atol=1e-4)
    np.testing.assert_allclose(np.diff(c.position[..., 1], axis=0)[cov[1:] & cov[:-1]], -2 * HALF_M, atol=1e-4)
    # jittered: inside the buffer pixel around its centre (|offset| <= half a buffer pixel per axis) ...
    d = (j.position - c.position)[cov][:, :2]
    assert np.abs(d).max() <= HALF_M + 1e-4
    # ... and drawn uniformly there: E|offset| = HALF_M / 2 per axis, sd of |offset| HALF_M / sqrt(12);
    # within 5 standard errors of the mean over the n points (the points are not independent but
    # stratified across pixels, which only narrows the spread of the mean)
    n = d.shape[0]
    tol = 5.0 * HALF_M / np.sqrt(12.0) / np.sqrt(n)
    assert np.all(np.abs(np.abs(d).mean(axis=0) - HALF_M / 2) <= tol), (np.abs(d).mean(axis=0), tol)
    # a jittered point's own code: one of the scene's, and the centre grid's wherever the nine
    # centre points around it (1 buffer pixel each way) all have one code
    assert set(np.unique(j.code[cov])) <= {10, 11}
    cc = c.code
    same = np.zeros(cc.shape, bool)
    same[1:-1, 1:-1] = np.all([cc[1 + a:cc.shape[0] - 1 + a, 1 + b:cc.shape[1] - 1 + b] == cc[1:-1, 1:-1]
                               for a in (-1, 0, 1) for b in (-1, 0, 1)], axis=0)
    assert np.array_equal(j.code[same & cov], cc[same & cov])
    # its own normal (unit) and sun factor (0..1), and the same points again from the scene's seed
    assert np.allclose(np.linalg.norm(j.normal[cov], axis=-1), 1.0, atol=1e-3)
    assert np.all((j.sun[cov] >= 0.0) & (j.sun[cov] <= 1.0 + 1e-6))
    for a, b in ((j.position, j2.position), (j.normal, j2.normal), (j.sun, j2.sun), (j.code, j2.code)):
        assert np.array_equal(a, b)


def test_point_jitter_width_checked():
    bpy.ops.wm.read_factory_settings(use_empty=True)
    for bad in (0.0, -0.5, 1.5):
        with pytest.raises(ValueError, match="jitter"):
            bdeferred.point_sampling(bpy.context.scene, 2, bad)
