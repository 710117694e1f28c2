"""The render speed-ups docs/render.md states, each as a ratio measured side by side in one run.

    python benchmarks/bench_render_speedups.py [--quick] [--repeat 3] [--name bench_render_speedups]

No Blender: everything here is the core's part of a deferred render, on a synthetic scene of the
demo's kind (a hill with ridges, core.render.failuremaps.synthetic_hill, its facet normals as the point
samples' normals; the demo's 4 materials (codes 3, 4, 6, 11) in patches; sun 40 deg from the
zenith, nadir view; sky view 0.8; 2 x 2 point samples per pixel; 224 bands of the hyperspectral
preset). Image: 256 x 272 px (the demo's size), --quick 96 x 102 px. Claims measured (old way
against new way, the two interleaved in each round, best of --repeat rounds, wall seconds; process
CPU seconds recorded too):

- `float32`: core.render.deferred.shade with precision "float64" against "float32" (1 thread), the sky
  tables built before the clock starts; also the largest difference relative to a pixel's largest
  band (docs/render.md's stated bound: 2e-6).
- `exact_rows`: the exact-H rows of the 224 albedos one column at a time (hfunc.exact_rows([g])
  per band, what each band paid before) against hfunc.exact_rows of all at once; equal bit for bit.
- `sky_table`: r_hd(mu) of each smooth material (theta_bar 0; the demo's 4 are) at the sky table's
  65 nodes with the deferred render's 32 x 32 rule: the direction-by-direction sum that remains in
  the code (hapke.hemispherical_directional_r, the shaders' path) against the factorised sum of
  core.render.bandkernel._hemi_r_hd; the largest relative difference. (The unfactorised bandkernel sum
  that docs/render.md's earlier "2.0 -> 0.4 s" compared with is no longer in the code, so this
  ratio also holds the kernel's own speed-up over core.physics.hapke.)
- `exr_piz_vs_zip`: core.files.outputs.write_exr of the 224 radiance channels, ZIP against PIZ (1 thread).
- `exr_threads`: PIZ written in the calling thread against OpenEXR's pool of 2 threads.
- `band_major`: the (ny, nx, 224) float64 radiance to 224 contiguous float32 planes, one whole-array
  cast-and-transpose against core.files.outputs._band_major (a few image rows at a time); equal bit for bit.

Ratio = new / old (below 1: the new way is faster). The machine is shared: only the ratios mean
anything, and only of a run whose load is recorded (provenance). Writes
benchmarks/results/NAME.{json,png} with the commit and the command (benchlib.write_results).
"""
from __future__ import annotations

from benchlib import pyplot, write_png, write_results  # results JSON with commit, command and machine (benchlib)
import argparse
import math
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
OUT = ROOT / "benchmarks" / "results"
sys.path.insert(0, str(ROOT))

CODES = (3, 4, 6, 11)


def _timed(fn):
    t0, c0 = time.perf_counter(), time.process_time()
    out = fn()
    return time.perf_counter() - t0, time.process_time() - c0, out


def side_by_side(old, new, repeat):
    """Interleave old and new `repeat` times; best wall and CPU seconds of each, and the last outputs."""
    best = {"old": [math.inf, math.inf], "new": [math.inf, math.inf]}
    outs = {}
    for _ in range(repeat):
        for key, fn in (("old", old), ("new", new)):
            w, c, o = _timed(fn)
            best[key] = [min(best[key][0], w), min(best[key][1], c)]
            outs[key] = o
    return {"old_s": best["old"][0], "new_s": best["new"][0], "old_cpu_s": best["old"][1],
            "new_cpu_s": best["new"][1], "ratio": best["new"][0] / best["old"][0],
            "cpu_ratio": best["new"][1] / max(best["old"][1], 1e-12)}, outs


def scene(ny, nx, bands):
    """Buffers (2 x 2 samples per pixel), params {code: HapkeParams}, illumination and directions."""
    from ssmc_addon.core.render import deferred, failuremaps
    from ssmc_addon.core.materials.library import load_library
    from ssmc_addon.core.terrain.skyview import facet_normals
    k = 2
    n = max(ny, nx) * k
    z = failuremaps.synthetic_hill(n=n + 1, spacing_m=10.0)[:ny * k, :nx * k]
    nrm = facet_normals(z, (10.0, 10.0))
    yy, xx = np.mgrid[0:ny * k, 0:nx * k]
    patch = ((yy // 24) * 7 + (xx // 20) * 3) % len(CODES)
    code = np.asarray(CODES)[patch]
    s = math.radians(40.0)
    to_sun = np.array([math.sin(s) * 0.7071, math.sin(s) * 0.7071, math.cos(s)])
    sun = np.clip(nrm @ to_sun, 0.0, None)
    buf = deferred.Buffers(normal=nrm, position=np.dstack([xx * 5.0, yy * 5.0, z]), code=code, sun=sun,
                           alpha=np.ones((ny * k, nx * k)), k=k)
    lib = load_library()
    params = {c: lib.get(c).params(bands) for c in CODES}
    nb = len(bands)
    direct = np.linspace(1500.0, 200.0, nb)
    sky = np.linspace(200.0, 10.0, nb)
    return buf, params, direct, sky, to_sun


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="96 x 102 px instead of 256 x 272 (under 2 minutes)")
    ap.add_argument("--repeat", type=int, default=None, help="rounds per claim (best kept; default 3, --quick 2)")
    ap.add_argument("--name", default="bench_render_speedups", help="results file name (benchmarks/results/NAME.json/.png)")
    args = ap.parse_args(argv)
    repeat = args.repeat or (2 if args.quick else 3)
    ny, nx = (102, 96) if args.quick else (272, 256)

    from ssmc_addon.core.render import bandkernel, deferred
    from ssmc_addon.core.physics import hapke, hfunc
    from ssmc_addon.core.files import outputs
    from ssmc_addon.core.sensing.sensor import preset_specs, to_bandset
    bands = to_bandset(preset_specs("hyperspectral"))
    nb = len(bands)
    buf, params, direct, sky, to_sun = scene(ny, nx, bands)
    to_view = np.array([0.0, 0.0, 1.0])
    vd = np.full(buf.alpha.shape, 0.8)
    res = {"image_px": [nx, ny], "samples_per_pixel": 4, "bands": nb, "codes": list(CODES), "repeat": repeat,
           "quick": bool(args.quick), "claims": {}}

    def shade(precision):
        return lambda: deferred.shade(buf, params, bands=bands, direct=direct, sky=sky, to_sun=to_sun,
                                      to_view=to_view, sky_view=vd, threads=1, precision=precision).radiance
    shade("float64")()                                   # the sky tables, once, before any clock
    print(f"{nx} x {ny} px, 2 x 2 samples, {nb} bands, codes {list(CODES)}, best of {repeat}", flush=True)

    r, o = side_by_side(shade("float64"), shade("float32"), repeat)
    ref = np.asarray(o["old"], float)
    scale = np.maximum(np.max(np.abs(ref), axis=-1, keepdims=True), 1e-300)
    rel = np.abs(np.asarray(o["new"], float) - ref) / scale
    r.update(old="precision float64", new="precision float32", max_rel_of_pixel_max=float(rel.max()),
             p999_rel_of_pixel_max=float(np.percentile(rel, 99.9)))
    res["claims"]["float32"] = r
    radiance = ref                                        # (ny, nx, nb) float64 for the output claims

    gam = np.sqrt(1.0 - np.clip(np.concatenate([np.asarray(params[c].w, float) for c in CODES]), 0.0, 1.0))[:nb]

    def cols():
        return np.column_stack([hfunc.exact_rows([g])[:, 0] for g in gam.tolist()])
    r, o = side_by_side(cols, lambda: hfunc.exact_rows(gam), repeat)
    r.update(old="hfunc.exact_rows per albedo", new="hfunc.exact_rows of all albedos",
             identical=bool(np.array_equal(o["old"], o["new"])), albedos=int(gam.size))
    res["claims"]["exact_rows"] = r

    mats = {c: bandkernel._material(params[c], "exact") for c in CODES}
    smooth = [c for c in CODES if mats[c].theta_bar <= 0.0 and mats[c].phase_uniform]
    if not smooth:                                        # the factorised path is for smooth surfaces
        smooth_params = {c: params[c].replace(theta_bar=0.0) for c in CODES[:1]}
    else:
        smooth_params = {c: params[c] for c in smooth}
    t = np.linspace(0.0, 1.0, bandkernel.SKY_TABLE_NODES)
    mu = np.maximum(t * t, 1e-12)
    q = deferred.SKY_QUADRATURE

    def direct_sum():
        return [hapke.hemispherical_directional_r(p, mu, "exact", n_mu=q, n_psi=q) for p in smooth_params.values()]

    def factorised():
        return [bandkernel._hemi_r_hd(p, mu, "exact", q, q) for p in smooth_params.values()]
    r, o = side_by_side(direct_sum, factorised, repeat)
    diff = max(float(np.max(np.abs(a - b) / np.maximum(np.abs(a), 1e-300))) for a, b in zip(o["old"], o["new"]))
    r.update(old="hapke.hemispherical_directional_r (direction by direction)",
             new="bandkernel._hemi_r_hd (factorised)", materials=sorted(smooth_params),
             theta_bar_set_to_0=not smooth, max_rel_difference=diff, rule=f"{q} x {q}", mu_nodes=int(mu.size))
    res["claims"]["sky_table"] = r

    names = [b.name for b in bands]
    meta = {"scene": {"hash": "bench"}, "bands": [{"name": nm} for nm in names],
            "versions": {"ssmc_addon": "bench"}}
    with tempfile.TemporaryDirectory(prefix="ssmc_bench_speedups_") as tmp:
        ch = outputs.exr_channels(radiance, names, {})

        def writer(comp, threads):
            path = Path(tmp) / f"{comp}_{threads}.exr"
            return lambda: (outputs.write_exr(path, ch, meta, compression=comp, threads=threads), path)[1]
        r, o = side_by_side(writer("zip", 1), writer("piz", 1), repeat)
        back = outputs.read_exr(o["new"])[0]
        r.update(old="ZIP, 1 thread", new="PIZ, 1 thread", zip_bytes=o["old"].stat().st_size,
                 piz_bytes=o["new"].stat().st_size, identical=all(np.array_equal(back[k], getattr(ch[k], "pixels", ch[k])) for k in ch))
        res["claims"]["exr_piz_vs_zip"] = r
        r, o = side_by_side(writer("piz", 1), writer("piz", 2), repeat)
        r.update(old="PIZ, calling thread", new="PIZ, OpenEXR pool of 2 threads",
                 same_bytes=o["old"].read_bytes() == o["new"].read_bytes())
        res["claims"]["exr_threads"] = r

    def whole():
        return np.ascontiguousarray(np.moveaxis(radiance, -1, 0), dtype=np.float32)
    r, o = side_by_side(whole, lambda: outputs._band_major(radiance, np.float32), repeat)
    r.update(old="one whole-array cast and transpose", new="outputs._band_major (a few rows at a time)",
             identical=bool(np.array_equal(o["old"], o["new"])))
    res["claims"]["band_major"] = r

    print(f"{'claim':16s} {'old (s)':>9s} {'new (s)':>9s} {'new/old':>8s} {'CPU new/old':>11s}  check")
    for key, c in res["claims"].items():
        check = {"float32": f"max diff {c.get('max_rel_of_pixel_max', 0):.2g} of a pixel's largest band",
                 "sky_table": f"max rel diff {c.get('max_rel_difference', 0):.2g}",
                 "exr_piz_vs_zip": f"bit-identical read-back {c.get('identical')}; PIZ/ZIP size "
                                   f"{c.get('piz_bytes', 0) / max(c.get('zip_bytes', 1), 1):.3f}",
                 "exr_threads": f"same bytes {c.get('same_bytes')}"}.get(key, f"identical {c.get('identical')}")
        print(f"{key:16s} {c['old_s']:9.3f} {c['new_s']:9.3f} {c['ratio']:8.3f} {c['cpu_ratio']:11.3f}  {check}")
    path = write_results(OUT / f"{args.name}.json", res)

    plt = pyplot()
    keys = list(res["claims"])
    fig, ax = plt.subplots(figsize=(7.5, 3.6))
    x = np.arange(len(keys))
    ax.bar(x - 0.2, [res["claims"][k]["ratio"] for k in keys], 0.4, label="wall time")
    ax.bar(x + 0.2, [res["claims"][k]["cpu_ratio"] for k in keys], 0.4, label="process CPU time")
    ax.axhline(1.0, color="k", lw=0.8)
    ax.set_xticks(x, keys, rotation=15)
    ax.set_ylabel("new / old time (1)")
    ax.set_title(f"render speed-ups, side by side ({nx} x {ny} px, {nb} bands, best of {repeat})", fontsize=9)
    ax.legend(fontsize=8)
    fig.tight_layout()
    write_png(OUT / f"{args.name}.png", fig)
    print(f"wrote {path} and .png")
    return 0


if __name__ == "__main__":
    sys.exit(main())
