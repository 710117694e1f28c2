"""The covariance Jacobian of a fit (fitting._central_jac) differences all per-band parameters of
one kind (w_k, b0_k: band k only) in one pair of model calls: it must give exactly the numbers of
differencing one parameter at a time (the previous code, written out here), in far fewer calls."""
import numpy as np
import pytest

from ssmc_addon.core.fit import fit_model, fitting
from ssmc_addon.core.physics.geometry import geometry_from_angles
from ssmc_addon.core.physics.hapke import evaluate
from ssmc_addon.core.fit.measurements import read_measurements
from ssmc_addon.core.physics.params import HapkeParams

pytestmark = pytest.mark.core


def _one_at_a_time(fun, x, lo, hi):
    f0 = fun(x)
    J = np.empty((f0.size, x.size))
    for k in range(x.size):
        h = 1e-5 * max(1.0, abs(x[k]))
        a, b = max(lo[k], x[k] - h), min(hi[k], x[k] + h)
        xa, xb = x.copy(), x.copy()
        xa[k], xb[k] = a, b
        J[:, k] = (fun(xb) - fun(xa)) / (b - a)
    return J


@pytest.mark.parametrize("settings", [
    fit_model.FitSettings(n_starts=1),
    fit_model.FitSettings(n_starts=1, b0="per_band", fit_theta_bar=True, specular=True, azimuth_offset=True),
])
def test_grouped_central_differences_equal_one_at_a_time(tmp_path, settings):
    truth = HapkeParams(w=[0.35, 0.7, 0.5], b0=[0.9, 0.8, 1.0], h=0.08, xi=-0.2, theta_bar_deg=12, n=1.5, s=4)
    I, E, P = np.meshgrid([20.0, 45.0, 60.0], [0.0, 10, 30, 50, 70], [0.0, 4, 30, 120, 180], indexing="ij")
    i, e, psi = I.ravel(), E.ravel(), P.ravel()
    y = evaluate(truth, geometry_from_angles(i, e, psi), quantity="reff").total
    f = tmp_path / "m.csv"
    f.write_text("# quantity: reff\ni_deg,e_deg,psi_deg,BRF_450nm,BRF_550nm,BRF_650nm\n" + "\n".join(
        f"{a:g},{b:g},{c:g}," + ",".join(repr(float(v)) for v in yy) for a, b, c, yy in zip(i, e, psi, y)))
    meas = read_measurements(f)
    yv, _ = meas.reff()
    used = meas.mask.copy()
    model = fit_model._Model(meas.i_deg, meas.e_deg, meas.psi_deg, settings)
    res = fitting._fit_once(meas, yv, np.ones_like(yv), used, model, settings, False, None, 0.0, 1.0)
    x = res["x"]
    calls = model.n_calls
    got = fitting._central_jac(res["resid_full"], used, x, res["lo"], res["hi"], res["free"])
    n_grouped = model.n_calls - calls
    want = _one_at_a_time(res["fun"], x, res["lo"], res["hi"])
    assert np.array_equal(got, want)
    n_shared = sum(1 for _, _, bk in res["free"] if bk is None)
    n_kinds = len({kind for _, kind, bk in res["free"] if bk is not None})
    assert n_grouped == 2 * (n_shared + n_kinds) < 2 * x.size
