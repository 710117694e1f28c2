"""blender.adaptive._hold (issue #27 round 8): the adaptive render's Cycles renders run with Cycles'
persistent data on and the white buffer materials swapped in once, not once per render. The point
samples must be those of renders without it, bit for bit (a sequence of whole-image and bordered
renders at several k, one with an object hidden, as the mesh check and the refinement do), the
materials must be swapped once however many renders, and the scene's settings, materials and sun
must come back on every exit path (a normal end, a failure inside, a render_accuracy that raises).

Scene: tools/make_heldout_scene.py seed 2775 (disjoint from the benchmark's and the other tests'),
12 x 12 px at 1 m GSD on 0.5 m posts."""
import sys
import types

import numpy as np
import pytest

import bpy  # pinned (requirements/*.txt): a missing bpy fails, never skips

from ssmc_addon.blender import adaptive  # noqa: E402
from ssmc_addon.blender import deferred as bdeferred  # noqa: E402
from ssmc_addon.blender import render  # noqa: E402
from ssmc_addon.core.files.paths import ROOT_DIR  # noqa: E402
from ssmc_addon.core.render import renderplan  # noqa: E402
from ssmc_addon.core.render.scene import load_scene  # noqa: E402
from tests.render.test_accuracy_render import own_mesh_scene  # noqa: E402

sys.path.insert(0, str(ROOT_DIR / "tools"))
from make_heldout_scene import make_scene  # noqa: E402

FIELDS = ("normal", "position", "code", "sun", "alpha")
#: (k, box (x0, x1, y0, y1) or None: the whole image, hide the extra object)
SEQUENCE = ((2, None, False), (4, (2, 9, 1, 7), False), (2, None, True), (8, (5, 7, 6, 10), False),
            (4, None, False), (2, (0, 12, 3, 5), True))


def _scene(tmp_path):
    scene = make_scene(tmp_path / "s", seed=2775, px=12, relief_deg=45.0, sun_elevation_deg=30.0,
                       view_zenith_deg=20.0, codes=(11, 903, 10))
    prep, bs, info, job = own_mesh_scene(scene)
    # a second object in front of part of the terrain (as the coarse mesh beside the DEM's own)
    terrain = next(o for o in bs.objects if o.type == "MESH")
    extra = terrain.copy()
    extra.data = terrain.data.copy()
    extra.location.z += 3.0
    bs.collection.objects.link(extra)
    return prep, bs, info, job, terrain, extra


def _state(bs, sun_name):
    sun = bpy.data.objects[sun_name].data
    slots = [(ob.name, i, (m.name if m is not None else None)) for ob in bs.objects if ob.type == "MESH"
             for i, m in enumerate(ob.data.materials)]
    return (bool(bs.render.use_persistent_data), slots, tuple(round(c, 9) for c in sun.color), float(sun.energy),
            sorted(m.name for m in bpy.data.materials))


def _renders(ctx, extra):
    return [ctx.buffers(k, box=box, hide=[extra] if hide else ()) for k, box, hide in SEQUENCE]


@pytest.mark.parametrize("persistent", [False, True])
def test_accspeed_hold_same_point_samples_and_restored(tmp_path, persistent):
    prep, bs, info, job, _terrain, extra = _scene(tmp_path)
    bs.render.use_persistent_data = persistent
    tools = render.adaptive_tools()
    before = _state(bs, job.sun_name)
    assert not any(n.startswith(bdeferred.BUFFER_MATERIAL_PREFIX) for n in before[4])
    # round 7's renders: each swapping the materials itself, the EXR ZIP-compressed (round 8: none)
    assert adaptive._Ctx.EXR_CODEC == "NONE"
    ctx7 = adaptive._Ctx(prep, bs, job, info, 1, "float32", None, tools)
    ctx7.EXR_CODEC = "ZIP"
    plain = _renders(ctx7, extra)
    assert _state(bs, job.sun_name) == before
    made = []
    orig = tools.buffer_materials

    def counting(scene, sun_name):
        cm = orig(scene, sun_name)
        made.append(cm)
        return cm
    tools = types.SimpleNamespace(**{**vars(tools), "buffer_materials": counting})
    with adaptive._hold(bs, tools) as hold:
        assert bs.render.use_persistent_data is True
        held = _renders(adaptive._Ctx(prep, bs, job, info, 1, "float32", None, tools, hold=hold), extra)
        # swapped once for all the renders: every SSMC slot holds a buffer material meanwhile
        assert len(made) == 1
        slots = [m.name for ob in bs.objects if ob.type == "MESH" for m in ob.data.materials if m is not None]
        assert slots and all(n.startswith(bdeferred.BUFFER_MATERIAL_PREFIX) for n in slots)
        hold.release()                 # put back (before a mesh is removed); the next render swaps again
        assert _state(bs, job.sun_name)[1:] == before[1:]
        again = adaptive._Ctx(prep, bs, job, info, 1, "float32", None, tools, hold=hold).buffers(2)
        assert len(made) == 2
    assert _state(bs, job.sun_name) == before
    for a, b in zip(plain, held):
        for f in FIELDS:
            assert np.array_equal(getattr(a, f), getattr(b, f), equal_nan=True), f
    for f in FIELDS:
        assert np.array_equal(getattr(plain[0], f), getattr(again, f), equal_nan=True), f
    # the hidden object changes the image (the comparison above is not of identical renders)
    assert not np.array_equal(plain[0].alpha * plain[0].sun, plain[2].alpha * plain[2].sun)


def test_accspeed_hold_restored_when_a_render_fails(tmp_path):
    prep, bs, info, job, _terrain, extra = _scene(tmp_path)
    before = _state(bs, job.sun_name)
    tools = render.adaptive_tools()
    calls = []

    def failing(scene, k, **kw):
        calls.append(k)
        if len(calls) == 2:
            raise RuntimeError("render failed")
        return bdeferred.render_buffers(scene, k, **kw)
    tools = types.SimpleNamespace(**{**vars(tools), "render_buffers": failing})
    with pytest.raises(RuntimeError, match="render failed"):
        with adaptive._hold(bs, tools) as hold:
            ctx = adaptive._Ctx(prep, bs, job, info, 1, "float32", None, tools, hold=hold)
            ctx.buffers(2)
            ctx.buffers(4, box=(0, 6, 0, 6), hide=[extra])
    assert _state(bs, job.sun_name) == before
    assert extra.hide_render is False


def test_accspeed_render_accuracy_restores_the_scene(tmp_path):
    """render_accuracy on a small scene, and again with a render that fails inside it: the scene's
    persistent-data setting, slots and sun are as before, no buffer material is left."""
    scene = make_scene(tmp_path / "s", seed=2775, px=12, relief_deg=45.0, sun_elevation_deg=30.0,
                       view_zenith_deg=20.0, codes=(11, 903, 10))
    for fail in (False, True):
        bpy.ops.wm.read_factory_settings(use_empty=True)
        bs = bpy.context.scene
        bs.render.use_persistent_data = False
        p = renderplan.prepare(load_scene(scene, overrides={"render": {"accuracy": 0.2}}))
        seen = {}
        orig_build = render.build

        def build(prep_, bs_):             # the scene as built, before the adaptive render's Cycles renders
            out = orig_build(prep_, bs_)
            seen["state"] = _state(bs_, "SSMC Sun")
            return out
        tools = types.SimpleNamespace(**{**vars(render.adaptive_tools()), "build": build})
        if fail:
            def failing(scene_, k, **kw):
                raise RuntimeError("render failed")    # the first (main) render, the materials swapped
            tools = types.SimpleNamespace(**{**vars(tools), "render_buffers": failing})
            with pytest.raises(RuntimeError, match="render failed"):
                adaptive.render_accuracy(p, bs, 0.2, tools)
        else:
            r, _ci = adaptive.render_accuracy(p, bs, 0.2, tools)
            assert np.isfinite(r.radiance).any()
        assert bs.render.use_persistent_data is False
        assert not any(m.name.startswith(bdeferred.BUFFER_MATERIAL_PREFIX) for m in bpy.data.materials)
        # as built, but the persistent-data flag, which render_accuracy turns on before building
        assert _state(bs, "SSMC Sun")[1:] == seen["state"][1:] and seen["state"][0] is True
        slots = [m for ob in bs.objects if ob.type == "MESH" for m in ob.data.materials if m is not None]
        assert slots and all("ssmc_code" in m for m in slots)


@pytest.mark.parametrize("precision", ["float32", "float64"])
def test_accspeed_selected_samples_shaded_alone_bit_for_bit(tmp_path, precision):
    """_Ctx.shade_samples with `only` (a refinement box's selected pixels) shades those samples
    alone: each one's radiance is the whole buffer's shading of it, bit for bit, 0 elsewhere, and the
    sky-view factor the same at the selected samples, NaN elsewhere."""
    prep, bs, info, job, _terrain, _extra = _scene(tmp_path)
    from ssmc_addon.blender.deferred import sky_view_sampler
    sv = sky_view_sampler(prep, info["terrain_gsd_m"])
    assert sv is not None and np.any(np.asarray(job.sky) > 0)
    ctx = adaptive._Ctx(prep, bs, job, info, 1, precision, None, render.adaptive_tools())
    k = 4
    b = ctx.buffers(k, box=(1, 11, 2, 10))
    whole, vd_whole = ctx.shade_samples(b, sv)
    rng = np.random.default_rng(5)
    for frac in (0.05, 0.3, 0.9):
        pix = rng.random((b.alpha.shape[0] // k, b.alpha.shape[1] // k)) < frac
        only = adaptive._expand(pix, k)
        part, vd_part = ctx.shade_samples(b, sv, only=only)
        sel = only & (b.alpha > 0.5)
        assert sel.any() and not sel.all()
        assert part.dtype == whole.dtype and part.shape == whole.shape
        assert np.array_equal(part[sel], whole[sel])
        assert np.all(part[~sel] == 0.0)
        assert np.array_equal(vd_part[sel], vd_whole[sel]) and np.all(np.isnan(vd_part[~sel]))
        # round 7's shading of the same selection: the whole box, code -1 where not selected
        from ssmc_addon.core.render import deferred as cd
        vd7 = np.full(sel.shape, np.nan)
        vd7[sel] = sv[0](b.position[sel])
        b7 = cd.Buffers(normal=b.normal, position=b.position, code=np.where(sel, b.code, -1), sun=b.sun,
                        alpha=np.where(sel, 1.0, 0.0), k=1)
        r7 = cd.shade(b7, job.params, bands=job.bands, direct=job.direct, sky=job.sky, to_sun=job.to_sun,
                      to_view=ctx.to_view, camera_location=ctx.camera_location, h_function="exact",
                      temperature_k=job.temperature_k, sky_view=vd7, threads=1, precision=precision).radiance
        assert np.array_equal(part, r7)
        # the pixel means of the selected pixels, as the refinement takes them
        from ssmc_addon.core.render import accuracy as A
        m_part, s_part = A.pixel_mean_sem(part, k, stratified=True)
        ref = np.where(only[..., None], np.where((b.alpha > 0.5)[..., None], whole, 0.0), 0.0)
        m_ref, s_ref = A.pixel_mean_sem(ref, k, stratified=True)
        assert np.array_equal(m_part[pix], m_ref[pix]) and np.array_equal(s_part[pix], s_ref[pix])
