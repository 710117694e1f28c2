"""A scene file built in Blender the way a render builds it, for the render tests that then call the
render methods themselves (tests/render/test_render_deferred.py, test_raster_vs_deferred.py,
test_realtime_rung.py, test_shader_sky_terrain.py)."""
from __future__ import annotations

import bpy

from ssmc_addon.blender import render
from ssmc_addon.core.render import renderplan
from ssmc_addon.core.render.scene import load_scene


def build_scene(scene, overrides=None):
    """The scene file `scene` loaded with `overrides`, prepared (core.render.renderplan.prepare), built
    into an empty Blender scene (factory settings; blender.render.build) and its band job
    (renderplan.job_for). Returns (scene, prep, Blender scene, terrain object, build info, job)."""
    sc = load_scene(scene, overrides=overrides)
    prep = renderplan.prepare(sc)
    bpy.ops.wm.read_factory_settings(use_empty=True)
    bs = bpy.context.scene
    ob, info = render.build(prep, bs)
    job = renderplan.job_for(sc.data, prep.bands, prep.illumination, prep.entries, prep.to_sun, prep.params)
    return sc, prep, bs, ob, info, job
