"""The cheap rungs of the method ladder and the automatic choice, on the Blender side (issue #14).

`render_lambert`: the Lambertian rung -- the deferred method's buffer render (blender.deferred) with
every band from core.pareto.lambert_shade (a Lambertian of the same directional-hemispherical
albedo as each Hapke material). `chosen_scene(prep)`: with `[render] accuracy` and method "auto",
the scene with the settings of the rung core.methodchoice picks (mesh spacing resolved against
the camera's GSD and the DEM's posts), and the choice to record in render.json.
"""
from __future__ import annotations

import dataclasses
import time

import numpy as np


def render_lambert(scene, job, *, samples: int, to_view=None, camera_location=None, sky_view=None,
                   reason: str = "lambert", h_function="exact", progress=None, stream=None, workdir=None):
    """Every band of `job` as a Lambertian of albedo r_h(mu0) per material (core.pareto): one
    buffer render. Returns a blender.render.BandRender."""
    from ..core import deferred as core_deferred
    from ..core.pareto import lambert_albedo, lambert_shade
    from .deferred import render_buffers
    from .render import BandRender, Progress
    k = core_deferred.supersample_factor(samples)
    prog = Progress(2, progress, stream)
    try:
        prog.step(0, f"buffers: 1 Cycles render at {k}x{k} point samples per pixel")
        t = time.perf_counter()
        buf = render_buffers(scene, k, sun_name=job.sun_name, workdir=workdir)
        t_buf = time.perf_counter() - t
        prog.step(1, f"{len(job.bands)} Lambertian bands from the buffers")
        t = time.perf_counter()
        vd = None
        fn = sky_view[0] if sky_view is not None else None
        if fn is not None and np.any(np.asarray(job.sky) > 0):
            cov = buf.alpha > 0.5
            vd = np.full(buf.alpha.shape, np.nan)
            vd[cov] = fn(buf.position[cov])
        mu0 = float(np.asarray(job.to_sun, float)[2] / np.linalg.norm(job.to_sun))
        alb = {c: lambert_albedo(p, mu0, h_function) for c, p in job.params.items()}
        rad = lambert_shade(buf, alb, direct=job.direct, sky=job.sky, sky_view=vd, to_view=to_view,
                            camera_location=camera_location)
        t_sh = time.perf_counter() - t
    except BaseException:
        prog.end("failed")
        raise
    prog.end(f"{len(job.bands)} bands from 1 buffer render")
    alpha, normal, position, code = core_deferred.pixel_geometry(buf)
    passes = [{"pass": 1, "buffers": "normal, position, material index, sun factor", "supersample": k,
               "seconds": round(t_buf, 3)},
              {"bands": list(job.bands.names), "seconds": round(t_sh, 3),
               "model": "Lambertian, albedo r_h(mu0) of each material at the sun's incidence on the horizontal"}]
    return BandRender(radiance=rad, alpha=alpha, normal=normal, position=position, code=code,
                      pass_seconds=[t_buf, t_sh], passes=passes,
                      method={"method": "lambert", "method_reason": reason, "supersample": k})


def chosen_scene(prep):
    """(prep', choice) -- `prep` with the scene of the chosen rung, or (prep, None) without
    `[render] accuracy` (core.methodchoice.choose). The rung's values pass the scene schema's
    checks again (core.scene.check_override_value)."""
    from ..core import methodchoice
    from ..core.scene import check_override_value
    sc = prep.scene
    choice = methodchoice.choose(sc["render"], file=sc.path)
    if choice is None:
        return prep, None
    px = None
    if not sc.flat:
        px = min(abs(float(prep.dem.pixel_size_m[0])), abs(float(prep.dem.pixel_size_m[1])))
    ov = methodchoice.scene_overrides(choice, camera_gsd_m=prep.gsd_m, dem_pixel_m=px)
    data = sc.to_dict()
    for sec, kv in ov.items():
        for k, v in kv.items():
            data[sec][k] = check_override_value(sec, k, v, file=methodchoice.BOUNDS_FILE)
    return dataclasses.replace(prep, scene=dataclasses.replace(sc, data=data)), choice


def describe(choice) -> str:
    s = choice.settings
    return (f"auto ({choice.rung}): {s['method']}, shader {s['shader_method']}, H {s['h_function']}, prune "
            f"{s['prune_tolerance']:g}, mesh {s['mesh']}{'' if s['mesh'] == 'full' else 'x GSD'}, "
            f"{s['samples']} samples; predicted p99 {choice.predicted_p99:.2g} <= accuracy {choice.bound:g} "
            f"(time {choice.time_ratio:.2f}x Principled)")

