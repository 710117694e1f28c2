"""build_terrain: geometry, orientation and normals, materials per code, georeference, decimation,
and bad input that leaves nothing half-made in the .blend."""
import json
import math
import os

import numpy as np
import pytest

import bpy

from ssmc_addon.core import dem as D
from ssmc_addon.blender import terrain as T
from ssmc_addon.errors import SSMCInputError


def _dem_from(z, cell=1.0, tmp_path=None, name="d.tif"):
    p = tmp_path / name
    D.write_geotiff(p, np.asarray(z, np.float32), x_ul=0.0, y_ul=z.shape[0] * cell, sx=cell,
                    sy=cell, epsg=32616, nodata=-9999)
    return D.read_dem(p)


def _counts():
    return (len(bpy.data.meshes), len(bpy.data.objects), len(bpy.data.materials))


def _positions(obj):
    me = obj.data
    pos = np.empty(len(me.vertices) * 3, np.float32)
    me.attributes["position"].data.foreach_get("vector", pos)
    return pos.reshape(-1, 3)


def _face_normals(obj):
    me = obj.data
    n = np.empty(len(me.polygons) * 3, np.float32)
    me.polygon_normals.foreach_get("vector", n)
    return n.reshape(-1, 3)


def test_slope_down_to_the_east_tilts_normals_east(tmp_path):
    # z falls by 0.5 m per metre eastwards: normal = (0.5, 0, 1) / |.|
    ny, nx = 6, 7
    z = 100.0 - 0.5 * np.arange(nx)[None, :] * np.ones((ny, 1))
    obj = T.build_terrain(_dem_from(z, tmp_path=tmp_path), known_codes=None)
    n = _face_normals(obj)
    expect = np.array([0.5, 0.0, 1.0]) / math.sqrt(1.25)
    np.testing.assert_allclose(n, np.broadcast_to(expect, n.shape), atol=1e-6)
    # and the vertex normals of smooth shading agree on this plane
    vn = np.empty(len(obj.data.vertices) * 3, np.float32)
    obj.data.vertex_normals.foreach_get("vector", vn)
    np.testing.assert_allclose(vn.reshape(-1, 3), np.broadcast_to(expect, (ny * nx, 3)), atol=1e-6)


def test_slope_up_to_the_north_tilts_normals_south(tmp_path):
    ny, nx = 5, 4
    z = 2.0 * (ny - 1 - np.arange(ny))[:, None] * np.ones((1, nx))   # row 0 (north) highest
    obj = T.build_terrain(_dem_from(z, cell=2.0, tmp_path=tmp_path), known_codes=None)
    n = _face_normals(obj)
    # dz/dy = +1 (2 m per 2 m cell northwards) -> normal (0, -1, 1)/sqrt 2
    np.testing.assert_allclose(n, np.broadcast_to([0, -1 / math.sqrt(2), 1 / math.sqrt(2)], n.shape),
                               atol=1e-6)


def test_positions_metres_and_georeference(tmp_path):
    z = np.arange(12.0).reshape(3, 4)
    dem = _dem_from(z, cell=10.0, tmp_path=tmp_path)
    obj = T.build_terrain(dem, known_codes=None, name="Tile")
    assert obj.name == "Tile" and obj.name in bpy.context.scene.objects
    pos = _positions(obj)
    X, Y = dem.xy()
    np.testing.assert_allclose(pos[:, 0], X.ravel())
    np.testing.assert_allclose(pos[:, 1], Y.ravel())
    np.testing.assert_allclose(pos[:, 2], z.ravel())
    assert pos[0, 0] == -15.0 and pos[0, 1] == 10.0       # NW sample: west, north
    assert obj["ssmc_crs"] == "EPSG:32616"
    assert list(obj["ssmc_origin"]) == [20.0, 15.0]
    assert list(obj["ssmc_pixel_size"]) == [10.0, 10.0]
    g = json.loads(obj["ssmc_georef"])
    assert g["faces"] == 6 and g["vertices"] == 12 and g["sha256"] == dem.georef["sha256"]
    assert not obj.data.validate(verbose=False)            # False = nothing needed fixing
    assert len(obj.data.edges) == 3 * 3 + 2 * 4


def test_jacksboro_corners_in_blender():
    import matplotlib
    p = os.path.join(matplotlib.get_data_path(), "sample_data", "jacksboro_fault_dem.npz")
    dem = D.read_dem(p)
    obj = T.build_terrain(dem, known_codes=None)
    pos = _positions(obj).reshape(344, 403, 3)
    X, Y = dem.xy()
    for r, c in ((0, 0), (0, -1), (-1, 0), (-1, -1)):
        # float32 positions: |x| < 16 km -> resolution ~1 mm
        assert abs(pos[r, c, 0] - X[r, c]) < 2e-3 and abs(pos[r, c, 1] - Y[r, c]) < 2e-3
        assert pos[r, c, 2] == dem.elevation_m[r, c]
    assert "+proj=tmerc" in obj["ssmc_local_crs"]


def test_holes_from_nodata(tmp_path):
    z = np.ones((5, 5))
    z[2, 2] = np.nan
    obj = T.build_terrain(_dem_from(z, tmp_path=tmp_path), known_codes=None)
    assert len(obj.data.vertices) == 24 and len(obj.data.polygons) == 16 - 4
    assert not obj.data.validate(verbose=False)
    assert np.isfinite(_positions(obj)).all()


def test_codes_materials_and_face_attribute(tmp_path):
    z = np.zeros((4, 5))
    codes = np.array([[3, 3, 7, 7, 7],
                      [3, 3, 7, 7, 7],
                      [3, 3, 3, 7, 7],
                      [3, 3, 3, 7, 7]], np.int32)
    dem = _dem_from(z, tmp_path=tmp_path)
    existing = bpy.data.materials.new("SSMC_7")
    obj = T.build_terrain(dem, codes, known_codes={3, 7})
    me = obj.data
    assert [m.name for m in me.materials] == ["SSMC_3", "SSMC_7"]
    assert me.materials[1] == existing                      # reused, no .001 copy
    assert "SSMC_7.001" not in bpy.data.materials
    assert me.materials[0]["ssmc_code"] == 3 and me.materials[0].pass_index == 3
    fc = np.empty(len(me.polygons), np.int32)
    me.attributes["ssmc_code"].data.foreach_get("value", fc)
    np.testing.assert_array_equal(fc, D.face_codes(codes).ravel())
    mi = np.empty(len(me.polygons), np.int32)
    me.polygons.foreach_get("material_index", mi)
    np.testing.assert_array_equal(np.array([3, 7])[mi], fc)
    attr = me.attributes["ssmc_code"]
    assert attr.domain == "FACE" and attr.data_type == "INT"
    # a second build reuses both materials
    T.build_terrain(dem, codes, known_codes={3, 7})
    assert sorted(m.name for m in bpy.data.materials) == ["SSMC_3", "SSMC_7"]


def test_decimation_to_target_gsd(tmp_path):
    z = np.random.default_rng(0).normal(size=(40, 60))
    st = {}
    obj = T.build_terrain(_dem_from(z, cell=1.0, tmp_path=tmp_path), known_codes=None,
                          target_gsd_m=4.0, stats=st)
    assert st["decimation"] == [4, 4] and len(obj.data.polygons) == 9 * 14
    assert list(obj["ssmc_pixel_size"]) == [4.0, 4.0]
    assert json.loads(obj["ssmc_georef"])["decimation_factor"] == [4, 4]
    for key in ("decimate", "topology", "build", "normals", "materials", "total"):
        assert st[key] >= 0


def test_progress_is_reported(tmp_path):
    calls = []
    T.build_terrain(_dem_from(np.zeros((3, 3)), tmp_path=tmp_path), known_codes=None,
                    progress=lambda f, m: calls.append((f, m)))
    fr = [f for f, _ in calls]
    assert fr == sorted(fr) and fr[-1] == 1.0 and all(isinstance(m, str) for _, m in calls)


@pytest.mark.parametrize("case", ["unknown_code", "wrong_shape", "all_nan", "bad_name",
                                  "fails_mid_build"])
def test_bad_input_leaves_nothing_behind(tmp_path, monkeypatch, case):
    z = np.zeros((4, 4))
    dem = _dem_from(z, tmp_path=tmp_path)
    codes = np.full((4, 4), 1, np.int32)
    kw = dict(known_codes={1, 2})
    if case == "unknown_code":
        codes[0, 0] = 99
    elif case == "wrong_shape":
        codes = np.ones((3, 4), np.int32)
    elif case == "all_nan":
        dem.elevation_m[:] = np.nan
    elif case == "bad_name":
        kw["name"] = ""
    elif case == "fails_mid_build":
        codes[2:, :] = 2
        real = T.get_or_create_code_material
        n = {"k": 0}

        def flaky(code, created, lib=None):
            n["k"] += 1
            if n["k"] == 2:
                raise SSMCInputError("simulated failure on the second material", field="codes")
            return real(code, created, lib)
        monkeypatch.setattr(T, "get_or_create_code_material", flaky)
    before = _counts()
    with pytest.raises(SSMCInputError) as e:
        T.build_terrain(dem, codes, **kw)
    assert _counts() == before, case
    if case == "unknown_code":
        assert "99 (1 px)" in str(e.value)
