"""Speed against accuracy (issue #14): every render method and setting, timed and compared with a reference.

Scenes: the demo scene (scenes/jacksboro.toml, real DEM, 5 SSMC classes, 10 bands, nadir) and the
synthetic hill at an oblique view (scenes/example.toml: 30 deg from azimuth 200, sun 15 deg high so
the hill casts shadows, multispectral), both at a small resolution (demo 64 x 68 px; hill 72 x 48 px --quick, 96 x 64 px full).
Per scene the Blender scene is built once per mesh spacing (full DEM posts, 1x / 2x / 4x the camera's
GSD) and each configuration rendered in it:
- deferred (core.render.deferred): each H choice, samples 1 / 4 / 16 / 64, each mesh spacing;
- passes (one Cycles render per 3 bands with the SSMC shaders): svm / osl / lut, each H choice,
  prune tolerance 0 / 1e-3 / 1e-2;
- lambert: a Lambertian of the same directional-hemispherical albedo (core.render.pareto.lambert_shade);
- realtime (issue #17): Cycles rendering each SSMC material's real-time Principled BSDF, fitted over
  each pass's 3 bands (blender.rungs.render_realtime; sky a uniform world E_sky/pi);
- phong (issue #17): the OpenGL lighting model (Eq. 3) with the least-squares Phong fit, evaluated by
  the core per point sample from the buffers (core.shading.rtrung.phong_shade; no Blender material is OpenGL);
The rungs are core.render.rendermethods.RUNGS (the one registry: names, labels, runners); configs() sweeps
each of them.
Time: CPU seconds of this process (time.process_time: Cycles' threads and the core) of the render
call, the scene already built; every rung rendered once to warm up (shader kernels, per-process
caches such as the sky-factor tables per material and H choice) and then REPEATS times, the median
taken; as a ratio to a Principled BSDF render of the same scene at the same samples, measured in
the same run (the median of the baseline renders taken before, between and after the
configurations). Each row records its scene's conditions (core.render.methodchoice.scene_conditions),
which the table keeps per rung: the automatic choice never applies a bound outside them. Error: core.render.pareto
(relative per band against the reference: deferred, exact H, full DEM mesh, 64 point samples per
pixel -- the core per point sample from the render's own geometry), median / p99 / max over the
interior pixels of the reference (core.render.pareto.pixel_classes of its point samples: fully covered,
one code, not a shadow boundary; a pixel a coarser mesh leaves uncovered counts, as an error of 1);
edge and shadow-boundary pixels (antialiasing) reported beside it.

Usage: ./ssmc bench pareto [--quick]   (or .venv/bin/python benchmarks/bench_pareto.py [--quick] [--write-table]
[--heldout])
--heldout: the quick rungs on the held-out glint scene of bench accuracy (seed 2704, 48 x 48 px), each
rung's estimated p99 (core.render.accuracy from the render's own point samples: the deferred exact-H
rungs at >= 4 samples) and the bounds table's p99 beside the measured one; bench_pareto_heldout.json /
.png, never the table.
Writes benchmarks/results/bench_pareto.json and bench_pareto.png (--quick; the full sweep:
bench_pareto_full.json / .png) with the command line;
--write-table also writes ssmc_addon/data/method_bounds.json (core.render.methodchoice's table).
"""
from __future__ import annotations

from benchlib import write_png, write_results  # results JSON with commit, command and machine (benchlib)
import argparse
import io
import json
import os
import platform
import statistics
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
RESULTS = ROOT / "benchmarks" / "results"

def log(msg):
    print(msg, flush=True)


def heldout_scene(workdir):
    """The held-out benchmark's glint scene (benchmarks/bench_accuracy.py: tools/make_heldout_scene.py,
    seed 2704, 48 x 48 px), which neither the bounds table nor a test uses."""
    sys.path.insert(0, str(ROOT / "tools"))
    sys.path.insert(0, str(ROOT / "benchmarks"))
    import bench_accuracy
    from make_heldout_scene import make_scene
    spec = dict(bench_accuracy.scene_specs())["glint"]
    return [("heldout-glint", make_scene(Path(workdir) / "glint", px=48, name="glint", **spec), {})]


def scenes(quick):
    from ssmc_addon.core.files.paths import SCENES_DIR
    res_demo = [64, 68]                      # full: more settings per axis at the same sizes
    res_hill = [72, 48] if quick else [96, 64]
    return [
        ("demo", SCENES_DIR / "jacksboro.toml", {"camera": {"resolution": res_demo}}),
        ("hill-oblique", SCENES_DIR / "example.toml",
         {"camera": {"resolution": res_hill}, "sun": {"elevation_deg": 15.0},
          "sensor": {"preset": "multispectral", "dn": {"enabled": False}},
          "atmosphere": {"transmittance": None, "path_radiance_w_m2_sr_um": None}}),
    ]


def settings(method, shader="svm", h="exact", prune=1e-3, mesh=1, samples=4):
    return {"method": method, "shader_method": shader, "h_function": h, "prune_tolerance": prune,
            "mesh": mesh, "samples": samples}


def rung_name(s):
    """The rung's name in the results and method_bounds.json: the registry's label
    (core.render.rendermethods.METHODS[method].label), then the settings that vary for it."""
    from ssmc_addon.core.render.rendermethods import METHODS
    label = METHODS[s["method"]].label
    if s["method"] == "passes":
        head = f"{label}/{s['shader_method']}/{s['h_function']}/prune{s['prune_tolerance']:g}"
    else:
        head = f"{label}/{s['h_function']}" if s["method"] == "deferred" else label
    mesh = "full" if s["mesh"] == "full" else f"{s['mesh']}xGSD"
    return f"{head}/{mesh}/{s['samples']}spp"


def configs(quick):
    H = ("hapke1981", "hapke2002", "exact")
    out = []
    if quick:
        out += [settings("deferred", h=h) for h in H]
        out += [settings("deferred", samples=n) for n in (1, 16)]
        out += [settings("deferred", mesh=m) for m in ("full", 2, 4)]
        out += [settings("lambert"), settings("lambert", samples=1, mesh=4)]
        out += [settings("passes", shader=sh) for sh in ("svm", "lut")]
        out += [settings("passes", prune=0.0), settings("passes", shader="osl")]
        out += [settings("realtime"), settings("phong"), settings("phong", samples=1, mesh=4)]
    else:
        out += [settings("deferred", h=h, samples=n, mesh=m) for h in H for n in (1, 4, 16, 64)
                for m in ("full", 1, 2, 4) if (h == "exact" or (n == 4 and m == 1))]
        out += [settings("lambert", samples=n, mesh=m) for n in (1, 4, 16) for m in (1, 4)]
        out += [settings("passes", shader=sh, h=h, prune=p) for sh in ("svm", "osl", "lut") for h in H
                for p in (0.0, 1e-3, 1e-2) if (h == "exact" or p == 1e-3)]
        out += [settings("passes", samples=n) for n in (1, 16)]
        out += [settings("realtime", samples=n) for n in (1, 4, 16)] + [settings("realtime", mesh=4)]
        out += [settings("phong", samples=n, mesh=m) for n in (1, 4, 16) for m in (1, 4)]
    return out


def _mesh_target(mesh, prep):
    if mesh == "full":
        return min(abs(float(prep.dem.pixel_size_m[0])), abs(float(prep.dem.pixel_size_m[1])))
    return float(mesh) * prep.gsd_m


def _principled(bscene, ob, samples, workdir):
    """Wall time of one Cycles render of the scene with every terrain slot a Principled BSDF."""
    import bpy
    from ssmc_addon.blender.deferred import point_sampling
    from ssmc_addon.blender.cycles_io import render_still_to
    from ssmc_addon.core.render import deferred as cd
    mat = bpy.data.materials.get("bench principled") or bpy.data.materials.new("bench principled")
    from ssmc_addon.blender import compat
    compat.set_material_use_nodes(mat)
    saved = [s.material for s in ob.material_slots]
    for s in ob.material_slots:
        s.material = mat
    try:
        t = time.process_time()
        with point_sampling(bscene, cd.supersample_factor(samples)):
            render_still_to(bscene, os.path.join(workdir, "principled.exr"))
        return time.process_time() - t
    finally:
        for s, m in zip(ob.material_slots, saved):
            s.material = m


def run_one(s, bscene, prep, info, job0, workdir):
    import dataclasses

    from ssmc_addon.blender import render
    from ssmc_addon.blender.deferred import render_deferred, sky_view_sampler, write_sky_view_attribute
    from ssmc_addon.blender.deferred import point_sampling
    from ssmc_addon.blender.rungs import RUNG_RENDERERS
    from ssmc_addon.core.render import deferred as cd
    gsd = info.get("terrain_gsd_m")
    job = dataclasses.replace(job0, built={}, settings=dataclasses.replace(
        job0.settings, method=s["shader_method"], h_function=s["h_function"], prune_tol=s["prune_tolerance"],
        force_rebuild=True))
    sv = sky_view_sampler(prep, gsd, stream=io.StringIO())
    t = time.process_time()
    if s["method"] == "deferred":
        r = render_deferred(bscene, job, samples=s["samples"], h_function=s["h_function"], to_view=prep.to_view,
                            sky_view=sv, workdir=workdir)
    elif s["method"] in RUNG_RENDERERS:      # lambert, phong, realtime
        r = RUNG_RENDERERS[s["method"]](bscene, job, samples=s["samples"], sky_view=sv, to_view=prep.to_view,
                                        workdir=workdir)
    else:
        write_sky_view_attribute(bscene.objects["SSMC Terrain"], prep, gsd, stream=io.StringIO())
        k = cd.supersample_factor(s["samples"])
        osl_was = bscene.cycles.shading_system
        bscene.cycles.shading_system = s["shader_method"] == "osl"
        try:
            r = render.render_bands(bscene, job, workdir=workdir, supersample=k)
        finally:
            bscene.cycles.shading_system = osl_was
    return r, time.process_time() - t


#: timed repeats per rung after one warm-up render; the time is their median (CPU seconds of the process)
REPEATS = 3


def bench_scene(name, path, ov, cfgs, workdir, estimates=False):
    from ssmc_addon.core.render import renderplan
    from ssmc_addon.blender.deferred import render_buffers
    from ssmc_addon.core.render.pareto import error_stats, pixel_classes
    from ssmc_addon.core.render.scene import load_scene
    from ssmc_addon.core.render.methodchoice import scene_conditions
    from tests.blender_scene import build_scene
    sc = load_scene(path, overrides=ov)
    prep0 = renderplan.prepare(sc)
    cond = scene_conditions(sc["render"], sc["camera"], sc["sun"], prep0.codes)
    meshes = ["full"] + sorted({c["mesh"] for c in cfgs if c["mesh"] != "full"})
    ref = None
    rows, base = [], []
    for mesh in meshes:
        todo = [c for c in cfgs if c["mesh"] == mesh]
        if mesh != "full" and not todo:
            continue
        ov2 = json.loads(json.dumps(ov))
        ov2.setdefault("terrain", {})["target_gsd_m"] = _mesh_target(mesh, prep0)
        _sc2, prep, bs, ob, info, job0 = build_scene(path, ov2)
        log(f"  {name}: mesh {mesh} ({len(ob.data.vertices)} vertices), {len(prep.bands)} bands")
        base.append(_principled(bs, ob, 4, workdir))
        if ref is None:
            r, t = run_one(settings("deferred", mesh="full", samples=64), bs, prep, info, job0, workdir)
            ref = r
            classes = pixel_classes(render_buffers(bs, 8, sun_name=job0.sun_name, workdir=workdir))
            log(f"  {name}: reference (deferred, exact, full mesh, 64 point samples) {t:.2f} s; "
                + ", ".join(f"{v.sum()} {k}" for k, v in classes.items()) + " px")
        for s in todo:
            rung = rung_name(s)
            # every rung is rendered twice and the second timed: the first compiles a shader's
            # kernel and fills the per-process caches (sky-factor tables per material and H choice,
            # exact-H columns) that the reference already filled for exact H
            times = []
            for _rep in range(1 + REPEATS):
                r, t = run_one(s, bs, prep, info, job0, workdir)
                times.append(t)
            t = statistics.median(times[1:])
            # the reference's pixel classes only: a pixel a coarser mesh leaves uncovered is an error
            err = error_stats(r.radiance, ref.radiance, job0.direct, classes["interior"])
            aa = {k: error_stats(r.radiance, ref.radiance, job0.direct, classes[k])
                  for k in ("edge", "shadow_boundary") if np.any(classes[k])}
            rows.append({"scene": name, "rung": rung, "settings": s, "seconds": t, "cpu_seconds_repeats": times[1:],
                         "error": err, "antialiasing": aa, "vertices": len(ob.data.vertices),
                         "conditions": cond})
            log(f"    {rung:45s} {t:6.2f} s  interior p99 {max(err['p99']):.2e} max {max(err['max']):.2e}"
                + "".join(f"; {k} p99 {max(v['p99']):.2e}" for k, v in aa.items()))
        if estimates:
            _add_estimates(rows, mesh, path, prep, bs, info, job0, prep0)
        base.append(_principled(bs, ob, 4, workdir))
    b = statistics.median(base)
    for r in rows:
        r["time_ratio"] = r["seconds"] / b
    return rows, {"principled_seconds": base, "principled_median_s": b, "principled_samples": 4}


def _add_estimates(rows, mesh, path, prep, bs, info, job0, prep0):
    """Beside each rung's measured p99 on this mesh (untimed): the bounds table's p99 for the rung
    (`table_p99`: measured on the demo and the hill, what the automatic choice once took as the
    answer), and for the deferred exact-H rungs at >= 4 samples core.render.accuracy's run-time
    estimate from the render's own point samples (`estimated_p99`: bench_accuracy._estimates_per_fixed,
    the sampling part from the paired-strata standard errors plus the mesh part at the pixel
    centres plus the float32 bound). The other rungs have no run-time estimate: the adaptive render
    uses exact H and the deferred method only."""
    import bench_accuracy
    from ssmc_addon.core.render.methodchoice import load_bounds
    table = {e["rung"]: e for e in load_bounds()["rungs"]}
    mine = [r for r in rows if r["settings"]["mesh"] == mesh and "table_p99" not in r]
    px = min(abs(float(v)) for v in prep0.dem.pixel_size_m)
    fixed = [{"mesh": mesh, "samples": r["settings"]["samples"], "cpu_s": r["seconds"],
              "measured_p99_worst": max(r["error"]["p99"])} for r in mine
             if r["settings"]["method"] == "deferred" and r["settings"]["h_function"] == "exact"]
    est = {e["samples"]: e for e in bench_accuracy._estimates_per_fixed(path, prep, bs, info, job0, mesh, px, fixed)} \
        if fixed else {}
    for r in mine:
        t = table.get(r["rung"])
        r["table_p99"] = t["p99"] if t else None
        s = r["settings"]
        e = est.get(s["samples"]) if s["method"] == "deferred" and s["h_function"] == "exact" else None
        r["estimated_p99"] = e["estimated_p99_worst"] if e else None


def chart(rows, path, title):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from ssmc_addon.core.render.pareto import pareto_front
    from ssmc_addon.core.render.rendermethods import METHODS, RUNGS
    names = sorted({r["scene"] for r in rows})
    fig, axes = plt.subplots(1, len(names), figsize=(8 * len(names), 7))
    axes = np.atleast_1d(axes)
    for ax, sn in zip(axes, names):
        rs = [r for r in rows if r["scene"] == sn]
        t = np.array([r["time_ratio"] for r in rs])
        e = np.array([max(max(r["error"]["p99"]), 1e-9) for r in rs])
        front = pareto_front(t, e)
        colours = {m: f"C{k}" for k, m in enumerate(RUNGS)}     # one colour per rung of the registry
        for k, r in enumerate(rs):
            ax.scatter(t[k], e[k], c=colours.get(r["settings"]["method"], "C3"), s=28,
                       edgecolors="k" if k in front else "none", zorder=3)
            ax.annotate(r["rung"], (t[k], e[k]), fontsize=5.5, xytext=(3, 2), textcoords="offset points")
            for key, mk, col in (("estimated_p99", "^", "C3"), ("table_p99", "s", "0.5")):
                v = r.get(key)
                if v is not None:
                    ax.scatter(t[k], max(v, 1e-9), marker=mk, facecolors="none", edgecolors=col, s=34, zorder=4)
                    ax.plot([t[k]] * 2, [e[k], max(v, 1e-9)], c=col, lw=0.6, zorder=2)
        ft = t[front]
        fe = e[front]
        ax.step(ft, fe, where="post", c="k", lw=0.8, label="Pareto front")
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("render time / Principled BSDF render (same scene, same run)")
        ax.set_ylabel("p99 relative error, worst band (floor 1e-9)")
        ax.set_title(sn, fontsize=9)
        for m, c in colours.items():
            ax.scatter([], [], c=c, label=f"{m} ({METHODS[m].summary.split(' (')[0]})")
        if any(r.get("estimated_p99") is not None for r in rs):
            ax.scatter([], [], c="k", marker="o", label="measured p99 (filled, vs the 64-sample reference)")
            ax.scatter([], [], marker="^", facecolors="none", edgecolors="C3",
                       label="estimated p99 (core.render.accuracy, from the render itself: deferred exact H, >= 4 spp)")
            ax.scatter([], [], marker="s", facecolors="none", edgecolors="0.5",
                       label="the bounds table's p99 for the rung (measured on the demo and the hill)")
            ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0))     # beside: every point shows
            fig.set_size_inches(14, 7)
        else:
            ax.legend(fontsize=7)
        ax.grid(True, which="both", alpha=0.3)
    fig.suptitle(title, fontsize=8)
    fig.tight_layout()
    write_png(path, fig, dpi=130)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="tiny renders, few settings per axis (< 5 min)")
    ap.add_argument("--write-table", action="store_true",
                    help="also write ssmc_addon/data/method_bounds.json (the automatic choice's table)")
    ap.add_argument("--out", default=str(RESULTS), help="results folder")
    ap.add_argument("--heldout", action="store_true",
                    help="the quick rungs on the held-out glint scene of bench accuracy instead, each rung's "
                         "estimated p99 (core.render.accuracy) and the table's beside the measured one "
                         "(bench_pareto_heldout.json / .png; never writes the table)")
    args = ap.parse_args(argv)
    if args.heldout and args.write_table:
        ap.error("--heldout never writes the table (it is measured on the calibration scenes)")
    import bpy

    from ssmc_addon.core.files.atomic import atomic_write_text, private_tempdir
    from ssmc_addon.core.render.pareto import bounds_table
    t0 = time.perf_counter()
    cmd = "python benchmarks/bench_pareto.py" + (" --quick" if args.quick else "") + \
        (" --write-table" if args.write_table else "") + (" --heldout" if args.heldout else "")
    cfgs = configs(args.quick or args.heldout)
    rows, baselines = [], {}
    with private_tempdir(prefix="ssmc_pareto_") as tmp:
        todo = heldout_scene(tmp) if args.heldout else scenes(args.quick)
        for k, (name, path, ov) in enumerate(todo, 1):
            log(f"bench pareto: scene {k}/{len(todo)} {name}: {len(cfgs)} configurations")
            r, b = bench_scene(name, path, ov, cfgs, tmp, estimates=args.heldout)
            rows += r
            baselines[name] = b
    machine = f"{platform.platform()}, {os.cpu_count()} CPUs, Blender {bpy.app.version_string}"
    out_dir = Path(args.out)
    out_dir.mkdir(parents=True, exist_ok=True)
    doc = {"command": cmd, "date_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()), "machine": machine,
           "quick": args.quick, "baselines": baselines, "rows": rows, "seconds": time.perf_counter() - t0}
    stem = "bench_pareto_heldout" if args.heldout else ("bench_pareto" if args.quick else "bench_pareto_full")
    write_results(out_dir / f"{stem}.json", doc)
    chart(rows, out_dir / f"{stem}.png", f"{cmd}  ({machine})")
    from benchlib import provenance
    if args.heldout:
        log("bench pareto: rung (held-out glint scene)                    time ratio  measured p99  estimated  table's")
        for r in rows:
            f = (lambda v: f"{v:.3g}" if v is not None else "-")  # noqa: E731
            log(f"  {r['rung']:55s} {r['time_ratio']:7.2f}x  {max(r['error']['p99']):.3g}  "
                f"{f(r.get('estimated_p99'))}  {f(r.get('table_p99'))}")
        log(f"bench pareto: wrote {out_dir / (stem + '.json')} and .png in {time.perf_counter() - t0:.0f} s")
        return 0
    table = bounds_table(rows, command=cmd, machine=machine, commit=provenance().get("commit"))
    if args.write_table:
        from ssmc_addon.core.render.methodchoice import BOUNDS_FILE
        atomic_write_text(BOUNDS_FILE, json.dumps(table, indent=1) + "\n")
        log(f"bench pareto: wrote {BOUNDS_FILE}")
    log("bench pareto: rung (worst over scenes)                      time ratio   p99      max")
    for e in table["rungs"]:
        log(f"  {e['rung']:55s} {e['time_ratio']:7.2f}x  {e['p99']:.2e} {e['max']:.2e}")
    log(f"bench pareto: {len(rows)} renders compared in {time.perf_counter() - t0:.0f} s; wrote "
        f"{out_dir / (stem + '.json')} and .png")
    return 0


if __name__ == "__main__":
    sys.exit(main())
