"""Uncertainty beyond the linearised sigma (issue #15 item 3: bootstrap over geometries, sigma from
the repeat scatter) and the model-comparison table (item 6: AIC / BIC of hg1 / dhg x roughness x
specular on the same values), in the result, the strict-JSON report and the CLI."""
import json
from pathlib import Path

import numpy as np
import pytest

from ssmc_addon.cli import main
from ssmc_addon.core.fit import fit_report, fitting
from ssmc_addon.core.fit import fit_model
from ssmc_addon.core.physics.geometry import geometry_from_angles
from ssmc_addon.core.physics.hapke import evaluate
from ssmc_addon.core.fit.measurements import from_arrays, read_measurements
from ssmc_addon.core.physics.params import HapkeParams

BC03 = Path(__file__).resolve().parents[2].parent / "shared" / "data" / "gonio" / "BC03-01_run1_dry_i40_extract.csv"


def synthetic(noise=0.01, seed=4):
    I, E, P = np.meshgrid([20.0, 50.0], [0.0, 20, 40, 60], [0.0, 5, 30, 90, 150, 180], indexing="ij")
    i, e, psi = I.ravel(), E.ravel(), P.ravel()
    p = HapkeParams(w=[0.4, 0.8], b0=[0.9] * 2, h=0.1, xi=-0.25)
    y = evaluate(p, geometry_from_angles(i, e, psi), quantity="reff").total
    sig = noise * y
    return from_arrays(i, e, psi, y + sig * np.random.default_rng(seed).standard_normal(y.shape), sigma=sig)


def test_bootstrap_intervals_cover_the_truth_and_are_reported():
    meas = synthetic()
    res = fitting.fit(meas, fit_model.FitSettings(n_starts=2, h_function="hapke2002",
                                                uncertainty="bootstrap", n_bootstrap=40))
    bs = res.extra["bootstrap"]
    assert bs["n"] >= 30 and bs["names"] == res.names
    truth = {"w[band1]": 0.4, "w[band2]": 0.8, "b0": 0.9, "h": 0.1, "xi": -0.25}
    for k, n in enumerate(res.names):
        assert bs["p2_5"][k] <= bs["p16"][k] <= bs["median"][k] <= bs["p84"][k] <= bs["p97_5"][k]
        # the 95% interval, widened by the linearised 3 sigma where 40 refits are coarse
        lo = min(bs["p2_5"][k], res.values[k] - 3 * res.sigma[k])
        hi = max(bs["p97_5"][k], res.values[k] + 3 * res.sigma[k])
        assert lo <= truth[n] <= hi, n
    assert res.flagged("bootstrap")
    rep = json.loads(json.dumps(fit_report.report_dict(res), allow_nan=False))
    assert rep["uncertainty_bootstrap"]["n"] == bs["n"] and len(rep["uncertainty_bootstrap"]["p84"]) == len(res.names)
    assert "bootstrap" in fit_report.summary_text(res)


def test_sigma_from_repeat_scatter_when_repeats_exist():
    meas = read_measurements(BC03)                     # nadir repeated at identical commanded azimuths
    res = fitting.fit(meas, fit_model.FitSettings(n_starts=1, h_function="hapke2002"))
    rn = res.extra["repeat_noise"]
    assert rn is not None and rn["dof"] >= 2
    # the repeats agree to ~0.7%, far below the misfit (nadir scatter up to 19%): smaller sigma
    assert rn["noise_weighted"] < rn["misfit_noise_weighted"]
    k = res.names.index("w[450nm]")
    assert 0 < rn["sigma"][k] < res.sigma[k]
    assert fitting.fit(synthetic(), fit_model.FitSettings(n_starts=1)).extra["repeat_noise"] is None


def test_model_comparison_table_prefers_the_true_terms():
    """Truth: hg1, smooth, no specular; the table on the same values ranks it (or a model that
    contains it and adds nothing) lowest in BIC, and the Lambertian baseline far above."""
    meas = synthetic(noise=0.005)
    res = fitting.fit(meas, fit_model.FitSettings(n_starts=2, h_function="hapke2002", compare_models=True))
    rows = res.extra["model_comparison"]
    labels = [r["model"] for r in rows]
    assert len(rows) == 9 and labels[-1].startswith("lambertian")
    assert {"hg1", "dhg", "hg1 + roughness", "hg1 + specular", "dhg + roughness + specular"} <= set(labels)
    ok = [r for r in rows if "bic" in r]
    best = min(ok, key=lambda r: r["bic"])
    assert best["model"] == "hg1", [(r["model"], r["delta_bic"]) for r in ok]
    assert next(r for r in rows if r["current"])["model"] == "hg1"
    assert rows[-1]["delta_bic"] > 100
    assert all(r["n"] == res.n_values for r in ok)
    assert res.flagged("model_comparison") and "model comparison" in fit_report.summary_text(res)
    rep = json.loads(json.dumps(fit_report.report_dict(res), allow_nan=False))
    assert [r["model"] for r in rep["model_comparison"]] == labels


def test_cli_bootstrap_and_compare_models(tmp_path, capsys):
    rc = main(["fit", str(BC03), "--code", "9320", "--name", "x", "--out", str(tmp_path), "--dry-run",
               "--json", "--starts", "1", "--h-function", "hapke2002", "--bootstrap", "10",
               "--compare-models"])
    assert rc == 0
    rep = json.loads(capsys.readouterr().out)
    assert rep["settings"]["uncertainty"] == "bootstrap" and rep["settings"]["n_bootstrap"] == 10
    assert rep["model_comparison"] and rep["uncertainty_bootstrap"]["n"] >= 1
