"""EXR compression of a render's channels: write time, read time and size, side by side in one run.

    python benchmarks/bench_exr_write.py [--exr radiance.exr] [--repeat 3] [--name bench_exr_write]

Without --exr it first renders scenes/jacksboro_hyperspectral.toml (224 bands, 256 x 272 px) into a
temporary folder and uses its radiance.exr. Every compression OpenEXR offers losslessly for FLOAT
channels (ZIP, ZIPS, PIZ, RLE, ZSTD, none) writes the same channels and header fields
(core.files.outputs.write_exr's layout), interleaved, --repeat times each (the minimum is kept; the
machine is shared: only ratios measured side by side mean anything; the process CPU time of each
write is recorded too, less sensitive to the load); every file is read back and
compared bit for bit with the input. Each codec is written with each OpenEXR thread-pool size of
--threads (default 0 and 2: in the calling thread, and the 2 threads core.files.outputs.write_exr uses
with [render] threads = 2; the file's bytes are the same). Writes benchmarks/results/NAME.{json,png}
with the command. core.files.outputs.write_exr uses PIZ unless [output] exr_compression says otherwise
(docs/render.md, "Outputs"); ZSTD is smaller and faster still but needs OpenEXR >= 3.4 to read
(Blender 4.5 and many tools cannot), so it is not offered.
"""
from __future__ import annotations

from benchlib import pyplot, write_png, write_results  # results JSON with commit, command and machine (benchlib)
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

CODECS = ("ZIP", "ZIPS", "PIZ", "RLE", "ZSTD", "NO")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--exr", help="an SSMC radiance.exr (default: render the 224-band demo scene first)")
    ap.add_argument("--repeat", type=int, default=3, help="writes per codec (the minimum is kept)")
    ap.add_argument("--name", default="bench_exr_write", help="results file name (benchmarks/results/NAME.json/.png)")
    ap.add_argument("--threads", type=int, nargs="+", default=[0, 2], help="OpenEXR thread-pool sizes to compare")
    args = ap.parse_args(argv)
    import numpy as np
    import OpenEXR

    from ssmc_addon.core.files.outputs import read_exr
    with tempfile.TemporaryDirectory(prefix="ssmc_bench_exr_") as tmp:
        src = args.exr
        if src is None:
            print("rendering scenes/jacksboro_hyperspectral.toml ...", flush=True)
            from ssmc_addon.cli.cmd_render import render_file
            src = render_file(str(ROOT / "scenes" / "jacksboro_hyperspectral.toml"), Path(tmp) / "render", {})["exr"]
        chans, header, _meta = read_exr(src)
        keep = {k: v for k, v in header.items() if k.startswith("ssmc_")}
        ny, nx = next(iter(chans.values())).shape
        raw = sum(a.nbytes for a in chans.values())
        print(f"{len(chans)} channels of {nx} x {ny} px, {raw / 2**20:.1f} MiB uncompressed", flush=True)
        combos = [(c, th) for th in args.threads for c in CODECS]
        times = {x: [] for x in combos}
        cpus = {x: [] for x in combos}
        reads = {x: [] for x in combos}
        sizes, lossless = {}, {}
        path = Path(tmp) / "t.exr"
        pool0 = OpenEXR.global_thread_count()
        try:
            for _rep in range(args.repeat):
                for codec, th in combos:
                    OpenEXR.set_global_thread_count(th)
                    h = {"compression": getattr(OpenEXR, f"{codec}_COMPRESSION"), "type": OpenEXR.scanlineimage, **keep}
                    t, cpu = time.perf_counter(), time.process_time()
                    OpenEXR.File(h, dict(chans)).write(str(path))
                    times[codec, th].append(time.perf_counter() - t)
                    cpus[codec, th].append(time.process_time() - cpu)
                    sizes[codec, th] = path.stat().st_size
                    t = time.perf_counter()
                    back, _h, _m = read_exr(path)
                    reads[codec, th].append(time.perf_counter() - t)
                    lossless[codec, th] = all(np.array_equal(back[k].view(np.uint8), chans[k].view(np.uint8))
                                              for k in chans)
        finally:
            OpenEXR.set_global_thread_count(pool0)
    z = ("ZIP", args.threads[0])
    rows = [{"codec": c, "threads": th, "write_s": round(min(times[c, th]), 3),
             "write_s_all": [round(x, 3) for x in times[c, th]],
             "write_cpu_s": round(min(cpus[c, th]), 3), "write_cpu_over_zip": round(min(cpus[c, th]) / min(cpus[z]), 3),
             "read_s": round(min(reads[c, th]), 3), "bytes": sizes[c, th], "ratio_to_raw": round(sizes[c, th] / raw, 4),
             "write_over_zip": round(min(times[c, th]) / min(times[z]), 3), "lossless": lossless[c, th]}
            for c, th in combos]
    for r in rows:
        print(f"{r['codec']:5s} {r['threads']} threads: write {r['write_s']:6.3f} s ({r['write_over_zip']:.2f}x ZIP at "
              f"{z[1]} threads; CPU {r['write_cpu_s']:.3f} s, {r['write_cpu_over_zip']:.2f}x)  read {r['read_s']:6.3f} s  "
              f"{r['bytes'] / 2**20:6.1f} MiB ({100 * r['ratio_to_raw']:.0f}% of raw)  lossless {r['lossless']}", flush=True)
    res = {"channels": len(chans), "resolution": [nx, ny], "raw_bytes": raw, "rows": rows,
           "openexr": OpenEXR.__version__, "threads_compared": args.threads,
           "machine": platform.machine(), "cpus": os.cpu_count(),
           "note": "shared 2-core machine (other engineers' jobs running): compare the ratios, measured side by side",
           "command": "python benchmarks/bench_exr_write.py " + " ".join(sys.argv[1:] if argv is None else argv)}
    OUT.mkdir(parents=True, exist_ok=True)
    write_results(OUT / f"{args.name}.json", res)
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(6.4, 3.6))
    labels = [f"{r['codec']}/{r['threads']}" for r in rows]
    ax.bar(labels, [r["write_s"] for r in rows], color="tab:blue", label="write (s)")
    ax.set_ylabel("write time (s, best of %d)" % args.repeat)
    ax.set_xlabel("codec / OpenEXR threads")
    ax.tick_params(axis="x", labelsize=7)
    ax2 = ax.twinx()
    ax2.plot(labels, [r["bytes"] / 2**20 for r in rows], "ko-", label="size (MiB)")
    ax2.set_ylabel("file size (MiB)")
    ax2.set_ylim(0, raw / 2**20 * 1.05)
    ax.set_title(f"{len(chans)} channels, {nx} x {ny} px: EXR write time and size per compression")
    fig.text(0.01, 0.01, res["command"], fontsize=5)
    fig.tight_layout()
    write_png(OUT / f"{args.name}.png", fig)
    print(f"wrote {OUT / (args.name + '.json')} and .png")


if __name__ == "__main__":
    main()
