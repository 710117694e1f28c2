"""bench_fit_bands: how a fit scales with the number of bands (the reason for fitting.MAX_FIT_BANDS).

1. The covariance Jacobian (fitting._central_jac: per-band parameters differenced together, one
   pair of model calls per kind) against differencing one parameter at a time (the code before,
   written out below), side by side at the same optimum, alternating order, median of repeats.
2. One-start fits (fitting.fit, exact H, FitSettings(n_starts=1)) of synthetic data, 45
   geometries x N bands: wall time and the size of the library entry (the correlation matrix it
   carries grows as N^2; the entry limit is 4 MiB).

Writes benchmarks/results/bench_fit_bands.{json,png} with the command that made them.
Run: python benchmarks/bench_fit_bands.py [--repeats 3] [--bands 16,64,128,256] [--jac-bands 8,32,128]
"""
from __future__ import annotations

from benchlib import write_png, write_results  # results JSON with commit, command and machine (benchlib)
import argparse
import platform
import statistics
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
OUT = ROOT / "benchmarks" / "results"


def synthetic(nb):
    """45 geometries (i 20-60, e 0-70, psi 0-180 deg) x nb bands of a smooth soil (no noise)."""
    from ssmc_addon.core.physics.geometry import geometry_from_angles
    from ssmc_addon.core.physics.hapke import evaluate
    from ssmc_addon.core.fit.measurements import from_arrays
    from ssmc_addon.core.physics.params import HapkeParams
    wl = np.linspace(400, 2400, nb)
    I, E, P = np.meshgrid(np.linspace(20, 60, 3), np.linspace(0, 70, 5), np.linspace(0, 180, 3), indexing="ij")
    i, e, psi = I.ravel(), E.ravel(), P.ravel()
    w = 0.3 + 0.4 * (wl - wl.min()) / max(np.ptp(wl), 1.0)
    y = evaluate(HapkeParams(w=w, h=0.08, xi=-0.2), geometry_from_angles(i, e, psi), quantity="reff").total
    return from_arrays(i, e, psi, y, bands=tuple(f"{x:.1f}nm" for x in wl), wavelength_um=wl / 1000.0)


def one_at_a_time(fun, x, lo, hi):
    """The covariance Jacobian as it was computed before (one parameter per pair of model calls):
    the reference that tests/core/test_fit_covariance_jacobian.py checks the grouped one against."""
    sys.path.insert(0, str(ROOT / "tests" / "core"))
    from test_fit_covariance_jacobian import _one_at_a_time
    return _one_at_a_time(fun, x, lo, hi)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--bands", default="16,64,128,256")
    ap.add_argument("--jac-bands", default="8,32,128")
    args = ap.parse_args()
    from ssmc_addon.core.fit import fit_model, fit_report, fitting
    from ssmc_addon.core.materials.library import render_entry

    jac = {}
    for nb in (int(x) for x in args.jac_bands.split(",")):
        meas = synthetic(nb)
        s = fit_model.FitSettings(n_starts=1)
        y, _ = meas.reff()
        used = meas.mask.copy()
        model = fit_model._Model(meas.i_deg, meas.e_deg, meas.psi_deg, s)
        res = fitting._fit_once(meas, y, np.ones_like(y), used, model, s, False, None, 0.0, 1.0)
        x = res["x"]
        t = {"grouped": [], "one_at_a_time": []}
        same = None
        for rep in range(args.repeats):
            for name in (("grouped", "one_at_a_time") if rep % 2 == 0 else ("one_at_a_time", "grouped")):
                t0 = time.perf_counter()
                if name == "grouped":
                    Jg = fitting._central_jac(res["resid_full"], used, x, res["lo"], res["hi"], res["free"])
                else:
                    Jo = one_at_a_time(res["fun"], x, res["lo"], res["hi"])
                t[name].append(time.perf_counter() - t0)
            same = bool(np.array_equal(Jg, Jo))
        g, o = statistics.median(t["grouped"]), statistics.median(t["one_at_a_time"])
        jac[nb] = {"grouped_s": t["grouped"], "one_at_a_time_s": t["one_at_a_time"], "median_grouped_s": g,
                   "median_one_at_a_time_s": o, "ratio": o / g, "identical": same, "parameters": int(x.size)}
        print(f"covariance Jacobian, 45 x {nb:4d} bands ({x.size} parameters): grouped {g:7.3f} s, "
              f"one at a time {o:7.3f} s -> {o / g:5.1f}x, identical {same}", flush=True)

    fits = {}
    for nb in (int(x) for x in args.bands.split(",")):
        meas = synthetic(nb)
        t0 = time.perf_counter()
        r = fitting.fit(meas, fit_model.FitSettings(n_starts=1))
        wall = time.perf_counter() - t0
        _, text = render_entry(fit_report.library_entry(r, code=7000, name="bench"))
        fits[nb] = {"wall_s": wall, "entry_bytes": len(text.encode()), "ok": r.ok,
                    "model_calls": r.extra["model_calls"], "rmse": r.rmse}
        print(f"one-start fit, 45 x {nb:4d} bands: {wall:7.1f} s, entry {len(text.encode()) / 1e6:.2f} MB, "
              f"{r.extra['model_calls']} model calls, ok {r.ok}", flush=True)

    cmd = (f"python benchmarks/bench_fit_bands.py --repeats {args.repeats} --bands {args.bands} "
           f"--jac-bands {args.jac_bands}")
    meta = {"command": cmd, "python": sys.version.split()[0], "numpy": np.__version__,
            "platform": platform.platform(), "date_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
            "max_fit_bands": fitting.MAX_FIT_BANDS,
            "note": "wall times on a shared machine: compare the ratios of part 1 (side by side)"}
    OUT.mkdir(parents=True, exist_ok=True)
    write_results(OUT / "bench_fit_bands.json", {"meta": meta, "covariance_jacobian": jac, "fits": fits})

    import matplotlib
    matplotlib.use("Agg")
    from matplotlib.figure import Figure
    fig = Figure(figsize=(9, 4), layout="constrained")
    a1, a2 = fig.subplots(1, 2)
    nbs = sorted(jac)
    a1.plot(nbs, [jac[n]["median_one_at_a_time_s"] for n in nbs], "o-", label="one at a time (before)")
    a1.plot(nbs, [jac[n]["median_grouped_s"] for n in nbs], "s-", label="grouped (now)")
    a1.set(xlabel="bands", ylabel="covariance Jacobian, wall s (median)", xscale="log", yscale="log")
    a1.legend(fontsize=8)
    fb = sorted(fits)
    a2.plot(fb, [fits[n]["wall_s"] for n in fb], "o-", label="one-start fit, s")
    a2.set(xlabel="bands", ylabel="wall s", xscale="log", yscale="log")
    a3 = a2.twinx()
    a3.plot(fb, [fits[n]["entry_bytes"] / 1e6 for n in fb], "r^--", label="entry, MB")
    a3.axhline(4 * 1.048576, color="r", lw=0.5)
    a3.set_ylabel("library entry, MB (limit 4 MiB)", color="r")
    fig.text(0.01, 0.005, cmd, fontsize=6)
    write_png(OUT / "bench_fit_bands.png", fig)
    print(f"wrote {OUT / 'bench_fit_bands.json'} and {OUT / 'bench_fit_bands.png'}")


if __name__ == "__main__":
    main()
