"""Sun, camera, world and Cycles settings for an SSMC band render (thin over core.render.scene).

Conventions (docs/architecture.md, docs/render.md): +X east, +Y north, +Z up, metres; azimuths
clockwise from north. `sun_vector(az, el)` is the unit vector from the ground TO the sun;
`view_vector(zenith, az)` the unit vector from the ground TO the sensor.

- Sun: one Sun lamp "SSMC Sun", angle from the scene (default 0: collimated, so the direct term is
  noise-free), strength 1 W m^-2, white. The band irradiance J is applied by the SSMC materials
  (`blender.materials`), so one lamp serves every pass.
- Camera "SSMC Camera": orthographic looking along -view_vector with ortho_scale = gsd x the larger
  image side (every pixel is gsd metres on a plane perpendicular to the view), or perspective at
  altitude_m above the terrain centre with the horizontal fov_deg. Image up = north at nadir, the
  far side (projection of +Z) for oblique views.
- World "SSMC World": black (strength 0). Sky light is not a world light: the SSMC material adds
  its diffuse-sky term itself (shader engineer's mapping, docs/shaders.md), so no world light is
  reflected with the sun-BRDF colour.
- Cycles: CPU, fixed threads, `samples`, fixed `seed`, adaptive sampling, denoising and the light
  sampling threshold off, Box
  pixel filter of width 1 px (a pixel is the plain mean over its footprint), `max_bounces`,
  transparent film (alpha marks terrain), Standard view transform, passes Normal, Position,
  Material Index (IndexMA = SSMC code) and Depth.
Everything is created or reused by name: setting up twice leaves no `.001` copies.
"""
from __future__ import annotations

import math

import bpy
import numpy as np
from mathutils import Matrix, Vector

SUN_NAME = "SSMC Sun"
CAMERA_NAME = "SSMC Camera"
WORLD_NAME = "SSMC World"


from ..core.physics.geometry import view_vector  # noqa: E402


def _look_rotation(back: np.ndarray) -> Matrix:
    """Rotation whose local +Z is `back` (the camera looks along -Z); local +Y image up."""
    zc = Vector(back).normalized()
    up = Vector((0.0, 1.0, 0.0)) if abs(zc.z) > 1.0 - 1e-9 else Vector((0.0, 0.0, 1.0))
    yc = (up - up.dot(zc) * zc).normalized()
    xc = yc.cross(zc)
    return Matrix((xc, yc, zc)).transposed()


def _get_object(name, data, scene):
    ob = bpy.data.objects.get(name)
    if ob is not None and ob.data is not data:
        old = ob.data
        ob.data = data
        if old is not None and old.users == 0:
            _remove_data(old)
    if ob is None:
        ob = bpy.data.objects.new(name, data)
    if ob.name not in scene.collection.objects:
        scene.collection.objects.link(ob)
    return ob


def _remove_data(d):
    if isinstance(d, bpy.types.Light):
        bpy.data.lights.remove(d)
    elif isinstance(d, bpy.types.Camera):
        bpy.data.cameras.remove(d)


def setup_sun(scene, to_sun, angle_deg: float = 0.0):
    """Create/reuse the SSMC sun lamp pointing its light along -to_sun. Returns the object."""
    light = bpy.data.lights.get(SUN_NAME)
    if light is None or light.type != "SUN":
        if light is not None:
            light.name = SUN_NAME + " (old)"
        light = bpy.data.lights.new(SUN_NAME, "SUN")
    light.energy = 1.0                       # W m^-2 on a plane facing it (notes §1)
    light.color = (1.0, 1.0, 1.0)
    light.angle = math.radians(angle_deg)
    if hasattr(light, "use_shadow"):
        light.use_shadow = True
    ob = _get_object(SUN_NAME, light, scene)
    ob.matrix_world = _look_rotation(np.asarray(to_sun)).to_4x4()
    return ob


def terrain_bounds(objects) -> tuple[np.ndarray, np.ndarray]:
    """World-space (min, max) corners over the objects' bounding boxes."""
    pts = []
    for ob in objects:
        mw = ob.matrix_world
        pts.extend((mw @ Vector(c))[:] for c in ob.bound_box)
    a = np.asarray(pts, dtype=float)
    return a.min(axis=0), a.max(axis=0)


def setup_camera(scene, cam_cfg: dict, bounds, resolution):
    """Create/reuse the SSMC camera from the [camera] table. Returns (object, info dict)."""
    lo, hi = (np.asarray(b, dtype=float) for b in bounds)
    center = 0.5 * (lo + hi)
    v = view_vector(cam_cfg["view_zenith_deg"], cam_cfg["view_azimuth_deg"])
    rot = _look_rotation(v)
    xc, yc = np.array(rot.col[0][:3]), np.array(rot.col[1][:3])
    corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
    rel = corners - center
    ext_u = float(np.ptp(rel @ xc))
    ext_v = float(np.ptp(rel @ yc))
    radius = float(np.linalg.norm(hi - lo)) / 2.0 + 1.0
    resx, resy = resolution
    cam = bpy.data.cameras.get(CAMERA_NAME)
    if cam is None:
        cam = bpy.data.cameras.new(CAMERA_NAME)
    info = {"projection": cam_cfg["projection"], "view_zenith_deg": cam_cfg["view_zenith_deg"],
            "view_azimuth_deg": cam_cfg["view_azimuth_deg"], "to_view_world": [float(x) for x in v],
            "resolution_px": [resx, resy]}
    if cam_cfg["projection"] == "orthographic":
        gsd = cam_cfg["gsd_m"]
        if gsd is None:
            gsd = max(ext_u / resx, ext_v / resy)
        cam.type = "ORTHO"
        cam.ortho_scale = gsd * max(resx, resy)
        dist = 2.0 * radius + 10.0
        info["gsd_m"] = float(gsd)
        info["gsd_note"] = "pixel size on a plane perpendicular to the view direction"
    else:
        cam.type = "PERSP"
        cam.sensor_fit = "HORIZONTAL"
        cam.lens_unit = "FOV"
        fov = math.radians(cam_cfg["fov_deg"])
        cam.angle = fov
        alt = cam_cfg["altitude_m"]
        if alt is None:
            half = 0.5 * max(ext_u, ext_v * resx / resy)
            dist = half / math.tan(fov / 2.0) * 1.05 + radius
        else:
            dist = alt / max(math.cos(math.radians(cam_cfg["view_zenith_deg"])), 1e-6)
        info["fov_deg"] = cam_cfg["fov_deg"]
        info["range_m"] = float(dist)
        info["gsd_m"] = float(2.0 * dist * math.tan(fov / 2.0) / resx)
        info["gsd_note"] = "at the terrain centre, perpendicular to the view direction"
    cam.clip_start = max(0.01, dist - 2.0 * radius - 1.0) if cam.type == "ORTHO" else 0.1
    cam.clip_end = dist + 2.0 * radius + 10.0
    ob = _get_object(CAMERA_NAME, cam, scene)
    loc = center + v * dist
    ob.matrix_world = Matrix.Translation(Vector(loc)) @ rot.to_4x4()
    scene.camera = ob
    info["location_m"] = [float(x) for x in loc]
    info["target_m"] = [float(x) for x in center]
    return ob, info


def setup_world(scene):
    """Black world (no world light; see module docstring)."""
    from . import compat
    world = bpy.data.worlds.get(WORLD_NAME) or bpy.data.worlds.new(WORLD_NAME)
    tree = compat.set_material_use_nodes(world)
    bg = next((n for n in tree.nodes if n.type == "BACKGROUND"), None)
    if bg is None:
        bg = tree.nodes.new("ShaderNodeBackground")
    bg.inputs["Color"].default_value = (0.0, 0.0, 0.0, 1.0)
    bg.inputs["Strength"].default_value = 0.0
    out = next((n for n in tree.nodes if n.type == "OUTPUT_WORLD"), None)
    if out is None:
        out = tree.nodes.new("ShaderNodeOutputWorld")
    if not out.inputs["Surface"].is_linked:
        tree.links.new(bg.outputs["Background"], out.inputs["Surface"])
    scene.world = world
    return world


REGION_PROP = "ssmc_render_region"
#: Blender's largest render resolution a side (px): a tile's frame (the whole image at k x k point
#: samples) must fit it, else the tile has its own camera (blender.render.build)
MAX_RESOLUTION_PX = 65536


def set_render_region(scene, region_px, full_resolution=None):
    """Render only `region_px` = (col0, row0, w, h) (pixels, row 0 at the top) of a frame of
    `full_resolution` = (W, H) px: the resolution is the whole frame's and a render border, cropped,
    selects the region (a tile of a tiled render: the camera and raster grid of the whole image, so
    each ray is the untiled render's). None: no region (the whole frame). The region is kept on the
    scene (REGION_PROP) so that `apply_render_region` can set the border again after the resolution
    is scaled (blender.deferred.point_sampling)."""
    rs = scene.render
    if region_px is None:
        if REGION_PROP in scene:
            del scene[REGION_PROP]
        rs.use_border = False
        rs.use_crop_to_border = False
        return
    W, H = (int(v) for v in full_resolution)
    c0, r0, w, h = (int(v) for v in region_px)
    if not (0 <= c0 < c0 + w <= W and 0 <= r0 < r0 + h <= H):
        raise ValueError(f"render region {region_px} is not inside the {W} x {H} px frame")
    scene[REGION_PROP] = [c0, r0, w, h, W, H]
    rs.resolution_x, rs.resolution_y = W, H
    apply_render_region(scene)


def apply_render_region(scene) -> None:
    """Set the render border of the region kept by `set_render_region` for the scene's current
    resolution (the frame's, or k x it): Blender and Cycles take the border's pixels as
    int(fraction x resolution), so each edge is set half a pixel past it, (edge + 0.5) / resolution,
    which truncates to the edge whatever the float rounding. Nothing where no region is kept."""
    if REGION_PROP not in scene:
        return
    c0, r0, w, h, W, H = (int(v) for v in scene[REGION_PROP])
    rs = scene.render
    X, Y = rs.resolution_x, rs.resolution_y
    sx, sy = X // W, Y // H
    if sx * W != X or sy * H != Y:
        raise ValueError(f"resolution {X} x {Y} px is not a whole multiple of the region's frame {W} x {H} px")
    rs.use_border = True
    rs.use_crop_to_border = True
    # y from the bottom in Blender: rows r0 .. r0 + h from the top are H - r0 - h .. H - r0 from the bottom
    rs.border_min_x = (c0 * sx + 0.5) / X
    rs.border_max_x = ((c0 + w) * sx + 0.5) / X if c0 + w < W else 1.0
    rs.border_min_y = ((H - r0 - h) * sy + 0.5) / Y
    rs.border_max_y = ((H - r0) * sy + 0.5) / Y if r0 > 0 else 1.0


def setup_render(scene, render_cfg: dict, resolution):
    """Cycles settings for a deterministic band render (see module docstring)."""
    scene.render.engine = "CYCLES"
    cy = scene.cycles
    cy.device = "CPU"
    cy.samples = int(render_cfg["samples"])
    cy.seed = int(render_cfg["seed"])
    cy.use_animated_seed = False
    cy.use_adaptive_sampling = False
    cy.use_denoising = False
    cy.pixel_filter_type = "BOX"
    cy.filter_width = 1.0
    nb = int(render_cfg["max_bounces"])
    cy.max_bounces = nb
    cy.diffuse_bounces = nb
    cy.glossy_bounces = nb
    cy.transmission_bounces = nb
    cy.transparent_max_bounces = max(nb, 1)
    cy.caustics_reflective = False
    cy.caustics_refractive = False
    # Cycles drops light samples contributing under light_sampling_threshold (default 0.01) and
    # replaces them by noise: radiance is physical here, so keep every sample (docs/shaders.md).
    cy.light_sampling_threshold = 0.0
    if hasattr(cy, "sample_clamp_direct"):
        cy.sample_clamp_direct = 0.0
        cy.sample_clamp_indirect = 0.0
    cy.shading_system = render_cfg["shader_method"] == "osl"
    if cy.shading_system:
        from . import compat
        compat.ensure_oslquery_importable()     # Cycles' OSL script compile helper imports it
    scene.render.threads_mode = "FIXED"
    scene.render.threads = int(render_cfg["threads"])
    scene.render.resolution_x, scene.render.resolution_y = (int(x) for x in resolution)
    scene.render.resolution_percentage = 100
    scene.render.pixel_aspect_x = scene.render.pixel_aspect_y = 1.0
    scene.render.film_transparent = True
    scene.render.use_compositing = False
    scene.render.use_sequencer = False
    scene.view_settings.view_transform = "Standard"
    scene.view_settings.look = "None"
    scene.view_settings.exposure = 0.0
    scene.view_settings.gamma = 1.0
    vl = scene.view_layers[0]
    vl.use_pass_combined = True
    vl.use_pass_normal = True
    vl.use_pass_position = True
    vl.use_pass_material_index = True
    vl.use_pass_z = True
