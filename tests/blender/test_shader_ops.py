"""The artist-facing operator: Assign SSMC Material (object and edit mode), with clear errors."""
import bpy  # noqa: I001  (bpy first: bmesh is importable only after it)
import bmesh
import pytest

from ssmc_addon.blender import ops_materials


def _grid_object(name="terrain"):
    bpy.ops.mesh.primitive_grid_add(x_subdivisions=3, y_subdivisions=3, size=2.0)
    ob = bpy.context.active_object
    ob.name = name
    attr = ob.data.attributes.new("ssmc_code", "INT", "FACE")
    attr.data.foreach_set("value", [0] * len(ob.data.polygons))
    return ob


def _first_code():
    from ssmc_addon.core.materials.library import load_library
    return sorted(load_library().codes())[0]


def test_operator_is_undoable_and_registered(registered):
    assert {"REGISTER", "UNDO"} <= set(ops_materials.SSMC_OT_assign_material.bl_options)
    assert hasattr(bpy.types.Scene, "ssmc") and bpy.context.scene.ssmc.shader_method == "svm"
    assert hasattr(bpy.ops.ssmc, "assign_material")


def test_assign_to_object_sets_slots_attribute_and_builds_shader(registered):
    ob = _grid_object()
    code = _first_code()
    assert bpy.ops.ssmc.assign_material(entry=str(code)) == {"FINISHED"}
    mat = bpy.data.materials[f"SSMC_{code}"]
    assert ob.material_slots[0].material is mat and mat.pass_index == code
    vals = [0] * len(ob.data.polygons)
    ob.data.attributes["ssmc_code"].data.foreach_get("value", vals)
    assert set(vals) == {code}
    assert mat.node_tree.nodes.get("SSMC Hapke") is not None
    # twice: same material, no copies
    assert bpy.ops.ssmc.assign_material(entry=str(code)) == {"FINISHED"}
    assert not any(".00" in m.name for m in bpy.data.materials) and len(ob.material_slots) == 1


def test_assign_to_selected_faces_in_edit_mode(registered):
    ob = _grid_object()
    from ssmc_addon.core.materials.library import load_library
    codes = sorted(load_library().codes())
    bpy.ops.ssmc.assign_material(entry=str(codes[0]))
    bpy.ops.object.mode_set(mode="EDIT")
    bm = bmesh.from_edit_mesh(ob.data)
    for f in bm.faces:
        f.select = f.index < 3
    bmesh.update_edit_mesh(ob.data)
    assert bpy.ops.ssmc.assign_material(entry=str(codes[1])) == {"FINISHED"}
    bpy.ops.object.mode_set(mode="OBJECT")
    idx = [p.material_index for p in ob.data.polygons]
    vals = [0] * len(idx)
    ob.data.attributes["ssmc_code"].data.foreach_get("value", vals)
    assert idx[:3] == [1, 1, 1] and set(idx[3:]) == {0}
    assert vals[:3] == [codes[1]] * 3 and set(vals[3:]) == {codes[0]}


def test_bad_library_path_reports_error_and_changes_nothing(registered, tmp_path):
    ob = _grid_object()
    bad = tmp_path / "broken.toml"
    bad.write_text("code = 'x'\n[params\n")
    bpy.context.scene.ssmc.library_paths = str(bad)
    items = [i[0] for i in ops_materials._entry_items(None, bpy.context)]
    assert items == ["-1"]                       # the search list shows the error, not stale entries
    with pytest.raises(RuntimeError, match="broken.toml"):
        bpy.ops.ssmc.assign_material(entry="-1")
    assert len(ob.material_slots) == 0 and not [m for m in bpy.data.materials if m.name.startswith("SSMC_")]
