"""blender.realtime.export_gltf replaced an existing file silently (hardening round 4, item 5):
now an existing .glb is refused unless overwrite=True, before anything is exported."""
import bpy
import pytest

from ssmc_addon.blender import realtime
from ssmc_addon.errors import SSMCInputError


def _plane():
    me = bpy.data.meshes.new("q")
    me.from_pydata([(0, 0, 0), (1, 0, 0), (1, 1, 0), (0, 1, 0)], [], [(0, 1, 2, 3)])
    ob = bpy.data.objects.new("q", me)
    bpy.context.scene.collection.objects.link(ob)
    return ob


def test_export_gltf_refuses_an_existing_file(tmp_path):
    mine = tmp_path / "scene.glb"
    mine.write_bytes(b"the user's own model")
    with pytest.raises(SSMCInputError) as e:
        realtime.export_gltf(mine, [_plane()])
    assert e.value.field == "path" and str(mine) in str(e.value)
    assert mine.read_bytes() == b"the user's own model"
    assert [p.name for p in tmp_path.iterdir()] == ["scene.glb"]


def test_export_gltf_refuses_a_folder_and_replaces_with_overwrite(tmp_path):
    (tmp_path / "d.glb").mkdir()
    with pytest.raises(SSMCInputError) as e:
        realtime.export_gltf(tmp_path / "d.glb", [_plane()], overwrite=True)
    assert e.value.field == "path"
    mine = tmp_path / "scene.glb"
    mine.write_bytes(b"old")
    realtime.export_gltf(mine, [_plane()], overwrite=True)
    assert mine.read_bytes()[:4] == b"glTF"
