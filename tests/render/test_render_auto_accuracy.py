"""The Lambertian rung (core.render.pareto.lambert_shade through blender.rungs.render_lambert, issue #14) on
the flat calibration plane, where the answer is known: every band is (A/pi) (J mu0 + E_sky) with
A = r_h(mu0) of the entry (core.render.pareto), to float32 (1e-5). The rung is part of the speed / accuracy
chart (bench pareto); `[render] accuracy` no longer picks it from the bounds table (issue #27: the
adaptive render, tests/render/test_accuracy_render.py). The earlier tests of this file rendered the
demo scene the table was calibrated on, so they could not fail where the table is wrong; they
are replaced by the held-out scenes of test_accuracy_render.py."""
import math

import numpy as np
import pytest

import bpy  # pinned (requirements/*.txt): a missing bpy fails, never skips

from ssmc_addon.blender import render, rungs  # noqa: E402
from ssmc_addon.core.render import renderplan
from ssmc_addon.core.render import pareto  # noqa: E402
from ssmc_addon.core.files.paths import SCENES_DIR  # noqa: E402
from ssmc_addon.core.render.scene import load_scene  # noqa: E402


@pytest.mark.parametrize("sky_scale", [0.0, 1.0])
def test_render_lambert_rung_flat_plane_known_answer(sky_scale):
    from ssmc_addon.core.physics.illumination import scene_illumination
    from ssmc_addon.core.materials.library import load_library
    from ssmc_addon.core.sensing.sensor import to_bandset
    scene = SCENES_DIR / "calibration_flat.toml"
    sc = load_scene(scene, overrides={"illumination": {"sky_scale": sky_scale}})
    prep = renderplan.prepare(sc)
    bpy.ops.wm.read_factory_settings(use_empty=True)
    bs = bpy.context.scene
    render.build(prep, bs)
    job = renderplan.job_for(sc.data, prep.bands, prep.illumination, prep.entries, prep.to_sun, prep.params)
    r = rungs.render_lambert(bs, job, samples=1, to_view=prep.to_view)
    assert r.method["method"] == "lambert"
    bands = to_bandset(sc["sensor"]["resolved_bands"])
    il = scene_illumination(sc, bands)
    mu0 = math.cos(math.radians(90.0 - sc["sun"]["resolved_elevation_deg"]))
    a = pareto.lambert_albedo(load_library().get(sc["terrain"]["default_code"]).params(bands), mu0)
    want = a / math.pi * (np.asarray(il.direct) * mu0 + np.asarray(il.sky))
    cov = r.alpha > 0.999
    assert cov.sum() > 0
    for k, b in enumerate(bands):
        rel = np.abs(r.radiance[..., k][cov] / want[k] - 1.0)
        assert rel.max() < 1e-5, f"band {b.name}: {rel.max():.2e}"
