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


def test_render_never_replaces_its_dem(tmp_path):
    """`render` with --out the DEM's folder and [output] exr = "dem.exr" replaced the input dem.tif
    by the radiance COG (dem.tif beside dem.exr): now exit 2 naming both, before rendering."""
    import os
    import subprocess
    import sys
    from pathlib import Path
    root = Path(__file__).resolve().parents[2]
    out = tmp_path / "out"
    out.mkdir()
    for name in ("dem.tif", "classmap.tif"):
        (out / name).write_bytes((root / "scenes" / "jacksboro" / name).read_bytes())
    text = (root / "scenes" / "jacksboro.toml").read_text()
    text = text.replace("jacksboro/dem.tif", "out/dem.tif").replace("jacksboro/classmap.tif", "out/classmap.tif")
    text = text.replace("resolution = [256, 272]", "resolution = [32, 34]")
    (tmp_path / "scene.toml").write_text(text + '\n[output]\nexr = "dem.exr"\n')
    before = (out / "dem.tif").read_bytes()
    env = dict(os.environ, PYTHONNOUSERSITE="1", PYTHONPATH=str(root))
    r = subprocess.run([sys.executable, "-m", "ssmc_addon", "render", str(tmp_path / "scene.toml"), "--out", str(out)],
                       capture_output=True, text=True, env=env, timeout=600)
    assert r.returncode == 2, r.stderr
    assert "[terrain] dem" in r.stderr and "[output] exr" in r.stderr and str(out / "dem.tif") in r.stderr
    assert (out / "dem.tif").read_bytes() == before
    assert sorted(p.name for p in out.iterdir()) == ["classmap.tif", "dem.tif"]
    # another EXR name renders (the check does not refuse what it should not)
    (tmp_path / "scene.toml").write_text(text)
    r = subprocess.run([sys.executable, "-m", "ssmc_addon", "render", str(tmp_path / "scene.toml"), "--out", str(out)],
                       capture_output=True, text=True, env=env, timeout=600)
    assert r.returncode == 0, r.stderr
    assert (out / "dem.tif").read_bytes() == before and (out / "radiance.tif").is_file()
