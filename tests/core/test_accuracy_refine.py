"""The adaptive render's cost controls (issue #27, item "cost"): the refinement's boxes
(core.render.accuracy.refine_boxes: every flagged pixel in exactly one box, chosen by a render's fixed cost
against its point samples) and the refined pixels' combined estimate (the smaller of the two-level
bound and their own standard error: core.render.accuracy.sampling_quantile's `bounds_sem`), whose own
accuracy is measured on synthetic pixels with exact means (not a render, not a calibration scene)."""
import numpy as np
import pytest
from scipy.special import ndtri

from ssmc_addon.core.render import accuracy as A
from tests.core.test_accuracy_estimator import _area_beyond, _mean_sin

OVER = A.RENDER_OVERHEAD_SAMPLES


def _cost(boxes, k):
    return sum(OVER + k * k * (x1 - x0) * (y1 - y0) for x0, x1, y0, y1 in boxes)


def _check_partition(sel, boxes, k, cap=None):
    cover = np.zeros(sel.shape, int)
    for x0, x1, y0, y1 in boxes:
        assert 0 <= x0 < x1 <= sel.shape[1] and 0 <= y0 < y1 <= sel.shape[0]
        if cap is not None:
            assert (x1 - x0) * (y1 - y0) * k * k <= max(cap, k * k)
        cover[y0:y1, x0:x1] += 1
    assert cover.max() <= 1                      # disjoint: no pixel rendered twice
    assert np.all(cover[sel] == 1)               # every flagged pixel in a box


def test_refine_boxes_known_answers():
    sel = np.zeros((48, 48), bool)
    sel[2, 3] = sel[40, 44] = True
    # the bounding box of the two pixels is 42 x 39 = 1638 px; halving it (across x, at x = 24) leaves
    # the two pixels alone, so refine_boxes weighs one render of the bounding box, OVER + 1638 k^2
    # point samples' worth, against two one-pixel renders, 2 (OVER + k^2): two boxes exactly where
    # 2 (OVER + k^2) < OVER + 1638 k^2, i.e. OVER < 1636 k^2 (the expected boxes follow from the
    # constant, whatever value it is measured at: round 6 9000, round 9 4000)
    two = [(3, 4, 2, 3), (44, 45, 40, 41)]
    one = [(3, 45, 2, 41)]
    seen = set()
    for k in (1, 2, 4, 8, 16):
        split = OVER < 1636 * k * k
        seen.add(split)
        assert sorted(A.refine_boxes(sel, k)) == (two if split else one), k
    assert seen == {True, False}      # both outcomes exercised (1636 <= OVER < 1636 * 256)
    # the same rule with the overhead given: round 6's 9000 keeps k = 2 in one box (9000 >= 6544),
    # 4000 splits it (4000 < 6544)
    assert A.refine_boxes(sel, 2, overhead_samples=9000) == one
    assert sorted(A.refine_boxes(sel, 2, overhead_samples=4000)) == two
    assert A.refine_boxes(np.ones((48, 48), bool), 8) == [(0, 48, 0, 48)]
    assert A.refine_boxes(np.zeros((5, 5), bool), 4) == []


@pytest.mark.parametrize("k,frac,cap", [(2, 0.3, None), (8, 0.02, None), (16, 0.05, None), (16, 0.5, 3000),
                                        (4, 0.9, 500)])
def test_refine_boxes_partition_the_flagged_pixels_at_no_more_cost_than_trivial_ones(k, frac, cap):
    rng = np.random.default_rng(2741 + k)
    sel = rng.random((60, 70)) < frac
    sel[10:20, 30:45] = True                      # a cluster beside the scatter
    boxes = A.refine_boxes(sel, k, max_samples=cap)
    _check_partition(sel, boxes, k, cap)
    ys, xs = np.nonzero(sel)
    one = [(xs.min(), xs.max() + 1, ys.min(), ys.max() + 1)]
    singles = [(x, x + 1, y, y + 1) for y, x in zip(ys, xs)]
    if cap is None:
        # never dearer than either trivial partition: one box, or one render per pixel
        assert _cost(boxes, k) <= min(_cost(one, k), _cost(singles, k))


def test_sampling_quantile_combined_known_answers():
    sig = 0.03
    # every refined pixel's bound above any x of interest: the standard errors decide, as for
    # unrefined pixels: x = sigma z_{0.9975}
    q = A.sampling_quantile(np.zeros((0, 1)), np.zeros(0), bounds=np.full((500, 1), 10.0),
                            bounds_sem=np.full((500, 1), sig))
    assert q[0] == pytest.approx(sig * ndtri(1 - 0.005 / 2), rel=1e-9)
    # bounds all 1e-3, far below what the standard errors say: the bound caps it
    q = A.sampling_quantile(np.zeros((0, 1)), np.zeros(0), bounds=np.full((500, 1), 1e-3),
                            bounds_sem=np.full((500, 1), sig))
    assert q[0] == pytest.approx(1e-3, rel=1e-9)
    # a standard error of 0 with a bound above: the pixel counts as exceeding up to its bound
    b = (np.arange(1000) * 1e-3)[:, None]
    q = A.sampling_quantile(np.zeros((0, 1)), np.zeros(0), bounds=b, bounds_sem=np.zeros((1000, 1)))
    assert 0.994 <= q[0] <= 0.995


def test_refine_mask_combined_needs_both():
    r = np.array([[[0.2], [0.0]], [[0.2], [0.001]]])
    bnd = np.array([[[0.01], [0.3]], [[np.nan], [0.3]]])
    n = np.full((2, 2), 16)
    mask = np.ones((2, 2), bool)
    # alone the bound decides where there is one; combined a pixel needs both (or a 0 standard error)
    assert A.refine_mask(r, n, mask, 0.05, bounds=bnd).tolist() == [[False, True], [True, True]]
    assert A.refine_mask(r, n, mask, 0.05, bounds=bnd, combine=True).tolist() == [[False, True], [True, False]]


def _integrand(kind, rng):
    if kind == "smooth":
        a, fx, fy, ph = rng.uniform(0.1, 0.8), rng.uniform(0.05, 1.5), rng.uniform(0.05, 1.5), rng.uniform(0, 6.3)
        return (lambda U, V: 1 + a * np.sin(2 * np.pi * (fx * U + fy * V) + ph)), 1 + a * _mean_sin(fx, fy, ph)
    c, th, off = rng.uniform(0.2, 3.0), rng.uniform(0, np.pi), rng.uniform(-0.4, 0.4)
    return ((lambda U, V: 1 + c * (((U - 0.5) * np.cos(th) + (V - 0.5) * np.sin(th)) > off)),
            1 + c * _area_beyond(np.cos(th), np.sin(th), off))


@pytest.mark.parametrize("kind", ["smooth", "edge", "mixed"])
def test_combined_estimate_bounds_the_real_error_and_is_tighter(kind):
    """2000 synthetic pixels (seeds the other estimator tests do not use) at 4 ... 256 samples: the
    combined estimate of the refined pixels' error (each pixel's two-level bound and its finer
    samples' standard error) is at least the real p99 of the finer grid mean's error and at most
    each of the two estimates alone."""
    rng = np.random.default_rng({"smooth": 2751, "edge": 2752, "mixed": 2753}[kind])
    n = 2000

    def grid(k):
        u = (np.arange(k) + 0.5) / k
        return np.meshgrid(u, u)
    for k in (1, 2, 4, 8):
        (U1, V1), (U2, V2) = grid(k), grid(2 * k)
        err, bnd, sem = np.empty(n), np.empty((n, 1)), np.empty((n, 1))
        for i in range(n):
            kk = kind if kind != "mixed" else ("smooth", "edge")[i % 2]
            f, true = _integrand(kk, rng)
            f2 = f(U2, V2)
            m1, m2 = f(U1, V1).mean(), f2.mean()
            err[i] = abs(m2 - true) / true
            bnd[i] = A.two_level_bound([m1], [m2], [0.0], samples_fine=(2 * k) ** 2)
            sem[i] = f2.std(ddof=1) / (2 * k) / m2
        real = float(np.percentile(err, 99.0))
        comb = A.sampling_quantile(np.zeros((0, 1)), np.zeros(0), bounds=bnd, bounds_sem=sem)[0]
        only_b = A.sampling_quantile(np.zeros((0, 1)), np.zeros(0), bounds=bnd)[0]
        only_s = A.sampling_quantile(sem, np.full(n, (2 * k) ** 2))[0]
        print(f"{kind} {(2 * k) ** 2} samples: real p99 {real:.3g}, combined {comb:.3g} ({comb / real:.1f}x), "
              f"bound {only_b:.3g}, standard error {only_s:.3g}")
        assert real <= comb <= min(only_b, only_s) * (1 + 1e-12), (kind, k, real, comb, only_b, only_s)


def _fraction_above(x, rsem, bounds=None, bounds_sem=None):
    """The expected fraction of pixels whose error exceeds x (the mixture sampling_quantile
    inverts), written out: normal tails erfc(x / (sqrt 2 s)) of the standard errors, the bounds'
    indicators, the combined pixels' product."""
    from scipy.special import erfc
    tail = lambda s: np.where(s > 0, erfc(x / np.sqrt(2.0) / np.where(s > 0, s, 1.0)), 0.0)  # noqa: E731
    tot = float(tail(rsem).sum())
    m = rsem.size
    if bounds is not None:
        m += bounds.size
        if bounds_sem is None:
            tot += float(np.count_nonzero(bounds > x))
        else:
            tot += float(np.where(bounds > x, np.where(bounds_sem > 0, tail(bounds_sem), 1.0), 0.0).sum())
    return tot / m


@pytest.mark.parametrize("case", ["sem", "bounds", "combined"])
def test_sampling_quantile_is_the_smallest_x_within_the_tail(case):
    """The solver (Brent's method, then stepped up) returns x with at most 0.5 % of the pixels
    expected above it, and 1e-9 below x more than that: never an under-statement, and tight."""
    rng = np.random.default_rng({"sem": 2761, "bounds": 2762, "combined": 2763}[case])
    r = rng.lognormal(-4, 1.5, 1500) * (rng.random(1500) < 0.9)
    kw = {}
    if case != "sem":
        kw["bounds"] = rng.lognormal(-4, 1.5, 400)
    if case == "combined":
        kw["bounds_sem"] = rng.lognormal(-4, 1.5, 400) * (rng.random(400) < 0.9)
    x = A.sampling_quantile(r[:, None], np.full(1500, 4), bounds=None if not kw else kw["bounds"][:, None],
                            bounds_sem=kw["bounds_sem"][:, None] if "bounds_sem" in kw else None)[0]
    # 1e-15: the two sums' rounding (another summation order), far below the 1e-9 tightness asked
    assert _fraction_above(x, r, **kw) <= 0.005 + 1e-15
    assert _fraction_above(x * (1 - 1e-9), r, **kw) > 0.005 + 1e-15


def test_two_level_bound_assumes_the_grid_rate_across_an_edge_to_16_samples():
    """The refined pixel's bound: |m_k - m_2k| / (4^a - 1) / |m_2k|; to 16 samples a = 3/4 (the
    midpoint grid's rate across an edge: 4^(3/4) - 1 = 2^(3/2) - 1 = 1.8284...), beyond (and with no
    level given) the Monte Carlo 1/2 (4^(1/2) - 1 = 1). m_k 1.2, m_2k 1.0: 0.2 / 1.8284271 = 0.1093836
    at 16 samples, 0.2 at 64."""
    assert A.GRID_RATE == 0.75 and A.GRID_RATE_SAMPLES == 16
    c, f = np.array([[1.2, 0.8]]), np.array([[1.0, 1.0]])
    assert A.two_level_bound(c, f, [0.0, 0.0], samples_fine=16).tolist()[0] == pytest.approx([0.1093836] * 2, rel=1e-6)
    assert A.two_level_bound(c, f, [0.0, 0.0], samples_fine=64).tolist()[0] == pytest.approx([0.2, 0.2], rel=1e-12)
    assert A.two_level_bound(c, f, [0.0, 0.0]).tolist()[0] == pytest.approx([0.2, 0.2], rel=1e-12)
