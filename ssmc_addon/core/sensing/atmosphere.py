"""A clear-sky atmosphere for real images (issue #28 item 3), bpy-free: per band, the direct and
diffuse spectral irradiance at the ground, the transmittance along the view path and the path
radiance, every value recorded with where it came from.

Quantities and units:
- `direct` J: spectral irradiance on a plane normal to the sun at the ground, W m^-2 um^-1
  (the paper's Eq. 2 J); `sky`: diffuse sky irradiance on a horizontal plane, W m^-2 um^-1;
- `transmittance` T: direct (beam) transmittance of the path from the ground to the sensor, 0..1;
- `path_radiance` L_path: radiance the atmosphere adds along the view path, W m^-2 sr^-1 um^-1.
The at-sensor radiance the classifier models is L = T L_ground + L_path (core.classification.classify).

**Irradiance: SPECTRL2** (Bird & Riordan 1986, J. Climate Appl. Meteor. 25: 87; NREL
TR-215-2436), the published simple clear-sky spectral model, as NREL's spectrl2_2.c (and pvlib's
`pvlib.spectrum.spectrl2`, the test oracle: tests/core/test_imagery_atmosphere.py) computes it:
122 wavelengths 0.3-4.0 um, Rayleigh (Eq. 2-4, 1.3366), aerosol with an Angstrom law (tau500,
alpha; Eq. 2-6, 2-7), water vapour (Eq. 2-8), ozone (Eq. 2-9, 2-10, ozone layer at 22 km),
mixed gases (Eq. 2-11, 118.3), the diffuse terms Eq. 3-1 .. 3-17 (single Cs, Tu' in Eq. 3-8);
relative air mass Kasten & Young (1989); Earth-Sun distance: the scene's own (core.physics.solar,
Meeus) where given, else Spencer (1971) from the day of year (as SPECTRL2). Coefficients:
ssmc_addon/data/spectrl2_bird1986.csv (tools/extract_spectrl2.py, from pvlib's copy of Table 1,
provenance in its header). Surface pressure from the scene's mean elevation through the ICAO
standard atmosphere, p = 101325 (1 - 2.25577e-5 h)^5.25588 Pa, unless given.

**View-path transmittance**: the product of SPECTRL2's beam transmittances (Rayleigh, aerosol,
water vapour, ozone, mixed gases) at the view zenith's air mass (1 / cos e for e < 70 deg: Kasten
& Young), band-averaged weighted by the band's response times the ground irradiance J cos z +
E_sky (the spectrum the ground reflects). A beam transmittance: light scattered into the view
direction on the way up is in the path radiance instead.

**Path radiance: dark object subtraction** (Chavez 1988, Remote Sens. Environ. 24: 459; Chavez
1996, Photogramm. Eng. Remote Sens. 62: 1025, the COST form with the modelled irradiance): per
band, the radiance of the darkest objects L_dark is taken as a dark surface of reflectance
DARK_OBJECT_REFLECTANCE (1 %) seen through the atmosphere plus the path radiance:

    L_path = L_dark - 0.01 T (J cos z + E_sky) / pi,

L_dark = the value with a fraction DARK_OBJECT_FRACTION (1e-4) of the band's valid pixels at or
below it (a low-tail order statistic, so that a few dead or shadowed pixels do not set it). Where
the modelled 1 % radiance exceeds L_dark (an image darker than the atmosphere model admits) the path
radiance is 0 and the record says so.

**Values given per band override the model** (`bands: {NAME: {direct_w_m2_um, sky_w_m2_um,
transmittance, path_radiance_w_m2_sr_um}}`), each recorded as "given". Physically impossible
values are refused (SSMCInputError naming the field): J <= 0 or > 1e5 W m^-2 um^-1, sky or path
radiance < 0, T outside (0, 1], precipitable water outside [0, 10] cm, ozone outside [0, 1]
atm-cm, aerosol optical depth at 500 nm outside [0, 5], Angstrom alpha outside [-1, 4], ground
albedo outside [0, 1], pressure outside [1e4, 1.1e5] Pa.

Defaults (`DEFAULTS`): the conditions of ASTM G173 / the US 1976 standard atmosphere (water vapour
1.42 cm, ozone 0.3438 atm-cm, rural aerosol tau500 = 0.084, alpha = 1.14, ground albedo 0.2);
a user who knows the day's atmosphere gives its values.
"""
from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np

from ...errors import SSMCInputError
from ..files.paths import DATA_DIR

SPECTRL2_FILE = DATA_DIR / "spectrl2_bird1986.csv"
#: surface reflectance of the dark object (Chavez 1996 COST: 1 %)
DARK_OBJECT_REFLECTANCE = 0.01
#: fraction of a band's valid pixels at or below the dark-object radiance
DARK_OBJECT_FRACTION = 1.0e-4
#: the largest irradiance / radiance accepted (core.classification.classify_inputs.MAX_IRRADIANCE), W m^-2 um^-1
MAX_IRRADIANCE = 1.0e5

#: SPECTRL2's inputs and the dark-object switch, with their defaults (module doc)
DEFAULTS = {"model": "spectrl2", "precipitable_water_cm": 1.42, "ozone_atm_cm": 0.3438,
            "aod500": 0.084, "angstrom_alpha": 1.14, "ground_albedo": 0.2, "pressure_pa": None,
            "scattering_albedo_400nm": 0.945, "aerosol_asymmetry": 0.65, "path_radiance": "dark_object",
            "bands": None}
#: (lo, hi, unit) of each numeric key (closed intervals)
RANGES = {"precipitable_water_cm": (0.0, 10.0, "cm"), "ozone_atm_cm": (0.0, 1.0, "atm-cm"),
          "aod500": (0.0, 5.0, ""), "angstrom_alpha": (-1.0, 4.0, ""), "ground_albedo": (0.0, 1.0, ""),
          "pressure_pa": (1.0e4, 1.1e5, "Pa"), "scattering_albedo_400nm": (0.0, 1.0, ""),
          "aerosol_asymmetry": (0.0, 0.99, "")}
PATH_RADIANCE_MODES = ("dark_object", "none")
BAND_KEYS = ("direct_w_m2_um", "sky_w_m2_um", "transmittance", "path_radiance_w_m2_sr_um")


@functools.lru_cache(maxsize=1)
def load_spectrl2():
    """(wl_um, extraterrestrial W m^-2 um^-1 at 1 AU, water vapour, ozone, mixed-gas absorption) of
    ssmc_addon/data/spectrl2_bird1986.csv, float arrays of 122."""
    from ..physics.illumination import read_spectrum_table
    a = read_spectrum_table(SPECTRL2_FILE)
    for col in range(a.shape[1]):
        a[:, col].setflags(write=False)
    return a[:, 0], a[:, 1], a[:, 2], a[:, 3], a[:, 4]


def kasten_young_airmass(zenith_deg) -> float:
    """Relative optical air mass (Kasten & Young 1989, Appl. Opt. 28: 4735) at a zenith angle (deg)."""
    z = float(zenith_deg)
    return 1.0 / (math.cos(math.radians(z)) + 0.50572 * (96.07995 - z) ** -1.6364)


def spencer_distance_factor(dayofyear) -> float:
    """(r0 / r)^2, the Earth-Sun distance factor of Spencer (1971) for a day of year (SPECTRL2 Eq. 2-2/2-3)."""
    b = 2.0 * math.pi * (float(dayofyear) - 1.0) / 365.0
    return (1.00011 + 0.034221 * math.cos(b) + 0.00128 * math.sin(b) + 0.000719 * math.cos(2 * b)
            + 0.000077 * math.sin(2 * b))


def pressure_at_elevation(elevation_m) -> float:
    """Surface pressure (Pa) of the ICAO standard atmosphere at an elevation (m)."""
    return 101325.0 * (1.0 - 2.25577e-5 * float(elevation_m)) ** 5.25588


def _transmittances(wl_um, aw, ao, au, *, zenith_deg, airmass, pressure_pa, pw, ozone, tau, omega):
    """SPECTRL2's beam transmittances at relative air mass `airmass` (Eq. 2-4 .. 2-11, 3-9, 3-10)."""
    m_p = airmass * pressure_pa / 101300.0                                   # pressure-corrected
    Tr = np.exp(-m_p / (wl_um ** 4 * (115.6406 - 1.3366 / wl_um ** 2)))      # Eq. 2-4
    Ta = np.exp(-tau * airmass)                                              # Eq. 2-6
    aWM = aw * pw * airmass
    Tw = np.exp(-0.2385 * aWM / (1.0 + 20.07 * aWM) ** 0.45)                 # Eq. 2-8
    h0 = 22.0 / 6370.0
    mo = (1.0 + h0) / math.sqrt(math.cos(math.radians(zenith_deg)) ** 2 + 2.0 * h0)   # Eq. 2-10
    To = np.exp(-ao * ozone * mo)                                            # Eq. 2-9
    aM = au * m_p
    Tu = np.exp(-1.41 * aM / (1.0 + 118.3 * aM) ** 0.45)                     # Eq. 2-11
    Tas = np.exp(-omega * tau * airmass)                                     # Eq. 3-9
    Taa = np.exp(-(1.0 - omega) * tau * airmass)                             # Eq. 3-10
    return Tr, Ta, Tw, To, Tu, Tas, Taa


@dataclass(frozen=True)
class ClearSky:
    """SPECTRL2 spectra (122 wavelengths, um): direct normal and diffuse horizontal irradiance at the
    ground and the extraterrestrial irradiance at the scene's Earth-Sun distance, W m^-2 um^-1."""
    wavelength_um: np.ndarray
    direct_normal: np.ndarray
    diffuse_horizontal: np.ndarray
    extraterrestrial: np.ndarray
    zenith_deg: float
    inputs: dict


def spectrl2(zenith_deg, *, pressure_pa=101325.0, precipitable_water_cm=1.42, ozone_atm_cm=0.3438,
             aod500=0.084, angstrom_alpha=1.14, ground_albedo=0.2, dayofyear=None, distance_factor=None,
             relative_airmass=None, scattering_albedo_400nm=0.945, wavelength_variation_factor=0.095,
             aerosol_asymmetry=0.65) -> ClearSky:
    """SPECTRL2 (module doc) for a sun at `zenith_deg` (< 90 deg). distance_factor (r0/r)^2, or
    dayofyear for Spencer's; relative_airmass default Kasten & Young at the zenith."""
    z = float(zenith_deg)
    if not 0.0 <= z < 90.0:
        raise SSMCInputError(f"sun zenith {z} deg: the sun must be above the horizon", field="sun_zenith_deg")
    if distance_factor is None:
        if dayofyear is None:
            raise SSMCInputError("needs the Earth-Sun distance or the day of year", field="dayofyear")
        distance_factor = spencer_distance_factor(dayofyear)
    am = kasten_young_airmass(z) if relative_airmass is None else float(relative_airmass)
    wl, et, aw, ao, au = load_spectrl2()
    wl_nm = wl * 1000.0
    tau = aod500 * (wl_nm / 500.0) ** (-angstrom_alpha)                      # Eq. 2-7
    omega = scattering_albedo_400nm * np.exp(-wavelength_variation_factor * np.log(wl_nm / 400.0) ** 2)  # Eq. 3-16
    kw = dict(pressure_pa=pressure_pa, pw=precipitable_water_cm, ozone=ozone_atm_cm, tau=tau, omega=omega)
    Tr, Ta, Tw, To, Tu, Tas, Taa = _transmittances(wl, aw, ao, au, zenith_deg=z, airmass=am, **kw)
    H0 = et * distance_factor
    Id = H0 * Tr * Ta * Tw * To * Tu                                         # Eq. 2-1
    cz = math.cos(math.radians(z))
    Cs = np.where(wl_nm <= 450.0, ((wl_nm + 550.0) / 1000.0) ** 1.8, 1.0)   # Eq. 3-17
    alg = math.log(1.0 - aerosol_asymmetry)                                  # Eq. 3-14
    bfs = alg * (0.0783 + alg * (-0.3824 - alg * 0.5874))                    # Eq. 3-13
    afs = alg * (1.459 + alg * (0.1595 + alg * 0.4129))                      # Eq. 3-12
    Fs = 1.0 - 0.5 * math.exp((afs + bfs * cz) * cz)                         # Eq. 3-11
    Fsp = 1.0 - 0.5 * math.exp((afs + bfs / 1.8) / 1.8)                      # Eq. 3-15
    Trp, _Tap, Twp, _Top, Tup, Tasp, Taap = _transmittances(wl, aw, ao, au, zenith_deg=z, airmass=1.8, **kw)
    rs = Tup * Twp * Taap * (0.5 * (1.0 - Trp) + (1.0 - Fsp) * Trp * (1.0 - Tasp))   # Eq. 3-8
    common = H0 * cz * To * Tu * Tw * Taa
    Ir = common * (1.0 - Tr ** 0.95) * 0.5                                   # Eq. 3-5
    Ia = common * Tr ** 1.5 * (1.0 - Tas) * Fs                               # Eq. 3-6
    Ig = (Id * cz + Ir + Ia) * rs * ground_albedo / (1.0 - rs * ground_albedo)   # Eq. 3-7
    Is = (Ir + Ia + Ig) * Cs                                                 # Eq. 3-1
    inputs = {"zenith_deg": z, "relative_airmass": am, "pressure_pa": float(pressure_pa),
              "precipitable_water_cm": float(precipitable_water_cm), "ozone_atm_cm": float(ozone_atm_cm),
              "aod500": float(aod500), "angstrom_alpha": float(angstrom_alpha),
              "ground_albedo": float(ground_albedo), "earth_sun_distance_factor": float(distance_factor),
              "scattering_albedo_400nm": float(scattering_albedo_400nm),
              "aerosol_asymmetry": float(aerosol_asymmetry)}
    return ClearSky(wl, Id, Is, H0, z, inputs)


def beam_transmittance(zenith_deg, *, pressure_pa=101325.0, precipitable_water_cm=1.42, ozone_atm_cm=0.3438,
                       aod500=0.084, angstrom_alpha=1.14, scattering_albedo_400nm=0.945,
                       wavelength_variation_factor=0.095, **_ignored):
    """(wl_um, T) the beam transmittance Tr Ta Tw To Tu along a path of zenith angle `zenith_deg`
    (the view path: from the ground up to the sensor), SPECTRL2's functions (module doc)."""
    z = float(zenith_deg)
    if not 0.0 <= z < 90.0:
        raise SSMCInputError(f"view zenith {z} deg must be in [0, 90)", field="view_zenith_deg")
    wl, _et, aw, ao, au = load_spectrl2()
    wl_nm = wl * 1000.0
    tau = aod500 * (wl_nm / 500.0) ** (-angstrom_alpha)
    omega = scattering_albedo_400nm * np.exp(-wavelength_variation_factor * np.log(wl_nm / 400.0) ** 2)
    Tr, Ta, Tw, To, Tu, _Tas, _Taa = _transmittances(
        wl, aw, ao, au, zenith_deg=z, airmass=kasten_young_airmass(z), pressure_pa=pressure_pa,
        pw=precipitable_water_cm, ozone=ozone_atm_cm, tau=tau, omega=omega)
    return wl, Tr * Ta * Tw * To * Tu


# --- configuration ----------------------------------------------------------------------------------

def check_config(cfg, band_names, *, file=None, where="atmosphere") -> dict:
    """The atmosphere configuration (a dict, e.g. parsed from JSON; None = DEFAULTS) checked key by
    key (unknown keys refused, ranges of RANGES, per-band values physically possible) and with its
    defaults filled. Errors name `file` and the field `atmosphere.<key>` /
    `atmosphere.bands.<NAME>.<key>`."""
    from ..classification import classify_inputs as V
    c = dict(DEFAULTS)
    if cfg is None:
        return c
    V.obj(cfg, file=file, field=where, keys=tuple(DEFAULTS))
    for k, v in cfg.items():
        f = f"{where}.{k}"
        if k == "model":
            c[k] = V.string(v, file=file, field=f, choices=("spectrl2",))
        elif k == "path_radiance":
            c[k] = V.string(v, file=file, field=f, choices=PATH_RADIANCE_MODES)
        elif k == "bands":
            if v is None:
                continue
            V.obj(v, file=file, field=f)
            out = {}
            for name, b in v.items():
                if name not in band_names:
                    raise SSMCInputError(f"unknown band {name!r}; the image's bands are {list(band_names)}",
                                         file=file, field=f"{f}.{name}")
                V.obj(b, file=file, field=f"{f}.{name}", keys=BAND_KEYS)
                out[name] = {key: check_band_value(key, x, file=file, field=f"{f}.{name}.{key}")
                             for key, x in b.items()}
            c[k] = out
        elif k == "pressure_pa" and v is None:
            c[k] = None
        else:
            lo, hi, unit = RANGES[k]
            c[k] = V.number(v, V.Num(lo, hi, unit=unit), file=file, field=f)
    return c


def check_band_value(key, v, *, file=None, field=None) -> float:
    """One per-band atmosphere value, refused where physically impossible (module doc)."""
    from ..classification import classify_inputs as V
    spec = {"direct_w_m2_um": V.Num(0.0, MAX_IRRADIANCE, lo_open=True, unit="W m^-2 um^-1"),
            "sky_w_m2_um": V.Num(0.0, MAX_IRRADIANCE, unit="W m^-2 um^-1"),
            "transmittance": V.Num(0.0, 1.0, lo_open=True),
            "path_radiance_w_m2_sr_um": V.Num(0.0, MAX_IRRADIANCE, unit="W m^-2 sr^-1 um^-1")}[key]
    return V.number(v, spec, file=file, field=field or key)


# --- per band ---------------------------------------------------------------------------------------

def dark_object_radiance(values, fraction=DARK_OBJECT_FRACTION) -> float:
    """The dark-object radiance of one band: the k-th smallest finite value, k = max(1, ceil(fraction
    n)) of its n finite values (module doc)."""
    v = np.asarray(values, np.float64).reshape(-1)
    v = v[np.isfinite(v)]
    if not v.size:
        raise SSMCInputError("no valid pixel to take a dark object from", field="path_radiance")
    k = max(1, int(math.ceil(fraction * v.size)))
    return float(np.partition(v, k - 1)[k - 1])


def dark_object_path_radiance(l_dark, direct, sky, sun_zenith_deg, transmittance,
                              reflectance=DARK_OBJECT_REFLECTANCE) -> tuple[float, float]:
    """(L_path, L_1%): Chavez's dark object subtraction with the modelled irradiance (module doc):
    L_1% = reflectance T (J cos z + E_sky) / pi, L_path = max(0, l_dark - L_1%)."""
    l1 = reflectance * transmittance * (direct * math.cos(math.radians(sun_zenith_deg)) + sky) / math.pi
    return max(0.0, float(l_dark) - l1), l1


def band_atmosphere(bands, cfg, *, sun_zenith_deg, view_zenith_deg=0.0, distance_factor=None,
                    dayofyear=None, elevation_m=0.0, radiance=None, file=None) -> dict:
    """Per-band J, E_sky, T, L_path for a core.physics.spectral.BandSet under the checked configuration
    `cfg` (check_config), the sun zenith (deg, flat ground), the view zenith (deg), the Earth-Sun
    distance factor (r0/r)^2 (or the day of year) and the scene's mean elevation (m, for the
    pressure). radiance: {band name: valid at-sensor radiance values} for the dark object (needed
    when cfg path_radiance is "dark_object" and the band has no given path radiance).

    Returns {"direct_w_m2_um": [...], "sky_w_m2_um": [...], "transmittance": [...],
    "path_radiance_w_m2_sr_um": [...], "source": {key: [per band "spectrl2" | "given" |
    "dark_object" | ...]}, "dark_object": {band: {l_dark, l_1pct, fraction}}, "model": the SPECTRL2
    inputs, "notes": [...]} (JSON-able, the record the outputs carry)."""
    from ..physics.illumination import band_irradiance
    from ..physics.spectral import resample
    given = cfg.get("bands") or {}
    pressure = cfg["pressure_pa"] if cfg["pressure_pa"] is not None else pressure_at_elevation(elevation_m)
    sky = spectrl2(sun_zenith_deg, pressure_pa=pressure, precipitable_water_cm=cfg["precipitable_water_cm"],
                   ozone_atm_cm=cfg["ozone_atm_cm"], aod500=cfg["aod500"], angstrom_alpha=cfg["angstrom_alpha"],
                   ground_albedo=cfg["ground_albedo"], dayofyear=dayofyear, distance_factor=distance_factor,
                   scattering_albedo_400nm=cfg["scattering_albedo_400nm"], aerosol_asymmetry=cfg["aerosol_asymmetry"])
    wl = sky.wavelength_um
    wlv, tv = beam_transmittance(view_zenith_deg, pressure_pa=pressure, precipitable_water_cm=cfg["precipitable_water_cm"],
                                 ozone_atm_cm=cfg["ozone_atm_cm"], aod500=cfg["aod500"],
                                 angstrom_alpha=cfg["angstrom_alpha"],
                                 scattering_albedo_400nm=cfg["scattering_albedo_400nm"])
    cz = math.cos(math.radians(sun_zenith_deg))
    ground = sky.direct_normal * cz + sky.diffuse_horizontal          # what the ground reflects
    out = {k: [] for k in BAND_KEYS}
    src = {k: [] for k in BAND_KEYS}
    dark, notes = {}, []
    for b in bands:
        g = given.get(b.name, {})
        try:
            J, E = band_irradiance(wl, sky.direct_normal, sky.diffuse_horizontal, b)   # the one band average
            T = float(resample(wl, tv, [b], weight=(wl, np.maximum(ground, 1e-30)))[0])
        except SSMCInputError as exc:
            raise SSMCInputError(f"band {b.name}: SPECTRL2 covers {wl[0]:g}-{wl[-1]:g} um: {exc.message}",
                                 file=file, field=f"bands.{b.name}") from None
        for key, val, how in (("direct_w_m2_um", J, "spectrl2"), ("sky_w_m2_um", E, "spectrl2"),
                              ("transmittance", T, "spectrl2 beam transmittance along the view path")):
            if key in g:
                val, how = g[key], "given"
            out[key].append(float(val))
            src[key].append(how)
        if "path_radiance_w_m2_sr_um" in g:
            lp, how = g["path_radiance_w_m2_sr_um"], "given"
        elif cfg["path_radiance"] == "none":
            lp, how = 0.0, "none (path_radiance = 'none')"
        else:
            vals = None if radiance is None else radiance.get(b.name)
            if vals is None:
                raise SSMCInputError(f"band {b.name}: the dark-object path radiance needs the band's radiance",
                                     file=file, field="atmosphere.path_radiance")
            ld = dark_object_radiance(vals)
            lp, l1 = dark_object_path_radiance(ld, out["direct_w_m2_um"][-1], out["sky_w_m2_um"][-1],
                                               sun_zenith_deg, out["transmittance"][-1])
            how = "dark_object"
            dark[b.name] = {"l_dark_w_m2_sr_um": ld, "l_1pct_w_m2_sr_um": l1, "fraction": DARK_OBJECT_FRACTION,
                            "reflectance": DARK_OBJECT_REFLECTANCE}
            if ld < l1:
                notes.append(f"band {b.name}: the dark object ({ld:.4g} W m^-2 sr^-1 um^-1) is darker than a 1 % "
                             f"reflector under the modelled atmosphere ({l1:.4g}): path radiance set to 0")
        out["path_radiance_w_m2_sr_um"].append(float(lp))
        src["path_radiance_w_m2_sr_um"].append(how)
    return {**out, "source": src, "dark_object": dark, "notes": notes,
            "units": {"direct_w_m2_um": "W m^-2 um^-1 (normal to the sun, at the ground)",
                      "sky_w_m2_um": "W m^-2 um^-1 (horizontal plane, at the ground)",
                      "transmittance": "1 (beam, ground to sensor)",
                      "path_radiance_w_m2_sr_um": "W m^-2 sr^-1 um^-1"},
            "model": {"name": "SPECTRL2 (Bird & Riordan 1986)", **sky.inputs,
                      "view_zenith_deg": float(view_zenith_deg),
                      "pressure_from": "given" if cfg["pressure_pa"] is not None else
                      f"ICAO standard atmosphere at the mean elevation {float(elevation_m):.1f} m",
                      "path_radiance": cfg["path_radiance"]}}
