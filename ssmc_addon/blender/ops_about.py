"""`SSMC: About / Check Dependencies` operator (foundation).

Reports the add-on version, the Blender version and whether each bundled runtime dependency
(scipy, colour-science, OpenEXR, tifffile, imagecodecs, matplotlib, pyproj with its PROJ
version) imports, with its version: the first thing to
run when an install misbehaves, and a provenance line for bug reports. The result is also kept on
the window manager as `wm["ssmc_about"]` (a JSON string) so scripts and tests can read it.
"""
from __future__ import annotations

import importlib
import json
import sys

import bpy

#: import name -> distribution name, the runtime packages the extension bundles (never numpy).
BUNDLED = {"scipy": "scipy", "colour": "colour-science", "OpenEXR": "OpenEXR",
           "tifffile": "tifffile", "imagecodecs": "imagecodecs", "matplotlib": "matplotlib",
           "pyproj": "pyproj"}


def environment_report() -> dict:
    """Versions of the add-on, Blender, Python, numpy and each bundled dependency (None if missing)."""
    from .. import __version__
    import numpy
    deps = {}
    for mod, dist in BUNDLED.items():
        try:
            m = importlib.import_module(mod)
            deps[dist] = str(getattr(m, "__version__", None) or _dist_version(dist))
        except Exception as exc:  # reported, not hidden: the operator turns it into an ERROR
            deps[dist] = None
            deps[f"{dist}_error"] = f"{type(exc).__name__}: {exc}"
    if deps.get("pyproj"):
        import pyproj
        deps["PROJ"] = pyproj.proj_version_str        # the PROJ library inside the pyproj wheel
    return {"ssmc_addon": __version__, "blender": bpy.app.version_string,
            "python": sys.version.split()[0], "numpy": numpy.__version__, "dependencies": deps}


def _dist_version(dist: str) -> str:
    import importlib.metadata as md
    return md.version(dist)


class SSMC_OT_about(bpy.types.Operator):
    """Show the SSMC terrain version and check that its bundled dependencies import"""
    bl_idname = "ssmc.about"
    bl_label = "SSMC: About / Check Dependencies"
    bl_options = {"REGISTER"}

    def execute(self, context):
        rep = environment_report()
        context.window_manager["ssmc_about"] = json.dumps(rep)
        missing = [d for d in BUNDLED.values() if rep["dependencies"].get(d) is None]
        line = (f"SSMC terrain {rep['ssmc_addon']} on Blender {rep['blender']} (Python {rep['python']}, "
                f"numpy {rep['numpy']}): "
                + ", ".join(f"{d} {v}" for d, v in rep["dependencies"].items()
                            if not d.endswith("_error") and v))
        if missing:
            errs = "; ".join(rep["dependencies"][f"{d}_error"] for d in missing)
            self.report({"ERROR"}, f"{line}. Missing: {', '.join(missing)} ({errs})")
            return {"CANCELLED"}
        self.report({"INFO"}, line)
        return {"FINISHED"}


def _menu(self, context):
    self.layout.operator(SSMC_OT_about.bl_idname, icon="INFO")


CLASSES = (SSMC_OT_about,)


def register_extra():
    bpy.types.TOPBAR_MT_help.append(_menu)


def unregister_extra():
    bpy.types.TOPBAR_MT_help.remove(_menu)
