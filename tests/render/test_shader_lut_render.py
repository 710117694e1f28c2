"""Method "lut" (sensor-view table, core/shading/shaderlut.py) rendered by Cycles == the physics core.

Same facet scene and geometry set as test_shader_accuracy.py (31 geometries, g = 0, 1.5 deg,
e = 85 deg, psi = 180 deg; 7 materials), camera orthographic looking down, so the view direction
is (0, 0, 1) for every pixel. The next sun direction is a rebake through update_bands.

Tolerance per material: 5e-4 relative (the analytic SVM test's budget: float32 shading and
vertex normals, Smith table) + the table's own interpolation error as the build reports it
(measured against the core at every texel-cell centre with i, e <= 88 deg, <= lut_tol = 1e-3),
+ the same absolute 1e-5 J/pi closure cut-off. A build that falls back to the analytic group must
say why and then meets the SVM tolerance. Pixels: the two centre pixels off the quad's diagonal
(a shadow ray cast from exactly on the shared edge can hit the other triangle: black pixel).
"""
import math

import numpy as np
import pytest

import bpy
from ssmc_addon.blender import lut, materials, nodebuild, shader_scenes as ss
from ssmc_addon.core.physics import geometry, hapke
from ssmc_addon.core.physics.params import HapkeParams
from ssmc_addon.errors import SSMCInputError



def _sibling(name):
    """A sibling test module (pytest runs in importlib mode: tests/ is not on sys.path)."""
    import importlib.util
    import pathlib
    spec = importlib.util.spec_from_file_location(f"_ssmc_sibling_{name}", pathlib.Path(__file__).with_name(f"{name}.py"))
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


_acc, _terms = _sibling("test_shader_accuracy"), _sibling("test_shader_terms")
GEOMS, MATERIALS = _acc.GEOMS, _acc.MATERIALS          # the same geometry set and materials
STRESS, _random_normals, _stress_mesh = _terms.STRESS, _terms._random_normals, _terms._stress_mesh

J = _acc.J                      # W m^-2 um^-1 per channel: the sun render_group lights the facets with
RTOL, ATOL = 5e-4, 1e-5 * J / math.pi
VIEW = (0.0, 0.0, 1.0)


def _variants():
    out = []
    for code, d in MATERIALS.items():
        out.append((code, "total"))
        if code in (4, 6):
            out += [(code, "diffuse"), (code, "specular")]
    return out


@pytest.mark.slow
def test_lut_render_equals_core():
    params = {c: HapkeParams.from_dict(d, nbands=3) for c, d in MATERIALS.items()}
    variants = _variants()
    failures, mats, used = [], {}, set()
    for g, geoms in GEOMS.items():
        ss.clear_facet_scene()
        to_sun = np.array([math.sin(math.radians(g)), 0.0, math.cos(math.radians(g))])
        tol = {}
        for code, term in variants:
            st = {"method": "lut", "h_function": "exact", "term": term}
            m = mats.get((code, term))
            updated = False
            if m is not None and m.get("ssmc_method") == "lut":
                try:        # the render pipeline's per-pass path: rebake, same group and images
                    materials.update_bands(m, params[code], {"j": tuple(J)}, to_sun)
                    err, updated = float(m["ssmc_table"].split("error<=")[1]), True
                except SSMCInputError as exc:       # table cannot meet the tolerance: rebuild
                    assert "lut_tolerance" in str(exc)
            if not updated:
                m = mats.get((code, term)) or bpy.data.materials.new(f"t{code}_{term}")
                rep = materials.build_material(m, params[code], {"j": tuple(J)}, to_sun, st, to_view_world=VIEW)
                mats[(code, term)] = m
                if rep.method == "svm":
                    assert rep.notes and "table method not used" in rep.notes[0]
                err = rep.table_error or 0.0
            used.add(m["ssmc_method"])
            tol[(code, term)] = RTOL + err
        keys, got = _acc.render_group(g, geoms, variants, mats, to_sun, off_diagonal=True)
        for k, ((i, e, p), (code, term)) in enumerate(keys):
            ref = hapke.evaluate(params[code], geometry.geometry_from_angles(i, e, p), h_function="exact",
                                 quantity="radiance", irradiance=J)
            want = {"total": ref.total, "diffuse": ref.diffuse, "specular": ref.specular}[term]
            err = np.abs(got[k] - want)
            if np.any(err > tol[(code, term)] * np.abs(want) + ATOL) or not np.all(np.isfinite(got[k])):
                failures.append(f"g={g} i={i} e={e} psi={p:.2f} material {code} {term}: got {got[k]} want {want}"
                                f" (tolerance {tol[(code, term)]:.2g}, {mats[(code, term)]['ssmc_method']})")
    assert "lut" in used
    assert not failures, f"{len(failures)} mismatches, e.g.\n" + "\n".join(failures[:8])


def test_lut_thermal_renders_core_radiance():
    """Emission only (no sun): gamma H(mu) B_lambda(T) from the 1-D table; tolerance 1e-4
    (table error, reported and < 1e-4 here) + float32."""
    p = HapkeParams.from_dict(dict(w=[0.3, 0.6, 0.9], h=0.1, xi=-0.2, theta_bar=20, temperature=320.0), nbands=3)
    bands = {"j": (0.0, 0.0, 0.0), "wavelength_um": (10.0, 11.0, 12.0)}
    to_sun = np.array([0.0, 0.0, 1.0])
    normals = _random_normals(8, to_sun)
    mat = bpy.data.materials.new("th")
    rep = materials.build_material(mat, p, bands, to_sun, {"method": "lut", "term": "thermal"}, to_view_world=VIEW)
    assert rep.method == "lut" and "thermal" in rep.terms
    scene = ss.build_facet_scene(normals, to_sun=to_sun, materials=mat, sun_strength=0.0)
    got = ss.facet_centres(ss.render_pixels(scene), len(normals))
    want = hapke.thermal_radiance(p, normals[:, 2], 320.0, bands["wavelength_um"], h_function="exact")
    np.testing.assert_allclose(got, want, rtol=1e-4)


def test_lut_build_is_idempotent_and_leaves_no_copies():
    p = HapkeParams.from_dict(dict(w=[0.7, 0.4, 0.1], h=0.2, xi=0.1, theta_bar=15, n=1.5, s=5, temperature=300.0),
                              nbands=3)
    bands = {"j": (1.0, 2.0, 0.5), "wavelength_um": (10.0, 11.0, 12.0)}
    m = bpy.data.materials.new("SSMC_lut")
    r1 = materials.build_material(m, p, bands, (0.3, 0.0, 0.95), {"method": "lut"}, to_view_world=VIEW)
    sig1 = nodebuild.tree_signature(bpy.data.node_groups[r1.group])
    counts = (len(bpy.data.node_groups), len(bpy.data.images))
    r2 = materials.build_material(m, p, bands, (0.3, 0.0, 0.95), {"method": "lut"}, to_view_world=VIEW)
    assert r2.group == r1.group and nodebuild.tree_signature(bpy.data.node_groups[r2.group]) == sig1
    assert (len(bpy.data.node_groups), len(bpy.data.images)) == counts
    assert not any(x.name.endswith(".001") for x in list(bpy.data.node_groups) + list(bpy.data.images))
    assert r1.method == "lut" and r1.table_error <= 1e-3 and r1.node_count <= 16
    img = bpy.data.images[lut.image_name(m, "reff")]
    assert img.packed_file is not None and img.colorspace_settings.name == "Non-Color"
    # switching the material to the analytic group removes its table group and images
    r3 = materials.build_material(m, p, bands, (0.3, 0.0, 0.95), {"method": "svm"})
    assert r3.method == "svm" and bpy.data.node_groups.get(lut.group_name(m)) is None
    assert bpy.data.images.get(lut.image_name(m, "reff")) is None
    materials.build_material(m, p, bands, (0.3, 0.0, 0.95), {"method": "lut"}, to_view_world=VIEW)
    materials.build_material(m, p, bands, (0.3, 0.0, 0.95), {"method": "osl"})
    assert bpy.data.node_groups.get(lut.group_name(m)) is None
    assert not any(i.name.startswith(lut.GROUP_PREFIX) for i in bpy.data.images)


def test_lut_falls_back_to_the_analytic_group_and_says_why():
    p = HapkeParams.from_dict(dict(w=0.5, h=0.1, xi=0.0), nbands=3)
    m = bpy.data.materials.new("fb")
    r = materials.build_material(m, p, {"j": (1.0, 1.0, 1.0)}, (0, 0, 1), {"method": "lut"})
    assert r.method == "svm" and "orthographic" in r.notes[0]
    r = materials.build_material(m, p, {"j": (1.0, 1.0, 1.0), "e_sky": (0.1, 0.1, 0.1)}, (0, 0, 1),
                                 {"method": "lut", "sky": True}, to_view_world=VIEW)
    assert r.method == "lut" and "sky" in r.terms        # the sky term is tabulated too (x AO)
    r = materials.build_material(m, p, {"j": (1.0, 1.0, 1.0)}, (0, 0, 1), {"method": "lut", "lut_tol": 1e-9},
                                 to_view_world=VIEW)
    assert r.method == "svm" and "tolerance" in r.notes[0]
    assert m["ssmc_method"] == "svm"


def test_lut_view_direction_comes_from_an_orthographic_camera_only():
    cam = bpy.data.objects.new("c", bpy.data.cameras.new("c"))
    cam.rotation_euler = (math.radians(30), 0, 0)
    bpy.context.scene.collection.objects.link(cam)
    bpy.context.view_layer.update()
    assert lut.view_direction_of(cam) is None                   # perspective
    cam.data.type = "ORTHO"
    bpy.context.view_layer.update()
    v = np.array(lut.view_direction_of(cam))
    assert np.allclose(v, [0, -math.sin(math.radians(30)), math.cos(math.radians(30))], atol=1e-6)


def test_lut_stress_scene_has_no_nan_or_inf():
    """The stress materials (parameter bounds) forced onto tables (lut_tol 1): cliffs, overhangs,
    grazing view, sun at 88 deg, 3 bounces."""
    bands = {"j": (1500.0, 1800.0, 1200.0), "wavelength_um": (3.5, 4.0, 4.5)}
    to_sun = np.array([math.sin(math.radians(88)), 0.2, math.cos(math.radians(88))])
    to_sun /= np.linalg.norm(to_sun)
    e = math.radians(89.0)
    view = (0.0, -math.sin(e), math.cos(e))
    mats = []
    for name, d in STRESS.items():
        m = bpy.data.materials.new(name)
        r = materials.build_material(m, HapkeParams.from_dict(d, nbands=3), bands, to_sun,
                                     {"method": "lut", "lut_tol": 1.0}, to_view_world=view)
        assert r.method == "lut"
        mats.append(m)
    scene = ss.build_facet_scene(np.array([[0, 0, 1.0]]), to_sun=to_sun, materials=mats[0], samples=4, max_bounces=3)
    ob = bpy.data.objects.new("stress", _stress_mesh(mats))
    scene.collection.objects.link(ob)
    cam = scene.camera
    cam.data.ortho_scale = 16.0
    cam.location = (7.0, -40.0 * math.sin(e), 40.0 * math.cos(e) + 0.5)
    cam.rotation_euler = (e, 0.0, 0.0)
    scene.render.resolution_x, scene.render.resolution_y = 48, 16
    px = ss.render_pixels(scene)
    assert np.all(np.isfinite(px)), f"{np.count_nonzero(~np.isfinite(px))} non-finite values"
    assert px[..., :3].max() > 0
