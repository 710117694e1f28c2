"""Solar position: where the sun is for a latitude, longitude and UTC time (bpy-free).

Algorithm: the NOAA solar calculator / Meeus "Astronomical Algorithms" (2nd ed.) chapter 25
solar coordinates (mean elements, equation of centre, nutation and aberration in longitude,
Eq. 25.2-25.9) with the apparent sidereal time of Meeus Eq. 12.4, topocentric parallax and
NO atmospheric refraction by default (the geometric, "true" sun direction is what illuminates
the terrain to within the refraction angle; `refraction=True` adds Bennett's formula).
Tested against pvlib's SPA (`pvlib.solarposition.spa_python`, test-only) to 0.01 deg over a year
at several latitudes (tests/core/test_render_solar.py).

Units: latitude/longitude in degrees (north/east positive), time in UTC; results in degrees,
azimuth clockwise from north (0 = N, 90 = E), elevation above the horizon.
"""
from __future__ import annotations

import datetime as _dt
from dataclasses import dataclass

import numpy as np

from ...errors import SSMCInputError

# Delta T = TT - UT in seconds. ~69 s for 2015-2030 (IERS); affects the sun by < 0.001 deg.
DEFAULT_DELTA_T_S = 69.0


@dataclass(frozen=True)
class SunPosition:
    """Sun direction seen from the site: degrees; azimuth clockwise from north."""
    azimuth_deg: float
    elevation_deg: float
    declination_deg: float
    hour_angle_deg: float
    distance_au: float

    @property
    def zenith_deg(self) -> float:
        return 90.0 - self.elevation_deg


def julian_day(t) -> float:
    """Julian day (UT) of a datetime (naive = UTC) or ISO-8601 string."""
    t = parse_utc(t)
    epoch = _dt.datetime(2000, 1, 1, 12, 0, 0, tzinfo=_dt.timezone.utc)  # JD 2451545.0
    return 2451545.0 + (t - epoch).total_seconds() / 86400.0


def parse_utc(t) -> _dt.datetime:
    """A timezone-aware UTC datetime from a datetime (naive = UTC) or an ISO-8601 string."""
    if isinstance(t, str):
        s = t.strip().replace("Z", "+00:00")
        try:
            t = _dt.datetime.fromisoformat(s)
        except ValueError as exc:
            raise SSMCInputError(f"time {t!r} is not ISO-8601 (e.g. 2024-06-21T17:30:00Z)",
                                 field="time_utc") from exc
    if not isinstance(t, _dt.datetime):
        raise SSMCInputError(f"time {t!r} is not a datetime", field="time_utc")
    if t.tzinfo is None:
        t = t.replace(tzinfo=_dt.timezone.utc)
    return t.astimezone(_dt.timezone.utc)


def _solar_coordinates(jd_tt):
    """Apparent right ascension, declination (rad), distance (AU), obliquity and nutation (Meeus ch. 25)."""
    T = (jd_tt - 2451545.0) / 36525.0
    L0 = np.mod(280.46646 + T * (36000.76983 + 0.0003032 * T), 360.0)          # Eq. 25.2
    M = np.radians(357.52911 + T * (35999.05029 - 0.0001537 * T))               # Eq. 25.3
    ecc = 0.016708634 - T * (0.000042037 + 0.0000001267 * T)                    # Eq. 25.4
    C = (np.sin(M) * (1.914602 - T * (0.004817 + 0.000014 * T))
         + np.sin(2 * M) * (0.019993 - 0.000101 * T) + np.sin(3 * M) * 0.000289)  # equation of centre
    true_long = L0 + C
    nu = M + np.radians(C)
    R = 1.000001018 * (1 - ecc ** 2) / (1 + ecc * np.cos(nu))                  # Eq. 25.5
    omega = np.radians(125.04452 - 1934.136261 * T)
    # nutation in longitude (Meeus ch. 22, low precision) and aberration -20.4898"/R
    L_mean_moon = np.radians(218.3165 + 481267.8813 * T)
    L_sun = np.radians(280.4665 + 36000.7698 * T)
    dpsi = (-17.20 * np.sin(omega) - 1.32 * np.sin(2 * L_sun) - 0.23 * np.sin(2 * L_mean_moon)
            + 0.21 * np.sin(2 * omega)) / 3600.0                                # deg
    deps = (9.20 * np.cos(omega) + 0.57 * np.cos(2 * L_sun) + 0.10 * np.cos(2 * L_mean_moon)
            - 0.09 * np.cos(2 * omega)) / 3600.0
    lam = np.radians(true_long + dpsi - 20.4898 / 3600.0 / R)                  # apparent longitude
    eps0 = 23.0 + (26.0 + (21.448 - T * (46.8150 + T * (0.00059 - T * 0.001813))) / 60.0) / 60.0  # Eq. 22.2
    eps = np.radians(eps0 + deps)
    ra = np.arctan2(np.cos(eps) * np.sin(lam), np.cos(lam))                     # Eq. 25.6
    dec = np.arcsin(np.sin(eps) * np.sin(lam))                                  # Eq. 25.7
    return ra, dec, R, eps, dpsi


def sun_position(latitude_deg, longitude_deg, time_utc, *, elevation_m: float = 0.0,
                 delta_t_s: float = DEFAULT_DELTA_T_S, refraction: bool = False) -> SunPosition:
    """Sun azimuth/elevation (deg) at a site and UTC time. See the module docstring."""
    lat = float(latitude_deg)
    lon = float(longitude_deg)
    if not np.isfinite(lat) or not -90.0 <= lat <= 90.0:
        raise SSMCInputError(f"latitude {lat} deg is outside [-90, 90]", field="latitude_deg")
    if not np.isfinite(lon) or not -180.0 <= lon <= 360.0:
        raise SSMCInputError(f"longitude {lon} deg is outside [-180, 360]", field="longitude_deg")
    jd = julian_day(time_utc)
    return _position(lat, lon, jd, elevation_m, delta_t_s, refraction)


def _position(lat, lon, jd, elevation_m, delta_t_s, refraction):
    jd_tt = jd + delta_t_s / 86400.0
    ra, dec, R, eps, dpsi = _solar_coordinates(jd_tt)
    T_ut = (jd - 2451545.0) / 36525.0
    gmst = (280.46061837 + 360.98564736629 * (jd - 2451545.0)
            + T_ut ** 2 * (0.000387933 - T_ut / 38710000.0))                   # Meeus Eq. 12.4
    gast = gmst + dpsi * np.cos(eps)                                            # apparent sidereal time
    H = np.radians(np.mod(gast + lon - np.degrees(ra), 360.0))                  # local hour angle
    phi = np.radians(lat)
    # topocentric parallax (Meeus ch. 40, sun's equatorial horizontal parallax 8.794"/R)
    xi = np.radians(8.794 / 3600.0) / R
    u = np.arctan(0.99664719 * np.tan(phi))
    rho_sin = 0.99664719 * np.sin(u) + elevation_m / 6378140.0 * np.sin(phi)
    rho_cos = np.cos(u) + elevation_m / 6378140.0 * np.cos(phi)
    d_ra = np.arctan2(-rho_cos * np.sin(xi) * np.sin(H), np.cos(dec) - rho_cos * np.sin(xi) * np.cos(H))
    dec_t = np.arctan2((np.sin(dec) - rho_sin * np.sin(xi)) * np.cos(d_ra),
                       np.cos(dec) - rho_cos * np.sin(xi) * np.cos(H))
    H_t = H - d_ra
    elev = np.degrees(np.arcsin(np.sin(phi) * np.sin(dec_t) + np.cos(phi) * np.cos(dec_t) * np.cos(H_t)))
    az = np.degrees(np.arctan2(np.sin(H_t), np.cos(H_t) * np.sin(phi) - np.tan(dec_t) * np.cos(phi))) + 180.0
    if refraction:
        elev = elev + refraction_deg(elev)
    return SunPosition(azimuth_deg=float(np.mod(az, 360.0)), elevation_deg=float(elev),
                       declination_deg=float(np.degrees(dec_t)),
                       hour_angle_deg=float(np.degrees(H_t)), distance_au=float(R))


def refraction_deg(elevation_deg):
    """Bennett's (1982) refraction for 1010 hPa, 10 C, in degrees; 0 below -1 deg elevation."""
    h = np.asarray(elevation_deg, dtype=float)
    r = 1.02 / np.tan(np.radians(h + 10.3 / (h + 5.11))) / 60.0
    return np.where(h > -1.0, r, 0.0)
