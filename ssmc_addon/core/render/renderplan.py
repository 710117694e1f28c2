"""The render plan, bpy-free: what a render does, decided before Blender is touched.

The Blender layer executes the plan and only produces buffers (issues #13 item 4, #26 item 1).
Inputs: `prepare(scene)` loads and validates every input (DEM or its window for a region of
interest / a mosaic of tiles, class map, library entries resampled to the bands, illumination,
sun and view vectors, the orthographic GSD `default_gsd`) into a `Prepared`; bad input raises
SSMCInputError before any datablock or file exists. Mesh: `mesh_target_gsd(prep)` the spacing the
terrain mesh is decimated for (its grid: core.terrain.dem.mesh_grid), `terrain_spacing(prep, target)`
the geometry block's record of it. Job: `BandJob` (bands, per-band direct and sky irradiance, sun,
entries, shader settings; `job_for` builds it from a resolved scene), the per-pass band grouping
(`pass_groups`, `pass_inputs`), the result container (`BandRender`). Provenance: `library_provenance`,
`library_version` (the scene block: core.render.scene.scene_block). The method and its reason: core.render.rendermethods.choose_method;
what is done with the result: core.render.renderrun.finish.
"""
from __future__ import annotations

import os
from dataclasses import dataclass, field

import numpy as np

from ...errors import SSMCInputError
from .rendermethods import sky_view_of
from ..shading.shaderparams import ShaderSettings

RADIANCE_UNIT = "W m^-2 sr^-1 um^-1"


@dataclass
class BandJob:
    """What to render: bands (core.physics.spectral.BandSet), per-band direct J and sky irradiance
    (W m^-2 um^-1), the unit vector to the sun, library entries by code, shader settings
    (`core.shading.shaderparams.ShaderSettings`; a mapping of its fields is converted, and so validated,
    once here)."""
    bands: object
    direct: np.ndarray
    sky: np.ndarray
    to_sun: np.ndarray
    entries: dict
    settings: ShaderSettings = field(default_factory=ShaderSettings)
    temperature_k: float | None = None
    params: dict = field(default_factory=dict)   # code -> HapkeParams over all bands (validated)
    sun_name: str = "SSMC Sun"                   # the Sun lamp object that carries J per pass
    built: dict = field(default_factory=dict)    # code -> terms of the tree built in this job

    def __post_init__(self):
        self.settings = ShaderSettings.from_any(self.settings)


@dataclass
class BandRender:
    """Render result: `radiance` (ny, nx, nb) float64 ground-leaving radiance (W m^-2 sr^-1 um^-1),
    `alpha` (ny, nx) coverage, `normal`/`position` (ny, nx, 3) world space, `code` (ny, nx) float
    (NaN off-terrain), per-pass timing."""
    radiance: np.ndarray
    alpha: np.ndarray
    normal: np.ndarray
    position: np.ndarray
    code: np.ndarray
    pass_seconds: list
    passes: list
    method: dict = field(default_factory=dict)   # method, method_reason (, supersample): render.json
    layers: dict = field(default_factory=dict)   # extra per-pixel layers (core.files.outputs.OPTIONAL_CHANNELS)


def pass_groups(nb: int) -> list[list[int]]:
    """Band indices per pass: [[0,1,2],[3,4,5],...]; ceil(nb/3) passes."""
    return [list(range(k, min(k + 3, nb))) for k in range(0, nb, 3)]


def _bandset3(bands, idx):
    """A 3-band BandSet for one pass (the last band repeated under a suffixed name to fill RGB)."""
    from ..physics.spectral import Band, BandSet
    sel = [bands[i] for i in idx]
    while len(sel) < 3:
        b = sel[-1]
        sel.append(Band(f"{b.name}~pad{len(sel)}", b.center_um, b.fwhm_um, srf=b.srf))
    return BandSet(sel)


def _pad3(a, idx):
    v = [float(a[i]) for i in idx]
    while len(v) < 3:
        v.append(v[-1])
    return v


def pass_inputs(job: BandJob, idx):
    """(bands3 BandSet, dict of per-channel band inputs) for the pass holding band indices `idx`."""
    b3 = _bandset3(job.bands, idx)
    inputs = {"direct_w_m2_um": _pad3(job.direct, idx), "sky_w_m2_um": _pad3(job.sky, idx),
              "wavelength_um": [float(b.center_um) for b in b3], "temperature_k": job.temperature_k,
              "bands": b3}
    return b3, inputs


@dataclass
class Prepared:
    """Everything loaded and validated before Blender is touched."""
    scene: object
    bands: object
    illumination: object
    library: object
    entries: dict
    params: dict
    dem: object
    classmap: object
    codes: list
    to_sun: np.ndarray
    to_view: np.ndarray
    gsd_m: float | None
    # a tile of a tiled job (core.scale.scaleout): the camera frames these (lo, hi) world bounds (m)
    # instead of the terrain's, and the sky-view horizon search uses the whole job's distance (m)
    camera_bounds: tuple | None = None
    sky_max_distance_m: float | None = None
    # a tile: (row, column) of its rendered image's first pixel in the whole image (the noise's
    # global pixel coordinates, core.sensing.noise.apply) and the (row0, col0, height, width) of the
    # rendered image kept after the noise (the rest is the PSF's halo)
    noise_origin: tuple = (0, 0)
    crop: tuple | None = None
    # a tile: the whole image's camera ({"resolution": [W, H] px, "camera_bounds": the untiled (lo, hi)
    # (m), "region_px": [col0, row0, w, h] rendered}): Cycles renders only the region of that frame
    # (a render border), so every ray is the untiled render's (blender.scene_setup.set_render_region)
    camera_frame: dict | None = None


def _flat_dem(size_m: float):
    from ..terrain.dem import DEM
    h = size_m / 2.0
    x = np.array([[-h, h]])
    y = np.array([[h], [-h]])
    return DEM(elevation_m=np.zeros((2, 2)), x_m=x, y_m=y, crs="LOCAL", origin=(0.0, 0.0),
               pixel_size_m=(size_m, size_m),
               georef={"local_crs": "LOCAL", "note": "flat calibration plane"}, source=None)


def _dem_bounds(dem):
    x, y = dem.xy()
    z = dem.elevation_m
    ok = np.isfinite(z)
    lo = np.array([x[ok].min(), y[ok].min(), float(np.nanmin(z))])
    hi = np.array([x[ok].max(), y[ok].max(), float(np.nanmax(z))])
    return lo, hi


def library_provenance(entries: dict) -> dict:
    """Per used entry: name, class, layer, file and the file's SHA-256 (the entry's version). The
    file is read as the library reads it (a regular file of at most library.MAX_FILE_BYTES): one
    replaced since it was loaded by a FIFO, a device or a huge file is an SSMCInputError naming
    it (its hash was read unbounded, or left out for a FIFO); a file gone since has no hash."""
    import hashlib
    from ..files.textread import read_bytes_bounded
    from ..materials.library import MAX_FILE_BYTES
    out = {}
    for code, e in entries.items():
        sha = None
        if e.source_file is not None and os.path.lexists(e.source_file):
            raw = read_bytes_bounded(e.source_file, max_bytes=MAX_FILE_BYTES, entry=code,
                                     what="library entry file")
            sha = hashlib.sha256(raw).hexdigest()
        out[str(code)] = {"name": e.name, "class": e.klass, "layer": e.layer,
                          "source_file": None if e.source_file is None else str(e.source_file), "sha256": sha}
    return out


def library_version(provenance: dict) -> str:
    """One SHA-256 over the used entries' (code, file SHA-256): changes when any used entry changes."""
    import hashlib
    h = hashlib.sha256()
    for code in sorted(provenance, key=int):
        h.update(f"{code}:{provenance[code]['sha256']};".encode())
    return h.hexdigest()


def job_for(cfg: dict, bands, il, entries, to_sun, params=None) -> BandJob:
    r = cfg["render"]
    return BandJob(bands=bands, direct=il.direct, sky=il.sky, to_sun=np.asarray(to_sun), entries=entries,
                   params=params or {},
                   settings=ShaderSettings(method=r["shader_method"], h_function=r["h_function"],
                                           prune_tol=r["prune_tolerance"], lut_tol=r["lut_tolerance"],
                                           sky=bool(np.any(np.asarray(il.sky) > 0)),
                                           sky_view=sky_view_of(r)),
                   temperature_k=cfg["sensor"]["temperature_k"])


def default_gsd(cam_cfg, bounds) -> float:
    """Orthographic GSD (m) that fits the terrain box `bounds` ((lo, hi) world corners, m) in the
    image (the rule blender.scene_setup.setup_camera frames by)."""
    from ..physics.geometry import image_axes, view_vector
    lo, hi = bounds
    v = view_vector(cam_cfg["view_zenith_deg"], cam_cfg["view_azimuth_deg"])
    xc, yc, _zc = image_axes(v)
    corners = np.array([[a, b, c] for a in (lo[0], hi[0]) for b in (lo[1], hi[1]) for c in (lo[2], hi[2])])
    resx, resy = cam_cfg["resolution"]
    return max(float(np.ptp(corners @ xc)) / resx, float(np.ptp(corners @ yc)) / resy)


def prepare(scene_cfg, *, dem=None, classmap=None) -> Prepared:
    """Load and validate every input of a scene (bpy-free: bad input raises SSMCInputError before
    any Blender datablock or file exists). `dem` / `classmap`: already read (a tile's window,
    core.scale.scaleout) instead of reading [terrain]."""
    from ..terrain import dem as dem_mod
    from ..physics.illumination import scene_illumination
    from ..materials.library import load_library
    from ..terrain.demtiles import is_mosaic
    from ..physics.geometry import sun_vector, view_vector
    from ..sensing.sensor import to_bandset
    sc = scene_cfg
    file = sc.path
    bands = to_bandset(sc["sensor"]["resolved_bands"])
    illum = scene_illumination(sc, bands)
    lib = load_library(sc["library"]["paths"] or None, allow_shadow=sc["library"]["allow_shadow"])
    t = sc["terrain"]
    roi_view = None
    if not sc.flat and dem is None and (t.get("roi") is not None or is_mosaic(t["dem"])):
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


def _read_by_window(sc):
    """[terrain] roi (a region of interest in the DEM's CRS) or a DEM given as a mosaic of tiles,
    untiled: the job of one tile (core.scale.scaleout.plan_tiles with a 1 x 1 grid: the ROI's samples, or
    the DEM's valid box, and the halo of cast shadows and the sky search around them), read by
    window. Returns (DEM window, class map window or None, view): the camera frames the ROI (the
    tiled render's pixel grid), the image is the ROI at gsd_m ([camera] resolution set from it),
    the horizon search is the plan's. Orthographic nadir, deferred (core.scale.scaleout.check_camera)."""
    from ..scale.scaleout import plan_tiles, read_classmap_window, read_dem_window, tile_spec
    t = sc["terrain"]
    plan = plan_tiles(sc, (1, 1))
    tile = plan.tiles[0]
    dem = read_dem_window(t["dem"], tile.window)
    cm = read_classmap_window(t["classmap"], tile.window, dem) if t["classmap"] is not None else None
    from ..files.outputs import RENDER_BUDGET, describe_estimate, estimate_render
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


def terrain_spacing(prep: Prepared, target) -> dict:
    """The geometry block's mesh spacing as used: `terrain_target_gsd_m` the target the mesh was
    decimated for (m; the scene's target_gsd_m or, unset, the camera's GSD; None: the DEM's own
    posts), `terrain_gsd_m` the spacing of the mesh built (m: the DEM's post spacing times the
    integer decimation factor, core.terrain.dem.decimation_factor; None on the flat plane) and
    `terrain_decimation` the factor [ky, kx]."""
    if prep.scene.flat:
        return {"terrain_target_gsd_m": None, "terrain_gsd_m": None, "terrain_decimation": [1, 1]}
    from ..terrain.dem import decimation_factor
    ky, kx = decimation_factor(prep.dem, target)
    dx, dy = (abs(float(v)) for v in prep.dem.pixel_size_m)
    return {"terrain_target_gsd_m": None if target is None else float(target),
            "terrain_gsd_m": max(kx * dx, ky * dy), "terrain_decimation": [int(ky), int(kx)]}


def mesh_target_gsd(prep: Prepared):
    """The spacing (m) the terrain mesh is decimated for: [terrain] target_gsd_m, else the camera's
    GSD; None (the DEM's own posts) on the flat plane or where the DEM is already coarser than a
    pixel (core.terrain.dem.mesh_grid, blender.render.build)."""
    sc = prep.scene
    target = sc["terrain"]["target_gsd_m"]
    if target is None and not sc.flat:
        target = prep.gsd_m
        px = min(abs(float(prep.dem.pixel_size_m[0])), abs(float(prep.dem.pixel_size_m[1])))
        if target is not None and target <= px:
            target = None          # the DEM is already coarser than a pixel
    return target
