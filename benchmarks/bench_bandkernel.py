"""Band arithmetic throughput: core.render.bandkernel against core.physics.hapke.evaluate, side by side, vs band count.

    python benchmarks/bench_bandkernel.py [--n 20000] [--bands 3 10 30 60 120 224] [--repeats 3]

The full model of one material (diffuse with opposition, hg1 phase function, Hapke 1984 roughness
theta_bar = 20 deg, Shepard specular with Smith masking, thermal at 300 K; exact H; quantity
radiance) at n random geometries (i, e in [0, 89] deg, psi in [0, 180] deg) for each band count:
- `hapke.evaluate` (today's path, the reference),
- `bandkernel.evaluate` (same arguments and outputs: four (n, nb) arrays),
- `bandkernel.band_radiance` (what the deferred render calls: per-sample normal / sun / view
  vectors, sun visibility, sky-view factor, sky term on; one (n, nb) radiance array), with one
  thread and with two (threads=2, chunks of 4096 samples).
Round-robin over the methods in each round (they share the machine's load); median and best of
`repeats` rounds, as sample-band evaluations per second of wall time, and per second of process
CPU time (all threads; on a machine shared with other jobs the wall-time rate of a single-threaded
method is its CPU-time rate divided by the load it competes with). Also at 224 bands: each H method and the
smooth (theta_bar 0) case.
Mixed materials (`mixed_224`, also alone with --mixed-only): what the deferred render of a land-cover
map feeds band_radiance: 4 materials (2 smooth, 2 rough) in patches with 20% of the pixels mixed,
4 samples per pixel averaged, 224 bands, sun visibility and sky term: the per-material path (each
material's rows gathered, evaluated, scattered, then the pixel mean) against the stacked path
(`bandkernel._stacked_rows`: one gather per step from the materials' stacked tables, pixel mean per
block) at block sizes of 16384 and 65536 elements, with one thread and with two; the outputs are
checked equal bit for bit. Writes benchmarks/results/bench_bandkernel.{json,png} with the command
(--mixed-only: bench_bandkernel_mixed.json).
"""
from __future__ import annotations

from benchlib import median as _median, pyplot, write_png, write_results  # results JSON with commit, command and machine (benchlib)
import argparse
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from ssmc_addon.core.render import bandkernel  # noqa: E402
from ssmc_addon.core.physics import hapke  # noqa: E402
from ssmc_addon.core.physics.geometry import angles_to_vectors, geometry_from_angles  # noqa: E402
from ssmc_addon.core.physics.illumination import BandIllumination  # noqa: E402
from ssmc_addon.core.physics.params import HapkeParams  # noqa: E402
from ssmc_addon.core.physics.spectral import BandSet  # noqa: E402

OUT = ROOT / "benchmarks" / "results"


def timed(fns, reps):
    """Round-robin timing: wall seconds and process CPU seconds (all threads) per call."""
    times = {k: [] for k in fns}
    cpu = {k: [] for k in fns}
    for _ in range(reps):
        for k, f in fns.items():
            c0, t0 = time.process_time(), time.perf_counter()
            f()
            times[k].append(time.perf_counter() - t0)
            cpu[k].append(time.process_time() - c0)
    return times, cpu


def _meta(cmd):
    return {"command": cmd, "date_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
            "machine": platform.platform(), "cpus": os.cpu_count(), "python": platform.python_version(),
            "numpy": np.__version__, "load_average": list(os.getloadavg()),
            "note": "2 CPU cores shared with other processes during the run: medians of round-robin rounds"}


def mixed_materials(reps, nb=224, width=256, rows=36, k=4):
    """The mixed-material comparison of the module doc: {method: {median_s, best_s, cpu_s,
    evals_per_s}} plus the checks; printed."""
    rng = np.random.default_rng(5)
    npx = width * rows
    # land-cover patches of 16 x 16 pixels, 20% of the pixels with one sample of another material
    patch = rng.integers(0, 4, size=(rows // 16 + 1, width // 16 + 1))
    px_code = np.repeat(np.repeat(patch, 16, axis=0), 16, axis=1)[:rows, :width].reshape(-1)
    codes = np.repeat(px_code, k)
    mixed = rng.random(npx) < 0.2
    codes[np.nonzero(mixed)[0] * k] = rng.integers(0, 4, int(mixed.sum()))
    n = codes.size
    normal = rng.normal(size=(n, 3)) * [0.3, 0.3, 1.0]
    normal[:, 2] = np.abs(normal[:, 2]) + 0.2
    to_sun = np.array([0.35, -0.25, 0.9])
    to_view = np.broadcast_to([0.0, 0.0, 1.0], (n, 3))
    vis = (rng.random(n) > 0.1).astype(float)
    svf = rng.uniform(0.6, 1.0, n)
    wl = np.linspace(0.412, 2.438, nb)
    bands = BandSet.gaussian(wl, np.full(nb, 0.01))
    il = BandIllumination(direct=rng.uniform(200, 1800, nb), sky=rng.uniform(10, 200, nb), source="bench")
    mats = {c: HapkeParams(w=rng.uniform(0.05, 0.95, nb), h=0.05 + 0.01 * c, xi=-0.2 + 0.1 * c,
                           theta_bar_deg=(0.0, 0.0, 15.0, 25.0)[c]) for c in range(4)}
    tables = {c: bandkernel.sky_table(p) for c, p in mats.items()}
    out = np.empty((npx, nb))

    def run(stacked, block, threads):
        def f():
            keep_s, keep_b = bandkernel._stackable, bandkernel.STACK_BLOCK_ELEMENTS
            if not stacked:
                bandkernel._stackable = lambda mat: False
            bandkernel.STACK_BLOCK_ELEMENTS = block
            try:
                return bandkernel.band_radiance(mats, codes, normal, to_sun, to_view, vis, svf, bands, il,
                                                samples_per_pixel=k, sky_tables=tables,
                                                blocking=bandkernel.Blocking(threads=threads), out=out)
            finally:
                bandkernel._stackable, bandkernel.STACK_BLOCK_ELEMENTS = keep_s, keep_b
        return f

    fns = {"per material": run(False, 65536, 1), "per material, 2 threads": run(False, 65536, 2),
           "stacked, block 16384": run(True, 16384, 1), "stacked, block 65536": run(True, 65536, 1),
           "stacked, block 65536, 2 threads": run(True, 65536, 2)}
    ref = None
    for name, f in fns.items():            # warm caches; every method gives the same bits
        got = f().copy()
        ref = got if ref is None else ref
        assert np.array_equal(got, ref), name
    times, cpu = timed(fns, reps)
    res = {"samples": n, "pixels": npx, "bands": nb, "samples_per_pixel": k, "bit_identical": True,
           "mixed_pixels": float(np.mean(np.any(codes.reshape(-1, k) != codes.reshape(-1, k)[:, :1], axis=1)))}
    base = _median(times["per material"])
    for name, ts in times.items():
        res[name] = {"median_s": _median(ts), "best_s": min(ts), "cpu_s": _median(cpu[name]),
                     "evals_per_s": n * nb / _median(ts), "speedup_vs_per_material": base / _median(ts)}
        print(f"mixed materials, 224 bands, {n:,} samples: {name:32s} {_median(ts):.3f} s median "
              f"(best {min(ts):.3f}, CPU {_median(cpu[name]):.3f} s), {n * nb / _median(ts) / 1e6:5.1f} M/s, "
              f"{base / _median(ts):.2f}x per material", flush=True)
    return res


def material(nb, rng, theta_bar=20.0):
    return HapkeParams(w=rng.uniform(0.05, 0.95, nb), h=0.05, xi=-0.2, theta_bar_deg=theta_bar, s=5.0, n=1.5,
                       temperature_k=300.0)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=20000, help="samples (geometries), default 20000")
    ap.add_argument("--bands", type=int, nargs="+", default=[3, 10, 30, 60, 120, 224])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--mixed-only", action="store_true", help="only the mixed-material comparison")
    args = ap.parse_args()
    n, reps = args.n, args.repeats
    if args.mixed_only:
        res = mixed_materials(reps)
        cmd = f"python benchmarks/bench_bandkernel.py --mixed-only --repeats {reps}"
        OUT.mkdir(parents=True, exist_ok=True)
        write_results(OUT / "bench_bandkernel_mixed.json", {"meta": _meta(cmd), "mixed_224": res})
        print(f"wrote {OUT / 'bench_bandkernel_mixed.json'}")
        return 0
    rng = np.random.default_rng(0)
    i, e, psi = rng.uniform(0, 89, n), rng.uniform(0, 89, n), rng.uniform(0, 180, n)
    g = geometry_from_angles(i, e, psi)
    # the same geometries as vectors (normal +Z) for band_radiance
    to_sun, to_view = angles_to_vectors(i, e, psi)
    normal = np.broadcast_to([0.0, 0.0, 1.0], (n, 3))
    vis = rng.uniform(0, 1, n)
    svf = rng.uniform(0.5, 1, n)
    codes = np.ones(n, dtype=np.int64)

    def setup(nb, theta_bar=20.0):
        p = material(nb, rng, theta_bar)
        wl = np.linspace(0.412, 2.438, nb)
        bands = BandSet.gaussian(wl, np.full(nb, 0.01))
        il = BandIllumination(direct=rng.uniform(200, 1800, nb), sky=rng.uniform(10, 200, nb), source="bench")
        kw = dict(quantity="radiance", irradiance=il.direct, wavelength_um=wl)
        return p, bands, il, kw

    def methods(p, bands, il, kw, hf="exact"):
        return {
            "hapke.evaluate": lambda: hapke.evaluate(p, g, h_function=hf, **kw),
            "bandkernel.evaluate": lambda: bandkernel.evaluate(p, g, h_function=hf, **kw),
            "bandkernel.band_radiance": lambda: bandkernel.band_radiance(
                {1: p}, codes, normal, to_sun, to_view, vis, svf, bands, il, h_function=hf),
            "bandkernel.band_radiance, 2 threads": lambda: bandkernel.band_radiance(
                {1: p}, codes, normal, to_sun, to_view, vis, svf, bands, il, h_function=hf,
                blocking=bandkernel.Blocking(chunk_samples=4096, threads=2)),
        }

    results = {"by_bands": {}, "at_224": {}}
    for nb in args.bands:
        p, bands, il, kw = setup(nb)
        fns = methods(p, bands, il, kw)
        t0 = time.perf_counter()
        bandkernel.sky_table(p)                 # once per material (cached), reported separately
        t_sky = time.perf_counter() - t0
        for f in fns.values():                  # warm caches (H columns, tables)
            f()
        times, cpu = timed(fns, reps)
        row = {"sky_table_s": t_sky}
        for k, ts in times.items():
            med, best, cmed = _median(ts), min(ts), _median(cpu[k])
            row[k] = {"times_s": ts, "cpu_s": cpu[k], "median_s": med, "evals_per_s": n * nb / med,
                      "evals_per_s_best": n * nb / best, "evals_per_cpu_s": n * nb / cmed}
        row["speedup_evaluate"] = row["hapke.evaluate"]["median_s"] / row["bandkernel.evaluate"]["median_s"]
        row["speedup_band_radiance"] = row["hapke.evaluate"]["median_s"] / row["bandkernel.band_radiance"]["median_s"]
        results["by_bands"][nb] = row
        print(f"{nb:4d} bands: " + "  ".join(f"{k} {row[k]['evals_per_s'] / 1e6:5.1f} M/s "
                                             f"({row[k]['evals_per_cpu_s'] / 1e6:.1f} per CPU-s)" for k in fns)
              + f"  (sky table {t_sky:.2f} s)", flush=True)

    nb = 224
    for label, hf, tb in [("exact, smooth", "exact", 0.0), ("hapke2002, rough", "hapke2002", 20.0),
                          ("hapke1981, rough", "hapke1981", 20.0)]:
        p, bands, il, kw = setup(nb, tb)
        fns = methods(p, bands, il, kw, hf)
        bandkernel.sky_table(p, hf)
        for f in fns.values():
            f()
        times, cpu = timed(fns, reps)
        row = {k: {"median_s": _median(ts), "evals_per_s": n * nb / _median(ts),
                   "evals_per_cpu_s": n * nb / _median(cpu[k])} for k, ts in times.items()}
        results["at_224"][label] = row
        print(f"224 bands, {label:18s}: " + "  ".join(f"{k} {row[k]['evals_per_s'] / 1e6:6.1f} M/s" for k in fns),
              flush=True)

    results["mixed_224"] = mixed_materials(reps)
    cmd = f"python benchmarks/bench_bandkernel.py --n {n} --bands {' '.join(map(str, args.bands))} --repeats {reps}"
    meta = _meta(cmd)
    meta.update({"n_samples": n,
                 "model": "diffuse + opposition + hg1 + roughness 20 deg + Shepard specular (Smith) + thermal 300 K, "
                          "exact H, radiance, float64; band_radiance also sun visibility, sky term with V_d"})
    OUT.mkdir(parents=True, exist_ok=True)
    write_results(OUT / "bench_bandkernel.json", {"meta": meta, "results": results})

    plt = pyplot()
    fig, ax = plt.subplots(figsize=(7, 3.6))
    xs = list(results["by_bands"])
    for k, style in (("hapke.evaluate", "o-"), ("bandkernel.evaluate", "s-"), ("bandkernel.band_radiance", "^-"),
                     ("bandkernel.band_radiance, 2 threads", "v--")):
        ax.plot(xs, [results["by_bands"][b][k]["evals_per_s"] / 1e6 for b in xs], style, label=k)
    ax.axhline(20, color="grey", lw=0.8, ls="--")
    ax.text(xs[0], 20.5, "target 20 M/s", fontsize=7, color="grey")
    ax.set_xscale("log")
    ax.set_xticks(xs, [str(b) for b in xs])
    ax.set_xlabel("bands")
    ax.set_ylabel("M sample-band evaluations / s (wall)")
    ax.set_title(f"full model, exact H, {n:,} samples (median of {reps}, 2 shared cores)", fontsize=9)
    ax.legend(fontsize=8)
    fig.text(0.01, 0.01, cmd, fontsize=6)
    fig.tight_layout()
    write_png(OUT / "bench_bandkernel.png", fig)
    print(f"wrote {OUT / 'bench_bandkernel.json'} and {OUT / 'bench_bandkernel.png'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
