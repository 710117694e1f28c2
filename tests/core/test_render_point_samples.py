"""core.render.deferred.point_samples / pixel_mean: the one public unpacking of the deferred buffers
(issue #26 item 3), checked against values derived by hand on a 2 x 1 pixel image of 2 x 2 point
samples, and the band-from-buffers rungs use it instead of deferred's private helpers."""
from __future__ import annotations

import ast
import math
from pathlib import Path

import numpy as np

from ssmc_addon.core.render.deferred import Buffers, pixel_mean, point_samples

ROOT = Path(__file__).resolve().parents[2]


def _buffers():
    # image 1 row x 2 pixels, k = 2: buffer (2, 4); pixel 0 = columns 0-1, pixel 1 = columns 2-3
    k = 2
    alpha = np.array([[1, 1, 1, 0], [1, 1, 1, 1]], float)
    code = np.array([[3, 3, 4, -1], [3, 5, 4, 4]])
    normal = np.zeros((2, 4, 3))
    normal[..., 2] = 2.0                       # not unit: the unpacking normalises
    normal[0, 1] = (0.0, 3.0, 4.0)              # unit (0, 0.6, 0.8)
    normal[0, 3] = np.nan                       # off terrain
    sun = np.array([[0.5, 0.7, 1.2, 9.0], [0.0, 0.4, 0.6, 0.3]])
    position = np.arange(24, dtype=float).reshape(2, 4, 3)
    sky = np.array([[0.9, np.nan, 0.5, 0.2], [1.5, -0.1, 0.8, 0.7]])
    return Buffers(normal=normal, position=position, code=code, sun=sun, alpha=alpha, k=k), sky


def test_point_samples_pixel_major_by_hand():
    buf, sky = _buffers()
    to_sun = np.array([0.0, 0.6, 0.8]) * 5.0      # normalised inside: (0, 0.6, 0.8)
    ps = point_samples(buf, to_sun, to_view=(0.0, 0.0, 1.0), sky_view=sky)
    # pixel-major: pixel 0's samples (0,0) (0,1) (1,0) (1,1), then pixel 1's (0,2) (0,3) (1,2) (1,3)
    assert ps.cov.tolist() == [True, True, True, True, True, False, True, True]
    assert ps.code.tolist() == [3, 3, 3, 5, 4, -1, 4, 4]
    expect_n = np.array([[0, 0, 1], [0, 0.6, 0.8], [0, 0, 1], [0, 0, 1], [0, 0, 1], [0, 0, 1], [0, 0, 1],
                         [0, 0, 1]])
    np.testing.assert_allclose(ps.normal, expect_n, rtol=0, atol=1e-15)
    mu0 = np.array([0.8, 1.0, 0.8, 0.8, 0.8, 0.8, 0.8, 0.8])
    np.testing.assert_allclose(ps.mu0, mu0, rtol=0, atol=1e-15)
    # vis = clip(S / mu0, 0, 1); 0 off terrain (the 9.0 there is ignored)
    s = np.array([0.5, 0.7, 0.0, 0.4, 1.2, 0.0, 0.6, 0.3])
    np.testing.assert_allclose(ps.sun, s, rtol=0, atol=0)
    np.testing.assert_allclose(ps.vis, [0.625, 0.7, 0.0, 0.5, 1.0, 0.0, 0.75, 0.375], rtol=0, atol=1e-15)
    # V_d clipped to [0, 1], NaN -> 1, 1 off terrain
    np.testing.assert_allclose(ps.sky_view, [0.9, 1.0, 1.0, 0.0, 0.5, 1.0, 0.8, 0.7], rtol=0, atol=0)
    assert ps.to_view.tolist() == [0.0, 0.0, 1.0]


def test_point_samples_perspective_and_without_sun():
    buf, _sky = _buffers()
    cam = np.array([0.0, 0.0, 100.0])
    ps = point_samples(buf, camera_location=cam)
    assert ps.mu0 is None and ps.vis is None and np.all(ps.sky_view == 1.0)
    p = buf.position[0, 1]                      # pixel-major index 1 = buffer (0, 1)
    np.testing.assert_allclose(ps.to_view[1], (cam - p) / np.linalg.norm(cam - p), rtol=1e-15)
    np.testing.assert_allclose(ps.to_view[5], cam / np.linalg.norm(cam), rtol=1e-15)   # off terrain: position 0
    assert point_samples(buf).to_view is None
    # rows: pixel rows r0:r1 of the image (here the only row)
    assert point_samples(buf, rows=(0, 1)).code.tolist() == point_samples(buf).code.tolist()


def test_pixel_mean_is_the_per_pixel_mean():
    buf, _sky = _buffers()
    per = np.arange(8, dtype=float)             # pixel-major: pixel 0 = 0..3, pixel 1 = 4..7
    np.testing.assert_allclose(pixel_mean(per, buf.shape, buf.k), [[1.5, 5.5]], rtol=0, atol=0)
    per2 = np.stack([per, 10 * per], axis=-1)
    np.testing.assert_allclose(pixel_mean(per2, buf.shape, buf.k), [[[1.5, 15.0], [5.5, 55.0]]], rtol=0, atol=0)


def test_the_lambertian_rung_by_hand():
    """core.render.pareto.lambert_shade on the buffers above: L = (A/pi)(J S + E_sky V_d) per covered sample
    facing the sensor, averaged over the pixel's 4 samples (off-terrain samples and samples facing
    away add 0). The sensor is low in the south, (0, -1, 0.1): the +Z normals see it (n.v = 0.1),
    the (0, 0.6, 0.8) normal of sample (0, 1) faces away (n.v = -0.52)."""
    from ssmc_addon.core.render.pareto import lambert_shade
    buf, sky = _buffers()
    alb = {3: [0.2], 4: [0.4], 5: [0.1]}
    got = lambert_shade(buf, alb, direct=[1000.0], sky=[100.0], sky_view=sky, to_view=(0.0, -1.0, 0.1))
    a = [0.2, 0.0, 0.2, 0.1]                  # sample 1 faces away: it adds 0
    s = [0.5, 0.7, 0.0, 0.4]
    v = [0.9, 1.0, 1.0, 0.0]
    p0 = sum(a[i] / math.pi * (1000 * s[i] + 100 * v[i]) for i in range(4)) / 4
    p1 = (0.4 / math.pi * (1000 * 1.2 + 100 * 0.5) + 0.4 / math.pi * (1000 * 0.6 + 100 * 0.8)
          + 0.4 / math.pi * (1000 * 0.3 + 100 * 0.7)) / 4
    np.testing.assert_allclose(got[0, :, 0], [p0, p1], rtol=1e-14)


def test_the_rungs_do_not_import_deferreds_private_helpers():
    found = []
    for f in sorted((ROOT / "ssmc_addon").rglob("*.py")):
        if f.name == "deferred.py" and f.parent.name == "core":
            continue
        for node in ast.walk(ast.parse(f.read_text())):
            if isinstance(node, ast.ImportFrom) and (node.module or "").endswith("deferred"):
                found += [f"{f.relative_to(ROOT)}: {a.name}" for a in node.names if a.name.startswith("_")]
    assert not found, found
