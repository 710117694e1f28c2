"""Held-out benchmark of `[render] accuracy` (issue #27): the adaptive render on seeded scenes that
neither the bounds table nor any test uses, against a 64-sample exact-H full-resolution reference.

Scenes (tools/make_heldout_scene.py, seeds HELDOUT_SEEDS = 2701-2705, 48 x 48 px --quick / 64 x 64
full, camera GSD 1 m on 0.5 m DEM posts, Voronoi class maps: mixed material edges):
  steep      relief to 55 deg, sun 40 deg, nadir view, codes 11 10 902
  low-sun    relief 35 deg, sun 12 deg (long shadows), view 20 deg, codes 11 4 902
  oblique    relief 40 deg, sun 35 deg, view 45 deg off nadir, codes 10 11 12
  glint      relief 45 deg, sun 25 deg, view 35 deg near the specular direction, codes 903 11 10
  backscatter relief 40 deg, sun 50 deg behind the sensor (phase angle ~10 deg), view 40 deg,
             codes 902 11 4 12 10
Budgets 0.2, 0.05, 0.01, 0.002 (p99 relative error per band over the reference's interior pixels,
core.render.pareto). Per scene:
- the reference: the deferred method, exact H, the DEM's own mesh, 64 point samples per pixel,
  float64 (and one at 256 samples, to show the 64-sample reference's own sampling error); round 3:
  its own error per pixel (the paired-strata standard error, core.render.accuracy.paired_strata_sem)
  and the refined reference -- the 64-sample one with 1024-sample (32 x 32: a grid no render level
  shares) means at the pixels whose own error may exceed a quarter of the budget, over the pixels
  interior by both references' classes -- beside the measured p99, with that reference's own
  estimated p99 (so measured + own bounds the error against the true pixel means);
- the fixed settings (oracle sweep): the deferred method with exact H on the DEM's mesh and 1x /
  2x the camera's GSD, 1 / 4 / 16 / 64 / 256 samples: measured p99 and CPU time (mesh build +
  render); the oracle for a budget is the cheapest fixed setting whose measured p99 meets it;
- the adaptive render (blender.adaptive.render_accuracy) per budget: refused (with the reason) or
  its measured p99 per band, its estimate, CPU time, and the ratios to the oracle's and to the
  reference's time; where the time went (render.auto.seconds: Cycles, shading; the refinement's
  renders and the point samples they rendered) and the estimate per material.
Chart (bench_accuracy.png): per fixed setting on the glint scene, the estimated p99 (core.render.accuracy
applied to that render: sampling from its own samples + mesh at the pixel centres) beside the
measured one, against time; and the adaptive renders' estimated / measured p99 per budget.
Time: CPU seconds of this process (time.process_time: Cycles' threads and the core), one run each
(the machine is shared; ratios measured side by side in one run); a fixed setting's and the
reference's time is the mesh build, the sky-view factor and the render, as the adaptive render's
includes them. Round 6: the fixed settings' and the adaptive render's buffer EXRs go to a run folder
of the benchmark's (as the render command's go to its run folder), not the shared system temporary
folder, whose stale-temporary scan cost ~0.03-0.045 CPU-s a render on this machine (600 entries).
Round 8 (fairness): before a scene's first timed render, an untimed warm-up (_warm_up: one fixed
render, the DEM's mesh at 4 samples, and one adaptive render at 0.2), so that every timed render --
the reference, each fixed setting, each adaptive one -- finds the process's caches warm (Cycles'
first render, the scene's H and material tables, the modules the adaptive render imports). Before,
the reference (first of each scene) paid the tables and, in the first scene, Cycles' first render
(~1 CPU-s), and the first adaptive render of the run (steep at 0.2) the scipy.stats import (~0.5).

Usage: ./ssmc bench accuracy [--quick]   (or .venv/bin/python benchmarks/bench_accuracy.py [--quick])
Writes benchmarks/results/bench_accuracy.json (benchlib.write_results) and bench_accuracy.png.
--pilot (round 3): instead the 1-sample pilot (docs/render.md "[render] accuracy" step 3) on the
same five scenes at 128 x 128 px, where it runs, at budgets 0.2 and 0.05, against the 64-sample
reference and the cheapest of four fixed settings (full / 1x-GSD mesh, 1 / 4 samples):
bench_accuracy_pilot.json; round 6: with CPU seconds beside the point samples (the oracle by CPU the
cheapest in CPU seconds of those that meet the budget; the reference's mesh build, sky view, render).
--overhead (round 6): one refinement render's CPU cost against its point samples
(bench_accuracy_overhead.json; core.render.accuracy.RENDER_OVERHEAD_SAMPLES).
--overhead, round 9: measured inside blender.adaptive._hold (the adaptive render's path since round 8)
beside round 6's path (no hold, ZIP EXRs), interleaved sweeps; "fit" is the hold's.
--boxes (round 9): the adaptive render with refine_boxes' overhead at round 6's 9000 against the current
RENDER_OVERHEAD_SAMPLES, interleaved repeats, the same pixels asserted: bench_accuracy_boxes.json.
--profile (round 8): where the CPU time goes (_Phases: exclusive process CPU seconds per phase --
scene build, sky view, material swaps, Cycles' sync and path tracing, the render operator outside
Cycles (depsgraph, EXR write), EXR read, shading, pixel layers and classes, each estimate step, the
rest) of one adaptive render per budget, of the same render on round 7's path (_round7_path) and of
the oracle's fixed render (from the committed bench_accuracy.json), on PROFILE_SCENES after the
warm-up, PROFILE_REPEATS interleaved repeats (median): bench_accuracy_profile.json.
"""
from __future__ import annotations

from benchlib import pyplot, write_png, write_results  # results JSON with commit, command and machine; charts written atomically (benchlib)
import argparse
import io
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tools"))
RESULTS = ROOT / "benchmarks" / "results"

BUDGETS = (0.2, 0.05, 0.01, 0.002)
SAMPLES = (1, 4, 16, 64, 256)
MESHES = ("full", 1, 2)


def scene_specs():
    from make_heldout_scene import HELDOUT_SEEDS
    s = HELDOUT_SEEDS
    return [
        ("steep", dict(seed=s[0], relief_deg=55.0, sun_elevation_deg=40.0, view_zenith_deg=0.0, codes=(11, 10, 902))),
        ("low-sun", dict(seed=s[1], relief_deg=35.0, sun_elevation_deg=12.0, view_zenith_deg=20.0, codes=(11, 4, 902))),
        ("oblique", dict(seed=s[2], relief_deg=40.0, sun_elevation_deg=35.0, view_zenith_deg=45.0, codes=(10, 11, 12))),
        ("glint", dict(seed=s[3], relief_deg=45.0, sun_elevation_deg=25.0, sun_azimuth_deg=20.0, view_zenith_deg=35.0,
                       view_azimuth_deg=200.0, codes=(903, 11, 10))),
        ("backscatter", dict(seed=s[4], relief_deg=40.0, sun_elevation_deg=50.0, sun_azimuth_deg=200.0,
                             view_zenith_deg=40.0, view_azimuth_deg=200.0, codes=(902, 11, 4, 12, 10))),
    ]


def _point_samples(steps, shape) -> int:
    """Point samples an adaptive render took, from render.auto.steps: the mesh check's 1 per pixel
    for each of the two meshes, the main render's, the pilot's 1-sample image and its strips, each
    refinement box's area x its samples."""
    ny, nx = shape
    n = 0
    for st in steps:
        if st["step"] == "mesh check":
            n += 2 * ny * nx
        elif st["step"] in ("main", "pilot"):
            n += st["samples_per_pixel"] * st["pixels"]
        elif st["step"] in ("refine", "pilot strip"):
            x0, x1, y0, y1 = st["box_px"]
            n += (x1 - x0) * (y1 - y0) * st["samples_per_pixel"]
    return int(n)


def log(msg):
    print(msg, flush=True)


def _build(scene_path, target):
    import bpy

    from ssmc_addon.blender import render
    from ssmc_addon.core.render import renderplan
    from ssmc_addon.core.render.scene import load_scene
    sc = load_scene(scene_path, overrides={"terrain": {"target_gsd_m": target}})
    prep = renderplan.prepare(sc)
    bpy.ops.wm.read_factory_settings(use_empty=True)
    bs = bpy.context.scene
    t = time.process_time()
    ob, info = render.build(prep, bs)
    t = time.process_time() - t
    job = renderplan.job_for(sc.data, prep.bands, prep.illumination, prep.entries, prep.to_sun, prep.params)
    return prep, bs, info, job, t


#: round 8: the untimed warm-up before a scene's timed renders (docs/benchmarks.md round 8: fairness)
WARM_UP = (("fixed", "full", 4), ("adaptive", 0.2))


def _warm_up(scene_path, workdir):
    """Untimed, before any of the scene's timed renders (round 8): one fixed render (the DEM's own mesh,
    4 samples: Cycles' first render of the process, the scene's H and material tables -- the
    caches every later render of the scene finds) and one adaptive render at budget 0.2 (the modules
    only it imports: scipy.special, scipy.optimize). Before, the reference (first of each scene)
    paid the tables and, in the first scene, Cycles' first render; the first adaptive render of the
    process paid the imports (steep at 0.2: +0.3 CPU-s). Returns the CPU seconds of each."""
    fixed, _r = _profile_fixed(scene_path, None, WARM_UP[0][2], workdir, full=True)
    adaptive, _a = _profile_adaptive(scene_path, WARM_UP[1][1], workdir)
    return {"fixed_full_4spp": fixed, "adaptive_0.2": adaptive}


def bench_scene(name, scene_path, chart_scene: bool, workdir=None):
    from ssmc_addon.blender import deferred as bd
    from ssmc_addon.blender import render
    from ssmc_addon.core.render import renderplan as renderplan_mod
    from ssmc_addon.blender.adaptive import render_accuracy
    from ssmc_addon.core.render import accuracy as A
    from ssmc_addon.core.render.pareto import error_stats, pixel_classes
    from ssmc_addon.core.render.scene import load_scene
    from ssmc_addon.errors import SSMCInputError
    q = io.StringIO()
    sc0 = load_scene(scene_path)
    prep0 = renderplan_mod.prepare(sc0)
    px = min(abs(float(v)) for v in prep0.dem.pixel_size_m)
    gsd = float(prep0.gsd_m)
    warm = _warm_up(scene_path, workdir)          # round 8: every timed render below finds warm caches
    log(f"  {name}: warm-up (untimed): fixed {warm['fixed_full_4spp']['total_cpu_s']:.2f} CPU-s, adaptive "
        f"{warm['adaptive_0.2']['total_cpu_s']:.2f} CPU-s")
    # reference (timed: build + render)
    prep, bs, info, job, tb = _build(scene_path, px)
    t = time.process_time()
    sv = bd.sky_view_sampler(prep, info["terrain_gsd_m"], stream=q)
    ref = bd.render_deferred(bs, job, samples=64, h_function="exact", to_view=prep.to_view, sky_view=sv,
                             precision="float64", stream=q, workdir=workdir)
    t_ref = tb + time.process_time() - t
    classes = pixel_classes(bd.render_buffers(bs, 8, sun_name=job.sun_name))
    interior = classes["interior"]
    ref256 = bd.render_deferred(bs, job, samples=256, h_function="exact", to_view=prep.to_view, sky_view=sv,
                                precision="float64", stream=q)
    ref_own = error_stats(ref.radiance, ref256.radiance, job.direct, interior)
    rsem64, ref1024, rsem1024, own64, own1024, inter32 = _reference_sem(prep, bs, info, job, sv, interior)
    interior_r = interior & inter32          # the refined reference's interior: both references' classes
    ref_1024 = error_stats(ref.radiance, ref1024, job.direct, interior_r)
    log(f"  {name}: the references' own estimated p99 (paired-strata standard errors, 99th percentile of the "
        f"normal mixture): 64 samples {own64.max():.3g}, 1024 samples {own1024.max():.3g}; the 64-sample "
        f"reference against the 1024-sample one: p99 {max(ref_1024['p99']):.3g}")
    log(f"  {name}: reference {t_ref:.2f} CPU-s, {int(interior.sum())} interior px; the 64-sample reference "
        f"against a 256-sample one: p99 {max(ref_own['p99']):.3g}")
    fixed = []
    chart_rows = []
    for mesh in MESHES:
        target = px if mesh == "full" else mesh * gsd
        prep, bs, info, job, tb = _build(scene_path, target)
        t = time.process_time()
        sv = bd.sky_view_sampler(prep, info["terrain_gsd_m"], stream=q)
        tb += time.process_time() - t        # the sky-view factor is part of every render
        for n in SAMPLES:
            t = time.process_time()
            r = bd.render_deferred(bs, job, samples=n, h_function="exact", to_view=prep.to_view, sky_view=sv, stream=q,
                                   workdir=workdir)
            tt = tb + time.process_time() - t
            err = error_stats(r.radiance, ref.radiance, job.direct, interior)
            row = {"mesh": mesh, "mesh_gsd_m": info["terrain_gsd_m"], "samples": n, "cpu_s": tt,
                   "measured_p99": err["p99"], "measured_p99_worst": max(err["p99"])}
            fixed.append(row)
            log(f"    fixed mesh {mesh} {n:3d} spp: {tt:6.2f} CPU-s  measured p99 {max(err['p99']):.3g}")
        if chart_scene:
            chart_rows += _estimates_per_fixed(scene_path, prep, bs, info, job, mesh, px, fixed)
    adaptive = []
    for b in BUDGETS:
        import bpy
        bpy.ops.wm.read_factory_settings(use_empty=True)
        sc = load_scene(scene_path, overrides={"render": {"accuracy": b}})
        p = renderplan_mod.prepare(sc)
        t = time.process_time()
        w = time.perf_counter()
        try:
            rr, _ci = render_accuracy(p, bpy.context.scene, b, render.adaptive_tools(), stream=q, workdir=workdir)
        except SSMCInputError as exc:
            tt = time.process_time() - t
            adaptive.append({"budget": b, "refused": True, "reason": exc.message, "cpu_s": tt})
            log(f"    adaptive {b:g}: refused after {tt:.2f} CPU-s: {exc.message[:160]}")
            continue
        tt, wall = time.process_time() - t, time.perf_counter() - w
        auto = rr.method["auto"]
        err = error_stats(rr.radiance, ref.radiance, job.direct, interior)
        err256 = error_stats(rr.radiance, ref256.radiance, job.direct, interior)
        # the refined reference: the 64-sample one, with the 1024-sample (32 x 32: a grid no render
        # level shares) values at the pixels whose own error may exceed a quarter of the budget
        # (2.807 x its relative paired-strata standard error, any band)
        need = A.refined_reference_need(rsem64, b)
        ref_r = np.where(need[..., None], ref1024, ref.radiance)
        err_r = error_stats(rr.radiance, ref_r.astype(np.float64), job.direct, interior_r)
        rsem_r = np.where(need[..., None], rsem1024, rsem64)
        own_r = A.sampling_quantile(rsem_r[interior_r], np.full(int(interior_r.sum()), 64), percentile=99.0)
        ok = [f for f in fixed if f["measured_p99_worst"] <= b]
        oracle = min(ok, key=lambda f: f["cpu_s"]) if ok else None
        row = {"budget": b, "refused": False, "cpu_s": tt, "wall_s": wall,
               "estimate_p99": [e["estimate_p99"] for e in auto["estimate"]["per_band"]],
               "measured_p99": err["p99"], "measured_p99_vs_256": err256["p99"],
               "within_budget_every_band": bool(max(err["p99"]) <= b),
               "measured_p99_vs_refined_reference": err_r["p99"], "refined_reference_pixels": int(need.sum()),
               "refined_reference_own_p99": own_r.tolist(),
               # trustworthy: the error against the refined reference plus that reference's own
               # estimated p99 within the budget in every band (|L - mu| <= |L - R| + |R - mu|)
               "within_budget_with_reference_error": bool(np.all(np.asarray(err_r["p99"]) + own_r <= b)),
               "estimate_bounds_measured": bool(all(m <= e["estimate_p99"] for m, e in
                                                    zip(err["p99"], auto["estimate"]["per_band"]))),
               "settings": auto["settings"], "start": auto["start"], "steps": auto["steps"],
               "seconds_breakdown": auto["seconds"], "estimate_by_code": auto["estimate"]["by_code"],
               "refine_renders": sum(1 for st in auto["steps"] if st["step"] == "refine"),
               "refine_point_samples": sum((st["box_px"][1] - st["box_px"][0]) * (st["box_px"][3] - st["box_px"][2])
                                           * st["samples_per_pixel"] for st in auto["steps"] if st["step"] == "refine"),
               "oracle": oracle, "ratio_to_oracle": (tt / oracle["cpu_s"]) if oracle else None,
               # a cost that is not wall time: point samples rendered (every Cycles buffer sample the
               # render took: the mesh check's, the main render's, every refinement box's whole area)
               # against the oracle's fixed samples per pixel x the image's pixels
               "point_samples": _point_samples(auto["steps"], rr.radiance.shape[:2]),
               "oracle_point_samples": (oracle["samples"] * int(np.prod(rr.radiance.shape[:2]))) if oracle else None,
               "ratio_to_reference": tt / t_ref}
        row["ratio_point_samples"] = (row["point_samples"] / row["oracle_point_samples"]) if oracle else None
        adaptive.append(row)
        log(f"    adaptive {b:g}: {tt:.2f} CPU-s, measured p99 {max(err['p99']):.3g} (est {max(row['estimate_p99']):.3g})"
            f", {'within' if row['within_budget_every_band'] else 'OVER'}; oracle "
            + (f"mesh {oracle['mesh']} {oracle['samples']} spp {oracle['cpu_s']:.2f} CPU-s -> {row['ratio_to_oracle']:.2f}x"
               if oracle else "none meets it") + f"; {row['ratio_to_reference']:.2f}x the reference")
    return {"scene": name, "interior_pixels": int(interior.sum()), "reference_cpu_s": t_ref,
            "warm_up": {k: v["total_cpu_s"] for k, v in warm.items()},
            "reference64_vs_256_p99": ref_own["p99"], "reference64_vs_1024_p99": ref_1024["p99"],
            "refined_reference_interior_pixels": int(interior_r.sum()),
            "reference64_own_estimate_p99": own64.tolist(), "reference1024_own_estimate_p99": own1024.tolist(), "fixed": fixed, "adaptive": adaptive,
            "chart": chart_rows}


def _reference_sem(prep, bs, info, job, sv, interior):
    """The reference's own sampling error and the refined reference (untimed): per pixel the
    paired-strata standard error of the 64-sample (8 x 8) grid mean over the pixel's radiance
    (core.render.accuracy.paired_strata_sem; the same buffers and shading as the reference), the
    1024-sample (core.render.accuracy.REFINED_REFERENCE_K) means and their standard errors, and the 99th percentile of
    the normal mixture each level's standard errors imply over the interior pixels, per band.
    Returns (rsem64, mean1024, rsem1024, own64, own1024, the interior pixels by the 1024 samples'
    classes: a pixel whose 32 x 32 samples show an edge or a shadow boundary is antialiasing, as
    core.render.pareto classes the reference's pixels)."""
    from ssmc_addon.blender import render
    from ssmc_addon.blender.adaptive import _Ctx
    from ssmc_addon.core.render import accuracy as A
    ctx = _Ctx(prep, bs, job, info, 1, "float64", None, render.adaptive_tools())
    from ssmc_addon.core.render.pareto import pixel_classes
    out, means = [], []
    for k in (8, A.REFINED_REFERENCE_K):
        b = ctx.buffers(k)
        ps, _ = ctx.shade_samples(b, sv, precision="float64")
        mean, sem = A.pixel_mean_sem(ps, k, stratified=True)
        del ps
        out.append(sem / A.relative_scale(mean, job.direct))
        means.append(mean)
    inter32 = pixel_classes(b)["interior"]
    n = int(interior.sum())
    own = [A.sampling_quantile(r[interior], np.full(n, 64), percentile=99.0) for r in out]
    return out[0], means[1], out[1], own[0], own[1], inter32


def _estimates_per_fixed(scene_path, prep, bs, info, job, mesh, px, fixed):
    """core.render.accuracy's estimate of each fixed setting on this mesh (untimed): sampling from the
    render's own samples, mesh from the pixel centres against the DEM's own mesh."""
    from ssmc_addon.blender import deferred as bd
    from ssmc_addon.blender import render
    from ssmc_addon.blender.adaptive import _Ctx
    from ssmc_addon.core.render import accuracy as A
    from ssmc_addon.core.render.pareto import pixel_classes
    q = io.StringIO()
    tools = render.adaptive_tools()
    ctx = _Ctx(prep, bs, job, info, 1, "float32", None, tools)
    sv = bd.sky_view_sampler(prep, info["terrain_gsd_m"], stream=q)
    mesh_part = np.zeros(len(job.bands))
    if mesh != "full":
        # the DEM's own mesh beside it, sampled at the pixel centres
        from ssmc_addon.blender import terrain
        cm = prep.classmap
        full = terrain.build_terrain(prep.dem, cm, name="bench full", target_gsd_m=None,
                                     known_codes=set(prep.library.codes()))
        coarse = bs.objects["SSMC Terrain"]
        bf = ctx.buffers(1, hide=[coarse])
        bc = ctx.buffers(1, hide=[full])
        rf, _ = ctx.shade_samples(bf, bd.sky_view_sampler(prep, px, stream=q))
        rc, _ = ctx.shade_samples(bc, sv)
        rf = np.where((bf.alpha > 0.5)[..., None], rf, np.nan)
        rc = np.where((bc.alpha > 0.5)[..., None], rc, np.nan)
        off = np.isnan(rf[..., 0]) & np.isnan(rc[..., 0])
        diff = np.where(off[..., None], 0.0, A.relative_difference(rc, rf, job.direct))
        full.hide_render = True
    else:
        diff = None
    out = []
    for n in sorted({r["samples"] for r in fixed if r["mesh"] == mesh}):
        if n < 4:
            continue                  # one sample: no standard error
        k = int(round(n ** 0.5))
        buf = ctx.buffers(k)
        ps, _ = ctx.shade_samples(buf, sv)
        mean, sem = A.pixel_mean_sem(ps, k, stratified=True)
        interior = pixel_classes(buf)["interior"]
        rs = sem / A.relative_scale(mean, job.direct)
        samp = A.sampling_quantile(rs[interior], np.full(int(interior.sum()), n))
        if diff is not None:
            mesh_part = A.mesh_quantile(diff, interior)
        est = samp + mesh_part + 2e-6
        f = next(r for r in fixed if r["mesh"] == mesh and r["samples"] == n)
        out.append({"mesh": mesh, "samples": n, "cpu_s": f["cpu_s"], "measured_p99_worst": f["measured_p99_worst"],
                    "estimated_p99_worst": float(est.max()), "sampling": float(samp.max()),
                    "mesh_part": float(mesh_part.max())})
    return out


def chart(doc, path):
    plt = pyplot()
    fig, axes = plt.subplots(1, 2, figsize=(15, 6.5))
    cs = next(s for s in doc["scenes"] if s["chart"])
    ax = axes[0]
    for r in cs["chart"]:
        lab = f"mesh {r['mesh']}, {r['samples']} spp"
        ax.scatter(r["cpu_s"], r["measured_p99_worst"], c="C0", marker="o", zorder=3)
        ax.scatter(r["cpu_s"], r["estimated_p99_worst"], c="C3", marker="^", zorder=3)
        ax.plot([r["cpu_s"]] * 2, [r["measured_p99_worst"], r["estimated_p99_worst"]], c="0.6", lw=0.8)
        ax.annotate(lab, (r["cpu_s"], r["estimated_p99_worst"]), fontsize=6, xytext=(3, 2), textcoords="offset points")
    ax.scatter([], [], c="C0", marker="o", label="measured p99 (vs 64-sample reference)")
    ax.scatter([], [], c="C3", marker="^", label="estimated p99 (core.render.accuracy, from the render itself)")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("CPU seconds (mesh build + render)")
    ax.set_ylabel("p99 relative error, worst band")
    ax.set_title(f"fixed deferred settings on the held-out scene '{cs['scene']}'", fontsize=9)
    ax.legend(fontsize=7)
    ax.grid(True, which="both", alpha=0.3)
    ax = axes[1]
    for k, s in enumerate(doc["scenes"]):
        for a in s["adaptive"]:
            if a["refused"]:
                ax.scatter(a["budget"], a["budget"] * 1.6, c=f"C{k}", marker="x")
                continue
            ax.scatter(a["budget"], max(a["measured_p99"]), c=f"C{k}", marker="o")
            ax.scatter(a["budget"], max(a["estimate_p99"]), c=f"C{k}", marker="^")
        ax.scatter([], [], c=f"C{k}", label=s["scene"])
    b = np.array(BUDGETS)
    ax.plot(b, b, c="k", lw=0.8, label="budget")
    ax.scatter([], [], c="0.3", marker="o", label="measured")
    ax.scatter([], [], c="0.3", marker="^", label="estimated")
    ax.scatter([], [], c="0.3", marker="x", label="refused (plotted at 1.6x budget)")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("[render] accuracy (budget, p99)")
    ax.set_ylabel("p99 relative error, worst band")
    ax.set_title("adaptive render on the 5 held-out scenes", fontsize=9)
    ax.legend(fontsize=7)
    ax.grid(True, which="both", alpha=0.3)
    fig.suptitle(doc["command"], fontsize=8)
    fig.tight_layout()
    write_png(path, fig, dpi=120)


#: the pilot check (--pilot): image size (px per side), budgets, the fixed settings swept for its
#: oracle (mesh, samples) -- at these budgets nothing above 4 samples can be the cheapest
PILOT_PX = 128
PILOT_BUDGETS = (0.2, 0.05)
PILOT_FIXED = (("full", 1), ("full", 4), (1, 1), (1, 4))


def bench_pilot(name, scene_path, workdir=None):
    """The 1-sample pilot on a held-out scene at PILOT_PX px (where it runs): per budget the adaptive
    render's measured p99 against the 64-sample reference, its estimate, whether the pilot ended the
    render, its point samples against the cheapest of PILOT_FIXED that meets the budget."""
    from ssmc_addon.blender import deferred as bd
    from ssmc_addon.blender import render
    from ssmc_addon.blender.adaptive import render_accuracy
    from ssmc_addon.core.render import renderplan as renderplan_mod
    from ssmc_addon.core.render.pareto import error_stats, pixel_classes
    from ssmc_addon.core.render.scene import load_scene
    from ssmc_addon.errors import SSMCInputError
    q = io.StringIO()
    prep0 = renderplan_mod.prepare(load_scene(scene_path))
    px = min(abs(float(v)) for v in prep0.dem.pixel_size_m)
    gsd = float(prep0.gsd_m)
    prep, bs, info, job, tb = _build(scene_path, px)
    t = time.process_time()
    sv = bd.sky_view_sampler(prep, info["terrain_gsd_m"], stream=q)
    ref = bd.render_deferred(bs, job, samples=64, h_function="exact", to_view=prep.to_view, sky_view=sv,
                             precision="float64", stream=q, workdir=workdir)
    t_ref = tb + time.process_time() - t          # round 6: CPU seconds (mesh build, sky view, render)
    interior = pixel_classes(bd.render_buffers(bs, 8, sun_name=job.sun_name))["interior"]
    fixed = []
    for mesh, n in PILOT_FIXED:
        prep, bs, info, job, tb = _build(scene_path, px if mesh == "full" else mesh * gsd)
        t = time.process_time()
        svm = bd.sky_view_sampler(prep, info["terrain_gsd_m"], stream=q)
        r = bd.render_deferred(bs, job, samples=n, h_function="exact", to_view=prep.to_view, sky_view=svm, stream=q,
                               workdir=workdir)
        fixed.append({"mesh": mesh, "samples": n, "cpu_s": tb + time.process_time() - t,
                      "measured_p99_worst": max(error_stats(r.radiance, ref.radiance, job.direct, interior)["p99"])})
    rows = []
    npx = PILOT_PX * PILOT_PX
    for b in PILOT_BUDGETS:
        import bpy
        bpy.ops.wm.read_factory_settings(use_empty=True)
        p = renderplan_mod.prepare(load_scene(scene_path, overrides={"render": {"accuracy": b}}))
        t = time.process_time()
        try:
            rr, _ci = render_accuracy(p, bpy.context.scene, b, render.adaptive_tools(), stream=q, workdir=workdir)
        except SSMCInputError as exc:
            rows.append({"budget": b, "refused": True, "reason": exc.message, "cpu_s": time.process_time() - t})
            log(f"    pilot {name} {b:g}: refused")
            continue
        auto = rr.method["auto"]
        err = error_stats(rr.radiance, ref.radiance, job.direct, interior)
        cpu = time.process_time() - t
        ok = [f for f in fixed if f["measured_p99_worst"] <= b]
        oracle = min(ok, key=lambda f: f["samples"]) if ok else None
        oracle_cpu = min(ok, key=lambda f: f["cpu_s"]) if ok else None
        ps = _point_samples(auto["steps"], rr.radiance.shape[:2])
        row = {"budget": b, "refused": False, "cpu_s": cpu, "oracle_cpu": oracle_cpu,
               "ratio_to_oracle_cpu": (cpu / oracle_cpu["cpu_s"]) if oracle_cpu else None,
               "ratio_to_reference_cpu": cpu / t_ref, "ratio_point_samples_to_reference": ps / (64 * npx),
               "ended_by_pilot": "pilot" in auto["estimate"]["how"]["sampling"],
               "estimate_p99": [e["estimate_p99"] for e in auto["estimate"]["per_band"]],
               "measured_p99": err["p99"], "within_budget_every_band": bool(max(err["p99"]) <= b),
               "estimate_bounds_measured": bool(all(m <= e["estimate_p99"] for m, e in
                                                    zip(err["p99"], auto["estimate"]["per_band"]))),
               "settings": auto["settings"], "point_samples": ps, "oracle": oracle,
               "ratio_point_samples": ps / (oracle["samples"] * npx) if oracle else None}
        rows.append(row)
        log(f"    pilot {name} {b:g}: measured p99 {max(err['p99']):.3g} (est {max(row['estimate_p99']):.3g}), "
            f"{'ended by the pilot' if row['ended_by_pilot'] else 'refined'}; point samples "
            + (f"{row['ratio_point_samples']:.2f}x the oracle's ({oracle['mesh']}, {oracle['samples']} spp)"
               if oracle else "- (no swept setting meets it)")
            + (f"; CPU {cpu:.2f} s = {row['ratio_to_oracle_cpu']:.2f}x the oracle's" if oracle_cpu else "")
            + f", {row['ratio_to_reference_cpu']:.2f}x the reference's")
    return {"scene": name, "px": PILOT_PX, "interior_pixels": int(interior.sum()), "reference_cpu_s": t_ref,
            "fixed": fixed, "adaptive": rows}


#: the per-render cost measurement (--overhead): box sides (px) at each k, repeats (medians)
OVERHEAD_BOXES = (1, 4, 8, 16, 24, 48)
OVERHEAD_KS = (2, 4, 8)
OVERHEAD_REPEATS = 5
#: round 9: the two render paths measured side by side (interleaved sweeps): "hold" as the adaptive
#: render pays a refinement render since round 8 (inside blender.adaptive._hold: persistent data, the
#: buffer materials swapped once; uncompressed EXRs, _Ctx.EXR_CODEC), "no hold" as round 6 measured it
#: (each render swaps the materials itself, persistent data off, ZIP EXRs: bench_accuracy._round7_path)
OVERHEAD_PATHS = ("hold", "no hold")


def _fit_overhead(rows):
    """Least-squares lines over every (k, box) median: render CPU-s = fixed + per_sample x the box's
    point samples, and the shading's line beside it; overhead_point_samples = fixed / per_sample (what
    core.render.accuracy.RENDER_OVERHEAD_SAMPLES stands for)."""
    x = np.array([r["point_samples"] for r in rows], float)
    b_, a_ = np.polyfit(x, np.array([r["render_cpu_s"] for r in rows]), 1)
    bs_, as_ = np.polyfit(x, np.array([r["shade_cpu_s"] for r in rows]), 1)
    return {"fixed_cpu_s": float(a_), "cpu_s_per_point_sample": float(b_), "overhead_point_samples": float(a_ / b_),
            "shading_fixed_cpu_s": float(as_), "shading_cpu_s_per_point_sample": float(bs_),
            "model": "Cycles render CPU-s = fixed + per_sample x the box's point samples, least "
                     "squares over every (k, box) median; the shading's line beside it"}


def bench_overhead(scene_path, workdir):
    """CPU seconds (time.process_time, median of OVERHEAD_REPEATS) of one refinement render: a Cycles
    buffer render of a square box of side s px at k x k point samples per pixel through
    blender.adaptive._Ctx.buffers (render border, the EXR in `workdir` as the render command's run
    folder), and the per-sample shading of its pixels (pixel_stats, the box's pixels all selected).
    A least-squares line render CPU-s = a + b x the box's point samples over all boxes gives the fixed
    cost of a render a, the cost per rendered point sample b and their ratio a / b -- what
    core.render.accuracy.refine_boxes' RENDER_OVERHEAD_SAMPLES stands for (the shading runs on the
    selected pixels' samples only, the same whatever boxes hold them: not part of the box choice;
    its own line is reported beside it).
    Round 9: per render path of OVERHEAD_PATHS, OVERHEAD_REPEATS sweeps of every (k, box), the paths'
    sweeps interleaved (hold, no hold, hold, ...: the shared machine's load falls on both alike). A
    "hold" sweep runs inside one blender.adaptive._hold, as the adaptive render's renders do, and
    starts with an untimed whole-image render at k = 2 (the adaptive render's first render in its hold
    pays the persistent data's first sync; its refinement renders come after it); its boxes follow in
    the adaptive render's order (by k, then box). A "no hold" sweep is round 6's measurement
    (_round7_path's settings: no hold, ZIP EXRs)."""
    from ssmc_addon.blender import adaptive
    from ssmc_addon.blender import deferred as bd
    from ssmc_addon.blender import render
    q = io.StringIO()
    prep0 = __import__("ssmc_addon.core.render.renderplan", fromlist=["prepare"])
    from ssmc_addon.core.render.scene import load_scene
    p0 = prep0.prepare(load_scene(scene_path))
    px = min(abs(float(v)) for v in p0.dem.pixel_size_m)
    prep, bs, info, job, _tb = _build(scene_path, px)
    tools = render.adaptive_tools()
    sv = bd.sky_view_sampler(prep, info["terrain_gsd_m"], stream=q)
    ny, nx = int(bs.render.resolution_y), int(bs.render.resolution_x)
    cases = [(k, min(side, nx, ny)) for k in OVERHEAD_KS for side in OVERHEAD_BOXES]
    times = {path: {c: ([], []) for c in cases} for path in OVERHEAD_PATHS}

    def sweep(ctx, path):
        for k, side in cases:
            box = (0, side, 0, side) if side < nx else None
            t = time.process_time()
            b = ctx.buffers(k, box=box)
            times[path][(k, side)][0].append(time.process_time() - t)
            t = time.process_time()
            ctx.pixel_stats(b, k, sv, only=adaptive._expand(np.ones((side, side), bool), k))
            times[path][(k, side)][1].append(time.process_time() - t)

    adaptive._Ctx(prep, bs, job, info, 1, "float32", workdir, tools).buffers(2, box=(0, 4, 0, 4))  # warm-up
    for rep in range(OVERHEAD_REPEATS):
        for path in OVERHEAD_PATHS:
            if path == "hold":
                with adaptive._hold(bs, tools) as hold:
                    ctx = adaptive._Ctx(prep, bs, job, info, 1, "float32", workdir, tools, hold=hold)
                    ctx.buffers(2)                # untimed: the hold's first render (the persistent data's sync)
                    sweep(ctx, path)
            else:
                with _round7_path():
                    sweep(adaptive._Ctx(prep, bs, job, info, 1, "float32", workdir, tools), path)
        log(f"    sweep {rep + 1}/{OVERHEAD_REPEATS} of {len(cases)} boxes per path done")
    out = {}
    for path in OVERHEAD_PATHS:
        rows = []
        for k, side in cases:
            render_s, shade_s = times[path][(k, side)]
            rows.append({"k": k, "box_px": side, "point_samples": side * side * k * k,
                         "render_cpu_s": float(np.median(render_s)), "shade_cpu_s": float(np.median(shade_s)),
                         "render_cpu_s_all": render_s, "shade_cpu_s_all": shade_s})
            log(f"    {path:7s} k {k} box {side:2d} px ({side * side * k * k:6d} samples): render "
                f"{rows[-1]['render_cpu_s']:.4f} CPU-s, shading {rows[-1]['shade_cpu_s']:.4f} "
                f"(medians of {OVERHEAD_REPEATS})")
        out[path] = {"rows": rows, "fit": _fit_overhead(rows)}
    return out


def main_overhead(a):
    import json

    from make_heldout_scene import make_scene
    from ssmc_addon.core.files.atomic import private_tempdir
    t0 = time.perf_counter()
    name, spec = scene_specs()[0]
    prev = Path(a.out) / "bench_accuracy_overhead.json"
    round6 = None
    if prev.is_file():                            # the previous run's fit (round 6's: no hold), for comparison
        old = json.loads(prev.read_text())
        round6 = old.get("round6") or {"fit": old.get("fit"), "provenance": old.get("provenance")}
    with private_tempdir(prefix="ssmc_bench_accuracy_overhead_") as tmp:
        p = make_scene(Path(tmp) / name, px=48, name=name, **spec)
        run = Path(tmp) / "run"
        run.mkdir()
        log(f"bench accuracy --overhead: scene {name} (48 x 48 px, seed {spec['seed']})")
        res = bench_overhead(p, run)
    doc = {"command": "python benchmarks/bench_accuracy.py --overhead", "scene": name, "spec": spec,
           "paths": list(OVERHEAD_PATHS), "rows": res["hold"]["rows"], "fit": res["hold"]["fit"],
           "no_hold": res["no hold"], "round6": round6,
           "note": "rows / fit: inside blender.adaptive._hold (the adaptive render's path since round 8); "
                   "no_hold: the same sweeps, interleaved, without it (round 6's path: no hold, ZIP EXRs); "
                   "round6: round 6's committed fit (no hold), as it was",
           "seconds": time.perf_counter() - t0}
    write_results(Path(a.out) / "bench_accuracy_overhead.json", doc)
    for path in OVERHEAD_PATHS:
        f = res[path]["fit"]
        log(f"bench accuracy --overhead: {path}: a render costs {f['fixed_cpu_s']:.4f} CPU-s fixed + "
            f"{f['cpu_s_per_point_sample']:.3g} CPU-s per point sample: {f['overhead_point_samples']:.0f} point "
            f"samples' worth (shading {f['shading_fixed_cpu_s']:.4f} + {f['shading_cpu_s_per_point_sample']:.3g} "
            f"per selected sample)")
    log(f"bench accuracy --overhead: wrote {Path(a.out) / 'bench_accuracy_overhead.json'}")
    return 0


#: the profile (--profile): the scenes (two held-out ones: the first of the run -- where a cold cache
#: would fall -- and one the round 6-7 text names) and the phases timed (module, attribute, phase);
#: every phase's time is exclusive (a phase called inside another is not charged to the outer one)
PROFILE_SCENES = ("steep", "low-sun")
PROFILE_REPEATS = 3
PROFILE_PHASES = (
    ("ssmc_addon.blender.render", "build", "scene build (terrain mesh, camera, sun, SSMC materials)"),
    ("ssmc_addon.blender.terrain", "build_terrain", "scene build (terrain mesh, camera, sun, SSMC materials)"),
    ("ssmc_addon.blender.deferred", "sky_view_sampler", "sky-view factor (horizon search on the DEM)"),
    ("ssmc_addon.blender.deferred.buffer_materials", "__enter__", "buffer material swap and restore"),
    ("ssmc_addon.blender.deferred.buffer_materials", "_restore", "buffer material swap and restore"),
    ("ssmc_addon.core.files.atomic", "cleanup_stale_temps", "buffer EXR folder's stale-temporary scan"),
    ("ssmc_addon.blender.cycles_io", "render_still_to", "bpy.ops.render.render outside Cycles (depsgraph, EXR write)"),
    ("cycles.engine", "create", "Cycles session create"),
    ("cycles.engine", "reset", "Cycles scene sync (reset)"),
    ("cycles.engine", "render", "Cycles render (path tracing)"),
    ("cycles.engine", "render_frame_finish", "Cycles render frame finish"),
    ("ssmc_addon.blender.cycles_io", "read_pass_exr", "buffer EXR read"),
    ("ssmc_addon.core.render.deferred", "shade", "shading (core.render.deferred.shade)"),
    ("ssmc_addon.core.render.bandkernel", "_material", "H / material tables (bandkernel._material)"),
    ("ssmc_addon.core.render.bandkernel", "_exact_rows", "H / material tables (bandkernel._material)"),
    ("ssmc_addon.core.render.deferred", "pixel_geometry", "pixel layers (geometry, illumination)"),
    ("ssmc_addon.core.render.deferred", "pixel_illumination", "pixel layers (geometry, illumination)"),
    ("ssmc_addon.core.render.accuracy", "pixel_mean_sem", "estimate: pixel mean and standard error"),
    ("ssmc_addon.core.render.accuracy", "paired_strata_sem", "estimate: pixel mean and standard error"),
    ("ssmc_addon.core.render.accuracy", "sampling_quantile", "estimate: sampling quantile"),
    ("ssmc_addon.core.render.accuracy", "curvature_bound", "estimate: curvature bound"),
    ("ssmc_addon.core.render.accuracy", "refine_mask", "estimate: refine mask and boxes"),
    ("ssmc_addon.core.render.accuracy", "refine_boxes", "estimate: refine mask and boxes"),
    ("ssmc_addon.core.render.accuracy", "two_level_bound", "estimate: two-level bound, mesh part"),
    ("ssmc_addon.core.render.accuracy", "mesh_quantile", "estimate: two-level bound, mesh part"),
    ("ssmc_addon.core.render.accuracy", "relative_difference", "estimate: two-level bound, mesh part"),
    ("ssmc_addon.core.render.pareto", "pixel_classes", "pixel classes (core.render.pareto)"),
    ("ssmc_addon.core.render.methodchoice", "starting_guess", "starting guess (bounds table)"),
)
OTHER_PHASE = "other (Python bookkeeping: the rest of the timed region)"


class _Phases:
    """Exclusive process CPU seconds (time.process_time: every thread's) per phase of PROFILE_PHASES,
    by wrapping those functions for the block's duration (a stack: a phase called inside another is
    charged to itself only), and the calls of each; `total` the block's CPU seconds; the rest is
    OTHER_PHASE. Restores every wrapped function on exit. Times are those of the wrapped code plus
    one process_time() pair per call (~1 us)."""

    def __init__(self):
        self.cpu, self.calls, self.stack, self.saved = {}, {}, [], []

    def _wrap(self, fn, phase):
        me = self

        def wrapper(*a, **kw):
            now = time.process_time()
            if me.stack:
                top = me.stack[-1]
                me.cpu[top[0]] = me.cpu.get(top[0], 0.0) + now - top[1]
            me.stack.append([phase, now])
            me.calls[phase] = me.calls.get(phase, 0) + 1
            try:
                return fn(*a, **kw)
            finally:
                end = time.process_time()
                ph, t0 = me.stack.pop()
                me.cpu[ph] = me.cpu.get(ph, 0.0) + end - t0
                if me.stack:
                    me.stack[-1][1] = end
        wrapper.__wrapped__ = fn
        return wrapper

    def __enter__(self):
        import importlib
        for mod, attr, phase in PROFILE_PHASES:
            if mod.endswith(".buffer_materials"):
                owner = importlib.import_module(mod.rsplit(".", 1)[0]).buffer_materials
            else:
                owner = importlib.import_module(mod)
            fn = getattr(owner, attr)
            self.saved.append((owner, attr, fn))
            setattr(owner, attr, self._wrap(fn, phase))
        self.t0 = time.process_time()
        return self

    def __exit__(self, *exc):
        self.total = time.process_time() - self.t0
        for owner, attr, fn in reversed(self.saved):
            setattr(owner, attr, fn)
        self.saved = []
        return False

    def record(self) -> dict:
        phases = {ph: {"cpu_s": self.cpu.get(ph, 0.0), "calls": self.calls.get(ph, 0)}
                  for ph in dict.fromkeys(p for _m, _a, p in PROFILE_PHASES)}
        phases = {ph: v for ph, v in phases.items() if v["calls"]}
        phases[OTHER_PHASE] = {"cpu_s": self.total - sum(v["cpu_s"] for v in phases.values()), "calls": None}
        return {"total_cpu_s": self.total, "phases": phases}


def _profile_fixed(scene_path, target, samples, workdir, full=False):
    """One fixed setting's render as bench_scene times it (mesh build, sky-view factor, render_deferred),
    profiled by _Phases (`target`: the mesh's GSD, m; `full`: the DEM's own). Returns (the profile,
    the render)."""
    from ssmc_addon.blender import deferred as bd
    from ssmc_addon.core.render import renderplan
    from ssmc_addon.core.render.scene import load_scene
    import bpy
    from ssmc_addon.blender import render
    q = io.StringIO()
    if full:
        target = min(abs(float(v)) for v in renderplan.prepare(load_scene(scene_path)).dem.pixel_size_m)
    sc = load_scene(scene_path, overrides={"terrain": {"target_gsd_m": target}})
    prep = renderplan.prepare(sc)
    bpy.ops.wm.read_factory_settings(use_empty=True)
    bs = bpy.context.scene
    with _Phases() as ph:
        ob, info = render.build(prep, bs)
        sv = bd.sky_view_sampler(prep, info["terrain_gsd_m"], stream=q)
        ph_job = time.process_time()
        job = renderplan.job_for(sc.data, prep.bands, prep.illumination, prep.entries, prep.to_sun, prep.params)
        ph.t0 += time.process_time() - ph_job         # the job is made outside bench_scene's timed region
        r = bd.render_deferred(bs, job, samples=samples, h_function="exact", to_view=prep.to_view, sky_view=sv,
                               stream=q, workdir=workdir)
    return ph.record(), r


def _profile_adaptive(scene_path, budget, workdir):
    """One adaptive render as bench_scene times it (render_accuracy), profiled by _Phases: (the profile,
    the render's render.auto or the refusal's message)."""
    import bpy
    from ssmc_addon.blender import render
    from ssmc_addon.blender.adaptive import render_accuracy
    from ssmc_addon.core.render import renderplan
    from ssmc_addon.core.render.scene import load_scene
    from ssmc_addon.errors import SSMCInputError
    q = io.StringIO()
    bpy.ops.wm.read_factory_settings(use_empty=True)
    p = renderplan.prepare(load_scene(scene_path, overrides={"render": {"accuracy": budget}}))
    with _Phases() as ph:
        try:
            rr, _ci = render_accuracy(p, bpy.context.scene, budget, render.adaptive_tools(), stream=q, workdir=workdir)
            out = rr.method["auto"]
        except SSMCInputError as exc:
            out = exc.message
    return ph.record(), out


class _round7_path:
    """Context: blender.adaptive.render_accuracy as in round 7, for the profile's side-by-side: without
    its _hold (each buffer render swaps the materials itself, persistent data as the scene has it),
    shading a refinement box's whole buffer (blender.adaptive._Ctx.SHADE_SELECTED_ALONE False) and
    the buffer EXR ZIP-compressed (_Ctx.EXR_CODEC "ZIP")."""

    class _Null:
        def __init__(self, scene, tools):
            pass

        def __enter__(self):
            return self

        def __exit__(self, *exc):
            return False

        def materials(self, sun_name):
            pass

        def release(self):
            pass

    def __enter__(self):
        from ssmc_addon.blender import adaptive
        self.saved = adaptive._hold, adaptive._Ctx.SHADE_SELECTED_ALONE, adaptive._Ctx.EXR_CODEC
        adaptive._hold, adaptive._Ctx.SHADE_SELECTED_ALONE, adaptive._Ctx.EXR_CODEC = self._Null, False, "ZIP"
        return self

    def __exit__(self, *exc):
        from ssmc_addon.blender import adaptive
        adaptive._hold, adaptive._Ctx.SHADE_SELECTED_ALONE, adaptive._Ctx.EXR_CODEC = self.saved
        return False


#: round 9 (--boxes): the box cost models compared side by side: round 6's RENDER_OVERHEAD_SAMPLES
#: (measured without the hold) and the current one (measured inside it)
BOXES_OVERHEADS = (9000, None)


class _box_overhead:
    """Context: core.render.accuracy.refine_boxes with `overhead_samples` = n (None: the module's own
    RENDER_OVERHEAD_SAMPLES, unchanged), as blender.adaptive calls it (A.refine_boxes)."""

    def __init__(self, n):
        self.n = n

    def __enter__(self):
        import functools

        from ssmc_addon.core.render import accuracy as A
        self.saved = A.refine_boxes
        if self.n is not None:
            A.refine_boxes = functools.partial(self.saved, overhead_samples=self.n)
        return self

    def __exit__(self, *exc):
        from ssmc_addon.core.render import accuracy as A
        A.refine_boxes = self.saved
        return False


def _timed_adaptive(scene_path, budget, workdir):
    """(CPU s, render.auto or the refusal's message, the radiance or None) of one adaptive render as
    bench_scene times it (time.process_time around render_accuracy)."""
    import bpy
    from ssmc_addon.blender import render
    from ssmc_addon.blender.adaptive import render_accuracy
    from ssmc_addon.core.render import renderplan
    from ssmc_addon.core.render.scene import load_scene
    from ssmc_addon.errors import SSMCInputError
    q = io.StringIO()
    bpy.ops.wm.read_factory_settings(use_empty=True)
    p = renderplan.prepare(load_scene(scene_path, overrides={"render": {"accuracy": budget}}))
    t = time.process_time()
    try:
        rr, _ci = render_accuracy(p, bpy.context.scene, budget, render.adaptive_tools(), stream=q, workdir=workdir)
        return time.process_time() - t, rr.method["auto"], rr.radiance
    except SSMCInputError as exc:
        return time.process_time() - t, exc.message, None


def main_boxes(a):
    """--boxes (round 9): per held-out scene (48 x 48 px, as --quick) after bench_scene's warm-up, per
    budget, PROFILE_REPEATS times interleaved, the adaptive render with refine_boxes' overhead at each of
    BOXES_OVERHEADS (round 6's 9000, the current constant): CPU seconds (median), refinement renders,
    point samples; asserted: the same radiance bit for bit and the same estimate (the boxes change
    which renders hold a pixel, never its samples), so only the cost differs. bench_accuracy_boxes.json."""
    from make_heldout_scene import make_scene
    from ssmc_addon.core.files.atomic import private_tempdir
    from ssmc_addon.core.render import accuracy as A
    t0 = time.perf_counter()
    labels = [str(n) if n is not None else f"{A.RENDER_OVERHEAD_SAMPLES} (current)" for n in BOXES_OVERHEADS]
    out = []
    with private_tempdir(prefix="ssmc_bench_accuracy_boxes_") as tmp:
        for name, spec in scene_specs():
            p = make_scene(Path(tmp) / name, px=48, name=name, **spec)
            run = Path(tmp) / f"run_{name}"
            run.mkdir()
            _warm_up(p, run)
            rows = []
            for b in BUDGETS:
                cpu = {lab: [] for lab in labels}
                seen = {}
                for _rep in range(PROFILE_REPEATS):          # interleaved: the machine's load shared alike
                    for n, lab in zip(BOXES_OVERHEADS, labels):
                        with _box_overhead(n):
                            c, auto, rad = _timed_adaptive(p, b, run)
                        cpu[lab].append(c)
                        seen[lab] = (auto, rad)
                (a0, r0), (a1, r1) = seen[labels[0]], seen[labels[1]]
                if isinstance(a0, str) or isinstance(a1, str):
                    assert isinstance(a0, str) and isinstance(a1, str), (name, b)
                    rows.append({"budget": b, "refused": True,
                                 "cpu_s": {lab: float(np.median(v)) for lab, v in cpu.items()}, "cpu_s_all": cpu})
                    continue
                assert np.array_equal(r0, r1, equal_nan=True), (name, b, "the boxes changed a pixel")
                assert a0["estimate"]["per_band"] == a1["estimate"]["per_band"], (name, b)
                shape = r0.shape[:2]
                row = {"budget": b, "refused": False, "cpu_s": {lab: float(np.median(v)) for lab, v in cpu.items()},
                       "cpu_s_all": cpu,
                       "refine_renders": {lab: sum(1 for st in seen[lab][0]["steps"] if st["step"] == "refine")
                                          for lab in labels},
                       "point_samples": {lab: _point_samples(seen[lab][0]["steps"], shape) for lab in labels}}
                row["cpu_ratio_current_to_9000"] = row["cpu_s"][labels[1]] / row["cpu_s"][labels[0]]
                rows.append(row)
                log(f"  {name:11s} {b:6g}: CPU {row['cpu_s'][labels[0]]:.3f} s at {labels[0]}, "
                    f"{row['cpu_s'][labels[1]]:.3f} at {labels[1]} ({row['cpu_ratio_current_to_9000']:.2f}x); "
                    f"refine renders {row['refine_renders'][labels[0]]} -> {row['refine_renders'][labels[1]]}, "
                    f"point samples {row['point_samples'][labels[0]]} -> {row['point_samples'][labels[1]]}")
            out.append({"scene": name, "rows": rows})
    doc = {"command": "python benchmarks/bench_accuracy.py --boxes", "px": 48, "budgets": list(BUDGETS),
           "overheads": labels, "repeats": PROFILE_REPEATS, "scenes": out, "seconds": time.perf_counter() - t0}
    write_results(Path(a.out) / "bench_accuracy_boxes.json", doc)
    log(f"bench accuracy --boxes: {time.perf_counter() - t0:.0f} s; wrote {Path(a.out) / 'bench_accuracy_boxes.json'}")
    return 0


def _oracles_from_results(name):
    """{budget: (mesh, samples)} of the oracle per budget in the committed bench_accuracy.json (the
    previous `bench accuracy --quick` run), for the scene `name`."""
    import json
    doc = json.loads((RESULTS / "bench_accuracy.json").read_text())
    sc = next(s for s in doc["scenes"] if s["scene"] == name)
    return {r["budget"]: (r["oracle"]["mesh"], r["oracle"]["samples"]) for r in sc["adaptive"]
            if not r["refused"] and r.get("oracle")}


def main_profile(a):
    """--profile: per scene of PROFILE_SCENES (48 x 48 px, as --quick), bench_scene's untimed warm-up
    (_warm_up), then per budget, PROFILE_REPEATS times interleaved, the oracle's fixed render (its
    setting from the committed bench_accuracy.json), one adaptive render and one on round 7's render
    path (_round7_path: no _hold, whole boxes shaded; asserted to make the same decisions), each
    through _Phases; the repeat of median total CPU time is kept."""
    from make_heldout_scene import make_scene
    from ssmc_addon.core.files.atomic import private_tempdir
    from ssmc_addon.core.render import renderplan
    from ssmc_addon.core.render.scene import load_scene
    t0 = time.perf_counter()
    specs = dict(scene_specs())
    out = []
    with private_tempdir(prefix="ssmc_bench_accuracy_profile_") as tmp:
        for name in PROFILE_SCENES:
            p = make_scene(Path(tmp) / name, px=48, name=name, **specs[name])
            run = Path(tmp) / f"run_{name}"
            run.mkdir()
            prep0 = renderplan.prepare(load_scene(p))
            px = min(abs(float(v)) for v in prep0.dem.pixel_size_m)
            gsd = float(prep0.gsd_m)
            oracles = _oracles_from_results(name)
            warm = _warm_up(p, run)
            log(f"bench accuracy --profile: {name}: warm-up (untimed, as bench_scene's): fixed "
                f"{warm['fixed_full_4spp']['total_cpu_s']:.3f} CPU-s, adaptive {warm['adaptive_0.2']['total_cpu_s']:.3f} CPU-s")
            rows = []
            for b in BUDGETS:
                row = {"budget": b}
                runs = {"oracle": [], "adaptive": [], "adaptive_round7_path": []}
                for _rep in range(PROFILE_REPEATS):        # interleaved: the machine's load shared alike
                    if b in oracles:
                        mesh, n = oracles[b]
                        pf, _r = _profile_fixed(p, px if mesh == "full" else mesh * gsd, n, run)
                        runs["oracle"].append({"mesh": mesh, "samples": n, **pf})
                    pa, auto = _profile_adaptive(p, b, run)
                    runs["adaptive"].append(pa)
                    with _round7_path():
                        pn, auto_n = _profile_adaptive(p, b, run)
                    runs["adaptive_round7_path"].append(pn)
                    # the same render: settings, estimate per band and per code, steps' boxes and samples
                    if isinstance(auto, str) or isinstance(auto_n, str):
                        assert auto == auto_n or (isinstance(auto, str) and isinstance(auto_n, str)), (auto, auto_n)
                    else:
                        assert auto["settings"] == auto_n["settings"] and auto["estimate"]["per_band"] == \
                            auto_n["estimate"]["per_band"] and auto["estimate"]["by_code"] == auto_n["estimate"]["by_code"] \
                            and [(st["step"], st.get("box_px"), st.get("samples_per_pixel"), st.get("pixels"))
                                 for st in auto["steps"]] == [(st["step"], st.get("box_px"), st.get("samples_per_pixel"),
                                                               st.get("pixels")) for st in auto_n["steps"]], \
                            "round 8's render path changed a decision"
                for key, rs in runs.items():
                    if rs:     # the repeat of median total CPU time, with its phases
                        med = sorted(rs, key=lambda r_: r_["total_cpu_s"])[len(rs) // 2]
                        row[key] = {**med, "total_cpu_s_all": [r_["total_cpu_s"] for r_ in rs]}
                pa = row["adaptive"]
                if isinstance(auto, str):
                    row["refused"] = auto
                else:
                    row["samples_per_pixel"] = auto["settings"]["samples_per_pixel"]
                    row["estimate_p99"] = [e["estimate_p99"] for e in auto["estimate"]["per_band"]]
                for key in runs:
                    if key in row:
                        row[key]["cycles_renders"] = row[key]["phases"].get("Cycles render (path tracing)", {}).get("calls", 0)
                rows.append(row)
                log(f"  {name} {b:g}: adaptive {pa['total_cpu_s']:.3f} CPU-s (round 7's path "
                    f"{row['adaptive_round7_path']['total_cpu_s']:.3f})"
                    + (f", oracle ({row['oracle']['mesh']}, {row['oracle']['samples']} spp) "
                       f"{row['oracle']['total_cpu_s']:.3f} CPU-s" if "oracle" in row else ""))
                for key in ("oracle", "adaptive", "adaptive_round7_path"):
                    if key in row:
                        for ph, v in sorted(row[key]["phases"].items(), key=lambda kv: -kv[1]["cpu_s"]):
                            if v["cpu_s"] >= 0.001:
                                log(f"      {key[:12]:12s} {v['cpu_s']:.4f} CPU-s  {v['calls'] if v['calls'] is not None else '':>4}  {ph}")
            out.append({"scene": name, "spec": specs[name], "warm_up": warm, "rows": rows})
    doc = {"command": "python benchmarks/bench_accuracy.py --profile", "px": 48, "budgets": list(BUDGETS),
           "phases": [list(p) for p in PROFILE_PHASES], "scenes": out, "seconds": time.perf_counter() - t0}
    write_results(Path(a.out) / "bench_accuracy_profile.json", doc)
    log(f"bench accuracy --profile: {time.perf_counter() - t0:.0f} s; wrote {Path(a.out) / 'bench_accuracy_profile.json'}")
    return 0


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="48 x 48 px scenes (the default is 64 x 64)")
    ap.add_argument("--pilot", action="store_true",
                    help=f"instead: the 1-sample pilot on the five scenes at {PILOT_PX} x {PILOT_PX} px, budgets "
                         f"{', '.join(f'{b:g}' for b in PILOT_BUDGETS)} (bench_accuracy_pilot.json)")
    ap.add_argument("--overhead", action="store_true",
                    help="instead: one refinement render's CPU cost against its point samples (box sizes x k, "
                         "medians of repeats): the fixed cost per render refine_boxes' cost model takes "
                         "(bench_accuracy_overhead.json)")
    ap.add_argument("--profile", action="store_true",
                    help="instead: where the CPU time of one adaptive render per budget and of the oracle's fixed "
                         "render goes, by phase (bench_accuracy_profile.json)")
    ap.add_argument("--boxes", action="store_true",
                    help="instead: the adaptive render with refine_boxes' overhead at round 6's 9000 and at the current "
                         "RENDER_OVERHEAD_SAMPLES, interleaved repeats, same pixels asserted (bench_accuracy_boxes.json)")
    ap.add_argument("--out", default=str(RESULTS))
    a = ap.parse_args(argv)
    import bpy  # noqa: F401
    if a.pilot:
        return main_pilot(a)
    if a.overhead:
        return main_overhead(a)
    if a.profile:
        return main_profile(a)
    if a.boxes:
        return main_boxes(a)

    from make_heldout_scene import make_scene
    from ssmc_addon.core.files.atomic import private_tempdir
    t0 = time.perf_counter()
    px = 48 if a.quick else 64
    cmd = "python benchmarks/bench_accuracy.py" + (" --quick" if a.quick else "")
    scenes = []
    with private_tempdir(prefix="ssmc_bench_accuracy_") as tmp:
        for k, (name, spec) in enumerate(scene_specs()):
            log(f"bench accuracy: scene {k + 1}/5 {name} ({px} x {px} px, seed {spec['seed']})")
            p = make_scene(Path(tmp) / name, px=px, name=name, **spec)
            run = Path(tmp) / f"run_{name}"      # the buffers' EXRs in a run folder, as the render command's
            run.mkdir()
            scenes.append({**bench_scene(name, p, chart_scene=(name == "glint"), workdir=run), "spec": spec})
    doc = {"command": cmd, "budgets": list(BUDGETS), "px": px, "scenes": scenes,
           "seconds": time.perf_counter() - t0}
    out = Path(a.out)
    write_results(out / "bench_accuracy.json", doc)
    chart(doc, out / "bench_accuracy.png")
    log("bench accuracy: scene       budget  result      measured p99  estimate  x oracle  x reference  "
        "point samples x oracle  vs refined ref + its own p99")
    for s in scenes:
        for r in s["adaptive"]:
            if r["refused"]:
                log(f"  {s['scene']:12s} {r['budget']:6g}  refused")
            else:
                ro = f"{r['ratio_to_oracle']:.2f}" if r["ratio_to_oracle"] is not None else "-"
                rp = f"{r['ratio_point_samples']:.2f}" if r["ratio_point_samples"] is not None else "-"
                tr = max(np.asarray(r["measured_p99_vs_refined_reference"]) + np.asarray(r["refined_reference_own_p99"]))
                log(f"  {s['scene']:12s} {r['budget']:6g}  {'within' if r['within_budget_every_band'] else 'OVER':6s}"
                    f"      {max(r['measured_p99']):.3g}       {max(r['estimate_p99']):.3g}     {ro:>6s}    "
                    f"{r['ratio_to_reference']:.2f}  {rp:>6s}  {tr:.3g} "
                    f"({'within' if r['within_budget_with_reference_error'] else 'reference-limited'}, "
                    f"{r['refined_reference_pixels']} px at 1024)")
    ratios = [r["ratio_to_oracle"] for s in scenes for r in s["adaptive"] if not r["refused"] and r["ratio_to_oracle"]]
    if ratios:
        log(f"bench accuracy: time / oracle's {min(ratios):.2f}-{max(ratios):.2f}x, median {float(np.median(ratios)):.2f}x, "
            f"<= 2x in {sum(r <= 2.0 for r in ratios)} of {len(ratios)}")
    pr = [r["ratio_point_samples"] for s in scenes for r in s["adaptive"] if not r["refused"] and r["ratio_point_samples"]]
    if pr:
        log(f"bench accuracy: point samples / oracle's {min(pr):.2f}-{max(pr):.2f}x, median {float(np.median(pr)):.2f}x, "
            f"<= 2x in {sum(r <= 2.0 for r in pr)} of {len(pr)}")
    log(f"bench accuracy: {time.perf_counter() - t0:.0f} s; wrote {out / 'bench_accuracy.json'} and .png")
    return 0


def main_pilot(a):
    from make_heldout_scene import make_scene
    from ssmc_addon.core.files.atomic import private_tempdir
    t0 = time.perf_counter()
    scenes = []
    with private_tempdir(prefix="ssmc_bench_accuracy_pilot_") as tmp:
        for k, (name, spec) in enumerate(scene_specs()):
            log(f"bench accuracy --pilot: scene {k + 1}/5 {name} ({PILOT_PX} x {PILOT_PX} px, seed {spec['seed']})")
            p = make_scene(Path(tmp) / name, px=PILOT_PX, name=name, **spec)
            run = Path(tmp) / f"run_{name}"
            run.mkdir()
            scenes.append({**bench_pilot(name, p, workdir=run), "spec": spec})
    doc = {"command": "python benchmarks/bench_accuracy.py --pilot", "budgets": list(PILOT_BUDGETS), "px": PILOT_PX,
           "fixed_swept": [list(f) for f in PILOT_FIXED], "scenes": scenes, "seconds": time.perf_counter() - t0}
    write_results(Path(a.out) / "bench_accuracy_pilot.json", doc)
    log(f"bench accuracy --pilot: {time.perf_counter() - t0:.0f} s; wrote {Path(a.out) / 'bench_accuracy_pilot.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
