"""Settings that survive the .blend, and undo of import / render / fit (issue #18).

Rationale: an artist reopens a file and expects the same render; Cycles on the CPU with the same
seed, samples, scene and settings is deterministic, so the radiance must be bit-identical (no
tolerance). Undo is checked with bpy.ops.ed.undo after each operator run the way the UI runs it
(an undo step pushed).
"""
import numpy as np

import bpy  # noqa: I001  (bpy first: bmesh is importable only after it)
import bmesh

from ssmc_addon.core.terrain import dem as D
from ssmc_addon.core.terrain import rasters
from ssmc_addon.core.files import outputs


def _terrain():
    """A 20 m x 20 m plane of 2 x 2 faces, a bump in the middle; code 4 everywhere, 12 on face 0."""
    verts = [(10.0 * x, 10.0 * y, 3.0 if (x, y) == (1, 1) else 0.0) for y in range(3) for x in range(3)]
    faces = [(0, 1, 4, 3), (1, 2, 5, 4), (3, 4, 7, 6), (4, 5, 8, 7)]
    me = bpy.data.meshes.new("terrain")
    me.from_pydata(verts, [], faces)
    me.update()
    ob = bpy.data.objects.new("terrain", me)
    bpy.context.scene.collection.objects.link(ob)
    bpy.context.view_layer.objects.active = ob
    assert bpy.ops.ssmc.assign_material(entry="4") == {"FINISHED"}
    bpy.ops.object.mode_set(mode="EDIT")
    bm = bmesh.from_edit_mesh(me)
    for f in bm.faces:
        f.select_set(f.index == 0)
    bmesh.update_edit_mesh(me)
    assert bpy.ops.ssmc.assign_material(entry="12") == {"FINISHED"}
    bpy.ops.object.mode_set(mode="OBJECT")
    return ob


def _settings_snapshot():
    sc = bpy.context.scene
    ob = bpy.data.objects["terrain"]
    groups = {"scene.ssmc": sc.ssmc, "scene.ssmc_render": sc.ssmc_render, "scene.ssmc_browser": sc.ssmc_browser,
              "object.ssmc_codes": ob.ssmc_codes}
    groups.update({f"{m.name}.ssmc_entry": m.ssmc_entry for m in bpy.data.materials})
    out = {}
    for key, pg in groups.items():
        for p in pg.bl_rna.properties:
            if p.identifier == "rna_type":
                continue
            v = getattr(pg, p.identifier)
            out[f"{key}.{p.identifier}"] = tuple(v) if hasattr(v, "__len__") and not isinstance(v, str) else v
    out["codes"] = tuple(ob.data.attributes["ssmc_code"].data[i].value for i in range(4))
    out["material_index"] = tuple(p.material_index for p in ob.data.polygons)
    out["slots"] = tuple(s.material.name for s in ob.material_slots)
    return out


def _render(directory):
    st = bpy.context.scene.ssmc_render
    st.directory = str(directory) + "/"
    assert bpy.ops.ssmc.render_bands() == {"FINISHED"}
    ch, _header, meta = outputs.read_exr(directory / "radiance.exr")
    return {k: np.asarray(v) for k, v in ch.items()}, meta


def test_saved_blend_reloads_settings_and_renders_identical_pixels(registered, tmp_path):
    _terrain()
    sc = bpy.context.scene
    sc.ssmc.h_function = "hapke2002"
    sc.ssmc.prune_tolerance = 0.002
    sc.ssmc_browser.search, sc.ssmc_browser.klass = "dirt", "soil"
    sc.ssmc_browser.entry = "4"
    st = sc.ssmc_render
    st.preset, st.resolution, st.samples, st.seed = "rgb", (6, 4), 2, 7
    st.sun_azimuth_deg, st.sun_elevation_deg, st.view_zenith_deg = 100.0, 40.0, 10.0
    bpy.data.objects["terrain"].ssmc_codes.code = 12
    assert bpy.ops.ssmc.setup_sun_camera() == {"FINISHED"}
    before, meta_a = _render(tmp_path / "a")
    snap = _settings_snapshot()
    assert snap["scene.ssmc_browser.code"] == 4 and snap["codes"] == (12, 4, 4, 4)
    blend = tmp_path / "scene.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(blend))
    bpy.ops.wm.read_factory_settings(use_empty=True)
    assert "terrain" not in bpy.data.objects
    bpy.ops.wm.open_mainfile(filepath=str(blend))
    again = _settings_snapshot()
    assert {k: v for k, v in again.items() if not k.endswith(".directory")} == \
        {k: v for k, v in snap.items() if not k.endswith(".directory")}
    after, meta_b = _render(tmp_path / "b")
    assert sorted(before) == sorted(after) and len(before) >= 3
    for k in before:
        assert np.array_equal(before[k], after[k], equal_nan=True), k     # NaN: off-terrain geometry
    assert float(np.max(before["radiance.red"])) > 0.0
    assert [b["name"] for b in meta_a["bands"]] == [b["name"] for b in meta_b["bands"]]


def _group_inputs():
    out = {}
    for m in bpy.data.materials:
        if "ssmc_code" in m and m.node_tree is not None:
            node = m.node_tree.nodes.get("SSMC Hapke")
            out[m.name] = [tuple(s.default_value) if hasattr(s.default_value, "__len__") else s.default_value
                           for s in node.inputs if hasattr(s, "default_value")]
    return out


def test_render_bands_undo_restores_the_materials(registered, tmp_path):
    _terrain()
    st = bpy.context.scene.ssmc_render
    st.preset, st.resolution, st.samples = "multispectral", (4, 4), 1
    st.directory = str(tmp_path / "r") + "/"
    assert bpy.ops.ssmc.setup_sun_camera() == {"FINISHED"}
    built = _group_inputs()
    bpy.ops.ed.undo_push(message="before render")
    assert bpy.ops.ssmc.render_bands("EXEC_DEFAULT", True) == {"FINISHED"}
    assert _group_inputs() != built                # the last pass's band values stay on the materials
    bpy.ops.ed.undo()
    assert _group_inputs() == built
    assert (tmp_path / "r" / "radiance.exr").is_file()   # files written stay written (outside the .blend)


def test_import_terrain_undo(registered, tmp_path):
    z = np.add.outer(np.arange(4.0), np.arange(5.0))
    dem = tmp_path / "dem.tif"
    rasters.write_geotiff(dem, z.astype(np.float32), x_ul=300000.0, y_ul=4000040.0, sx=10.0, sy=10.0, epsg=32616)
    counts = (len(bpy.data.objects), len(bpy.data.meshes), len(bpy.data.materials))
    bpy.ops.ed.undo_push(message="before import")
    assert bpy.ops.import_scene.ssmc_terrain("EXEC_DEFAULT", True, filepath=str(dem)) == {"FINISHED"}
    assert "dem" in bpy.data.objects
    bpy.ops.ed.undo()
    assert "dem" not in bpy.data.objects
    assert (len(bpy.data.objects), len(bpy.data.meshes), len(bpy.data.materials)) == counts


def test_fit_import_undo(registered, tmp_path):
    from ssmc_addon.core.physics.geometry import geometry_from_angles
    from ssmc_addon.core.physics.hapke import evaluate
    from ssmc_addon.core.physics.params import HapkeParams
    I, E, Ps = np.meshgrid([20.0, 50.0], [0.0, 15, 30, 50, 70], [0.0, 4, 60, 180], indexing="ij")
    i, e, psi = I.ravel(), E.ravel(), Ps.ravel()
    y = evaluate(HapkeParams(w=[0.4], b0=[1.0], h=0.1, xi=-0.15), geometry_from_angles(i, e, psi),
                 h_function="hapke2002", quantity="reff").total
    csv = tmp_path / "m.csv"
    csv.write_text("i_deg,e_deg,psi_deg,BRF_550nm\n" + "".join(f"{a:g},{b:g},{c:g},{v[0]!r}\n"
                                                            for a, b, c, v in zip(i, e, psi, y.tolist())))
    bpy.ops.ed.undo_push(message="before fit")
    assert bpy.ops.import_scene.ssmc_measurements("EXEC_DEFAULT", True, filepath=str(csv), code=9301,
                                                  entry_name="Undo fit", output_dir=str(tmp_path / "out"),
                                                  h_function="hapke2002", n_starts=2) == {"FINISHED"}
    assert "ssmc_fit" in bpy.context.scene and "SSMC Fit" in bpy.data.images
    bpy.ops.ed.undo()
    assert "ssmc_fit" not in bpy.context.scene and "SSMC Fit" not in bpy.data.images


def test_setup_sun_camera_undo(registered):
    _terrain()
    bpy.ops.ed.undo_push(message="before setup")
    assert bpy.ops.ssmc.setup_sun_camera("EXEC_DEFAULT", True) == {"FINISHED"}
    assert "SSMC Sun" in bpy.data.objects and bpy.context.scene.camera is not None
    bpy.ops.ed.undo()
    assert "SSMC Sun" not in bpy.data.objects and bpy.context.scene.camera is None
