"""`[render] accuracy` with method "auto" (issue #14 item 3) through the real `render` command: the
demo scene at the benchmark's resolution (64 x 68 px, bench_pareto --quick), rendered at two
accuracies read off the committed bounds table (ssmc_addon/data/method_bounds.json): a loose one
(1.0) and a tight one (between the two smallest bounds in the table). Each render's measured error --
core.pareto's metric against the benchmark's reference (deferred, exact H, full DEM mesh, 64 point
samples per pixel), p99 over interior pixels, worst band -- must be within its accuracy, the
render.json must record the choice, the predicted and the bound error, and the looser accuracy
must be the cheaper: checked on the table's cost model (time ratio to a Principled render, measured
side by side by the benchmark) and printed as the measured seconds of this run (no timed assertion:
the machine is shared)."""
import json

import numpy as np
import pytest

import bpy  # pinned (requirements/*.txt): a missing bpy fails, never skips

from ssmc_addon.blender import deferred as bdeferred  # noqa: E402
from ssmc_addon.blender import render  # noqa: E402
from ssmc_addon.cli.cmd_render import render_file  # noqa: E402
from ssmc_addon.core import methodchoice, outputs, pareto  # noqa: E402
from ssmc_addon.core.paths import SCENES_DIR  # noqa: E402
from ssmc_addon.core.scene import load_scene  # noqa: E402

SCENE = SCENES_DIR / "jacksboro.toml"
OV = {"camera": {"resolution": [64, 68]}}


def _reference():
    sc0 = load_scene(SCENE, overrides=OV)
    prep0 = render.prepare(sc0)
    px = min(abs(float(v)) for v in prep0.dem.pixel_size_m)
    ov = {**OV, "terrain": {"target_gsd_m": px}}
    sc = load_scene(SCENE, overrides=ov)
    prep = render.prepare(sc)
    bpy.ops.wm.read_factory_settings(use_empty=True)
    bs = bpy.context.scene
    _ob, info = render.build(prep, bs)
    job = render.job_for(sc.data, prep.bands, prep.illumination, prep.entries, prep.to_sun, prep.params)
    ref = bdeferred.render_deferred(bs, job, samples=64, h_function="exact", to_view=prep.to_view,
                                    sky_view=bdeferred.sky_view_sampler(prep, info.get("terrain_gsd_m")))
    classes = pareto.pixel_classes(bdeferred.render_buffers(bs, 8))
    return ref, classes, job


def test_render_auto_accuracy_two_levels(tmp_path):
    table = methodchoice.load_bounds()
    # tight: between the two smallest bounds (geometric mean), so that it selects the most accurate
    # rung with a margin for Cycles' float differences between the two Blender series
    b = sorted(r["p99"] for r in table["rungs"])
    tight = (b[0] * b[1]) ** 0.5
    loose = 1.0
    ref, classes, job = _reference()
    got = {}
    for acc in (loose, tight):
        bpy.ops.wm.read_factory_settings(use_empty=True)
        paths = render_file(SCENE, tmp_path / f"acc{acc:g}", {**OV, "render": {"accuracy": acc}})
        ch, _h, meta = outputs.read_exr(paths["exr"])
        img = np.stack([ch[f"radiance.{b.name}"] for b in job.bands], axis=-1).astype(float)
        err = pareto.error_stats(img, ref.radiance, job.direct, classes["interior"])   # as bench_pareto
        auto = meta["render"]["auto"]
        assert json.loads(paths["json"].read_text())["render"]["auto"] == auto
        assert auto["accuracy_bound"] == acc and auto["predicted_error_p99"] <= acc
        assert meta["render"]["method_reason"].startswith(f"auto ({auto['rung']})")
        assert max(err["p99"]) <= acc, f"accuracy {acc}: measured p99 {max(err['p99']):.3g} ({auto['rung']})"
        got[acc] = (auto, max(err["p99"]), sum(p["seconds"] for p in meta["render"]["passes"]))
        print(f"accuracy {acc:g}: {auto['rung']}, predicted p99 {auto['predicted_error_p99']:.3g}, measured "
              f"{max(err['p99']):.3g}, predicted time {auto['predicted_time_ratio']:.2f}x Principled, "
              f"measured {got[acc][2]:.2f} s")
    assert got[loose][0]["rung"] != got[tight][0]["rung"]
    assert got[loose][0]["predicted_time_ratio"] < got[tight][0]["predicted_time_ratio"]


def test_render_auto_accuracy_out_of_reach_is_refused_before_anything(tmp_path):
    from ssmc_addon.errors import SSMCInputError
    with pytest.raises(SSMCInputError) as ex:
        render_file(SCENE, tmp_path / "o", {**OV, "render": {"accuracy": 1e-9}})
    assert ex.value.field == "accuracy"
    assert not (tmp_path / "o").exists() or not any((tmp_path / "o").iterdir())


def _one_rung_table(tmp_path, settings):
    t = {"format": "ssmc-method-bounds/1", "rungs": [{"rung": "only", "p99": 0.5, "max": 0.6, "time_ratio": 1.0,
                                                       "settings": settings}]}
    f = tmp_path / "bounds.json"
    f.write_text(json.dumps(t))
    return f


@pytest.mark.parametrize("sky_scale", [0.0, 1.0])
def test_render_auto_lambert_rung_flat_plane_known_answer(tmp_path, monkeypatch, sky_scale):
    """The Lambertian rung through the real command on the flat calibration plane (V_d = 1): every
    band is (A/pi) (J mu0 + E_sky) with A = r_h(mu0) of the entry (core.pareto), to float32 (1e-5)."""
    import math

    from ssmc_addon.core.illumination import scene_illumination
    from ssmc_addon.core.library import load_library
    from ssmc_addon.core.sensor import to_bandset
    scene = SCENES_DIR / "calibration_flat.toml"
    monkeypatch.setattr(methodchoice, "BOUNDS_FILE", _one_rung_table(tmp_path, {
        "method": "lambert", "shader_method": "svm", "h_function": "exact", "prune_tolerance": 0.0,
        "mesh": 1, "samples": 1}))
    ov = {"illumination": {"sky_scale": sky_scale}, "render": {"accuracy": 0.5}}
    sc = load_scene(scene, overrides=ov)
    paths = render_file(scene, tmp_path / "o", ov)
    ch, _h, meta = outputs.read_exr(paths["exr"])
    assert meta["render"]["method"] == "lambert" and meta["render"]["auto"]["rung"] == "only"
    bands = to_bandset(sc["sensor"]["resolved_bands"])
    il = scene_illumination(sc, bands)
    mu0 = math.cos(math.radians(90.0 - sc["sun"]["resolved_elevation_deg"]))
    a = pareto.lambert_albedo(load_library().get(sc["terrain"]["default_code"]).params(bands), mu0)
    want = a / math.pi * (np.asarray(il.direct) * mu0 + np.asarray(il.sky))
    for k, b in enumerate(bands):
        rel = np.abs(ch[f"radiance.{b.name}"] / want[k] - 1.0)
        assert rel.max() < 1e-5, f"band {b.name}: {rel.max():.2e}"
