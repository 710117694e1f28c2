"""How far the sampling estimate of `[render] accuracy` is from the real error, per pixel level, on
the held-out scenes of bench_accuracy (issue #27, round 2: can it be tightened safely?).

For each named scene (bench_accuracy.scene_specs, seeds 2701-2705, 48 x 48 px): the DEM's own mesh,
exact H, per-sample radiance at k = 2, 4, 16 (4, 16, 256 point samples per pixel, float64), the
interior pixels (core.render.pareto.pixel_classes at 256 samples) and, per band:
- the real p99 relative error of the 16-sample and the 4-sample pixel means against the 256-sample
  ones (a 16-sample mean's own error is that of its grid);
- the estimate core.render.accuracy.sampling_quantile makes from the 16-sample standard errors (p99);
- the same with a per-pixel rate extrapolated from the pixel's own samples (the spread of its four
  interleaved 2 x 2 sub-grid means against the spread of its samples: e16 ~ e4^2 / e1);
- the p99 over pixels of the two-level bound |m4 - m16| / (4^a - 1) for an assumed rate n^-a:
  a = 1/2 (Monte Carlo, what core.render.accuracy.two_level_bound uses), 3/4 (a grid across an edge),
  1 (a smooth integrand on a midpoint grid), and the fraction of pixels whose real error exceeds it.
Nothing is written; the numbers are in docs/benchmarks.md section 4.

Round 3: the same per level (4, 16, 64 samples against 256) for the iid standard error and the
paired-strata one (core.render.accuracy.paired_strata_sem, what the render uses from 16 samples):
the estimate's p99 over the real p99; and per two-level bound, at x = 0.01 and 0.002, the fraction
of interior pixels the bound would keep at 16 samples (bound <= x) whose real error is above x.

Round 4 (`--selection`): the selection factor (core.render.accuracy.SELECTION_FACTOR_GRID / _MC):
per level (16, 64, 256 samples, every interior pixel at that level, its bound from the level below)
against 1024 samples (32 x 32, the interior by its classes), at x = 0.05, 0.01, 0.002 and factors c
= 1, 1.5, 2, 3, 4, 6: the fraction of pixels kept (c x bound <= x, the smallest over bands) and the
fraction kept with a real error above x (the largest over bands; a p99 allows 1 %, the factor is
chosen for at most 0.5 %). `--seeds` replaces the scenes' seeds (one per scene named, in order):
the calibration and held-out seeds of core.render.accuracy.SELECTION_FACTOR_GRID's comment.

Round 5 (`--curvature`): the curvature estimate of a 4-sample pixel mean
(core.render.accuracy.curvature_bound): every interior pixel (by the 4- and the 1024-sample classes)
at 4 samples against 1024 (32 x 32); per agreement ratio (CURVATURE_AGREE) the fraction of interior
pixels that get an estimate (the others fall back to the standard error), and per factor c = 1, 1.5,
2, 3, 4, 6, 8 at x = 0.05, 0.01, 0.002 the fraction of interior pixels kept (c x term <= x) with a
real error above x (a p99 allows 1 %; chosen for at most 0.5 %), and the image's estimated p99 (the
curvature pixels by their bound beside their standard error, the others by their standard error: as
blender.adaptive counts them) over the real p99 of the 4-sample image. `--k 4`: the same at 16
samples (d a quarter pixel; the standard error the paired-strata one), measured, not used.

Round 7 (`--aliasing`): the point samples' pattern (blender.deferred.point_sampling). Per scene, at
k = 1, 2, 4, 8 (1, 4, 16, 64 samples), the points at the buffer pixels' centres ("centre", the
pattern every render uses) and jittered inside them ("jitter W": blender.deferred.point_sampling's
jitter, W = 1 the box filter, uniform in the buffer pixel; W < 1 Cycles' Gaussian filter of width W
buffer px; `--widths W,W,...`, default 1): the real p99
of the pixel means against a 1024-sample (32 x 32) jittered reference, the interior by its classes,
per band; the reference's own error as the p99 of the centre-grid 1024-sample image against it;
and per k >= 2 the estimate (the iid standard error at 4 samples, the paired-strata one from 16:
core.render.accuracy.pixel_mean_sem(stratified=True), sampling_quantile at the 99th) over the real
p99 and, at 4 samples, the fraction of interior pixels whose real error exceeds their curvature
bound (core.render.accuracy.curvature_bound; of those that have one).

Usage: .venv/bin/python benchmarks/bench_accuracy_rate.py [SCENE ...] [--seeds S,S,...] [--selection | --curvature | --aliasing]
(default: all five, seeds 2701-2705)
"""
from __future__ import annotations

import sys
import tempfile
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent / "tools"))
sys.path.insert(0, str(HERE))


FACTORS = (1.0, 1.5, 2.0, 3.0, 4.0, 6.0)
SELECTION_X = (0.05, 0.01, 0.002)


def selection_table(ctx, sv, job):
    """The selection factor's table (module doc, round 4) for the scene of `ctx`; returns it as a
    dict 'samples x=.. c=..' -> (fraction kept, fraction kept with a real error above x)."""
    from ssmc_addon.core.render import accuracy as A
    from ssmc_addon.core.render.pareto import pixel_classes
    M = {}
    for k in (2, 4, 8, 16, 32):
        buf = ctx.buffers(k)
        ps = ctx.shade_samples(buf, sv)[0]
        M[k], _s = A.pixel_mean_sem(ps, k)
        if k == 32:
            inter = pixel_classes(buf)["interior"]
        del ps, buf
    scale = A.relative_scale(M[32], job.direct)
    out = {}
    for kc, kf in ((2, 4), (4, 8), (8, 16)):
        n = kf * kf
        b = A.two_level_bound(M[kc], M[kf], job.direct, samples_fine=n)[inter]
        real = (np.abs(M[kf] - M[32]) / scale)[inter]
        for x in SELECTION_X:
            row = []
            for c in FACTORS:
                kept = c * b <= x
                v = (float(kept.mean(axis=0).min()), float((kept & (real > x)).mean(axis=0).max()))
                out[f"{n} x={x:g} c={c:g}"] = v
                row.append(f"{v[0]:.2f}/{100 * v[1]:.2f}%")
            print(f"  selection, {n:3d} samples, x = {x:<6g} kept / kept above x, c = "
                  f"{' '.join(f'{c:g}' for c in FACTORS)}: {'  '.join(row)}", flush=True)
    return out


CURV_FACTORS = (1.0, 1.5, 2.0, 3.0, 4.0, 6.0, 8.0)
CURV_AGREE = (2.0, 4.0, 8.0, float("inf"))


def curvature_table(ctx, sv, job, k=2):
    """The curvature estimate's table (module doc, round 5) for the scene of `ctx` at k x k samples
    per pixel (k = 4: beside the paired-strata standard error, what the render uses there); returns
    a dict."""
    from ssmc_addon.core.render import accuracy as A
    from ssmc_addon.core.render.pareto import pixel_classes
    b2 = ctx.buffers(k)
    p2 = ctx.shade_samples(b2, sv)[0]
    m4, s4 = A.pixel_mean_sem(p2, k, stratified=True)
    b32 = ctx.buffers(32)
    m1024, _s = A.pixel_mean_sem(ctx.shade_samples(b32, sv)[0], 32)
    inter = pixel_classes(b32)["interior"] & pixel_classes(b2)["interior"]
    del b32
    scale = A.relative_scale(m1024, job.direct)
    real = (np.abs(m4 - m1024) / scale)[inter]
    rsem = (s4 / A.relative_scale(m4, job.direct))[inter]
    q_real = np.percentile(real, 99, axis=0)
    n = int(inter.sum())
    e_iid = A.sampling_quantile(rsem, np.full(n, k * k), percentile=99.0)
    print(f"  {n} interior px; real p99 at {k * k} samples {np.round(q_real, 5)}; the standard error's estimate "
          f"{np.round(e_iid / q_real, 2)} x", flush=True)
    out = {"interior": n, "real_p99": q_real.tolist(), "iid_ratio": (e_iid / q_real).tolist()}
    for ag in CURV_AGREE:
        t = A.curvature_bound(p2, b2.code, b2.sun > 0, job.direct, factor=1.0, agree=ag, mean=m4, k=k)[inter]
        has = np.isfinite(t).all(axis=-1)
        row = []
        for c in CURV_FACTORS:
            bd = c * t[has]
            e = A.sampling_quantile(rsem[~has], np.full(int((~has).sum()), k * k), bounds=bd, bounds_sem=rsem[has],
                                    percentile=99.0)
            bad = []
            for x in SELECTION_X:
                kept = np.zeros(real.shape, bool)
                kept[has] = bd <= x
                bad.append(float((kept & (real > x)).mean(axis=0).max()))
            out[f"agree={ag:g} c={c:g}"] = {"with_estimate": float(has.mean()), "kept_above_x": bad,
                                            "estimate_ratio": (e / q_real).tolist()}
            row.append(f"c={c:g}: {'/'.join(f'{100 * v:.2f}' for v in bad)}% est {np.round(e / q_real, 2).min():.2f}x")
        print(f"  agree {ag:g}: {100 * has.mean():.1f} % with an estimate; kept above x = "
              f"{'/'.join(f'{x:g}' for x in SELECTION_X)}: " + "; ".join(row), flush=True)
    return out


def aliasing_table(ctx, sv, job, widths=(1.0,)):
    """Round 7's table (module doc) for the scene of `ctx`, the jittered patterns at box filter
    `widths` (buffer px; the reference at 1); returns it as a dict."""
    from ssmc_addon.blender import deferred as bdeferred
    from ssmc_addon.core.render import accuracy as A
    from ssmc_addon.core.render.pareto import pixel_classes

    def samples(k, jitter, width=1.0):
        buf = bdeferred.render_buffers(ctx.bscene, k, sun_name=ctx.job.sun_name, jitter=width if jitter else None)
        return buf, ctx.shade_samples(buf, sv)[0]
    bref, pref = samples(32, True)
    mref, _s = A.pixel_mean_sem(pref, 32)
    inter = pixel_classes(bref)["interior"]
    del pref
    _b, pc = samples(32, False)
    mc, _s = A.pixel_mean_sem(pc, 32)
    del pc
    scale = A.relative_scale(mref, job.direct)
    own = np.percentile((np.abs(mc - mref) / scale)[inter], 99, axis=0)
    out = {"interior_px": int(inter.sum()), "reference_own_p99": own.tolist()}
    print(f"  {int(inter.sum())} interior px; the 1024-sample reference's own error (centre grid against "
          f"jittered, p99): {np.round(own, 4)}", flush=True)
    for pattern, jit, w in [("centre", False, 1.0)] + [(f"jitter {w:g}", True, w) for w in widths]:
        for k in ((1, 2, 4, 8) if not jit or w == 1.0 else (2, 4, 8)):
            buf, ps = samples(k, jit, w)
            m, s_st = A.pixel_mean_sem(ps, k, stratified=True)
            err = (np.abs(m - mref) / scale)[inter]
            real = np.percentile(err, 99, axis=0)
            row = {"real_p99": real.tolist()}
            txt = f"  {pattern:10s} {k * k:3d} samples: real p99 {np.round(real, 4)}"
            if k >= 2:
                n = np.full(int(inter.sum()), k * k)
                e = A.sampling_quantile((s_st / scale)[inter], n, percentile=99.0)
                row["estimate_over_real"] = (e / real).tolist()
                row["sem_exceeded_3.29"] = float((err > 3.29 * (s_st / scale)[inter]).mean())
                txt += f"; estimate {np.round(e / real, 2)} x; real > 3.29 sem {100 * row['sem_exceeded_3.29']:.2f} %"
            if k == 2:
                cb = A.curvature_bound(ps, buf.code, buf.sun > 0.0, job.direct, mean=m)[inter]
                has = np.isfinite(cb).all(axis=-1)
                above = (err[has] > cb[has]).mean(axis=0) if has.any() else np.zeros(err.shape[-1])
                row["curvature_with_bound"] = float(has.mean())
                row["curvature_real_above_bound"] = np.asarray(above).tolist()
                txt += (f"; curvature bound on {100 * has.mean():.1f} %, real above it "
                        f"{'/'.join(f'{100 * v:.2f}' for v in np.atleast_1d(above))} %")
            out[f"{pattern} {k * k}"] = row
            print(txt, flush=True)
            del ps, buf
    return out


def main(names, seeds=None, selection=False, curvature=False, k=2, aliasing=False, widths=(1.0,)):
    import bench_accuracy as B
    from make_heldout_scene import make_scene

    from ssmc_addon.blender import adaptive as AD
    from ssmc_addon.blender import render
    from ssmc_addon.core.render import renderplan
    from ssmc_addon.core.render import accuracy as A
    from ssmc_addon.core.render.pareto import pixel_classes
    from ssmc_addon.core.render.scene import load_scene
    specs = dict(B.scene_specs())
    with tempfile.TemporaryDirectory() as tmp:
        for i, name in enumerate(names):
            spec = dict(specs[name], **({"seed": seeds[i]} if seeds else {}))
            print(f"{name} (seed {spec['seed']})", flush=True)
            path = make_scene(Path(tmp) / name, px=48, name=name, **spec)
            pr = renderplan.prepare(load_scene(path))
            px = min(abs(float(v)) for v in pr.dem.pixel_size_m)
            prep, bs, info, job, _ = B._build(path, px)
            tools = render.adaptive_tools()
            ctx = AD._Ctx(prep, bs, job, info, 2, "float64", None, tools)
            sv = tools.sky_view_sampler(prep, info["terrain_gsd_m"], stream=None)
            if selection:
                selection_table(ctx, sv, job)
                continue
            if curvature:
                curvature_table(ctx, sv, job, k)
                continue
            if aliasing:
                aliasing_table(ctx, sv, job, widths)
                continue

            def samples(k):
                buf = ctx.buffers(k)
                return buf, ctx.shade_samples(buf, sv)[0]
            _b, p2 = samples(2)
            _b, p4 = samples(4)
            _b, p8 = samples(8)
            b16, p16 = samples(16)
            inter = pixel_classes(b16)["interior"]
            m256, _ = A.pixel_mean_sem(p16, 16)
            m16, s16 = A.pixel_mean_sem(p4, 4)
            m4, _ = A.pixel_mean_sem(p2, 2)
            scale = A.relative_scale(m256, job.direct)
            ny, nx, nb = m16.shape
            blk = p4.reshape(ny, 4, nx, 4, nb)
            sub = np.stack([blk[:, a::2, :, b::2].mean(axis=(1, 3)) for a in (0, 1) for b in (0, 1)])
            true16 = (np.abs(m16 - m256) / scale)[inter]
            true4 = (np.abs(m4 - m256) / scale)[inter]
            sem = (s16 / scale)[inter]
            e1 = 4.0 * sem
            e4 = (sub.std(axis=0, ddof=1) / scale)[inter]
            with np.errstate(divide="ignore", invalid="ignore"):
                ext = np.minimum(np.where(e1 > 0, e4 * e4 / e1, 0.0), sem)
            n = np.full(int(inter.sum()), 16)
            q16 = np.percentile(true16, 99, axis=0)
            print(f"{name}: {int(inter.sum())} interior px; real p99 at 4 samples {np.round(np.percentile(true4, 99, axis=0), 4)}, "
                  f"at 16 {np.round(q16, 4)}")
            for label, v in (("iid standard error", sem), ("extrapolated rate", ext)):
                e = A.sampling_quantile(v, n, percentile=99.0)
                print(f"  16 samples, estimate from the {label}: {np.round(e, 4)} ({np.round(e / q16, 2)} x the real p99)")
            # the stratified (paired-strata) standard error against the iid one, at 16 and 64
            # samples (4 x 4 and 8 x 8 grids), and the iid one at 4 (core.render.accuracy.STRATIFIED_MIN_K)
            for k, p in ((2, p2), (4, p4), (8, p8)):
                mk, s_iid = A.pixel_mean_sem(p, k)
                _m, s_st = A.pixel_mean_sem(p, k, stratified=True)
                real = np.percentile((np.abs(mk - m256) / scale)[inter], 99, axis=0)
                nk = np.full(int(inter.sum()), k * k)
                e_iid = A.sampling_quantile((s_iid / scale)[inter], nk, percentile=99.0)
                e_st = A.sampling_quantile((s_st / scale)[inter], nk, percentile=99.0)
                print(f"  {k * k} samples: real p99 {np.round(real, 4)}; estimate, iid standard error "
                      f"{np.round(e_iid / real, 2)} x, as used (paired strata from {A.STRATIFIED_MIN_K ** 2}) "
                      f"{np.round(e_st / real, 2)} x the real p99")
            d = (np.abs(m4 - m16) / scale)[inter]
            for label, f in (("a=1/2", 1.0), ("a=3/4", 2 ** 1.5 - 1.0), ("a=1", 3.0)):
                bnd = d / f
                qb = np.percentile(bnd, 99, axis=0)
                print(f"  two-level bound {label}: p99 {np.round(qb, 4)} ({np.round(qb / q16, 2)} x the real p99); "
                      f"pixels whose real error exceeds it {np.round((true16 > bnd).mean(axis=0), 3)}")
                # the refinement keeps at 16 samples the pixels whose bound is at most what the budget
                # leaves (x): the fraction of all interior pixels kept so whose real error is above x
                # (a p99 allows 1 %; the bound's population p99 does not hold on the pixels it selects)
                for x in (0.01, 0.002):
                    print(f"    kept at 16 samples by it at x = {x:g}: {np.round((bnd <= x).mean(axis=0), 3)} of the "
                          f"pixels; kept with a real error above x: {np.round(((bnd <= x) & (true16 > x)).mean(axis=0), 4)}")


if __name__ == "__main__":
    import argparse

    import bpy  # noqa: F401  (pinned; the scenes are rendered with Cycles)
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("scenes", nargs="*", default=["steep", "low-sun", "oblique", "glint", "backscatter"])
    ap.add_argument("--seeds", type=lambda v: [int(x) for x in v.split(",")], default=None)
    ap.add_argument("--selection", action="store_true")
    ap.add_argument("--curvature", action="store_true")
    ap.add_argument("--aliasing", action="store_true")
    ap.add_argument("--widths", type=lambda v: [float(x) for x in v.split(",")], default=[1.0],
                    help="--aliasing: the jittered patterns' box filter widths (buffer px)")
    ap.add_argument("--k", type=int, choices=(2, 4), default=2, help="--curvature at k x k samples per pixel")
    a = ap.parse_args()
    if a.seeds is not None and len(a.seeds) != len(a.scenes):
        ap.error(f"--seeds needs one seed per scene ({len(a.scenes)}), not {len(a.seeds)}")
    main(a.scenes, a.seeds, a.selection, a.curvature, a.k, a.aliasing, a.widths)
