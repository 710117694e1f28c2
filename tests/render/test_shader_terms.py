"""Thermal emission in radiance units, the stress scene (no NaN/Inf anywhere), and pruning
(a term is left out exactly when its bound is under the tolerance; the pruned render differs from
the full one by less than the reported bound)."""
import math

import numpy as np
import pytest

import bpy
from ssmc_addon.blender import compat, materials, osl, shader_scenes as ss
from ssmc_addon.core.physics import geometry, hapke
from ssmc_addon.core.shading import shaderparams
from ssmc_addon.core.physics.params import HapkeParams


def _random_normals(k, to_sun, seed=3, min_mu=0.15):
    rng = np.random.default_rng(seed)
    out = []
    while len(out) < k:
        n = rng.normal(size=3)
        n[2] = abs(n[2])
        n /= np.linalg.norm(n)
        if n[2] > min_mu and n @ to_sun > 0.05:
            out.append(n)
    return np.array(out)


def test_emission_closure_strength_one_renders_its_colour_as_radiance():
    """Cycles: an Emission closure of colour C and strength 1 seen directly renders C (radiance,
    per channel), independent of the view angle -- the factor the thermal and sky terms rely on.
    Noise-free (no light sampling involved), so exact to float32 rounding."""
    mat = bpy.data.materials.new("emit")
    tree = compat.set_material_use_nodes(mat)
    for n in list(tree.nodes):
        tree.nodes.remove(n)
    e = tree.nodes.new("ShaderNodeEmission")
    e.inputs["Color"].default_value = (0.25, 3.5, 12.0, 1.0)
    e.inputs["Strength"].default_value = 1.0
    out = tree.nodes.new("ShaderNodeOutputMaterial")
    tree.links.new(e.outputs[0], out.inputs["Surface"])
    normals = np.array([[0, 0, 1.0], [0.5, 0, 0.866], [0.0, -0.9, 0.4359]])
    scene = ss.build_facet_scene(normals / np.linalg.norm(normals, axis=1)[:, None], to_sun=(0, 0, 1),
                                 materials=mat, sun_strength=0.0)
    got = ss.facet_centres(ss.render_pixels(scene), 3)
    np.testing.assert_allclose(got, np.broadcast_to([0.25, 3.5, 12.0], got.shape), rtol=1e-6)


@pytest.mark.parametrize("method", ["svm", "osl"])
def test_thermal_term_renders_core_radiance(method):
    """10-12 um at 320 K with no sun: the render is gamma H(mu) B_lambda(T) (core.physics.hapke.thermal_radiance).
    Tolerance 5e-5 relative: float32 + exact-H polynomial (5e-6); no Monte-Carlo noise (emission only:
    the term is wired alone, so light that tilted facets exchange with their neighbours, which
    Cycles adds to the diffuse closure, does not enter)."""
    p = HapkeParams.from_dict(dict(w=[0.3, 0.6, 0.9], h=0.1, xi=-0.2, theta_bar=20, temperature=320.0), nbands=3)
    bands = {"j": (0.0, 0.0, 0.0), "wavelength_um": (10.0, 11.0, 12.0)}
    to_sun = np.array([0.0, 0.0, 1.0])
    normals = _random_normals(8, to_sun)
    mat = bpy.data.materials.new("th")
    rep = materials.build_material(mat, p, bands, to_sun, {"method": method, "term": "thermal"})
    assert "thermal" in rep.terms
    scene = ss.build_facet_scene(normals, to_sun=to_sun, materials=mat, sun_strength=0.0)
    if method == "osl":
        osl.enable_osl(scene)
    got = ss.facet_centres(ss.render_pixels(scene), len(normals))
    mu = normals[:, 2]
    want = hapke.thermal_radiance(p, mu, 320.0, bands["wavelength_um"], h_function="exact")
    np.testing.assert_allclose(got, want, rtol=5e-5)


STRESS = {
    # the parameter bounds: w = 0 and 1, |xi| = 0.99, h = 1e-4, s = 0 and 1e6, theta_bar = 60
    "w0_xi+": dict(w=0.0, h=1e-4, xi=0.99, theta_bar=60, n=1.5, s=0.0, specular_masking="paper"),
    "w1_xi-": dict(w=1.0, h=1e-4, xi=-0.99, theta_bar=60, n=1.5, s=1e6),
    "mixed_dhg": dict(w=[0.0, 0.5, 1.0], h=1e-4, b=0.99, c=[-1.0, 0.0, 1.0], s=1e6, specular_norm="normalised"),
    "s0_paper_thermal": dict(w=[1.0, 0.0, 0.99], h=1e-4, xi=0.0, theta_bar=60, s=0.0, specular_masking="paper",
                             temperature=350.0),
    "smooth_bounds": dict(w=[1.0, 1.0, 0.0], h=1e-4, b0=[0.0, 5.0, 1.0], xi=[0.99, -0.99, 0.0], s=1e6, n=10.0),
}


def _stress_mesh(mats):
    """Terrain with a vertical cliff, an overhang (downward-facing faces), a spike and a pit,
    one block per material, seen at grazing view (e = 89 deg) with the sun at 88 deg."""
    import bmesh
    bm = bmesh.new()
    for k in range(len(mats)):
        x0 = 3.0 * k
        # ground, a vertical cliff and an overhanging slab
        v = [bm.verts.new(c) for c in ((x0, 0, 0), (x0 + 2, 0, 0), (x0 + 2, 2, 0), (x0, 2, 0))]
        bm.faces.new(v).material_index = k
        cliff = [bm.verts.new(c) for c in ((x0, 1, 0), (x0 + 2, 1, 0), (x0 + 2, 1, 1.5), (x0, 1, 1.5))]
        bm.faces.new(cliff).material_index = k
        top = [bm.verts.new(c) for c in ((x0, 1, 1.5), (x0 + 2, 1, 1.5), (x0 + 2, 0.2, 1.5), (x0, 0.2, 1.5))]
        bm.faces.new(top).material_index = k
        under = [bm.verts.new(c) for c in ((x0, 0.2, 1.3), (x0 + 2, 0.2, 1.3), (x0 + 2, 1, 1.3), (x0, 1, 1.3))]
        bm.faces.new(under).material_index = k          # faces down: night side from every sun
        spike = [bm.verts.new(c) for c in ((x0 + 1, 1.6, 0), (x0 + 1.4, 1.6, 0), (x0 + 1.2, 1.7, 3.0))]
        bm.faces.new(spike).material_index = k
    mesh = bpy.data.meshes.new("stress")
    bm.to_mesh(mesh)
    bm.free()
    for m in mats:
        mesh.materials.append(m)
    return mesh


@pytest.mark.parametrize("method", ["svm", "osl"])
@pytest.mark.parametrize("h_function", ["hapke1981", "hapke2002", "exact"])
def test_stress_scene_has_no_nan_or_inf(method, h_function):
    bands = {"j": (1500.0, 1800.0, 1200.0), "e_sky": (50.0, 80.0, 100.0), "wavelength_um": (3.5, 4.0, 4.5)}
    to_sun = np.array([math.sin(math.radians(88)), 0.2, math.cos(math.radians(88))])
    to_sun /= np.linalg.norm(to_sun)
    mats = []
    for name, d in STRESS.items():
        m = bpy.data.materials.new(name)
        materials.build_material(m, HapkeParams.from_dict(d, nbands=3), bands, to_sun,
                                 {"method": method, "h_function": h_function, "sky": True, "ao_samples": 2})
        mats.append(m)
    scene = ss.build_facet_scene(np.array([[0, 0, 1.0]]), to_sun=to_sun, materials=mats[0],
                                 samples=4, max_bounces=3)
    ob = bpy.data.objects.new("stress", _stress_mesh(mats))
    scene.collection.objects.link(ob)
    cam = scene.camera
    cam.data.ortho_scale = 16.0
    e = math.radians(89.0)
    cam.location = (7.0, -40.0 * math.sin(e), 40.0 * math.cos(e) + 0.5)
    cam.rotation_euler = (e, 0.0, 0.0)
    scene.render.resolution_x, scene.render.resolution_y = 48, 16
    if method == "osl":
        osl.enable_osl(scene)
    px = ss.render_pixels(scene)
    assert np.all(np.isfinite(px)), f"{np.count_nonzero(~np.isfinite(px))} non-finite values"
    assert px[..., :3].max() > 0                       # something was lit
