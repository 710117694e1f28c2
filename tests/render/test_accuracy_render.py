"""`[render] accuracy` through the real `render` command on seeded scenes that no table or
calibration used (tools/make_heldout_scene.py; seeds 91 and 92, disjoint from the held-out
benchmark's): the adaptive render's estimate (core.render.accuracy, blender.adaptive) must hold -- the
error measured against an independent reference render (the deferred method, exact H, the DEM's
own mesh, 64 point samples per pixel, float64; core.render.pareto's metric over the reference's interior
pixels) is within the estimate in every band and so within the budget -- render.json must record
the budget, estimate, settings, table hash and the verification; a budget the render cannot
reach exits 2 naming the key, with nothing written."""
import json
import os
import subprocess
import sys

import numpy as np

import bpy  # pinned (requirements/*.txt): a missing bpy fails, never skips

from ssmc_addon.blender import deferred as bdeferred  # noqa: E402
from ssmc_addon.blender import render  # noqa: E402
from ssmc_addon.core.render import renderplan
from ssmc_addon.cli.cmd_render import render_file  # noqa: E402
from ssmc_addon.core.render import methodchoice, pareto  # noqa: E402
from ssmc_addon.core.files import outputs  # noqa: E402
from ssmc_addon.core.files.paths import ROOT_DIR  # noqa: E402
from ssmc_addon.core.render.scene import load_scene  # noqa: E402

sys.path.insert(0, str(ROOT_DIR / "tools"))
from make_heldout_scene import make_scene  # noqa: E402


def own_mesh_scene(scene):
    """The scene on the DEM's own mesh (target_gsd_m = the DEM's post spacing), built in an empty
    Blender scene: (prep, Blender scene, build info, band job) -- the references' setup."""
    prep0 = renderplan.prepare(load_scene(scene))
    px = min(abs(float(v)) for v in prep0.dem.pixel_size_m)
    sc = load_scene(scene, overrides={"terrain": {"target_gsd_m": px}})
    prep = renderplan.prepare(sc)
    bpy.ops.wm.read_factory_settings(use_empty=True)
    bs = bpy.context.scene
    _ob, info = render.build(prep, bs)
    job = renderplan.job_for(sc.data, prep.bands, prep.illumination, prep.entries, prep.to_sun, prep.params)
    return prep, bs, info, job


def render_at_budget(scene, out, budget, job):
    """`render_file` with [render] accuracy = budget in an empty Blender scene -> (radiance (h, w, nb)
    float64 in the job's bands, render.auto, the EXR's metadata)."""
    bpy.ops.wm.read_factory_settings(use_empty=True)
    paths = render_file(scene, out, {"render": {"accuracy": budget}})
    ch, _h, meta = outputs.read_exr(paths["exr"])
    img = np.stack([ch[f"radiance.{b.name}"] for b in job.bands], axis=-1).astype(float)
    return img, meta["render"]["auto"], meta


def _reference(scene):
    prep, bs, info, job = own_mesh_scene(scene)
    ref = bdeferred.render_deferred(bs, job, samples=64, h_function="exact", to_view=prep.to_view, precision="float64",
                                    sky_view=bdeferred.sky_view_sampler(prep, info.get("terrain_gsd_m")))
    classes = pareto.pixel_classes(bdeferred.render_buffers(bs, 8))
    return ref, classes, job


def test_accuracy_estimate_holds_on_a_heldout_scene(tmp_path):
    scene = make_scene(tmp_path / "s", seed=91, px=20, codes=(11, 10, 902, 903))
    ref, classes, job = _reference(scene)
    budget = 0.2
    bpy.ops.wm.read_factory_settings(use_empty=True)
    paths = render_file(scene, tmp_path / "o", {"render": {"accuracy": budget}}, verify=True)
    ch, _h, meta = outputs.read_exr(paths["exr"])
    assert json.loads(paths["json"].read_text())["render"]["auto"] == meta["render"]["auto"]
    img = np.stack([ch[f"radiance.{b.name}"] for b in job.bands], axis=-1).astype(float)
    err = pareto.error_stats(img, ref.radiance, job.direct, classes["interior"])
    auto = meta["render"]["auto"]
    est = [b["estimate_p99"] for b in auto["estimate"]["per_band"]]
    print("measured p99", [f"{v:.3g}" for v in err["p99"]], "estimated", [f"{v:.3g}" for v in est],
          "samples", auto["settings"]["samples_per_pixel"], "verify", auto["verify"]["measured_p99_worst_band"])
    assert all(m <= e for m, e in zip(err["p99"], est)), (err["p99"], est)
    assert max(est) <= budget and auto["estimate"]["meets_budget"]
    assert [b["band"] for b in auto["estimate"]["per_band"]] == list(job.bands.names)
    assert all(b["budget_p99"] == budget for b in auto["estimate"]["per_band"])
    assert set(auto["estimate"]["how"]) >= {"sampling", "mesh", "h_function", "pruning", "lut", "precision"}
    assert auto["estimate"]["part_percentiles"]["sampling"] == 99.0       # the DEM's own mesh: the only part
    assert f"all {auto['estimate']['interior_pixels']} interior pixels" in auto["estimate"]["confidence"]
    assert auto["start"]["table_sha256"] == methodchoice.table_sha256()
    # the table's conditions (views 0-30 deg) do not cover a 35 deg view: the default start, said why
    assert auto["start"]["rung"] is None and "view_zenith_deg 35" in auto["start"]["why"]
    assert auto["verify"]["interior_pixels"] > 0 and auto["verify"]["within_budget"] is True
    g = meta["geometry"]
    assert g["terrain_gsd_m"] in (0.5, 1.0) and g["terrain_gsd_m"] == auto["settings"]["mesh_gsd_m"]
    assert meta["render"]["samples"] == min(int(k) for k in auto["settings"]["samples_per_pixel"])
    assert meta["render"]["h_function"] == "exact" and meta["render"]["method"] == "deferred"


def test_unmeetable_budget_exits_2_with_nothing_written(tmp_path):
    scene = make_scene(tmp_path / "s", seed=92, px=10, codes=(903, 11))
    out = tmp_path / "out"
    text = scene.read_text().replace("samples = 4\n", "samples = 4\naccuracy = 0.0005\n")
    scene.write_text(text)
    p = subprocess.run([sys.executable, "-m", "ssmc_addon", "render", str(scene), "--out", str(out)], cwd=ROOT_DIR, capture_output=True,
                       text=True, timeout=300, env=dict(os.environ, PYTHONNOUSERSITE="1"))
    assert p.returncode == 2, p.stderr[-2000:]
    last = [ln for ln in p.stderr.splitlines() if ln.strip()][-1]
    assert "[render]" in last and "'accuracy'" in last and "cannot be met" in last and "samples per pixel" in last, last
    assert not out.exists()


def test_accuracy_keeps_a_coarse_mesh_only_where_its_estimate_allows(tmp_path, monkeypatch):
    """A table rung (deferred, 1x the camera's GSD = 2 DEM posts, conditions covering the scene) is
    the start; on gentle relief its mesh check (every pixel centre against the DEM's own mesh) keeps
    it, and the error measured against the 64-sample reference on the DEM's own mesh is within the
    estimate (mesh + sampling) in every band; on rough relief the same start falls back to the DEM's
    own mesh."""
    import json as _json
    rung = {"rung": "deferred/exact/1xGSD/4spp", "p99": 0.01, "max": 0.02, "median": 0.0, "time_ratio": 1.0,
            "settings": {"method": "deferred", "shader_method": "svm", "h_function": "exact", "prune_tolerance": 0.0,
                         "mesh": 1, "samples": 4},
            "conditions": {"max_bounces": [0], "projection": ["orthographic"], "view_zenith_deg": [0, 40],
                           "sun_elevation_deg": [10, 60], "codes": [10, 11, 902, 903]}}
    f = tmp_path / "bounds.json"
    f.write_text(_json.dumps({"format": "ssmc-method-bounds/1", "rungs": [rung]}))
    monkeypatch.setattr(methodchoice, "BOUNDS_FILE", f)
    gentle = make_scene(tmp_path / "g", seed=93, px=16, relief_deg=4.0, sun_elevation_deg=45.0,
                        view_zenith_deg=0.0, codes=(11,))
    ref, classes, job = _reference(gentle)
    bpy.ops.wm.read_factory_settings(use_empty=True)
    paths = render_file(gentle, tmp_path / "og", {"render": {"accuracy": 0.2}})
    ch, _h, meta = outputs.read_exr(paths["exr"])
    auto = meta["render"]["auto"]
    assert auto["start"]["rung"] == rung["rung"] and auto["settings"]["mesh"] == 1
    assert meta["geometry"]["terrain_gsd_m"] == 1.0 and meta["geometry"]["terrain_decimation"] == [2, 2]
    img = np.stack([ch[f"radiance.{b.name}"] for b in job.bands], axis=-1).astype(float)
    err = pareto.error_stats(img, ref.radiance, job.direct, classes["interior"])
    est = [b["estimate_p99"] for b in auto["estimate"]["per_band"]]
    assert all(b["mesh"] > 0 for b in auto["estimate"]["per_band"])
    assert auto["estimate"]["part_percentiles"] == {"sampling": 99.5, "mesh": 99.5}
    print("gentle: measured", [f"{v:.3g}" for v in err["p99"]], "estimated", [f"{v:.3g}" for v in est])
    assert all(m <= e for m, e in zip(err["p99"], est)), (err["p99"], est)
    rough = make_scene(tmp_path / "r", seed=94, px=16, relief_deg=55.0, sun_elevation_deg=45.0,
                       view_zenith_deg=10.0, codes=(11, 10))
    bpy.ops.wm.read_factory_settings(use_empty=True)
    meta = json.loads(render_file(rough, tmp_path / "or", {"render": {"accuracy": 0.05}})["json"].read_text())
    auto = meta["render"]["auto"]
    assert auto["settings"]["mesh"] == "full" and "over half the budget" in auto["estimate"]["how"]["mesh"]
    assert meta["geometry"]["terrain_gsd_m"] == 0.5


def test_geometry_records_the_mesh_spacing_used_not_the_requested(tmp_path):
    """target_gsd_m 1.2 m on 0.5 m posts decimates by 2 (core.terrain.dem.decimate: whole factors, never
    coarser): the mesh is 1.0 m, which geometry.terrain_gsd_m must say (it said 1.2 before)."""
    scene = make_scene(tmp_path / "s", seed=95, px=8, codes=(11,))
    sc = load_scene(scene, overrides={"terrain": {"target_gsd_m": 1.2}})
    prep = renderplan.prepare(sc)
    bpy.ops.wm.read_factory_settings(use_empty=True)
    _ob, info = render.build(prep, bpy.context.scene)
    assert info["terrain_target_gsd_m"] == 1.2 and info["terrain_gsd_m"] == 1.0
    assert info["terrain_decimation"] == [2, 2]


def test_strips_and_shading_chunks_change_nothing(tmp_path, monkeypatch):
    """Memory bounds of the adaptive render: a refinement box split into strips of at most
    MAX_BUFFER_SAMPLES point samples and the shading in chunks of MAX_SHADE_ELEMENTS samples x bands
    give the same pixels, samples and estimate as one render and one shading call."""
    from ssmc_addon.blender import adaptive
    scene = make_scene(tmp_path / "s", seed=96, px=12, codes=(903, 11))
    got = []
    for limits in ((1 << 22, 1 << 24), (300, 500)):
        monkeypatch.setattr(adaptive, "MAX_BUFFER_SAMPLES", limits[0])
        monkeypatch.setattr(adaptive, "MAX_SHADE_ELEMENTS", limits[1])
        bpy.ops.wm.read_factory_settings(use_empty=True)
        paths = render_file(scene, tmp_path / f"o{limits[0]}", {"render": {"accuracy": 0.2}})
        ch, _h, meta = outputs.read_exr(paths["exr"])
        auto = meta["render"]["auto"]
        got.append((np.stack([v for k, v in sorted(ch.items()) if k.startswith("radiance.")], axis=-1),
                    auto["settings"]["samples_per_pixel"], auto["estimate"]["estimate_p99_worst_band"],
                    sum(1 for st in auto["steps"] if st["step"] == "refine")))
    (a, sa, ea, na), (b, sb, eb, nb_) = got
    assert sa == sb and ea == eb and np.array_equal(a, b)
    assert nb_ > na >= 1          # the small limits split the refinement into more renders
