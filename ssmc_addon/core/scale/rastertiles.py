"""Raster tiles of `render --tiles` (issue #30): the raster method (core.render.raster, no Blender) tile
by tile on the Dask cluster of core.scale.scaleout.run_tiled (its `tilers=` hooks: `TILERS`; `run_tiled`
here is that with them, what the command line calls). bpy-free; builds on scaleout, which does not
import it.

A scene whose `[render] method` is "raster" is tiled here instead of in Cycles tile processes:

- the image is the DEM's posts (one pixel per post, the DEM at its own spacing: `target_gsd_m` unset,
  `[camera] gsd_m` unset or the spacing), inside the box of its valid samples, or the posts of
  `[terrain] roi`; the area whose horizons every tile shares is the box of the DEM's valid samples
  (what the untiled raster render meshes: core.terrain.dem.mesh_grid's crop), so a tile's posts
  equal the untiled render's bit for bit;
- the driver computes the area's horizons once (core.render.raster.area_horizons_from_level: the
  search distances from the elevation range and the far fields from the x PYRAMID_FACTOR pyramid
  level), the level gathered during the planner's one scan of the DEM (`scan_with_level`: scaleout.scan_dem's
  row bands; was a second read by windows, `area_by_windows`): it never holds the DEM, only one band of
  rows and the block rows' maxima (1/8 of the posts); the level is the whole grid's bit for bit, so the
  horizons are the untiled render's;
- each tile is one task (`run_raster_tile`) that reads its own DEM and class-map window (its posts,
  the sensor PSF's halo and `area.halo_posts`, clipped at the area's edges), renders it with the
  area's horizons (render_raster(area=, offset=)), applies the noise at the rendered posts' global
  coordinates and writes its own posts as a tile folder (EXR + render.json, committed by rename:
  core.scale.scaleout.commit_tile), which the mosaic reads as it reads a Cycles tile's;
- keys, retries, a killed worker's attempt, progress files and the mosaic are run_tiled's.
"""
from __future__ import annotations

import hashlib
import json
import os
import time
from pathlib import Path

import numpy as np

from ...errors import SSMCInputError

#: AUTO: per axis the fewest tiles (dividing the image) of at most this many posts (the raster
#: method's Dask block size, `[render] raster_block_px`'s default)
RASTER_AUTO_MAX_TILE_PX = 2048
#: version of the raster tile key
KEY_VERSION = "ssmc-raster-tile/1"


def check_scene(sc, info) -> float:
    """What a raster tiled render needs of the scene, else SSMCInputError: an orthographic camera
    (the image is the DEM grid whatever the view: the orthorectified product), a DEM at its own
    spacing (square posts; target_gsd_m unset; [camera] gsd_m unset or the spacing), no [render]
    accuracy. Returns the posts' spacing (m)."""
    from ..render.raster import REL_GRID_TOL
    c, t = sc["camera"], sc["terrain"]
    if c["projection"] != "orthographic":
        raise SSMCInputError("method 'raster' needs an orthographic camera", file=sc.path, entry="[camera]",
                             field="projection")
    if t["target_gsd_m"] is not None:
        raise SSMCInputError("a tiled raster render renders the DEM at its own spacing: leave target_gsd_m unset",
                             file=sc.path, entry="[terrain]", field="target_gsd_m")
    if sc["render"].get("accuracy") is not None:
        raise SSMCInputError("a tiled render does not estimate its error: leave accuracy unset with --tiles",
                             file=sc.path, entry="[render]", field="accuracy")
    dx, dy = (abs(float(v)) for v in info.spacing_m)
    if abs(dx - dy) > REL_GRID_TOL * max(dx, dy):
        raise SSMCInputError(f"a tiled raster render needs square posts; the DEM's are {dx:.6g} x {dy:.6g} m",
                             file=info.path, entry="[terrain]", field="dem")
    gsd = c["gsd_m"]
    if gsd is not None and abs(float(gsd) - dx) > REL_GRID_TOL * dx:
        raise SSMCInputError(f"a tiled raster render's pixel is a DEM post ({dx:.6g} m); [camera] gsd_m is "
                             f"{float(gsd):.6g} m: leave it unset or set it to the spacing", file=sc.path,
                             entry="[camera]", field="gsd_m")
    return dx


def scene_vectors(sc):
    """(to_sun, to_view, sky on) of a loaded scene, as core.render.renderplan.prepare has them."""
    from ..physics.geometry import sun_vector, view_vector
    from ..physics.illumination import scene_illumination
    from ..sensing.sensor import to_bandset
    s, c = sc["sun"], sc["camera"]
    bands = to_bandset(sc["sensor"]["resolved_bands"])
    il = scene_illumination(sc, bands)
    return (sun_vector(s["resolved_azimuth_deg"], s["resolved_elevation_deg"]),
            view_vector(c["view_zenith_deg"], c["view_azimuth_deg"]), bool(np.any(np.asarray(il.sky, float) > 0)))


def area_by_windows(info, to_sun, to_view, *, sky: bool, sun_angle_deg: float, max_samples=None):
    """core.render.raster.AreaHorizons of the box of the DEM's valid samples (`info`: scaleout.DEMInfo),
    its far fields from the pyramid level read by windows of whole pyramid rows (at most
    `max_samples` DEM samples at a time; default scaleout.SCAN_MAX_SAMPLES): never the whole DEM.
    (A second pass over the DEM after scaleout.scan_dem; the planner uses `scan_with_level`'s one.)"""
    from ..terrain.skyview import PYRAMID_FACTOR, pyramid_level_by_rows
    from .scaleout import SCAN_MAX_SAMPLES, _dem_header, read_dem_window
    A0, A1, B0, B1 = info.valid_box
    shape = (A1 - A0, B1 - B0)
    f = PYRAMID_FACTOR
    level = None
    if min(shape) >= 2 * f:
        g = _dem_header(info.path)
        budget = int(max_samples or SCAN_MAX_SAMPLES)

        def rows(r0, r1):
            return read_dem_window(info.path, (A0 + r0, A0 + r1, B0, B1), g, max_samples=budget).elevation_m
        level, _zr = pyramid_level_by_rows(rows, shape, f, max_samples=budget)
    return area_of_level(info, level, to_sun, to_view, sky=sky, sun_angle_deg=sun_angle_deg)


def area_of_level(info, level, to_sun, to_view, *, sky: bool, sun_angle_deg: float):
    """core.render.raster.AreaHorizons of the box of the DEM's valid samples from its x PYRAMID_FACTOR
    pyramid level (`area_by_windows`, `scan_with_level`; None for an area under 2 x factor posts a side)."""
    from ..render.raster import area_horizons_from_level
    from ..terrain.skyview import PYRAMID_FACTOR
    A0, A1, B0, B1 = info.valid_box
    return area_horizons_from_level((A1 - A0, B1 - B0), info.z_range, level, info.spacing_m, to_sun=to_sun,
                                    to_view=to_view, sky=sky, sun_angle_deg=sun_angle_deg, factor=PYRAMID_FACTOR)


class _BlockRowMax:
    """The pyramid level of the box of a DEM's valid samples, gathered during scaleout.scan_dem's one
    pass (its `band` hook), before that box is known: the block rows start at the first row with a
    valid sample (known when its band is read: the rows above hold none); for each block of `factor`
    rows the maximum of every column of the file (finite samples; -inf where none) is kept, 1 / factor
    of the DEM's samples (float64: 1 B per post at factor 8); `level(valid_box)` then takes the box's
    columns in blocks of `factor`. Rows and columns outside the box hold no valid sample, so the level
    is core.terrain.skyview.pyramid_level of the box bit for bit (the maximum is exact)."""

    def __init__(self, factor: int):
        self.f = int(factor)
        self.a0 = None            # the first row with a valid sample (the box's first row)
        self.parts = []           # (first block index, (blocks, nx) maxima) per band, in order

    def add(self, r: int, z) -> None:
        z = np.asarray(z, dtype=np.float64)
        fin = np.isfinite(z)
        if self.a0 is None:
            rows = np.flatnonzero(fin.any(axis=1))
            if not rows.size:
                return
            self.a0 = r + int(rows[0])
        start = max(r, self.a0)
        if start >= r + z.shape[0]:
            return
        zz = np.where(fin, z, -np.inf)[start - r:]
        f = self.f
        lead = (start - self.a0) % f              # rows of the first block before this band
        nb = -(-(lead + zz.shape[0]) // f)
        pad = np.full((nb * f, zz.shape[1]), -np.inf)
        pad[lead:lead + zz.shape[0]] = zz
        m = pad.reshape(nb, f, zz.shape[1]).max(axis=1)
        b0 = (start - self.a0) // f
        if self.parts and self.parts[-1][0] + self.parts[-1][1].shape[0] - 1 == b0:   # a block split by bands
            last = self.parts[-1][1]
            last[-1] = np.maximum(last[-1], m[0])
            m, b0 = m[1:], b0 + 1
        if m.shape[0]:
            self.parts.append((b0, m))

    def level(self, valid_box):
        A0, A1, B0, B1 = valid_box
        if self.a0 != A0:
            raise RuntimeError(f"the pyramid level's first row {self.a0} is not the valid box's {A0}")
        f = self.f
        my, mx = -(-(A1 - A0) // f), -(-(B1 - B0) // f)
        rows = np.concatenate([m for _b, m in self.parts], axis=0)[:my, B0:B1]
        pad = np.full((my, mx * f), -np.inf)
        pad[:, :B1 - B0] = rows
        out = pad.reshape(my, mx, f).max(axis=2)
        out[~np.isfinite(out)] = np.nan
        return out


def scan_with_level(path, *, max_samples=None, progress=None):
    """(scaleout.DEMInfo, the pyramid level of the box of its valid samples or None where that box is
    under 2 x PYRAMID_FACTOR posts a side) from ONE pass over the DEM (scaleout.scan_dem with
    `_BlockRowMax` on its bands; was: the scan, then `area_by_windows` reading the box again).
    Memory: scan_dem's band plus 1 / PYRAMID_FACTOR of the DEM's samples (float64)."""
    from ..terrain.skyview import PYRAMID_FACTOR
    from .scaleout import scan_dem
    acc = _BlockRowMax(PYRAMID_FACTOR)
    info = scan_dem(path, progress=progress, band=acc.add, **({"max_samples": max_samples} if max_samples else {}))
    A0, A1, B0, B1 = info.valid_box
    level = acc.level(info.valid_box) if min(A1 - A0, B1 - B0) >= 2 * PYRAMID_FACTOR else None
    return info, level


def _auto(side: int) -> int:
    ok = [d for d in range(1, side + 1) if side % d == 0 and side // d <= RASTER_AUTO_MAX_TILE_PX]
    return ok[0] if ok else side


def plan_raster_tiles(sc, tiles, *, max_dem_samples=None, progress=None):
    """(core.scale.scaleout.Plan, AreaHorizons) of a raster tiled render (module doc) for --tiles
    `tiles` ("AUTO" or (N, M)). Bad input raises SSMCInputError before anything is written: a grid
    that does not divide the image, a tile window over `max_dem_samples`, a tile over the render
    budget, a scene the raster tiles cannot render (`check_scene`)."""
    from ..files.outputs import RENDER_BUDGET, describe_estimate, estimate_render
    from .scaleout import Plan, Tile, psf_halo_px, roi_box
    t = sc["terrain"]
    if sc.flat:
        raise SSMCInputError("a tiled render needs a DEM (the flat plane is one tile)", file=sc.path,
                             entry="[terrain]", field="dem")
    info, level = scan_with_level(t["dem"], max_samples=max_dem_samples, progress=progress)   # the one read
    gsd = check_scene(sc, info)
    A0, A1, B0, B1 = info.valid_box
    roi = t.get("roi")
    r0, r1, c0, c1 = info.valid_box if roi is None else roi_box(info, roi, file=sc.path)
    r0, r1, c0, c1 = max(r0, A0), min(r1, A1), max(c0, B0), min(c1, B1)   # the image: posts of the area
    W, H = c1 - c0, r1 - r0
    if W < 2 or H < 2:
        raise SSMCInputError(f"the region of interest holds {W} x {H} posts with valid samples: at least 2 x 2 "
                             "are needed", file=sc.path, entry="[terrain]", field="roi")
    if tiles == "AUTO":
        N, M = _auto(W), _auto(H)
    else:
        N, M = tiles
        if W % N or H % M:
            raise SSMCInputError(f"a {N}x{M} grid does not divide the {W} x {H} px image (the DEM's {W} x {H} posts "
                                 "with valid samples) into whole pixels (choose N dividing the width and M the "
                                 "height)", field="--tiles")
    w, h = W // N, H // M
    to_sun, to_view, sky = scene_vectors(sc)           # the area's horizons: after the cheap checks
    area = area_of_level(info, level, to_sun, to_view, sky=sky, sun_angle_deg=sc["sun"]["angle_deg"])
    psf = psf_halo_px(sc)
    halo = area.halo_posts
    r = sc["render"]
    nb = len(sc["sensor"]["resolved_bands"])
    tiles_out = []
    for iy in range(M):
        for ix in range(N):
            col0, row0 = ix * w, iy * h
            rc0, rr0 = max(0, col0 - psf), max(0, row0 - psf)          # rendered: + the PSF's halo, in the image
            rw, rh = min(W, col0 + w + psf) - rc0, min(H, row0 + h + psf) - rr0
            win = (max(A0, r0 + rr0 - halo), min(A1, r0 + rr0 + rh + halo),
                   max(B0, c0 + rc0 - halo), min(B1, c0 + rc0 + rw + halo))      # DEM rows / columns
            n_win = (win[1] - win[0]) * (win[3] - win[2])
            if max_dem_samples and n_win > max_dem_samples:
                raise SSMCInputError(f"tile {ix},{iy}'s DEM window ({win[1] - win[0]} x {win[3] - win[2]} samples "
                                     f"with the halo of {halo} posts) is over the DEM budget of {max_dem_samples:,} "
                                     "samples per process: use more tiles", field="--tiles")
            est = estimate_render(win[3] - win[2], win[1] - win[0], nb, r["samples"], threads=r["threads"],
                                  dn=sc["sensor"]["dn"]["enabled"], method="raster")
            if est["over"] and not r["allow_large"]:
                raise SSMCInputError(f"one tile is over the render size budget ({describe_estimate(est)}; "
                                     f"{RENDER_BUDGET}): use more tiles or --allow-large", field="--tiles")
            kd = {"scene": sc.hash, "method": "raster", "px": [col0, row0, w, h], "image": [W, H],
                  "image_origin": [r0, c0], "render_px": [rc0, rr0, rw, rh], "window": list(win),
                  "area": list(info.valid_box), "halo": halo, "near": area.near_posts, "factor": area.factor,
                  "searches_m": [area.sky_m, area.shadow_m, area.view_m], "v": KEY_VERSION}
            key = "ssmc-tile-" + hashlib.sha256(json.dumps(kd, sort_keys=True).encode()).hexdigest()[:24]
            tiles_out.append(Tile(ix=ix, iy=iy, px=(col0, row0, w, h), centre_m=(
                float(0.5 * (info.x_m[c0 + rc0] + info.x_m[c0 + rc0 + rw - 1])),
                float(0.5 * (info.y_m[r0 + rr0] + info.y_m[r0 + rr0 + rh - 1]))), window=win, key=key,
                render_px=(rc0, rr0, rw, rh)))
    lo = (float(info.x_m[c0]), float(info.y_m[r1 - 1]), float(info.z_range[0]))
    hi = (float(info.x_m[c1 - 1]), float(info.y_m[r0]), float(info.z_range[1]))
    parts = {"near_field_m": area.near_m, "near_field_posts": area.near_posts, "normals_posts": 2,
             "shadow_m": area.shadow_m, "sky_search_m": area.sky_m, "view_search_m": area.view_m,
             "far_field": sorted(area.far), "pyramid_factor": area.factor,
             "formula": "raster: the near field + 2 posts (core.render.raster.halo_posts); beyond the near field "
                        "the whole area's far-field pyramid (computed once by the driver)"}
    plan = Plan(scene_hash=sc.hash, grid=(N, M), image_px=(W, H), tile_px=(w, h), gsd_m=float(gsd),
                centre_m=(0.5 * (lo[0] + hi[0]), 0.5 * (lo[1] + hi[1])), bounds=(lo, hi),
                halo_m=halo * gsd, halo_parts=parts, sky_distance_m=area.sky_m, dem=info, tiles=tiles_out,
                max_dem_samples=max_dem_samples, psf_halo_px=psf, method="raster", image_origin=(r0, c0))
    return plan, area


def raster_tile_spec(plan, tile, scene_path, overrides, tiles_dir) -> dict:
    """The JSON document of one raster tile's task (`run_raster_tile`)."""
    rc0, rr0, rw, rh = tile.render_px
    c0, r0, w, h = tile.px
    a0, _a1, b0, _b1 = tile.window
    A0, _A1, B0, _B1 = plan.dem.valid_box
    R0, C0 = plan.image_origin
    return {"scene": str(Path(scene_path).resolve()), "overrides": overrides or {}, "key": tile.key,
            "name": tile.name, "tiles_dir": str(Path(tiles_dir).resolve()), "window": list(tile.window),
            "max_dem_samples": plan.max_dem_samples,
            "offset": [a0 - A0, b0 - B0],                                     # the window in the area's grid
            "keep": [R0 + rr0 - a0, R0 + rr0 + rh - a0, C0 + rc0 - b0, C0 + rc0 + rw - b0],   # rendered, in the window
            "noise_origin": [rr0, rc0],
            "crop": [r0 - rr0, c0 - rc0, h, w] if (rw, rh) != (w, h) else None}


def run_raster_tile(spec: dict, area) -> dict:
    """The Dask task of one raster tile (module doc; idempotent: a done tile returns at once). Its
    attempt is marked, committed by rename and its outcome recorded as a Cycles tile's
    (core.scale.scaleout.mark_attempt, commit_tile, record_outcome)."""
    import resource

    from .scaleout import commit_tile, mark_attempt, record_outcome, tile_done
    t0 = time.perf_counter()
    if tile_done(spec["tiles_dir"], spec["key"]):
        return {"key": spec["key"], "skipped": True, "seconds": 0.0, "peak_rss_mb": None, "pid": os.getpid()}
    aid = mark_attempt(spec)
    try:
        committed = commit_tile(spec["tiles_dir"], spec["key"], aid, lambda folder: render_raster_tile(spec, area, folder))
    except BaseException:
        record_outcome(spec, aid, "failed")
        raise
    record_outcome(spec, aid, "committed" if committed else "duplicate")
    return {"key": spec["key"], "skipped": False, "seconds": time.perf_counter() - t0, "attempt": aid,
            "committed": committed, "pid": os.getpid(),
            "peak_rss_mb": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0, 1)}


def render_raster_tile(spec: dict, area, folder) -> dict:
    """Render the raster tile `spec` into `folder` (an output run of its own): its DEM window, the
    area's horizons, the noise at global coordinates, its own posts kept; EXR + render.json, no
    preview nor GIS files (the mosaic makes them). Returns the paths."""
    import io

    from ..render.renderplan import prepare
    from ..render.renderrun import render_raster_scene
    from ..render.scene import load_scene
    from .scaleout import read_classmap_window, read_dem_window
    sc = load_scene(spec["scene"], overrides=json.loads(json.dumps(spec.get("overrides") or {})))
    t = sc["terrain"]
    win = tuple(spec["window"])
    dem = read_dem_window(t["dem"], win, max_samples=spec.get("max_dem_samples"))
    cm = read_classmap_window(t["classmap"], win, dem) if t["classmap"] is not None else None
    prep = prepare(sc, dem=dem, classmap=cm)
    log = io.StringIO()
    return render_raster_scene(prep, folder, f"raster: tile {spec['name']} of a tiled render", stream=log,
                               gis=False, preview=False,
                               tile={"area": area, "offset": tuple(spec["offset"]), "keep": tuple(spec["keep"]),
                                     "noise_origin": tuple(spec["noise_origin"]),
                                     "crop": tuple(spec["crop"]) if spec.get("crop") else None})


class RasterTiler:
    """The raster tiles' hooks for core.scale.scaleout.run_tiled(tilers=): a scene whose [render] method
    resolves to "raster" (core.render.rendermethods.choose_method; "auto" keeps the Cycles tiles)."""

    @staticmethod
    def applies(sc) -> bool:
        from ..render.rendermethods import choose_method
        return not sc.flat and choose_method(sc["render"], file=sc.path)[0] == "raster"

    plan = staticmethod(plan_raster_tiles)
    spec = staticmethod(raster_tile_spec)
    task = staticmethod(run_raster_tile)


#: what `render --tiles` passes to core.scale.scaleout.run_tiled(tilers=)
TILERS = (RasterTiler,)


def run_tiled(scene_path, out, tiles, **kw) -> dict:
    """core.scale.scaleout.run_tiled with the raster tiles (TILERS): the `render --tiles` command."""
    from .scaleout import run_tiled as _run
    return _run(scene_path, out, tiles, tilers=TILERS, **kw)


__all__ = ["RasterTiler", "TILERS", "run_tiled", "plan_raster_tiles", "raster_tile_spec", "run_raster_tile", "render_raster_tile", "area_by_windows",
           "area_of_level", "scan_with_level",
           "check_scene", "scene_vectors", "RASTER_AUTO_MAX_TILE_PX", "KEY_VERSION"]
