"""The deferred method (one Cycles render of band-independent point-sample buffers, every band from
the core) against the per-pass Cycles path and against the core on the flat plane.

Cross-check (demo scene and synthetic hill): the per-pass path is rendered with the deferred
method's sample pattern (`render_bands(..., supersample=k)`: k x k point samples per pixel, 1
sample each, box filter 0.01 px, the same seed and resolution), so both methods shade the very same
points; what can differ is the shading arithmetic alone: the SVM shader in float32 with the exact-H
ratio polynomial (< 5e-6, docs/shaders.md) and the Smith masking table against core.physics.hapke in float64,
plus float32 EXR storage (6e-8). Expected: ~1e-5 or better. The issue's acceptance bounds are
asserted: 2e-4 relative at the 99th percentile of terrain pixels, 0.2% at the 99.9th, every band.
Sky light is off in both (sky_scale = 0): the per-pass path's sky term is ambient occlusion, the
deferred path's the DEM's sky-view factor -- different models by design, compared elsewhere.
Edge pixels (terrain coverage or SSMC code mixed within the pixel) and shadow-boundary pixels (lit
and shadowed samples within the pixel) are reported separately, with their own bound: they see the
same points too, so the same 0.2% holds for their maximum.
The difference to the per-pass path with Cycles' own pixel sampling (random positions, `samples`
per pixel) is printed as well: that is antialiasing noise of either method, not an error.
Relative errors use the per-pass value with a floor of 1e-6 J/pi (shadowed pixels with the sky off
are 0 in both).
"""
import json
import math

import numpy as np
import pytest

import bpy  # pinned (requirements/*.txt): a missing bpy fails, never skips

from ssmc_addon.blender import deferred as bdeferred  # noqa: E402
from ssmc_addon.blender import render  # noqa: E402
from ssmc_addon.core.render import renderplan
from ssmc_addon.cli.cmd_render import render_file  # noqa: E402
from ssmc_addon.core.render import bandkernel, deferred, pareto  # noqa: E402
from ssmc_addon.core.files import outputs  # noqa: E402
from ssmc_addon.core.physics.illumination import scene_illumination  # noqa: E402
from ssmc_addon.core.materials.library import load_library  # noqa: E402
from ssmc_addon.core.files.paths import SCENES_DIR  # noqa: E402
from ssmc_addon.core.render.scene import load_scene  # noqa: E402
from tests.render.test_render_calibration import _oracle  # noqa: E402  (the flat plane's sunlit term)
from tests.blender_scene import build_scene  # noqa: E402  (load, prepare, build in Blender, band job)

P99, P999 = 2e-4, 2e-3
SKY_OFF = {"illumination": {"sky_scale": 0.0}, "render": {"prune_tolerance": 0.0}}


def _merge(*ovs):
    out = {}
    for ov in ovs:
        for sec, kv in ov.items():
            out.setdefault(sec, {}).update(kv)
    return out


def _both_methods(scene_path, ov):
    """(deferred BandRender, point-sampled per-pass BandRender, per-pass with Cycles sampling,
    buffers, k) for one scene built once."""
    sc, prep, bs, _ob, info, job = build_scene(scene_path, ov)
    k = deferred.supersample_factor(sc["render"]["samples"])
    ortho = info["projection"] == "orthographic"
    d = bdeferred.render_deferred(bs, job, samples=sc["render"]["samples"], h_function=sc["render"]["h_function"],
                                  to_view=prep.to_view if ortho else None,
                                  camera_location=None if ortho else info["location_m"])
    buf = bdeferred.render_buffers(bs, k)
    p = render.render_bands(bs, job, supersample=k)
    c = render.render_bands(bs, job)
    return d, p, c, buf, k, job


def _classes(buf):
    """(interior, edge, shadow boundary) per-pixel masks: core.render.pareto.pixel_classes of the buffers."""
    c = pareto.pixel_classes(buf)
    return c["interior"], c["edge"], c["shadow_boundary"]


def _rel(a, b, job):
    floor = 1e-6 * np.asarray(job.direct, float) / math.pi
    return np.abs(a - b) / np.maximum(np.abs(b), np.maximum(floor, 1e-30))


def _check(name, d, p, c, buf, k, job):
    interior, edge, shadow = _classes(buf)
    terrain = d.alpha > 0.999                       # fully covered pixels
    rel = _rel(d.radiance, p.radiance, job)
    assert interior.sum() >= 50, name
    p99 = np.percentile(rel[terrain], 99, axis=0)
    p999 = np.percentile(rel[terrain], 99.9, axis=0)
    e_max = rel[edge].max(axis=0) if edge.any() else np.zeros(len(job.bands))
    s_max = rel[shadow].max(axis=0) if shadow.any() else np.zeros(len(job.bands))
    rc = _rel(d.radiance, c.radiance, job)
    print(f"\n{name}: k={k}, {interior.sum()} interior, {edge.sum()} edge, {shadow.sum()} shadow-boundary px; "
          f"deferred vs per-pass (same points): p99 {p99.max():.2e}, p99.9 {p999.max():.2e}, "
          f"edge max {e_max.max():.2e}, shadow-boundary max {s_max.max():.2e}; vs per-pass with Cycles' "
          f"sampling ({c.radiance.shape[1]}x{c.radiance.shape[0]} px): interior median "
          f"{np.median(rc[interior]):.2e}, edge median {np.median(rc[edge]) if edge.any() else 0:.2e}")
    for b, name_b in enumerate(job.bands.names):
        assert p99[b] <= P99, f"{name} band {name_b}: p99 {p99[b]:.3g}"
        assert p999[b] <= P999, f"{name} band {name_b}: p99.9 {p999[b]:.3g}"
        assert e_max[b] <= P999 and s_max[b] <= P999, f"{name} band {name_b}: edge {e_max[b]:.3g} shadow {s_max[b]:.3g}"
    np.testing.assert_allclose(d.alpha, p.alpha, atol=1e-12)


def test_render_deferred_matches_passes_on_demo_scene():
    """scenes/jacksboro.toml at 32 x 34 px (the decimated real DEM, 5 SSMC classes, 10 bands)."""
    ov = _merge(SKY_OFF, {"camera": {"resolution": [32, 34]}})
    _check("demo", *_both_methods(SCENES_DIR / "jacksboro.toml", ov))


@pytest.mark.parametrize("projection", ["orthographic", "perspective"])
def test_render_deferred_matches_passes_on_synthetic_hill_oblique(projection):
    """scenes/example.toml (synthetic hill, 30 deg oblique view from azimuth 200) at 48 x 32 px with
    a low sun (15 deg) so the hill casts shadows, 4 samples (2 x 2 points), multispectral bands."""
    ov = _merge(SKY_OFF, {"camera": {"resolution": [48, 32], "projection": projection},
                          "sun": {"elevation_deg": 15.0}, "render": {"samples": 4},
                          "sensor": {"preset": "multispectral", "dn": {"enabled": False}},
                          "atmosphere": {"transmittance": None, "path_radiance_w_m2_sr_um": None}})
    d, p, c, buf, k, job = _both_methods(SCENES_DIR / "example.toml", ov)
    _interior, _edge, shadow = _classes(buf)
    assert shadow.any(), "the low sun should cast shadow boundaries on the hill"
    _check(f"synthetic hill {projection}", d, p, c, buf, k, job)


def test_render_deferred_thermal_matches_passes():
    """Thermal emission (LWIR preset, 300 K) on the synthetic hill of SSMC 904 (an entry that
    tabulates the LWIR): gamma H(mu) B_lambda(T)."""
    ov = {"camera": {"resolution": [24, 16]}, "render": {"samples": 1},
          "terrain": {"classmap": None, "default_code": 904},
          "sensor": {"preset": "thermal", "temperature_k": 300.0, "dn": {"enabled": False}},
          "atmosphere": {"transmittance": None, "path_radiance_w_m2_sr_um": None}}
    _check("synthetic hill thermal", *_both_methods(SCENES_DIR / "example.toml", ov))


def _flat_oracle(sc):
    """The flat plane's radiance per band: the sunlit term (test_render_calibration._oracle) plus the
    sky term."""
    bands, direct, (_i, e, _psi, _g) = _oracle(sc)
    il = scene_illumination(sc, bands)
    params = load_library().get(sc["terrain"]["default_code"]).params(bands)
    h = sc["render"]["h_function"]
    # uniform sky on the open plane (V_d = 1): I = E_sky q(mu), q = r_hd(mu)/pi (paper §4.2), from
    # the same table the deferred path uses (its accuracy: tests/core/test_bandkernel.py)
    sky = np.asarray(il.sky) * bandkernel.sky_table(params, h, n_mu=deferred.SKY_QUADRATURE, n_psi=deferred.SKY_QUADRATURE)(np.array([math.cos(math.radians(e))]))[0]
    return bands, direct + sky


@pytest.mark.parametrize("sky_scale", [0.0, 1.0])
def test_render_deferred_flat_plane_calibration(tmp_path, sky_scale):
    """scenes/calibration_flat.toml through the real `render` command with the default method
    (deferred): every band equals the core to 1e-5 relative (float32 sun-factor buffer and EXR:
    ~1e-7). With sky_scale 1 plus the sky term E_sky q(mu) of core.render.deferred's table (V_d = 1 on the
    open plane)."""
    scene = SCENES_DIR / "calibration_flat.toml"
    ov = {"illumination": {"sky_scale": sky_scale}}
    sc = load_scene(scene, overrides=ov)
    paths = render_file(scene, tmp_path / "o", ov)
    ch, _h, meta = outputs.read_exr(paths["exr"])
    bands, expect = _flat_oracle(sc)
    worst = 0.0
    for kb, b in enumerate(bands):
        rel = np.abs(ch[f"radiance.{b.name}"] / expect[kb] - 1.0)
        worst = max(worst, float(rel.max()))
        assert rel.max() < 1e-5, f"band {b.name}: {rel.max():.2e}"
    print(f"flat plane deferred (sky_scale {sky_scale}): max relative error {worst:.2e}")
    r = meta["render"]
    assert r["method"] == "deferred" and r["method_reason"] == "deferred: max_bounces 0"
    assert r["band_precision"] == "float32"                 # the default
    assert r["supersample"] == deferred.supersample_factor(sc["render"]["samples"])
    assert json.loads(paths["json"].read_text()) == meta


def test_render_deferred_band_precision(tmp_path):
    """[render] band_precision: float32 (default) and float64 per-band arithmetic give the same
    radiance to core.render.bandkernel.PRECISION_FLOAT32_RTOL of each pixel's largest band (plus the float32
    EXR's own rounding), and render.json says which ran."""
    scene = SCENES_DIR / "jacksboro.toml"
    base = {"camera": {"resolution": [24, 20]}, "render": {"samples": 4}}
    got = {}
    for prec in ("float32", "float64"):
        ov = _merge(base, {"render": {"band_precision": prec}}) if prec == "float64" else base
        paths = render_file(scene, tmp_path / prec, ov)
        ch, _h, meta = outputs.read_exr(paths["exr"])
        assert meta["render"]["method"] == "deferred" and meta["render"]["band_precision"] == prec
        got[prec] = np.stack([ch[f"radiance.{b['name']}"] for b in meta["bands"]], axis=-1).astype(np.float64)
    a, b = got["float32"], got["float64"]
    assert np.array_equal(np.isfinite(a), np.isfinite(b)) and np.nanmax(b) > 0
    scale = np.nanmax(np.abs(b), axis=-1, keepdims=True)
    rel = np.abs(a - b) / np.where(scale > 0, scale, 1.0)
    assert np.nanmax(rel) <= bandkernel.PRECISION_FLOAT32_RTOL + 2 ** -23, np.nanmax(rel)


@pytest.mark.parametrize("ov,method,reason", [
    ({"render": {"method": "passes"}}, "passes", "passes: requested"),
    ({"render": {"max_bounces": 1}}, "passes", "passes: max_bounces 1 needs light transport per band"),
    ({"render": {"method": "deferred"}}, "deferred", "deferred: max_bounces 0 (requested)"),
])
def test_render_json_records_method_and_why(tmp_path, ov, method, reason):
    scene = SCENES_DIR / "calibration_flat.toml"
    ov = _merge(ov, {"camera": {"resolution": [4, 4]}, "render": {"samples": 1}})
    paths = render_file(scene, tmp_path / "o", ov)
    r = json.loads(paths["json"].read_text())["render"]
    assert (r["method"], r["method_reason"]) == (method, reason)
    assert len(r["passes"]) == (4 if method == "passes" else 2)


def test_render_deferred_with_bounces_is_refused_before_anything(tmp_path):
    """method 'deferred' with max_bounces 2 cannot be honoured: SSMCInputError naming [render]
    method, raised while the scene is validated (nothing built, nothing written)."""
    from ssmc_addon.errors import SSMCInputError
    out = tmp_path / "o"
    n_obj = len(bpy.data.objects)
    with pytest.raises(SSMCInputError) as ei:
        render_file(SCENES_DIR / "calibration_flat.toml", out, {"render": {"method": "deferred", "max_bounces": 2}})
    assert ei.value.entry == "[render]" and ei.value.field == "method"
    assert "max_bounces 2" in ei.value.message
    assert not out.exists() and len(bpy.data.objects) == n_obj


def test_render_deferred_restores_the_scene():
    """The buffer render swaps materials and the sun lamp for one render and restores them."""
    sc = load_scene(SCENES_DIR / "calibration_flat.toml", overrides={"camera": {"resolution": [4, 4]}})
    prep = renderplan.prepare(sc)
    bs = bpy.context.scene
    ob, _info = render.build(prep, bs)
    before = [m.name for m in ob.data.materials]
    sun = bpy.data.objects[renderplan.BandJob.sun_name].data
    sun.energy, sun.color = 7.0, (0.5, 0.25, 1.0)
    res = (bs.render.resolution_x, bs.render.resolution_y, bs.cycles.samples, bs.cycles.filter_width)
    buf = bdeferred.render_buffers(bs, 3)
    assert buf.alpha.shape == (12, 12) and buf.shape == (4, 4)
    assert [m.name for m in ob.data.materials] == before
    assert not [m for m in bpy.data.materials if m.name.startswith(bdeferred.BUFFER_MATERIAL_PREFIX)]
    assert sun.energy == 7.0 and tuple(sun.color) == pytest.approx((0.5, 0.25, 1.0))
    assert (bs.render.resolution_x, bs.render.resolution_y, bs.cycles.samples, bs.cycles.filter_width) == res


def test_render_deferred_demo_sky_term_uses_the_dem_sky_view(tmp_path):
    """The default demo render (sky on) takes V_d from core.terrain.skyview on the mesh grid: recorded in
    render.json; every covered pixel finite and >= 0. The sky-view factor of each sample is <= 1,
    so the radiance is at most that of the same render with an unoccluded sky (V_d = 1)."""
    ov = {"camera": {"resolution": [32, 34]}, "render": {"samples": 1}}
    paths = render_file(SCENES_DIR / "jacksboro.toml", tmp_path / "d", ov)
    ch, _h, meta = outputs.read_exr(paths["exr"])
    r = meta["render"]
    assert r["method"] == "deferred" and r["passes"][1]["sky_view"].startswith("dem: core.terrain.skyview")
    on = np.isfinite(ch["id.ssmc_code"])
    for b in meta["bands"]:
        L = ch[f"radiance.{b['name']}"]
        assert np.all(np.isfinite(L[on])) and np.all(L[on] >= 0.0)
    sc, prep, bs, _ob, info, job = build_scene(SCENES_DIR / "jacksboro.toml", ov)
    kw = dict(samples=1, h_function="exact", to_view=prep.to_view)
    with_vd = bdeferred.render_deferred(bs, job, sky_view=bdeferred.sky_view_sampler(prep, info["terrain_gsd_m"]), **kw)
    open_sky = bdeferred.render_deferred(bs, job, sky_view=None, **kw)
    assert np.all(with_vd.radiance <= open_sky.radiance * (1 + 1e-12))
    assert np.any(with_vd.radiance < open_sky.radiance * (1 - 1e-4))


def test_render_shader_sky_view_dem_attribute(tmp_path):
    """[render] sky_view 'dem' on the per-pass path: the terrain carries V_d per vertex (the mesh
    grid's core.terrain.skyview values, in [0, 1], < 1 in the valleys), the materials' sky term reads it
    through an Attribute node (no Ambient Occlusion node anywhere)."""
    from ssmc_addon.core.shading.shaderparams import SKY_VIEW_ATTRIBUTE
    ov = {"camera": {"resolution": [16, 17]}, "render": {"samples": 1, "method": "passes", "sky_view": "dem"}}
    paths = render_file(SCENES_DIR / "jacksboro.toml", tmp_path / "d", ov)
    meta = json.loads(paths["json"].read_text())
    assert meta["render"]["sky_view"] == "dem" and meta["render"]["method"] == "passes"
    ob = bpy.data.objects["SSMC Terrain"]
    vd = np.empty(len(ob.data.vertices), np.float32)
    ob.data.attributes[SKY_VIEW_ATTRIBUTE].data.foreach_get("value", vd)
    assert np.all((vd >= 0) & (vd <= 1)) and vd.min() < 0.999 and vd.max() > 0.9999   # 2 km cells: gentle
    kinds = {n.bl_idname for g in bpy.data.node_groups for n in g.nodes}
    kinds |= {n.bl_idname for m in bpy.data.materials if m.node_tree for n in m.node_tree.nodes}
    assert "ShaderNodeAmbientOcclusion" not in kinds and "ShaderNodeAttribute" in kinds
    attrs = [n for g in bpy.data.node_groups for n in g.nodes if n.bl_idname == "ShaderNodeAttribute"]
    assert attrs and all(n.attribute_name == SKY_VIEW_ATTRIBUTE for n in attrs)


@pytest.mark.parametrize("shader_method", ["svm", "osl", "lut"])
def test_render_shader_sky_view_dem_flat_plane_matches_deferred(tmp_path, shader_method):
    """On the open flat plane V_d = 1: the per-pass sky term with sky_view 'dem' (attribute = 1)
    equals the deferred render within the shaders' sky polynomial error (~1e-4 of q, docs/shaders.md;
    measured 7e-5 of the radiance) -- 2e-4 relative, every band, each shader back end."""
    scene = SCENES_DIR / "calibration_flat.toml"
    base = {"illumination": {"sky_scale": 1.0}, "render": {"prune_tolerance": 0.0, "shader_method": shader_method}}
    d = render_file(scene, tmp_path / "d", _merge(base, {"render": {"method": "deferred"}}))
    p = render_file(scene, tmp_path / "p", _merge(base, {"render": {"method": "passes", "sky_view": "dem"}}))
    cd, _h, _m = outputs.read_exr(d["exr"])
    cp, _h, mp = outputs.read_exr(p["exr"])
    assert mp["render"]["sky_view"] == "dem"
    for b in mp["bands"]:
        k = f"radiance.{b['name']}"
        assert np.max(np.abs(cp[k] / cd[k] - 1.0)) < 2e-4, k
