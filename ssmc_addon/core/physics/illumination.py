"""Per-band illumination from the ASTM G173-03 reference spectra (notes §7), bpy-free.

Quantities, all band-averaged spectral irradiance in W m^-2 um^-1 (response-weighted mean over
each band, `core.physics.spectral.resample`):
- `direct`: J of the paper's Eq. 2, irradiance on a plane FACING the sun = ASTM G173 "direct +
  circumsolar" (normal incidence, AM1.5, sun zenith 48.19 deg).
- `sky`: diffuse sky irradiance on a HORIZONTAL plane. G173 gives only the global irradiance on a
  plane tilted beta = 37 deg towards the sun; with an isotropic sky and the standard's ground albedo
  taken as rho = 0.3 (SMARTS used a light-soil spectral albedo; 0.3 is its broadband value), the
  tilted-plane diffuse is D_t = G_t - DNI cos(theta_i) with theta_i = 48.19 - 37 = 11.19 deg, and
  D_t = D_h (1 + cos beta)/2 + rho (DNI cos z + D_h)(1 - cos beta)/2, solved for D_h below.
  This is an approximation (isotropic sky, grey albedo); it is recorded as such in the metadata.
- The spectra are fixed AM1.5 spectra: they do not change with the scene's sun elevation (the scene
  may scale them or give its own per-band values, scene keys illumination.*).
- Bands beyond the table (G173 ends at 4.0 um, e.g. a thermal band) get 0 solar irradiance, noted
  in the result; reflected sunlight there is < 1% of the thermal emission of a 300 K surface.

Data: ssmc_addon/data/astm_g173.csv, extracted reproducibly by tools/extract_astm_g173.py from
pvlib's data/ASTMG173.csv (BSD-3-Clause); the file's header records source, hash and licence.
"""
from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np

from ...errors import SSMCInputError
from ..files.paths import DATA_DIR

G173_FILE = DATA_DIR / "astm_g173.csv"
G173_SUN_ZENITH_DEG = 48.19     # ASTM G173 geometry (AM1.5)
G173_TILT_DEG = 37.0
G173_GROUND_ALBEDO = 0.3        # broadband value assumed for the diffuse inversion (see docstring)


@dataclass(frozen=True)
class BandIllumination:
    """Per-band irradiance (W m^-2 um^-1): `direct` facing the sun, `sky` on a horizontal plane."""
    direct: np.ndarray
    sky: np.ndarray
    source: str
    notes: tuple = ()

    def to_dict(self) -> dict:
        return {"direct_w_m2_um": [float(x) for x in self.direct],
                "sky_w_m2_um": [float(x) for x in self.sky],
                "unit": "W m^-2 um^-1", "direct_plane": "normal to the sun",
                "sky_plane": "horizontal", "source": self.source, "notes": list(self.notes)}


def read_spectrum_table(path) -> np.ndarray:
    """The numbers of one of the package's own spectrum tables (ssmc_addon/data/astm_g173.csv and
    spectrl2_bird1986.csv, written by tools/extract_astm_g173.py and tools/extract_spectrl2.py) as a
    float array (rows, columns), in the units its header states: lines starting with '#' (the
    provenance), the column names (the line starting 'wavelength_um') and blank lines skipped, every
    other line comma-separated numbers. Used by `load_g173` and core.sensing.atmosphere.load_spectrl2."""
    rows = []
    with open(path, encoding="utf-8") as fh:
        for line in fh:
            if line.startswith("#") or line.startswith("wavelength_um") or not line.strip():
                continue
            rows.append([float(x) for x in line.split(",")])
    return np.asarray(rows, dtype=float)


@functools.lru_cache(maxsize=1)
def load_g173():
    """(wl_um, extraterrestrial, global_tilt, direct_circumsolar, diffuse_horizontal) as float arrays,
    irradiances in W m^-2 um^-1."""
    a = read_spectrum_table(G173_FILE)
    wl, et, gt, dn = a[:, 0], a[:, 1], a[:, 2], a[:, 3]
    return wl, et, gt, dn, diffuse_horizontal(gt, dn)


def diffuse_horizontal(global_tilt, direct_normal):
    """Horizontal diffuse sky irradiance from G173's tilted global and direct normal (isotropic sky,
    grey ground albedo; see module docstring)."""
    z = math.radians(G173_SUN_ZENITH_DEG)
    b = math.radians(G173_TILT_DEG)
    aoi = math.radians(G173_SUN_ZENITH_DEG - G173_TILT_DEG)
    d_tilt = global_tilt - direct_normal * math.cos(aoi)
    a_sky = (1 + math.cos(b)) / 2
    a_gnd = G173_GROUND_ALBEDO * (1 - math.cos(b)) / 2
    d_h = (d_tilt - a_gnd * direct_normal * math.cos(z)) / (a_sky + a_gnd)
    return np.clip(d_h, 0.0, None)


def band_irradiance(wl_um, direct_normal, diffuse_horizontal, band) -> tuple[float, float]:
    """(J, E_sky) of one band, W m^-2 um^-1: a direct-normal and a horizontal-diffuse spectral
    irradiance (W m^-2 um^-1 at wl_um, um) averaged over the band's response, both in one
    `core.physics.spectral.resample` (trapezoid rule on the union of the response's grid and the
    table's wavelengths, the table linearly interpolated; each spectrum bit for bit its own
    resample). The one band average of the illumination: ASTM G173 here (`band_illumination`),
    SPECTRL2 in `core.sensing.atmosphere.band_atmosphere`. Raises resample's SSMCInputError."""
    from .spectral import resample
    j, e = resample(wl_um, np.stack([np.asarray(direct_normal, float), np.asarray(diffuse_horizontal, float)]),
                    [band])[:, 0]
    return float(j), float(e)


def band_illumination(bands) -> BandIllumination:
    """ASTM G173 direct-normal and horizontal diffuse irradiance averaged over each band
    (`band_irradiance`)."""
    wl, _et, _gt, dn, dh = load_g173()
    direct, sky, notes = [], [], []
    for b in bands:
        if b.center_um > wl[-1]:
            direct.append(0.0)
            sky.append(0.0)
            notes.append(f"band {b.name} ({b.center_um} um) is beyond ASTM G173 ({wl[-1]} um): "
                         f"solar irradiance set to 0")
            continue
        try:
            j, e = band_irradiance(wl, dn, dh, b)
            direct.append(j)
            sky.append(e)
        except SSMCInputError as exc:
            raise SSMCInputError(f"band {b.name}: ASTM G173 covers {wl[0]}-{wl[-1]} um: {exc.message}",
                                 entry="[sensor]", field="bands") from exc
    return BandIllumination(np.asarray(direct), np.asarray(sky),
                            source="ASTM G173-03 (pvlib data/ASTMG173.csv): direct+circumsolar normal; "
                                   "diffuse horizontal by isotropic-sky inversion of global tilt",
                            notes=tuple(notes))


def scene_illumination(scene, bands) -> BandIllumination:
    """The scene's per-band illumination: G173 (or its table), per-band overrides, then the scales."""
    il = scene["illumination"]
    nb = len(bands)
    if il["source"] == "astm_g173":
        base = band_illumination(bands)
        direct, sky, source, notes = base.direct.copy(), base.sky.copy(), base.source, list(base.notes)
    else:
        direct, sky, source, notes = np.zeros(nb), np.zeros(nb), "scene table", []
    if il["direct_w_m2_um"] is not None:
        direct = np.asarray(il["direct_w_m2_um"], dtype=float)
        source += "; direct from scene illumination.direct_w_m2_um"
    if il["sky_w_m2_um"] is not None:
        sky = np.asarray(il["sky_w_m2_um"], dtype=float)
        source += "; sky from scene illumination.sky_w_m2_um"
    direct = direct * il["direct_scale"]
    sky = sky * il["sky_scale"]
    return BandIllumination(direct, sky, source=source, notes=tuple(notes))
