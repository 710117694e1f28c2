"""Hardening round 6, item 5: `spectral.resample` inside the water bands.

What was wrong: the band average Int v R (W) / Int R (W) was a trapezoid on the union of the
table's and the response's wavelengths. v, R and W are piecewise linear there (the definition,
docs/library.md "Spectral resampling"), so their product is a polynomial of degree 2 (3 with a
weight) between nodes, which the trapezoid does not integrate exactly: inside the 1.38 and
1.84 um water bands, where the G173 irradiance drops by orders of magnitude between samples, the
band value of the G173 global irradiance was 4.6e-3 relative off for Sentinel-2A B10 and up to
0.48 relative for the narrower held-out responses below (whose band value is near 0). Now each interval of the
union grid (with the weight's wavelengths) is integrated by Simpson's rule from the factors at its
ends and midpoint: exact for piecewise-linear responses and weights.

Reference (independent of the code under test): the same definition integrated by the trapezoid on
a dense grid (the knots of v, R and W included, plus N uniform nodes), its error estimated as its
change from N to 2N nodes (halving h divides a trapezoid's error by ~4, so the change is ~3x the
finer one's error). Responses held out from the development of the fix: the measured Sentinel-2A/B
B10 and Landsat 8 OLI band 9 (cirrus, 1.38 um) and seeded random piecewise-linear responses
centred in both water bands."""
import numpy as np
import pytest

from ssmc_addon.core.physics import illumination as il
from ssmc_addon.core.physics.spectral import Band, resample
from ssmc_addon.core.sensing.srf import sensor_bands

pytestmark = pytest.mark.core

WL, ET, GT, DN, _DH = il.load_g173()          # um; W m^-2 um^-1
_trapz = getattr(np, "trapezoid", None) or np.trapz


def _dense(wl, v, rwl, rr, weight, n):
    a, b = max(rwl[0], wl[0]), min(rwl[-1], wl[-1])
    knots = [wl, rwl] + ([weight[0]] if weight is not None else [])
    x = np.union1d(np.linspace(a, b, n), np.concatenate([k[(k > a) & (k < b)] for k in knots]))
    r = np.interp(x, rwl, rr, left=0.0, right=0.0)
    if weight is not None:
        r = r * np.interp(x, weight[0], weight[1])
    return _trapz(np.interp(x, wl, v) * r, x) / _trapz(r, x)


def _reference(wl, v, band, weight=None, n=40001):
    rwl, rr = band.srf
    coarse, fine = _dense(wl, v, rwl, rr, weight, n), _dense(wl, v, rwl, rr, weight, 2 * n - 1)
    return fine, abs(fine - coarse)


def _random_responses(seed, centre, k=6):
    """Piecewise-linear responses around `centre` (um): 5-15 knots over 10-60 nm, zero at the ends."""
    rng = np.random.default_rng(seed)
    out = []
    for j in range(k):
        width = rng.uniform(0.010, 0.060)
        m = int(rng.integers(5, 16))
        x = np.sort(centre + width * (rng.uniform(-0.5, 0.5, m)))
        x = np.concatenate([[centre - 0.5 * width - 1e-3], x, [centre + 0.5 * width + 1e-3]])
        y = np.concatenate([[0.0], rng.uniform(0.05, 1.0, m), [0.0]])
        out.append(Band(f"r{seed}_{j}", centre, width, srf=(x, y)))
    return out


def _held_out():
    bands = [sensor_bands(s, [b])[0][0] for s, b in (("SENTINEL_2A_MSI", "B10"), ("SENTINEL_2B_MSI", "B10"),
                                                      ("LANDSAT_8_OLI", "9"))]
    return bands + _random_responses(1, 1.38) + _random_responses(2, 1.84) + _random_responses(3, 1.36, 3)


HELD_OUT = _held_out()


@pytest.mark.parametrize("spectrum", ["global_tilt", "direct", "extraterrestrial"])
def test_hard6_band_average_is_exact_for_piecewise_linear_responses(spectrum):
    v = {"global_tilt": GT, "direct": DN, "extraterrestrial": ET}[spectrum]
    got = resample(WL, v, HELD_OUT)
    for k, band in enumerate(HELD_OUT):
        ref, err = _reference(WL, v, band)
        tol = err + 1e-12 * abs(ref)                   # the reference's own error + rounding
        assert abs(got[k] - ref) <= tol, (band.name, got[k], ref, tol)


def test_hard6_band_average_with_a_weight_is_exact_too():
    """A reflectance-like spectrum (smooth, on its own 10 nm grid) weighted by the G173 irradiance:
    the weight's knots join the grid; v R W is cubic between nodes."""
    wl = np.arange(1.20, 2.00001, 0.010)
    v = 0.3 + 0.2 * np.sin(7.0 * wl) + 0.05 * np.cos(31.0 * wl)
    got = resample(wl, v, HELD_OUT, weight=(WL, GT))
    for k, band in enumerate(HELD_OUT):
        ref, err = _reference(wl, v, band, weight=(WL, GT))
        assert abs(got[k] - ref) <= err + 1e-12 * abs(ref), (band.name, got[k], ref, err)


def test_hard6_the_sentinel_cirrus_band_case():
    """The issue's kind of case, in numbers: Sentinel-2A B10 (1.375 um) over the G173 global
    irradiance. main: 4.6e-3 relative off; now within the reference's error (1.2e-8)."""
    band = HELD_OUT[0]
    ref, err = _reference(WL, GT, band, n=200001)
    got = float(resample(WL, GT, [band])[0])
    assert abs(got - ref) <= err + 1e-12 * ref, (got, ref, err)
