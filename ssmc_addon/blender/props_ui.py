"""The artist's settings kept in the .blend: PropertyGroups on the scene, the material and the object.

- ``scene.ssmc_browser`` (SSMCBrowserSettings): the library browser's ``search`` text (code, name
  or class), ``klass`` filter ("ALL" or a library class), ``entry`` (the thumbnail grid: an enum
  of the filtered entries whose number is code + 1) and ``code`` (the chosen entry's code, set
  when ``entry`` changes; what the panel shows and Assign uses).
- ``material.ssmc_entry`` (SSMCMaterialEntry): what the material was built from: ``code``,
  ``name``, ``klass``, ``library_file`` (the entry's file, absolute), ``content_hash``
  (core.materials.previews.entry_hash) -- recorded by Assign and Rebuild (``record_entry``), so a reopened
  file can say which library file it needs and whether the entry changed since.
- ``object.ssmc_codes`` (SSMCObjectCodes): the code (``code``) and class (``klass``) last used to
  select faces on this terrain in the codes panel.
``record_entry(material, entry)`` also makes sure of the real-time Principled BSDF beside the
Cycles material (``blender.realtime.ensure_realtime_output``: the EEVEE / viewport / glTF material,
docs/realtime.md), which sets the viewport display colour to its fitted base colour; an entry
that has no real-time output (no visible bands) keeps the entry's RGB directional-hemispherical
reflectance (core.materials.previews.viewport_rgb) as the viewport colour where it has R, G, B.
"""
from __future__ import annotations

import bpy

from . import realtime
from bpy.props import EnumProperty, IntProperty, PointerProperty, StringProperty

from ..core.materials.library_schema import CLASSES as LIBRARY_CLASSES
from ..errors import SSMCInputError

CLASS_ITEMS = [("ALL", "All classes", "Every class")] + [(c, c.capitalize(), f"Entries of class {c}")
                                                          for c in LIBRARY_CLASSES]
_ENTRY_ITEMS: dict = {"items": []}     # Blender needs the item strings kept alive by Python


def browser_entries(context):
    """The browser's entries after search and class filter (raises SSMCInputError for a broken
    or missing library file)."""
    from ..core.materials.previews import filter_entries
    from .props import library as _library
    st = context.scene.ssmc_browser
    return filter_entries(_library(context.scene), st.search, st.klass)


def _entry_items(self, context):
    from .previews import thumbnail_icon
    try:
        entries = browser_entries(context) if context is not None and context.scene is not None else []
    except SSMCInputError as exc:
        _ENTRY_ITEMS["items"] = [("-1", "(library error)", str(exc)[:200], "ERROR", 0)]
        return _ENTRY_ITEMS["items"]
    items = [(str(e.code), f"{e.code}: {e.name}", f"{e.klass} - {e.description}"[:200], thumbnail_icon(e),
              e.code + 1) for e in entries]
    _ENTRY_ITEMS["items"] = items or [("-1", "(no entry matches)", "", "INFO", 0)]
    return _ENTRY_ITEMS["items"]


def _entry_changed(self, context):
    try:
        code = int(self.entry)
    except (TypeError, ValueError):
        return
    if code >= 0 and self.code != code:
        self.code = code


class SSMCBrowserSettings(bpy.types.PropertyGroup):
    search: StringProperty(name="Search", default="", options={"TEXTEDIT_UPDATE"},
                           description="Show entries whose code, name or class contains this text")
    klass: EnumProperty(name="Class", items=CLASS_ITEMS, default="ALL",
                        description="Show only entries of this library class")
    entry: EnumProperty(name="Entry", items=_entry_items, update=_entry_changed,
                        description="SSMC library entry (thumbnail: Cycles render of its shader on a sphere)")
    code: IntProperty(name="Code", default=-1, min=-1,
                      description="SSMC code of the chosen entry (-1: none chosen)")


class SSMCMaterialEntry(bpy.types.PropertyGroup):
    code: IntProperty(name="Code", default=-1, min=-1, description="SSMC code the material was built from")
    name: StringProperty(name="Entry", default="", description="Library entry name")
    klass: StringProperty(name="Class", default="", description="Library class")
    library_file: StringProperty(name="Library File", default="", subtype="FILE_PATH",
                                 description="The library file the entry was read from (absolute path)")
    content_hash: StringProperty(name="Content Hash", default="",
                                 description="sha256 of the entry, preview recipe and shader declaration")


class SSMCObjectCodes(bpy.types.PropertyGroup):
    code: IntProperty(name="Code", default=0, min=0, description="SSMC code to select on this terrain")
    klass: EnumProperty(name="Class", items=CLASS_ITEMS[1:], default=LIBRARY_CLASSES[0],
                        description="Library class to select on this terrain")


def record_entry(material, entry) -> None:
    """Record what `material` was built from (material.ssmc_entry) and set its viewport colour."""
    from ..core.materials.previews import entry_hash, viewport_rgb
    rec = material.ssmc_entry
    rec.code = int(entry.code)
    rec.name = entry.name
    rec.klass = entry.klass
    rec.library_file = str(entry.source_file) if entry.source_file is not None else ""
    rec.content_hash = entry_hash(entry)
    material.diffuse_color = (*viewport_rgb(entry), 1.0)     # r_h(cos 45 deg) in R, G, B (linear)
    realtime.ensure_realtime_output(material, entry)          # the fitted Principled, if it has one


CLASSES = (SSMCBrowserSettings, SSMCMaterialEntry, SSMCObjectCodes)


def register_extra():
    bpy.types.Scene.ssmc_browser = PointerProperty(type=SSMCBrowserSettings, name="SSMC Browser")
    bpy.types.Material.ssmc_entry = PointerProperty(type=SSMCMaterialEntry, name="SSMC Entry")
    bpy.types.Object.ssmc_codes = PointerProperty(type=SSMCObjectCodes, name="SSMC Codes")


def unregister_extra():
    for t, name in ((bpy.types.Scene, "ssmc_browser"), (bpy.types.Material, "ssmc_entry"),
                    (bpy.types.Object, "ssmc_codes")):
        if hasattr(t, name):
            delattr(t, name)
