"""Cycles materials from SSMC codes: the Hapke-Shepard model (paper Eq. 2) as SVM nodes or OSL.

API (render and terrain engineers code against this; also docs/shaders.md)
----------------------------------------------------------------------------
``ensure_ssmc_material(code, entry=None) -> bpy.types.Material``
    Get or create the material ``SSMC_<code>``; sets ``mat["ssmc_code"] = code`` and
    ``mat.pass_index = code`` (so the material-index pass is the SSMC code map) and, when an
    entry is given, its provenance (``ssmc_name``, ``ssmc_source``) as custom properties and its
    real-time Principled BSDF for the viewport / EEVEE / glTF (``blender.realtime``, kept by
    ``build_material``).
``build_material(material, params, bands3, to_sun_world, settings=None) -> BuildReport``
    Fill the material's node tree (idempotently: building twice gives an identical tree, no
    ``.001`` copies). ``params`` is a ``core.physics.params.HapkeParams`` with 3 bands (R, G, B = one band
    each) or a library Entry (``entry.params(...)`` needs bands; pass HapkeParams). ``bands3`` is
    a :class:`Bands3` (or a mapping with its field names): per-channel direct-sun irradiance
    ``j`` (W m^-2 um^-1), diffuse sky irradiance ``e_sky`` (W m^-2 um^-1), ``wavelength_um`` and
    ``temperature_k`` (K, thermal term; None = the entry's). ``to_sun_world`` is the unit vector
    towards the sun in world space. ``settings`` is a :class:`ShaderSettings`, a mapping, or the
    scene's ``scene.ssmc`` property group (method "svm" | "osl", h_function, prune_tol, sky).
``update_bands(material, params, bands3, to_sun_world=None)``
    Cheap per-pass update for the next 3 bands: sets group-input (or OSL-script) default values
    only, never rebuilds a tree. The set of terms must be the same as at build time (it raises
    otherwise; call build_material again).
``set_emission_depth(material, max_bounces) -> bool``
    The emission gate: the sky/thermal emission is seen by rays of at most ``max_bounces``
    bounces (0 when built: camera rays only); ``blender.render`` sets the scene's every pass.
``sun_lamp_color_strength(bands3) -> ((r, g, b), strength)``
    The Sun lamp must deliver J per channel: colour J / max(J), strength max(J) (W m^-2 um^-1).
``read_state(material) -> (flags, ShaderSettings)``
    The build state ``build_material`` stores on the material as ``mat["ssmc_state"]``: a small
    JSON string ``{"version": 1, "flags": {...}, "settings": {...}}`` (parsed, never evaluated).
    An unknown version, or a material built by an earlier release (state as a Python repr in
    ``ssmc_flags`` / ``ssmc_settings``, no longer read), raises SSMCInputError saying to call
    ``build_material`` again; the render does (``blender.render`` builds every material afresh in
    a job, and rebuilds one whose update fails), and building removes the old keys.

Physics mapping (notes §1): a Diffuse BSDF lit by a Sun lamp of irradiance J renders J C mu0/pi,
so C = pi BRDF(sun, view) = pi r / mu0 (reflectance factor) gives I = J r exactly for direct sun,
with Cycles' shadows. The specular term is direct-sun too and is folded into C. Thermal and sky
radiance go to an Emission closure of strength 1 (radiance = colour; tested) for rays of at most
max_bounces bounces, 0 for others (the emission gate, ``set_emission_depth``). World must be black:
sky light is the material's sky term (see docs/shaders.md for what is exact and what approximate).
Output radiance unit: W m^-2 sr^-1 um^-1 when J is in W m^-2 um^-1.

Scene requirements (the render pipeline sets them): black world; Sun lamp per
``sun_lamp_color_strength``; ``scene.cycles.light_sampling_threshold = 0`` (the default 0.01 turns
radiance below ~0.01 into Russian-roulette noise); ``osl.enable_osl(scene)`` for method "osl".
Node groups: one per distinct term configuration (``group_name(flags)``), shared by every material
with the same terms -- all numbers are inputs on each material's group node.
"""
from __future__ import annotations

import dataclasses
import json

import numpy as np

import bpy

from ..core.shading import shadertables
from ..core.shading.shaderparams import (Bands3, BuildReport, ShaderSettings, flags_and_pruning, input_values,
                                         program_for, terms_of)
from ..errors import SSMCInputError
from . import compat, nodebuild

HTABLE_IMAGE = "SSMC H-exact ratio table"
SMITH_IMAGE = "SSMC Smith masking table"
NODE_GROUP, NODE_DIFFUSE, NODE_EMISSION, NODE_ADD, NODE_OUT, NODE_OSL, NODE_AO = (
    "SSMC Hapke", "SSMC Diffuse", "SSMC Emission", "SSMC Add", "SSMC Output", "SSMC OSL", "SSMC AO")
#: the emission gate (sky + thermal radiance only where the ray has made at most max_bounces
#: bounces: see _wire_closures and set_emission_depth)
NODE_LIGHT_PATH, NODE_EMISSION_GATE = "SSMC Light Path", "SSMC Emission Gate"


def _ensure_table_image(name, table2d, what):
    """A float image holding table2d[x, y] (x along the width), values in R = G = B
    (nodebuild.ensure_float_image: idempotent, packed so a reopened .blend renders the same;
    tests/blender/test_shader_build.py round-trips it)."""
    t = np.asarray(table2d, dtype=np.float64).T              # rows = y index, columns = x index
    return nodebuild.ensure_float_image(name, np.repeat(t[..., None], 3, axis=-1), what)


def ensure_htable_image():
    """Ratio table H_exact/H_2002: x = sqrt(mu) axis, y = gamma axis (core.shading.shadertables)."""
    return _ensure_table_image(HTABLE_IMAGE, shadertables.h_ratio_table(),
                               "H_exact/H_2002 on (sqrt(mu), gamma) grid nodes k/(N-1); core.physics.hfunc exact")


def ensure_smith_image():
    """Smith masking integral F(b) on u = b/(1+b) (core.physics.hapke), a N x 1 image."""
    return _ensure_table_image(SMITH_IMAGE, shadertables.smith_f_table()[:, None],
                               "Smith F(b) on u = b/(1+b) grid nodes k/(N-1); core.physics.hapke._smith_F")


# ---- public API -----------------------------------------------------------------------------
def material_name(code) -> str:
    return f"SSMC_{int(code)}"


def ensure_ssmc_material(code, entry=None):
    """Get or create the material `SSMC_<code>` (never a `.001` copy); tag it with the code."""
    try:
        code = int(code)
    except (TypeError, ValueError):
        raise SSMCInputError(f"SSMC code {code!r} is not an integer", entry=code, field="code") from None
    if code < 0:
        raise SSMCInputError(f"SSMC code {code} must be >= 0 (it is the material pass index)", entry=code,
                             field="code")
    name = material_name(code)
    mat = bpy.data.materials.get(name)
    if mat is None:
        mat = bpy.data.materials.new(name)
    compat.set_material_use_nodes(mat)
    mat["ssmc_code"] = code
    mat.pass_index = code
    if entry is not None:
        for key, attr in (("ssmc_name", "name"), ("ssmc_source", "source"), ("ssmc_file", "source_file")):
            v = getattr(entry, attr, None)
            if v is not None:
                mat[key] = str(v)
        if hasattr(entry, "params"):     # the real-time Principled beside it (blender.realtime)
            from . import realtime
            realtime.ensure_realtime_output(mat, entry)
    return mat


def group_name(flags: dict) -> str:
    """One SVM group per distinct term configuration: every number (w, h, xi, J-dependent values)
    is a group-node input set per material, so materials with the same terms share the group.
    Compact (Blender 4.5 names are at most 63 bytes), e.g. 'SSMC HS exact hg1 +opp +rough
    +spec(p,s) +thermal +sky16': spec(slope law paper|normalised, masking smith|paper)."""
    parts = ["SSMC HS", flags["H"], flags["PHASE"]]
    if flags.get("OPPOSITION"):
        parts.append("+opp")
    if flags.get("ROUGH"):
        parts.append("+rough")
    if flags.get("SPECULAR"):
        parts.append(f"+spec({flags['SPEC_NORM'][0]},{flags['MASKING'][0]})")
    if flags.get("THERMAL"):
        parts.append("+thermal")
    if flags.get("SKY"):
        parts.append("+skydem" if flags.get("SKY_VIEW") == "dem" else f"+sky{flags.get('AO_SAMPLES', 16)}")
    name = " ".join(parts)
    assert len(name.encode()) <= 63, name
    return name


def build_material(material, params, bands3, to_sun_world, settings=None, to_view_world=None) -> BuildReport:
    """Fill `material`'s node tree with the Hapke-Shepard shader (see module doc). Idempotent.

    ``to_view_world``: unit vector towards the sensor when every pixel shares it (orthographic
    camera; ``lut.view_direction_of(camera)``). Method "lut" needs it, and falls back to the
    analytic SVM group (saying why in ``report.notes``) without it or when the table cannot
    meet ``settings.lut_tol``."""
    settings = ShaderSettings.from_any(settings)
    bands3 = Bands3.from_any(bands3)
    if hasattr(params, "params") and not hasattr(params, "w"):
        raise SSMCInputError("build_material needs HapkeParams for 3 bands (call entry.params(bands))",
                             entry=getattr(params, "code", None), field="params")
    vals = input_values(params, bands3, to_sun_world, settings)   # validates before touching bpy data
    flags, pruned = flags_and_pruning(params, bands3, vals["sun"], settings, vals)
    program = program_for(flags)
    bake, why_not = None, None
    if settings.method == "lut":
        bake, why_not = _lut_bake(params, vals, flags, settings, to_view_world)
    method = "svm" if settings.method == "lut" and bake is None else settings.method
    report = BuildReport(material.name, method, settings.h_function, flags=flags, pruned=pruned,
                         terms=terms_of(flags))
    if why_not:
        report.notes.append(f"table method not used ({why_not}): analytic SVM group")
    img = {"htable": ensure_htable_image() if program.uses("htable") else None,
           "smithf": ensure_smith_image() if program.uses("smithf") and method == "svm" else None}
    if method == "osl" and program.uses("smithf"):
        img["smithf"] = ensure_smith_image()
    tree = compat.set_material_use_nodes(material)
    if method in ("svm", "lut"):
        if method == "lut":
            from . import lut
            group, report.node_count = lut.build_group(material, bake, ao_samples=settings.ao_samples,
                                                             sky_view=settings.sky_view)
            report.table_size = (int(bake.rgba.shape[1]), int(bake.rgba.shape[0]))
            report.table_error = bake.max_error_rel
        else:
            group = nodebuild.build_svm_group(group_name(flags), program, img, force=settings.force_rebuild)
            report.node_count = len(group.nodes)
        report.group = group.name
        src = nodebuild.ensure_node(tree, NODE_GROUP, "ShaderNodeGroup", location=(-400, 0))
        old = src.node_tree
        if old is not group:
            src.node_tree = group
            if old is not None and old.users == 0 and old.name.startswith(("SSMC HS ", "SSMC LUT ")):
                bpy.data.node_groups.remove(old)       # no stale configuration groups left behind
        if method != "lut":
            from . import lut
            lut.remove_group(material)
        keep = [NODE_GROUP]
        if tree.nodes.get(NODE_OSL) is not None:
            tree.nodes.remove(tree.nodes[NODE_OSL])
    else:
        from . import osl
        src, extra = osl.build_osl_node(tree, material, program, img, NODE_OSL, NODE_AO)
        report.group = src.script.name if src.script else None
        report.node_count = 1 + len(extra)
        keep = [NODE_OSL] + extra
        if tree.nodes.get(NODE_GROUP) is not None:
            tree.nodes.remove(tree.nodes[NODE_GROUP])
        from . import lut
        lut.remove_group(material)                 # a table built before for this material
    if method == "lut":
        _wire_closures(tree, src, _LutOutputs(flags, settings.term), dataclasses.replace(settings, term="total"), keep)
    else:
        _wire_closures(tree, src, program, settings, keep)
        _set_inputs(src, program, vals)
    write_state(material, flags, settings)
    # thermal/sky emission is surface radiance, not a light source: no next-event sampling of the
    # terrain as a mesh light (it would light other facets at bounce 0 and cost light-tree time)
    if hasattr(material, "cycles") and hasattr(material.cycles, "emission_sampling"):
        material.cycles.emission_sampling = "NONE"
    material["ssmc_method"] = method
    material["ssmc_h_function"] = settings.h_function
    material["ssmc_sun"] = [float(x) for x in vals["sun"]]
    if to_view_world is not None:
        material["ssmc_view"] = [float(x) for x in np.asarray(to_view_world, float).reshape(3)]
    material["ssmc_pruned_terms"] = ",".join(p.term for p in pruned if p.by_tolerance)
    material["ssmc_pruned"] = "; ".join(f"{p.term}<={p.bound_rel:.3g}J/pi" for p in pruned)
    if report.table_size:
        material["ssmc_table"] = f"{report.table_size[0]}x{report.table_size[1]} error<={report.table_error:.2g}"
    elif "ssmc_table" in material:
        del material["ssmc_table"]
    from . import realtime
    realtime.ensure_realtime_output(material)   # the tree was rebuilt: put the stored real-time output back
    return report


class _LutOutputs:
    """What `_wire_closures` needs to know of a LUT group: outputs reff and emit (the term
    selection is already in the table), whether emit is wired, no AO."""
    class _Out:
        def __init__(self, name):
            self.name = name

    def __init__(self, flags, term):
        from ..core.shading import shaderlut
        _d, _s, want_t = shaderlut.wanted(flags, term)
        self.outputs = [self._Out("reff"), self._Out("emit")]
        self.flags = {"THERMAL": want_t, "SKY": shaderlut.wanted_sky(flags, term)}
        self.wire_reff = term in ("total", "diffuse", "specular")

    def uses(self, name):
        return False


def _lut_bake(params, vals, flags, settings, to_view_world):
    """(bake, None) or (None, why the table method does not apply)."""
    from ..core.shading import shaderlut
    if to_view_world is None:
        return None, "no single view direction: it needs an orthographic camera"
    b = shaderlut.bake_to_tolerance(params, vals["sun"], to_view_world, flags=flags, term=settings.term,
                                    h_function=settings.h_function, vals=vals, tol=settings.lut_tol)
    if b.max_error_rel > settings.lut_tol:
        return None, (f"interpolation error {b.max_error_rel:.2g} > tolerance {settings.lut_tol:g} "
                      f"at {b.rgba.shape[1]}x{b.rgba.shape[0]} texels")
    return b, None


def _wire_closures(tree, src, program, settings, keep):
    """Group/script -> Diffuse BSDF (colour = reff) + Emission (colour = emit, strength 1)."""
    reff_out, emit_out = {"total": ("reff", "emit"), "diffuse": ("reff_diffuse", None),
                          "specular": ("reff_specular", None), "thermal": (None, "thermal"),
                          "sky": (None, "sky")}[settings.term]
    need_emit = emit_out is not None and (program.flags.get("THERMAL") or program.flags.get("SKY"))
    need_diff = reff_out is not None and getattr(program, "wire_reff", True)
    names = list(keep)
    for l in list(tree.links):
        tree.links.remove(l)
    out = nodebuild.ensure_node(tree, NODE_OUT, "ShaderNodeOutputMaterial", location=(400, 0))
    out.target = "ALL"
    out.is_active_output = True
    names.append(NODE_OUT)
    shaders = []
    if need_diff:
        d = nodebuild.ensure_node(tree, NODE_DIFFUSE, "ShaderNodeBsdfDiffuse", location=(0, 100))
        d.inputs["Roughness"].default_value = 0.0      # Lambert (Oren-Nayar off)
        tree.links.new(src.outputs[reff_out], d.inputs["Color"])
        names.append(NODE_DIFFUSE)
        shaders.append(d.outputs[0])
    if need_emit:
        e = nodebuild.ensure_node(tree, NODE_EMISSION, "ShaderNodeEmission", location=(0, -100))
        tree.links.new(src.outputs[emit_out], e.inputs["Color"])
        # Strength 1 where the ray that found this surface has made at most `max_bounces` bounces
        # (0: camera rays only), else 0. Without the gate a BSDF-sampled ray from another facet's
        # Diffuse BSDF that hits this surface picks up its sky/thermal emission as light, even at
        # max_bounces 0 (Cycles counts an emitter found by the last bounce's BSDF ray as direct
        # light; emission_sampling NONE only stops next-event sampling): one order of terrain
        # inter-reflection more for the sky than for the sun, reflected with the sun-geometry
        # colour -- at 1 sample per pixel +7-66% on a few SSMC 3 samples of the demo (issue #25
        # item 19, docs/shaders.md "Sky"). At max_bounces 1 Cycles itself stops at depth 1 (the
        # gate changes nothing there, measured); the gate makes 0 behave the same way.
        lp = nodebuild.ensure_node(tree, NODE_LIGHT_PATH, "ShaderNodeLightPath", location=(-200, -300))
        old = tree.nodes.get(NODE_EMISSION_GATE)
        fresh = old is None or old.bl_idname != "ShaderNodeMath"
        gate = nodebuild.ensure_node(tree, NODE_EMISSION_GATE, "ShaderNodeMath", location=(-100, -250))
        gate.operation = "LESS_THAN"
        gate.use_clamp = False
        if fresh:
            gate.inputs[1].default_value = 0.5          # max_bounces 0 until set_emission_depth says
        tree.links.new(lp.outputs["Ray Depth"], gate.inputs[0])
        tree.links.new(gate.outputs["Value"], e.inputs["Strength"])
        names += [NODE_EMISSION, NODE_LIGHT_PATH, NODE_EMISSION_GATE]
        shaders.append(e.outputs[0])
    if len(shaders) == 2:
        add = nodebuild.ensure_node(tree, NODE_ADD, "ShaderNodeAddShader", location=(200, 0))
        tree.links.new(shaders[0], add.inputs[0])
        tree.links.new(shaders[1], add.inputs[1])
        names.append(NODE_ADD)
        tree.links.new(add.outputs[0], out.inputs["Surface"])
    elif shaders:
        tree.links.new(shaders[0], out.inputs["Surface"])
    nodebuild.remove_nodes_except(tree, names)
    if program.uses("ao") and tree.nodes.get(NODE_AO) is not None:
        from . import osl
        osl.link_ao(tree, src, NODE_AO)


def set_emission_depth(material, max_bounces: int) -> bool:
    """Let the material's sky + thermal emission be seen by rays of at most `max_bounces` bounces
    (Cycles' max_bounces of the scene it renders in): the camera ray (depth 0) always; with
    max_bounces N > 0 also the indirect rays of N bounces, so the emission reaches the camera after
    at most N terrain reflections, as the sun's light does. Returns False where the material has no
    emission gate (no sky or thermal term). blender.render sets it every pass."""
    n = int(max_bounces)
    if n < 0:
        raise SSMCInputError(f"max_bounces {n} < 0", entry=material.name, field="max_bounces")
    tree = material.node_tree
    gate = tree.nodes.get(NODE_EMISSION_GATE) if tree is not None else None
    if gate is None:
        return False
    gate.inputs[1].default_value = n + 0.5
    return True


def _source_node(material):
    tree = material.node_tree
    node = tree.nodes.get(NODE_GROUP) or tree.nodes.get(NODE_OSL)
    if node is None:
        raise SSMCInputError("material has no SSMC shader; call build_material first", entry=material.name,
                             field="node_tree")
    return node


def _set_inputs(node, program, vals):
    by_name = {s.name: s for s in node.inputs}
    for decl in program.inputs:
        if decl.name in vals and decl.name in by_name:
            v = vals[decl.name]
            nodebuild.set_socket_value(by_name[decl.name], v if np.ndim(v) == 0 else tuple(np.asarray(v, float)))


def update_bands(material, params, bands3, to_sun_world=None, to_view_world=None) -> None:
    """Set the next 3 bands' values on the material's shader node (no tree rebuild).

    Raises SSMCInputError when these bands need a term the material was built without (e.g. a
    thermal band after reflective ones): call build_material again for such a pass."""
    bands3 = Bands3.from_any(bands3)
    node = _source_node(material)
    flags, settings = read_state(material)
    vals = input_values(params, bands3, to_sun_world, settings)
    exact_flags, _ = flags_and_pruning(params, bands3, vals.get("sun"),
                                       dataclasses.replace(settings, prune_tol=0.0), vals)
    tol_pruned = set(material.get("ssmc_pruned_terms", "").split(",")) - {""}
    names = {"THERMAL": "thermal", "SKY": "sky", "SPECULAR": "specular", "OPPOSITION": "opposition",
             "ROUGH": "roughness"}
    recheck = []
    for key, term in names.items():
        if exact_flags.get(key) and not flags.get(key):
            if term not in tol_pruned:
                raise SSMCInputError(f"these bands need the {term} term, which the material was built "
                                     "without; call build_material again", entry=material.name, field=term)
            recheck.append(key)
    if recheck:
        # a term left out for these bands' predecessors must still be under the tolerance now
        from ..core.shading.shaderparams import term_bounds
        j = np.asarray(bands3.j, float)
        scale = np.where(j > 0, j / np.pi, 1.0)
        on = {k: True for k in recheck}
        for term, bound, _how in term_bounds(params, bands3, vals, on, settings):
            if float(np.max(np.asarray(bound) / scale)) > settings.prune_tol:
                raise SSMCInputError(f"the {term} term, left out at build time, exceeds the prune tolerance "
                                     "for these bands; call build_material again", entry=material.name,
                                     field=term)
    if material.get("ssmc_method") == "lut":
        _update_lut(material, params, vals, flags, settings, to_sun_world, to_view_world)
        return
    _set_inputs(node, program_for(flags), vals)


def _update_lut(material, params, vals, flags, settings, to_sun_world, to_view_world):
    """Rebake the material's table for the next bands / sun (same terms; same group and images)."""
    from ..core.shading import shaderlut
    from . import lut
    sun = vals["sun"] if to_sun_world is not None else np.asarray(material["ssmc_sun"], float)
    view = to_view_world if to_view_world is not None else material.get("ssmc_view")
    if view is None:
        raise SSMCInputError("table material has no view direction; call build_material again",
                             entry=material.name, field="to_view_world")
    b = shaderlut.bake_to_tolerance(params, sun, np.asarray(view, float), flags=flags,
                                    term=settings.term, h_function=settings.h_function, vals=vals,
                                    tol=settings.lut_tol)
    if b.max_error_rel > settings.lut_tol:
        raise SSMCInputError(f"the table cannot meet its tolerance for these bands (error {b.max_error_rel:.2g}); "
                             "call build_material again (it falls back to the analytic group)",
                             entry=material.name, field="lut_tolerance")
    lut.build_group(material, b, ao_samples=settings.ao_samples, sky_view=settings.sky_view)
    material["ssmc_sun"] = [float(x) for x in sun]
    material["ssmc_view"] = [float(x) for x in np.asarray(view, float).reshape(3)]
    material["ssmc_table"] = f"{b.rgba.shape[1]}x{b.rgba.shape[0]} error<={b.max_error_rel:.2g}"


# ---- build state on the material --------------------------------------------------------------
STATE_KEY = "ssmc_state"
STATE_VERSION = 1
_OLD_STATE_KEYS = ("ssmc_flags", "ssmc_settings")   # earlier releases: Python repr, no longer read


def write_state(material, flags: dict, settings: ShaderSettings) -> None:
    """Store the build state (term flags, shader settings) as versioned JSON on the material."""
    material[STATE_KEY] = json.dumps({"version": STATE_VERSION, "flags": dict(sorted(flags.items())),
                                      "settings": dataclasses.asdict(settings)}, sort_keys=True)
    for k in _OLD_STATE_KEYS:
        if k in material:
            del material[k]


def read_state(material) -> tuple[dict, ShaderSettings]:
    """(flags, settings) that ``build_material`` stored; SSMCInputError (field "ssmc_state") when
    there is none, it is not JSON, its version is unknown, or it was written by an earlier release:
    the material must be built again."""
    def bad(msg):
        return SSMCInputError(f"{msg}; call build_material again", entry=material.name, field=STATE_KEY)
    text = material.get(STATE_KEY)
    if text is None:
        if any(k in material for k in _OLD_STATE_KEYS):
            raise bad("the material was built by an earlier release (its build state is not "
                      f"versioned JSON, version {STATE_VERSION})")
        raise bad("the material has no SSMC build state")
    try:
        d = json.loads(str(text))
    except ValueError:
        raise bad("the material's build state is not valid JSON") from None
    version = d.get("version") if isinstance(d, dict) else None
    if version != STATE_VERSION:
        raise bad(f"the material's build state has version {version!r}; this release reads version "
                  f"{STATE_VERSION}")
    flags, sett = d.get("flags"), d.get("settings")
    if not isinstance(flags, dict) or not isinstance(sett, dict):
        raise bad("the material's build state lacks its flags or settings")
    try:
        settings = ShaderSettings(**sett)
    except TypeError as exc:
        raise bad(f"the material's build state has unknown settings ({exc})") from None
    except SSMCInputError as exc:
        raise bad(f"the material's build state has invalid settings ({exc.message})") from None
    return flags, settings
