"""Render time against band count, deferred and per-pass methods side by side in one run.

    python benchmarks/bench_deferred.py [--scene scenes/jacksboro.toml] [--bands 3 10 30 60 120 224]
                                        [--passes-max 224] [--repeat 1]

For each band count the whole `render` (prepare, build, Cycles, bands, finish: what
`python -m ssmc_addon render` does after the interpreter is up) is timed with [render] method
"deferred" and then "passes", in this process, one after the other (the machine is shared:
only ratios measured side by side mean anything). The 10-band point is the demo's own
multispectral preset; the other counts are Gaussian bands of 10 nm FWHM evenly spread over
0.43-2.40 um (inside every bundled library entry's tabulated range); the 224-band point uses the
AVIRIS-like preset when core.sensing.sensor has one. The per-pass renders use `sky_view = "ao"` (the sky term
x Cycles ambient occlusion, as the shader path was before the deferred method: "today's time") unless
--passes-sky-view dem. A warm-up render first pays the one-time costs (imports,
lookup tables). Per-pass renders above --passes-max bands are skipped (75 passes at 224 bands).
Points are timed round-robin (--repeat rounds, every point once per round: a round's renders
share the load) and the minimum over the rounds is kept.
Writes benchmarks/results/bench_deferred.{json,png} (or --name) with the command that made them; prints the
issue's two ratios: deferred / per-pass at 10 bands (target <= 0.4) and deferred 224 bands / a
3-band render (target <= 2; against both the deferred and the per-pass 3-band render), and the 224/3 ratio of
the process CPU time (all threads; less sensitive to the load of other jobs than wall time).
--cold: every render in a fresh Python process (bpy imported before the clock starts, then the
same `render_file` call timed), as a command-line render runs: the per-process tables (exact-H
columns for the bands' albedos, sky tables, spectral grids) are paid by every render, no warm-up.
"""
from __future__ import annotations

from benchlib import pyplot, write_png, write_results  # results JSON with commit, command and machine (benchlib)
import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
OUT = ROOT / "benchmarks" / "results"
sys.path.insert(0, str(ROOT))

HYPER_PRESETS = ("aviris", "hyperspectral", "aviris224")
#: the per-pass renders use the shader path as it was before the deferred method (sky term x
#: Cycles ambient occlusion): "today's time" of the issue; --passes-sky-view dem times it with V_d
PASSES_SKY_VIEW = "ao"


def band_override(n: int):
    """Scene override for an n-band sensor (see module doc)."""
    if n == 10:
        return {"sensor": {"preset": "multispectral"}}, "multispectral preset"
    if n == 224:
        from ssmc_addon.core.sensing import sensor
        for name in HYPER_PRESETS:
            if name in sensor.PRESETS:
                return {"sensor": {"preset": name}}, f"{name} preset"
    import numpy as np
    centres = np.linspace(0.43, 2.40, n)
    bands = [{"name": f"b{k:03d}", "center_um": float(c), "fwhm_um": 0.010} for k, c in enumerate(centres)]
    return {"sensor": {"bands": bands}}, "gaussian 10 nm, 0.43-2.40 um"


def run_once(scene_path, ov, method, out):
    from ssmc_addon.cli.cmd_render import render_file
    o = {k: dict(v) for k, v in ov.items()}
    o.setdefault("render", {})["method"] = method
    if method == "passes":
        o["render"]["sky_view"] = PASSES_SKY_VIEW
    t, c = time.perf_counter(), time.process_time()
    paths = render_file(scene_path, out, o)
    wall, cpu = time.perf_counter() - t, time.process_time() - c
    meta = json.loads(Path(paths["json"]).read_text())
    return wall, cpu, meta["render"]


def run_cold(scene_path, n, method, out):
    """run_once in a fresh interpreter (module doc, --cold): (wall, cpu, render record)."""
    code = (f"import json, sys; sys.path.insert(0, {str(Path(__file__).resolve().parent)!r}); import bpy; "
            f"import bench_deferred as b; b.PASSES_SKY_VIEW = {PASSES_SKY_VIEW!r}; "
            f"w, c, r = b.run_once({str(scene_path)!r}, b.band_override({int(n)})[0], {method!r}, {str(out)!r}); "
            f"print('SSMC_BENCH_COLD ' + json.dumps([w, c, r]))")
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=str(ROOT))
    for line in p.stdout.splitlines():
        if line.startswith("SSMC_BENCH_COLD "):
            return tuple(json.loads(line.split(" ", 1)[1]))
    raise RuntimeError(f"cold render {n} bands {method} failed (exit {p.returncode}):\n{p.stderr[-2000:]}")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scene", default=str(ROOT / "scenes" / "jacksboro.toml"))
    ap.add_argument("--bands", type=int, nargs="+", default=[3, 10, 30, 60, 120, 224])
    ap.add_argument("--passes-max", type=int, default=224, help="largest band count rendered per pass")
    ap.add_argument("--repeat", type=int, default=1, help="runs per point (the minimum is kept)")
    ap.add_argument("--name", default="bench_deferred", help="results file name (benchmarks/results/NAME.json/.png)")
    ap.add_argument("--cold", action="store_true", help="every render in a fresh process (module doc)")
    ap.add_argument("--passes-sky-view", choices=("ao", "dem"), default="ao",
                    help="[render] sky_view of the per-pass renders (default ao: the shader path before #13)")
    args = ap.parse_args(argv)
    global PASSES_SKY_VIEW
    PASSES_SKY_VIEW = args.passes_sky_view
    import bpy
    points = [(n, m) for n in args.bands for m in ("deferred", "passes")
              if not (m == "passes" and n > args.passes_max)]
    runs = {pt: [] for pt in points}          # (wall, cpu, render record) per repeat
    with tempfile.TemporaryDirectory(prefix="ssmc_bench_deferred_") as tmp:
        if not args.cold:
            print("warm-up render ...", flush=True)
            run_once(args.scene, band_override(3)[0], "deferred", Path(tmp) / "warm")
        # round-robin: every point once per round, so that each round's points share the load
        for rep in range(args.repeat):
            for n, method in points:
                once = run_cold if args.cold else (lambda sc, nn, m, o: run_once(sc, band_override(nn)[0], m, o))
                wall, cpu, r = once(args.scene, n, method, Path(tmp) / f"{method}_{n}_{rep}")
                runs[(n, method)].append((wall, cpu, r))
                print(f"round {rep + 1}: {n:4d} bands  {method:8s} {wall:7.2f} s  (CPU {cpu:.2f} s)", flush=True)
    rows = []
    for n in args.bands:
        row = {"bands": n, "band_set": band_override(n)[1]}
        for method in ("deferred", "passes"):
            if (n, method) not in runs:
                continue
            rr = runs[(n, method)]
            best, _cpu, rec = min(rr, key=lambda x: x[0])
            row[f"{method}_s"] = round(best, 3)
            row[f"{method}_s_all"] = [round(x[0], 3) for x in rr]
            row[f"{method}_cpu_s"] = round(min(x[1] for x in rr), 3)
            if method == "deferred":
                row["deferred_buffers_s"] = rec["passes"][0]["seconds"]
                row["deferred_bands_s"] = rec["passes"][1]["seconds"]
                row["deferred_evaluations"] = rec["passes"][1]["evaluations"]
                row["supersample"] = rec["supersample"]
            else:
                row["passes"] = len(rec["passes"])
            print(f"{n:4d} bands  {method:8s} {best:7.2f} s  (runs {row[f'{method}_s_all']}; "
                  f"CPU {row[f'{method}_cpu_s']:.2f} s)", flush=True)
        rows.append(row)
    by = {r["bands"]: r for r in rows}
    ratios = {}
    if 10 in by and "passes_s" in by[10]:
        ratios["deferred_over_passes_10_bands"] = round(by[10]["deferred_s"] / by[10]["passes_s"], 3)
    if 224 in by and 3 in by:
        ratios["deferred_224_over_deferred_3"] = round(by[224]["deferred_s"] / by[3]["deferred_s"], 3)
        if "passes_s" in by[3]:
            ratios["deferred_224_over_passes_3"] = round(by[224]["deferred_s"] / by[3]["passes_s"], 3)
        # process CPU time (every thread, Cycles' included): less sensitive to the other jobs' load
        ratios["deferred_224_over_deferred_3_cpu"] = round(by[224]["deferred_cpu_s"] / by[3]["deferred_cpu_s"], 3)
        # the same ratio within each round (the two renders minutes apart at most): its spread
        ratios["deferred_224_over_deferred_3_per_round"] = [
            round(a[0] / b[0], 3) for a, b in zip(runs[(224, "deferred")], runs[(3, "deferred")])]
    for k, v in ratios.items():
        print(f"{k}: {v}")
    sc_res = None
    try:
        from ssmc_addon.core.render.scene import load_scene
        sc_res = load_scene(args.scene)["camera"]["resolution"]
    except Exception:
        pass
    res = {"cold": bool(args.cold), "passes_sky_view": PASSES_SKY_VIEW, "scene": str(Path(args.scene).resolve().relative_to(ROOT)) if Path(args.scene).resolve().is_relative_to(ROOT)
           else args.scene, "resolution": sc_res, "rows": rows, "ratios": ratios,
           "targets": {"deferred_over_passes_10_bands": 0.4, "deferred_224_over_3_bands": 2.0},
           "blender": bpy.app.version_string, "machine": platform.machine(), "cpus": os.cpu_count(),
           "note": "shared 2-core machine (other engineers' jobs running): compare the ratios, measured side by side",
           "command": "python benchmarks/bench_deferred.py " + " ".join(sys.argv[1:] if argv is None else argv)}
    OUT.mkdir(parents=True, exist_ok=True)
    write_results(OUT / f"{args.name}.json", res)
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(6.4, 4.0))
    for method, style in (("deferred", "o-"), ("passes", "s--")):
        pts = [(r["bands"], r[f"{method}_s"]) for r in rows if f"{method}_s" in r]
        if pts:
            ax.plot(*zip(*pts), style, label={"deferred": "deferred (1 Cycles render + core)",
                                              "passes": f"per pass (1 Cycles render per 3 bands, sky x {PASSES_SKY_VIEW})"}[method])
    ax.set_xlabel("bands")
    ax.set_ylabel("render wall time (s)")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xticks(args.bands)
    ax.set_xticklabels([str(b) for b in args.bands])
    ax.grid(True, which="both", alpha=0.3)
    ax.set_title(f"{Path(args.scene).name}: wall time against band count"
                 + (" (each render in a fresh process)" if args.cold else ""))
    ax.legend(fontsize=8)
    fig.text(0.01, 0.01, res["command"] + "   " + ", ".join(f"{k} {v}" for k, v in ratios.items()), fontsize=5)
    fig.tight_layout()
    write_png(OUT / f"{args.name}.png", fig)
    print(f"wrote {OUT / (args.name + '.json')} and .png")


if __name__ == "__main__":
    main()
