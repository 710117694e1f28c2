"""Pruning (issue item 5): a term is left out exactly when its bound is under the tolerance, the
report says what was left out and why, and the pruned render differs from the full one by less than
the reported bound.

The bound of each term is the largest radiance it adds in this scene's bands (J, B_lambda(T)) over
the geometry grid i, e in 0-89 deg x psi 0-180 deg (core.shading.shaderparams.term_bounds; thermal in
closed form). The render check: |I_full - I_pruned| <= sum of the pruned bounds + float32 rounding
(2e-6 relative of the radiance: two renders of ~300 float32 operations each)."""
import math

import numpy as np
import pytest

import bpy
from ssmc_addon.blender import materials, shader_scenes as ss
from ssmc_addon.core.shading import shaderparams
from ssmc_addon.core.physics.params import HapkeParams

# every prunable term present but tiny: opposition b0 = 1e-4, theta_bar = 0.05 deg, a very rough
# specular lobe (normalised, s = 1e-3), thermal emission at reflective wavelengths and 300 K
P = dict(w=[0.5, 0.6, 0.7], h=0.05, b0=1e-4, xi=-0.2, theta_bar=0.05, n=1.5, s=1e-3,
         specular_norm="normalised", temperature=300.0)
BANDS = {"j": (1500.0, 1800.0, 1200.0), "wavelength_um": (0.65, 0.55, 0.45)}
TO_SUN = np.array([math.sin(math.radians(40)), 0.0, math.cos(math.radians(40))])


def _bounds():
    p = HapkeParams.from_dict(P, nbands=3)
    s = shaderparams.ShaderSettings()
    vals = shaderparams.input_values(p, BANDS, TO_SUN, s)
    on = {"THERMAL": True, "SPECULAR": True, "OPPOSITION": True, "ROUGH": True}
    scale = np.array(BANDS["j"]) / math.pi
    return {t: float(np.max(np.asarray(b) / scale)) for t, b, _ in shaderparams.term_bounds(p, BANDS, vals, on, s)}


def test_term_left_out_exactly_when_bound_is_under_tolerance():
    bounds = _bounds()
    p = HapkeParams.from_dict(P, nbands=3)
    assert bounds["thermal"] < 1e-20 and bounds["roughness"] < 1e-6
    for term, rel in bounds.items():
        for factor, expect_pruned in ((1.001, True), (0.999, False)):
            tol = rel * factor
            mat = materials.ensure_ssmc_material(77)
            rep = materials.build_material(mat, p, BANDS, TO_SUN, {"prune_tol": tol})
            pruned = {x.term: x for x in rep.pruned}
            assert (term in pruned) == expect_pruned, (term, rel, tol, rep.summary())
            if expect_pruned:
                assert pruned[term].by_tolerance and pruned[term].bound_rel == pytest.approx(rel, rel=1e-9)
                assert term not in rep.terms
            # every other term is pruned iff its own bound is under this tolerance
            for other, orel in bounds.items():
                assert (other in pruned) == (orel <= tol), (other, orel, tol)


def test_pruned_render_differs_from_full_by_less_than_reported_bound():
    p = HapkeParams.from_dict(P, nbands=3)
    rng = np.random.default_rng(5)
    normals = []
    while len(normals) < 12:
        n = rng.normal(size=3)
        n[2] = abs(n[2])
        n /= np.linalg.norm(n)
        if n[2] > 0.2 and n @ TO_SUN > 0.05:
            normals.append(n)
    normals = np.array(normals)
    full = bpy.data.materials.new("full")
    pruned = bpy.data.materials.new("pruned")
    rep_full = materials.build_material(full, p, BANDS, TO_SUN, {"prune_tol": 0.0})
    rep = materials.build_material(pruned, p, BANDS, TO_SUN, {"prune_tol": 1e-3})
    assert {"opposition", "roughness", "specular", "thermal"} <= set(rep_full.terms)
    assert {x.term for x in rep.pruned if x.by_tolerance} == {"opposition", "roughness", "specular", "thermal"}
    assert rep.node_count < 0.6 * rep_full.node_count
    col, strength = shaderparams.sun_lamp_color_strength(BANDS)
    out = []
    for m in (full, pruned):
        ss.clear_facet_scene()
        scene = ss.build_facet_scene(normals, to_sun=TO_SUN, materials=m, sun_strength=strength, sun_color=col)
        out.append(ss.facet_centres(ss.render_pixels(scene), len(normals)))
    diff = np.abs(out[0] - out[1])
    bound = np.asarray(rep.error_bound)
    assert np.all(diff <= bound + 2e-6 * np.abs(out[0])), (diff.max(axis=0), bound)
    assert np.any(diff > 0)                              # the pruned terms did contribute something
