"""The real-time material of an SSMC entry: a Principled BSDF fitted to the Hapke-Shepard BRDF
(core.shading.realtime, paper Section 4), beside the Cycles material, and glTF 2.0 export.

API (the artist UI (#18) and the pareto chart (#14) code against this; also docs/realtime.md)
------------------------------------------------------------------------------------------------
``ensure_realtime_output(material, entry=None, *, bands="rgb") -> dict | None``
    In ``material`` (an ``SSMC_<code>`` material), a Principled BSDF node ``SSMC RT Principled``
    feeding a Material Output ``SSMC RT Output`` with target 'EEVEE' (active: the viewport's
    Material Preview, EEVEE and the glTF exporter use it), while the Cycles output
    ``SSMC Output`` (materials.build_material) gets target 'CYCLES' so Cycles keeps rendering the
    physics. Also sets the viewport display colour / roughness / metallic. The parameters are
    ``core.shading.realtime.principled_rgb`` of the entry over ``bands`` (fitted once per parameter set,
    cached) and are stored as ``material["ssmc_realtime"]`` (JSON: base_color (R, G, B linear),
    roughness, ior, specular_ior_level, the fit's errors, bands). Idempotent: calling it twice
    gives the same tree, no ``.001`` nodes. ``entry=None`` re-applies the stored parameters (what
    ``build_material`` does after it rebuilt the tree). An entry the bands cannot be made from
    (e.g. thermal-only) gets no real-time output; the reason is stored as
    ``material["ssmc_realtime"] = {"error": ...}`` and None is returned.
``realtime_parameters(entry, bands="rgb") -> dict``
    The same parameters without touching Blender data.
``cycles_renders_realtime(material)``
    Context manager: inside it Cycles renders the real-time Principled BSDF (the targets are
    swapped and restored), for side-by-side comparisons with Cycles for both.
``export_gltf(path, objects=None) -> Path``
    glTF 2.0 (``.glb``, or ``.gltf`` + ``.bin`` by suffix) of ``objects`` (default: every mesh
    object) through Blender's own exporter, written atomically (``core.files.atomic.atomic_path``);
    the materials go out as their real-time Principled BSDF (metallic-roughness, KHR_materials_ior,
    KHR_materials_specular) with the ``ssmc_*`` custom properties as glTF extras.
"""
from __future__ import annotations

import contextlib
import functools
import json
from pathlib import Path

import bpy

from ..core.shading import realtime as core_rt
from ..errors import SSMCInputError
from . import nodebuild

NODE_RT_BSDF = "SSMC RT Principled"
NODE_RT_OUT = "SSMC RT Output"
NODE_CYCLES_OUT = "SSMC Output"          # materials.NODE_OUT (not imported: materials imports us)
STATE_KEY = "ssmc_realtime"


@functools.lru_cache(maxsize=256)
def _mapping_of(params, bands: str):
    return core_rt.realtime_mapping(params, bands)


def realtime_parameters(entry, bands: str = "rgb") -> dict:
    """Principled BSDF inputs for `entry` (a library Entry or 3-band HapkeParams): base_color
    (R, G, B, linear, [0, 1]), roughness, ior, specular_ior_level, plus ``errors`` (the fit's
    relative RMS per band and region, core.shading.realtime.errors) and ``bands``."""
    bset = core_rt.resolve_bands(bands)
    params = core_rt.entry_params(entry, bset)
    r = _mapping_of(params, bands)
    out = core_rt.principled_rgb(r)
    out["errors"] = {k: v["rms_rel"] for k, v in r["principled"]["errors"].items()}
    out["bands"] = [b["name"] for b in r["bands"]]
    return out


def _write_state(material, state: dict) -> None:
    material[STATE_KEY] = json.dumps(state, sort_keys=True)


def read_state(material) -> dict | None:
    """The stored real-time parameters (parsed JSON, never evaluated), or None."""
    raw = material.get(STATE_KEY)
    if raw is None:
        return None
    try:
        state = json.loads(str(raw))
    except ValueError:
        raise SSMCInputError(f"{STATE_KEY} is not valid JSON; call ensure_realtime_output with the entry",
                             entry=material.name, field=STATE_KEY) from None
    if not isinstance(state, dict):
        raise SSMCInputError(f"{STATE_KEY} is not a JSON object", entry=material.name, field=STATE_KEY)
    return state


def ensure_realtime_output(material, entry=None, *, bands: str = "rgb"):
    """See the module doc. Returns the parameters set, or None (no real-time output)."""
    if entry is not None:
        try:
            state = realtime_parameters(entry, bands)
        except SSMCInputError as exc:
            _write_state(material, {"error": exc.message})
            _remove_nodes(material)
            return None
        _write_state(material, state)
    else:
        state = read_state(material)
        if state is None or "error" in state:
            return None
    _apply(material, state)
    return state


def _remove_nodes(material):
    tree = material.node_tree
    if tree is None:
        return
    for name in (NODE_RT_BSDF, NODE_RT_OUT):
        if tree.nodes.get(name) is not None:
            tree.nodes.remove(tree.nodes[name])


def _apply(material, state: dict) -> None:
    from . import compat
    tree = compat.set_material_use_nodes(material)
    try:
        base = [float(v) for v in state["base_color"]]
        rough, ior, level = float(state["roughness"]), float(state["ior"]), float(state["specular_ior_level"])
    except (KeyError, TypeError, ValueError):
        raise SSMCInputError(f"{STATE_KEY} lacks base_color / roughness / ior / specular_ior_level; call "
                             "ensure_realtime_output with the entry", entry=material.name, field=STATE_KEY) from None
    bsdf = nodebuild.ensure_node(tree, NODE_RT_BSDF, "ShaderNodeBsdfPrincipled", location=(0, -400),
                                 label="SSMC real-time (EEVEE / viewport / glTF)")
    out = nodebuild.ensure_node(tree, NODE_RT_OUT, "ShaderNodeOutputMaterial", location=(400, -400))
    _set_inputs(bsdf, base, rough, ior, level)
    for link in list(out.inputs["Surface"].links):
        tree.links.remove(link)
    tree.links.new(bsdf.outputs["BSDF"], out.inputs["Surface"])
    out.target = "EEVEE"
    cyc = tree.nodes.get(NODE_CYCLES_OUT)
    if cyc is not None:
        cyc.target = "CYCLES"
    out.is_active_output = True              # the glTF exporter follows the active output
    material.diffuse_color = (*base, 1.0)    # viewport display (Solid mode)
    material.roughness = rough
    material.metallic = 0.0


def _set_inputs(bsdf, base, rough, ior, level):
    bsdf.inputs["Base Color"].default_value = (*base, 1.0)
    bsdf.inputs["Roughness"].default_value = rough
    bsdf.inputs["IOR"].default_value = ior
    bsdf.inputs["Specular IOR Level"].default_value = level
    bsdf.inputs["Metallic"].default_value = 0.0
    bsdf.inputs["Diffuse Roughness"].default_value = 0.0       # Lambertian, as fitted


def set_principled_inputs(material, state: dict) -> None:
    """Only the real-time Principled node's inputs from `state` (base_color (3,), roughness, ior,
    specular_ior_level), nothing else of the tree (no output targets, no stored state): for a
    render inside ``cycles_renders_realtime`` (blender.rungs.render_realtime). The node must exist."""
    bsdf = material.node_tree.nodes.get(NODE_RT_BSDF) if material.node_tree is not None else None
    if bsdf is None:
        raise SSMCInputError("material has no real-time output; call ensure_realtime_output first",
                             entry=material.name, field=NODE_RT_BSDF)
    _set_inputs(bsdf, [float(v) for v in state["base_color"]], float(state["roughness"]), float(state["ior"]),
                float(state["specular_ior_level"]))


@contextlib.contextmanager
def _realtime_output_for_all(material, others_target: str):
    """Inside: the real-time output has target 'ALL' and is active, every other Material Output
    of the tree has `others_target` (an exact-target output wins over 'ALL' in Blender, so this
    takes them out of the way of every engine but that one); restored on exit."""
    tree = material.node_tree
    out = tree.nodes.get(NODE_RT_OUT) if tree is not None else None
    if out is None:
        raise SSMCInputError("material has no real-time output; call ensure_realtime_output first",
                             entry=material.name, field=NODE_RT_OUT)
    others = [n for n in tree.nodes if n.bl_idname == "ShaderNodeOutputMaterial" and n != out]
    saved = [(n, n.target) for n in others] + [(out, out.target)]
    try:
        for n in others:
            n.target = others_target
        out.target = "ALL"
        out.is_active_output = True
        yield material
    finally:
        for n, t in saved:
            n.target = t
        out.is_active_output = True


def cycles_renders_realtime(material):
    """Context manager: inside it Cycles (and EEVEE) render the real-time Principled BSDF."""
    return _realtime_output_for_all(material, "EEVEE")


def export_gltf(path, objects=None, *, progress=None, overwrite: bool = False) -> Path:
    """glTF 2.0 export of `objects` (default every mesh object) with their real-time materials.
    An existing `path` is replaced only with overwrite=True (and never when it is not a regular
    file); the file is written atomically (core.files.atomic.atomic_path)."""
    from ..core.files.atomic import atomic_path, check_output_file
    path = Path(path)
    fmt = {".glb": "GLB", ".gltf": "GLTF_SEPARATE"}.get(path.suffix.lower())
    if fmt is None:
        raise SSMCInputError(f"{path.name}: a glTF file name ends in .glb or .gltf", file=str(path), field="path")
    if fmt == "GLTF_SEPARATE":
        raise SSMCInputError(f"{path.name}: .gltf writes a second .bin file that cannot be published "
                             "atomically with it; use .glb", file=str(path), field="path")
    check_output_file(path, field="path")        # not a folder, not below a file, no dangling link
    if path.exists() and not overwrite:
        raise SSMCInputError("file exists; refusing to overwrite (overwrite=True replaces it)",
                             file=str(path), field="path")
    objs = [o for o in (objects if objects is not None else bpy.data.objects) if o.type == "MESH"]
    if not objs:
        raise SSMCInputError("no mesh object to export", field="objects")
    for o in objs:
        for slot in o.material_slots:
            m = slot.material
            if m is not None and m.get("ssmc_code") is not None and (m.node_tree is None or
                                                                     m.node_tree.nodes.get(NODE_RT_OUT) is None):
                raise SSMCInputError(f"material {m.name} has no real-time output (ensure_realtime_output)",
                                     entry=m.name, field=NODE_RT_OUT)
    if progress is not None:
        progress(f"exporting {len(objs)} object(s) to {path.name}")
    view_layer = bpy.context.view_layer
    selected = [o for o in view_layer.objects if o.select_get()]
    active = view_layer.objects.active
    try:
        for o in view_layer.objects:
            o.select_set(o in objs)
        ssmc = {m for o in objs for m in (s.material for s in o.material_slots)
                if m is not None and m.node_tree is not None and m.node_tree.nodes.get(NODE_RT_OUT) is not None}
        with contextlib.ExitStack() as stack, atomic_path(path) as tmp:
            # the exporter reads the material as Blender inlines it for target 'ALL': make that
            # the real-time output (the Cycles outputs get 'CYCLES' meanwhile)
            for m in sorted(ssmc, key=lambda m: m.name):
                stack.enter_context(_realtime_output_for_all(m, "CYCLES"))
            res = bpy.ops.export_scene.gltf(filepath=str(tmp), export_format=fmt, use_selection=True,
                                            export_materials="EXPORT", export_extras=True, export_apply=False)
            if "FINISHED" not in res:
                raise RuntimeError(f"glTF export did not finish: {res}")
    finally:
        for o in view_layer.objects:
            o.select_set(o in selected)
        view_layer.objects.active = active
    return path
