"""The real-time mapped materials (issue #17, paper Section 4) as rungs of the method ladder (issue #14).

bpy-free. Two rungs, both scored by bench_pareto against the same reference as every other rung:

- ``realtime`` (Blender side: blender.rungs.render_realtime): Cycles renders each SSMC material's
  real-time Principled BSDF (core.realtime.fit_principled) -- the same fit the viewport / EEVEE /
  glTF material gets, made over each Cycles pass's 3 bands (``principled_pass``) instead of RGB so
  that every band of the scene has a rendered value. Sky: a uniform world of radiance E_sky / pi
  (irradiance E_sky on a horizontal plane), Cycles' own terrain occlusion of it.
- ``phong``: the OpenGL lighting model of Eq. 3 with the least-squares Phong fit
  (core.realtime.fit_phong; ambient rho_a = r_hd(mu_ref) / pi, Sec. 4.2), evaluated by the core per
  point sample from the render's own geometry (the deferred method's buffers; ``phong_shade``). No
  Blender material is OpenGL: this rung is what a fixed-function renderer given these parameters
  would compute, not a Blender render.
"""
from __future__ import annotations

import numpy as np

from . import realtime as core_rt
from .deferred import _pixel_major, _unit, block_mean


def phong_parameters(params, h_function: str = "exact") -> dict:
    """Eq. 3's parameters of one material over its bands: rho_d, rho_s, rho_a (nb,) sr^-1 and one
    zeta -- core.realtime.fit_phong over core.realtime.geometry_set(), rho_a of Sec. 4.2."""
    gset = core_rt.geometry_set()
    fit = core_rt.fit_phong(core_rt.hapke_r(params, gset.geom, h_function), gset)
    fit["rho_a"] = core_rt.mapped_phong(params, h_function=h_function)["rho_a"]
    return fit


def principled_pass(params3, h_function: str = "exact") -> dict:
    """Principled BSDF inputs for one Cycles pass (3 bands, in channel order): base_color (3,),
    one specular_ior_level (the band mean: the socket is not a colour, as core.realtime.principled_rgb),
    roughness, ior -- core.realtime.fit_principled with the entry's n (mean over the bands)."""
    gset = core_rt.geometry_set()
    ior = float(np.mean(params3.n))
    pr = core_rt.fit_principled(core_rt.hapke_r(params3, gset.geom, h_function), ior, gset)
    return {"base_color": [float(v) for v in pr["base_color"]],
            "specular_ior_level": float(np.mean(pr["specular_ior_level"])),
            "roughness": float(pr["roughness"]), "ior": float(pr["ior"])}


def phong_shade(buffers, phong: dict, *, direct, sky, to_sun, sky_view=None, to_view=None, camera_location=None):
    """The Phong rung from the deferred method's buffers (core.deferred.Buffers): per point sample
    L = J r_phong(i, e, g) vis + rho_a E_sky V_d (Eq. 3 with J_d = J_s = J, J_a = E_sky; W m^-2 sr^-1
    um^-1), vis = S / mu0 (the disc centre's visibility, as core.deferred.shade), averaged per pixel;
    0 off terrain and where the facet is not both lit and seen (core.hapke.visible; the ambient
    term where it is not seen).
    phong: {code: phong_parameters(...)}; to_view (orthographic) or camera_location (m, perspective).
    Returns (ny, nx, nb)."""
    from .geometry import geometry_from_vectors
    direct = np.asarray(direct, float)
    e_sky = np.asarray(sky, float)
    nb = direct.size
    k = buffers.k
    ny, nx = buffers.shape
    cov = _pixel_major(buffers.alpha > 0.5, k)
    code = np.where(cov, _pixel_major(buffers.code, k), -1).astype(np.int64)
    nrm = _unit(np.where(cov[:, None], _pixel_major(np.nan_to_num(np.asarray(buffers.normal, float)), k),
                         (0.0, 0.0, 1.0)))
    s = _unit(np.asarray(to_sun, float))
    if camera_location is not None:
        pos = np.where(cov[:, None], _pixel_major(np.nan_to_num(np.asarray(buffers.position, float)), k), 0.0)
        tv = _unit(np.asarray(camera_location, float) - pos)
    else:
        tv = np.broadcast_to(_unit(np.asarray(to_view, float)), nrm.shape)
    geom = geometry_from_vectors(nrm, s, tv)
    mu0 = nrm @ s
    vis = np.where(cov & (mu0 > 0.0), np.clip(_pixel_major(buffers.sun, k) / np.maximum(mu0, 1e-300), 0.0, 1.0),
                   0.0)
    vd = np.ones(cov.shape) if sky_view is None else np.clip(np.nan_to_num(_pixel_major(sky_view, k), nan=1.0),
                                                              0.0, 1.0)
    seen = cov & (np.asarray(geom.mu) > 0.0)
    out = np.zeros((cov.size, nb))
    for c, p in phong.items():
        m = seen & (code == int(c))
        if not np.any(m):
            continue
        r = core_rt.phong_r(p["rho_d"], p["rho_s"], p["zeta"], geom[m])         # Eq. 3 / J, sr^-1
        out[m] = direct * r * vis[m][:, None] + np.asarray(p["rho_a"], float) * e_sky * vd[m][:, None]
    # back to (K ny, K nx, nb) image order, then the per-pixel mean
    img = out.reshape(ny, nx, k, k, nb).swapaxes(1, 2).reshape(ny * k, nx * k, nb)
    return block_mean(img, k)


__all__ = ["phong_parameters", "principled_pass", "phong_shade"]
