"""The tools of the checks of what limits B4, B7 and the coefficients of variation on the Landsat
scene (benchmarks/bench_imagery.py --physics-checks; docs/imagery.md section 6) give what they
say, against closed forms: the terrain response's exponents (Lambert a = 1, b = 0; sun-canopy-sensor
a = 1, b = -1) recovered from synthetic reflectances; each class's own trend removed leaves the
class means (the between-class part); Hay's circumsolar split keeps flat ground's irradiance and
gives Hay's slope irradiance; the adjacency radiance of a uniform surround by hand, and the dark
object taken again from what is left; the sign of a wrong path radiance: an under-subtracted one
gives a negative correlation with cos i, an over-subtracted one a positive one (issue #28's
candidate (e) said the other way round)."""
from __future__ import annotations

import math

import numpy as np
import pytest

from ssmc_addon.core.classification import classify as C
from ssmc_addon.core.physics.spectral import BandSet
from ssmc_addon.core.sensing.atmosphere import DARK_OBJECT_REFLECTANCE
from tests.core.test_imgterr_check import bench  # noqa: F401  (the fixture: benchmarks/bench_imagery.py loaded)

pytestmark = pytest.mark.core




def _terrain(n=(40, 50), seed=5, zenith=40.0):
    """cos i and cos s of facets of random slope (0-30 deg) and aspect under a sun at `zenith` (deg)."""
    rng = np.random.default_rng(seed)
    s = np.radians(rng.uniform(0.0, 30.0, n))
    asp = rng.uniform(0.0, 2 * np.pi, n)
    z = math.radians(zenith)
    ci = np.cos(s) * math.cos(z) + np.sin(s) * math.sin(z) * np.cos(asp)    # sun at azimuth 0
    return ci, np.cos(s)


def _lambert_image(rho, ci, cs, *, lp=(7.0, 1.7), zenith=40.0):
    """A two-band classifier Image of Lambertian facets of reflectance rho (ny, nx, 2): y = L_path +
    T rho (J cos i + E_sky V_d) / pi, V_d = (1 + cos s) / 2, nadir view."""
    bands = BandSet.gaussian([0.66, 0.83], [0.06, 0.13], names=["B3", "B4"])
    J, E, T = np.array([1250.0, 900.0]), np.array([100.0, 45.0]), np.array([0.87, 0.9])
    vd = (1 + cs) / 2
    y = np.asarray(lp) + T * rho * (J * ci[..., None] + E * vd[..., None]) / math.pi
    ny, nx = ci.shape
    pos = np.stack(np.meshgrid(np.arange(nx) * 30.0, -np.arange(ny) * 30.0), -1)
    return C.Image(radiance=y, incidence_deg=np.degrees(np.arccos(ci)), emission_deg=np.degrees(np.arccos(cs)),
                   azimuth_deg=np.zeros(ci.shape), sun_visibility=np.ones(ci.shape), sky_view=vd,
                   valid=np.ones(ci.shape, bool), bands=bands, direct=J, sky=E, transmittance=T,
                   path_radiance=np.asarray(lp, float), noise=None, sun_zenith_deg=zenith, normal_z=cs, position=pos)


def test_imgphys_canopy_exponents_recover_lambert_scs_and_a_weaker_response(bench):
    ci, cs = _terrain()
    m = ci > 0.05
    for a, b in ((1.0, 0.0), (1.0, -1.0), (0.6, -0.3)):           # Lambert; sun-canopy-sensor; the forest's kind
        rho = np.stack([0.04 * ci ** a * cs ** b, 0.3 * ci ** a * cs ** b], -1)
        got = bench.canopy_exponents(rho, ci, cs, m)
        assert got["a"] == pytest.approx([a, a], abs=1e-10) and got["b"] == pytest.approx([b, b], abs=1e-10)
        assert got["pixels"] == int(m.sum())


def test_imgphys_each_class_trend_removed_leaves_the_class_means(bench):
    ci, _ = _terrain()
    lab = np.where(np.arange(ci.size).reshape(ci.shape) % 3 == 0, 7, 9)
    mask = np.ones(ci.shape, bool)
    mean = {7: 0.30, 9: 0.45}
    slope = {7: (0.2, -0.05), 9: (-0.1, 0.4)}
    vals = np.zeros(ci.shape + (2,))
    for c in (7, 9):
        sel = lab == c
        for b in range(2):
            vals[..., b][sel] = mean[c] * (b + 1) + slope[c][b] * (ci[sel] - ci[sel].mean())
    got = bench.detrended_within(vals, ci, lab, mask)
    want = np.stack([np.where(lab == 7, 0.30, 0.45) * (b + 1) for b in range(2)], -1)
    assert np.allclose(got, want, atol=1e-12)
    # what is left correlates with cos i only through the classes' mean cos i
    d = ci[lab == 9].mean() - ci[lab == 7].mean()
    assert d != 0 and np.sign(np.corrcoef(ci.ravel(), got[..., 0].ravel())[0, 1]) == np.sign(d)


def test_imgphys_circumsolar_split_is_hays_sky_and_keeps_flat_ground(bench):
    ci, cs = _terrain(n=(6, 7))
    img = _lambert_image(np.full(ci.shape + (2,), 0.1), ci, cs)
    e0 = np.array([1550.0, 1040.0])
    hay, k = bench.circumsolar_split(img, e0)
    assert k == pytest.approx(img.direct / e0, rel=1e-15)
    cz = math.cos(math.radians(img.sun_zenith_deg))
    assert np.allclose(hay.direct * cz + hay.sky, img.direct * cz + img.sky, rtol=1e-13)
    vd = img.sky_view[..., None]
    got = hay.direct * ci[..., None] + hay.sky * vd
    want = img.direct * ci[..., None] + img.sky * (k * ci[..., None] / cz + (1 - k) * vd)     # Hay 1979
    assert np.allclose(got, want, rtol=1e-13)
    assert np.all(hay.sky < img.sky) and np.all(hay.direct > img.direct)


def test_imgphys_adjacency_of_a_uniform_surround_by_hand_and_the_dark_object_again(bench):
    ci, cs = _terrain(n=(30, 30))
    rho = np.stack([np.full(ci.shape, 0.05), np.full(ci.shape, 0.30)], -1)
    rho[0, 0] = (0.01, 0.012)                                     # the dark object
    img = _lambert_image(rho, ci, cs)
    t_d = np.array([0.06, 0.04])
    cz = math.cos(math.radians(img.sun_zenith_deg))
    eg = img.direct * cz + img.sky
    flat = math.pi * (img.radiance - img.path_radiance) / img.transmittance / eg        # by hand
    want_mean = t_d * flat.reshape(-1, 2).mean(0) * eg / math.pi
    got = bench.adjacency_radiance(img, t_d, sigma_m=0.0)
    assert np.allclose(got, want_mean, rtol=1e-12)
    local = bench.adjacency_radiance(img, t_d, sigma_m=300.0)     # 10 px: near the mean away from the dark pixel
    assert np.allclose(local[15, 15], want_mean, rtol=0.02)
    adj, ladj = bench.with_adjacency_removed(img, t_d, sigma_m=0.0)
    assert np.allclose(adj.radiance, img.radiance - want_mean, rtol=1e-12)
    # Chavez again on what is left: the darkest value less a 1 % reflector under the same atmosphere
    l1 = DARK_OBJECT_REFLECTANCE * img.transmittance * eg / math.pi
    want_lp = np.maximum(0.0, (img.radiance - want_mean).reshape(-1, 2).min(0) - l1)
    assert np.allclose(adj.path_radiance, want_lp, rtol=1e-12)


def test_imgphys_under_subtracted_path_radiance_gives_a_negative_correlation(bench):
    """Closed form: a Lambertian class corrected exactly by its illumination g(i) gives rho; with the
    path radiance wrong by -d (d of it left in the signal) it gives rho + d / (c g(i)): falling with
    cos i for d > 0 (under-subtracted), rising for d < 0 (over-subtracted)."""
    ci, cs = _terrain()
    rho = np.stack([np.full(ci.shape, 0.05), np.full(ci.shape, 0.3)], -1)
    img = _lambert_image(rho, ci, cs)
    g = img.transmittance * (img.direct * ci[..., None] + img.sky * img.sky_view[..., None]) / math.pi
    exact = (img.radiance - img.path_radiance) / g                  # = rho
    assert np.allclose(exact, rho, rtol=1e-12)
    m = ci > 0.05
    for d, sign in ((2.0, -1.0), (-2.0, 1.0)):
        # the path radiance taken as L_path - d: d is left in the signal (d > 0: under-subtracted)
        wrong = img.radiance - (img.path_radiance - np.array([0.0, d]))
        with_error = wrong / g
        assert np.allclose(with_error[..., 1], rho[..., 1] + d / g[..., 1], rtol=1e-12)
        r = np.corrcoef(ci[m], with_error[..., 1][m])[0, 1]
        # rho is one value here: the correlation is sign(d) corr(cos i, 1 / g), and 1 / g falls with cos i
        inv = np.corrcoef(ci[m], 1.0 / g[..., 1][m])[0, 1]
        assert inv < 0 and r == pytest.approx(np.sign(d) * inv, rel=1e-9) and np.sign(r) == sign, (d, r)
        # the tool undoes it to first order: the value scaled by its ground signal less d
        shifted = C.Image(**{**img.__dict__, "path_radiance": img.path_radiance - np.array([0.0, d])})
        back = bench.path_shift_first_order(with_error, shifted, 1, d)
        assert np.allclose(back[m], rho[..., 1][m], rtol=1e-12)


def test_imgphys_markdown_has_a_row_per_candidate_and_the_c_correction_beneath(bench):
    st = {"corr_cos_i": [0.01, -0.025], "cv": [0.2835, 0.2084]}
    cc = {"corr_cos_i": [0.0028, -0.0045], "cv": [0.2925, 0.2066]}
    sets = {"vegetated (NDVI > 0.5)": {"tnr": st, "c_correction": cc}, "forest class": {"tnr": st, "c_correction": cc}}
    doc = {"bands": ["B3", "B4"], "baseline": sets, "e_path_radiance": {"dark_object_no_1pct_reflector": sets}}
    md = bench.physics_markdown(doc)
    assert "| baseline (the command) | TNR | +0.0100 / 0.2835 | -0.0250 / 0.2084 |" in md
    assert "|  | C | +0.0028 / 0.2925 | -0.0045 / 0.2066 |" in md
    assert "(e) B4 path radiance = L_dark (no 1 % reflector)" in md and "Hay" not in md      # absent rows left out
    assert "pasture class" not in md
