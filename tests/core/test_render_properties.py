"""Property tests (hypothesis) for the render core's domain edges: finite, in range, never a crash
other than SSMCInputError on bad scene values."""
import datetime as dt
import math

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from ssmc_addon.core.files import outputs
from ssmc_addon.core.render import scene as sc
from ssmc_addon.core.physics.solar import sun_position
from ssmc_addon.errors import SSMCInputError

finite = st.floats(allow_nan=False, allow_infinity=False)


@settings(max_examples=200, deadline=None)
@given(lat=st.floats(-90, 90), lon=st.floats(-180, 180),
       t=st.datetimes(min_value=dt.datetime(1950, 1, 1), max_value=dt.datetime(2100, 1, 1)))
def test_render_solar_always_finite_and_in_range(lat, lon, t):
    p = sun_position(lat, lon, t)
    assert -90.0 <= p.elevation_deg <= 90.0
    assert 0.0 <= p.azimuth_deg < 360.0 or math.isclose(p.azimuth_deg, 360.0)
    assert abs(p.declination_deg) < 23.5
    assert 0.98 < p.distance_au < 1.02


def _unit(v):
    v = np.asarray(v, float)
    n = np.linalg.norm(v)
    return v / n if n > 1e-6 else np.array([0.0, 0.0, 1.0])


vec = st.tuples(st.floats(-1, 1), st.floats(-1, 1), st.floats(-1, 1))


@settings(max_examples=200, deadline=None)
@given(n=vec, s=vec, v=vec)
def test_render_geometry_layers_finite_and_reciprocal(n, s, v):
    n, s, v = _unit(n), _unit(s), _unit(v)
    L = outputs.geometry_layers(n[None], np.zeros((1, 3)), s, to_view=v)
    for k, a in L.items():
        assert np.all(np.isfinite(a)) and np.all((a >= 0) & (a <= 180.0 + 1e-9)), k
    # swapping sun and viewer swaps i and e and keeps g and psi (reciprocity of the geometry)
    R = outputs.geometry_layers(n[None], np.zeros((1, 3)), v, to_view=s)
    np.testing.assert_allclose(R["geometry.incidence_deg"], L["geometry.emission_deg"], atol=1e-9)
    np.testing.assert_allclose(R["geometry.phase_deg"], L["geometry.phase_deg"], atol=1e-9)
    np.testing.assert_allclose(R["geometry.azimuth_deg"], L["geometry.azimuth_deg"], atol=1e-6)


@settings(max_examples=200, deadline=None)
@given(I=st.lists(st.one_of(finite, st.just(float("nan"))), min_size=1, max_size=20),
       i_sat=st.floats(1e-3, 1e6), gamma=st.floats(0.1, 5), bits=st.integers(1, 16))
def test_render_dn_in_range_and_monotonic(I, i_sat, gamma, bits):
    a = np.asarray(I)
    dn = outputs.digital_numbers(a, i_min=0.0, i_sat=i_sat, gamma=gamma, bits=bits)
    assert dn.dtype == np.uint32 and np.all(dn <= 2 ** bits - 1)
    ok = np.isfinite(a)
    order = np.argsort(a[ok])
    assert np.all(np.diff(dn[ok][order].astype(np.int64)) >= 0)


@settings(max_examples=60, deadline=None)
@given(L=st.lists(st.floats(-1e3, 1e6), min_size=12, max_size=12))
def test_render_preview_always_valid_image(L):
    rad = np.asarray(L, float).reshape(2, 2, 3)
    img, _how = outputs.preview_srgb(rad, [0.465, 0.55, 0.64], [400.0, 430.0, 410.0], exposure_ev=0.0)
    assert img.dtype == np.uint8 and img.shape == (2, 2, 3)


junk = st.one_of(st.none(), st.booleans(), st.integers(-10 ** 6, 10 ** 6), finite, st.text(max_size=5),
                 st.lists(st.integers(-5, 5), max_size=3))


@settings(max_examples=300, deadline=None)
@given(section=st.sampled_from([s for s in sc.SCHEMA if s and "." not in s]), data=st.data())
def test_render_scene_bad_values_raise_only_input_errors(section, data):
    key = data.draw(st.sampled_from(sorted(sc.SCHEMA[section])))
    value = data.draw(junk)
    raw = {"terrain": {"default_code": 1}, "sun": {"azimuth_deg": 100.0, "elevation_deg": 30.0}}
    raw.setdefault(section, {})[key] = value
    try:
        s = sc.validate_scene(raw)
    except SSMCInputError as exc:
        assert exc.field is not None and str(exc)
        return
    assert len(s.hash) == 64
