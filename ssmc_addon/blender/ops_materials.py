"""Artist-facing material tools: "Assign SSMC Material" and the SSMC material panels.

- ``ssmc.assign_material`` (3D View > Sidebar > SSMC, or F3 "Assign SSMC Material"): a searchable
  list of the library's entries ("code: name (class)"); assigns ``SSMC_<code>`` to the active mesh
  object (Object Mode: every face) or to the selected faces (Edit Mode) (``assign_entry``), keeps
  the ``ssmc_code`` face attribute in step (creating it from the faces' materials when the mesh
  has none), records the entry on ``material.ssmc_entry`` with the viewport colour
  (props_ui.record_entry), and builds the shader for a preview with three display bands
  (0.65 / 0.55 / 0.45 um, J = 1 W m^-2 um^-1, the scene's sun direction).
  Undoable (REGISTER, UNDO); errors are reported, nothing is half-assigned.
- ``ssmc.rebuild_materials``: rebuild every SSMC material of the scene's objects with the scene's
  shader settings (progress in the status bar); records the entries again.
- ``ssmc.reload_library``: re-read the library files (after editing them).
- Panels: the scene's shader settings (``scene.ssmc``) with a message per library path that does
  not exist (``draw_library_problems``), and the active material's SSMC entry
  (``draw_entry_details``: code, name, class, file, parameters with units, bands, provenance),
  what the last build left out, and whether the library file it was built from is missing or the
  entry changed since.
"""
from __future__ import annotations

import os

import bpy
import mathutils
from bpy.props import EnumProperty

from ..core.physics import paramspec
from ..errors import SSMCInputError

# the scene's library and its menu items, cached (blender.props.library)
from .props import LIBRARY_CACHE as _ITEMS_CACHE, library as _library  # noqa: E402
from ..core.materials.previews import PREVIEW_BANDS, preview_bandset  # noqa: E402  (R, G, B band centres, um)

_PARAM_UNITS = {s.name: s.unit for s in paramspec.PARAMS.values()}   # declared in core.physics.paramspec


def _entry_items(self, context):
    try:
        _library(context.scene)
    except SSMCInputError as exc:          # shown as the only item; the operator reports it too
        _ITEMS_CACHE["items"] = [("-1", f"(library error: {exc})"[:120], str(exc))]
    return _ITEMS_CACHE["items"]


def scene_sun_direction(scene):
    """Unit vector towards the scene's first Sun lamp (its -Z axis reversed), else the zenith."""
    for ob in scene.objects:
        if ob.type == "LIGHT" and ob.data.type == "SUN":
            d = ob.matrix_world.to_3x3() @ mathutils.Vector((0.0, 0.0, 1.0))   # lamp shines along -Z
            return tuple(d.normalized())
    return (0.0, 0.0, 1.0)


def build_preview(material, entry, scene):
    from . import lut, materials
    from .props import shader_settings
    params = entry.params(preview_bandset())
    return materials.build_material(material, params, {"j": (1.0, 1.0, 1.0),
                                                       "wavelength_um": tuple(c for _, c in PREVIEW_BANDS)},
                                    scene_sun_direction(scene), shader_settings(scene),
                                    to_view_world=lut.view_direction_of(scene.camera))


def _slot_index(obj, mat) -> int:
    for i, slot in enumerate(obj.material_slots):
        if slot.material is mat:
            return i
    obj.data.materials.append(mat)
    return len(obj.data.materials) - 1


class SSMC_OT_assign_material(bpy.types.Operator):
    """Assign an SSMC library material (Hapke-Shepard shader) to the active object or selected faces"""
    bl_idname = "ssmc.assign_material"
    bl_label = "Assign SSMC Material"
    bl_options = {"REGISTER", "UNDO"}
    bl_property = "entry"

    entry: EnumProperty(name="Material", description="SSMC library entry (code: name)", items=_entry_items)

    @classmethod
    def poll(cls, context):
        return mesh_poll(cls, context)

    def invoke(self, context, event):
        context.window_manager.invoke_search_popup(self)
        return {"RUNNING_MODAL"}

    def execute(self, context):
        try:
            code = int(self.entry)
            if code < 0:
                _library(context.scene)               # a broken library file is reported first
                raise SSMCInputError("no library entry chosen (the library is empty)", field="entry")
            msg = assign_entry(context, code)
        except SSMCInputError as exc:
            self.report({"ERROR"}, f"Assign SSMC Material: {exc}")
            return {"CANCELLED"}
        self.report({"INFO"}, msg)
        return {"FINISHED"}


def mesh_poll(cls, context, *then) -> bool:
    """poll(): the active object must be a mesh, then each (test(context) -> bool, why) of `then`
    must hold, in turn; the first that fails says why in the tooltip."""
    ob = context.active_object
    if ob is None or ob.type != "MESH":
        cls.poll_message_set("The active object must be a mesh (select a terrain)")
        return False
    for test, why in then:
        if not test(context):
            cls.poll_message_set(why)
            return False
    return True


def assign_entry(context, code) -> str:
    """Assign SSMC_<code> to the active mesh object (Object Mode: every face) or its selected
    faces (Edit Mode); material slot, material index, ``ssmc_code`` face attribute (created from
    the faces' current materials when the mesh has none) and ``material.ssmc_entry`` change
    together. The shader is built first: a bad entry or setting raises SSMCInputError before the
    mesh is touched. Returns the report line."""
    from . import materials
    from .props_ui import record_entry
    ob = context.active_object
    if ob is None or ob.type != "MESH":
        raise SSMCInputError("the active object must be a mesh", field="active_object")
    attr = ob.data.attributes.get("ssmc_code")
    if attr is not None and (attr.domain != "FACE" or attr.data_type != "INT"):
        raise SSMCInputError(f"the mesh's ssmc_code attribute is {attr.data_type} on {attr.domain}, "
                             "not INT on FACE", entry=ob.name, field="ssmc_code")
    lib = _library(context.scene)             # a broken library file is reported first
    entry = lib.get(code)
    existed = bpy.data.materials.get(materials.material_name(code)) is not None
    mat = materials.ensure_ssmc_material(code, entry)
    try:
        report = build_preview(mat, entry, context.scene)
        record_entry(mat, entry)
    except Exception:
        if not existed:
            bpy.data.materials.remove(mat)
        raise
    n = _assign_faces(ob, mat, code)
    return f"{mat.name} ({entry.name}) on {n} face(s) of '{ob.name}'; {report.summary()}"


def slot_codes(ob):
    """SSMC code of each material slot of `ob` (-1 for a slot without an SSMC material)."""
    return [int(s.material["ssmc_code"]) if s.material is not None and "ssmc_code" in s.material else -1
            for s in ob.material_slots]


def _assign_faces(ob, mat, code) -> int:
    import bmesh
    me = ob.data
    idx = _slot_index(ob, mat)
    codes = slot_codes(ob)
    if ob.mode == "EDIT":
        bm = bmesh.from_edit_mesh(me)
        layer = bm.faces.layers.int.get("ssmc_code")
        if layer is None:                     # start the attribute from the faces' materials
            layer = bm.faces.layers.int.new("ssmc_code")
            for f in bm.faces:
                f[layer] = codes[f.material_index] if f.material_index < len(codes) else -1
        faces = [f for f in bm.faces if f.select]
        for f in faces:
            f.material_index = idx
            f[layer] = code
        bmesh.update_edit_mesh(me)
        return len(faces)
    n = len(me.polygons)
    me.polygons.foreach_set("material_index", [idx] * n)
    attr = me.attributes.get("ssmc_code")    # INT on FACE (checked by assign_entry)
    if attr is None:
        attr = me.attributes.new("ssmc_code", "INT", "FACE")
    attr.data.foreach_set("value", [code] * n)
    me.update()
    return n


def scene_ssmc_materials(scene):
    """The SSMC materials (tagged ``ssmc_code``) on the scene's objects, sorted by name."""
    return sorted({s.material for ob in scene.objects for s in getattr(ob, "material_slots", ())
                   if s.material is not None and "ssmc_code" in s.material}, key=lambda m: m.name)


class SSMC_OT_rebuild_materials(bpy.types.Operator):
    """Rebuild the SSMC materials used in this scene with its shader settings (method, H, pruning)"""
    bl_idname = "ssmc.rebuild_materials"
    bl_label = "Rebuild SSMC Materials"
    bl_options = {"REGISTER", "UNDO"}

    @classmethod
    def poll(cls, context):
        if not scene_ssmc_materials(context.scene):
            cls.poll_message_set("No object of this scene has an SSMC material (assign one first)")
            return False
        return True

    def execute(self, context):
        from .props_ui import record_entry
        mats = scene_ssmc_materials(context.scene)
        if not mats:
            self.report({"WARNING"}, "No SSMC materials (SSMC_<code>) on the scene's objects")
            return {"CANCELLED"}
        wm = context.window_manager
        wm.progress_begin(0, len(mats))
        done = []
        try:
            lib = _library(context.scene)
            for k, m in enumerate(mats):
                entry = lib.get(int(m["ssmc_code"]))
                rep = build_preview(m, entry, context.scene)
                record_entry(m, entry)
                done.append(rep.summary())
                wm.progress_update(k + 1)
                print(f"SSMC: rebuilt {k + 1}/{len(mats)}: {rep.summary()}")
        except SSMCInputError as exc:
            self.report({"ERROR"}, f"Rebuild SSMC Materials: {exc} (rebuilt {len(done)} of {len(mats)})")
            return {"CANCELLED"}
        finally:
            wm.progress_end()
        self.report({"INFO"}, f"Rebuilt {len(done)} SSMC material(s)")
        return {"FINISHED"}


class SSMC_OT_reload_library(bpy.types.Operator):
    """Re-read the SSMC library files (bundled and the scene's library paths)"""
    bl_idname = "ssmc.reload_library"
    bl_label = "Reload SSMC Library"

    def execute(self, context):
        try:
            lib = _library(context.scene, reload=True)
        except SSMCInputError as exc:
            self.report({"ERROR"}, f"SSMC library: {exc}")
            return {"CANCELLED"}
        self.report({"INFO"}, f"SSMC library: {len(lib)} entries")
        return {"FINISHED"}


def _fmt(v) -> str:
    if isinstance(v, dict):
        if "value" in v:
            vals = v["value"]
            return f"spectral, {len(vals)} samples {min(vals):.3g}-{max(vals):.3g}"
        if "bands" in v:
            return ", ".join(f"{k}={x:.3g}" for k, x in v["bands"].items())
        return str(v)
    if isinstance(v, float):
        return f"{v:.4g}"
    return str(v)


def draw_entry(layout, context, mat):
    if mat is None or "ssmc_code" not in mat:
        layout.label(text="Active material is not an SSMC material", icon="INFO")
        return
    code = int(mat["ssmc_code"])
    box = layout.box()
    box.label(text=f"SSMC code {code}  (pass index {mat.pass_index})", icon="MATERIAL")
    rec = getattr(mat, "ssmc_entry", None)
    if rec is not None and rec.library_file and not os.path.exists(rec.library_file):
        box.label(text="The library file this material was built from is missing:", icon="ERROR")
        box.label(text=f"  {rec.library_file}"[-100:])
    try:
        entry = _library(context.scene).get(code)
    except SSMCInputError as exc:
        box.label(text=f"not in the library: {exc}"[:90], icon="ERROR")
        return
    if rec is not None and rec.content_hash and rec.code == code:
        from ..core.materials.previews import entry_hash
        if entry_hash(entry) != rec.content_hash:
            box.label(text="The library entry changed since the build: Rebuild", icon="ERROR")
    draw_entry_details(box, entry)
    if mat.get("ssmc_method"):
        b = layout.box()
        b.label(text=f"Built: {str(mat['ssmc_method']).upper()}, H = {mat.get('ssmc_h_function', '?')}")
        if mat.get("ssmc_table"):
            b.label(text=f"Table: {mat['ssmc_table']} (relative, i, e <= 88 deg)")
        if mat.get("ssmc_pruned"):
            b.label(text=f"Left out: {mat['ssmc_pruned']}"[:100])


def draw_entry_details(box, entry):
    """An entry's name, class, parameters with units, bands, thermal settings and provenance."""
    box.label(text=f"{entry.code}: {entry.name}  [{entry.klass}]")
    if entry.source_file is not None:
        box.label(text=f"{entry.layer}: {os.path.basename(str(entry.source_file))}", icon="FILE")
    col = box.column(align=True)
    col.label(text="Parameters (Hapke-Shepard, paper Eq. 2):")
    for k, v in entry.raw_params.items():
        unit = _PARAM_UNITS.get(k, "")
        col.label(text=f"  {k} = {_fmt(v)}{' ' + unit if unit and unit != '1' else ''}")
    if entry.thermal:
        col.label(text=f"  thermal: {entry.thermal}")
    wl, names = entry.wavelengths_um, entry.band_names()
    if wl is not None:
        col.label(text=f"Bands: spectral, {len(wl)} samples {wl[0]:.3g}-{wl[-1]:.3g} um")
    elif names:
        col.label(text=f"Bands: {', '.join(names)}"[:100])
    else:
        col.label(text="Bands: one value for every wavelength")
    col = box.column(align=True)
    col.label(text="Provenance:")
    for k, p in entry.provenance.items():
        tag = "nominal" if p.get("nominal") else "measured/derived"
        col.label(text=f"  {k}: {tag}", icon="CHECKMARK" if not p.get("nominal") else "DOT")
        src = str(p.get("source", ""))
        if src:
            col.label(text=f"    {src[:90]}")


def draw_library_problems(layout, scene) -> bool:
    """A message per library path of the scene that does not exist, and the library's own error
    (file, entry, field) if it fails to load. True when the library cannot be used."""
    from .props import library_path_list
    bad = False
    for p in library_path_list(scene):
        if not os.path.exists(p):
            layout.label(text=f"Library path not found: {p}"[:100], icon="ERROR")
            layout.label(text="  (SSMC Materials > Library paths: fix or remove it)")
            bad = True
    if not bad:
        try:
            _library(scene)
        except SSMCInputError as exc:
            layout.label(text=f"Library: {exc}"[:100], icon="ERROR")
            bad = True
    return bad


def draw_settings(layout, scene):
    st = scene.ssmc
    col = layout.column()
    col.prop(st, "shader_method")
    if st.shader_method == "lut":
        col.prop(st, "lut_tolerance")
    col.prop(st, "h_function")
    col.prop(st, "prune_tolerance")
    row = col.row()
    row.prop(st, "sky_term")
    sub = row.row()
    sub.enabled = st.sky_term
    sub.prop(st, "ao_samples")
    col.prop(st, "library_paths")
    draw_library_problems(col, scene)


class VIEW3D_PT_ssmc_materials(bpy.types.Panel):
    bl_label = "SSMC Materials"
    bl_idname = "VIEW3D_PT_ssmc_materials"
    bl_space_type = "VIEW_3D"
    bl_region_type = "UI"
    bl_category = "SSMC"

    def draw(self, context):
        lay = self.layout
        draw_settings(lay, context.scene)
        row = lay.row(align=True)
        row.operator(SSMC_OT_assign_material.bl_idname, icon="MATERIAL")
        row.operator(SSMC_OT_reload_library.bl_idname, text="", icon="FILE_REFRESH")
        lay.operator(SSMC_OT_rebuild_materials.bl_idname, icon="NODETREE")
        ob = context.active_object
        draw_entry(lay, context, ob.active_material if ob is not None else None)


class MATERIAL_PT_ssmc(bpy.types.Panel):
    bl_label = "SSMC Entry"
    bl_idname = "MATERIAL_PT_ssmc"
    bl_space_type = "PROPERTIES"
    bl_region_type = "WINDOW"
    bl_context = "material"

    @classmethod
    def poll(cls, context):
        return getattr(context, "material", None) is not None

    def draw(self, context):
        draw_entry(self.layout, context, context.material)


CLASSES = (SSMC_OT_assign_material, SSMC_OT_rebuild_materials, SSMC_OT_reload_library,
           VIEW3D_PT_ssmc_materials, MATERIAL_PT_ssmc)
