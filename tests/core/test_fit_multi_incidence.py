"""Several files / incidence angles in one fit (issue #15 item 2): shape parameters shared, w per
band. A synthetic material measured like the goniometer (e = 0-60 deg, five azimuths, two views
near the hot spot) at one incidence leaves xi and theta-bar unidentifiable (no forward scattering,
fixed incidence: theta-bar trades off against w); at i = 20, 40, 60 deg the same parameters are
identifiable and recovered within their stated intervals, and the report says what the extra
angles constrain."""
import json

import numpy as np
import pytest

from ssmc_addon.cli import main
from ssmc_addon.core.fit import fitting
from ssmc_addon.core.fit import fit_model
from ssmc_addon.core.physics.geometry import geometry_from_angles
from ssmc_addon.core.physics.hapke import evaluate
from ssmc_addon.core.fit.measurements import combine, from_arrays, read_measurements
from ssmc_addon.core.physics.params import HapkeParams
from ssmc_addon.errors import SSMCInputError

TRUTH = {"w[500nm]": 0.35, "w[900nm]": 0.75, "b0": 1.0, "h": 0.08, "xi": -0.3, "theta_bar_deg": 15.0}
NOISE = 0.02          # 1-sigma, relative (stated in the sigma column)
SETTINGS = fit_model.FitSettings(fit_theta_bar=True, n_starts=4)


def one_incidence(i, seed):
    E, P = np.meshgrid([0.0, 20, 40, 60], [0.0, 45, 90, 135, 180], indexing="ij")
    e = np.concatenate([E.ravel(), [i - 3.0, i + 2.0]])
    psi = np.concatenate([P.ravel(), [0.0, 0.0]])
    ii = np.full(e.size, float(i))
    p = HapkeParams(w=[TRUTH["w[500nm]"], TRUTH["w[900nm]"]], b0=[TRUTH["b0"]] * 2, h=TRUTH["h"],
                    xi=TRUTH["xi"], theta_bar_deg=TRUTH["theta_bar_deg"])
    y = evaluate(p, geometry_from_angles(ii, e, psi), quantity="reff").total
    sig = NOISE * y
    y = y + sig * np.random.default_rng(seed).standard_normal(y.shape)
    return from_arrays(ii, e, psi, y, sigma=sig, bands=("500nm", "900nm"), source=f"i{i:g}.csv")


@pytest.fixture(scope="module")
def fits():
    one = fitting.fit(one_incidence(40, 1), SETTINGS)
    three = fitting.fit(combine([one_incidence(20, 2), one_incidence(40, 1), one_incidence(60, 3)]),
                        SETTINGS)
    return one, three


def test_unidentifiable_at_one_incidence(fits):
    one, _ = fits
    assert one.ok and one.flagged("geometry:fixed_incidence")
    assert not one.identifiable("theta_bar_deg") and not one.identifiable("xi")


def test_identifiable_and_recovered_at_three(fits):
    one, three = fits
    assert three.ok and not three.flagged("geometry:fixed_incidence")
    assert three.geometry["incidence_deg"] == [20.0, 40.0, 60.0]
    for n, truth in TRUTH.items():
        assert three.identifiable(n), n
        # the stated interval: 3 linearised sigma (6 parameters: P(all inside | Gaussian) = 0.984)
        assert abs(three.param(n) - truth) <= 3 * three.uncertainty(n), (n, three.param(n), three.uncertainty(n))
    # theta-bar: the sun-angle dependence pins it (the one-incidence sigma is > 3x larger)
    assert three.uncertainty("theta_bar_deg") < one.uncertainty("theta_bar_deg") / 3
    d = three.flagged("incidence_information")
    assert d and "theta_bar_deg" in d[0].message and "20, 40, 60" in d[0].message
    assert "theta_bar_deg" in d[0].parameters and three.identifiable("theta_bar_deg")


def test_combine_refuses_different_bands_naming_the_file():
    a = one_incidence(20, 2)
    b = from_arrays(a.i_deg, a.e_deg, a.psi_deg, a.values[:, :1], bands=("500nm",), source="other.csv")
    with pytest.raises(SSMCInputError, match="same bands") as ei:
        combine([a, b])
    assert "other.csv" in str(ei.value)


def test_cli_fits_several_files_together(tmp_path, capsys):
    files = []
    for i, seed in ((20, 2), (40, 1), (60, 3)):
        m = one_incidence(i, seed)
        rows = ["i_deg,e_deg,psi_deg,BRF_500nm,BRF_900nm,sigma_500nm,sigma_900nm"]
        for k in range(m.n_geometries):
            rows.append(",".join(f"{x:.10g}" for x in (m.i_deg[k], m.e_deg[k], m.psi_deg[k],
                                                      *m.values[k], *m.sigma[k])))
        p = tmp_path / f"i{i}.csv"
        p.write_text("\n".join(rows) + "\n")
        files.append(str(p))
    assert read_measurements(files[0]).n_geometries == 22
    rc = main(["fit", *files, "--code", "9310", "--name", "three", "--out", str(tmp_path), "--dry-run",
               "--json", "--theta-bar", "--starts", "2"])
    assert rc == 0
    rep = json.loads(capsys.readouterr().out)
    assert [f["file"] for f in rep["input"]["files"]] == files
    assert rep["input"]["geometry"]["incidence_deg"] == [20.0, 40.0, 60.0]
    assert {r["file"] for r in rep["residuals"]} == set(files)
    assert any(d["code"] == "incidence_information" for d in rep["diagnostics"])
