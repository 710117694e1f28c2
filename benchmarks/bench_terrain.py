"""Terrain import: time per stage and peak memory, 512^2 ... 4096^2 samples (DEM + class map).

    python benchmarks/bench_terrain.py [--sizes 512 1024 2048 4096] [--series current|lts|both]
                                       [--geographic] [--nodata-fraction F] [--nodata-layout L]
                                       [--modes M ...] [--compare-max 2048]
                                       [--repeats 1] [--out benchmarks/results/bench_terrain.json]
    (or: ./ssmc bench terrain --args "--sizes 512 1024")

For each size a float32 GeoTIFF DEM (smooth synthetic relief, 30 m UTM pixels, or 1 arc-second
lon/lat pixels with --geographic) and a uint8 class map with four codes of the bundled library are
written to a temporary directory (not timed). Each import then runs in a FRESH subprocess (so the
peak resident memory, VmHWM from /proc/self/status, is that import's own and includes Blender's
C allocations that tracemalloc cannot see), through the product's code path:
`read_dem` -> `read_classmap` -> `build_terrain`. Stages (seconds):
  read      parse + decode the GeoTIFF, SHA-256 of the file
  nodata    float metres, nodata handling
  project   local coordinates (transverse Mercator for --geographic)
  classmap  read + check the class map (codes against the library)
  topology  masks / counts (arrays themselves are made during "build")
  codes     per-face SSMC codes (majority of the 4 corners)
  build     Blender mesh: add + foreach_set of positions, edges, corners (numpy generation included)
  normals   mesh.update + shading + first normal evaluation
  materials SSMC_<code> materials and the material_index face attribute
  link      link to the scene, view-layer resync
Methods: "nodes" (build_terrain(method="nodes"): Grid node + foreach_set of positions and face
attributes; what method="auto" picks without nodata) at every size; with --compare-max N
(default 2048), sizes <= N also run "arrays" (build_terrain(method="arrays"): all topology from
numpy; what "auto" picks with nodata) and "legacy" (the classic
`vertices.foreach_set("co")`, `loops.foreach_set("vertex_index")`, `mesh.update(calc_edges=True)`,
no codes), each in its own fresh subprocess, for side-by-side ratios of "build + normals".
Results: benchmarks/results/bench_terrain.json and bench_terrain.png, with this command line.
"""
from __future__ import annotations

from benchlib import write_png, write_results  # results JSON with commit, command and machine (benchlib)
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
VENVS = {"current": ROOT / ".venv" / "bin" / "python", "lts": ROOT / ".venv-lts" / "bin" / "python"}
STAGES = ("read", "nodata", "project", "classmap", "topology", "codes", "build", "normals",
          "materials", "link")

CHILD = r'''
import json, sys, time
sys.path.insert(0, sys.argv[1])
mode, dem_path, cm_path = sys.argv[2], sys.argv[3], sys.argv[4]
def rss(key):
    for line in open("/proc/self/status"):
        if line.startswith(key):
            return int(line.split()[1]) * 1024
import bpy
bpy.ops.wm.read_factory_settings(use_empty=True)
from ssmc_addon.core.terrain import dem as D
from ssmc_addon.blender import terrain as T
base = rss("VmRSS:")
out = {"rss_after_import_bytes": base}
t0 = time.perf_counter()
st = {}
dem = D.read_dem(dem_path, stats=st)
t = time.perf_counter()
cm = D.read_classmap(cm_path, dem)
st["classmap"] = time.perf_counter() - t
if mode in ("nodes", "arrays"):
    bst = {}
    obj = T.build_terrain(dem, cm, name="bench", stats=bst, method=mode)
    st.update({k: bst[k] for k in ("topology", "codes", "build", "normals", "materials", "link")})
    out["vertices"], out["faces"] = bst["vertices"], bst["faces"]
else:   # legacy: the classic MeshVertex/MeshLoop properties and calc_edges
    import numpy as np
    t = time.perf_counter()
    topo = T.GridTopology(dem.valid)
    X, Y = dem.xy()
    me = bpy.data.meshes.new("legacy")
    me.vertices.add(topo.n_vertices)
    me.loops.add(4 * topo.n_faces)
    me.polygons.add(topo.n_faces)
    me.vertices.foreach_set("co", topo.positions(dem.x_m, dem.y_m, dem.elevation_m))
    me.loops.foreach_set("vertex_index", topo.corner_vert())
    me.polygons.foreach_set("loop_start", topo.loop_start())
    st["build"] = time.perf_counter() - t
    t = time.perf_counter()
    me.update(calc_edges=True)
    _ = me.polygon_normals[0].vector
    st["normals"] = time.perf_counter() - t
    out["vertices"], out["faces"] = len(me.vertices), len(me.polygons)
out["total_s"] = time.perf_counter() - t0
out["stages_s"] = st
out["peak_rss_bytes"] = rss("VmHWM:")
print(json.dumps(out))
'''


def make_data(d: Path, n: int, geographic: bool, nodata_frac: float = 0.0, layout="border"):
    import numpy as np
    sys.path.insert(0, str(ROOT))
    from ssmc_addon.core.terrain import dem as D
    from ssmc_addon.core.terrain import rasters
    from ssmc_addon.core.materials.library import load_library
    rng = np.random.default_rng(n)
    y, x = np.mgrid[0:n, 0:n].astype(np.float32) / n
    z = np.zeros((n, n), np.float32)
    for k in range(1, 7):            # smooth multi-scale relief, a few hundred metres
        a, b, ph = rng.normal(size=3)
        z += (300.0 / k) * np.sin(2 * np.pi * k * (a * x + b * y) + ph).astype(np.float32)
    dem = d / f"dem_{n}.tif"
    nd = None
    if nodata_frac > 0 and layout == "border":   # as around real tiles: cropped away
        w = int(round(n * (1 - np.sqrt(1 - nodata_frac)) / 2))
        z[:w, :] = z[-w:, :] = z[:, :w] = z[:, -w:] = -9999.0
        nd = -9999
    elif nodata_frac > 0:         # "lakes": 40 round voids inside the tile -> real holes
        r = n * np.sqrt(nodata_frac / (40 * np.pi))
        for cy, cx in rng.uniform(0.1 * n, 0.9 * n, size=(40, 2)):
            y0, y1 = int(max(cy - r, 0)), int(min(cy + r + 1, n))
            x0, x1 = int(max(cx - r, 0)), int(min(cx + r + 1, n))
            yy, xx = np.mgrid[y0:y1, x0:x1]
            z[y0:y1, x0:x1][(yy - cy) ** 2 + (xx - cx) ** 2 <= r * r] = -9999.0
        nd = -9999
    if geographic:
        rasters.write_geotiff(dem, z, x_ul=-84.5, y_ul=36.9, sx=1 / 3600, sy=1 / 3600, geographic=True,
                        nodata=nd)
    else:
        rasters.write_geotiff(dem, z, x_ul=500000.0, y_ul=4100000.0, sx=30.0, sy=30.0, epsg=32616,
                        nodata=nd)
    codes = load_library().codes()[:4]
    q = np.quantile(z, [0.25, 0.5, 0.75])
    cm = np.asarray(codes, np.uint8)[np.searchsorted(q, z)]
    cmp_ = d / f"cm_{n}.tif"
    if geographic:
        rasters.write_geotiff(cmp_, cm, x_ul=-84.5, y_ul=36.9, sx=1 / 3600, sy=1 / 3600, geographic=True)
    else:
        rasters.write_geotiff(cmp_, cm, x_ul=500000.0, y_ul=4100000.0, sx=30.0, sy=30.0, epsg=32616)
    return dem, cmp_


def png_decode_bench(n: int, out_json: Path, cmd: str) -> int:
    """Side by side in one process: the PNG reader's two unfilter paths ("rows", "wavefront") on
    a pillow-written 16-bit heightmap (pillow's adaptive filter mix) and on the same image with
    every row Paeth-filtered (what some encoders write)."""
    import struct
    import zlib

    import numpy as np
    from PIL import Image
    sys.path.insert(0, str(ROOT))
    from ssmc_addon.core.terrain import dem as D
    from ssmc_addon.core.terrain import rasters as rasters_mod
    y, x = np.mgrid[0:n, 0:n]
    a = (30000 + 10000 * np.sin(x / 50.0) * np.cos(y / 70.0)
         + np.random.default_rng(0).normal(0, 30, (n, n))).astype(np.uint16)
    res = {}
    with tempfile.TemporaryDirectory() as tmp:
        pil = Path(tmp) / "pillow.png"
        Image.fromarray(a).save(pil)
        # all-Paeth encoding (RFC 2083 6.6), vectorised from the known image
        b = a.astype(">u2").view(np.uint8).reshape(n, 2 * n).astype(np.int16)
        A = np.zeros_like(b)
        A[:, 2:] = b[:, :-2]
        B = np.zeros_like(b)
        B[1:] = b[:-1]
        C = np.zeros_like(b)
        C[1:, 2:] = b[:-1, :-2]
        p = A + B - C
        pa, pb, pc = abs(p - A), abs(p - B), abs(p - C)
        pred = np.where((pa <= pb) & (pa <= pc), A, np.where(pb <= pc, B, C))
        raw = np.concatenate([np.full((n, 1), 4, np.uint8), ((b - pred) & 255).astype(np.uint8)],
                             axis=1).tobytes()

        def chunk(t, bb):
            return struct.pack(">I", len(bb)) + t + bb + struct.pack(">I", zlib.crc32(t + bb))
        pae = Path(tmp) / "paeth.png"
        pae.write_bytes(b"\x89PNG\r\n\x1a\n"
                        + chunk(b"IHDR", struct.pack(">IIBBBBB", n, n, 16, 0, 0, 0, 0))
                        + chunk(b"IDAT", zlib.compress(raw)) + chunk(b"IEND", b""))
        for label, path in (("pillow filters", pil), ("all Paeth", pae)):
            for how in ("rows", "wavefront"):
                t = time.perf_counter()
                got, _ = rasters_mod.read_png(path, unfilter=how)
                res[f"{label} / {how}"] = time.perf_counter() - t
                assert (got == a).all()
            r = res[f"{label} / rows"] / res[f"{label} / wavefront"]
            print(f"PNG {n}^2 16-bit, {label}: rows {res[label + ' / rows']:.2f} s, wavefront "
                  f"{res[label + ' / wavefront']:.2f} s (rows / wavefront = {r:.2f})")
    write_results(out_json, {"meta": {"command": cmd, "size": n, "date_utc": time.strftime(
        "%Y-%m-%dT%H:%M:%SZ", time.gmtime()), "load_average_at_end": os.getloadavg(),
        "note": "2 shared CPU cores, other engineers' jobs running"}, "results_s": res})
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(6, 3))
    ax.bar(list(res), list(res.values()))
    ax.set_ylabel("decode time (s)")
    ax.set_title(f"16-bit PNG heightmap {n}^2")
    ax.tick_params(axis="x", labelsize=7)
    fig.text(0.01, 0.01, cmd, fontsize=6)
    fig.tight_layout()
    write_png(out_json.with_suffix(".png"), fig, dpi=100)
    return 0


def run_child(py, mode, dem, cm):
    r = subprocess.run([str(py), "-c", CHILD, str(ROOT), mode, str(dem), str(cm)],
                       capture_output=True, text=True, timeout=900,
                       env=dict(os.environ, PYTHONNOUSERSITE="1"))
    if r.returncode != 0:
        raise RuntimeError(f"{mode} child failed:\n{r.stderr[-3000:]}")
    return json.loads(r.stdout.strip().splitlines()[-1])


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[512, 1024, 2048, 4096])
    ap.add_argument("--series", choices=("current", "lts", "both"), default="current")
    ap.add_argument("--geographic", action="store_true", help="1 arc-second lon/lat DEMs")
    ap.add_argument("--nodata-fraction", type=float, default=0.0,
                    help="make this fraction of each DEM a nodata border (holes path)")
    ap.add_argument("--nodata-layout", choices=("border", "lakes"), default="border",
                    help="border (cropped away before meshing) or interior round voids (holes)")
    ap.add_argument("--compare-max", type=int, default=2048,
                    help="also time the arrays and legacy methods up to this size (0: never)")
    ap.add_argument("--modes", nargs="+", choices=("nodes", "arrays", "legacy"), default=None,
                    help="run exactly these methods at every size (overrides --compare-max)")
    ap.add_argument("--repeats", type=int, default=1, help="imports per size (best kept)")
    ap.add_argument("--out", default=str(OUT / "bench_terrain.json"))
    ap.add_argument("--png", type=int, default=None, metavar="N",
                    help="instead: PNG decode, wavefront vs row-by-row, on one N x N heightmap")
    a = ap.parse_args(argv)
    cmd = "python benchmarks/bench_terrain.py " + " ".join(argv if argv is not None else sys.argv[1:])
    if a.png:
        return png_decode_bench(a.png, Path(a.out), cmd)
    series = ["current", "lts"] if a.series == "both" else [a.series]
    results = []
    with tempfile.TemporaryDirectory() as tmp:
        for n in a.sizes:
            dem, cm = make_data(Path(tmp), n, a.geographic, a.nodata_fraction, a.nodata_layout)
            for s in series:
                py = VENVS[s]
                modes = a.modes or (["nodes"] + (["arrays", "legacy"] if n <= a.compare_max else []))
                for mode in modes:
                    best = None
                    for _ in range(a.repeats):
                        r = run_child(py, mode, dem, cm)
                        if best is None or r["total_s"] < best["total_s"]:
                            best = r
                    best.update({"size": n, "series": s, "mode": mode,
                                 "file_bytes": dem.stat().st_size})
                    results.append(best)
                    st = best["stages_s"]
                    print(f"{s:7s} {mode:7s} {n:5d}^2  total {best['total_s']:6.2f} s  peak RSS "
                          f"{best['peak_rss_bytes'] / 2**30:5.2f} GiB  | "
                          + " ".join(f"{k} {st[k]:.2f}" for k in STAGES if k in st), flush=True)
            os.unlink(dem)
            os.unlink(cm)
    ratios = {}
    for s in series:
        for n in a.sizes:
            def bn(mode):
                r = [r for r in results if r["series"] == s and r["size"] == n and r["mode"] == mode]
                return r[0]["stages_s"]["build"] + r[0]["stages_s"]["normals"] if r else None
            base = bn("nodes")
            for other in ("arrays", "legacy"):
                b = bn(other)
                if b is not None and base:
                    ratios[f"{s} {n} {other}/nodes"] = b / base
                    print(f"{s} {n}^2: {other} / nodes (build + normals) = {b / base:.2f}x "
                          f"({b:.2f} s vs {base:.2f} s)")
    meta = {"command": cmd, "date_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
            "machine": platform.platform(), "cpus": os.cpu_count(),
            "load_average_at_end": os.getloadavg(),
            "note": "2 CPU cores shared with six other engineers' processes during the run; "
                    "each import in a fresh subprocess; peak = VmHWM (includes Blender's C "
                    "allocations and the ~0.3 GB of an imported bpy)",
            "geographic": a.geographic, "nodata_fraction": a.nodata_fraction,
            "nodata_layout": a.nodata_layout, "targets": {"4096_total_s": 5.0, "4096_peak_gb": 2.5}}
    outp = Path(a.out)
    outp.parent.mkdir(parents=True, exist_ok=True)
    sys.path.insert(0, str(ROOT))
    write_results(outp, {"meta": meta, "results": results, "build_normals_ratio_to_nodes": ratios})
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, (ax, ax2) = plt.subplots(1, 2, figsize=(10, 4))
    main_mode = "nodes" if any(r["mode"] == "nodes" for r in results) else results[0]["mode"]
    prod = [r for r in results if r["mode"] == main_mode]
    labels = [f"{r['size']}^2\n{r['series']}" for r in prod]
    bottom = [0.0] * len(prod)
    for k in STAGES:
        v = [r["stages_s"].get(k, 0.0) for r in prod]
        ax.bar(range(len(prod)), v, bottom=bottom, label=k)
        bottom = [b + x for b, x in zip(bottom, v)]
    ax.axhline(5.0, color="k", ls="--", lw=0.8)
    ax.set_xticks(range(len(prod)), labels, fontsize=7)
    ax.set_ylabel("time (s)")
    ax.set_title(f"terrain import time by stage ({main_mode})")
    ax.legend(fontsize=6)
    for s in series:
        rs = [r for r in prod if r["series"] == s]
        ax2.plot([r["size"] ** 2 / 1e6 for r in rs], [r["peak_rss_bytes"] / 2**30 for r in rs],
                 "o-", label=f"peak RSS ({s})")
    ax2.axhline(2.5 / 1.073741824, color="k", ls="--", lw=0.8, label="2.5 GB target")
    ax2.set_xlabel("samples (millions)")
    ax2.set_ylabel("GiB")
    ax2.set_title("peak resident memory")
    ax2.legend(fontsize=7)
    fig.text(0.01, 0.01, cmd, fontsize=6)
    fig.tight_layout()
    write_png(outp.with_suffix(".png"), fig, dpi=110)
    print(f"wrote {outp} and {outp.with_suffix('.png')}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
