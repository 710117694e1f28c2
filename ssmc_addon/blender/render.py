"""Band rendering with Cycles: ceil(bands/3) passes, pixels read back as numpy, progress reported.

Two entry points:
- `render_bands(scene, job, progress=...)` renders the bands of a `BandJob` in whatever Blender
  scene is prepared (terrain with `SSMC_<code>` materials, a sun, a camera): pass k puts bands
  3k..3k+2 into the R, G, B channels of every SSMC material (`blender.materials.build_material`,
  whose band inputs are cheap to change) and renders; the geometry/identity passes (Normal,
  Position, Material Index) come from the first pass. Returns a `BandRender` of numpy arrays.
- `render_scene_file(scene_cfg, out_dir)` is the command line's `render`: validates and loads
  everything first (DEM, class map, library entries, band parameters: bad input raises before any
  datablock or file exists), builds terrain, materials, sun, camera and settings, renders, applies
  the atmosphere (L = T L_ground + L_path), computes DN (Eq. 4.1-2) and the preview, and publishes
  the outputs atomically (core.files.outputs). From before the build to the publication it holds the
  output folder's lock and works in a private run folder inside it (`core.files.atomic.output_run`):
  a second render into the folder exits 2, a killed one is cleaned up by the next.
Readback: each pass renders to a multilayer float EXR in a private temporary directory
(`core.files.atomic.private_tempdir`: inside the run folder, or the system temporary folder when
`render_bands` is called alone; removed on every exit path) read back by blender.cycles_io
(OpenEXR; the same on bpy 4.5 and 5.x). Progress: blender.cycles_io.Progress; a
`progress(fraction, message)` callable may be passed as well.
"""
from __future__ import annotations

import os
import sys
import time

import numpy as np

from ..core.render.rendermethods import choose_method
from ..core.render.renderplan import (BandJob, BandRender, Prepared, job_for, mesh_target_gsd, pass_groups,
                                      pass_inputs, prepare, terrain_spacing)
from ..core.render.renderrun import check_products, finish, raster_choice, render_raster_scene
from ..core.render.scene import scene_block
from ..errors import SSMCInputError
from .cycles_io import Progress, read_pass_exr, render_still_to


# --- band passes -----------------------------------------------------------------------------


def ssmc_materials(scene):
    """{code: Material} for every SSMC material used by a mesh object in `scene`."""
    out = {}
    for ob in scene.objects:
        if ob.type != "MESH":
            continue
        for slot in ob.material_slots:
            m = slot.material
            if m is not None and "ssmc_code" in m:
                out[int(m["ssmc_code"])] = m
    return out


def update_materials_for_pass(scene, job: BandJob, idx):
    """Put the bands `idx` into every SSMC material and the sun lamp.

    Materials: each SSMC material gets its entry's parameters resampled to the pass's 3 bands.
    The first pass builds the tree (`build_material`); later passes only change input values
    (`update_bands`, cheap) unless these bands need a term the tree was built without or a pruned
    term now exceeds the tolerance (update_bands raises SSMCInputError): then the tree is rebuilt
    with `build_material` (idempotent) for that pass.
    Sun lamp: colour J/max(J), strength max(J) (materials.sun_lamp_color_strength), so the lamp
    delivers each channel's J in W m^-2 um^-1."""
    import dataclasses

    import bpy
    from . import lut, materials
    from ..core.shading import shaderparams
    b3, inputs = pass_inputs(job, idx)
    to_view = lut.view_direction_of(scene.camera)     # method "lut": orthographic sensors only
    bands3 = shaderparams.Bands3(j=tuple(inputs["direct_w_m2_um"]), e_sky=tuple(inputs["sky_w_m2_um"]),
                              wavelength_um=tuple(inputs["wavelength_um"]),
                              temperature_k=inputs["temperature_k"], names=tuple(b3.names))
    reports = []
    for code, mat in ssmc_materials(scene).items():
        entry = job.entries.get(code)
        if entry is None:
            raise SSMCInputError(f"material {mat.name} has SSMC code {code}, which is not in the library",
                                 entry=code, field="code")
        params3 = entry.params(b3)
        if job.temperature_k is not None:
            params3 = dataclasses.replace(params3, temperature_k=job.temperature_k)
        built = job.built.get(code)
        if built is not None:
            try:
                materials.update_bands(mat, params3, bands3, job.to_sun, to_view)
                reports.append(f"{mat.name}: updated inputs ({built})")
                continue
            except SSMCInputError as exc:
                note = f" (rebuilt: {exc.message})"
        else:
            note = ""
        rep = materials.build_material(mat, params3, bands3, job.to_sun, job.settings, to_view_world=to_view)
        job.built[code] = "+".join(rep.terms)
        reports.append(rep.summary() + note)
    depth = int(scene.cycles.max_bounces)
    for mat in ssmc_materials(scene).values():
        materials.set_emission_depth(mat, depth)   # sky/thermal emission: no more bounces than the sun's
    color, strength = shaderparams.sun_lamp_color_strength(bands3)
    sun = bpy.data.objects.get(job.sun_name)
    if sun is None or sun.type != "LIGHT":
        raise RuntimeError(f"no '{job.sun_name}' lamp in the scene (blender.scene_setup.setup_sun)")
    sun.data.color = color
    sun.data.energy = strength
    return reports


def render_bands(scene, job: BandJob, *, progress=None, update_pass=None, stream=None,
                 workdir=None, supersample: int | None = None) -> BandRender:
    """Render every band of `job` in ceil(nb/3) Cycles passes (see module docstring).
    `update_pass(scene, job, idx)` sets the materials for a pass (default: update_materials_for_pass).
    `workdir`: where the private folder of the pass EXRs goes (default: the system temporary folder).
    `supersample=k`: each pass renders k x k point samples per pixel (blender.deferred.point_sampling,
    the deferred method's sample pattern) and the radiance is their mean (the cross-check)."""
    if supersample is not None:
        from ..core.render.deferred import Buffers, block_mean, pixel_geometry
        from .deferred import point_sampling
        with point_sampling(scene, supersample):
            r = render_bands(scene, job, progress=progress, update_pass=update_pass, stream=stream,
                             workdir=workdir)
        k = int(supersample)
        code = np.where(np.isfinite(r.code), r.code, -1).astype(np.int64)
        pts = Buffers(normal=r.normal, position=r.position, code=code, sun=None, alpha=r.alpha, k=k)
        r.radiance = block_mean(r.radiance, k)
        r.alpha, r.normal, r.position, r.code = pixel_geometry(pts)
        return r
    from ..core.files.atomic import private_tempdir
    nb = len(job.bands)
    groups = pass_groups(nb)
    update = update_pass or update_materials_for_pass
    prog = Progress(len(groups), progress, stream)
    resx, resy = scene.render.resolution_x, scene.render.resolution_y
    radiance = np.zeros((resy, resx, nb))
    first = None
    secs = []
    passes = []
    try:
        with private_tempdir(prefix="ssmc_render_", dir=workdir) as tmp:
            for k, idx in enumerate(groups):
                names = [job.bands[i].name for i in idx]
                prog.step(k, f"pass {k + 1}/{len(groups)} bands {', '.join(names)}")
                t = time.perf_counter()
                reports = update(scene, job, idx)
                path = os.path.join(tmp, f"pass_{k:03d}.exr")
                render_still_to(scene, path)
                px = read_pass_exr(path)
                os.unlink(path)
                for c, i in enumerate(idx):
                    radiance[..., i] = px["combined"][..., c]
                if first is None:
                    first = px
                secs.append(time.perf_counter() - t)
                rec = {"pass": k + 1, "bands": names, "seconds": round(secs[-1], 3)}
                if reports:
                    rec["materials"] = [str(r) for r in reports]
                passes.append(rec)
    except BaseException:
        prog.end("failed")
        raise
    prog.end(f"{nb} bands in {len(groups)} passes")
    alpha = first["combined"][..., 3]
    valid = alpha > 0.5
    code = first.get("index")
    code = np.where(valid, np.rint(code), np.nan) if code is not None else np.full(alpha.shape, np.nan)
    normal = first.get("normal", np.full(alpha.shape + (3,), np.nan))
    position = first.get("position", np.full(alpha.shape + (3,), np.nan))
    return BandRender(radiance=radiance, alpha=alpha, normal=normal, position=position, code=code,
                      pass_seconds=secs, passes=passes)


# --- the `render` command ----------------------------------------------------------------------


def build(prep: Prepared, bscene, *, progress=None):
    """Build terrain, sun, camera, world and render settings in `bscene`. Returns (terrain, cam info)."""
    from . import scene_setup, terrain
    sc = prep.scene
    target = mesh_target_gsd(prep)            # the plan (core.render.renderplan)
    classmap = prep.classmap
    if classmap is None:
        classmap = np.full(prep.dem.shape, prep.codes[0], dtype=np.int32)
    ob = terrain.build_terrain(prep.dem, classmap, name="SSMC Terrain", target_gsd_m=target,
                               known_codes=set(prep.library.codes()))
    from . import materials
    for code in prep.codes:
        materials.ensure_ssmc_material(code, prep.entries[code])
    scene_setup.setup_world(bscene)
    scene_setup.setup_sun(bscene, prep.to_sun, sc["sun"]["angle_deg"])
    scene_setup.setup_render(bscene, sc["render"], sc["camera"]["resolution"])
    cam_cfg = dict(sc["camera"])
    if cam_cfg["gsd_m"] is None and prep.gsd_m is not None:
        cam_cfg["gsd_m"] = prep.gsd_m
    frame = prep.camera_frame
    if frame is not None:
        from ..core.render.deferred import supersample_factor
        k = supersample_factor(sc["render"]["samples"])
        if max(int(v) for v in frame["resolution"]) * k > scene_setup.MAX_RESOLUTION_PX:
            frame = None       # Blender caps a frame's side: the tile's own camera (float32 rounding)
    if frame is not None:      # a tile: the whole image's camera, only the tile's region rendered
        full = [int(v) for v in frame["resolution"]]
        _cam, info = scene_setup.setup_camera(bscene, cam_cfg, frame["camera_bounds"], full)
        scene_setup.set_render_region(bscene, frame["region_px"], full)
        info.update(resolution_px=list(sc["camera"]["resolution"]), frame_px=full,
                    region_px=[int(v) for v in frame["region_px"]], tile_camera="region of the whole image's frame")
        info.update(terrain_spacing(prep, target))
        return ob, info
    scene_setup.set_render_region(bscene, None)
    if prep.camera_frame is not None:
        print("ssmc render: the whole image's frame is over Blender's largest resolution at this "
              "supersampling: the tile's own camera (its centre shifted by whole pixels)", file=sys.stderr, flush=True)
    bounds = prep.camera_bounds if prep.camera_bounds is not None else scene_setup.terrain_bounds([ob])
    _cam, info = scene_setup.setup_camera(bscene, cam_cfg, bounds, sc["camera"]["resolution"])
    info.update(terrain_spacing(prep, target))
    return ob, info


def blender_version() -> str:
    """bpy.app.version_string: render.json's versions.blender (core.render.renderrun.versions)."""
    import bpy
    return bpy.app.version_string


def adaptive_tools():
    """What blender.adaptive.render_accuracy uses of this module and blender.deferred."""
    import types

    from .deferred import buffer_materials, render_buffers, sky_view_sampler
    return types.SimpleNamespace(build=build, Progress=Progress, terrain_spacing=terrain_spacing,
                                 render_buffers=render_buffers, sky_view_sampler=sky_view_sampler,
                                 buffer_materials=buffer_materials)


def render_scene_file(scene_cfg, out_dir, *, progress=None, stream=None, prepared=None, verify=False,
                      gis: bool = True, preview: bool = True) -> dict:
    """The `render` command: scene -> EXR + render.json + preview in `out_dir` (and the GIS outputs of
    `finish` unless gis is False), built in the current Blender scene. Returns the paths. `prepared`:
    the result of `prepare(scene_cfg)` if done already. With `[render] accuracy` the adaptive render
    (blender.adaptive.render_accuracy) runs; `verify`: it also measures its error against a reference
    render of a pixel sample (render.json). preview: False writes no preview.png (a tile of a tiled
    render: the mosaic makes its own)."""
    prep = prepared or prepare(scene_cfg)   # all input errors are raised here: nothing built or written
    from ..core.render.methodchoice import check_accuracy
    budget = check_accuracy(prep.scene["render"], file=prep.scene.path)   # refused before any method runs
    use_raster, why = raster_choice(prep)
    if use_raster:                          # core.render.raster: no Blender process, bpy never imported
        return render_raster_scene(prep, out_dir, why, stream=stream, progress=progress, gis=gis)
    if gis:                                 # refused before any Blender data or render: [output] products,
        check_products(prep, raster=False)  # an output name that is an input or a file not ours
        from ..core.files.outputs import check_scene_outputs_spare_inputs
        check_scene_outputs_spare_inputs(prep.scene, out_dir)
    import bpy

    from ..core.files.atomic import output_run
    from ..core.files.outputs import describe_estimate, estimate_render
    stream = stream if stream is not None else sys.stderr
    t0 = time.perf_counter()
    block = scene_block(prep.scene)          # the user's scene (hash), before an automatic choice
    if block.get("dem") and prep.camera_bounds is None:   # the whole DEM (a tile's is a window)
        from ..core.classification.classify_inputs import dem_record
        block["dem"] = dem_record(prep.dem, block["dem"]["sha256"])
    sc = prep.scene
    print(f"ssmc render: scene {sc['name']!r} hash {block['hash'][:12]}, {len(prep.bands)} bands, "
          f"codes {prep.codes}", file=stream, flush=True)
    if getattr(prep.classmap, "info", None):     # a class map on another CRS / grid: say how it met the DEM
        from ..core.terrain.dem import classmap_notes
        for line in classmap_notes(prep.classmap):
            print(f"ssmc render: {line}", file=stream, flush=True)
    w, h = sc["camera"]["resolution"]
    method, why = choose_method(sc["render"], file=sc.path)
    est = estimate_render(w, h, len(prep.bands), sc["render"]["samples"], threads=sc["render"]["threads"],
                          dn=sc["sensor"]["dn"]["enabled"], method=method)
    print(f"ssmc render: estimate {describe_estimate(est)}"
          + (f" -- over the budget ({', '.join(est['over'])}), allowed" if est["over"] else ""),
          file=stream, flush=True)
    with output_run(out_dir, what="render") as run:   # lock, recovery, private run folder
        bscene = bpy.context.scene
        if budget is not None:        # [render] accuracy: the adaptive deferred render (blender.adaptive)
            from .adaptive import render_accuracy
            rendered, cam_info = render_accuracy(prep, bscene, budget, adaptive_tools(), verify=verify,
                                                 progress=progress, stream=stream, workdir=run.dir)
            used = sc.to_dict()           # render.json's render block: the settings used
            used["render"].update(samples=int(rendered.method["supersample"]) ** 2, h_function="exact",
                                  band_precision=rendered.method["band_precision"], method="deferred")
            paths = finish(out_dir, rendered, used, block, prep.bands, prep.illumination,
                           prep.entries, prep.to_sun, prep.to_view, cam_info, run=run, dem=prep.dem, gis=gis,
                           blender_version=blender_version(), preview=preview)
            print(f"ssmc render: wrote {', '.join(str(p) for p in paths.values())} "
                  f"in {time.perf_counter() - t0:.1f} s total", file=stream, flush=True)
            return paths
        _ob, cam_info = build(prep, bscene)
        print(f"ssmc render: built terrain and scene in {time.perf_counter() - t0:.1f} s", file=stream,
              flush=True)
        job = job_for(sc.data, prep.bands, prep.illumination, prep.entries, prep.to_sun, prep.params)
        print(f"ssmc render: method {why}", file=stream, flush=True)
        if method == "deferred":
            from .deferred import render_deferred, sky_view_sampler
            ortho = cam_info["projection"] == "orthographic"
            rendered = render_deferred(bscene, job, samples=sc["render"]["samples"],
                                       h_function=sc["render"]["h_function"], reason=why,
                                       threads=sc["render"]["threads"],
                                       precision=sc["render"].get("band_precision", "float32"),
                                       to_view=prep.to_view if ortho else None,
                                       camera_location=None if ortho else cam_info["location_m"],
                                       sky_view=sky_view_sampler(prep, cam_info.get("terrain_gsd_m"), stream=stream),
                                       progress=progress, stream=stream, workdir=run.dir)
        else:
            if sc["render"]["sky_view"] == "dem" and job.settings.sky:
                from .deferred import write_sky_view_attribute
                write_sky_view_attribute(_ob, prep, cam_info.get("terrain_gsd_m"), stream=stream)
            rendered = render_bands(bscene, job, progress=progress, stream=stream, workdir=run.dir)
            rendered.method = {"method": "passes", "method_reason": why}
        paths = finish(out_dir, rendered, sc.data, block, prep.bands, prep.illumination,
                       prep.entries, prep.to_sun, prep.to_view, cam_info, run=run, dem=prep.dem, gis=gis,
                       noise_origin=prep.noise_origin, crop=prep.crop, blender_version=blender_version(),
                       preview=preview)
    print(f"ssmc render: wrote {', '.join(str(p) for p in paths.values())} "
          f"in {time.perf_counter() - t0:.1f} s total", file=stream, flush=True)
    return paths
