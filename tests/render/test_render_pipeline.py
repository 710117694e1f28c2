"""blender.render pipeline (band passes, readback, geometry layers) with a TEST-ONLY Diffuse material.

This isolates the render engineer's part from the shader: a white Diffuse BSDF lit by a Sun lamp
of irradiance J (strength x colour) renders exactly J mu0 / pi (notes §1), so each band channel
must equal J_k cos(i) / pi. With a collimated sun (angle 0), black world, no bounces and a flat
plane filling the frame, every sample of every pixel sees the same value: the only error is
float32 rounding (relative 6e-8) plus Cycles' float maths, so 1e-5 relative is a tolerance with
two orders of margin that still catches any channel/pass mix-up (bands differ by > 5%).
"""
import math

import numpy as np
import pytest

import bpy  # pinned (requirements/*.txt): a missing bpy fails, never skips

from ssmc_addon.blender import compat, render, scene_setup  # noqa: E402
from ssmc_addon.core.physics import geometry
from ssmc_addon.core.render import renderplan  # noqa: E402
from ssmc_addon.core.physics.spectral import BandSet  # noqa: E402


def _diffuse_plane(size=20.0, code=5):
    bpy.ops.mesh.primitive_plane_add(size=size)
    ob = bpy.context.active_object
    mat = bpy.data.materials.new(f"SSMC_{code}")
    mat["ssmc_code"] = code
    mat.pass_index = code
    tree = compat.set_material_use_nodes(mat)
    for n in list(tree.nodes):
        if n.type != "OUTPUT_MATERIAL":
            tree.nodes.remove(n)
    out = next(n for n in tree.nodes if n.type == "OUTPUT_MATERIAL")
    d = tree.nodes.new("ShaderNodeBsdfDiffuse")
    d.inputs["Color"].default_value = (1, 1, 1, 1)
    tree.links.new(d.outputs[0], out.inputs["Surface"])
    ob.data.materials.append(mat)
    return ob


def _test_update(scene, job, idx):
    j = renderplan._pad3(job.direct, idx)
    m = max(j)
    sun = bpy.data.objects[scene_setup.SUN_NAME]
    sun.data.color = tuple(x / m for x in j)
    sun.data.energy = m
    return []


@pytest.mark.parametrize("zen,az", [(0.0, 0.0), (30.0, 250.0)])
def test_render_pipeline_bands_and_geometry(zen, az):
    scene = bpy.context.scene
    ob = _diffuse_plane()
    sun_az, sun_el = 135.0, 50.0
    to_sun = geometry.sun_vector(sun_az, sun_el)
    scene_setup.setup_world(scene)
    scene_setup.setup_sun(scene, to_sun)
    cfg = {"samples": 2, "seed": 0, "max_bounces": 0, "threads": 1, "shader_method": "svm"}
    scene_setup.setup_render(scene, cfg, (8, 6))
    cam = {"projection": "orthographic", "view_zenith_deg": zen, "view_azimuth_deg": az, "gsd_m": 0.5,
           "altitude_m": None, "fov_deg": 30.0}
    _c, info = scene_setup.setup_camera(scene, cam, scene_setup.terrain_bounds([ob]), (8, 6))
    bands = BandSet.gaussian([0.45, 0.55, 0.65, 0.85, 1.6], [0.05] * 5)
    J = np.array([1200.0, 1300.0, 1100.0, 900.0, 230.0])
    job = renderplan.BandJob(bands=bands, direct=J, sky=np.zeros(5), to_sun=to_sun, entries={}, settings={})
    r = render.render_bands(scene, job, update_pass=_test_update)
    assert r.radiance.shape == (6, 8, 5)
    assert len(r.passes) == 2                       # ceil(5 / 3)
    expect = J * math.sin(math.radians(sun_el)) / math.pi
    np.testing.assert_allclose(r.radiance, np.broadcast_to(expect, r.radiance.shape), rtol=1e-5)
    assert np.all(r.alpha > 0.999)
    np.testing.assert_array_equal(r.code, 5.0)
    from ssmc_addon.core.files.outputs import geometry_layers
    v = geometry.view_vector(zen, az)
    L = geometry_layers(r.normal, r.position, to_sun, to_view=v, valid=r.alpha > 0.5)
    # flat plane: i = 90 - sun elevation, e = view zenith, g from paper Eq. 1 with psi = az_sun - az_view
    np.testing.assert_allclose(L["geometry.incidence_deg"], 90.0 - sun_el, atol=1e-3)
    np.testing.assert_allclose(L["geometry.emission_deg"], zen, atol=1e-3)
    i, e, dpsi = math.radians(90 - sun_el), math.radians(zen), math.radians(sun_az - az)
    g = math.degrees(math.acos(math.cos(i) * math.cos(e) + math.sin(i) * math.sin(e) * math.cos(dpsi)))
    np.testing.assert_allclose(L["geometry.phase_deg"], g, atol=1e-3)
    np.testing.assert_allclose(r.position[..., 2], 0.0, atol=1e-4)


def test_render_pipeline_setup_is_idempotent():
    scene = bpy.context.scene
    ob = _diffuse_plane()
    for _ in range(2):
        scene_setup.setup_world(scene)
        scene_setup.setup_sun(scene, geometry.sun_vector(10, 40))
        scene_setup.setup_camera(scene, {"projection": "perspective", "view_zenith_deg": 20.0,
                                         "view_azimuth_deg": 0.0, "gsd_m": None, "altitude_m": None,
                                         "fov_deg": 30.0}, scene_setup.terrain_bounds([ob]), (10, 10))
    names = [o.name for o in bpy.data.objects] + [c.name for c in bpy.data.cameras] + \
            [w.name for w in bpy.data.worlds] + [lt.name for lt in bpy.data.lights]
    assert not [n for n in names if ".00" in n], names


def test_render_pipeline_keeps_every_light_sample():
    """Cycles' light_sampling_threshold (0.01 by default) turns radiance under about 1 % of the
    brightest light into noise; a physical band render must keep every sample."""
    scene = bpy.context.scene
    scene_setup.setup_render(scene, {"samples": 1, "seed": 0, "max_bounces": 0, "threads": 1,
                                     "shader_method": "svm"}, (4, 4))
    assert scene.cycles.light_sampling_threshold == 0.0


def test_render_pipeline_progress_lines():
    import io
    scene = bpy.context.scene
    _diffuse_plane()
    to_sun = geometry.sun_vector(180.0, 60.0)
    scene_setup.setup_world(scene)
    scene_setup.setup_sun(scene, to_sun)
    scene_setup.setup_render(scene, {"samples": 1, "seed": 0, "max_bounces": 0, "threads": 1,
                                     "shader_method": "svm"}, (4, 4))
    scene_setup.setup_camera(scene, {"projection": "orthographic", "view_zenith_deg": 0.0, "view_azimuth_deg": 0.0,
                                     "gsd_m": 1.0, "altitude_m": None, "fov_deg": 30.0},
                             scene_setup.terrain_bounds([bpy.data.objects[0]]), (4, 4))
    bands = BandSet.gaussian([0.45, 0.55, 0.65, 0.85], [0.05] * 4)
    job = renderplan.BandJob(bands=bands, direct=np.full(4, 100.0), sky=np.zeros(4), to_sun=to_sun, entries={},
                         settings={})
    seen = []
    out = io.StringIO()
    render.render_bands(scene, job, update_pass=_test_update, stream=out, progress=lambda f, m: seen.append(f))
    lines = out.getvalue().splitlines()
    assert lines[0].startswith("ssmc render: pass 1/2 bands ") and "elapsed" in lines[0] and "remaining" in lines[0]
    assert lines[1].startswith("ssmc render: pass 2/2 bands ")
    assert seen == [0.0, 0.5, 1.0]


def test_band_job_carries_validated_shader_settings():
    """BandJob.settings is a ShaderSettings (a mapping is converted, and validated, once when the
    job is made); the scene's job (job_for) builds one from the [render] section."""
    from types import SimpleNamespace

    from ssmc_addon.core.shading.shaderparams import ShaderSettings
    from ssmc_addon.errors import SSMCInputError
    bands = BandSet.gaussian([0.45, 0.55, 0.65], [0.05] * 3)
    kw = dict(bands=bands, direct=np.ones(3), sky=np.zeros(3), to_sun=np.array([0.0, 0.0, 1.0]), entries={})
    assert renderplan.BandJob(**kw).settings == ShaderSettings()
    job = renderplan.BandJob(**kw, settings={"method": "osl", "prune_tolerance": 0.01})
    assert isinstance(job.settings, ShaderSettings)
    assert (job.settings.method, job.settings.prune_tol) == ("osl", 0.01)
    with pytest.raises(SSMCInputError) as exc:
        renderplan.BandJob(**kw, settings={"h_function": "hapke1999"})
    assert exc.value.field == "h_function"
    cfg = {"render": {"shader_method": "lut", "h_function": "hapke2002", "prune_tolerance": 1e-3,
                      "lut_tolerance": 2e-3}, "sensor": {"temperature_k": 290.0}}
    il = SimpleNamespace(direct=np.ones(3), sky=np.array([0.0, 0.1, 0.0]))
    job = renderplan.job_for(cfg, bands, il, {}, (0.0, 0.0, 1.0))
    # no [render] sky_view: the scene default (core.render.rendermethods.DEFAULT_SKY_VIEW "dem", what every
    # resolved scene carries), not the shader's "ao" (issue #26: one sky_view default)
    assert job.settings == ShaderSettings(method="lut", h_function="hapke2002", prune_tol=1e-3, lut_tol=2e-3,
                                          sky=True, sky_view="dem")
    assert job.temperature_k == 290.0
