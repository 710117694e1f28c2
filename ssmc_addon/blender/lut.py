"""Shader method "lut": the sensor-view reflectance table (core/shading/shaderlut.py) as a Cycles node group.

One group per material, ``SSMC LUT <material>``, holding the material's table images (Blender
4.x shader groups cannot take images as inputs). Nodes (Cycles SVM; CPU and GPU):

    Geometry.Normal -> Mapping (rotation R, scale 1/2, location 1/2) -> Image Texture ('Sphere'
    projection, Linear, Extend; RGBA = pi f_d (N.A), pi K (N.A))
    d = max(N.A, 1e-30); reff = (rgb + R_fresnel x (alpha x exp(-s |N x A| / d))) / d
    [thermal: a 1-D image of gamma H(mu) B_lambda(T) read at mu = N.V; sky: a 1-D image of
    E_sky q(mu) times ambient occlusion; their sum -> emit]

Every number (rotation, half vector A, s, Fresnel R per band) is a node value written at bake
time; ``update_bands`` rebakes the images in place for the next three bands or sun.
"""
from __future__ import annotations

import math

import numpy as np

import bpy

from ..core.shading import shaderlut
from . import nodebuild

GROUP_PREFIX = "SSMC LUT "


def _name(prefix, material_name, suffix=""):
    """At most 63 bytes (Blender ID names)."""
    base = prefix + material_name
    room = 63 - len(suffix.encode())
    while len(base.encode()) > room:
        base = base[:-1]
    return base + suffix


def group_name(material) -> str:
    return _name(GROUP_PREFIX, material.name)


def image_name(material, what) -> str:
    return _name(GROUP_PREFIX, material.name, f" {what}")


def ensure_image(name, table, what, *, pack=True):
    """The table image (nodebuild.ensure_float_image: float, Non-Color, channel-packed alpha)."""
    return nodebuild.ensure_float_image(name, table, what, pack=pack)


def _euler(R):
    from mathutils import Matrix
    return tuple(Matrix([list(map(float, r)) for r in R]).to_euler("XYZ"))


def build_group(material, bake: shaderlut.LutBake, *, pack=True, ao_samples=16, sky_view="ao"):
    """(Re)build the material's LUT group from `bake`; returns (group, node count). Idempotent:
    same bake -> identical tree, images updated in place, never a `.001` copy."""
    tree = nodebuild.ensure_node_group(group_name(material))
    nodebuild.ensure_interface(tree, [], [
        ("reff", "COLOR", None, "pi * BRDF (reflectance factor) of the direct-sun terms [1]"),
        ("emit", "COLOR", None, "thermal radiance [W m^-2 sr^-1 um^-1]")])
    nodebuild.clear_links(tree)
    names = []

    def node(name, idname, x, y, **props):
        n = nodebuild.ensure_node(tree, name, idname, location=(x, y))
        for k, v in props.items():
            setattr(n, k, v)
        names.append(name)
        return n

    link = tree.links.new
    out = node("out", "NodeGroupOutput", 900, 0)
    geo = node("geometry", "ShaderNodeNewGeometry", -800, 0)
    mp = node("mapping", "ShaderNodeMapping", -600, 100, vector_type="POINT")
    mp.inputs["Location"].default_value = (0.5, 0.5, 0.5)
    mp.inputs["Rotation"].default_value = _euler(bake.frame)
    mp.inputs["Scale"].default_value = (0.5, 0.5, 0.5)
    link(geo.outputs["Normal"], mp.inputs["Vector"])
    tex = node("table", "ShaderNodeTexImage", -400, 100, interpolation="Linear", extension="EXTEND",
               projection="SPHERE")
    tex.image = ensure_image(image_name(material, "reff"), bake.rgba,
                             "sensor-view table: RGB = pi f_d (N.A), A = pi K (N.A); core.shading.shaderlut", pack=pack)
    link(mp.outputs["Vector"], tex.inputs["Vector"])
    dot = node("n_dot_a", "ShaderNodeVectorMath", -400, -200, operation="DOT_PRODUCT")
    link(geo.outputs["Normal"], dot.inputs[0])
    dot.inputs[1].default_value = tuple(float(x) for x in bake.half)
    dmax = node("d", "ShaderNodeMath", -200, -200, operation="MAXIMUM", use_clamp=False)
    link(dot.outputs["Value"], dmax.inputs[0])
    dmax.inputs[1].default_value = 1e-30
    col = tex.outputs["Color"]
    if bake.specular:
        cr = node("n_cross_a", "ShaderNodeVectorMath", -400, -400, operation="CROSS_PRODUCT")
        link(geo.outputs["Normal"], cr.inputs[0])
        cr.inputs[1].default_value = tuple(float(x) for x in bake.half)
        ln = node("sin_theta", "ShaderNodeVectorMath", -200, -400, operation="LENGTH")
        link(cr.outputs["Vector"], ln.inputs[0])
        tn = node("tan_theta", "ShaderNodeMath", 0, -400, operation="DIVIDE", use_clamp=False)
        link(ln.outputs["Value"], tn.inputs[0])
        link(dmax.outputs[0], tn.inputs[1])
        ms = node("minus_s_tan", "ShaderNodeMath", 150, -400, operation="MULTIPLY", use_clamp=False)
        link(tn.outputs[0], ms.inputs[0])
        ms.inputs[1].default_value = -float(bake.s)
        ex = node("p_theta", "ShaderNodeMath", 300, -400, operation="EXPONENT", use_clamp=False)
        link(ms.outputs[0], ex.inputs[0])
        kp = node("k_p", "ShaderNodeMath", 450, -400, operation="MULTIPLY", use_clamp=False)
        link(ex.outputs[0], kp.inputs[0])
        link(tex.outputs["Alpha"], kp.inputs[1])
        ad = node("diffuse_plus_specular", "ShaderNodeVectorMath", 600, -200, operation="MULTIPLY_ADD")
        ad.inputs[0].default_value = tuple(float(x) for x in bake.fresnel)
        link(kp.outputs[0], ad.inputs[1])
        link(col, ad.inputs[2])
        col = ad.outputs["Vector"]
    dv = node("reff", "ShaderNodeVectorMath", 750, 0, operation="DIVIDE")
    link(col, dv.inputs[0])
    link(dmax.outputs[0], dv.inputs[1])
    link(dv.outputs["Vector"], out.inputs["reff"])
    emits = []
    mu = None
    if bake.emit is not None or bake.sky is not None:
        mu = node("mu", "ShaderNodeVectorMath", -400, 400, operation="DOT_PRODUCT")
        link(geo.outputs["Normal"], mu.inputs[0])
        mu.inputs[1].default_value = tuple(float(x) for x in bake.view)
    for what, table, doc, y in (("thermal", bake.emit, "gamma H(mu) B_lambda(T)", 400),
                                ("sky", bake.sky, "E_sky q(mu), q = r_hd/pi (x ambient occlusion)", 600)):
        if table is None:
            old = bpy.data.images.get(image_name(material, what))
            if old is not None and old.users == 0:
                bpy.data.images.remove(old)
            continue
        # depends on mu = N.V only: a 1-D table read at u = mu (one row: any v reads it)
        te = node(f"{what}_table", "ShaderNodeTexImage", -200, y, interpolation="Linear",
                  extension="EXTEND", projection="FLAT")
        te.image = ensure_image(image_name(material, what), table,
                                f"{what} table: {doc} on mu = (k + 0.5)/N, W m^-2 sr^-1 um^-1; core.shading.shaderlut",
                                pack=pack)
        link(mu.outputs["Value"], te.inputs["Vector"])
        col_e = te.outputs["Color"]
        if what == "sky":
            if sky_view == "dem":
                vis = nodebuild.sky_view_attribute(node("Sky View", "ShaderNodeAttribute", -200, y + 200))
            else:
                ao = node("Ambient Occlusion", "ShaderNodeAmbientOcclusion", -200, y + 200,
                          samples=int(ao_samples), inside=False, only_local=False)
                nodebuild.set_socket_value(ao.inputs["Distance"], 1000.0)
                vis = ao.outputs["AO"]
            sc = node("sky_x_ao", "ShaderNodeVectorMath", 0, y, operation="SCALE")
            link(col_e, sc.inputs[0])
            link(vis, sc.inputs["Scale"])
            col_e = sc.outputs["Vector"]
        emits.append(col_e)
    if len(emits) == 2:
        ad = node("emit", "ShaderNodeVectorMath", 200, 500, operation="ADD")
        link(emits[0], ad.inputs[0])
        link(emits[1], ad.inputs[1])
        emits = [ad.outputs["Vector"]]
    if emits:
        link(emits[0], out.inputs["emit"])
    nodebuild.remove_nodes_except(tree, names)
    tree["ssmc_lut_height"] = int(bake.height)
    tree["ssmc_lut_error_rel"] = float(bake.max_error_rel)
    return tree, len(tree.nodes)


def remove_group(material) -> None:
    """Drop the material's LUT group and images (when the material switches to another method)."""
    g = bpy.data.node_groups.get(group_name(material))
    if g is not None and g.users == 0:
        bpy.data.node_groups.remove(g)
    for what in ("reff", "thermal", "sky"):
        img = bpy.data.images.get(image_name(material, what))
        if img is not None and img.users == 0:
            bpy.data.images.remove(img)


def view_direction_of(camera_object):
    """Unit vector from the scene towards an orthographic camera (its local +Z in world space), or
    None for a perspective camera (no single view direction; the LUT method does not apply)."""
    if camera_object is None or getattr(camera_object.data, "type", None) != "ORTHO":
        return None
    m = camera_object.matrix_world.to_3x3()
    v = np.array([m[0][2], m[1][2], m[2][2]], dtype=float)
    n = float(np.linalg.norm(v))
    return tuple(v / n) if n > 0 and math.isfinite(n) else None


__all__ = ["build_group", "remove_group", "group_name", "image_name", "view_direction_of"]
