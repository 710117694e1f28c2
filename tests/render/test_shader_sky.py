"""Sky term: an unoccluded facet under a uniform sky of horizontal irradiance E_sky renders
E_sky q(mu), q = r_hd(mu)/pi (core.physics.hapke.hemispherical_directional_r; paper §4.2).

What is exact and what is not (docs/shaders.md): for an unoccluded facet whose whole hemisphere is
sky, I_sky = L_sky r_hd(mu) with L_sky = E_sky/pi exactly; the shader replaces r_hd/pi by a degree-6
polynomial in sqrt(mu) (error returned by sky_fit, ~1e-4 absolute) and multiplies by Cycles' AO
(1 exactly when nothing is hit; read off the quad's diagonal, where AO rays can hit the
neighbouring triangle -- see shader_scenes.facet_centres). Tilted facets on terrain are approximate (AO is a cosine-weighted
visible fraction, not the BRDF-weighted one): benchmarks/bench_shaders.py measures that error.
Tolerance: sky_fit's measured max |q_fit - q| x E_sky + 1e-5 relative (float32)."""
import math

import numpy as np
import pytest

import bpy
from ssmc_addon.blender import materials, osl, shader_scenes as ss
from ssmc_addon.core.physics import hapke
from ssmc_addon.core.shading import shaderparams
from ssmc_addon.core.physics.params import HapkeParams


@pytest.mark.parametrize("method", ["svm", "osl", "lut"])
def test_unoccluded_sky_term_equals_core_hemispherical_integral(method):
    p = HapkeParams.from_dict(dict(w=[0.6, 0.3, 0.9], h=0.06, xi=-0.2, theta_bar=20, n=1.5, s=4), nbands=3)
    e_sky = np.array([80.0, 120.0, 150.0])
    bands = {"j": (0.0, 0.0, 0.0), "e_sky": tuple(e_sky)}
    coef, fit_err = shaderparams.sky_fit(p, "exact")
    got, mus, table_err = [], [], 0.0
    for tilt in (0.0, 30.0, 60.0, 80.0):
        ss.clear_facet_scene()
        n = np.array([math.sin(math.radians(tilt)), 0.0, math.cos(math.radians(tilt))])
        mat = bpy.data.materials.get("sky") or bpy.data.materials.new("sky")
        rep = materials.build_material(mat, p, bands, (0, 0, 1), {"method": method, "sky": True, "term": "sky",
                                                                  "ao_samples": 4},
                                       to_view_world=(0, 0, 1) if method == "lut" else None)
        assert rep.method == method
        table_err = max(table_err, rep.table_error or 0.0)     # lut: the 1-D sky table's lookup error
        scene = ss.build_facet_scene(np.array([n]), to_sun=(0, 0, 1), materials=mat, sun_strength=0.0)
        if method == "osl":
            osl.enable_osl(scene)
        got.append(ss.facet_centres(ss.render_pixels(scene), 1, off_diagonal=True)[0])
        mus.append(n[2])
    got = np.array(got)
    want = e_sky * hapke.hemispherical_directional_r(p, np.array(mus), "exact") / math.pi
    assert np.all(np.abs(got - want) <= fit_err * e_sky + (1e-5 + table_err) * want), (got, want, fit_err)
    assert fit_err < 5e-4
