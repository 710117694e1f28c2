"""The real-time mapped rungs (issues #14 + #17) render: Cycles with each material's real-time
Principled BSDF (blender.rungs.render_realtime) and the core's OpenGL Eq. 3 from the buffers
(render_phong), on the demo scene at a tiny size; their error against the deferred reference
(core.render.pareto's metric, as bench_pareto) is finite and its median pixel within what the rung's fit
error in docs/realtime.md implies (sqrt(2) x the largest relative RMS of the scene's materials), the scene is left as it was (world black, the
real-time output for EEVEE and the Cycles output for Cycles); `[render] accuracy` never picks them
(issue #27: the adaptive render's error estimate needs the deferred method)."""
import io
import json
import math
import re

import numpy as np
import pytest

import bpy  # pinned (requirements/*.txt): a missing bpy fails, never skips

from ssmc_addon.blender import deferred as bdeferred  # noqa: E402
from ssmc_addon.blender import realtime, render, rungs  # noqa: E402
from ssmc_addon.cli.cmd_render import render_file  # noqa: E402
from ssmc_addon.core.render import methodchoice, pareto  # noqa: E402
from ssmc_addon.core.files import outputs  # noqa: E402
from ssmc_addon.core.files.paths import ROOT_DIR as ROOT, SCENES_DIR  # noqa: E402
from tests.blender_scene import build_scene  # noqa: E402  (load, prepare, build in Blender, band job)

SCENE = SCENES_DIR / "jacksboro.toml"
OV = {"camera": {"resolution": [24, 26]}}
#: the column of docs/realtime.md's error table that states each rung's fit error
FIT_COLUMN = {"phong": 4, "realtime": 6}


def _documented_fit_rms(doc_text, method):
    """{code: relative RMS error (1) of the rung's fit over the geometry set, worst band, overall}
    from docs/realtime.md's error table (the rung's own claim, made by `realtime --table`)."""
    table = doc_text[doc_text.index("<!-- realtime-table:begin -->"):doc_text.index("<!-- realtime-table:end -->")]
    out = {}
    for line in table.splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if len(cells) > FIT_COLUMN[method] and re.fullmatch(r"\d+", cells[0]):
            cell = cells[FIT_COLUMN[method]]
            if not cell.startswith("n/a"):
                out[int(cells[0])] = float(cell.split("/")[0]) / 100.0
    return out


def _targets(bs):
    return {m.name: sorted((n.name, n.target) for n in m.node_tree.nodes if n.bl_idname == "ShaderNodeOutputMaterial")
            for m in render.ssmc_materials(bs).values()}


def test_realtime_rungs_render_with_a_finite_error():
    sc, prep, bs, _ob, info, job = build_scene(SCENE, OV)
    sv = bdeferred.sky_view_sampler(prep, info.get("terrain_gsd_m"), stream=io.StringIO())
    ref = bdeferred.render_deferred(bs, job, samples=16, h_function="exact", to_view=prep.to_view, sky_view=sv)
    buf = bdeferred.render_buffers(bs, 4)
    interior = pareto.pixel_classes(buf)["interior"]
    codes = sorted({int(c) for c in np.unique(buf.code[buf.alpha > 0.5]) if c >= 0})
    doc = (ROOT / "docs" / "realtime.md").read_text()
    before = _targets(bs)
    for name in ("realtime", "phong"):
        r = rungs.RUNG_RENDERERS[name](bs, job, samples=4, sky_view=sv, to_view=prep.to_view)
        assert r.method["method"] == name and r.radiance.shape == ref.radiance.shape
        assert np.all(np.isfinite(r.radiance)) and np.all(r.radiance >= 0.0)
        err = pareto.error_stats(r.radiance, ref.radiance, job.direct, interior)
        assert all(np.isfinite(err[k]).all() for k in ("median", "p99", "max")), err
        # the rung's claim (docs/realtime.md's table): its fit errs by a relative RMS of at most
        # sigma_c (worst band, over the geometry set) for each material c of the scene; at most
        # half of any distribution lies beyond sqrt(2) x its RMS (Chebyshev), so the median
        # pixel's error is within sqrt(2) max_c sigma_c. Held out: this image's normals are not
        # the fit's 5-deg geometry grid, its size not the chart's 64 x 68 px.
        claim = _documented_fit_rms(doc, name)
        bound = math.sqrt(2.0) * max(claim[c] for c in codes)
        assert max(err["median"]) <= bound, (name, err["median"], bound)
        print(name, "median", [f"{v:.3g}" for v in err["median"]], "p99", [f"{v:.3g}" for v in err["p99"]],
              "bound", f"{bound:.3g}", "codes", codes)
    bg = next(n for n in bs.world.node_tree.nodes if n.type == "BACKGROUND")
    assert bg.inputs["Strength"].default_value == 0.0
    assert _targets(bs) == before
    for m in render.ssmc_materials(bs).values():        # the stored RGB preview parameters again
        st = realtime.read_state(m)
        base = tuple(m.node_tree.nodes[realtime.NODE_RT_BSDF].inputs["Base Color"].default_value)[:3]
        np.testing.assert_allclose(base, st["base_color"], rtol=1e-6)


@pytest.mark.parametrize("method", ["realtime", "phong"])
def test_render_command_never_lets_accuracy_pick_a_realtime_rung(method, tmp_path, monkeypatch):
    """Issue #27: the table is only the adaptive render's starting guess and the run-time error
    estimate needs the deferred method, so a table whose only rung is a real-time rung (even one
    claiming p99 0.5) renders deferred, with the estimate, and says the rung was not used."""
    table = {"format": "ssmc-method-bounds/1", "rungs": [
        {"rung": f"{method}/1xGSD/1spp", "p99": 0.5, "max": 1.0, "median": 0.1, "time_ratio": 1.0,
         "settings": {"method": method, "shader_method": "svm", "h_function": "exact", "prune_tolerance": 0.001,
                      "mesh": 1, "samples": 1}}]}
    f = tmp_path / "bounds.json"
    f.write_text(json.dumps(table))
    monkeypatch.setattr(methodchoice, "BOUNDS_FILE", f)
    bpy.ops.wm.read_factory_settings(use_empty=True)
    paths = render_file(SCENE, tmp_path / "out", {**OV, "render": {"accuracy": 0.6}})
    ch, _h, meta = outputs.read_exr(paths["exr"])
    auto = meta["render"]["auto"]
    assert meta["render"]["method"] == "deferred" and auto["start"]["rung"] is None
    assert auto["estimate"]["estimate_p99_worst_band"] <= 0.6
    img = np.stack([v for k, v in sorted(ch.items()) if k.startswith("radiance.")], axis=-1)
    assert np.all(np.isfinite(img)) and float(img.max()) > 0.0
