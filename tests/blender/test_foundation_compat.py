"""blender.compat on both series (bpy 4.5 LTS and 5.x): each function does its job and touches no
deprecated property (pytest turns the DeprecationWarning 5.x emits into an error here)."""
from __future__ import annotations

import sys
import warnings

import bpy
import pytest

from ssmc_addon.blender import compat


@pytest.fixture(autouse=True)
def _deprecations_are_errors():
    with warnings.catch_warnings():
        warnings.simplefilter("error", DeprecationWarning)
        yield


def test_version_flags_agree_with_bpy():
    assert compat.BLENDER_VERSION == tuple(bpy.app.version)
    assert compat.IS_5X == (bpy.app.version[0] >= 5)
    assert compat.version_at_least(4, 2)
    assert not compat.version_at_least(99)


@pytest.mark.parametrize("kind", ["materials", "worlds"])
def test_set_material_use_nodes_gives_a_tree(kind):
    block = getattr(bpy.data, kind).new("t")
    tree = compat.set_material_use_nodes(block)
    assert tree is not None and tree == block.node_tree
    assert compat.set_material_use_nodes(block) == tree  # idempotent
    assert len(tree.nodes) >= 1


def test_new_group_socket_inputs_outputs_and_ranges():
    ng = bpy.data.node_groups.new("g", "ShaderNodeTree")
    w = compat.new_group_socket(ng, "w", "INPUT", "FLOAT", description="single-scattering albedo",
                                default=0.5, min_value=0.0, max_value=1.0)
    compat.new_group_socket(ng, "Normal", "INPUT", "VECTOR")
    compat.new_group_socket(ng, "BSDF", "OUTPUT", "SHADER")
    compat.new_group_socket(ng, "r", "OUTPUT", "NodeSocketFloat")
    assert w.default_value == pytest.approx(0.5) and w.min_value == 0.0 and w.max_value == 1.0
    assert w.description == "single-scattering albedo"
    assert [s.name for s in compat.group_sockets(ng, "INPUT")] == ["w", "Normal"]
    assert [s.socket_type for s in compat.group_sockets(ng, "OUTPUT")] == ["NodeSocketShader", "NodeSocketFloat"]
    node = bpy.data.materials.new("m")
    tree = compat.set_material_use_nodes(node)
    grp = tree.nodes.new("ShaderNodeGroup")
    grp.node_tree = ng
    assert [s.name for s in grp.inputs] == ["w", "Normal"]
    assert grp.inputs["w"].default_value == pytest.approx(0.5)
    compat.clear_group_interface(ng)
    assert compat.group_sockets(ng, "INPUT") == [] and compat.group_sockets(ng, "OUTPUT") == []


def test_new_group_socket_rejects_bad_arguments():
    ng = bpy.data.node_groups.new("g", "ShaderNodeTree")
    with pytest.raises(ValueError, match="in_out"):
        compat.new_group_socket(ng, "x", "IN", "FLOAT")
    with pytest.raises(ValueError, match="unknown socket type"):
        compat.new_group_socket(ng, "x", "INPUT", "FLAOT")


def test_ensure_oslquery_importable():
    added = compat.ensure_oslquery_importable()
    import oslquery  # noqa: F401
    assert added is None or added in sys.path
    assert compat.ensure_oslquery_importable() is None  # second call: already importable


def test_eevee_engine_id_is_accepted():
    scene = bpy.context.scene
    scene.render.engine = compat.eevee_engine_id()
    assert scene.render.engine == compat.eevee_engine_id()


def test_ensure_compositor_tree_is_idempotent():
    scene = bpy.context.scene
    tree = compat.ensure_compositor_tree(scene, "SSMC Compositor")
    assert tree is not None and tree.bl_idname == "CompositorNodeTree"
    n_groups = len(bpy.data.node_groups)
    assert compat.ensure_compositor_tree(scene, "SSMC Compositor") == tree
    assert len(bpy.data.node_groups) == n_groups
    assert not any(ng.name.endswith(".001") for ng in bpy.data.node_groups)
    assert any(n.bl_idname == "CompositorNodeRLayers" for n in tree.nodes)


def test_file_output_node_multilayer_exr(tmp_path):
    scene = bpy.context.scene
    tree = compat.ensure_compositor_tree(scene)
    node = tree.nodes.new("CompositorNodeOutputFile")
    compat.set_format_multilayer_exr(node.format)
    assert node.format.file_format == "OPEN_EXR_MULTILAYER"
    assert node.format.color_depth == "32"
    compat.file_output_set_path(node, str(tmp_path), "bands")
    compat.file_output_clear_inputs(node)
    s0 = compat.file_output_add_input(node, "B1", "FLOAT")
    s1 = compat.file_output_add_input(node, "B2", "FLOAT")
    assert s0.name == "B1" and s1.name == "B2"
    assert [s.name for s in node.inputs if s.name] == ["B1", "B2"]
    if compat.IS_5X:
        assert node.directory == str(tmp_path) and node.file_name == "bands"
    else:
        assert node.base_path.startswith(str(tmp_path))
    compat.set_format_multilayer_exr(scene.render.image_settings)
    assert scene.render.image_settings.file_format == "OPEN_EXR_MULTILAYER"
