"""Issue #28 item 4: chi-square per pixel, the "unexplained" label at a stated p-value, the
confidence with the reject hypothesis, and no synthetic test entry among imagery's default
candidates (core.classification.goodness). Expected values come from the chi-square distribution and closed
forms, the noise drawn here with the noise model's stated variance."""
from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.stats import chi2 as chi2_dist

from ssmc_addon.core.classification import classify as C
from ssmc_addon.core.classification import goodness as G
from ssmc_addon.core.materials.library import load_library
from ssmc_addon.core.sensing.sensor import preset_specs, to_bandset
from ssmc_addon.errors import SSMCInputError

SNR = 100.0
NATURAL = [4, 11, 12]          # garden dirt, cut grass, playa


def make_image(n=(40, 60), seed=3):
    bands = to_bandset(preset_specs("multispectral"))
    nb = len(bands)
    rng = np.random.default_rng(seed)
    i, e, psi = rng.uniform(5, 70, n), rng.uniform(0, 40, n), rng.uniform(0, 180, n)
    return C.Image(radiance=np.zeros(n + (nb,)), incidence_deg=i, emission_deg=e, azimuth_deg=psi,
                   sun_visibility=np.ones(n), sky_view=np.ones(n), valid=np.ones(n, bool), bands=bands,
                   direct=np.linspace(1500, 300, nb), sky=np.linspace(200, 20, nb), transmittance=np.full(nb, 0.9),
                   path_radiance=np.full(nb, 3.0), noise=None, sun_zenith_deg=40.0)


def fill(img, truth_code, seed=5, cands=None):
    """Radiance of `truth_code` everywhere plus Gaussian noise of variance m (J/pi) / SNR^2 (the
    shot-noise model --snr states: k = SNR^2 / (J/pi) electrons per unit radiance, var = m / k)."""
    lib = load_library()
    truth = C.Candidates(codes=[truth_code], params={truth_code: lib.get(truth_code).params(img.bands)})
    idx = np.arange(img.valid.size)
    m = C.predict_hapke(img, truth, idx, C._sky_tables(truth, img.h_function))[:, 0, :]
    var = m * (img.direct / math.pi) / SNR ** 2
    y = m + np.sqrt(var) * np.random.default_rng(seed).standard_normal(m.shape)
    img.radiance = y.reshape(img.radiance.shape)
    return m, var


def cands_of(img, codes):
    c, _ = C.candidates_from_library(load_library(), img.bands, codes)
    return c


def test_imginv_chi2_of_the_true_material_follows_chi_square_with_nb_dof():
    img = make_image()
    fill(img, 11)
    chk = G.classify_checked(img, cands_of(img, NATURAL), snr=SNR, p_value=0.01)
    nb = len(img.bands)
    n = img.valid.size
    assert chk.dof == nb and chk.chi2_crit == pytest.approx(chi2_dist.isf(0.01, nb), rel=1e-12)
    assert np.all(chk.best_code == 11)
    c2 = chk.chi2.astype(np.float64).reshape(-1)
    # mean nb, variance 2 nb: the sample mean within 4 standard errors
    assert abs(c2.mean() - nb) < 4 * math.sqrt(2 * nb / n)
    # the fraction beyond the 1 % quantile: binomial(n, 0.01) within 4 standard deviations
    frac = float(np.mean(chk.label == G.UNEXPLAINED))
    assert abs(frac - 0.01) < 4 * math.sqrt(0.01 * 0.99 / n)
    assert np.array_equal(chk.label == G.UNEXPLAINED, chk.chi2 > chk.chi2_crit)


def test_imginv_chi2_equals_the_noise_normalised_residual():
    img = make_image(n=(6, 7))
    m, var = fill(img, 4)
    cands = cands_of(img, [4, 12])
    chk = G.classify_checked(img, cands, snr=SNR)
    y = img.radiance.reshape(-1, len(img.bands))
    # var at the model radiance of the best (true) code, as the classifier's likelihood has it
    want = np.sum((y - m) ** 2 / var, axis=1)
    np.testing.assert_allclose(chk.chi2.reshape(-1), want, rtol=2e-6)


def test_imginv_absent_material_is_unexplained_present_ones_are_not():
    img = make_image()
    fill(img, 11)                                # cut grass, not a candidate
    chk = G.classify_checked(img, cands_of(img, [4, 12]), snr=SNR)
    assert np.mean(chk.label == G.UNEXPLAINED) > 0.99
    assert np.all(chk.confidence[chk.label == G.UNEXPLAINED] > 0.5)     # the reject hypothesis's posterior
    img2 = make_image(seed=4)
    fill(img2, 12)
    chk2 = G.classify_checked(img2, cands_of(img2, [4, 12]), snr=SNR)
    assert np.mean(chk2.label == 12) > 0.98


def test_imginv_confidence_is_the_reject_posterior_in_closed_form():
    # one candidate: confidence = 1 / (1 + exp((chi2 - crit) / 2)) where it fits, its complement where not
    img = make_image(n=(30, 30))
    fill(img, 4)
    img.radiance = img.radiance * np.random.default_rng(9).uniform(0.97, 1.03, img.radiance.shape[:2])[..., None]
    cands = cands_of(img, [4, 12])
    cands = C.Candidates(codes=[4], params={4: cands.params[4]})
    chk = G.classify_checked(img, cands, snr=SNR, p_value=0.05)
    c2 = chk.chi2.astype(np.float64)
    good = 1.0 / (1.0 + np.exp((c2 - chk.chi2_crit) / 2.0))
    want = np.where(c2 > chk.chi2_crit, 1.0 - good, good)
    np.testing.assert_allclose(chk.confidence, want, rtol=1e-5, atol=1e-7)
    assert (c2 > chk.chi2_crit).any() and (c2 <= chk.chi2_crit).any()


def test_imginv_a_candidates_spread_enters_the_covariance():
    img = make_image(n=(5, 6))
    m, var = fill(img, 4)
    img.radiance = img.radiance * 1.05                        # 5 % brighter than the model: a spread explains it
    cands = cands_of(img, [4, 12])
    nb = len(img.bands)
    sd = np.linspace(0.01, 0.03, nb)
    S = 0.6 * np.outer(sd, sd) + 0.4 * np.diag(sd ** 2)
    chk0 = G.classify_checked(img, cands, snr=SNR)
    chk = G.classify_checked(img, cands, spread={4: S}, snr=SNR)
    y = img.radiance.reshape(-1, nb)
    mu0 = np.cos(np.radians(img.incidence_deg.reshape(-1)))
    D = img.transmittance * (img.direct * mu0[:, None] + img.sky) / math.pi
    for p in range(y.shape[0]):
        V = np.diag(var[p]) + np.diag(D[p]) @ S @ np.diag(D[p])
        r = y[p] - m[p]
        assert chk.chi2.reshape(-1)[p] == pytest.approx(float(r @ np.linalg.inv(V) @ r), rel=1e-5)
    assert np.median(chk.chi2) < np.median(chk0.chi2)
    assert chk.spread_codes == [4]


def test_imginv_goodness_of_fit_applies_to_the_classifiers_result():
    img = make_image()
    fill(img, 11)
    half = np.zeros(img.shape, bool)
    half[:, :30] = True
    fill_12 = make_image()
    fill(fill_12, 12, seed=8)
    img.radiance = np.where(half[..., None], fill_12.radiance, img.radiance)   # left playa, right grass
    cands = cands_of(img, [4, 12])
    res = C.classify(img, cands, snr=SNR)
    chk = G.goodness_of_fit(img, cands, res, snr=SNR)
    assert np.mean(chk.label[~half] == G.UNEXPLAINED) > 0.99
    keep = chk.label != G.UNEXPLAINED
    assert np.array_equal(chk.label[keep], res.label[keep])
    assert np.mean(chk.label[half] == 12) > 0.98
    # where the fit is good the confidence stays the classifier's (the reject weight is tiny)
    ok = half & (chk.chi2 < chk.chi2_crit - 20)
    np.testing.assert_allclose(chk.confidence[ok], res.confidence[ok], atol=1e-4)


def test_imginv_synthetic_entries_are_never_default_imagery_candidates():
    lib = load_library()
    bands = to_bandset(preset_specs("multispectral"))
    cands, skipped, excluded = G.imagery_candidates(lib, bands)
    synthetic = sorted(c for c in lib.codes() if lib.get(c).klass == "synthetic")
    assert synthetic == [901, 902, 903, 904]
    assert excluded == synthetic
    assert not set(cands.codes) & set(synthetic)
    assert set(cands.codes) | {c for c, _ in skipped} == set(lib.codes()) - set(synthetic)
    # named explicitly they are taken (a test of the test materials)
    c2, _, ex2 = G.imagery_candidates(lib, bands, codes=[12, 903])
    assert c2.codes == [12, 903] and ex2 == []


@pytest.mark.parametrize("p", [0.0, 1.0, -0.1, float("nan"), float("inf")])
def test_imginv_bad_p_value_is_refused(p):
    img = make_image(n=(2, 2))
    fill(img, 4)
    with pytest.raises(SSMCInputError) as ei:
        G.classify_checked(img, cands_of(img, [4, 12]), snr=SNR, p_value=p)
    assert ei.value.field == "p_value"


def test_imginv_classify_of_a_generic_layout_offers_no_synthetic_entry_by_default(tmp_path):
    import importlib.util
    from pathlib import Path

    from ssmc_addon.cli.cmd_classify import _load
    spec = importlib.util.spec_from_file_location("_generic_layout", Path(__file__).with_name("test_classify_generic.py"))
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    path, _ = mod.make_layout(tmp_path)
    img, cands, skipped = _load(path, None, (), None, 100.0)
    lib = load_library()
    assert cands.codes and not {c for c in cands.codes if lib.get(c).klass == "synthetic"}
    img, cands, skipped = _load(path, None, (), "12,901", 100.0)         # named: taken
    assert cands.codes == [12, 901]
