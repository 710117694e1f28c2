"""The cheap rungs of the method ladder and the automatic choice, on the Blender side (issue #14).

`render_lambert`: the Lambertian rung -- the deferred method's buffer render (blender.deferred) with
every band from core.render.pareto.lambert_shade (a Lambertian of the same directional-hemispherical
albedo as each Hapke material); `render_phong`, `render_realtime`: the real-time mapped materials
(issue #17). They are rungs of the speed / accuracy chart (benchmarks/bench_pareto.py); `[render]
accuracy` never picks them (it runs blender.adaptive, whose run-time error estimate needs the
deferred method: core.render.methodchoice).
"""
from __future__ import annotations

import math
import time

import numpy as np

from ..core.render.rendermethods import runners


def render_lambert(scene, job, *, samples: int, to_view=None, camera_location=None, sky_view=None,
                   reason: str = "lambert", h_function="exact", progress=None, stream=None, workdir=None):
    """Every band of `job` as a Lambertian of albedo r_h(mu0) per material (core.render.pareto): one
    buffer render. Returns a blender.render.BandRender."""
    from ..core.render.pareto import lambert_albedo, lambert_shade

    def shade(buf, vd):
        mu0 = float(np.asarray(job.to_sun, float)[2] / np.linalg.norm(job.to_sun))
        alb = {c: lambert_albedo(p, mu0, h_function) for c, p in job.params.items()}
        return lambert_shade(buf, alb, direct=job.direct, sky=job.sky, sky_view=vd, to_view=to_view,
                             camera_location=camera_location)
    return _buffer_rung(scene, job, samples, shade, sky_view, "lambert", reason, "Lambertian",
                        "Lambertian, albedo r_h(mu0) of each material at the sun's incidence on the horizontal",
                        progress, stream, workdir)


def render_phong(scene, job, *, samples: int, to_view=None, camera_location=None, sky_view=None,
                 reason: str = "phong", h_function="exact", progress=None, stream=None, workdir=None):
    """Every band of `job` by the OpenGL lighting model (paper Eq. 3) with each material's
    least-squares Phong fit (core.shading.rtrung.phong_shade), evaluated by the core per point sample from
    one buffer render: no Blender material is OpenGL. Returns a blender.render.BandRender."""
    from ..core.shading.rtrung import phong_shade

    def shade(buf, vd):
        ph = {c: _phong_of(c, p, h_function) for c, p in job.params.items()}
        return phong_shade(buf, ph, direct=job.direct, sky=job.sky, to_sun=job.to_sun, sky_view=vd,
                           to_view=to_view, camera_location=camera_location)
    return _buffer_rung(scene, job, samples, shade, sky_view, "phong", reason, "Phong (Eq. 3)",
                        "OpenGL Eq. 3 (Blinn half vector), least-squares Phong fit per material "
                        "(core.shading.realtime.fit_phong), ambient r_hd/pi; core per point sample, not a Blender material",
                        progress, stream, workdir)


_PHONG_CACHE: dict = {}


def _phong_of(code, params, h_function):
    """phong_parameters per (material parameters, H choice), cached for the process (a fit per
    material, like the sky-factor tables of the deferred method)."""
    key = (id(params), h_function)
    hit = _PHONG_CACHE.get(key)
    if hit is None or hit[0] is not params:
        from ..core.shading.rtrung import phong_parameters
        hit = (params, phong_parameters(params, h_function))
        _PHONG_CACHE[key] = hit
    return hit[1]


def _buffer_rung(scene, job, samples, shade, sky_view, method, reason, what, model, progress, stream, workdir):
    """One buffer render (blender.deferred.render_buffers) and every band from `shade(buffers,
    sky_view_per_sample)`: the cheap rungs' common frame. Returns a blender.render.BandRender."""
    from ..core.render import deferred as core_deferred
    from .deferred import buffers_and_sky_view
    from ..core.render.renderplan import BandRender
    from .cycles_io import Progress
    prog = Progress(2, progress, stream)
    try:
        k, buf, t_buf, vd, _how, t = buffers_and_sky_view(
            scene, job, samples, sky_view, prog, f"{len(job.bands)} {what} bands from the buffers", workdir)
        rad = shade(buf, vd)
        t_sh = time.perf_counter() - t
    except BaseException:
        prog.end("failed")
        raise
    prog.end(f"{len(job.bands)} bands from 1 buffer render")
    alpha, normal, position, code = core_deferred.pixel_geometry(buf)
    passes = [{"pass": 1, "buffers": "normal, position, material index, sun factor", "supersample": k,
               "seconds": round(t_buf, 3)},
              {"bands": list(job.bands.names), "seconds": round(t_sh, 3), "model": model}]
    return BandRender(radiance=rad, alpha=alpha, normal=normal, position=position, code=code,
                      pass_seconds=[t_buf, t_sh], passes=passes,
                      method={"method": method, "method_reason": reason, "supersample": k})


def render_realtime(scene, job, *, samples: int, to_view=None, camera_location=None, sky_view=None,
                    reason: str = "realtime", h_function="exact", progress=None, stream=None, workdir=None):
    """Every band of `job` as Cycles renders each SSMC material's real-time Principled BSDF
    (blender.realtime, core.shading.rtrung.principled_pass: the fit made over each pass's 3 bands), in the
    passes of blender.render.render_bands (same point samples: `samples` as the deferred method).
    Sun: the lamp delivers J per channel; sky: the world is a uniform radiance E_sky / pi
    (irradiance E_sky on the horizontal) that Cycles occludes by the terrain itself (`sky_view`,
    `to_view`, `camera_location` are not used: the Principled BSDF is Cycles' own). The SSMC
    materials' real-time outputs and the world are restored afterwards. Returns a BandRender."""
    import contextlib

    import bpy

    from ..core.render import deferred as core_deferred
    from ..core.render.renderplan import pass_inputs
    from ..core.shading.shaderparams import sun_lamp_color_strength
    from . import realtime
    from .render import render_bands, ssmc_materials
    mats = ssmc_materials(scene)
    missing = [c for c in mats if c not in job.entries]
    if missing:
        from ..errors import SSMCInputError
        raise SSMCInputError(f"material of SSMC code {missing[0]} is not in the library", entry=missing[0],
                             field="code")
    world = scene.world
    bg = next((n for n in world.node_tree.nodes if n.type == "BACKGROUND"), None) if world is not None else None
    if bg is None:
        raise RuntimeError("the scene has no world background (blender.scene_setup.setup_world)")
    def update(sc, jb, idx):
        b3, inputs = pass_inputs(jb, idx)
        reports = []
        for code, mat in mats.items():
            st = _principled_of(code, jb.entries[code], b3, h_function)
            realtime.set_principled_inputs(mat, st)      # inputs only: the targets stay as the context set them
            reports.append(f"{mat.name}: real-time Principled {st['base_color']}, level "
                           f"{st['specular_ior_level']:.3g}, roughness {st['roughness']:.3g}, IOR {st['ior']:.3g}")
        color, strength = sun_lamp_color_strength({"j": inputs["direct_w_m2_um"]})
        sun = bpy.data.objects.get(jb.sun_name)
        if sun is None or sun.type != "LIGHT":
            raise RuntimeError(f"no '{jb.sun_name}' lamp in the scene (blender.scene_setup.setup_sun)")
        sun.data.color = color
        sun.data.energy = strength
        # a uniform sky of radiance E_sky / pi: irradiance E_sky on a horizontal plane
        bg.inputs["Color"].default_value = (*[float(e) / math.pi for e in inputs["sky_w_m2_um"]], 1.0)
        bg.inputs["Strength"].default_value = 1.0
        return reports

    saved_bg = (tuple(bg.inputs["Color"].default_value), float(bg.inputs["Strength"].default_value))
    saved_state = {c: m.get(realtime.STATE_KEY) for c, m in mats.items()}
    k = core_deferred.supersample_factor(samples)
    try:
        with contextlib.ExitStack() as stack:
            for code in sorted(mats):
                st = _principled_of(code, job.entries[code], pass_inputs(job, [0])[0], h_function)
                realtime._apply(mats[code], st)           # the nodes exist before the targets are swapped
                stack.enter_context(realtime.cycles_renders_realtime(mats[code]))
            r = render_bands(scene, job, progress=progress, update_pass=update, stream=stream, workdir=workdir,
                             supersample=k)
    finally:
        bg.inputs["Color"].default_value = saved_bg[0]
        bg.inputs["Strength"].default_value = saved_bg[1]
        for c, m in mats.items():
            if saved_state[c] is not None:
                realtime.ensure_realtime_output(m)        # the stored RGB real-time parameters again
    r.method = {"method": "realtime", "method_reason": reason, "supersample": k,
                "model": "Cycles, real-time Principled BSDF per material fitted over each pass's 3 bands "
                         "(core.shading.rtrung.principled_pass); sky a uniform world E_sky/pi"}
    return r


_PRINCIPLED_CACHE: dict = {}


def _principled_of(code, entry, b3, h_function):
    """core.shading.rtrung.principled_pass of `entry` over the 3 bands `b3`, cached per process (a fit per
    material and pass, like the per-material tables of the other rungs)."""
    key = (code, id(entry), tuple(b3.names), tuple(float(b.center_um) for b in b3), h_function)
    hit = _PRINCIPLED_CACHE.get(key)
    if hit is None or hit[0] is not entry:
        from ..core.shading.rtrung import principled_pass
        hit = (entry, principled_pass(entry.params(b3), h_function))
        _PRINCIPLED_CACHE[key] = hit
    return hit[1]


#: the rungs whose registry runner (core.render.rendermethods.METHODS[name].runner) is a function of this
#: module, resolved here: name -> render function (core.render.methodchoice.PLUGIN_RUNGS, bench_pareto)
RUNG_RENDERERS = {name: globals()[fn] for name, fn in runners("rungs").items()}
