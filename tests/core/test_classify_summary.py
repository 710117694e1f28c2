"""Issue #25 item 22, the summary: strict accuracy beside the group-lenient one, the spectral angle
mapper baseline, accuracy by terrain slope class, the reliability table, and the command's
summary.json carrying them. Expected values are hand-counted or from the definitions."""
from __future__ import annotations

import io
import json
import math

import numpy as np

from ssmc_addon.core.classification import classify as C
from tests.core.test_classify_core import candidates, fill, make_image
from tests.core.test_classify_generic import make_layout

G = C.GROUP_LABEL_BASE


def _result(label, best, groups, conf=None):
    label, best = np.asarray(label)[None, :], np.asarray(best)[None, :]
    conf = np.full(label.shape, 0.5, np.float32) if conf is None else np.asarray(conf, np.float32)[None, :]
    return C.Result(method="hapke", label=label, confidence=conf, margin=np.zeros(label.shape, np.float32),
                    best_code=best, groups=groups, distances=np.zeros((0, 0)), codes=[])


def _img(slope_deg, emission=None):
    s = np.asarray(slope_deg, float)[None, :]
    n = s.shape
    e = np.zeros(n) if emission is None else np.asarray(emission, float)[None, :]
    return C.Image(radiance=np.zeros(n + (1,)), incidence_deg=np.zeros(n), emission_deg=e, azimuth_deg=np.zeros(n),
                   sun_visibility=np.ones(n), sky_view=np.ones(n), valid=np.ones(n, bool), bands=None,
                   direct=np.ones(1), sky=np.zeros(1), transmittance=np.ones(1), path_radiance=np.zeros(1),
                   noise=None, sun_zenith_deg=30.0, normal_z=np.cos(np.radians(s)))


def test_summary_strict_lenient_and_best_code_accuracy_hand_counted():
    """Truth 12, 12, 13, 901, 901, 902 with the group G = [12, 13]: labels G, G, G, 901, 902, 902
    and best codes 12, 13, 13, 901, 902, 902. Lenient (group counts as right): 5/6. Strict (only
    the code itself): 901 and 902 right, 2/6. Best code: 12, 13, 901, 902 right, 4/6."""
    r = _result([G, G, G, 901, 902, 902], [12, 13, 13, 901, 902, 902], [[12, 13]])
    truth = np.array([[12, 12, 13, 901, 901, 902]])
    rep = C.accuracy_report(_img([0.0] * 6), r, truth)["all"]
    assert rep["pixels"] == 6
    assert rep["overall_accuracy"] == 5 / 6 and rep["strict_accuracy"] == 2 / 6 and rep["best_code_accuracy"] == 4 / 6


def test_summary_slope_classes_partition_the_pixels_whatever_the_view():
    """Slopes 0, 4.9 | 5.1, 14.9 | 15.1, 29.9 | 30.1, 60, 90 deg (not on the edges: the slope comes
    back from the normal's Z through a cosine), all viewed at 30 deg emission (an oblique view: the
    flat nadir subset is empty): the four slope classes hold 2, 2, 2, 3 pixels."""
    slopes = [0.0, 4.9, 5.1, 14.9, 15.1, 29.9, 30.1, 60.0, 90.0]
    img = _img(slopes, emission=[30.0] * len(slopes))
    sub = C.subsets(img)
    assert int(sub["flat_nadir"].sum()) == 0
    counts = {k: int(v.sum()) for k, v in sub.items() if k.startswith("slope_")}
    assert counts == {"slope_0_5_deg": 2, "slope_5_15_deg": 2, "slope_15_30_deg": 2, "slope_30_90_deg": 3}
    r = _result([1] * 9, [1] * 9, [])
    rep = C.accuracy_report(img, r, np.array([[1, 2, 1, 1, 1, 1, 2, 2, 1]]))
    assert rep["slope_0_5_deg"]["overall_accuracy"] == 0.5 and rep["slope_30_90_deg"]["overall_accuracy"] == 1 / 3
    assert rep["flat_nadir"]["pixels"] == 0


def test_summary_reliability_table_hand_counted():
    r = _result([1, 1, 1, 1, 1], [1] * 5, [], conf=[0.3, 0.6, 0.7, 0.96, 0.9995])
    rows = C.reliability(r, np.array([[1, 2, 1, 1, 1]]))
    by = {tuple(x["confidence"]): x for x in rows}
    assert by[(0.0, 0.5)]["pixels"] == 1 and by[(0.0, 0.5)]["accuracy"] == 1.0
    b = by[(0.5, 0.8)]
    assert b["pixels"] == 2 and b["wrong"] == 1 and math.isclose(b["mean_confidence"], 0.65, rel_tol=1e-6)
    assert math.isclose(b["expected_wrong"], 0.7, rel_tol=1e-6) and math.isclose(b["gap"], 0.5 - 0.65, rel_tol=1e-5)
    assert by[(0.95, 0.99)]["pixels"] == 1 and by[(0.999, 1.0)]["pixels"] == 1 and by[(0.8, 0.9)]["pixels"] == 0


def test_summary_sam_angles_by_hand():
    """Two-band references (1, 0) and (1, 1); with L_path 1 and T 0.5 the pixel y = (2, 1.05) is the
    ground spectrum x = (y - L_path) / T = (2, 0.1): angle to (1, 0) is
    atan(0.05) = 2.862 deg, to (1, 1) 45 - 2.862 = 42.138 deg: label the first, margin 39.276 deg.
    Scaling the ground spectrum (a slope or shadow) leaves the angles as they are."""
    n = (1, 2)
    img = C.Image(radiance=np.array([[[2 * 0.5 + 1.0, 0.1 * 0.5 + 1.0], [0.3 * 2 * 0.5 + 1.0, 0.3 * 0.1 * 0.5 + 1.0]]]),
                  incidence_deg=np.zeros(n), emission_deg=np.zeros(n), azimuth_deg=np.zeros(n),
                  sun_visibility=np.ones(n), sky_view=np.ones(n), valid=np.ones(n, bool), bands=[0, 1],
                  direct=np.ones(2), sky=np.zeros(2), transmittance=np.full(2, 0.5), path_radiance=np.ones(2),
                  noise=None, sun_zenith_deg=30.0)
    cands = C.Candidates(codes=[5, 7], params={})
    r = C.classify_sam(img, cands, reference=np.array([[1.0, 0.0], [1.0, 1.0]]))
    assert r.label.tolist() == [[5, 5]]
    want = 45.0 - 2 * math.degrees(math.atan(0.05))
    assert np.allclose(r.margin, want, rtol=1e-5) and np.isnan(r.confidence).all()
    assert np.allclose(r.distances, [[0.0, 45.0], [45.0, 0.0]], atol=1e-5)


def test_summary_sam_is_exact_on_flat_nadir_ground_the_lambertian_baseline_is_not():
    """Noise-free pure pixels on flat ground viewed at nadir under the image's own sun are the SAM
    references themselves (angle 0): SAM labels them all right. The flat Lambertian baseline
    matches the albedo, not the nadir reflectance, and does not (issue #25: 0.24 on flat ground)."""
    img = make_image(sloped=False)
    cands = candidates(img)
    truth = np.asarray([12, 901, 902, 903, 904])[np.random.default_rng(8).integers(0, 5, img.shape)]
    fill(img, cands, truth)
    s = C.classify_sam(img, cands)
    assert np.array_equal(s.label, truth)
    lam = C.accuracy_report(img, C.classify(img, cands, snr=1e4, method="lambert"), truth)["flat_nadir"]
    assert lam["pixels"] == truth.size and lam["overall_accuracy"] < 1.0


def test_summary_json_has_strict_sam_slopes_reliability_and_priors(tmp_path):
    from ssmc_addon.cli.cmd_classify import classify_file
    path, codes = make_layout(tmp_path)
    out = tmp_path / "out"
    err = io.StringIO()
    classify_file(path, out, codes="12,901,902,903", snr=200.0, truth=str(tmp_path / "classes.tif"), stream=err)
    s = json.loads((out / "summary.json").read_text())
    for m in ("hapke", "lambert", "sam"):
        acc = s[m]["accuracy"]
        assert {"all", "slope_0_5_deg", "slope_5_15_deg", "slope_15_30_deg", "slope_30_90_deg"} <= set(acc)
        assert sum(acc[k]["pixels"] for k in acc if k.startswith("slope_")) == acc["all"]["pixels"] == codes.size
        assert {"overall_accuracy", "strict_accuracy", "best_code_accuracy"} <= set(acc["all"])
    assert s["sam"]["accuracy"]["all"]["overall_accuracy"] is not None
    assert sum(r["pixels"] for r in s["hapke"]["reliability"]) == codes.size
    p = s["hapke"]["priors"]
    assert p["source"] == "EM" and set(p["pure"]) == {"12", "901", "902", "903"} and 0 < p["mixture"] < 1
    assert "sam" in err.getvalue() and "strict" in err.getvalue()
    from ssmc_addon.core.files.outputs import read_exr
    ch, _h, _m = read_exr(out / "classes.exr")
    assert {"mixed.hapke", "class.sam", "margin.sam"} <= set(ch)
