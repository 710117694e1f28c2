"""Library costs and one accuracy question: load time, inversion throughput, band-averaging error.

    python benchmarks/bench_library.py [--repeats N]      (or: ./ssmc bench library)

1. `load_library()` of the bundled library (parse + validate + core.physics.params check of every entry).
2. `invert_w` throughput (vectorised bisection in gamma, exact H) for 1e2..1e5 reflectances.
3. Band averaging of w is not energy averaging: `Entry.params(bands)` averages w(lambda) over
   each band's response; the alternative averages the albedo r_h(lambda) and inverts it. This
   prints, per bundled spectral entry, the largest |w_avg - invert(avg r_h)| over the 'multispectral'
   sensor preset (core.sensing.sensor), i.e. how much the choice matters (docs/library.md).
Writes benchmarks/results/bench_library.{json,png} with the command that made them.
"""
from __future__ import annotations

from benchlib import write_png, write_results  # results JSON with commit, command and machine (benchlib)
import argparse
import platform
import sys
import time
from datetime import datetime, timezone
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
OUT = ROOT / "benchmarks" / "results"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args()
    from ssmc_addon.core.physics import hfunc
    from ssmc_addon.core.materials.library import MU0_LAB_DEFAULT, invert_w, load_library, r_h
    from ssmc_addon.core.sensing.sensor import preset_specs, to_bandset
    from ssmc_addon.core.physics.spectral import resample

    hfunc.H(0.5, 0.5, "exact")  # build the exact-H table outside the timings
    t = []
    for _ in range(args.repeats):
        t0 = time.perf_counter()
        lib = load_library(env=False)
        t.append(time.perf_counter() - t0)
    load_med = float(np.median(t))
    print(f"load_library (bundled, {len(lib)} entries): median {load_med * 1e3:.1f} ms of {args.repeats}")

    inv = {}
    rng = np.random.default_rng(0)
    for n in (100, 1000, 10000, 100000):
        r = rng.uniform(0, 1, n)
        ts = []
        for _ in range(args.repeats):
            t0 = time.perf_counter()
            invert_w(r, MU0_LAB_DEFAULT)
            ts.append(time.perf_counter() - t0)
        inv[n] = float(np.median(ts))
        print(f"invert_w n={n:>6}: median {inv[n] * 1e3:8.2f} ms  ({n / inv[n]:,.0f} values/s)")

    bands = to_bandset(preset_specs("multispectral"))
    diffs = {}
    for e in lib:
        if e.w_kind != "spectral":
            continue
        wl, w = e.wavelengths_um, np.array(e.raw_params["w"]["value"])
        w_avg = resample(wl, w, bands)
        w_alb = invert_w(np.clip(resample(wl, r_h(w, MU0_LAB_DEFAULT), bands), 0, 1), MU0_LAB_DEFAULT)
        d = np.abs(w_avg - w_alb)
        diffs[f"{e.code} {e.name}"] = {"max_abs_dw": float(d.max()), "band": bands[int(d.argmax())].name}
        print(f"  {e.code:>3} {e.name:<28} max |w_avg - w(avg r_h)| = {d.max():.5f} ({bands[int(d.argmax())].name})")

    OUT.mkdir(parents=True, exist_ok=True)
    meta = {"command": "python benchmarks/bench_library.py --repeats %d" % args.repeats,
            "date_utc": datetime.now(timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ"),
            "machine": platform.platform(), "python": platform.python_version(),
            "note": "2 shared CPU cores with other processes running; medians reported"}
    res = {"meta": meta, "load_library_median_s": load_med, "load_library_entries": len(lib),
           "invert_w_median_s": {str(k): v for k, v in inv.items()},
           "band_average_vs_albedo_average": diffs}
    write_results(OUT / "bench_library.json", res)
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(1, 2, figsize=(11, 4))
    ns = sorted(inv)
    ax[0].loglog(ns, [n / inv[n] for n in ns], "o-")
    ax[0].set_xlabel("reflectances per call")
    ax[0].set_ylabel("invert_w throughput (values/s)")
    ax[0].set_title("exact w <- r_h inversion")
    names = list(diffs)
    ax[1].barh(names, [diffs[n]["max_abs_dw"] for n in names])
    ax[1].set_xlabel("max |w band-avg - w(band-avg r_h)| (multispectral preset)")
    ax[1].tick_params(axis="y", labelsize=7)
    fig.suptitle(meta["command"], fontsize=8)
    fig.tight_layout()
    write_png(OUT / "bench_library.png", fig, dpi=100)
    print(f"wrote {OUT / 'bench_library.json'} and .png")
    return 0


if __name__ == "__main__":
    sys.exit(main())
