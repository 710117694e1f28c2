"""The bundled scenes build into Blender with one material per code present."""
from pathlib import Path

import numpy as np

import bpy

from ssmc_addon.core.terrain import dem as D
from ssmc_addon.blender.terrain import build_terrain

ROOT = Path(__file__).resolve().parents[2]


def test_jacksboro_scene_builds_with_library_materials():
    dem = D.read_dem(ROOT / "scenes/jacksboro/dem.tif")
    cm = D.read_classmap(ROOT / "scenes/jacksboro/classmap.tif", dem)
    st = {}
    obj = build_terrain(dem, cm, name="Jacksboro", stats=st)
    codes = sorted(cm.counts())
    assert [m["ssmc_code"] for m in obj.data.materials] == codes
    assert all(m.pass_index == m["ssmc_code"] for m in obj.data.materials)
    assert st["faces"] == 343 * 402
    fc = np.empty(st["faces"], np.int32)
    obj.data.attributes["ssmc_code"].data.foreach_get("value", fc)
    assert set(np.unique(fc)) == set(codes)


def test_jacksboro_decimated_for_a_coarse_camera():
    dem = D.read_dem(ROOT / "scenes/jacksboro/dem.tif")
    cm = D.read_classmap(ROOT / "scenes/jacksboro/classmap.tif", dem)
    obj = build_terrain(dem, cm, target_gsd_m=300.0)
    ky, kx = 3, 4                                       # 92.5 m and 74.6 m samples
    assert len(obj.data.polygons) == (344 // ky - 1) * (403 // kx - 1)
    ps = list(obj["ssmc_pixel_size"])
    assert 270 < ps[0] <= 300 and 270 < ps[1] <= 300


def test_synthetic_scene_normals_on_the_tilted_plane():
    dem = D.read_dem(ROOT / "scenes/synthetic/dem.asc")
    obj = build_terrain(dem, D.read_classmap(ROOT / "scenes/synthetic/classmap.asc", dem),
                        smooth=False)
    n = np.empty(len(obj.data.polygons) * 3, np.float32)
    obj.data.polygon_normals.foreach_get("vector", n)
    n = n.reshape(64 - 1, 96 - 1, 3)
    expect = np.array([0.25, 0.0, 1.0]) / np.sqrt(1.0625)    # faces east, 14.04 deg
    np.testing.assert_allclose(n[:, :18], np.broadcast_to(expect, n[:, :18].shape), atol=1e-3)
