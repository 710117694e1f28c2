"""bench_fit: time of a full fit (8 Latin-hypercube starts, best kept, uncertainties and diagnostics)
for 39 geometries x 8 bands (the real goniometer file) and 1000 geometries x 8 bands (synthetic),
per H-function, with and without fitted roughness; and, side by side in one run (alternating
order, median of repeats): the grouped finite-difference Jacobian against scipy's dense
'2-point', and the trust-region solver 'auto' (LSMR above 2000 residuals) against 'exact' (SVD).

Writes benchmarks/results/bench_fit.{json,png} with the command that made them.
Run: python benchmarks/bench_fit.py [--repeats N] [--quick]

`--recommended` (issue #15 item 1): the fit docs/fitting.md recommends for the goniometer files
(theta-bar, azimuth offset, outliers dropped, exact H, 8 starts) of both shared samples, side by
side in one run with alternating order: the Lambertian fit of the same file (the baseline), the fit
with the forward model `fit_model._Model` (cached bandkernel factors, exact H at the used table
nodes) and its Jacobian (b0, h, xi columns in closed form), the same fit with the previous
commit's all-differenced Jacobian (`jacobian="grouped_fd"`), and that with main's forward model
(`core.physics.hapke.evaluate` per call, patched in);
wall and CPU seconds, medians (and minima: the least disturbed run on a shared machine) of the
repeats, and the ratios of the medians. The exact-H table and scipy are
loaded before timing (a one-time cost per process, reported separately).
`--previous REV` adds the same fit with the code of git commit REV (its `ssmc_addon`, from `git
archive`, imported under another name), side by side in the same run.
Writes benchmarks/results/bench_fit_recommended.{json,png}.
"""
from __future__ import annotations

from benchlib import write_png, write_results  # results JSON with commit, command and machine (benchlib)
import argparse
import dataclasses
import platform
import statistics
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
OUT = ROOT / "benchmarks" / "results"
GONIO = ROOT.parent / "shared" / "data" / "gonio" / "BC03-01_run1_dry_i40_extract.csv"


def synthetic(n, nb=8, seed=7):
    from ssmc_addon.core.physics.geometry import geometry_from_angles
    from ssmc_addon.core.physics.hapke import evaluate
    from ssmc_addon.core.fit.measurements import from_arrays
    from ssmc_addon.core.physics.params import HapkeParams
    rng = np.random.default_rng(seed)
    i, e, psi = rng.uniform(0, 75, n), rng.uniform(0, 80, n), rng.uniform(0, 180, n)
    p = HapkeParams(w=np.linspace(0.3, 0.9, nb), b0=[0.8] * nb, h=0.08, xi=-0.2, theta_bar_deg=12.0)
    y = evaluate(p, geometry_from_angles(i, e, psi), quantity="reff").total
    sig = 0.01 * y
    return from_arrays(i, e, psi, y + sig * rng.standard_normal(y.shape), sigma=sig,
                       bands=tuple(f"{int(x)}nm" for x in np.linspace(450, 2200, nb)))


def _save_json_new_figure(stem, meta, results, figsize):
    """Write results/<stem>.json; return a new (figure, axes) for results/<stem>.png."""
    OUT.mkdir(parents=True, exist_ok=True)
    write_results(OUT / f"{stem}.json", {"meta": meta, "results": results})
    import matplotlib
    matplotlib.use("Agg")
    from matplotlib.figure import Figure
    fig = Figure(figsize=figsize, layout="constrained")
    return fig, fig.subplots()


def _hapke_evaluate_reff(self, d):
    """main's forward model: core.physics.hapke.evaluate per call (no factor caching, full exact-H columns)."""
    from ssmc_addon.core.physics import hapke
    self.n_calls += 1
    terms = hapke.evaluate(self.hapke_params(d), self.geom(d.get("psi_offset_deg", 0.0)),
                           h_function=self.settings.h_function, quantity="reff")
    return np.asarray(terms.total, float)


def _previous_package(rev):
    """The package `ssmc_addon` of commit `rev` (git archive), imported under another name so that
    it runs side by side with this checkout's in one process; returns (fitting, read_measurements)."""
    import importlib
    import subprocess
    import tarfile
    import tempfile
    sha = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "--short", rev], check=True,
                         capture_output=True, text=True).stdout.strip()
    tmp = Path(tempfile.mkdtemp(prefix="bench_fit_prev_"))
    tar = tmp / "prev.tar"
    subprocess.run(["git", "-C", str(ROOT), "archive", "-o", str(tar), sha, "ssmc_addon"], check=True)
    with tarfile.open(tar) as t:
        t.extractall(tmp, filter="data")
    name = f"ssmc_prev_{sha}"
    (tmp / "ssmc_addon").rename(tmp / name)
    sys.path.insert(0, str(tmp))
    fitting = importlib.import_module(f"{name}.core.fit.fitting")
    meas = importlib.import_module(f"{name}.core.fit.measurements")
    importlib.import_module(f"{name}.core.physics.hfunc")._exact_table()
    return sha, fitting, meas.read_measurements


def recommended(reps, previous=None):
    from ssmc_addon.core.fit import fit_model, fitting
    from ssmc_addon.core.physics import hfunc
    from ssmc_addon.core.fit.measurements import read_measurements
    t0, c0 = time.perf_counter(), time.process_time()
    hfunc._exact_table()
    import scipy.optimize  # noqa: F401  (first import: ~1-2 s)
    once = {"wall_s": time.perf_counter() - t0, "cpu_s": time.process_time() - c0}
    print(f"one-time: exact-H table + scipy import {once['wall_s']:.2f} s wall, {once['cpu_s']:.2f} s CPU",
          flush=True)
    settings = fit_model.FitSettings(fit_theta_bar=True, azimuth_offset=True, outliers="drop", n_starts=8)
    # the previous commit's (a5e74d9) Jacobian: every column by grouped forward differences of the
    # model (b0, h, xi too); main's model is timed with it as well (every column a model call)
    fd = dataclasses.replace(settings, jacobian="grouped_fd")
    fast = fit_model._Model.reff
    runs = {"lambertian": lambda m: fitting.lambertian_fit(m),
            "fit": lambda m: fitting.fit(m, settings),
            "fit, differenced jac": lambda m: fitting.fit(m, fd),
            "fit, main's model": None}
    prev = None
    if previous:
        sha, pfit, pread = _previous_package(previous)
        psettings = pfit.FitSettings(fit_theta_bar=True, azimuth_offset=True, outliers="drop", n_starts=8)
        prev = f"fit, previous commit {sha}"
        pmeas = {}                                           # id(meas) -> the previous code's reading
        runs[prev] = lambda m: pfit.fit(pmeas[id(m)], psettings)
    out = {}
    for name in ("BC03-01_run1_dry_i40_extract.csv", "sp2_run1_dry_i40_extract.csv"):
        meas = read_measurements(GONIO.parent / name)
        if prev:
            pmeas[id(meas)] = pread(GONIO.parent / name)     # the previous code's own reader
        wall = {k: [] for k in runs}
        cpu = {k: [] for k in runs}
        info = {}
        for rep in range(reps):
            order = list(runs) if rep % 2 == 0 else list(reversed(runs))
            for k in order:
                fit_model._Model.reff = _hapke_evaluate_reff if k == "fit, main's model" else fast
                try:
                    t0, c0 = time.perf_counter(), time.process_time()
                    r = runs["fit, differenced jac"](meas) if k == "fit, main's model" else runs[k](meas)
                    wall[k].append(time.perf_counter() - t0)
                    cpu[k].append(time.process_time() - c0)
                finally:
                    fit_model._Model.reff = fast
                if k != "lambertian":
                    info[k] = {"model_calls": r.extra["model_calls"], "rmse": r.rmse,
                               "values": r.values.tolist()}
        R = {k: {"wall_median_s": statistics.median(wall[k]), "cpu_median_s": statistics.median(cpu[k]),
                 "wall_min_s": min(wall[k]), "cpu_min_s": min(cpu[k]),
                 "wall_all_s": wall[k], "cpu_all_s": cpu[k], **info.get(k, {})} for k in runs}
        lam_w, lam_c = R["lambertian"]["wall_median_s"], R["lambertian"]["cpu_median_s"]
        R["ratios"] = {
            "fit_over_lambertian_wall": R["fit"]["wall_median_s"] / lam_w,
            "fit_over_lambertian_cpu": R["fit"]["cpu_median_s"] / lam_c,
            "differenced_jac_over_fit_wall": R["fit, differenced jac"]["wall_median_s"] / R["fit"]["wall_median_s"],
            "differenced_jac_over_fit_cpu": R["fit, differenced jac"]["cpu_median_s"] / R["fit"]["cpu_median_s"],
            "main_model_over_fit_wall": R["fit, main's model"]["wall_median_s"] / R["fit"]["wall_median_s"],
            "main_model_over_fit_cpu": R["fit, main's model"]["cpu_median_s"] / R["fit"]["cpu_median_s"],
            "max_rel_value_difference": float(np.max(np.abs(np.array(info["fit"]["values"]) - np.array(
                info["fit, main's model"]["values"])) / np.maximum(np.abs(info["fit"]["values"]), 1e-9))),
            **({"previous_commit_over_fit_wall": R[prev]["wall_median_s"] / R["fit"]["wall_median_s"],
                "previous_commit_over_fit_cpu": R[prev]["cpu_median_s"] / R["fit"]["cpu_median_s"],
                "max_rel_value_difference_vs_previous_commit": float(np.max(np.abs(np.array(
                    info["fit"]["values"]) - np.array(info[prev]["values"])) / np.maximum(np.abs(
                    info["fit"]["values"]), 1e-9)))} if prev else {}),
            "max_rel_value_difference_vs_differenced_jac": float(np.max(np.abs(np.array(info["fit"]["values"])
                - np.array(info["fit, differenced jac"]["values"])) / np.maximum(np.abs(info["fit"]["values"]), 1e-9)))}
        out[name] = R
        for k in runs:
            print(f"{name[:8]:8s} {k:30s} wall {R[k]['wall_median_s']:8.4f} s  cpu {R[k]['cpu_median_s']:8.4f} s"
                  f"  (min wall {R[k]['wall_min_s']:.4f} s, cpu {R[k]['cpu_min_s']:.4f} s)"
                  + (f"  ({R[k]['model_calls']} model calls)" if k != "lambertian" else ""), flush=True)
        print(f"{name[:8]:8s} ratios: " + ", ".join(f"{k} {v:.4g}" for k, v in R["ratios"].items()), flush=True)
    return once, out


def main_recommended(reps, previous=None):
    once, out = recommended(reps, previous)
    import os
    cmd = f"python benchmarks/bench_fit.py --recommended --repeats {reps}" + (
        f" --previous {previous}" if previous else "")
    meta = {"command": cmd, "repeats": reps, "python": sys.version.split()[0], "numpy": np.__version__,
            "platform": platform.platform(), "cpu_count": os.cpu_count(),
            "load_average_at_end": list(os.getloadavg()),
            "date_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
            "one_time_s": once,
            "note": "shared machine: compare ratios within one run; CPU seconds are the less "
                    "load-dependent number"}
    fig, ax = _save_json_new_figure("bench_fit_recommended", meta, out, (8, 4.5))
    keys = [k for k in next(iter(out.values())) if k != "ratios"]
    width = 0.38
    for j, name in enumerate(out):
        for q, (metric, hatch) in enumerate((("wall_median_s", ""), ("cpu_median_s", "//"))):
            vals = [out[name][k][metric] for k in keys]
            x = [i * 2.2 + j * 0.9 + q * width for i in range(len(keys))]
            bars = ax.bar(x, vals, width, hatch=hatch, label=f"{name[:7]} {metric.split('_')[0]}")
            ax.bar_label(bars, fmt="%.3g", fontsize=6)
    ax.set_xticks([i * 2.2 + 0.65 for i in range(len(keys))], [k.replace(", ", ",\n") for k in keys], fontsize=7)
    ax.set_yscale("log")
    ax.set_ylabel("seconds (median)")
    ax.set_title("recommended gonio fit (39 x 8, exact H, theta-bar, azimuth offset, 8 starts)")
    ax.legend(fontsize=7)
    fig.text(0.01, 0.005, cmd, fontsize=6)
    write_png(OUT / "bench_fit_recommended.png", fig)
    print(f"wrote {OUT / 'bench_fit_recommended.json'} and {OUT / 'bench_fit_recommended.png'}")


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--quick", action="store_true", help="1 repeat, fewer configurations")
    ap.add_argument("--recommended", action="store_true",
                    help="only the recommended gonio fit against the Lambertian fit and main's model")
    ap.add_argument("--previous", metavar="REV", default=None,
                    help="with --recommended: also time the fit of git commit REV's code, side by side")
    args = ap.parse_args()
    if args.recommended:
        return main_recommended(args.repeats, args.previous)
    from ssmc_addon.core.fit import fitting
    from ssmc_addon.core.fit import fit_model as fit_model_mod
    from ssmc_addon.core.fit.measurements import read_measurements

    reps = 1 if args.quick else args.repeats
    datasets = {"39x8 (gonio BC03-01)": read_measurements(GONIO), "1000x8 (synthetic)": synthetic(1000)}
    configs = {
        "exact": dict(h_function="exact"),
        "exact, SVD solver": dict(h_function="exact", tr_solver="exact"),
        "exact, dense jac": dict(h_function="exact", jacobian="2-point"),
        "hapke2002": dict(h_function="hapke2002"),
        "hapke2002, dense jac": dict(h_function="hapke2002", jacobian="2-point"),
        "exact + theta-bar": dict(h_function="exact", fit_theta_bar=True),
    }
    if args.quick:
        configs.pop("exact + theta-bar")
    results = {}
    for dname, meas in datasets.items():
        times = {c: [] for c in configs}
        cpu = {}
        info = {}
        for rep in range(reps):
            order = list(configs) if rep % 2 == 0 else list(reversed(configs))
            for c in order:
                s = fit_model_mod.FitSettings(n_starts=8, **configs[c])
                t0, c0 = time.perf_counter(), time.process_time()
                r = fitting.fit(meas, s)
                times[c].append(time.perf_counter() - t0)
                cpu.setdefault(c, []).append(time.process_time() - c0)
                info[c] = {"model_calls": r.extra["model_calls"], "rmse": r.rmse,
                           "nfev_total": int(sum(st["nfev"] for st in r.starts)), "ok": r.ok}
        results[dname] = {}
        for c in configs:
            med = statistics.median(times[c])
            cmed = statistics.median(cpu[c])
            results[dname][c] = {"median_s": med, "all_s": times[c], "cpu_median_s": cmed,
                                 "cpu_all_s": cpu[c], **info[c]}
            print(f"{dname:22s} {c:22s} wall {med:7.3f} s  cpu {cmed:7.3f} s  "
                  f"({info[c]['model_calls']:5d} model calls, RMSE {info[c]['rmse']:.4g})", flush=True)
        R = results[dname]
        ratios = {"dense_jac_over_grouped_exactH": R["exact, dense jac"]["median_s"] / R["exact"]["median_s"],
                  "dense_jac_over_grouped_2002H": R["hapke2002, dense jac"]["median_s"] / R["hapke2002"]["median_s"],
                  "svd_over_auto_solver": R["exact, SVD solver"]["median_s"] / R["exact"]["median_s"]}
        results[dname]["ratios_wall"] = ratios
        for k, v in ratios.items():
            print(f"{dname:22s} {k}: {v:.2f}x", flush=True)
    cmd = "python benchmarks/bench_fit.py" + (" --quick" if args.quick else f" --repeats {reps}")
    meta = {"command": cmd, "repeats": reps, "n_starts": 8, "python": sys.version.split()[0],
            "numpy": np.__version__, "platform": platform.platform(), "machine": platform.machine(),
            "date_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
            "note": "wall time of fitting.fit (all starts + covariance + diagnostics); the machine is "
                    "shared, so compare ratios within one run"}
    fig, ax = _save_json_new_figure("bench_fit", meta, results, (9, 4.5))
    names = list(configs)
    width = 0.8 / len(datasets)
    for k, dname in enumerate(datasets):
        vals = [results[dname][c]["median_s"] for c in names]
        bars = ax.bar([j + k * width for j in range(len(names))], vals, width, label=dname)
        ax.bar_label(bars, fmt="%.2f s", fontsize=7)
    ax.set_xticks([j + width * (len(datasets) - 1) / 2 for j in range(len(names))], names, fontsize=8)
    ax.set_ylabel("fit time, 8 starts (wall s, median)")
    ax.set_yscale("log")
    ax.set_title("SSMC fit time (geometries x bands)")
    ax.legend()
    fig.text(0.01, 0.005, cmd, fontsize=6)
    write_png(OUT / "bench_fit.png", fig)
    print(f"wrote {OUT / 'bench_fit.json'} and {OUT / 'bench_fit.png'}")


if __name__ == "__main__":
    main()
