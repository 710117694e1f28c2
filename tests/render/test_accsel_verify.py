"""`render --verify` against the refined reference (issue #27 round 4; docs/render.md "[render]
accuracy", render.json `render.auto.verify`): the 64-sample reference with the mean of 1024 point
samples (32 x 32) at every pixel whose 64-sample mean's own error may exceed a quarter of the budget
(2.807 x its paired-strata standard error, relative, any band), over the pixels interior by both
grids' classes. The expected measurement is rebuilt here from the whole image's buffers at 64 and
1024 samples, shaded sample by sample by the core (not by blender.adaptive), on a seeded held-out
scene (seed 660069, drawn with secrets.randbelow for this test; low sun, rough relief)."""
import json
import sys
import types

import numpy as np
import pytest
from scipy.special import ndtri

import bpy  # pinned (requirements/*.txt): a missing bpy fails, never skips

from ssmc_addon.blender import deferred as bdeferred  # noqa: E402
from ssmc_addon.cli.cmd_render import render_file  # noqa: E402
from ssmc_addon.core.files import outputs  # noqa: E402
from ssmc_addon.core.files.paths import ROOT_DIR  # noqa: E402
from ssmc_addon.core.render import deferred as cdeferred  # noqa: E402
from ssmc_addon.core.render import pareto  # noqa: E402
from ssmc_addon.core.render.accuracy import paired_strata_sem  # noqa: E402

sys.path.insert(0, str(ROOT_DIR / "tools"))
from make_heldout_scene import make_scene  # noqa: E402
from tests.render.test_accuracy_render import own_mesh_scene  # noqa: E402

SEED = 660069
BUDGET = 0.01


def _per_sample(bs, job, prep, sv, k):
    """(pixel means, relative paired-strata standard errors or None, interior) at k x k samples."""
    buf = bdeferred.render_buffers(bs, k, sun_name=job.sun_name)
    cov = buf.alpha > 0.5
    b1 = cdeferred.Buffers(normal=buf.normal, position=buf.position, code=np.where(cov, buf.code, -1), sun=buf.sun,
                           alpha=np.where(cov, 1.0, 0.0), k=1)
    vd = np.full(cov.shape, np.nan)
    vd[cov] = sv[0](buf.position[cov])
    ps = cdeferred.shade(b1, job.params, bands=job.bands, direct=job.direct, sky=job.sky, to_sun=job.to_sun,
                         to_view=prep.to_view, h_function="exact", temperature_k=job.temperature_k, sky_view=vd,
                         precision="float64").radiance
    ny, nx = cov.shape[0] // k, cov.shape[1] // k
    mean = ps.reshape(ny, k, nx, k, -1).mean(axis=(1, 3))
    floor = pareto.FLOOR_J_OVER_PI * np.asarray(job.direct, float) / np.pi
    rsem = paired_strata_sem(ps, k) / np.maximum(np.abs(mean), floor) if k == 8 else None
    return mean, rsem, pareto.pixel_classes(buf)["interior"]


def refined_reference(scene, budget):
    """The refined reference, independently of the code under test: the DEM's own mesh, the whole
    image at 64 samples, and at 1024 where the 64-sample mean's 99.5 % error may exceed a quarter
    of `budget` -> namespace: ref (h, w, nb), interior mask, job (the band job), need (pixels taken
    at 1024), m64 / i64 (the 64-sample mean and its interior mask)."""
    prep, bs, info, job = own_mesh_scene(scene)
    sv = bdeferred.sky_view_sampler(prep, info.get("terrain_gsd_m"))
    m64, rsem, i64 = _per_sample(bs, job, prep, sv, 8)
    m1024, _r, i1024 = _per_sample(bs, job, prep, sv, 32)
    need = np.any(ndtri(1 - 0.005 / 2) * rsem > budget / 4.0, axis=-1)
    return types.SimpleNamespace(ref=np.where(need[..., None], m1024, m64), interior=i64 & np.where(need, i1024, True),
                                 job=job, need=need, m64=m64, i64=i64)


def test_verify_measures_against_the_refined_reference(tmp_path):
    scene = make_scene(tmp_path / "s", seed=SEED, px=16, relief_deg=35.0, sun_elevation_deg=12.0,
                       view_zenith_deg=20.0, codes=(11, 4, 902))
    bpy.ops.wm.read_factory_settings(use_empty=True)
    paths = render_file(scene, tmp_path / "o", {"render": {"accuracy": BUDGET}}, verify=True)
    ch, _h, meta = outputs.read_exr(paths["exr"])
    v = meta["render"]["auto"]["verify"]
    assert json.loads(paths["json"].read_text())["render"]["auto"]["verify"] == v
    # the reference, independently: the DEM's own mesh, whole image at 64 and 1024 samples
    r = refined_reference(scene, BUDGET)
    ref, interior, job, need, m64, i64 = r.ref, r.interior, r.job, r.need, r.m64, r.i64
    img = np.stack([ch[f"radiance.{b.name}"] for b in job.bands], axis=-1).astype(float)
    win = np.zeros(need.shape, bool)
    for x0, x1, y0, y1 in v["boxes_px"]:
        win[y0:y1, x0:x1] = True
    print("verify", v["measured_p99"], "refined px", v["refined_pixels"], "of", int(win.sum()),
          "need here", int((need & win).sum()))
    assert v["refined_samples_per_pixel"] == 1024 and "1024 (32 x 32)" in v["reference"]
    assert v["refined_pixels"] == int((need & win).sum()) > 0
    assert v["interior_pixels"] == int((interior & win).sum())
    want = pareto.error_stats(img, ref, job.direct, interior & win)["p99"]
    # the render's float32 EXR against its in-memory float64 radiance: 2^-24 relative each
    assert v["measured_p99"] == pytest.approx(want, rel=1e-5, abs=1e-6)
    # and not the 64-sample reference's measurement (what --verify measured before)
    old = pareto.error_stats(img, m64, job.direct, i64 & win)["p99"]
    assert max(abs(a - b) for a, b in zip(old, want)) > 1e-5
