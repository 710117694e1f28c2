"""core.shading.realtime: the paper's Section 4 mapping (Eqs. 3, 4.1-2..4.1-7, 4.3-1..4.3-3), the Phong and
Principled fits, their errors, the gamma step, and the Eq. 4.3-1 claim with its measured range."""
import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings, strategies as st

from ssmc_addon.core.physics import hapke
from ssmc_addon.core.shading import realtime as rt
from ssmc_addon.core.physics.geometry import geometry_from_angles
from ssmc_addon.core.materials.library import load_library
from ssmc_addon.core.physics.params import HapkeParams
from ssmc_addon.errors import SSMCInputError

pytestmark = pytest.mark.core


def test_geometry_set_is_the_documented_grid():
    g = rt.geometry_set()
    assert g.size == 17 * 17 * 13
    assert g.regions["hot_spot"].sum() > 100          # i = e, psi small, and neighbours
    assert np.all(g.g_deg[g.regions["hot_spot"]] < 10.0)
    assert np.all(np.maximum(g.i_deg, g.e_deg)[g.regions["grazing"]] >= 70.0)
    assert "3757 geometries" in g.describe()


def test_hot_spot_region_is_the_same_on_every_series():
    """55 geometries have g = 10 deg exactly (i = 0, e = 10 at every psi; e = i +- 10 at psi = 0;
    i = e = 5 at psi = 180), which numpy builds compute as 10 -+ 7e-15 deg: the bpy 4.5 series
    counted 137 hot-spot geometries, bpy 5.3 138, and the docs table (made on one series) failed
    on the other. Expected from exact arithmetic, cos g = cos i cos e + sin i sin e cos psi:
    those 55 are not below 10 deg, so 129 on both."""
    g = rt.geometry_set()
    i, e, psi = (np.radians(a) for a in (g.i_deg, g.e_deg, g.psi_deg))
    exact_10 = np.isclose(np.cos(i) * np.cos(e) + np.sin(i) * np.sin(e) * np.cos(psi),
                          math.cos(math.radians(10.0)), rtol=0, atol=1e-12)
    assert exact_10.sum() == 55
    assert not np.any(g.regions["hot_spot"] & exact_10)
    assert g.regions["hot_spot"].sum() == 129 and "hot spot g < 10 deg (129)" in g.describe()


def test_mapped_specular_is_eq_4_3_3_and_shininess_eq_4_3_1():
    # paper masking: r_s = R P / (4 mu); at the sun's mirror geometry theta = 0, P = 1, j = i
    p = HapkeParams(w=[0.3, 0.5], h=0.05, n=1.5, s=6.8, specular_masking="paper")
    m = rt.mapped_phong(p, rt.Reference(sun_i_deg=40.0))
    c = math.cos(math.radians(40.0))
    assert m["rho_s"] == pytest.approx(hapke.fresnel(c, 1.5) / (4.0 * c) * np.ones(2), rel=1e-9)
    assert m["zeta"] == pytest.approx(6.8 / 0.34)
    # diffuse: Eq. 4.4-1 divided by max(l.n, 0) at the reference geometry
    g = geometry_from_angles(np.array([40.0]), np.array([0.0]), np.array([0.0]))
    assert m["rho_d"] == pytest.approx(hapke.diffuse_r(p, g)[0] / c, rel=1e-12)
    # ambient: r_hd(mu_ref)/pi (Sec. 4.2); for a Lambert-like surface close to its albedo / pi
    assert np.all(m["rho_a"] > 0) and np.all(m["rho_a"] < 1.0 / math.pi)
    no_spec = rt.mapped_phong(HapkeParams(w=[0.3], h=0.05))
    assert no_spec["rho_s"].tolist() == [0.0] and no_spec["zeta"] == 0.0


@pytest.mark.parametrize("rho_d, rho_s, zeta", [(0.08, 0.02, 20.0), (0.2, 0.0, 5.0), (0.05, 0.1, 1.5)])
def test_phong_fit_recovers_a_phong_surface(rho_d, rho_s, zeta):
    g = rt.geometry_set()
    target = rt.phong_r([rho_d, rho_d / 2], [rho_s, rho_s], zeta, g.geom)
    fit = rt.fit_phong(target)
    assert fit["rho_d"] == pytest.approx([rho_d, rho_d / 2], rel=1e-5, abs=1e-9)
    assert fit["rho_s"] == pytest.approx([rho_s, rho_s], rel=1e-4, abs=1e-7)
    if rho_s > 0:
        assert fit["zeta"] == pytest.approx(zeta, rel=1e-3)
    e = rt.errors(rt.phong_r(fit["rho_d"], fit["rho_s"], fit["zeta"], g.geom), target)
    assert max(e["overall"]["rms_rel"]) < 1e-4


def test_principled_fit_recovers_a_principled_surface():
    g = rt.geometry_set()
    target = rt.principled_r([0.3, 0.6], [0.3, 0.3], 0.4, 1.5, g.geom)
    fit = rt.fit_principled(target, 1.5)
    assert fit["base_color"] == pytest.approx([0.3, 0.6], rel=1e-4)
    assert fit["specular_ior_level"] == pytest.approx([0.3, 0.3], rel=1e-3)
    assert fit["roughness"] == pytest.approx(0.4, rel=1e-3)


def test_box_least_squares_matches_scipy_bvls():
    from scipy.optimize import lsq_linear
    rng = np.random.default_rng(3)
    A = np.abs(rng.normal(size=(50, 2)))
    T = rng.normal(size=(50, 6)) + A @ np.array([[0.5, -1, 2, 0.1, 3, 0.0], [1, 2, -1, 0.2, 3, 0.9]])
    c, _ = rt._box_lsq2(A, T, (1.0, 2.5))
    for b in range(T.shape[1]):
        ref = lsq_linear(A, T[:, b], bounds=(0.0, [1.0, 2.5]), method="bvls").x
        assert c[:, b] == pytest.approx(ref, abs=1e-8)


def test_errors_regions_and_black_surface():
    g = rt.geometry_set()
    hs = np.ones((g.size, 1))
    e = rt.errors(hs * 1.1, hs)
    for name in rt.REGIONS:
        assert e[name]["rms_rel"][0] == pytest.approx(0.1) and e[name]["bias_rel"][0] == pytest.approx(0.1)
    z = rt.errors(np.zeros((g.size, 1)), np.zeros((g.size, 1)))
    assert z["overall"]["rms_rel"] == [None]


def test_every_bundled_entry_maps_with_finite_numbers():
    lib = load_library(include_bundled=True, env=False)
    for entry in lib:
        r = rt.realtime_mapping(entry)
        assert [b["name"] for b in r["bands"]] == ["blue", "green", "red"]
        for block in ("mapped", "phong_fit", "principled"):
            for region in rt.REGIONS:
                for v in r[block]["errors"][region]["rms_rel"]:
                    assert v is None or (math.isfinite(v) and v >= 0)
        pr = rt.principled_rgb(r)
        assert all(0.0 <= v <= 1.0 for v in pr["base_color"]) and 0.0 <= pr["specular_ior_level"] <= rt.MAX_SPECULAR_LEVEL
        if entry.code == 904:              # black body: no radiance, no colour scale
            assert r["gamma_step"] is None and r["mapped"]["colour"] is None
        else:
            assert rt.ZETA_RANGE[0] <= r["phong_fit"]["zeta"] <= rt.ZETA_RANGE[1]


def test_the_paper_findings_show_in_the_errors():
    """Rationale: the paper (Sec. 3.2.1, 4.4) says OpenGL cannot render the opposition hot spot.
    Expected: for the strong backscatterer the hot-spot error of every real-time model exceeds its
    overall error, and the near-Lambertian entry maps to within 10 % overall."""
    lib = load_library(include_bundled=True, env=False)
    back = rt.realtime_mapping(lib.get(902))
    for block in ("mapped", "phong_fit", "principled"):
        e = back[block]["errors"]
        assert min(e["hot_spot"]["rms_rel"]) > max(e["overall"]["rms_rel"]) * 0.9
        assert min(e["hot_spot"]["bias_rel"]) < 0          # the peak is missed (under-predicted)
    lam = rt.realtime_mapping(lib.get(901))
    assert max(lam["mapped"]["errors"]["overall"]["rms_rel"]) < 0.10


# ---- the gamma step ---------------------------------------------------------------------------
def test_gamma_one_is_exact_and_linear_form_is_eq_4_1_6():
    L = np.linspace(0.5, 20.0, 200)[:, None] * np.array([1.0, 2.0])
    s = rt.gamma_step(L, i_min=0.0, gamma=1.0)
    assert max(s["max_err_dn"]) < 1e-9 and max(s["offset_dn"]) == 0.0
    assert s["slope_dn"] == pytest.approx([255.0 / 20.0, 255.0 / 40.0])
    s = rt.gamma_step(L, i_min=0.2, gamma=1 / 2.2)
    # Eq. 4.1-6: DN = offset + slope (I - I_min) equals the tangent of Eq. 4.1-2 at I_av ...
    lin = rt.dn_linear(L, 0.2, np.array(s["i_sat"]), 1 / 2.2, np.array(s["i_av"]))
    form = np.clip(np.array(s["offset_dn"]) + np.array(s["slope_dn"]) * (L - 0.2), 0, 255)
    assert np.allclose(lin, form, atol=1e-9)
    # ... which touches the exact curve at I_av and lies above it elsewhere (concave curve, gamma < 1)
    ex = rt.dn_exact(L, 0.2, np.array(s["i_sat"]), 1 / 2.2)
    assert np.all(lin - ex >= -1e-9)
    at = rt.dn_linear(np.array(s["i_av"]), 0.2, np.array(s["i_sat"]), 1 / 2.2, np.array(s["i_av"]))
    assert at == pytest.approx(rt.dn_exact(np.array(s["i_av"]), 0.2, np.array(s["i_sat"]), 1 / 2.2))
    assert min(s["max_err_dn"]) > 1.0 and s["max_err_dn_range"][0] >= s["max_err_dn"][0] - 1e-9


def test_colour_parameters_eq_4_1_7():
    L = np.linspace(1.0, 10.0, 50)[:, None]
    s = rt.gamma_step(L, gamma=0.5)
    c = rt.colour_parameters({"rho_a": [0.01], "rho_d": [0.1], "rho_s": [0.02], "zeta": 3.0}, s, emission=[0.5])
    k = 255 * 0.5 * s["x_av"][0] ** -0.5
    assert c["mu_d"] == pytest.approx([k * 0.1]) and c["mu_a"] == pytest.approx([k * 0.01])
    assert c["mu_s"] == pytest.approx([k * 0.02]) and c["mu_e"] == pytest.approx([s["slope_dn"][0] * 0.5])


@pytest.mark.parametrize("kw, field", [({"gamma": 0.0}, "gamma"), ({"i_min": 20.0}, "i_sat"),
                                       ({"i_av": -1.0}, "i_av"), ({"i_av": 1e-12}, "i_av"),
                                       ({"i_sat": 1e-300}, "i_sat")])
def test_gamma_step_bad_input(kw, field):
    with pytest.raises(SSMCInputError) as exc:
        rt.gamma_step(np.linspace(1, 10, 5)[:, None], **kw)
    assert exc.value.field == field


def test_nearly_black_surface_has_no_colour_scale():
    # w subnormal (found by hypothesis on Python 3.11: the slope overflowed): radiance ~1e-308
    r = rt.realtime_mapping(HapkeParams(w=[1e-308, 1e-308, 1e-308], h=1.0))
    assert r["gamma_step"] is None and r["phong_fit"]["colour"] is None


def test_reference_geometry_is_checked():
    with pytest.raises(SSMCInputError) as exc:
        rt.Reference(sun_i_deg=95.0)
    assert exc.value.field == "sun_i_deg"


# ---- the claim behind Eq. 4.3-1 -----------------------------------------------------------------
def test_eq_4_3_1_claim_and_its_range():
    """Rationale: Sec. 4.3 says [cos theta]^zeta and exp(-0.34 zeta tan theta) agree "to within a
    few percent". Expected (measured over theta in [0, 90) deg, absolute difference, both lobes
    peak at 1): over the whole lobe it holds within 7 % only for zeta in [0.976, 1.280] (root
    finding; an 81-point zeta grid gave the artefact [1.07, 1.18]: issue #25 item 21, the ends
    checked independently in test_eq_4_3_1_interval_ends_by_root_finding) and
    within 5 % for no zeta; 0.34 is the best coefficient only near zeta = 1; for zeta >= 2 it holds
    within 5 % only for theta below 5 deg; for a mirror-like zeta = 100 the lobes differ by 0.7.
    Why: near theta = 0 the cosine power is a Gaussian exp(-zeta theta^2 / 2), the exponential a
    cusp exp(-0.34 zeta theta); their shapes agree only where the lobe is wide (zeta ~ 1)."""
    c5 = rt.eq431_claim(tol=0.05)
    assert c5["zeta_range"] is None
    c7 = rt.eq431_claim(tol=0.07)
    lo, hi = c7["zeta_range"]
    assert lo == pytest.approx(0.976, abs=5e-4) and hi == pytest.approx(1.280, abs=5e-4)
    c = rt.eq431_claim(tol=0.05, zetas=[1.0, 2.0, 5.0, 100.0])
    assert c["best_coeff"][0] == pytest.approx(0.34, abs=0.01)
    assert c["max_diff"][0] == pytest.approx(0.0668, abs=0.001)
    assert all(t < 5.0 + 1e-9 for t in c["theta_ok_deg"][1:])
    assert c["max_diff"][3] > 0.7
    # small-angle asymptotics: the difference grows as 0.34 zeta theta for zeta theta^2 << 1
    th = 1e-4
    assert rt.eq431_difference(10.0, th) == pytest.approx(0.34 * 10.0 * th, rel=1e-3)


def _dense_max_difference(zeta, n=2_000_001):
    """Independent of core.shading.realtime: max |cos^zeta - exp(-0.34 zeta tan)| on a dense theta grid
    (spacing 7.9e-7 rad; the sampled maximum of this smooth function errs by < 1e-9 there)."""
    th = np.linspace(0.0, 0.5 * math.pi, n)[:-1]
    return float(np.max(np.abs(np.cos(th) ** zeta - np.exp(-0.34 * zeta * np.tan(th)))))


def test_eq_4_3_1_interval_ends_by_root_finding():
    """Issue #25 item 21: the 7 % interval's ends are roots of max_theta |difference| - 0.07.
    Independent check: at each end a dense-grid maximum (not the code under test) is 0.07 to
    1e-8, it exceeds 0.07 just outside (zeta -/+ 1e-3) and stays below just inside; the ends are
    the issue's 0.976 and 1.280 (independent cross-check) to 5e-4. A coarse grid of zetas (the
    old implementation) misses them by 0.09 and 0.10, which this test would reject."""
    lo, hi = rt.eq431_zeta_interval(0.07)
    for end in (lo, hi):
        assert _dense_max_difference(end) == pytest.approx(0.07, abs=1e-8)
    assert _dense_max_difference(lo - 1e-3) > 0.07 > _dense_max_difference(lo + 1e-3)
    assert _dense_max_difference(hi + 1e-3) > 0.07 > _dense_max_difference(hi - 1e-3)
    assert (lo, hi) == (pytest.approx(0.976, abs=5e-4), pytest.approx(1.280, abs=5e-4))
    assert rt.eq431_claim(0.07)["zeta_range"] == [lo, hi]
    # 5 %: the best zeta itself errs by more (its dense maximum is above 0.05)
    assert rt.eq431_zeta_interval(0.05) is None
    assert min(_dense_max_difference(z) for z in np.linspace(lo, hi, 41)) > 0.05


# ---- property tests: no NaN/Inf anywhere in the domain ------------------------------------------
@settings(deadline=None, max_examples=40, suppress_health_check=[HealthCheck.too_slow])
@given(i=st.floats(0, 90), e=st.floats(0, 90), psi=st.floats(-360, 360), zeta=st.floats(0, 1000),
       rough=st.floats(0, 1), ior=st.floats(1, 10))
def test_models_finite_everywhere(i, e, psi, zeta, rough, ior):
    g = geometry_from_angles(np.array([i]), np.array([e]), np.array([psi]))
    a = rt.phong_r([0.1], [0.2], zeta, g)
    b = rt.principled_r([0.5], [0.5], rough, ior, g)
    assert np.all(np.isfinite(a)) and np.all(a >= 0)
    assert np.all(np.isfinite(b)) and np.all(b >= 0)
    d = rt.eq431_difference(zeta, math.radians(min(i, 89.999)))
    assert math.isfinite(float(d)) and abs(float(d)) <= 1.0


@settings(deadline=None, max_examples=15, suppress_health_check=[HealthCheck.too_slow])
@given(w=st.floats(0.0, 0.999), h=st.floats(1e-3, 2.0), xi=st.floats(-0.9, 0.9),
       s=st.one_of(st.none(), st.floats(0.0, 60.0)), tb=st.floats(0.0, 45.0))
def test_mapping_finite_for_any_material(w, h, xi, s, tb):
    p = HapkeParams(w=[w, w / 2, w / 3], h=h, xi=xi, s=s, theta_bar_deg=tb)
    r = rt.realtime_mapping(p)
    for block in ("mapped", "phong_fit", "principled"):
        for k, v in r[block].items():
            if k in ("rho_a", "rho_d", "rho_s", "base_color", "specular_ior_level"):
                assert all(math.isfinite(x) and x >= 0 for x in v)
