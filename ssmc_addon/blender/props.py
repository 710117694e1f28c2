"""Scene settings of the SSMC extension: ``scene.ssmc`` (a PropertyGroup), read by every feature.

Fields (units in the tooltips):
- ``shader_method``: "svm" (Cycles nodes; CPU and GPU), "osl" (OSL script; CPU only) or "lut"
  (nodes + a table baked per pass for an orthographic sensor; docs/shaders.md).
- ``h_function``: one of ``core.physics.hfunc.H_CHOICES`` ("exact", the default; "hapke2002"; "hapke1981",
  the paper's), with the descriptions declared there.
- ``prune_tolerance``: terms whose largest radiance in the scene is at most this fraction of
  J/pi (a white Lambertian surface facing the sun) in every band are left out (0 = keep all).
- ``sky_term`` / ``ao_samples``: uniform-sky term E_sky q(mu) x AO (approximate, docs/shaders.md).
- ``library_paths``: extra SSMC library files or folders, separated by ";" (the bundled library
  is always searched first); ``library_path_list(scene)`` splits them.
``shader_settings(scene)`` turns them into ``materials.ShaderSettings``.
"""
from __future__ import annotations

import bpy
from bpy.props import BoolProperty, EnumProperty, FloatProperty, IntProperty, PointerProperty, StringProperty

from ..core.physics import hfunc

# declared in core.physics.hfunc; at module level: bpy evaluates the annotations, and a comprehension
# inside one cannot see module names on Python 3.11
_H_ITEMS = [(m, *hfunc.H_CHOICES[m]) for m in hfunc.H_CHOICES]


class SSMCSceneSettings(bpy.types.PropertyGroup):
    shader_method: EnumProperty(
        name="Shader",
        description="How the Hapke-Shepard model is evaluated in Cycles",
        items=[("svm", "Nodes (SVM)", "Cycles shader nodes: CPU and GPU"),
               ("osl", "OSL", "Open Shading Language script: CPU only, compiled once per material"),
               ("lut", "Table (sensor view)", "Nodes reading the model baked per pass for the sun and an "
                "orthographic camera (fastest; falls back to Nodes for perspective cameras, the sky term, "
                "or when the table misses its tolerance)")],
        default="svm")
    h_function: EnumProperty(
        name="H-function",
        description="Chandrasekhar H-function used for multiple scattering",
        items=_H_ITEMS,
        default="exact")
    prune_tolerance: FloatProperty(
        name="Prune tolerance",
        description=("Leave out a term when its largest radiance in this scene is below this fraction "
                     "of J/pi (radiance of a white Lambertian surface facing the sun); 0 keeps every term"),
        default=1e-3, min=0.0, soft_max=0.05, precision=4)
    lut_tolerance: FloatProperty(
        name="Table tolerance",
        description=("Table shader: largest relative interpolation error of the baked table against the "
                     "physics core (measured at every build); above it the material uses the node group"),
        default=1e-3, min=1e-6, soft_max=0.01, precision=5)
    sky_term: BoolProperty(
        name="Sky light",
        description="Add the uniform-sky term E_sky q(mu) x ambient occlusion (an approximation)",
        default=False)
    ao_samples: IntProperty(
        name="AO samples", description="Ambient-occlusion samples for the sky term",
        default=16, min=1, max=1024)
    library_paths: StringProperty(
        name="Library paths",
        description="Extra SSMC library files or folders, separated by ';' (searched after the bundled one)",
        default="")


def library_path_list(scene) -> list[str]:
    """The scene's extra library paths (absolute, Blender-relative '//' resolved)."""
    raw = getattr(getattr(scene, "ssmc", None), "library_paths", "") or ""
    return [bpy.path.abspath(p.strip()) for p in raw.split(";") if p.strip()]


#: the last library loaded for the scene's paths and its (code, label, description) menu items
LIBRARY_CACHE: dict = {"key": None, "items": [], "library": None}


def library(scene, reload=False):
    """The SSMC library of the scene's settings (bundled + ``library_paths``), loaded once per set of
    paths (``reload`` forces it), with its menu items in ``LIBRARY_CACHE["items"]``."""
    from ..core.materials.library import load_library
    paths = tuple(library_path_list(scene))
    if reload or LIBRARY_CACHE["key"] != paths or LIBRARY_CACHE["library"] is None:
        try:
            lib = load_library(list(paths) or None)
        except BaseException:          # nothing cached: the next call (paths fixed or not) reads them again
            LIBRARY_CACHE.update(key=None, library=None)
            raise
        items = [(str(e.code), f"{e.code}: {e.name}", f"{e.klass} - {e.description}"[:200])
                 for e in sorted(lib, key=lambda e: e.code)]
        LIBRARY_CACHE.update(key=paths, library=lib, items=items or [("-1", "(library is empty)", "")])
    return LIBRARY_CACHE["library"]


def shader_settings(scene):
    from ..core.shading.shaderparams import ShaderSettings
    return ShaderSettings.from_any(scene.ssmc)


CLASSES = (SSMCSceneSettings,)


def register_extra():
    bpy.types.Scene.ssmc = PointerProperty(type=SSMCSceneSettings, name="SSMC")


def unregister_extra():
    if hasattr(bpy.types.Scene, "ssmc"):
        del bpy.types.Scene.ssmc
