"""The scene file (TOML, schema 1): what to render, validated before anything is built or written.

`load_scene(path) -> Scene` parses (never executes) the file, fills every default, checks every
value and raises `SSMCInputError(file=path, entry=<section>, field=<key>)` naming the key on bad
input: unknown keys, wrong types, out-of-range values (every integer Blender stores as a 32-bit int
within Blender's own range), missing files, unknown presets, a sun below the horizon, output names
that are not plain, distinct file names with the right suffix, and a render estimated above the
size budget (core.files.outputs.RENDER_BUDGET) unless `[render] allow_large`. A UTF-8 byte-order mark
at the start of the file is accepted. `Scene.to_dict()` is the fully resolved scene (defaults filled, paths absolute) and
`Scene.hash` the SHA-256 of its canonical JSON plus the SHA-256 of every referenced data file
(DEM, class map, library files), so the same inputs give the same hash on any machine.

Every key, its unit and its default is in `SCHEMA` below and documented, with comments, in
`scenes/example.toml`. Conventions (docs/architecture.md): angles in degrees, azimuths clockwise
from north (+Y in Blender, +X east), wavelengths in micrometres, spectral irradiance
W m^-2 um^-1, radiance W m^-2 sr^-1 um^-1.
"""
from __future__ import annotations

import copy
import hashlib
import json
import math
from dataclasses import dataclass, field
from pathlib import Path

from ...errors import SSMCInputError
from ..physics.hfunc import H_METHODS
from ..files.textread import sha256_file as _sha256_file
from .rendermethods import DEFAULT_METHOD, DEFAULT_SKY_VIEW, SCENE_METHODS, SKY_VIEWS, choose_method

SCHEMA_VERSION = 1


@dataclass(frozen=True)
class Key:
    """One scene key: python type(s), default, unit, check; `doc` is the one-line documentation."""
    types: tuple
    default: object
    unit: str = ""
    doc: str = ""
    lo: float | None = None        # inclusive bounds for numbers (lo_open: exclusive)
    hi: float | None = None
    lo_open: bool = False
    choices: tuple | None = None
    nullable: bool = False


_NUM = (int, float)
INT32_MAX = 2**31 - 1   # Blender's int properties are C ints
#: The longest ground distance a scene can state (m): one turn of the WGS84 equator, 2 pi a
#: (a = core.terrain.georef.WGS84_A = 6378137 m); a pixel, plane or sensor height beyond it is a typo
EARTH_EQUATOR_M = 2.0 * math.pi * 6378137.0

SCHEMA: dict[str, dict[str, Key]] = {
    "": {
        "schema": Key((int,), SCHEMA_VERSION, "", "scene schema version (1)", lo=1, hi=1),
        "name": Key((str,), "scene", "", "name recorded in the metadata"),
        "description": Key((str,), "", "", "free text recorded in the metadata"),
    },
    "terrain": {
        "dem": Key((str, list), None, "path", "DEM file (GeoTIFF, .asc, .npz, 16-bit PNG), relative to the scene "
                   "file; or a folder / list of GeoTIFF tiles read as one mosaic (core.terrain.demtiles)", nullable=True),
        "roi": Key((list,), None, "DEM CRS units", "region of interest [xmin, ymin, xmax, ymax] in the DEM's "
                   "CRS: the image covers the DEM samples inside it, read by window (plus the halo); "
                   "[camera] resolution follows from it and gsd_m", nullable=True),
        "classmap": Key((str,), None, "path", "SSMC class map aligned with the DEM (optional)", nullable=True),
        "default_code": Key((int,), None, "SSMC code", "code for the whole DEM when there is no class map, "
                            "and the code of the flat plane", nullable=True, lo=0, hi=32767),
        "flat_size_m": Key(_NUM, 100.0, "m", "side of the flat calibration plane (used when dem is not set)",
                           lo=0.0, lo_open=True, hi=EARTH_EQUATOR_M),
        "target_gsd_m": Key(_NUM, None, "m", "decimate the mesh to this grid spacing; default: the camera's "
                            "ground sample distance", nullable=True, lo=0.0, lo_open=True, hi=EARTH_EQUATOR_M),
    },
    "library": {
        "paths": Key((list,), [], "paths", "extra SSMC library directories/files over the bundled library"),
        "allow_shadow": Key((bool,), False, "", "allow a user entry to shadow a bundled code"),
    },
    "sun": {
        "azimuth_deg": Key(_NUM, None, "deg", "sun azimuth, clockwise from north", nullable=True,
                           lo=-360.0, hi=360.0),
        "elevation_deg": Key(_NUM, None, "deg", "sun elevation above the horizon (0, 90]", nullable=True,
                             lo=-90.0, hi=90.0),
        "latitude_deg": Key(_NUM, None, "deg", "site latitude (with longitude_deg and time_utc instead of "
                            "azimuth/elevation)", nullable=True, lo=-90.0, hi=90.0),
        "longitude_deg": Key(_NUM, None, "deg", "site longitude, east positive", nullable=True,
                             lo=-180.0, hi=360.0),
        "time_utc": Key((str,), None, "ISO-8601 UTC", "observation time, e.g. 2024-06-21T17:00:00Z",
                        nullable=True),
        "angle_deg": Key(_NUM, 0.0, "deg", "angular diameter of the Cycles sun lamp (0 = collimated, "
                         "noise-free; the real sun is 0.53)", lo=0.0, hi=10.0),
    },
    "illumination": {
        "source": Key((str,), "astm_g173", "", "per-band irradiance: 'astm_g173' (ASTM G173 AM1.5 direct "
                      "normal and diffuse sky, integrated over each band) or 'table' (the lists below)",
                      choices=("astm_g173", "table")),
        "direct_w_m2_um": Key((list,), None, "W m^-2 um^-1", "direct irradiance J on a plane facing the sun, "
                              "one per band (source = 'table', or overrides the spectrum)", nullable=True),
        "sky_w_m2_um": Key((list,), None, "W m^-2 um^-1", "diffuse sky irradiance on a horizontal plane, "
                           "one per band", nullable=True),
        "direct_scale": Key(_NUM, 1.0, "", "multiplies the direct irradiance of every band", lo=0.0),
        "sky_scale": Key(_NUM, 1.0, "", "multiplies the sky irradiance of every band", lo=0.0),
    },
    "atmosphere": {
        "transmittance": Key((list,), None, "", "ground-to-sensor transmittance per band, in [0, 1] "
                             "(default 1: no atmosphere)", nullable=True),
        "path_radiance_w_m2_sr_um": Key((list,), None, "W m^-2 sr^-1 um^-1", "path radiance added at the "
                                        "sensor per band (default 0)", nullable=True),
    },
    "sensor": {
        "preset": Key((str,), "multispectral", "", "band set: see core.sensing.sensor.PRESETS (rgb, multispectral, "
                      "thermal); ignored when bands or srf_table is given", nullable=True),
        "bands": Key((list,), None, "", "explicit bands: [{name, center_um, fwhm_um}, ...]", nullable=True),
        "srf_table": Key((str,), None, "path", "CSV of spectral responses: wavelength_um, then one column per "
                         "band (header = band names)", nullable=True),
        "temperature_k": Key(_NUM, None, "K", "surface temperature for the thermal term (overrides the "
                             "library's; None = the library's value)", nullable=True, lo=0.0, lo_open=True),
    },
    "sensor.dn": {
        "enabled": Key((bool,), False, "", "also write digital numbers, paper Eq. 4.1-2"),
        "i_min_w_m2_sr_um": Key(_NUM, 0.0, "W m^-2 sr^-1 um^-1", "radiance giving DN 0 (I_min)", lo=0.0),
        "i_sat_w_m2_sr_um": Key((int, float, list), 200.0, "W m^-2 sr^-1 um^-1",
                                "saturation radiance (I_sat), one value or one per band", lo=0.0, lo_open=True),
        "gamma": Key(_NUM, 1.0, "", "detector response exponent (not Hapke's gamma)", lo=0.0, lo_open=True),
        "bits": Key((int,), 12, "bit", "bit depth; DN full scale = 2^bits - 1", lo=1, hi=32),
    },
    "sensor.noise": {   # core.sensing.noise (issue #16): what a real sensor adds; applied to the radiance outputs
        "enabled": Key((bool,), False, "", "add sensor noise and blur to the radiance (and DN) outputs"),
        "seed": Key((int,), 0, "", "noise seed (same seed -> identical noisy pixels)", lo=0, hi=INT32_MAX),
        "bands": Key((list,), None, "", "band names the noise applies to; default all", nullable=True),
        "model": Key((str,), "snr", "", "'snr' (shot-noise SNR at a reference radiance) or 'photon' "
                     "(aperture, IFOV, integration time, quantum efficiency)", choices=("snr", "photon")),
        "snr": Key((int, float, list), 100.0, "", "model 'snr': shot-noise-limited SNR at the reference "
                   "radiance, one value or one per band", lo=0.0, lo_open=True),
        "reference_radiance_w_m2_sr_um": Key((int, float, list), None, "W m^-2 sr^-1 um^-1", "model 'snr': "
                                             "radiance at which the SNR holds; default J/pi per band",
                                             nullable=True, lo=0.0, lo_open=True),
        "aperture_diameter_m": Key(_NUM, None, "m", "model 'photon': aperture diameter", nullable=True,
                                   lo=0.0, lo_open=True),
        "ifov_urad": Key(_NUM, None, "urad", "model 'photon': instantaneous field of view of a pixel",
                         nullable=True, lo=0.0, lo_open=True),
        "integration_time_s": Key(_NUM, None, "s", "model 'photon': integration time", nullable=True,
                                  lo=0.0, lo_open=True),
        "quantum_efficiency": Key((int, float, list), 0.8, "", "model 'photon': electrons per photon, one "
                                  "value or one per band", lo=0.0, lo_open=True),
        "read_noise_e": Key(_NUM, 0.0, "electrons", "read noise (rms)", lo=0.0),
        "quantise": Key((bool,), False, "", "round the radiance to the DN step of [sensor.dn]"),
        "mtf_nyquist": Key(_NUM, None, "", "Gaussian PSF with this MTF at Nyquist, in (0, 1]; default none",
                           nullable=True, lo=0.0, lo_open=True, hi=1.0),
    },
    "camera": {
        "projection": Key((str,), "orthographic", "", "'orthographic' or 'perspective'",
                          choices=("orthographic", "perspective")),
        "view_zenith_deg": Key(_NUM, 0.0, "deg", "view zenith angle (0 = nadir)", lo=0.0, hi=89.0),
        "view_azimuth_deg": Key(_NUM, 0.0, "deg", "azimuth of the sensor seen from the ground, clockwise "
                                "from north", lo=-360.0, hi=360.0),
        "resolution": Key((list,), [256, 256], "px", "[width, height]"),
        "gsd_m": Key(_NUM, None, "m", "ground sample distance (orthographic pixel size on the ground, "
                     "perpendicular to the view); default: fit the terrain", nullable=True, lo=0.0, lo_open=True,
                     hi=EARTH_EQUATOR_M),
        "altitude_m": Key(_NUM, None, "m", "perspective: sensor height above the terrain centre; default "
                          "from fov_deg and the terrain size", nullable=True, lo=0.0, lo_open=True,
                          hi=EARTH_EQUATOR_M),
        "fov_deg": Key(_NUM, 30.0, "deg", "perspective: horizontal field of view", lo=0.1, hi=170.0),
    },
    "render": {
        "method": Key((str,), DEFAULT_METHOD, "", "'deferred' (one Cycles render of band-independent point-sample "
                      "buffers, every band's radiance from the core; needs max_bounces 0), 'passes' "
                      "(one Cycles render per 3 bands with the SSMC shaders), 'raster' (no Blender: the orthorectified "
                      "image on the DEM's grid, core.render.raster; orthographic views) or 'auto' (raster where the "
                      "nadir camera's pixels are the DEM grid's posts, else deferred where it applies: "
                      "max_bounces 0; docs/render.md)", choices=SCENE_METHODS),
        "raster_block_px": Key((int,), 2048, "posts", "method raster: blocks of at most this many posts a side "
                               "on Dask arrays (map_overlap, the halo as overlap) when dask is installed and the "
                               "grid is larger; 0 = one numpy call (core.render.raster)", lo=0, hi=1 << 20),
        "sky_view": Key((str,), DEFAULT_SKY_VIEW, "", "what limits the sky term E_sky q(mu): 'dem' the terrain's sky-view "
                        "factor V_d from the DEM's horizons (core.terrain.skyview; noise-free) or 'ao' Cycles' ambient "
                        "occlusion (method 'passes' only)", choices=SKY_VIEWS),
        "samples": Key((int,), 4, "samples/px", "Cycles samples per pixel (the sun term is noise-free; "
                       "samples only antialias; method deferred: k x k point samples, k^2 >= samples)",
                       lo=1, hi=65536),
        "seed": Key((int,), 0, "", "Cycles seed (same seed -> identical pixels)", lo=0, hi=INT32_MAX),
        "max_bounces": Key((int,), 0, "", "Cycles light bounces between terrain facets (0 = single "
                           "scattering at the terrain scale, the paper's Eq. 2)", lo=0, hi=64),
        "threads": Key((int,), 2, "", "CPU threads", lo=1, hi=1024),
        "allow_large": Key((bool,), False, "", "render even when the estimate exceeds the size budget "
                           "(core.files.outputs.RENDER_BUDGET: pixels, peak memory, time; docs/render.md)"),
        "shader_method": Key((str,), "svm", "", "'svm' (node groups), 'osl' (script nodes) or 'lut' "
                             "(node group reading a table of the model baked per pass for the sun and an "
                             "orthographic sensor; falls back to 'svm' where it does not apply)",
                             choices=("svm", "osl", "lut")),
        "h_function": Key((str,), "exact", "", "H-function: " + ", ".join(f"'{m}'" for m in H_METHODS),
                          choices=H_METHODS),
        "band_precision": Key((str,), "float32", "", "method deferred: arithmetic of the per-band steps "
                              "(core.render.bandkernel.band_radiance precision): 'float32' (default: half the memory "
                              "traffic; relative rounding <= 2e-6, measured 2.6e-7 on the demo, the resolution "
                              "of the float32 EXR) or 'float64' (the core's own, to cross-check)",
                              choices=("float32", "float64")),
        "prune_tolerance": Key(_NUM, 1e-3, "relative", "leave a shader term out when its largest possible "
                               "radiance is <= this x J/pi in every band (J/pi: a white Lambertian facing the "
                               "sun; 0 = keep all; blender.materials)", lo=0.0, hi=1.0),
        "lut_tolerance": Key(_NUM, 1e-3, "relative", "shader_method 'lut': largest interpolation error of "
                             "the baked table against the core (measured per build); above it the material "
                             "uses the 'svm' node group", lo=1e-6, hi=1.0),
        "accuracy": Key(_NUM, None, "relative", "p99 relative error budget per band, in (0, 1]: with method "
                        "'auto' or 'deferred' the render estimates its own error on this scene and refines "
                        "mesh and samples until the estimate meets it, or exits 2 (core.render.accuracy, "
                        "blender.adaptive, docs/render.md); unset: the settings above",
                        nullable=True, lo=0.0, lo_open=True, hi=1.0),
    },
    "output": {
        "exr": Key((str,), "radiance.exr", "file name", "multi-channel float32 OpenEXR"),
        "json": Key((str,), "render.json", "file name", "metadata beside the EXR"),
        "preview": Key((str,), "preview.png", "file name", "sRGB preview PNG"),
        "preview_exposure_ev": Key(_NUM, 1.0, "EV", "preview exposure: Y = 1 is a white Lambertian "
                                   "surface facing the sun, times 2^EV", lo=-20.0, hi=20.0),
        "exr_compression": Key((str,), "piz", "", "lossless OpenEXR compression of the EXR: 'piz' (wavelet; "
                               "about 18% smaller than 'none' on radiance), 'zip', 'zips', 'rle' or 'none' "
                               "(largest file, fastest write: 224 bands of the demo ~0.1 s against ~0.6 s; "
                               "benchmarks/bench_exr_write.py). The pixels are the same",
                               choices=("piz", "zip", "zips", "rle", "none")),
        "cog_compression": Key((str,), "deflate", "", "lossless compression of the COG: 'deflate' (every "
                               "GeoTIFF reader) or 'zstd' (GDAL >= 2.3; the same size on radiance for ~1/3 of "
                               "the COG write's CPU time, docs/scaleout.md). The pixels are the same", choices=("deflate", "zstd")),
        "products": Key((list,), ["exr", "preview", "cog", "envi"], "", "the image files written beside "
                        "render.json (the STAC Item with the GIS files): 'exr' (the multi-channel EXR), "
                        "'preview' (the sRGB PNG: leaving it out skips colour-science's import), 'cog' "
                        "(the radiance / DN Cloud-Optimised GeoTIFF of an orthographic view of a DEM), "
                        "'envi' (the ENVI cubes of >= 11 bands); at least one of exr / cog / envi. A tile "
                        "of a tiled job always writes its EXR (the mosaic reads it)"),
    },
}

_SECTION_OF = {"sensor.dn": ("sensor", "dn"), "sensor.noise": ("sensor", "noise")}


@dataclass
class Scene:
    """A validated scene. `data` is the resolved dict (every key present, paths absolute)."""
    path: Path | None
    data: dict
    file_hashes: dict = field(default_factory=dict)

    def __getitem__(self, section):
        return self.data[section]

    @property
    def flat(self) -> bool:
        return self.data["terrain"]["dem"] is None

    def to_dict(self) -> dict:
        return copy.deepcopy(self.data)

    @property
    def hash(self) -> str:
        """SHA-256 over the canonical resolved scene (file paths replaced by content hashes)."""
        d = self.to_dict()
        d["terrain"]["dem"] = self.file_hashes.get("terrain.dem")
        d["terrain"]["classmap"] = self.file_hashes.get("terrain.classmap")
        d["sensor"]["srf_table"] = self.file_hashes.get("sensor.srf_table")
        d["render"].pop("allow_large", None)    # a permission, not an input: same pixels either way
        if d["terrain"].get("roi") is None:
            d["terrain"].pop("roi", None)       # no region of interest: the same hash as before the key
        if not d["sensor"].get("noise", {}).get("enabled"):
            d["sensor"].pop("noise", None)      # noise off: the same pixels and hash as before [sensor.noise]
        if d["render"].get("accuracy") is None:     # unset: the hash of scenes from before the key
            d["render"].pop("accuracy", None)
        d["output"].pop("exr_compression", None)    # lossless: the same pixels whatever the codec
        d["output"].pop("products", None)           # which files, not which pixels
        d["output"].pop("cog_compression", None)    # lossless: the same pixels whatever the codec
        if d["render"].get("band_precision") == "float32":   # the default: the hash of scenes from before the key
            d["render"].pop("band_precision", None)
        d["library"]["paths"] = [self.file_hashes.get(f"library.paths[{k}]")
                                 for k in range(len(self.data["library"]["paths"]))]
        blob = json.dumps(d, sort_keys=True, separators=(",", ":"), allow_nan=False)
        return hashlib.sha256(blob.encode("utf-8")).hexdigest()


def _err(msg, file, section, key):
    return SSMCInputError(msg, file=file, entry=f"[{section}]" if section else "top level", field=key)


def _check_value(v, spec: Key, file, section, key):
    if v is None:
        if spec.nullable:
            return None
        raise _err("must not be empty", file, section, key)
    if bool in spec.types and not isinstance(v, bool):
        raise _err(f"expected true/false, got {v!r}", file, section, key)
    if isinstance(v, bool) and bool not in spec.types:
        raise _err(f"expected {_tname(spec.types)}, got {v!r}", file, section, key)
    if not isinstance(v, spec.types):
        raise _err(f"expected {_tname(spec.types)}, got {type(v).__name__} {v!r}", file, section, key)
    if isinstance(v, float) and not math.isfinite(v):
        raise _err(f"must be finite, got {v!r}", file, section, key)
    if isinstance(v, _NUM) and not isinstance(v, bool):
        _check_range(v, spec, file, section, key)
    if isinstance(v, int) and not isinstance(v, bool) and float not in spec.types and abs(v) > INT32_MAX:
        raise _err(f"{v} is out of range: Blender stores it as a 32-bit integer (|value| <= {INT32_MAX})",
                   file, section, key)
    if spec.choices is not None and v not in spec.choices:
        raise _err(f"unknown value {v!r}; expected one of {', '.join(spec.choices)}", file, section, key)
    if float in spec.types and isinstance(v, int) and not isinstance(v, bool):
        v = float(v)
    return v


def check_override_value(section: str, key: str, v, *, file=None):
    """One [section] key's value checked (and normalised) as the scene file's own would be."""
    return _check_value(v, SCHEMA[section][key], file, section, key)


def _check_range(v, spec, file, section, key):
    unit = f" {spec.unit}" if spec.unit else ""
    if spec.lo is not None and (v < spec.lo or (spec.lo_open and v == spec.lo)):
        rel = ">" if spec.lo_open else ">="
        raise _err(f"{v}{unit} is out of range: must be {rel} {spec.lo}", file, section, key)
    if spec.hi is not None and v > spec.hi:
        raise _err(f"{v}{unit} is out of range: must be <= {spec.hi}", file, section, key)


def _tname(types):
    names = {int: "integer", float: "number", str: "string", list: "list", bool: "true/false", dict: "table"}
    return " or ".join(dict.fromkeys(names.get(t, t.__name__) for t in types))


def parse_scene_text(text: str, *, file=None) -> dict:
    """TOML text -> dict (parsed with tomllib, never executed). A leading UTF-8 byte-order mark
    (as some Windows editors write) is accepted."""
    try:
        import tomllib
    except ModuleNotFoundError:  # pragma: no cover - Python < 3.11 is not supported by either series
        raise SSMCInputError("Python 3.11+ (tomllib) is required to read scene files", file=file)
    if text.startswith("\ufeff"):
        text = text[1:]
    from ..files.textread import parse_toml
    try:
        return parse_toml(text, file=file, field=None)   # nesting too deep: SSMCInputError
    except tomllib.TOMLDecodeError as exc:
        raise SSMCInputError(f"not valid TOML: {exc}", file=file) from exc


def load_scene(path, *, overrides: dict | None = None) -> Scene:
    """Read, default-fill and validate a scene file. `overrides` ({section: {key: value}}) are
    applied on top of the file before validation (used by the CLI and tests)."""
    path = Path(path)
    if not path.exists():
        raise SSMCInputError("scene file not found", file=path)
    from ..files.textread import read_text
    text = read_text(path, field=None, what="scene file (TOML)")   # regular files of bounded size only
    raw = parse_scene_text(text, file=path)
    if overrides:
        for sec, kv in overrides.items():
            raw.setdefault(sec, {}).update(kv)
    return validate_scene(raw, file=path, base_dir=path.parent)


def validate_scene(raw: dict, *, file=None, base_dir=None) -> Scene:
    """Validate a parsed scene dict (see `load_scene`)."""
    base_dir = Path(base_dir) if base_dir is not None else Path.cwd()
    data: dict = {}
    # top-level: known sections and top-level keys only
    top_keys = set(SCHEMA[""])
    sections = {s for s in SCHEMA if s and "." not in s}
    for k in raw:
        if k not in top_keys and k not in sections:
            raise _err(f"unknown key '{k}' (known sections: {', '.join(sorted(sections))})", file, "", k)
        if k in sections and not isinstance(raw[k], dict):
            raise _err(f"'{k}' must be a table ([{k}])", file, "", k)
    for sec, keys in SCHEMA.items():
        if sec in _SECTION_OF:
            parent, child = _SECTION_OF[sec]
            src = raw.get(parent, {}).get(child, {})
            if not isinstance(src, dict):
                raise _err(f"'{child}' must be a table ([{sec}])", file, parent, child)
        else:
            src = raw if sec == "" else raw.get(sec, {})
        out = {}
        for k, v in src.items():
            if sec == "" and k in sections:
                continue
            if sec in ("sensor",) and k in ("dn", "noise"):
                continue
            if k not in keys:
                raise _err(f"unknown key '{k}' (known: {', '.join(sorted(keys))})", file, sec, k)
        for k, spec in keys.items():
            v = src.get(k, copy.deepcopy(spec.default))
            out[k] = _check_value(v, spec, file, sec, k)
        if sec == "":
            data.update(out)
        elif sec in _SECTION_OF:
            data[_SECTION_OF[sec][0]][_SECTION_OF[sec][1]] = out
        else:
            data[sec] = out
    hashes: dict = {}
    _check_terrain(data, file, base_dir, hashes)
    _check_library(data, file, base_dir, hashes)
    _check_sun(data, file)
    bands = _check_sensor(data, file, base_dir, hashes)
    nb = len(bands)
    _check_per_band(data, file, nb)
    _check_noise(data, file, bands)
    _check_camera(data, file)
    choose_method(data["render"], file=file)     # a deferred request with bounces: names [render] method
    _check_output_names(data, file)
    _check_budget(data, file, nb)
    data["sensor"]["resolved_bands"] = bands
    return Scene(path=Path(file) if file is not None else None, data=data, file_hashes=hashes)


def _resolve_file(rel, base_dir, file, section, key, hashes, hkey=None, *, dir_ok=False):
    """The absolute path of an input the scene names, hashed into ``hashes``: a regular file (or,
    with ``dir_ok``, a directory: a library path, whose entry files are hashed); a FIFO, device or
    socket is refused here, before anything opens it (textread.check_regular_file)."""
    from ..files.textread import check_regular_file
    p = Path(rel).expanduser()
    if not p.is_absolute():
        p = base_dir / p
    given, p = p, p.resolve()   # messages name the path as written (a link to /dev/zero says so)
    if not p.exists():
        raise _err(f"file not found: {p}", file, section, key)
    if dir_ok and p.is_dir():   # a library path: hash its entry files (the ones the library reads)
        from ..materials.library import _files_in
        h = hashlib.sha256()
        for q in _files_in(p):
            try:
                check_regular_file(q, what="library entry file")
            except SSMCInputError as exc:
                raise _err(f"{q}: {exc.message}", file, section, key) from None
            h.update(str(q.relative_to(p)).encode())
            h.update(_sha256_file(q).encode())
        hashes[hkey or f"{section}.{key}"] = h.hexdigest()
        return str(p)
    try:
        check_regular_file(given, what=f"[{section}] {key} file")
    except SSMCInputError as exc:
        raise _err(f"{given}: {exc.message}", file, section, key) from None
    hashes[hkey or f"{section}.{key}"] = _sha256_file(p)
    return str(p)


def _resolve_dem_mosaic(dem, base_dir, file, hashes):
    """A [terrain] dem folder or list of GeoTIFF tiles (core.terrain.demtiles): absolute paths (a folder
    stays a folder), fingerprinted into ``hashes`` by name, size and mtime (not content)."""
    from ..terrain.demtiles import fingerprint, tile_paths
    if isinstance(dem, list):
        out = []
        for k, q in enumerate(dem):
            if not isinstance(q, str):
                raise _err(f"expected a path string, got {q!r}", file, "terrain", f"dem[{k}]")
            p = Path(q).expanduser()
            p = (p if p.is_absolute() else base_dir / p).resolve()
            if not p.exists():
                raise _err(f"file not found: {p}", file, "terrain", f"dem[{k}]")
            out.append(str(p))
        resolved = out
    else:
        resolved = str(dem)
    try:
        paths = tile_paths(resolved, file=file)
    except SSMCInputError as exc:
        raise _err(exc.message, file, "terrain", exc.field or "dem") from None
    hashes["terrain.dem"] = fingerprint(paths)
    return resolved


def _check_roi(t, file):
    roi = t.get("roi")
    if roi is None:
        return
    if t["dem"] is None:
        raise _err("a region of interest needs a DEM (set terrain.dem)", file, "terrain", "roi")
    if (len(roi) != 4 or any(isinstance(v, bool) or not isinstance(v, (int, float)) for v in roi)
            or not all(math.isfinite(float(v)) for v in roi)):
        raise _err(f"expected [xmin, ymin, xmax, ymax], four finite numbers in the DEM's CRS, got {roi!r}",
                   file, "terrain", "roi")
    if not (roi[0] < roi[2] and roi[1] < roi[3]):
        raise _err(f"expected xmin < xmax and ymin < ymax, got {roi!r}", file, "terrain", "roi")
    t["roi"] = [float(v) for v in roi]


def _check_terrain(data, file, base_dir, hashes):
    t = data["terrain"]
    if isinstance(t["dem"], list) or (isinstance(t["dem"], str) and _is_dir_input(t["dem"], base_dir)):
        d = t["dem"]
        if isinstance(d, str):
            d = Path(d).expanduser()
            d = str((d if d.is_absolute() else base_dir / d).resolve())
        t["dem"] = _resolve_dem_mosaic(d, base_dir, file, hashes)
    elif t["dem"] is not None:
        t["dem"] = _resolve_file(t["dem"], base_dir, file, "terrain", "dem", hashes)
    _check_roi(t, file)
    if t["classmap"] is not None:
        if t["dem"] is None:
            raise _err("a class map needs a DEM (set terrain.dem)", file, "terrain", "classmap")
        t["classmap"] = _resolve_file(t["classmap"], base_dir, file, "terrain", "classmap", hashes)
    if t["dem"] is None and t["default_code"] is None:
        raise _err("a flat calibration plane needs its SSMC code (set terrain.default_code) "
                   "or give terrain.dem", file, "terrain", "default_code")
    if t["dem"] is not None and t["classmap"] is None and t["default_code"] is None:
        raise _err("without a class map the DEM needs terrain.default_code", file, "terrain", "default_code")


def _is_dir_input(rel, base_dir) -> bool:
    p = Path(rel).expanduser()
    return (p if p.is_absolute() else base_dir / p).is_dir()


def _check_library(data, file, base_dir, hashes):
    paths = data["library"]["paths"]
    out = []
    for k, p in enumerate(paths):
        if not isinstance(p, str):
            raise _err(f"expected a path string, got {p!r}", file, "library", f"paths[{k}]")
        out.append(_resolve_file(p, base_dir, file, "library", f"paths[{k}]", hashes,
                                 hkey=f"library.paths[{k}]", dir_ok=True))
    data["library"]["paths"] = out


def _check_sun(data, file):
    s = data["sun"]
    have_angles = s["azimuth_deg"] is not None or s["elevation_deg"] is not None
    have_site = any(s[k] is not None for k in ("latitude_deg", "longitude_deg", "time_utc"))
    if have_angles and have_site:
        raise _err("give either azimuth_deg + elevation_deg or latitude_deg + longitude_deg + time_utc, "
                   "not both", file, "sun", "time_utc")
    if have_site:
        for k in ("latitude_deg", "longitude_deg", "time_utc"):
            if s[k] is None:
                raise _err("needed with the other site keys", file, "sun", k)
        from ..physics.solar import sun_position
        try:
            pos = sun_position(s["latitude_deg"], s["longitude_deg"], s["time_utc"])
        except SSMCInputError as exc:
            raise _err(exc.message, file, "sun", exc.field or "time_utc") from exc
        if pos.elevation_deg <= 0.0:
            raise _err(f"the sun is below the horizon at {s['time_utc']} "
                       f"(elevation {pos.elevation_deg:.2f} deg)", file, "sun", "time_utc")
        s["resolved_azimuth_deg"] = pos.azimuth_deg
        s["resolved_elevation_deg"] = pos.elevation_deg
        s["resolved_by"] = "core.physics.solar.sun_position (Meeus ch. 25, no refraction)"
    else:
        az = 180.0 if s["azimuth_deg"] is None else s["azimuth_deg"]
        el = 45.0 if s["elevation_deg"] is None else s["elevation_deg"]
        if el <= 0.0:
            raise _err(f"{el} deg: the sun is below the horizon (must be > 0)", file, "sun", "elevation_deg")
        s["resolved_azimuth_deg"] = float(az) % 360.0
        s["resolved_elevation_deg"] = float(el)
        s["resolved_by"] = "scene (azimuth_deg, elevation_deg)" if have_angles else "default (180, 45)"


def _check_sensor(data, file, base_dir, hashes):
    from ..sensing import sensor as _sensor
    s = data["sensor"]
    if s["bands"] is not None and s["srf_table"] is not None:
        raise _err("give bands or srf_table, not both", file, "sensor", "srf_table")
    if s["bands"] is not None:
        bands = []
        if not s["bands"]:
            raise _err("needs at least one band", file, "sensor", "bands")
        for k, b in enumerate(s["bands"]):
            if not isinstance(b, dict):
                raise _err(f"expected a table {{name, center_um, fwhm_um}}, got {b!r}", file, "sensor",
                           f"bands[{k}]")
            bands.append(_sensor.band_spec_from_dict(b, where=f"bands[{k}]", file=file))
        s["preset"] = None
    elif s["srf_table"] is not None:
        s["srf_table"] = _resolve_file(s["srf_table"], base_dir, file, "sensor", "srf_table", hashes)
        bands = _sensor.read_srf_table(s["srf_table"])
        s["preset"] = None
    else:
        if s["preset"] is None:
            raise _err("give a preset, bands or srf_table", file, "sensor", "preset")
        if s["preset"] not in _sensor.PRESETS:
            raise _err(f"unknown preset {s['preset']!r}; expected one of {', '.join(_sensor.PRESETS)}",
                       file, "sensor", "preset")
        bands = _sensor.preset_specs(s["preset"])
    names = [b["name"] for b in bands]
    if len(set(names)) != len(names):
        raise _err(f"band names must be unique, got {names}", file, "sensor", "bands")
    return bands


def _check_list(data, file, section, key, nb, lo=None, hi=None, allow_scalar=False):
    v = data[section][key] if section != "sensor.dn" else data["sensor"]["dn"][key]
    if v is None:
        return
    if allow_scalar and not isinstance(v, list):
        return
    if len(v) != nb:
        raise _err(f"has {len(v)} values but the sensor has {nb} bands", file, section, key)
    for k, x in enumerate(v):
        if isinstance(x, bool) or not isinstance(x, _NUM) or not math.isfinite(x):
            raise _err(f"value {k} ({x!r}) is not a finite number", file, section, key)
        if (lo is not None and x < lo) or (hi is not None and x > hi):
            raise _err(f"value {k} ({x}) is out of range [{lo}, {hi}]", file, section, key)


def _check_per_band(data, file, nb):
    _check_list(data, file, "illumination", "direct_w_m2_um", nb, lo=0.0)
    _check_list(data, file, "illumination", "sky_w_m2_um", nb, lo=0.0)
    _check_list(data, file, "atmosphere", "transmittance", nb, lo=0.0, hi=1.0)
    _check_list(data, file, "atmosphere", "path_radiance_w_m2_sr_um", nb, lo=0.0)
    _check_list(data, file, "sensor.dn", "i_sat_w_m2_sr_um", nb, lo=0.0, allow_scalar=True)
    il = data["illumination"]
    if il["source"] == "table" and il["direct_w_m2_um"] is None:
        raise _err("source = 'table' needs direct_w_m2_um (one value per band)", file, "illumination",
                   "direct_w_m2_um")
    dn = data["sensor"]["dn"]
    sat = dn["i_sat_w_m2_sr_um"]
    sats = sat if isinstance(sat, list) else [sat]
    if any(x <= dn["i_min_w_m2_sr_um"] for x in sats):
        raise _err("I_sat must exceed I_min", file, "sensor.dn", "i_sat_w_m2_sr_um")


def _check_noise(data, file, bands):
    """[sensor.noise]: per-band lists, band names, the photon model's keys, and every value finite
    and meaningful in the outputs (core.sensing.noise.model_for and check_model with the scene's direct
    irradiance, as the render resolves it)."""
    nz = data["sensor"]["noise"]
    for key in ("snr", "reference_radiance_w_m2_sr_um", "quantum_efficiency"):
        v = nz[key]
        if isinstance(v, list):
            for k, x in enumerate(v):
                if isinstance(x, bool) or not isinstance(x, _NUM) or not math.isfinite(x) or x <= 0:
                    raise _err(f"value {k} ({x!r}) is not a finite number > 0", file, "sensor.noise", key)
    if nz["bands"] is not None and not all(isinstance(b, str) for b in nz["bands"]):
        raise _err("expected a list of band names", file, "sensor.noise", "bands")
    from ..sensing import noise
    from ..physics.illumination import scene_illumination
    from ..sensing.sensor import to_bandset
    bs = to_bandset(bands)
    if not nz["enabled"]:
        return
    # the model as the render resolves it (the scene's own direct irradiance: the default reference
    # radiance J/pi and core.sensing.noise.check_model's bounds), so that a bad value exits 2 before rendering
    noise.model_for(nz, bs, scene_illumination(data, bs).direct, dn=data["sensor"]["dn"], file=file)


def _check_camera(data, file):
    c = data["camera"]
    r = c["resolution"]
    if (len(r) != 2 or any(isinstance(x, bool) or not isinstance(x, int) for x in r)
            or not all(4 <= x <= 16384 for x in r)):   # 4: Blender's minimum (it clamps silently)
        raise _err(f"expected [width, height] in pixels, integers in 4..16384, got {r!r}", file, "camera",
                   "resolution")
    c["view_azimuth_deg"] = float(c["view_azimuth_deg"]) % 360.0


def _check_output_names(data, file):
    """[output] exr/json/preview: plain, distinct file names with the right suffix (a scene from
    someone else never decides where we write; core.files.outputs.check_output_names)."""
    from ..files.outputs import OUTPUT_SUFFIXES, check_output_names, check_products
    o = data["output"]
    files = {k: o[k] for k in OUTPUT_SUFFIXES}
    why = check_output_names(files)
    if why:
        key, msg = why.split(": ", 1)
        raise _err(msg, file, "output", key)
    why = check_products(o["products"])
    if why:
        raise _err(why, file, "output", "products")


def _check_budget(data, file, nb):
    """Refuse a render estimated above core.files.outputs.RENDER_BUDGET unless [render] allow_large
    (the estimate is printed again when the render starts: blender.render)."""
    from ..files.outputs import RENDER_BUDGET, describe_estimate, estimate_render
    w, h = data["camera"]["resolution"]
    r = data["render"]
    est = estimate_render(w, h, nb, r["samples"], threads=r["threads"], dn=data["sensor"]["dn"]["enabled"],
                          method=choose_method(r, file=file)[0])
    if est["over"] and not r["allow_large"]:
        limits = {"pixels": f"{RENDER_BUDGET['pixels']:,} px",
                  "memory_bytes": f"{RENDER_BUDGET['memory_bytes'] / 2**30:.0f} GiB peak memory",
                  "seconds": f"{RENDER_BUDGET['seconds'] / 60:.0f} min"}
        key = ("render", "samples") if est["over"] == ["seconds"] else ("camera", "resolution")
        raise _err(f"the render is over the size budget ({', '.join(limits[k] for k in est['over'])}): "
                   f"{describe_estimate(est)}; set [render] allow_large = true or pass --allow-large "
                   f"to render anyway", file, key[0], key[1])


def scene_block(sc) -> dict:
    """The metadata's "scene" block for a validated Scene. `dem`: the DEM file's path and
    sha256 as the scene read it (None: the flat plane); the render adds its georeference
    (core.classification.classify_inputs.dem_record), and classify compares both with the DEM it finds."""
    from ..files.outputs import jsonable
    dem = sc["terrain"]["dem"]
    return {"name": sc["name"], "description": sc["description"], "file": str(sc.path),
            "hash": sc.hash, "resolved": jsonable(sc.to_dict()),
            "dem": None if dem is None else {"file": str(dem), "sha256": sc.file_hashes.get("terrain.dem")}}
