"""Issue #25 item 22: the classifier's confidence is calibrated at mixed pixels, on scenes made for
this test only (no other test uses them; their terrain, sun, view and classes are their own), for
any noise draw.

Rationale: a confidence c means "right with probability c". On a scene whose pixels straddle
class edges the pure-candidate classifier gave c >= 0.999 to boundary pixels that were right 59-74 %
of the time. The fix (core.classification.classify, "Mixed pixels" in docs/classify.md) lets two-class mixtures
compete with the pure candidates under priors estimated from the image. Scene seeds: 20251225 was
the first run of this test, and it failed the first design (pair priors from the class abundances:
3 wrong labels in the boundary pixels' [0.99, 0.999) bin, 0.11 expected), which led to per-pair
priors; 7310 is a hold-out drawn after that change; HELDOUT_SEED was drawn (secrets.randbelow)
after the check below was settled and run once: its 10 cases passed every calibration check at
the first run; two content minima of the test (boundary pixels at >= 0.999, flagged pixels), set
for SNR 100, were lowered after it (SNR 20 has fewer of both); unchanged since.

The scene: a ridged terrain (three 1 - |sin| ridge trains, slopes 0-80 deg, self-shadowed slopes),
10 bands, an oblique view (so the flat nadir subset is empty), five library classes on Voronoi
cells whose edges cut the pixels anywhere: each pixel is 5 x 5 sub-samples, its radiance the
area-weighted mean of the sub-samples' radiance (core.classification.classify.predict_hapke at the pixel's
geometry: the render's own forward model), then core.sensing.noise at SNR 100 or 20 with NOISE_SEEDS (five
draws each). Truth: the pixel's majority class (pixels whose plurality is tied have no majority and
are left out). Candidates: all 16 library entries.

Expected behaviour, computed here independently of core.classification.classify's own summary: per confidence bin
the number of wrong labels is what the confidences predict. If the confidences c_i of a bin's
pixels are calibrated, the count of wrong labels is Poisson-binomial (independent Bernoulli with
p_i = 1 - c_i); the observed count must lie inside both tails at ALPHA each (exact distribution by
recursion). A posterior probability is calibrated conditionally on what the classifier sees, so the
subsets checked both ways are functions of each pixel's own data: all pixels, the pixels the
classifier flags as mixed (P(mixed) >= 1/2) and those it does not, the sunlit and the shadowed
pixels. The pixels whose footprint truly holds two classes are a subset chosen by the truth: a
calibrated posterior is not calibrated inside it (a pixel that is pure class k with probability
0.9 and a mixture with 0.1 is always wrong when it is labelled k and chosen because it is a
mixture), and the check of the first version of this test (both tails inside that subset) failed
1-2 of 4 cases for most noise seeds although every data-defined subset passes. What calibration
does imply there is a bound: the wrong labels of boundary pixels in a bin are at most the wrong
labels of all the bin's pixels, so their count must not exceed the upper tail of the bin's
Poisson-binomial over all its pixels ("boundary <= all", one-sided). That is the issue's
">= 0.999 on class boundaries are 74 % right", and the pure-candidate classifier fails it (32-55
wrong where 0.03-0.04 are expected).

Family-wise false-alarm rate: per case (scene x SNR x noise seed) 5 subsets x 7 bins x 2 tails + 7
one-sided bounds = TESTS_PER_CASE tail tests; ALPHA = FAMILY_ALPHA / (cases x TESTS_PER_CASE), so by
Bonferroni a calibrated classifier fails any case of the whole file with probability <= FAMILY_ALPHA
= 1 %. The check keeps its power (test_calibration_pure_candidate_classifier_fails_the_same_check).
That is also what a calibrated ">= 0.999" means for the sample size: with n such pixels the
expected number wrong is sum(1 - c_i) (< 0.2 here), and k wrong are allowed while P(X >= k) >=
ALPHA.
"""
from __future__ import annotations

import dataclasses
import math
import types

import numpy as np
import pytest

from ssmc_addon.core.classification import classify as C
from ssmc_addon.core.sensing import noise
from ssmc_addon.core.materials.library import load_library
from ssmc_addon.core.files.outputs import geometry_layers
from ssmc_addon.core.sensing.sensor import preset_specs, to_bandset

SCENE_CODES = [2, 4, 7, 8, 10]
SUB = 5                                     # sub-samples per pixel side
BINS = (0.0, 0.5, 0.8, 0.9, 0.95, 0.99, 0.999, 1.0)
#: scene seeds: the first run, the first hold-out, the hold-out drawn after this check (module doc)
HELDOUT_SEED = 217636
SCENE_SEEDS = (20251225, 7310, HELDOUT_SEED)
SNRS = (100.0, 20.0)
#: noise seeds of core.sensing.noise per (scene, SNR): 1000 + SNR (the first version's draw) and four more
NOISE_SEEDS = (None, 2000, 3000, 4000, 5000)
#: the data-defined subsets checked both ways (`_calibration_failures`)
SUBSETS = ("all", "flagged mixed", "flagged pure", "sunlit", "shadowed")
TESTS_PER_CASE = len(SUBSETS) * (len(BINS) - 1) * 2 + (len(BINS) - 1)
FAMILY_ALPHA = 0.01
ALPHA = FAMILY_ALPHA / (len(SCENE_SEEDS) * len(SNRS) * len(NOISE_SEEDS) * TESTS_PER_CASE)


def ridged_scene(seed, shape=(44, 60)):
    rng = np.random.default_rng(seed)
    ny, nx = shape
    bands = to_bandset(preset_specs("multispectral"))
    nb = len(bands)
    dirs, lam = rng.uniform(0, np.pi, 3), rng.uniform(12, 28, 3)
    ph, amp = rng.uniform(0, 2 * np.pi, 3), rng.uniform(3, 8, 3)

    def z(x, y):
        out = 0.0
        for d, w, p, a in zip(dirs, lam, ph, amp):
            out = out + a * (1 - np.abs(np.sin(2 * np.pi * (x * np.cos(d) + y * np.sin(d)) / w + p))) ** 1.5
        return out
    yy, xx = np.mgrid[0:ny, 0:nx].astype(float)
    X, Y = xx + 0.5, -(yy + 0.5)                                    # 1 m pixels, +Y north
    h = 1e-4
    zx = (z(X + h, Y) - z(X - h, Y)) / (2 * h)
    zy = (z(X, Y + h) - z(X, Y - h)) / (2 * h)
    nrm = np.stack([-zx, -zy, np.ones_like(zx)], -1)
    nrm /= np.linalg.norm(nrm, axis=-1, keepdims=True)
    saz, sel, vz, vaz = (math.radians(a) for a in (200.0, 35.0, 30.0, 60.0))
    to_sun = np.array([math.sin(saz) * math.cos(sel), math.cos(saz) * math.cos(sel), math.sin(sel)])
    to_view = np.array([math.sin(vz) * math.sin(vaz), math.sin(vz) * math.cos(vaz), math.cos(vz)])
    g = geometry_layers(nrm, np.stack([X, Y, z(X, Y)], -1), to_sun, to_view=to_view)
    i, e = g["geometry.incidence_deg"], g["geometry.emission_deg"]
    # classes on Voronoi cells of random sites, sampled SUB x SUB per pixel
    ns = 20
    sx, sy = rng.uniform(0, nx, ns), rng.uniform(0, ny, ns)
    site_class = rng.integers(0, len(SCENE_CODES), ns)
    off = (np.arange(SUB) + 0.5) / SUB
    SX, SY = np.meshgrid((np.arange(nx)[:, None] + off).reshape(-1), (np.arange(ny)[:, None] + off).reshape(-1))
    sub = site_class[np.argmin((SX[..., None] - sx) ** 2 + (SY[..., None] - sy) ** 2, axis=-1)]
    sub = sub.reshape(ny, SUB, nx, SUB).transpose(0, 2, 1, 3).reshape(ny, nx, SUB * SUB)
    frac = np.stack([(sub == k).mean(-1) for k in range(len(SCENE_CODES))], -1)           # (ny, nx, 5)
    top = np.sort(frac, -1)
    majority = top[..., -1] > top[..., -2]                          # a unique plurality class
    truth = np.asarray(SCENE_CODES)[np.argmax(frac, -1)]
    img = C.Image(radiance=np.zeros((ny, nx, nb)), incidence_deg=i, emission_deg=e,
                  azimuth_deg=np.nan_to_num(g["geometry.azimuth_deg"]), sun_visibility=(i < 90).astype(float),
                  sky_view=0.5 * (1 + nrm[..., 2]), valid=e < 85, bands=bands, direct=np.linspace(1450, 320, nb),
                  sky=np.linspace(160, 12, nb), transmittance=np.linspace(0.85, 0.93, nb),
                  path_radiance=np.linspace(7, 1.5, nb), noise=None, sun_zenith_deg=55.0, normal_z=nrm[..., 2])
    return img, frac, truth, majority


@pytest.fixture(scope="module", params=SCENE_SEEDS)
def scene(request):
    img, frac, truth, majority = ridged_scene(request.param)
    cands, _ = C.candidates_from_library(load_library(), img.bands)
    tables = C._sky_tables(cands, img.h_function)
    m = C.predict_hapke(img, cands, np.arange(truth.size), tables)
    cols = [cands.codes.index(c) for c in SCENE_CODES]
    clean = np.einsum("pk,pkb->pb", frac.reshape(-1, len(SCENE_CODES)), m[:, cols]).reshape(img.radiance.shape)
    return img, frac, truth, majority, cands, tables, clean


def _noisy(scene, snr, seed=None):
    """A copy of the scene's image with core.sensing.noise at `snr` (noise seed `seed`, None: 1000 + snr)."""
    img, frac, truth, majority, cands, tables, clean = scene
    nm = noise.model_for({"enabled": True, "snr": snr, "seed": 1000 + int(snr) if seed is None else int(seed)},
                         img.bands, img.direct)
    return dataclasses.replace(img, radiance=noise.apply(clean, nm), noise=nm)


def poisson_binomial_tails(p, k):
    """(P(X <= k), P(X >= k)) for X the number of successes of independent Bernoulli(p_i)."""
    dist = np.zeros(k + 2)                  # P(X = 0..k), and P(X > k) in the last cell
    dist[0] = 1.0
    for pi in np.asarray(p, float):
        new = dist * (1.0 - pi)
        new[1:] += dist[:-1] * pi
        new[-1] += dist[-1] * pi
        dist = new
    return float(dist[:k + 1].sum()), float(dist[k:].sum())


def _right(r, truth):
    """Group-lenient correctness, from the result's groups (independent of core.classification.classify's report)."""
    ok = r.label == truth
    for k, g in enumerate(r.groups):
        ok |= (r.label == C.GROUP_LABEL_BASE + k) & np.isin(truth, g)
    return ok


def _bin_failures(conf, right, subsets, boundary, alpha=ALPHA):
    """(failures, rows): per confidence bin (BINS) and subset ({name: mask}) the row (subset, lo,
    hi, pixels, expected wrong, wrong), failing where the count is outside either Poisson-binomial
    tail at `alpha`; and, where `boundary` is a mask, per bin the one-sided bound of those pixels
    ("boundary <= all", lo, hi, boundary pixels, expected wrong over all the bin's pixels of the
    first subset, wrong boundary pixels), failing where that count is in the upper tail."""
    fails, rows = [], []
    use = next(iter(subsets.values()))
    for k, (lo, hi) in enumerate(zip(BINS[:-1], BINS[1:])):
        in_bin = (conf >= lo) & ((conf <= hi) if k == len(BINS) - 2 else (conf < hi))
        for name, sub in subsets.items():
            sel = sub & in_bin
            n = int(sel.sum())
            if not n:
                continue
            wrong = int(n - right[sel].sum())
            le, ge = poisson_binomial_tails(1.0 - conf[sel], wrong)
            row = (name, lo, hi, n, round(float(np.sum(1.0 - conf[sel])), 2), wrong)
            rows.append(row)
            if le < alpha or ge < alpha:
                fails.append(row)
        if boundary is None:
            continue
        sel = use & in_bin
        wrong_b = int(np.sum(boundary & in_bin & ~right))
        _le, ge = poisson_binomial_tails(1.0 - conf[sel], wrong_b)
        row = ("boundary <= all", lo, hi, int(np.sum(boundary & in_bin)), round(float(np.sum(1.0 - conf[sel])), 2),
               wrong_b)
        rows.append(row)
        if ge < alpha:
            fails.append(row)
    return fails, rows


def _calibration_failures(r, img, frac, truth, majority, alpha=ALPHA):
    """`_bin_failures` of a classify Result over the SUBSETS (module doc) and the boundary pixels'
    bound."""
    right = _right(r, truth)
    conf = np.asarray(r.confidence, float)
    use = img.valid & majority & (r.label != C.NODATA)
    flagged = np.zeros(use.shape, bool) if r.mixed is None else np.asarray(r.mixed) >= 0.5
    lit = np.asarray(img.sun_visibility) > 0
    subs = dict(zip(SUBSETS, (use, use & flagged, use & ~flagged, use & lit, use & ~lit)))
    return _bin_failures(conf, right, subs, use & (frac.max(-1) < 1.0), alpha)


@pytest.mark.parametrize("noise_seed", NOISE_SEEDS)
@pytest.mark.parametrize("snr", SNRS)
def test_calibration_confidence_is_calibrated_at_mixed_pixels(scene, snr, noise_seed):
    img, frac, truth, majority, cands, tables, _clean = scene
    img = _noisy(scene, snr, noise_seed)
    r = C.classify(img, cands, tables=tables)
    fails, rows = _calibration_failures(r, img, frac, truth, majority)
    assert not fails, (fails, rows)
    boundary = img.valid & majority & (frac.max(-1) < 1.0)
    assert boundary.sum() > 150                                     # the scene has mixed pixels to test
    # the top bin has boundary pixels for the bound to bite on, and the flagged subset is not empty
    # (minima over the 30 cases: 8 and 19, at SNR 20; 55 and 75 at SNR 100)
    assert np.sum(boundary & (r.confidence >= 0.999)) >= 5
    assert np.sum(img.valid & majority & (r.mixed >= 0.5)) >= 15


def test_calibration_pure_candidate_classifier_fails_the_same_check(scene):
    """The check has power: the classifier before the fix (pure candidates, equal priors) fails
    it at SNR 100, at confidence >= 0.999 over all pixels and by the boundary pixels' bound."""
    img, frac, truth, majority, cands, tables, _clean = scene
    img = _noisy(scene, 100.0)
    r = C.classify(img, cands, tables=tables, mixtures=False)
    assert r.mixed is None and r.priors is None
    fails, _rows = _calibration_failures(r, img, frac, truth, majority)
    failed = [f[:3] for f in fails]
    assert ("all", 0.999, 1.0) in failed and ("boundary <= all", 0.999, 1.0) in failed, fails


def test_calibration_mixed_flag_and_priors(scene):
    """The mixed flag P(mixed) is > 1/2 on most pixels that are clearly mixed (minority class >= 0.3
    of the area: tens of noise sigmas from any pure class where the sun shines) and < 1/2 on most
    pure pixels; the EM priors put every scene class above every class the scene lacks."""
    img, frac, truth, majority, cands, tables, _clean = scene
    img = _noisy(scene, 100.0)
    r = C.classify(img, cands, tables=tables)
    v = img.valid
    minority = 1.0 - frac.max(-1)
    assert np.mean(r.mixed[v & (minority >= 0.3)] > 0.5) > 0.5
    assert np.mean(r.mixed[v & (minority == 0.0)] < 0.5) > 0.5
    pi = dict(zip(cands.codes, r.priors["pure"]))
    assert min(pi[c] for c in SCENE_CODES) > max(p for c, p in pi.items() if c not in SCENE_CODES)
    assert abs(r.priors["mixture"] - sum(r.priors["pairs"])) < 1e-12
    assert abs(sum(r.priors["pure"]) + r.priors["mixture"] - 1.0) < 1e-9


def test_calibration_truth_chosen_subset_is_not_calibrated_even_for_the_exact_posterior():
    """Why the boundary pixels get a bound and not the two-tailed check (module doc): pixels drawn
    from a known model whose exact posterior is the confidence pass the check over all pixels and
    the bound, yet fail the two-tailed check inside the subset chosen by the truth (the mixtures).
    One band, noise sd 0.05; classes at radiance 0, 1 and 0.5; each pixel pure (prior 0.3 each) or a
    mixture of a pair (0.1 / 3 each) with the area fraction a of the pair's first class uniform; the
    label is the majority class (a > 1/2: the first). The exact posterior of each label by dense
    quadrature in a (trapezoid, 401 points per half: steps of 1/800 against the
    likelihood's width in a of >= 0.05). A pure 0.5 pixel and a 50/50 mixture of 0
    and 1 look alike: labelled 0.5 with confidence ~0.98, and always wrong inside the mixtures."""
    from scipy.integrate import trapezoid
    from scipy.stats import norm
    rng = np.random.default_rng(20261224)
    mu, sd, n = np.array([0.0, 1.0, 0.5]), 0.05, 20000
    pairs = [(0, 1), (0, 2), (1, 2)]
    hyp = rng.choice(6, size=n, p=[0.3, 0.3, 0.3] + [0.1 / 3] * 3)
    a = rng.uniform(0.0, 1.0, n)
    i = np.array([h if h < 3 else pairs[h - 3][0] for h in hyp])
    j = np.array([h if h < 3 else pairs[h - 3][1] for h in hyp])
    a = np.where(hyp < 3, 1.0, a)
    y = a * mu[i] + (1 - a) * mu[j] + rng.normal(0.0, sd, n)
    truth = np.where(a > 0.5, i, j)
    mass = 0.3 * norm.pdf(y[:, None], mu[None, :], sd)                       # (n, 3) pure
    for (p, q) in pairs:
        for lo, hi, maj in ((0.5, 1.0, p), (0.0, 0.5, q)):
            g = np.linspace(lo, hi, 401)
            f = norm.pdf(y[:, None], g * mu[p] + (1 - g) * mu[q], sd)
            mass[:, maj] += 0.1 / 3 * trapezoid(f, g, axis=1)
    post = mass / mass.sum(1, keepdims=True)
    label, conf = post.argmax(1), post.max(1)
    right = label == truth
    mixed = hyp >= 3
    everything = np.ones(n, bool)
    fails, rows = _bin_failures(conf, right, {"all": everything}, mixed)
    assert not fails, (fails, rows)
    fails, rows = _bin_failures(conf, right, {"truth-chosen mixtures": mixed}, None)
    assert fails, rows


def test_calibration_mixture_evidence_equals_quadrature_where_laplace_is_exact():
    """With a (nearly) constant noise variance the mixture's NLL is quadratic in the area fraction
    a, so the Laplace evidence is exact: it must equal the direct quadrature of exp(-q(a)) over
    a in [1/2, 1] and [0, 1/2] (trapezoid, 400,001 points: error ~1e-11). Read noise 0.5 radiance
    units, shot noise ~1e-9 of it (variance constant to 4e-7 relative over the pixel's radiances).
    Identical spectra: the likelihood does not depend on a, each half gets ln(1/2) - q."""
    nb = 3
    k, read = 1e9, 0.5e9                      # electrons per radiance unit, read noise (e): sd 0.5
    nm = {"enabled": True, "applied": [True] * nb, "electrons_per_radiance": [k] * nb, "read_noise_e": read}
    img = types.SimpleNamespace(noise=nm, direct=np.full(nb, 1000.0))
    mi, mj = np.array([40.0, 30.0, 20.0]), np.array([38.0, 33.0, 19.0])
    y = np.array([[0.3 * 40 + 0.7 * 38 + 0.2, 0.3 * 30 + 0.7 * 33 - 0.4, 0.3 * 20 + 0.7 * 19 + 0.1],
                  [mi[0] + 0.3, mi[1] - 0.2, mi[2]]])
    m = np.broadcast_to(np.stack([mi, mj, mi]), (2, 3, nb))
    pairs, ev = C.mixture_log_evidence(img, y, m)
    assert pairs.tolist() == [[0, 1], [0, 2], [1, 2]]
    a = np.linspace(0.0, 1.0, 400001)
    for p in range(2):
        mm = a[:, None] * mi + (1 - a[:, None]) * mj
        v = mm / k + (read / k) ** 2
        q = 0.5 * np.sum((y[p] - mm) ** 2 / v + np.log(v), -1)
        q0 = q.min()
        f = np.exp(-(q - q0))
        h = a[1] - a[0]
        half = a.size // 2
        lo = np.log(h * (f[:half + 1].sum() - 0.5 * (f[0] + f[half]))) - q0
        hi = np.log(h * (f[half:].sum() - 0.5 * (f[half] + f[-1]))) - q0
        assert abs(ev[p, 0, 0] - hi) < 1e-6 and abs(ev[p, 0, 1] - lo) < 1e-6, (p, ev[p, 0], hi, lo)
        vi = mi / k + (read / k) ** 2
        qi = 0.5 * np.sum((y[p] - mi) ** 2 / vi + np.log(vi))
        assert np.allclose(ev[p, 1], qi * -1 + math.log(0.5), atol=1e-9)          # identical spectra
