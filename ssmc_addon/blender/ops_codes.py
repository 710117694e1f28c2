"""SSMC codes on a terrain: which code each face carries, selecting faces by code or class, the
face-count table, and keeping the ``ssmc_code`` face attribute in step with the material slots.

A face's code is its ``ssmc_code`` attribute (INT on FACE, written by the terrain import and by
Assign) when the mesh has one, else the code of its material slot's SSMC material (-1: none).
The material-index pass shows the same map: each SSMC material's pass index is its code.

- ``ssmc.select_code`` (code, extend) / ``ssmc.select_class`` (class, extend): select the faces of
  one code / of every code whose library class is the given one (Edit Mode: the edit mesh; Object
  Mode: the mesh's face, edge and vertex selection). Then paint with Blender's own selection tools
  and Assign (ssmc.assign_material / ssmc.browser_assign) to change them.
- ``ssmc.sync_codes``: write each face's ``ssmc_code`` from its material slot (after materials
  were assigned with Blender's own slot buttons); creates the attribute when missing.
- Panel "SSMC Codes" (3D View > Sidebar > SSMC): the active face's code and entry in Edit Mode,
  a table code | entry | class | faces with a select button per code, and a warning with the
  Sync button when attribute and materials disagree.
All three operators are undoable (REGISTER, UNDO) and say in poll() why they are unavailable.
"""
from __future__ import annotations

import numpy as np

import bpy
from bpy.props import BoolProperty, EnumProperty, IntProperty

from ..core.materials.previews import code_counts
from ..errors import SSMCInputError
from .props_ui import CLASS_ITEMS

ATTR = "ssmc_code"
EDIT_COUNT_LIMIT = 500_000      # faces: above this the Edit Mode table asks for Object Mode (UI stays fluid)


def _code_attr(me):
    a = me.attributes.get(ATTR)
    return a if a is not None and a.domain == "FACE" and a.data_type == "INT" else None


def material_codes(ob, material_index) -> np.ndarray:
    from .ops_materials import slot_codes
    lut = np.array(slot_codes(ob) or [-1], dtype=np.int64)
    mi = np.asarray(material_index, dtype=np.int64)
    return np.where(mi < len(lut), lut[np.clip(mi, 0, len(lut) - 1)], -1)


def face_codes(ob) -> tuple[np.ndarray, np.ndarray]:
    """(codes from the attribute or the materials, codes from the materials), one per face, in
    Object Mode or Edit Mode (the edit mesh)."""
    me = ob.data
    if ob.mode == "EDIT":
        import bmesh
        bm = bmesh.from_edit_mesh(me)
        layer = bm.faces.layers.int.get(ATTR)
        mi = np.fromiter((f.material_index for f in bm.faces), np.int64, len(bm.faces))
        by_mat = material_codes(ob, mi)
        attr = (np.fromiter((f[layer] for f in bm.faces), np.int64, len(bm.faces)) if layer is not None
                else by_mat)
        return attr, by_mat
    n = len(me.polygons)
    mi = np.zeros(n, dtype=np.int32)
    me.polygons.foreach_get("material_index", mi)
    by_mat = material_codes(ob, mi)
    a = _code_attr(me)
    if a is None:
        return by_mat, by_mat
    vals = np.zeros(n, dtype=np.int32)
    a.data.foreach_get("value", vals)
    return vals.astype(np.int64), by_mat


def select_faces(ob, mask, extend=False) -> int:
    """Select the faces where `mask` is true (and, unless `extend`, deselect the others)."""
    me = ob.data
    mask = np.asarray(mask, dtype=bool)
    if ob.mode == "EDIT":
        import bmesh
        bm = bmesh.from_edit_mesh(me)
        if not extend:
            for seq in (bm.faces, bm.edges, bm.verts):
                for x in seq:
                    x.select = False
        for f, m in zip(bm.faces, mask):
            if m:
                f.select_set(True)
        bm.select_flush_mode()
        bmesh.update_edit_mesh(me, loop_triangles=False, destructive=False)
        return int(sum(f.select for f in bm.faces))
    npoly, nv, ne = len(me.polygons), len(me.vertices), len(me.edges)
    sel = mask.copy()
    if extend:
        old = np.zeros(npoly, dtype=bool)
        me.polygons.foreach_get("select", old)
        sel |= old
    tot = np.zeros(npoly, dtype=np.int32)
    me.polygons.foreach_get("loop_total", tot)
    lv = np.zeros(len(me.loops), dtype=np.int32)
    le = np.zeros(len(me.loops), dtype=np.int32)
    me.loops.foreach_get("vertex_index", lv)
    me.loops.foreach_get("edge_index", le)
    per_loop = np.repeat(sel, tot)
    vs, es = np.zeros(nv, dtype=bool), np.zeros(ne, dtype=bool)
    vs[lv[per_loop]] = True
    es[le[per_loop]] = True
    me.polygons.foreach_set("select", sel)
    me.vertices.foreach_set("select", vs)
    me.edges.foreach_set("select", es)
    me.update()
    return int(sel.sum())


def _mesh_poll(cls, context, *then):
    from .ops_materials import mesh_poll
    return mesh_poll(cls, context, *then)


def select_codes(ob, wanted, extend=False) -> tuple[int, int]:
    """Select the faces of `ob` whose code (face_codes) is one of `wanted` (and, unless `extend`,
    deselect the others): (faces of those codes, faces selected now)."""
    codes, _ = face_codes(ob)
    mask = np.isin(codes, wanted)
    return int(np.count_nonzero(mask)), select_faces(ob, mask, extend)


class SSMC_OT_select_code(bpy.types.Operator):
    """Select the faces of the active terrain that carry this SSMC code"""
    bl_idname = "ssmc.select_code"
    bl_label = "Select Faces by Code"
    bl_options = {"REGISTER", "UNDO"}

    code: IntProperty(name="Code", default=0, min=-1, description="SSMC code (-1: faces without one)")
    extend: BoolProperty(name="Extend", default=False, description="Add to the current selection")

    @classmethod
    def poll(cls, context):
        return _mesh_poll(cls, context)

    def execute(self, context):
        ob = context.active_object
        found, n = select_codes(ob, [self.code], self.extend)
        ob.ssmc_codes.code = max(0, self.code)
        self.report({"INFO"}, f"{found} face(s) of code {self.code}; {n} selected on '{ob.name}'")
        return {"FINISHED"}


class SSMC_OT_select_class(bpy.types.Operator):
    """Select the faces of the active terrain whose SSMC code belongs to this library class"""
    bl_idname = "ssmc.select_class"
    bl_label = "Select Faces by Class"
    bl_options = {"REGISTER", "UNDO"}

    klass: EnumProperty(name="Class", items=CLASS_ITEMS[1:], description="Library class")
    extend: BoolProperty(name="Extend", default=False, description="Add to the current selection")

    @classmethod
    def poll(cls, context):
        return _mesh_poll(cls, context)

    def execute(self, context):
        from .props import library as _library
        ob = context.active_object
        try:
            lib = _library(context.scene)
        except SSMCInputError as exc:
            self.report({"ERROR"}, f"Select Faces by Class: {exc}")
            return {"CANCELLED"}
        wanted = [e.code for e in lib if e.klass == self.klass]
        found, n = select_codes(ob, wanted, self.extend)
        ob.ssmc_codes.klass = self.klass
        self.report({"INFO"}, f"{found} face(s) of class {self.klass} (codes {wanted}); {n} selected")
        return {"FINISHED"}


class SSMC_OT_sync_codes(bpy.types.Operator):
    """Write each face's ssmc_code attribute from its material slot's SSMC material"""
    bl_idname = "ssmc.sync_codes"
    bl_label = "Sync Codes from Materials"
    bl_options = {"REGISTER", "UNDO"}

    @classmethod
    def poll(cls, context):
        return _mesh_poll(cls, context, (lambda c: c.active_object.mode != "EDIT", "Switch to Object Mode first"))

    def execute(self, context):
        ob = context.active_object
        me = ob.data
        attr_codes, by_mat = face_codes(ob)
        a = me.attributes.get(ATTR)
        if a is not None and _code_attr(me) is None:
            self.report({"ERROR"}, f"'{ob.name}': attribute {ATTR} is {a.data_type} on {a.domain}, not INT on FACE "
                                   "(field ssmc_code)")
            return {"CANCELLED"}
        changed = int(np.count_nonzero(attr_codes != by_mat)) if a is not None else len(by_mat)
        if a is None:
            a = me.attributes.new(ATTR, "INT", "FACE")
        a.data.foreach_set("value", by_mat.astype(np.int32))
        me.update()
        self.report({"INFO"}, f"'{ob.name}': ssmc_code of {changed} face(s) updated from their materials")
        return {"FINISHED"}


def draw_codes(layout, context):
    ob = context.active_object
    if ob is None or ob.type != "MESH":
        layout.label(text="Select a terrain (mesh) to see its SSMC codes", icon="INFO")
        return
    from .props import library as _library
    try:
        lib = _library(context.scene)
    except SSMCInputError as exc:
        layout.label(text=f"Library: {exc}"[:100], icon="ERROR")
        lib = None
    nfaces = len(ob.data.polygons)
    if ob.mode == "EDIT":
        import bmesh
        bm = bmesh.from_edit_mesh(ob.data)
        f = bm.faces.active
        if f is None or not f.select:
            layout.label(text="Active face: none (click a face)", icon="FACESEL")
        else:
            layer = bm.faces.layers.int.get(ATTR)
            code = int(f[layer]) if layer is not None else int(material_codes(ob, [f.material_index])[0])
            layout.label(text=f"Active face {f.index}: code {code}, {_entry_name(lib, code)}", icon="FACESEL")
        nfaces = len(bm.faces)
        if nfaces > EDIT_COUNT_LIMIT:
            layout.label(text=f"{nfaces} faces: the table is shown in Object Mode", icon="INFO")
            return
    codes, by_mat = face_codes(ob)
    row = layout.row(align=True)
    row.prop(ob.ssmc_codes, "klass", text="")
    op = row.operator(SSMC_OT_select_class.bl_idname, text="Select Class", icon="RESTRICT_SELECT_OFF")
    op.klass = ob.ssmc_codes.klass
    col = layout.column(align=True)
    head = col.row()
    for t in ("Code", "Entry", "Class", "Faces", ""):
        head.label(text=t)
    counts = code_counts(codes)
    for code, n in counts:
        r = col.row()
        r.label(text=str(code))
        r.label(text=_entry_name(lib, code))
        r.label(text=_entry_class(lib, code))
        r.label(text=str(n))
        r.operator(SSMC_OT_select_code.bl_idname, text="", icon="RESTRICT_SELECT_OFF").code = code
    layout.label(text=f"{nfaces} faces, {len(counts)} code(s)")
    if _code_attr(ob.data) is not None or ob.mode == "EDIT":
        bad = int(np.count_nonzero(codes != by_mat))
        if bad:
            layout.label(text=f"{bad} face(s): ssmc_code differs from the material", icon="ERROR")
            layout.operator(SSMC_OT_sync_codes.bl_idname, icon="FILE_REFRESH")


def _entry_name(lib, code) -> str:
    if code < 0:
        return "(no SSMC material)"
    if lib is None or code not in lib:
        return "(not in the library)"
    return lib.get(code).name


def _entry_class(lib, code) -> str:
    return lib.get(code).klass if lib is not None and code >= 0 and code in lib else "-"


class VIEW3D_PT_ssmc_codes(bpy.types.Panel):
    bl_label = "SSMC Codes"
    bl_idname = "VIEW3D_PT_ssmc_codes"
    bl_space_type = "VIEW_3D"
    bl_region_type = "UI"
    bl_category = "SSMC"

    def draw(self, context):
        draw_codes(self.layout, context)


CLASSES = (SSMC_OT_select_code, SSMC_OT_select_class, SSMC_OT_sync_codes, VIEW3D_PT_ssmc_codes)
