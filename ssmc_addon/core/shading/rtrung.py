"""The real-time mapped materials (issue #17, paper Section 4) as rungs of the method ladder (issue #14).

bpy-free. Two rungs, both scored by bench_pareto against the same reference as every other rung:

- ``realtime`` (Blender side: blender.rungs.render_realtime): Cycles renders each SSMC material's
  real-time Principled BSDF (core.shading.realtime.fit_principled) -- the same fit the viewport / EEVEE /
  glTF material gets, made over each Cycles pass's 3 bands (``principled_pass``) instead of RGB so
  that every band of the scene has a rendered value. Sky: a uniform world of radiance E_sky / pi
  (irradiance E_sky on a horizontal plane), Cycles' own terrain occlusion of it.
- ``phong``: the OpenGL lighting model of Eq. 3 with the least-squares Phong fit
  (core.shading.realtime.fit_phong; ambient rho_a = r_hd(mu_ref) / pi, Sec. 4.2), evaluated by the core per
  point sample from the render's own geometry (the deferred method's buffers; ``phong_shade``). No
  Blender material is OpenGL: this rung is what a fixed-function renderer given these parameters
  would compute, not a Blender render.
"""
from __future__ import annotations

import numpy as np

from . import realtime as core_rt
from ..render.deferred import pixel_mean, point_samples
from ..physics.geometry import unit_vectors


def phong_parameters(params, h_function: str = "exact") -> dict:
    """Eq. 3's parameters of one material over its bands: rho_d, rho_s, rho_a (nb,) sr^-1 and one
    zeta -- core.shading.realtime.fit_phong over core.shading.realtime.geometry_set(), rho_a of Sec. 4.2."""
    gset = core_rt.geometry_set()
    fit = core_rt.fit_phong(core_rt.hapke_r(params, gset.geom, h_function), gset)
    fit["rho_a"] = core_rt.mapped_phong(params, h_function=h_function)["rho_a"]
    return fit


def principled_pass(params3, h_function: str = "exact") -> dict:
    """Principled BSDF inputs for one Cycles pass (3 bands, in channel order): base_color (3,),
    one specular_ior_level (the band mean: the socket is not a colour, as core.shading.realtime.principled_rgb),
    roughness, ior -- core.shading.realtime.fit_principled with the entry's n (mean over the bands)."""
    gset = core_rt.geometry_set()
    ior = float(np.mean(params3.n))
    pr = core_rt.fit_principled(core_rt.hapke_r(params3, gset.geom, h_function), ior, gset)
    return {"base_color": [float(v) for v in pr["base_color"]],
            "specular_ior_level": float(np.mean(pr["specular_ior_level"])),
            "roughness": float(pr["roughness"]), "ior": float(pr["ior"])}


def phong_shade(buffers, phong: dict, *, direct, sky, to_sun, sky_view=None, to_view=None, camera_location=None):
    """The Phong rung from the deferred method's buffers (core.render.deferred.Buffers): per point sample
    L = J r_phong(i, e, g) vis + rho_a E_sky V_d (Eq. 3 with J_d = J_s = J, J_a = E_sky; W m^-2 sr^-1
    um^-1), vis = S / mu0 (the disc centre's visibility, as core.render.deferred.shade), averaged per pixel;
    0 off terrain and where the facet is not both lit and seen (core.physics.hapke.visible; the ambient
    term where it is not seen).
    phong: {code: phong_parameters(...)}; to_view (orthographic) or camera_location (m, perspective).
    Returns (ny, nx, nb)."""
    from ..physics.geometry import geometry_from_vectors
    direct = np.asarray(direct, float)
    e_sky = np.asarray(sky, float)
    nb = direct.size
    ps = point_samples(buffers, to_sun, to_view=to_view, camera_location=camera_location, sky_view=sky_view)
    cov, code, vis, vd = ps.cov, ps.code, ps.vis, ps.sky_view
    tv = ps.to_view if camera_location is not None else np.broadcast_to(unit_vectors(ps.to_view), ps.normal.shape)
    geom = geometry_from_vectors(ps.normal, unit_vectors(np.asarray(to_sun, float)), tv)
    seen = cov & (np.asarray(geom.mu) > 0.0)
    out = np.zeros((cov.size, nb))
    for c, p in phong.items():
        m = seen & (code == int(c))
        if not np.any(m):
            continue
        r = core_rt.phong_r(p["rho_d"], p["rho_s"], p["zeta"], geom[m])         # Eq. 3 / J, sr^-1
        out[m] = direct * r * vis[m][:, None] + np.asarray(p["rho_a"], float) * e_sky * vd[m][:, None]
    return pixel_mean(out, buffers.shape, buffers.k)


__all__ = ["phong_parameters", "principled_pass", "phong_shade"]
