"""build_terrain: geometry, orientation and normals, materials per code, georeference, decimation,
and bad input that leaves nothing half-made in the .blend."""
import json
import math
import os

import numpy as np
import pytest

import bpy

from ssmc_addon.core.terrain import dem as D
from ssmc_addon.core.terrain import rasters
from ssmc_addon.blender import terrain as T
from ssmc_addon.errors import SSMCInputError


def _dem_from(z, cell=1.0, tmp_path=None, name="d.tif"):
    p = tmp_path / name
    rasters.write_geotiff(p, np.asarray(z, np.float32), x_ul=0.0, y_ul=z.shape[0] * cell, sx=cell,
                    sy=cell, epsg=32616, nodata=-9999)
    return D.read_dem(p)


def _counts():
    return (len(bpy.data.meshes), len(bpy.data.objects), len(bpy.data.materials),
            len(bpy.data.node_groups))


def _positions(obj):
    me = obj.data
    pos = np.empty(len(me.vertices) * 3, np.float32)
    me.attributes["position"].data.foreach_get("vector", pos)
    return pos.reshape(-1, 3)


def _grid(values, shape, method):
    """Per-vertex (shape) or per-face (shape - 1) values of a FULL grid as a row-major grid
    (rows north -> south): both methods number vertices and faces row-major."""
    v = np.asarray(values)
    return v.reshape(tuple(shape) + v.shape[1:])


METHODS = pytest.mark.parametrize("method", ["nodes", "arrays"])


def _face_normals(obj):
    me = obj.data
    n = np.empty(len(me.polygons) * 3, np.float32)
    me.polygon_normals.foreach_get("vector", n)
    return n.reshape(-1, 3)


@METHODS
def test_slope_down_to_the_east_tilts_normals_east(tmp_path, method):
    # z falls by 0.5 m per metre eastwards: normal = (0.5, 0, 1) / |.|
    ny, nx = 6, 7
    z = 100.0 - 0.5 * np.arange(nx)[None, :] * np.ones((ny, 1))
    obj = T.build_terrain(_dem_from(z, tmp_path=tmp_path), known_codes=None, method=method)
    n = _face_normals(obj)
    expect = np.array([0.5, 0.0, 1.0]) / math.sqrt(1.25)
    np.testing.assert_allclose(n, np.broadcast_to(expect, n.shape), atol=1e-6)
    # and the vertex normals of smooth shading agree on this plane
    vn = np.empty(len(obj.data.vertices) * 3, np.float32)
    obj.data.vertex_normals.foreach_get("vector", vn)
    np.testing.assert_allclose(vn.reshape(-1, 3), np.broadcast_to(expect, (ny * nx, 3)), atol=1e-6)


@METHODS
def test_slope_up_to_the_north_tilts_normals_south(tmp_path, method):
    ny, nx = 5, 4
    z = 2.0 * (ny - 1 - np.arange(ny))[:, None] * np.ones((1, nx))   # row 0 (north) highest
    obj = T.build_terrain(_dem_from(z, cell=2.0, tmp_path=tmp_path), known_codes=None,
                          method=method)
    n = _face_normals(obj)
    # dz/dy = +1 (2 m per 2 m cell northwards) -> normal (0, -1, 1)/sqrt 2
    np.testing.assert_allclose(n, np.broadcast_to([0, -1 / math.sqrt(2), 1 / math.sqrt(2)], n.shape),
                               atol=1e-6)


@METHODS
def test_positions_metres_and_georeference(tmp_path, method):
    z = np.arange(12.0).reshape(3, 4)
    dem = _dem_from(z, cell=10.0, tmp_path=tmp_path)
    obj = T.build_terrain(dem, known_codes=None, name="Tile", method=method)
    assert obj.name == "Tile" and obj.name in bpy.context.scene.objects
    pos = _grid(_positions(obj), (3, 4), method)
    X, Y = dem.xy()
    np.testing.assert_allclose(pos[..., 0], X)
    np.testing.assert_allclose(pos[..., 1], Y)
    np.testing.assert_allclose(pos[..., 2], z)
    assert pos[0, 0, 0] == -15.0 and pos[0, 0, 1] == 10.0       # NW sample: west, north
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
    pos = _grid(_positions(obj), (344, 403), "nodes")
    X, Y = dem.xy()
    for r, c in ((0, 0), (0, -1), (-1, 0), (-1, -1)):
        # float32 positions: |x| < 16 km -> resolution ~1 mm
        assert abs(pos[r, c, 0] - X[r, c]) < 2e-3 and abs(pos[r, c, 1] - Y[r, c]) < 2e-3
        assert pos[r, c, 2] == dem.elevation_m[r, c]
    assert "+proj=tmerc" in obj["ssmc_local_crs"]


@pytest.mark.parametrize("method", ["auto", "nodes", "arrays"])
def test_no_temporary_datablocks_left(tmp_path, method):
    z = np.ones((6, 6))
    z[1, 1] = np.nan
    obj = T.build_terrain(_dem_from(z, tmp_path=tmp_path), np.ones((6, 6), np.int32),
                          known_codes=None, method=method)
    assert list(bpy.data.objects) == [obj] and list(bpy.data.meshes) == [obj.data]
    assert len(bpy.data.node_groups) == 0
    assert list(bpy.context.view_layer.objects) == [obj]
    assert not [a.name for a in obj.data.attributes if a.name.startswith((".SSMC", ".select"))]


@METHODS
def test_holes_from_nodata(tmp_path, method):
    z = np.ones((5, 5))
    z[2, 2] = np.nan
    obj = T.build_terrain(_dem_from(z, tmp_path=tmp_path), known_codes=None, method=method)
    assert len(obj.data.vertices) == 24 and len(obj.data.polygons) == 16 - 4
    assert len(obj.data.edges) == 40 - 4
    assert not obj.data.validate(verbose=False)
    assert np.isfinite(_positions(obj)).all()


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_both_methods_build_the_same_terrain_with_holes(tmp_path, seed):
    """nodes (Grid node + Delete Geometry) and arrays (numpy topology) give the same set of
    faces (as corner coordinates), codes and edges on a DEM with random nodata."""
    rng = np.random.default_rng(seed)
    ny, nx = 9, 11
    z = rng.normal(size=(ny, nx))
    z[rng.random((ny, nx)) < 0.15] = np.nan
    codes = rng.integers(1, 4, size=(ny, nx)).astype(np.int32)
    dem = _dem_from(z, tmp_path=tmp_path)
    out = {}
    for method in ("nodes", "arrays"):
        obj = T.build_terrain(dem, codes, known_codes=None, method=method, name=method)
        me = obj.data
        pos = _positions(obj)
        cv = np.empty(len(me.loops), np.int32)
        me.attributes[".corner_vert"].data.foreach_get("value", cv)
        fc = np.empty(len(me.polygons), np.int32)
        me.attributes["ssmc_code"].data.foreach_get("value", fc)
        mi = np.empty(len(me.polygons), np.int32)
        me.polygons.foreach_get("material_index", mi)
        mats = np.array([m["ssmc_code"] for m in me.materials])
        assert (mats[mi] == fc).all()
        faces = {}
        for f, code in zip(cv.reshape(-1, 4), fc):
            key = tuple(sorted(tuple(np.round(pos[i, :2], 3)) for i in f))
            faces[key] = code
        out[method] = (faces, len(me.vertices), len(me.edges))
        out[method + "_order"] = (np.round(pos, 4).tolist(), fc.tolist())   # corners may rotate
        assert not me.validate(verbose=False)
    assert out["nodes"] == out["arrays"]
    # and the same numbering: row-major over the kept samples
    assert out["nodes_order"] == out["arrays_order"]


@METHODS
def test_codes_materials_and_face_attribute(tmp_path, method):
    z = np.zeros((4, 5))
    codes = np.array([[3, 3, 7, 7, 7],
                      [3, 3, 7, 7, 7],
                      [3, 3, 3, 7, 7],
                      [3, 3, 3, 7, 7]], np.int32)
    dem = _dem_from(z, tmp_path=tmp_path)
    existing = bpy.data.materials.new("SSMC_7")
    obj = T.build_terrain(dem, codes, known_codes={3, 7}, method=method)
    me = obj.data
    assert [m.name for m in me.materials] == ["SSMC_3", "SSMC_7"]
    assert me.materials[1] == existing                      # reused, no .001 copy
    assert "SSMC_7.001" not in bpy.data.materials
    assert me.materials[0]["ssmc_code"] == 3 and me.materials[0].pass_index == 3
    fc = np.empty(len(me.polygons), np.int32)
    me.attributes["ssmc_code"].data.foreach_get("value", fc)
    np.testing.assert_array_equal(_grid(fc, (3, 4), method), D.face_codes(codes))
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
                                  "fails_mid_build", "fails_in_geometry_nodes", "no_full_block"])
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
    elif case == "no_full_block":
        dem.elevation_m[::2, ::2] = np.nan          # valid samples, but no valid 2 x 2 block
        dem.elevation_m[1::2, 1::2] = np.nan
    elif case == "fails_in_geometry_nodes":
        dem.elevation_m[0, 0] = np.nan               # holes: the Delete Geometry pass runs
        kw["method"] = "nodes"

        def broken(tree):
            raise RuntimeError("simulated failure while building the node tree")
        real_gn = T._gn_mesh
        monkeypatch.setattr(T, "_gn_mesh", lambda setup, src=None, preserve=False:
                            real_gn(broken if src is not None else setup, src, preserve=preserve))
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
    with pytest.raises((SSMCInputError, RuntimeError)) as e:
        T.build_terrain(dem, codes, **kw)
    assert e.type is SSMCInputError or case == "fails_in_geometry_nodes"
    assert _counts() == before, case
    assert None not in list(bpy.context.view_layer.objects)
    if case == "unknown_code":
        assert "99 (1 px)" in str(e.value)


from hypothesis import given, settings, strategies as st  # noqa: E402


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 10 ** 6), ny=st.integers(2, 9), nx=st.integers(2, 9),
       p_hole=st.sampled_from([0.0, 0.1, 0.4]))
def test_topology_invariants(seed, ny, nx, p_hole):
    """Closed-form (full grid) and masked (holes) topologies: every corner's edge joins that corner
    to the next, edges are unique and exactly the sides of the kept faces, and Blender accepts it."""
    valid = np.random.default_rng(seed).random((ny, nx)) >= p_hole
    topo = T.GridTopology(valid)
    if topo.n_faces == 0:
        return
    ev = topo.edge_verts().reshape(-1, 2)
    cv = topo.corner_vert().reshape(-1, 4)
    ce = topo.corner_edge().reshape(-1, 4)
    assert ev.shape[0] == topo.n_edges and cv.shape[0] == topo.n_faces
    for k in range(4):
        a, b = cv[:, k], cv[:, (k + 1) % 4]
        e = ev[ce[:, k]]
        assert (np.sort(e, axis=1) == np.sort(np.stack([a, b], 1), axis=1)).all()
    sides = {tuple(sorted((int(f[k]), int(f[(k + 1) % 4])))) for f in cv for k in range(4)}
    assert sides == {tuple(sorted(map(int, e))) for e in ev} and len(sides) == len(ev)
    vid = topo.vertex_ids()
    assert (vid >= 0).sum() == topo.n_vertices == len(np.unique(cv))
    me = bpy.data.meshes.new("topo")
    try:
        me.vertices.add(topo.n_vertices)
        me.edges.add(topo.n_edges)
        me.loops.add(4 * topo.n_faces)
        me.polygons.add(topo.n_faces)
        z = np.zeros((ny, nx))
        X = np.arange(nx, dtype=float)[None, :]
        Y = -np.arange(ny, dtype=float)[:, None]
        me.attributes["position"].data.foreach_set("vector", topo.positions(X, Y, z))
        me.attributes[".edge_verts"].data.foreach_set("value", ev.ravel())
        me.attributes[".corner_vert"].data.foreach_set("value", cv.ravel())
        me.attributes[".corner_edge"].data.foreach_set("value", ce.ravel())
        me.polygons.foreach_set("loop_start", topo.loop_start())
        me.update()
        assert not me.validate(verbose=False)
        n = np.empty(topo.n_faces * 3, np.float32)
        me.polygon_normals.foreach_get("vector", n)
        assert (n.reshape(-1, 3)[:, 2] > 0.999).all()          # counter-clockwise: up
    finally:
        bpy.data.meshes.remove(me)


def test_nodata_border_is_cropped_and_meshed_as_a_full_grid(tmp_path):
    z = np.full((10, 12), np.nan)
    z[2:8, 3:10] = np.arange(42.0).reshape(6, 7)
    dem = _dem_from(z, tmp_path=tmp_path)
    st = {}
    obj = T.build_terrain(dem, known_codes=None, stats=st)
    assert st["method"] == "nodes" and st["faces"] == 5 * 6 and st["vertices"] == 42
    assert json.loads(obj["ssmc_georef"])["cropped_to_valid"] == [2, 8, 3, 10]
    pos = _positions(obj).reshape(6, 7, 3)
    X, Y = dem.xy()
    np.testing.assert_allclose(pos[..., 0], X[2:8, 3:10])       # same local frame as the tile
    np.testing.assert_allclose(pos[..., 1], Y[2:8, 3:10])
    assert list(obj["ssmc_origin"]) == list(dem.origin)


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 10 ** 6), ny=st.integers(2, 12), nx=st.integers(2, 12),
       relief=st.sampled_from([0.0, 1.0, 1e3]), p_nan=st.sampled_from([0.0, 0.05, 0.3]))
def test_build_property_finite_unit_normals(tmp_path_factory, seed, ny, nx, relief, p_nan):
    """Any DEM with at least one valid 2 x 2 block builds a mesh with finite positions and unit,
    upward (z > 0) face normals; nothing else."""
    rng = np.random.default_rng(seed)
    z = rng.normal(size=(ny, nx)) * relief
    z[rng.random((ny, nx)) < p_nan] = np.nan
    d = tmp_path_factory.mktemp("prop")
    dem = _dem_from(z, cell=1.0, tmp_path=d)
    fv = np.isfinite(z[:-1, :-1]) & np.isfinite(z[1:, :-1]) & np.isfinite(z[:-1, 1:]) \
        & np.isfinite(z[1:, 1:])
    if not fv.any():
        with pytest.raises(SSMCInputError):
            T.build_terrain(dem, known_codes=None)
        return
    obj = T.build_terrain(dem, known_codes=None)
    try:
        pos = _positions(obj)
        n = _face_normals(obj)
        assert np.isfinite(pos).all() and np.isfinite(n).all()
        assert len(obj.data.polygons) == int(fv.sum())
        np.testing.assert_allclose(np.linalg.norm(n, axis=1), 1.0, atol=1e-5)
        assert (n[:, 2] > 0).all()          # a height field never faces down
    finally:
        me = obj.data
        bpy.data.objects.remove(obj)
        bpy.data.meshes.remove(me)
