"""Real goniometer data (../shared/data/gonio, README there): both dry sediments fit, beat a
Lambertian fit of the same values, and the report says what the fixed i = 40 deg geometry cannot
constrain and what is odd about the data (nadir scatter, azimuth asymmetry, a gross outlier)."""
from pathlib import Path

import numpy as np
import pytest

from ssmc_addon.core.fit import fit_report, fitting
from ssmc_addon.core.fit import fit_model
from ssmc_addon.core.fit.measurements import read_measurements

SAMPLES = ("BC03-01_run1_dry_i40_extract.csv", "sp2_run1_dry_i40_extract.csv")
# roughness (the paper's missing self-shadowing), the instrument's azimuth offset and outlier
# rejection: the settings docs/fitting.md recommends for these files
SETTINGS = fit_model.FitSettings(fit_theta_bar=True, azimuth_offset=True, outliers="drop", n_starts=4)


GONIO = Path(__file__).resolve().parents[2].parent / "shared" / "data" / "gonio"  # as tests/conftest.py


@pytest.fixture(scope="module", params=SAMPLES)
def fitted(request):
    if not GONIO.is_dir():
        pytest.fail(f"goniometer data not found at {GONIO}")
    meas = read_measurements(GONIO / request.param)
    return request.param, meas, fitting.fit(meas, SETTINGS)


def test_fit_ok_and_reported(fitted, capsys):
    name, meas, res = fitted
    assert res.ok
    assert np.isfinite(res.rmse) and 0 < res.rmse < 0.03   # REFF; nadir scatter alone is ~0.01-0.03
    for k, n in enumerate(res.names):
        assert np.isfinite(res.values[k])
        lo, hi = res.bounds[k]
        assert lo <= res.values[k] <= hi
    w = res.w()
    assert np.all((w > 0.5) & (w < 1.0))          # bright sediments, REFF 0.15-0.6
    with capsys.disabled():
        print(f"\n{name}: RMSE {res.rmse:.4f} (Lambertian {res.lambertian['rmse']:.4f})")
        print(fit_report.summary_text(res))


def test_beats_lambertian(fitted):
    _, meas, res = fitted
    lam = fitting.lambertian_fit(meas.subset(res.used.any(axis=1)))
    assert res.rmse < 0.9 * lam["rmse"]
    assert res.rmse < res.lambertian["rmse"] and res.bic < res.lambertian["bic"]
    assert not res.flagged("no_better_than_lambert")


def test_flags_what_fixed_incidence_cannot_constrain(fitted):
    _, _, res = fitted
    codes = {d.code for d in res.diagnostics}
    assert "geometry:fixed_incidence" in codes
    assert "geometry:single_opposition" in codes        # one g < 5 deg (e = 40, psi = 0)
    assert "geometry:no_forward" in codes               # g <= i + e_max = 100 deg
    for n in ("b0", "h", "xi", "theta_bar_deg"):
        assert not res.identifiable(n), n
    assert all(res.identifiable(f"w[{b}]") for b in res.bands)


def test_known_features_of_the_data_are_reported(fitted):
    name, meas, res = fitted
    codes = {d.code: d for d in res.diagnostics}
    assert "data:repeat_scatter" in codes and codes["data:repeat_scatter"].severity == "warning"
    assert "data:azimuth_asymmetry" in codes and "324" in codes["data:azimuth_asymmetry"].message
    if name.startswith("sp2"):
        # line 19 (e = 20, psi = 72) is ~10x too dark in every band: dropped and said
        assert res.outlier_lines == [19]
        assert "line 19" in codes["outliers"].message and "8 of 8" in codes["outliers"].message
        assert not res.used[list(meas.lines).index(19)].any()
    else:
        # BC03-01 has no gross outlier at 5 robust sigmas: said, with the largest z
        assert not res.outlier_lines and res.flagged("outliers_none")


def test_outlier_kept_when_only_flagged(shared_dir):
    meas = read_measurements(shared_dir / "data" / "gonio" / SAMPLES[1])
    res = fitting.fit(meas, fit_model.FitSettings(n_starts=2))
    d = res.flagged("outliers")
    assert d and "kept" in d[0].message and "line 19" in d[0].message
    assert res.used.all()
