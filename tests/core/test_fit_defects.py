"""Defects found when the fit was tried as a new user would (issue #15 item 5): each test failed on
main 898b943 and shows the fix."""
import json
import math
import warnings
from pathlib import Path

import numpy as np
import pytest

from ssmc_addon.cli import main
from ssmc_addon.core.fit import fit_diagnostics, fit_report, fitting
from ssmc_addon.core.fit import fit_model
from ssmc_addon.core.physics.geometry import geometry_from_angles
from ssmc_addon.core.physics.hapke import evaluate
from ssmc_addon.core.fit.measurements import from_arrays, read_measurements
from ssmc_addon.core.physics.params import HapkeParams
from ssmc_addon.errors import SSMCInputError

GONIO = Path(__file__).resolve().parents[2].parent / "shared" / "data" / "gonio"
SP2 = GONIO / "sp2_run1_dry_i40_extract.csv"
BC03 = GONIO / "BC03-01_run1_dry_i40_extract.csv"


def _rows(path):
    lines = path.read_text().splitlines()
    return lines[0], lines[1:]


def _scaled_copy(tmp_path, factor, name="pct.csv"):
    head, rows = _rows(BC03)
    out = [head]
    for r in rows:
        cells = r.split(",")
        out.append(",".join(cells[:3] + [f"{float(c) * factor:.6g}" for c in cells[3:]]))
    p = tmp_path / name
    p.write_text("\n".join(out) + "\n")
    return p


def test_percent_reflectance_is_refused_naming_the_file_or_converted_with_a_flag(tmp_path):
    pct = _scaled_copy(tmp_path, 100.0)
    with pytest.raises(SSMCInputError, match="percent") as ei:
        read_measurements(pct)
    assert "pct.csv" in str(ei.value)
    conv = read_measurements(pct, percent=True)
    ref = read_measurements(BC03)
    np.testing.assert_allclose(conv.reff()[0], ref.reff()[0], rtol=1e-5)
    assert any("percent" in f for f in conv.flags)


def test_cli_percent_flag(tmp_path, capsys):
    pct = _scaled_copy(tmp_path, 100.0)
    assert main(["fit", str(pct), "--code", "9301", "--name", "x", "--out", str(tmp_path),
                 "--dry-run", "--starts", "1", "--h-function", "hapke2002"]) == 2
    err = capsys.readouterr().err
    assert "pct.csv" in err and "--percent" in err
    assert main(["fit", str(pct), "--code", "9301", "--name", "x", "--out", str(tmp_path),
                 "--dry-run", "--starts", "1", "--h-function", "hapke2002", "--percent"]) == 0


def _with_value(tmp_path, line_index, col, value, name="neg.csv"):
    head, rows = _rows(SP2)
    cells = rows[line_index].split(",")
    cells[col] = str(value)
    rows[line_index] = ",".join(cells)
    p = tmp_path / name
    p.write_text("\n".join([head] + rows) + "\n")
    return p


def test_small_negative_within_noise_is_kept_with_a_warning_gross_one_refused(tmp_path):
    p = _with_value(tmp_path, 4, 3, -0.0014)
    meas = read_measurements(p)
    k = list(meas.lines).index(6)                         # data row 4 is file line 6
    assert meas.values[k, 0] == pytest.approx(-0.0014) and meas.mask[k, 0]
    assert any("negative" in f and "line 6" in f for f in meas.warnings)
    res = fitting.fit(meas, fit_model.FitSettings(n_starts=1, h_function="hapke2002"))
    assert res.ok and any(d.code == "data:warning" and "negative" in d.message for d in res.diagnostics)
    gross = _with_value(tmp_path, 4, 3, -0.2, "gross.csv")
    with pytest.raises(SSMCInputError, match="negative") as ei:
        read_measurements(gross)
    assert "gross.csv" in str(ei.value) and "line 6" in str(ei.value)


def test_parameter_within_0p1_percent_of_a_bound_is_at_bound():
    """b0 = 2.998 of [0, 3] (0.07% of the range from the bound): at bound, no two-sided sigma."""
    I, E, P = np.meshgrid([10.0, 30.0, 50.0, 70.0], [0.0, 10, 20, 30, 45, 60, 75],
                          [0.0, 2, 5, 10, 30, 60, 90, 135, 180], indexing="ij")
    i, e, psi = I.ravel(), E.ravel(), P.ravel()
    p = HapkeParams(w=[0.4, 0.8], b0=[2.998] * 2, h=0.07, xi=-0.2)
    y = evaluate(p, geometry_from_angles(i, e, psi), quantity="reff").total
    res = fitting.fit(from_arrays(i, e, psi, y), fit_model.FitSettings(n_starts=2))
    assert res.param("b0") == pytest.approx(2.998, abs=2e-4)
    assert res.flagged("at_bound", "b0") and math.isnan(res.uncertainty("b0"))


def test_dropped_outlier_keeps_its_measured_value_and_is_marked():
    meas = read_measurements(SP2)
    res = fitting.fit(meas, fit_model.FitSettings(n_starts=1, h_function="hapke2002", outliers="drop"))
    assert res.outlier_lines == [19]
    k = list(meas.lines).index(19)
    assert np.all(np.isfinite(res.measured[k])) and not res.used[k].any()
    rep = fit_report.report_dict(res)
    row = next(r for r in rep["residuals"] if r["line"] == 19)
    assert all(v is not None for v in row["measured_reff"]) and row["outlier"] and not any(row["used"])
    assert row["measured_reff"][0] == pytest.approx(float(meas.reff()[0][k, 0]))


def test_band_of_zeros_gives_no_nan_message_and_no_runtime_warning(tmp_path):
    head, rows = _rows(SP2)
    out = [head] + [",".join(r.split(",")[:3] + ["0"] + r.split(",")[4:]) for r in rows]
    p = tmp_path / "zeros.csv"
    p.write_text("\n".join(out) + "\n")
    meas = read_measurements(p)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        res = fitting.fit(meas, fit_model.FitSettings(n_starts=1, h_function="hapke2002"))
    for d in res.diagnostics:
        assert "nan" not in d.message.lower(), d.message
    assert res.flagged("at_bound", "w[450nm]")


def test_strict_writes_the_report_and_names_cli_flags(tmp_path, capsys):
    rc = main(["fit", str(BC03), "--code", "9302", "--name", "strict", "--out", str(tmp_path),
               "--strict", "--starts", "1", "--h-function", "hapke2002"])
    err = capsys.readouterr().err
    assert rc == 2
    assert "--strict" in err and "--fix" in err and "allow flagged" not in err
    assert (tmp_path / "09302_strict.fit.json").is_file()     # the user can read why
    assert (tmp_path / "09302_strict.fit.png").is_file()
    assert not list(tmp_path.glob("*.toml"))


def test_azimuth_offset_warned_at_a_bound_and_when_unstable_across_starts():
    meas = read_measurements(BC03)
    res = fitting.fit(meas, fit_model.FitSettings(n_starts=2, h_function="hapke2002", azimuth_offset=True,
                                                bounds=(("psi_offset_deg", -10.0, 10.0),)))
    d = res.flagged("psi_offset_at_bound")
    assert d and d[0].severity == "warning" and "absorb" in d[0].message
    # a start of (nearly) the same misfit with a different offset: unstable
    res = fitting.fit(meas, fit_model.FitSettings(n_starts=2, h_function="hapke2002", azimuth_offset=True))
    best = min(res.starts, key=lambda s: s["cost"])
    other = {**best, "start": 99, "cost": best["cost"] * 1.004,
             "values": {**best["values"], "psi_offset_deg": best["values"]["psi_offset_deg"] + 15.0}}
    res.starts.append(other)
    k = res.names.index("psi_offset_deg")
    at_bound = np.zeros(len(res.names), bool)
    diags = fit_diagnostics.diagnose(meas, res, at_bound=at_bound, null_params=set(),
                             out_mask=res.extra["outlier_mask"])
    d = [x for x in diags if x.code == "psi_offset_unstable"]
    assert d and d[0].severity == "warning" and "absorb" in d[0].message
    assert not math.isnan(res.values[k])


def test_duplicated_rows_are_warned(tmp_path):
    head, rows = _rows(SP2)
    p = tmp_path / "dup.csv"
    p.write_text("\n".join([head] + rows + rows[:5]) + "\n")
    meas = read_measurements(p)
    res = fitting.fit(meas, fit_model.FitSettings(n_starts=1, h_function="hapke2002"))
    d = res.flagged("data:duplicate_rows")
    assert d and d[0].severity == "warning" and "5" in d[0].message and "sigma" in d[0].message


def test_second_optimum_within_1_percent_is_reported():
    """Issue #15 item 4: sp2 with the paper's model has a start at 1.0097x the best misfit with
    w450 0.82 vs 0.63 and xi +0.90 vs -0.08; main said nothing."""
    res = fitting.fit(read_measurements(SP2), fit_model.FitSettings(n_starts=8))
    d = res.flagged("second_optimum")
    assert d and d[0].severity == "warning"
    assert "xi" in d[0].parameters and "w[450nm]" in d[0].parameters
    assert "1.00" in d[0].message and "best vs second" in d[0].message
