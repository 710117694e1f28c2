"""Failure maps (core/render/failuremaps.py, issue #14 item 2): the region each map documents in
docs/benchmarks.md is the region the map finds. Each check is a consequence of a known result, not a
tuned number: Hapke (2002) states his Eq. 13 is within 1 % of the exact H and the 1981 form within
~4 %; a conservative smooth surface reflects everything (r_h = 1, notes §2); a ray-marched facet
ensemble agrees with Hapke 1984 where only one direction is oblique; bilinear lookup error
falls as the table samples the surface more finely, and the sampling is finest away from the
horizon in mu; decimating a DEM loses more on steep slopes."""
import numpy as np
import pytest

from ssmc_addon.core.render import failuremaps as F
from ssmc_addon.core.physics import hfunc


def test_failure_map_h_regions():
    m81 = F.h_map("hapke1981", n_w=41, n_mu=41)
    m02 = F.h_map("hapke2002", n_w=41, n_mu=41)
    # documented: 2002 within 1 % everywhere, 1981 within 5 % (max ~4 % near w = 1)
    assert m02["max"] < 1e-2 and m02["region"]["0.01"]["fraction"] == 0.0
    assert 1e-2 < m81["max"] < 5e-2 and m81["region"]["0.05"]["fraction"] == 0.0
    assert m81["argmax"]["w"] > 0.9 and m02["argmax"]["w"] > 0.9   # worst near conservative scattering
    # 1981 exceeds 1 % only above w ~ 0.25 (documented)
    assert m81["region"]["0.01"]["w_min"] > 0.2
    # the map's exact H is the reference: spot-check it against direct quadrature
    w, mu = 0.95, 0.3
    k_w, k_mu = int(round(w * 40)), int(round(mu * 40))
    approx = hfunc.H(np.array(mu), np.array(w), "hapke1981")
    exact = hfunc.H_exact_quadrature(np.array(mu), np.array(w))
    assert abs(abs(approx - exact) / exact - m81["rel_error"][k_w][k_mu]) < 1e-6


def test_failure_map_energy_regions():
    m = F.energy_map(n_i=9, n_theta=5, n_s=4, quad=32)
    assert m["tol"] < 1e-6                            # r_h = 1 for w = 1, smooth: the quadrature check
    r = m["region"]
    # documented: Hapke 1984's roughness correction conserves energy to theta_bar 60 deg, to i 89.5
    assert r["roughness"]["violations"] == 0 and r["roughness"]["nonfinite"] == 0
    assert np.all(np.array(m["roughness_r_h"]) <= 1.0 + 1e-6)
    # Smith masking conserves energy everywhere; the paper's masking blows up near grazing (r_h > 1
    # only at i >= 88 deg, for broad lobes)
    assert r["specular_smith"]["violations"] == 0
    assert r["specular_paper"]["violations"] > 0 and r["specular_paper"]["i_min_violating_deg"] >= 88.0
    assert r["specular_paper"]["max_r_h"] > 1.0


def test_failure_map_roughness_against_a_brute_force_facet_ensemble():
    """Documented: with one direction vertical Hapke 1984 is within 3 % of the ray-marched Gaussian
    surface (theta_bar 20 deg); with both oblique it overestimates forward scattering (psi 180)
    and underestimates backscatter (psi 0) by more than 5 %."""
    geoms = [(30.0, 0.0, 0.0), (75.0, 0.0, 0.0), (0.0, 80.0, 0.0), (60.0, 30.0, 0.0), (60.0, 60.0, 180.0)]
    rows = F.roughness_map((20.0,), geoms, n=128)["rows"]
    dep = {(r["i"], r["e"], r["psi"]): r["departure"] for r in rows}
    for g in geoms[:3]:
        assert abs(dep[g]) < 0.03, (g, dep[g])
    assert dep[(60.0, 30.0, 0.0)] < -0.05 and dep[(60.0, 60.0, 180.0)] > 0.15
    # the brute force itself: a smooth surface (theta_bar -> 0) is the plain Lambertian mu0 / pi
    assert abs(F.roughness_bruteforce(0.5, 40.0, 30.0, 90.0, n=64) / (np.cos(np.radians(40.0)) / np.pi) - 1) < 0.01


def test_failure_map_lut_grows_towards_the_horizon():
    m = F.lut_map(height=128, n=20000)
    p99 = [v for v in m["p99_per_bin"] if v is not None]
    assert p99[0] > 5 * p99[-1]                       # the worst error is near the horizon
    # the bake's own bound covers random normals, with no slack: it measures the lookup at the texel
    # corners, the centres of the bilinear cells, where the interpolation error
    # s(1-s) h^2 f_uu/2 + t(1-t) h^2 f_vv/2 (+ O(h^3)) of a cell is largest when f_uu and f_vv
    # share a sign (where they do not, an edge midpoint can be worse: then this assertion is what
    # finds it); the 20,000 normals fall inside those cells (measured: max 0.0106 against the
    # reported 0.0115 at 128 texels, 0.0019 against 0.0029 at 256)
    assert m["max"] <= m["reported_max"]
    finer = F.lut_map(height=256, n=20000)
    assert finer["max"] < m["max"] / 2                # second order in the texel size


def test_failure_map_decimation_grows_with_factor_and_slope():
    m = F.decimation_map((2, 4))
    p2 = [v for v in m["p99"]["2"] if v is not None]
    p4 = [v for v in m["p99"]["4"] if v is not None]
    assert np.all(np.array(p4[:len(p2)]) > np.array(p2[:len(p4)]))      # coarser: worse in every slope bin
    assert max(p2[len(p2) // 2:]) > p2[0]             # steeper: worse than the flattest bin
    flat = F.decimation_map((4,), z=np.zeros((65, 65)))
    assert all(v == 0.0 for v in flat["p99"]["4"] if v is not None)     # a plane decimates exactly


def _bad(rows):
    return [r for r in rows if r["nan"] or r["inf"] or r["negative"]]


def test_stability_sweep_no_nan_inf_negative():
    """Every parameter at each end of its bound (the Henyey-Greenstein poles xi -> -1 and b -> 1,
    where the lobe tends to a delta, included) x grazing geometries x H choices: no NaN, no Inf,
    no negative value."""
    t = F.stability_table()
    assert t["total"]["evaluations"] > 1000
    bad = _bad(t["rows"])
    assert not bad, bad[:5]
    assert t["total"]["nan"] == 0 and t["total"]["inf"] == 0 and t["total"]["negative"] == 0
