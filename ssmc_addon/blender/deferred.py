"""Cycles side of the deferred method: the band-independent point-sample buffers, rendered once.

`render_buffers(scene, k, workdir=None)` renders the prepared scene (terrain with `SSMC_<code>` materials, the
SSMC sun and camera) once at k x the resolution with 1 sample per buffer pixel (`point_sampling`),
so every buffer pixel is one point sample at its centre -- k x k point samples per image pixel,
a regular grid (`point_sampling`'s `jitter` draws them inside their buffer pixels instead: measured
in docs/benchmarks.md round 7 and not used by any render). For that one render every SSMC material slot
holds a white Lambertian "SSMC buffer <code>" material (pass_index = code, so the Material Index
pass is the code) and the sun lamp is white with strength 1 (W m^-2): the Combined pass is then
<mu0 vis>/pi (Cycles' cast shadows, the scene's sun disc), i.e. S/pi with S the sun factor of
core.render.deferred. Normal, Position and Material Index passes give the rest. Everything swapped is
restored afterwards (also on error) and the buffer materials are removed.
The band arithmetic is core.render.deferred.shade; blender.render.render_deferred joins the two.
"""
from __future__ import annotations

import math
import os

import numpy as np

#: the box pixel filter's width in point-sampling mode (Cycles' minimum, px). Measured in round 7
#: (benchmarks/bench_accuracy_rate.py --aliasing): Cycles draws no offset for a pixel's sample 0 --
#: it is at the pixel's centre whatever the filter -- and its box filter is 1 px wide whatever
#: filter_width says; the points are at the centres because the render has 1 sample
POINT_FILTER_WIDTH_PX = 0.01
BUFFER_MATERIAL_PREFIX = "SSMC buffer "


class point_sampling:
    """Context: render at k x the resolution, 1 sample, box filter POINT_FILTER_WIDTH_PX (each
    buffer pixel is one point sample, at its centre); restores the scene's settings on exit.

    `jitter` (buffer px; None: at the centres, what every render uses): instead each point drawn
    inside its buffer pixel by Cycles' pixel filter from the scene's seed -- 1 (the box filter):
    uniform in the buffer pixel, a stratified jittered sample; below 1 Cycles' Gaussian filter of
    that width -- by rendering only sample 1 of 2 (Cycles' sample subset), as sample 0 is never
    jittered. Measured, not adopted (docs/benchmarks.md round 7): on the held-out scenes the box
    jitter's pixel means are 1.2-5.3x further from a 1024-sample reference than the centre grid's
    at 4-64 samples (steep at 4: 0.96-1.01x), the 0.25 px Gaussian's up to 1.5x (steep at 4:
    0.83-0.87x, still worse than 1 sample there). Cycles writes its Position and Material Index
    passes at sample 0 only, so `render_buffers` reads them from AOVs there (`buffer_aovs`)."""

    def __init__(self, scene, k: int, jitter: float | None = None):
        self.scene, self.k = scene, int(k)
        self.jitter = None if jitter is None else float(jitter)
        if self.jitter is not None and not 0.0 < self.jitter <= 1.0:
            raise ValueError(f"point jitter is a width in (0, 1] buffer px, not {jitter}")

    def __enter__(self):
        rs, cy = self.scene.render, self.scene.cycles
        self.saved = (rs.resolution_x, rs.resolution_y, cy.samples, cy.pixel_filter_type, cy.filter_width)
        self.saved_sub = tuple(getattr(cy, a) for a in self._SUBSET_ATTRS)
        rs.resolution_x, rs.resolution_y = rs.resolution_x * self.k, rs.resolution_y * self.k
        from .scene_setup import apply_render_region
        apply_render_region(self.scene)          # a tile's region of the frame, at k x the resolution
        cy.samples = 1
        cy.pixel_filter_type = "BOX"
        cy.filter_width = POINT_FILTER_WIDTH_PX
        cy.use_sample_subset = False
        if self.jitter is not None:
            cy.pixel_filter_type = "BOX" if self.jitter == 1.0 else "GAUSSIAN"
            cy.filter_width = self.jitter
            cy.use_animated_seed, cy.auto_scrambling_distance, cy.scrambling_distance = False, False, 1.0
            cy.samples = 2
            cy.use_sample_subset, cy.sample_offset, cy.sample_subset_length = True, 1, 1
        return self

    _SUBSET_ATTRS = ("use_sample_subset", "sample_offset", "sample_subset_length", "use_animated_seed",
                     "auto_scrambling_distance", "scrambling_distance")

    def __exit__(self, *exc):
        rs, cy = self.scene.render, self.scene.cycles
        rs.resolution_x, rs.resolution_y, cy.samples, cy.pixel_filter_type, cy.filter_width = self.saved
        for a, v in zip(self._SUBSET_ATTRS, self.saved_sub):
            setattr(cy, a, v)
        from .scene_setup import apply_render_region
        apply_render_region(self.scene)
        return False


def _buffer_material(code: int):
    import bpy
    from . import compat
    name = f"{BUFFER_MATERIAL_PREFIX}{code}"
    mat = bpy.data.materials.get(name) or bpy.data.materials.new(name)
    mat.pass_index = int(code)
    tree = compat.set_material_use_nodes(mat)
    tree.nodes.clear()
    out = tree.nodes.new("ShaderNodeOutputMaterial")
    d = tree.nodes.new("ShaderNodeBsdfDiffuse")
    d.inputs["Color"].default_value = (1.0, 1.0, 1.0, 1.0)
    d.inputs["Roughness"].default_value = 0.0          # Lambert, as the SSMC materials' Diffuse BSDF
    tree.links.new(d.outputs[0], out.inputs["Surface"])
    # the jittered render's position and code (AOVs: Cycles writes its Position and Material Index
    # passes at sample 0 only; an AOV at every sample)
    geo = tree.nodes.new("ShaderNodeNewGeometry")
    pos = tree.nodes.new("ShaderNodeOutputAOV")
    pos.aov_name = AOV_POSITION
    tree.links.new(geo.outputs["Position"], pos.inputs["Color"])
    idx = tree.nodes.new("ShaderNodeOutputAOV")
    idx.aov_name = AOV_CODE
    idx.inputs["Value"].default_value = float(code)
    return mat


#: the buffer materials' AOVs (world position, m; SSMC code) read where the points are jittered
AOV_POSITION, AOV_CODE = "ssmc_position", "ssmc_code"


class buffer_aovs:
    """Context: the view layer has the AOVs AOV_POSITION (colour) and AOV_CODE (value); the ones
    it adds are removed on exit."""

    def __init__(self, scene):
        self.vl = scene.view_layers[0]

    def __enter__(self):
        self.added = []
        for name, typ in ((AOV_POSITION, "COLOR"), (AOV_CODE, "VALUE")):
            if self.vl.aovs.get(name) is None:
                a = self.vl.aovs.add()
                a.name, a.type = name, typ
                self.added.append(name)
        return self

    def __exit__(self, *exc):
        for name in reversed(self.added):
            a = self.vl.aovs.get(name)
            if a is not None:
                self.vl.aovs.remove(a)
        return False


class buffer_materials:
    """Context: every mesh slot holding an SSMC material (custom property ssmc_code) holds the
    white buffer material of its code; the sun lamp `sun_name` is white, strength 1. Restored
    (and the buffer materials removed) on exit."""

    def __init__(self, scene, sun_name: str):
        self.scene, self.sun_name = scene, sun_name

    def __enter__(self):
        import bpy
        self.swapped, self.made = [], {}
        try:
            for ob in self.scene.objects:
                if ob.type != "MESH":
                    continue
                mats = ob.data.materials
                for i, m in enumerate(mats):
                    if m is None or "ssmc_code" not in m:
                        continue
                    code = int(m["ssmc_code"])
                    if code not in self.made:
                        self.made[code] = _buffer_material(code)
                    self.swapped.append((mats, i, m))
                    mats[i] = self.made[code]
            sun = bpy.data.objects.get(self.sun_name)
            if sun is None or sun.type != "LIGHT":
                raise RuntimeError(f"no '{self.sun_name}' lamp in the scene (blender.scene_setup.setup_sun)")
            self.sun = sun.data
            self.sun_saved = (tuple(sun.data.color), float(sun.data.energy))
            sun.data.color = (1.0, 1.0, 1.0)
            sun.data.energy = 1.0
        except BaseException:
            self._restore()
            raise
        return self

    def _restore(self):
        import bpy
        for mats, i, m in reversed(self.swapped):
            mats[i] = m
        self.swapped = []
        for mat in self.made.values():
            bpy.data.materials.remove(mat)
        self.made = {}
        if getattr(self, "sun_saved", None) is not None:
            self.sun.color, self.sun.energy = self.sun_saved
            self.sun_saved = None

    def __exit__(self, *exc):
        self._restore()
        return False


def render_buffers(scene, k: int, *, sun_name: str = "SSMC Sun", workdir=None, jitter: float | None = None,
                   exr_codec: str = "ZIP"):
    """core.render.deferred.Buffers of the prepared scene (module doc). Renders once. The buffer EXR goes
    to a `core.files.atomic.private_tempdir` in `workdir` (the render's run folder; default: the system
    temporary folder), removed on every exit path. `jitter`: point_sampling's (None: the centres).
    `exr_codec`: that EXR's compression (lossless: the same buffers; the adaptive render's many small
    renders write "NONE", half the write and read CPU time: docs/benchmarks.md round 8)."""
    from ..core.files.atomic import private_tempdir
    from ..core.render.deferred import Buffers
    from .cycles_io import read_pass_exr, render_still_to
    import contextlib
    jit = jitter is not None
    with private_tempdir(prefix="ssmc_buffers_", dir=workdir) as tmp:
        path = os.path.join(tmp, "buffers.exr")
        with buffer_materials(scene, sun_name), point_sampling(scene, k, jitter), \
                (buffer_aovs(scene) if jit else contextlib.nullcontext()):
            render_still_to(scene, path, codec=exr_codec)
        px = read_pass_exr(path, aovs=(AOV_POSITION, AOV_CODE) if jit else ())
    if jit:
        px["position"], px["index"] = px[AOV_POSITION][..., :3], px[AOV_CODE]
    comb = px["combined"]
    alpha = comb[..., 3]
    cov = alpha > 0.5
    idx = px.get("index")
    code = np.where(cov, np.rint(idx), -1).astype(np.int64) if idx is not None else np.where(cov, 0, -1)
    nan3 = np.full(alpha.shape + (3,), np.nan)
    return Buffers(normal=px.get("normal", nan3), position=px.get("position", nan3), code=code,
                   sun=math.pi * comb[..., 0], alpha=alpha, k=int(k))


def buffers_and_sky_view(scene, job, samples: int, sky_view, prog, step1: str, workdir=None):
    """The common start of every band-from-buffers method (render_deferred, blender.rungs' cheap
    rungs), inside the caller's 2-step blender.cycles_io.Progress: step 0 renders the buffers
    (render_buffers at k = core.render.deferred.supersample_factor(samples)); step 1, named `step1`, begins
    with the sky-view factor V_d sampled at each covered point sample's world position (m) by
    sky_view[0] (see render_deferred). Returns (k, buffers, seconds of the buffer render, V_d
    ((K ny, K nx), NaN off terrain; None where V_d = 1: no function or no sky light), description
    of V_d, time.perf_counter() at the start of step 1)."""
    import time
    from ..core.render.deferred import supersample_factor
    k = supersample_factor(samples)
    prog.step(0, f"buffers: 1 Cycles render at {k}x{k} point samples per pixel")
    t = time.perf_counter()
    buf = render_buffers(scene, k, sun_name=job.sun_name, workdir=workdir)
    t_buf = time.perf_counter() - t
    prog.step(1, step1)
    t1 = time.perf_counter()
    vd = None
    vd_fn, vd_how = sky_view if sky_view is not None else (None, "none: V_d = 1")
    if not np.any(np.asarray(job.sky) > 0):
        vd_fn, vd_how = None, "no sky light"
    if vd_fn is not None:
        cov = buf.alpha > 0.5
        vd = np.full(buf.alpha.shape, np.nan)
        vd[cov] = vd_fn(buf.position[cov])
    return k, buf, t_buf, vd, vd_how, t1


def render_deferred(scene, job, *, samples: int, h_function: str, to_view=None, camera_location=None,
                    sky_view=None, reason: str = "deferred", threads: int = 1, progress=None, stream=None,
                    workdir=None, precision: str = "float32"):
    """Every band of `job` (blender.render.BandJob; job.params: code -> HapkeParams over all bands)
    from one buffer render: returns a blender.render.BandRender. `sky_view` = (V_d(positions (m, 3))
    -> (m,), description) (blender.deferred.sky_view_sampler); V_d = 1 (an unoccluded sky) where the
    function is None. precision: the arithmetic of the per-band steps (core.render.deferred.shade; [render]
    band_precision), recorded in the returned method."""
    from ..core.render import deferred as core_deferred
    from ..core.render.renderplan import BandRender
    from .cycles_io import Progress
    prog = Progress(2, progress, stream)
    try:
        k, buf, t_buf, vd, vd_how, _t1 = buffers_and_sky_view(
            scene, job, samples, sky_view, prog, f"{len(job.bands)} bands from the buffers (core)", workdir)
        sh = core_deferred.shade(buf, job.params, direct=job.direct, sky=job.sky, to_sun=job.to_sun,
                                 to_view=to_view, camera_location=camera_location, h_function=h_function,
                                 temperature_k=job.temperature_k, bands=job.bands, sky_view=vd, threads=threads,
                                 precision=precision)
    except BaseException:
        prog.end("failed")
        raise
    prog.end(f"{len(job.bands)} bands from 1 buffer render")
    passes = [{"pass": 1, "buffers": "normal, position, material index, sun factor", "supersample": k,
               "buffer_px": [int(buf.alpha.shape[1]), int(buf.alpha.shape[0])], "seconds": round(t_buf, 3)},
              {"bands": list(job.bands.names), "seconds": round(sh.seconds, 3),
               "evaluations": sh.evaluations, "sky_view": vd_how}]
    layers = core_deferred.pixel_illumination(buf, job.to_sun, vd)     # classify's layers (issue #16)
    return BandRender(radiance=sh.radiance, alpha=sh.alpha, normal=sh.normal, position=sh.position,
                      code=sh.code, pass_seconds=[t_buf, sh.seconds], passes=passes,
                      method={"method": "deferred", "method_reason": reason, "supersample": k,
                              "band_precision": precision}, layers=layers)


#: horizon search (core.terrain.skyview.horizon_angles) for the sky term: sectors, step growth (core.terrain.skyview,
#: shared with the raster method core.render.raster), and the truncation tolerance of the search distance
from ..core.terrain.skyview import SKY_AZIMUTHS, SKY_GROWTH  # noqa: E402,F401
from ..core.terrain.skyview import RENDER_HALO_TOLERANCE as SKY_HALO_TOLERANCE  # noqa: E402  (0.01)


def mesh_grid_sky_view(prep, terrain_gsd_m=None, *, stream=None):
    """(grid DEM, V_d (ny, nx), core.terrain.skyview.GridGeometry, description) on the grid the terrain mesh
    is built from (core.terrain.dem.mesh_grid at `terrain_gsd_m`, the grid blender.terrain.build_terrain
    meshes: one mesh vertex per valid sample, row-major): core.terrain.skyview's horizons with the grid's own
    central-difference normals. None for the flat plane (V_d = 1)."""
    import sys
    import time
    if prep.scene.flat:
        return None
    from ..core.terrain import skyview
    from ..core.terrain.dem import mesh_grid
    t = time.perf_counter()
    dem, _cm, _k, _crop = mesh_grid(prep.dem, terrain_gsd_m)
    z = dem.elevation_m
    spacing = tuple(abs(float(v)) for v in dem.pixel_size_m)
    relief = float(np.nanmax(z) - np.nanmin(z))
    dist = skyview.sky_search_distance_m(relief, z.shape, spacing, SKY_HALO_TOLERANCE)
    if getattr(prep, "sky_max_distance_m", None) is not None:
        dist = float(prep.sky_max_distance_m)      # a tile: the whole job's distance (core.scale.scaleout)
    vd = skyview.sky_view_factor(z, spacing, n_azimuth=SKY_AZIMUTHS, max_distance_m=dist, growth=SKY_GROWTH)
    how = (f"dem: core.terrain.skyview on the {z.shape[1]}x{z.shape[0]} mesh grid, {SKY_AZIMUTHS} azimuths, "
           f"search {dist:.0f} m (growth {SKY_GROWTH})")
    print(f"ssmc render: sky-view factor in {time.perf_counter() - t:.1f} s ({how})",
          file=stream if stream is not None else sys.stderr, flush=True)
    return dem, vd, skyview.GridGeometry.from_dem(dem), how


def sky_view_sampler(prep, terrain_gsd_m=None, *, stream=None):
    """(V_d(positions (m, 3)) -> (m,), description) for a prepared scene (blender.render.Prepared):
    `mesh_grid_sky_view` interpolated bilinearly at each sample's world position
    (core.terrain.skyview.sample_grid) -- the field the shader path reads per vertex with sky_view "dem".
    The flat calibration plane returns (None, ...): V_d = 1 exactly there."""
    mg = mesh_grid_sky_view(prep, terrain_gsd_m, stream=stream)
    if mg is None:
        return None, "flat plane: V_d = 1"
    from ..core.terrain import skyview
    _dem, vd, grid, how = mg

    def at(position):
        return np.clip(skyview.sample_grid(vd, position[..., 0], position[..., 1], grid), 0.0, 1.0)
    return at, how + ", bilinear at each sample"


def write_sky_view_attribute(ob, prep, terrain_gsd_m=None, *, stream=None) -> str:
    """Store V_d per vertex on the terrain mesh `ob` as the FLOAT POINT attribute
    core.shading.shaderparams.SKY_VIEW_ATTRIBUTE (`mesh_grid_sky_view`; 1 on the flat plane), read by the
    shaders' sky term with [render] sky_view "dem". Returns a description."""
    from ..core.shading.shaderparams import SKY_VIEW_ATTRIBUTE
    mesh = ob.data
    mg = mesh_grid_sky_view(prep, terrain_gsd_m, stream=stream)
    if mg is None:
        vd = np.ones(len(mesh.vertices))
        how = "flat plane: V_d = 1"
    else:
        dem, grid_vd, _grid, how = mg
        vd = grid_vd[np.isfinite(dem.elevation_m)]          # one vertex per valid sample, row-major
        if vd.size != len(mesh.vertices):
            raise RuntimeError(f"sky view: {vd.size} grid samples for {len(mesh.vertices)} mesh vertices")
        how += ", per vertex"
    attr = mesh.attributes.get(SKY_VIEW_ATTRIBUTE)
    if attr is not None:
        mesh.attributes.remove(attr)
    attr = mesh.attributes.new(SKY_VIEW_ATTRIBUTE, "FLOAT", "POINT")
    attr.data.foreach_set("value", np.asarray(vd, np.float32).ravel())
    return how
