"""Rendered radiance == physics core, per band, per term and in total, for SVM and OSL and every
H-function: 31 geometries (g = 0, g = 1.5 deg, grazing e = 85 deg, forward psi = 180 deg, both
roughness branches) x 7 materials (smooth / rough, with / without specular, paper and normalised
slope laws, Smith and paper masking, HG and double-HG phase functions).

Scene (ssmc_addon/blender/shader_scenes.py): one facet per geometry, orthographic camera looking
down, one Sun lamp (angle 0) at phase angle g from the view, black world, max bounces 0, 1 sample.
Radiance = J r with J = (1, 2, 0.5) W m^-2 um^-1 per channel (sun colour x strength).

Tolerance (relative 5e-4 + absolute 1e-6 J/pi), derived, not tuned:
- No Monte-Carlo noise: with a delta sun, direct light only and a flat facet every sample of a
  facet's centre pixels has the same value (the only light path is camera -> facet -> sun).
- float32 shading: ~300 operations at 6e-8 rounding each, and float32 vertex positions (normals
  good to ~1e-7 rad; at e = 85 deg d ln r / de ~ tan e ~ 11): < 1e-5 relative (observed 7e-6).
- Exact H: H_2002 x fitted polynomial, < 5e-6 relative per H (test_shader_tables.py) -> < 1e-5 on r.
- Smith masking table (linear, 1024 nodes) < 2e-4 relative on the specular term.
Sum < 3e-4 -> asserted 5e-4, which is inside the issue's 0.2 %. The absolute part, 1e-5 J/pi, is
Cycles' closure weight cut-off: a BSDF whose colour (here the reflectance factor) is below 1e-5 is
dropped, so a term that small (a specular lobe far from the mirror geometry) renders as 0.
"""
import math

import numpy as np
import pytest

import bpy
from ssmc_addon.blender import materials, osl, shader_scenes as ss
from ssmc_addon.core.shading import shaderparams
from ssmc_addon.core.physics import geometry, hapke
from ssmc_addon.core.physics.params import HapkeParams

J = np.array([1.0, 2.0, 0.5])
RTOL, ATOL = 5e-4, 1e-5 * J / math.pi


def _psi_for(i, e, g):
    if i == 0 or e == 0:
        return 0.0
    c = (math.cos(math.radians(g)) - math.cos(math.radians(i)) * math.cos(math.radians(e))) / (
        math.sin(math.radians(i)) * math.sin(math.radians(e)))
    return math.degrees(math.acos(max(-1.0, min(1.0, c))))


# phase angle (deg) -> (i, e) pairs; psi follows from paper Eq. 1
GROUPS = {
    0.0: [(0, 0), (30, 30), (60, 60), (85, 85)],
    1.5: [(30, 31.5), (45, 45), (70, 71.5), (0, 1.5), (85, 83.5)],
    40.0: [(0, 40), (40, 0), (20, 20), (30, 60), (50, 85), (60, 30), (10, 45)],
    90.0: [(45, 45), (30, 60), (60, 30), (85, 5), (50, 60), (5, 85)],
    130.0: [(60, 70), (70, 60), (85, 45), (50, 85), (65, 65), (80, 55)],
    160.0: [(80, 80), (85, 75), (75, 85)],
}
GEOMS = {g: [(i, e, _psi_for(i, e, g)) for i, e in ie] for g, ie in GROUPS.items()}

MATERIALS = {
    1: dict(w=[0.5, 0.9, 0.2], h=0.1, xi=[-0.3, 0.0, 0.3]),
    2: dict(w=[0.3, 0.6, 0.95], h=0.05, b0=[1.0, 0.5, 0.0], xi=-0.2),
    3: dict(w=[0.6, 0.3, 0.8], h=0.06, xi=[-0.3, -0.1, 0.2], theta_bar=25),
    4: dict(w=[0.7, 0.4, 0.1], h=0.2, xi=0.1, theta_bar=15, n=[1.33, 1.5, 2.0], s=5),
    5: dict(w=[0.8, 0.85, 0.9], h=0.08, b=[0.3, 0.2, 0.4], c=[0.5, 0.0, -0.3], n=1.5, s=2, specular_masking="paper"),
    6: dict(w=[0.2, 0.5, 0.99], h=0.1, xi=0.0, n=1.6, s=8, specular_norm="normalised"),
    7: dict(w=[0.95, 0.5, 0.05], h=0.02, xi=[0.5, -0.5, 0.0], theta_bar=50, s=1, n=1.4),
}


def test_geometry_set_covers_the_issue():
    allg = [x for v in GEOMS.values() for x in v]
    assert len(allg) >= 30
    gs = [ss.phase_angle_deg(*x) for x in allg]
    assert min(gs) < 1e-6 and any(0 < g < 2 for g in gs)
    assert any(e == 85 for _, e, _ in allg) and any(abs(p - 180) < 1e-6 for _, _, p in allg)
    for (i, e, p), g in zip(allg, [g for g, v in GEOMS.items() for _ in v]):
        assert abs(ss.phase_angle_deg(i, e, p) - g) < 1e-6


def _variants():
    out = []
    for code, d in MATERIALS.items():
        out.append((code, "total"))
        if "s" in d:
            out += [(code, "diffuse"), (code, "specular")]
    return out


def render_group(g, geoms, variants, mats, to_sun, *, use_osl=False, off_diagonal=False):
    """One facet per (geometry, variant) for the phase angle g, lit by J: ([(geometry, variant)],
    rendered radiance (K, 3)). mats: variant -> material (also used by test_shader_lut_render)."""
    normals, facet_mats, keys = [], [], []
    for (i, e, p) in geoms:
        n, _ = ss.world_normal(i, e, p, g)
        for v in variants:
            normals.append(n)
            facet_mats.append(mats[v])
            keys.append(((i, e, p), v))
    col, strength = shaderparams.sun_lamp_color_strength({"j": tuple(J)})
    scene = ss.build_facet_scene(np.array(normals), to_sun=to_sun, materials=facet_mats,
                                 sun_strength=strength, sun_color=col)
    if use_osl:
        osl.enable_osl(scene)
    return keys, ss.facet_centres(ss.render_pixels(scene), len(normals), off_diagonal=off_diagonal)


@pytest.mark.slow
@pytest.mark.parametrize("method", ["svm", "osl"])
@pytest.mark.parametrize("h_function", ["hapke1981", "hapke2002", "exact"])
def test_render_equals_core(method, h_function):
    params = {c: HapkeParams.from_dict(d, nbands=3) for c, d in MATERIALS.items()}
    variants = _variants()
    failures = []
    worst = 0.0
    mats = {}
    for g, geoms in GEOMS.items():
        ss.clear_facet_scene()
        to_sun = np.array([math.sin(math.radians(g)), 0.0, math.cos(math.radians(g))])
        for code, term in variants:
            if (code, term) not in mats:
                m = bpy.data.materials.new(f"t{code}_{term}")
                materials.build_material(m, params[code], {"j": tuple(J)}, to_sun,
                                         {"method": method, "h_function": h_function, "term": term})
                mats[(code, term)] = m
            else:   # the next sun direction: a value update, no rebuild (the cheap per-pass path)
                materials.update_bands(mats[(code, term)], params[code], {"j": tuple(J)}, to_sun)
        keys, got = render_group(g, geoms, variants, mats, to_sun, use_osl=method == "osl")
        for k, ((i, e, p), (code, term)) in enumerate(keys):
            geom = geometry.geometry_from_angles(i, e, p)
            ref = hapke.evaluate(params[code], geom, h_function=h_function, quantity="radiance", irradiance=J)
            want = {"total": ref.total, "diffuse": ref.diffuse, "specular": ref.specular}[term]
            err = np.abs(got[k] - want)
            worst = max(worst, float(np.max(err / np.maximum(np.abs(want), 1e-30))) if np.all(np.abs(want) > ATOL) else worst)
            if np.any(err > RTOL * np.abs(want) + ATOL) or not np.all(np.isfinite(got[k])):
                failures.append(f"g={g} i={i} e={e} psi={p:.2f} material {code} {term}: got {got[k]} want {want}")
    assert not failures, f"{len(failures)} mismatches, e.g.\n" + "\n".join(failures[:8])
    print(f"{method} {h_function}: worst relative error {worst:.2e}")
