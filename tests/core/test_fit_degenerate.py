"""Degenerate inputs end in a clear error or a flagged result, never a silent number."""
import numpy as np
import pytest

from ssmc_addon.core.fit import fit_report, fitting
from ssmc_addon.core.fit import fit_model
from ssmc_addon.core.physics.geometry import geometry_from_angles
from ssmc_addon.core.physics.hapke import evaluate
from ssmc_addon.core.fit.measurements import from_arrays, read_measurements
from ssmc_addon.core.physics.params import HapkeParams
from ssmc_addon.errors import SSMCInputError

FAST = fit_model.FitSettings(h_function="hapke2002", n_starts=2)


def _geoms():
    I, E, P = np.meshgrid([20.0, 50.0], [0.0, 20, 40, 60], [0.0, 5, 90, 180], indexing="ij")
    return I.ravel(), E.ravel(), P.ravel()


def _data(i, e, psi, nb=2):
    p = HapkeParams(w=np.linspace(0.4, 0.8, nb), b0=[0.9] * nb, h=0.08, xi=-0.2)
    return evaluate(p, geometry_from_angles(i, e, psi), h_function="hapke2002", quantity="reff").total


def test_one_geometry_repeated_is_an_error():
    i, e, psi = np.full(30, 30.0), np.full(30, 20.0), np.full(30, 10.0)
    y = np.full((30, 2), 0.3) * (1 + 0.01 * np.random.default_rng(1).standard_normal((30, 2)))
    with pytest.raises(SSMCInputError) as exc:
        fitting.fit(from_arrays(i, e, psi, y), FAST)
    assert exc.value.field == "geometry" and "distinct geometr" in str(exc.value)


def test_fewer_values_than_parameters_is_an_error():
    i, e, psi = np.array([30.0, 40.0, 50.0]), np.array([0.0, 10, 20]), np.array([0.0, 0, 0])
    with pytest.raises(SSMCInputError, match="more values than parameters") as exc:
        fitting.fit(from_arrays(i, e, psi, [[0.2], [0.3], [0.25]]), FAST)
    assert exc.value.field == "value"


def test_nan_rows_are_dropped_and_reported(tmp_path):
    i, e, psi = _geoms()
    y = _data(i, e, psi, 1)[:, 0]
    lines = ["# quantity: reff", "i_deg,e_deg,psi_deg,BRF_500nm"]
    lines += [f"{a},{b},{c},{float(v)!r}" for a, b, c, v in zip(i, e, psi, y)]
    lines[5] = lines[5].rsplit(",", 1)[0] + ",NaN"
    lines[9] = lines[9].rsplit(",", 1)[0] + ","
    p = tmp_path / "m.csv"
    p.write_text("\n".join(lines) + "\n")
    meas = read_measurements(p)
    assert meas.n_geometries == i.size - 2
    res = fitting.fit(meas, FAST)
    assert res.ok
    msgs = [d.message for d in res.flagged("data:input")]
    assert any("NaN" in m or "dropped" in m for m in msgs)


@pytest.mark.parametrize("row,field,words", [
    ("40,95,0,0.2", "e_deg", "[0, 90)"),
    ("95,10,0,0.2", "i_deg", "[0, 90)"),
    ("40,10,0,-0.05", "BRF_500nm", "negative"),
])
def test_bad_rows_are_errors_naming_line_and_column(tmp_path, row, field, words):
    p = tmp_path / "m.csv"
    p.write_text("i_deg,e_deg,psi_deg,BRF_500nm\n40,0,0,0.2\n40,20,0,0.2\n" + row + "\n")
    with pytest.raises(SSMCInputError) as exc:
        read_measurements(p)
    assert exc.value.entry == "line 4" and exc.value.field == field and words in str(exc.value)


def test_empty_file_is_an_error(tmp_path):
    p = tmp_path / "empty.csv"
    p.write_text("")
    with pytest.raises(SSMCInputError, match="empty"):
        read_measurements(p)


def test_all_zero_values_are_an_error():
    i, e, psi = _geoms()
    with pytest.raises(SSMCInputError, match="every value is zero") as exc:
        fitting.fit(from_arrays(i, e, psi, np.zeros((i.size, 1))), FAST)
    assert exc.value.field == "value"


def test_parameter_pushed_to_a_bound_is_flagged():
    """Data made with xi = -0.6 fitted with xi bounded to [-0.3, 0.3]: xi ends at -0.3 and the
    report says it is a limit without an uncertainty."""
    i, e, psi = _geoms()
    p = HapkeParams(w=[0.5], b0=[0.9], h=0.08, xi=-0.6)
    y = evaluate(p, geometry_from_angles(i, e, psi), h_function="hapke2002", quantity="reff").total
    res = fitting.fit(from_arrays(i, e, psi, y),
                      fit_model.FitSettings(h_function="hapke2002", n_starts=2, bounds=(("xi", -0.3, 0.3),)))
    assert res.param("xi") == pytest.approx(-0.3, abs=1e-3)
    assert res.flagged("at_bound", "xi") and not res.identifiable("xi")
    assert np.isnan(res.uncertainty("xi"))


def test_not_converged_is_a_failed_fit_and_never_a_library_entry():
    i, e, psi = _geoms()
    y = _data(i, e, psi)
    res = fitting.fit(from_arrays(i, e, psi, y),
                      fit_model.FitSettings(h_function="hapke2002", n_starts=2, max_nfev=10,
                                          bounds=(("h", 0.5, 2.0),)))
    if res.ok:   # converged within 10 evaluations: nothing to test on this platform
        pytest.skip("fit converged within 10 function evaluations")
    assert res.flagged("failed") and res.flagged("failed")[0].severity == "error"
    with pytest.raises(SSMCInputError, match="failed"):
        fit_report.library_entry(res, code=9999, name="x")


@pytest.mark.parametrize("kw,field", [
    (dict(h_function="lommel"), "h_function"), (dict(loss="l2"), "loss"), (dict(n_starts=0), "n_starts"),
    (dict(fixed=(("w", 0.5),)), "fixed"), (dict(fixed=(("h", -1.0),)), "fixed"),
    (dict(bounds=(("xi", 0.5, 0.2),)), "bounds"), (dict(b0="free"), "b0"),
])
def test_bad_settings_are_errors(kw, field):
    with pytest.raises(SSMCInputError) as exc:
        fit_model.FitSettings(**kw).validate()
    assert exc.value.field == field


def test_fixed_parameters_are_held_and_recorded():
    i, e, psi = _geoms()
    res = fitting.fit(from_arrays(i, e, psi, _data(i, e, psi)),
                      fit_model.FitSettings(h_function="hapke2002", n_starts=2, fixed=(("h", 0.08),)))
    assert "h" not in res.names and res.param("h") == 0.08
    entry = fit_report.library_entry(res, code=9998, name="fixed h")
    assert entry["provenance"]["h"]["nominal"] is True
    assert res.param("xi") == pytest.approx(-0.2, abs=1e-4)
