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
  the outputs atomically (core.outputs). From before the build to the publication it holds the
  output folder's lock and works in a private run folder inside it (`core.atomic.output_run`):
  a second render into the folder exits 2, a killed one is cleaned up by the next.
Readback: each pass renders to a multilayer float EXR in a private temporary directory
(`core.atomic.private_tempdir`: inside the run folder, or the system temporary folder when
`render_bands` is called alone; removed on every exit path) read with the OpenEXR package (works
the same on bpy 4.5 and 5.x; only the pass names in the file differ: "IndexMA" vs "Material Index").
Progress: terminal lines "pass k/n bands ... elapsed, remaining" and `wm.progress_*` when a window
manager is there; a `progress(fraction, message)` callable may be passed as well.
"""
from __future__ import annotations

import math
import os
import sys
import time

import numpy as np

from ..core.deferred import choose_method
from ..core.renderplan import (RADIANCE_UNIT, BandJob, BandRender, Prepared, _bandset3, _dem_bounds,  # noqa: F401
                               _flat_dem, _jsonable, _pad3, job_for, library_provenance, library_version,
                               pass_groups, pass_inputs, scene_block)
from ..errors import SSMCInputError


# --- progress --------------------------------------------------------------------------------

class Progress:
    """Terminal + Blender progress for n steps."""

    def __init__(self, n: int, callback=None, stream=None, label="ssmc render"):
        self.n = max(int(n), 1)
        self.t0 = time.perf_counter()
        self.callback = callback
        self.stream = stream if stream is not None else sys.stderr
        self.label = label
        self.wm = None
        try:
            import bpy
            wm = bpy.context.window_manager
            if wm is not None and bpy.context.window is not None:
                wm.progress_begin(0, self.n)
                self.wm = wm
        except Exception:  # no window manager (background bpy module): terminal only
            self.wm = None

    def step(self, k: int, message: str):
        """Report that step k (0-based) is starting."""
        el = time.perf_counter() - self.t0
        rem = "?" if k == 0 else f"{el / k * (self.n - k):.1f} s"
        print(f"{self.label}: {message} (elapsed {el:.1f} s, remaining {rem})", file=self.stream, flush=True)
        if self.wm is not None:
            self.wm.progress_update(k)
        if self.callback is not None:
            self.callback(k / self.n, message)

    def end(self, message: str = "done"):
        el = time.perf_counter() - self.t0
        print(f"{self.label}: {message} in {el:.1f} s", file=self.stream, flush=True)
        if self.wm is not None:
            self.wm.progress_end()
            self.wm = None
        if self.callback is not None:
            self.callback(1.0, message)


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
    b3, inputs = pass_inputs(job, idx)
    to_view = lut.view_direction_of(scene.camera)     # method "lut": orthographic sensors only
    bands3 = materials.Bands3(j=tuple(inputs["direct_w_m2_um"]), e_sky=tuple(inputs["sky_w_m2_um"]),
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
    color, strength = materials.sun_lamp_color_strength(bands3)
    sun = bpy.data.objects.get(job.sun_name)
    if sun is None or sun.type != "LIGHT":
        raise RuntimeError(f"no '{job.sun_name}' lamp in the scene (blender.scene_setup.setup_sun)")
    sun.data.color = color
    sun.data.energy = strength
    return reports


def _read_pass_exr(path):
    """{'combined': (ny,nx,4), 'normal': (ny,nx,3), 'position': (ny,nx,3), 'index': (ny,nx)} from a
    Cycles multilayer EXR (pass names as written by bpy 4.5 or 5.x)."""
    import OpenEXR
    f = OpenEXR.File(str(path))
    chans = {}
    for part in f.parts:
        for name, ch in part.channels.items():
            chans[name] = np.asarray(ch.pixels)
    out = {}

    def find(*suffixes):
        for s in suffixes:
            for k, v in chans.items():
                if k.endswith(s):
                    return v
        return None
    comb = find(".Combined")
    if comb is None:
        rgba = [find(f".Combined.{c}") for c in "RGBA"]
        comb = np.stack(rgba, axis=-1) if all(x is not None for x in rgba) else None
    if comb is None:
        raise RuntimeError(f"{path}: no Combined pass in {sorted(chans)}")
    out["combined"] = comb.astype(np.float64)
    for key, pas in (("normal", "Normal"), ("position", "Position")):
        xyz = [find(f".{pas}.{c}") for c in "XYZ"]
        if all(x is not None for x in xyz):
            out[key] = np.stack(xyz, axis=-1).astype(np.float64)
    idx = find(".IndexMA.X", ".Material Index.X", ".IndexMA", ".Material Index")
    if idx is not None:
        out["index"] = idx.astype(np.float64)
    return out


def render_still_to(scene, path):
    """Render the scene once and write the multilayer EXR `path` (all enabled passes)."""
    import bpy
    from . import compat
    rs = scene.render
    fmt = rs.image_settings
    saved_fmt = [(a, getattr(fmt, a)) for a in ("media_type", "file_format", "color_mode", "color_depth",
                                                 "exr_codec") if hasattr(fmt, a)]
    saved = (rs.filepath, rs.use_file_extension)
    compat.set_format_multilayer_exr(fmt, color_depth="32", codec="ZIP")
    rs.filepath = str(path)
    rs.use_file_extension = False
    try:
        with _quiet():
            bpy.ops.render.render(write_still=True, scene=scene.name)
    finally:   # the artist's output settings come back (the operator renders in their scene)
        rs.filepath, rs.use_file_extension = saved
        for a, v in saved_fmt:
            try:
                setattr(fmt, a, v)
            except (TypeError, ValueError, AttributeError):
                pass
    if not os.path.exists(path):
        raise RuntimeError(f"Cycles did not write {path}")


class _quiet:
    """Silence Cycles' per-tile stdout chatter (C-level fd 1) during a render."""

    def __enter__(self):
        if os.environ.get("SSMC_VERBOSE"):
            self.fd = None
            return self
        try:
            sys.stdout.flush()
            self.fd = os.dup(1)
            self.null = os.open(os.devnull, os.O_WRONLY)
            os.dup2(self.null, 1)
        except OSError:
            self.fd = None
        return self

    def __exit__(self, *exc):
        if self.fd is not None:
            os.dup2(self.fd, 1)
            os.close(self.fd)
            os.close(self.null)
        return False


def render_bands(scene, job: BandJob, *, progress=None, update_pass=None, stream=None,
                 workdir=None, supersample: int | None = None) -> BandRender:
    """Render every band of `job` in ceil(nb/3) Cycles passes (see module docstring).
    `update_pass(scene, job, idx)` sets the materials for a pass (default: update_materials_for_pass).
    `workdir`: where the private folder of the pass EXRs goes (default: the system temporary folder).
    `supersample=k`: each pass renders k x k point samples per pixel (blender.deferred.point_sampling,
    the deferred method's sample pattern) and the radiance is their mean (the cross-check)."""
    if supersample is not None:
        from ..core.deferred import Buffers, block_mean, pixel_geometry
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
    from ..core.atomic import private_tempdir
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
                px = _read_pass_exr(path)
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


def default_gsd(cam_cfg, bounds) -> float:
    """Orthographic GSD that fits the terrain box in the image (same rule as scene_setup)."""
    from ..core.geometry import image_axes, view_vector
    lo, hi = bounds
    v = view_vector(cam_cfg["view_zenith_deg"], cam_cfg["view_azimuth_deg"])
    xc, yc, _zc = image_axes(v)
    corners = np.array([[a, b, c] for a in (lo[0], hi[0]) for b in (lo[1], hi[1]) for c in (lo[2], hi[2])])
    resx, resy = cam_cfg["resolution"]
    return max(float(np.ptp(corners @ xc)) / resx, float(np.ptp(corners @ yc)) / resy)


def prepare(scene_cfg, *, dem=None, classmap=None) -> Prepared:
    """Load and validate every input of a scene (no Blender data is created here). `dem` /
    `classmap`: already read (a tile's window, core.scaleout) instead of reading [terrain]."""
    from ..core import dem as dem_mod
    from ..core.illumination import scene_illumination
    from ..core.library import load_library
    from ..core.geometry import sun_vector, view_vector
    from ..core.sensor import to_bandset
    sc = scene_cfg
    file = sc.path
    bands = to_bandset(sc["sensor"]["resolved_bands"])
    illum = scene_illumination(sc, bands)
    try:
        lib = load_library(sc["library"]["paths"] or None, allow_shadow=sc["library"]["allow_shadow"])
    except SSMCInputError:
        raise
    t = sc["terrain"]
    roi_view = None
    if not sc.flat and dem is None and (t.get("roi") is not None or _is_mosaic(t["dem"])):
        dem, classmap, roi_view = _read_by_window(sc)      # a region of interest / a mosaic of tiles
    if sc.flat:
        dem = _flat_dem(t["flat_size_m"])
        classmap = None
        codes = [int(t["default_code"])]
    elif dem is not None:
        if classmap is not None:
            dem_mod.check_codes(classmap.codes, classmap.valid & dem.valid, set(lib.codes()),
                                file=t["classmap"])
            codes = sorted(classmap.counts())
        else:
            codes = [int(t["default_code"])]
    else:
        try:
            dem = dem_mod.read_dem(t["dem"])
        except SSMCInputError as exc:
            raise SSMCInputError(exc.message, file=file, entry="[terrain] dem " + str(t["dem"]),
                                 field="dem") from exc
        if t["classmap"] is not None:
            try:
                classmap = dem_mod.read_classmap(t["classmap"], dem, known_codes=set(lib.codes()))
            except SSMCInputError as exc:
                raise SSMCInputError(exc.message, file=file, entry=f"[terrain] classmap {t['classmap']}",
                                     field=exc.field or "classmap") from exc
            codes = sorted(classmap.counts())
        else:
            classmap = None
            codes = [int(t["default_code"])]
    entries, params = {}, {}
    for code in codes:
        try:
            e = lib.get(code)
        except SSMCInputError as exc:
            raise SSMCInputError(exc.message, file=file, entry="[terrain]",
                                 field="default_code" if classmap is None else "classmap") from exc
        try:
            params[code] = e.params(bands)
        except SSMCInputError as exc:
            raise SSMCInputError(f"library entry {code} ({e.name}) cannot be resampled to the sensor "
                                 f"bands: {exc.message}", file=file, entry="[sensor]", field="bands") from exc
        entries[code] = e
    s = sc["sun"]
    to_sun = sun_vector(s["resolved_azimuth_deg"], s["resolved_elevation_deg"])
    cam = sc["camera"]
    to_view = view_vector(cam["view_zenith_deg"], cam["view_azimuth_deg"])
    gsd = cam["gsd_m"]
    if roi_view is not None:
        gsd = roi_view["gsd_m"]
    if gsd is None and cam["projection"] == "orthographic":
        gsd = default_gsd(cam, _dem_bounds(dem))
    prep = Prepared(scene=sc, bands=bands, illumination=illum, library=lib, entries=entries, params=params,
                    dem=dem, classmap=classmap, codes=codes, to_sun=to_sun, to_view=to_view, gsd_m=gsd)
    if roi_view is not None:
        prep.camera_bounds = roi_view["camera_bounds"]
        prep.sky_max_distance_m = roi_view["sky_max_distance_m"]
    return prep


def _is_mosaic(dem) -> bool:
    from ..core.demtiles import is_mosaic
    return is_mosaic(dem)


def _read_by_window(sc):
    """[terrain] roi (a region of interest in the DEM's CRS) or a DEM given as a mosaic of tiles,
    untiled: the job of one tile (core.scaleout.plan_tiles with a 1 x 1 grid: the ROI's samples, or
    the DEM's valid box, and the halo of cast shadows and the sky search around them), read by
    window. Returns (DEM window, class map window or None, view): the camera frames the ROI (the
    tiled render's pixel grid), the image is the ROI at gsd_m ([camera] resolution set from it),
    the horizon search is the plan's. Orthographic nadir, deferred (core.scaleout.check_camera)."""
    from ..core.scaleout import plan_tiles, read_classmap_window, read_dem_window, tile_spec
    t = sc["terrain"]
    plan = plan_tiles(sc, (1, 1))
    tile = plan.tiles[0]
    dem = read_dem_window(t["dem"], tile.window)
    cm = read_classmap_window(t["classmap"], tile.window, dem) if t["classmap"] is not None else None
    from ..core.outputs import RENDER_BUDGET, describe_estimate, estimate_render
    r = sc["render"]
    est = estimate_render(*plan.image_px, len(sc["sensor"]["resolved_bands"]), r["samples"], threads=r["threads"],
                          dn=sc["sensor"]["dn"]["enabled"], method="deferred")
    if est["over"] and not r["allow_large"]:
        raise SSMCInputError(f"the image of the region of interest, {plan.image_px[0]} x {plan.image_px[1]} px, is "
                             f"over the render size budget ({describe_estimate(est)}; {RENDER_BUDGET}): render "
                             "it with --tiles, or --allow-large", file=sc.path, entry="[terrain]",
                             field="roi" if t.get("roi") is not None else "dem")
    spec = tile_spec(plan, tile, sc.path, {}, ".")
    sc.data["camera"]["resolution"] = [int(plan.image_px[0]), int(plan.image_px[1])]
    sc.data["camera"]["gsd_m"] = float(plan.gsd_m)
    return dem, cm, {"camera_bounds": tuple(tuple(float(v) for v in b) for b in spec["camera_bounds"]),
                     "sky_max_distance_m": float(plan.sky_distance_m), "gsd_m": float(plan.gsd_m)}


def build(prep: Prepared, bscene, *, progress=None):
    """Build terrain, sun, camera, world and render settings in `bscene`. Returns (terrain, cam info)."""
    from . import scene_setup, terrain
    sc = prep.scene
    t = sc["terrain"]
    target = t["target_gsd_m"]
    if target is None and not sc.flat:
        target = prep.gsd_m
        px = min(abs(float(prep.dem.pixel_size_m[0])), abs(float(prep.dem.pixel_size_m[1])))
        if target is not None and target <= px:
            target = None          # the DEM is already coarser than a pixel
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
    bounds = prep.camera_bounds if prep.camera_bounds is not None else scene_setup.terrain_bounds([ob])
    _cam, info = scene_setup.setup_camera(bscene, cam_cfg, bounds, sc["camera"]["resolution"])
    info.update(terrain_spacing(prep, target))
    return ob, info


def terrain_spacing(prep: Prepared, target) -> dict:
    """The geometry block's mesh spacing as used: `terrain_target_gsd_m` the target the mesh was
    decimated for (m; the scene's target_gsd_m or, unset, the camera's GSD; None: the DEM's own
    posts), `terrain_gsd_m` the spacing of the mesh built (m: the DEM's post spacing times the
    integer decimation factor, core.dem.decimation_factor; None on the flat plane) and
    `terrain_decimation` the factor [ky, kx]."""
    if prep.scene.flat:
        return {"terrain_target_gsd_m": None, "terrain_gsd_m": None, "terrain_decimation": [1, 1]}
    from ..core.dem import decimation_factor
    ky, kx = decimation_factor(prep.dem, target)
    dx, dy = (abs(float(v)) for v in prep.dem.pixel_size_m)
    return {"terrain_target_gsd_m": None if target is None else float(target),
            "terrain_gsd_m": max(kx * dx, ky * dy), "terrain_decimation": [int(ky), int(kx)]}


def versions(*, blender: bool = True) -> dict:
    """Versions for render.json; `blender` False (the raster method): bpy is not imported and
    "blender" is None."""
    from .. import __version__
    if blender:
        import bpy
    v = {"ssmc_addon": __version__, "blender": bpy.app.version_string if blender else None,
         "numpy": np.__version__, "python": sys.version.split()[0]}
    try:
        import dask
        v["dask"] = dask.__version__
    except Exception:
        pass
    try:
        import OpenEXR
        v["openexr"] = OpenEXR.__version__
    except Exception:
        pass
    # colour-science's version from its distribution metadata, not by importing it: `import colour`
    # costs ~1.3-1.6 CPU-s (it imports matplotlib) and only the preview (core.outputs.preview_srgb)
    # needs the package itself
    try:
        from importlib.metadata import version
        v["colour_science"] = version("colour-science")
    except Exception:
        pass
    return v


def metadata(cfg: dict, block: dict, bands, il, entries, to_sun, cam_info: dict, rendered: BandRender, *,
             atmosphere, dn_cfg, preview_how) -> dict:
    """The render.json / EXR-header document. `cfg` is a resolved scene dict (core.scene layout),
    `block` the "scene" block (name, file, hash, ...)."""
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
                   "sky_view": r.get("sky_view", "ao"),
                   "h_function": r["h_function"], "prune_tolerance": r["prune_tolerance"],
                   "threads": r["threads"], **rendered.method, "passes": rendered.passes},
        "library": lib,
        "dn": dn_cfg,
        "preview": {"method": preview_how, "exposure_ev": cfg["output"]["preview_exposure_ev"]},
        "versions": {**versions(blender=rendered.method.get("method") != "raster"),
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
           cam_info: dict, run=None, *, dem=None, gis: bool = True, noise_origin=(0, 0), crop=None) -> dict:
    """Atmosphere, geometry layers, DN, preview, metadata; publish the files. Returns the paths.
    `run`: the caller's `core.atomic.OutputRun` (holding out_dir's lock), else one is taken here.
    gis: also the GIS outputs (core.outputs.write_gis: COG in the DEM's CRS for an orthographic
    view of `dem`, ENVI cube, STAC Item); a tile of a tiled render passes False (the mosaic has them).
    A tile (core.scaleout): `noise_origin` = (row, column) of this image's first pixel in the whole
    image (the noise's global pixel coordinates); `crop` = (row0, col0, height, width) kept after
    the noise (the rest was rendered for the PSF's halo)."""
    from ..core import outputs
    nb = len(bands)
    atm = cfg["atmosphere"]
    T = atm["transmittance"] if atm["transmittance"] is not None else [1.0] * nb
    Lp = atm["path_radiance_w_m2_sr_um"] if atm["path_radiance_w_m2_sr_um"] is not None else [0.0] * nb
    radiance = outputs.at_sensor(rendered.radiance, T, Lp)
    from ..core import noise
    noise_model = noise.model_for(cfg["sensor"].get("noise"), bands, il.direct, dn=cfg["sensor"]["dn"])
    if noise_model["enabled"]:             # core.noise: PSF, shot, read noise, quantisation (seeded)
        radiance = noise.apply(radiance, noise_model, origin=noise_origin)
    if crop is not None:
        rendered, radiance, cam_info = _crop_render(rendered, radiance, crop, cam_info)
    valid = rendered.alpha > 0.5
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
    white = np.asarray(il.direct) / math.pi
    rgb8, how = outputs.preview_srgb(radiance, bands.centers_um, white,
                                     exposure_ev=cfg["output"]["preview_exposure_ev"])
    meta = metadata(cfg, block, bands, il, entries, to_sun, cam_info, rendered,
                    atmosphere={"transmittance": [float(x) for x in T], "path_radiance": [float(x) for x in Lp]},
                    dn_cfg=dn_cfg, preview_how=how)
    meta["noise"] = noise_model
    files = {"exr": cfg["output"]["exr"], "json": cfg["output"]["json"], "preview": cfg["output"]["preview"]}
    gis_cfg = None
    if gis:
        from ..core import cog, stac
        georef, why = cog.ortho_georef(dem, cam_info, position=rendered.position, valid=valid)
        gis_cfg = {"georef": georef, "reason": why, "datetime_utc": stac.rfc3339(cfg["sun"].get("time_utc"))}
    return outputs.write_outputs(out_dir, files, radiance=radiance, band_names=bands.names, layers=layers,
                                 metadata=meta, preview_rgb8=rgb8, dn=dn, run=run,
                                 exr_compression=cfg["output"].get("exr_compression", "piz"), threads=cfg["render"]["threads"],
                                 gis=gis_cfg)


def adaptive_tools():
    """What blender.adaptive.render_accuracy uses of this module and blender.deferred."""
    import types

    from .deferred import render_buffers, sky_view_sampler
    return types.SimpleNamespace(build=build, Progress=Progress, terrain_spacing=terrain_spacing,
                                 render_buffers=render_buffers, sky_view_sampler=sky_view_sampler)


def raster_choice(prep: Prepared) -> tuple[bool, str]:
    """(use the raster method, why) for a prepared scene (core.raster.applies; method "raster"
    where it cannot apply raises SSMCInputError naming [render] method). No bpy."""
    from ..core import raster
    sc = prep.scene
    method, _why = choose_method(sc["render"], file=sc.path)
    if method not in ("raster", "deferred") or prep.camera_bounds is not None:   # a tile: its own path
        if method == "raster":
            raise SSMCInputError("method 'raster' renders a whole grid, not a tile of a tiled Cycles job",
                                 file=sc.path, entry="[render]", field="method")
        return False, ""
    requested = method == "raster"
    if not requested and sc["render"].get("method", "auto") != "auto":
        return False, ""
    ok, why = raster.applies(sc, prep.dem, prep.gsd_m, requested=requested)
    if requested and not ok:
        raise SSMCInputError(f"method 'raster' cannot be honoured: {why.split(': ', 1)[-1]} (use method "
                             "'auto' or 'deferred')", file=sc.path, entry="[render]", field="method")
    return ok, why


def render_raster_scene(prep: Prepared, out_dir, why: str, *, stream=None, progress=None,
                        gis: bool = True) -> dict:
    """The `render` command by the raster method (core.raster): no Blender process, bpy never
    imported. The image is the terrain mesh's grid (the DEM decimated to the camera's GSD, cropped
    to its valid samples), one pixel per post; outputs as every render (finish: EXR, render.json,
    preview, DN, noise). Returns the paths."""
    from ..core import raster
    from ..core.atomic import output_run
    stream = stream if stream is not None else sys.stderr
    t0 = time.perf_counter()
    sc = prep.scene
    block = scene_block(sc)
    if block.get("dem"):
        from ..core.classify_inputs import dem_record
        block["dem"] = dem_record(prep.dem, block["dem"]["sha256"])
    target = sc["terrain"]["target_gsd_m"] or prep.gsd_m
    grid, codes, fac = raster.raster_grid(prep.dem, prep.classmap, target)
    if codes is None:
        codes = np.where(np.isfinite(grid.elevation_m), prep.codes[0], -1).astype(np.int64)
    dx, dy = (abs(float(v)) for v in grid.pixel_size_m)
    ny, nx = grid.elevation_m.shape
    r = sc["render"]
    from ..core.outputs import describe_estimate, estimate_render
    est = estimate_render(nx, ny, len(prep.bands), r["samples"], threads=r["threads"],
                          dn=sc["sensor"]["dn"]["enabled"], method="raster")
    if est["over"] and not r["allow_large"]:     # the grid, not the camera's resolution, is the image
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
    with output_run(out_dir, what="render") as run:
        res = raster.render_raster(grid.elevation_m, codes, (dx, dy), prep.params, bands=prep.bands,
                                   direct=prep.illumination.direct, sky=prep.illumination.sky, to_sun=prep.to_sun,
                                   to_view=prep.to_view, x_m=grid.x_m, y_m=grid.y_m, h_function=r["h_function"],
                                   temperature_k=sc["sensor"]["temperature_k"], sun_angle_deg=sc["sun"]["angle_deg"],
                                   threads=r["threads"], precision=r.get("band_precision", "float32"),
                                   chunks=chunks)
        info = res.info
        print(f"ssmc render: {nx}x{ny} px, {len(prep.bands)} bands in {info['seconds']:.1f} s ({info['arrays']}, "
              f"{info['blocks']} block(s), halo {info['halo_posts']} posts, shadow search "
              f"{info['shadow_search_m']:.0f} m, far field {', '.join(info['far_field']) or 'none'})",
              file=stream, flush=True)
        rendered = BandRender(radiance=res.radiance, alpha=res.alpha, normal=res.normal, position=res.position,
                              code=res.code, pass_seconds=[info["seconds"]],
                              passes=[{"bands": list(prep.bands.names), "seconds": info["seconds"],
                                       "raster": info}],
                              method={"method": "raster", "method_reason": why,
                                      "engine": "none: core.raster on the DEM grid (no Blender process)",
                                      "device": "CPU", "band_precision": r.get("band_precision", "float32")},
                              layers=res.layers)
        cam = sc["camera"]
        x0, y0 = float(np.asarray(grid.x_m).ravel()[0]), float(np.asarray(grid.y_m).ravel()[0])
        cam_info = {"projection": "orthographic", "view_zenith_deg": cam["view_zenith_deg"],
                    "view_azimuth_deg": cam["view_azimuth_deg"], "to_view_world": [float(x) for x in prep.to_view],
                    "resolution_px": [int(nx), int(ny)], "gsd_m": float(max(dx, dy)),
                    "gsd_note": "the DEM grid's post spacing (orthorectified: pixels on the ground, row 0 north)",
                    "grid": {"spacing_m": [dx, dy], "first_post_m": [x0, y0], "decimation": [int(fac[0]), int(fac[1])],
                             "pixel": "one post of the terrain mesh's grid (pixel centre = post)"},
                    "terrain_gsd_m": target}
        paths = finish(out_dir, rendered, sc.data, block, prep.bands, prep.illumination, prep.entries,
                       prep.to_sun, prep.to_view, cam_info, run=run, dem=prep.dem, gis=gis)
    if progress is not None:
        progress(1.0, "raster: written")
    print(f"ssmc render: wrote {', '.join(str(p) for p in paths.values())} "
          f"in {time.perf_counter() - t0:.1f} s total", file=stream, flush=True)
    return paths


def render_scene_file(scene_cfg, out_dir, *, progress=None, stream=None, prepared=None, verify=False,
                      gis: bool = True) -> dict:
    """The `render` command: scene -> EXR + render.json + preview in `out_dir` (and the GIS outputs of
    `finish` unless gis is False), built in the current Blender scene. Returns the paths. `prepared`:
    the result of `prepare(scene_cfg)` if done already. With `[render] accuracy` the adaptive render
    (blender.adaptive.render_accuracy) runs; `verify`: it also measures its error against a reference
    render of a pixel sample (render.json)."""
    prep = prepared or prepare(scene_cfg)   # all input errors are raised here: nothing built or written
    from ..core.methodchoice import check_accuracy
    check_accuracy(prep.scene["render"], file=prep.scene.path)   # refused before any method runs
    use_raster, why = raster_choice(prep)
    if use_raster:                          # core.raster: no Blender process, bpy never imported
        return render_raster_scene(prep, out_dir, why, stream=stream, progress=progress, gis=gis)
    import bpy

    from ..core.atomic import output_run
    from ..core.outputs import describe_estimate, estimate_render
    stream = stream if stream is not None else sys.stderr
    t0 = time.perf_counter()
    block = scene_block(prep.scene)          # the user's scene (hash), before an automatic choice
    if block.get("dem") and prep.camera_bounds is None:   # the whole DEM (a tile's is a window)
        from ..core.classify_inputs import dem_record
        block["dem"] = dem_record(prep.dem, block["dem"]["sha256"])
    from ..core.methodchoice import check_accuracy
    budget = check_accuracy(prep.scene["render"], file=prep.scene.path)   # refused before anything
    sc = prep.scene
    print(f"ssmc render: scene {sc['name']!r} hash {block['hash'][:12]}, {len(prep.bands)} bands, "
          f"codes {prep.codes}", file=stream, flush=True)
    if getattr(prep.classmap, "info", None):     # a class map on another CRS / grid: say how it met the DEM
        from ..core.dem import classmap_notes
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
                           prep.entries, prep.to_sun, prep.to_view, cam_info, run=run, dem=prep.dem, gis=gis)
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
                       noise_origin=prep.noise_origin, crop=prep.crop)
    print(f"ssmc render: wrote {', '.join(str(p) for p in paths.values())} "
          f"in {time.perf_counter() - t0:.1f} s total", file=stream, flush=True)
    return paths
