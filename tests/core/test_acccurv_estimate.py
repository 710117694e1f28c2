"""The curvature estimate of a 4-sample pixel mean (issue #27 round 5; core.render.accuracy.curvature_bound;
docs/render.md "The curvature estimate at 4 samples"), on synthetic images whose pixel means are known
exactly (closed forms, not the code under test; not a render, not a calibration scene):

- a quadratic field: the midpoint rule's error of a cell of side d is exactly (d^2/24)(f_xx + f_yy),
  the bound is the factor times the largest such term of the pixel's neighbourhood;
- smooth fields (sums of sinusoids, up to 0.4 cycles per pixel): every pixel with an estimate within it;
- kinked fields (sums of |x - t| and |y - t|: a smooth-shaded faceted DEM's radiance, continuous with
  jumps of slope at random lines): the factor is needed (without it 4.7 % of the pixels are above
  their bound; with it at most 0.5 %, the p99 estimate above the real p99);
- a pixel whose own term and its neighbours' disagree (an isolated feature: the smoothness assumption
  fails) falls back;
- material and shadow edges (a step along a random line): every pixel whose stencil crosses the edge
  falls back (NaN), and no pixel with an estimate is above it.
Seeds drawn with secrets.randbelow(10**6) for this file (no other test or benchmark uses them)."""
import numpy as np
import pytest

from ssmc_addon.core.render import accuracy as A
from tests.core.test_accuracy_estimator import _area_beyond, _mean_sin

SEED_SMOOTH, SEED_KINK, SEED_EDGE = 527275, 895059, 91001
N = 32                                   # pixels per side; 2 x 2 point samples per pixel
G = (np.arange(2 * N) + 0.5) / 2         # sample positions, pixel units (cell centres)
X, Y = np.meshgrid(G, G)
J, I = np.meshgrid(np.arange(N), np.arange(N))
ONE_CODE = np.zeros((2 * N, 2 * N), int)
LIT = np.ones((2 * N, 2 * N), bool)


def _m4(s):
    return s.reshape(N, 2, N, 2).mean(axis=(1, 3))


def _smooth(rng, fmax):
    """1 + three sinusoids; exact pixel means from the closed form (_mean_sin, phase-shifted per pixel)."""
    s, mu = np.ones((2 * N, 2 * N)), np.ones((N, N))
    for _ in range(3):
        a, fx, fy, ph = rng.uniform(0.02, 0.2), rng.uniform(0.01, fmax), rng.uniform(0.01, fmax), rng.uniform(0, 6.3)
        s = s + a * np.sin(2 * np.pi * (fx * X + fy * Y) + ph)
        mu = mu + a * _mean_sin(fx, fy, ph + 2 * np.pi * (fx * J + fy * I))
    return s, mu


def _abs_mean(t, j):
    """Exact mean of |x - t| over [j, j + 1]."""
    return np.where(t <= j, j + 0.5 - t, np.where(t >= j + 1, t - j - 0.5, ((t - j) ** 2 + (j + 1 - t) ** 2) / 2))


def _kinked(rng, kinks=40):
    s, mu = np.ones((2 * N, 2 * N)), np.ones((N, N))
    for _ in range(kinks):
        for P, Q in ((X, J), (Y, I)):
            t, b = rng.uniform(0, N), rng.uniform(-0.03, 0.03)
            s = s + b * np.abs(P - t)
            mu = mu + b * _abs_mean(t, Q)
    return s, mu


def _above(fields, **kw):
    """(pixels with an estimate, fraction of them above their bound, largest error / bound)."""
    e, b = [], []
    for s, mu in fields:
        bd = A.curvature_bound(s[..., None], ONE_CODE, LIT, [0.0], **kw)[..., 0]
        ok = np.isfinite(bd)
        e.append((np.abs(_m4(s) - mu) / mu)[ok])
        b.append(bd[ok])
    e, b = np.concatenate(e), np.concatenate(b)
    return e.size, float((e > b).mean()), float((e / b).max())


def test_quadratic_field_known_answer():
    a, b = 0.02, 0.012
    s = 5.0 + a * X ** 2 + b * Y ** 2 + 0.01 * X
    # a cell of side d = 1/2: mean of x^2 over it = centre^2 + d^2/12, so the 2 x 2 mean is low by (a + b)/48
    mu = 5.0 + a * ((J + 0.5) ** 2 + 1 / 12) + b * ((I + 0.5) ** 2 + 1 / 12) + 0.01 * (J + 0.5)
    m4 = _m4(s)
    np.testing.assert_allclose(mu - m4, (a + b) / 48, rtol=1e-9)
    bd = A.curvature_bound(s[..., None], ONE_CODE, LIT, [0.0])[..., 0]
    term = (a + b) / 48 / m4                    # each pixel's own relative term
    want = np.full((N, N), np.nan)
    for i in range(1, N - 1):
        for j in range(1, N - 1):
            q = term[max(1, i - 1):min(N - 1, i + 2), max(1, j - 1):min(N - 1, j + 2)]
            want[i, j] = A.CURVATURE_FACTOR * q.max()
    np.testing.assert_allclose(bd, want, rtol=1e-9)      # the image's border ring has no stencil: NaN both
    assert A.CURVATURE_FACTOR == 3.0 and A.CURVATURE_AGREE == 8.0


def test_smooth_fields_within_the_bound():
    rng = np.random.default_rng(SEED_SMOOTH)
    fields = [_smooth(rng, 0.4) for _ in range(12)]
    n, frac, worst = _above(fields)
    print(f"smooth: {n} px with an estimate, {frac:.2%} above, worst error/bound {worst:.3f}")
    assert n > 0.9 * 12 * (N - 2) ** 2         # a smooth field keeps (almost) every pixel's estimate
    assert worst <= 1.0


def test_kinked_fields_need_the_factor():
    rng = np.random.default_rng(SEED_KINK)
    fields = [_kinked(rng) for _ in range(20)]
    n, frac, worst = _above(fields)
    _n1, frac1, worst1 = _above(fields, factor=1.0)
    _ni, frac_i, worst_i = _above(fields, agree=float("inf"))
    print(f"kinked: {n} px, {frac:.2%} above (worst {worst:.3f}); factor 1: {frac1:.2%} ({worst1:.2f}); "
          f"no agreement test: {frac_i:.2%} ({worst_i:.1f})")
    # as used: at most half the p99's tail (0.5 %) of the pixels above their bound (the calibration's
    # criterion: benchmarks/bench_accuracy_rate.py --curvature); without the factor 4.7 % are
    assert frac <= 0.005
    assert frac1 > 0.01 and worst1 > 2.0
    # the image's estimate as the render counts it (sampling_quantile, bounds beside the standard error)
    s, mu = fields[0]
    bd = A.curvature_bound(s[..., None], ONE_CODE, LIT, [0.0])
    ok = np.isfinite(bd[..., 0])
    blk = s.reshape(N, 2, N, 2).swapaxes(1, 2).reshape(N, N, 4)
    rsem = (blk.std(axis=2, ddof=1) / 2 / _m4(s))[..., None]
    est = A.sampling_quantile(rsem[~ok], np.full(int((~ok).sum()), 4), bounds=bd[ok], bounds_sem=rsem[ok],
                              percentile=A.PERCENTILE)[0]
    real = float(np.percentile((np.abs(_m4(s) - mu) / mu), A.PERCENTILE))
    assert est >= real


def test_neighbours_disagreeing_fall_back():
    """A smooth field with one narrow bump seen by one sample: that pixel's own term is far above its
    neighbours' median (the bump is not a smooth field's curvature), so it falls back; a pixel whose
    term is within CURVATURE_AGREE of its neighbours' keeps its estimate."""
    rng = np.random.default_rng(SEED_SMOOTH + 1)
    s, _mu = _smooth(rng, 0.05)
    s = s.copy()
    s[2 * 10, 2 * 12] += 0.2                     # pixel (10, 12)'s top-left sample
    bd = A.curvature_bound(s[..., None], ONE_CODE, LIT, [0.0])[..., 0]
    free = A.curvature_bound(s[..., None], ONE_CODE, LIT, [0.0], agree=float("inf"))[..., 0]
    assert np.isnan(bd[10, 12]) and np.isfinite(free[10, 12])
    # the pixel's own term (its four samples' second differences), against its neighbours'
    lap = (s[1:-1, :-2] + s[1:-1, 2:] + s[:-2, 1:-1] + s[2:, 1:-1] - 4 * s[1:-1, 1:-1])
    m4 = _m4(s)

    def own(i, j):
        v = lap[2 * i - 1:2 * i + 1, 2 * j - 1:2 * j + 1]
        return max(np.abs(v).max(), abs(v.mean())) / 24 / m4[i, j]
    nbrs = [own(10 + dy, 12 + dx) for dy in (-1, 0, 1) for dx in (-1, 0, 1) if dy or dx]
    assert own(10, 12) > A.CURVATURE_AGREE * max(float(np.median(nbrs)), A.CURVATURE_FLOOR)
    assert np.isfinite(bd[20, 5])                # far from the bump: the smooth field's estimate


@pytest.mark.parametrize("by", ["code", "shadow"])
def test_edges_fall_back(by):
    rng = np.random.default_rng(SEED_EDGE + (by == "shadow"))
    checked = 0
    for _ in range(10):
        s, mu = _smooth(rng, 0.1)
        th, off, c = rng.uniform(0, np.pi), rng.uniform(-8, 8), rng.uniform(0.5, 3.0)
        nx_, ny_ = np.cos(th), np.sin(th)
        side = ((X - N / 2) * nx_ + (Y - N / 2) * ny_ > off).astype(int)
        area = np.array([[_area_beyond(nx_, ny_, off - ((j + 0.5 - N / 2) * nx_ + (i + 0.5 - N / 2) * ny_))
                          for j in range(N)] for i in range(N)])
        s, mu = s + c * side, mu + c * area
        code, lit = (side, LIT) if by == "code" else (ONE_CODE, side == 0)
        bd = A.curvature_bound(s[..., None], code, lit, [0.0])[..., 0]
        # the stencil: the pixel's 2 x 2 samples and their 4-neighbours (4 x 4 less its corners)
        for i in range(1, N - 1):
            for j in range(1, N - 1):
                st = side[2 * i - 1:2 * i + 3, 2 * j - 1:2 * j + 3].copy()
                st[[0, 0, 3, 3], [0, 3, 0, 3]] = st[1, 1]
                if st.min() != st.max():
                    assert np.isnan(bd[i, j])
                    checked += 1
        blocks = side.reshape(N, 2, N, 2)
        inter = blocks.min(axis=(1, 3)) == blocks.max(axis=(1, 3))
        ok = np.isfinite(bd) & inter
        assert np.all((np.abs(_m4(s) - mu) / mu)[ok] <= bd[ok])
    assert checked > 100
