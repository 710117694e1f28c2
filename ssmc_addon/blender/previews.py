"""Library thumbnails: rendered by Cycles from each entry's own Hapke-Shepard shader
(``materials.build_material``, SVM, exact H) on a unit sphere, cached on disk by content hash
(``core.materials.previews``: recipe, file names; the folder: ``cache_folder()``), shown through a Blender preview
collection (``bpy.utils.previews``).

``build_thumbnails(entries, folder=None, *, force=False, progress=None) -> dict``
    Render every entry whose ``<code>_<hash>.png`` is missing from the cache folder (all of them
    with ``force``), atomically (``core.files.atomic.atomic_path``); removes that code's thumbnails under
    another hash. Returns {"built": [codes], "cached": [codes], "failed": {code: message},
    "paths": {code: path}, "seconds": s}; an entry that cannot be shown in the preview bands
    (named bands only, core.materials.library) is "failed" with its SSMCInputError text, the others go on. Everything it makes in bpy.data to render (a private scene "SSMC Preview",
    sphere, lamp, camera, world, a temporary material per entry, node groups and tables new to
    the file) is removed again, also on an error: the user's .blend is left as it was.
``thumbnail_icon(entry, folder=None) -> int``
    The preview-collection icon id of the entry's cached thumbnail (0 when it is not built, or
    in a background session, where Blender makes no icons).
"""
from __future__ import annotations

import math
import time
from pathlib import Path

import numpy as np

import bpy

from ..core.materials import previews as P
from ..errors import SSMCInputError
from . import compat

SCENE_NAME = "SSMC Preview"
_PCOLL: dict = {"coll": None}


def _collection():
    if _PCOLL["coll"] is None:
        import bpy.utils.previews
        _PCOLL["coll"] = bpy.utils.previews.new()
    return _PCOLL["coll"]


def release_collection():
    if _PCOLL["coll"] is not None:
        import bpy.utils.previews
        bpy.utils.previews.remove(_PCOLL["coll"])
        _PCOLL["coll"] = None


def cache_folder() -> Path:
    """``$SSMC_PREVIEW_CACHE`` if set; installed as an extension, its user folder
    (``bpy.utils.extension_path_user``, what Blender's extension rules ask for) ``/previews``;
    else the user's cache folder (core.materials.previews.cache_dir)."""
    import os
    pkg = __package__ or ""
    if not os.environ.get(P.ENV_CACHE, "").strip() and pkg.startswith("bl_ext."):
        base = ".".join(pkg.split(".")[:3])          # bl_ext.<repository>.<extension id>
        return Path(bpy.utils.extension_path_user(base, path="previews", create=True))
    return P.cache_dir()


def thumbnail_icon(entry, folder=None) -> int:
    path = P.thumbnail_path(folder or cache_folder(), entry)
    if not path.is_file():
        return 0
    coll = _collection()
    key = path.name                       # the hash is in the name: a rebuilt entry gets a new icon
    item = coll.get(key) or coll.load(key, str(path), "IMAGE")
    return int(item.icon_id)


class _Snapshot:
    """Names of the datablocks that exist before the thumbnails are rendered, so that exactly
    what was added (and nothing of the user's) is removed afterwards."""
    KINDS = ("scenes", "objects", "meshes", "lights", "cameras", "worlds", "materials", "node_groups",
             "images", "texts")

    def __init__(self):
        self.before = {k: {d.name for d in getattr(bpy.data, k)} for k in self.KINDS}

    def remove_new(self):
        for k in self.KINDS:          # scenes and objects first: they hold users of the rest
            coll = getattr(bpy.data, k)
            for d in [d for d in coll if d.name not in self.before[k]]:
                try:
                    coll.remove(d)
                except (ReferenceError, RuntimeError):
                    pass


def _preview_scene():
    """The private preview scene: sphere, ortho camera from +Z, Sun lamp per RECIPE, black world."""
    r = P.RECIPE
    scene = bpy.data.scenes.new(SCENE_NAME)
    mesh = bpy.data.meshes.new(SCENE_NAME + " sphere")
    import bmesh
    bm = bmesh.new()
    bmesh.ops.create_uvsphere(bm, u_segments=64, v_segments=32, radius=1.0)
    bm.to_mesh(mesh)
    bm.free()
    mesh.polygons.foreach_set("use_smooth", [True] * len(mesh.polygons))
    mesh.update()
    sphere = bpy.data.objects.new(SCENE_NAME + " sphere", mesh)
    scene.collection.objects.link(sphere)
    cam_data = bpy.data.cameras.new(SCENE_NAME + " camera")
    cam_data.type = "ORTHO"
    cam_data.ortho_scale = 2.1
    cam = bpy.data.objects.new(SCENE_NAME + " camera", cam_data)
    cam.location = (0.0, 0.0, 10.0)
    scene.collection.objects.link(cam)
    scene.camera = cam
    lamp = bpy.data.lights.new(SCENE_NAME + " sun", "SUN")
    lamp.angle = 0.0
    lamp.energy = P.PREVIEW_J                           # J W m^-2 um^-1 in every preview band
    lamp.color = (1.0, 1.0, 1.0)
    sun = bpy.data.objects.new(SCENE_NAME + " sun", lamp)
    zen, az = math.radians(r["sun_zenith_deg"]), math.radians(r["sun_azimuth_deg"])
    to_sun = np.array([math.sin(zen) * math.sin(az), math.sin(zen) * math.cos(az), math.cos(zen)])
    sun.rotation_mode = "QUATERNION"
    from mathutils import Vector
    sun.rotation_quaternion = Vector(tuple(to_sun)).to_track_quat("Z", "Y")   # lamp +Z towards the sun
    scene.collection.objects.link(sun)
    world = bpy.data.worlds.new(SCENE_NAME + " world")
    wt = compat.set_material_use_nodes(world)
    bg = wt.nodes.get("Background") or wt.nodes.new("ShaderNodeBackground")
    bg.inputs["Strength"].default_value = 0.0
    scene.world = world
    rs = scene.render
    rs.engine = "CYCLES"
    rs.resolution_x = rs.resolution_y = int(r["size_px"])
    rs.resolution_percentage = 100
    rs.film_transparent = True
    rs.use_file_extension = False
    c = scene.cycles
    c.device = "CPU"
    c.samples = int(r["samples"])
    c.use_adaptive_sampling = False
    c.use_denoising = False
    c.max_bounces = c.diffuse_bounces = c.glossy_bounces = 0
    c.light_sampling_threshold = 0.0
    c.seed = 0
    scene.view_settings.view_transform = "Standard"
    scene.view_settings.look = "None"
    fmt = rs.image_settings
    if hasattr(fmt, "media_type"):
        fmt.media_type = "IMAGE"
    fmt.file_format = "PNG"
    fmt.color_mode = "RGBA"
    fmt.color_depth = "8"
    return scene, sphere, tuple(float(x) for x in to_sun)


def _render_one(scene, sphere, to_sun, entry, path):
    from ..core.files.atomic import atomic_path
    from . import materials
    from .cycles_io import quiet
    mat = bpy.data.materials.new(f"SSMC preview {entry.code}")
    materials.build_material(mat, entry.params(P.preview_bandset()),
                             {"j": (P.PREVIEW_J,) * 3, "wavelength_um": tuple(P.RECIPE["bands_um"])},
                             to_sun, {"method": P.RECIPE["method"], "h_function": P.RECIPE["h_function"]})
    sphere.data.materials.clear()
    sphere.data.materials.append(mat)
    with atomic_path(path) as tmp:
        scene.render.filepath = str(tmp)
        with quiet():
            bpy.ops.render.render(write_still=True, scene=scene.name)
        if not Path(tmp).is_file():
            raise RuntimeError(f"Cycles did not write the thumbnail {tmp}")


def build_thumbnails(entries, folder=None, *, force=False, progress=None) -> dict:
    """See the module doc. ``progress(fraction, message)`` after each entry."""
    folder = Path(folder or cache_folder())
    folder.mkdir(parents=True, exist_ok=True)
    entries = sorted(entries, key=lambda e: e.code)
    t0 = time.perf_counter()
    out = {"built": [], "cached": [], "failed": {}, "paths": {}, "folder": str(folder)}
    todo = []
    for e in entries:
        path = P.thumbnail_path(folder, e)
        out["paths"][e.code] = str(path)
        if path.is_file() and not force:
            out["cached"].append(e.code)
        else:
            todo.append((e, path))
    if todo:
        snap = _Snapshot()
        try:
            scene, sphere, to_sun = _preview_scene()
            for k, (e, path) in enumerate(todo):
                try:
                    _render_one(scene, sphere, to_sun, e, path)
                except SSMCInputError as exc:     # e.g. named bands only: no R, G, B values to show
                    out["failed"][e.code] = str(exc)
                    out["paths"].pop(e.code, None)
                    continue
                finally:
                    if progress:
                        progress((k + 1) / len(todo), f"thumbnail {k + 1}/{len(todo)}: {e.code} {e.name}")
                for old in P.stale_thumbnails(folder, e):
                    old.unlink(missing_ok=True)
                out["built"].append(e.code)
        finally:
            snap.remove_new()
    out["seconds"] = time.perf_counter() - t0
    return out
