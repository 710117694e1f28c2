"""Issue #16: classification accuracy against SNR and band count, view independence, speed, memory.

    python benchmarks/bench_classify.py [--resolution 96 64] [--snr 50 100 200] [--seeds 3]
                                        [--psf-mtf 0.3] [--psf-snr 100] [--accuracy-only] [--name NAME]
                                        [--speed-px 16384] [--memory-sizes 512 1024 4096]
                                        [--memory-limit-px 131072] [--skip-render]
    python benchmarks/bench_classify.py --dask-only [--dask-workers 1 2] [--dask-px 262144]
                                        [--dask-grid 4] [--dask-repeats 3]

Accuracy (needs bpy): the synthetic hill (scenes/example.toml: tilted plane, flat ground, a
Gaussian hill, five SSMC codes) rendered noise-free (deferred, 1 sample per pixel) under three
sun/view geometries -- A the example's oblique view (sun az 135 el 40, view zenith 30 az 200), B a
second oblique one (sun az 240 el 60, view zenith 20 az 45), N nadir (sun az 135 el 40, view
zenith 0) -- for the rgb and the 10-band multispectral preset, with T = 0.88 and L_path = 8
W m^-2 sr^-1 um^-1 in every band. Each render gets core.sensing.noise's shot
noise (model "snr", SNR at J/pi per band; the same function the render applies with
[sensor.noise]) for every SNR and seed, and at --psf-snr with a Gaussian PSF of each --psf-mtf
(MTF at Nyquist: mixed pixels at class and slope boundaries), then core.classification.classify with every bundled library entry as a
candidate (16 codes), Hapke-aware, the Lambertian flat-ground baseline and the spectral angle
mapper side by side; accuracy (group-lenient and strict) and kappa against the render's own code
layer, over all pixels, flat nadir ones, sloped or oblique ones and the terrain slope classes. Confusable groups per case. View independence: A's and B's Hapke class maps on the
DEM grid (core.classification.classify.to_map), agreement over the cells both see, and each against the class
map.

Speed and memory (core only): images made from the forward model at random geometries, 10 bands x
16 candidates: pixels per second (Hapke and baseline, after a warm-up that builds the sky
tables), and the peak RSS of a subprocess that holds an N x N image (N in --memory-sizes) and its
output rasters whole and classifies --memory-limit-px of its pixels (every chunk has the same
size, so the working set peaks in the first: the full 4096 x 4096 run would take ~25 min here),
with the image's own arrays reported apart from the working set (core.classification.classify.CHUNK_ELEMENTS).

Tiled (issue #19 item 3, --dask-only): the speed image classified block by block on a Dask
LocalCluster of 1 and of 2 workers (dask_speed): pixels/s side by side in one run.

Writes benchmarks/results/bench_classify.{json,png} (--dask-only: bench_classify_dask.json) with
the command that made them.
"""
from __future__ import annotations

from benchlib import write_png, write_results  # results JSON with commit, command and machine (benchlib)
import argparse
import json
import os
import platform
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
OUT = ROOT / "benchmarks" / "results"
sys.path.insert(0, str(ROOT))

GEOMETRIES = {
    "A": {"sun": {"azimuth_deg": 135.0, "elevation_deg": 40.0},
          "camera": {"view_zenith_deg": 30.0, "view_azimuth_deg": 200.0}},
    "B": {"sun": {"azimuth_deg": 240.0, "elevation_deg": 60.0},
          "camera": {"view_zenith_deg": 20.0, "view_azimuth_deg": 45.0}},
    "N": {"sun": {"azimuth_deg": 135.0, "elevation_deg": 40.0},
          "camera": {"view_zenith_deg": 0.0, "view_azimuth_deg": 0.0}},
}
PRESETS = ("rgb", "multispectral")
#: the atmosphere of every band (the example's is per band for its 3 bands): T, L_path W m^-2 sr^-1 um^-1
ATM_T, ATM_LP = 0.88, 8.0


def render(geom, preset, res, out):
    from ssmc_addon.cli.cmd_render import render_file
    from ssmc_addon.core.sensing.sensor import preset_specs
    nb = len(preset_specs(preset))
    ov = {"sun": dict(GEOMETRIES[geom]["sun"]), "camera": {**GEOMETRIES[geom]["camera"], "resolution": list(res)},
          "sensor": {"preset": preset, "dn": {"enabled": False}}, "render": {"samples": 1, "method": "deferred"},
          "atmosphere": {"transmittance": [ATM_T] * nb, "path_radiance_w_m2_sr_um": [ATM_LP] * nb}}
    render_file(ROOT / "scenes" / "example.toml", out, ov)
    return Path(out) / "radiance.exr"


def accuracy(args, tmp):
    from ssmc_addon.core.classification import classify as C
    from ssmc_addon.core.classification import classify_read as R
    from ssmc_addon.core.sensing import noise
    from ssmc_addon.core.terrain.dem import read_classmap, read_dem
    from ssmc_addon.core.materials.library import load_library
    lib = load_library()
    dem = read_dem(ROOT / "scenes" / "synthetic" / "dem.asc")
    cm = read_classmap(ROOT / "scenes" / "synthetic" / "classmap.asc", dem, known_codes=None)
    x0, y0 = float(dem.x_m[0, 0]), float(dem.y_m[0, 0])
    dx, dy = (abs(float(v)) for v in dem.pixel_size_m)
    rows, views = [], {}
    for preset in PRESETS:
        for geom in GEOMETRIES:
            t = time.perf_counter()
            exr = render(geom, preset, args.resolution, tmp / f"{preset}_{geom}")
            t_render = time.perf_counter() - t
            img0 = R.read_render(exr)
            cands, skipped = C.candidates_from_library(lib, img0.bands)
            cases = [(snr, None) for snr in args.snr] + [(args.psf_snr, mtf) for mtf in args.psf_mtf]
            for snr, mtf in cases:
                for seed in range(args.seeds):
                    img = R.read_render(exr)
                    m = noise.model_for({"enabled": True, "snr": float(snr), "seed": seed, "mtf_nyquist": mtf},
                                        img.bands, img.direct)
                    img.radiance = noise.apply(img0.radiance, m)
                    img.noise = m
                    row = {"preset": preset, "bands": len(img.bands), "geometry": geom, "snr": snr, "seed": seed,
                           "mtf_nyquist": mtf,
                           "candidates": len(cands.codes), "render_s": round(t_render, 2),
                           "valid_px": int(img.valid.sum())}
                    for method in ("hapke", "lambert", "sam"):
                        t = time.perf_counter()
                        r = C.classify_sam(img, cands) if method == "sam" else C.classify(img, cands, method=method)
                        row[f"{method}_s"] = round(time.perf_counter() - t, 3)
                        rep = C.accuracy_report(img, r, img.truth)
                        for sub, v in rep.items():
                            row[f"{method}_{sub}_acc"] = v["overall_accuracy"] if v["pixels"] else None
                            row[f"{method}_{sub}_strict"] = v["strict_accuracy"] if v["pixels"] else None
                            row[f"{method}_{sub}_kappa"] = v["kappa"] if v["pixels"] else None
                            row[f"{sub}_px"] = v["pixels"]
                        if method != "sam":
                            row[f"{method}_mixture_prior"] = r.priors["mixture"] if r.priors else None
                        row[f"{method}_groups"] = r.groups
                        if method == "hapke" and geom in ("A", "B") and mtf is None:
                            lab, hit = C.to_map(r.label, img.position, img.valid, dem.shape, x0, y0, dx, dy,
                                                priority=r.confidence, fill=C.NODATA)
                            views[(preset, snr, seed, geom)] = (lab, hit, r)
                    rows.append(row)
                    print(f"{preset:13s} {geom} SNR {snr:5.0f}" + (f" MTF {mtf}" if mtf else "") + f" seed {seed}: hapke {row['hapke_all_acc']:.3f} "
                          f"(strict {row['hapke_all_strict']:.3f}; sloped/oblique {row['hapke_sloped_or_oblique_acc']}, flat nadir "
                          f"{row['hapke_flat_nadir_acc']}), lambert {row['lambert_all_acc']:.3f} (sloped/oblique "
                          f"{row['lambert_sloped_or_oblique_acc']}, flat nadir {row['lambert_flat_nadir_acc']}), "
                          f"sam {row['sam_all_acc']:.3f}; by slope (px: hapke / lambert / sam) "
                          + ", ".join(f"{n} ({row[n + '_px']}: {row['hapke_' + n + '_acc']} / {row['lambert_' + n + '_acc']} / "
                                      f"{row['sam_' + n + '_acc']})" for n, *_r in C.slope_classes())
                          + f"; groups {row['hapke_groups']}", flush=True)
    vi = []
    for preset in PRESETS:
        for snr in args.snr:
            for seed in range(args.seeds):
                la, ha, ra = views[(preset, snr, seed, "A")]
                lb, hb, rb = views[(preset, snr, seed, "B")]
                both = ha & hb
                # compare labels in the same label space: a group is the union of its codes
                ta, tb = C.truth_labels(ra, cm.codes), C.truth_labels(rb, cm.codes)
                vi.append({"preset": preset, "snr": snr, "seed": seed, "cells_both": int(both.sum()),
                           "agreement": float(np.mean(la[both] == lb[both])) if both.any() else None,
                           "A_vs_classmap": float(np.mean(la[ha] == ta[ha])),
                           "B_vs_classmap": float(np.mean(lb[hb] == tb[hb])),
                           "groups_A": ra.groups, "groups_B": rb.groups})
                print(f"view independence {preset:13s} SNR {snr:5.0f} seed {seed}: A vs B {vi[-1]['agreement']:.3f} "
                      f"over {vi[-1]['cells_both']} cells; A vs map {vi[-1]['A_vs_classmap']:.3f}, "
                      f"B vs map {vi[-1]['B_vs_classmap']:.3f}", flush=True)
    return rows, vi, {"candidates": cands.codes, "names": cands.names, "skipped": skipped}


def synthetic_image(npx_side, seed=0):
    """A core.classification.classify.Image of npx_side^2 pixels, 10 bands, random geometry, radiance of random codes."""
    from ssmc_addon.core.classification import classify as C
    from ssmc_addon.core.materials.library import load_library
    from ssmc_addon.core.sensing.sensor import preset_specs, to_bandset
    bands = to_bandset(preset_specs("multispectral"))
    nb, n = len(bands), (npx_side, npx_side)
    rng = np.random.default_rng(seed)
    f4 = np.float32                     # as core.classification.classify_read.read_render holds an EXR's layers
    img = C.Image(radiance=np.zeros(n + (nb,), f4), incidence_deg=rng.uniform(5, 75, n).astype(f4),
                  emission_deg=rng.uniform(0, 60, n).astype(f4), azimuth_deg=rng.uniform(0, 180, n).astype(f4),
                  sun_visibility=np.ones(n, f4), sky_view=np.ones(n, f4),
                  valid=np.ones(n, bool), bands=bands, direct=np.linspace(1500, 300, nb),
                  sky=np.linspace(200, 20, nb), transmittance=np.full(nb, 0.9), path_radiance=np.full(nb, 3.0),
                  noise=None, sun_zenith_deg=40.0)
    cands, _ = C.candidates_from_library(load_library(), bands)
    # radiance: a constant per band (the classifier's cost does not depend on the values)
    img.radiance[:] = 100.0
    return img, cands


def one_size(side, limit):
    """Subprocess body: a side x side image, classified over its first `limit` pixels (all when 0):
    JSON with seconds and peak RSS. Every chunk has the same size, so the working set's peak is
    reached in the first one; the image and output arrays are allocated whole either way."""
    from ssmc_addon.core.classification import classify as C
    rss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
    img, cands = synthetic_image(side)
    npx = side * side if not limit else min(limit, side * side)
    img.valid.reshape(-1)[npx:] = False
    image_bytes = sum(a.nbytes for a in (img.radiance, img.incidence_deg, img.emission_deg, img.azimuth_deg,
                                         img.sun_visibility, img.sky_view, img.valid))
    rss1 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
    t = time.perf_counter()
    r = C.classify(img, cands, snr=100.0)
    dt = time.perf_counter() - t
    out_bytes = sum(a.nbytes for a in (r.label, r.confidence, r.margin, r.best_code))
    rss2 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
    print(json.dumps({"side": side, "pixels": side * side, "classified_px": npx, "bands": len(img.bands),
                      "candidates": len(cands.codes), "seconds": dt, "pixels_per_second": npx / dt,
                      "peak_rss_bytes": rss2,
                      "rss_before_image": rss0, "rss_with_image": rss1, "image_bytes": image_bytes,
                      "output_bytes": out_bytes, "working_set_bytes": rss2 - rss1 - out_bytes,
                      "chunk_elements": C.CHUNK_ELEMENTS}))


def speed(args):
    from ssmc_addon.core.classification import classify as C
    side = int(round(args.speed_px ** 0.5))
    img, cands = synthetic_image(side)
    C.classify(img, cands, snr=100.0)           # warm-up: sky tables, imports
    res = {}
    for method in ("hapke", "lambert"):
        t = time.perf_counter()
        C.classify(img, cands, snr=100.0, method=method)
        dt = time.perf_counter() - t
        res[method] = {"pixels": side * side, "seconds": dt, "pixels_per_second": side * side / dt}
        print(f"speed {method}: {side}x{side} px, 10 bands x {len(cands.codes)} codes: {dt:.2f} s, "
              f"{side * side / dt:,.0f} px/s", flush=True)
    return res


def memory(args):
    out = []
    for side in args.memory_sizes:
        r = subprocess.run([sys.executable, __file__, "--one", str(side), "--limit", str(args.memory_limit_px)],
                           capture_output=True, text=True,
                           env=dict(os.environ, PYTHONNOUSERSITE="1"), cwd=ROOT)
        if r.returncode != 0:
            print(r.stderr, file=sys.stderr)
            raise SystemExit(f"memory run {side} failed")
        d = json.loads(r.stdout.strip().splitlines()[-1])
        out.append(d)
        print(f"memory {side}x{side} ({d['classified_px']:,} px classified): peak RSS {d['peak_rss_bytes'] / 2**30:.2f} GiB (image arrays "
              f"{d['image_bytes'] / 2**30:.2f} GiB, outputs {d['output_bytes'] / 2**30:.2f} GiB, working set "
              f"{d['working_set_bytes'] / 2**20:.0f} MiB), {d['seconds']:.1f} s, {d['pixels_per_second']:,.0f} px/s",
              flush=True)
    return out


def dask_speed(args):
    """Issue #19 item 3: pixels/s of the tiled classifier (core.scale.scaleclassify.compute_blocks, Hapke
    and baseline per block) on a LocalCluster of K worker processes (1 thread each), the same
    synthetic image cut into --dask-grid blocks; the cluster is started and warmed (imports, one
    block) before the clock starts; the runs alternate K (and the untiled in-process classifier,
    workers = 0 in the results) to share the machine's load fairly."""
    from ssmc_addon.core.scale import scaleclassify as SC
    from ssmc_addon.core.scale.scaleout import connect
    side = int(round(args.dask_px ** 0.5))
    img, cands = synthetic_image(side)
    g = args.dask_grid
    shape, rows, cols = SC.plan_blocks(img.shape, f"{g}x{g}")
    shared = SC.decide(img, cands, 100.0)
    packed = SC.pack(img)
    todo = [(i, j) for i in range(len(rows)) for j in range(len(cols))]
    from ssmc_addon.core.classification import classify as C
    runs = []
    C.classify(img, cands, snr=100.0)                     # warm-up
    for rep in range(args.dask_repeats):
        t = time.perf_counter()
        for m in ("hapke", "lambert"):
            C.classify(img, cands, snr=100.0, method=m)
        dt = time.perf_counter() - t
        runs.append({"workers": 0, "repeat": rep, "pixels": side * side, "blocks": 1, "seconds": dt,
                     "pixels_per_second": side * side / dt})
        print(f"untiled core.classification.classify (hapke + lambert) in this process: {side}x{side} px: {dt:.2f} s, "
              f"{side * side / dt:,.0f} px/s", flush=True)
        for k in args.dask_workers:
            client, cluster = connect(None, k, stream=sys.stdout)
            try:
                list(SC.compute_blocks(client, img, cands, 100.0, shared, rows, cols, todo[:k], packed=packed))
                t = time.perf_counter()
                n = sum(1 for _ in SC.compute_blocks(client, img, cands, 100.0, shared, rows, cols, todo,
                                                     packed=packed))
                dt = time.perf_counter() - t
            finally:
                client.close()
                cluster.close()
            runs.append({"workers": k, "repeat": rep, "pixels": side * side, "blocks": n, "seconds": dt,
                         "pixels_per_second": side * side / dt})
            print(f"dask classify (hapke + lambert): {side}x{side} px in {g}x{g} blocks, {k} worker(s): "
                  f"{dt:.2f} s, {side * side / dt:,.0f} px/s", flush=True)
    best = {k: max(r["pixels_per_second"] for r in runs if r["workers"] == k) for k in [0, *args.dask_workers]}
    print(f"dask classify: {args.dask_workers[0]} worker vs untiled in-process: "
          f"{best[args.dask_workers[0]] / best[0]:.2f} x the pixels/s", flush=True)
    k0 = args.dask_workers[0]
    for k in args.dask_workers[1:]:
        print(f"dask classify: {k} vs {k0} worker(s): {best[k] / best[k0]:.2f} x the pixels/s (best of "
              f"{args.dask_repeats}; {os.cpu_count()} CPUs on this machine, shared)", flush=True)
    return {"runs": runs, "best_pixels_per_second": best, "grid": [g, g], "bands": len(img.bands),
            "candidates": len(cands.codes)}


def chart(rows, path):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, axes = plt.subplots(1, 2, figsize=(10, 4), sharey=True)
    for ax, sub in zip(axes, ("sloped_or_oblique", "flat_nadir")):
        for preset, ls in zip(PRESETS, ("--", "-")):
            for method, col in (("hapke", "C0"), ("lambert", "C3")):
                pts = {}
                for r in rows:
                    if r["preset"] == preset and r["mtf_nyquist"] is None and r[f"{method}_{sub}_acc"] is not None:
                        pts.setdefault(r["snr"], []).append(r[f"{method}_{sub}_acc"])
                if pts:
                    s = sorted(pts)
                    ax.plot(s, [np.mean(pts[k]) for k in s], ls, color=col, marker="o",
                            label=f"{method}, {preset}")
        ax.set_xscale("log")
        ax.set_xlabel("SNR at J/pi")
        ax.set_title(sub.replace("_", " ") + " pixels")
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("overall accuracy")
    axes[0].legend(fontsize=8)
    fig.tight_layout()
    write_png(path, fig, dpi=100)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--resolution", type=int, nargs=2, default=[96, 64])
    ap.add_argument("--snr", type=float, nargs="+", default=[50.0, 100.0, 200.0])
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--psf-mtf", type=float, nargs="*", default=[0.3],
                    help="extra cases with a Gaussian PSF of this MTF at Nyquist (at --psf-snr)")
    ap.add_argument("--psf-snr", type=float, default=100.0)
    ap.add_argument("--speed-px", type=int, default=16384)
    ap.add_argument("--memory-sizes", type=int, nargs="*", default=[512, 1024, 4096])
    ap.add_argument("--skip-render", action="store_true", help="speed and memory only (no bpy)")
    ap.add_argument("--accuracy-only", action="store_true", help="the accuracy part only (no speed, memory)")
    ap.add_argument("--name", default="bench_classify")
    ap.add_argument("--memory-limit-px", type=int, default=131072,
                    help="pixels classified in each memory run (0: all; see one_size)")
    ap.add_argument("--dask-only", action="store_true",
                    help="only the tiled classifier's pixels/s on 1 vs 2 Dask workers (results/<name>_dask.json)")
    ap.add_argument("--dask-workers", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--dask-px", type=int, default=262144, help="pixels of the dask speed image (square)")
    ap.add_argument("--dask-grid", type=int, default=4, help="blocks per side of the dask speed image")
    ap.add_argument("--dask-repeats", type=int, default=3)
    ap.add_argument("--one", type=int, default=None, help=argparse.SUPPRESS)
    ap.add_argument("--limit", type=int, default=0, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.one is not None:
        one_size(args.one, args.limit)
        return 0
    res = {"command": "python benchmarks/bench_classify.py " + " ".join(argv if argv is not None else sys.argv[1:]),
           "machine": {"platform": platform.platform(), "cpus": os.cpu_count(), "python": sys.version.split()[0]},
           "created_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}
    if args.dask_only:
        res["dask"] = dask_speed(args)
        OUT.mkdir(parents=True, exist_ok=True)
        write_results(OUT / f"{args.name}_dask.json", res)
        print(f"wrote {OUT / (args.name + '_dask.json')}")
        return 0
    if not args.skip_render:
        with tempfile.TemporaryDirectory(prefix="ssmc_bench_classify_") as tmp:
            rows, vi, cands = accuracy(args, Path(tmp))
        res.update(accuracy=rows, view_independence=vi, candidates=cands)
    if not args.accuracy_only:
        res["speed"] = speed(args)
        res["memory"] = memory(args)
    OUT.mkdir(parents=True, exist_ok=True)
    write_results(OUT / f"{args.name}.json", res)
    if not args.skip_render:
        chart(res["accuracy"], OUT / f"{args.name}.png")
    print(f"wrote {OUT / (args.name + '.json')}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
