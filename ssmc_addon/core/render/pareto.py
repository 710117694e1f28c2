"""Speed against accuracy (issue #14 item 1), the bpy-free half: the error metric, the Pareto
front, the Lambertian rung and the table of measured error bounds the automatic method choice
reads (core.render.methodchoice). The sweep itself (Cycles renders) is benchmarks/bench_pareto.py.

Error metric: relative error per band of a render against the reference render of the same
scene, |L - L_ref| / max(|L_ref|, floor), floor = 1e-6 J/pi per band (a shadowed pixel with no sky
light is 0 in both), over the pixels fully covered by terrain in both; reported as median, 99th
percentile and maximum per band. The reference is the core evaluated per point sample from the
render's own geometry (the deferred method, exact H, full DEM mesh) at 64 point samples per pixel
(the antialiasing part).
"""
from __future__ import annotations

import math

import numpy as np

#: the relative error's floor, a fraction of J/pi (radiance of a white Lambertian facing the sun)
FLOOR_J_OVER_PI = 1e-6


def relative_error(img, ref, direct) -> np.ndarray:
    """|img - ref| / max(|ref|, FLOOR_J_OVER_PI J/pi) per pixel and band ((..., nb), 1)."""
    img = np.asarray(img, float)
    ref = np.asarray(ref, float)
    floor = FLOOR_J_OVER_PI * np.asarray(direct, float) / math.pi
    return np.abs(img - ref) / np.maximum(np.abs(ref), np.maximum(floor, 1e-300))


def error_stats(img, ref, direct, mask) -> dict:
    """{"median", "p99", "max"}: lists per band of the relative error over the pixels in `mask`
    ((ny, nx) bool), plus "pixels". Non-finite pixels of `img` count as an infinite error."""
    rel = relative_error(img, ref, direct)[np.asarray(mask, bool)]
    rel = np.where(np.isfinite(rel), rel, np.inf)
    if rel.shape[0] == 0:
        raise ValueError("no pixel to compare")
    with np.errstate(invalid="ignore"):          # inf - inf inside the interpolation: the result is inf
        med, p99 = np.median(rel, axis=0), np.percentile(rel, 99, axis=0)
    return {"median": np.where(np.isnan(med), np.inf, med).tolist(),
            "p99": np.where(np.isnan(p99), np.inf, p99).tolist(),
            "max": rel.max(axis=0).tolist(), "pixels": int(rel.shape[0])}


def pixel_classes(buffers):
    """Per pixel (ny, nx) bool masks from a render's point samples (core.render.deferred.Buffers):
    interior (fully covered, one SSMC code, all samples lit or all shadowed), edge (coverage or code
    mixed within the pixel), shadow boundary (lit and shadowed samples, not an edge). The error
    bound of a rung is its p99 over interior pixels; edge and shadow-boundary pixels are
    antialiasing, set by samples and resolution, and reported separately."""
    k = buffers.k
    ny, nx = buffers.shape

    def blocks(a):
        return a.reshape(ny, k, nx, k).transpose(0, 2, 1, 3).reshape(ny, nx, k * k)
    cov = blocks(buffers.alpha > 0.5)
    code = blocks(np.where(buffers.alpha > 0.5, buffers.code, -1))
    lit = blocks(buffers.sun > 0.0)
    full = cov.all(-1)
    edge = cov.any(-1) & (~full | (code.min(-1) != code.max(-1)))
    shadow = full & ~edge & lit.any(-1) & ~lit.all(-1)
    return {"interior": full & ~edge & ~shadow, "edge": edge, "shadow_boundary": shadow}


def pareto_front(times, errors) -> list[int]:
    """Indices of the points no other point beats in both time and error (ties kept), by time."""
    t = np.asarray(times, float)
    e = np.asarray(errors, float)
    order = np.lexsort((e, t))
    front, best = [], math.inf
    for k in order:
        if e[k] < best:
            front.append(int(k))
            best = e[k]
    return front


def lambert_albedo(params, mu0: float, h_function: str = "exact") -> np.ndarray:
    """Per band (nb,): the directional-hemispherical reflectance r_h(mu0) of the Hapke material
    (core.physics.hapke.directional_hemispherical_r, diffuse + specular; notes §2) -- the albedo A of the
    Lambertian rung, at the sun's incidence on a horizontal plane."""
    from ..physics.hapke import directional_hemispherical_r
    return np.asarray(directional_hemispherical_r(params, np.array(max(float(mu0), 1e-6)), h_function))


def lambert_shade(buffers, albedo: dict, *, direct, sky, sky_view=None, to_view=None, camera_location=None):
    """The Lambertian rung from the deferred method's buffers (core.render.deferred.Buffers): per point
    sample L = (A/pi) (J S + E_sky V_d) (W m^-2 sr^-1 um^-1; S = <mu0 vis>, the white-Lambertian sun
    factor; a Lambertian's sky radiance factor is A/pi at every mu), averaged per pixel; 0 where
    the sample's normal faces away from the sensor (mu <= 0, as core.physics.hapke.visible), given
    `to_view` (orthographic) or `camera_location` (m, perspective).
    albedo: {code: A (nb,)}. Returns (ny, nx, nb)."""
    from .deferred import pixel_mean, point_samples
    direct = np.asarray(direct, float)
    e_sky = np.asarray(sky, float)
    ps = point_samples(buffers, to_view=to_view, camera_location=camera_location, sky_view=sky_view)
    cov, code = ps.cov, ps.code
    a = np.zeros(code.shape + (direct.size,))
    for c, alb in albedo.items():
        a[code == int(c)] = np.asarray(alb, float)
    if ps.to_view is not None:
        cov = cov & (np.sum(ps.normal * ps.to_view, axis=-1) > 0.0)
    s = np.where(cov, np.clip(ps.sun, 0.0, None), 0.0)
    per = np.where(cov[..., None], a / math.pi * (direct * s[..., None] + e_sky * ps.sky_view[..., None]), 0.0)
    return pixel_mean(per, buffers.shape, buffers.k)


def bounds_table(results: list[dict], *, command: str, machine: str, commit: str | None = None) -> dict:
    """The table core.render.methodchoice reads, from bench_pareto's per-scene results: per rung (the
    same `settings` across scenes) the worst p99 / max / median relative error over scenes and
    bands, the worst time ratio to the Principled baseline, and the conditions the scenes were
    measured under (core.render.methodchoice.scene_conditions of each row: the bounces and projections,
    the ranges of view zenith and sun elevation, the union of the SSMC codes). The table records
    the command, the commit and the machine, and the accuracy range (core.render.methodchoice)."""
    from .methodchoice import ACCURACY_MAX, ACCURACY_MIN
    by = {}
    for r in results:
        key = r["rung"]
        e = by.setdefault(key, {"rung": key, "settings": r["settings"], "p99": 0.0, "max": 0.0, "median": 0.0,
                                "time_ratio": 0.0, "scenes": []})
        e["p99"] = max(e["p99"], max(r["error"]["p99"]))
        e["max"] = max(e["max"], max(r["error"]["max"]))
        e["median"] = max(e["median"], max(r["error"]["median"]))
        e["time_ratio"] = max(e["time_ratio"], r["time_ratio"])
        e["scenes"].append(r["scene"])
        c = r.get("conditions")
        if c is not None:
            ec = e.setdefault("conditions", {"max_bounces": [], "projection": [], "view_zenith_deg": [math.inf, -math.inf],
                                             "sun_elevation_deg": [math.inf, -math.inf], "codes": []})
            ec["max_bounces"] = sorted(set(ec["max_bounces"]) | {c["max_bounces"]})
            ec["projection"] = sorted(set(ec["projection"]) | {c["projection"]})
            for f in ("view_zenith_deg", "sun_elevation_deg"):
                ec[f] = [min(ec[f][0], c[f]), max(ec[f][1], c[f])]
            ec["codes"] = sorted(set(ec["codes"]) | set(c["codes"]))
    return {"format": "ssmc-method-bounds/1", "metric": "relative error against the reference render "
            "(core.render.pareto), worst band and scene; time as a ratio to a Principled BSDF render of the same scene "
            "(medians of repeated renders, CPU seconds)",
            "command": command, "commit": commit, "machine": machine,
            "accuracy_range": [ACCURACY_MIN, ACCURACY_MAX],
            "use": "the starting guess of the adaptive render (core.render.methodchoice.starting_guess) within each rung's "
                   "conditions; never the final word (core.render.accuracy estimates every render's own error)",
            "rungs": sorted(by.values(), key=lambda e: e["time_ratio"])}
