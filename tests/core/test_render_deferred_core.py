"""core.render.deferred (and core.render.rendermethods.choose_method): method choice, supersampling, per-pixel averaging, the sky factor table, and the
per-sample band arithmetic against core.physics.hapke.evaluate (no bpy)."""
import math

import numpy as np
import pytest

from ssmc_addon.core.render import bandkernel, deferred, rendermethods
from ssmc_addon.core.physics.geometry import geometry_from_vectors
from ssmc_addon.core.physics.hapke import evaluate
from ssmc_addon.core.materials.library import load_library
from ssmc_addon.core.sensing.sensor import preset_specs, to_bandset
from ssmc_addon.errors import SSMCInputError


@pytest.mark.parametrize("method,bounces,expect", [
    ("auto", 0, ("deferred", "deferred: max_bounces 0")),
    ("deferred", 0, ("deferred", "deferred: max_bounces 0 (requested)")),
    ("passes", 0, ("passes", "passes: requested")),
    ("auto", 2, ("passes", "passes: max_bounces 2 needs light transport per band")),
    ("passes", 3, ("passes", "passes: requested")),
])
def test_choose_method(method, bounces, expect):
    assert rendermethods.choose_method({"method": method, "max_bounces": bounces}) == expect


def test_choose_method_sky_view_ao_needs_passes():
    assert rendermethods.choose_method({"method": "auto", "max_bounces": 0, "sky_view": "ao"}) == (
        "passes", "passes: sky_view 'ao' needs Cycles' ambient occlusion")
    with pytest.raises(SSMCInputError) as ei:
        rendermethods.choose_method({"method": "deferred", "max_bounces": 0, "sky_view": "ao"})
    assert ei.value.entry == "[render]" and ei.value.field == "sky_view"


def test_choose_method_refuses_deferred_with_bounces():
    with pytest.raises(SSMCInputError) as ei:
        rendermethods.choose_method({"method": "deferred", "max_bounces": 1}, file="s.toml")
    assert ei.value.entry == "[render]" and ei.value.field == "method" and "max_bounces 1" in ei.value.message


@pytest.mark.parametrize("samples,k", [(1, 1), (2, 2), (4, 2), (5, 3), (9, 3), (16, 4), (17, 5)])
def test_supersample_factor(samples, k):
    assert deferred.supersample_factor(samples) == k and k * k >= samples > (k - 1) ** 2


def _buffers(k=2):
    """2 x 3 pixels of k x k samples: pixel (0, 0) half off terrain, (0, 1) two codes, others code 4."""
    ny, nx = 2 * k, 3 * k
    normal = np.zeros((ny, nx, 3))
    normal[..., 2] = 1.0
    position = np.zeros((ny, nx, 3))
    position[..., 2] = np.arange(nx)[None, :]
    code = np.full((ny, nx), 4)
    alpha = np.ones((ny, nx))
    alpha[:k // 2 or 1, :k] = 0.0
    code[:k // 2 or 1, :k] = -1
    code[:k, k:k + 1] = 7
    sun = np.full((ny, nx), 0.7)
    sun[k:, 2 * k:] = 0.0                       # pixel (1, 2) in shadow
    return deferred.Buffers(normal=normal, position=position, code=code, sun=sun, alpha=alpha, k=k)


def test_pixel_geometry_means_over_terrain_samples():
    b = _buffers(2)
    alpha, normal, position, code = deferred.pixel_geometry(b)
    assert alpha.shape == (2, 3) and alpha[0, 0] == 0.5 and np.all(alpha.ravel()[1:] == 1.0)
    np.testing.assert_allclose(normal[..., 2], 1.0)
    np.testing.assert_allclose(position[0, 0, 2], 0.5)           # mean over the covered samples only
    assert code[0, 1] in (4.0, 7.0) and code[0, 0] == 4.0 and code[1, 2] == 4.0


def _params(code, bands):
    return load_library().get(code).params(bands)


def test_shade_equals_core_per_sample_and_averages_radiance():
    """Each covered sample's radiance is J f S (+ sky q V_d) with f from core.physics.hapke.evaluate; the
    pixel is their sum / k^2 (off-terrain samples add 0); shadowed samples give the sky term only."""
    bands = to_bandset(preset_specs("rgb"))
    b = _buffers(2)
    to_sun = np.array([0.3, -0.4, 0.866])
    to_sun /= np.linalg.norm(to_sun)
    to_view = np.array([0.0, 0.5, 0.866])
    to_view /= np.linalg.norm(to_view)
    params = {4: _params(4, bands), 7: _params(7, bands)}
    J = np.array([1500.0, 1400.0, 1200.0])
    E = np.array([150.0, 100.0, 60.0])
    vd = np.full(b.alpha.shape, 0.8)
    sh = deferred.shade(b, params, bands=bands, direct=J, sky=E, to_sun=to_sun, to_view=to_view, sky_view=vd)
    n = np.array([0.0, 0.0, 1.0])
    g = geometry_from_vectors(n, to_sun, to_view)
    mu = float(to_view[2])
    want = {}
    for c in (4, 7):
        f = np.asarray(evaluate(params[c], g, quantity="brdf").total).reshape(-1)
        q = np.asarray(bandkernel.sky_table(params[c], n_mu=deferred.SKY_QUADRATURE, n_psi=deferred.SKY_QUADRATURE)(np.array([mu]))).reshape(-1)
        want[c] = (J * f * 0.7 + E * q * 0.8, E * q * 0.8)
    np.testing.assert_allclose(sh.radiance[1, 0], want[4][0], rtol=1e-12)
    np.testing.assert_allclose(sh.radiance[0, 0], 0.5 * want[4][0], rtol=1e-12)     # half covered
    np.testing.assert_allclose(sh.radiance[0, 1], 0.5 * want[4][0] + 0.5 * want[7][0], rtol=1e-12)
    np.testing.assert_allclose(sh.radiance[1, 2], want[4][1], rtol=1e-12)             # shadowed: sky only
    assert sh.evaluations == int((b.alpha > 0.5).sum()) * 3


def test_shade_back_facing_and_night_side_give_zero_not_nan():
    bands = to_bandset(preset_specs("rgb"))
    b = _buffers(1)
    b.normal[0, 0] = (0.0, 0.0, -1.0)                 # faces away from sun and viewer
    b.normal[1, 1] = (1.0, 0.0, 0.0)                  # vertical, sun behind it
    sh = deferred.shade(b, {4: _params(4, bands), 7: _params(7, bands)}, bands=bands, direct=[1000.0] * 3,
                        sky=[100.0] * 3, to_sun=np.array([-0.6, 0.0, 0.8]), to_view=np.array([0.0, 0.0, 1.0]))
    assert np.all(np.isfinite(sh.radiance)) and np.all(sh.radiance >= 0.0)
    assert np.all(sh.radiance[1, 1] == 0.0)           # vertical facet seen edge-on from nadir: mu = 0


def test_shade_perspective_uses_the_ray_to_the_camera():
    bands = to_bandset(preset_specs("rgb"))
    b = _buffers(1)
    cam = np.array([10.0, -20.0, 50.0])
    params = {4: _params(4, bands), 7: _params(7, bands)}
    kw = dict(bands=bands, direct=[1000.0] * 3, sky=[0.0] * 3, to_sun=np.array([0.0, 0.0, 1.0]))
    sp = deferred.shade(b, params, camera_location=cam, **kw)
    v = cam - b.position[1, 2]
    so = deferred.shade(b, params, to_view=v / np.linalg.norm(v), **kw)
    np.testing.assert_allclose(sp.radiance[1, 2], so.radiance[1, 2], rtol=1e-12)
    with pytest.raises(SSMCInputError):
        deferred.shade(b, params, **kw)


def test_shade_names_a_code_without_parameters():
    bands = to_bandset(preset_specs("rgb"))
    with pytest.raises(SSMCInputError) as ei:
        deferred.shade(_buffers(1), {4: _params(4, bands)}, bands=bands, direct=[1.0] * 3, sky=[0.0] * 3,
                       to_sun=np.array([0.0, 0.0, 1.0]), to_view=np.array([0.0, 0.0, 1.0]))
    assert ei.value.field == "code" and "7" in ei.value.message


def test_hyperspectral_demo_scene_is_deferred_with_224_bands():
    """scenes/jacksboro_hyperspectral.toml (`./ssmc demo --hyperspectral`): 224 bands, the demo's
    terrain and camera, rendered by the deferred method."""
    from ssmc_addon.cli import cmd_demo
    from ssmc_addon.core.render.scene import load_scene
    sc = load_scene(cmd_demo.HYPERSPECTRAL_SCENE)
    demo = load_scene(cmd_demo.DEMO_SCENE)
    assert len(sc["sensor"]["resolved_bands"]) == 224
    assert sc["terrain"] == demo["terrain"] and sc["camera"] == demo["camera"]
    assert rendermethods.choose_method(sc["render"])[0] == "deferred"


def test_demo_hyperspectral_flag_and_scene_are_exclusive(tmp_path):
    import argparse

    from ssmc_addon.cli import cmd_demo
    ap = argparse.ArgumentParser()
    cmd_demo.add_arguments(ap)
    args = ap.parse_args(["--hyperspectral", "--scene", str(cmd_demo.DEMO_SCENE), "--out", str(tmp_path / "o")])
    with pytest.raises(SSMCInputError) as ei:
        cmd_demo.run(args)
    assert ei.value.field == "--hyperspectral" and not (tmp_path / "o").exists()
