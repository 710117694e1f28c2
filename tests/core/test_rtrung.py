"""core.rtrung (issues #14 + #17): the real-time mapped materials as rungs of the method ladder.

Known answer: a flat plane of one material lit at incidence i (sun factor S = mu0, no shadow) and
seen at emission e: the Phong rung (phong_shade) must give L = J r_phong(i, e, g) + rho_a E_sky at
every sample (Eq. 3 with J_d = J_s = J, J_a = E_sky), the ambient term alone in cast shadow (S = 0),
and 0 for a facet turned away from the sensor; never NaN / Inf. The Principled parameters of a pass
are within the fit's bounds. The bounds table (ssmc_addon/data/method_bounds.json) and the chart's
JSON (benchmarks/results/bench_pareto.json) hold both rungs with finite errors, and
core.methodchoice can choose the Phong rung for a loose accuracy."""
import json
import math

import numpy as np
import pytest

from ssmc_addon.core import methodchoice, realtime, rtrung
from ssmc_addon.core.deferred import Buffers
from ssmc_addon.core.geometry import angles_to_vectors, geometry_from_angles
from ssmc_addon.core.params import HapkeParams
from ssmc_addon.core.paths import ROOT_DIR as ROOT

J = np.array([1500.0, 1700.0, 900.0])
E_SKY = np.array([200.0, 150.0, 60.0])
P = HapkeParams.from_dict(dict(w=[0.3, 0.6, 0.9], h=0.06, xi=-0.2, theta_bar=15, s=0.3, n=1.5), nbands=3)


def _flat(mu0, k=2, n=3, sun=None):
    shape = (n * k, n * k)
    return Buffers(normal=np.broadcast_to([0.0, 0.0, 1.0], shape + (3,)).copy(), position=np.zeros(shape + (3,)),
                   code=np.full(shape, 5), sun=np.full(shape, mu0) if sun is None else sun, alpha=np.ones(shape),
                   k=k)


@pytest.mark.parametrize("i,e,psi", [(30.0, 0.0, 0.0), (60.0, 40.0, 150.0), (45.0, 45.0, 180.0)])
def test_phong_rung_flat_plane_known_answer(i, e, psi):
    ph = rtrung.phong_parameters(P)
    to_sun, to_view = (np.asarray(v, float).reshape(3) for v in angles_to_vectors(np.array(i), np.array(e),
                                                                                   np.array(psi)))
    mu0 = math.cos(math.radians(i))
    out = rtrung.phong_shade(_flat(mu0), {5: ph}, direct=J, sky=E_SKY, to_sun=to_sun, to_view=to_view)
    g = geometry_from_angles(np.array([i]), np.array([e]), np.array([psi]))
    want = J * realtime.phong_r(ph["rho_d"], ph["rho_s"], ph["zeta"], g)[0] + np.asarray(ph["rho_a"]) * E_SKY
    assert out.shape == (3, 3, 3)
    np.testing.assert_allclose(out, np.broadcast_to(want, out.shape), rtol=1e-9)
    # in cast shadow (S = 0) only the ambient term; with the sky view V_d it scales
    shadow = rtrung.phong_shade(_flat(mu0, sun=np.zeros((6, 6))), {5: ph}, direct=J, sky=E_SKY, to_sun=to_sun,
                                to_view=to_view, sky_view=np.full((6, 6), 0.5))
    np.testing.assert_allclose(shadow, np.broadcast_to(0.5 * np.asarray(ph["rho_a"]) * E_SKY, out.shape),
                               rtol=1e-12)
    # a facet turned away from the sensor adds nothing; perspective camera below the plane: the same
    away = rtrung.phong_shade(_flat(mu0), {5: ph}, direct=J, sky=E_SKY, to_sun=to_sun,
                              camera_location=[0.0, 0.0, -100.0])
    assert np.all(away == 0.0)


def test_phong_rung_grazing_and_off_terrain_are_finite():
    ph = rtrung.phong_parameters(P)
    shape = (4, 4)
    rng = np.random.default_rng(3)
    nrm = rng.normal(size=shape + (3,))
    nrm[0, 0] = 0.0                                  # a degenerate normal
    buf = Buffers(normal=nrm, position=np.full(shape + (3,), np.nan), code=np.full(shape, 5),
                  sun=rng.uniform(0, 1, shape), alpha=(rng.uniform(size=shape) > 0.3).astype(float), k=2)
    to_sun = np.array([1.0, 0.0, 1e-9])             # the sun on the horizon
    out = rtrung.phong_shade(buf, {5: ph}, direct=J, sky=E_SKY, to_sun=to_sun, to_view=[0.0, 1.0, 1e-9])
    assert np.all(np.isfinite(out)) and np.all(out >= 0.0)


def test_principled_pass_within_the_fit_bounds():
    st = rtrung.principled_pass(P)
    assert len(st["base_color"]) == 3 and all(0.0 <= v <= 1.0 for v in st["base_color"])
    assert 0.0 <= st["specular_ior_level"] <= realtime.MAX_SPECULAR_LEVEL
    assert realtime.ROUGHNESS_RANGE[0] <= st["roughness"] <= realtime.ROUGHNESS_RANGE[1]
    assert st["ior"] == pytest.approx(1.5)
    assert json.loads(json.dumps(st)) == st


def _rows(doc, method):
    return [r for r in doc["rows" if "rows" in doc else "rungs"] if r["settings"]["method"] == method]


@pytest.mark.parametrize("method", ["realtime", "phong"])
def test_chart_json_and_bounds_table_hold_the_realtime_rungs(method):
    chart = json.loads((ROOT / "benchmarks" / "results" / "bench_pareto.json").read_text())
    rows = _rows(chart, method)
    assert {r["scene"] for r in rows} == {"demo", "hill-oblique"}
    for r in rows:
        assert all(math.isfinite(v) for k in ("median", "p99", "max") for v in r["error"][k])
        assert math.isfinite(r["time_ratio"]) and r["time_ratio"] > 0
    table = methodchoice.load_bounds()
    assert _rows(table, method) and method in methodchoice.PLUGIN_RUNGS


def test_methodchoice_never_starts_from_a_realtime_rung():
    """Issue #27: the real-time rungs stay in the table (the chart) but `[render] accuracy` never
    starts from one: the adaptive render's estimate needs the deferred method."""
    table = methodchoice.load_bounds()
    ph = min(_rows(table, "phong"), key=lambda r: r["time_ratio"])
    cond = {"max_bounces": 0, "projection": "orthographic", "view_zenith_deg": 0.0, "sun_elevation_deg": 30.0,
            "codes": [4]}
    sub = dict(table, rungs=[ph])
    g = methodchoice.starting_guess(1.0, cond, sub)
    assert g.rung is None and g.mesh == methodchoice.DEFAULT_GUESS["mesh"]
