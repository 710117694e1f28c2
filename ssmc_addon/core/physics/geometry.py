"""Sun-surface-viewer geometry for the Hapke-Shepard model (paper Eq. 1, notes §1).

Conventions (docs/architecture.md): i incidence, e emission, psi relative azimuth with psi = 0 the
backscatter side (viewer on the sun's side) and psi = 180 deg forward; g the phase angle between
the directions to the sun and to the viewer. Angles in degrees at interfaces (`*_deg`), radians
inside. Surface normal +Z; the sun lies in the +X half-plane at azimuth 0.

The phase angle is computed as atan2(|a x b|, a . b) from direction vectors (notes §5: acos of a
clamped dot loses precision near g = 0, the hot spot). Cosines below zero (sun below the local
horizon, facet turned away from the viewer) are set to 0, where every reflected term of the model
is 0; psi is set to 0 where it is undefined (i = 0 or e = 0, notes §3).
"""
from __future__ import annotations

import dataclasses

import numpy as np

__all__ = ["Geometry", "MU_MIN", "horizon_guard", "angles_to_vectors", "phase_angle", "geometry_from_angles", "geometry_from_vectors",
           "sun_vector", "view_vector", "image_axes"]

_TINY = 1e-12  # |sin| below this: the azimuth is undefined

#: A cosine mu0 or mu (dimensionless) below this is computed as 0, the direction on the horizon,
#: by the reflectance terms (`Geometry.horizon_guarded`, used by core.physics.hapke.diffuse_brdf /
#: specular_brdf, core.render.bandkernel and core.shading.realtime.r_hd): a subnormal cosine
#: (5e-324) overflowed the BRDF's 1 / (mu0 + mu) into inf and NaN, while r = mu0 f changes by
#: O(mu) below it, far below every accuracy the project states.
MU_MIN = 1e-12


def horizon_guard(mu) -> np.ndarray:
    """``mu`` (a cosine, any shape) as float64 clipped to [0, 1], and 0 below `MU_MIN`."""
    mu = np.clip(np.asarray(mu, dtype=np.float64), 0.0, 1.0)
    return np.where(mu < MU_MIN, 0.0, mu)


@dataclasses.dataclass(frozen=True)
class Geometry:
    """Per-point geometry (arrays of one common shape; radians, dimensionless cosines).

    mu0 = cos i, mu = cos e (both in [0, 1]); cos_g, sin_g and g (radians, [0, pi]) of the phase
    angle; psi the relative azimuth (radians, [0, pi]).
    """

    mu0: np.ndarray
    mu: np.ndarray
    cos_g: np.ndarray
    sin_g: np.ndarray
    g: np.ndarray
    psi: np.ndarray

    @property
    def shape(self):
        return np.shape(self.mu0)

    @property
    def sin_i(self) -> np.ndarray:
        return np.sqrt(np.maximum(1.0 - self.mu0 * self.mu0, 0.0))

    @property
    def sin_e(self) -> np.ndarray:
        return np.sqrt(np.maximum(1.0 - self.mu * self.mu, 0.0))

    def __getitem__(self, idx) -> "Geometry":
        return Geometry(*(np.asarray(getattr(self, f.name))[idx] for f in dataclasses.fields(self)))

    def horizon_guarded(self) -> "Geometry":
        """The same geometry with mu0 and mu through `horizon_guard` (below MU_MIN: 0, the horizon,
        where every reflected term is 0, or its horizon limit with ``continued``)."""
        return dataclasses.replace(self, mu0=horizon_guard(self.mu0), mu=horizon_guard(self.mu))

    def swapped(self) -> "Geometry":
        """Sun and viewer exchanged (i <-> e): for reciprocity checks."""
        return Geometry(self.mu, self.mu0, self.cos_g, self.sin_g, self.g, self.psi)


def angles_to_vectors(i_deg, e_deg, psi_deg):
    """(i, e, psi) in degrees -> (to_sun, to_view) unit vectors, shape (..., 3); normal +Z."""
    i = np.deg2rad(np.asarray(i_deg, dtype=np.float64))
    e = np.deg2rad(np.asarray(e_deg, dtype=np.float64))
    psi = np.deg2rad(np.asarray(psi_deg, dtype=np.float64))
    i, e, psi = np.broadcast_arrays(i, e, psi)
    to_sun = np.stack([np.sin(i), np.zeros_like(i), np.cos(i)], axis=-1)
    to_view = np.stack([np.sin(e) * np.cos(psi), np.sin(e) * np.sin(psi), np.cos(e)], axis=-1)
    return to_sun, to_view


def _dot(a, b):
    """a . b over the last axis (einsum: ~7x faster than sum(a * b, axis=-1) for (n, 3))."""
    return np.einsum("...i,...i->...", a, b)


def _norm(a):
    return np.sqrt(_dot(a, a))


def _cross(a, b):
    """a x b over the last axis, by components (np.cross is ~30x slower for (n, 3))."""
    a0, a1, a2 = a[..., 0], a[..., 1], a[..., 2]
    b0, b1, b2 = b[..., 0], b[..., 1], b[..., 2]
    return np.stack([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0], axis=-1)


def phase_angle(a, b):
    """Angle between vectors a and b (..., 3), radians in [0, pi], as atan2(|a x b|, a . b)."""
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    return np.arctan2(np.linalg.norm(np.cross(a, b), axis=-1), np.sum(a * b, axis=-1))


def _from_cos_and_vectors(mu0, mu, to_sun, to_view, psi):
    cr = _norm(_cross(to_sun, to_view))
    dt = _dot(to_sun, to_view)
    nrm = np.hypot(cr, dt)
    nrm = np.where(nrm > 0.0, nrm, 1.0)
    g = np.arctan2(cr, dt)
    return Geometry(mu0=mu0, mu=mu, cos_g=dt / nrm, sin_g=cr / nrm, g=g, psi=psi)


def geometry_from_angles(i_deg, e_deg, psi_deg) -> Geometry:
    """Geometry from angles in degrees (arrays broadcast). i, e in [0, 90]; psi any (folded to [0, 180]).

    cos g = cos i cos e + sin i sin e cos psi (paper Eq. 1), computed via atan2 from vectors.
    Angles are not validated here (the CLI and scene readers validate user input).
    """
    to_sun, to_view = angles_to_vectors(i_deg, e_deg, psi_deg)
    mu0 = np.clip(to_sun[..., 2], 0.0, 1.0)
    mu = np.clip(to_view[..., 2], 0.0, 1.0)
    psi_r = np.deg2rad(np.asarray(psi_deg, dtype=np.float64))
    psi = np.abs(np.remainder(psi_r + np.pi, 2.0 * np.pi) - np.pi)   # folded into [0, pi]
    psi = np.broadcast_to(psi, mu0.shape)
    undefined = (np.sqrt(1 - mu0 ** 2) < _TINY) | (np.sqrt(1 - mu ** 2) < _TINY)
    psi = np.where(undefined, 0.0, psi)
    return _from_cos_and_vectors(mu0, mu, to_sun, to_view, psi)


def geometry_from_vectors(normal, to_sun, to_view) -> Geometry:
    """Per-point geometry from surface normals and directions to sun and viewer, (..., 3) each.

    Vectors need not be unit length (they are normalised; zero vectors give mu = 0). psi is the
    angle between the projections of to_sun and to_view on the tangent plane (0 where undefined).
    """
    def unit(v):
        v = np.asarray(v, dtype=np.float64)
        n = _norm(v)[..., None]
        return v / np.where(n > 0.0, n, 1.0)

    n = unit(normal)
    s = unit(to_sun)
    v = unit(to_view)
    n, s, v = np.broadcast_arrays(n, s, v)
    ds = _dot(n, s)
    dv = _dot(n, v)
    st = s - ds[..., None] * n
    vt = v - dv[..., None] * n
    ls = _norm(st)
    lv = _norm(vt)
    psi = np.arctan2(_norm(_cross(st, vt)), _dot(st, vt))
    psi = np.where((ls < _TINY) | (lv < _TINY), 0.0, psi)
    return _from_cos_and_vectors(np.clip(ds, 0.0, 1.0), np.clip(dv, 0.0, 1.0), s, v, psi)


# ---- world directions (+X east, +Y north, +Z up; azimuths clockwise from north), moved here from
# ---- blender.scene_setup so that bpy-free renders (core.render.raster) use them

def unit_vectors(v):
    """`v` (..., 3) divided by its length along the last axis (a zero vector stays zero)."""
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    return v / np.where(n > 0.0, n, 1.0)


def sun_vector(azimuth_deg: float, elevation_deg: float) -> np.ndarray:
    """Unit vector ground -> sun (azimuth clockwise from north, elevation above the horizon; deg)."""
    import math
    return sun_vector_rad(math.radians(azimuth_deg), math.radians(elevation_deg))


def sun_vector_rad(azimuth_rad: float, elevation_rad: float) -> np.ndarray:
    """`sun_vector` of angles in radians: (sin az cos el, cos az cos el, sin el), east, north, up."""
    import math
    az, el = azimuth_rad, elevation_rad
    return np.array([math.sin(az) * math.cos(el), math.cos(az) * math.cos(el), math.sin(el)])


def view_vector(zenith_deg: float, azimuth_deg: float) -> np.ndarray:
    """Unit vector ground -> sensor (view zenith, sensor azimuth clockwise from north; deg)."""
    import math
    return view_vector_rad(math.radians(zenith_deg), math.radians(azimuth_deg))


def view_vector_rad(zenith_rad: float, azimuth_rad: float) -> np.ndarray:
    """`view_vector` of angles in radians: (sin z sin az, sin z cos az, cos z), east, north, up."""
    import math
    z, az = zenith_rad, azimuth_rad
    return np.array([math.sin(z) * math.sin(az), math.sin(z) * math.cos(az), math.cos(z)])


def image_axes(back) -> tuple:
    """(x, y, z) unit axes of a camera whose local +Z is `back` (it looks along -Z), local +Y image
    up: north at nadir, the projection of +Z otherwise (blender.scene_setup._look_rotation's
    columns, in numpy)."""
    zc = np.asarray(back, dtype=np.float64)
    zc = zc / np.linalg.norm(zc)
    up = np.array([0.0, 1.0, 0.0]) if abs(zc[2]) > 1.0 - 1e-9 else np.array([0.0, 0.0, 1.0])
    yc = up - up.dot(zc) * zc
    yc = yc / np.linalg.norm(yc)
    return np.cross(yc, zc), yc, zc
