"""core.shading.rtrung (issues #14 + #17): the real-time mapped materials as rungs of the method ladder.

Known answer: a flat plane of one material lit at incidence i (sun factor S = mu0, no shadow) and
seen at emission e: the Phong rung (phong_shade) must give L = J r_phong(i, e, g) + rho_a E_sky at
every sample (Eq. 3 with J_d = J_s = J, J_a = E_sky), the ambient term alone in cast shadow (S = 0),
and 0 for a facet turned away from the sensor; never NaN / Inf. The Principled parameters of a pass
are within the fit's bounds. The bounds table (ssmc_addon/data/method_bounds.json) and the chart's
JSON (benchmarks/results/bench_pareto.json) hold both rungs with finite errors, and
core.render.methodchoice can choose the Phong rung for a loose accuracy."""
import json
import math

import numpy as np
import pytest

from ssmc_addon.core.render import methodchoice
from ssmc_addon.core.shading import realtime, rtrung
from ssmc_addon.core.render.deferred import Buffers
from ssmc_addon.core.physics.params import HapkeParams
from ssmc_addon.core.files.paths import ROOT_DIR as ROOT

J = np.array([1500.0, 1700.0, 900.0])
E_SKY = np.array([200.0, 150.0, 60.0])
P = HapkeParams.from_dict(dict(w=[0.3, 0.6, 0.9], h=0.06, xi=-0.2, theta_bar=15, s=0.3, n=1.5), nbands=3)


def _flat(mu0, k=2, n=3, sun=None):
    shape = (n * k, n * k)
    return Buffers(normal=np.broadcast_to([0.0, 0.0, 1.0], shape + (3,)).copy(), position=np.zeros(shape + (3,)),
                   code=np.full(shape, 5), sun=np.full(shape, mu0) if sun is None else sun, alpha=np.ones(shape),
                   k=k)


def _textbook_phong(rho_d, rho_s, zeta, n, l, v):
    """OpenGL's lighting model (Eq. 3 / J, sr^-1) written out from its definition, not from
    core.shading.realtime: rho_d max(l.n, 0) + rho_s max(h.n, 0)^zeta, h = (l + v)/|l + v|."""
    n, l, v = (np.asarray(x, float) / np.linalg.norm(x) for x in (n, l, v))
    h = (l + v) / np.linalg.norm(l + v)
    return np.asarray(rho_d) * max(float(l @ n), 0.0) + np.asarray(rho_s) * max(float(h @ n), 0.0) ** zeta


def _tilted(normal, mu0, k=2, n=3, sun=None):
    b = _flat(mu0, k=k, n=n, sun=sun)
    b.normal[...] = np.asarray(normal, float) / np.linalg.norm(normal)
    return b


@pytest.mark.parametrize("i,e,psi,tilt", [(30.0, 0.0, 0.0, 0.0), (60.0, 40.0, 150.0, 0.0), (45.0, 45.0, 180.0, 0.0),
                                          (50.0, 10.0, 70.0, 25.0), (40.0, 40.0, 180.0, 0.0),
                                          (50.0, 10.0, 180.0, 20.0)])
def test_phong_rung_flat_plane_known_answer(i, e, psi, tilt):
    """Sun and view vectors built here (psi: the azimuth between the sun's and the view's
    planes, cos g = cos i cos e + sin i sin e cos psi), the plane's normal tilted by `tilt` deg
    about y; the expected radiance is the textbook Phong formula above with the rung's fitted
    parameters, J r + rho_a E_sky (sun factor S = l.n: no cast shadow). The last two cases are
    mirror geometries (h = n: the whole lobe, rho_s ~ 1/4 of r with this material's zeta = 128)."""
    ph = rtrung.phong_parameters(P)
    ri, re, rp, rt = (math.radians(x) for x in (i, e, psi, tilt))
    to_sun = np.array([math.sin(ri), 0.0, math.cos(ri)])
    to_view = np.array([math.sin(re) * math.cos(rp), math.sin(re) * math.sin(rp), math.cos(re)])
    nrm = np.array([math.sin(rt), 0.0, math.cos(rt)])
    mu0 = float(nrm @ to_sun)
    out = rtrung.phong_shade(_tilted(nrm, mu0), {5: ph}, direct=J, sky=E_SKY, to_sun=to_sun, to_view=to_view)
    want = J * _textbook_phong(ph["rho_d"], ph["rho_s"], ph["zeta"], nrm, to_sun, to_view) \
        + np.asarray(ph["rho_a"]) * E_SKY
    assert out.shape == (3, 3, 3)
    np.testing.assert_allclose(out, np.broadcast_to(want, out.shape), rtol=1e-9)
    # in cast shadow (S = 0) only the ambient term; with the sky view V_d it scales
    shadow = rtrung.phong_shade(_tilted(nrm, mu0, sun=np.zeros((6, 6))), {5: ph}, direct=J, sky=E_SKY,
                                to_sun=to_sun, to_view=to_view, sky_view=np.full((6, 6), 0.5))
    np.testing.assert_allclose(shadow, np.broadcast_to(0.5 * np.asarray(ph["rho_a"]) * E_SKY, out.shape),
                               rtol=1e-12)
    # a facet turned away from the sensor adds nothing; perspective camera below the plane: the same
    away = rtrung.phong_shade(_tilted(nrm, mu0), {5: ph}, direct=J, sky=E_SKY, to_sun=to_sun,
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


def test_methodchoice_on_the_committed_table_starts_from_the_cheapest_deferred_rung():
    """The committed bounds table (ssmc_addon/data/method_bounds.json, made by bench_pareto, not by
    this test): for every budget between its rungs' p99s, the starting guess is the cheapest
    deferred rung (time ratio) whose p99 is within the budget, found here by a plain search over the
    table's rows; at some budget a real-time rung of that table is cheaper still and within the
    budget (so the deferred-only rule decides something), and it is never the guess."""
    table = methodchoice.load_bounds()
    rungs = table["rungs"]
    rc = rungs[0]["conditions"]
    cond = {"max_bounces": rc["max_bounces"][0], "projection": rc["projection"][0],
            "view_zenith_deg": rc["view_zenith_deg"][0], "sun_elevation_deg": rc["sun_elevation_deg"][0],
            "codes": rc["codes"][:2]}
    p99s = sorted({r["p99"] for r in rungs})
    budgets = [p * (1 + 1e-9) for p in p99s] + [max(p99s) * 2.0]
    tempted = 0
    for b in budgets:
        def covers(r):
            c = r.get("conditions") or {}
            return (cond["max_bounces"] in c.get("max_bounces", []) and cond["projection"] in c.get("projection", [])
                    and c["view_zenith_deg"][0] <= cond["view_zenith_deg"] <= c["view_zenith_deg"][1]
                    and c["sun_elevation_deg"][0] <= cond["sun_elevation_deg"] <= c["sun_elevation_deg"][1]
                    and set(cond["codes"]) <= set(c.get("codes", [])))
        fits = [r for r in rungs if r["p99"] <= b and covers(r)]
        deferred = [r for r in fits if r["settings"]["method"] == "deferred"]
        g = methodchoice.starting_guess(b, cond, table)
        if not deferred:
            assert g.rung is None, (b, g)
            continue
        best = min(deferred, key=lambda r: (r["time_ratio"], r["p99"]))
        assert g.rung == best["rung"], (b, g.rung, best["rung"])
        assert g.mesh == best["settings"]["mesh"]
        tempted += any(r["settings"]["method"] in ("phong", "realtime") and r["time_ratio"] < best["time_ratio"]
                       for r in fits)
    assert tempted > 0          # the table has a cheaper real-time rung within some budget
