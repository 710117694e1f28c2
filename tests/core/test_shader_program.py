"""The shading program (nodes/groups/hapke_shepard.ssmc), evaluated with numpy under Cycles' safe
maths, equals the physics core term by term -- without Blender. The render tests then show that
Cycles reproduces this program; together: render == core.

Tolerance: the program is evaluated in float64 here, so the only differences from the core are
(a) exact H: H_2002 x a degree-8 polynomial in sqrt(mu) per band, whose error is measured in
test_shader_tables.py (< 5e-6 relative per H, so < 1e-5 on H(mu0)H(mu) and on r);
(b) the Smith masking table (linear on 1024 nodes of u = b/(1+b); the core itself interpolates
linearly on 4096 nodes): < 2e-4 relative on the specular term (measured below);
(c) the clamps mu, mu0 >= 1e-6 (none of the geometries here is that close to the horizon).
So approximate-H programs must match to 1e-9 and exact-H/specular ones to 2e-4 -- both far
inside the issue's 0.2 %.
"""
import math

import numpy as np
import pytest

from ssmc_addon.core.physics import geometry, hapke
from ssmc_addon.core.shading import shaderexpr, shaderparams, shadertables
from ssmc_addon.core.physics.params import HapkeParams
from ssmc_addon.errors import SSMCInputError

# (i, e, psi) in degrees: g = 0, g < 2 deg, grazing e = 85, forward psi = 180, both roughness branches
GEOMS = [(0, 0, 0), (30, 30, 0), (30, 31.5, 0), (45, 44, 0), (30, 0, 0), (60, 45, 180), (45, 60, 90),
         (20, 85, 0), (70, 85, 180), (85, 20, 90), (10, 80, 30), (75, 75, 180), (40, 40, 180),
         (60, 10, 45), (5, 50, 135), (80, 60, 10), (50, 50, 60), (15, 70, 170), (65, 30, 120),
         (35, 55, 20), (89, 10, 0), (25, 25, 179), (55, 5, 90), (1, 1, 0), (45, 45, 1), (70, 0, 0),
         (0, 70, 0), (33, 66, 99), (12, 34, 56), (78, 12, 145), (60, 60, 0)]

MATERIALS = {
    "smooth_hg": dict(w=[0.5, 0.9, 0.2], h=0.1, xi=[-0.3, 0.0, 0.3]),
    "paper_b0": dict(w=[0.3, 0.6, 0.95], h=0.05, b0=[1.0, 0.5, 0.0], xi=-0.2),
    "rough": dict(w=[0.6, 0.3, 0.8], h=0.06, xi=[-0.3, -0.1, 0.2], theta_bar=25),
    "rough_spec": dict(w=[0.7, 0.4, 0.1], h=0.2, xi=0.1, theta_bar=15, n=[1.33, 1.5, 2.0], s=5),
    "dhg_spec_paper": dict(w=[0.8, 0.85, 0.9], h=0.08, b=[0.3, 0.2, 0.4], c=[0.5, 0.0, -0.3], n=1.5, s=2,
                           specular_masking="paper"),
    "spec_norm": dict(w=[0.2, 0.5, 0.99], h=0.1, xi=0.0, n=1.6, s=8, specular_norm="normalised"),
    "steep": dict(w=[0.95, 0.5, 0.05], h=0.02, xi=[0.5, -0.5, 0.0], theta_bar=50, s=1, n=1.4),
}


def program_vs_core(pdict, h_function, geoms=GEOMS, temperature=None):
    params = HapkeParams.from_dict(pdict, nbands=3)
    i, e, psi = (np.array(x, float) for x in zip(*geoms))
    to_sun, to_view = geometry.angles_to_vectors(i, e, psi)
    settings = shaderparams.ShaderSettings(h_function=h_function)
    bands = shaderparams.Bands3(j=(1.0, 2.0, 0.5), wavelength_um=(10.0, 11.0, 12.0), temperature_k=temperature)
    vals = shaderparams.input_values(params, bands, (0, 0, 1), settings)
    flags, _ = shaderparams.flags_and_pruning(params, bands, (0, 0, 1), settings, vals)
    prog = shaderparams.program_for(flags)
    vals.pop("sun")
    vals["sun"] = to_sun
    normal = np.broadcast_to([0.0, 0.0, 1.0], to_sun.shape)
    out = _eval_per_point(prog, vals, normal, to_view)
    geom = geometry.geometry_from_angles(i, e, psi)
    ref = hapke.evaluate(params, geom, h_function=h_function, quantity="reff")
    return out, ref, params, geom, bands


def _eval_per_point(prog, vals, normal, to_view):
    # the program's 'sun' input is a constant per render; evaluate point by point
    outs = []
    for k in range(len(normal)):
        v = dict(vals)
        v["sun"] = vals["sun"][k]
        outs.append(shaderexpr.evaluate(prog, v, {"normal": normal[k], "incoming": to_view[k]},
                                        htable=shadertables.htable_numpy, smithf=shadertables.smithf_numpy))
    return {key: np.stack([np.broadcast_to(o[key], (3,)) for o in outs]) for key in outs[0]}


@pytest.mark.parametrize("h_function", ["hapke1981", "hapke2002", "exact"])
@pytest.mark.parametrize("name", sorted(MATERIALS))
def test_program_equals_core_per_term(name, h_function):
    out, ref, params, _, _ = program_vs_core(MATERIALS[name], h_function)
    tol = 1e-9 if h_function != "exact" else 1e-4
    np.testing.assert_allclose(out["reff_diffuse"], ref.diffuse, rtol=tol, atol=1e-12)
    spec_tol = 2e-4 if params.specular_masking == "smith" else tol
    np.testing.assert_allclose(out["reff_specular"], ref.specular, rtol=spec_tol, atol=1e-12)
    np.testing.assert_allclose(out["reff"], ref.total, rtol=max(tol, spec_tol), atol=1e-12)


@pytest.mark.parametrize("h_function", ["hapke1981", "exact"])
def test_program_thermal_equals_core(h_function):
    pdict = dict(MATERIALS["rough"], temperature=300.0)
    out, ref, params, geom, bands = program_vs_core(pdict, h_function, temperature=None)
    th = hapke.thermal_radiance(params, geom.mu, 300.0, bands.wavelength_um, h_function=h_function)
    tol = 1e-9 if h_function != "exact" else 5e-5
    np.testing.assert_allclose(out["thermal"], th, rtol=tol)


def test_backfacing_and_night_side_give_zero_not_nan():
    params = HapkeParams.from_dict(MATERIALS["rough_spec"], nbands=3)
    settings = shaderparams.ShaderSettings()
    vals = shaderparams.input_values(params, shaderparams.Bands3(), (0, 0, 1), settings)
    flags, _ = shaderparams.flags_and_pruning(params, shaderparams.Bands3(), (0, 0, 1), settings, vals)
    prog = shaderparams.program_for(flags)
    for sun in ([0, 0, -1.0], [1.0, 0, 0], [0.3, 0, -0.95]):
        v = dict(vals, sun=np.array(sun))
        o = shaderexpr.evaluate(prog, v, {"normal": np.array([0, 0, 1.0]), "incoming": np.array([0, 0.6, 0.8])},
                                htable=shadertables.htable_numpy, smithf=shadertables.smithf_numpy)
        assert np.all(np.isfinite(o["reff"])) and np.all(o["reff"] == 0.0)


def test_parse_errors_name_file_and_line(tmp_path):
    bad = tmp_path / "bad.ssmc"
    bad.write_text("x: band = input(0.5)\ny = foo(x)\noutput('o', y)\n")
    with pytest.raises(SSMCInputError) as ei:
        shaderexpr.load_program(bad, {})
    assert "bad.ssmc" in str(ei.value) and "line 2" in str(ei.value) and "foo" in str(ei.value)
    bad.write_text("import os\n")
    with pytest.raises(SSMCInputError, match="line 1"):
        shaderexpr.load_program(bad, {})
    bad.write_text("if FLAG:\n    pass\noutput('o', 1.0)\n")
    with pytest.raises(SSMCInputError, match="FLAG"):
        shaderexpr.load_program(bad, {})


def test_program_is_hash_consed_and_flags_drop_terms():
    base = dict(H="exact", PHASE="hg1", SPEC_NORM="paper", MASKING="smith", OPPOSITION=True, ROUGH=True,
                SPECULAR=True, THERMAL=True, SKY=True, AO_SAMPLES=16)
    full = shaderparams.program_for(base)
    small = shaderparams.program_for(dict(base, ROUGH=False, SPECULAR=False, THERMAL=False, SKY=False,
                                          OPPOSITION=False, H="hapke1981"))
    assert len(small.used()) < len(full.used()) / 2
    keys = [(n.op, n.args, n.type) for n in full.nodes]
    assert len(keys) == len(set(keys))            # no duplicate sub-expressions
    assert not small.uses("htable") and not small.uses("smithf") and not small.uses("ao")
