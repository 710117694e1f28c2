"""The fit's Jacobian with the closed-form columns of b0, h and xi (jacobian="grouped",
fit_model._Model.derivatives) equals the one that differences every column through the model
(jacobian="grouped_fd"), column by column: REFF is linear in b0, hb and p(g) (paper Eq. 2), so the
forward-difference quotients in closed form differ from the differenced model only by rounding
(relative ~1e-10 of the column; 1e-7 leaves room for the 1e-6 step's cancellation). Where no closed
form applies (b0 from w in the paper mode, the dhg phase function's b, c) the columns are differenced."""
import numpy as np
import pytest

from ssmc_addon.core.fit import fit_model, fitting
from ssmc_addon.core.physics.geometry import geometry_from_angles
from ssmc_addon.core.physics.hapke import evaluate
from ssmc_addon.core.fit.measurements import from_arrays
from ssmc_addon.core.physics.params import HapkeParams


def _meas(n=40, nb=4, seed=3):
    rng = np.random.default_rng(seed)
    i, e, psi = rng.uniform(0, 70, n), rng.uniform(0, 75, n), rng.uniform(0, 180, n)
    p = HapkeParams(w=np.linspace(0.3, 0.8, nb), b0=[0.9] * nb, h=0.1, xi=-0.25, theta_bar_deg=15.0)
    y = evaluate(p, geometry_from_angles(i, e, psi), quantity="reff").total
    sig = 0.01 * y
    return from_arrays(i, e, psi, y * (1 + 0.01 * rng.standard_normal(y.shape)), sigma=sig,
                       bands=tuple(f"b{k}" for k in range(nb)))


def _jac(meas, settings):
    y, sig = meas.reff()
    used = meas.mask.copy()
    model = fit_model._Model(meas.i_deg, meas.e_deg, meas.psi_deg, settings)
    res = fitting._fit_once(meas, y, np.where(used, sig, 1.0), used, model, settings, True, None, 0, 1)
    return res, model


CASES = {
    "shared b0, hg1, roughness, offset": dict(fit_theta_bar=True, azimuth_offset=True),
    "per-band b0": dict(b0="per_band"),
    "b0 from w (paper)": dict(b0="paper"),
    "dhg": dict(phase="dhg"),
}


@pytest.mark.parametrize("label", CASES)
def test_closed_form_columns_equal_differenced(label):
    meas = _meas()
    kw = dict(n_starts=1, max_nfev=10, **CASES[label])
    res, model = _jac(meas, fit_model.FitSettings(jacobian="grouped", **kw).validate())
    res_fd, _ = _jac(meas, fit_model.FitSettings(jacobian="grouped_fd", **kw).validate())
    x = res["x"]
    n0 = model.n_calls
    J = res["jac"](x.copy())
    calls = model.n_calls - n0
    Jfd = res_fd["jac"](x.copy())
    scale = np.maximum(np.abs(Jfd).max(axis=0), 1e-300)
    np.testing.assert_array_less(np.abs(J - Jfd).max(axis=0) / scale, 1e-7)
    kinds = [kind for _, kind, _ in res["free"]]
    closed = model.analytic_kinds(res["to_dict"](x)) & set(kinds)
    if label == "b0 from w (paper)":
        assert not closed
    elif label == "dhg":
        assert closed == {"b0", "h"}                          # b, c differenced
    else:
        assert {"b0", "h", "xi"} <= closed
    # model calls: the residuals at x (1, unless cached), the w group, the other differenced columns
    shared_fd = sum(1 for n, kind, bk in res["free"] if bk is None and kind not in closed)
    per_band_fd = int(any(kind == "b0" and bk is not None for _, kind, bk in res["free"]) and "b0" not in closed)
    assert calls <= 2 + shared_fd + per_band_fd


def test_derivatives_are_the_derivatives():
    """Without steps, _Model.derivatives gives d REFF / d (b0, h, xi) (central differences agree)."""
    meas = _meas()
    s = fit_model.FitSettings(fit_theta_bar=True, azimuth_offset=True).validate()
    model = fit_model._Model(meas.i_deg, meas.e_deg, meas.psi_deg, s)
    d = {"w": [0.3, 0.5, 0.7, 0.9], "b0": 0.8, "h": 0.07, "phase": "hg1", "xi": -0.3,
         "theta_bar_deg": 12.0, "n": None, "s": None, "psi_offset_deg": 4.0}
    der = model.derivatives(d, {"b0", "h", "xi"})
    for k in ("b0", "h", "xi"):
        e = 1e-6
        up, dn = dict(d), dict(d)
        up[k], dn[k] = d[k] + e, d[k] - e
        cd = (model.reff(up) - model.reff(dn)) / (2 * e)
        assert np.all(np.isfinite(der[k]))
        # central difference error ~ e^2 f''' and rounding ~ 1e-16 / e of the value
        assert np.max(np.abs(cd - der[k])) <= 1e-7 * np.max(np.abs(cd)), k
