"""The paired-strata standard error of a pixel's k x k point-sample mean (core.render.accuracy.
paired_strata_sem; issue #27 round 3): known answers worked by hand, and its accuracy as the
sampling estimate on synthetic pixels with exact means (smooth, edge and mixed integrands; seeds
478952, 691852, 287512 drawn with `secrets.randbelow(10**6)` for this file, used nowhere else):
the real p99 of the grid mean's error never above the estimate, and the estimate below the iid
formula's from 64 samples on."""
import numpy as np
import pytest

from ssmc_addon.core.render import accuracy as A
from tests.core.test_accuracy_refine import _integrand as _pixel   # smooth / edge pixels with exact means


def test_paired_strata_sem_known_answers():
    k = 4
    u = (np.arange(k) + 0.5) / k
    U, V = np.meshgrid(u, u)                  # U across a row (columns), V down the rows
    # a ramp f = 3 + 2 u across the pixel: every pair side by side differs by 2/k = 0.5, the
    # n/2 = 8 pairs give v = 8 * 0.25 / 16^2 = 1/128; pairs one above the other differ by 0:
    # the larger, 1/128, so the standard error is 1/sqrt(128) = 0.08838834764831845
    ramp = (3 + 2 * U)[..., None]
    assert A.paired_strata_sem(ramp, k)[0, 0, 0] == pytest.approx(0.08838834764831845, rel=1e-12)
    # the iid formula on the same samples: u takes 0.125, 0.375, 0.625, 0.875 four times each,
    # squared deviations 4 * 2 * (0.375^2 + 0.125^2) = 1.25 over 15 (ddof 1): s = 2 sqrt(1.25 / 15)
    # = 0.5773503, over sqrt(16): 0.1443376 -- the stratified one is 0.61x it
    _m, iid = A.pixel_mean_sem(ramp, k)
    assert iid[0, 0, 0] == pytest.approx(2 * np.sqrt(1.25 / 15) / 4, rel=1e-12)
    # an edge along the rows, inside the first row pair: rows 0 = 1, rows 1-3 = 0: side-by-side
    # pairs see nothing (0), the vertical pairs (0, 1) differ by 1 in each of the 4 columns:
    # v = 4 / 256, the standard error 1/8 -- the larger of the two pairings is taken
    edge = np.where(V < 0.25, 1.0, 0.0)[..., None]
    assert A.paired_strata_sem(edge, k)[0, 0, 0] == pytest.approx(0.125, rel=1e-12)
    assert A.paired_strata_sem(edge.swapaxes(0, 1), k)[0, 0, 0] == pytest.approx(0.125, rel=1e-12)
    # a constant: 0; through pixel_mean_sem with stratified: the same numbers per pixel, and the
    # iid formula at k = 2 (below STRATIFIED_MIN_K)
    tiles = np.concatenate([ramp, edge], axis=1)
    mean, sem = A.pixel_mean_sem(tiles, k, stratified=True)
    assert sem[0, :, 0] == pytest.approx([0.08838834764831845, 0.125], rel=1e-12)
    assert mean[0, :, 0] == pytest.approx([4.0, 0.25], rel=1e-12)
    assert A.paired_strata_sem(np.ones((8, 8, 2)), 4).tolist() == [[[0.0, 0.0], [0.0, 0.0]]] * 2
    a = np.random.default_rng(0).normal(size=(4, 4, 1))
    np.testing.assert_array_equal(A.pixel_mean_sem(a, 2, stratified=True)[1], A.pixel_mean_sem(a, 2)[1])
    with pytest.raises(ValueError):
        A.paired_strata_sem(np.ones((3, 3, 1)), 3)


@pytest.mark.parametrize("kind", ["smooth", "edge", "mixed"])
def test_stratified_estimate_bounds_the_real_error_and_is_tighter_than_iid(kind):
    """2000 synthetic pixels per level: the sampling estimate (core.render.accuracy.sampling_quantile,
    p99) from the paired-strata standard errors is at least the real p99 of the k x k grid mean's
    error (exact means: closed form / half-plane clip), at 16, 64 and 256 samples, and from 64
    samples below the estimate from the iid standard errors of the same samples (measured: smooth
    12-16x the real p99 against iid 11-50x, edge 1.8-2.7x against 3.1-4.5x, mixed 2.5-3.4x against
    3.5-7.5x)."""
    rng = np.random.default_rng({"smooth": 478952, "edge": 691852, "mixed": 287512}[kind])
    n = 2000
    for k in (4, 8, 16):
        u = (np.arange(k) + 0.5) / k
        U, V = np.meshgrid(u, u)
        err, strat, iid = np.empty(n), np.empty(n), np.empty(n)
        for i in range(n):
            f, true = _pixel(kind if kind != "mixed" else ("smooth", "edge")[i % 2], rng)
            y = f(U, V)[..., None]
            m, s_iid = A.pixel_mean_sem(y, k)
            err[i] = abs(m[0, 0, 0] - true) / true
            strat[i] = A.paired_strata_sem(y, k)[0, 0, 0] / m[0, 0, 0]
            iid[i] = s_iid[0, 0, 0] / m[0, 0, 0]
        real = float(np.percentile(err, 99.0))
        est = A.sampling_quantile(strat[:, None], np.full(n, k * k), percentile=99.0)[0]
        est_iid = A.sampling_quantile(iid[:, None], np.full(n, k * k), percentile=99.0)[0]
        print(f"{kind} {k * k} samples: real p99 {real:.3g}, paired strata {est:.3g} ({est / real:.2f}x), "
              f"iid {est_iid:.3g} ({est_iid / real:.2f}x)")
        assert real <= est, (kind, k, real, est, est_iid)
        if k >= 8:      # at 16 samples the sinusoids' (up to 1.5 periods per pixel) is 1.09x the iid one
            assert est < est_iid, (kind, k, est, est_iid)
