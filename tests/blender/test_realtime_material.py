"""blender.realtime: the real-time Principled BSDF beside the Cycles material (EEVEE / viewport /
glTF output), idempotent, kept across build_material, and a glTF 2.0 round trip of the example
terrain that re-imports with the same material parameters."""
from pathlib import Path

import bpy
import numpy as np
import pytest

from ssmc_addon.blender import materials, nodebuild, realtime
from ssmc_addon.core.terrain import dem as D
from ssmc_addon.core.materials.library import load_library
from ssmc_addon.core.physics.params import HapkeParams
from ssmc_addon.errors import SSMCInputError

ROOT = Path(__file__).resolve().parents[2]
BANDS = {"j": (1.0, 2.0, 0.5), "wavelength_um": (0.64, 0.55, 0.465)}
LIB = load_library(include_bundled=True, env=False)
# glTF stores floats as float32 and the colour factors as given: a round trip is exact to float32
F32 = 1e-6


def _rt_nodes(mat):
    t = mat.node_tree
    return t.nodes.get(realtime.NODE_RT_BSDF), t.nodes.get(realtime.NODE_RT_OUT)


def test_entry_material_gets_the_realtime_output_idempotently():
    entry = LIB.get(8)
    mat = materials.ensure_ssmc_material(8, entry)
    bsdf, out = _rt_nodes(mat)
    want = realtime.realtime_parameters(entry)
    assert out.target == "EEVEE" and out.is_active_output
    assert tuple(bsdf.inputs["Base Color"].default_value)[:3] == pytest.approx(want["base_color"], abs=F32)
    assert bsdf.inputs["Roughness"].default_value == pytest.approx(want["roughness"], abs=F32)
    assert bsdf.inputs["IOR"].default_value == pytest.approx(1.5, abs=F32)
    assert bsdf.inputs["Specular IOR Level"].default_value == pytest.approx(want["specular_ior_level"], abs=F32)
    assert tuple(mat.diffuse_color)[:3] == pytest.approx(want["base_color"], abs=F32)
    # R, G, B order: cardboard is brownish (red > green > blue)
    r, g, b = want["base_color"]
    assert r > g > b
    sig = nodebuild.tree_signature(mat.node_tree)
    materials.ensure_ssmc_material(8, entry)
    assert nodebuild.tree_signature(mat.node_tree) == sig
    assert len(bpy.data.materials) == 1 and not any(".00" in n.name for n in mat.node_tree.nodes)


def test_build_material_keeps_the_realtime_output_and_targets_cycles():
    mat = materials.ensure_ssmc_material(4, LIB.get(4))
    p = LIB.get(4).params(realtime.core_rt.resolve_bands("rgb"))
    materials.build_material(mat, p, BANDS, (0.3, 0.1, 0.9))
    bsdf, out = _rt_nodes(mat)
    assert bsdf is not None and out.target == "EEVEE" and out.is_active_output
    assert mat.node_tree.nodes[materials.NODE_OUT].target == "CYCLES"
    assert out.inputs["Surface"].links[0].from_node == bsdf
    sig = nodebuild.tree_signature(mat.node_tree)
    materials.build_material(mat, p, BANDS, (0.3, 0.1, 0.9))
    assert nodebuild.tree_signature(mat.node_tree) == sig


def test_swap_for_cycles_is_restored():
    mat = materials.ensure_ssmc_material(4, LIB.get(4))
    materials.build_material(mat, LIB.get(4).params(realtime.core_rt.resolve_bands("rgb")), BANDS, (0, 0, 1))
    with realtime.cycles_renders_realtime(mat):
        assert _rt_nodes(mat)[1].target == "ALL"
        assert mat.node_tree.nodes[materials.NODE_OUT].target == "EEVEE"
    assert _rt_nodes(mat)[1].target == "EEVEE" and mat.node_tree.nodes[materials.NODE_OUT].target == "CYCLES"


class _ThermalOnly:
    code, name = 77, "thermal only"

    def params(self, bands=None):
        raise SSMCInputError("w is given for bands ['TIR10']", field="params.w.bands")


def test_entry_without_visible_bands_gets_no_realtime_output_and_says_why():
    mat = materials.ensure_ssmc_material(77, _ThermalOnly())
    assert _rt_nodes(mat) == (None, None)
    assert "TIR10" in realtime.read_state(mat)["error"]
    with pytest.raises(SSMCInputError):
        realtime.export_gltf(ROOT / "never.glb", [_mesh_with(mat)])
    assert not (ROOT / "never.glb").exists()


def _mesh_with(mat):
    me = bpy.data.meshes.new("q")
    me.from_pydata([(0, 0, 0), (1, 0, 0), (1, 1, 0), (0, 1, 0)], [], [(0, 1, 2, 3)])
    ob = bpy.data.objects.new("q", me)
    bpy.context.scene.collection.objects.link(ob)
    me.materials.append(mat)
    return ob


def test_gltf_export_of_the_example_terrain_reimports_with_the_same_parameters(tmp_path):
    from ssmc_addon.blender import terrain
    dem = D.read_dem(ROOT / "scenes/synthetic/dem.asc")
    cm = D.read_classmap(ROOT / "scenes/synthetic/classmap.asc", dem)
    ob = terrain.build_terrain(dem, cm, target_gsd_m=8.0)
    mats = [s.material for s in ob.material_slots]
    assert len(mats) >= 3
    want = {m.name: realtime.read_state(m) for m in mats}
    path = realtime.export_gltf(tmp_path / "terrain.glb", [ob])
    assert path.stat().st_size > 1000 and [p.name for p in tmp_path.iterdir()] == ["terrain.glb"]
    bpy.ops.wm.read_factory_settings(use_empty=True)
    bpy.ops.import_scene.gltf(filepath=str(path))
    got = {m.name: m for m in bpy.data.materials}
    assert set(want) <= set(got)
    for name, w in want.items():
        bsdf = next(n for n in got[name].node_tree.nodes if n.bl_idname == "ShaderNodeBsdfPrincipled")
        assert tuple(bsdf.inputs["Base Color"].default_value)[:3] == pytest.approx(w["base_color"], abs=F32), name
        assert bsdf.inputs["Roughness"].default_value == pytest.approx(w["roughness"], abs=F32), name
        assert bsdf.inputs["Metallic"].default_value == pytest.approx(0.0, abs=F32), name
        assert bsdf.inputs["IOR"].default_value == pytest.approx(w["ior"], abs=1e-5), name
        assert bsdf.inputs["Specular IOR Level"].default_value == pytest.approx(w["specular_ior_level"], abs=1e-5), name
        assert int(got[name]["ssmc_code"]) == int(name.split("_")[1])     # glTF extras carry the code


def test_gltf_bad_name():
    with pytest.raises(SSMCInputError) as exc:
        realtime.export_gltf("x.obj")
    assert exc.value.field == "path"
