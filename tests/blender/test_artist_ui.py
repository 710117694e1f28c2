"""The artist's side (issue #18): library browser, codes on terrain, settings in the .blend, undo,
poll messages, panel draw() headless.

Rationale: an artist drives everything through operators and panels; each operator must change
bpy.data as stated and undo back (bpy.ops.ed.undo works in a background session once a step was
pushed: operators are called with undo=True, as the UI calls them), and every panel must draw on an
empty scene, a terrain scene and with a missing library file without raising.
"""
import shutil
import types

import bpy  # noqa: I001  (bpy first: bmesh is importable only after it)
import bmesh
import numpy as np
import pytest

from ssmc_addon.blender import ops_codes, previews
from ssmc_addon.core.materials import previews as P
from ssmc_addon.core.materials.library import load_library


# ---------------------------------------------------------------- a fake layout for draw()
class FakeLayout:
    """Records what a draw() function asks for; prop() checks the property exists on its data and
    operator() that the operator is registered (a misspelt name raises, as Blender would log)."""

    def __init__(self, log=None):
        self.log = [] if log is None else log
        self.enabled = True
        self.use_property_split = False

    def _child(self, *a, **k):
        return FakeLayout(self.log)

    row = column = box = split = column_flow = grid_flow = _child

    def label(self, text="", icon="NONE", **k):
        self.log.append(("label", text, icon))

    def prop(self, data, name, **k):
        assert name in data.bl_rna.properties, f"{data} has no property {name}"
        self.log.append(("prop", name))

    def template_icon_view(self, data, name, **k):
        assert name in data.bl_rna.properties
        getattr(data, name)                        # runs the items callback
        self.log.append(("icons", name))

    def operator(self, idname, **k):
        mod, op = idname.split(".")
        assert hasattr(getattr(bpy.ops, mod), op), idname
        self.log.append(("operator", idname))
        return types.SimpleNamespace()

    def separator(self, **k):
        pass

    def texts(self):
        return [x[1] for x in self.log if x[0] == "label"]


PANELS = ("VIEW3D_PT_ssmc_materials", "MATERIAL_PT_ssmc", "VIEW3D_PT_ssmc_browser", "MATERIAL_PT_ssmc_browser",
          "VIEW3D_PT_ssmc_codes", "VIEW3D_PT_ssmc_render")


def draw_all():
    """Call every SSMC panel's draw() (poll() first) with the real context; returns the layout log."""
    ob = bpy.context.active_object
    ctx = types.SimpleNamespace(scene=bpy.context.scene, active_object=ob, object=ob,
                                material=ob.active_material if ob is not None else None,
                                window_manager=bpy.context.window_manager)
    lay = FakeLayout()
    for name in PANELS:
        cls = getattr(bpy.types, name)
        poll = getattr(cls, "poll", None)
        if poll is not None and not poll(ctx):
            continue
        cls.draw(types.SimpleNamespace(layout=lay), ctx)
    return lay


def _grid(name="terrain", attr=True):
    """A 2 x 2 quad terrain (faces 0 1 / 2 3), active, nothing selected; `ssmc_code` 0 if attr."""
    verts = [(x, y, 0.0) for y in range(3) for x in range(3)]
    faces = [(0, 1, 4, 3), (1, 2, 5, 4), (3, 4, 7, 6), (4, 5, 8, 7)]
    me = bpy.data.meshes.new(name)
    me.from_pydata(verts, [], faces)
    me.update()
    ob = bpy.data.objects.new(name, me)
    bpy.context.scene.collection.objects.link(ob)
    bpy.context.view_layer.objects.active = ob
    ob.select_set(True)
    if attr:
        a = me.attributes.new("ssmc_code", "INT", "FACE")
        a.data.foreach_set("value", [0] * len(me.polygons))
    for seq in (me.polygons, me.edges, me.vertices):
        seq.foreach_set("select", [False] * len(seq))
    return ob


def _codes(ob):
    v = np.zeros(len(ob.data.polygons), dtype=np.int32)
    ob.data.attributes["ssmc_code"].data.foreach_get("value", v)
    return v


def _undoable(op, *args, **kw):
    """Call an operator the way the UI does (with an undo step)."""
    return op("EXEC_DEFAULT", True, *args, **kw)


# ---------------------------------------------------------------- registration, poll, undo flags
def test_registered_properties_and_undo_flags(registered):
    assert hasattr(bpy.types.Scene, "ssmc_browser") and hasattr(bpy.types.Material, "ssmc_entry")
    assert hasattr(bpy.types.Object, "ssmc_codes")
    for idname in ("assign_material", "rebuild_materials", "browser_assign", "select_code", "select_class",
                   "sync_codes", "setup_sun_camera", "render_bands", "fit_add_to_library"):
        cls = bpy.types.Operator.bl_rna_get_subclass_py(f"SSMC_OT_{idname}")
        assert {"REGISTER", "UNDO"} <= set(cls.bl_options), idname


@pytest.mark.parametrize("call, why", [
    (lambda: bpy.ops.ssmc.assign_material(entry="4"), "must be a mesh"),
    (lambda: bpy.ops.ssmc.select_code(code=4), "must be a mesh"),
    (lambda: bpy.ops.ssmc.select_class(klass="soil"), "must be a mesh"),
    (lambda: bpy.ops.ssmc.sync_codes(), "must be a mesh"),
    (lambda: bpy.ops.ssmc.browser_assign(), "must be a mesh"),
    (lambda: bpy.ops.ssmc.rebuild_materials(), "No object of this scene has an SSMC material"),
    (lambda: bpy.ops.ssmc.setup_sun_camera(), "no object with an SSMC material"),
    (lambda: bpy.ops.ssmc.render_bands(), "no object with an SSMC material"),
    (lambda: bpy.ops.ssmc.fit_add_to_library(), "Import SSMC measurements"),
])
def test_poll_says_why(registered, call, why):
    with pytest.raises(RuntimeError, match=why):
        call()


def test_browser_assign_poll_needs_a_choice(registered):
    _grid()
    with pytest.raises(RuntimeError, match="Choose an entry"):
        bpy.ops.ssmc.browser_assign()


def test_sync_codes_poll_needs_object_mode(registered):
    _grid()
    bpy.ops.object.mode_set(mode="EDIT")
    with pytest.raises(RuntimeError, match="Switch to Object Mode first"):
        bpy.ops.ssmc.sync_codes()


# ---------------------------------------------------------------- assignment and undo
def test_assign_object_records_entry_and_undoes(registered):
    ob = _grid()
    bpy.ops.ed.undo_push(message="before")
    assert _undoable(bpy.ops.ssmc.assign_material, entry="4") == {"FINISHED"}
    mat = bpy.data.materials["SSMC_4"]
    rec = mat.ssmc_entry
    entry = load_library().get(4)
    assert rec.code == 4 and rec.name == entry.name and rec.library_file == str(entry.source_file)
    assert rec.content_hash == P.entry_hash(entry)
    from ssmc_addon.blender import realtime          # the viewport colour: the real-time base colour (#17)
    assert tuple(mat.diffuse_color)[:3] == pytest.approx(tuple(realtime.read_state(mat)["base_color"]), abs=1e-6)
    assert set(_codes(ob)) == {4} and mat.pass_index == 4
    bpy.ops.ed.undo()
    ob = bpy.data.objects["terrain"]
    assert len(ob.material_slots) == 0 and set(_codes(ob)) == {0} and "SSMC_4" not in bpy.data.materials


def test_assign_creates_the_attribute_from_existing_materials(registered):
    ob = _grid(attr=False)
    bpy.ops.ssmc.assign_material(entry="4")
    assert set(_codes(ob)) == {4}
    bpy.ops.object.mode_set(mode="EDIT")
    bm = bmesh.from_edit_mesh(ob.data)
    for f in bm.faces:
        f.select_set(f.index == 0)
    bmesh.update_edit_mesh(ob.data)
    assert bpy.ops.ssmc.assign_material(entry="12") == {"FINISHED"}
    bpy.ops.object.mode_set(mode="OBJECT")
    assert list(_codes(ob)) == [12, 4, 4, 4]
    assert [p.material_index for p in ob.data.polygons] == [1, 0, 0, 0]


def test_assign_refuses_a_wrong_attribute_type(registered):
    ob = _grid(attr=False)
    ob.data.attributes.new("ssmc_code", "FLOAT", "FACE")
    with pytest.raises(RuntimeError, match="ssmc_code"):
        bpy.ops.ssmc.assign_material(entry="4")
    assert len(ob.material_slots) == 0 and "SSMC_4" not in bpy.data.materials


def test_rebuild_records_and_undoes(registered):
    _grid()
    bpy.ops.ssmc.assign_material(entry="4")
    mat = bpy.data.materials["SSMC_4"]
    mat.ssmc_entry.content_hash = "stale"
    bpy.context.scene.ssmc.h_function = "hapke2002"
    bpy.ops.ed.undo_push(message="before")
    assert _undoable(bpy.ops.ssmc.rebuild_materials) == {"FINISHED"}
    mat = bpy.data.materials["SSMC_4"]
    assert mat["ssmc_h_function"] == "hapke2002" and mat.ssmc_entry.content_hash != "stale"
    bpy.ops.ed.undo()
    mat = bpy.data.materials["SSMC_4"]
    assert mat["ssmc_h_function"] == "exact" and mat.ssmc_entry.content_hash == "stale"


# ---------------------------------------------------------------- codes on terrain
def _two_code_grid():
    ob = _grid()
    bpy.ops.ssmc.assign_material(entry="4")                       # soil
    bpy.ops.object.mode_set(mode="EDIT")
    bm = bmesh.from_edit_mesh(ob.data)
    for f in bm.faces:
        f.select_set(f.index in (1, 2))
    bmesh.update_edit_mesh(ob.data)
    bpy.ops.ssmc.assign_material(entry="11")                      # vegetation
    bpy.ops.ssmc.assign_material(entry="11")
    bpy.ops.object.mode_set(mode="OBJECT")
    ob.data.polygons.foreach_set("select", [False] * 4)
    return ob


def test_face_counts_and_select_by_code_object_mode_with_undo(registered):
    ob = _two_code_grid()
    codes, by_mat = ops_codes.face_codes(ob)
    assert P.code_counts(codes) == [(4, 2), (11, 2)] and list(codes) == list(by_mat)
    bpy.ops.ed.undo_push(message="before")
    assert _undoable(bpy.ops.ssmc.select_code, code=11) == {"FINISHED"}
    ob = bpy.data.objects["terrain"]
    assert [p.select for p in ob.data.polygons] == [False, True, True, False]
    sel_v = {v for p in ob.data.polygons if p.select for v in p.vertices}
    assert {v.index for v in ob.data.vertices if v.select} == sel_v
    bpy.ops.ssmc.select_code(code=4, extend=True)
    assert all(p.select for p in ob.data.polygons)
    bpy.ops.ed.undo()
    ob = bpy.data.objects["terrain"]
    assert not any(p.select for p in ob.data.polygons)


def test_select_by_class_in_edit_mode(registered):
    ob = _two_code_grid()
    bpy.ops.object.mode_set(mode="EDIT")
    assert bpy.ops.ssmc.select_class(klass="vegetation") == {"FINISHED"}
    bm = bmesh.from_edit_mesh(ob.data)
    assert [f.select for f in bm.faces] == [False, True, True, False]
    assert bpy.ops.ssmc.select_class(klass="soil") == {"FINISHED"}
    assert [f.select for f in bm.faces] == [True, False, False, True]
    assert ob.ssmc_codes.klass == "soil"
    bm.faces.ensure_lookup_table()
    bm.faces.active = bm.faces[0]
    texts = draw_all().texts()
    assert any("Active face 0: code 4, Garden dirt" in t for t in texts)


def test_sync_codes_from_materials_and_undo(registered):
    ob = _two_code_grid()
    ob.data.polygons[3].material_index = 1                           # Blender's own slot assignment
    assert any("differs from the material" in t for t in draw_all().texts())
    bpy.ops.ed.undo_push(message="before")
    assert _undoable(bpy.ops.ssmc.sync_codes) == {"FINISHED"}
    ob = bpy.data.objects["terrain"]
    assert list(_codes(ob)) == [4, 11, 11, 11]
    assert not any("differs" in t for t in draw_all().texts())
    bpy.ops.ed.undo()
    assert list(_codes(bpy.data.objects["terrain"])) == [4, 11, 11, 4]


# ---------------------------------------------------------------- the browser
def test_browser_search_filter_choose_and_assign(registered):
    ob = _grid()
    st = bpy.context.scene.ssmc_browser
    st.search = "asph"
    from ssmc_addon.blender.props_ui import browser_entries
    assert [e.code for e in browser_entries(bpy.context)] == [1, 10]
    st.search, st.klass = "", "vegetation"
    assert [e.code for e in browser_entries(bpy.context)] == [3, 11]
    st.entry = "11"
    assert st.code == 11
    texts = draw_all().texts()
    assert any(t.startswith("11: Cut grass") for t in texts) and any(t.startswith("Bands:") for t in texts)
    assert "Provenance:" in texts
    bpy.ops.ed.undo_push(message="before")
    assert _undoable(bpy.ops.ssmc.browser_assign) == {"FINISHED"}
    assert bpy.data.objects["terrain"].material_slots[0].material.name == "SSMC_11"
    bpy.ops.ed.undo()
    assert len(bpy.data.objects["terrain"].material_slots) == 0


def test_thumbnails_cached_by_content_hash_and_rebuilt_on_change(registered, tmp_path):
    lib = load_library()
    e4 = lib.get(4)
    folder = tmp_path / "thumbs"
    n_before = {k: len(getattr(bpy.data, k)) for k in previews._Snapshot.KINDS}
    r = previews.build_thumbnails([e4], folder)
    assert r["built"] == [4] and r["cached"] == []
    assert {k: len(getattr(bpy.data, k)) for k in previews._Snapshot.KINDS} == n_before   # nothing left behind
    import matplotlib.image as mi
    px = mi.imread(r["paths"][4])
    assert px.shape == (P.RECIPE["size_px"], P.RECIPE["size_px"], 4)
    assert px[0, 0, 3] == 0 and px[32, 32, 3] == 1.0 and px[32, 32, :3].max() > 0.2   # sphere on transparent
    assert previews.build_thumbnails([e4], folder)["cached"] == [4]           # second build: a cache hit
    # the entry changes (a user copy of it, its roughness edited): a new hash, rebuilt, old file removed
    user = tmp_path / "lib"
    user.mkdir()
    src = e4.source_file.read_text().replace("code = 4\n", "code = 7004\n")
    (user / "07004_dirt.toml").write_text(src)
    e = load_library([user], include_bundled=False, env=False).get(7004)
    assert previews.build_thumbnails([e], folder)["built"] == [7004]
    (user / "07004_dirt.toml").write_text(src.replace("theta_bar_deg = 0.0", "theta_bar_deg = 25.0"))
    e2 = load_library([user], include_bundled=False, env=False).get(7004)
    assert e2.raw_params["theta_bar_deg"] == 25.0 and P.entry_hash(e2) != P.entry_hash(e)
    assert previews.build_thumbnails([e2], folder)["built"] == [7004]
    assert sorted(p.name for p in folder.glob("07004_*.png")) == [P.thumbnail_name(e2)]


@pytest.mark.slow
def test_build_previews_operator_all_bundled_then_cache_hit(registered, tmp_path):
    assert bpy.ops.ssmc.build_previews() == {"FINISHED"}
    cache = P.cache_dir()
    assert len(list(cache.glob("*.png"))) == len(load_library())
    stamp = {p.name: p.stat().st_mtime_ns for p in cache.glob("*.png")}
    assert bpy.ops.ssmc.build_previews() == {"FINISHED"}
    assert {p.name: p.stat().st_mtime_ns for p in cache.glob("*.png")} == stamp
    assert not [s.name for s in bpy.data.scenes if s.name.startswith(previews.SCENE_NAME)]


# ---------------------------------------------------------------- panels headless
def test_panels_draw_on_an_empty_scene(registered):
    texts = draw_all().texts()
    assert any("Select a terrain" in t for t in texts)


def test_panels_draw_on_a_terrain_scene(registered):
    _two_code_grid()
    lay = draw_all()
    assert ("operator", "ssmc.select_code") in lay.log and ("icons", "entry") in lay.log
    assert "4 faces, 2 code(s)" in lay.texts()
    n = len(load_library())
    assert f"{n} thumbnail(s) not built yet: Build Previews" in lay.texts()    # empty cache (tmp folder)


def test_panels_draw_with_a_missing_library_file(registered, tmp_path):
    _grid()
    bpy.context.scene.ssmc.library_paths = str(tmp_path / "gone.toml")
    texts = draw_all().texts()
    assert any("Library path not found" in t and "gone.toml" in t for t in texts)
    with pytest.raises(RuntimeError, match="gone.toml"):
        bpy.ops.ssmc.assign_material(entry="-1")      # the search list holds only the error item


def test_missing_library_file_after_reopening(registered, tmp_path):
    """A .blend built from a user library file that is gone when it is reopened: messages, no traceback."""
    lib = load_library()
    user = tmp_path / "lib"
    user.mkdir()
    src = lib.get(4).source_file.read_text().replace("code = 4\n", "code = 7104\n")
    (user / "07104_dirt.toml").write_text(src)
    _grid()
    bpy.context.scene.ssmc.library_paths = str(user / "07104_dirt.toml")
    assert bpy.ops.ssmc.assign_material(entry="7104") == {"FINISHED"}
    blend = tmp_path / "scene.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(blend))
    shutil.rmtree(user)
    bpy.ops.wm.open_mainfile(filepath=str(blend))
    ob = bpy.data.objects["terrain"]
    bpy.context.view_layer.objects.active = ob
    assert ob.active_material.ssmc_entry.library_file.endswith("07104_dirt.toml")
    texts = draw_all().texts()
    assert any("Library path not found" in t for t in texts)
    assert any("built from is missing" in t for t in texts), texts



NAMED_BAND_ENTRY = """schema_version = 1
code = 7206
name = "One-band fit"
class = "soil"

[params]
h = 0.06
phase = "hg1"
xi = -0.1

[params.w.bands]
nir = 0.4
""" + "".join(f"""
[provenance.{k}]
source = "test fixture"
method = "hand-written"
nominal = false
""" for k in ("w", "h", "xi"))


def test_an_entry_without_rgb_bands_fails_alone(registered, tmp_path):
    (tmp_path / "07206_one_band.toml").write_text(NAMED_BAND_ENTRY)
    one = load_library([tmp_path], include_bundled=False, env=False).get(7206)
    r = previews.build_thumbnails([one, load_library().get(901)], tmp_path / "thumbs")
    assert r["built"] == [901] and list(r["failed"]) == [7206] and "nir" in r["failed"][7206]
    assert not list((tmp_path / "thumbs").glob("07206_*"))


def test_assign_faces_in_edit_mode_undo(registered):
    ob = _grid()
    bpy.ops.ssmc.assign_material(entry="4")
    bpy.ops.object.mode_set(mode="EDIT")
    bm = bmesh.from_edit_mesh(ob.data)
    for f in bm.faces:
        f.select_set(f.index == 3)
    bmesh.update_edit_mesh(ob.data)
    bpy.ops.ed.undo_push(message="before")
    assert _undoable(bpy.ops.ssmc.assign_material, entry="12") == {"FINISHED"}
    bm = bmesh.from_edit_mesh(bpy.data.objects["terrain"].data)
    assert [f.material_index for f in bm.faces] == [0, 0, 0, 1]
    bpy.ops.ed.undo()
    ob = bpy.data.objects["terrain"]
    bm = bmesh.from_edit_mesh(ob.data)
    layer = bm.faces.layers.int.get("ssmc_code")
    assert [f.material_index for f in bm.faces] == [0, 0, 0, 0] and [f[layer] for f in bm.faces] == [4, 4, 4, 4]


def test_assign_builds_the_realtime_material_for_the_viewport(registered):
    """Item 5: Assign gives the material the real-time Principled BSDF of issue #17 (the EEVEE /
    Material Preview output; Cycles keeps the physics output) and its base colour as the
    viewport display colour."""
    from ssmc_addon.blender import realtime
    _grid()
    bpy.ops.ssmc.assign_material(entry="9")
    mat = bpy.data.materials["SSMC_9"]
    state = realtime.read_state(mat)
    assert state is not None and "error" not in state
    outs = {n.name: n.target for n in mat.node_tree.nodes if n.bl_idname == "ShaderNodeOutputMaterial"}
    assert outs.get("SSMC RT Output") == "EEVEE" and outs.get("SSMC Output") == "CYCLES", outs
    assert tuple(mat.diffuse_color)[:3] == pytest.approx(tuple(state["base_color"]), abs=1e-6)
    bpy.ops.ssmc.assign_material(entry="9")          # again: the same tree, no .001 nodes
    assert not [n.name for n in mat.node_tree.nodes if n.name.endswith(".001")]
