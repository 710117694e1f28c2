"""Terrain meshes from `core.terrain.dem` grids: vectorised, georeferenced, one material slot per SSMC code.

`build_terrain(dem, classmap=None, name=..., target_gsd_m=None, progress=None) -> bpy Object`

- Geometry: one vertex per valid DEM sample at (x east, y north, z elevation) in metres (scene
  unit scale 1), one quad per 2 x 2 block of valid samples (nodata makes holes). Faces wind
  counter-clockwise seen from above, so normals point up (+Z) on flat ground and tilt towards the
  downhill side. Data are written with `foreach_set` on `mesh.attributes["position"]`,
  `".edge_verts"`, `".corner_vert"` and `".corner_edge"` (notes section 1: ~2.4x faster than the
  MeshVertex / MeshLoop properties; the edges of a grid are enumerated in numpy instead of
  `mesh.update(calc_edges=True)`, which alone costs more than all the other writes).
- Decimation: `target_gsd_m` coarsens the grid by an integer factor (block mean, `core.terrain.dem.decimate`)
  so a scene builds no more triangles than its camera resolves.
- Materials: face attribute `ssmc_code` (INT, FACE) = the face's SSMC code (`core.terrain.dem.face_codes`:
  the majority of its four corner samples); one material slot per code present, sorted by code,
  holding material `SSMC_<code>` (existing material reused; otherwise filled by
  `blender.materials.ensure_ssmc_material(code, entry)` when the shader layer provides it, else an
  empty material with `mat["ssmc_code"] = code` and `pass_index = code`).
  Without a class map every face gets code 0 and no material.
- Georeference (custom properties on the object): `ssmc_crs` (source CRS), `ssmc_local_crs` (PROJ
  string of the local metric frame), `ssmc_origin` (source-CRS coordinates of local (0, 0)),
  `ssmc_pixel_size` (metres, x and y, after decimation), `ssmc_georef` (JSON with everything:
  source file and SHA-256, projection and its measured error, nodata handling, decimation).
- Errors: everything is validated before any datablock exists; if building still fails, the mesh,
  object and materials created by this call are removed, so nothing half-made stays in the .blend.
"""
from __future__ import annotations

import json
import os
import time

import numpy as np

from ..core.terrain.dem import (DEM, ClassMap, check_code_range, check_codes, code_counts, face_codes,
                                mesh_grid)
from ..errors import SSMCInputError

__all__ = ["build_terrain", "GridTopology", "grid_topology", "material_name", "get_or_create_code_material"]


def material_name(code: int) -> str:
    return f"SSMC_{int(code)}"


def _load_library_or_none():
    from ..core.materials.library import cached_library
    return cached_library()


def get_or_create_code_material(code: int, created: list, lib=None):
    """Material `SSMC_<code>`: existing one, else the shader layer's
    `materials.ensure_ssmc_material(code, entry)` (entry from `lib` when it has the code), else an
    empty material tagged with `["ssmc_code"]` and `pass_index`. New materials go into `created`."""
    import bpy
    name = material_name(code)
    mat = bpy.data.materials.get(name)
    if mat is not None and mat.library is None:
        return mat
    try:
        from .materials import ensure_ssmc_material
    except ImportError:
        ensure_ssmc_material = None
    if ensure_ssmc_material is not None:
        entry = lib.get(int(code)) if (lib is not None and int(code) in lib) else None
        before = set(bpy.data.materials)
        mat = ensure_ssmc_material(int(code), entry)
        created.extend(m for m in bpy.data.materials if m not in before)
    else:
        mat = bpy.data.materials.new(name)
        created.append(mat)
    mat["ssmc_code"] = int(code)
    mat.pass_index = int(code)
    return mat


class GridTopology:
    """Vectorised quad-grid topology over the valid samples of a (ny, nx) grid, made on demand.

    Each array is built only when asked for (and can be dropped right after it is written into
    the mesh), so the peak memory is the mesh plus one array, not the mesh plus all of them.
    Face (r, c) has corners SW (r+1, c), SE (r+1, c+1), NE (r, c+1), NW (r, c): counter-clockwise
    seen from +Z when rows run north -> south, so normals point up. Corner k's edge runs from
    corner k to corner k+1. Edges: first the horizontal ones H(r, c) = (r, c)-(r, c+1), row-major,
    then the vertical ones V(r, c) = (r, c)-(r+1, c); only edges of kept faces.
    """

    def __init__(self, valid: np.ndarray):
        self.shape = ny, nx = valid.shape
        self.full = bool(valid.all())
        if self.full:
            self.face = None
            self.n_vertices = ny * nx
            self.n_faces = (ny - 1) * (nx - 1)
            self.n_h = ny * (nx - 1)
            self.n_edges = self.n_h + (ny - 1) * nx
        else:
            face = valid[:-1, :-1] & valid[:-1, 1:] & valid[1:, :-1] & valid[1:, 1:]
            used = np.zeros((ny, nx), bool)
            for sl in ((slice(None, -1), slice(None, -1)), (slice(None, -1), slice(1, None)),
                       (slice(1, None), slice(None, -1)), (slice(1, None), slice(1, None))):
                used[sl] |= face
            self.face, self.used = face, used
            self.h_used = np.zeros((ny, nx - 1), bool)
            self.h_used[:-1] |= face
            self.h_used[1:] |= face
            self.v_used = np.zeros((ny - 1, nx), bool)
            self.v_used[:, :-1] |= face
            self.v_used[:, 1:] |= face
            self.n_vertices = int(used.sum())
            self.n_faces = int(face.sum())
            self.n_h = int(self.h_used.sum())
            self.n_edges = self.n_h + int(self.v_used.sum())

    @property
    def face_mask(self) -> np.ndarray:
        ny, nx = self.shape
        return np.ones((ny - 1, nx - 1), bool) if self.full else self.face

    # id maps (only with holes; the full grid uses closed forms)
    def _ids(self, mask, offset=0):
        ids = np.cumsum(mask.ravel(), dtype=np.int64).astype(np.int32).reshape(mask.shape)
        ids += offset - 1
        return ids

    def vertex_ids(self) -> np.ndarray:
        """(ny, nx) int32 vertex index of each sample, -1 where dropped."""
        ny, nx = self.shape
        if self.full:
            return np.arange(ny * nx, dtype=np.int32).reshape(ny, nx)
        ids = self._ids(self.used)
        ids[~self.used] = -1
        return ids

    def positions(self, X, Y, z) -> np.ndarray:
        """(n_vertices * 3,) float32 x, y, z of the kept samples (row-major)."""
        pos = np.empty((self.n_vertices, 3), np.float32)
        if self.full:
            pv = pos.reshape(self.shape + (3,))
            pv[..., 0] = X
            pv[..., 1] = Y
            pv[..., 2] = z
        else:
            pos[:, 0] = np.broadcast_to(X, self.shape)[self.used]
            pos[:, 1] = np.broadcast_to(Y, self.shape)[self.used]
            pos[:, 2] = z[self.used]
        return pos.reshape(-1)

    def edge_verts(self) -> np.ndarray:
        ny, nx = self.shape
        ev = np.empty((self.n_edges, 2), np.int32)
        if self.full:
            h = ev[:self.n_h].reshape(ny, nx - 1, 2)
            base = (np.arange(ny, dtype=np.int32) * nx)[:, None] + np.arange(nx - 1, dtype=np.int32)
            h[..., 0] = base
            h[..., 1] = base + 1
            v = ev[self.n_h:].reshape(ny - 1, nx, 2)
            base = (np.arange(ny - 1, dtype=np.int32) * nx)[:, None] + np.arange(nx, dtype=np.int32)
            v[..., 0] = base
            v[..., 1] = base + nx
        else:
            vid = self.vertex_ids()
            ev[:self.n_h, 0] = vid[:, :-1][self.h_used]
            ev[:self.n_h, 1] = vid[:, 1:][self.h_used]
            ev[self.n_h:, 0] = vid[:-1, :][self.v_used]
            ev[self.n_h:, 1] = vid[1:, :][self.v_used]
        return ev.reshape(-1)

    def corner_vert(self) -> np.ndarray:
        ny, nx = self.shape
        cv = np.empty((self.n_faces, 4), np.int32)
        if self.full:
            c4 = cv.reshape(ny - 1, nx - 1, 4)
            nw = (np.arange(ny - 1, dtype=np.int32) * nx)[:, None] + np.arange(nx - 1, dtype=np.int32)
            c4[..., 0] = nw + nx          # SW
            c4[..., 1] = nw + (nx + 1)    # SE
            c4[..., 2] = nw + 1           # NE
            c4[..., 3] = nw               # NW
        else:
            vid, f = self.vertex_ids(), self.face
            cv[:, 0] = vid[1:, :-1][f]
            cv[:, 1] = vid[1:, 1:][f]
            cv[:, 2] = vid[:-1, 1:][f]
            cv[:, 3] = vid[:-1, :-1][f]
        return cv.reshape(-1)

    def corner_edge(self) -> np.ndarray:
        ny, nx = self.shape
        ce = np.empty((self.n_faces, 4), np.int32)
        if self.full:
            c4 = ce.reshape(ny - 1, nx - 1, 4)
            hn = (np.arange(ny - 1, dtype=np.int32) * (nx - 1))[:, None] \
                + np.arange(nx - 1, dtype=np.int32)                     # H(r, c)
            vw = (self.n_h + np.arange(ny - 1, dtype=np.int32) * nx)[:, None] \
                + np.arange(nx - 1, dtype=np.int32)                     # V(r, c)
            c4[..., 0] = hn + (nx - 1)    # SW -> SE: H(r+1, c)
            c4[..., 1] = vw + 1           # SE -> NE: V(r, c+1)
            c4[..., 2] = hn               # NE -> NW: H(r, c)
            c4[..., 3] = vw               # NW -> SW: V(r, c)
        else:
            f = self.face
            hid = self._ids(self.h_used)
            ce[:, 0] = hid[1:, :][f]
            ce[:, 2] = hid[:-1, :][f]
            del hid
            vid_e = self._ids(self.v_used, self.n_h)
            ce[:, 1] = vid_e[:, 1:][f]
            ce[:, 3] = vid_e[:, :-1][f]
        return ce.reshape(-1)

    def loop_start(self) -> np.ndarray:
        return np.arange(0, 4 * self.n_faces, 4, dtype=np.int32)


def grid_topology(valid: np.ndarray):
    """All of `GridTopology(valid)` at once: (vertex_ids, face_mask, edge_verts (ne, 2),
    corner_vert (nf*4,), corner_edge (nf*4,)). For tests and small grids."""
    t = GridTopology(valid)
    return (t.vertex_ids(), t.face_mask, t.edge_verts().reshape(-1, 2), t.corner_vert(),
            t.corner_edge())


def _progress(progress, frac, msg):
    if progress is not None:
        progress(float(frac), msg)


METHODS = ("auto", "nodes", "arrays")
_TMP_PREFIX = ".SSMC_tmp_terrain"


def _gn_mesh(geometry_tree_setup, source_mesh=None, *, preserve=False):
    """Evaluate a throwaway Geometry Nodes modifier and return a real mesh copy of the result.

    `geometry_tree_setup(tree)` fills a new GeometryNodeTree with one geometry input and output.
    The temporary tree, object and (if `source_mesh` is None) empty input mesh are removed again
    whatever happens; the returned mesh shares its arrays with nothing (implicit sharing ends when
    the evaluated object is freed).
    """
    import bpy

    from . import compat
    tree = bpy.data.node_groups.new(_TMP_PREFIX, "GeometryNodeTree")
    own_input = source_mesh is None
    src = bpy.data.meshes.new(_TMP_PREFIX) if own_input else source_mesh
    ob = None
    try:
        compat.new_group_socket(tree, "Geometry", "INPUT", "NodeSocketGeometry")
        compat.new_group_socket(tree, "Geometry", "OUTPUT", "NodeSocketGeometry")
        geometry_tree_setup(tree)
        ob = bpy.data.objects.new(_TMP_PREFIX, src)
        bpy.context.scene.collection.objects.link(ob)
        mod = ob.modifiers.new("SSMC", "NODES")
        mod.node_group = tree
        dg = bpy.context.evaluated_depsgraph_get()
        return bpy.data.meshes.new_from_object(ob.evaluated_get(dg), preserve_all_data_layers=preserve,
                                               depsgraph=dg)
    finally:
        if ob is not None:
            bpy.data.objects.remove(ob)
        if own_input:
            bpy.data.meshes.remove(src)
        bpy.data.node_groups.remove(tree)


def _grid_nodes(ny, nx):
    """A (ny x nx)-vertex quad grid made by Blender's Grid node (C++, multithreaded), in OUR order.

    The Grid node (`create_grid_mesh`) numbers vertex (i, j) as i * verts_y + j and face (i, j)
    as i * (verts_y - 1) + j with corners (i, j), (i+1, j), (i+1, j+1), (i, j+1). Feeding it
    verts_x = ny (i = our row r, north -> south) and verts_y = nx (j = our column c) gives
    row-major vertices and faces, with corners NW, SW, SE, NE: counter-clockwise seen from +Z in
    our frame (x east = c, y north = -r), so the normals point up. Its own positions are
    overwritten by the caller.
    """
    def setup(tree):
        g = tree.nodes.new("GeometryNodeMeshGrid")
        g.inputs["Size X"].default_value = float(ny - 1)
        g.inputs["Size Y"].default_value = float(nx - 1)
        g.inputs["Vertices X"].default_value = int(ny)
        g.inputs["Vertices Y"].default_value = int(nx)
        out = tree.nodes.new("NodeGroupOutput")
        tree.links.new(g.outputs["Mesh"], out.inputs[0])
    return _gn_mesh(setup)


def _delete_faces_nodes(mesh, attr_name):
    """Copy of `mesh` without the faces whose BOOLEAN face attribute `attr_name` is True, nor the
    edges and vertices that only those faces used (Delete Geometry, Face, All); other attributes
    are carried over, in order."""
    def setup(tree):
        gi = tree.nodes.new("NodeGroupInput")
        go = tree.nodes.new("NodeGroupOutput")
        de = tree.nodes.new("GeometryNodeDeleteGeometry")
        de.domain = "FACE"
        de.mode = "ALL"
        na = tree.nodes.new("GeometryNodeInputNamedAttribute")
        na.data_type = "BOOLEAN"
        na.inputs["Name"].default_value = attr_name
        tree.links.new(gi.outputs[0], de.inputs["Geometry"])
        tree.links.new(na.outputs["Attribute"], de.inputs["Selection"])
        tree.links.new(de.outputs[0], go.inputs[0])
    return _gn_mesh(setup, mesh, preserve=True)


def _mesh_nodes(name, dem2, valid, face_valid, fcodes2d, slot2d):
    """Mesh via the Grid node (+ Delete Geometry for holes): positions, ssmc_code; row-major."""
    import bpy
    z = dem2.elevation_m
    ny, nx = z.shape
    holes = not bool(valid.all())
    mesh = _grid_nodes(ny, nx)
    try:
        mesh.name = name
        pos = np.empty((ny, nx, 3), np.float32)
        pos[..., 0] = dem2.x_m
        pos[..., 1] = dem2.y_m
        if holes:
            np.copyto(pos[..., 2], z, where=valid)
            pos[..., 2][~valid] = 0.0          # removed below with their faces
        else:
            pos[..., 2] = z
        mesh.attributes["position"].data.foreach_set("vector", pos.reshape(-1))
        del pos
        code_attr = mesh.attributes.new("ssmc_code", "INT", "FACE")
        if fcodes2d is not None:
            code_attr.data.foreach_set("value", np.ascontiguousarray(fcodes2d, np.int32).reshape(-1))
        slots = None
        if slot2d is not None:
            slots = np.ascontiguousarray(slot2d[face_valid] if holes else slot2d.reshape(-1))
        if holes:
            drop = mesh.attributes.new(_TMP_PREFIX, "BOOLEAN", "FACE")
            drop.data.foreach_set("value", (~face_valid).reshape(-1))
            kept = _delete_faces_nodes(mesh, _TMP_PREFIX)
            bpy.data.meshes.remove(mesh)
            mesh = kept
            mesh.name = name
            mesh.attributes.remove(mesh.attributes[_TMP_PREFIX])
            for a in [a.name for a in mesh.attributes if a.name.startswith(".select")]:
                mesh.attributes.remove(mesh.attributes[a])
        return mesh, slots
    except BaseException:
        if mesh is not None and mesh.users == 0:
            bpy.data.meshes.remove(mesh)
        raise


def _mesh_arrays(name, dem2, valid, face_valid, fcodes2d, slot2d):
    """Mesh written entirely from numpy (GridTopology) with foreach_set; row-major order."""
    import bpy
    topo = GridTopology(valid)
    mesh = bpy.data.meshes.new(name)
    try:
        mesh.vertices.add(topo.n_vertices)
        mesh.edges.add(topo.n_edges)
        mesh.loops.add(4 * topo.n_faces)
        mesh.polygons.add(topo.n_faces)
        mesh.attributes["position"].data.foreach_set(
            "vector", topo.positions(dem2.x_m, dem2.y_m, dem2.elevation_m))
        mesh.attributes[".edge_verts"].data.foreach_set("value", topo.edge_verts())
        mesh.attributes[".corner_vert"].data.foreach_set("value", topo.corner_vert())
        mesh.attributes[".corner_edge"].data.foreach_set("value", topo.corner_edge())
        mesh.polygons.foreach_set("loop_start", topo.loop_start())
        full = topo.full
        code_attr = mesh.attributes.new("ssmc_code", "INT", "FACE")
        if fcodes2d is not None:
            code_attr.data.foreach_set("value", (fcodes2d.ravel() if full else fcodes2d[face_valid])
                                       .astype(np.int32))
        slots = None
        if slot2d is not None:
            slots = np.ascontiguousarray(slot2d.ravel() if full else slot2d[face_valid])
        for a in [a.name for a in mesh.attributes if a.name.startswith(".select")]:
            mesh.attributes.remove(mesh.attributes[a])     # edit-mode selection: not terrain data
        return mesh, slots
    except BaseException:
        bpy.data.meshes.remove(mesh)
        raise


def build_terrain(dem: DEM, classmap=None, name: str = "SSMC Terrain", target_gsd_m=None,
                  progress=None, *, known_codes="library", smooth: bool = True, collection=None,
                  method: str = "auto", stats: dict | None = None):
    """Build a terrain mesh object from `dem` and link it to the current scene (see module doc).

    classmap: a `core.terrain.dem.ClassMap` (from `read_classmap`) or an int array of the DEM's shape.
    target_gsd_m: coarsen to this ground sample distance (metres) or None for full resolution.
    progress: callable(fraction in [0, 1], message) or None.
    known_codes: set of valid SSMC codes, "library" (bundled library if available) or None.
    smooth: smooth shading (vertex normals interpolated) or flat (one normal per face).
    collection: where to link the object (default: the scene's active collection).
    method: "nodes" (topology from Blender's Grid node, holes cut with Delete Geometry,
      positions and attributes written with foreach_set), "arrays" (everything written from
      numpy; `polygons.foreach_set("loop_start")` is a per-element RNA call) or "auto"
      (default: "nodes" for a grid without nodata, "arrays" with holes, where the extra
      Delete Geometry copy makes "nodes" slower and doubles the memory; benchmarks/bench_terrain.py
      measures both). Same mesh either way: vertices and faces in row-major order.
    stats: if a dict, filled with per-stage times in seconds and mesh sizes.
    Returns the new bpy Object; raises SSMCInputError on bad input with nothing left behind.
    """
    import bpy
    t_start = time.perf_counter()
    times = {}

    # ---- validate everything before any datablock is made ---------------------------------
    classmap, lib = _checked_inputs(dem, classmap, name, method, known_codes)
    src = dem.source
    _check_call_args(progress, collection, stats, src)
    if collection is None:
        collection = bpy.context.collection or bpy.context.scene.collection

    # ---- decimate ---------------------------------------------------------------------------
    _progress(progress, 0.02, "decimating" if target_gsd_m else "preparing grid")
    t = time.perf_counter()
    dem2, cm2, k, crop = mesh_grid(dem, target_gsd_m, classmap)   # the one mesh grid (core.terrain.dem)
    times["decimate"] = time.perf_counter() - t
    z = dem2.elevation_m
    ny, nx = z.shape

    # ---- which faces exist -------------------------------------------------------------------
    _progress(progress, 0.08, f"topology of {ny} x {nx} samples")
    t = time.perf_counter()
    valid, face_valid, nf = _face_topology(z, src)
    times["topology"] = time.perf_counter() - t

    # ---- per-face codes ----------------------------------------------------------------------
    t = time.perf_counter()
    fc, slot, present = _face_slots(cm2, face_valid)
    times["codes"] = time.perf_counter() - t

    # ---- Blender datablocks (removed again on any failure) -----------------------------------
    created_mats: list = []
    mesh = obj = None
    try:
        _progress(progress, 0.15, f"writing mesh: {nf} faces")
        t = time.perf_counter()
        if method == "auto":
            method = "nodes" if face_valid is None else "arrays"
        mesh, slots = _mesh_data(name, dem2, valid, face_valid, fc, slot, method)
        del fc, slot
        times["build"] = time.perf_counter() - t

        _progress(progress, 0.75, "normals")
        t = time.perf_counter()
        _shade(mesh, smooth)
        times["normals"] = time.perf_counter() - t

        _progress(progress, 0.85, f"materials for {len(present)} SSMC codes")
        t = time.perf_counter()
        _assign_materials(mesh, present, slots, lib, created_mats)
        del slots
        times["materials"] = time.perf_counter() - t

        obj = bpy.data.objects.new(name, mesh)
        _store_georef(obj, dem2, cm2, k, mesh, nf, present, method)
        t = time.perf_counter()
        collection.objects.link(obj)
        # resync the view layer's bases (the removed temporary objects otherwise linger as None
        # in view_layer.objects until the next depsgraph update)
        bpy.context.view_layer.update()
        times["link"] = time.perf_counter() - t
        _progress(progress, 1.0, "done")
    except BaseException:
        _remove_made(obj, mesh, created_mats)
        raise
    times["total"] = time.perf_counter() - t_start
    if stats is not None:
        stats.update(times)
        stats.update({"vertices": int(len(mesh.vertices)), "faces": int(nf), "decimation": list(k),
                      "shape": [ny, nx], "method": method})
    return obj


def _remove_made(obj, mesh, created_mats):
    """What build_terrain made before a failure (object, mesh, new materials), removed again."""
    import bpy
    if obj is not None:
        bpy.data.objects.remove(obj)
    if mesh is not None:
        bpy.data.meshes.remove(mesh)
    for m in created_mats:
        try:
            bpy.data.materials.remove(m)
        except ReferenceError:
            pass
    bpy.context.view_layer.update()


def _checked_inputs(dem, classmap, name, method, known_codes):
    """Every input of build_terrain checked before any datablock is made (SSMCInputError naming
    the field). -> (the class map as a ClassMap or None, the library if it was loaded for the
    code check, else None)."""
    lib = None
    _check_dem(dem)
    src = dem.source
    if not isinstance(name, str) or not name.strip():
        raise SSMCInputError("object name must be a non-empty string", field="name")
    if method not in METHODS:
        raise SSMCInputError(f"unknown method {method!r} (expected one of {METHODS})",
                             field="method")
    z = dem.elevation_m
    valid0 = np.isfinite(z)
    if not valid0.any():
        raise SSMCInputError("every sample is nodata: nothing to build", file=src,
                             field="elevation")
    if isinstance(classmap, ClassMap):
        _check_classmap_arrays(classmap)
    elif classmap is not None:
        arr = np.asarray(classmap)
        if arr.dtype.kind not in "iu":
            raise SSMCInputError(f"class map must hold integer codes, got {arr.dtype}",
                                 field="classmap")
        if arr.shape == z.shape:         # before the int32 cast, which would wrap big codes
            check_code_range(arr, valid0, file=None)
        classmap = ClassMap(codes=arr.astype(np.int32), valid=np.ones(arr.shape, bool))
    if classmap is not None:
        if classmap.codes.shape != z.shape:
            raise SSMCInputError(f"class map has shape {classmap.codes.shape} but the DEM has "
                                 f"{z.shape}", file=classmap.source, field="shape")
        if (valid0 & ~classmap.valid).any():
            raise SSMCInputError("class map has nodata where the DEM has elevation",
                                 file=classmap.source, field="codes")
        check_code_range(classmap.codes, valid0, file=classmap.source)   # pass_index: 0..32767
        if isinstance(known_codes, str) and known_codes == "library":
            lib = _load_library_or_none()
            known_codes = (set(lib.codes()) or None) if lib is not None else None
        checked = classmap.info.get("checked_codes")
        if known_codes is not None and not (checked is not None
                                            and set(known_codes) >= set(checked)):
            # (read_classmap checked the same codes already when `checked` covers them)
            check_codes(classmap.codes, valid0, set(int(c) for c in known_codes),
                        file=classmap.source)
    return classmap, lib


def _check_dem(dem):
    """`dem` is a core.terrain.dem.DEM whose every field build_terrain reads is what the reader
    makes (SSMCInputError naming the file and field otherwise: a path, an array, a DEM put together
    by hand with a 1 x N grid, text samples, a missing pixel size, ... are refused here, before
    any datablock exists)."""
    if not isinstance(dem, DEM):
        hint = ""
        f = None
        if isinstance(dem, (str, os.PathLike)):
            f = dem
            hint = " (a file name: read it with core.terrain.dem.read_dem first)"
        raise SSMCInputError(f"expected a core.terrain.dem.DEM, got {type(dem).__name__}{hint}",
                             file=f, field="dem")
    src = dem.source
    if src is not None and not isinstance(src, (str, os.PathLike)):
        raise SSMCInputError(f"must be a file name or None, got {type(src).__name__}",
                             field="source")
    z = dem.elevation_m
    if not isinstance(z, np.ndarray):
        raise SSMCInputError(f"must be a numpy array of elevations in metres, got "
                             f"{type(z).__name__}", file=src, field="elevation")
    if z.dtype.kind not in "iuf":
        raise SSMCInputError(f"must hold real numbers (metres), got {z.dtype}", file=src,
                             field="elevation")
    if z.ndim != 2 or z.shape[0] < 2 or z.shape[1] < 2:
        raise SSMCInputError(f"DEM grid of shape {z.shape} is too small (need at least 2 x 2 "
                             "samples)", file=src, field="elevation")
    if np.isinf(z).any():
        raise SSMCInputError(f"{int(np.isinf(z).sum())} samples are +-Inf (not a valid elevation "
                             "or nodata marker; nodata is NaN)", file=src, field="elevation")
    ny, nx = z.shape
    for fld, a, ok in (("x_m", dem.x_m, ((1, nx), (ny, nx))), ("y_m", dem.y_m, ((ny, 1), (ny, nx)))):
        if not isinstance(a, np.ndarray) or a.dtype.kind not in "iuf" or a.shape not in ok:
            what = (f"shape {a.shape}, {a.dtype}" if isinstance(a, np.ndarray)
                    else type(a).__name__)
            raise SSMCInputError(f"must be a numeric array of shape {ok[0]} or {ok[1]} (local "
                                 f"metres of the cell centres), got {what}", file=src, field=fld)
        if not np.isfinite(a).all():
            raise SSMCInputError("holds a non-finite coordinate", file=src, field=fld)
    for fld, v, positive in (("pixel_size_m", dem.pixel_size_m, True), ("origin", dem.origin, False)):
        try:
            pair = [float(t) for t in v]
        except (TypeError, ValueError):
            pair = None
        if pair is None or len(pair) != 2 or not all(np.isfinite(pair)) or \
                (positive and not all(t > 0 for t in pair)):
            raise SSMCInputError(f"must be two finite{' positive' if positive else ''} numbers "
                                 f"({'dx, dy in metres' if positive else 'source-CRS x, y'}), got "
                                 f"{v!r}", file=src, field=fld)
    if not isinstance(dem.crs, str) or not dem.crs.strip():
        raise SSMCInputError(f"must be a CRS name such as 'EPSG:32616' or 'LOCAL', got "
                             f"{dem.crs!r}", file=src, field="crs")
    if not isinstance(dem.georef, dict):
        raise SSMCInputError(f"must be a dict, got {type(dem.georef).__name__}", file=src,
                             field="georef")


def _check_classmap_arrays(cm):
    """A ClassMap's codes and valid mask are integer / bool arrays of one shape."""
    codes, valid = cm.codes, cm.valid
    if not isinstance(codes, np.ndarray) or codes.dtype.kind not in "iu":
        raise SSMCInputError("class map codes must be an integer array, got "
                             f"{getattr(codes, 'dtype', type(codes).__name__)}", file=cm.source,
                             field="codes")
    if not isinstance(valid, np.ndarray) or valid.dtype != bool or valid.shape != codes.shape:
        raise SSMCInputError(f"class map valid mask must be a bool array of the codes' shape "
                             f"{codes.shape}, got {getattr(valid, 'shape', type(valid).__name__)}",
                             file=cm.source, field="valid")


def _check_call_args(progress, collection, stats, src):
    """build_terrain's other arguments (before any datablock: `stats` is filled after the build,
    so a wrong type there would leave the object behind)."""
    import bpy
    if progress is not None and not callable(progress):
        raise SSMCInputError(f"must be callable(fraction, message) or None, got "
                             f"{type(progress).__name__}", file=src, field="progress")
    if collection is not None and not isinstance(collection, bpy.types.Collection):
        raise SSMCInputError(f"must be a bpy Collection or None, got {type(collection).__name__}",
                             file=src, field="collection")
    if stats is not None and not isinstance(stats, dict):
        raise SSMCInputError(f"must be a dict or None, got {type(stats).__name__}", file=src,
                             field="stats")


def _face_topology(z, src):
    """Which faces exist: a face where its 4 corner samples are valid. -> (valid samples,
    face_valid (ny - 1, nx - 1) or None when every face exists, number of faces)."""
    ny, nx = z.shape
    valid = np.isfinite(z)
    if valid.all():
        face_valid = None
        nf = (ny - 1) * (nx - 1)
    else:
        face_valid = valid[:-1, :-1] & valid[:-1, 1:] & valid[1:, :-1] & valid[1:, 1:]
        nf = int(face_valid.sum())
    if nf == 0:
        raise SSMCInputError("no 2 x 2 block of valid samples: the mesh would have no face",
                             file=src, field="elevation")
    return valid, face_valid, nf


def _face_slots(cm2, face_valid):
    """Per face: its SSMC code (majority of the 4 corners, core.terrain.dem.face_codes) and its material
    slot. -> (codes (ny - 1, nx - 1), slots, the codes present in slot order), or None, None and
    no codes without a class map."""
    if cm2 is None:
        return None, None, np.zeros(0, np.int32)
    fc = face_codes(cm2.codes)
    counts = code_counts(fc, face_valid)
    present = np.array(sorted(counts), np.int32)
    lut = np.zeros(int(present[-1]) + 1, np.int32)
    lut[present] = np.arange(present.size, dtype=np.int32)
    return fc, lut[fc], present


def _mesh_data(name, dem2, valid, face_valid, fc, slot, method):
    """The mesh datablock (vertices and faces in row-major order) by `method` ("nodes" or
    "arrays"). -> (mesh, material slot per face)."""
    ny, nx = dem2.elevation_m.shape
    fv = face_valid if face_valid is not None else np.ones((ny - 1, nx - 1), bool)
    build = _mesh_nodes if method == "nodes" else _mesh_arrays
    return build(name, dem2, valid, fv, fc, slot)


def _shade(mesh, smooth):
    """Smooth or flat shading; the normals computed now (they are cached)."""
    mesh.update()
    if smooth:
        mesh.shade_smooth()
    else:
        mesh.shade_flat()
    _ = mesh.polygon_normals[0].vector   # force the (cached) normal computation


def _assign_materials(mesh, present, slots, lib, created_mats):
    """One material slot per SSMC code present (made where missing, listed in created_mats) and
    each face's material_index."""
    mesh.materials.clear()      # the Grid node's mesh comes with one empty slot
    if len(present):
        if lib is None:
            lib = _load_library_or_none()
        for code in present:
            mesh.materials.append(get_or_create_code_material(int(code), created_mats, lib))
        # after the slots exist (changing slots rewrites material_index)
        mat_index = mesh.attributes.get("material_index") or \
            mesh.attributes.new("material_index", "INT", "FACE")
        mat_index.data.foreach_set("value", slots)


def _store_georef(obj, dem2, cm2, k, mesh, nf, present, method):
    """The object's georeference custom properties (CRS, local CRS, origin, pixel size, and
    ssmc_georef: the DEM's georeference with the decimation, mesh sizes, codes and method)."""
    georef = dict(dem2.georef)
    georef.update({"decimation_factor": list(k), "vertices": int(len(mesh.vertices)),
                   "faces": int(nf), "codes_present": [int(c) for c in present],
                   "face_code_rule": "majority of the 4 corner samples (NW, NE, SW, SE)",
                   "axes": "x east, y north, z up, metres", "mesh_method": method})
    if cm2 is not None:
        georef["classmap"] = cm2.info
    obj["ssmc_crs"] = str(dem2.crs)
    obj["ssmc_local_crs"] = str(dem2.local_crs)
    obj["ssmc_origin"] = [float(v) for v in dem2.origin]
    obj["ssmc_pixel_size"] = [float(v) for v in dem2.pixel_size_m]
    obj["ssmc_georef"] = json.dumps(georef, sort_keys=True, default=str)
