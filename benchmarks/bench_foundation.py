"""Harness costs per Blender series: `import bpy`, the per-test reset, add-on register+unregister.

    python benchmarks/bench_foundation.py [--repeats N]      (or: ./ssmc bench foundation)

Runs each measurement in a fresh subprocess of each series' venv (.venv: bpy 5.3, .venv-lts:
bpy 4.5), side by side in one run, and writes benchmarks/results/bench_foundation.{json,png}
with the command that made them. These numbers size the test budget: every tests/blender and
tests/render test pays two resets.
"""
from __future__ import annotations

from benchlib import write_png, write_results  # results JSON with commit, command and machine (benchlib)
import argparse
import json
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
OUT = ROOT / "benchmarks" / "results"
VENVS = {"current (bpy 5.3)": ROOT / ".venv" / "bin" / "python",
         "lts (bpy 4.5)": ROOT / ".venv-lts" / "bin" / "python"}

PROBE = r'''
import json, sys, time
sys.path.insert(0, sys.argv[1]); sys.path.insert(0, sys.argv[1] + "/tests")
n = int(sys.argv[2])
t0 = time.perf_counter(); import bpy; t_import = time.perf_counter() - t0
from conftest import reset_blender
import ssmc_addon
reset_blender()
t = []
for _ in range(n):
    t0 = time.perf_counter(); reset_blender(); t.append(time.perf_counter() - t0)
r = []
for _ in range(n):
    t0 = time.perf_counter(); ssmc_addon.register(); ssmc_addon.unregister(); r.append(time.perf_counter() - t0)
print(json.dumps({"import_bpy_s": t_import, "reset_s": t, "register_unregister_s": r}))
'''


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=20, help="repetitions of each timed step (default 20)")
    args = ap.parse_args()
    results = {}
    for label, py in VENVS.items():
        if not py.exists():
            print(f"{label}: {py} missing, skipped (./ssmc venv both)", flush=True)
            continue
        print(f"{label}: measuring ({args.repeats} repeats) ...", flush=True)
        res = subprocess.run([str(py), "-c", PROBE, str(ROOT), str(args.repeats)], capture_output=True,
                             text=True, env=dict(os.environ, PYTHONNOUSERSITE="1"), timeout=600)
        if res.returncode != 0:
            print(res.stderr, file=sys.stderr)
            return 1
        d = json.loads(res.stdout.strip().splitlines()[-1])
        med = lambda xs: sorted(xs)[len(xs) // 2]  # noqa: E731
        results[label] = {"import_bpy_s": d["import_bpy_s"], "reset_median_s": med(d["reset_s"]),
                          "reset_s": d["reset_s"], "register_unregister_median_s": med(d["register_unregister_s"]),
                          "register_unregister_s": d["register_unregister_s"]}
        print(f"  import bpy {d['import_bpy_s']*1e3:7.0f} ms   reset (median) "
              f"{results[label]['reset_median_s']*1e3:6.1f} ms   register+unregister (median) "
              f"{results[label]['register_unregister_median_s']*1e3:6.2f} ms", flush=True)
    OUT.mkdir(parents=True, exist_ok=True)
    meta = {"command": "python benchmarks/bench_foundation.py --repeats %d" % args.repeats,
            "date_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
            "machine": platform.platform(), "cpus": os.cpu_count(),
            "note": "2 shared cores: other processes ran at the same time; medians reported"}
    write_results(OUT / "bench_foundation.json", {"meta": meta, "results": results})
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(6, 3))
    labels = list(results)
    keys = [("import_bpy_s", "import bpy"), ("reset_median_s", "reset (per call)"),
            ("register_unregister_median_s", "register+unregister")]
    for k, (key, name) in enumerate(keys):
        ax.bar([i + 0.27 * (k - 1) for i in range(len(labels))], [results[lb][key] * 1e3 for lb in labels],
               width=0.27, label=name)
    ax.set_xticks(range(len(labels)), labels)
    ax.set_ylabel("time (ms)")
    ax.set_yscale("log")
    ax.set_title("test-harness costs per Blender series")
    ax.legend(fontsize=8)
    fig.text(0.01, 0.01, meta["command"], fontsize=6)
    fig.tight_layout()
    write_png(OUT / "bench_foundation.png", fig)
    print(f"wrote {OUT / 'bench_foundation.json'} and {OUT / 'bench_foundation.png'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
