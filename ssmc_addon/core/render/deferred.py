"""Deferred band rendering: every band's radiance from band-independent point-sample buffers.

With no terrain interreflection (`[render] max_bounces = 0`, paper Eq. 2 single scattering) the
light transport does not depend on the band: which facet a sample sees, its normal, whether the
sun reaches it and how much sky it sees. Cycles renders these once (blender.deferred) as point
samples -- k x k per pixel (`supersample_factor`), 1 sample each, box filter of 0.01 px -- and this
module computes, per sample and per band (W m^-2 sr^-1 um^-1, J in W m^-2 um^-1):

    L = J f(i, e, g) S  +  E_sky q(mu) V_d  +  gamma H(mu) B_lambda(T)

  f     BRDF of paper Eq. 2 (diffuse + opposition + roughness + specular, sr^-1) at the sun's centre
        direction and the sample's normal and view direction;
  S     the sun factor, pi x the sample of a white Lambertian lit by a unit sun with Cycles' cast
        shadows and the scene's sun disc = <mu0 vis> over the disc (1 sample: one disc point);
        so J f S is what the per-pass shader's Diffuse BSDF of colour pi f renders (blender.materials);
  q     r_hd(mu)/pi, the hemispherical-directional reflectance of a uniform sky (paper §4.2;
        core.render.bandkernel.sky_table with a SKY_QUADRATURE x SKY_QUADRATURE rule);
  V_d   the sky-view factor (fraction of the isotropic sky's irradiance a tilted facet receives,
        core.terrain.skyview), in place of the per-pass path's ambient occlusion;
  the thermal term gamma H(mu) B_lambda(T) (band-centre Planck radiance, as the shader).
All of it is core.render.bandkernel.band_radiance (equal to core.physics.hapke.evaluate to rounding, the
band-independent factors computed once per sample); S enters as the visibility S / mu0 of the
disc centre's direction (J r vis = J mu0 f vis = J f S).

Radiance is averaged per pixel (the k x k samples), not geometry, so material edges and shadow
boundaries are as exact as the samples. Off-terrain samples add 0 (premultiplied, like Cycles'
transparent film). The pixel's geometry layers are the mean normal/position over its terrain
samples and its code the most frequent code among them.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np

from ...errors import SSMCInputError
from ..physics.geometry import unit_vectors

#: First Gauss rule (n x n over the sky) of the sky factor table (core.render.bandkernel.sky_table,
#: refined per node until it meets bandkernel.SKY_QUADRATURE_TOL): 32 x 32 costs a quarter of the
#: 64 x 64 default (0.8 s against 3.1 s per material at 224 bands) and meets the tolerance for the
#: smooth bundled entries as it is; the glint entry 903 is refined (it was 23 % off at a fixed
#: 32 x 32) -- the sky term is <= ~30% of a pixel, the sky-view model good to ~1%.
SKY_QUADRATURE = 32

#: samples x bands evaluated at a time (bounds the temporaries: ~8 arrays of this many float64)
CHUNK_ELEMENTS = 1 << 21


def supersample_factor(samples: int) -> int:
    """k for k x k point samples per pixel: the smallest k with k^2 >= samples (4 -> 2, 16 -> 4)."""
    return max(1, int(math.ceil(math.sqrt(int(samples)) - 1e-9)))


@dataclass
class Buffers:
    """Band-independent point samples at k x the image resolution, (K ny, K nx[, 3]) arrays:
    world normal (shading normal, not necessarily unit), world position (m), SSMC code (int, -1
    off terrain), sun factor S = <mu0 vis> (see module doc), coverage (0/1 per point sample)."""
    normal: np.ndarray
    position: np.ndarray
    code: np.ndarray
    sun: np.ndarray
    alpha: np.ndarray
    k: int

    @property
    def shape(self):
        k = self.k
        return self.alpha.shape[0] // k, self.alpha.shape[1] // k


@dataclass
class Shaded:
    """Per-pixel result: radiance (ny, nx, nb) W m^-2 sr^-1 um^-1, alpha (ny, nx), normal and
    position (ny, nx, 3) (mean over terrain samples, NaN where none), code (ny, nx) float (NaN
    off terrain), seconds spent and samples x bands evaluated."""
    radiance: np.ndarray
    alpha: np.ndarray
    normal: np.ndarray
    position: np.ndarray
    code: np.ndarray
    seconds: float
    evaluations: int


def _pixel_major(a, k):
    """(R k, C k, ...) -> (R C k k, ...): each pixel's k x k samples consecutive."""
    r, c = a.shape[0] // k, a.shape[1] // k
    tail = a.shape[2:]
    return a.reshape((r, k, c, k) + tail).swapaxes(1, 2).reshape((r * c * k * k,) + tail)


@dataclass
class PointSamples:
    """The buffers unpacked per point sample, pixel-major (each pixel's k x k samples consecutive;
    m = pixels x k^2): `cov` (m,) terrain coverage, `code` (m,) int (-1 off terrain), `normal` (m, 3)
    unit world normal (+Z off terrain), `mu0` (m,) cosine to the sun centre, `sun` (m,) the sun
    factor S = <mu0 vis> (0 off terrain), `vis` (m,) the disc centre's visibility S / mu0 in [0, 1]
    (0 off terrain or facing away; mu0 and vis None without to_sun), `sky_view` (m,) V_d in [0, 1] (1 where none is given or off
    terrain), `to_view` the unit vector to the sensor per sample (m, 3) (camera_location given),
    the given `to_view` (3,), or None."""
    cov: np.ndarray
    code: np.ndarray
    normal: np.ndarray
    mu0: np.ndarray
    sun: np.ndarray
    vis: np.ndarray
    sky_view: np.ndarray
    to_view: np.ndarray
    k: int


def point_samples(buffers: Buffers, to_sun=None, *, to_view=None, camera_location=None, sky_view=None,
                  rows: tuple | None = None) -> PointSamples:
    """`buffers` (or its pixel rows r0:r1 of `rows`) as PointSamples: the one unpacking of the
    deferred buffers that every band-from-buffers method uses (core.render.deferred.shade, the Lambertian
    rung core.render.pareto.lambert_shade, the Phong rung core.shading.rtrung.phong_shade). `to_sun`: the vector to
    the sun (None: mu0 and vis are None); `to_view` (orthographic) or `camera_location` (m,
    perspective; neither: to_view is None); `sky_view`: V_d per buffer sample (K ny, K nx) or None.
    Back to pixels: `pixel_mean`."""
    k = buffers.k
    sl = slice(None) if rows is None else slice(rows[0] * k, rows[1] * k)
    cov = _pixel_major(buffers.alpha[sl] > 0.5, k)
    code = np.where(cov, _pixel_major(buffers.code[sl], k), -1).astype(np.int64)
    nrm = unit_vectors(np.where(cov[:, None], _pixel_major(np.nan_to_num(np.asarray(buffers.normal[sl], float)), k),
                         (0.0, 0.0, 1.0)))
    sun = np.where(cov, _pixel_major(np.asarray(buffers.sun[sl], float), k), 0.0)
    mu0 = vis = None
    if to_sun is not None:
        mu0 = nrm @ unit_vectors(np.asarray(to_sun, float))
        # the sun factor S = <mu0 vis> of the buffer as the visibility of the disc centre's
        # direction (<= 1: the disc average of a cosine is at most its centre value)
        vis = np.where(cov & (mu0 > 0.0), np.clip(sun / np.maximum(mu0, 1e-300), 0.0, 1.0), 0.0)
    if sky_view is None:
        svf = np.ones(cov.shape)
    else:
        svf = np.where(cov, np.clip(np.nan_to_num(_pixel_major(sky_view[sl], k), nan=1.0), 0.0, 1.0), 1.0)
    if camera_location is not None:
        pos = np.where(cov[:, None], _pixel_major(np.nan_to_num(np.asarray(buffers.position[sl], float)), k), 0.0)
        tv = unit_vectors(np.asarray(camera_location, float) - pos)
    else:
        tv = None if to_view is None else np.asarray(to_view, float)
    return PointSamples(cov=cov, code=code, normal=nrm, mu0=mu0, sun=sun, vis=vis, sky_view=svf, to_view=tv, k=k)


def pixel_mean(per_sample, shape, k: int):
    """Per-sample values in PointSamples order (m, ...) -> their mean per pixel (ny, nx, ...) for an
    image of `shape` = (ny, nx) pixels of k x k samples (the inverse of the pixel-major order, then
    `block_mean`)."""
    ny, nx = shape
    a = np.asarray(per_sample)
    tail = a.shape[1:]
    img = a.reshape((ny, nx, k, k) + tail).swapaxes(1, 2).reshape((ny * k, nx * k) + tail)
    return block_mean(img, k)


def shade(buffers: Buffers, params: dict, *, bands, direct, sky, to_sun, to_view=None, camera_location=None,
          h_function="exact", temperature_k=None, sky_view=None, threads: int = 1, progress=None,
          precision: str = "float64") -> Shaded:
    """Every band's radiance per pixel from the point-sample `buffers` (module doc), by
    core.render.bandkernel.band_radiance over each pixel's k x k samples.

    params: {code: HapkeParams over all nb bands}; bands: core.physics.spectral.BandSet (band centres: the
    thermal term's wavelengths, as the shaders); direct, sky: J and E_sky per band (W m^-2 um^-1);
    to_view: the unit vector to the sensor (orthographic) or camera_location (m, perspective);
    sky_view: V_d per buffer sample (K ny, K nx) or None (unoccluded sky, V_d = 1); threads:
    band_radiance's worker threads; progress: callable(fraction, message); precision: band_radiance's
    Blocking.arithmetic (the float type of the per-band steps: "float64" or "float32")."""
    import types

    from .bandkernel import Blocking, band_radiance, sky_table
    t0 = time.perf_counter()
    k = buffers.k
    ny, nx = buffers.shape
    direct = np.asarray(direct, float)
    e_sky = np.asarray(sky, float)
    nb = direct.size
    if (to_view is None) == (camera_location is None):
        raise SSMCInputError("give to_view (orthographic) or camera_location (perspective)", field="to_view")
    cov_all = buffers.alpha > 0.5
    codes_present = sorted(int(c) for c in np.unique(buffers.code[cov_all]) if c >= 0)
    missing = [c for c in codes_present if c not in params]
    if missing:
        raise SSMCInputError(f"the render shows SSMC codes {missing} that have no parameters",
                             entry=str(missing[0]), field="code")
    mats = {}
    for c in codes_present:
        p = params[c]
        if temperature_k is not None:
            import dataclasses
            p = dataclasses.replace(p, temperature_k=float(temperature_k))
        mats[c] = p
    tables = {}
    if np.any(e_sky > 0):
        tables = {c: sky_table(p, h_function, n_mu=SKY_QUADRATURE, n_psi=SKY_QUADRATURE) for c, p in mats.items()}
    il = types.SimpleNamespace(direct=direct, sky=e_sky)
    s = unit_vectors(np.asarray(to_sun, float))
    radiance = np.empty((ny, nx, nb))      # every row is written by band_radiance below
    flat = radiance.reshape(ny * nx, nb)   # a view: band_radiance writes each chunk's pixels into it
    rows = max(1, int(CHUNK_ELEMENTS // max(1, nx * k * k * nb)))
    evals = 0
    for r0 in range(0, ny, rows):
        r1 = min(ny, r0 + rows)
        ps = point_samples(buffers, to_sun, to_view=to_view, camera_location=camera_location, sky_view=sky_view,
                           rows=(r0, r1))
        band_radiance(mats, ps.code, ps.normal, s, ps.to_view, ps.vis, None if sky_view is None else ps.sky_view,
                      bands, il, h_function=h_function, samples_per_pixel=k * k, sky_tables=tables,
                      blocking=Blocking(threads=threads, arithmetic=precision), out=flat[r0 * nx:r1 * nx])
        evals += int(ps.cov.sum()) * nb
        if progress is not None:
            progress(r1 / ny, f"bands from buffers: rows {r1}/{ny}")
    alpha, normal, position, code = pixel_geometry(buffers)
    return Shaded(radiance=radiance, alpha=alpha, normal=normal, position=position, code=code,
                  seconds=time.perf_counter() - t0, evaluations=evals)


def block_mean(a, k):
    """Mean over k x k blocks of the first two axes: (K ny, K nx, ...) -> (ny, nx, ...)."""
    a = np.asarray(a)
    ny, nx = a.shape[0] // k, a.shape[1] // k
    return a.reshape((ny, k, nx, k) + a.shape[2:]).mean(axis=(1, 3))


def pixel_geometry(buffers: Buffers):
    """(alpha, normal, position, code) per pixel: coverage fraction, mean normal / position over
    the pixel's terrain samples (NaN where none), the most frequent code among them (NaN none)."""
    k = buffers.k
    cov = (buffers.alpha > 0.5).astype(float)
    alpha = block_mean(cov, k)
    n_cov = block_mean(cov, k) * k * k
    with np.errstate(invalid="ignore", divide="ignore"):
        normal = block_mean(np.where(cov[..., None] > 0, buffers.normal, 0.0), k) * (k * k) / n_cov[..., None]
        position = block_mean(np.where(cov[..., None] > 0, buffers.position, 0.0), k) * (k * k) / n_cov[..., None]
    ny, nx = alpha.shape
    blocks = np.where(cov > 0, buffers.code, -1).reshape(ny, k, nx, k).transpose(0, 2, 1, 3).reshape(ny, nx, k * k)
    code = np.full((ny, nx), np.nan)
    vals = np.unique(blocks[blocks >= 0])
    if vals.size:
        counts = np.stack([(blocks == v).sum(axis=-1) for v in vals], axis=-1)
        best = vals[np.argmax(counts, axis=-1)].astype(float)
        code = np.where(n_cov > 0, best, np.nan)
    none = n_cov == 0
    normal[none] = np.nan
    position[none] = np.nan
    return alpha, normal, position, code


def pixel_illumination(buffers: Buffers, to_sun, sky_view=None) -> dict:
    """Per-pixel layers for core.files.outputs.OPTIONAL_CHANNELS (what core.classification.classify needs): the sun
    visibility S / mu0 and the sky-view factor V_d (mean over the pixel's terrain samples, as the
    module's shade uses them per sample) and the mean world position X, Y (m); NaN where the pixel
    has no terrain sample. sky_view: V_d per buffer sample or None (1)."""
    k = buffers.k
    cov = buffers.alpha > 0.5
    nrm = unit_vectors(np.where(cov[..., None], buffers.normal, (0.0, 0.0, 1.0)))
    mu0 = nrm @ unit_vectors(np.asarray(to_sun, float))
    vis = np.where(cov & (mu0 > 0.0), np.clip(buffers.sun / np.maximum(mu0, 1e-300), 0.0, 1.0), 0.0)
    svf = np.ones(cov.shape) if sky_view is None else np.clip(np.nan_to_num(sky_view, nan=1.0), 0.0, 1.0)
    n_cov = block_mean(cov.astype(float), k) * k * k
    out = {}
    with np.errstate(invalid="ignore", divide="ignore"):
        for name, a in (("geometry.sun_visibility", vis), ("geometry.sky_view", svf),
                        ("position.X", buffers.position[..., 0]), ("position.Y", buffers.position[..., 1])):
            m = block_mean(np.where(cov, np.nan_to_num(a), 0.0), k) * (k * k) / n_cov
            out[name] = np.where(n_cov > 0, m, np.nan)
    return out
