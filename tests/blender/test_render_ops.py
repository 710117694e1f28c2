"""ops_render: the SSMC sidebar panel, Set Up Sun & Camera, Render SSMC Bands (error reports)."""
import math

import pytest

import bpy  # pinned (requirements/*.txt): a missing bpy fails, never skips


def _ssmc_plane(code=4):
    bpy.ops.mesh.primitive_plane_add(size=50)
    ob = bpy.context.active_object
    mat = bpy.data.materials.new(f"SSMC_{code}")
    mat["ssmc_code"] = code
    mat.pass_index = code
    ob.data.materials.append(mat)
    return ob


def test_render_ops_registered(registered):
    assert hasattr(bpy.types.Scene, "ssmc_render")
    assert hasattr(bpy.types, "VIEW3D_PT_ssmc_render")
    assert bpy.types.VIEW3D_PT_ssmc_render.bl_category == "SSMC"
    st = bpy.context.scene.ssmc_render
    assert st.preset == "multispectral" and tuple(st.resolution) == (256, 256)


def test_render_ops_setup_sun_camera(registered):
    _ssmc_plane()
    st = bpy.context.scene.ssmc_render
    st.sun_azimuth_deg, st.sun_elevation_deg = 90.0, 30.0
    st.resolution = (20, 10)
    assert bpy.ops.ssmc.setup_sun_camera() == {"FINISHED"}
    sun = bpy.data.objects["SSMC Sun"]
    z = sun.matrix_world.col[2]
    assert math.degrees(math.asin(z[2])) == pytest.approx(30.0, abs=1e-4)      # elevation
    assert math.degrees(math.atan2(z[0], z[1])) == pytest.approx(90.0, abs=1e-4)  # azimuth: east
    assert bpy.context.scene.camera.name == "SSMC Camera"
    assert bpy.ops.ssmc.setup_sun_camera() == {"FINISHED"}                   # idempotent
    assert not [o.name for o in bpy.data.objects if ".00" in o.name]


def test_render_ops_render_reports_missing_materials(registered):
    bpy.ops.mesh.primitive_plane_add()
    with pytest.raises(RuntimeError, match="no object with an SSMC material"):
        bpy.ops.ssmc.render_bands()   # operator ERROR reports surface as RuntimeError in background mode


def test_render_ops_render_bands_writes_outputs(registered, tmp_path):
    """The operator on a flat SSMC_4 plane: files written, lamp restored, radiance on the plane."""
    import numpy as np
    from ssmc_addon.blender import materials
    from ssmc_addon.core.files import outputs
    from ssmc_addon.core.materials.library import load_library
    ob = _ssmc_plane(4)
    materials.ensure_ssmc_material(4, load_library().get(4))
    st = bpy.context.scene.ssmc_render
    st.preset = "rgb"
    st.resolution = (8, 6)
    st.samples = 1
    st.directory = str(tmp_path / "ops") + "/"
    assert bpy.ops.ssmc.setup_sun_camera() == {"FINISHED"}
    sun = bpy.data.objects["SSMC Sun"].data
    before = (tuple(sun.color), sun.energy)
    assert bpy.ops.ssmc.render_bands() == {"FINISHED"}
    assert (tuple(sun.color), sun.energy) == before          # lamp restored
    ch, header, meta = outputs.read_exr(tmp_path / "ops" / "radiance.exr")
    assert (tmp_path / "ops" / "render.json").is_file() and (tmp_path / "ops" / "preview.png").is_file()
    assert meta["bands"][0]["name"] == "blue" and len(meta["bands"]) == 3
    assert meta["geometry"]["sun_elevation_deg"] == pytest.approx(st.sun_elevation_deg, abs=1e-4)
    for b in meta["bands"]:
        img = ch[f"radiance.{b['name']}"]
        # square plane in an 8 x 6 image: the outer columns are off-terrain (0), the middle is lit
        assert np.all(np.isfinite(img)) and img[1:-1, 2:-2].min() > 0 and img[:, 0].max() == 0
    assert ob.name in meta["scene"]["resolved"]["terrain"]["objects"][0]
