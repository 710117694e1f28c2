"""Library thumbnails: time to render every bundled entry's thumbnail headless, then a second build
(a cache hit), and the contact sheet of all of them (docs/previews.png).

    python benchmarks/bench_previews.py [--series current|lts|both] [--repeats 1]
                                        [--out benchmarks/results/bench_previews.json]
                                        [--sheet docs/previews.png]
    (or: ./ssmc bench previews --args "--series both")

Each series runs in a fresh subprocess (its own Blender, an empty factory scene) into a new empty
cache folder: "cold" = blender.previews.build_thumbnails over the bundled library (every entry
rendered by Cycles per core.materials.previews.RECIPE: 64 x 64 px, 4 samples, CPU), with the time of each
entry; "warm" = the same call again (every thumbnail found by its content hash: nothing rendered).
The ratio cold / warm is measured side by side in the same process. Results: JSON + a bar chart
(benchmarks/results/bench_previews.png) with this command line, and the contact sheet (from the
first series) at --sheet.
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
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
OUT = ROOT / "benchmarks" / "results"
VENVS = {"current": ROOT / ".venv" / "bin" / "python", "lts": ROOT / ".venv-lts" / "bin" / "python"}

CHILD = r'''
import json, sys, time
sys.path.insert(0, sys.argv[1])
cache, repeats = sys.argv[2], int(sys.argv[3])
import bpy
bpy.ops.wm.read_factory_settings(use_empty=True)
from ssmc_addon.core.materials.library import load_library
from ssmc_addon.blender import previews
lib = list(load_library())
runs = []
for r in range(repeats):
    folder = f"{cache}/run{r}"
    stamps = []
    t0 = time.perf_counter()
    cold = previews.build_thumbnails(lib, folder, progress=lambda f, m: stamps.append(time.perf_counter()))
    per = [b - a for a, b in zip([t0] + stamps[:-1], stamps)]
    warm = previews.build_thumbnails(lib, folder)
    runs.append({"cold_s": cold["seconds"], "warm_s": warm["seconds"], "built": cold["built"],
                 "cached_second": warm["cached"], "rendered_second": warm["built"], "per_entry_s": per,
                 "paths": {str(k): v for k, v in cold["paths"].items()}})
print("RESULT " + json.dumps({"blender": bpy.app.version_string, "entries": len(lib), "runs": runs}))
'''


def run_series(series: str, repeats: int, cache: Path) -> dict:
    py = VENVS[series]
    env = dict(os.environ, PYTHONNOUSERSITE="1")
    p = subprocess.run([str(py), "-c", CHILD, str(ROOT), str(cache), str(repeats)], capture_output=True,
                       text=True, env=env, timeout=1800)
    line = [ln for ln in p.stdout.splitlines() if ln.startswith("RESULT ")]
    if p.returncode != 0 or not line:
        sys.stderr.write(p.stdout[-3000:] + p.stderr[-3000:])
        raise SystemExit(f"bench_previews: the {series} run failed (exit {p.returncode})")
    return json.loads(line[-1][len("RESULT "):])


def contact_sheet(paths: dict, out: Path, cols: int = 8) -> None:
    """Every thumbnail with its code and name, on the Blender UI grey, as a PNG (matplotlib)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.image as mi
    import matplotlib.pyplot as plt

    from ssmc_addon.core.materials.library import load_library
    from ssmc_addon.core.materials.previews import RECIPE
    lib = load_library()
    codes = sorted(int(c) for c in paths)
    rows = -(-len(codes) // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(cols * 1.6, rows * 1.9), facecolor="#303030")
    for ax in axes.flat:
        ax.set_axis_off()
    for ax, code in zip(axes.flat, codes):
        ax.imshow(mi.imread(paths[str(code)]), interpolation="nearest")
        name = lib.get(code).name
        ax.set_title(f"{code}\n{name[:22]}", color="white", fontsize=7)
    fig.suptitle(f"SSMC library thumbnails (Cycles, entry's own Hapke-Shepard shader; sun zenith "
                 f"{RECIPE['sun_zenith_deg']:g} deg, view from the zenith; pixel = pi r)", color="white",
                 fontsize=8)
    fig.tight_layout()
    write_png(out, fig, dpi=100, facecolor=fig.get_facecolor())
    plt.close(fig)


def chart(results: dict, out: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8, 3.5))
    width = 0.8 / max(1, len(results))
    for k, (series, r) in enumerate(results.items()):
        run = r["runs"][0]
        xs = [i + k * width for i in range(len(run["per_entry_s"]))]
        ax.bar(xs, run["per_entry_s"], width, label=f"{series} (Blender {r['blender']}): cold {run['cold_s']:.1f} s, "
                                                    f"warm {run['warm_s'] * 1e3:.0f} ms")
        codes = [int(c) for c in sorted(run["paths"], key=int)]
    ax.set_xticks(range(len(codes)))
    ax.set_xticklabels([str(c) for c in codes], fontsize=7)
    ax.set_xlabel("SSMC code")
    ax.set_ylabel("render time per thumbnail (s)")
    ax.legend(fontsize=7)
    fig.tight_layout()
    write_png(out, fig, dpi=100)
    plt.close(fig)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--series", choices=("current", "lts", "both"), default="current")
    ap.add_argument("--repeats", type=int, default=1)
    ap.add_argument("--out", type=Path, default=OUT / "bench_previews.json")
    ap.add_argument("--sheet", type=Path, default=ROOT / "docs" / "previews.png")
    a = ap.parse_args(argv)
    sys.path.insert(0, str(ROOT))
    series = ["current", "lts"] if a.series == "both" else [a.series]
    results = {}
    with tempfile.TemporaryDirectory(prefix="ssmc_bench_previews_") as td:
        for s in series:
            print(f"bench_previews: {s} ...", flush=True)
            r = run_series(s, a.repeats, Path(td) / s)
            results[s] = r
            for k, run in enumerate(r["runs"]):
                ratio = run["cold_s"] / max(run["warm_s"], 1e-9)
                print(f"  {s} (Blender {r['blender']}) run {k}: {r['entries']} thumbnails cold {run['cold_s']:.2f} s "
                      f"({run['cold_s'] / r['entries']:.2f} s each), second build {run['warm_s'] * 1e3:.1f} ms "
                      f"({len(run['cached_second'])} cached, {len(run['rendered_second'])} rendered): "
                      f"cold/warm {ratio:.0f}x")
            if s == series[0]:
                contact_sheet(r["runs"][0]["paths"], a.sheet)
                print(f"  contact sheet: {a.sheet}")
    doc = {"command": "python benchmarks/bench_previews.py " + " ".join(argv if argv is not None else sys.argv[1:]),
           "machine": {"platform": platform.platform(), "cpus": os.cpu_count()},
           "note": "2-core machine shared with other jobs: times are under load; the cold/warm ratio is side by side",
           "results": results}
    for r in doc["results"].values():
        for run in r["runs"]:
            run["paths"] = {k: Path(v).name for k, v in run["paths"].items()}   # names only (temp folder)
    write_results(a.out, doc)
    chart(results, a.out.with_suffix(".png"))
    print(f"bench_previews: {a.out}, {a.out.with_suffix('.png')}")


if __name__ == "__main__":
    main()
