"""The adaptive render of `[render] accuracy` (issue #27): the deferred method estimating its own
error on the scene being rendered and refining until the estimate meets the budget.

`render_accuracy(prep, bscene, budget, ...)` (called by blender.render.render_scene_file inside the
output folder's run, so a refusal leaves nothing written):

1. Starting point: core.render.methodchoice.starting_guess -- the cheapest deferred rung of the bounds
   table within the budget whose measured conditions cover this scene, else the DEM's own mesh at
   4 samples per pixel. Only the mesh spacing and the samples are taken from it; H is exact.
2. Mesh: the DEM's own mesh is built (it frames the camera, as the reference's does). Where the
   starting mesh is coarser (its decimation factor > 1), it is built beside it and both are sampled
   at every pixel centre (1 point sample per pixel each, the same camera); the 99.5th percentile of
   the relative difference over the interior pixels is the mesh part of the estimate
   (core.render.accuracy). The coarse mesh is kept when that part is at most half the budget, else the
   render uses the DEM's own mesh (mesh part 0).
3. Pilot (`_pilot`), where its strips cost at most a 1-sample image (core.render.accuracy.pilot_rows,
   PILOT_KS: 16-sample strips from 104 x 104 px; 4-sample ones from 48 x 48 px measured in round 6 and off by default): 4 seeded
   strips of rows, the first at 1 sample and at the strips' samples, then (unless
   core.render.accuracy.pilot_hopeless or the cost rule pilot_unlikely stops it) the rest of the
   1-sample image and the other strips one at a time; a distribution-free 95 % upper confidence
   bound on the 1-sample image's p99 from the strips' pixels (core.render.accuracy.quantile_upper_bound
   of pilot_bounds at pilot_percentile: each strip pixel's reference error carried as 3.29 standard
   errors, its 0.1 % tail added to the percentile); within the budget, the render ends there; else
   step 4 (16-sample strips counted as pixels refined to 16 samples; 4-sample ones not reused).
4. Samples: the buffers of the chosen mesh at k x k point samples per pixel (k from the starting
   samples, at least 2), every sample shaded (core.render.deferred.shade per sample), the pixel mean and
   its standard error (from 16 samples the paired-strata one, core.render.accuracy.paired_strata_sem);
   the sampling part is core.render.accuracy.sampling_quantile over the interior
   pixels; at 4 samples a pixel whose curvature bound exists (core.render.accuracy.curvature_bound,
   from the whole sample grid's second differences; `pixel_stats(curvature=True)`) counts with the
   smaller of it and its standard error. While the sum of the parts is over the budget, the pixels whose own error may exceed
   what the budget leaves (core.render.accuracy.refine_mask) -- e.g. the glint material's -- are rendered
   again at the next k of core.render.accuracy.K_LEVELS (2, 4, 8, 16 per side: 4 ... 256 samples), in
   Cycles renders cropped to the boxes core.render.accuracy.refine_boxes chooses for them (render
   border; a render's fixed cost against its point samples), and only they are shaded. Other
   pixels keep their samples.
5. Stop when the estimate meets the budget; past k = 16 it exits 2 (SSMCInputError naming
   `[render] accuracy`) with the best estimate, the seconds spent and the samples per pixel the
   sampling part would need (its standard error falls as 1/sqrt(samples)).
6. `verify`: the refined reference (DEM mesh, exact H, float64, 64 point samples per pixel and 1024
   where the 64-sample mean's own error may exceed a quarter of the budget:
   core.render.accuracy.refined_reference_need) rendered on a pixel sample -- VERIFY_WINDOWS windows of
   VERIFY_WINDOW_PX px at seeded positions -- and core.render.pareto's error of the render against it
   over the windows' interior pixels (both grids' classes), per band, recorded beside the estimate.

render.json `render.auto` records the budget and the estimate per band with how each part was made,
the starting guess (and the table's SHA-256), the settings used (mesh spacing, H, precision, the
samples per pixel: how many pixels at each level, per material), every step's seconds, and the
verification.
"""
from __future__ import annotations

import sys
import time

import numpy as np

from ..errors import SSMCInputError

#: the verification's pixel sample: windows of this many pixels per side, at most this many windows
VERIFY_WINDOW_PX = 8
VERIFY_WINDOWS = 4
VERIFY_SEED = 27
#: point samples of one Cycles buffer render of the refinement (a box is split into strips above
#: it: 2^22 samples ~ 270 MB of buffers) and samples x bands shaded at a time (2^24 float64 = 128 MiB)
MAX_BUFFER_SAMPLES = 1 << 22
MAX_SHADE_ELEMENTS = 1 << 24
#: pixel rows of the neighbours shaded beside each chunk for the curvature bound (a pixel's stencil
#: reaches one pixel row out, its neighbours' terms one more: core.render.accuracy.curvature_bound)
CURVATURE_HALO = 2
#: refinement rounds at most (each raises the flagged pixels one level of core.render.accuracy.K_LEVELS)
MAX_ROUNDS = 12
#: the reference's point samples per pixel side (64 samples: core.render.pareto, bench_pareto)
REFERENCE_K = 8


class _border:
    """Context: Cycles renders only the pixel box [x0, x1) x [y0, y1) (rows from the top), cropped;
    restores the scene's border settings on exit. The fractions are placed a quarter of a buffer
    pixel inside so that Blender's rounding lands on the box's pixel edges at k x the resolution."""

    def __init__(self, scene, box, k):
        self.scene, self.box, self.k = scene, box, int(k)

    def __enter__(self):
        rs = self.scene.render
        self.saved = (rs.use_border, rs.use_crop_to_border, rs.border_min_x, rs.border_max_x,
                      rs.border_min_y, rs.border_max_y)
        if self.box is None:
            return self
        x0, x1, y0, y1 = self.box
        W, H, K = rs.resolution_x, rs.resolution_y, self.k
        rs.use_border = True
        rs.use_crop_to_border = True
        rs.border_min_x = (x0 * K + 0.25) / (W * K)
        rs.border_max_x = (x1 * K + 0.25) / (W * K)
        rs.border_max_y = 1.0 - (y0 * K - 0.25) / (H * K)
        rs.border_min_y = 1.0 - (y1 * K - 0.25) / (H * K)
        return self

    def __exit__(self, *exc):
        rs = self.scene.render
        (rs.use_border, rs.use_crop_to_border, rs.border_min_x, rs.border_max_x, rs.border_min_y,
         rs.border_max_y) = self.saved
        return False


class _hold:
    """Context for the adaptive render's duration (round 8: work repeated between its Cycles renders):
    Cycles' persistent data on (`scene.render.use_persistent_data`: the synced scene -- BVH, shaders --
    kept from one buffer render to the next) and the white buffer materials swapped in once, at the
    first buffer render (`materials`; blender.deferred.buffer_materials, whose per-render swap inside
    render_buffers then finds nothing to swap), instead of once per render. `release` puts the SSMC
    materials back (before a mesh is removed; the next buffer render swaps again). On exit both are
    restored (the persistent data freed by turning it off where it was off). Same point samples:
    tests/render/test_accspeed_hold.py."""

    def __init__(self, scene, tools):
        self.scene, self.tools, self.held = scene, tools, None

    def __enter__(self):
        self.saved_persistent = bool(self.scene.render.use_persistent_data)
        self.scene.render.use_persistent_data = True
        return self

    def materials(self, sun_name):
        if self.held is None and getattr(self.tools, "buffer_materials", None) is not None:
            held = self.tools.buffer_materials(self.scene, sun_name)
            held.__enter__()
            self.held = held

    def release(self):
        if self.held is not None:
            held, self.held = self.held, None
            held.__exit__(None, None, None)

    def __exit__(self, *exc):
        try:
            self.release()
        finally:
            self.scene.render.use_persistent_data = self.saved_persistent
        return False


class _Ctx:
    """What every step needs: the scene, the job, the view and the sky-view samplers per mesh;
    `hold` (a _hold, or None: each buffer render swaps the materials itself)."""

    #: round 8: shade_samples with `only` shades the selected samples alone (_shade_selected; the same
    #: values); False: the whole buffer with code -1 elsewhere, round 7's (benchmarks/bench_accuracy.py
    #: --profile's side-by-side)
    SHADE_SELECTED_ALONE = True
    #: round 8: the buffer EXR's compression (blender.deferred.render_buffers' exr_codec): uncompressed,
    #: as it is read back at once and removed ("ZIP": round 7's); lossless either way. Its size: 4 bytes x
    #: ~12 channels per point sample, at most ~200 MB for a refinement box (MAX_BUFFER_SAMPLES)
    EXR_CODEC = "NONE"

    def __init__(self, prep, bscene, job, cam_info, threads, precision, workdir, tools, hold=None):
        self.prep, self.bscene, self.job, self.cam_info, self.tools = prep, bscene, job, cam_info, tools
        self.threads, self.precision, self.workdir, self.hold = threads, precision, workdir, hold
        ortho = cam_info["projection"] == "orthographic"
        self.to_view = prep.to_view if ortho else None
        self.camera_location = None if ortho else cam_info["location_m"]
        self.seconds = {"cycles": 0.0, "shading": 0.0}

    def buffers(self, k, box=None, show=None, hide=()):
        """Point-sample buffers at k x k per pixel over `box` (None: the whole image), with the
        objects in `hide` left out of the render."""
        t = time.perf_counter()
        if self.hold is not None:
            self.hold.materials(self.job.sun_name)
        saved = [(ob, ob.hide_render) for ob in hide]
        try:
            for ob in hide:
                ob.hide_render = True
            with _border(self.bscene, box, k):
                buf = self.tools.render_buffers(self.bscene, k, sun_name=self.job.sun_name, workdir=self.workdir,
                                                **({"exr_codec": self.EXR_CODEC} if self.EXR_CODEC != "ZIP" else {}))
        finally:
            for ob, h in saved:
                ob.hide_render = h
        self.seconds["cycles"] += time.perf_counter() - t
        return buf

    def pixel_stats(self, buf, k, sky_view, only=None, precision=None, curvature=False):
        """(mean, sem, vd) per pixel of `buf` (k x k samples per pixel): shade_samples over chunks of
        pixel rows of at most MAX_SHADE_ELEMENTS samples x bands (bounded memory at any size and
        band count); vd the sky-view factor per sample (None where there is no sky light). With
        `curvature` (k = core.render.accuracy.CURVATURE_K) also (4th) each pixel's curvature bound
        (core.render.accuracy.curvature_bound; NaN where it falls back), each chunk shaded with
        CURVATURE_HALO pixel rows of its neighbours on either side so that the bound (a pixel's
        stencil and its neighbours' terms) is the same as on the whole image."""
        from ..core.render import accuracy as A
        from ..core.render import deferred as cd
        ny, nx = buf.alpha.shape[0] // k, buf.alpha.shape[1] // k
        nb = len(self.job.bands)
        mean = np.zeros((ny, nx, nb))
        sem = np.zeros((ny, nx, nb))
        curv = np.full((ny, nx, nb), np.nan) if curvature else None
        halo = CURVATURE_HALO if curvature else 0
        vd_all = None
        rows = max(1, MAX_SHADE_ELEMENTS // max(1, nx * k * k * nb))
        for r0 in range(0, ny, rows):
            r1 = min(ny, r0 + rows)
            h0, h1 = max(0, r0 - halo), min(ny, r1 + halo)
            sl = slice(h0 * k, h1 * k)
            part = cd.Buffers(normal=buf.normal[sl], position=buf.position[sl], code=buf.code[sl], sun=buf.sun[sl],
                              alpha=buf.alpha[sl], k=k)
            ps, vd = self.shade_samples(part, sky_view, only=None if only is None else only[sl], precision=precision)
            own = slice((r0 - h0) * k, (r1 - h0) * k)
            mean[r0:r1], sem[r0:r1] = A.pixel_mean_sem(ps[own], k, stratified=True)
            if curvature:
                cb = A.curvature_bound(ps, part.code, part.sun > 0.0, self.job.direct)
                curv[r0:r1] = cb[r0 - h0:r1 - h0]
            if vd is not None:
                if vd_all is None:
                    vd_all = np.full(buf.alpha.shape, np.nan)
                vd_all[r0 * k:r1 * k] = vd[own]
        return (mean, sem, vd_all, curv) if curvature else (mean, sem, vd_all)

    def shade_samples(self, buf, sky_view, only=None, precision=None):
        """Radiance per point sample (K ny, K nx, nb) of `buf` (exact H), only where `only` (a
        per-sample bool mask) is true (0 elsewhere)."""
        from ..core.render import deferred as cd
        t = time.perf_counter()
        cov = buf.alpha > 0.5
        if only is not None:
            cov = cov & only
            n_sel = int(cov.sum())
            if self.SHADE_SELECTED_ALONE and 0 < n_sel < cov.size:
                return self._shade_selected(buf, cov, n_sel, sky_view, precision, t)
        b1 = cd.Buffers(normal=buf.normal, position=buf.position, code=np.where(cov, buf.code, -1),
                        sun=buf.sun, alpha=np.where(cov, 1.0, 0.0), k=1)
        vd = None
        fn = sky_view[0] if sky_view is not None else None
        if fn is not None and np.any(np.asarray(self.job.sky) > 0) and cov.any():
            vd = np.full(cov.shape, np.nan)
            vd[cov] = fn(buf.position[cov])
        sh = cd.shade(b1, self.job.params, bands=self.job.bands, direct=self.job.direct, sky=self.job.sky,
                      to_sun=self.job.to_sun, to_view=self.to_view, camera_location=self.camera_location,
                      h_function="exact", temperature_k=self.job.temperature_k, sky_view=vd,
                      threads=self.threads, precision=precision or self.precision)
        self.seconds["shading"] += time.perf_counter() - t
        return sh.radiance, vd

    def _shade_selected(self, buf, sel, n_sel, sky_view, precision, t):
        """shade_samples of the samples `sel` alone (round 8): they are gathered into one row of
        n_sel samples and shaded there, and put back in place, 0 elsewhere (as the whole buffer's
        shading gives at code -1) -- a refinement box's unselected pixels are no longer unpacked and
        carried through the shading. The shading is per sample, so each selected sample's radiance is
        the one the whole buffer's shading gives it, bit for bit (tests/render/test_accspeed_hold.py)."""
        from ..core.render import deferred as cd
        b1 = cd.Buffers(normal=buf.normal[sel][None], position=buf.position[sel][None], code=buf.code[sel][None],
                        sun=buf.sun[sel][None], alpha=np.ones((1, n_sel)), k=1)
        vd = vd1 = None
        fn = sky_view[0] if sky_view is not None else None
        if fn is not None and np.any(np.asarray(self.job.sky) > 0):
            vd1 = fn(buf.position[sel])
            vd = np.full(sel.shape, np.nan)
            vd[sel] = vd1
        sh = cd.shade(b1, self.job.params, bands=self.job.bands, direct=self.job.direct, sky=self.job.sky,
                      to_sun=self.job.to_sun, to_view=self.to_view, camera_location=self.camera_location,
                      h_function="exact", temperature_k=self.job.temperature_k,
                      sky_view=None if vd1 is None else vd1[None], threads=self.threads,
                      precision=precision or self.precision)
        rad = np.zeros(sel.shape + (sh.radiance.shape[-1],), dtype=sh.radiance.dtype)
        rad[sel] = sh.radiance[0]
        self.seconds["shading"] += time.perf_counter() - t
        return rad, vd


def _expand(mask, k):
    """Per-pixel bool (ny, nx) -> per-sample (k ny, k nx)."""
    return np.repeat(np.repeat(mask, k, axis=0), k, axis=1)


def _log(stream, msg):
    print(f"ssmc render: accuracy: {msg}", file=stream if stream is not None else sys.stderr, flush=True)


def render_accuracy(prep, bscene, budget: float, tools, *, verify=False, progress=None, stream=None, workdir=None):
    """(BandRender, cam_info) of the adaptive render (module doc). Raises SSMCInputError naming
    `[render] accuracy` when the budget cannot be met. `tools`: blender.render.adaptive_tools() --
    the renderer's build, Progress, terrain_spacing and blender.deferred's render_buffers,
    sky_view_sampler and buffer_materials, passed in so that this module imports neither (no new
    import cycle: tests/core/test_structure_architecture.py). Its Cycles renders run inside one
    `_hold` (persistent data, the buffer materials swapped once), restored on every exit path."""
    with _hold(bscene, tools) as hold:
        return _render_accuracy(prep, bscene, budget, tools, hold, verify=verify, progress=progress, stream=stream,
                                workdir=workdir)


def _render_accuracy(prep, bscene, budget: float, tools, hold, *, verify=False, progress=None, stream=None,
                     workdir=None):
    """render_accuracy inside its _hold."""
    import dataclasses

    from ..core.render import accuracy as A
    from ..core.render import methodchoice
    from ..core.render import deferred as cd
    from ..core.render.bandkernel import PRECISION_FLOAT32_RTOL
    from ..core.render.pareto import pixel_classes
    from ..core.render.renderplan import job_for
    from ..core.render.renderplan import BandRender
    from . import terrain
    build, Progress, sky_view_sampler = tools.build, tools.Progress, tools.sky_view_sampler
    import io
    t0 = time.perf_counter()
    sc = prep.scene
    rcfg = sc["render"]
    file = sc.path
    cond = methodchoice.scene_conditions(rcfg, sc["camera"], sc["sun"], prep.codes)
    guess = methodchoice.starting_guess(budget, cond)
    _log(stream, f"budget p99 {budget:g} per band; start: mesh {guess.mesh}, {guess.samples} samples ({guess.why})")
    precision = "float64" if budget < A.FLOAT64_BELOW else "float32"
    prog = Progress(3, progress, stream, label="ssmc render accuracy")
    nb = len(prep.bands)
    quiet = io.StringIO()

    # -- meshes: the DEM's own (the reference's; it frames the camera) and the starting one
    px = None if sc.flat else min(abs(float(v)) for v in prep.dem.pixel_size_m)
    data = sc.to_dict()
    data["terrain"]["target_gsd_m"] = px
    prep_full = dataclasses.replace(prep, scene=dataclasses.replace(sc, data=data))
    prog.step(0, "building the DEM's own mesh")
    ob_full, cam_info = build(prep_full, bscene)
    target = None
    if not sc.flat and prep.gsd_m is not None and guess.mesh != "full":
        target = float(guess.mesh) * float(prep.gsd_m)
    if target is not None and cam_info_factor(prep, target) == [1, 1]:
        target = None                                  # the starting mesh is the DEM's own
    job = job_for(sc.data, prep.bands, prep.illumination, prep.entries, prep.to_sun, prep.params)
    ctx = _Ctx(prep, bscene, job, cam_info, int(rcfg["threads"]), precision, workdir, tools, hold=hold)
    sv_full = sky_view_sampler(prep, cam_info.get("terrain_gsd_m"), stream=quiet)
    record = {"budget_p99": budget, "start": guess.record(), "steps": []}
    ob, sv, mesh_part, mesh_how = ob_full, sv_full, np.zeros(nb), "the DEM's own mesh (the reference's): 0"
    coarse = None
    mesh_diff = None
    if target is not None:
        cm = prep.classmap
        if cm is None:
            cm = np.full(prep.dem.shape, prep.codes[0], dtype=np.int32)
        coarse = terrain.build_terrain(prep.dem, cm, name="SSMC Terrain coarse", target_gsd_m=target,
                                       known_codes=set(prep.library.codes()))
        coarse_spacing = tools.terrain_spacing(prep, target)
        sv_coarse = sky_view_sampler(prep, coarse_spacing["terrain_gsd_m"], stream=quiet)
        bf = ctx.buffers(1, hide=[coarse])
        bc = ctx.buffers(1, hide=[ob_full])
        rf, _ = ctx.shade_samples(bf, sv_full)
        rc, _ = ctx.shade_samples(bc, sv_coarse)
        rf = np.where((bf.alpha > 0.5)[..., None], rf, np.nan)
        rc = np.where((bc.alpha > 0.5)[..., None], rc, np.nan)
        both_off = np.isnan(rf[..., 0]) & np.isnan(rc[..., 0])
        mesh_diff = np.where(both_off[..., None], 0.0, A.relative_difference(rc, rf, job.direct))
        record["steps"].append({"step": "mesh check", "mesh_gsd_m": coarse_spacing["terrain_gsd_m"],
                                "samples_per_pixel": 1, "seconds": round(time.perf_counter() - t0, 3)})

    # -- the main render at the starting samples on the starting mesh (and the mesh decision)
    k0 = max(2, cd.supersample_factor(guess.samples))

    def main_render(obj, hide, svf):
        buf = ctx.buffers(k0, hide=hide)
        if k0 == A.CURVATURE_K:
            mean, sem, vd, curv = ctx.pixel_stats(buf, k0, svf, curvature=True)
        else:
            mean, sem, vd = ctx.pixel_stats(buf, k0, svf)
            curv = None
        return buf, vd, mean, sem, curv

    prog.step(1, f"buffers at {k0}x{k0} point samples per pixel")
    if coarse is not None:
        # decided on every pixel the DEM's own mesh covers at its centre (edges included: an upper
        # estimate), before the main render; recomputed over the interior pixels when kept
        covered = bf.alpha > 0.5
        mesh_part = A.mesh_quantile(mesh_diff, covered)
        _log(stream, f"mesh {coarse_spacing['terrain_gsd_m']:g} m: estimated p{A.PART_PERCENTILE:g} "
                     f"{mesh_part.max():.3g} against the DEM's own mesh ({int(covered.sum())} covered px)")
        if mesh_part.max() <= 0.5 * budget:
            ob, sv = coarse, sv_coarse
            cam_info = {**cam_info, **coarse_spacing}
        else:
            mesh_how = (f"the {coarse_spacing['terrain_gsd_m']:g} m mesh's estimate {mesh_part.max():.3g} (over "
                        f"{int(covered.sum())} covered pixel centres) is over half the budget: the DEM's own "
                        "mesh is used (0)")
            mesh_part = np.zeros(nb)
            import bpy
            hold.release()                             # its slots hold buffer materials: put back first
            bpy.data.objects.remove(coarse)
            coarse = None
    hide = [] if ob is ob_full else [ob_full]
    prec_part = np.full(nb, PRECISION_FLOAT32_RTOL if precision == "float32" else 0.0)
    # the sampling part at the 99th percentile where it is the only statistical part (the DEM's own
    # mesh: mesh part 0), else at the 99.5th beside the mesh part's (core.render.accuracy)
    q_samp = A.PERCENTILE if ob is ob_full else A.PART_PERCENTILE
    pil = _pilot(ctx, sv, hide, budget - float(mesh_part.max()) - float(prec_part.max()), q_samp, record, t0,
                 stream)
    piloted = pil is not None and pil["meets"]
    if piloted:                 # the 1-sample image is the render (the pilot's strips at 4 samples)
        buf, vd0, mean, sem, kpix, interior = (pil[key] for key in ("buf", "vd", "mean", "sem", "kpix", "interior"))
        k0 = 1
        ny, nx = interior.shape
        bound = np.full(mean.shape, np.nan)
    elif ob is ob_full:
        buf, vd0, mean, sem, curv = main_render(ob_full, [], sv_full)
    else:
        buf, vd0, mean, sem, curv = main_render(coarse, [ob_full], sv_coarse)
    if coarse is not None and ob is coarse:
        interior_ = pil["interior"] if piloted else pixel_classes(buf)["interior"]
        mesh_part = A.mesh_quantile(mesh_diff, interior_)
        mesh_how = (f"the {coarse_spacing['terrain_gsd_m']:g} m mesh against the DEM's own at every "
                    f"pixel centre (1 point sample per pixel each), p{A.PART_PERCENTILE:g} of the relative "
                    f"difference over {int(interior_.sum())} interior pixels (an upper estimate of the "
                    "pixel mean's)")
    if not piloted:
        interior = pixel_classes(buf)["interior"]
        ny, nx = interior.shape
        kpix = np.full((ny, nx), k0)
        bound = np.full(mean.shape, np.nan)      # refined pixels' two-level bound (core.render.accuracy)
        if curv is not None:
            # round 5: a 4-sample pixel whose curvature bound exists counts by it beside its standard
            # error (the smaller), as a refined pixel by its two-level bound; the others by the latter
            has_c = interior & np.isfinite(curv).all(axis=-1)
            bound = np.where(has_c[..., None], curv, bound)
            record["curvature"] = {"pixels_with_bound": int(has_c.sum()), "interior_pixels": int(interior.sum())}
        record["steps"].append({"step": "main", "samples_per_pixel": k0 * k0, "pixels": int(ny * nx),
                                "seconds": round(time.perf_counter() - t0, 3)})
    if pil is not None and not piloted and pil["k"] == 2 * k0:
        # the pilot's strips at 16 samples (where it took them: PILOT_KS) are refined pixels already:
        # their two-level bound from the main render's 4 samples, their own standard error, their
        # interior (4-sample strips are not reused: the main render has them)
        pk = pil["k"]
        for (x0, x1, y0, y1), m16, s16, int16 in pil["fine"]:
            win = (slice(y0, y1), slice(x0, x1))
            bound[win] = A.two_level_bound(mean[win], m16, job.direct, samples_fine=pk ** 2, selection=True)
            mean[win], sem[win], kpix[win], interior[win] = m16, s16, pk, int16
    scale = A.relative_scale(mean, job.direct)
    rsem = sem / scale

    def estimate():
        e = A.Estimate(budget=budget, bands=list(prep.bands.names), pixels=int(interior.sum()),
                       percentiles={"sampling": q_samp, "mesh": A.PART_PERCENTILE})
        ref_ = interior & np.isfinite(bound).all(axis=-1)
        sem_ = interior & ~ref_
        e.parts["sampling"] = A.sampling_quantile(rsem[sem_], kpix[sem_] ** 2, bounds=bound[ref_],
                                                  bounds_sem=rsem[ref_], percentile=q_samp)
        e.parts["mesh"] = mesh_part
        e.parts["h_function"] = np.zeros(nb)
        e.parts["pruning"] = np.zeros(nb)
        e.parts["lut"] = np.zeros(nb)
        e.parts["precision"] = prec_part
        return e

    prog.step(2, "estimate and refinement")
    if piloted:
        est = A.Estimate(budget=budget, bands=list(prep.bands.names), pixels=int(interior.sum()),
                         percentiles={"sampling": q_samp, "mesh": A.PART_PERCENTILE})
        est.parts.update(sampling=pil["sampling"], mesh=mesh_part, h_function=np.zeros(nb), pruning=np.zeros(nb),
                         lut=np.zeros(nb), precision=prec_part)
    else:
        est = estimate()
    _log(stream, f"{k0 * k0} samples: estimated p99 {est.worst:.3g} (sampling {est.parts['sampling'].max():.3g}, "
                 f"mesh {mesh_part.max():.3g})")
    kmax = A.K_LEVELS[-1]
    for _round in range(MAX_ROUNDS):
        if est.meets:
            break
        share = budget - float(mesh_part.max()) - float(prec_part.max())
        open_ = interior & (kpix < kmax)
        capped = interior & ~open_ & np.isfinite(bound).all(axis=-1)
        if capped.any():       # the pixels at the most samples alone (the others as if exact): hopeless?
            floor_ = A.sampling_quantile(np.zeros((int(open_.sum()), nb)), np.full(int(open_.sum()), 4),
                                         bounds=bound[capped], bounds_sem=rsem[capped], percentile=q_samp)
            if float(floor_.max()) > share:
                break
        flag = A.refine_mask(rsem, kpix ** 2, open_, share, bounds=bound, percentile=q_samp, combine=True)
        if not flag.any() and open_.any():    # many pixels a little under: refine the worst 5 %
            worst = np.where(np.isfinite(bound).all(axis=-1)[..., None], np.nan_to_num(bound), rsem).max(axis=-1)
            flag = open_ & (worst >= np.percentile(worst[open_], 95.0)) & (worst > 0)
        if not flag.any():
            break
        nxt = np.full(kpix.shape, kmax)
        for lv in reversed(A.K_LEVELS):
            nxt = np.where(kpix < lv, lv, nxt)
        for k in sorted(set(int(v) for v in nxt[flag])):
            sel = flag & (nxt == k)
            for box in A.refine_boxes(sel, k, max_samples=MAX_BUFFER_SAMPLES):
                x0, x1, y0, y1 = box
                b = ctx.buffers(k, box=box, hide=hide)
                sub = sel[y0:y1, x0:x1]
                m2, s2, _vd = ctx.pixel_stats(b, k, sv, only=_expand(sub, k))
                win = (slice(y0, y1), slice(x0, x1))
                bound[win] = np.where(sub[..., None], A.two_level_bound(mean[win], m2, job.direct, samples_fine=k * k,
                                                                        selection=True),
                                      bound[win])
                mean[win] = np.where(sub[..., None], m2, mean[win])
                sem[win] = np.where(sub[..., None], s2, sem[win])
                kpix[win] = np.where(sub, k, kpix[win])
                # the interior as the finer samples see it: a pixel they show an edge or a shadow
                # boundary in is antialiasing (core.render.pareto.pixel_classes), outside the budget's pixels
                interior[win] = np.where(sub, pixel_classes(b)["interior"], interior[win])
                del b
                record["steps"].append({"step": "refine", "samples_per_pixel": k * k, "pixels": int(sub.sum()),
                                        "box_px": [x0, x1, y0, y1], "seconds": round(time.perf_counter() - t0, 3)})
        scale = A.relative_scale(mean, job.direct)
        rsem = sem / scale
        est = estimate()
        _log(stream, f"{int(flag.sum())} px refined (samples per pixel now {dict(zip(*[a.tolist() for a in np.unique(kpix ** 2, return_counts=True)]))}): "
                     f"estimated p99 {est.worst:.3g} (sampling {est.parts['sampling'].max():.3g})")
    seconds = time.perf_counter() - t0
    if not est.meets:
        prog.end("budget not met")
        samp = float(est.parts["sampling"].max())
        left = budget - float(mesh_part.max()) - float(prec_part.max())
        need = A.samples_to_meet(samp, left, int(kpix.max()) ** 2) if left > 0 else None
        cost = (f"; the sampling part would need about {need} samples per pixel where it is largest "
                f"(error ~ 1/sqrt(samples)), above the {A.K_LEVELS[-1] ** 2} this render goes to" if need else "")
        raise SSMCInputError(f"{budget:g} cannot be met on this scene: the best estimated p99 relative error is "
                             f"{est.worst:.3g} (band {prep.bands.names[int(np.argmax(est.total))]}; sampling "
                             f"{samp:.3g}, mesh {mesh_part.max():.3g}) after {seconds:.1f} s at up to "
                             f"{int(kpix.max()) ** 2} samples per pixel{cost}; nothing written",
                             file=file, entry="[render]", field="accuracy")
    sk = sv[1] if sv is not None else "none"
    est.how = {
        "sampling": (f"per pixel the standard error of the mean of its k x k point samples (at 4 samples s/sqrt(n), "
                     f"ddof 1; from {A.STRATIFIED_MIN_K ** 2} samples the paired-strata one, "
                     f"core.render.accuracy.paired_strata_sem), a normal error of that size per pixel -- a refined pixel instead its two-level bound "
                     f"|m_k - m_2k| / (4^a - 1) (core.render.accuracy.two_level_bound: an error falling at least as n^-a, "
                     f"a {A.GRID_RATE:g} to {A.GRID_RATE_SAMPLES} samples, {A.MC_RATE:g} beyond; times the selection "
                     f"factor {A.SELECTION_FACTOR_GRID:g} at {A.GRID_RATE_SAMPLES} samples, {A.SELECTION_FACTOR_MC:g} "
                     "beyond: core.render.accuracy.SELECTION_FACTOR_GRID, the pixels the bound keeps) or its standard "
                     f"error, the smaller --, a {A.CURVATURE_K ** 2}-sample pixel whose curvature bound exists likewise "
                     f"the smaller of it and its standard error (core.render.accuracy.curvature_bound: {A.CURVATURE_FACTOR:g} x "
                     "the midpoint rule's leading term (1/24) |D_xx + D_yy| of the sample grid's second differences, "
                     "pooled over the pixel's same-material neighbours; none at material, coverage or shadow edges or "
                     f"where its term and its neighbours' differ by more than {A.CURVATURE_AGREE:g}x), p{q_samp:g} of the mixture "
                     "over the interior pixels (core.render.accuracy.sampling_quantile)"),
        "mesh": mesh_how,
        **({"sampling": pil["how"]} if piloted else {}),
        "h_function": "exact H (Chandrasekhar, core.physics.hfunc): the reference's own, 0",
        "pruning": "the deferred method evaluates every term: 0",
        "lut": "no baked table in the deferred method: 0",
        "precision": (f"band_precision {precision}: analytic bound "
                      f"{prec_part.max():g} relative (core.render.bandkernel.PRECISION_FLOAT32_RTOL)"),
        "interior": "core.render.pareto.pixel_classes of the render's own point samples, each pixel at the most "
                    "samples it got",
    }

    def ncurv_kept():
        return int((interior & np.isfinite(bound).all(axis=-1) & (kpix == A.CURVATURE_K)).sum())
    record["estimate"] = est.record()
    if "curvature" in record:       # round 5: the 4-sample pixels counted by their curvature bound
        cv = record.pop("curvature")
        record["estimate"]["curvature"] = {
            **cv, "kept_at_4_samples": ncurv_kept(), "factor": A.CURVATURE_FACTOR, "agree": A.CURVATURE_AGREE,
            "how": "core.render.accuracy.curvature_bound: the factor x the midpoint rule's leading term (1/24) "
                   "|D_xx + D_yy| of the 2 x 2 sample grid's second differences, pooled over the pixel's "
                   "same-material neighbours; none (the standard error alone) at coverage, material and shadow "
                   "edges or where the pixel's term and its neighbours' median differ by more than `agree`"}
    ncurv = ncurv_kept() if (k0 == A.CURVATURE_K and not piloted) else 0
    nref = int((interior & np.isfinite(bound).all(axis=-1)).sum()) - ncurv
    record["estimate"]["confidence"] = pil["confidence"] if piloted else (
        f"an upper estimate over all {int(interior.sum())} interior pixels of the {ny * nx} (no pixel sample): "
        f"{int(interior.sum()) - nref - ncurv} by their standard error (a normal error; iid at 4 samples: 2.6-24x the real "
        f"p99 on the synthetic pixels of tests/core/test_accuracy_estimator.py; paired strata from 16: 1.8-16x, "
        f"tests/core/test_accuracy_stratified.py), {nref} refined ones by the smaller of "
        "their two-level bound (rate n^-3/4 to 16 samples: core.render.accuracy.GRID_RATE; times the selection factor "
        f"{A.SELECTION_FACTOR_GRID:g} there: SELECTION_FACTOR_GRID, 1.4-1.5x the real p99 on the facet pixels of "
        "tests/core/test_accsel_selection.py, where the bound alone was 0.9-1.0x) and their own standard error (1.6-3.7x "
        f"there: tests/core/test_accuracy_refine.py), {ncurv} at {A.CURVATURE_K ** 2} samples by the smaller of their curvature "
        f"bound (core.render.accuracy.curvature_bound, factor {A.CURVATURE_FACTOR:g} calibrated on five scenes and tested on "
        "five held-out ones: benchmarks/bench_accuracy_rate.py --curvature, docs/render.md) and their standard error; "
        "the mesh part at every pixel centre. On the held-out scenes of "
        "docs/benchmarks.md section 4 (rounds 5 and 6) the estimate was 1.10-8.99x the measured p99 in every band against the "
        "refined reference (1024 samples where the 64-sample one's own error may exceed a quarter of the budget), "
        "1.23-8.69x against the 64-sample reference but for glint at 0.05 (0.70x: that reference is 0.063 off there)"
        + ("; measured here on a pixel sample: render.auto.verify" if verify else "; `render --verify` measures it "
           "on a pixel sample"))
    alpha, normal, position, code = cd.pixel_geometry(buf)        # once: the codes here, the layers below
    codes = np.where(np.isfinite(code), code, -1).astype(int)
    levels_used = sorted(set(int(v) for v in np.unique(kpix)))
    record["settings"] = {
        "method": "deferred", "h_function": "exact", "band_precision": precision, "prune_tolerance": 0.0,
        "mesh": "full" if ob is ob_full else guess.mesh, "mesh_gsd_m": cam_info.get("terrain_gsd_m"),
        "samples_per_pixel": {str(k * k): int((kpix == k).sum()) for k in levels_used},
        "samples_per_pixel_by_code": {str(c): {str(k * k): int(((kpix == k) & (codes == c)).sum())
                                               for k in levels_used} for c in prep.codes},
    }
    # the estimate per material (SSMC code): where it differs, the samples differ per pixel; mesh and
    # H are one per render (docs/render.md "[render] accuracy": why not per material)
    has_b = np.isfinite(bound).all(axis=-1)
    by_code = {}
    for c in prep.codes:
        m = interior & (codes == c)
        if not m.any():
            by_code[str(c)] = {"interior_pixels": 0}
            continue
        mp = A.mesh_quantile(mesh_diff, m) if (mesh_diff is not None and ob is not ob_full) else np.zeros(nb)
        by_code[str(c)] = {"interior_pixels": int(m.sum()), "mesh_worst_band": float(mp.max()),
                           "samples_per_pixel_max": int(kpix[m].max()) ** 2}
        if piloted:             # a bound over the whole interior, not per code (too few pixels each)
            by_code[str(c)]["sampling_worst_band"] = None
            by_code[str(c)]["sampling_note"] = (f"the pilot bounds the p{q_samp:g} over all interior pixels, not "
                                                f"per code ({int((pil['pilot_codes'] == c).sum())} of its pilot "
                                                "pixels are this code's)")
            continue
        sp = A.sampling_quantile(rsem[m & ~has_b], kpix[m & ~has_b] ** 2, bounds=bound[m & has_b],
                                 bounds_sem=rsem[m & has_b], percentile=q_samp)
        by_code[str(c)]["sampling_worst_band"] = float(sp.max())
    record["estimate"]["by_code"] = by_code
    record["seconds"] = {"total": round(seconds, 3), "cycles": round(ctx.seconds["cycles"], 3),
                         "shading": round(ctx.seconds["shading"], 3)}
    if verify:
        record["verify"] = _verify(ctx, mean, ob_full, [o for o in (coarse,) if o is not None and o is not ob_full],
                                   sv_full, budget)
        _log(stream, f"verify: measured p99 {record['verify']['measured_p99_worst_band']:.3g} on "
                     f"{record['verify']['interior_pixels']} interior px of {record['verify']['windows']} windows "
                     f"(estimate {est.worst:.3g}, budget {budget:g})")
    prog.end(f"estimated p99 {est.worst:.3g} <= {budget:g}")
    _log(stream, f"estimated p99 {est.worst:.3g} <= budget {budget:g} in {seconds:.1f} s "
                 f"(samples per pixel: {record['settings']['samples_per_pixel']})")
    layers = cd.pixel_illumination(buf, job.to_sun, vd0)
    reason = (f"auto (accuracy {budget:g}): deferred, exact H, mesh {record['settings']['mesh']}, "
              f"{k0 * k0}-{int(kpix.max()) ** 2} samples per pixel; estimated p99 {est.worst:.3g} <= {budget:g} "
              f"(core.render.accuracy, this scene)")
    passes = [{"pass": 1, "buffers": "adaptive: normal, position, material index, sun factor", "supersample": k0,
               "seconds": round(ctx.seconds["cycles"], 3), "sky_view": sk},
              {"bands": list(job.bands.names), "seconds": round(ctx.seconds["shading"], 3)}]
    r = BandRender(radiance=mean, alpha=alpha, normal=normal, position=position, code=code,
                   pass_seconds=[ctx.seconds["cycles"], ctx.seconds["shading"]], passes=passes,
                   method={"method": "deferred", "method_reason": reason, "supersample": k0,
                           "band_precision": precision, "auto": record}, layers=layers)
    return r, cam_info


def _pilot(ctx, sv, hide, share, q_samp, record, t0, stream):
    """The 1-sample pilot (docs/render.md "[render] accuracy", step 3a): None where its strips would
    cost more than the 1-sample image even if every pixel were covered (core.render.accuracy.pilot_rows),
    else a dict -- `meets`: the upper confidence bound on the 1-sample image's p`q_samp`
    (core.render.accuracy.quantile_upper_bound at core.render.accuracy.pilot_percentile(q_samp) of the
    pilot pixels' core.render.accuracy.pilot_bounds: the strips' reference error carried per pixel and
    its tail in the percentile; the pilot pixels' own 4-sample error counted too) is within `share` in
    every band; where it meets, the image (the 1-sample means, the strips' 4-sample ones) and its
    interior. Round 6's order (a failed pilot costs little): the first strip at 1 and at 4 point
    samples; where core.render.accuracy.pilot_hopeless says the bound can no longer meet `share` the
    pilot stops there (about 5/16 of a 1-sample image's point samples at 48 x 48 px); else the rest of
    the 1-sample image (the rows above and below that strip: no pixel rendered twice) and the other
    strips at 4, one at a time, each followed by the same test."""
    from ..core.render import accuracy as A
    from ..core.render import deferred as cd
    from ..core.render.pareto import pixel_classes
    res = ctx.bscene.render
    ny, nx = int(res.resolution_y), int(res.resolution_x)
    qp = A.pilot_percentile(q_samp)
    for k in A.PILOT_KS:                    # the finer strips where they are affordable
        rows = A.pilot_rows(ny, nx, 1.0, percentile=qp, k=k)
        if rows is not None:
            break
    if rows is None:                        # not worth it even if every pixel were covered
        return None

    def strip_boxes(rows_):
        out_ = []
        for run in np.split(np.asarray(rows_), np.flatnonzero(np.diff(rows_) > 1) + 1):   # each strip its own box(es)
            sel = np.zeros((ny, nx), bool)
            sel[run] = True
            out_.append((run, A.refine_boxes(sel, k, max_samples=MAX_BUFFER_SAMPLES)))
        return out_
    first = strip_boxes(rows)
    runs = [first[0][0]]
    strips = [first[0][1]]                  # the first strip; the others once its interior is known
    nb = len(ctx.job.bands)
    mean = np.zeros((ny, nx, nb))
    sem = np.zeros((ny, nx, nb))
    interior = np.zeros((ny, nx), bool)
    parts = []                              # (y0, y1, 1-sample Buffers, vd) by rows, for the whole image

    def one_sample(box):
        x0, x1, y0, y1 = box
        b1 = ctx.buffers(1, box=None if box == (0, nx, 0, ny) else box, hide=hide)
        m1, s1, vd1 = ctx.pixel_stats(b1, 1, sv)
        win = (slice(y0, y1), slice(x0, x1))
        mean[win], sem[win], interior[win] = m1, s1, pixel_classes(b1)["interior"]
        parts.append((y0, y1, b1, vd1))
        record["steps"].append({"step": "pilot", "samples_per_pixel": 1, "pixels": int((x1 - x0) * (y1 - y0)),
                                "box_px": [x0, x1, y0, y1], "seconds": round(time.perf_counter() - t0, 3)})

    # the first strip at 1 sample (full image rows: a box of the 1-sample image)
    r0, r1 = int(runs[0][0]), int(runs[0][-1]) + 1
    one_sample((0, nx, r0, r1))
    fine, u, codes, nf = [], [], [], []
    kpix = np.ones((ny, nx), int)
    fine_img = []                           # (window, 4-sample mean, sem, interior) to put in the image
    h1 = len(runs[0])
    n_max = A.PILOT_STRIPS * h1 * nx        # the most pilot pixels the strips can give (updated below)
    stopped = False
    why_stop = None
    whole = False
    n_boxes = len(strips[0]) + 1            # at least one more box after the first strip
    done = 0
    si = 0
    while si < len(strips):
        bxs = strips[si]
        for box in bxs:
            x0, x1, y0, y1 = box
            b = ctx.buffers(k, box=box, hide=hide)
            mf, sf, _vd = ctx.pixel_stats(b, k, sv)
            i_f = pixel_classes(b)["interior"]
            win = (slice(y0, y1), slice(x0, x1))
            ok = i_f & interior[win]
            u.append(A.pilot_bounds(mean[win], mf, sf, ctx.job.direct)[ok])
            nf.append((sf / A.relative_scale(mf, ctx.job.direct))[ok])
            codes.append(np.asarray(b.code[::k, ::k])[ok])
            fine.append((box, mf, sf, i_f))
            fine_img.append((win, mf, sf, i_f))
            record["steps"].append({"step": "pilot strip", "samples_per_pixel": k * k, "pixels": int(i_f.size),
                                    "box_px": [x0, x1, y0, y1], "seconds": round(time.perf_counter() - t0, 3)})
            done += 1
            n_max -= (x1 - x0) * (y1 - y0) - int(ok.sum())    # pixels not interior: no longer possible
            uu = np.concatenate(u)
            if si > 0 and done < n_boxes and (A.pilot_hopeless(uu, share, n_max, qp)
                                              or A.pilot_unlikely(uu, share, n_max, qp)):
                stopped = True
                why_stop = ("cannot meet {:.3g} whatever the rest" if A.pilot_hopeless(uu, share, n_max, qp) else
                            "above {:.3g} at a rate the rest would have to undo").format(share)
                break
        if stopped:
            break
        if si == 0:
            # the other strips' height from the first strip's interior fraction (at most the cost
            # cap; where that cannot give the pixels the rank needs, pilot_hopeless stops it)
            f1 = max(float(np.concatenate(u).shape[0]) / float(h1 * nx), 1e-9)
            h_rest = min(A.pilot_height_cap(ny, k),
                         max(h1, int(np.ceil(A.PILOT_SLACK * A.pilot_need(qp) / (A.PILOT_STRIPS * nx * f1)))))
            rest = A.pilot_rows(ny, nx, 1.0, percentile=qp, k=k, height=h_rest) or []
            more = strip_boxes(rest)[1:] if rest else []       # the other bands' strips
            strips += [bx for _run, bx in more]
            runs += [run for run, _bx in more]
            n_max = int(np.concatenate(u).shape[0]) + sum(len(run) for run in runs[1:]) * nx
            n_boxes = done + sum(len(bx) for bx in strips[1:])
            if A.pilot_hopeless(np.concatenate(u), share, n_max, qp) or (
                    more and A.pilot_unlikely(np.concatenate(u), share, n_max, qp)):
                stopped = True
                why_stop = ("cannot meet {:.3g} whatever the rest" if A.pilot_hopeless(np.concatenate(u), share, n_max, qp)
                            else "above {:.3g} at a rate the rest would have to undo").format(share)
                record["steps"][-1]["pilot_stopped_early"] = True
                break
        if si == 0 and not whole:
            # the first strip leaves the bound open: the rest of the 1-sample image (above and below it)
            for box in ((0, nx, 0, r0), (0, nx, r1, ny)):
                if box[3] > box[2]:
                    one_sample(box)
            whole = True
        si += 1
    if not whole:                          # stopped in the first strip: no 1-sample image
        record["steps"][-1]["pilot_stopped_early"] = True
        record["steps"][-1]["pilot_stop_reason"] = why_stop
        _log(stream, f"pilot: its first strip ({r1 - r0} rows at 1 and {k * k} samples): {why_stop}: stopped, "
                     "the samples are raised")
        return {"meets": False, "stopped": True, "fine": fine, "k": k}
    # the whole 1-sample image from its row parts, the strips' 4-sample pixels in it
    parts.sort(key=lambda t: t[0])
    cat = (lambda f: np.concatenate([f(pb) for _y0, _y1, pb, _v in parts], axis=0))
    buf = cd.Buffers(normal=cat(lambda b_: b_.normal), position=cat(lambda b_: b_.position),
                     code=cat(lambda b_: b_.code), sun=cat(lambda b_: b_.sun), alpha=cat(lambda b_: b_.alpha), k=1)
    vd = None
    if any(v is not None for *_r, v in parts):
        vd = np.concatenate([v if v is not None else np.full(pb.alpha.shape, np.nan) for _y0, _y1, pb, v in parts],
                            axis=0)
    mean_img, sem_img, inter_img = mean.copy(), sem.copy(), interior.copy()
    for win, mf, sf, i_f in fine_img:
        mean_img[win], sem_img[win], kpix[win], inter_img[win] = mf, sf, k, i_f
    u = np.concatenate(u) if u else np.zeros((0, mean.shape[-1]))
    n = int(u.shape[0])
    ucb = np.full(mean.shape[-1], np.inf) if stopped else A.quantile_upper_bound(u, qp)
    # the strips' pixels keep their 4-sample means: their own error at the same x (its normal
    # mixture's p`q_samp`), so that the image's fraction above x is at most 1 - q either way
    own = (A.sampling_quantile(np.concatenate(nf), np.full(n, k * k), percentile=q_samp) if n
           else np.zeros(len(ucb)))
    samp = np.maximum(ucb, own)
    meets = bool(np.all(np.isfinite(samp)) and np.all(samp <= share))
    j = A.order_statistic_rank(n, qp)
    _log(stream, f"pilot: 1 sample per pixel, {len(rows)} rows at {k * k} samples ({n} interior px"
                 + (f", stopped after {len(fine)} of {n_boxes} strips: {why_stop}"
                    if stopped else "") + "): "
                 + (f"p{q_samp:g} at most {samp.max():.3g} at {A.PILOT_CONFIDENCE:.0%} confidence"
                    if np.all(np.isfinite(samp)) else "no bound within the budget")
                 + (" -- within the budget: 1 sample per pixel" if meets else " -- over: the samples are raised"))
    record["steps"][-1]["pilot_stopped_early"] = stopped
    if stopped:
        record["steps"][-1]["pilot_stop_reason"] = why_stop
    mean = mean_img
    from scipy.special import ndtri
    zt = float(ndtri(1.0 - A.PILOT_REF_TAIL / 2.0))
    how = (f"the 1-sample image's error bounded from a pilot: {len(rows)} image rows in "
           f"{A.PILOT_STRIPS} seeded strips (seed {A.PILOT_SEED}) at {k * k} point samples per pixel; per pilot "
           f"pixel |m_1 - m_{k * k}| + z x the {k * k}-sample mean's standard error (z {zt:.3f}: "
           f"exceeded with probability {A.PILOT_REF_TAIL:g} under a normal error, core.render.accuracy.pilot_bounds), "
           f"the {j}-th smallest of the {n} interior pilot pixels (core.render.accuracy.quantile_upper_bound at the "
           f"p{qp:g}: the reference's tail {A.PILOT_REF_TAIL:g} carried, core.render.accuracy.pilot_percentile; at least "
           f"the image's p{q_samp:g} with probability {A.PILOT_CONFIDENCE:g}, distribution-free), "
           f"and at least the p{q_samp:g} of the strips' own {k * k}-sample errors (their normal mixture)")
    conf = (f"a {A.PILOT_CONFIDENCE:g} upper confidence bound on the p{q_samp:g} over the {int(inter_img.sum())} "
            f"interior pixels, from a random sample of {n} of them (the pilot's strips: rows at seeded positions, "
            "one strip per band of the image's rows -- a cluster sample, the confidence as if its pixels were drawn "
            f"one by one), each pilot pixel's bound exceeded with probability {A.PILOT_REF_TAIL:g} (the "
            f"{k * k}-sample mean's error within {zt:.3f} standard errors of a normal error), carried into the percentile")
    return {"meets": meets, "k": k, "buf": buf, "vd": vd, "mean": mean_img, "sem": sem_img, "kpix": kpix,
            "interior": inter_img, "fine": fine, "sampling": samp, "how": how, "confidence": conf,
            "pilot_codes": np.concatenate(codes) if codes else np.zeros(0, int), "rows": rows}


def cam_info_factor(prep, target):
    from ..core.terrain.dem import decimation_factor
    return list(decimation_factor(prep.dem, target))


def _verify(ctx, radiance, ob_full, hide, sv_full, budget) -> dict:
    """core.render.pareto's error of `radiance` against the refined reference (DEM mesh, exact H, float64;
    64 point samples per pixel, 1024 where the 64-sample mean's own error may exceed a quarter of the
    budget: core.render.accuracy.refined_reference_need) on VERIFY_WINDOWS seeded windows (module doc),
    over the pixels interior by both sample grids' classes."""
    from ..core.render import accuracy as A
    from ..core.render.pareto import error_stats, pixel_classes
    ny, nx = radiance.shape[:2]
    w = min(VERIFY_WINDOW_PX, ny, nx)
    rng = np.random.default_rng(VERIFY_SEED)
    n = max(1, min(VERIFY_WINDOWS, (ny // w) * (nx // w)))
    cells = rng.choice((ny // w) * (nx // w), size=n, replace=False)
    refs, cands, masks, boxes = [], [], [], []
    refined = 0
    kr = A.REFINED_REFERENCE_K
    for c in sorted(int(v) for v in cells):
        y0, x0 = (c // (nx // w)) * w, (c % (nx // w)) * w
        box = (x0, x0 + w, y0, y0 + w)
        b = ctx.buffers(REFERENCE_K, box=box, hide=hide)
        ps, _ = ctx.shade_samples(b, sv_full, precision="float64")
        ref, sem = A.pixel_mean_sem(ps, REFERENCE_K, stratified=True)
        inter = pixel_classes(b)["interior"]
        need = A.refined_reference_need(sem / A.relative_scale(ref, ctx.job.direct), budget)
        if need.any():
            b2 = ctx.buffers(kr, box=box, hide=hide)
            ps2, _ = ctx.shade_samples(b2, sv_full, only=_expand(need, kr), precision="float64")
            m2, _s2 = A.pixel_mean_sem(ps2, kr)
            ref = np.where(need[..., None], m2, ref)
            inter = inter & np.where(need, pixel_classes(b2)["interior"], True)
            refined += int(need.sum())
            del b2, ps2
        refs.append(ref.reshape(-1, ref.shape[-1]))
        cands.append(radiance[y0:y0 + w, x0:x0 + w].reshape(-1, ref.shape[-1]))
        masks.append(inter.reshape(-1))
        boxes.append(list(box))
    ref = np.concatenate(refs)[:, None, :]
    cand = np.concatenate(cands)[:, None, :]
    mask = np.concatenate(masks)[:, None]
    out = {"reference": (f"deferred, exact H, the DEM's own mesh, float64, {REFERENCE_K ** 2} point samples per pixel; "
                         f"{kr * kr} ({kr} x {kr}) where the {REFERENCE_K ** 2}-sample mean's own error may exceed "
                         f"{A.REFINED_REFERENCE_SHARE:g} x the budget ({A.Z_PART:.3f} x its paired-strata standard "
                         "error, relative, any band: core.render.accuracy.refined_reference_need)"),
           "refined_pixels": refined, "refined_samples_per_pixel": kr * kr,
           "windows": len(boxes), "window_px": w, "boxes_px": boxes, "seed": VERIFY_SEED,
           "interior_pixels": int(mask.sum()),
           "metric": "core.render.pareto (the reference's interior pixels: interior at 64 samples and, where "
                     "refined, at 1024)"}
    if mask.sum() == 0:
        out.update(measured_p99=None, measured_p99_worst_band=float("nan"), within_budget=None)
        return out
    st = error_stats(cand, ref, ctx.job.direct, mask)
    out.update(measured_p99=st["p99"], measured_max=st["max"], measured_p99_worst_band=max(st["p99"]),
               within_budget=bool(max(st["p99"]) <= budget))
    return out
