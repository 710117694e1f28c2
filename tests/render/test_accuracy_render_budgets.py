"""`[render] accuracy` at budgets that make the adaptive render refine (issue #27): on seeded
held-out scenes (tools/make_heldout_scene.py, seeds 97, 98, 2792 and 2793 (the last two drawn in round 2): no table, calibration, benchmark or
other test uses them) the error measured against an independent reference render (the deferred
method, exact H, the DEM's own mesh, 64 point samples per pixel, float64; core.render.pareto's metric over
the reference's interior pixels) is within the render's own estimate in every band, the refinement
renders only boxes of flagged pixels, and the estimate is recorded per material; a budget that
cannot be met exits 2 and leaves a folder the user made exactly as it was."""
import json
import os
import subprocess
import sys

import numpy as np
import pytest

import bpy  # pinned (requirements/*.txt): a missing bpy fails, never skips

from ssmc_addon.cli.cmd_render import render_file  # noqa: E402
from ssmc_addon.core.files import outputs  # noqa: E402
from ssmc_addon.core.render import pareto  # noqa: E402
from ssmc_addon.core.files.paths import ROOT_DIR  # noqa: E402
from ssmc_addon.errors import SSMCInputError  # noqa: E402
from tests.render.test_accuracy_render import _reference  # noqa: E402

sys.path.insert(0, str(ROOT_DIR / "tools"))
from make_heldout_scene import make_scene  # noqa: E402

SCENES = {
    "low-sun-glint": dict(seed=97, px=20, relief_deg=40.0, sun_elevation_deg=18.0, view_zenith_deg=30.0,
                          codes=(903, 11, 4)),
    "oblique-mixed": dict(seed=98, px=20, relief_deg=50.0, sun_elevation_deg=35.0, view_zenith_deg=40.0,
                          codes=(10, 902, 12)),
    # seed 2792 drawn after core.render.accuracy.refine_fewest (round 2 of #27): steep relief, nadir, glint
    "steep-new": dict(seed=2792, px=20, relief_deg=55.0, sun_elevation_deg=30.0, view_zenith_deg=0.0,
                      codes=(11, 903, 902)),
    # seed 2793 drawn after the refined pixels' bound took the grid's rate n^-3/4
    # (core.render.accuracy.GRID_RATE): low sun, oblique, glint and backscatter entries
    "lowsun-new": dict(seed=2793, px=20, relief_deg=45.0, sun_elevation_deg=15.0, view_zenith_deg=30.0,
                       codes=(903, 4, 10)),
}
#: scenes where a budget may instead be refused (exit 2 naming `accuracy`, the issue's other allowed
#: outcome): steep-new's glint pixels (903) are refused at 0.01 (estimate 0.019 at 256 samples)
MAY_REFUSE = {"steep-new"}


@pytest.mark.parametrize("name", sorted(SCENES))
def test_estimate_holds_where_the_render_refines(tmp_path, name):
    scene = make_scene(tmp_path / "s", **SCENES[name])
    ref, classes, job = _reference(scene)
    rendered = 0
    for budget in (0.05, 0.01):
        bpy.ops.wm.read_factory_settings(use_empty=True)
        try:
            paths = render_file(scene, tmp_path / f"o{budget}", {"render": {"accuracy": budget}})
        except SSMCInputError as exc:      # a refusal must say why; the other scenes must render
            if name not in MAY_REFUSE:
                pytest.fail(f"{name} {budget}: {exc}")
            assert exc.field == "accuracy" and "cannot be met" in exc.message, exc
            assert not (tmp_path / f"o{budget}").exists() or not any((tmp_path / f"o{budget}").iterdir())
            print(name, budget, "refused:", exc.message[:120])
            continue
        ch, _h, meta = outputs.read_exr(paths["exr"])
        auto = meta["render"]["auto"]
        img = np.stack([ch[f"radiance.{b.name}"] for b in job.bands], axis=-1).astype(float)
        err = pareto.error_stats(img, ref.radiance, job.direct, classes["interior"])
        est = [b["estimate_p99"] for b in auto["estimate"]["per_band"]]
        refine = [s for s in auto["steps"] if s["step"] == "refine"]
        print(name, budget, "measured p99", [f"{v:.3g}" for v in err["p99"]], "estimated", [f"{v:.3g}" for v in est],
              "samples", auto["settings"]["samples_per_pixel"], "renders", len(refine))
        assert refine, "the budget is meant to make the render refine"
        assert all(m <= e for m, e in zip(err["p99"], est)), (name, budget, err["p99"], est)
        assert max(err["p99"]) <= budget and max(est) <= budget
        # every refinement render holds only flagged pixels' box: never more pixels than it renders
        for s in refine:
            x0, x1, y0, y1 = s["box_px"]
            assert 1 <= s["pixels"] <= (x1 - x0) * (y1 - y0)
        # the estimate per material: every interior pixel in exactly one code's count
        by = auto["estimate"]["by_code"]
        assert set(by) == {str(c) for c in SCENES[name]["codes"]}
        assert sum(v["interior_pixels"] for v in by.values()) == auto["estimate"]["interior_pixels"]
        assert json.loads(paths["json"].read_text())["render"]["auto"] == auto
        rendered += 1
    assert rendered >= 1, "every budget refused"


def test_unmeetable_budget_leaves_the_users_folder_as_it_was(tmp_path):
    scene = make_scene(tmp_path / "s", seed=97, px=10, codes=(903, 11))
    scene.write_text(scene.read_text().replace("samples = 4\n", "samples = 4\naccuracy = 0.0005\n"))
    out = tmp_path / "mine"
    out.mkdir()
    (out / "notes.txt").write_text("the user's own file\n")
    p = subprocess.run([sys.executable, "-m", "ssmc_addon", "render", str(scene), "--out", str(out)], cwd=ROOT_DIR,
                       capture_output=True, text=True, timeout=300, env=dict(os.environ, PYTHONNOUSERSITE="1"))
    assert p.returncode == 2, p.stderr[-2000:]
    last = [ln for ln in p.stderr.splitlines() if ln.strip()][-1]
    assert "'accuracy'" in last and "cannot be met" in last, last
    assert sorted(os.listdir(out)) == ["notes.txt"]
    assert (out / "notes.txt").read_text() == "the user's own file\n"
