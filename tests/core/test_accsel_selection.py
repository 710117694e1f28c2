"""The two-level bound's selection of its own failures (issue #27 round 4, docs/render.md "[render]
accuracy" step 4): a refined pixel whose coarse and fine grid means agree by chance has a small bound
and may still be off, so the bound, which holds as a p99 over all pixels, does not hold on the pixels
it keeps. Synthetic pixels with exact means (not a render, not a calibration scene) like a rough
DEM's under a low sun: each pixel crossed by many facet edges (parallel stripes of random
brightness at a random angle), the radiance changing from one facet to the next; the rest flat.
The refined pixels' estimate as the render counts them (core.render.accuracy.two_level_bound with
`selection`, beside each pixel's own paired-strata standard error) must be at least the real p99 of
the 16-sample means' error; with the bound as it was (no selection factor) the same pixels show
the defect (the estimate under the real p99)."""
import numpy as np
import pytest

from ssmc_addon.core.render import accuracy as A
from tests.core.test_accuracy_estimator import _area_beyond

#: drawn with secrets.randbelow(10**6) for this test (no other test or benchmark uses it)
SEED = 661096


def _grid(k):
    u = (np.arange(k) + 0.5) / k
    return np.meshgrid(u, u)


def _facets(rng, edges, contrast):
    """An integrand over the unit square: `edges` parallel lines at a random angle and offsets,
    each stripe a constant 1 + contrast x U(0, 1); its exact mean from the stripes' exact areas
    (half-plane clips of the square, tests/core/test_accuracy_estimator._area_beyond)."""
    th = rng.uniform(0, np.pi)
    nx, ny = np.cos(th), np.sin(th)
    offs = np.sort(rng.uniform(-0.7, 0.7, edges))
    vals = 1.0 + contrast * rng.uniform(0.0, 1.0, edges + 1)
    beyond = [1.0] + [_area_beyond(nx, ny, o) for o in offs] + [0.0]
    mu = sum(vals[i] * (beyond[i] - beyond[i + 1]) for i in range(edges + 1))
    return (lambda U, V: vals[np.searchsorted(offs, (U - 0.5) * nx + (V - 0.5) * ny)]), mu


def _pixels(seed, n=4000, rough=0.6, edges=12, contrast=0.3):
    """Per pixel: the 4 -> 16 sample two-level bound (as is, and with the selection factor), the
    16-sample paired-strata standard error and the real error of the 16-sample mean (relative)."""
    rng = np.random.default_rng(seed)
    (U2, V2), (U4, V4) = _grid(2), _grid(4)
    raw, sel, sem, err = (np.zeros((n, 1)) for _ in range(4))
    for i in range(int(round(n * rough))):
        f, mu = _facets(rng, edges, contrast)
        f4 = f(U4, V4)
        m4, m16 = f(U2, V2).mean(), f4.mean()
        raw[i] = A.two_level_bound([m4], [m16], [0.0], samples_fine=16)
        sel[i] = A.two_level_bound([m4], [m16], [0.0], samples_fine=16, selection=True)
        sem[i] = A.paired_strata_sem(f4[:, :, None], 4)[0, 0, 0] / m16
        err[i] = abs(m16 - mu) / mu
    return raw, sel, sem, err


def test_selection_factor_values():
    """3 at the grid rate's level (16 samples), 1 beyond; the bound scaled by it, nothing else."""
    assert A.SELECTION_FACTOR_GRID == 3.0 and A.SELECTION_FACTOR_MC == 1.0
    c, f = np.array([[1.2]]), np.array([[1.0]])
    assert A.two_level_bound(c, f, [0.0], samples_fine=16, selection=True)[0, 0] == pytest.approx(
        3 * 0.2 / (2 ** 1.5 - 1), rel=1e-12)
    assert A.two_level_bound(c, f, [0.0], samples_fine=64, selection=True)[0, 0] == pytest.approx(0.2, rel=1e-12)


def test_kept_pixels_estimate_bounds_the_real_error_on_facet_pixels():
    raw, sel, sem, err = _pixels(SEED)
    real = float(np.percentile(err, A.PERCENTILE))
    est_raw = A.sampling_quantile(np.zeros((0, 1)), np.zeros(0), bounds=raw, bounds_sem=sem, percentile=A.PERCENTILE)[0]
    est = A.sampling_quantile(np.zeros((0, 1)), np.zeros(0), bounds=sel, bounds_sem=sem, percentile=A.PERCENTILE)[0]
    kept_bad = float(((sel <= est) & (err > est)).mean())
    print(f"real p99 {real:.4g}; estimate with the bound as it was {est_raw:.4g} ({est_raw / real:.2f}x), "
          f"with the selection factor {est:.4g} ({est / real:.2f}x); kept above it {kept_bad:.2%}")
    assert est_raw < real            # the case shows the defect (the estimate as it was)
    assert est >= real               # and the render's rule covers it
    assert kept_bad <= 0.005         # at most half the p99's tail kept by the bound with a real error above it
