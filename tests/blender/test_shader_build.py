"""Building SSMC materials: idempotent (identical tree, no .001 copies), named and tagged per the
contract, bad input rejected before anything is made, cheap band updates."""
import bpy
import numpy as np
import pytest

from ssmc_addon.blender import materials, nodebuild
from ssmc_addon.core.shading import shaderparams
from ssmc_addon.core.physics.params import HapkeParams
from ssmc_addon.errors import SSMCInputError

P_FULL = dict(w=[0.7, 0.4, 0.1], h=0.2, xi=0.1, theta_bar=15, n=[1.33, 1.5, 2.0], s=5, temperature=300)
BANDS = {"j": (1.0, 2.0, 0.5), "wavelength_um": (10.0, 11.0, 12.0)}


def params(**kw):
    d = dict(P_FULL)
    d.update(kw)
    return HapkeParams.from_dict(d, nbands=3)


def _all_names():
    return [x.name for coll in (bpy.data.materials, bpy.data.node_groups, bpy.data.images, bpy.data.texts)
            for x in coll]


@pytest.mark.parametrize("method", ["svm", "osl"])
@pytest.mark.parametrize("h_function", ["hapke1981", "exact"])
def test_build_twice_gives_identical_tree_and_no_copies(method, h_function):
    mat = materials.ensure_ssmc_material(12)
    s = {"method": method, "h_function": h_function}
    materials.build_material(mat, params(), BANDS, (0.3, 0.1, 0.9), s)
    sig1 = nodebuild.tree_signature(mat.node_tree)
    groups1 = [nodebuild.tree_signature(g) for g in bpy.data.node_groups]
    names1 = sorted(_all_names())
    materials.build_material(mat, params(), BANDS, (0.3, 0.1, 0.9), s)
    assert nodebuild.tree_signature(mat.node_tree) == sig1
    assert [nodebuild.tree_signature(g) for g in bpy.data.node_groups] == groups1
    assert sorted(_all_names()) == names1
    assert not any(".00" in n for n in _all_names())


def test_switching_method_and_terms_rebuilds_in_place():
    mat = materials.ensure_ssmc_material(5)
    for method, hf in (("svm", "exact"), ("osl", "hapke2002"), ("svm", "hapke1981"), ("svm", "exact")):
        materials.build_material(mat, params(), BANDS, (0, 0, 1), {"method": method, "h_function": hf})
    names = _all_names()
    assert not any(".00" in n for n in names)
    assert len(bpy.data.node_groups) == 1 and mat.node_tree.nodes.get("SSMC Hapke") is not None
    assert mat.node_tree.nodes.get("SSMC OSL") is None


def test_material_contract_name_code_pass_index():
    mat = materials.ensure_ssmc_material(42)
    assert mat.name == "SSMC_42" and mat["ssmc_code"] == 42 and mat.pass_index == 42
    assert materials.ensure_ssmc_material("42") is mat
    with pytest.raises(SSMCInputError, match="code"):
        materials.ensure_ssmc_material("granite")
    with pytest.raises(SSMCInputError, match="code"):
        materials.ensure_ssmc_material(-1)


def test_one_group_per_distinct_configuration_of_the_materials_used():
    # three materials, two term configurations -> two groups; numbers live on the group nodes
    for code, p in ((1, params()), (2, params(w=[0.1, 0.2, 0.3], xi=-0.4)), (3, params(theta_bar=0))):
        materials.build_material(materials.ensure_ssmc_material(code), p, BANDS, (0, 0, 1))
    names = sorted(g.name for g in bpy.data.node_groups)
    assert len(names) == 2, names
    g1 = bpy.data.materials["SSMC_1"].node_tree.nodes["SSMC Hapke"]
    g2 = bpy.data.materials["SSMC_2"].node_tree.nodes["SSMC Hapke"]
    assert g1.node_tree is g2.node_tree
    assert tuple(g2.inputs["w"].default_value) != tuple(g1.inputs["w"].default_value)
    # switching material 3 to the shared configuration removes its now-unused group
    materials.build_material(materials.ensure_ssmc_material(3), params(), BANDS, (0, 0, 1))
    assert len(bpy.data.node_groups) == 1


@pytest.mark.parametrize("bad, field", [
    ({"settings": {"method": "cuda"}}, "shader_method"),
    ({"settings": {"h_function": "exactish"}}, "h_function"),
    ({"settings": {"prune_tol": -1.0}}, "prune_tolerance"),
    ({"settings": {"method": "lut", "lut_tol": 0.0}}, "lut_tolerance"),
    ({"settings": {"method": "lut"}, "view": (0.0, 0.0, 0.0)}, "to_view_world"),
    ({"bands": {"j": (1.0, 2.0)}}, "j"),
    ({"bands": {"wavelength_um": (1, 2, 3)}}, "j"),
    ({"sun": (0.0, 0.0, 0.0)}, "to_sun_world"),
    ({"params": "two bands"}, "w"),
])
def test_bad_input_is_rejected_before_anything_is_made(bad, field):
    mat = materials.ensure_ssmc_material(9)
    before = nodebuild.tree_signature(mat.node_tree)
    p = params()
    if bad.get("params") == "two bands":
        p = HapkeParams.from_dict(dict(w=[0.5, 0.6], h=0.1))
    with pytest.raises(SSMCInputError) as ei:
        materials.build_material(mat, p, bad.get("bands", BANDS), bad.get("sun", (0, 0, 1)),
                                 bad.get("settings"), to_view_world=bad.get("view"))
    assert ei.value.field == field
    assert nodebuild.tree_signature(mat.node_tree) == before
    assert len(bpy.data.node_groups) == 0


def test_update_bands_changes_only_values():
    mat = materials.ensure_ssmc_material(8)
    materials.build_material(mat, params(), BANDS, (0, 0, 1))
    group = mat.node_tree.nodes["SSMC Hapke"].node_tree
    sig_group = nodebuild.tree_signature(group)
    links = len(mat.node_tree.links)
    p2 = params(w=[0.2, 0.3, 0.4])
    materials.update_bands(mat, p2, dict(BANDS, wavelength_um=(8.0, 9.0, 10.0)))
    node = mat.node_tree.nodes["SSMC Hapke"]
    np.testing.assert_allclose(tuple(node.inputs["w"].default_value), (0.2, 0.3, 0.4), rtol=1e-6)
    assert nodebuild.tree_signature(group) == sig_group and len(mat.node_tree.links) == links
    # a material built without thermal emission cannot silently render a thermal band
    mat2 = materials.ensure_ssmc_material(10)
    materials.build_material(mat2, params(temperature=None), BANDS, (0, 0, 1))
    with pytest.raises(SSMCInputError, match="thermal"):
        materials.update_bands(mat2, params(), BANDS)


def test_sun_lamp_colour_strength():
    col, strength = shaderparams.sun_lamp_color_strength({"j": (1.0, 2.0, 0.5)})
    assert strength == 2.0 and col == (0.5, 1.0, 0.25)


def test_smith_table_survives_save_and_reload(tmp_path):
    """The Smith-masking table is an image: its pixels must be packed into the .blend, or a
    reopened file would render the specular term with F = 0 (silently wrong)."""
    mat = materials.ensure_ssmc_material(4)
    mat.use_fake_user = True          # unassigned materials are not saved otherwise
    materials.build_material(mat, params(), BANDS, (0.3, 0.1, 0.9))      # Smith masking (default)
    img = bpy.data.images[materials.SMITH_IMAGE]
    before = np.empty(len(img.pixels), np.float32)
    img.pixels.foreach_get(before)
    assert before.max() > 0.6
    path = str(tmp_path / "saved.blend")
    bpy.ops.wm.save_as_mainfile(filepath=path)
    bpy.ops.wm.read_factory_settings(use_empty=True)
    bpy.ops.wm.open_mainfile(filepath=path)
    img = bpy.data.images[materials.SMITH_IMAGE]
    after = np.empty(len(img.pixels), np.float32)
    img.pixels.foreach_get(after)
    np.testing.assert_array_equal(after, before)
    # rebuilding the reopened material changes nothing and makes no copies
    mat = bpy.data.materials["SSMC_4"]
    sig = nodebuild.tree_signature(mat.node_tree.nodes["SSMC Hapke"].node_tree)
    materials.build_material(mat, params(), BANDS, (0.3, 0.1, 0.9))
    assert nodebuild.tree_signature(mat.node_tree.nodes["SSMC Hapke"].node_tree) == sig
    assert not any(".00" in x.name for x in list(bpy.data.images) + list(bpy.data.node_groups))


def test_build_state_is_versioned_json_read_back_by_update_bands():
    """The build state is a small JSON string {"version": 1, "flags", "settings"} (parsed, never
    evaluated); update_bands reads it back."""
    import json
    mat = materials.ensure_ssmc_material(14)
    materials.build_material(mat, params(), BANDS, (0, 0, 1), {"method": "svm", "h_function": "hapke2002",
                                                              "prune_tol": 1e-4})
    state = json.loads(mat[materials.STATE_KEY])
    assert state["version"] == materials.STATE_VERSION == 1
    assert state["settings"]["h_function"] == "hapke2002" and state["settings"]["prune_tol"] == 1e-4
    assert state["flags"]["H"] == "hapke2002" and state["flags"]["THERMAL"] is True
    assert "ssmc_flags" not in mat and "ssmc_settings" not in mat
    flags, settings = materials.read_state(mat)
    assert settings == shaderparams.ShaderSettings(h_function="hapke2002", prune_tol=1e-4)
    assert flags == state["flags"]
    materials.update_bands(mat, params(w=[0.2, 0.3, 0.4]), BANDS)
    np.testing.assert_allclose(tuple(mat.node_tree.nodes["SSMC Hapke"].inputs["w"].default_value),
                               (0.2, 0.3, 0.4), rtol=1e-6)


@pytest.mark.parametrize("state, words", [
    ('{"version": 2, "flags": {}, "settings": {}}', "version 2"),
    ("not json", "not valid JSON"),
    ('{"version": 1, "flags": {}, "settings": {"colour": 1}}', "unknown settings"),
    ('{"version": 1, "flags": {}, "settings": {"method": "bogus"}}', "invalid settings"),
])
def test_unknown_build_state_asks_for_a_rebuild_which_works(state, words):
    mat = materials.ensure_ssmc_material(15)
    materials.build_material(mat, params(), BANDS, (0, 0, 1))
    sig = nodebuild.tree_signature(mat.node_tree)
    mat[materials.STATE_KEY] = state
    with pytest.raises(SSMCInputError, match=words) as exc:
        materials.update_bands(mat, params(), BANDS)
    assert exc.value.field == "ssmc_state" and "build_material again" in exc.value.message
    materials.build_material(mat, params(), BANDS, (0, 0, 1))     # the clean rebuild
    assert nodebuild.tree_signature(mat.node_tree) == sig
    materials.read_state(mat)


def test_material_from_an_earlier_release_is_rebuilt_not_parsed():
    """A .blend saved by the previous release holds the state as Python repr (ssmc_flags,
    ssmc_settings). It is never parsed: update_bands asks for a rebuild (the render rebuilds,
    blender.render.update_materials_for_pass), and building replaces it with the JSON state and
    gives the same tree as a fresh material."""
    mat = materials.ensure_ssmc_material(16)
    materials.build_material(mat, params(), BANDS, (0, 0, 1))
    fresh = nodebuild.tree_signature(mat.node_tree)
    flags, settings = materials.read_state(mat)
    del mat[materials.STATE_KEY]
    import dataclasses
    mat["ssmc_flags"] = repr(sorted(flags.items()))                       # what 0.x wrote
    mat["ssmc_settings"] = repr(sorted(dataclasses.asdict(settings).items()))
    with pytest.raises(SSMCInputError, match="earlier release") as exc:
        materials.update_bands(mat, params(), BANDS)
    assert exc.value.field == "ssmc_state" and exc.value.entry == mat.name
    materials.build_material(mat, params(), BANDS, (0, 0, 1))
    assert nodebuild.tree_signature(mat.node_tree) == fresh
    assert "ssmc_flags" not in mat and "ssmc_settings" not in mat
    assert materials.read_state(mat) == (flags, settings)
