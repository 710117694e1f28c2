"""Blender layer: operators, panels, node building, scene setup. Imports bpy; thin over `core`.

Registration: every module in `MODULES` exposes `CLASSES` (a tuple of bpy classes, registered in
order and unregistered in reverse) and optionally `register_extra()` / `unregister_extra()` (menus,
properties, handlers). Failures are raised, never swallowed: if anything fails half-way, what was
registered so far is unregistered again and the original exception propagates, so a broken install
is loud and leaves nothing behind. `register()` then `unregister()` twice in a row leaves nothing
behind either (tests/blender/test_foundation_register.py).
"""
from __future__ import annotations

import importlib

# Blender-layer modules that register something, in order. Each feature adds its own one-line entry.
MODULES: list[str] = [
    "props",  # scene.ssmc (shader settings, library paths): first, others read it
    "ops_about",
    "ops_terrain",
    "ops_render",
    "ops_fit",
    "ops_materials",
    "props_ui",       # scene.ssmc_browser, material.ssmc_entry, object.ssmc_codes (issue #18)
    "ops_browser",    # library browser with thumbnails
    "ops_codes",      # codes on terrain: select by code/class, face counts, sync
]

# What is registered now, in registration order: ("class", cls) or ("extra", module).
_registered: list[tuple[str, object]] = []


def _modules():
    return [importlib.import_module(f"{__name__}.{m}") for m in MODULES]


def register():
    import bpy
    if _registered:  # registered already (e.g. a script reload): start clean
        unregister()
    try:
        for mod in _modules():
            for cls in getattr(mod, "CLASSES", ()):
                bpy.utils.register_class(cls)
                _registered.append(("class", cls))
            extra = getattr(mod, "register_extra", None)
            if extra is not None:
                extra()
                _registered.append(("extra", mod))
    except BaseException:
        _unregister_all(raise_errors=False)  # undo the part that succeeded, then fail loudly
        raise


def unregister():
    _unregister_all(raise_errors=True)


def _unregister_all(raise_errors: bool):
    import bpy
    first_error = None
    while _registered:
        kind, obj = _registered.pop()
        try:
            if kind == "class":
                bpy.utils.unregister_class(obj)
            else:
                fn = getattr(obj, "unregister_extra", None)
                if fn is not None:
                    fn()
        except Exception as exc:  # keep unregistering the rest; re-raised below
            if first_error is None:
                first_error = exc
    if first_error is not None and raise_errors:
        raise first_error
