"""Issue #28 item 6: the empirical topographic corrections (C-correction, Minnaert, SCS+C) against
reflectances made with their own laws, and the terrain-normalised reflectance against the Hapke
model evaluated directly at the reference geometry (core.sensing.topocorr)."""
from __future__ import annotations

import math

import numpy as np
import pytest

from ssmc_addon.core.classification import classify as C
from ssmc_addon.core.sensing import topocorr as T
from ssmc_addon.core.physics.geometry import geometry_from_angles
from ssmc_addon.core.physics.hapke import evaluate
from ssmc_addon.core.physics.params import HapkeParams
from ssmc_addon.core.physics.spectral import BandSet


def image_with_rho(rho_fn, n=(40, 50), seed=0):
    """An Image whose flat-terrain reflectance rho = pi (y - Lp) / T / (J cos z + E) is rho_fn(cos i, cos s)."""
    rng = np.random.default_rng(seed)
    bands = BandSet.gaussian([0.66, 0.83], [0.06, 0.13], names=["red", "nir"])
    slope = rng.uniform(0, 40, n)
    i = rng.uniform(5, 80, n)
    cz = math.cos(math.radians(40.0))
    direct, sky, T_, Lp = np.array([1200.0, 900.0]), np.array([100.0, 40.0]), np.array([0.9, 0.95]), np.array([5.0, 1.0])
    rho = rho_fn(np.cos(np.radians(i)), np.cos(np.radians(slope)))
    y = rho * T_ * (direct * cz + sky) / math.pi + Lp
    img = C.Image(radiance=y, incidence_deg=i, emission_deg=slope, azimuth_deg=np.zeros(n), sun_visibility=np.ones(n),
                  sky_view=np.ones(n), valid=np.ones(n, bool), bands=bands, direct=direct, sky=sky, transmittance=T_,
                  path_radiance=Lp, noise=None, sun_zenith_deg=40.0, normal_z=np.cos(np.radians(slope)))
    return img


def test_imginv_c_correction_and_scs_c_recover_their_law():
    m, c = np.array([0.2, 0.5]), np.array([0.8, 1.5])
    img = image_with_rho(lambda ci, cs: m * (ci[..., None] + c))
    out, coefs = T.empirical(img, mask=np.ones(img.shape, bool))
    np.testing.assert_allclose(coefs["all"]["c"], c, rtol=1e-9)
    cz = math.cos(math.radians(40.0))
    lit = T.sunlit_mask(img)
    np.testing.assert_allclose(out["c_correction"][lit], np.broadcast_to(m * (cz + c), out["c_correction"][lit].shape),
                               rtol=1e-9)
    # SCS+C: rho (cos s cos z + c) / (cos i + c) = m (cos s cos z + c)
    cs = np.cos(np.radians(img.emission_deg))[lit]
    np.testing.assert_allclose(out["scs_c"][lit], m * (cs[:, None] * cz + c), rtol=1e-9)


def test_imginv_minnaert_recovers_its_law():
    k, rn = np.array([0.6, 0.85]), np.array([0.05, 0.3])
    # L cos e = L_n (cos i cos e)^k  (nadir view: e = s)  ->  rho = rho_n cos(i)^k cos(s)^(k - 1)
    img = image_with_rho(lambda ci, cs: rn * ci[..., None] ** k * cs[..., None] ** (k - 1))
    out, coefs = T.empirical(img, mask=np.ones(img.shape, bool))
    np.testing.assert_allclose(coefs["all"]["k"], k, rtol=1e-9)
    cz = math.cos(math.radians(40.0))
    lit = T.sunlit_mask(img)
    np.testing.assert_allclose(out["minnaert"][lit], np.broadcast_to(rn * cz ** k, out["minnaert"][lit].shape), rtol=1e-9)


def test_imginv_strata_get_their_own_coefficients():
    m1, c1, m2, c2 = 0.2, 0.5, 0.4, 2.0
    img = image_with_rho(lambda ci, cs: np.stack([m1 * (ci + c1), m1 * (ci + c1)], -1))
    strata = np.zeros(img.shape, np.int64)
    strata[:, 25:] = 1
    ci = np.cos(np.radians(img.incidence_deg))
    right = strata == 1
    rho = np.where(right, m2 * (ci + c2), m1 * (ci + c1))
    cz = math.cos(math.radians(40.0))
    img.radiance = (np.stack([rho, rho], -1) * img.transmittance * (img.direct * cz + img.sky) / math.pi
                    + img.path_radiance)
    out, coefs = T.empirical(img, strata=strata)
    assert coefs[0]["c"][0] == pytest.approx(c1, rel=1e-9) and coefs[1]["c"][0] == pytest.approx(c2, rel=1e-9)
    np.testing.assert_allclose(out["c_correction"][right][:, 0], m2 * (cz + c2), rtol=1e-9)


def test_imginv_terrain_normalised_reflectance_is_the_model_at_the_reference_geometry():
    bands = BandSet.gaussian([0.66, 0.83], [0.06, 0.13], names=["red", "nir"])
    p = HapkeParams(w=[0.1, 0.6], h=0.1, b0=0.0, xi=-0.2, theta_bar_deg=15.0)
    n = (20, 20)
    rng = np.random.default_rng(4)
    w = np.stack([rng.uniform(0.05, 0.2, n), rng.uniform(0.4, 0.8, n)], -1)
    img = C.Image(radiance=np.zeros(n + (2,)), incidence_deg=np.full(n, 30.0), emission_deg=np.zeros(n),
                  azimuth_deg=np.zeros(n), sun_visibility=np.ones(n), sky_view=np.ones(n), valid=np.ones(n, bool),
                  bands=bands, direct=np.array([1000.0, 800.0]), sky=np.zeros(2), transmittance=np.ones(2),
                  path_radiance=np.zeros(2), noise=None, sun_zenith_deg=35.0)
    cands = C.Candidates(codes=[7], params={7: p})
    tnr, rec = T.terrain_normalised(img, cands, np.full(n, 7), w)
    assert rec["incidence_deg"] == 35.0 and rec["emission_deg"] == 0.0
    g = geometry_from_angles(np.array([35.0]), np.array([0.0]), np.array([0.0]))
    for r, c in ((0, 0), (5, 7), (19, 3)):
        want = np.asarray(evaluate(p.replace(w=w[r, c]), g, quantity="reff").total).reshape(-1)
        # linear interpolation on W_GRID_N points: REFF is smooth in w, error << 1e-4
        np.testing.assert_allclose(tnr[r, c], want, rtol=1e-4)
    tnr2, rec2 = T.terrain_normalised(img, cands, np.full(n, 7), w, reference={"incidence_deg": 20.0})
    want = np.asarray(evaluate(p.replace(w=w[2, 2]), geometry_from_angles(np.array([20.0]), np.array([0.0]),
                                                                          np.array([0.0])), quantity="reff").total)
    np.testing.assert_allclose(tnr2[2, 2], want.reshape(-1), rtol=1e-4)
    # a pixel of another code (not a candidate) stays NaN
    lab = np.full(n, 7)
    lab[0, 0] = 99
    tnr3, _ = T.terrain_normalised(img, cands, lab, w)
    assert np.all(np.isnan(tnr3[0, 0])) and np.all(np.isfinite(tnr3[1:]))


def test_imginv_stats_correlation_and_cv():
    rng = np.random.default_rng(1)
    ci = rng.uniform(0.2, 1.0, (30, 30))
    v = np.stack([2.0 + ci, np.full(ci.shape, 3.0) + 0.1 * rng.standard_normal(ci.shape)], -1)
    st = T.stats(v, ci, np.ones(ci.shape, bool))
    assert st["corr_cos_i"][0] == pytest.approx(1.0, abs=1e-12)
    x = v[..., 1].ravel()
    assert st["cv"][1] == pytest.approx(np.std(x) / np.mean(x), rel=1e-12)
