"""Calibration scenes for the shaders: many (i, e, psi) geometries in one tiny Cycles render.

A column of small planar facets along world +Y, seen by an orthographic camera looking straight
down (view direction = +Z for every pixel) and lit by one Sun lamp in the XZ plane at phase
angle g from the view. Each facet's normal gives its own incidence i, emission e and azimuth psi
(paper Eq. 1 fixes g, so one render holds every geometry with the same g). A facet covers one
grid cell exactly in projection; shadows run along -X (the sun's azimuth is +X), so facets in
different rows never shadow each other. With a black world, sun angle 0 and direct light only
(max bounces 0) the direct-sun radiance is noise-free: each facet's centre pixel is
J * r(i, e, g) (W m^-2 sr^-1 um^-1) up to float32 rounding.

Used by tests/render/test_shader_*.py and benchmarks/bench_shaders.py.
"""
from __future__ import annotations

import math
import os

import numpy as np

import bpy

from . import compat


def local_vectors(i_deg, e_deg, psi_deg):
    """Normal +Z, sun in the +X half-plane at azimuth 0, viewer at azimuth psi (notes §1)."""
    i, e, p = (math.radians(x) for x in (i_deg, e_deg, psi_deg))
    L = np.array([math.sin(i), 0.0, math.cos(i)])
    V = np.array([math.sin(e) * math.cos(p), math.sin(e) * math.sin(p), math.cos(e)])
    return L, V


def phase_angle_deg(i_deg, e_deg, psi_deg) -> float:
    L, V = local_vectors(i_deg, e_deg, psi_deg)
    return math.degrees(math.atan2(np.linalg.norm(np.cross(L, V)), float(L @ V)))


def _frame(v, l, hint):
    e1 = v / np.linalg.norm(v)
    t = l - (l @ e1) * e1
    if np.linalg.norm(t) < 1e-9:
        t = hint - (hint @ e1) * e1
    e2 = t / np.linalg.norm(t)
    return np.stack([e1, e2, np.cross(e1, e2)], axis=1)


def world_normal(i_deg, e_deg, psi_deg, g_deg):
    """Facet normal in world space for view +Z and sun (sin g, 0, cos g)."""
    L, V = local_vectors(i_deg, e_deg, psi_deg)
    g = math.radians(g_deg)
    Lw, Vw = np.array([math.sin(g), 0.0, math.cos(g)]), np.array([0.0, 0.0, 1.0])
    Fl = _frame(V, L, np.array([0.0, 0.0, 1.0]) - V * V[2] + np.array([1e-3, 0, 0]))
    Fw = _frame(Vw, Lw, np.array([1.0, 0.0, 0.0]))
    n = Fw @ Fl.T @ np.array([0.0, 0.0, 1.0])
    return n / np.linalg.norm(n), Lw


def build_facet_scene(normals, *, to_sun, materials, cell_px=4, pitch=2, sun_strength=1.0,
                      sun_color=(1.0, 1.0, 1.0), samples=1, max_bounces=0, name="SSMC facets"):
    """Build the facet column (one facet per normal, material per facet) and return the scene.

    normals: (K, 3) world normals with positive z; materials: K materials (or one for all).
    """
    scene = bpy.context.scene
    normals = np.asarray(normals, float)
    k = len(normals)
    mats = list(materials) if isinstance(materials, (list, tuple)) else [materials] * k
    verts, faces, mat_idx = [], [], []
    slots = []
    for j, n in enumerate(normals):
        y0 = j * pitch
        corners = [(-0.5, y0 - 0.5), (0.5, y0 - 0.5), (0.5, y0 + 0.5), (-0.5, y0 + 0.5)]
        base = len(verts)
        for x, y in corners:
            z = -(n[0] * x + n[1] * (y - y0)) / n[2]
            verts.append((x, y, z))
        faces.append((base, base + 1, base + 2, base + 3))
        m = mats[j]
        if m not in slots:
            slots.append(m)
        mat_idx.append(slots.index(m))
    mesh = bpy.data.meshes.new(name)
    mesh.from_pydata(verts, [], faces)
    mesh.update()
    for m in slots:
        mesh.materials.append(m)
    mesh.polygons.foreach_set("material_index", mat_idx)
    obj = bpy.data.objects.new(name, mesh)
    scene.collection.objects.link(obj)
    # camera: orthographic, looking down -Z, image covering the column
    cam_data = bpy.data.cameras.new(name + " camera")
    cam_data.type = "ORTHO"
    height = k * pitch
    cam_data.ortho_scale = float(height)
    cam_data.clip_start, cam_data.clip_end = 0.01, 1000.0
    cam = bpy.data.objects.new(name + " camera", cam_data)
    cam.location = (0.0, (k - 1) * pitch / 2.0, 50.0)
    scene.collection.objects.link(cam)
    scene.camera = cam
    # sun
    light = bpy.data.lights.new(name + " sun", "SUN")
    light.energy = float(sun_strength)
    light.color = tuple(sun_color)
    light.angle = 0.0
    sun = bpy.data.objects.new(name + " sun", light)
    d = np.asarray(to_sun, float) / np.linalg.norm(to_sun)
    # a Sun lamp shines along its local -Z: rotate +Z onto d
    z = np.array([0.0, 0.0, 1.0])
    axis = np.cross(z, d)
    ang = math.atan2(np.linalg.norm(axis), float(z @ d))
    sun.rotation_mode = "AXIS_ANGLE"
    sun.rotation_axis_angle = (ang, *(axis / np.linalg.norm(axis) if np.linalg.norm(axis) > 0 else (1, 0, 0)))
    scene.collection.objects.link(sun)
    # black world
    world = bpy.data.worlds.new(name + " world")
    wt = compat.set_material_use_nodes(world)
    bg = wt.nodes.get("Background") or wt.nodes.new("ShaderNodeBackground")
    bg.inputs["Color"].default_value = (0.0, 0.0, 0.0, 1.0)
    bg.inputs["Strength"].default_value = 0.0
    scene.world = world
    # render settings
    r = scene.render
    r.engine = "CYCLES"
    r.resolution_x = cell_px
    r.resolution_y = k * pitch * cell_px
    r.resolution_percentage = 100
    r.threads_mode = "FIXED"
    r.threads = 2
    c = scene.cycles
    c.device = "CPU"
    c.samples = int(samples)
    c.use_adaptive_sampling = False
    c.use_denoising = False
    c.max_bounces = int(max_bounces)
    c.diffuse_bounces = int(max_bounces)
    c.glossy_bounces = int(max_bounces)
    c.transparent_max_bounces = 0
    c.filter_width = 0.01
    c.seed = 0
    # Cycles culls light samples whose contribution is under light_sampling_threshold (0.01 by
    # default) by Russian roulette: dim terms (a specular tail, radiance < 0.01) turn into noise.
    c.light_sampling_threshold = 0.0
    if hasattr(c, "use_light_tree"):
        c.use_light_tree = False
    scene.view_settings.view_transform = "Standard"
    scene.view_settings.look = "None"
    scene.view_settings.exposure = 0.0
    scene.view_settings.gamma = 1.0
    return scene


def clear_facet_scene(name="SSMC facets") -> None:
    """Remove what build_facet_scene made (objects, mesh, camera, lamp, world); keeps materials
    and node groups so they can be reused with update_bands for the next sun direction."""
    for suffix, coll in (("", bpy.data.objects), (" camera", bpy.data.objects), (" sun", bpy.data.objects)):
        ob = coll.get(name + suffix)
        if ob is not None:
            bpy.data.objects.remove(ob)
    for coll, nm in ((bpy.data.meshes, name), (bpy.data.cameras, name + " camera"),
                     (bpy.data.lights, name + " sun"), (bpy.data.worlds, name + " world")):
        d = coll.get(nm)
        if d is not None:
            coll.remove(d)


def render_pixels(scene=None) -> np.ndarray:
    """Render with Cycles and return float32 RGBA pixels (rows from the bottom), scene-linear."""
    scene = scene or bpy.context.scene
    from ..core.files.atomic import private_tempdir
    with private_tempdir(prefix="ssmc_shader_") as td:   # pid-tagged: a killed run's folder is cleaned next time
        path = os.path.join(td, "render.exr")
        fmt = scene.render.image_settings
        if hasattr(fmt, "media_type"):
            fmt.media_type = "IMAGE"
        fmt.file_format = "OPEN_EXR"
        fmt.color_depth = "32"
        fmt.exr_codec = "ZIP"
        scene.render.filepath = path
        bpy.ops.render.render(write_still=True)
        img = bpy.data.images.load(path)
        try:
            w, h = img.size
            px = np.empty(w * h * 4, dtype=np.float32)
            img.pixels.foreach_get(px)
        finally:
            bpy.data.images.remove(img)
    return px.reshape(h, w, 4)


def facet_centres(pixels, k, *, cell_px=4, pitch=2, off_diagonal=False) -> np.ndarray:
    """(K, 3) RGB of each facet's central 2x2 pixels (rows bottom-up = facet 0 first).

    off_diagonal: use the two central pixels that do not lie on the quad's triangulation diagonal
    instead (rays traced from a point exactly on the shared edge, e.g. ambient occlusion, can hit
    the neighbouring triangle: a Cycles self-intersection artefact on such edges)."""
    out = np.empty((k, 3))
    c = cell_px // 2
    for j in range(k):
        row = j * pitch * cell_px + (pitch * cell_px) // 2
        r0 = row - cell_px // 2                        # first row of the facet
        if off_diagonal:
            a, b = r0 + c - 1, r0 + c                  # local rows c-1 and c
            out[j] = 0.5 * (pixels[a, c, :3] + pixels[b, c - 1, :3])
        else:
            out[j] = pixels[row - 1:row + 1, c - 1:c + 1, :3].reshape(-1, 3).mean(axis=0)
    return out
