"""Library entries learned from an image's own training areas (issue #28 item 5; bpy-free).

A class's pixels lie on slopes of many aspects, so together they sample many incidence /
emission / azimuth geometries of one material under one sun: the multi-geometry fit of
`core.fit.fitting` (w per band and the shared shape parameters, with its 1-sigma uncertainties,
correlations and identifiability diagnostics) applies to them as it does to a goniometer's.

Per sunlit training pixel p (sun visibility 1, cos i > 0) of a classifier Image (core.classification.classify):
the at-sensor radiance y = T [J r(i, e, psi) + E_sky q(mu) V_d] + L_path (core.classification.classify's forward
model) gives the observed reflectance factor

    REFF_p = pi [ (y_p - L_path) / T - E_sky q(mu_p) V_d,p ] / (J cos i_p)     (unitless),

with q(mu) = r_hd(mu)/pi the sky factor of the material being fitted (core.render.bandkernel.sky_table):
by default (SELF_CONSISTENT_SKY) the parameters' own q inside the objective, interpolated from a
per-class grid in the parameters it depends on (SkyGrid; _fit_class_own_sky: started from the
multi-start end points of a first pass with the Lambertian q), so the returned parameters are a
minimum of the chi-square on the data made with their own q (ClassFit.sky_q = sky_q_own). Otherwise
(SELF_CONSISTENT_SKY False, or settings the grid does not cover) alternating passes: on the first pass
the class's Lambertian reflectance rho/pi (rho the class median of
pi (y - L_path) / T / (J cos i + E_sky V_d)), then the fitted parameters' own q, refitted
(SKY_PASSES passes in all). ClassFit.sky_q is the q of the data the returned fit was made with (the
last pass's), ClassFit.sky_q_own the returned parameters' own q, and the last pass records the
chi-square of the returned parameters on both (chi2_fitted_sky, chi2_own_sky): the passes need not
settle (docs/imagery.md section 2: on the shared scene's forest they alternate between two roughness
values), and a difference between the two says so.

The pixels are pooled into geometry bins (BIN_DEG in i, e, psi; each bin at its pixels' mean
geometry, with their mean REFF and a 1-sigma of s_b / sqrt(n): s_b the pooled within-bin
standard deviation of the class in band b, which holds the natural pixel-to-pixel variability
of the material as well as the sensor noise): the least-squares misfit over bins equals the one
over pixels up to the model's curvature within a bin (second order in the bin width: each bin
sits at its pixels' mean geometry, so the error is ~ curvature x width^2 / 12, ~1e-4 relative for
2 deg), and the fit costs per bin, not per pixel (a 50,000-pixel class is under a thousand bins:
benchmarks/bench_imagery.py; 1 x 1 x 5 deg bins gave the same parameters within their 1-sigma
at 3.7x the bins and 16x the time on the steep synthetic class).

What one image cannot constrain: a nadir-looking sensor sees every pixel at the same phase angle
g (the angle between the directions to the sun and to the sensor does not depend on the slope),
so the opposition surge B(g) and the phase function p(g) are one constant factor per band there,
inseparable from w: the default settings (IMAGE_FIT_SETTINGS) hold b0 = 0 (no opposition term)
and fit w per band, the phase asymmetry xi and the roughness theta_bar; the fit's diagnostics say
what the class's geometries do not constrain.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np

from ...errors import SSMCInputError

#: geometry bins (deg) in incidence, emission and relative azimuth
BIN_DEG = (2.0, 2.0, 10.0)
#: sky-factor passes: Lambertian q first, then the fitted parameters' own q
SKY_PASSES = 2
#: the self-consistent fit (fit_class, module doc "sky factor"): q per band tabulated once per class on a
#: grid of the shape parameters it depends on, 4-point Lagrange interpolation in each (SkyGrid): nodes
#: uniform in gamma = sqrt(1 - w) (w in 0..0.999), in xi (-0.95..0.95), in theta_bar (0..45 deg) and in
#: mu = cos e over the class's emission range
SKY_GRID_NODES = {"gamma": 20, "xi": 9, "theta_bar_deg": 10, "mu": 8}
#: the interpolated q's largest error against the direct one (_sky_q) allowed, relative to the band's
#: largest q (tests/core/test_imgsky8_selfconsistent.py): the sky term is E_sky q V_d against J cos i, so
#: 1 % of q is at most ~0.3 % of REFF in the bluest band of the shared scene (E_sky / J ~ 0.2-0.3), a tenth
#: of a class's natural spread (~3 %)
SKY_GRID_MAX_ERROR = 0.01
#: True: fit_class minimises the chi-square on the data made with the parameters' own sky factor
#: (interpolated from SkyGrid inside the objective); False: the alternating passes (SKY_PASSES). Not the
#: default yet: on the shared scene it lowers every class's own-sky chi2 (forest 6772.4 -> 5809.7) within
#: the time target, but the imagery command's unexplained fraction at p = 0.001 goes from 1.1 % to 5.2 %
#: (tests/core/test_imginv_scene.py requires < 5 %), not investigated by the deadline (docs/imagery.md section 2)
SELF_CONSISTENT_SKY = False
#: the fewest sunlit pixels a class may be fitted from (fewer are refused naming the class)
MIN_CLASS_PIXELS = 200
#: the fewest distinct geometry bins (the shape parameters need geometries, not only pixels)
MIN_CLASS_BINS = 20
#: default fit settings for image classes (module doc): roughness and xi fitted, b0 = 0
IMAGE_FIT_SETTINGS = dict(fit_theta_bar=True, b0="shared", fixed=(("b0", 0.0), ("h", 0.1)), n_starts=3,
                          seed=0, outliers="flag")


#: shape parameters per band (module doc, "A mean slope per band"): after the joint fit, w and
#: theta_bar refitted band by band over the same geometry bins, xi held at the joint value
SHAPE_PER_BAND = True


@dataclass
class ClassFit:
    """One class's fit: the core.fit.fitting result (the joint fit), the HapkeParams over the
    image's bands, the pixel and bin counts, the sky factor the returned fit was made with (`sky_q`:
    the last pass's; `sky_q_own`: the one of the returned parameters, which the next pass would use),
    the time taken (s); with the
    shape per band, `band_results` holds each band's core.fit.fitting result (w and theta_bar of
    that band, xi held at the joint fit's value)."""
    name: str
    result: object
    params: object
    n_pixels: int
    n_bins: int
    sky_q: np.ndarray | None
    elapsed_s: float
    passes: list = field(default_factory=list)
    spread: np.ndarray | None = None      # (nb, nb) covariance of REFF about the model (module doc)
    area_m2: float | None = None
    band_results: list | None = None
    sky_q_own: np.ndarray | None = None   # the sky factor of `params` themselves (None: no sky, one pass)

    def per_band_record(self) -> list | None:
        """Per band: w and theta_bar_deg with their 1-sigma, their correlation, RMSE and the fit's
        warnings (identifiability diagnostics of core.fit.fitting), or None (one joint shape)."""
        if not self.band_results:
            return None
        out = []
        for k, r in enumerate(self.band_results):
            b = r.bands[0]
            names = list(r.names)
            corr = (float(r.correlation[names.index(f"w[{b}]"), names.index("theta_bar_deg")])
                    if "theta_bar_deg" in names else float("nan"))
            used = bool(r.extra.get("per_band_used", True))
            out.append({"band": b, "used": "this band's fit" if used else "the joint fit (not identifiable alone)",
                        "w": float(self.params.w[k]), "theta_bar_deg": float(self.params.theta_bar_per_band[k]),
                        "w_sigma": (r if used else self.result).uncertainty(f"w[{b}]"),
                        "theta_bar_deg_sigma": (r if used else self.result).uncertainty("theta_bar_deg"),
                        "band_fit_w": r.param(f"w[{b}]"), "band_fit_w_sigma": r.uncertainty(f"w[{b}]"),
                        "band_fit_theta_bar_deg": r.param("theta_bar_deg"),
                        "band_fit_theta_bar_deg_sigma": r.uncertainty("theta_bar_deg"),
                        "corr_w_theta_bar": corr, "rmse_reff": float(r.rmse),
                        "theta_bar_identifiable": bool(r.identifiable("theta_bar_deg")),
                        "diagnostics": [f"{d.severity}: {d.code}" for d in r.diagnostics if d.severity != "info"]})
        return out


def _flat(a):
    return np.asarray(a).reshape(-1)


def sunlit(img, idx) -> np.ndarray:
    """The pixels of `idx` (flat indices) that see the sun directly (visibility 1, cos i > 0,
    emission below 90 deg, valid)."""
    idx = np.asarray(idx, np.int64)
    i = _flat(img.incidence_deg)[idx]
    e = _flat(img.emission_deg)[idx]
    ok = _flat(img.valid)[idx] & (_flat(img.sun_visibility)[idx] >= 1.0) & (i < 89.0) & (e < 89.0)
    return idx[ok]


def lambert_rho(img, idx) -> np.ndarray:
    """(n, nb) Lambertian reflectance pi (y - L_path) / T / (J cos i vis + E_sky V_d) at `idx`."""
    y = img.radiance.reshape(-1, len(img.bands))[idx].astype(np.float64)
    mu0 = np.cos(np.radians(_flat(img.incidence_deg)[idx].astype(np.float64)))
    vis = _flat(img.sun_visibility)[idx].astype(np.float64)
    vd = _flat(img.sky_view)[idx].astype(np.float64)
    ground = (y - img.path_radiance) / img.transmittance
    return math.pi * ground / (img.direct * (mu0 * vis)[:, None] + img.sky * vd[:, None])


def observed_reff(img, idx, q) -> np.ndarray:
    """(n, nb) observed REFF at the sunlit pixels `idx` (module doc); q: (nb,) or (n, nb) sky factor."""
    y = img.radiance.reshape(-1, len(img.bands))[idx].astype(np.float64)
    mu0 = np.cos(np.radians(_flat(img.incidence_deg)[idx].astype(np.float64)))
    vd = _flat(img.sky_view)[idx].astype(np.float64)
    ground = (y - img.path_radiance) / img.transmittance - img.sky * np.asarray(q) * vd[:, None]
    return math.pi * ground / (img.direct * mu0[:, None])


def bin_geometries(i, e, psi, values, bin_deg=BIN_DEG):
    """Pool per-pixel values (n, nb) into (i, e, psi) bins of `bin_deg`: (mean i, mean e, mean
    psi, mean values (m, nb), 1-sigma (m, nb) = s / sqrt(count), counts (m,), s (nb,)): s the
    pooled within-bin standard deviation (bins with >= 2 pixels); a single-bin class takes the
    class's own standard deviation."""
    i, e, psi = (np.asarray(a, np.float64) for a in (i, e, psi))
    v = np.asarray(values, np.float64)
    key = np.stack([np.floor(i / bin_deg[0]), np.floor(e / bin_deg[1]), np.floor(psi / bin_deg[2])], -1)
    _, inv, counts = np.unique(key, axis=0, return_inverse=True, return_counts=True)
    inv = inv.reshape(-1)
    m = counts.size

    def mean(a):
        return np.bincount(inv, weights=a, minlength=m) / counts
    mi, me, mp = mean(i), mean(e), mean(psi)
    mv = np.stack([mean(v[:, b]) for b in range(v.shape[1])], -1)
    dev2 = (v - mv[inv]) ** 2
    dof = counts.sum() - m
    if dof > 0:
        s = np.sqrt(np.sum(dev2, axis=0) / dof)
    else:
        s = np.std(v, axis=0, ddof=0)
    s = np.maximum(s, 1e-6 * np.maximum(np.abs(mv).max(axis=0), 1e-12))
    return mi, me, mp, mv, s[None, :] / np.sqrt(counts)[:, None], counts, s


def pooled_covariance(values, bin_index, n_bins):
    """(nb, nb) pooled within-bin covariance of per-pixel values (n, nb) about their bin means."""
    v = np.asarray(values, np.float64)
    counts = np.bincount(bin_index, minlength=n_bins)
    mv = np.stack([np.bincount(bin_index, weights=v[:, b], minlength=n_bins) for b in range(v.shape[1])], -1)
    mv /= np.maximum(counts, 1)[:, None]
    d = v - mv[bin_index]
    dof = max(1, v.shape[0] - int(np.sum(counts > 0)))
    return d.T @ d / dof


#: the spread is a trimmed covariance: pixels beyond this chi-square quantile (nb degrees of freedom)
#: of their Mahalanobis distance are left out, SPREAD_TRIM_ITERATIONS times, then the consistency
#: factor of a Gaussian truncated there restores the variance (training areas hold mixed pixels)
SPREAD_TRIM_P = 0.01
SPREAD_TRIM_ITERATIONS = 3


def robust_covariance(d, trim_p=SPREAD_TRIM_P, iterations=SPREAD_TRIM_ITERATIONS) -> np.ndarray:
    """(nb, nb) covariance of the residuals d (n, nb) about zero (the model), trimmed: iteratively
    leave out the residuals whose squared Mahalanobis distance exceeds q = chi2_nb quantile at
    1 - trim_p, and scale by (1 - trim_p) / P(chi2_{nb+2} <= q), the variance a Gaussian keeps
    inside that ellipsoid (the consistency factor of a trimmed covariance)."""
    from scipy.stats import chi2
    d = np.asarray(d, np.float64)
    nb = d.shape[1]
    cov = d.T @ d / max(1, d.shape[0] - 1)
    q = chi2.isf(trim_p, nb)
    factor = (1.0 - trim_p) / chi2.cdf(q, nb + 2)
    for _ in range(int(iterations)):
        try:
            m2 = np.einsum("ij,jk,ik->i", d, np.linalg.inv(cov), d)
        except np.linalg.LinAlgError:
            break
        keep = m2 <= q
        if keep.sum() <= nb + 1:
            break
        k = d[keep]
        cov = factor * (k.T @ k) / max(1, k.shape[0] - 1)
    return cov


def bin_index(i, e, psi, bin_deg=BIN_DEG):
    """(index (n,), n_bins): each pixel's (i, e, psi) bin (bin_geometries' bins, same order)."""
    key = np.stack([np.floor(np.asarray(i) / bin_deg[0]), np.floor(np.asarray(e) / bin_deg[1]),
                    np.floor(np.asarray(psi) / bin_deg[2])], -1)
    _, inv = np.unique(key, axis=0, return_inverse=True)
    inv = inv.reshape(-1)
    return inv, int(inv.max()) + 1 if inv.size else 0


def _sky_q(img, params, mu):
    """(n, nb) sky factor q(mu) of `params` (core.render.bandkernel.sky_table, the classifier's quadrature)."""
    from ..render.bandkernel import sky_table
    from ..render.deferred import SKY_QUADRATURE
    return sky_table(params, img.h_function, n_mu=SKY_QUADRATURE, n_psi=SKY_QUADRATURE)(mu)


class SkyGrid:
    """The sky factor q_b(mu) = r_hd(mu)/pi of a material as a smooth function of the parameters it
    depends on (w of the band, xi, theta_bar; h and b0 held), tabulated once per class on SKY_GRID_NODES
    (core.render.bandkernel.sky_factor, the classifier's quadrature SKY_QUADRATURE, one call per (xi,
    theta_bar) node holding every w node as a band) and interpolated by 4-point Lagrange weights
    (core.physics.hfunc._lagrange4) in gamma = sqrt(1 - w), xi, theta_bar and mu: q_pixels(w, xi,
    theta_bar) is the (n, nb) q at the class's pixels (mu_pixels) for one w per band and a theta_bar
    for all bands or per band. The interpolation error against the direct evaluation (_sky_q) is
    measured at random parameter points by error_check (docs/imagery.md section 2)."""

    def __init__(self, img, mu_pixels, *, h, b0=0.0, nodes=None):
        from ..physics import paramspec
        from ..physics.hfunc import _lagrange4
        from ..physics.params import HapkeParams
        from ..render.bandkernel import sky_factor
        from ..render.deferred import SKY_QUADRATURE
        self._lagrange4 = _lagrange4
        n = dict(SKY_GRID_NODES, **(nodes or {}))
        self.w_max = paramspec.spec("w").fit.bounds[1]
        self.xi_lo, self.xi_hi = paramspec.spec("xi").fit.bounds
        self.t_lo, self.t_hi = paramspec.spec("theta_bar_deg").fit.bounds
        self.g_lo, self.g_hi = math.sqrt(1.0 - self.w_max), 1.0
        mu = np.asarray(mu_pixels, np.float64).reshape(-1)
        lo, hi = float(mu.min()), float(mu.max())
        pad = max(0.01, 0.05 * (hi - lo))
        self.mu_lo, self.mu_hi = max(1e-3, lo - pad), min(1.0, hi + pad)
        gam = np.linspace(self.g_lo, self.g_hi, n["gamma"])
        self.w_nodes = 1.0 - gam ** 2
        self.xi_nodes = np.linspace(self.xi_lo, self.xi_hi, n["xi"])
        self.t_nodes = np.linspace(self.t_lo, self.t_hi, n["theta_bar_deg"])
        self.mu_nodes = np.linspace(self.mu_lo, self.mu_hi, n["mu"])
        self.h, self.b0, self.h_function = float(h), float(b0), img.h_function
        g = np.empty((gam.size, self.xi_nodes.size, self.t_nodes.size, self.mu_nodes.size))
        nw = self.w_nodes.size
        for a, xi in enumerate(self.xi_nodes):
            for b, tb in enumerate(self.t_nodes):
                p = HapkeParams(w=self.w_nodes, h=self.h, b0=np.full(nw, self.b0), xi=float(xi),
                                theta_bar_deg=float(tb))
                q = sky_factor(p, self.mu_nodes, img.h_function, n_mu=SKY_QUADRATURE, n_psi=SKY_QUADRATURE)[0]
                g[:, a, b, :] = np.asarray(q).T
        self.table = g
        # each pixel's mu stencil (fixed for the class) as a (n, mu nodes) matrix: q at the pixels = M @ q_nodes
        i0, ws = _lagrange4(self._unit(mu, self.mu_lo, self.mu_hi), self.mu_nodes.size)
        self.mu_matrix = np.zeros((mu.size, self.mu_nodes.size))
        for k, wk in enumerate(ws):
            np.add.at(self.mu_matrix, (np.arange(mu.size), i0 + k), wk)

    @staticmethod
    def _unit(x, lo, hi):
        return np.clip((np.asarray(x, np.float64) - lo) / (hi - lo), 0.0, 1.0)

    def q_nodes(self, w, xi, theta_bar_deg) -> np.ndarray:
        """(n_mu nodes, nb) q at the grid's mu nodes for w (nb,), xi, theta_bar (scalar or (nb,))."""
        w = np.atleast_1d(np.asarray(w, np.float64))
        tb = np.broadcast_to(np.asarray(theta_bar_deg, np.float64), w.shape)
        gam = np.sqrt(np.clip(1.0 - w, 0.0, 1.0))
        ig, wg = self._lagrange4(self._unit(gam, self.g_lo, self.g_hi), self.w_nodes.size)
        ix, wx = self._lagrange4(self._unit(np.full(w.shape, float(xi)), self.xi_lo, self.xi_hi), self.xi_nodes.size)
        it, wt = self._lagrange4(self._unit(tb, self.t_lo, self.t_hi), self.t_nodes.size)
        out = np.zeros((self.mu_nodes.size, w.size))
        for b in range(w.size):
            blk = self.table[ig[b]:ig[b] + 4, ix[b]:ix[b] + 4, it[b]:it[b] + 4, :]
            out[:, b] = np.einsum("i,j,k,ijkm->m", np.array([c[b] for c in wg]), np.array([c[b] for c in wx]),
                                  np.array([c[b] for c in wt]), blk)
        return out

    def q_pixels(self, w, xi, theta_bar_deg) -> np.ndarray:
        """(n, nb) q at the class's pixels (mu stencils of mu_pixels)."""
        return self.mu_matrix @ self.q_nodes(w, xi, theta_bar_deg)

    def error_check(self, img, mu, nb, n_points=20, seed=0, w_range=(0.0, 0.999)) -> dict:
        """The interpolation's error against the direct q (_sky_q: the sky table of the parameters
        themselves) at n_points random (w per band, xi, theta_bar) inside the grid, at the pixels' mu:
        max |interpolated - direct| / max direct q of the band, the largest over points and bands."""
        from ..physics.params import HapkeParams
        rng = np.random.default_rng(seed)
        err = []
        for _ in range(int(n_points)):
            w = rng.uniform(*w_range, nb)
            xi, tb = rng.uniform(self.xi_lo, self.xi_hi), rng.uniform(self.t_lo, self.t_hi)
            p = HapkeParams(w=w, h=self.h, b0=np.full(nb, self.b0), xi=float(xi), theta_bar_deg=float(tb))
            direct = np.asarray(_sky_q(img, p, mu))
            got = self.q_pixels(w, xi, tb)
            err.append(float(np.max(np.abs(got - direct).max(axis=0) / np.abs(direct).max(axis=0))))
        return {"points": int(n_points), "max_relative_error": max(err), "median_relative_error": float(np.median(err))}


class _OwnSkyBins:
    """The class's geometry bins (bin_geometries) of the observed REFF made with a sky factor that
    follows the parameters (SkyGrid): the pixel set and its bins fixed once (the pixels with a finite,
    non-negative REFF under the first pass's sky factor), the bin means and their 1-sigma (pooled
    within-bin sd / sqrt(count)) recomputed per evaluation, as bin_geometries computes them."""

    def __init__(self, img, lit, ok, i, e, psi, bin_deg, grid):
        self.img, self.lit = img, lit[ok]
        self.mu_matrix = np.ascontiguousarray(grid.mu_matrix[ok])
        inv, m = bin_index(i[ok], e[ok], psi[ok], bin_deg)
        self.inv, self.m = inv, m
        self.counts = np.bincount(inv, minlength=m).astype(np.float64)
        self.mi, self.me, self.mp = (np.bincount(inv, weights=a[ok], minlength=m) / self.counts for a in (i, e, psi))
        self.ok = ok
        # observed_reff = A - B q, A and B fixed per pixel (the same arithmetic)
        self.a = observed_reff(img, self.lit, 0.0)
        self.b = self.a - observed_reff(img, self.lit, 1.0)

    def of(self, q_nodes, cols=slice(None)):
        """(mean REFF (m, nb), 1-sigma (m, nb)) with the sky factor of q_nodes (SkyGrid.q_nodes: at the grid's
        mu nodes, for every band or for the bands `cols` only: then the columns `cols` of both)."""
        v = self.a[:, cols] - self.b[:, cols] * (self.mu_matrix @ q_nodes)
        inv, m, c = self.inv, self.m, self.counts
        mv = np.stack([np.bincount(inv, weights=v[:, b], minlength=m) for b in range(v.shape[1])], -1) / c[:, None]
        dof = c.sum() - m
        s = (np.sqrt(np.sum((v - mv[inv]) ** 2, axis=0) / dof) if dof > 0 else np.std(v, axis=0, ddof=0))
        s = np.maximum(s, 1e-6 * np.maximum(np.abs(mv).max(axis=0), 1e-12))
        return mv, s[None, :] / np.sqrt(c)[:, None]


def _own_sky_fit(grid, ob, img, x_starts, *, h, b0, bands=None, xi=None, bounds_w=None):
    """Minimise the chi-square on the data made with the parameters' own sky factor (interpolated,
    SkyGrid) by scipy least_squares (trust-region reflective, bounds of core.physics.paramspec) from each
    of `x_starts`; the lowest kept. Joint (bands None): x = (w per band, xi, theta_bar). One band b
    (bands=(b,), xi held): x = (w_b, theta_bar_b), the other bands' columns left out (their w and
    theta_bar irrelevant to band b's q). -> (x, chi2, [per start: x0, x, chi2, nfev])."""
    from scipy.optimize import least_squares
    from ..physics import paramspec
    from ..physics.geometry import geometry_from_angles
    from ..physics.hapke import evaluate
    from ..physics.params import HapkeParams
    nb_all = len(img.bands)
    geom = geometry_from_angles(ob.mi, ob.me, ob.mp)
    w_lo, w_hi = paramspec.spec("w").fit.bounds
    xi_lo, xi_hi = paramspec.spec("xi").fit.bounds
    t_lo, t_hi = paramspec.spec("theta_bar_deg").fit.bounds
    if bands is None and xi is not None:          # joint, xi held (settings.fixed): x = (w per band, theta_bar)
        nb = nb_all
        lo, hi = [w_lo] * nb + [t_lo], [w_hi] * nb + [t_hi]

        def unpack(x):
            return np.asarray(x[:nb]), float(xi), float(x[nb])
        cols = slice(None)
    elif bands is None:
        nb = nb_all
        lo, hi = [w_lo] * nb + [xi_lo, t_lo], [w_hi] * nb + [xi_hi, t_hi]

        def unpack(x):
            return np.asarray(x[:nb]), float(x[nb]), float(x[nb + 1])
        cols = slice(None)
    else:
        (b,) = bands
        lo, hi = [w_lo, t_lo], [w_hi, t_hi]
        cols = slice(b, b + 1)

        def unpack(x):
            return np.array([x[0]]), float(xi), float(x[1])

    def resid(x):
        w, xv, tb = unpack(x)
        p = HapkeParams(w=w, h=h, b0=np.full(w.size, b0), xi=xv, theta_bar_deg=tb)
        mv, sig = ob.of(grid.q_nodes(w, xv, tb), cols)
        m = np.asarray(evaluate(p, geom, h_function=img.h_function, quantity="reff").total).reshape(mv.shape)
        return ((m - mv) / sig).ravel()
    last = {}

    def fun(x):
        f = resid(x)
        last["x"], last["f"] = np.array(x, copy=True), f
        return f

    def grouped_jac(x):
        # forward differences with the w of every band stepped at once (w_b moves band b's residuals only,
        # its REFF and its q: residuals are (bin, band) in C order), xi and theta_bar one at a time
        f0 = last["f"] if "x" in last and np.array_equal(last["x"], x) else resid(x)
        hi_a = np.asarray(hi)
        step = 1.4901161193847656e-08 * np.maximum(1.0, np.abs(x))
        step = np.where(x + step > hi_a, -step, step)
        jm = np.empty((f0.size, x.size))
        xs = x.copy()
        xs[:nb] += step[:nb]
        d = (resid(xs) - f0).reshape(-1, nb)
        band = np.zeros((d.shape[0], nb))
        for b in range(nb):
            band[:] = 0.0
            band[:, b] = d[:, b] / step[b]
            jm[:, b] = band.ravel()
        for k in range(nb, x.size):
            xs = x.copy()
            xs[k] += step[k]
            jm[:, k] = (resid(xs) - f0) / step[k]
        return jm
    out = []
    for x0 in x_starts:
        x0 = np.clip(np.asarray(x0, np.float64), np.asarray(lo) + 1e-9, np.asarray(hi) - 1e-9)
        r = (least_squares(fun, x0, jac=grouped_jac, bounds=(lo, hi), x_scale="jac", method="trf")
             if bands is None else least_squares(resid, x0, bounds=(lo, hi), x_scale="jac", method="trf"))
        out.append({"x0": x0.tolist(), "x": r.x.tolist(), "chi2": float(2 * r.cost), "nfev": int(r.nfev)})
    best = min(out, key=lambda d: d["chi2"])
    return np.asarray(best["x"]), best["chi2"], out


def _fit_per_band(meas_of, res, names, settings):
    """Each band's w and theta_bar fitted to its own column of the class's geometry bins, xi (or
    b, c) held at the joint fit `res`'s values (module doc). meas_of(b): the one-band Measurements
    of band b. -> (HapkeParams over all bands with theta_bar_band_deg, [per-band results])."""
    import dataclasses as _dc
    from . import fitting
    from ..physics import paramspec
    d = res.hapke_dict()
    held = dict(settings.fixed)
    for n in paramspec.phase_params(d["phase"]):
        v = np.ravel(d[n])
        held[n] = float(v[0])
    held.pop("theta_bar_deg", None)
    sv = _dc.replace(settings, fit_theta_bar=True, fixed=tuple(held.items()))
    results = [fitting.fit(meas_of(b), sv) for b in range(len(names))]
    joint = _params_of(res)
    # a band whose own data do not constrain its roughness (core.fit.fitting's identifiability
    # diagnostics: unconstrained, poorly constrained, at a bound) keeps the joint fit's w and theta_bar
    own = [bool(r.ok and r.identifiable("theta_bar_deg") and r.identifiable(f"w[{names[b]}]"))
           for b, r in enumerate(results)]
    w = np.array([r.param(f"w[{names[b]}]") if own[b] else float(joint.w[b]) for b, r in enumerate(results)])
    tb = np.array([r.param("theta_bar_deg") if own[b] else joint.theta_bar_deg for b, r in enumerate(results)])
    for b, r in enumerate(results):
        r.extra["per_band_used"] = own[b]
    return joint.replace(w=w, theta_bar_band_deg=tb), results


def fit_class(img, idx, *, name="class", settings=None, bin_deg=BIN_DEG, passes=SKY_PASSES,
              min_pixels=MIN_CLASS_PIXELS, shape_per_band=None, progress=None) -> ClassFit:
    """Fit w per band and the shape parameters of one class to its training pixels `idx` (flat
    indices into `img`; the sunlit ones are used, module doc). settings: core.fit.fitting.FitSettings
    (default IMAGE_FIT_SETTINGS with the image's H function). shape_per_band (default
    SHAPE_PER_BAND): then w and theta_bar refitted band by band, xi held at the joint value (module
    doc). Too few sunlit pixels or geometry bins: SSMCInputError naming the class."""
    from . import fitting
    from . import fit_model
    from .measurements import from_arrays
    t0 = time.perf_counter()
    if settings is None:
        settings = fit_model.FitSettings(h_function=img.h_function, **IMAGE_FIT_SETTINGS)
    lit = sunlit(img, idx)
    if lit.size < min_pixels:
        raise SSMCInputError(f"class {name!r} has {lit.size} sunlit training pixels ({np.asarray(idx).size} in "
                             f"all): at least {min_pixels} are needed to fit it", entry=name, field="training areas")
    i = _flat(img.incidence_deg)[lit].astype(np.float64)
    e = _flat(img.emission_deg)[lit].astype(np.float64)
    psi = _flat(img.azimuth_deg)[lit].astype(np.float64)
    names = tuple(img.bands.names)
    rho = lambert_rho(img, lit)
    q = np.median(rho, axis=0) / math.pi                 # first pass: Lambertian sky factor
    per_band = SHAPE_PER_BAND if shape_per_band is None else bool(shape_per_band)
    res, params, log, nbins, band_results = None, None, [], 0, None
    q_own = None
    held = dict(settings.fixed)
    own_sky = (SELF_CONSISTENT_SKY and np.any(img.sky > 0) and int(passes) > 1 and settings.phase == "hg1"
               and "b0" in held and "h" in held and not settings.specular and settings.fit_theta_bar)
    if own_sky:
        return _fit_class_own_sky(img, lit, i, e, psi, q, name=name, settings=settings, bin_deg=bin_deg,
                                  per_band=per_band, progress=progress, t0=t0, n_idx=np.asarray(idx).size)
    for k in range(max(1, int(passes))):
        q_used = q
        reff, ok, (mi, me, mp, mv, sig, counts, s), meas = _class_bins(img, lit, i, e, psi, q, name, bin_deg)
        nbins = counts.size
        res = fitting.fit(meas, settings)
        params = _params_of(res)
        rec = {"pass": k + 1, "sky_q": "lambertian class median" if k == 0 else "fitted parameters",
               "rmse_reff": float(res.rmse), "chi2_reduced": float(res.chi2_reduced), "bins": int(nbins),
               "within_bin_sd_reff": s.tolist()}
        if per_band:
            def meas_of(b):
                return from_arrays(mi, me, mp, mv[:, b:b + 1], bands=(names[b],), wavelength_um=[float("nan")],
                                   sigma=sig[:, b:b + 1], source=f"{img.source or 'image'} class {name} band {names[b]}")
            params, band_results = _fit_per_band(meas_of, res, names, settings)
            rec["rmse_reff_per_band_shape"] = [float(r.rmse) for r in band_results]
        log.append(rec)
        if progress is not None:
            progress((k + 1) / max(1, passes), f"class {name}: pass {k + 1}, RMSE {res.rmse:.4g} REFF")
        if np.any(img.sky > 0):
            q = q_own = _sky_q(img, params, np.cos(np.radians(e)))
        else:
            break
    # the returned parameters' misfit on the data they were fitted to (the last pass's sky factor) and
    # on the data made with their own sky factor (module doc, "sky factor"): a difference says the
    # sky passes have not settled on a self-consistent point (both recorded, never hidden)
    log[-1]["chi2_fitted_sky"] = class_chi2(img, lit, params, q_used, bin_deg)
    log[-1]["chi2_own_sky"] = (log[-1]["chi2_fitted_sky"] if q_own is None
                               else class_chi2(img, lit, params, q_own, bin_deg))
    # the class's spread: covariance of its pixels' REFF about the fitted model at their own geometry
    from ..physics.geometry import geometry_from_angles
    from ..physics.hapke import evaluate
    model = np.asarray(evaluate(params, geometry_from_angles(i[ok], e[ok], psi[ok]), h_function=img.h_function,
                                quantity="reff").total).reshape(-1, len(names))
    spread = robust_covariance(reff[ok] - model)
    return ClassFit(name=name, result=res, params=params, n_pixels=int(lit.size), n_bins=int(nbins),
                    sky_q=np.asarray(q_used), elapsed_s=time.perf_counter() - t0, passes=log, spread=spread,
                    band_results=band_results, sky_q_own=None if q_own is None else np.asarray(q_own))


def _binned_reff(img, lit, i, e, psi, q, bin_deg):
    """(observed REFF (n, nb), ok mask, bin_geometries of the finite, non-negative ones) of the sunlit
    pixels `lit` with the sky factor q (observed_reff); i, e, psi their angles (deg)."""
    reff = observed_reff(img, lit, q)
    ok = np.all(np.isfinite(reff), axis=1) & np.all(reff >= 0.0, axis=1)
    return reff, ok, bin_geometries(i[ok], e[ok], psi[ok], reff[ok], bin_deg)


def _class_bins(img, lit, i, e, psi, q, name, bin_deg):
    """(observed REFF, ok mask, bins of bin_geometries, Measurements) of the class with the sky factor q;
    too few geometry bins: SSMCInputError naming the class."""
    from .measurements import from_arrays
    names = tuple(img.bands.names)
    reff, ok, b = _binned_reff(img, lit, i, e, psi, q, bin_deg)
    nbins = b[5].size
    if nbins < MIN_CLASS_BINS:
        raise SSMCInputError(f"class {name!r}: its {lit.size} sunlit pixels span only {nbins} geometry bins "
                             f"({bin_deg[0]:g} x {bin_deg[1]:g} x {bin_deg[2]:g} deg in i, e, psi): at least "
                             f"{MIN_CLASS_BINS} are needed for the shape parameters (a flat area has one "
                             "geometry)", entry=name, field="training areas")
    mi, me, mp, mv, sig = b[:5]
    meas = from_arrays(mi, me, mp, mv, bands=names, wavelength_um=[float("nan")] * len(names), sigma=sig,
                       source=f"{img.source or 'image'} class {name}")
    return reff, ok, b, meas


def _fit_class_own_sky(img, lit, i, e, psi, q_lambert, *, name, settings, bin_deg, per_band, progress, t0, n_idx):
    """fit_class with the self-consistent sky factor (module doc, "sky factor"; docs/imagery.md section 2):
    1. the multi-start fit (core.fit.fitting) of the data made with the Lambertian q (the first pass);
    2. SkyGrid of the class (h, b0 held); the chi-square on the data made with the parameters' own
       (interpolated) q minimised from the first pass's distinct multi-start end points (its
       settings.n_starts Latin-hypercube starts, each run to its minimum on the Lambertian data); lowest
       kept (further Latin-hypercube starts of their own cost 40-80 evaluations each: 52 s for the
       benchmark's forest class, over the 30 s target; docs/imagery.md section 2);
    3. the record fit: core.fit.fitting on the data made with the minimum's own q (direct, _sky_q), for
       the uncertainties, correlations and identifiability diagnostics (ClassFit.result; its own
       optimum holds q, so its values may differ from `params` by the sky factor's dependence);
    4. shape per band: _fit_per_band on those data says which bands constrain their own roughness;
       those bands' (w, theta_bar) are refitted on their own-sky objective (xi held at the minimum's),
       from the band fit's and the joint minimum's values.
    The returned parameters' own q (direct) is ClassFit.sky_q and sky_q_own alike."""
    from . import fitting
    from .measurements import from_arrays
    from ..physics.params import HapkeParams
    names = tuple(img.bands.names)
    nb = len(names)
    held = dict(settings.fixed)
    h, b0 = float(held["h"]), float(held["b0"])
    mu = np.cos(np.radians(e))
    _, ok, b1, meas1 = _class_bins(img, lit, i, e, psi, q_lambert, name, bin_deg)
    res1 = fitting.fit(meas1, settings)
    p1 = _params_of(res1)
    log = [{"pass": 1, "sky_q": "lambertian class median", "rmse_reff": float(res1.rmse),
            "chi2_reduced": float(res1.chi2_reduced), "bins": int(b1[5].size), "within_bin_sd_reff": b1[6].tolist()}]
    if progress is not None:
        progress(0.3, f"class {name}: pass 1, RMSE {res1.rmse:.4g} REFF")
    tg = time.perf_counter()
    grid = SkyGrid(img, mu, h=h, b0=b0)
    t_grid = time.perf_counter() - tg
    ob = _OwnSkyBins(img, lit, ok, i, e, psi, bin_deg, grid)
    x1 = np.r_[np.asarray(p1.w, float), float(np.ravel(p1.xi)[0]), float(p1.theta_bar_deg)]
    # the first pass's multi-start end points (its Latin-hypercube starts, each run to its minimum on the
    # Lambertian data), distinct ones only (0.5 deg in theta_bar, 0.05 in xi), the best first
    starts = [x1]
    for st in sorted(res1.starts, key=lambda d: d["cost"]):
        v = st["values"]
        if not np.isfinite(st["cost"]) or any(k not in v for k in ("xi", "theta_bar_deg")):
            continue
        xs = np.r_[[v.get(f"w[{b}]", x1[k]) for k, b in enumerate(names)], v["xi"], v["theta_bar_deg"]]
        if all(abs(xs[nb + 1] - o[nb + 1]) > 0.5 or abs(xs[nb] - o[nb]) > 0.05 for o in starts):
            starts.append(xs)
    if "xi" in held:                              # xi held by the settings: x = (w per band, theta_bar)
        x, chi2_interp, tried = _own_sky_fit(grid, ob, img, [np.r_[st[:nb], st[nb + 1]] for st in starts], h=h,
                                             b0=b0, xi=float(held["xi"]))
        x = np.r_[x[:nb], float(held["xi"]), x[nb]]
    else:
        x, chi2_interp, tried = _own_sky_fit(grid, ob, img, starts, h=h, b0=b0)
    params = HapkeParams(w=x[:nb], h=h, b0=np.full(nb, b0), xi=float(x[nb]), theta_bar_deg=float(x[nb + 1]))
    if progress is not None:
        progress(0.7, f"class {name}: own-sky minimum theta_bar {x[nb + 1]:.2f} deg, xi {x[nb]:+.3f}")
    q_joint = _sky_q(img, params, mu)
    _, _, bq, meas = _class_bins(img, lit, i, e, psi, q_joint, name, bin_deg)
    mi, me, mp, mv, sig, counts, s = bq
    res = fitting.fit(meas, settings)
    rec = {"pass": 2, "sky_q": "own sky factor of the parameters (interpolated, SkyGrid; minimised directly)",
           "rmse_reff": float(res.rmse), "chi2_reduced": float(res.chi2_reduced), "bins": int(counts.size),
           "within_bin_sd_reff": s.tolist(), "grid_s": t_grid, "grid_nodes": dict(SKY_GRID_NODES),
           "starts": tried, "chi2_interpolated_sky": chi2_interp,
           "own_sky_joint": dict(zip([f"w[{b}]" for b in names] + ["xi", "theta_bar_deg"], (float(v) for v in x))),
           "record_fit": {"note": "core.fit.fitting on the data made with the minimum's own sky factor (q held): "
                                  "ClassFit.result, for the uncertainties and diagnostics",
                          "values": dict(zip(res.names, (float(v) for v in res.values)))}}
    band_results = None
    if per_band:
        def meas_of(b):
            return from_arrays(mi, me, mp, mv[:, b:b + 1], bands=(names[b],), wavelength_um=[float("nan")],
                               sigma=sig[:, b:b + 1], source=f"{img.source or 'image'} class {name} band {names[b]}")
        _, band_results = _fit_per_band(meas_of, res, names, settings)
        w, tb = np.asarray(params.w, float).copy(), np.full(nb, params.theta_bar_deg)
        rec["per_band_own_sky"] = []
        for b, r in enumerate(band_results):
            if not r.extra.get("per_band_used", False):
                rec["per_band_own_sky"].append(None)
                continue
            xb, c2, tr = _own_sky_fit(grid, ob, img, [np.r_[r.param(f"w[{names[b]}]"), r.param("theta_bar_deg")],
                                                      np.r_[w[b], tb[b]]], h=h, b0=b0, bands=(b,), xi=float(x[nb]))
            w[b], tb[b] = xb
            rec["per_band_own_sky"].append({"w": float(xb[0]), "theta_bar_deg": float(xb[1]), "chi2": c2})
        params = params.replace(w=w, theta_bar_band_deg=tb)
        rec["rmse_reff_per_band_shape"] = [float(r.rmse) for r in band_results]
    log.append(rec)
    q_own = _sky_q(img, params, mu)
    log[-1]["chi2_fitted_sky"] = class_chi2(img, lit, params, q_own, bin_deg)
    log[-1]["chi2_own_sky"] = log[-1]["chi2_fitted_sky"]
    from ..physics.geometry import geometry_from_angles
    from ..physics.hapke import evaluate
    reff = observed_reff(img, lit, q_own)
    okf = np.all(np.isfinite(reff), axis=1) & np.all(reff >= 0.0, axis=1)
    model = np.asarray(evaluate(params, geometry_from_angles(i[okf], e[okf], psi[okf]), h_function=img.h_function,
                                quantity="reff").total).reshape(-1, nb)
    spread = robust_covariance(reff[okf] - model)
    if progress is not None:
        progress(1.0, f"class {name}: done")
    return ClassFit(name=name, result=res, params=params, n_pixels=int(lit.size), n_bins=int(counts.size),
                    sky_q=np.asarray(q_own), elapsed_s=time.perf_counter() - t0, passes=log, spread=spread,
                    band_results=band_results, sky_q_own=np.asarray(q_own))


def class_chi2(img, lit, params, q, bin_deg=BIN_DEG) -> float:
    """Chi-square (unitless) of HapkeParams `params` on the class's geometry bins (bin_geometries: mean
    REFF and its 1-sigma) of the sunlit pixels `lit`, their observed REFF made with the sky factor q
    ((nb,) or (n, nb), observed_reff): sum over bins and bands of ((model - mean) / sigma)^2."""
    from ..physics.geometry import geometry_from_angles
    from ..physics.hapke import evaluate
    i, e, psi = (_flat(a)[lit].astype(np.float64) for a in (img.incidence_deg, img.emission_deg, img.azimuth_deg))
    mi, me, mp, mv, sig, _, _ = _binned_reff(img, lit, i, e, psi, q, bin_deg)[2]
    m = np.asarray(evaluate(params, geometry_from_angles(mi, me, mp), h_function=img.h_function,
                            quantity="reff").total).reshape(mv.shape)
    return float(np.sum(((m - mv) / sig) ** 2))


def _params_of(res):
    """HapkeParams of a core.fit.fitting result (its own model's conversion)."""
    from ..physics.params import HapkeParams
    d = res.hapke_dict()
    kw = dict(w=np.asarray(d["w"], float), h=float(d["h"]), phase=d["phase"], theta_bar_deg=float(d["theta_bar_deg"]))
    if d["b0"] is not None:
        kw["b0"] = np.broadcast_to(np.asarray(d["b0"], float), kw["w"].shape).copy()
    from ..physics import paramspec
    for n in paramspec.phase_params(d["phase"]):
        kw[n] = float(d[n])
    if d.get("n") is not None:
        kw["n"], kw["s"] = float(d["n"]), float(d["s"])
    return HapkeParams(**kw)


# --- training areas ------------------------------------------------------------------------------

#: a GeoJSON file of training areas is a few polygons: anything larger is not one
MAX_GEOJSON_BYTES = 16 << 20
#: the feature property that names a polygon's class (first found)
CLASS_PROPERTIES = ("class", "name", "label")
#: RFC 7946: a GeoJSON without a "crs" member is WGS 84 longitude / latitude
GEOJSON_DEFAULT_CRS = "EPSG:4326"


@dataclass
class TrainingAreas:
    """Training pixels on the DEM grid: {class name: flat indices}, where they came from, notes."""
    classes: dict
    source: str
    kind: str                      # "geojson" | "class-raster" | "thresholds"
    notes: list = field(default_factory=list)
    areas_m2: dict = field(default_factory=dict)
    crs: str | None = None
    rules: dict = field(default_factory=dict)   # {class: its rule} for strata (thresholds, k-means centroid)


def _ring_inside(px, py, ring):
    """Even-odd crossing test of points (px, py) against one closed ring (m, 2)."""
    x, y = ring[:, 0], ring[:, 1]
    inside = np.zeros(px.shape, bool)
    x2, y2 = np.roll(x, -1), np.roll(y, -1)
    for k in range(ring.shape[0]):
        xa, ya, xb, yb = x[k], y[k], x2[k], y2[k]
        if ya == yb:
            continue
        cross = (ya > py) != (yb > py)
        xi = xa + (py - ya) * (xb - xa) / (yb - ya)
        inside ^= cross & (px < xi)
    return inside


def _polygons(geom, *, file, where):
    """A GeoJSON geometry -> list of polygons (each a list of rings, (m, 2) arrays)."""
    from ..classification import classify_inputs as V
    V.obj(geom, file=file, field=where)
    t = geom.get("type")
    if t not in ("Polygon", "MultiPolygon"):
        raise SSMCInputError(f"geometry type {t!r}: training areas must be Polygon or MultiPolygon (a point or "
                             "line covers no pixels)", file=file, field=f"{where}.type")
    coords = V.array(V.need(geom, "coordinates", file=file, where=f"{where}."), file=file, field=f"{where}.coordinates")
    polys = [coords] if t == "Polygon" else coords
    out = []
    for k, poly in enumerate(polys):
        fld = f"{where}.coordinates" + (f"[{k}]" if t == "MultiPolygon" else "")
        V.array(poly, file=file, field=fld)
        rings = []
        for r, ring in enumerate(poly):
            try:
                a = np.asarray(ring, dtype=np.float64)
            except (TypeError, ValueError):
                a = None
            if a is None or a.ndim != 2 or a.shape[1] < 2 or a.shape[0] < 4 or not np.all(np.isfinite(a)):
                raise SSMCInputError("a ring must be a list of >= 4 finite [x, y] positions (closed)", file=file,
                                     field=f"{fld}[{r}]")
            rings.append(a[:, :2])
        if not rings:
            raise SSMCInputError("a polygon needs an outer ring", file=file, field=fld)
        out.append(rings)
    return out


def _geojson_crs(doc, *, file):
    crs = doc.get("crs")
    if crs is None:
        return GEOJSON_DEFAULT_CRS
    from ..classification import classify_inputs as V
    V.obj(crs, file=file, field="crs")
    props = V.obj(crs.get("properties") or {}, file=file, field="crs.properties")
    name = V.string(V.need(props, "name", file=file, where="crs.properties."), file=file, field="crs.properties.name")
    m = __import__("re").match(r"^urn:ogc:def:crs:(EPSG|OGC)::?([A-Za-z0-9.]+)$", name)
    if m:
        name = "EPSG:4326" if m.group(2) in ("CRS84", "1.3:CRS84") else f"EPSG:{m.group(2)}"
    return name


def read_training_geojson(path, dem, *, class_property=None) -> TrainingAreas:
    """Training polygons (GeoJSON FeatureCollection, parsed) -> pixels of the DEM grid whose cell
    centre lies inside (even-odd rule: holes excluded). Class of a feature: its property
    `class_property` (default the first of CLASS_PROPERTIES). CRS: the file's legacy "crs" member
    or WGS 84 lon/lat (RFC 7946), reprojected to the DEM's CRS through pyproj. Refused (naming the
    file and the feature): not a FeatureCollection, a geometry that is not a polygon, a feature
    without a class, a CRS PROJ cannot read, a feature that covers no DEM cell with elevation
    (outside the image)."""
    from pathlib import Path

    from ..classification import classify_inputs as V
    from ..terrain.georef import crs_transformer, parse_crs, transform_xy
    from ..files.textread import parse_json, read_text
    path = Path(path)
    text = read_text(path, field="--training", what="training areas (GeoJSON)", max_bytes=MAX_GEOJSON_BYTES)
    doc = parse_json(text, file=path)
    V.obj(doc, file=path, field="")
    if doc.get("type") != "FeatureCollection":
        raise SSMCInputError(f"type {doc.get('type')!r}: expected a GeoJSON FeatureCollection", file=path, field="type")
    feats = V.array(V.need(doc, "features", file=path), file=path, field="features")
    if not feats:
        raise SSMCInputError("no features", file=path, field="features")
    crs_name = _geojson_crs(doc, file=path)
    src = parse_crs(crs_name, file=path, field="crs")
    dst = parse_crs(dem.georef.get("crs_wkt") or dem.crs, file=dem.source, field="crs")
    tr = None
    notes = []
    if src is not None and dst is not None and not src.equals(dst):
        tr = crs_transformer(src, dst)
        notes.append(f"training polygons in {crs_name} reprojected to the DEM's {dem.crs} through PROJ")
    x0, y0 = dem.georef["first_centre_src"]
    sx, sy = dem.georef["pixel_size_src"]
    ny, nx = dem.shape
    classes: dict = {}
    areas: dict = {}
    for k, f in enumerate(feats):
        where = f"features[{k}]"
        V.obj(f, file=path, field=where)
        props = V.obj(f.get("properties") or {}, file=path, field=f"{where}.properties")
        keys = (class_property,) if class_property else CLASS_PROPERTIES
        name = next((props[c] for c in keys if c in props), None)
        if not isinstance(name, (str, int)) or isinstance(name, bool) or str(name).strip() == "":
            raise SSMCInputError(f"no class: give the property {' or '.join(keys)} (a string)", file=path,
                                 field=f"{where}.properties")
        name = str(name)
        polys = _polygons(V.need(f, "geometry", file=path, where=f"{where}."), file=path, where=f"{where}.geometry")
        mask = np.zeros((ny, nx), bool)
        for rings in polys:
            rr = []
            for ring in rings:
                if tr is not None:
                    X, Y = transform_xy(tr, ring[:, 0], ring[:, 1])
                    if not (np.all(np.isfinite(X)) and np.all(np.isfinite(Y))):
                        raise SSMCInputError(f"PROJ cannot transform this polygon from {crs_name} to {dem.crs}",
                                             file=path, field=f"{where}.geometry")
                    ring = np.stack([X, Y], -1)
                rr.append(np.stack([(ring[:, 0] - x0) / sx, (y0 - ring[:, 1]) / sy], -1))   # (col, row)
            c0 = max(0, int(np.floor(min(r[:, 0].min() for r in rr))))
            c1 = min(nx, int(np.ceil(max(r[:, 0].max() for r in rr))) + 1)
            r0 = max(0, int(np.floor(min(r[:, 1].min() for r in rr))))
            r1 = min(ny, int(np.ceil(max(r[:, 1].max() for r in rr))) + 1)
            if c0 >= c1 or r0 >= r1:
                continue
            C_, R_ = np.meshgrid(np.arange(c0, c1, dtype=np.float64), np.arange(r0, r1, dtype=np.float64))
            ins = np.zeros(C_.shape, bool)
            for ring in rr:
                ins ^= _ring_inside(C_, R_, ring)
            mask[r0:r1, c0:c1] |= ins
        mask &= dem.valid
        if not mask.any():
            raise SSMCInputError(f"class {name!r}: the polygon covers no DEM cell with elevation (outside the image "
                                 f"{nx} x {ny} px, or in another CRS than {crs_name}?)", file=path,
                                 field=f"{where}.geometry")
        classes[name] = np.union1d(classes.get(name, np.zeros(0, np.int64)), np.flatnonzero(mask))
        areas[name] = areas.get(name, 0.0) + float(mask.sum()) * abs(float(dem.pixel_size_m[0] * dem.pixel_size_m[1]))
    return TrainingAreas(classes=classes, source=str(path), kind="geojson", notes=notes, areas_m2=areas, crs=crs_name)


def read_training_raster(path, dem, *, names=None) -> TrainingAreas:
    """Training classes as a raster of positive integers on the DEM grid (0 or nodata:
    unlabelled; core.terrain.rasters readers): it must be on the DEM's grid exactly (same CRS, shape,
    first cell centre and pixel size: a training raster is drawn on the image; one on another grid
    is refused naming the file and what differs, never resampled). names: {value: class name}."""
    from pathlib import Path

    from ..terrain.rasters import read_geotiff
    from ..files.textread import check_regular_file
    path = Path(path)
    check_regular_file(path, field="--training", what="training class raster")
    arr, g = read_geotiff(path)
    ny, nx = dem.shape
    if tuple(arr.shape) != (ny, nx):
        raise SSMCInputError(f"{arr.shape[1]} x {arr.shape[0]} px, the DEM is {nx} x {ny}: a training raster must be "
                             "on the DEM grid", file=path, field="shape")
    from ..terrain.georef import parse_crs
    a = parse_crs((g.get("extra") or {}).get("crs_wkt") or g.get("crs"), file=path, field="crs") \
        if g.get("crs") not in (None, "LOCAL") else None
    b = parse_crs(dem.georef.get("crs_wkt") or dem.crs, file=dem.source, field="crs") if dem.crs not in (None, "LOCAL") \
        else None
    if (a is None) != (b is None) or (a is not None and not a.equals(b)):
        raise SSMCInputError(f"CRS {g.get('crs')} is not the DEM's {dem.crs}: a training raster must be on the DEM grid",
                             file=path, field="crs")
    fx, fy = dem.georef["first_centre_src"]
    psx, psy = dem.georef["pixel_size_src"]
    tol = 1e-6 * max(abs(psx), abs(psy))
    if abs(g["x0"] - fx) > tol or abs(g["y0"] - fy) > tol:
        raise SSMCInputError(f"first cell centre ({g['x0']:.3f}, {g['y0']:.3f}) is not the DEM's ({fx:.3f}, {fy:.3f}) "
                             f"(off by {g['x0'] - fx:+.3f}, {g['y0'] - fy:+.3f} CRS units): a training raster must be "
                             "on the DEM grid", file=path, field="ModelTiepointTag")
    if abs(abs(g["sx"]) - abs(psx)) > tol or abs(abs(g["sy"]) - abs(psy)) > tol:
        raise SSMCInputError(f"pixel size {abs(g['sx']):g} x {abs(g['sy']):g}, the DEM's {psx:g} x {psy:g}: a training "
                             "raster must be on the DEM grid", file=path, field="ModelPixelScaleTag")
    v = np.asarray(arr)
    if not np.issubdtype(v.dtype, np.integer):
        if not np.all(np.isnan(v) | (v == np.round(v))):
            raise SSMCInputError("class values must be integers", file=path, field="image")
        v = np.nan_to_num(v, nan=0.0)
    v = v.astype(np.int64)
    if g.get("nodata") is not None and math.isfinite(g["nodata"]):
        v = np.where(v == int(g["nodata"]), 0, v)
    if np.any(v < 0):
        raise SSMCInputError(f"negative class value {int(v.min())}: classes are positive integers (0 = unlabelled)",
                             file=path, field="image")
    v = np.where(dem.valid, v, 0).reshape(-1)
    classes, areas = {}, {}
    px = abs(float(dem.pixel_size_m[0] * dem.pixel_size_m[1]))
    for c in np.unique(v[v > 0]):
        nm = str((names or {}).get(int(c), f"class_{int(c)}"))
        classes[nm] = np.flatnonzero(v == c)
        areas[nm] = classes[nm].size * px
    if not classes:
        raise SSMCInputError("no labelled pixel (every value 0 or nodata)", file=path, field="image")
    return TrainingAreas(classes=classes, source=str(path), kind="class-raster", areas_m2=areas, crs=dem.crs)


# --- default strata: stated thresholds ---------------------------------------------------------------

#: the default training strata when none are given (Lambertian terrain-aware reflectance
#: rho = pi (y - L_path) / T / (J cos i vis + E_sky V_d) of the red and near-infrared bands), per
#: scheme: name -> (class of the library entry, rule, NDVI interval (lo, hi] or None for the rules
#: on rho). "ndvi2": forest and one pasture stratum (0.50-0.75); "ndvi3": the vegetation gradient
#: cut into three strata of one cover each (docs/imagery.md section 1: chosen by the strata's own
#: homogeneity on the training pixels, not by the evaluated correlation)
STRATA_SCHEMES = {
    "ndvi2": {
        "forest": ("vegetation", "NDVI > 0.80", (0.80, math.inf)),
        "pasture": ("vegetation", "0.50 < NDVI <= 0.75", (0.50, 0.75)),
        "bare": ("soil", "NDVI <= 0.30 and rho_red > 0.08", None),
        "water": ("water", "NDVI <= 0.30 and rho_nir < 0.05", None),
    },
    "ndvi3": {
        "forest": ("vegetation", "NDVI > 0.80", (0.80, math.inf)),
        "pasture": ("vegetation", "0.50 < NDVI <= 0.65", (0.50, 0.65)),
        "open_forest": ("vegetation", "0.65 < NDVI <= 0.80", (0.65, 0.80)),
        "bare": ("soil", "NDVI <= 0.30 and rho_red > 0.08", None),
        "water": ("water", "NDVI <= 0.30 and rho_nir < 0.05", None),
    },
    "kmeans3": {
        "forest": ("vegetation", "NDVI > 0.50, k-means cluster of the highest centroid NDVI", "kmeans"),
        "open_forest": ("vegetation", "NDVI > 0.50, k-means cluster of the middle centroid NDVI", "kmeans"),
        "pasture": ("vegetation", "NDVI > 0.50, k-means cluster of the lowest centroid NDVI", "kmeans"),
        "bare": ("soil", "NDVI <= 0.30 and rho_red > 0.08", None),
        "water": ("water", "NDVI <= 0.30 and rho_nir < 0.05", None),
    },
}
#: kmeans3: k-means (scipy.cluster.vq.kmeans2, k-means++ start, this seed) of the sunlit NDVI > 0.5
#: pixels in the space of ln rho per band, each band scaled by its standard deviation there; every
#: valid NDVI > 0.5 pixel then goes to its nearest centroid
KMEANS_SEED = 0
KMEANS_NDVI_MIN = 0.50
#: the scheme used when no training areas are given
DEFAULT_STRATA = "ndvi2"
#: the default scheme's strata: name -> (class of the library entry, rule)
STRATA = {k: v[:2] for k, v in STRATA_SCHEMES[DEFAULT_STRATA].items()}
RED_UM = (0.62, 0.70)
NIR_UM = (0.76, 0.90)


def band_index(img, lo_hi, role):
    """Index of the image's band whose centre lies in lo_hi (um); SSMCInputError naming the role."""
    for k, b in enumerate(img.bands):
        if lo_hi[0] <= b.center_um <= lo_hi[1]:
            return k
    raise SSMCInputError(f"no {role} band (centre {lo_hi[0]}-{lo_hi[1]} um) among "
                         f"{', '.join(f'{b.name} {b.center_um:g} um' for b in img.bands)}: the default strata need "
                         "red and near-infrared; give training areas", field="--training")


def ndvi(img) -> np.ndarray:
    """(ny, nx) NDVI of the Lambertian terrain-aware reflectance (STRATA's rho), NaN off valid."""
    red, nir = band_index(img, RED_UM, "red"), band_index(img, NIR_UM, "near-infrared")
    rho = lambert_rho(img, np.arange(img.valid.size)).reshape(img.shape + (len(img.bands),))
    with np.errstate(invalid="ignore", divide="ignore"):
        v = (rho[..., nir] - rho[..., red]) / (rho[..., nir] + rho[..., red])
    return np.where(img.valid, v, np.nan), rho[..., red], rho[..., nir]


def kmeans_strata(img, v, k) -> tuple[np.ndarray, str]:
    """(labels (ny, nx): 0..k-1 in decreasing centroid NDVI, -1 elsewhere; each cluster's rule with its centroid)
    of the valid NDVI > KMEANS_NDVI_MIN pixels: k-means (scipy.cluster.vq.kmeans2, '++' start, seed
    KMEANS_SEED) fitted on the sunlit ones in the space of ln rho (the terrain-aware Lambertian
    reflectance, every band) scaled per band by its standard deviation over them; each pixel then
    goes to its nearest centroid."""
    from scipy.cluster.vq import kmeans2
    flat_v = v.reshape(-1)
    veg = img.valid.reshape(-1) & (flat_v > KMEANS_NDVI_MIN)
    idx = np.flatnonzero(veg)
    rho = lambert_rho(img, idx)
    ok = np.all(rho > 0, axis=1) & np.all(np.isfinite(rho), axis=1)
    idx, rho = idx[ok], rho[ok]
    x = np.log(rho)
    lit = np.isin(idx, sunlit(img, idx))
    mean, sd = x[lit].mean(0), x[lit].std(0)
    z = (x - mean) / sd
    cent, _ = kmeans2(z[lit], int(k), minit="++", seed=KMEANS_SEED)
    d2 = ((z[:, None, :] - cent[None]) ** 2).sum(-1)
    lab = np.argmin(d2, axis=1)
    crho = np.exp(cent * sd + mean)                                      # centroids as rho per band
    red, nir = band_index(img, RED_UM, "red"), band_index(img, NIR_UM, "near-infrared")
    cndvi = (crho[:, nir] - crho[:, red]) / (crho[:, nir] + crho[:, red])
    order = np.argsort(-cndvi)
    rank = np.empty_like(order)
    rank[order] = np.arange(order.size)
    out = np.full(flat_v.shape, -1, np.int64)
    out[idx] = rank[lab]
    rec = [f"k-means cluster {j} of {k} (seed {KMEANS_SEED}, ln rho scaled per band by its SD over the sunlit "
           f"NDVI > {KMEANS_NDVI_MIN} pixels): centroid rho "
           f"{', '.join(f'{b} {crho[c, m]:.4f}' for m, b in enumerate(img.bands.names))} (NDVI {cndvi[c]:.3f})"
           for j, c in enumerate(order)]
    return out.reshape(v.shape), rec


def _pixel_area_m2(img) -> float:
    """Cell area (m^2) of the image's grid from its positions (0 where unknown)."""
    if img.position is None or min(img.shape) < 2:
        return 0.0
    p = np.asarray(img.position, np.float64)
    return float(abs(p[0, 1, 0] - p[0, 0, 0]) * abs(p[1, 0, 1] - p[0, 0, 1]))


def threshold_strata(img, names=None, scheme=None) -> TrainingAreas:
    """The strata of `scheme` (STRATA_SCHEMES; default DEFAULT_STRATA), or its subset `names`, as
    training areas: every valid pixel matching the rule. The thresholds are in the areas' source
    and notes (summary.json's training block, the entries' training_source)."""
    scheme = DEFAULT_STRATA if scheme is None else scheme
    if scheme not in STRATA_SCHEMES:
        raise SSMCInputError(f"unknown strata scheme {scheme!r} (known: {', '.join(STRATA_SCHEMES)})",
                             field="--strata")
    table = STRATA_SCHEMES[scheme]
    v, red, nir = ndvi(img)
    rules = {"bare": (v <= 0.30) & (red > 0.08), "water": (v <= 0.30) & (nir < 0.05)}
    notes = []
    rules_text = {n: t[1] for n, t in table.items()}
    for n, (_, _, iv) in table.items():
        if isinstance(iv, tuple):
            rules[n] = (v > iv[0]) & (v <= iv[1])
    km = [n for n, t in table.items() if t[2] == "kmeans"]
    if km:
        lab, rec = kmeans_strata(img, v, len(km))
        for j, n in enumerate(km):                   # clusters in decreasing centroid NDVI
            rules[n] = lab == j
            rules_text[n] = rec[j]
        notes.append("k-means strata (core.fit.imagefit.kmeans_strata): "
                     + "; ".join(f"{n}: {rules_text[n]}" for n in km))
    classes, areas = {}, {}
    px = _pixel_area_m2(img)
    for n in (names or table):
        m = rules[n] & img.valid
        if m.any():
            classes[n] = np.flatnonzero(m)
            areas[n] = classes[n].size * px
    return TrainingAreas(classes=classes, source=f"thresholds ({scheme}): " +
                         "; ".join(f"{n}: {table[n][1]}" for n in classes), kind="thresholds", areas_m2=areas,
                         rules={n: rules_text[n] for n in classes},
                         notes=notes + [f"no training areas given: the classes are the default strata (core.fit."
                                        f"imagefit.STRATA_SCHEMES[{scheme!r}], NDVI of the terrain-aware Lambertian "
                                        "reflectance)"])


# --- learned entries ----------------------------------------------------------------------------------

#: codes of the entries learned from an image: LEARNED_CODE_BASE + k (k = 0, 1, ... in class order)
LEARNED_CODE_BASE = 30001
KLASS_KEYWORDS = (("water", "water"), ("bare", "soil"), ("soil", "soil"), ("rock", "rock"), ("sand", "sand"),
                  ("road", "pavement"), ("urban", "man-made"), ("roof", "roofing"), ("snow", "snow"))


def klass_of(name, w, img) -> str:
    """The library class of a learned entry: STRATA's, a keyword of the name, else from the
    fitted w (near-infrared over red above 2: vegetation, near-infrared w < 0.1: water, soil)."""
    for table in STRATA_SCHEMES.values():
        if name in table:
            return table[name][0]
    low = name.lower()
    for key, k in KLASS_KEYWORDS:
        if key in low:
            return k
    try:
        red, nir = band_index(img, RED_UM, "red"), band_index(img, NIR_UM, "near-infrared")
    except SSMCInputError:
        return "soil"
    if w[nir] > 2.0 * w[red]:
        return "vegetation"
    return "water" if w[nir] < 0.1 else "soil"


def product_info(img) -> dict:
    """Sensor, scene id and acquisition date/time of the image (core.sensing.imagery's meta), where known."""
    prod = (img.meta or {}).get("product") or {}
    keys = ("spacecraft", "sensor", "scene_id", "date", "time_utc")
    return {k: prod[k] for k in keys if k in prod and prod[k] is not None}


def entry_for(cf: ClassFit, img, areas: TrainingAreas, code: int, *, scene=None) -> dict:
    """A library entry (core.fit.fit_report.library_entry: schema v1, provenance per parameter) of a
    class fit, with the image provenance in its metadata: sensor, date, scene, training area
    (source, kind, area m^2), pixel counts, the geometry bins, the sky passes and the class's
    spread (REFF covariance, flat row-major, used by core.classification.goodness)."""
    from .fit_report import library_entry
    info = product_info(img)
    where = info.get("scene_id") or (scene or img.source or "image")
    e = library_entry(cf.result, code=code, name=f"{cf.name} ({where})"[:120], klass=klass_of(cf.name, cf.params.w, img),
                      description=(f"Learned from the image {where} ({', '.join(str(v) for v in info.values())}): "
                                   f"training class {cf.name!r} ({areas.kind}), {cf.n_pixels} sunlit pixels in "
                                   f"{cf.n_bins} geometry bins; w per band ({', '.join(img.bands.names)}) valid "
                                   "for this sensor's bands only."))
    md = e["metadata"]
    md.update({"image_source": str(img.source), "image_sensor": str(info.get("sensor", "")),
               "image_spacecraft": str(info.get("spacecraft", "")), "image_scene_id": str(info.get("scene_id", "")),
               "image_date_acquired": str(info.get("date", "")),
               "image_time_utc": str(info.get("time_utc", "")),
               "training_source": str(areas.source)[:400], "training_kind": areas.kind,
               "training_class": cf.name, "training_rule": str(areas.rules.get(cf.name, ""))[:1000],
               "training_area_m2": float(areas.areas_m2.get(cf.name, 0.0)),
               "training_pixels": int(areas.classes[cf.name].size), "training_sunlit_pixels": int(cf.n_pixels),
               "training_geometry_bins": int(cf.n_bins), "training_bin_deg": list(BIN_DEG),
               "fit_sky_passes": [f"pass {p['pass']}: sky q from {p['sky_q']}, RMSE {p['rmse_reff']:.4g}"
                                  for p in cf.passes],
               "image_spread_reff_cov": [float(x) for x in np.ravel(cf.spread)],
               "image_bands": list(img.bands.names), "fit_elapsed_s": float(cf.elapsed_s)})
    rec = cf.per_band_record()
    if rec:
        _per_band_entry(e, rec)
    return e


def _per_band_entry(e, rec):
    """The per-band shape of a class (ClassFit.per_band_record) into its library entry: w and
    theta_bar_band_deg as named bands with their provenance (uncertainty: the largest band
    1-sigma; flags of any band in the reasoning), the joint theta_bar_deg kept as the one value for
    consumers that hold one (stated), per-band sigma / correlation / RMSE / warnings in metadata
    (-1 where a sigma is not finite: a parameter at a bound or unconstrained)."""
    names = [r["band"] for r in rec]
    prm, prov, md = e["params"], e["provenance"], e["metadata"]
    src = prov["w"]["source"]

    def finite(v):
        return float(v) if math.isfinite(v) else -1.0

    joint_bands = [r["band"] for r in rec if r["used"] != "this band's fit"]
    kept = (f"; bands whose own fit does not constrain the roughness keep the joint fit's w and theta_bar: "
            f"{', '.join(joint_bands)}" if joint_bands else "")

    def pv(key, what, sig):
        p = {"source": src, "nominal": False,
             "method": (f"{what}, per band: least-squares fit (core.fit.fitting) of w and theta_bar to each "
                        f"band's own geometry bins (one band at a time, xi held at the class's joint fit value, "
                        f"b0 and h as in the joint fit){kept}")}
        ok = [x for x in sig if math.isfinite(x)]
        if ok and len(ok) == len(sig):
            p["uncertainty"] = float(max(ok))
        flags = [f"{r['band']}: {d}" for r in rec for d in r["diagnostics"]]
        if not (ok and len(ok) == len(sig)) or flags:
            p["reasoning"] = ("Per-band fit diagnostics: " + ("; ".join(flags) if flags else "") +
                              ("" if ok and len(ok) == len(sig) else " (a 1-sigma is not finite: at a bound or "
                               "unconstrained; per-band sigma in metadata.fit_per_band_*_sigma, -1 there)"))[:2000]
        return p
    prm["w"] = {"bands": {b: float(r["w"]) for b, r in zip(names, rec)}}
    prov["w"] = pv("w", "single-scattering albedo", [r["w_sigma"] for r in rec])
    prm["theta_bar_band_deg"] = {"bands": {b: float(r["theta_bar_deg"]) for b, r in zip(names, rec)}}
    prov["theta_bar_band_deg"] = pv("theta_bar_band_deg", "mean slope angle (deg), an effective roughness of each "
                                    "band", [r["theta_bar_deg_sigma"] for r in rec])
    tp = dict(prov.get("theta_bar_deg", {}))
    if tp:
        tp["method"] = (str(tp.get("method", "")) + "; the joint fit's one value over all bands, used only by a "
                        "consumer that holds one mean slope per material: theta_bar_band_deg replaces it band by "
                        "band")[:2000]
        prov["theta_bar_deg"] = tp
    md.update({"fit_shape": "per band (w and theta_bar per band, xi joint; a band whose roughness its own data do "
                            "not constrain keeps the joint fit's w and theta_bar)",
               "fit_per_band_source": [f"{r['band']}: {r['used']}" for r in rec],
               "fit_per_band_w_sigma": [finite(r["w_sigma"]) for r in rec],
               "fit_per_band_theta_bar_deg_sigma": [finite(r["theta_bar_deg_sigma"]) for r in rec],
               "fit_per_band_corr_w_theta_bar": [finite(r["corr_w_theta_bar"]) for r in rec],
               "fit_per_band_rmse_reff": [finite(r["rmse_reff"]) for r in rec],
               "fit_per_band_diagnostics": [f"{r['band']}: {d}" for r in rec for d in r["diagnostics"]]})


def learn(img, areas: TrainingAreas, *, settings=None, code_base=LEARNED_CODE_BASE, skip_unfittable=False,
          shape_per_band=None, progress=None):
    """Fit every class of `areas` (core.fit.imagefit.fit_class) -> (fits, entries, skipped): entries
    are library-entry dicts (entry_for), codes code_base + k in the classes' order. A class that
    cannot be fitted (too few sunlit pixels or geometries) raises SSMCInputError naming it, or is
    skipped with its reason when skip_unfittable (the default strata)."""
    fits, entries, skipped = [], [], []
    for k, (name, idx) in enumerate(areas.classes.items()):
        try:
            cf = fit_class(img, idx, name=name, settings=settings, shape_per_band=shape_per_band, progress=progress)
        except SSMCInputError as exc:
            if not skip_unfittable:
                raise SSMCInputError(exc.message, file=areas.source if areas.kind != "thresholds" else None,
                                     entry=name, field=exc.field) from None
            skipped.append((name, exc.message))
            continue
        fits.append(cf)
        entries.append(entry_for(cf, img, areas, code_base + k))
    return fits, entries, skipped


def spread_of(entry) -> np.ndarray | None:
    """The (nb, nb) REFF covariance a learned entry carries (metadata image_spread_reff_cov), or None."""
    md = entry.metadata if hasattr(entry, "metadata") else entry.get("metadata", {})
    v = md.get("image_spread_reff_cov")
    if not v:
        return None
    a = np.asarray(v, np.float64)
    n = int(round(math.sqrt(a.size)))
    if n * n != a.size or not np.all(np.isfinite(a)):
        src = getattr(entry, "source_file", None)
        raise SSMCInputError(f"{a.size} values: not a square covariance", file=src, entry=getattr(entry, "code", None),
                             field="metadata.image_spread_reff_cov")
    return a.reshape(n, n)


# --- path radiance refined by the terrain ---------------------------------------------------------

#: alternations of (fit the classes, re-estimate the path radiance) in learn_with_path_radiance
PATH_ITERATIONS = 2
#: the darkest-pixel quantile that bounds the path radiance from above (L_path <= that radiance)
PATH_UPPER_QUANTILE = 1.0e-4


def path_radiance_step(img, fits, areas) -> tuple[np.ndarray, dict]:
    """One Gauss-Newton step for the per-band path radiance L_path given the class fits.

    Per band b, over the sunlit training pixels p of every fitted class c: the ground term of the
    model g_p = m_c,b(p) - L_path,b (T [J r + E_sky q V_d], W m^-2 sr^-1 um^-1) varies with the
    slope's illumination, the path radiance does not; linear least squares of

        y_p - L_path,b = alpha_c g_p + dL_b        (alpha_c per class: the class's brightness scale)

    separates the additive dL_b from the multiplicative ground signal, as the C-correction's
    regression on cos i does, with the physical model's shape in place of cos i. Returns (the new
    L_path clipped to [0, the PATH_UPPER_QUANTILE radiance of the band's valid pixels], record)."""
    from ..classification.classify import Candidates, predict_hapke
    nb = len(img.bands)
    codes = list(range(len(fits)))
    cands = Candidates(codes=codes, params={k: cf.params for k, cf in enumerate(fits)})
    from ..classification.classify import _sky_tables
    tables = _sky_tables(cands, img.h_function) if np.any(img.sky > 0) else None
    rows_y, rows_g, rows_c = [], [], []
    for k, cf in enumerate(fits):
        lit = sunlit(img, areas.classes[cf.name])
        m = predict_hapke(img, Candidates(codes=[k], params={k: cf.params}), lit,
                          None if tables is None else {k: tables[k]})[:, 0, :]
        rows_y.append(img.radiance.reshape(-1, nb)[lit].astype(np.float64) - img.path_radiance)
        rows_g.append(m - img.path_radiance)
        rows_c.append(np.full(lit.size, k))
    y = np.concatenate(rows_y)
    g = np.concatenate(rows_g)
    cl = np.concatenate(rows_c)
    new = img.path_radiance.astype(np.float64).copy()
    upper = np.array([float(np.quantile(img.radiance[..., b][img.valid], PATH_UPPER_QUANTILE)) for b in range(nb)])
    delta = np.zeros(nb)
    for b in range(nb):
        A = np.zeros((y.shape[0], len(fits) + 1))
        A[np.arange(y.shape[0]), cl] = g[:, b]
        A[:, -1] = 1.0
        sol, *_ = np.linalg.lstsq(A, y[:, b], rcond=None)
        delta[b] = sol[-1]
    new = np.clip(img.path_radiance + delta, 0.0, np.maximum(upper, 0.0))
    rec = {"delta_w_m2_sr_um": delta.tolist(), "upper_w_m2_sr_um": upper.tolist(), "path_radiance_w_m2_sr_um": new.tolist()}
    return new, rec


def learn_with_path_radiance(img, areas, *, iterations=PATH_ITERATIONS, settings=None, code_base=LEARNED_CODE_BASE,
                             skip_unfittable=False, shape_per_band=None, progress=None):
    """learn() alternated with path_radiance_step (`iterations` times), then learned once more
    with the final path radiance. The image's path_radiance is replaced (a copy of the Image is
    returned) and every value is recorded: (img, fits, entries, skipped, record).

    The alternation fits each class with one shape for all bands (shape_per_band=False): an
    additive path radiance and a band's own roughness both change how strongly that band's
    radiance follows the illumination, so with a roughness per band the offset loses the leverage
    that separates it (measured on a synthetic class: tests/core/test_imginv_learn.py); the path
    radiance is a property of the atmosphere, estimated with the more constrained model, and the
    last fit, with the final path radiance, has the shape asked for (shape_per_band, default
    SHAPE_PER_BAND)."""
    import dataclasses
    img = dataclasses.replace(img)                     # the caller's Image is left as it was
    first = img.path_radiance.astype(np.float64).copy()
    steps = []
    n_it = max(0, int(iterations))
    final_shape = SHAPE_PER_BAND if shape_per_band is None else bool(shape_per_band)
    fits, entries, skipped = learn(img, areas, settings=settings, code_base=code_base,
                                   skip_unfittable=skip_unfittable, shape_per_band=final_shape if n_it == 0 else False,
                                   progress=progress)
    for k in range(n_it):
        if not fits:
            break
        lp, rec = path_radiance_step(img, fits, areas)
        steps.append(rec)
        img = dataclasses.replace(img, path_radiance=lp)
        fits, entries, skipped = learn(img, areas, settings=settings, code_base=code_base,
                                       skip_unfittable=skip_unfittable,
                                       shape_per_band=final_shape if k == n_it - 1 else False, progress=progress)
    record = {"method": "terrain leverage (core.fit.imagefit.path_radiance_step): per band, least squares of the "
                        "training pixels' radiance on the class models' ground term (a scale per class) plus one "
                        "additive path radiance, alternated with the class fits (one shape for all bands in the "
                        "alternation; the last fit with the final path radiance: "
                        + ("w and theta_bar per band)" if final_shape else "one shape)"),
              "initial_w_m2_sr_um": first.tolist(), "final_w_m2_sr_um": img.path_radiance.tolist(),
              "iterations": steps, "unit": "W m^-2 sr^-1 um^-1"}
    img.meta = {**(img.meta or {}), "path_radiance_refined": record}
    return img, fits, entries, skipped, record
