"""Hardening round 7, items 1-3 in the Blender layer: an operator (or the Blender render pipeline,
blender.render.render_scene_file) given bad input reports an error and leaves nothing half-made in
the .blend (no new objects, meshes, materials, node groups, images) and nothing on disk.

Fixed here (each failed on the main this round started from):
- item 1: the Cycles path of an untiled render with [output] products = ["cog"] on a DEM whose CRS has
  no EPSG code built the terrain and rendered before failing; now refused before any Blender data.
- item 2: "Render SSMC Bands" into an Output folder holding the user's own radiance.exr rendered and
  replaced it; now refused before rendering, the file untouched.
- a bad library path made the entry menu "(library error ...)"; put back to the paths of the library
  loaded before, the menu kept the error (blender.props.library returned its cache without its
  items): Assign SSMC Material had no entry to assign until "Reload Library". Now a failed load
  leaves nothing cached.
Probed and already fine (kept as tests): a bad library entry in the scene's library paths (truncated
TOML, UTF-16, a folder, a missing path) for Assign SSMC Material, Rebuild SSMC Materials, Build
Previews and Render SSMC Bands."""
from __future__ import annotations

import bpy
import pytest

from ssmc_addon.errors import SSMCInputError
from tests.gis30_crs import custom_crs_scene

pytestmark = pytest.mark.blender

KINDS = ("objects", "meshes", "materials", "node_groups", "images", "lights", "cameras", "worlds", "collections")


def counts():
    return {k: len(getattr(bpy.data, k)) for k in KINDS}


def test_cycles_render_cog_only_on_a_crs_without_epsg_builds_nothing(tmp_path):
    from ssmc_addon.blender.render import render_scene_file
    from ssmc_addon.core.render.scene import load_scene
    scene = custom_crs_scene(tmp_path / "s", extra='method = "deferred"\n[output]\nproducts = ["cog"]\n', n=16)
    before = counts()
    with pytest.raises(SSMCInputError) as ei:
        render_scene_file(load_scene(scene), tmp_path / "out")
    assert str(ei.value.file) == str(tmp_path / "s" / "dem.tif") and ei.value.field == "crs"
    assert counts() == before                                       # no terrain, camera, sun, material
    assert not (tmp_path / "out").exists()


@pytest.fixture
def plane_with_ssmc_material(registered):
    bpy.ops.mesh.primitive_plane_add()
    assert bpy.ops.ssmc.assign_material(entry="4") == {"FINISHED"}
    assert bpy.ops.ssmc.setup_sun_camera() == {"FINISHED"}
    st = bpy.context.scene.ssmc_render
    st.resolution = (8, 8)
    st.samples = 1
    return st


def test_render_bands_refuses_a_users_file_in_the_output_folder(tmp_path, plane_with_ssmc_material):
    out = tmp_path / "out"
    out.mkdir()
    (out / "radiance.exr").write_bytes(b"the user's own EXR")
    plane_with_ssmc_material.directory = str(out)
    before = counts()
    with pytest.raises(RuntimeError) as e:
        bpy.ops.ssmc.render_bands()
    assert str(out / "radiance.exr") in str(e.value) and "never replaces" in str(e.value), e.value
    assert counts() == before
    assert sorted(p.name for p in out.iterdir()) == ["radiance.exr"]
    assert (out / "radiance.exr").read_bytes() == b"the user's own EXR"


def test_render_bands_twice_replaces_its_own_outputs(tmp_path, plane_with_ssmc_material):
    out = tmp_path / "out"
    plane_with_ssmc_material.directory = str(out)
    assert bpy.ops.ssmc.render_bands() == {"FINISHED"}
    assert bpy.ops.ssmc.render_bands() == {"FINISHED"}
    assert {"radiance.exr", "render.json"} <= {p.name for p in out.iterdir()}


def test_fixing_the_library_path_brings_the_entries_back(tmp_path, plane_with_ssmc_material):
    from ssmc_addon.blender.ops_materials import _entry_items
    lib, _named = _bad_library(tmp_path, "truncated")
    bpy.context.scene.ssmc.library_paths = str(lib)
    assert [k for k, *_ in _entry_items(None, bpy.context)] == ["-1"]           # the error, as the only item
    bpy.context.scene.ssmc.library_paths = ""                                  # the user removes the bad path
    assert "4" in [k for k, *_ in _entry_items(None, bpy.context)]
    assert bpy.ops.ssmc.assign_material(entry="4") == {"FINISHED"}


def _bad_library(tmp_path, kind):
    from ssmc_addon.core.files.paths import ROOT_DIR
    lib = tmp_path / f"lib_{kind}"
    if kind == "missing":
        return lib, str(lib)
    lib.mkdir()
    src = sorted((ROOT_DIR / "materials_library").glob("00004_*.toml"))[0].read_bytes()
    entry = lib / "09001_x.toml"
    if kind == "truncated":
        entry.write_bytes(src[: len(src) // 2])
    elif kind == "utf16":
        entry.write_bytes(src.decode("utf-8").encode("utf-16"))
    elif kind == "folder":
        entry.mkdir()
    return lib, str(entry)


@pytest.mark.parametrize("kind", ["truncated", "utf16", "folder", "missing"])
@pytest.mark.parametrize("op", ["assign_material", "rebuild_materials", "build_previews", "render_bands"])
def test_operators_report_a_bad_library_entry_and_make_nothing(tmp_path, plane_with_ssmc_material, kind, op):
    lib, named = _bad_library(tmp_path, kind)
    bpy.context.scene.ssmc.library_paths = str(lib)
    plane_with_ssmc_material.directory = str(tmp_path / "out")
    before = counts()
    call = {"assign_material": lambda: bpy.ops.ssmc.assign_material(entry="-1"),
            "rebuild_materials": bpy.ops.ssmc.rebuild_materials,
            "build_previews": bpy.ops.ssmc.build_previews,
            "render_bands": bpy.ops.ssmc.render_bands}[op]
    with pytest.raises(RuntimeError) as e:
        call()
    assert named in str(e.value), e.value
    assert counts() == before
    assert not (tmp_path / "out").exists()
