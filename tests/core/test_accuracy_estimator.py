"""The run-time error estimate of `[render] accuracy` (core.render.accuracy, issue #27) and the bounds
table's role as a starting guess only (core.render.methodchoice): known answers of the normal mixture, the
estimator's own accuracy on synthetic pixels that are not any calibration scene (smooth and
discontinuous integrands with exact pixel means), and the refusals of accuracy where the estimate
does not apply (exit 2 naming the key, nothing written)."""
import json
import math
import os
import subprocess
import sys
import textwrap

import numpy as np
import pytest
from scipy.special import ndtri

from ssmc_addon.core.render import accuracy as A
from ssmc_addon.core.render import methodchoice as MC
from ssmc_addon.core.files.paths import ROOT_DIR
from ssmc_addon.errors import SSMCInputError
from tests.flat_scene import GOOD


def test_sampling_quantile_known_answers():
    # one scale sigma for every pixel: P(|Z| sigma > x) = 0.005 -> x = sigma z_{0.9975}
    sig = 0.03
    q = A.sampling_quantile(np.full((500, 1), sig), np.full(500, 4))
    assert q[0] == pytest.approx(sig * ndtri(1 - 0.005 / 2), rel=1e-9)
    # half the pixels without spread: 0.5 P(|Z| sigma > x) = 0.005 -> x = sigma z_{0.995}
    r = np.concatenate([np.full(300, sig), np.zeros(300)])[:, None]
    q = A.sampling_quantile(r, np.full(600, 16))
    assert q[0] == pytest.approx(sig * ndtri(1 - 0.01 / 2), rel=1e-9)
    assert A.sampling_quantile(np.zeros((10, 2)), np.full(10, 4)).tolist() == [0.0, 0.0]
    with pytest.raises(ValueError):
        A.sampling_quantile(np.ones((3, 1)), np.ones(3))      # 1 sample: no standard error


def test_pixel_mean_sem_is_the_blocks_mean_and_standard_error():
    rng = np.random.default_rng(5)
    k = 3
    a = rng.normal(size=(2 * k, 4 * k, 2))
    mean, sem = A.pixel_mean_sem(a, k)
    for i in range(2):
        for j in range(4):
            blk = a[i * k:(i + 1) * k, j * k:(j + 1) * k].reshape(-1, 2)
            np.testing.assert_allclose(mean[i, j], blk.mean(0), rtol=1e-12)
            np.testing.assert_allclose(sem[i, j], blk.std(0, ddof=1) / math.sqrt(k * k), rtol=1e-12)


def _area_beyond(nx, ny, off):
    """Exact area of {(u, v) in [0, 1]^2: (u - 0.5) nx + (v - 0.5) ny > off}: the unit square clipped
    by the half-plane (Sutherland-Hodgman), then the shoelace formula."""
    pts = [(0.0, 0.0), (1.0, 0.0), (1.0, 1.0), (0.0, 1.0)]
    def d(p):
        return (p[0] - 0.5) * nx + (p[1] - 0.5) * ny - off
    out = []
    for i, p in enumerate(pts):
        q = pts[(i + 1) % 4]
        if d(p) > 0:
            out.append(p)
        if (d(p) > 0) != (d(q) > 0):
            t = d(p) / (d(p) - d(q))
            out.append((p[0] + t * (q[0] - p[0]), p[1] + t * (q[1] - p[1])))
    if len(out) < 3:
        return 0.0
    return 0.5 * abs(sum(out[i][0] * out[(i + 1) % len(out)][1] - out[(i + 1) % len(out)][0] * out[i][1]
                         for i in range(len(out))))


def test_area_beyond_known_answers():
    assert _area_beyond(1.0, 0.0, 0.0) == pytest.approx(0.5)
    assert _area_beyond(1.0, 0.0, 0.25) == pytest.approx(0.25)
    assert _area_beyond(1 / math.sqrt(2), 1 / math.sqrt(2), 0.0) == pytest.approx(0.5)
    assert _area_beyond(1.0, 0.0, 0.6) == 0.0


def _mean_sin(fx, fy, ph):
    """Exact mean of sin(2 pi (fx u + fy v) + ph) over the unit square (fx, fy > 0)."""
    wx, wy = 2 * np.pi * fx, 2 * np.pi * fy
    return (np.sin(ph + wx) + np.sin(ph + wy) - np.sin(ph) - np.sin(ph + wx + wy)) / (wx * wy)


@pytest.mark.parametrize("kind", ["smooth", "edge"])
def test_estimator_bounds_the_real_error_of_grid_means(kind):
    """Synthetic pixels (not a render, not a calibration scene): per pixel an integrand over the unit
    square with an exact mean -- 'smooth': 1 + a sin(2 pi (fx u + fy v) + phi), mean from the
    closed form; 'edge': a step of contrast c along a random line (the exact covered fraction by a
    half-plane clip of the square). The k x k point-sample mean's real error, p99 over 2000 pixels, must not
    exceed the estimate from the same samples (an upper estimate), at 4, 16 and 64 samples."""
    rng = np.random.default_rng(2727 if kind == "smooth" else 2728)
    n = 2000
    for k in (2, 4, 8):
        u = (np.arange(k) + 0.5) / k
        U, V = np.meshgrid(u, u)
        err, rsem = np.empty(n), np.empty(n)
        for i in range(n):
            if kind == "smooth":
                a, fx, fy, ph = rng.uniform(0.1, 0.8), rng.uniform(0.05, 1.5), rng.uniform(0.05, 1.5), rng.uniform(0, 6.3)
                f = 1 + a * np.sin(2 * np.pi * (fx * U + fy * V) + ph)
                true = 1 + a * _mean_sin(fx, fy, ph)
            else:
                c, th, off = rng.uniform(0.2, 3.0), rng.uniform(0, np.pi), rng.uniform(-0.4, 0.4)
                nx_, ny_ = np.cos(th), np.sin(th)
                f = 1 + c * (((U - 0.5) * nx_ + (V - 0.5) * ny_) > off)
                true = 1 + c * _area_beyond(nx_, ny_, off)
            m, s = f.mean(), f.std(ddof=1) / k
            err[i] = abs(m - true) / true
            rsem[i] = s / m
        est = A.sampling_quantile(rsem[:, None], np.full(n, k * k), percentile=A.PART_PERCENTILE)[0]
        real = float(np.percentile(err, 99.0))
        print(f"{kind} k={k}: real p99 {real:.3g}, estimate {est:.3g} ({est / max(real, 1e-300):.1f}x)")
        assert real <= est, (kind, k, real, est)


def test_smooth_case_exact_mean_formula():
    # the closed form used above against a fine midpoint rule (independent of the estimator)
    a, fx, fy, ph = 0.5, 0.7, 1.1, 0.3
    g = (np.arange(2000) + 0.5) / 2000
    U, V = np.meshgrid(g, g)
    num = float(np.mean(np.sin(2 * np.pi * (fx * U + fy * V) + ph)))
    assert num == pytest.approx(_mean_sin(fx, fy, ph), abs=1e-6)


def test_mesh_quantile_and_relative_difference():
    d = np.zeros((10, 10, 2))
    d[0, 0] = [0.5, 0.1]
    mask = np.ones((10, 10), bool)
    q = A.mesh_quantile(d, mask, percentile=99.5)
    np.testing.assert_allclose(q, np.percentile(d.reshape(-1, 2), 99.5, axis=0))
    a = np.array([[[2.0], [np.nan]]])
    b = np.array([[[1.0], [1.0]]])
    np.testing.assert_allclose(A.relative_difference(a, b, [math.pi]), [[[1.0], [1.0]]])   # off: error 1


def test_samples_to_meet_and_refine_mask():
    assert A.samples_to_meet(0.1, 0.05, 16) == 64
    assert A.samples_to_meet(0.01, 0.05, 16) == 16
    r = np.zeros((2, 2, 1))
    r[0, 0, 0] = 0.2
    m = A.refine_mask(r, np.full((2, 2), 4), np.ones((2, 2), bool), 0.05)
    assert m.tolist() == [[True, False], [False, False]]


# --- the table: starting guess only, within its conditions ----------------------------------------

COND = {"max_bounces": 0, "projection": "orthographic", "view_zenith_deg": 10.0, "sun_elevation_deg": 40.0,
        "codes": [4, 11]}


def _table(cond=None, p99=0.01, method="deferred"):
    r = {"rung": "r1", "p99": p99, "max": 0.1, "median": 0.0, "time_ratio": 1.0,
         "settings": {"method": method, "shader_method": "svm", "h_function": "exact", "prune_tolerance": 0.0,
                      "mesh": 2, "samples": 16}}
    if cond is not None:
        r["conditions"] = cond
    return {"format": "ssmc-method-bounds/1", "rungs": [r]}


def test_starting_guess_only_within_measured_conditions(tmp_path):
    f = tmp_path / "t.json"
    f.write_text("{}")
    inside = {"max_bounces": [0], "projection": ["orthographic"], "view_zenith_deg": [0, 30],
              "sun_elevation_deg": [15, 45], "codes": [4, 11, 12]}
    g = MC.starting_guess(0.05, COND, _table(inside), path=f)
    assert g.rung == "r1" and g.mesh == 2 and g.samples == 16
    for change, word in (({"view_zenith_deg": 35.0}, "view_zenith_deg"), ({"sun_elevation_deg": 10.0}, "sun_elevation"),
                         ({"codes": [4, 903]}, "903"), ({"max_bounces": 1}, "max_bounces")):
        g = MC.starting_guess(0.05, {**COND, **change}, _table(inside), path=f)
        assert g.rung is None and (g.mesh, g.samples) == (MC.DEFAULT_GUESS["mesh"], MC.DEFAULT_GUESS["samples"])
        assert word in g.why, g.why
    assert MC.starting_guess(0.05, COND, _table(None), path=f).rung is None      # no conditions: never applied
    assert MC.starting_guess(0.005, COND, _table(inside), path=f).rung is None    # bound over the budget
    assert MC.starting_guess(0.05, COND, _table(inside, method="lambert"), path=f).rung is None


def test_committed_table_agrees_with_schema_and_records_provenance():
    from ssmc_addon.core.render.scene import SCHEMA
    key = SCHEMA["render"]["accuracy"]
    assert (key.lo, key.lo_open, key.hi) == (MC.ACCURACY_MIN, True, MC.ACCURACY_MAX)
    doc = MC.load_bounds()
    assert doc["accuracy_range"] == [MC.ACCURACY_MIN, MC.ACCURACY_MAX]
    assert doc.get("commit") and doc.get("machine") and "median" in doc["metric"]
    assert all("conditions" in r for r in doc["rungs"])
    assert len(MC.table_sha256()) == 64


def test_table_with_another_accuracy_range_is_refused(tmp_path):
    t = _table({"max_bounces": [0]})
    t["accuracy_range"] = [0.0, 100.0]
    f = tmp_path / "b.json"
    f.write_text(json.dumps(t))
    with pytest.raises(SSMCInputError) as ex:
        MC.load_bounds(f)
    assert ex.value.field == "accuracy_range"


@pytest.mark.parametrize("cfg,word", [({"accuracy": 0.1, "method": "passes"}, "passes"),
                                      ({"accuracy": 0.1, "method": "raster"}, "raster"),
                                      ({"accuracy": 0.1, "max_bounces": 2}, "max_bounces"),
                                      ({"accuracy": 0.1, "sky_view": "ao"}, "ao"),
                                      ({"accuracy": 7.9}, "out of range")])
def test_check_accuracy_refuses_what_the_estimate_does_not_cover(cfg, word):
    with pytest.raises(SSMCInputError) as ex:
        MC.check_accuracy({"method": "auto", "max_bounces": 0, "sky_view": "dem", **cfg})
    assert ex.value.field == "accuracy" and word in ex.value.message
    assert MC.check_accuracy({"method": "deferred", "max_bounces": 0, "accuracy": 0.2}) == 0.2
    assert MC.check_accuracy({"method": "auto", "max_bounces": 0}) is None


@pytest.mark.parametrize("extra,word", [("method = 'passes'\n", "passes"), ("max_bounces = 1\n", "max_bounces"),
                                        ("accuracy = 7.9\n", "out of range")])
def test_render_accuracy_outside_the_estimate_exits_2_and_writes_nothing(tmp_path, extra, word):
    acc = "" if "accuracy" in extra else "accuracy = 0.1\n"
    scene = tmp_path / "a.toml"
    scene.write_text(textwrap.dedent(GOOD) + "[render]\n" + acc + extra)
    out = tmp_path / "out"
    p = subprocess.run([sys.executable, "-m", "ssmc_addon", "render", str(scene), "--out", str(out)],
                       cwd=ROOT_DIR, capture_output=True, text=True, timeout=120,
                       env=dict(os.environ, PYTHONNOUSERSITE="1"))
    assert p.returncode == 2, p.stderr
    lines = [ln for ln in p.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and "[render]" in lines[0] and "'accuracy'" in lines[0] and word in lines[0], p.stderr
    assert not out.exists()


def test_decimation_factor_is_decimates():
    from ssmc_addon.core.terrain.dem import DEM, decimate, decimation_factor
    z = np.arange(40 * 30, dtype=float).reshape(30, 40)
    x = (np.arange(40) * 0.5)[None, :]
    y = (np.arange(30) * 0.5)[::-1, None]
    d = DEM(elevation_m=z, x_m=x, y_m=y, crs="LOCAL", origin=(0.0, 0.0), pixel_size_m=(0.5, 0.5), georef={},
            filled=None, source="t")
    for t in (None, 0.4, 0.5, 1.0, 1.49, 2.0, 100.0):
        assert tuple(decimate(d, t)[2]) == decimation_factor(d, t)


@pytest.mark.parametrize("kind", ["smooth", "edge"])
def test_two_level_bound_holds_for_grid_means(kind):
    """The refined pixels' estimate: |m_k - m_2k| / (4^a - 1) (a = 3/4 at 16 samples, 1/2 at the
    others) bounds the 2k x 2k grid mean's real error, p99 over 2000 synthetic pixels with exact
    means (the integrands of the test above), at 4 ... 256 samples."""
    rng = np.random.default_rng(2737 if kind == "smooth" else 2738)
    n = 2000

    def grid(k):
        u = (np.arange(k) + 0.5) / k
        return np.meshgrid(u, u)
    for k in (1, 2, 4, 8):
        (U1, V1), (U2, V2) = grid(k), grid(2 * k)
        err2, est = np.empty(n), np.empty((n, 1))
        for i in range(n):
            if kind == "smooth":
                a, fx, fy, ph = rng.uniform(0.1, 0.8), rng.uniform(0.05, 1.5), rng.uniform(0.05, 1.5), rng.uniform(0, 6.3)

                def f(U, V):
                    return 1 + a * np.sin(2 * np.pi * (fx * U + fy * V) + ph)
                true = 1 + a * _mean_sin(fx, fy, ph)
            else:
                c, th, off = rng.uniform(0.2, 3.0), rng.uniform(0, np.pi), rng.uniform(-0.4, 0.4)

                def f(U, V):
                    return 1 + c * (((U - 0.5) * np.cos(th) + (V - 0.5) * np.sin(th)) > off)
                true = 1 + c * _area_beyond(np.cos(th), np.sin(th), off)
            m1, m2 = f(U1, V1).mean(), f(U2, V2).mean()
            err2[i] = abs(m2 - true) / true
            est[i] = A.two_level_bound([m1], [m2], [0.0], samples_fine=(2 * k) ** 2)
        real = float(np.percentile(err2, 99.0))
        e = A.sampling_quantile(np.zeros((0, 1)), np.zeros(0), bounds=est)[0]
        print(f"{kind} {(2 * k) ** 2} samples: real p99 {real:.3g}, two-level estimate {e:.3g}")
        assert real <= e, (kind, k, real, e)


def test_sampling_quantile_with_bounds_known_answer():
    # 1000 pixels with bounds 0..999 (x 1e-3) and none with a standard error: the 99.5th
    # percentile is the value with 5 above it (0.5 % of 1000): between 0.994 and 0.995
    b = (np.arange(1000) * 1e-3)[:, None]
    q = A.sampling_quantile(np.zeros((0, 1)), np.zeros(0), bounds=b)[0]
    assert 0.994 <= q <= 0.995


def test_tiled_render_with_accuracy_is_refused(tmp_path):
    """A tiled render (core.scale.scaleout) would run the adaptive render per tile, each with its own
    estimate and none for the mosaic: refused, naming [render] accuracy, before anything is written."""
    from ssmc_addon.core.scale.scaleout import plan_tiles
    from ssmc_addon.core.render.scene import load_scene
    from tests.scaleout_scene import make_scene
    sc = load_scene(make_scene(tmp_path / "t", 32, extra="accuracy = 0.1\n"))
    with pytest.raises(SSMCInputError) as ex:
        plan_tiles(sc, (2, 2))
    assert ex.value.field == "accuracy" and ex.value.entry == "[render]"


def test_estimate_record_sums_the_parts_per_band():
    e = A.Estimate(budget=0.05, bands=["b1", "b2"], pixels=7)
    e.parts["sampling"] = np.array([0.01, 0.03])
    e.parts["mesh"] = np.array([0.02, 0.03])
    e.parts["precision"] = np.array([2e-6, 2e-6])
    r = json.loads(json.dumps(e.record()))
    assert [b["estimate_p99"] for b in r["per_band"]] == pytest.approx([0.030002, 0.060002])
    assert r["meets_budget"] is False and r["estimate_p99_worst_band"] == pytest.approx(0.060002)
    assert r["per_band"][0]["budget_p99"] == 0.05 and r["interior_pixels"] == 7
    assert r["part_percentiles"] == {"sampling": 99.5, "mesh": 99.5}
