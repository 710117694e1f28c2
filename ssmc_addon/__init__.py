"""SSMC terrain: Hapke-Shepard materials for Cycles.

Layout: `core/` is bpy-free (numpy/scipy: physics, readers, library, fitting) and is the oracle
every shader, render and fit is tested against; `blender/` is the thin Blender layer (operators,
panels, node building, scene setup); `cli/` is the command line. Importing this package never
imports bpy; `register()` / `unregister()` do.
"""
__version__ = "0.1.0"


def register():
    from .blender import register as _register
    _register()


def unregister():
    from .blender import unregister as _unregister
    _unregister()
