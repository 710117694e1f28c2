"""The library browser: a grid of Cycles-rendered thumbnails in the SSMC sidebar tab and in the
material properties, with search, class filter and the chosen entry's parameters, bands and
provenance below (settings: ``scene.ssmc_browser``, blender.props_ui).

- ``ssmc.build_previews`` ("Build Previews"): renders the thumbnails missing from the cache
  (blender.previews.build_thumbnails; ``force`` renders all again), with progress in the status
  bar and the terminal. It leaves the .blend as it was (its temporary preview scene is removed),
  so it has no undo step of its own.
- ``ssmc.browser_assign`` ("Assign Chosen"): what ``ssmc.assign_material`` does
  (``ops_materials.assign_entry``), with the browser's chosen code (undoable; the object, or the
  selected faces in Edit Mode).
The panels never render: a missing thumbnail shows a plain icon until Build Previews runs. A
broken or missing library file is a message in the panel, never a traceback.
"""
from __future__ import annotations

import bpy
from bpy.props import BoolProperty

from ..errors import SSMCInputError
from .progress import operator_progress


class SSMC_OT_build_previews(bpy.types.Operator):
    """Render the library thumbnails (Cycles, the entry's own shader on a sphere) that are not cached yet"""
    bl_idname = "ssmc.build_previews"
    bl_label = "Build Previews"
    bl_options = {"REGISTER"}

    force: BoolProperty(name="Rebuild All", default=False,
                        description="Render every thumbnail again, also those already cached")

    def execute(self, context):
        from .props import library as _library
        from .previews import build_thumbnails
        try:
            lib = _library(context.scene)
            with operator_progress(context, "SSMC previews") as progress:
                def both(frac, msg):
                    progress(frac, msg)
                    print(f"SSMC previews: {msg}")
                res = build_thumbnails(list(lib), force=self.force, progress=both)
        except SSMCInputError as exc:
            self.report({"ERROR"}, f"Build Previews: {exc}")
            return {"CANCELLED"}
        except OSError as exc:
            self.report({"ERROR"}, f"Build Previews: cannot write the thumbnail cache: {exc}")
            return {"CANCELLED"}
        for code, msg in res["failed"].items():
            self.report({"WARNING"}, f"SSMC previews: no thumbnail for {code}: {msg}")
        self.report({"INFO"}, f"SSMC previews: {len(res['built'])} rendered, {len(res['cached'])} cached, "
                              f"{len(res['failed'])} failed ({res['seconds']:.1f} s) in {res['folder']}")
        return {"FINISHED"}


class SSMC_OT_browser_assign(bpy.types.Operator):
    """Assign the entry chosen in the SSMC browser to the active object (or its selected faces in Edit Mode)"""
    bl_idname = "ssmc.browser_assign"
    bl_label = "Assign Chosen"
    bl_options = {"REGISTER", "UNDO"}

    @classmethod
    def poll(cls, context):
        from .ops_materials import mesh_poll
        return mesh_poll(cls, context, (lambda c: c.scene.ssmc_browser.code >= 0,
                                        "Choose an entry in the SSMC browser first"))

    def execute(self, context):
        from .ops_materials import assign_entry
        try:
            msg = assign_entry(context, context.scene.ssmc_browser.code)
        except SSMCInputError as exc:
            self.report({"ERROR"}, f"Assign Chosen: {exc}")
            return {"CANCELLED"}
        self.report({"INFO"}, msg)
        return {"FINISHED"}


def draw_browser(layout, context):
    from .props import library as _library
    from .ops_materials import draw_entry_details, draw_library_problems
    st = context.scene.ssmc_browser
    if draw_library_problems(layout, context.scene):
        return
    row = layout.row(align=True)
    row.prop(st, "search", text="", icon="VIEWZOOM")
    row.prop(st, "klass", text="")
    try:
        lib = _library(context.scene)
        from .props_ui import browser_entries
        shown = browser_entries(context)
    except SSMCInputError as exc:
        layout.label(text=f"Library: {exc}"[:100], icon="ERROR")
        return
    if not shown:
        layout.label(text="No entry matches the search and class", icon="INFO")
    else:
        layout.template_icon_view(st, "entry", show_labels=True, scale=5.0, scale_popup=4.0)
        layout.label(text=f"{len(shown)} of {len(lib)} entries")
    from ..core.materials.previews import thumbnail_path
    from .previews import cache_folder
    folder = cache_folder()
    missing = sum(not thumbnail_path(folder, e).is_file() for e in shown)
    if missing:
        layout.label(text=f"{missing} thumbnail(s) not built yet: Build Previews", icon="INFO")
    row = layout.row(align=True)
    row.operator(SSMC_OT_build_previews.bl_idname, icon="RENDER_STILL")
    row.operator(SSMC_OT_browser_assign.bl_idname, icon="MATERIAL")
    if st.code < 0:
        layout.label(text="Choose an entry to see its parameters", icon="INFO")
        return
    try:
        entry = lib.get(st.code)
    except SSMCInputError as exc:
        layout.label(text=f"code {st.code}: {exc}"[:100], icon="ERROR")
        return
    draw_entry_details(layout, entry)


class VIEW3D_PT_ssmc_browser(bpy.types.Panel):
    bl_label = "SSMC Library"
    bl_idname = "VIEW3D_PT_ssmc_browser"
    bl_space_type = "VIEW_3D"
    bl_region_type = "UI"
    bl_category = "SSMC"

    def draw(self, context):
        draw_browser(self.layout, context)


class MATERIAL_PT_ssmc_browser(bpy.types.Panel):
    bl_label = "SSMC Library"
    bl_idname = "MATERIAL_PT_ssmc_browser"
    bl_space_type = "PROPERTIES"
    bl_region_type = "WINDOW"
    bl_context = "material"
    bl_options = {"DEFAULT_CLOSED"}

    @classmethod
    def poll(cls, context):
        ob = getattr(context, "object", None)
        return ob is not None and ob.type == "MESH"

    def draw(self, context):
        draw_browser(self.layout, context)


CLASSES = (SSMC_OT_build_previews, SSMC_OT_browser_assign, VIEW3D_PT_ssmc_browser, MATERIAL_PT_ssmc_browser)


def unregister_extra():
    from .previews import release_collection
    release_collection()


def register_extra():
    pass
