"""Demo render cost by stage: is `./ssmc demo` within 2 minutes on this machine?

    python benchmarks/bench_render.py [--scene scenes/jacksboro.toml] [--samples 1 4]   (or: ./ssmc bench render)

First times the real thing, a cold `python -m ssmc_addon demo` in a fresh subprocess (what `./ssmc
demo` runs: interpreter start, bpy import, everything). Then renders the scene in this process
(bpy 5.3 venv) once per --samples value, side by side in one run (the first in-process run also
pays one-time costs: colour-science import, lookup-table images),
timing each stage: prepare (scene, DEM, class map, library, bands), build (terrain decimated to the
camera GSD, materials, sun, camera), each Cycles pass (material update + render + EXR readback) and
finish (geometry layers, preview, EXR + JSON writes). Writes benchmarks/results/bench_render.{json,png}
with the command that made them. The machine is shared with other engineers: numbers are upper bounds.
"""
from __future__ import annotations

from benchlib import write_png, write_results  # results JSON with commit, command and machine (benchlib)
import argparse
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
OUT = ROOT / "benchmarks" / "results"
sys.path.insert(0, str(ROOT))


def run_once(scene_path, samples):
    import bpy
    from ssmc_addon.blender import render
    from ssmc_addon.core.render import renderplan
    from ssmc_addon.core.render.scene import load_scene
    t = {}
    t0 = time.perf_counter()
    sc = load_scene(scene_path, overrides={"render": {"samples": samples}})
    prep = renderplan.prepare(sc)
    t["prepare"] = time.perf_counter() - t0
    t1 = time.perf_counter()
    bpy.ops.wm.read_factory_settings(use_empty=True)
    ob, cam = render.build(prep, bpy.context.scene)
    t["build"] = time.perf_counter() - t1
    nverts = len(ob.data.vertices)
    job = renderplan.job_for(sc.data, prep.bands, prep.illumination, prep.entries, prep.to_sun, prep.params)
    t2 = time.perf_counter()
    rendered = render.render_bands(bpy.context.scene, job)
    t["passes"] = time.perf_counter() - t2
    t3 = time.perf_counter()
    with tempfile.TemporaryDirectory() as d:
        from ssmc_addon.core.render.renderrun import finish
        from ssmc_addon.core.render.scene import scene_block
        finish(d, rendered, sc.data, scene_block(sc), prep.bands, prep.illumination,
               prep.entries, prep.to_sun, prep.to_view, cam, blender_version=render.blender_version())
    t["finish"] = time.perf_counter() - t3
    t["total"] = time.perf_counter() - t0
    return {"samples": samples, "stages_s": t, "pass_s": rendered.pass_seconds, "vertices": nverts,
            "resolution": sc["camera"]["resolution"], "bands": len(prep.bands), "gsd_m": cam.get("gsd_m"),
            "terrain_gsd_m": cam.get("terrain_gsd_m")}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scene", default=str(ROOT / "scenes" / "jacksboro.toml"))
    ap.add_argument("--samples", type=int, nargs="+", default=[1, 4])
    a = ap.parse_args(argv)
    import subprocess
    with tempfile.TemporaryDirectory() as d:
        t0 = time.perf_counter()
        subprocess.run([sys.executable, "-m", "ssmc_addon", "demo", "--out", d, "--scene", a.scene], cwd=ROOT,
                       check=True, capture_output=True, env=dict(os.environ, PYTHONNOUSERSITE="1"))
        cold = time.perf_counter() - t0
    print(f"cold demo subprocess (python -m ssmc_addon demo): {cold:.1f} s (budget 120 s)", flush=True)
    import bpy
    runs = []
    for s in a.samples:
        r = run_once(a.scene, s)
        runs.append(r)
        print(f"samples {s:3d}: total {r['stages_s']['total']:.1f} s  " +
              "  ".join(f"{k} {v:.1f}" for k, v in r["stages_s"].items() if k != "total") +
              f"  passes {[round(x, 1) for x in r['pass_s']]}  ({r['vertices']} vertices)", flush=True)
    res = {"benchmark": "render", "scene": os.path.relpath(a.scene, ROOT), "cold_demo_s": cold, "runs": runs,
           "blender": bpy.app.version_string, "machine": platform.machine(), "cpus": os.cpu_count(),
           "note": "shared 2-core machine (other engineers' jobs running): upper bounds",
           "command": "python benchmarks/bench_render.py " + " ".join(sys.argv[1:] if argv is None else argv)}
    OUT.mkdir(parents=True, exist_ok=True)
    write_results(OUT / "bench_render.json", res)
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(6, 3.5))
    stages = ["prepare", "build", "passes", "finish"]
    left = [0.0] * len(runs)
    for st in stages:
        vals = [r["stages_s"][st] for r in runs]
        ax.barh([f"{r['samples']} spp" for r in runs], vals, left=left, label=st)
        left = [x + y for x, y in zip(left, vals)]
    ax.axvline(120, color="k", ls="--", lw=1, label="2 min budget")
    ax.set_xlabel("seconds")
    ax.barh(["cold demo\n(subprocess)"], [cold], color="grey", label="cold ./ssmc demo")
    ax.set_title(f"demo render by stage ({runs[0]['bands']} bands, {runs[0]['resolution']} px)")
    ax.legend(fontsize=8)
    fig.text(0.01, 0.01, res["command"], fontsize=6)
    fig.tight_layout()
    write_png(OUT / "bench_render.png", fig)
    print(f"wrote {OUT / 'bench_render.json'} and .png")


if __name__ == "__main__":
    main()
