"""The curvature estimate in the adaptive render (issue #27 round 5; core.render.accuracy.curvature_bound,
blender.adaptive; docs/render.md "The curvature estimate at 4 samples"): on a seeded held-out scene
(seed 629865, drawn with secrets.randbelow for this test; no table, calibration, benchmark or other
test uses it) at a budget of 0.05 the render keeps smooth pixels at 4 samples by their curvature
bound, refines fewer pixels than with the standard error alone (the rule before round 5: the bound
switched off), and its error against the refined reference (64 samples per pixel, 1024 where the
64-sample mean's own error may exceed a quarter of the budget; rebuilt here from whole-image buffers
shaded by the core, tests/render/test_accsel_verify._per_sample) is within its estimate in every band
and within the budget."""
import sys

import numpy as np

import bpy  # pinned (requirements/*.txt): a missing bpy fails, never skips

from ssmc_addon.core.files.paths import ROOT_DIR  # noqa: E402
from ssmc_addon.core.render import accuracy as A  # noqa: E402
from ssmc_addon.core.render import pareto  # noqa: E402
from tests.render.test_accsel_verify import refined_reference  # noqa: E402
from tests.render.test_accuracy_render import render_at_budget  # noqa: E402

sys.path.insert(0, str(ROOT_DIR / "tools"))
from make_heldout_scene import make_scene  # noqa: E402

SEED = 629865
BUDGET = 0.05


def test_curvature_keeps_smooth_pixels_at_4_samples_within_the_estimate(tmp_path, monkeypatch):
    scene = make_scene(tmp_path / "s", seed=SEED, px=24, relief_deg=35.0, sun_elevation_deg=30.0,
                       view_zenith_deg=25.0, codes=(11, 4, 902))
    r = refined_reference(scene, BUDGET)
    ref, interior, job = r.ref, r.interior, r.job
    img, auto = render_at_budget(scene, tmp_path / "o", BUDGET, job)[:2]
    cv = auto["estimate"]["curvature"]
    # the standard error alone (the rule before round 5): the curvature bound switched off
    monkeypatch.setattr(A, "curvature_bound", lambda s, *a, **k: np.full((s.shape[0] // 2, s.shape[1] // 2,
                                                                           s.shape[2]), np.nan))
    img0, auto0 = render_at_budget(scene, tmp_path / "o0", BUDGET, job)[:2]
    assert "curvature" in auto0["estimate"] and auto0["estimate"]["curvature"]["pixels_with_bound"] == 0
    spp, spp0 = auto["settings"]["samples_per_pixel"], auto0["settings"]["samples_per_pixel"]
    for name, im, au in (("curvature", img, auto), ("standard error alone", img0, auto0)):
        err = pareto.error_stats(im, ref, job.direct, interior)
        est = [b["estimate_p99"] for b in au["estimate"]["per_band"]]
        print(name, "measured p99", [f"{v:.3g}" for v in err["p99"]], "estimated", [f"{v:.3g}" for v in est],
              "samples", au["settings"]["samples_per_pixel"])
        assert all(m <= e for m, e in zip(err["p99"], est)), (name, err["p99"], est)
        assert max(err["p99"]) <= BUDGET and max(est) <= BUDGET
    print("curvature", cv)
    assert cv["pixels_with_bound"] > 0.5 * cv["interior_pixels"]
    assert cv["kept_at_4_samples"] > 0 and cv["factor"] == A.CURVATURE_FACTOR
    # fewer pixels refined beyond 4 samples than with the standard error alone
    assert spp.get("4", 0) > spp0.get("4", 0)
