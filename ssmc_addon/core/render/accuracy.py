"""The run-time error estimate of a render with `[render] accuracy` (issue #27), bpy-free.

The budget: `[render] accuracy = A` is a relative error (1 = 100 %) that the 99th percentile, per
band, over the interior pixels (core.render.pareto.pixel_classes: fully covered, one SSMC code, all
samples lit or all shadowed) must not exceed, the error being core.render.pareto's
|L - L_ref| / max(|L_ref|, 1e-6 J/pi) against the reference render (the deferred method, exact H,
the DEM's own mesh, 64 point samples per pixel). This module estimates that p99 for a render of
the deferred method on the scene being rendered, from the render's own point samples, source by
source, each part as an upper estimate at the 99.5th percentile so that two parts add to a p99
bound (P(a + b > q_a + q_b) <= P(a > q_a) + P(b > q_b) = 0.005 + 0.005) -- or the sampling part
alone at the 99th where the mesh is the DEM's own (mesh part 0 at every pixel):

- sampling (`sampling_quantile`): a pixel's radiance is the mean of its n = k x k point samples;
  its standard error is s / sqrt(n) (s: the samples' standard deviation, ddof 1) at k = 2, and from
  k = STRATIFIED_MIN_K the paired-strata one (`paired_strata_sem`: the grid as a stratified sample,
  adjacent cells collapsed in pairs; the iid formula counts the spread between the cells' means,
  which a stratified sample does not have: 2x / 3.4x too high at 16 / 64 samples). The error of the
  mean is modelled per pixel as s/sqrt(n) times a standard normal (the mean's distribution), and
  the estimate is the 99.5th percentile of the mixture over the interior pixels, per band (solved
  by Brent's method, then stepped up until it is not under-stated).
  The k x k samples are a regular grid (stratified), whose error is at most that of random
  samples for the integrands seen here, so the estimate is an upper one (tested in
  tests/core/test_accuracy_estimator.py and tests/render/test_accuracy_render.py). A pixel that
  was refined (its mean known at k and at 2k) counts instead with the smaller of its two-level
  bound |m_k - m_2k| / (4^a - 1) (`two_level_bound`: the finer mean's error if an error falls at
  least as n^-a: a = GRID_RATE = 3/4, a grid's rate across an edge, from 4 to 16 samples; the
  Monte Carlo 1/2 beyond) and its own standard error. A 4-sample pixel whose curvature bound exists
  (`curvature_bound`, round 5: CURVATURE_FACTOR x the midpoint rule's leading term from the sample
  grid's second differences; none at material, coverage and shadow edges or where the neighbours
  disagree) likewise counts with the smaller of it and its standard error.
- mesh decimation (`mesh_quantile`): the render and the DEM's own mesh are sampled at every
  pixel's centre (1 point sample per pixel, both meshes built, the same camera) and the relative
  difference of the two radiances taken per pixel; its 99.5th percentile over the interior pixels
  is the mesh part (a pixel a coarse mesh leaves uncovered counts as an error of 1, as in
  core.render.pareto). One sample per pixel instead of the pixel's mean is an upper estimate: averaging
  over the pixel only cancels differences.
- H function: exact H (core.physics.hfunc, the reference's own) is always used -- measured no slower in
  the deferred kernel than the approximations (200 000 samples x 10 bands: exact 0.073 s CPU,
  hapke2002 0.086 s, hapke1981 0.080 s), so its part is 0.
- term pruning and table (lut) lookup: the deferred method evaluates every term of the model
  (core.render.bandkernel.band_radiance) with no baked table, so both parts are 0 by construction.
- arithmetic: band_precision "float32" rounds by at most core.render.bandkernel.PRECISION_FLOAT32_RTOL
  (2e-6, relative, every pixel: an analytic bound added as is); float64 is used where the budget is
  below FLOAT64_BELOW.

The 1-sample pilot (`pilot_rows`, `pilot_bounds`, `order_statistic_rank`, `quantile_upper_bound`):
where its strips cost at most a 1-sample image, the image at 1 point sample per pixel and
PILOT_STRIPS strips of rows at 16 or 4 samples (PILOT_KS); the p99 of the 1-sample error over the interior is
bounded by an order statistic of the strips' per-pixel bounds, distribution-free, at
PILOT_CONFIDENCE (blender.adaptive; docs/render.md "[render] accuracy" step 3).

`Estimate` collects the parts per band, their sum, the budget and how each part was made, and is
what render.json records in `render.auto.estimate`.
"""
from __future__ import annotations

import math
import warnings
from dataclasses import dataclass, field

import numpy as np

#: the budget's percentile (over interior pixels, per band) and each of the two statistical parts'
PERCENTILE = 99.0
PART_PERCENTILE = 99.5

#: point samples per pixel side the refinement goes through: k x k = 4, 16, 64, 256 samples
K_LEVELS = (2, 4, 8, 16)

#: below this budget the per-band arithmetic is float64 (float32 rounds by <= 2e-6 relative)
FLOAT64_BELOW = 1e-4


def relative_scale(mean, direct):
    """max(|mean|, 1e-6 J/pi) per pixel and band: the denominator of core.render.pareto's metric."""
    from .pareto import FLOOR_J_OVER_PI
    floor = FLOOR_J_OVER_PI * np.asarray(direct, float) / math.pi
    return np.maximum(np.abs(np.asarray(mean, float)), np.maximum(floor, 1e-300))


#: the smallest k (point samples per pixel side) whose standard error is the stratified one
#: (`paired_strata_sem`); at k = 2 the iid formula (module doc)
STRATIFIED_MIN_K = 4


def pixel_mean_sem(per_sample, k: int, *, stratified: bool = False):
    """(mean, sem) per pixel and band from per-sample radiance (K ny, K nx, nb) with k x k samples
    per pixel (off-terrain samples 0, as core.render.deferred.shade averages them): the pixel mean and the
    standard error of the mean s / sqrt(k^2) (s with ddof 1; 0 for k = 1) -- with `stratified` and
    an even k >= STRATIFIED_MIN_K instead the paired-strata standard error (`paired_strata_sem`)."""
    a = np.asarray(per_sample, float)
    ny, nx = a.shape[0] // k, a.shape[1] // k
    g = a.reshape((ny, k, nx, k) + a.shape[2:]).swapaxes(1, 2)          # (ny, nx, k rows, k cols, ...)
    b = g.reshape((ny, nx, k * k) + a.shape[2:])
    mean = b.mean(axis=2)
    if k == 1:
        return mean, np.zeros_like(mean)
    if stratified and k >= STRATIFIED_MIN_K and k % 2 == 0:
        return mean, _paired_strata_sem(g, k)
    return mean, b.std(axis=2, ddof=1) / k


def _paired_strata_sem(g, k):
    n2 = float(k * k) ** 2
    vh = np.square(g[:, :, :, 0::2] - g[:, :, :, 1::2]).sum(axis=(2, 3)) / n2
    vv = np.square(g[:, :, 0::2, :] - g[:, :, 1::2, :]).sum(axis=(2, 3)) / n2
    return np.sqrt(np.maximum(vh, vv))


def paired_strata_sem(per_sample, k: int):
    """The standard error of each pixel's k x k grid mean as a stratified sample (one point per
    cell of side 1/k; k even), by collapsing adjacent strata in pairs: v = (1/n^2) sum over the
    n/2 pairs of (y_a - y_b)^2, n = k^2 -- the collapsed-strata estimator, whose expectation for
    points anywhere in their cells is sum_h sigma_h^2 / n^2 (the stratified mean's variance) plus
    (1/n^2) sum (mu_a - mu_b)^2 >= 0: an upper estimate of the variance (the method of collapsed
    strata, Cochran, Sampling Techniques). Pairs side by side along a row and pairs one above the
    other give two such estimates; the larger is taken (an edge along the rows is invisible to
    the first). The iid formula s^2 / n instead counts the spread between the cells' means, which
    a stratified sample does not have: on a pixel where the radiance is linear its variance is
    about n/6 times the paired one (standard errors sqrt(n/6): 0.8x, 1.6x, 3.3x at 4, 16, 64
    samples; on the held-out scenes' interior pixels 0.9x, 1.9x, 3.4x: docs/render.md). Like
    every sampling estimate it cannot see what falls between the points (a feature smaller than
    a cell)."""
    a = np.asarray(per_sample, float)
    k = int(k)
    if k < 2 or k % 2:
        raise ValueError(f"paired strata need an even number of point samples per pixel side, not {k}")
    ny, nx = a.shape[0] // k, a.shape[1] // k
    return _paired_strata_sem(a.reshape((ny, k, nx, k) + a.shape[2:]).swapaxes(1, 2), k)


def _t_sf2(x, dof):
    """P(|Z| > x) for the error of a pixel mean in standard errors: the normal distribution (the
    mean of n samples; `dof` = n - 1 is accepted for the record and not used: Student's t with
    the 3 degrees of freedom of 4 samples overestimated the measured error ~20x on a held-out
    scene, the normal ~9x -- the k x k samples are a regular grid, not random)."""
    from scipy.special import erfc
    return erfc(np.asarray(x, float) / math.sqrt(2.0))


def sampling_quantile(rel_sem, n, *, percentile: float = PART_PERCENTILE, bounds=None,
                      bounds_sem=None) -> np.ndarray:
    """Per band: x such that the fraction of pixels expected above x is 1 - q: each pixel of
    rel_sem (m, nb) -- its standard error over its radiance scale, n (m,) its samples (>= 2) --
    counts P(|Z| rel_sem_i > x) (a normal error of that size); each pixel of `bounds` (mb, nb) -- a
    refined pixel's two-level bound (`two_level_bound`) -- counts 1 where its bound is above x, else
    0; with `bounds_sem` (mb, nb: the refined pixels' own relative standard errors at their finer
    level) it counts the smaller of the two upper estimates: 0 where its bound is at most x, else
    P(|Z| bounds_sem_i > x) (1 where that standard error is 0: the finer samples agree but differ
    from the coarser mean). A pixel with rel_sem 0 never exceeds. Returns (nb,); 0 where no pixel
    has a spread."""
    r = np.asarray(rel_sem, float)
    if r.ndim == 1:
        r = r[:, None]
    n = np.broadcast_to(np.asarray(n, float), r.shape[:1])
    bd = np.zeros((0, r.shape[1])) if bounds is None else np.asarray(bounds, float).reshape(-1, r.shape[1])
    bs = None if bounds_sem is None else np.asarray(bounds_sem, float).reshape(bd.shape)
    m = r.shape[0] + bd.shape[0]
    if m == 0:
        return np.zeros(r.shape[1])
    if np.any(n < 2):
        raise ValueError("the sampling estimate needs at least 2 samples per pixel")
    from scipy.optimize import brentq
    alpha = 1.0 - percentile / 100.0
    dof = (n - 1.0)[:, None]
    out = np.zeros(r.shape[1])
    for b in range(r.shape[1]):
        rb = r[:, b]
        pos = rb > 0
        rb, d = rb[pos], dof[pos, 0]
        bb = bd[:, b]
        if rb.size == 0 and not np.any(bb > 0):
            continue
        if bs is None:
            def above(x):
                return float(np.count_nonzero(bb > x))
        else:
            sb = bs[:, b]
            spread = sb > 0
            sb_safe = np.where(spread, sb, 1.0)

            def above(x):
                over = bb > x
                if not over.any():
                    return 0.0
                return float(np.where(spread[over], _t_sf2(x / sb_safe[over], 0.0), 1.0).sum())

        def excess(x):
            e = float(_t_sf2(x / rb, d).sum()) if rb.size else 0.0
            return (e + above(x)) / m - alpha
        hi = max(float(rb.max()) if rb.size else 0.0, float(bb.max()) if bb.size else 0.0)
        if excess(0.0) <= 0:                 # no more than 1 - q of the pixels have any error
            continue
        while excess(hi) > 0:
            hi *= 2.0
        # Brent's method on the decreasing excess (a step where bounds count) to 1e-12 of the
        # bracket, then stepped up until the excess is not positive: never under-stated; within
        # 2.2e-11 of the 60-halving bisection it replaces and 2.7x faster (600 random mixtures of
        # 1-3000 pixels; it was 18 % of a 48 x 48 px render at accuracy 0.2)
        x = brentq(excess, 0.0, hi, xtol=1e-12 * hi, rtol=1e-12)
        step = 1e-12 * hi
        while excess(x) > 0:
            x += step
            step *= 2.0
        out[b] = min(x, hi)
    return out


#: the convergence rate the two-level bound assumes of a refined pixel's k x k grid mean from 4 to
#: 16 point samples (GRID_RATE_SAMPLES): its error falls at least as n^-GRID_RATE with the n = k^2
#: samples. 3/4 is the midpoint grid's rate across a curve where the integrand jumps (about k of the
#: k^2 cells cut, errors of 1/k^2 each with unrelated signs: k^-3/2 = n^-3/4); a smooth integrand
#: converges at n^-1, random samples at n^-1/2. Checked as a p99 over pixels on the held-out scenes,
#: 4 -> 16 samples against 256 (benchmarks/bench_accuracy_rate.py): the bound's p99 is 1.24-1.29x
#: the real p99 on the glint lobe (903), 2.2x on low-sun, 6.3x on steep (n^-1 would be 0.77x on
#: glint: too low). Beyond 16 samples the Monte Carlo rate stays: with 3/4 at every level the glint
#: scene at 0.05 measured 0.071 against the 64-sample reference above its estimate 0.044
#: (docs/benchmarks.md section 4).
GRID_RATE = 0.75
GRID_RATE_SAMPLES = 16
MC_RATE = 0.5

#: the selection factor (issue #27 round 4): a refined pixel is kept -- counted as never above x by
#: sampling_quantile, not refined further by refine_mask -- only where its two-level bound times this
#: factor is at most x. The bound holds as a p99 over all pixels, not over the pixels it selects (a
#: pixel whose coarse and fine means agree by chance has a small bound and may still be off): with
#: factor 1, 1.56-1.84 % of a low-sun scene's interior pixels were kept at 16 samples with a real
#: error above x = 0.002 (a p99 allows 1 %). Derived on five calibration scenes (tools/
#: make_heldout_scene.py, the five benchmark specs, seeds 672513 267929 244906 372471 87938 drawn with
#: secrets.randbelow) as the smallest of 1, 1.5, 2, 3, 4, 6 that keeps at most half the tail (0.5 %)
#: of every scene's pixels kept with a real error above x (every interior pixel at the level, against
#: 1024 samples; x = 0.05, 0.01, 0.002), glint at x = 0.002 excepted (no factor up to 6 does: 0.83 %;
#: such budgets are refused there by its 256-sample pixels): 3 at 16 samples (the grid rate's level:
#: low-sun 0.36 %), 1 beyond (the Monte Carlo rate: at most 0.32 %). Tested on five held-out scenes
#: (seeds 897598 33067 534743 230009 945734, drawn likewise): at most 0.55 % (low-sun, x = 0.002;
#: 0.80 % glint at 0.002) at 16 samples, 0.33 % beyond (benchmarks/bench_accuracy_rate.py --seeds).
SELECTION_FACTOR_GRID = 3.0
SELECTION_FACTOR_MC = 1.0


def two_level_bound(mean_coarse, mean_fine, direct, samples_fine: int | None = None, *,
                    selection: bool = False) -> np.ndarray:
    """|m_k - m_2k| / (4^a - 1) / max(|m_2k|, floor) per pixel and band: the error of the finer
    (2k x 2k, 4x the samples) grid mean, given that an error falls at least as n^-a: then
    |err_2k| <= |err_k| / 4^a and |m_k - m_2k| >= |err_k| - |err_2k| >= (4^a - 1) |err_2k|.
    a = GRID_RATE where the finer mean has GRID_RATE_SAMPLES samples, else MC_RATE (4^a - 1 = 1).
    It holds as a p99 over pixels on the held-out scenes, not pixel by pixel (26 % of the glint
    scene's pixels, 7 % of steep's, exceed their own bound at 16 samples; at the Monte Carlo rate
    13 % and 4 %): sampling_quantile counts it that way. With `selection` (what the render uses) it
    is multiplied by SELECTION_FACTOR_GRID at GRID_RATE_SAMPLES, else SELECTION_FACTOR_MC: the bound
    as a rule for keeping a pixel, corrected for the pixels it selects (SELECTION_FACTOR_GRID)."""
    grid = samples_fine == GRID_RATE_SAMPLES
    a = GRID_RATE if grid else MC_RATE
    d = np.abs(np.asarray(mean_coarse, float) - np.asarray(mean_fine, float))
    f = (SELECTION_FACTOR_GRID if grid else SELECTION_FACTOR_MC) if selection else 1.0
    return f * d / (4.0 ** a - 1.0) / relative_scale(mean_fine, direct)


#: the curvature estimate of a 4-sample (2 x 2 grid) pixel mean (issue #27 round 5; `curvature_bound`):
#: the factor on the leading midpoint-rule term and the neighbours' agreement test (CURVATURE_AGREE:
#: a pixel whose own term and its same-material neighbours' median differ by more than this ratio
#: falls back; CURVATURE_FLOOR: terms below it, relative, count as this in the ratio).
#: CURVATURE_FACTOR derived on five calibration scenes (tools/make_heldout_scene.py, the five
#: benchmark specs, seeds 145089 651188 760810 768888 263589 drawn with secrets.randbelow for this) as
#: the smallest of 1, 1.5, 2, 3, 4, 6, 8 that keeps at most half the p99's tail (0.5 %) of every
#: scene's interior pixels kept (factor x term <= x) with a real error above x (4 samples against
#: 1024; x = 0.05, 0.01, 0.002): steep needs 3 (1: 12.4 %, 1.5: 4.0 %, 2: 1.40 % at x = 0.01; 3: 0).
#: Tested on five held-out scenes (seeds 686697 213611 74582 330896 152176, drawn likewise after the
#: factor was fixed): at most 0.05 % (steep; 2 would give 0.86 %) and on the benchmark's own seeds
#: 2701-2705 at most 0.05 % (benchmarks/bench_accuracy_rate.py --curvature [--seeds ...]). The
#: agreement ratio 8 changed no such fraction at factor 3 on these scenes (the same at 2, 4, 8 and
#: none) and costs 0-10 points of the pixels that get an estimate (81-94 % at 8, 86-94 % with none);
#: it is kept as the stated smoothness test (tests/core/test_acccurv_estimate.py).
CURVATURE_FACTOR = 3.0
CURVATURE_AGREE = 8.0
CURVATURE_FLOOR = 1e-4
CURVATURE_K = 2


def curvature_bound(per_sample, code, lit, direct, *, factor: float | None = None, agree: float | None = None,
                    floor: float | None = None, mean=None, k: int = CURVATURE_K):
    """(ny, nx, nb) the relative error bound of each pixel's 2 x 2 grid mean from the curvature of the
    radiance, NaN where its assumption is not shown to hold (the caller falls back to the standard
    error). per_sample (2 ny, 2 nx, nb): the point samples' radiance (a regular grid, spacing d = half a
    pixel, at the centres of the pixel's four cells); code (2 ny, 2 nx) its SSMC code (< 0 off terrain);
    lit (2 ny, 2 nx) bool: the sample sees the sun.

    Assumption, stated: where the radiance is twice differentiable over the pixel and its neighbours,
    the mean over a cell of side d is its midpoint value plus (d^2 / 24) (f_xx + f_yy) + O(d^4), so
    the pixel mean's error is about (1/24) of the mean over its four samples of the second differences
    D_xx + D_yy (spacing d, the neighbours' samples included). Per pixel: T = max over its four samples
    of |D_xx + D_yy| / 24 (at least |that mean| / 24), relative to the pixel's radiance. The estimate
    is `factor` x the largest T of the pixel and its (up to 8) neighbours of the same code whose own T
    exists (pooled: the curvature is taken from the neighbourhood, not one pixel). NaN (fallback)
    where any sample of the pixel's 4 x 4 stencil (its samples and their neighbours) is off terrain,
    of another code or on the other side of a shadow boundary, where no neighbour of the same code has
    a T, or where the pixel's T and the median of its neighbours' differ by more than `agree` (both
    floored at `floor`): the curvature is then not a smooth field's. A feature between the samples
    (narrower than d) is invisible to it, as to every estimate from these samples. `k`: the samples
    per pixel side (the render uses CURVATURE_K = 2; k = 4, d a quarter pixel, is measured by
    benchmarks/bench_accuracy_rate.py --curvature --k 4 and not used)."""
    factor = CURVATURE_FACTOR if factor is None else float(factor)
    agree = CURVATURE_AGREE if agree is None else float(agree)
    floor = CURVATURE_FLOOR if floor is None else float(floor)
    s = np.asarray(per_sample, float)
    if s.ndim == 2:
        s = s[..., None]
    K = int(k)
    ny, nx, nb = s.shape[0] // K, s.shape[1] // K, s.shape[2]
    c = np.asarray(code)
    ok = (c >= 0)
    key = np.where(ok, c.astype(np.int64) * 2 + np.asarray(lit, bool), -1)
    lap = np.full(s.shape, np.nan)
    same = np.zeros(key.shape, bool)
    same[1:-1, 1:-1] = ((key[1:-1, 1:-1] >= 0) & (key[1:-1, :-2] == key[1:-1, 1:-1]) & (key[1:-1, 2:] == key[1:-1, 1:-1])
                        & (key[:-2, 1:-1] == key[1:-1, 1:-1]) & (key[2:, 1:-1] == key[1:-1, 1:-1]))
    lap[1:-1, 1:-1] = (s[1:-1, :-2] + s[1:-1, 2:] + s[:-2, 1:-1] + s[2:, 1:-1] - 4.0 * s[1:-1, 1:-1])
    lap[~same] = np.nan
    blk = lap.reshape(ny, K, nx, K, nb).swapaxes(1, 2).reshape(ny, nx, K * K, nb)
    kb = key.reshape(ny, K, nx, K).swapaxes(1, 2).reshape(ny, nx, K * K)
    valid = np.isfinite(blk).all(axis=(2, 3)) & (kb.min(axis=2) == kb.max(axis=2))
    if mean is None:
        mean = s.reshape(ny, K, nx, K, nb).mean(axis=(1, 3))
    sc = relative_scale(mean, direct)
    with np.errstate(invalid="ignore"):
        own = np.maximum(np.abs(blk).max(axis=2), np.abs(blk.mean(axis=2))) / 24.0 / sc
    own = np.where(valid[..., None], own, np.nan)
    pk = np.where(valid, kb[..., 0], -2)
    # the neighbours of the same code (and sun state) with a term of their own
    pad = np.pad(own, ((1, 1), (1, 1), (0, 0)), constant_values=np.nan)
    pkp = np.pad(pk, 1, constant_values=-3)
    nbr = []
    for dy in (-1, 0, 1):
        for dx in (-1, 0, 1):
            if dy == 0 and dx == 0:
                continue
            v = pad[1 + dy:1 + dy + ny, 1 + dx:1 + dx + nx]
            m = (pkp[1 + dy:1 + dy + ny, 1 + dx:1 + dx + nx] == pk) & valid
            nbr.append(np.where(m[..., None], v, np.nan))
    nbr = np.stack(nbr, axis=2)                                   # (ny, nx, 8, nb)
    have = np.isfinite(nbr).all(axis=3).any(axis=2) & valid
    with np.errstate(invalid="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)          # all-NaN neighbour slices: masked below
        pooled = np.fmax(own, np.nanmax(np.where(have[:, :, None, None], nbr, 0.0), axis=2))
        med = np.nanmedian(np.where(have[:, :, None, None], nbr, 0.0), axis=2)
    a, b = np.maximum(own, floor), np.maximum(med, floor)
    with np.errstate(invalid="ignore"):
        agrees = (np.maximum(a, b) <= agree * np.minimum(a, b)).all(axis=-1)
    use = have & agrees
    return np.where(use[..., None], factor * pooled, np.nan)


def pixel_bound(rel_sem, n, *, percentile: float = PART_PERCENTILE) -> np.ndarray:
    """Each pixel's own two-sided normal bound z_q rel_sem (the refinement's test)."""
    from scipy.special import ndtri
    alpha = 1.0 - percentile / 100.0
    z = float(ndtri(1.0 - alpha / 2.0)) + 0.0 * np.asarray(n, float)
    return np.asarray(rel_sem, float) * np.asarray(z)[..., None]


def exceed_probability(rel_sem, n, threshold: float) -> np.ndarray:
    """P(|Z| rel_sem > threshold) per pixel and band."""
    r = np.asarray(rel_sem, float)
    d = np.broadcast_to(np.maximum(np.asarray(n, float) - 1.0, 1.0)[..., None], r.shape)
    with np.errstate(divide="ignore"):
        x = np.where(r > 0, threshold / np.where(r > 0, r, 1.0), np.inf)
    return np.where(r > 0, _t_sf2(x, d), 0.0)


def refine_mask(rel_sem, n, mask, share: float, *, percentile: float = PART_PERCENTILE, bounds=None,
                combine: bool = False) -> np.ndarray:
    """(ny, nx) bool: the pixels in `mask` whose sampling error may exceed `share` with a
    probability above a fifth of the allowed tail (1 - q) in some band, or whose two-level bound
    (`bounds` (ny, nx, nb), NaN where a pixel has none; it replaces the standard error there) is
    above `share`: these get more samples. With `combine` a pixel with a bound is flagged only where
    both say so (its bound above `share` and its own standard error's test, or a standard error of
    0), as sampling_quantile's `bounds_sem` counts it. rel_sem (ny, nx, nb), n (ny, nx)."""
    alpha = 1.0 - percentile / 100.0
    ps = exceed_probability(rel_sem, n, share) > alpha / 5.0
    p = ps.any(axis=-1)
    if bounds is not None:
        bnd = np.nan_to_num(np.asarray(bounds, float), nan=0.0)
        has = np.isfinite(np.asarray(bounds, float)).all(axis=-1)
        over = bnd > share
        if combine:
            over = over & (ps | (np.asarray(rel_sem, float) <= 0))
        p = np.where(has, over.any(axis=-1), p)
    return np.asarray(mask, bool) & p


#: the fixed cost of one Cycles buffer render of the refinement in point samples' worth: the fixed
#: CPU-s a of a render over its CPU-s b per point sample of its box, from the least-squares line
#: render CPU-s = a + b x the box's point samples (`python benchmarks/bench_accuracy.py --overhead`,
#: benchmarks/results/bench_accuracy_overhead.json "fit": boxes of 1-48 px at k = 2, 4, 8 on the
#: 48 x 48 px held-out scene 'steep', medians of 5, the EXR in a run folder as the render command's),
#: rounded to the nearest 1000. Round 9: measured as the adaptive render pays it since round 8, inside
#: blender.adaptive._hold (persistent data, the buffer materials swapped once, uncompressed EXRs):
#: 0.0091 CPU-s + 2.09e-6 CPU-s per point sample = 4375 samples' worth (the committed run; a first run
#: 0.0083 + 2.06e-6 = 4023); the same sweeps without the hold (round 6's path, interleaved with them:
#: "no_hold") 0.0238 + 2.36e-6 = 10 097 (first run 0.0227 + 2.45e-6 = 9275; round 6 measured
#: 0.020 + 2.2e-6 = 9090 -> 9000; round 2's estimate 12 000). The shading runs on the selected pixels
#: only, whatever boxes hold them (1.1e-6 CPU-s per sample), so it is not part of the box choice.
#: Blender 5.3, 2 shared cores.
RENDER_OVERHEAD_SAMPLES = 4000


def refine_boxes(sel, k: int, *, overhead_samples: int = RENDER_OVERHEAD_SAMPLES,
                 max_samples: int | None = None) -> list:
    """The pixel boxes (x0, x1, y0, y1; rows from the top, ends exclusive) that the refinement renders
    at k x k point samples per pixel so that every pixel of `sel` (ny, nx) bool is in exactly one
    box, choosing the boxes by the cost model overhead_samples + k^2 x box area per render: a box
    (cropped to its selected pixels' bounding box) is halved across its longer side (each half
    cropped again) wherever the halves' cost is below its own; a box of more than `max_samples`
    point samples is always halved. Scattered flagged pixels (the glint's, shadow edges) get small
    boxes instead of the bounding box of them all, whose render costs as much as the whole image."""
    sel = np.asarray(sel, bool)
    k2 = int(k) * int(k)
    cap = None if max_samples is None else max(int(max_samples), k2)

    def crop(x0, x1, y0, y1):
        sub = sel[y0:y1, x0:x1]
        rows = np.flatnonzero(sub.any(axis=1))
        if rows.size == 0:
            return None
        cols = np.flatnonzero(sub.any(axis=0))
        return x0 + int(cols[0]), x0 + int(cols[-1]) + 1, y0 + int(rows[0]), y0 + int(rows[-1]) + 1

    def best(box):
        x0, x1, y0, y1 = box
        w, h = x1 - x0, y1 - y0
        own = overhead_samples + k2 * w * h
        must = cap is not None and k2 * w * h > cap
        if (w * h == 1) or (not must and own < 2 * overhead_samples):
            return own, [box]                 # no split can beat it: two renders cost 2 overheads
        if w >= h:
            m = x0 + w // 2
            halves = ((x0, m, y0, y1), (m, x1, y0, y1))
        else:
            m = y0 + h // 2
            halves = ((x0, x1, y0, m), (x0, x1, m, y1))
        cost, boxes = 0, []
        for hb in halves:
            c = crop(*hb)
            if c is not None:
                ci, bi = best(c)
                cost += ci
                boxes += bi
        if must or cost < own:
            return cost, boxes
        return own, [box]

    ny, nx = sel.shape
    root = crop(0, nx, 0, ny)
    return [] if root is None else best(root)[1]


def mesh_quantile(rel_diff, mask, *, percentile: float = PART_PERCENTILE) -> np.ndarray:
    """Per band: the `percentile` of the per-pixel relative difference between the render's mesh and
    the DEM's own mesh at the pixel centres (ny, nx, nb) over `mask` (0 where the mask is empty)."""
    d = np.asarray(rel_diff, float)[np.asarray(mask, bool)]
    if d.shape[0] == 0:
        return np.zeros(np.asarray(rel_diff).shape[-1])
    d = np.where(np.isfinite(d), d, np.inf)
    return np.percentile(d, percentile, axis=0)


def relative_difference(a, b, direct):
    """|a - b| / max(|b|, floor) per pixel and band (core.render.pareto.relative_error), 1 where exactly
    one of the two is covered (`a` or `b` NaN)."""
    from .pareto import relative_error
    a = np.asarray(a, float)
    b = np.asarray(b, float)
    nan = np.isnan(a) | np.isnan(b)
    return np.where(nan, 1.0, relative_error(np.nan_to_num(a), np.nan_to_num(b), direct))


#: the 1-sample pilot (`pilot_rows`, `quantile_upper_bound`; blender.adaptive): its confidence, the
#: point samples per pixel side of its strips, how many strips, their seed. Round 6: the strips at
#: 4 x 4 = 16 samples (paired-strata standard errors: the tighter reference) where they cost at most
#: a 1-sample image (from 104 x 104 px: `pilot_rows`), else at 2 x 2 = 4 (iid standard errors, a
#: quarter of the cost: from 48 x 48 px) -- PILOT_KS in that order; PILOT_K the smaller (the rows rule's
#: default). On the held-out scenes at 128 x 128 px the 4-sample reference's 3.29 iid standard errors
#: put the bound over 0.2 on steep, low-sun and oblique where the 16-sample one ends them at 1 sample.
#: Default (4,): 16-sample strips only. The 4-sample strips at 48-103 px (PILOT_KS = (4, 2)) were
#: measured on the held-out 48 px benchmark and cost more than they save: point samples median 4.31x
#: the oracle against 4.00x without them, CPU 3.31x against 2.77x (a successful pilot is 7 Cycles
#: renders against one 4-sample render; docs/benchmarks.md section 4, round 6), so they are off.
PILOT_CONFIDENCE = 0.95
PILOT_KS = (4,)
PILOT_K = 2
PILOT_STRIPS = 4
PILOT_SEED = 2770
#: round 6: the probability, per strip pixel, that its reference mean's own error exceeds the bound
#: pilot_bounds gives it (PILOT_Z_TAIL standard errors: a normal error's two-sided tail of this
#: size). It is carried into the order statistic: the bound on the image's p99 is the upper
#: confidence bound on the (99 + 100 x PILOT_REF_TAIL)th percentile of the pilot pixels' bounds
#: (`pilot_percentile`), since P(e > t) <= P(u > t) + P(e > u) for a pixel's true error e and bound u.
PILOT_REF_TAIL = 0.001
#: rows the pilot asks for beyond the pixels the order statistic needs (the interior at 4 samples,
#: where the samples see edges and shadow boundaries, is smaller than at 1); at most twice that
PILOT_SLACK = 1.25


def pilot_percentile(percentile: float = PERCENTILE, tail: float = PILOT_REF_TAIL) -> float:
    """The percentile of the pilot pixels' bounds whose upper confidence bound bounds the image's
    `percentile` of the true 1-sample error, each bound failing with probability at most `tail`:
    P(e > t) <= P(u > t) + P(e > u) <= (1 - p_u) + tail, so p_u = percentile + 100 tail."""
    return float(percentile) + 100.0 * float(tail)


def pilot_need(percentile: float = PERCENTILE, confidence: float = PILOT_CONFIDENCE) -> int:
    """The fewest pilot pixels for which order_statistic_rank has a rank (the largest of them):
    n >= log(1 - confidence) / log(p) (331 for the 99.1th percentile at 95 %, 299 for the 99th)."""
    p = float(percentile) / 100.0
    n = int(math.ceil(math.log(1.0 - confidence) / math.log(p)))
    while order_statistic_rank(n, percentile, confidence) is None:
        n += 1
    while n > 1 and order_statistic_rank(n - 1, percentile, confidence) is not None:
        n -= 1
    return n


def order_statistic_rank(n: int, percentile: float = PERCENTILE, confidence: float = PILOT_CONFIDENCE):
    """The smallest rank j (1-based, ascending) such that the j-th smallest of n values drawn at
    random from a population is at least the population's `percentile` with probability >=
    `confidence`: P(X_(j) < q_p) = P(Binomial(n, p) >= j) <= 1 - confidence (distribution-free).
    None where even the largest is not enough (n < log(1 - confidence) / log(p): 299 for the 99th
    percentile at 95 %). The binomial tail is scipy.special.bdtrc (P(Binomial(n, p) > j - 1)), not
    scipy.stats.binom.sf: importing scipy.stats cost ~0.5 CPU-s a process, charged to the first
    adaptive render (docs/benchmarks.md round 8); the ranks are the same (tests/core/test_accspeed_rank.py
    compares them with scipy.stats.binom.sf for every n to 3000 and sampled n to 10^6)."""
    from scipy.special import bdtrc
    p = percentile / 100.0
    if n <= 0:
        return None
    j = np.arange(1, n + 1)
    ok = bdtrc(j - 1, n, p) <= 1.0 - confidence
    return int(j[np.argmax(ok)]) if ok.any() else None


def quantile_upper_bound(values, percentile: float = PERCENTILE, confidence: float = PILOT_CONFIDENCE):
    """Per band (values (n, nb)): the order statistic of `order_statistic_rank` -- an upper
    confidence bound at `confidence` on the `percentile` of the population the n rows are a random
    sample of; inf where n is too small for one."""
    v = np.asarray(values, float)
    if v.ndim == 1:
        v = v[:, None]
    j = order_statistic_rank(v.shape[0], percentile, confidence)
    if j is None:
        return np.full(v.shape[1], np.inf)
    return np.sort(v, axis=0)[j - 1]


def pilot_hopeless(values, share: float, n_max: int, percentile: float = PERCENTILE,
                   confidence: float = PILOT_CONFIDENCE) -> bool:
    """True where the pilot cannot end below `share` however its remaining pixels fall: of the pilot
    pixels' bounds so far (values (n, nb)) more are above `share` in some band than the n_max - j
    (j = order_statistic_rank(n_max)) that the final order statistic may have above it (n - j(n)
    does not fall as n grows, so no final count up to n_max can absorb them): the render stops the
    pilot there instead of rendering its remaining strips."""
    v = np.asarray(values, float)
    if v.ndim == 1:
        v = v[:, None]
    j = order_statistic_rank(int(n_max), percentile, confidence)
    if j is None:
        return True
    over = int((v > share).sum(axis=0).max()) if v.size else 0
    return over > int(n_max) - j


def pilot_unlikely(values, share: float, n_max: int, percentile: float = PERCENTILE,
                   confidence: float = PILOT_CONFIDENCE) -> bool:
    """A cost rule, not a bound (round 6): True where the pilot pixels' bounds so far (values (n, nb))
    are above `share` at a rate that, kept over all n_max pixels the strips can give, exceeds the
    n_max - j (j = order_statistic_rank(n_max)) the final order statistic may have above it -- the
    pilot would most likely fail, and its remaining strips and 1-sample image would be paid for
    nothing. Implied by `pilot_hopeless`. The pilot's answer where it goes on is its bound alone, so
    this rule can only make a pilot stop that might have met the budget, never accept one."""
    v = np.asarray(values, float)
    if v.ndim == 1:
        v = v[:, None]
    j = order_statistic_rank(int(n_max), percentile, confidence)
    if j is None or v.shape[0] == 0:
        return j is None
    over = float((v > share).sum(axis=0).max())
    return over * float(n_max) / float(v.shape[0]) > int(n_max) - j


def pilot_rows(ny: int, nx: int, covered: float, *, need: int | None = None, strips: int = PILOT_STRIPS,
               seed: int = PILOT_SEED, k: int = PILOT_K, percentile: float | None = None,
               height: int | None = None):
    """The image rows (sorted) of the pilot: `strips` strips of equal height, one at a seeded position
    in each of `strips` equal bands of the image's rows. Each strip has h_min rows, enough that
    `covered` (the fraction of pixels expected interior) of them is PILOT_SLACK x `need` pixels
    (default: `pilot_need` at `percentile`, default pilot_percentile()); `height` instead gives h (the
    render: the other strips' height from the first strip's interior). None where the strips' point
    samples (strips x h x nx x k^2) would be more than a 1-sample render of the image (ny x nx): the
    pilot would cost more than the render it tries to finish. The break-even size: strips x h_min x
    k^2 <= ny with h_min = ceil(PILOT_SLACK x need / (strips x nx x covered)): at k = 2 and 332
    pixels (the 99.1th percentile), all covered, from 48 x 48 px (44-47 px: 3 rows a strip, 2
    affordable); at k = 4 from 104 x 104 px (round 3, 299 pixels: ~100 x 100 px)."""
    if need is None:
        need = pilot_need(pilot_percentile() if percentile is None else percentile)
    if covered <= 0 or nx <= 0:
        return None
    h = int(math.ceil(PILOT_SLACK * need / (nx * covered * strips))) if height is None else int(height)
    if h < 1 or strips * h * k * k > ny or strips * h > ny:
        return None
    rng = np.random.default_rng(seed)
    band = ny / strips
    out = []
    for s in range(strips):
        lo = int(math.floor(s * band))
        hi = int(math.floor((s + 1) * band)) - h
        r0 = lo + int(rng.integers(0, max(0, hi - lo) + 1))
        out += list(range(r0, r0 + h))
    return sorted(set(out))


def pilot_height_cap(ny: int, k: int = PILOT_K, strips: int = PILOT_STRIPS) -> int:
    """The most rows a pilot strip may have: strips x h x k^2 <= ny (the strips cost at most a 1-sample
    image)."""
    return int(ny) // (int(strips) * int(k) * int(k))


def pilot_bounds(m1, m_fine, sem_fine, direct, *, tail: float = PILOT_REF_TAIL):
    """Per pilot pixel and band: |m_1 - m_f| / scale + z sem_f / scale (z: the normal's two-sided
    1 - `tail` point, 3.29 at 0.001): an upper estimate of the 1-sample pixel's error
    |m_1 - mu| <= |m_1 - m_f| + |m_f - mu|, the finer (reference) mean's own error carried as its
    standard error (iid at 4 samples, paired strata from 16), exceeded with probability `tail` under
    the normal model -- the `tail` pilot_percentile carries into the order statistic."""
    from scipy.special import ndtri
    z = float(ndtri(1.0 - float(tail) / 2.0))
    sc = relative_scale(m_fine, direct)
    return np.abs(np.asarray(m1, float) - np.asarray(m_fine, float)) / sc + z * np.asarray(sem_fine, float) / sc


#: the refined reference (bench accuracy since round 3; `render --verify` since round 4): the 64-sample
#: reference's mean replaced by that of REFINED_REFERENCE_K x REFINED_REFERENCE_K = 1024 point samples
#: (a grid no level of K_LEVELS shares, so a render's pixel is never compared with its own samples)
#: wherever the 64-sample mean's own error may exceed REFINED_REFERENCE_SHARE of the budget
REFINED_REFERENCE_K = 32
REFINED_REFERENCE_SHARE = 0.25
#: the normal's two-sided 99.5 % point: a pixel mean's error within Z_PART standard errors
Z_PART = 2.8070337683438042


def refined_reference_need(rel_sem, budget: float) -> np.ndarray:
    """(ny, nx) bool from the 64-sample reference's relative paired-strata standard errors (ny, nx,
    nb): the pixels whose own error may exceed REFINED_REFERENCE_SHARE x `budget` in some band (Z_PART
    standard errors, 99.5 % of a normal error), where the refined reference takes 1024 samples."""
    return np.any(Z_PART * np.asarray(rel_sem, float) > REFINED_REFERENCE_SHARE * float(budget), axis=-1)


def samples_to_meet(estimate: float, budget: float, samples: int) -> int:
    """Samples per pixel at which a sampling error of `estimate` at `samples` would fall to `budget`
    (the standard error falls as 1/sqrt(samples))."""
    if estimate <= budget:
        return int(samples)
    return int(math.ceil(samples * (estimate / budget) ** 2))


@dataclass
class Estimate:
    """The estimated p99 relative error per band, by part (each (nb,)), and how it was made."""
    budget: float
    bands: list
    parts: dict = field(default_factory=dict)          # name -> (nb,) array
    how: dict = field(default_factory=dict)            # name -> text
    pixels: int = 0
    #: the percentile each statistical part is taken at (the others are bounds at every pixel)
    percentiles: dict = field(default_factory=lambda: {"sampling": PART_PERCENTILE, "mesh": PART_PERCENTILE})

    @property
    def total(self) -> np.ndarray:
        t = np.zeros(len(self.bands))
        for v in self.parts.values():
            t = t + np.asarray(v, float)
        return t

    @property
    def worst(self) -> float:
        return float(self.total.max()) if len(self.bands) else 0.0

    @property
    def meets(self) -> bool:
        return bool(np.all(self.total <= self.budget))

    def record(self) -> dict:
        tot = self.total
        return {"budget_p99": self.budget, "percentile": PERCENTILE, "interior_pixels": self.pixels,
                "per_band": [{"band": str(b), "budget_p99": self.budget, "estimate_p99": float(tot[i]),
                              **{k: float(v[i]) for k, v in self.parts.items()}}
                             for i, b in enumerate(self.bands)],
                "part_percentiles": dict(self.percentiles),
                "estimate_p99_worst_band": self.worst, "meets_budget": self.meets,
                "how": dict(self.how),
                "combination": "sum of the parts: sampling and mesh each at their part_percentiles (99.5 "
                               "each when both are there: their sum bounds the 99th; the sampling part at "
                               "the 99th when the mesh is the DEM's own, part 0), the analytic bounds (H, "
                               "pruning, lut, precision: every pixel) as they are"}
