"""Terrain meshes from `core.dem` grids: vectorised, georeferenced, one material slot per SSMC code.

`build_terrain(dem, classmap=None, name=..., target_gsd_m=None, progress=None) -> bpy Object`

- Geometry: one vertex per valid DEM sample at (x east, y north, z elevation) in metres (scene
  unit scale 1), one quad per 2 x 2 block of valid samples (nodata makes holes). Faces wind
  counter-clockwise seen from above, so normals point up (+Z) on flat ground and tilt towards the
  downhill side. Data are written with `foreach_set` on `mesh.attributes["position"]`,
  `".edge_verts"`, `".corner_vert"` and `".corner_edge"` (notes section 1: ~2.4x faster than the
  MeshVertex / MeshLoop properties; the edges of a grid are enumerated in numpy instead of
  `mesh.update(calc_edges=True)`, which alone costs more than all the other writes).
- Decimation: `target_gsd_m` coarsens the grid by an integer factor (block mean, `core.dem.decimate`)
  so a scene builds no more triangles than its camera resolves.
- Materials: face attribute `ssmc_code` (INT, FACE) = the face's SSMC code (`core.dem.face_codes`:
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
import time

import numpy as np

from ..core.dem import DEM, ClassMap, check_codes, decimate, face_codes
from ..errors import SSMCInputError

__all__ = ["build_terrain", "grid_topology", "material_name", "get_or_create_code_material"]


def material_name(code: int) -> str:
    return f"SSMC_{int(code)}"


def _load_library_or_none():
    try:
        from ..core import library
        return library.load_library()
    except ImportError:
        return None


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


def grid_topology(valid: np.ndarray):
    """Vectorised quad-grid topology over the valid samples of a (ny, nx) grid.

    Returns (vert_ids (ny, nx) int32 with -1 for dropped samples, face_mask (ny-1, nx-1) bool,
    edge_verts (ne, 2) int32, corner_vert (nf*4,) int32, corner_edge (nf*4,) int32).
    Face (r, c) has corners SW (r+1, c), SE (r+1, c+1), NE (r, c+1), NW (r, c): counter-clockwise
    seen from +Z when rows run north -> south. Corner k's edge runs from corner k to corner k+1.
    """
    ny, nx = valid.shape
    full = bool(valid.all())
    if full:
        face = None
        used = None
        vid = np.arange(ny * nx, dtype=np.int32).reshape(ny, nx)
    else:
        face = valid[:-1, :-1] & valid[:-1, 1:] & valid[1:, :-1] & valid[1:, 1:]
        used = np.zeros((ny, nx), bool)
        used[:-1, :-1] |= face
        used[:-1, 1:] |= face
        used[1:, :-1] |= face
        used[1:, 1:] |= face
        vid = np.cumsum(used.ravel(), dtype=np.int64).astype(np.int32).reshape(ny, nx) - 1
        vid[~used] = -1
    # edges: horizontal H(r, c) = (r, c)-(r, c+1); vertical V(r, c) = (r, c)-(r+1, c)
    if full:
        h_used = None
        v_used = None
        nh = ny * (nx - 1)
        nv = (ny - 1) * nx
        hid = np.arange(nh, dtype=np.int32).reshape(ny, nx - 1)
        vid_e = (nh + np.arange(nv, dtype=np.int32)).reshape(ny - 1, nx)
        edge_verts = np.empty((nh + nv, 2), np.int32)
        edge_verts[:nh, 0] = vid[:, :-1].ravel()
        edge_verts[:nh, 1] = vid[:, 1:].ravel()
        edge_verts[nh:, 0] = vid[:-1, :].ravel()
        edge_verts[nh:, 1] = vid[1:, :].ravel()
    else:
        h_used = np.zeros((ny, nx - 1), bool)
        h_used[:-1] |= face
        h_used[1:] |= face
        v_used = np.zeros((ny - 1, nx), bool)
        v_used[:, :-1] |= face
        v_used[:, 1:] |= face
        nh = int(h_used.sum())
        hid = (np.cumsum(h_used.ravel(), dtype=np.int64) - 1).astype(np.int32).reshape(ny, nx - 1)
        vid_e = (nh + np.cumsum(v_used.ravel(), dtype=np.int64) - 1).astype(np.int32) \
            .reshape(ny - 1, nx)
        nv = int(v_used.sum())
        edge_verts = np.empty((nh + nv, 2), np.int32)
        edge_verts[:nh, 0] = vid[:, :-1][h_used]
        edge_verts[:nh, 1] = vid[:, 1:][h_used]
        edge_verts[nh:, 0] = vid[:-1, :][v_used]
        edge_verts[nh:, 1] = vid[1:, :][v_used]
    nf = (ny - 1) * (nx - 1) if full else int(face.sum())
    cv = np.empty((nf, 4), np.int32)
    ce = np.empty((nf, 4), np.int32)
    if full:
        cv[:, 0] = vid[1:, :-1].ravel()
        cv[:, 1] = vid[1:, 1:].ravel()
        cv[:, 2] = vid[:-1, 1:].ravel()
        cv[:, 3] = vid[:-1, :-1].ravel()
        ce[:, 0] = hid[1:, :].ravel()
        ce[:, 1] = vid_e[:, 1:].ravel()
        ce[:, 2] = hid[:-1, :].ravel()
        ce[:, 3] = vid_e[:, :-1].ravel()
    else:
        cv[:, 0] = vid[1:, :-1][face]
        cv[:, 1] = vid[1:, 1:][face]
        cv[:, 2] = vid[:-1, 1:][face]
        cv[:, 3] = vid[:-1, :-1][face]
        ce[:, 0] = hid[1:, :][face]
        ce[:, 1] = vid_e[:, 1:][face]
        ce[:, 2] = hid[:-1, :][face]
        ce[:, 3] = vid_e[:, :-1][face]
    if face is None:
        face = np.ones((ny - 1, nx - 1), bool)
    return vid, face, edge_verts, cv.ravel(), ce.ravel()


def _progress(progress, frac, msg):
    if progress is not None:
        progress(float(frac), msg)


def build_terrain(dem: DEM, classmap=None, name: str = "SSMC Terrain", target_gsd_m=None,
                  progress=None, *, known_codes="library", smooth: bool = True, collection=None,
                  stats: dict | None = None):
    """Build a terrain mesh object from `dem` and link it to the current scene (see module doc).

    classmap: a `core.dem.ClassMap` (from `read_classmap`) or an int array of the DEM's shape.
    target_gsd_m: coarsen to this ground sample distance (metres) or None for full resolution.
    progress: callable(fraction in [0, 1], message) or None.
    known_codes: set of valid SSMC codes, "library" (bundled library if available) or None.
    smooth: smooth shading (vertex normals interpolated) or flat (one normal per face).
    collection: where to link the object (default: the scene's active collection).
    stats: if a dict, filled with per-stage times in seconds and mesh sizes.
    Returns the new bpy Object; raises SSMCInputError on bad input with nothing left behind.
    """
    import bpy
    t_start = time.perf_counter()
    times = {}
    src = dem.source
    lib = None

    # ---- validate everything before any datablock is made ---------------------------------
    if not isinstance(dem, DEM):
        raise SSMCInputError(f"expected a core.dem.DEM, got {type(dem).__name__}", field="dem")
    if not isinstance(name, str) or not name.strip():
        raise SSMCInputError("object name must be a non-empty string", field="name")
    z = dem.elevation_m
    if z.ndim != 2 or z.shape[0] < 2 or z.shape[1] < 2:
        raise SSMCInputError(f"DEM grid of shape {z.shape} is too small", file=src,
                             field="elevation")
    if not np.isfinite(z).any():
        raise SSMCInputError("every sample is nodata: nothing to build", file=src,
                             field="elevation")
    if classmap is not None and not isinstance(classmap, ClassMap):
        arr = np.asarray(classmap)
        if arr.dtype.kind not in "iu":
            raise SSMCInputError(f"class map must hold integer codes, got {arr.dtype}",
                                 field="classmap")
        classmap = ClassMap(codes=arr.astype(np.int32), valid=np.ones(arr.shape, bool))
    if classmap is not None:
        if classmap.codes.shape != z.shape:
            raise SSMCInputError(f"class map has shape {classmap.codes.shape} but the DEM has "
                                 f"{z.shape}", file=classmap.source, field="shape")
        if (dem.valid & ~classmap.valid).any():
            raise SSMCInputError("class map has nodata where the DEM has elevation",
                                 file=classmap.source, field="codes")
        if isinstance(known_codes, str) and known_codes == "library":
            lib = _load_library_or_none()
            known_codes = (set(lib.codes()) or None) if lib is not None else None
        if known_codes is not None:
            check_codes(classmap.codes, dem.valid, set(int(c) for c in known_codes),
                        file=classmap.source)
    if collection is None:
        collection = bpy.context.collection or bpy.context.scene.collection

    # ---- decimate ---------------------------------------------------------------------------
    _progress(progress, 0.02, "decimating" if target_gsd_m else "preparing grid")
    t = time.perf_counter()
    dem2, cm2, k = decimate(dem, target_gsd_m, classmap)
    times["decimate"] = time.perf_counter() - t
    z = dem2.elevation_m
    valid = np.isfinite(z)
    ny, nx = z.shape

    # ---- topology and positions (numpy) ------------------------------------------------------
    _progress(progress, 0.10, f"topology of {ny} x {nx} samples")
    t = time.perf_counter()
    vid, face, edge_verts, corner_vert, corner_edge = grid_topology(valid)
    nf = corner_vert.size // 4
    if nf == 0:
        raise SSMCInputError("no 2 x 2 block of valid samples: the mesh would have no face",
                             file=src, field="elevation")
    X, Y = dem2.xy()
    if valid.all():
        pos = np.empty((ny * nx, 3), np.float32)
        pos[:, 0] = X.ravel()
        pos[:, 1] = Y.ravel()
        pos[:, 2] = z.ravel()
    else:
        keep = vid >= 0
        pos = np.empty((int(keep.sum()), 3), np.float32)
        pos[:, 0] = X[keep]
        pos[:, 1] = Y[keep]
        pos[:, 2] = z[keep]
    times["topology"] = time.perf_counter() - t

    # ---- per-face codes ----------------------------------------------------------------------
    t = time.perf_counter()
    if cm2 is not None:
        fc = face_codes(cm2.codes)
        fcodes = fc.ravel() if face.all() else fc[face]
        present = np.unique(fcodes)
        slot = np.searchsorted(present, fcodes).astype(np.int32)
    else:
        fcodes = None
        present = np.zeros(0, np.int32)
        slot = None
    times["codes"] = time.perf_counter() - t

    # ---- Blender datablocks (removed again on any failure) -----------------------------------
    created_mats: list = []
    mesh = obj = None
    try:
        _progress(progress, 0.30, f"writing mesh: {pos.shape[0]} vertices, {nf} faces")
        t = time.perf_counter()
        mesh = bpy.data.meshes.new(name)
        mesh.vertices.add(pos.shape[0])
        mesh.edges.add(edge_verts.shape[0])
        mesh.loops.add(corner_vert.size)
        mesh.polygons.add(nf)
        mesh.attributes["position"].data.foreach_set("vector", pos.ravel())
        del pos
        mesh.attributes[".edge_verts"].data.foreach_set("value", edge_verts.ravel())
        del edge_verts
        mesh.attributes[".corner_vert"].data.foreach_set("value", corner_vert)
        del corner_vert
        mesh.attributes[".corner_edge"].data.foreach_set("value", corner_edge)
        del corner_edge
        mesh.polygons.foreach_set("loop_start", np.arange(0, 4 * nf, 4, dtype=np.int32))
        times["build"] = time.perf_counter() - t

        _progress(progress, 0.70, "normals")
        t = time.perf_counter()
        mesh.update()
        if smooth:
            mesh.shade_smooth()
        else:
            mesh.shade_flat()
        _ = mesh.polygon_normals[0].vector if nf else None   # force the (cached) normal computation
        times["normals"] = time.perf_counter() - t

        _progress(progress, 0.80, f"materials for {len(present)} SSMC codes")
        t = time.perf_counter()
        if fcodes is not None:
            attr = mesh.attributes.new("ssmc_code", "INT", "FACE")
            attr.data.foreach_set("value", fcodes.astype(np.int32))
            if lib is None and len(present):
                lib = _load_library_or_none()
            for code in present:
                mesh.materials.append(get_or_create_code_material(int(code), created_mats, lib))
            mi = mesh.attributes.get("material_index") or \
                mesh.attributes.new("material_index", "INT", "FACE")
            mi.data.foreach_set("value", slot)
        else:
            attr = mesh.attributes.new("ssmc_code", "INT", "FACE")
            attr.data.foreach_set("value", np.zeros(nf, np.int32))
        times["materials"] = time.perf_counter() - t

        obj = bpy.data.objects.new(name, mesh)
        georef = dict(dem2.georef)
        georef.update({"decimation_factor": list(k), "vertices": int(len(mesh.vertices)),
                       "faces": int(nf), "codes_present": [int(c) for c in present],
                       "face_code_rule": "majority of the 4 corner samples (NW, NE, SW, SE)",
                       "axes": "x east, y north, z up, metres"})
        if cm2 is not None:
            georef["classmap"] = cm2.info
        obj["ssmc_crs"] = str(dem2.crs)
        obj["ssmc_local_crs"] = str(dem2.local_crs)
        obj["ssmc_origin"] = [float(v) for v in dem2.origin]
        obj["ssmc_pixel_size"] = [float(v) for v in dem2.pixel_size_m]
        obj["ssmc_georef"] = json.dumps(georef, sort_keys=True, default=str)
        collection.objects.link(obj)
        _progress(progress, 1.0, "done")
    except BaseException:
        if obj is not None:
            bpy.data.objects.remove(obj)
        if mesh is not None:
            bpy.data.meshes.remove(mesh)
        for m in created_mats:
            try:
                bpy.data.materials.remove(m)
            except ReferenceError:
                pass
        raise
    times["total"] = time.perf_counter() - t_start
    if stats is not None:
        stats.update(times)
        stats.update({"vertices": int(len(mesh.vertices)), "faces": int(nf), "decimation": list(k),
                      "shape": [ny, nx]})
    return obj
