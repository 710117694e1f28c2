"""Each shader term against the core on terrain with the sky on (issue #25 item 19).

Scene: the demo (scenes/jacksboro.toml: the real DEM, SSMC 3, 4 and 11, 10 bands, nadir, sun ~40 deg
high, sky on) at 32 x 34 px, 4 samples -> 2 x 2 point samples per pixel, rendered with the per-pass
shaders (SVM, OSL, LUT) and `sky_view = "dem"` (the terrain's V_d per vertex). The core (the oracle)
is core.render.bandkernel.band_radiance at every point sample of the deferred method's buffer render
(blender.deferred.render_buffers: the same k x k points, seed and resolution), per term, with the
sun visibility of that render and V_d of the same mesh grid interpolated bilinearly. So both shade
the very same points (asserted: the positions agree) and every difference is the shading itself.

What may differ, per point sample and band (derived bounds, not tuned):
- direct terms (diffuse, specular) and thermal: RTOL = 5e-4 relative + ATOL = 1e-5 J/pi, the
  derivation in tests/render/test_shader_accuracy.py (float32 shading ~1e-5, exact-H polynomial
  < 1e-5 on r, Smith table < 2e-4 on the specular term; Cycles drops closures below 1e-5); the LUT
  group adds its measured table error (BuildReport.table_error, relative).
- sky, E_sky q(mu) V_d: the shader's q is the degree-6 polynomial of shaderparams.sky_fit (its
  reported max |q_fit - q_64| on 201 nodes, q_64 = r_hd/pi by the 64 x 64 rule), the core's the
  sky table (core.render.bandkernel.sky_table: <= SKY_TABLE_MAX_ERROR x max q of its own 32 x 32 rule,
  whose difference to the 64 x 64 rule is evaluated here on 201 mu); V_d: the shader interpolates
  the per-vertex values over the triangle, the core bilinearly over the cell -- both convex
  combinations of the cell's four corner values, so they differ by at most the corners' range
  (computed per sample); float32: 1e-5 relative.
- total: the sum of the term bounds.

Before the fix (materials._wire_closures' emission gate) the total failed: a Diffuse BSDF's
BSDF-sampled ray that hit another facet picked up that facet's sky emission as light at
max_bounces 0, +7-66% of the sky term on 11 of 4039 point samples (docs/shaders.md "Sky").
"""
import dataclasses
import math
import types

import numpy as np
import pytest

import bpy

from ssmc_addon.blender import deferred as bdeferred  # noqa: E402
from ssmc_addon.blender import materials, render  # noqa: E402
from ssmc_addon.blender.deferred import point_sampling  # noqa: E402
from ssmc_addon.core.render import bandkernel, deferred  # noqa: E402
from ssmc_addon.core.physics import hapke  # noqa: E402
from ssmc_addon.core.shading import shaderparams  # noqa: E402
from ssmc_addon.core.terrain import skyview  # noqa: E402
from ssmc_addon.core.physics.params import HapkeParams  # noqa: E402
from ssmc_addon.core.files.paths import SCENES_DIR  # noqa: E402
from ssmc_addon.errors import SSMCInputError  # noqa: E402
from tests.blender_scene import build_scene  # noqa: E402  (load, prepare, build in Blender, band job)

RTOL, ATOL_J = 5e-4, 1e-5            # test_shader_accuracy.py's derivation; ATOL in units of J/pi
F32 = 1e-5
TERMS = ("total", "diffuse", "specular", "thermal", "sky")
CORE_TERMS = {"total": ("diffuse", "specular", "thermal", "sky"), "diffuse": ("diffuse",),
              "specular": ("specular",), "thermal": ("thermal",), "sky": ("sky",)}


def _unit(v):
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def _corner_range(vd_grid, grid, pos):
    """max - min of V_d over the four corners of the grid cell holding each position."""
    ny, nx = grid.shape
    row, col = grid.fractional_index(pos[:, 0], pos[:, 1])
    r0 = np.clip(np.floor(np.clip(row, 0, ny - 1)).astype(np.intp), 0, ny - 2)
    c0 = np.clip(np.floor(np.clip(col, 0, nx - 1)).astype(np.intp), 0, nx - 2)
    corners = np.stack([vd_grid[r0, c0], vd_grid[r0, c0 + 1], vd_grid[r0 + 1, c0], vd_grid[r0 + 1, c0 + 1]])
    return corners.max(axis=0) - corners.min(axis=0)


def _sky_q_bound(p, h):
    """Per band: bound on |q_shader - q_core| (dimensionless): sky_fit's error, the table's stated
    interpolation error and the 32 x 32 against 64 x 64 rule difference on 201 mu."""
    _coef, fit_err = shaderparams.sky_fit(p, h)
    mu = np.linspace(0.0, 1.0, 201) ** 2
    tab = bandkernel.sky_table(p, h, n_mu=deferred.SKY_QUADRATURE, n_psi=deferred.SKY_QUADRATURE)
    q64 = hapke.hemispherical_directional_r(p, mu, h) / math.pi
    q32 = hapke.hemispherical_directional_r(p, mu, h, n_mu=deferred.SKY_QUADRATURE,
                                            n_psi=deferred.SKY_QUADRATURE) / math.pi
    return fit_err + bandkernel.SKY_TABLE_MAX_ERROR * np.abs(tab(mu)).max(axis=0) + np.abs(q32 - q64).max(axis=0), tab


#: (scene, overrides): the demo (SSMC 3, 4, 11: the issue's case) and the synthetic hill of the glint
#: entry (SSMC 903: a Shepard specular lobe; 30 deg oblique view, orthographic) at 4 samples
CASES = {
    "demo": ("jacksboro.toml", {"camera": {"resolution": [32, 34]}}),
    "glint hill": ("example.toml", {"camera": {"resolution": [48, 32]}, "render": {"samples": 4},
                                    "terrain": {"classmap": None, "default_code": 903},
                                    "sensor": {"preset": "multispectral", "dn": {"enabled": False}},
                                    "atmosphere": {"transmittance": None, "path_radiance_w_m2_sr_um": None}}),
}


@pytest.fixture(scope="module")
def demo():
    return SCENES_DIR / "jacksboro.toml"


def _setup(case, method):
    name, extra = CASES[case]
    ov = {"render": {"prune_tolerance": 0.0, "method": "passes", "sky_view": "dem", "shader_method": method}}
    for sec, kv in extra.items():
        ov.setdefault(sec, {}).update(kv)
    sc, prep, bs, ob, info, job = build_scene(SCENES_DIR / name, ov)
    assert job.settings.sky and np.all(np.asarray(job.sky) > 0) and bs.cycles.max_bounces == 0
    gsd = info.get("terrain_gsd_m")
    bdeferred.write_sky_view_attribute(ob, prep, gsd)
    k = deferred.supersample_factor(sc["render"]["samples"])
    buf = bdeferred.render_buffers(bs, k, sun_name=job.sun_name)
    _dem, vd_grid, grid, _how = bdeferred.mesh_grid_sky_view(prep, gsd)
    return sc, prep, bs, job, k, buf, vd_grid, grid, gsd


def _core_terms(sc, prep, job, buf, vd_grid, grid):
    """Per covered point sample: {term: (n, nb) core radiance}, the tolerances and the sample mask."""
    cov = buf.alpha > 0.5
    code = buf.code[cov]
    nrm = _unit(buf.normal[cov])
    s = _unit(np.asarray(job.to_sun, float))
    mu0 = nrm @ s
    vis = np.where(mu0 > 0, np.clip(buf.sun[cov] / np.maximum(mu0, 1e-300), 0.0, 1.0), 0.0)
    pos = buf.position[cov]
    vd = np.clip(skyview.sample_grid(vd_grid, pos[:, 0], pos[:, 1], grid), 0.0, 1.0)
    h = sc["render"]["h_function"]
    tables, qb = {}, {}
    for c in np.unique(code):
        qb[int(c)], tables[int(c)] = _sky_q_bound(job.params[int(c)], h)
    il = types.SimpleNamespace(direct=np.asarray(job.direct, float), sky=np.asarray(job.sky, float))
    tv = np.broadcast_to(np.asarray(prep.to_view, float), nrm.shape)
    core = {t: bandkernel.band_radiance(job.params, code, nrm, s, tv, vis, vd, job.bands, il, h_function=h,
                                        terms=CORE_TERMS[t], temperature_k=job.temperature_k, sky_tables=tables)
            for t in TERMS}
    mu = np.clip(nrm @ np.asarray(prep.to_view, float), 0.0, 1.0)
    q_err = np.empty((code.size, len(job.bands)))
    q = np.empty_like(q_err)
    for c in tables:
        m = code == c
        q_err[m] = qb[c]
        q[m] = tables[c](mu[m])
    sky_tol = np.asarray(job.sky, float) * (q_err * vd[:, None] + q * _corner_range(vd_grid, grid, pos)[:, None])
    atol = ATOL_J * np.asarray(job.direct, float) / math.pi
    return cov, core, sky_tol, atol


def _tolerance(term, core, sky_tol, atol, lut_err=0.0):
    """Per sample and band (W m^-2 sr^-1 um^-1): the module doc's bound for `term`."""
    rtol = RTOL + lut_err
    if term == "sky":
        return sky_tol + (F32 + lut_err) * np.abs(core["sky"]) + 1e-30
    if term == "total":
        direct = rtol * np.abs(core["diffuse"] + core["specular"] + core["thermal"]) + atol
        return direct + sky_tol + (F32 + lut_err) * np.abs(core["sky"])
    return rtol * np.abs(core[term]) + atol


def _shader_term(bs, job, k, term):
    job.settings = dataclasses.replace(job.settings, term=term)
    job.built = {}                                   # every material built afresh for this term
    with point_sampling(bs, k):
        return render.render_bands(bs, job)


@pytest.mark.parametrize("case", list(CASES))
@pytest.mark.parametrize("method", ["svm", "osl", "lut"])
def test_each_shader_term_equals_core_on_terrain_with_sky(case, method):
    sc, prep, bs, job, k, buf, vd_grid, grid, _gsd = _setup(case, method)
    cov, core, sky_tol, atol = _core_terms(sc, prep, job, buf, vd_grid, grid)
    assert cov.sum() > 2000
    assert np.any(core["sky"] > 0) and np.any(vd_grid < 0.99)           # sky on, partly occluded
    failures = []
    for term in TERMS:
        r = _shader_term(bs, job, k, term)
        np.testing.assert_allclose(r.position[cov], buf.position[cov], rtol=0, atol=1e-3)   # the same points (m)
        mats = render.ssmc_materials(bs)
        assert all(m["ssmc_method"] == method for m in mats.values()), {c: m["ssmc_method"] for c, m in mats.items()}
        lut_err = max((float(m["ssmc_table"].split("<=")[1]) for m in mats.values() if "ssmc_table" in m), default=0.0)
        rtol = RTOL + lut_err
        got = r.radiance[cov]
        want = core[term]
        tol = _tolerance(term, core, sky_tol, atol, lut_err)
        bad = np.abs(got - want) > tol
        if bad.any():
            i, b = np.argwhere(bad)[np.argmax((np.abs(got - want) / tol)[bad])]
            failures.append(f"{term}: {bad.sum()} of {bad.size} sample-bands, worst band {job.bands.names[b]} "
                            f"shader {got[i, b]:.6g} core {want[i, b]:.6g} (sky part {core['sky'][i, b]:.4g}, "
                            f"tolerance {tol[i, b]:.2g})")
        rel = np.abs(got - want) / np.maximum(np.abs(want), atol)
        i, b = np.unravel_index(np.argmax(rel), rel.shape)
        print(f"{case} {method} {term}: max |shader - core| / tolerance {np.max(np.abs(got - want) / tol):.3f}, "
              f"max relative {rel[i, b]:.2e} (shader {got[i, b]:.4g}, core {want[i, b]:.4g}, "
              f"tolerance {tol[i, b]:.2g})")
    assert not failures, "\n".join(failures)


def test_per_pass_equals_deferred_per_pixel_on_terrain_with_sky():
    """The same comparison per pixel, through both render paths as a render runs them: the
    per-pass SVM render at the deferred method's point samples (render_bands(supersample=k))
    against render_deferred (V_d sampled at each point, float64 band arithmetic), demo 32 x 34 px,
    sky on. Bound: the pixel mean of the per-sample bounds (fully covered pixels). Prints median,
    p99 and max relative difference (docs/render.md quotes them)."""
    sc, prep, bs, job, k, buf, vd_grid, grid, gsd = _setup("demo", "svm")
    cov, core, sky_tol, atol = _core_terms(sc, prep, job, buf, vd_grid, grid)
    tol_s = np.zeros(buf.alpha.shape + (len(job.bands),))
    tol_s[cov] = _tolerance("total", core, sky_tol, atol)
    tol = deferred.block_mean(tol_s, k)
    d = bdeferred.render_deferred(bs, job, samples=sc["render"]["samples"], h_function=sc["render"]["h_function"],
                                  to_view=prep.to_view, precision="float64",
                                  sky_view=bdeferred.sky_view_sampler(prep, gsd))
    p = render.render_bands(bs, job, supersample=k)
    full = d.alpha > 0.999
    assert full.sum() > 900
    diff = np.abs(p.radiance - d.radiance)[full]
    rel = diff / np.abs(d.radiance[full])
    print(f"demo per pixel, per pass (SVM) vs deferred, sky on: {full.sum()} px, relative median "
          f"{np.median(rel):.2e}, p99 {np.percentile(rel, 99):.2e}, max {rel.max():.2e}; "
          f"max difference / bound {np.max(diff / tol[full]):.3f}")
    assert np.all(diff <= tol[full])


def test_emission_gate_follows_max_bounces(demo):
    """The sky/thermal emission is seen by rays of at most max_bounces bounces: 0 (camera rays
    only) when built; blender.render sets the scene's max_bounces on every material each pass."""
    p = HapkeParams.from_dict(dict(w=[0.6, 0.3, 0.9], h=0.06, xi=-0.2), nbands=3)
    m = bpy.data.materials.new("gate")
    materials.build_material(m, p, {"j": (1.0, 1.0, 1.0), "e_sky": (50.0, 50.0, 50.0)}, (0, 0, 1), {"sky": True})
    gate = m.node_tree.nodes[materials.NODE_EMISSION_GATE]
    em = m.node_tree.nodes[materials.NODE_EMISSION]
    assert gate.operation == "LESS_THAN" and gate.inputs[1].default_value == 0.5
    assert em.inputs["Strength"].links[0].from_node == gate
    assert gate.inputs[0].links[0].from_socket.name == "Ray Depth"
    assert materials.set_emission_depth(m, 2) and gate.inputs[1].default_value == 2.5
    materials.build_material(m, p, {"j": (1.0, 1.0, 1.0), "e_sky": (50.0, 50.0, 50.0)}, (0, 0, 1), {"sky": True})
    assert m.node_tree.nodes[materials.NODE_EMISSION_GATE].inputs[1].default_value == 2.5     # rebuild keeps it
    with pytest.raises(SSMCInputError) as ei:
        materials.set_emission_depth(m, -1)
    assert ei.value.field == "max_bounces"
    plain = bpy.data.materials.new("no sky")
    materials.build_material(plain, p, {"j": (1.0, 1.0, 1.0)}, (0, 0, 1), {"sky": False})
    assert materials.NODE_EMISSION_GATE not in plain.node_tree.nodes
    assert not materials.set_emission_depth(plain, 1)
    # the render sets the scene's max_bounces on every SSMC material
    ov = {"camera": {"resolution": [8, 8]}, "render": {"samples": 1, "method": "passes", "max_bounces": 1}}
    sc, prep, bs, _ob, _info, job = build_scene(demo, ov)
    render.update_materials_for_pass(bs, job, [0, 1, 2])
    mats = render.ssmc_materials(bs)
    assert mats and all(mm.node_tree.nodes[materials.NODE_EMISSION_GATE].inputs[1].default_value == 1.5
                        for mm in mats.values())
