"""Fit outputs: strict-JSON report, PNG figure, library entry with provenance (written through
core.materials.library.write_entry, read back by load_library), and the `fit` command line."""
import json

import numpy as np
import pytest

from ssmc_addon.cli import main
from ssmc_addon.core.fit import fit_report, fitting
from ssmc_addon.core.fit import fit_model
from ssmc_addon.core.physics.geometry import geometry_from_angles
from ssmc_addon.core.physics.hapke import evaluate
from ssmc_addon.core.materials.library import load_library
from ssmc_addon.core.fit.measurements import read_measurements
from ssmc_addon.core.physics.params import HapkeParams
from ssmc_addon.errors import SSMCInputError

TRUTH = HapkeParams(w=[0.35, 0.7], b0=[0.9, 0.9], h=0.08, xi=-0.2)


@pytest.fixture()
def csv_file(tmp_path):
    I, E, P = np.meshgrid([20.0, 45.0, 60.0], [0.0, 10, 30, 50, 70], [0.0, 4, 30, 120, 180], indexing="ij")
    i, e, psi = I.ravel(), E.ravel(), P.ravel()
    y = evaluate(TRUTH, geometry_from_angles(i, e, psi), h_function="exact", quantity="reff").total
    rows = ["# quantity: reff", "# sample: synthetic test surface",
            "i_deg,e_deg,psi_deg,BRF_550nm,BRF_850nm,sigma_550nm,sigma_850nm"]
    rows += [f"{a:g},{b:g},{c:g},{u!r},{v!r},{0.01 * u!r},{0.01 * v!r}"
             for a, b, c, (u, v) in zip(i, e, psi, y.tolist())]
    p = tmp_path / "synthetic.csv"
    p.write_text("\n".join(rows) + "\n")
    return p


@pytest.fixture()
def result(csv_file):
    return fitting.fit(read_measurements(csv_file), fit_model.FitSettings(n_starts=2))


def test_json_report_is_strict_and_complete(result, tmp_path):
    path = fit_report.write_json(result, tmp_path / "r.json")
    rep = json.loads(path.read_text(), parse_constant=lambda c: pytest.fail(f"non-JSON constant {c}"))
    assert rep["schema"] == "ssmc-fit-report/1" and rep["ok"] is True
    assert len(rep["input"]["sha256"]) == 64 and rep["input"]["quantity_in_file"] == "reff"
    names = [p["name"] for p in rep["parameters"]]
    assert names == ["w[550nm]", "w[850nm]", "b0", "h", "xi"]
    assert all(p["sigma"] is not None and p["sigma"] > 0 for p in rep["parameters"])
    assert len(rep["correlation"]["matrix"]) == 5
    assert len(rep["residuals"]) == 75 and rep["rmse_reff"] < 1e-6
    assert rep["settings"]["h_function"] == "exact" and rep["software"]["ssmc_addon"]
    assert any(d["code"] == "vs_lambert" for d in rep["diagnostics"])


def test_figure_is_a_png(result, tmp_path):
    path = fit_report.write_figure(result, tmp_path / "f.png")
    data = path.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 20000
    assert not list(tmp_path.glob(".*tmp*"))  # atomic: no temporary left behind


def test_library_entry_round_trip_with_provenance(result, tmp_path):
    lib_dir = tmp_path / "lib"
    lib_dir.mkdir()
    written = fit_report.add_to_library(result, lib_dir, code=9201, name="Synthetic fit", klass="synthetic")
    lib = load_library([lib_dir], include_bundled=False, env=False)
    entry = lib.get(9201)
    assert entry.source_file == written
    p = entry.params()
    np.testing.assert_allclose(p.w, TRUTH.w, atol=1e-4)
    assert p.h == pytest.approx(0.08, abs=1e-4)
    prov = entry.provenance
    assert result.sha256 in prov["w"]["source"] and "RMSE" in prov["w"]["method"]
    assert len(prov["w"]["uncertainty"]) == 2 and prov["h"]["uncertainty"] > 0
    assert prov["theta_bar_deg"]["nominal"] is True      # held at 0, said so
    md = entry.metadata
    assert md["fit_input_sha256"] == result.sha256 and md["fit_settings"]["h_function"] == "exact"
    assert "fit_date_utc" in md and md["fit_software"].startswith("ssmc_addon")
    with pytest.raises(SSMCInputError, match="already exists"):
        fit_report.add_to_library(result, lib_dir, code=9201, name="Synthetic fit", klass="synthetic")
    fit_report.add_to_library(result, lib_dir, code=9201, name="Synthetic fit", klass="synthetic",
                              overwrite=True)
    assert len(list(lib_dir.glob("*.toml"))) == 1


def test_strict_refuses_flagged_parameters(shared_dir):
    meas = read_measurements(shared_dir / "data" / "gonio" / "BC03-01_run1_dry_i40_extract.csv")
    res = fitting.fit(meas, fit_model.FitSettings(n_starts=2, h_function="hapke2002"))
    with pytest.raises(SSMCInputError, match="not identifiable"):
        fit_report.library_entry(res, code=9202, name="x", allow_flagged=False)
    entry = fit_report.library_entry(res, code=9202, name="x")
    assert "Flagged" in entry["provenance"]["xi"]["reasoning"]


def test_cli_fit_writes_entry_report_and_figure(csv_file, tmp_path, capsys):
    out = tmp_path / "lib"
    out.mkdir()
    rc = main(["fit", str(csv_file), "--code", "9203", "--name", "CLI fit", "--class", "synthetic",
               "--out", str(out), "--starts", "2", "--json"])
    assert rc == 0
    rep = json.loads(capsys.readouterr().out)
    assert rep["ok"] and rep["outputs"]["entry"].endswith(".toml")
    files = sorted(p.name for p in out.iterdir())
    assert files == ["09203_cli_fit.fit.json", "09203_cli_fit.fit.png", "09203_cli_fit.toml"]
    # same code again: exit 2 before fitting, nothing new written
    rc = main(["fit", str(csv_file), "--code", "9203", "--name", "CLI fit", "--out", str(out / "09203_cli_fit.toml")])
    assert rc == 2
    assert "refusing to overwrite" in capsys.readouterr().err


def test_cli_bad_input_exit_2(tmp_path, capsys):
    bad = tmp_path / "bad.csv"
    bad.write_text("i_deg,e_deg,psi_deg,BRF_500nm\n40,100,0,0.2\n")
    assert main(["fit", str(bad), "--code", "9204", "--name", "x", "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert "bad.csv" in err and "line 2" in err and "e_deg" in err
    assert main(["fit", str(bad), "--code", "9204", "--name", "x", "--fix", "h"]) == 2
    assert not list(tmp_path.glob("*.toml")) and not list(tmp_path.glob("*.json"))


def test_cli_refuses_a_code_of_the_bundled_library(csv_file, tmp_path, capsys):
    lib = load_library()
    if not len(lib):
        pytest.skip("bundled library is empty in this checkout")
    code = lib.codes()[0]
    assert main(["fit", str(csv_file), "--code", str(code), "--name", "x", "--out", str(tmp_path)]) == 2
    assert "already used" in capsys.readouterr().err
