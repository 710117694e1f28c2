"""Issue #30, the tiled Cycles path (core.scale.scaleout + blender.tile_render):

1. Tiled equals untiled bit for bit where the camera's float32 arithmetic used to differ. Each tile
   had its own camera at the tile's centre (the untiled centre shifted by whole pixels), so Cycles'
   float32 ray origins, and hit points, rounded differently from the untiled render's: on the
   mountain benchmark (680 x 680 posts of 100 m) radiance differed in the last bits (3.7e-7
   relative), position by up to 2 mm. Now every tile renders with the whole image's camera and
   resolution and only its region of the frame (a cropped render border,
   blender.scene_setup.set_render_region), so its rays are the untiled render's rays. The scene
   here reproduces the old difference at test size: 64 x 64 posts of 100 m (6.4 km), 150 m of
   relief, 2 x 2 tiles: on main 32-42 radiance pixels per band and 128 position pixels differed.
   Noise off, and noise on with the PSF (its 16 px halo: the rendered region is then larger than
   the tile's pixels and cropped after the noise).
2. A tile writes no preview.png (the mosaic never used it, and it cost the colour-science import
   in every tile process); the mosaic's own preview is the untiled render's, byte for byte; a tile
   process ends without colour-science imported.
3. The render border's edges (apply_render_region): Blender and Cycles take int(fraction x
   resolution), so a fraction set half a pixel past each edge gives the edge exactly, for frames
   up to 16,000 px a side (64,000 at k = 4; Blender caps a side at 65,536) and the supersampled resolutions (k = 1..4)."""
import json
import os
import subprocess
import sys

import numpy as np
import pytest

from ssmc_addon.core.files.outputs import read_exr
from ssmc_addon.core.files.paths import ROOT_DIR
from tests.scaleout_scene import write_scene

import distributed  # noqa: F401  (pinned test dependency: missing fails, never skips)

pytestmark = pytest.mark.slow
N, DX, RELIEF = 64, 100.0, 150.0
NOISE = "[sensor.noise]\nenabled = true\nseed = 7\nsnr = 60.0\nread_noise_e = 3.0\nmtf_nyquist = 0.3\n"


def _scene(folder, noise: bool):
    """Two bumps on 64 x 64 posts of 100 m (relief 150 m: halo 1.69 km, 17 posts, inside a 32-post
    tile), a class map (codes 4 | 5, west | east), sun at 35 deg from azimuth 120, deferred."""
    y, x = np.mgrid[0:N, 0:N].astype(float) * DX
    L = N * DX
    z = 200.0 + RELIEF * (np.exp(-(((x - 0.3 * L) / (0.15 * L)) ** 2 + ((y - 0.45 * L) / (0.1 * L)) ** 2))
                          + 0.6 * np.exp(-(((x - 0.7 * L) / (0.1 * L)) ** 2 + ((y - 0.6 * L) / (0.2 * L)) ** 2)))
    return write_scene(folder, z, np.where(x < 0.5 * L, 4, 5), name="scalemtn-tiles", azimuth_deg=120.0,
                       elevation_deg=35.0, spacing_m=DX, samples=4, tile=(16, 16),
                       extra='method = "deferred"\n' + (NOISE if noise else ""))


def _render(scene, out, *extra):
    p = subprocess.run([sys.executable, "-m", "ssmc_addon", "render", str(scene), "--out", str(out), *extra],
                       capture_output=True, text=True, env=dict(os.environ, PYTHONPATH=str(ROOT_DIR)),
                       timeout=600)
    assert p.returncode == 0, p.stderr
    return p


@pytest.fixture(scope="module", params=[False, True], ids=["noise_off", "noise_on"])
def runs(request, tmp_path_factory):
    d = tmp_path_factory.mktemp("noise" if request.param else "plain")
    scene = _scene(d, request.param)
    _render(scene, d / "full")
    _render(scene, d / "tiled", "--tiles", "2x2", "--local-workers", "2")
    return {"full": d / "full", "tiled": d / "tiled", "noise": request.param}


def test_tiled_equals_untiled_bit_for_bit_in_every_channel(runs):
    a, _h, _m = read_exr(runs["full"] / "radiance.exr")
    b, _h, meta = read_exr(runs["tiled"] / "radiance.exr")
    assert sorted(a) == sorted(b) and "position.X" in a and "radiance.red" in a
    unequal = {k: int((~((a[k] == b[k]) | (np.isnan(a[k]) & np.isnan(b[k])))).sum()) for k in a}
    assert {k: v for k, v in unequal.items() if v} == {}
    plan = meta["tiled"]["plan"]
    assert plan["grid"] == [2, 2] and plan["halo_m"] > 10 * DX            # the halo crosses the seams
    assert plan["psf_halo_px"] == (16 if runs["noise"] else 0)
    # every tile rendered its region of the whole image's frame
    for t in plan["tiles"]:
        tj = json.loads((runs["tiled"] / "tiles" / t["key"] / "render.json").read_text())
        assert tj["geometry"]["frame_px"] == [N, N] and tj["geometry"]["region_px"] == t["rendered_px"]
    assert "frame_px" not in meta["geometry"] and meta["geometry"]["resolution_px"] == [N, N]


def test_tiles_write_no_preview_and_the_mosaic_preview_is_the_untiled_one(runs):
    tiles = runs["tiled"] / "tiles"
    folders = [p for p in tiles.iterdir() if p.is_dir() and p.name.startswith("ssmc-tile-")]
    assert len(folders) == 4
    for f in folders:
        assert not (f / "preview.png").exists() and sorted(p.name for p in f.iterdir()) == [
            "attempt.json", "radiance.exr", "render.json"]
        tj = json.loads((f / "render.json").read_text())
        assert "preview" not in tj["files"] and tj["preview"] is None
    mosaic = json.loads((runs["tiled"] / "render.json").read_text())
    assert mosaic["files"]["preview"] == "preview.png" and mosaic["preview"]["method"]
    assert (runs["tiled"] / "preview.png").read_bytes() == (runs["full"] / "preview.png").read_bytes()


def test_render_border_fractions_truncate_to_the_region_edges():
    import bpy
    from ssmc_addon.blender.scene_setup import REGION_PROP, apply_render_region, set_render_region
    sc = bpy.context.scene
    for W, H, region in ((64, 64, (32, 0, 32, 32)), (680, 680, (170, 340, 170, 170)),
                         (16_000, 6, (5_333, 1, 5_333, 3)), (7, 5, (0, 0, 7, 5))):
        set_render_region(sc, region, (W, H))
        c0, r0, w, h = region
        for k in (1, 2, 3, 4):
            sc.render.resolution_x, sc.render.resolution_y = W * k, H * k
            apply_render_region(sc)
            rs = sc.render
            X, Y = W * k, H * k
            # Blender's disprect (and Cycles' buffer offset): int(border x resolution), y from the bottom
            got = (int(np.float32(rs.border_min_x) * np.float32(X)), int(np.float32(rs.border_max_x) * np.float32(X)),
                   int(np.float32(rs.border_min_y) * np.float32(Y)), int(np.float32(rs.border_max_y) * np.float32(Y)))
            assert got == (c0 * k, (c0 + w) * k, (H - r0 - h) * k, (H - r0) * k), (W, H, region, k)
            assert rs.use_border and rs.use_crop_to_border
    set_render_region(sc, None)
    assert REGION_PROP not in sc and not sc.render.use_border
    with pytest.raises(ValueError):
        set_render_region(sc, (60, 0, 8, 8), (64, 64))


def test_build_frames_the_tile_in_the_whole_image_or_keeps_its_own_camera_past_blenders_largest(tmp_path):
    """blender.render.build for a tile (blender.tile_render.prepare_tile): the whole image's camera
    and resolution with a cropped border around the tile; where the frame at k x k point samples
    (k = 2 at 4 samples) would pass Blender's 65,536 px a side, the tile's own camera at its own
    resolution, no border."""
    import bpy
    from ssmc_addon.blender import render as R
    from ssmc_addon.blender.scene_setup import CAMERA_NAME, MAX_RESOLUTION_PX
    from ssmc_addon.blender.tile_render import prepare_tile
    from ssmc_addon.core.render.scene import load_scene
    from ssmc_addon.core.scale.scaleout import plan_tiles, tile_spec
    scene = _scene(tmp_path / "s", noise=False)
    plan = plan_tiles(load_scene(scene), (2, 2))
    tile = plan.tiles[3]                                  # the south-east tile
    spec = tile_spec(plan, tile, scene, {}, tmp_path / "tiles")
    whole_centre = 0.5 * (np.array(plan.bounds[0]) + np.array(plan.bounds[1]))
    _sc, prep = prepare_tile(spec)
    _ob, info = R.build(prep, bpy.context.scene)
    rs = bpy.context.scene.render
    assert (rs.resolution_x, rs.resolution_y) == (N, N) and rs.use_border and rs.use_crop_to_border
    assert info["resolution_px"] == [N // 2, N // 2] and info["region_px"] == [N // 2, N // 2, N // 2, N // 2]
    loc = bpy.data.objects[CAMERA_NAME].matrix_world.translation
    assert (loc.x, loc.y) == pytest.approx(tuple(whole_centre[:2]), abs=1e-3)     # the untiled camera

    bpy.ops.wm.read_factory_settings(use_empty=True)
    _sc, prep = prepare_tile(spec)
    big = MAX_RESOLUTION_PX // 2 + 1                      # x 2 point samples: over Blender's largest
    prep.camera_frame = dict(prep.camera_frame, resolution=[big, big])
    _ob, info = R.build(prep, bpy.context.scene)
    rs = bpy.context.scene.render
    assert (rs.resolution_x, rs.resolution_y) == (N // 2, N // 2) and not rs.use_border
    assert "region_px" not in info
    tile_centre = 0.5 * (np.array(spec["camera_bounds"][0]) + np.array(spec["camera_bounds"][1]))
    loc = bpy.data.objects[CAMERA_NAME].matrix_world.translation
    assert (loc.x, loc.y) == pytest.approx(tuple(tile_centre[:2]), abs=1e-3)      # the tile's own
    assert abs(tile_centre[0] - whole_centre[0]) > 1000.0


def test_a_tile_process_does_not_import_colour_science(tmp_path):
    """The preview was the only user of colour-science in a tile process (~1.3-1.6 CPU-s of
    imports, matplotlib included): one tile rendered by `python -m ssmc_addon.blender.tile_render
    SPEC` ends without `colour` in sys.modules (it did while tiles made their preview)."""
    from ssmc_addon.core.render.scene import load_scene
    from ssmc_addon.core.scale.scaleout import plan_tiles, tile_spec
    scene = _scene(tmp_path / "s", noise=False)
    plan = plan_tiles(load_scene(scene), (2, 2))
    tiles = tmp_path / "tiles"
    tiles.mkdir()
    spec = dict(tile_spec(plan, plan.tiles[0], scene, {}, tiles), attempt_id="a-1")
    code = ("import runpy, sys\nsys.argv = ['tile_render', sys.argv[1]]\ntry:\n"
            "    runpy.run_module('ssmc_addon.blender.tile_render', run_name='__main__')\nfinally:\n"
            "    print('SSMC_COLOUR_IMPORTED', 'colour' in sys.modules, flush=True)\n")
    p = subprocess.run([sys.executable, "-c", code, json.dumps(spec)], capture_output=True, text=True,
                       env=dict(os.environ, PYTHONPATH=str(ROOT_DIR)), timeout=600)
    assert p.returncode == 0, p.stderr
    assert "SSMC_COLOUR_IMPORTED False" in p.stdout, p.stdout
    assert (tiles / spec["key"] / "radiance.exr").is_file() and not (tiles / spec["key"] / "preview.png").exists()
