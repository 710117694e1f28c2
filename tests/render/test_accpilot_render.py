"""The 4-sample pilot of `[render] accuracy` on a small image (issue #27 round 6; blender.adaptive._pilot,
core.render.accuracy.pilot_rows at k = 2, PILOT_KS): at 48 x 48 px -- where 16-sample strips
cost more than the 1-sample image and round 5's pilot did not run -- a gentle backscatter scene
(tools/make_heldout_scene.py, seed 154840 drawn with `secrets.randbelow(10**6)` for this file, used by
no table, benchmark or other test) at accuracy 0.2 ends at 1 point sample per pixel with the
strips at 4, its point samples at most twice a 1-sample image's, and the error measured against an
independent reference (the deferred method, exact H, the DEM's own mesh, 64 point samples per pixel,
float64; core.render.pareto over the reference's interior pixels) is within the estimate in every band;
at accuracy 0.002 the pilot stops after its first strip, rendered at 1 and at 4 samples before the
rest of the 1-sample image (its bound cannot meet the budget), and the render refines from 4 samples."""
import sys

import pytest

import bpy  # pinned (requirements/*.txt): a missing bpy fails, never skips

from ssmc_addon.core.files.paths import ROOT_DIR  # noqa: E402
from ssmc_addon.core.render import pareto  # noqa: E402
from tests.render.test_accuracy_render import _reference, render_at_budget  # noqa: E402

sys.path.insert(0, str(ROOT_DIR / "tools"))
from make_heldout_scene import make_scene  # noqa: E402

SPEC = dict(seed=154840, px=48, relief_deg=20.0, sun_elevation_deg=50.0, sun_azimuth_deg=200.0,
            view_zenith_deg=0.0, view_azimuth_deg=200.0, codes=(11, 4))


@pytest.mark.parametrize("budget", [0.2, 0.002])
def test_accpilot_small_image_ends_at_one_sample_within_its_estimate(tmp_path, budget, monkeypatch):
    # the 4-sample strips are off by default (core.render.accuracy.PILOT_KS: they cost more than
    # they save on the held-out benchmark); here they are switched on, as the measurement did
    from ssmc_addon.core.render import accuracy
    monkeypatch.setattr(accuracy, "PILOT_KS", (4, 2))
    scene = make_scene(tmp_path / "s", **SPEC)
    ref, classes, job = _reference(scene)
    img, auto, meta = render_at_budget(scene, tmp_path / "o", budget, job)
    err = pareto.error_stats(img, ref.radiance, job.direct, classes["interior"])
    est = [b["estimate_p99"] for b in auto["estimate"]["per_band"]]
    spp = auto["settings"]["samples_per_pixel"]
    strips = [s for s in auto["steps"] if s["step"] == "pilot strip"]
    print(budget, "measured p99", [f"{v:.3g}" for v in err["p99"]], "estimated", [f"{v:.3g}" for v in est],
          "samples", spp, "strips", len(strips))
    assert all(m <= e for m, e in zip(err["p99"], est)), (err["p99"], est)
    assert max(est) <= budget
    assert auto["steps"][0]["step"] == "pilot" and all(s["samples_per_pixel"] == 4 for s in strips)
    n_px = 48 * 48
    ones = [s for s in auto["steps"] if s["step"] == "pilot"]          # the 1-sample renders
    strip_samples = sum((s["box_px"][1] - s["box_px"][0]) * (s["box_px"][3] - s["box_px"][2]) * 4 for s in strips)
    if budget == 0.2:
        assert len(strips) == 4 and not strips[-1]["pilot_stopped_early"]
        assert set(spp) == {"1", "4"} and spp["4"] == strip_samples // 4
        assert "pilot" in auto["estimate"]["how"]["sampling"]
        assert "p99.1" in auto["estimate"]["how"]["sampling"]          # the reference's tail carried
        # every pixel rendered once at 1 sample (the first strip's rows, then the rows above and below)
        assert sum(s["pixels"] for s in ones) == n_px and len(ones) <= 3
        assert n_px + strip_samples <= 2 * n_px
        assert meta["render"]["samples"] == 1
    else:
        # round 6's order: the first strip at 1 and 4 samples, then stopped -- no 1-sample image
        assert len(strips) == 1 and strips[0]["pilot_stopped_early"]
        assert len(ones) == 1 and ones[0]["box_px"] == strips[0]["box_px"]
        assert "pilot" not in auto["estimate"]["how"]["sampling"]
        assert any(s["step"] == "main" for s in auto["steps"])
