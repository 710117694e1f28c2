"""Synthetic recovery (issue #8): noise-free data recover the truth; 1% noise gives honest 2-sigma
intervals; non-identifiable parameters are flagged. Truth is generated with the physics core
(core.physics.hapke.evaluate), the same forward model the fit inverts."""
import numpy as np
import pytest

from ssmc_addon.core.fit import fitting
from ssmc_addon.core.fit import fit_model
from ssmc_addon.core.physics.geometry import geometry_from_angles
from ssmc_addon.core.physics.hapke import evaluate
from ssmc_addon.core.fit.measurements import from_arrays
from ssmc_addon.core.physics.params import HapkeParams


def rich_geometry():
    """Incidences 10-70 deg, emissions 0-75 deg, azimuths from the hot spot (psi = 0, g = 0 at
    e = i) to forward (psi = 180, g up to 145 deg): phase angles below 5 deg and above 100 deg."""
    I, E, P = np.meshgrid([10.0, 30.0, 50.0, 70.0], [0.0, 10, 20, 30, 45, 60, 75],
                          [0.0, 2, 5, 10, 30, 60, 90, 135, 180], indexing="ij")
    return I.ravel(), E.ravel(), P.ravel()


def synth(params, i, e, psi, h_function="exact"):
    return evaluate(params, geometry_from_angles(i, e, psi), h_function=h_function, quantity="reff").total


@pytest.mark.parametrize("truth,settings", [
    (dict(w=[0.25, 0.6, 0.92], b0=0.8, h=0.07, xi=-0.25), dict()),
    (dict(w=[0.4, 0.75], b0=1.2, h=0.2, xi=0.3, theta_bar_deg=18.0), dict(fit_theta_bar=True)),
    (dict(w=[0.5, 0.8], h=0.05, xi=-0.1), dict(b0="paper", h_function="hapke2002")),
    (dict(w=[0.3, 0.6], b0=0.8, h=0.07, xi=-0.2, n=1.6, s=4.0), dict(specular=True)),
    (dict(w=[0.3, 0.6], b0=0.8, h=0.07, phase="dhg", b=0.4, c=0.3), dict(phase="dhg")),
])
def test_noise_free_recovery_to_1e3(truth, settings):
    i, e, psi = rich_geometry()
    hf = settings.get("h_function", "exact")
    nb = len(truth["w"])
    p = HapkeParams(**{**truth, "b0": None if "b0" not in truth else [truth["b0"]] * nb})
    y = synth(p, i, e, psi, hf)
    res = fitting.fit(from_arrays(i, e, psi, y), fit_model.FitSettings(n_starts=4, **settings))
    assert res.ok
    for k, w in enumerate(truth["w"]):
        assert res.param(f"w[band{k + 1}]") == pytest.approx(w, abs=1e-3)
    for name in ("b0", "h", "xi", "b", "c", "theta_bar_deg", "n", "s"):
        if name in truth and name in res.names:
            # theta-bar in degrees: 1e-3 relative to its value
            tol = 1e-3 * (truth[name] if name == "theta_bar_deg" else 1.0)
            assert res.param(name) == pytest.approx(truth[name], abs=tol), name
            assert res.identifiable(name), [d.message for d in res.flagged(parameter=name)]
    assert res.rmse < 1e-6
    assert not res.flagged("outliers")


def test_noise_coverage_200_materials():
    """1% Gaussian noise (sigma = 1% of the value, given to the fit): the truth lies within the
    reported 2-sigma for >= 90% of the parameters the fit calls identifiable. For Gaussian errors
    and a locally linear model the expected coverage is 95.4%; with ~1000 parameter checks the
    binomial standard error is ~0.7%, so 90% is > 7 standard errors below expectation (not tuned).
    Kept fast: 2 bands, a 60-geometry subset, 2 starts, the hapke2002 H (same model as the data)."""
    rng = np.random.default_rng(20261213)
    i, e, psi = rich_geometry()
    keep = rng.choice(i.size, 60, replace=False)
    keep = np.union1d(keep, np.flatnonzero((psi == 0) & (np.abs(e - i) <= 10)))  # hot spot
    keep = np.union1d(keep, np.flatnonzero((psi == 180) & (e >= 45)))            # forward
    i, e, psi = i[keep], e[keep], psi[keep]
    geom = geometry_from_angles(i, e, psi)
    inside = total = flagged = 0
    for _ in range(200):
        truth = dict(w=rng.uniform(0.1, 0.95, 2), b0=rng.uniform(0.2, 1.5), h=rng.uniform(0.02, 0.4),
                     xi=rng.uniform(-0.5, 0.5))
        p = HapkeParams(w=truth["w"], b0=[truth["b0"]] * 2, h=truth["h"], xi=truth["xi"])
        y0 = evaluate(p, geom, h_function="hapke2002", quantity="reff").total
        sig = 0.01 * y0
        y = y0 + sig * rng.standard_normal(y0.shape)
        res = fitting.fit(from_arrays(i, e, psi, y, sigma=sig),
                          fit_model.FitSettings(h_function="hapke2002", n_starts=2,
                                              seed=int(rng.integers(1 << 30))))
        tv = {"w[band1]": truth["w"][0], "w[band2]": truth["w"][1], "b0": truth["b0"],
              "h": truth["h"], "xi": truth["xi"]}
        for n, t in tv.items():
            if not res.identifiable(n):
                flagged += 1
                continue
            total += 1
            inside += abs(res.param(n) - t) <= 2 * res.uncertainty(n)
    frac = inside / total
    print(f"coverage {frac:.3f} over {total} identifiable parameters ({flagged} flagged)")
    assert total >= 700
    assert frac >= 0.90


def test_non_identifiable_parameters_are_flagged():
    """No phase angle below 5 deg and none above 100 deg: b0/h and xi must be reported as not
    constrained by the geometry set (notes section 6)."""
    i, e, psi = np.meshgrid([30.0, 50.0], [0.0, 20, 40, 60], [60.0, 90, 120], indexing="ij")
    i, e, psi = i.ravel(), e.ravel(), psi.ravel()
    from ssmc_addon.core.fit.measurements import phase_angle_deg
    g = phase_angle_deg(i, e, psi)
    assert g.min() > 5 and g.max() < 100
    p = HapkeParams(w=[0.5, 0.7], b0=[1.0, 1.0], h=0.06, xi=-0.2)
    res = fitting.fit(from_arrays(i, e, psi, synth(p, i, e, psi)), fit_model.FitSettings(n_starts=4))
    codes = {d.code for d in res.diagnostics}
    assert "geometry:no_opposition" in codes and "geometry:no_forward" in codes
    for n in ("b0", "h", "xi"):
        assert not res.identifiable(n), n
    assert res.identifiable("w[band1]") or res.flagged("strong_correlation")


def test_large_problem_uses_lsmr_and_recovers():
    """300 geometries x 8 bands = 2400 residuals: the trust-region solver switches to LSMR
    (tr_solver='auto'); the noise-free truth still comes back to 1e-3."""
    rng = np.random.default_rng(3)
    i, e, psi = rng.uniform(0, 75, 300), rng.uniform(0, 80, 300), rng.uniform(0, 180, 300)
    i[:20], e[:20], psi[:20] = 40.0, rng.uniform(36, 44, 20), rng.uniform(0, 8, 20)   # near g = 0
    truth = dict(w=np.linspace(0.2, 0.9, 8), b0=[0.7] * 8, h=0.09, xi=0.2)
    y = synth(HapkeParams(**truth), i, e, psi, "hapke2002")
    res = fitting.fit(from_arrays(i, e, psi, y), fit_model.FitSettings(h_function="hapke2002", n_starts=2))
    assert res.n_values > 2000 and res.ok
    np.testing.assert_allclose(res.w(), truth["w"], atol=1e-3)
    for n, t in (("b0", 0.7), ("h", 0.09), ("xi", 0.2)):
        assert res.param(n) == pytest.approx(t, abs=1e-3), n
