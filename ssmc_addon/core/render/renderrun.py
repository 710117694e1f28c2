"""The `render` command's bpy-free stages (issue #26 item 1: the render plan wholly in the core).

`finish(out_dir, rendered, ...)`: what every render does with the radiance the Blender layer (or
core.render.raster) produced: the atmosphere (L = T L_ground + L_path), the sensor noise (core.sensing.noise),
a tile's crop, the geometry layers, DN (paper Eq. 4.1-2), the preview, the metadata
(`metadata`, `versions`: render.json and the EXR header) and the atomic publication
(core.files.outputs.write_outputs). `raster_choice(prep)` / `render_raster_scene(prep, out_dir, why)`:
the raster method's decision and its whole render (core.render.raster; no Blender process, bpy never
imported). The Blender layer (blender.render) builds the scene, renders the buffers or passes and
calls `finish`.
"""
from __future__ import annotations

import contextlib
import math
import sys
import time

import numpy as np

from ...errors import SSMCInputError
from .renderplan import RADIANCE_UNIT, BandRender, Prepared, library_provenance, library_version
from .rendermethods import DEFAULT_METHOD, VIEW_DECIDES, choose_method, sky_view_of
from .scene import scene_block


def versions(blender_version: str | None = None) -> dict:
    """Versions for render.json. `blender_version`: bpy.app.version_string of the Blender that
    rendered (the Blender layer passes it: blender.render.blender_version()); None for the raster
    method, which never imports bpy."""
    from ... import __version__
    v = {"ssmc_addon": __version__, "blender": blender_version,
         "numpy": np.__version__, "python": sys.version.split()[0]}
    # the versions from the distributions' metadata, not by importing the packages: `import colour`
    # costs ~1.3-1.6 CPU-s (it imports matplotlib) and only the preview (core.files.outputs.preview_srgb)
    # needs it; `import dask` ~0.3 s, needed only by a render in Dask blocks; OpenEXR only by the EXR
    from importlib.metadata import PackageNotFoundError, version
    for key, dist in (("dask", "dask"), ("openexr", "OpenEXR"), ("colour_science", "colour-science")):
        try:
            v[key] = version(dist)
        except PackageNotFoundError:
            pass
    return v


def metadata(cfg: dict, block: dict, bands, il, entries, to_sun, cam_info: dict, rendered: BandRender, *,
             atmosphere, dn_cfg, preview_how, blender_version=None) -> dict:
    """The render.json / EXR-header document. `cfg` is a resolved scene dict (core.render.scene layout),
    `block` the "scene" block (name, file, hash, ...), `blender_version` as `versions`."""
    import datetime as dt
    s = cfg["sun"]
    out = []
    for k, b in enumerate(bands):
        out.append({"name": b.name, "center_um": float(b.center_um), "fwhm_um": float(b.fwhm_um),
                    "response": "tabulated" if b.is_tabulated else "gaussian",
                    "channel": f"radiance.{b.name}", "unit": RADIANCE_UNIT,
                    "direct_w_m2_um": float(il.direct[k]), "sky_w_m2_um": float(il.sky[k]),
                    "transmittance": float(atmosphere["transmittance"][k]),
                    "path_radiance_w_m2_sr_um": float(atmosphere["path_radiance"][k])})
    r = cfg["render"]
    lib = library_provenance(entries)
    return {
        "format": "ssmc-render/1",
        "created_utc": dt.datetime.now(dt.timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ"),
        "scene": block,
        "bands": out,
        "units": {"radiance": RADIANCE_UNIT, "irradiance": "W m^-2 um^-1", "angles": "deg",
                  "wavelength": "um", "elevation": "m"},
        "quantity": "at-sensor spectral radiance L = T L_ground + L_path, band-averaged; L_ground = "
                    "J r (paper Eq. 2, direct sun) + the materials' sky and thermal terms",
        "geometry": {"sun_azimuth_deg": s["resolved_azimuth_deg"], "sun_elevation_deg": s["resolved_elevation_deg"],
                     "sun_zenith_deg": 90.0 - s["resolved_elevation_deg"], "sun_from": s["resolved_by"],
                     "to_sun_world": [float(x) for x in to_sun], "frame": "+X east, +Y north, +Z up, m",
                     "azimuth_convention": "clockwise from north", **cam_info},
        "illumination": il.to_dict(),
        "atmosphere": {"transmittance": atmosphere["transmittance"], "path_radiance_w_m2_sr_um":
                       atmosphere["path_radiance"], "model": "L_sensor = T L_ground + L_path"},
        "render": {"engine": "CYCLES", "device": "CPU", "samples": r["samples"], "seed": r["seed"],
                   "max_bounces": r["max_bounces"], "shader_method": r["shader_method"],
                   "sky_view": sky_view_of(r),
                   "h_function": r["h_function"], "prune_tolerance": r["prune_tolerance"],
                   "threads": r["threads"], **rendered.method, "passes": rendered.passes},
        "library": lib,
        "dn": dn_cfg,
        "preview": (None if preview_how is None else
                    {"method": preview_how, "exposure_ev": cfg["output"]["preview_exposure_ev"]}),
        "versions": {**versions(blender_version),
                     "library_entries_sha256": library_version(lib)},
    }


def _crop_render(rendered: BandRender, radiance, crop, cam_info):
    """The rendered image's rows r0:r0+h, columns c0:c0+w (a tile's own pixels without its PSF halo)."""
    r0, c0, h, w = (int(v) for v in crop)
    sl = (slice(r0, r0 + h), slice(c0, c0 + w))
    for name in ("radiance", "alpha", "normal", "position", "code"):
        setattr(rendered, name, getattr(rendered, name)[sl])
    rendered.layers = {k: v[sl] for k, v in (getattr(rendered, "layers", None) or {}).items()}
    cam_info = dict(cam_info, resolution_px=[w, h], rendered_px=list(cam_info.get("resolution_px", [])),
                    kept_window_px=[r0, c0, h, w])
    return rendered, radiance[sl], cam_info


def finish(out_dir, rendered: BandRender, cfg: dict, block: dict, bands, il, entries, to_sun, to_view,
           cam_info: dict, run=None, *, dem=None, gis: bool = True, noise_origin=(0, 0), crop=None,
           blender_version=None, preview: bool = True) -> dict:
    """Atmosphere, geometry layers, DN, preview, metadata; publish the files. Returns the paths.
    `run`: the caller's `core.files.atomic.OutputRun` (holding out_dir's lock), else one is taken here.
    gis: also the GIS outputs (core.files.outputs.write_gis: COG in the DEM's CRS for an orthographic
    view of `dem`, ENVI cube, STAC Item); a tile of a tiled render passes False (the mosaic has them).
    A tile (core.scale.scaleout): `noise_origin` = (row, column) of this image's first pixel in the whole
    image (the noise's global pixel coordinates); `crop` = (row0, col0, height, width) kept after
    the noise (the rest was rendered for the PSF's halo). `blender_version`: as `versions`.
    preview: False makes no preview.png (a tile: the mosaic makes its own; nor is colour-science,
    which only the preview needs, imported: ~1.3-1.6 CPU-s per process)."""
    from ..files import outputs
    nb = len(bands)
    atm = cfg["atmosphere"]
    T = atm["transmittance"] if atm["transmittance"] is not None else [1.0] * nb
    Lp = atm["path_radiance_w_m2_sr_um"] if atm["path_radiance_w_m2_sr_um"] is not None else [0.0] * nb
    radiance = outputs.at_sensor(rendered.radiance, T, Lp)
    from ..sensing import noise
    noise_model = noise.model_for(cfg["sensor"].get("noise"), bands, il.direct, dn=cfg["sensor"]["dn"])
    if noise_model["enabled"]:             # core.sensing.noise: PSF, shot, read noise, quantisation (seeded)
        radiance = noise.apply(radiance, noise_model, origin=noise_origin)
    if crop is not None:
        rendered, radiance, cam_info = _crop_render(rendered, radiance, crop, cam_info)
    # [output] products: what the user asked for (a tile, gis False, always writes the EXR the mosaic reads)
    products = list(cfg["output"].get("products", outputs.PRODUCTS))
    if not gis and "exr" not in products:
        products.insert(0, "exr")
    valid = rendered.alpha > 0.5
    layers = {}
    if "exr" in products:                  # the geometry layers are EXR channels only
        if cam_info["projection"] == "orthographic":
            layers = outputs.geometry_layers(rendered.normal, rendered.position, to_sun, to_view=to_view, valid=valid)
        else:
            layers = outputs.geometry_layers(rendered.normal, rendered.position, to_sun,
                                             camera_location=cam_info["location_m"], valid=valid)
        nrm = np.linalg.norm(rendered.normal, axis=-1, keepdims=True)
        n_unit = np.where(valid[..., None], rendered.normal / np.where(nrm > 0, nrm, 1.0), np.nan)
        layers.update({"normal.X": n_unit[..., 0], "normal.Y": n_unit[..., 1], "normal.Z": n_unit[..., 2],
                       "geometry.elevation_m": np.where(valid, rendered.position[..., 2], np.nan),
                       "id.ssmc_code": rendered.code})
        layers.update(getattr(rendered, "layers", None) or {})   # sun visibility, sky view, position (deferred)
    dn_cfg = dict(cfg["sensor"]["dn"])
    dn = None
    if dn_cfg["enabled"]:
        dn = outputs.digital_numbers(radiance, i_min=dn_cfg["i_min_w_m2_sr_um"], i_sat=dn_cfg["i_sat_w_m2_sr_um"],
                                     gamma=dn_cfg["gamma"], bits=dn_cfg["bits"])
        dn_cfg["equation"] = "paper Eq. 4.1-2: DN = (2^bits-1) ((I-I_min)/(I_sat-I_min))^gamma, clipped"
    if not preview:                        # a tile: the mosaic makes its own preview
        products = [p for p in products if p != "preview"]
    rgb8, how = None, ("not written ([output] products has no 'preview')" if preview else None)
    if "preview" in products:          # colour-science is imported only here
        white = np.asarray(il.direct) / math.pi
        rgb8, how = outputs.preview_srgb(radiance, bands.centers_um, white,
                                         exposure_ev=cfg["output"]["preview_exposure_ev"])
    meta = metadata(cfg, block, bands, il, entries, to_sun, cam_info, rendered,
                    atmosphere={"transmittance": [float(x) for x in T], "path_radiance": [float(x) for x in Lp]},
                    dn_cfg=dn_cfg, preview_how=how, blender_version=blender_version)
    meta["noise"] = noise_model
    files = {"exr": cfg["output"]["exr"], "json": cfg["output"]["json"]}
    if preview:
        files["preview"] = cfg["output"]["preview"]
    outputs.check_outputs_spare_inputs(out_dir, files, outputs.scene_inputs(cfg))   # (also before rendering)
    gis_cfg = None
    if gis:
        from ..files import cog, stac
        georef, why = cog.ortho_georef(dem, cam_info, position=rendered.position, valid=valid)
        gis_cfg = {"georef": georef, "reason": why, "datetime_utc": stac.rfc3339(cfg["sun"].get("time_utc")),
                   "cog_compression": cfg["output"].get("cog_compression", "deflate")}
    return outputs.write_outputs(out_dir, files, radiance=radiance, band_names=bands.names, layers=layers,
                                 metadata=meta, preview_rgb8=rgb8, dn=dn, run=run,
                                 exr_compression=cfg["output"].get("exr_compression", "piz"), threads=cfg["render"]["threads"],
                                 gis=gis_cfg, products=products)


def check_products(prep: Prepared, *, raster: bool) -> dict:
    """[output] products of an untiled render checked before it renders (core.files.outputs.products_rule,
    the tiled mosaic's rule): the COG's preconditions from the view and the DEM alone
    (core.files.cog.georef_blocker: an orthographic view of a DEM whose CRS a GeoTIFF can state; by
    the raster method (`raster`) a projected one), the ENVI cube's from the band count. A set that
    would write no image is refused (SSMCInputError naming the DEM and field crs where its CRS is
    the reason, else [output] products) before any Blender data, render or file. Returns the rule."""
    from ..files import cog, outputs
    sc = prep.scene
    blocked = cog.georef_blocker(prep.dem, projection=sc["camera"]["projection"], raster=raster)
    cog_why, crs_cause = blocked if blocked is not None else (None, False)
    return outputs.products_rule(sc, nbands=len(prep.bands), cog_why=cog_why,
                                 crs_file=sc["terrain"].get("dem") if crs_cause else None)


def raster_choice(prep: Prepared) -> tuple[bool, str]:
    """(use the raster method, why) for a prepared scene (core.render.raster.applies; method "raster"
    where it cannot apply raises SSMCInputError naming [render] method). No bpy."""
    from . import raster
    sc = prep.scene
    method, _why = choose_method(sc["render"], file=sc.path)
    if method not in VIEW_DECIDES or prep.camera_bounds is not None:   # a tile: its own path
        if method == "raster":
            raise SSMCInputError("method 'raster' renders a whole grid, not a tile of a tiled Cycles job",
                                 file=sc.path, entry="[render]", field="method")
        return False, ""
    requested = method == "raster"
    if not requested and sc["render"].get("method", DEFAULT_METHOD) != "auto":
        return False, ""
    ok, why = raster.applies(sc, prep.dem, prep.gsd_m, requested=requested)
    if requested and not ok:
        raise SSMCInputError(f"method 'raster' cannot be honoured: {why.split(': ', 1)[-1]} (use method "
                             "'auto' or 'deferred')", file=sc.path, entry="[render]", field="method")
    return ok, why


def render_raster_scene(prep: Prepared, out_dir, why: str, *, stream=None, progress=None,
                        gis: bool = True, preview: bool = True, tile: dict | None = None) -> dict:
    """The `render` command by the raster method (core.render.raster): no Blender process, bpy never
    imported. The image is the terrain mesh's grid (the DEM decimated to the camera's GSD, cropped
    to its valid samples), one pixel per post; outputs as every render (finish: EXR, render.json,
    preview, DN, noise). Returns the paths.
    tile: one tile of a raster tiled render (core.scale.rastertiles), prep's DEM its window:
    {"area": the whole area's core.render.raster.AreaHorizons, "offset": (row, col) of the window in
    the area's grid, "keep": (r0, r1, c0, c1) the posts rendered (the tile's + the PSF's halo) in
    the window, "noise_origin": (row, col) of those in the whole image, "crop": (row0, col0, h, w)
    of the tile's own posts in them or None}; the window is rendered at its own posts (no
    decimation, no crop to its valid samples) with the area's horizons, and the budget is the plan's."""
    from . import raster
    from ..files.atomic import output_run
    if gis and tile is None:                     # before anything renders: [output] products, an output
        check_products(prep, raster=True)        # name that is an input or a file not ours
        from ..files.outputs import check_scene_outputs_spare_inputs
        check_scene_outputs_spare_inputs(prep.scene, out_dir)
    stream = stream if stream is not None else sys.stderr
    t0 = time.perf_counter()
    sc = prep.scene
    block = scene_block(sc)
    if block.get("dem"):
        from ..classification.classify_inputs import dem_record
        block["dem"] = dem_record(prep.dem, block["dem"]["sha256"])
    target = sc["terrain"]["target_gsd_m"] or prep.gsd_m
    if tile is None:
        grid, codes, fac = raster.raster_grid(prep.dem, prep.classmap, target)
    else:                                        # a window of the area, at the DEM's own posts
        target = None
        grid, codes, fac = raster.raster_grid(prep.dem, prep.classmap, None, crop=False)
    if codes is None:
        codes = np.where(np.isfinite(grid.elevation_m), prep.codes[0], -1).astype(np.int64)
    dx, dy = (abs(float(v)) for v in grid.pixel_size_m)
    ny, nx = grid.elevation_m.shape
    r = sc["render"]
    from ..files.outputs import describe_estimate, estimate_render
    est = estimate_render(nx, ny, len(prep.bands), r["samples"], threads=r["threads"],
                          dn=sc["sensor"]["dn"]["enabled"], method="raster")
    if est["over"] and not r["allow_large"] and tile is None:   # the grid is the image (a tile: the plan's budget)
        raise SSMCInputError(f"the raster image ({nx}x{ny} posts) is over the size budget: {describe_estimate(est)}; "
                             "set [render] allow_large = true or pass --allow-large to render anyway",
                             file=sc.path, entry="[render]", field="allow_large")
    blk = int(r.get("raster_block_px", 2048))
    chunks = blk if blk > 0 and max(ny, nx) > blk else None
    print(f"ssmc render: scene {sc['name']!r} hash {block['hash'][:12]}, {len(prep.bands)} bands, "
          f"codes {prep.codes}", file=stream, flush=True)
    print(f"ssmc render: method {why}; {nx}x{ny} posts of {dx:.4g} x {dy:.4g} m (DEM decimated {fac[1]}x{fac[0]}), "
          f"no Blender", file=stream, flush=True)
    if progress is not None:
        progress(0.0, f"raster: {nx}x{ny} posts, {len(prep.bands)} bands")
    # the heap kept across the render's large arrays (raster.heap_reuse) in a process of its own (the
    # CLI); inside Blender (bpy imported) its allocator is left alone
    heap_cm = raster.heap_reuse() if "bpy" not in sys.modules else contextlib.nullcontext("default allocator")
    with heap_cm as heap, output_run(out_dir, what="render") as run:
        res = raster.render_raster(grid.elevation_m, codes, (dx, dy), prep.params, bands=prep.bands,
                                   direct=prep.illumination.direct, sky=prep.illumination.sky, to_sun=prep.to_sun,
                                   to_view=prep.to_view, x_m=grid.x_m, y_m=grid.y_m, h_function=r["h_function"],
                                   temperature_k=sc["sensor"]["temperature_k"], sun_angle_deg=sc["sun"]["angle_deg"],
                                   threads=r["threads"], precision=r.get("band_precision", "float32"),
                                   chunks=chunks, **({} if tile is None else {"area": tile["area"],
                                                                              "offset": tile["offset"]}))
        info = res.info
        if tile is not None:                     # the posts rendered: the tile's + the PSF's halo
            k0, k1, m0, m1 = tile["keep"]
            sl = (slice(k0, k1), slice(m0, m1))
            res = raster.RasterResult(radiance=res.radiance[sl], alpha=res.alpha[sl], normal=res.normal[sl],
                                      position=res.position[sl], code=res.code[sl],
                                      layers={n: a[sl] for n, a in res.layers.items()}, info=info)
            grid_x = np.broadcast_to(grid.x_m, grid.elevation_m.shape)[sl]
            grid_y = np.broadcast_to(grid.y_m, grid.elevation_m.shape)[sl]
            ny, nx = k1 - k0, m1 - m0
            info["tile"] = {"window_offset_posts": list(tile["offset"]), "kept_posts": [k0, k1, m0, m1],
                            "noise_origin_px": list(tile["noise_origin"]), "crop": tile["crop"]}
        else:
            grid_x, grid_y = grid.x_m, grid.y_m
        info["heap"] = heap
        print(f"ssmc render: {nx}x{ny} px, {len(prep.bands)} bands in {info['seconds']:.1f} s ({info['arrays']}, "
              f"{info['blocks']} block(s), halo {info['halo_posts']} posts, shadow search "
              f"{info['shadow_search_m']:.0f} m, far field {', '.join(info['far_field']) or 'none'})",
              file=stream, flush=True)
        rendered = BandRender(radiance=res.radiance, alpha=res.alpha, normal=res.normal, position=res.position,
                              code=res.code, pass_seconds=[info["seconds"]],
                              passes=[{"bands": list(prep.bands.names), "seconds": info["seconds"],
                                       "raster": info}],
                              method={"method": "raster", "method_reason": why,
                                      "engine": "none: core.render.raster on the DEM grid (no Blender process)",
                                      "device": "CPU", "band_precision": r.get("band_precision", "float32")},
                              layers=res.layers)
        cam = sc["camera"]
        x0, y0 = float(np.asarray(grid_x).ravel()[0]), float(np.asarray(grid_y).ravel()[0])
        cam_info = {"projection": "orthographic", "view_zenith_deg": cam["view_zenith_deg"],
                    "view_azimuth_deg": cam["view_azimuth_deg"], "to_view_world": [float(x) for x in prep.to_view],
                    "resolution_px": [int(nx), int(ny)], "gsd_m": float(max(dx, dy)),
                    "gsd_note": "the DEM grid's post spacing (orthorectified: pixels on the ground, row 0 north)",
                    "grid": {"spacing_m": [dx, dy], "first_post_m": [x0, y0], "decimation": [int(fac[0]), int(fac[1])],
                             "pixel": "one post of the terrain mesh's grid (pixel centre = post)"},
                    "terrain_gsd_m": target}
        paths = finish(out_dir, rendered, sc.data, block, prep.bands, prep.illumination, prep.entries,
                       prep.to_sun, prep.to_view, cam_info, run=run, dem=prep.dem, gis=gis, preview=preview,
                       **({} if tile is None else {"noise_origin": tile["noise_origin"], "crop": tile["crop"]}))
    if progress is not None:
        progress(1.0, "raster: written")
    print(f"ssmc render: wrote {', '.join(str(p) for p in paths.values())} "
          f"in {time.perf_counter() - t0:.1f} s total", file=stream, flush=True)
    return paths
