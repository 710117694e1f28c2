"""Property tests (hypothesis) at the domain edges of the measurement reader and the fit: any text
is either read or refused with SSMCInputError (never another exception, never NaN in what is
read); any valid data set gives finite parameters with their uncertainties or a flagged result."""
import math

import numpy as np
from hypothesis import HealthCheck, event, given, settings, strategies as st

from ssmc_addon.core.fit import fitting
from ssmc_addon.core.fit import fit_model
from ssmc_addon.core.fit.measurements import from_arrays, read_measurements
from ssmc_addon.errors import SSMCInputError

EDGE = st.one_of(st.sampled_from(["", "nan", "NaN", "inf", "-inf", "-0", "0", "1e309", "90", "89.999",
                                  "180", "360", "-5", "abc", "1,2", '"x"', "0.25", "1e-300"]),
                 st.floats(allow_nan=True, allow_infinity=True).map(repr))
VALID = st.floats(0.0, 89.999).map(repr)
CELLS = st.one_of(VALID, VALID, VALID, VALID, VALID, EDGE)   # mostly valid, so both paths run
HEADERS = st.sampled_from([
    "i_deg,e_deg,psi_deg,BRF_500nm",
    "i_deg,e_deg,phase_deg,band,value,quantity",
    "i_deg,e_deg,psi_deg,band,value,sigma,quantity",
    "i_deg,view_azimuth_cmd_deg,view_zenith_cmd_deg,BRF_450nm,BRF_550nm",
    "i_deg,e_deg,psi_deg,RAD_500nm,J_500nm",
])


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(header=HEADERS, rows=st.lists(st.lists(CELLS, min_size=0, max_size=8), min_size=0, max_size=6),
       quantity=st.sampled_from(["reff", "brdf", "radiance_factor", "r", "radiance", "albedo"]))
def test_reader_reads_or_refuses(tmp_path_factory, header, rows, quantity):
    ncol = len(header.split(","))
    lines = [header]
    for r in rows:
        # mostly the header's column count; sometimes one short or long (a malformed row)
        cells = (r + ["0.2"] * ncol)[:ncol] if len(r) != ncol - 1 else r
        if header.endswith("quantity") and cells:
            cells = cells[:-1] + [quantity]
        lines.append(",".join(cells))
    p = tmp_path_factory.mktemp("prop") / "m.csv"
    p.write_text("\n".join(lines) + "\n")
    try:
        m = read_measurements(p)
    except SSMCInputError as exc:
        assert exc.file == str(p) and str(exc)
        event("refused")
        return
    event("read")
    assert np.all(np.isfinite(m.i_deg)) and np.all((m.i_deg >= 0) & (m.i_deg < 90))
    assert np.all(np.isfinite(m.e_deg)) and np.all((m.e_deg >= 0) & (m.e_deg < 90))
    assert np.all((m.psi_deg >= 0) & (m.psi_deg < 360))
    reff, _ = m.reff()
    assert np.all(np.isfinite(reff[m.mask])) and np.all(reff[m.mask] >= 0) and m.mask.any()


@settings(max_examples=12, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), n=st.integers(3, 40), nb=st.integers(1, 3),
       edge=st.sampled_from(["none", "grazing", "nadir", "hotspot", "dark", "bright"]))
def test_fit_gives_finite_numbers_or_flags(seed, n, nb, edge):
    rng = np.random.default_rng(seed)
    i, e, psi = rng.uniform(0, 89.9, n), rng.uniform(0, 89.9, n), rng.uniform(-360, 720, n)
    if edge == "grazing":
        i[: n // 2] = 89.99
        e[n // 2:] = 89.99
    elif edge == "nadir":
        e[:] = 0.0
    elif edge == "hotspot":
        e, psi = i.copy(), np.zeros(n)
    y = rng.uniform(0.0, 1.5, (n, nb))
    if edge == "dark":
        y *= 1e-6
    elif edge == "bright":
        y += 2.0
    try:
        res = fitting.fit(from_arrays(i, e, psi, y),
                          fit_model.FitSettings(h_function="hapke2002", n_starts=1, seed=seed % 1000))
    except SSMCInputError as exc:
        assert exc.field in ("value", "geometry") and str(exc)
        event("refused")
        return
    event("fitted")
    assert np.all(np.isfinite(res.values)) and math.isfinite(res.rmse)
    lo = np.array([b[0] for b in res.bounds]); hi = np.array([b[1] for b in res.bounds])
    assert np.all((res.values >= lo) & (res.values <= hi))
    for k, n_ in enumerate(res.names):
        s = res.sigma[k]
        # every number either has a finite positive uncertainty or a diagnostic that says why not
        assert (math.isfinite(s) and s >= 0) or not res.identifiable(n_), (n_, s)
    assert np.all(np.isfinite(res.modelled))
