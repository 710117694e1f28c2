"""core.physics.solar against pvlib's SPA (a test-only oracle) to 0.01 deg over a year at several latitudes.

Tolerance: the issue asks for 0.01 deg. The comparison is the angular separation of the two sun
directions (zenith difference and azimuth difference scaled by sin(zenith), i.e. the great-circle
error), for the sun above -1 deg elevation; both use the same Delta T (69 s) and no refraction.
"""
import datetime as dt

import numpy as np
import pytest

from ssmc_addon.core.physics.solar import julian_day, parse_utc, sun_position
from ssmc_addon.errors import SSMCInputError

import pandas as pd  # pinned test dependencies (requirements/*.txt): missing fails, never skips
import pvlib

SITES = [(-60.0, -70.0), (-33.9, 18.4), (0.0, 0.0), (33.2, -98.2), (52.0, 5.0), (70.0, 25.0)]


@pytest.mark.parametrize("lat,lon", SITES)
def test_render_solar_matches_spa_over_a_year(lat, lon):
    times = pd.date_range("2025-01-01", "2025-12-31 23:00", freq="29h", tz="UTC")
    spa = pvlib.solarposition.spa_python(times, lat, lon, altitude=0.0, delta_t=69.0)
    errs = []
    for t, z, az in zip(times, spa["zenith"].to_numpy(), spa["azimuth"].to_numpy()):
        p = sun_position(lat, lon, t.to_pydatetime(), delta_t_s=69.0)
        if p.elevation_deg < -1.0:
            continue
        d_zen = p.zenith_deg - z
        d_az = (p.azimuth_deg - az + 180.0) % 360.0 - 180.0
        sep = np.hypot(d_zen, d_az * np.sin(np.radians(z)))
        errs.append(sep)
    assert len(errs) > 50
    assert max(errs) < 0.01, f"max angular error {max(errs):.5f} deg"


def test_render_solar_equinox_noon_at_equator_is_near_zenith():
    # Around the March equinox at Greenwich noon the sun is within ~0.5 deg of the equator's zenith
    # (declination ~0.0-0.4 deg, equation of time ~ -7 min = 1.8 deg of hour angle).
    p = sun_position(0.0, 0.0, "2025-03-20T12:00:00Z")
    assert p.elevation_deg > 87.0
    assert abs(p.declination_deg) < 0.5


def test_render_solar_time_parsing():
    assert julian_day("2000-01-01T12:00:00Z") == pytest.approx(2451545.0)
    assert parse_utc(dt.datetime(2024, 1, 1)).tzinfo is not None
    with pytest.raises(SSMCInputError, match="time_utc"):
        parse_utc("yesterday")
    with pytest.raises(SSMCInputError, match="latitude_deg"):
        sun_position(91.0, 0.0, "2025-01-01T00:00:00Z")
