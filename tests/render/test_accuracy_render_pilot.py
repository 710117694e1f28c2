"""The 1-sample pilot of `[render] accuracy` through the real `render` command (issue #27 round 3;
blender.adaptive._pilot): on seeded held-out scenes of 128 x 128 px (the pilot's strips cost at
most a 1-sample image from about that size at 16 samples, core.render.accuracy.PILOT_KS; the 4-sample
strips of smaller images: tests/render/test_accpilot_render.py; tools/make_heldout_scene.py, seeds 867388 and 248104
drawn with `secrets.randbelow(10**6)` for this file, used by no table, benchmark or other test) at
accuracy 0.2: the error measured against an independent reference (the deferred method, exact H,
the DEM's own mesh, 64 point samples per pixel, float64; core.render.pareto over the reference's
interior pixels) is within the estimate in every band. The moderate scene ends at 1 point
sample per pixel (its point samples at most twice a 1-sample image's), the glint scene's pilot
bound is over the budget and the render refines from the pilot's strips."""
import sys

import pytest

import bpy  # pinned (requirements/*.txt): a missing bpy fails, never skips

from ssmc_addon.core.files.paths import ROOT_DIR  # noqa: E402
from ssmc_addon.core.render import pareto  # noqa: E402
from tests.render.test_accuracy_render import _reference, render_at_budget  # noqa: E402

sys.path.insert(0, str(ROOT_DIR / "tools"))
from make_heldout_scene import make_scene  # noqa: E402

SCENES = {
    # moderate relief and sun: a scene a 1-sample render is meant to be enough for at 0.2 (at relief
    # 45 deg, sun 20 deg its pilot's bound was 0.25: refined)
    "moderate": dict(seed=867388, px=128, relief_deg=30.0, sun_elevation_deg=35.0, view_zenith_deg=15.0,
                     codes=(11, 4, 10)),
    "glint": dict(seed=248104, px=128, relief_deg=40.0, sun_elevation_deg=25.0, sun_azimuth_deg=20.0,
                  view_zenith_deg=35.0, view_azimuth_deg=200.0, codes=(903, 11)),
}


@pytest.mark.parametrize("name", sorted(SCENES))
def test_pilot_estimate_holds_and_ends_at_one_sample_where_it_may(tmp_path, name):
    scene = make_scene(tmp_path / "s", **SCENES[name])
    ref, classes, job = _reference(scene)
    budget = 0.2
    img, auto, meta = render_at_budget(scene, tmp_path / "o", budget, job)
    err = pareto.error_stats(img, ref.radiance, job.direct, classes["interior"])
    est = [b["estimate_p99"] for b in auto["estimate"]["per_band"]]
    spp = auto["settings"]["samples_per_pixel"]
    print(name, "measured p99", [f"{v:.3g}" for v in err["p99"]], "estimated", [f"{v:.3g}" for v in est], "samples", spp)
    assert all(m <= e for m, e in zip(err["p99"], est)), (name, err["p99"], est)
    assert max(est) <= budget
    steps = [s["step"] for s in auto["steps"]]
    strips = [s for s in auto["steps"] if s["step"] == "pilot strip"]
    assert steps[0] == "pilot" and 1 <= len(strips) <= 4                 # one render per strip
    # round 6: at 128 px the strips at 16 samples (PILOT_KS), rendered one at a time, stopped early
    # only by pilot_hopeless / pilot_unlikely
    assert all(s["samples_per_pixel"] == 16 for s in strips)
    assert (len(strips) == 4) == (not strips[-1]["pilot_stopped_early"])
    n_px = 128 * 128
    strip_samples = sum((s["box_px"][1] - s["box_px"][0]) * (s["box_px"][3] - s["box_px"][2]) * 16 for s in strips)
    assert all(s["box_px"][:2] == [0, 128] for s in strips) and strip_samples <= n_px
    if name == "moderate":
        # the pilot's bound met the budget: 1 sample per pixel outside the strips, nothing refined
        assert len(strips) == 4
        assert set(spp) == {"1", "16"} and spp["16"] == strip_samples // 16
        assert "pilot" in auto["estimate"]["how"]["sampling"]
        assert auto["estimate"]["confidence"].startswith("a 0.95 upper confidence bound on the p99")
        assert n_px + strip_samples <= 2 * n_px
        assert meta["render"]["samples"] == 1
        assert all(v["sampling_worst_band"] is None for v in auto["estimate"]["by_code"].values())
    else:
        # the glint lobe's 1-sample error is far over 0.2: the render went on from 4 samples, the
        # strips' pixels counted as refined (16 samples) without being rendered again at 16
        assert "main" in steps and "refine" in steps
        assert "pilot" not in auto["estimate"]["how"]["sampling"]
        refined16 = [s for s in auto["steps"] if s["step"] == "refine" and s["samples_per_pixel"] == 16]
        rows = {r for s in strips for r in range(s["box_px"][2], s["box_px"][3])}
        assert not any(set(range(s["box_px"][2], s["box_px"][3])) <= rows and s["box_px"][1] - s["box_px"][0] == 128
                       for s in refined16)
