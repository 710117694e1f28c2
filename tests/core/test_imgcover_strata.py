"""Issue #28 leads (A) and (B) (docs/imagery.md sections 1 and 6): the default strata's schemes
(core.fit.imagefit.STRATA_SCHEMES: NDVI thresholds, k-means in band space with a fixed seed) give
the pixels their stated rules select, with each class's rule (thresholds or centroid) recorded in
the training areas and the learned entry; and the tools of the canopy-law check
(benchmarks/bench_imagery.py --canopy-law) against closed forms: the canopy geometry is the true
one on flat ground, the canopy law does not depend on the emission angle at a fixed incidence,
and the training-bin fit picks the law that made the data."""
from __future__ import annotations

import math

import numpy as np
import pytest

from ssmc_addon.core.fit import imagefit as F
from ssmc_addon.core.physics.geometry import geometry_from_angles
from ssmc_addon.core.physics.hapke import evaluate
from ssmc_addon.errors import SSMCInputError
from tests.core.test_imginv_learn import TRUE, terrain_image
from tests.core.test_imgterr_check import bench  # noqa: F401  (the fixture: benchmarks/bench_imagery.py loaded)

pytestmark = pytest.mark.core


def _lambert(img, rho):
    """Set img's radiance to Lambertian facets of reflectance rho (ny, nx, nb): y = L_path + T rho
    (J cos i vis + E_sky V_d) / pi (the inverse of core.fit.imagefit.lambert_rho, written out)."""
    mu0 = np.cos(np.radians(img.incidence_deg))[..., None]
    irr = img.direct * mu0 * img.sun_visibility[..., None] + img.sky * img.sky_view[..., None]
    img.radiance = img.path_radiance + img.transmittance * rho * irr / math.pi
    return img


def _ndvi_image(seed=3):
    """Facets whose red / near-infrared reflectances give NDVI values on a grid 0.405, 0.415, ...,
    0.955 (never on a threshold), in random order; the NDVI put in is returned beside the image."""
    img = terrain_image(seed=seed)
    ny, nx = img.shape
    rng = np.random.default_rng(seed)
    v = rng.choice(0.405 + 0.01 * np.arange(56), size=(ny, nx))
    nir = 0.3
    red = nir * (1 - v) / (1 + v)
    rho = np.broadcast_to(np.array([0.03, 0.05, 0.04, nir, 0.15, 0.07]), (ny, nx, 6)).copy()
    rho[..., 2] = red
    img.valid = np.ones((ny, nx), bool)
    return _lambert(img, rho), v


def test_imgcover_ndvi_schemes_select_their_stated_ndvi_intervals():
    img, v = _ndvi_image()
    a2 = F.threshold_strata(img)                          # the default: ndvi2
    assert F.DEFAULT_STRATA == "ndvi2"
    want2 = {"forest": v > 0.80, "pasture": (v > 0.50) & (v <= 0.75)}
    assert set(a2.classes) == set(want2)
    for k, m in want2.items():
        assert np.array_equal(a2.classes[k], np.flatnonzero(m)), k
    assert a2.rules == {"forest": "NDVI > 0.80", "pasture": "0.50 < NDVI <= 0.75"}
    a3 = F.threshold_strata(img, scheme="ndvi3")
    want3 = {"forest": v > 0.80, "pasture": (v > 0.50) & (v <= 0.65), "open_forest": (v > 0.65) & (v <= 0.80)}
    assert set(a3.classes) == set(want3)
    for k, m in want3.items():
        assert np.array_equal(a3.classes[k], np.flatnonzero(m)), k
    assert "ndvi3" in a3.source and a3.rules["open_forest"] == "0.65 < NDVI <= 0.80"
    with pytest.raises(SSMCInputError) as e:
        F.threshold_strata(img, scheme="ndvi9")
    assert e.value.field == "--strata" and "ndvi9" in str(e.value)


#: three covers (rho per band B1..B7), all NDVI > 0.5: 0.88, 0.77, 0.60
COVERS = np.array([[0.020, 0.040, 0.020, 0.31, 0.14, 0.05],
                   [0.040, 0.070, 0.050, 0.39, 0.24, 0.11],
                   [0.060, 0.090, 0.090, 0.36, 0.30, 0.17]])


def test_imgcover_kmeans3_separates_three_covers_and_records_their_centroids():
    img = terrain_image(seed=4)
    ny, nx = img.shape
    rng = np.random.default_rng(4)
    cover = rng.integers(0, 3, (ny, nx))
    rho = COVERS[cover] * (1 + 0.03 * rng.standard_normal((ny, nx, 6)))
    img.valid = np.ones((ny, nx), bool)
    _lambert(img, rho)
    a = F.threshold_strata(img, scheme="kmeans3")
    names = ("forest", "open_forest", "pasture")           # decreasing centroid NDVI
    assert set(a.classes) == set(names)
    lit = F.sunlit(img, np.arange(ny * nx))
    for k, name in enumerate(names):
        got = np.zeros(ny * nx, bool)
        got[a.classes[name]] = True
        truth = (cover == k).reshape(-1)
        assert np.mean(got[lit] == truth[lit]) > 0.99, name
        # the centroid (as rho per band) is recorded in the class's rule, and is the cover's (3 % scatter,
        # ~1,600 px: the centroid's own scatter is < 0.1 %; the geometric mean is the cover's within 0.05 %)
        rule = a.rules[name]
        vals = [float(x.split()[1]) for x in rule.split("centroid rho ")[1].split(" (NDVI")[0].split(", ")]
        assert np.allclose(vals, COVERS[k], rtol=0.01), (name, vals)
        assert f"seed {F.KMEANS_SEED}" in rule
    again = F.threshold_strata(img, scheme="kmeans3")
    assert all(np.array_equal(again.classes[n], a.classes[n]) for n in names)    # the fixed seed


def test_imgcover_learned_entry_records_its_training_rule():
    img = terrain_image(n=(40, 60), seed=2)
    idx = np.flatnonzero(img.valid.reshape(-1))
    areas = F.TrainingAreas(classes={"forest": idx}, source="thresholds (ndvi2): forest: NDVI > 0.80",
                            kind="thresholds", rules={"forest": "NDVI > 0.80"})
    fits, entries, _ = F.learn(img, areas, shape_per_band=False)
    assert entries[0]["metadata"]["training_rule"] == "NDVI > 0.80"


# --- lead (B): the canopy law's tools (benchmarks/bench_imagery.py) --------------------------------------

def test_imgcover_canopy_geometry_is_the_true_geometry_on_flat_ground(bench):
    # flat ground: i = the sun's zenith, e = the view's; the canopy law is then Hapke's itself
    for ev, psi in ((0.0, 0.0), (6.0, 35.0), (7.5, 150.0)):
        gt = geometry_from_angles(np.array([40.0]), np.array([ev]), np.array([psi]))
        gc = bench.canopy_geometry(gt, 40.0, ev)
        for f in ("mu0", "mu", "g", "cos_g"):
            assert np.allclose(getattr(gc, f), getattr(gt, f), atol=1e-12), (ev, f)
        if ev > 0:
            assert np.allclose(gc.psi, gt.psi, atol=1e-9), ev
        p = TRUE
        assert np.allclose(evaluate(p, gc, quantity="reff").total, evaluate(p, gt, quantity="reff").total, rtol=1e-12)


def test_imgcover_canopy_law_does_not_depend_on_the_emission_at_a_fixed_incidence(bench):
    # three slopes seen from nadir with the same incidence i = 30 deg under a sun at zenith 40 deg: the
    # emission about the normal is the slope (15, 25, 40 deg) and the true phase the sun's zenith
    i = np.full(3, 30.0)
    e = np.array([15.0, 25.0, 40.0])
    # cos g = cos i cos e + sin i sin e cos psi = cos 40 deg (nadir view): psi from it
    cpsi = (math.cos(math.radians(40.0)) - np.cos(np.radians(i)) * np.cos(np.radians(e))) / (
        np.sin(np.radians(i)) * np.sin(np.radians(e)))
    psi = np.degrees(np.arccos(cpsi))
    gt = geometry_from_angles(i, e, psi)
    assert np.allclose(gt.g, math.radians(40.0), atol=1e-9)
    gc = bench.canopy_geometry(gt, 40.0, 0.0)
    canopy = np.asarray(evaluate(TRUE, gc, quantity="reff").total)
    hapke = np.asarray(evaluate(TRUE, gt, quantity="reff").total)
    assert np.allclose(canopy, canopy[0], rtol=1e-12)            # one value at one incidence: b = 0
    assert np.all(np.ptp(hapke, axis=0) / hapke.mean(0) > 0.01)  # Hapke's depends on e there


def test_imgcover_training_fit_picks_the_law_that_made_the_data(bench):
    img = terrain_image(n=(50, 60), seed=6, scatter=0.0)
    lit = F.sunlit(img, np.flatnonzero(img.valid.reshape(-1)))
    i, e, psi = (np.asarray(a, np.float64).reshape(-1)[lit] for a in (img.incidence_deg, img.emission_deg,
                                                                      img.azimuth_deg))
    zero = np.zeros((i.size, 6))
    mi, me, mp, _, _, _, _ = F.bin_geometries(i, e, psi, zero + 1.0)
    gt = geometry_from_angles(mi, me, mp)
    gc = bench.canopy_geometry(gt, img.sun_zenith_deg, 0.0)
    rng = np.random.default_rng(6)
    for law, geom in (("hapke", gt), ("canopy", gc)):
        m = np.asarray(evaluate(TRUE, geom, quantity="reff").total).reshape(-1, 6)
        sig = 0.005 * m
        y = m + sig * rng.standard_normal(m.shape)
        start = TRUE.replace(w=np.asarray(TRUE.w) * 1.1, xi=-0.2)
        xh, chi_h, _, _ = bench.fit_law(start, gt, y, sig, "exact", starts_deg=(12.0,))
        xc, chi_c, _, _ = bench.fit_law(start, gc, y, sig, "exact", starts_deg=(12.0,))
        dof = y.size - 8
        own, other, x = (chi_h, chi_c, xh) if law == "hapke" else (chi_c, chi_h, xc)
        assert own < 1.2 * dof, (law, own, dof)                   # the true law fits to the noise
        assert other > own + 50.0, (law, own, other)              # BIC (same k): the true law chosen
        # and gives back the roughness that made the data (0.5 % noise on ~650 bins x 6 bands; w and xi
        # trade at the one phase angle of a nadir image, docs/imagery.md section 2, so they are not compared)
        assert abs(x[-1] - TRUE.theta_bar_deg) < 1.0, (law, x)
