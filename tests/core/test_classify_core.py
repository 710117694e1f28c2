"""Issue #16 items 2, 4, 5 in the core (no render): core.classification.classify on images made from the forward
model at known geometries, with core.sensing.noise."""
from __future__ import annotations

import numpy as np
import pytest

from ssmc_addon.core.classification import classify as C
from ssmc_addon.core.sensing import noise
from ssmc_addon.core.materials.library import load_library
from ssmc_addon.core.sensing.sensor import preset_specs, to_bandset
from ssmc_addon.errors import SSMCInputError

CODES = [12, 901, 902, 903, 904]


def make_image(preset="multispectral", n=(12, 20), seed=1, sloped=True):
    bands = to_bandset(preset_specs(preset))
    nb = len(bands)
    rng = np.random.default_rng(seed)
    ny, nx = n
    if sloped:
        i = rng.uniform(5, 75, n)
        e = rng.uniform(0, 60, n)
        psi = rng.uniform(0, 180, n)
    else:
        i, e, psi = np.full(n, 40.0), np.zeros(n), np.zeros(n)
    img = C.Image(radiance=np.zeros((ny, nx, nb)), incidence_deg=i, emission_deg=e, azimuth_deg=psi,
                  sun_visibility=np.ones(n), sky_view=np.ones(n), valid=np.ones(n, bool), bands=bands,
                  direct=np.linspace(1500, 300, nb), sky=np.linspace(200, 20, nb), transmittance=np.full(nb, 0.9),
                  path_radiance=np.full(nb, 3.0), noise=None, sun_zenith_deg=40.0,
                  normal_z=np.cos(np.radians(i - 40.0)) if sloped else np.ones(n))
    return img


def candidates(img, codes=CODES):
    cands, _ = C.candidates_from_library(load_library(), img.bands, codes)
    return cands


def fill(img, cands, truth):
    idx = np.arange(truth.size)
    m = C.predict_hapke(img, cands, idx, C._sky_tables(cands, img.h_function))
    j = np.array([cands.codes.index(c) for c in truth.reshape(-1)])
    img.radiance = m[idx, j].reshape(img.radiance.shape)
    img.truth = truth
    return img


def test_classify_noise_free_round_trip_is_exact():
    img = make_image()
    cands = candidates(img)
    truth = np.asarray(CODES)[np.random.default_rng(2).integers(0, 5, img.shape)]
    fill(img, cands, truth)
    r = C.classify(img, cands, snr=1e4)
    assert np.array_equal(r.label, truth)
    assert np.all(r.confidence > 0.99) and np.all(r.margin > 0)


def test_classify_with_noise_beats_the_lambertian_baseline_on_sloped_pixels():
    """SNR 100, 10 bands, random slopes/views: the Hapke-aware classifier is near perfect, the
    flat-ground Lambertian one is not (it cannot explain the geometry)."""
    img = make_image()
    cands = candidates(img)
    truth = np.asarray(CODES)[np.random.default_rng(3).integers(0, 5, img.shape)]
    fill(img, cands, truth)
    m = noise.model_for({"enabled": True, "snr": 100.0}, img.bands, img.direct)
    img.radiance = noise.apply(img.radiance, m)
    img.noise = m
    h = C.accuracy_report(img, C.classify(img, cands), truth)["all"]
    b = C.accuracy_report(img, C.classify(img, cands, method="lambert"), truth)["all"]
    assert h["overall_accuracy"] > 0.95 and h["overall_accuracy"] > b["overall_accuracy"] + 0.1
    assert -1.0 <= b["kappa"] <= h["kappa"] <= 1.0


def test_classify_flat_nadir_both_classifiers_agree_on_the_easy_case():
    img = make_image(sloped=False)
    cands = candidates(img)
    truth = np.asarray(CODES)[np.random.default_rng(4).integers(0, 5, img.shape)]
    fill(img, cands, truth)
    rep = C.accuracy_report(img, C.classify(img, cands, snr=200.0), truth)
    assert rep["flat_nadir"]["pixels"] == truth.size and rep["flat_nadir"]["overall_accuracy"] == 1.0


def test_classify_identical_candidates_are_a_confusable_group_not_a_guess():
    img = make_image(preset="rgb")
    lib = load_library()
    p = lib.get(12).params(img.bands)
    cands = C.Candidates(codes=[12, 13, 901], params={12: p, 13: p, 901: lib.get(901).params(img.bands)})
    truth = np.where(np.arange(img.valid.size).reshape(img.shape) % 2 == 0, 12, 901)
    fill(img, cands, truth)
    r = C.classify(img, cands, snr=100.0)
    assert r.groups == [[12, 13]]
    g = C.GROUP_LABEL_BASE
    assert set(np.unique(r.label)) <= {g, 901}
    assert np.all(r.label[truth == 12] == g)
    assert C.accuracy_report(img, r, truth)["all"]["overall_accuracy"] > 0.95


def test_classify_chunking_does_not_change_the_result():
    img = make_image(preset="rgb")
    cands = candidates(img)
    truth = np.asarray(CODES)[np.random.default_rng(5).integers(0, 5, img.shape)]
    fill(img, cands, truth)
    img.radiance = noise.apply(img.radiance, noise.model_for({"enabled": True, "snr": 50.0}, img.bands, img.direct))
    a = C.classify(img, cands, snr=50.0)
    b = C.classify(img, cands, snr=50.0, chunk_elements=37)
    assert np.array_equal(a.label, b.label) and np.allclose(a.confidence, b.confidence, equal_nan=True)


def test_classify_needs_a_noise_model():
    img = make_image(preset="rgb", n=(2, 2))
    with pytest.raises(SSMCInputError, match="noise model"):
        C.classify(img, candidates(img))


def test_classify_confusion_matrix_accuracy_and_kappa():
    """Cohen's kappa of a hand-counted 2 x 2 table: p_o = 0.7, p_e = 0.5 -> 0.4."""
    t = np.array([1] * 5 + [2] * 5)
    p = np.array([1, 1, 1, 1, 2, 2, 2, 2, 1, 1])
    c = C.confusion(t, p)
    assert c["matrix"] == [[4, 1], [2, 3]] and c["overall_accuracy"] == 0.7
    assert abs(c["kappa"] - 0.4) < 1e-12
    assert C.confusion(t, t)["kappa"] == 1.0


def test_classify_to_map_takes_the_most_confident_pixel():
    vals = np.array([[5, 6], [7, 8]])
    pos = np.array([[[0.1, 0.0], [0.2, 0.1]], [[1.0, -1.0], [5.0, 5.0]]])
    out, hit = C.to_map(vals, pos, np.ones((2, 2), bool), (2, 2), 0.0, 0.0, 1.0, 1.0,
                        priority=np.array([[0.2, 0.9], [0.5, 0.5]]), fill=-1)
    assert out.tolist() == [[6, -1], [-1, 7]] and hit.sum() == 2


def test_classify_retrieve_w_recovers_the_library_w():
    """Noise-free pixels of known codes: the retrieved w equals the entry's w per band to the
    interpolation error of the grid (linear in gamma = sqrt(1 - w): measured 0.0089 max). With noise
    at SNR 100 the stated sigma is the noise's: NaN only where noise can put the radiance below
    the grid's end w = 0 (the black body 904, w = 0: about half its pixel-bands; the glint 903,
    w = 0.02: a few); elsewhere every pixel-band is finite, and the standardised errors
    z = (w - w_true) / sigma of the entries away from the grid's ends (12, 901, 902) have
    mean(z^2) within the two-sided 1e-6 chi-square interval for their n independent draws (each
    pixel-band's noise is its own draw): sigmas 1.5x too small (mean(z^2) ~ 2.25) or too large
    (~ 0.44) fail. 903 / 904 are left out of that check: their finite values are a truncated
    sample (the draws below w = 0 removed)."""
    from scipy.stats import binom, chi2
    img = make_image()
    cands = candidates(img)
    truth = np.asarray(CODES)[np.random.default_rng(6).integers(0, 5, img.shape)]
    fill(img, cands, truth)
    r = C.classify(img, cands, snr=1e4)
    w, s = C.retrieve_w(img, cands, r, snr=1e4)
    true_w = np.stack([cands.params[c].w for c in truth.reshape(-1)]).reshape(w.shape)
    assert np.isfinite(w).all()
    assert np.nanmax(np.abs(w - true_w)) < 0.01
    img.radiance = noise.apply(img.radiance, noise.model_for({"enabled": True, "snr": 100.0}, img.bands, img.direct))
    r = C.classify(img, cands, snr=100.0)
    assert np.array_equal(r.label, truth)             # the retrieval below is for the right entry
    w, s = C.retrieve_w(img, cands, r, snr=100.0)
    z = (w.astype(float) - true_w) / s
    tc = np.broadcast_to(truth[..., None], w.shape)
    inner = np.isin(tc, (12, 901, 902))
    assert np.isfinite(z[inner]).all()                # none outside the grid's range away from its ends
    assert np.isfinite(z[tc == 903]).mean() > 0.5
    # w = 0 is the grid's end: the radiance falls below m(w = 0) for half the noise draws
    # (symmetric noise); two-sided 1e-6 binomial interval for that count
    n904 = int(np.sum(tc == 904))
    nan904 = int(np.sum(~np.isfinite(z[tc == 904])))
    assert binom.ppf(5e-7, n904, 0.5) <= nan904 <= binom.isf(5e-7, n904, 0.5), (nan904, n904)
    zi = z[inner]
    n = zi.size
    lo, hi = chi2.ppf(5e-7, n) / n, chi2.isf(5e-7, n) / n
    assert lo <= float(np.mean(zi ** 2)) <= hi, (np.mean(zi ** 2), lo, hi, n)
