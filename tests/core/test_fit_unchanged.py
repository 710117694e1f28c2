"""The fits of the shared goniometer samples are what they were on main before issue #15's speed
work (tests/core/data/fit_gonio_main_baseline.json, recorded on main 898b943 by
tools/record_fit_baseline.py --commit 898b943, once per series): the same optimum and
the same 1-sigma within 1e-3 relative (sigma: or twice the baseline's own spread between series), for the recommended settings (roughness, azimuth offset,
outliers dropped, exact H, 8 starts), the plain paper model and the 2002 H with roughness.

The at-bound rule changed on purpose (issue #15 item 5): a parameter within 0.1% of its range
from a bound is now at the bound (sp2's b0 = 2.998 of 3), which takes it out of the covariance and
so changes the other sigmas too. The comparison runs with main's rule (1e-4 of the range,
fitting.AT_BOUND_FRACTION patched) to show the speed work changed nothing; AT_BOUND_NOW lists the
cases the new rule flags, checked with the default rule."""
import json
import os
from pathlib import Path

import numpy as np
import pytest

from ssmc_addon.core.fit import fitting
from ssmc_addon.core.fit import fit_model
from ssmc_addon.core.fit.measurements import read_measurements

BASE = json.loads((Path(__file__).parent / "data" / "fit_gonio_main_baseline.json").read_text())
GONIO = Path(__file__).resolve().parents[2].parent / "shared" / "data" / "gonio"
CASES = [(f, lab) for f, fits in BASE["fits"].items() for lab in fits]
# (file, settings label) -> parameters main left two-sided within 0.1% of a bound
AT_BOUND_NOW = {("sp2_run1_dry_i40_extract.csv", "recommended8"): ("b0",)}   # b0 2.99809 of 3
REL = 1e-3


@pytest.mark.parametrize("fname,label", CASES, ids=[f"{f[:6]}-{lab}" for f, lab in CASES])
def test_gonio_fit_unchanged(fname, label, monkeypatch):
    # main's own numbers differ between the numpy/scipy of the two series (up to 2.3e-3 in sigma)
    ref = BASE["fits_lts" if os.environ.get("SSMC_SERIES", "current") == "lts" else "fits"][fname][label]
    meas = read_measurements(GONIO / fname)
    settings = fit_model.FitSettings(**BASE["settings"][label])
    if (fname, label) in AT_BOUND_NOW:
        res = fitting.fit(meas, settings)
        for n in AT_BOUND_NOW[(fname, label)]:
            assert res.flagged("at_bound", n) and np.isnan(res.uncertainty(n))
    monkeypatch.setattr(fitting, "AT_BOUND_FRACTION", 1e-4)        # main's rule
    res = fitting.fit(meas, settings)
    assert res.names == ref["names"]
    v = np.array(ref["values"])
    s = np.array([np.nan if x is None else x for x in ref["sigma"]])
    # values: relative to the value, or to 1e-3 of the parameter's range for values near 0
    span = np.array([hi - lo for lo, hi in res.bounds])
    np.testing.assert_array_less(np.abs(res.values - v), REL * np.maximum(np.abs(v), 1e-3 * span))
    assert np.array_equal(~np.isfinite(res.sigma), ~np.isfinite(s)), (res.sigma, s)
    # sigma: REL, or twice what the baseline itself moves between the two series' numpy/scipy on
    # the machine that recorded it, where that is larger: the ill-conditioned sp2 recommended fit's
    # h sigma moved 2.35e-3 there, and by 2.27e-3 on another CPU (AMD EPYC, 2026-12-24) with
    # main's own code (tools/record_fit_baseline.py --commit 898b943 --check); elsewhere <= 2.6e-4
    ok = np.isfinite(s)
    other = BASE["fits" if os.environ.get("SSMC_SERIES", "current") == "lts" else "fits_lts"][fname][label]
    s_other = np.array([np.nan if x is None else x for x in other["sigma"]])
    tol = np.maximum(REL, 2 * np.abs(s_other - s) / s)
    np.testing.assert_array_less(np.abs(res.sigma[ok] - s[ok]), tol[ok] * s[ok])
    assert abs(res.rmse - ref["rmse"]) <= REL * ref["rmse"]
