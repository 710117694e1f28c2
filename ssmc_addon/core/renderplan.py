"""The render plan, bpy-free: what a band render does, decided before Blender is touched.

Moved from blender/render.py (issue #13 item 4; the Blender layer executes the plan and only
produces buffers): the job (`BandJob`: bands, per-band direct and sky irradiance, sun, entries,
shader settings; `job_for` builds it from a resolved scene), the result container (`BandRender`),
the per-pass band grouping (`pass_groups`, `pass_inputs`), the prepared inputs (`Prepared`) and the
provenance blocks of the metadata (`library_provenance`, `library_version`, `scene_block`).
The render method and its reason are `core.deferred.choose_method`. blender/render.py re-exports
every name here, so `from ssmc_addon.blender.render import BandJob` keeps working.
"""
from __future__ import annotations

import math
import os
from dataclasses import dataclass, field

import numpy as np

from .shaderparams import ShaderSettings

RADIANCE_UNIT = "W m^-2 sr^-1 um^-1"


@dataclass
class BandJob:
    """What to render: bands (core.spectral.BandSet), per-band direct J and sky irradiance
    (W m^-2 um^-1), the unit vector to the sun, library entries by code, shader settings
    (`core.shaderparams.ShaderSettings`; a mapping of its fields is converted, and so validated,
    once here)."""
    bands: object
    direct: np.ndarray
    sky: np.ndarray
    to_sun: np.ndarray
    entries: dict
    settings: ShaderSettings = field(default_factory=ShaderSettings)
    temperature_k: float | None = None
    params: dict = field(default_factory=dict)   # code -> HapkeParams over all bands (validated)
    sun_name: str = "SSMC Sun"                   # the Sun lamp object that carries J per pass
    built: dict = field(default_factory=dict)    # code -> terms of the tree built in this job

    def __post_init__(self):
        self.settings = ShaderSettings.from_any(self.settings)


@dataclass
class BandRender:
    """Render result: `radiance` (ny, nx, nb) float64 ground-leaving radiance (W m^-2 sr^-1 um^-1),
    `alpha` (ny, nx) coverage, `normal`/`position` (ny, nx, 3) world space, `code` (ny, nx) float
    (NaN off-terrain), per-pass timing."""
    radiance: np.ndarray
    alpha: np.ndarray
    normal: np.ndarray
    position: np.ndarray
    code: np.ndarray
    pass_seconds: list
    passes: list
    method: dict = field(default_factory=dict)   # method, method_reason (, supersample): render.json
    layers: dict = field(default_factory=dict)   # extra per-pixel layers (core.outputs.OPTIONAL_CHANNELS)


def pass_groups(nb: int) -> list[list[int]]:
    """Band indices per pass: [[0,1,2],[3,4,5],...]; ceil(nb/3) passes."""
    return [list(range(k, min(k + 3, nb))) for k in range(0, nb, 3)]


def _bandset3(bands, idx):
    """A 3-band BandSet for one pass (the last band repeated under a suffixed name to fill RGB)."""
    from .spectral import Band, BandSet
    sel = [bands[i] for i in idx]
    while len(sel) < 3:
        b = sel[-1]
        sel.append(Band(f"{b.name}~pad{len(sel)}", b.center_um, b.fwhm_um, srf=b.srf))
    return BandSet(sel)


def _pad3(a, idx):
    v = [float(a[i]) for i in idx]
    while len(v) < 3:
        v.append(v[-1])
    return v


def pass_inputs(job: BandJob, idx):
    """(bands3 BandSet, dict of per-channel band inputs) for the pass holding band indices `idx`."""
    b3 = _bandset3(job.bands, idx)
    inputs = {"direct_w_m2_um": _pad3(job.direct, idx), "sky_w_m2_um": _pad3(job.sky, idx),
              "wavelength_um": [float(b.center_um) for b in b3], "temperature_k": job.temperature_k,
              "bands": b3}
    return b3, inputs


@dataclass
class Prepared:
    """Everything loaded and validated before Blender is touched."""
    scene: object
    bands: object
    illumination: object
    library: object
    entries: dict
    params: dict
    dem: object
    classmap: object
    codes: list
    to_sun: np.ndarray
    to_view: np.ndarray
    gsd_m: float | None
    # a tile of a tiled job (core.scaleout): the camera frames these (lo, hi) world bounds (m)
    # instead of the terrain's, and the sky-view horizon search uses the whole job's distance (m)
    camera_bounds: tuple | None = None
    sky_max_distance_m: float | None = None
    # a tile: (row, column) of its rendered image's first pixel in the whole image (the noise's
    # global pixel coordinates, core.noise.apply) and the (row0, col0, height, width) of the
    # rendered image kept after the noise (the rest is the PSF's halo)
    noise_origin: tuple = (0, 0)
    crop: tuple | None = None


def _flat_dem(size_m: float):
    from .dem import DEM
    h = size_m / 2.0
    x = np.array([[-h, h]])
    y = np.array([[h], [-h]])
    return DEM(elevation_m=np.zeros((2, 2)), x_m=x, y_m=y, crs="LOCAL", origin=(0.0, 0.0),
               pixel_size_m=(size_m, size_m),
               georef={"local_crs": "LOCAL", "note": "flat calibration plane"}, source=None)


def _dem_bounds(dem):
    x, y = dem.xy()
    z = dem.elevation_m
    ok = np.isfinite(z)
    lo = np.array([x[ok].min(), y[ok].min(), float(np.nanmin(z))])
    hi = np.array([x[ok].max(), y[ok].max(), float(np.nanmax(z))])
    return lo, hi


def library_provenance(entries: dict) -> dict:
    """Per used entry: name, class, layer, file and the file's SHA-256 (the entry's version)."""
    import hashlib
    out = {}
    for code, e in entries.items():
        sha = None
        if e.source_file is not None and os.path.isfile(e.source_file):
            with open(e.source_file, "rb") as fh:
                sha = hashlib.sha256(fh.read()).hexdigest()
        out[str(code)] = {"name": e.name, "class": e.klass, "layer": e.layer,
                          "source_file": None if e.source_file is None else str(e.source_file), "sha256": sha}
    return out


def library_version(provenance: dict) -> str:
    """One SHA-256 over the used entries' (code, file SHA-256): changes when any used entry changes."""
    import hashlib
    h = hashlib.sha256()
    for code in sorted(provenance, key=int):
        h.update(f"{code}:{provenance[code]['sha256']};".encode())
    return h.hexdigest()


def scene_block(sc) -> dict:
    """The metadata's "scene" block for a validated core.scene.Scene. `dem`: the DEM file's path and
    sha256 as the scene read it (None: the flat plane); the render adds its georeference
    (core.classify_inputs.dem_record), and classify compares both with the DEM it finds."""
    dem = sc["terrain"]["dem"]
    return {"name": sc["name"], "description": sc["description"], "file": str(sc.path),
            "hash": sc.hash, "resolved": _jsonable(sc.to_dict()),
            "dem": None if dem is None else {"file": str(dem), "sha256": sc.file_hashes.get("terrain.dem")}}


def _jsonable(d):
    if isinstance(d, dict):
        return {k: _jsonable(v) for k, v in d.items()}
    if isinstance(d, (list, tuple)):
        return [_jsonable(v) for v in d]
    if isinstance(d, float) and not math.isfinite(d):
        return None
    return d


def job_for(cfg: dict, bands, il, entries, to_sun, params=None) -> BandJob:
    r = cfg["render"]
    return BandJob(bands=bands, direct=il.direct, sky=il.sky, to_sun=np.asarray(to_sun), entries=entries,
                   params=params or {},
                   settings=ShaderSettings(method=r["shader_method"], h_function=r["h_function"],
                                           prune_tol=r["prune_tolerance"], lut_tol=r["lut_tolerance"],
                                           sky=bool(np.any(np.asarray(il.sky) > 0)),
                                           sky_view=r.get("sky_view", "ao")),
                   temperature_k=cfg["sensor"]["temperature_k"])
