"""Blender layer: operators, panels, node building, scene setup. Imports bpy; thin over `core`.

Registration: every module in `MODULES` exposes `CLASSES` (a tuple of bpy classes, registered in
order and unregistered in reverse) and optionally `register_extra()` / `unregister_extra()` (menus,
properties). Failures are raised, never swallowed; `register()` then `unregister()` twice in a row
leaves nothing behind.
"""
from __future__ import annotations

import importlib

# Blender-layer modules that register something, in order.
MODULES: list[str] = []

_registered: list = []


def _modules():
    return [importlib.import_module(f"{__name__}.{m}") for m in MODULES]


def register():
    import bpy
    if _registered:
        unregister()
    for mod in _modules():
        for cls in getattr(mod, "CLASSES", ()):
            bpy.utils.register_class(cls)
            _registered.append(cls)
        extra = getattr(mod, "register_extra", None)
        if extra is not None:
            extra()


def unregister():
    import bpy
    for mod in reversed(_modules()):
        extra = getattr(mod, "unregister_extra", None)
        if extra is not None:
            extra()
    while _registered:
        bpy.utils.unregister_class(_registered.pop())
