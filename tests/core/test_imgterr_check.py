"""The tools of the terrain-reflected-irradiance check (benchmarks/bench_imagery.py
--terrain-irradiance; docs/imagery.md section 6) give what they say: E_t = (1 - V_d) rho_s
(J cos z_s + E_sky) against hand arithmetic; the partial slope with its controls held (a known
coefficient recovered where the plain slope is biased) and its block-jackknife 1-sigma against
the ordinary least-squares standard error; the experiment's wrapped forward model (the term
reflected like the sky's light) equals the unwrapped model with the sky irradiance raised by E_t
on pixels that see the whole sky, and the wrappers are undone on leaving."""
from __future__ import annotations

import importlib.util
import math
import sys
from pathlib import Path

import numpy as np
import pytest

from ssmc_addon.core.classification import classify as C
from ssmc_addon.core.files.outputs import geometry_layers
from ssmc_addon.core.fit import imagefit as F
from ssmc_addon.core.physics.params import HapkeParams
from ssmc_addon.core.physics.spectral import BandSet

ROOT = Path(__file__).resolve().parents[2]
pytestmark = pytest.mark.core


@pytest.fixture(scope="module")
def bench():
    sys.path.insert(0, str(ROOT / "benchmarks"))
    try:
        spec = importlib.util.spec_from_file_location("bench_imagery_imgterr", ROOT / "benchmarks/bench_imagery.py")
        mod = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(mod)
    finally:
        sys.path.remove(str(ROOT / "benchmarks"))
    return mod


def _image(sky_view, n=(8, 10), seed=3):
    """Facets of random slope (0-30 deg) and aspect, sun at azimuth 62, elevation 50 deg, nadir view;
    two bands; radiance from the classifier's model of one Hapke material."""
    bands = BandSet.gaussian([0.66, 0.83], [0.06, 0.13], names=["B3", "B4"])
    rng = np.random.default_rng(seed)
    slope = np.radians(rng.uniform(0, 30, n))
    asp = rng.uniform(0, 2 * np.pi, n)
    nrm = np.stack([np.sin(slope) * np.sin(asp), np.sin(slope) * np.cos(asp), np.cos(slope)], -1)
    az, el = math.radians(62.0), math.radians(50.0)
    s = np.array([math.sin(az) * math.cos(el), math.cos(az) * math.cos(el), math.sin(el)])
    g = geometry_layers(nrm, np.zeros(n + (3,)), s, to_view=np.array([0.0, 0.0, 1.0]))
    img = C.Image(radiance=np.full(n + (2,), 40.0), incidence_deg=g["geometry.incidence_deg"],
                  emission_deg=g["geometry.emission_deg"], azimuth_deg=g["geometry.azimuth_deg"],
                  sun_visibility=np.ones(n), sky_view=np.broadcast_to(sky_view, n).astype(float),
                  valid=np.ones(n, bool), bands=bands, direct=np.array([1250.0, 900.0]), sky=np.array([100.0, 45.0]),
                  transmittance=np.array([0.87, 0.88]), path_radiance=np.array([7.0, 1.7]), noise=None,
                  sun_zenith_deg=40.0, normal_z=np.cos(slope))
    return img


def test_imgterr_terrain_irradiance_against_hand_arithmetic(bench):
    img = _image(1.0, n=(1, 3))
    img.sky_view = np.array([[1.0, 0.75, (1 + math.cos(math.radians(60))) / 2]])    # flat; V_d 0.75; 60 deg plane
    img.sun_zenith_deg = 60.0
    img.direct, img.sky = np.array([1000.0, 800.0]), np.array([100.0, 40.0])
    e_t = bench.terrain_irradiance(img, np.array([0.3, 0.05]))
    # (1 - V_d) rho_s (J cos 60 + E_sky): band 1 0.3 x 600 = 180, band 2 0.05 x 440 = 22 W m^-2 um^-1 per unit 1 - V_d
    want = np.array([[[0.0, 0.0], [45.0, 5.5], [45.0, 5.5]]])
    assert np.allclose(e_t, want, rtol=1e-12, atol=1e-12)


def test_imgterr_partial_slope_holds_its_controls_and_its_jackknife_matches_ols(bench):
    rng = np.random.default_rng(11)
    n = 4000
    c = rng.uniform(0.3, 1.0, n)
    x = 0.02 / c + 0.002 * rng.standard_normal(n)          # correlated with the control, as delta with cos i
    y_exact = 2.0 + 3.0 * c + 0.7 * x
    blocks = np.arange(n) // 20                              # 200 blocks of independent samples
    s, sig = bench.partial_slope(y_exact, x, [c], blocks)
    assert s == pytest.approx(0.7, abs=1e-9) and sig < 1e-8
    plain = np.polyfit(x, y_exact, 1)[0]                     # without the control: far from 0.7
    assert abs(plain - 0.7) > 10.0
    y = y_exact + 0.01 * rng.standard_normal(n)
    s, sig = bench.partial_slope(y, x, [c], blocks)
    X = np.column_stack([np.ones(n), c, x])
    beta, res, *_ = np.linalg.lstsq(X, y, rcond=None)
    se = math.sqrt(res[0] / (n - 3) * np.linalg.inv(X.T @ X)[2, 2])
    assert s == pytest.approx(beta[2], rel=1e-9)
    assert abs(s - 0.7) < 4 * se
    # the delete-one-block jackknife of independent samples estimates the OLS standard error: with 200
    # blocks its own relative sampling error is about 1 / sqrt(2 x 200) = 5 %; 25 % is 5 of those
    assert sig == pytest.approx(se, rel=0.25)


def test_imgterr_wrapped_model_equals_the_model_with_the_sky_raised_by_e_t(bench):
    p = HapkeParams(w=[0.12, 0.75], h=0.1, b0=0.0, xi=-0.3, theta_bar_deg=18.0)
    cands = C.Candidates(codes=[7], params={7: p})
    img = _image(1.0)                                        # V_d = 1: the sky term is E_sky q(mu)
    idx = np.arange(img.valid.size)
    e_t = np.stack([np.full(img.shape, 30.0), np.full(img.shape, 12.0)], -1)
    raised = C.Image(**{**img.__dict__, "sky": img.sky + np.array([30.0, 12.0])})
    tables = C._sky_tables(cands, img.h_function)
    want_m = C.predict_hapke(raised, cands, idx, tables)
    want_rho = F.lambert_rho(raised, idx)
    q = np.array([0.04, 0.2])
    want_reff = F.observed_reff(raised, idx, q)
    originals = (F.lambert_rho, F.observed_reff, C.predict_hapke)
    with bench._TerrainTermInModel(e_t):
        got_m = C.predict_hapke(img, cands, idx, tables)
        got_rho = F.lambert_rho(img, idx)
        got_reff = F.observed_reff(img, idx, q)
    assert (F.lambert_rho, F.observed_reff, C.predict_hapke) == originals
    assert np.allclose(got_m, want_m, rtol=1e-10)
    assert np.allclose(got_rho, want_rho, rtol=1e-10)
    assert np.allclose(got_reff, want_reff, rtol=1e-10)
    # and the term is there: without it the model is lower by T q E_t, q > 0
    assert np.all(C.predict_hapke(img, cands, idx, tables) < got_m)
