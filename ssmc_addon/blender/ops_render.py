"""Artist-facing band rendering: 3D View sidebar tab "SSMC", panel "SSMC Band Render".

- `scene.ssmc_render` (SSMCRenderSettings): sensor preset, sun azimuth/elevation, view zenith and
  azimuth, projection, resolution, ground sample distance, samples, seed, allow large (render over
  the size budget), output directory.
- `ssmc.setup_sun_camera` ("Set Up Sun & Camera", undoable): creates/updates the "SSMC Sun" lamp,
  the "SSMC Camera" framing every object that uses an SSMC material, the black "SSMC World" and
  the deterministic Cycles settings (blender.scene_setup).
- `ssmc.render_bands` ("Render SSMC Bands"): renders the current scene's SSMC materials in the
  preset's bands (ceil(bands/3) Cycles passes, progress bar) and writes radiance.exr, render.json
  and preview.png into the output directory, exactly as the `render` command does. Sun direction
  and camera are read from the scene (the SSMC Sun lamp, or the only Sun lamp, and the scene
  camera). The sun lamp's colour/strength and the render output settings are restored afterwards;
  the SSMC materials keep the last pass's band values (rebuild them from the material panel).
  It holds the output directory's lock while it renders (another render into it is refused) and
  works in a private folder inside it (core.files.atomic.output_run).
Errors (no SSMC material, no sun, sun below the horizon, unknown code) are reported, not raised.
"""
from __future__ import annotations

import hashlib
import json
import math

import bpy
import numpy as np
from bpy.props import BoolProperty, EnumProperty, FloatProperty, IntProperty, IntVectorProperty, PointerProperty, StringProperty

from ..core.physics.geometry import sun_vector
from ..core.render.rendermethods import SHADER_SKY_VIEW
from ..core.sensing.sensor import PRESETS
from ..errors import SSMCInputError


_PRESET_ITEMS = [(k, k, v["description"]) for k, v in PRESETS.items()]


class SSMCRenderSettings(bpy.types.PropertyGroup):
    preset: EnumProperty(name="Sensor", items=_PRESET_ITEMS, default="multispectral",
                         description="Band set (core.sensing.sensor presets)")
    sun_azimuth_deg: FloatProperty(name="Sun Azimuth", default=135.0, min=-360.0, max=360.0,
                                   description="Degrees clockwise from north (+Y)")
    sun_elevation_deg: FloatProperty(name="Sun Elevation", default=45.0, min=0.1, max=90.0,
                                     description="Degrees above the horizon")
    view_zenith_deg: FloatProperty(name="View Zenith", default=0.0, min=0.0, max=89.0,
                                   description="Sensor zenith angle, degrees (0 = nadir)")
    view_azimuth_deg: FloatProperty(name="View Azimuth", default=0.0, min=-360.0, max=360.0,
                                    description="Sensor azimuth seen from the ground, degrees clockwise from north")
    projection: EnumProperty(name="Projection", items=[("orthographic", "Orthographic", ""),
                                                       ("perspective", "Perspective", "")],
                             default="orthographic")
    resolution: IntVectorProperty(name="Resolution", size=2, default=(256, 256), min=1, max=16384,
                                  description="Image width and height, pixels")
    gsd_m: FloatProperty(name="GSD", default=0.0, min=0.0, unit="LENGTH",
                         description="Ground sample distance, m per pixel (0 = fit the terrain)")
    samples: IntProperty(name="Samples", default=4, min=1, max=65536,
                         description="Cycles samples per pixel (the sun term is noise-free; samples antialias)")
    seed: IntProperty(name="Seed", default=0, min=0)
    allow_large: BoolProperty(name="Allow Large", default=False,
                              description="Render even when the size estimate (pixels, memory, time) is over the "
                                          "budget of docs/render.md")
    directory: StringProperty(name="Output", subtype="DIR_PATH", default="//ssmc_render/",
                              description="Directory for radiance.exr, render.json, preview.png")


def _terrain_objects(scene):
    out = []
    for ob in scene.objects:
        if ob.type == "MESH" and any(s.material is not None and "ssmc_code" in s.material for s in ob.material_slots):
            out.append(ob)
    return out


def _cfg_raw(st, codes):
    return {"name": "blender-scene",
            "terrain": {"default_code": int(codes[0])},
            "sun": {"azimuth_deg": float(st.sun_azimuth_deg), "elevation_deg": float(st.sun_elevation_deg)},
            "sensor": {"preset": st.preset},
            "camera": {"projection": st.projection, "view_zenith_deg": float(st.view_zenith_deg),
                       "view_azimuth_deg": float(st.view_azimuth_deg),
                       "resolution": [int(st.resolution[0]), int(st.resolution[1])],
                       "gsd_m": float(st.gsd_m) if st.gsd_m > 0 else None},
            "render": {"samples": int(st.samples), "seed": int(st.seed),
                       "allow_large": bool(getattr(st, "allow_large", False))}}


def _poll_terrain(cls, context) -> bool:
    """poll(): the scene needs an object with an SSMC material (says why not in the tooltip)."""
    if not _terrain_objects(context.scene):
        cls.poll_message_set("no object with an SSMC material in the scene (import a terrain or assign one)")
        return False
    return True


def _sun_from_scene(scene):
    from .scene_setup import SUN_NAME
    ob = scene.objects.get(SUN_NAME)
    if ob is None:
        suns = [o for o in scene.objects if o.type == "LIGHT" and o.data.type == "SUN"]
        if len(suns) != 1:
            raise SSMCInputError("the scene needs the 'SSMC Sun' lamp or exactly one Sun lamp "
                                 "(use Set Up Sun & Camera)", entry=scene.name, field="sun")
        ob = suns[0]
    z = np.array(ob.matrix_world.col[2][:3], dtype=float)
    z /= np.linalg.norm(z)
    if z[2] <= 0.0:
        raise SSMCInputError("the sun lamp points upwards: the sun is below the horizon", entry=ob.name,
                             field="rotation")
    az = math.degrees(math.atan2(z[0], z[1])) % 360.0
    el = math.degrees(math.asin(min(1.0, z[2])))
    return ob, z, az, el


def _camera_info(scene):
    cam = scene.camera
    if cam is None or cam.type != "CAMERA":
        raise SSMCInputError("the scene has no camera (use Set Up Sun & Camera)", entry=scene.name, field="camera")
    back = np.array(cam.matrix_world.col[2][:3], dtype=float)
    back /= np.linalg.norm(back)
    zen = math.degrees(math.acos(max(-1.0, min(1.0, back[2]))))
    az = math.degrees(math.atan2(back[0], back[1])) % 360.0
    resx, resy = scene.render.resolution_x, scene.render.resolution_y
    info = {"projection": "orthographic" if cam.data.type == "ORTHO" else "perspective",
            "view_zenith_deg": zen, "view_azimuth_deg": az, "to_view_world": [float(x) for x in back],
            "resolution_px": [resx, resy], "location_m": [float(x) for x in cam.matrix_world.translation],
            "camera": cam.name}
    if cam.data.type == "ORTHO":
        info["gsd_m"] = float(cam.data.ortho_scale / max(resx, resy))
        info["gsd_note"] = "pixel size on a plane perpendicular to the view direction"
    return back, info


class SSMC_OT_setup_sun_camera(bpy.types.Operator):
    """Create or update the SSMC sun, camera, black world and Cycles settings from the SSMC panel"""
    bl_idname = "ssmc.setup_sun_camera"
    bl_label = "Set Up Sun & Camera"
    bl_options = {"REGISTER", "UNDO"}

    @classmethod
    def poll(cls, context):
        return _poll_terrain(cls, context)

    def execute(self, context):
        from . import scene_setup
        scene = context.scene
        st = scene.ssmc_render
        obs = _terrain_objects(scene)
        if not obs:
            self.report({"ERROR"}, "no object with an SSMC material in the scene (import a terrain first)")
            return {"CANCELLED"}
        cfg_render = {"samples": st.samples, "seed": st.seed, "max_bounces": 0, "threads": 0,
                      "shader_method": getattr(getattr(scene, "ssmc", None), "shader_method", "svm").lower()}
        scene_setup.setup_world(scene)
        scene_setup.setup_sun(scene, sun_vector(st.sun_azimuth_deg, st.sun_elevation_deg))
        scene_setup.setup_render(scene, {**cfg_render, "threads": max(1, scene.render.threads)}, tuple(st.resolution))
        scene.render.threads_mode = "AUTO"
        cam_cfg = {"projection": st.projection, "view_zenith_deg": st.view_zenith_deg,
                   "view_azimuth_deg": st.view_azimuth_deg % 360.0, "gsd_m": st.gsd_m if st.gsd_m > 0 else None,
                   "altitude_m": None, "fov_deg": 30.0}
        _cam, info = scene_setup.setup_camera(scene, cam_cfg, scene_setup.terrain_bounds(obs), tuple(st.resolution))
        self.report({"INFO"}, f"SSMC sun at azimuth {st.sun_azimuth_deg:.1f}, elevation {st.sun_elevation_deg:.1f} deg; "
                              f"{info['projection']} camera, GSD {info['gsd_m']:.3g} m")
        return {"FINISHED"}


class SSMC_OT_render_bands(bpy.types.Operator):
    """Render the scene's SSMC materials in the sensor bands to a multi-band radiance OpenEXR
    (W m^-2 sr^-1 um^-1) with render.json and an sRGB preview"""
    bl_idname = "ssmc.render_bands"
    bl_label = "Render SSMC Bands"
    bl_options = {"REGISTER", "UNDO"}   # the materials keep the last pass's band values: undo restores them

    @classmethod
    def poll(cls, context):
        return _poll_terrain(cls, context)

    def execute(self, context):
        try:
            paths = render_current_scene(context, report=self.report)
        except SSMCInputError as exc:
            self.report({"ERROR"}, str(exc))
            return {"CANCELLED"}
        self.report({"INFO"}, f"SSMC bands written: {paths.get('exr') or paths.get('geotiff') or paths.get('envi') or paths['json']}")
        return {"FINISHED"}


def render_current_scene(context, report=None) -> dict:
    """What `ssmc.render_bands` does (also callable from scripts). Returns the output paths."""
    from pathlib import Path

    from ..core.physics.illumination import scene_illumination
    from ..core.materials.library import load_library
    from ..core.render.scene import validate_scene
    from ..core.sensing.sensor import to_bandset
    from . import render
    from ..core.render import renderplan
    from .props import library_path_list
    scene = context.scene
    st = scene.ssmc_render
    mats = render.ssmc_materials(scene)
    if not mats:
        raise SSMCInputError("no object with an SSMC material in the scene (import a terrain first)",
                             entry=scene.name, field="materials")
    sun_ob, to_sun, az, el = _sun_from_scene(scene)
    raw = _cfg_raw(st, sorted(mats))
    raw["sun"] = {"azimuth_deg": az, "elevation_deg": el}
    ss = getattr(scene, "ssmc", None)
    if ss is not None:
        raw["render"].update({"shader_method": str(ss.shader_method).lower(), "h_function": str(ss.h_function),
                              "prune_tolerance": float(ss.prune_tolerance),
                              "lut_tolerance": float(getattr(ss, "lut_tolerance", 1e-3))})
    raw["render"]["threads"] = max(1, scene.render.threads)
    raw["render"]["sky_view"] = SHADER_SKY_VIEW      # the artist's meshes carry no DEM sky-view factor
    cfg = validate_scene(raw, file=bpy.data.filepath or None)
    bands = to_bandset(cfg["sensor"]["resolved_bands"])
    il = scene_illumination(cfg, bands)
    lib = load_library(library_path_list(scene) or None)
    entries = {code: lib.get(code) for code in sorted(mats)}
    for code, e in entries.items():
        e.params(bands)    # the entry must resample to every band (raises naming the band)
    to_view, cam_info = _camera_info(scene)
    scene.cycles.samples = int(st.samples)
    scene.cycles.seed = int(st.seed)
    job = renderplan.job_for(cfg.data, bands, il, entries, to_sun)
    job.sun_name = sun_ob.name
    out_dir = Path(bpy.path.abspath(st.directory or "//ssmc_render/"))
    lamp = sun_ob.data
    saved = (tuple(lamp.color), lamp.energy)
    from ..core.files.outputs import check_scene_outputs_spare_inputs
    check_scene_outputs_spare_inputs(cfg, out_dir)    # before rendering: no output over an input or a file not ours
    from ..core.files.atomic import output_run
    with output_run(out_dir, what="render (Blender)", field="directory") as run:   # lock + private folder
        try:
            rendered = render.render_bands(scene, job, workdir=run.dir)
        finally:
            lamp.color, lamp.energy = saved
        from ..core.render.rendermethods import choose_method
        from ..core.files.outputs import jsonable
        from ..core.render.renderrun import finish
        rendered.method = dict(zip(("method", "method_reason"), choose_method(cfg["render"])))
        objs = sorted(f"{o.name}:{len(o.data.vertices)}" for o in _terrain_objects(scene))
        d = cfg.to_dict()
        d["terrain"] = {"objects": objs}
        h = hashlib.sha256(json.dumps(d, sort_keys=True, default=str).encode()).hexdigest()
        block = {"name": scene.name, "description": "rendered from the Blender scene (ssmc.render_bands)",
                 "file": bpy.data.filepath or None, "hash": h, "resolved": jsonable(d)}
        return finish(out_dir, rendered, cfg.data, block, bands, il, entries, to_sun, to_view, cam_info,
                      run=run, blender_version=bpy.app.version_string)


class VIEW3D_PT_ssmc_render(bpy.types.Panel):
    bl_label = "SSMC Band Render"
    bl_idname = "VIEW3D_PT_ssmc_render"
    bl_space_type = "VIEW_3D"
    bl_region_type = "UI"
    bl_category = "SSMC"

    def draw(self, context):
        st = context.scene.ssmc_render
        lay = self.layout
        lay.use_property_split = True
        col = lay.column(align=True)
        col.prop(st, "sun_azimuth_deg")
        col.prop(st, "sun_elevation_deg")
        col = lay.column(align=True)
        col.prop(st, "projection")
        col.prop(st, "view_zenith_deg")
        col.prop(st, "view_azimuth_deg")
        col.prop(st, "resolution")
        col.prop(st, "gsd_m")
        lay.operator(SSMC_OT_setup_sun_camera.bl_idname, icon="LIGHT_SUN")
        col = lay.column(align=True)
        col.prop(st, "preset")
        n = len(PRESETS[st.preset]["bands"])
        col.label(text=f"{n} bands, {math.ceil(n / 3)} Cycles passes")
        col.prop(st, "samples")
        col.prop(st, "seed")
        col.prop(st, "allow_large")
        col.prop(st, "directory")
        lay.operator(SSMC_OT_render_bands.bl_idname, icon="RENDER_STILL")


CLASSES = (SSMCRenderSettings, SSMC_OT_setup_sun_camera, SSMC_OT_render_bands, VIEW3D_PT_ssmc_render)


def register_extra():
    bpy.types.Scene.ssmc_render = PointerProperty(type=SSMCRenderSettings, name="SSMC Render")


def unregister_extra():
    if hasattr(bpy.types.Scene, "ssmc_render"):
        del bpy.types.Scene.ssmc_render
