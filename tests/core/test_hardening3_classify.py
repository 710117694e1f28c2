"""Issue #25 items 8, 14 and the classify part of 17: `classify` refuses render.json / EXR header /
generic-layout values of the wrong type or outside their physical range, a render.json of another
render, a DEM changed since the render, impossible per-pixel layers and radiance, with exit 2 and
one line naming the file and the field (its JSON path), and nothing written in --out.

The render is built here without Blender, the way the deferred render writes it: a small DEM
(GeoTIFF, projected), its facet normals (core.terrain.skyview) and i, e, psi (core.files.outputs.geometry_layers)
for an orthographic view, at-sensor radiance T J r + L_path from core.render.bandkernel with seeded shot
noise (core.sensing.noise, SNR 100), the EXR with the SSMC header (core.files.outputs.write_exr) and a
render.json with the keys classify reads. The untouched image classifies (exit 0), so each refusal
below comes from its one edit."""
from __future__ import annotations

import json
import math
import shutil
import subprocess
import sys
import types

import numpy as np
import pytest

from ssmc_addon.core.classification import classify as C
from ssmc_addon.core.sensing import noise as nz
from ssmc_addon.core.files.paths import ROOT_DIR

CODES = "12,901,902"
SUN = (135.0, 60.0)              # azimuth, elevation (deg)
VIEW = (20.0, 200.0)             # zenith, azimuth (deg)
J = [1500.0, 1700.0, 1600.0]     # direct irradiance, W m^-2 um^-1
SHAPE = (10, 12)                 # ny, nx (DEM cells = image pixels)
GEO = dict(x_ul=500000.0, y_ul=4000010.0, sx=1.0, sy=1.0, epsg=32614)


def _vec(az, el):
    az, el = math.radians(az), math.radians(el)
    return np.array([math.sin(az) * math.cos(el), math.cos(az) * math.cos(el), math.sin(el)])


def _dem_z(bump=0.0):
    ny, nx = SHAPE
    yy, xx = np.mgrid[0:ny, 0:nx].astype(float)
    return (0.3 * xx + 2.0 * np.exp(-((xx - 7) ** 2 + (yy - 5) ** 2) / 8.0) + bump).astype(np.float32)


def _write_exr(path, channels, header_extra):
    import OpenEXR
    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage, **header_extra}
    OpenEXR.File(header, channels).write(str(path))


def _build(d):
    """radiance.exr + render.json + dem.tif in d (module doc)."""
    from ssmc_addon.core.render.bandkernel import band_radiance
    from ssmc_addon.core.terrain.dem import read_dem
    from ssmc_addon.core.materials.library import load_library
    from ssmc_addon.core.files.outputs import exr_channels, geometry_layers, write_exr
    from ssmc_addon.core.terrain.rasters import write_geotiff
    from ssmc_addon.core.sensing.sensor import preset_specs, to_bandset
    from ssmc_addon.core.terrain.skyview import facet_normals
    from ssmc_addon.core.classification.classify_inputs import dem_record
    d.mkdir(parents=True, exist_ok=True)
    write_geotiff(d / "dem.tif", _dem_z(), **GEO)
    dem = read_dem(d / "dem.tif")
    ny, nx = SHAPE
    yy, xx = np.mgrid[0:ny, 0:nx]
    codes = np.where(xx < 4, 901, np.where(yy < 5, 12, 902)).astype(np.int64)
    bands = to_bandset(preset_specs("rgb"))
    lib = load_library()
    mats = {c: lib.get(c).params(bands) for c in (12, 901, 902)}
    normals = facet_normals(dem.elevation_m, (1.0, 1.0))
    s, v = _vec(*SUN), _vec(VIEW[1], 90.0 - VIEW[0])
    T, Lp = [0.9, 0.9, 0.9], [5.0, 5.0, 5.0]
    il = types.SimpleNamespace(direct=np.array(J), sky=np.zeros(3))
    n = normals.reshape(-1, 3)
    L = np.asarray(T) * band_radiance(mats, codes.reshape(-1), n, s, np.broadcast_to(v, n.shape), None, None,
                                      bands, il) + np.asarray(Lp)
    model = nz.model_for({"enabled": True, "snr": 100.0, "seed": 3}, bands, np.array(J))
    L = nz.apply(L.reshape(ny, nx, 3), model)
    x, y = dem.xy()
    pos = np.stack([x, y, dem.elevation_m], -1)
    layers = geometry_layers(normals, pos, s, to_view=v)
    layers.update({"geometry.sun_visibility": np.ones(SHAPE), "geometry.sky_view": np.ones(SHAPE),
                   "normal.Z": normals[..., 2], "position.X": x, "position.Y": y,
                   "id.ssmc_code": codes.astype(np.float32)})
    rec = dem_record(dem)
    meta = {"format": "ssmc-render/1",
            "scene": {"name": "t", "hash": "ab" * 32, "dem": rec,
                      "resolved": {"terrain": {"dem": str(d / "dem.tif")}}},
            "units": {"radiance": "W m^-2 sr^-1 um^-1"},
            "bands": [{"name": b.name, "center_um": b.center_um, "fwhm_um": b.fwhm_um, "response": "gaussian",
                       "unit": "W m^-2 sr^-1 um^-1", "direct_w_m2_um": J[k], "sky_w_m2_um": 0.0,
                       "transmittance": T[k], "path_radiance_w_m2_sr_um": Lp[k]} for k, b in enumerate(bands)],
            "geometry": {"resolution_px": [nx, ny], "sun_elevation_deg": SUN[1], "sun_azimuth_deg": SUN[0]},
            "render": {"h_function": "exact"}, "noise": model, "files": {"exr": "radiance.exr", "json": "render.json"},
            "versions": {"ssmc_addon": "test"}}
    write_exr(d / "radiance.exr", exr_channels(L, list(bands.names), layers), meta, compression="zip")
    (d / "render.json").write_text(json.dumps(meta))
    return d


@pytest.fixture(scope="module")
def made(tmp_path_factory):
    return _build(tmp_path_factory.mktemp("hardening3_classify") / "r")


def _main(capsys, *args):
    from ssmc_addon.cli import main
    rc = main(["classify", *map(str, args)])
    return rc, capsys.readouterr().err


def _copy(made, tmp_path):
    d = tmp_path / "img"
    shutil.copytree(made, d)
    return d


def _edit_json(d, fn, name="render.json"):
    m = json.loads((d / name).read_text())
    fn(m)
    (d / name).write_text(json.dumps(m))


def _edit_exr(d, fn_channels=None, fn_header=None):
    """Rewrite radiance.exr with its channels / header attributes changed."""
    import OpenEXR
    with OpenEXR.File(str(d / "radiance.exr")) as f:
        header = {k: v for k, v in f.header().items() if k.startswith("ssmc_")}
        ch = {k: np.array(v.pixels) for k, v in f.channels().items()}
    if fn_channels:
        fn_channels(ch)
    if fn_header:
        fn_header(header)
    (d / "radiance.exr").unlink()
    _write_exr(d / "radiance.exr", ch, header)


def _exit2(rc, err, out, file, field):
    assert rc == 2, err
    line = err.strip().splitlines()[-1]
    assert file in line and f"field '{field}'" in line, line
    assert "Traceback" not in err
    assert not out.exists()
    return line


def test_hardening3_clean_image_classifies_and_verifies_its_dem(made, tmp_path, capsys):
    out = tmp_path / "k"
    rc, err = _main(capsys, made / "radiance.exr", "--out", out, "--codes", CODES, "--truth", "render")
    assert rc == 0, err
    s = json.loads((out / "summary.json").read_text())
    assert s["dem_check"].endswith("(sha256 and georeference as render.json records)")
    assert s["hapke"]["accuracy"]["all"]["overall_accuracy"] > 0.9 and (out / "class_map.tif").is_file()


def _sun_el(m, v):
    m["geometry"]["sun_elevation_deg"] = v


RENDER_JSON_CASES = {
    # item 8: physically impossible values
    "direct_zero": (lambda m: m["bands"][1].__setitem__("direct_w_m2_um", 0.0), "bands[1].direct_w_m2_um"),
    "direct_negative": (lambda m: m["bands"][0].__setitem__("direct_w_m2_um", -5.0), "bands[0].direct_w_m2_um"),
    "electrons_zero": (lambda m: m["noise"]["electrons_per_radiance"].__setitem__(0, 0.0),
                       "noise.electrons_per_radiance[0]"),
    "electrons_negative": (lambda m: m["noise"]["electrons_per_radiance"].__setitem__(2, -1.0),
                           "noise.electrons_per_radiance[2]"),
    "transmittance_negative": (lambda m: m["bands"][0].__setitem__("transmittance", -1.0), "bands[0].transmittance"),
    "sun_below_horizon": (lambda m: _sun_el(m, -30.0), "geometry.sun_elevation_deg"),
    "read_noise_overflows": (lambda m: m["noise"].__setitem__("read_noise_e", 1e308), "noise.read_noise_e"),
    "another_render": (lambda m: m["scene"].__setitem__("hash", "cd" * 32), "scene.hash"),
    # item 14: wrong JSON types
    "resolution_null": (lambda m: m["geometry"].__setitem__("resolution_px", None), "geometry.resolution_px"),
    "resolution_one": (lambda m: m["geometry"].__setitem__("resolution_px", [24]), "geometry.resolution_px"),
    "center_string": (lambda m: m["bands"][0].__setitem__("center_um", "0.465"), "bands[0].center_um"),
    "direct_string": (lambda m: m["bands"][2].__setitem__("direct_w_m2_um", "1600"), "bands[2].direct_w_m2_um"),
    "transmittance_string": (lambda m: m["bands"][1].__setitem__("transmittance", "0.9"), "bands[1].transmittance"),
    "sun_elevation_string": (lambda m: _sun_el(m, "60"), "geometry.sun_elevation_deg"),
    "noise_without_applied": (lambda m: m["noise"].pop("applied"), "noise.applied"),
    "noise_list": (lambda m: m.__setitem__("noise", [m["noise"]]), "noise"),
    # item 17: messages that name the field
    "h_function": (lambda m: m["render"].__setitem__("h_function", "hapke1999"), "render.h_function"),
    "fwhm_zero": (lambda m: m["bands"][0].__setitem__("fwhm_um", 0.0), "bands[0].fwhm_um"),
    "fwhm_wider_than_centre": (lambda m: m["bands"][2].__setitem__("fwhm_um", 0.9), "bands[2].fwhm_um"),
    "duplicate_band_name": (lambda m: m["bands"][1].__setitem__("name", "blue"), "bands[1].name"),
}


@pytest.mark.parametrize("case", sorted(RENDER_JSON_CASES))
def test_hardening3_render_json_value_exits_2(made, tmp_path, capsys, case):
    fn, field = RENDER_JSON_CASES[case]
    d = _copy(made, tmp_path)
    _edit_json(d, fn)
    out = tmp_path / "k"
    _exit2(*_main(capsys, d / "radiance.exr", "--out", out, "--codes", CODES), out, "render.json", field)


def _layer(name, value, where=(slice(2, 4), slice(3, 5))):
    def fn(ch):
        ch[name] = ch[name].copy()
        ch[name][where] = value
    return fn


def _negate(ch):
    for k in [k for k in ch if k.startswith("radiance.")]:
        ch[k] = -ch[k]


def _all_nan(ch):
    for k in [k for k in ch if k.startswith("radiance.")]:
        ch[k] = np.full_like(ch[k], np.nan)


EXR_CASES = {
    # item 8: impossible per-pixel values
    "incidence_1e30": (_layer("geometry.incidence_deg", 1e30), None, "geometry.incidence_deg"),
    "emission_negative": (_layer("geometry.emission_deg", -3.0), None, "geometry.emission_deg"),
    "sun_visibility_negative": (_layer("geometry.sun_visibility", -5.0), None, "geometry.sun_visibility"),  # item 17
    "sky_view_2": (_layer("geometry.sky_view", 2.0), None, "geometry.sky_view"),
    "negated_image": (_negate, None, "radiance.blue"),
    "all_nan_image": (_all_nan, None, "radiance.blue"),
    # item 14: the header's ssmc_metadata
    "metadata_list": (None, lambda h: h.__setitem__("ssmc_metadata", "[1]"), "ssmc_metadata"),
    "metadata_not_json": (None, lambda h: h.__setitem__("ssmc_metadata", "{nope"), "ssmc_metadata"),
    "files_string": (None, lambda h: h.__setitem__("ssmc_metadata", json.dumps(
        {**json.loads(h["ssmc_metadata"]), "files": "x"})), "ssmc_metadata.files"),
    "files_json_number": (None, lambda h: h.__setitem__("ssmc_metadata", json.dumps(
        {**json.loads(h["ssmc_metadata"]), "files": {"json": 5}})), "ssmc_metadata.files.json"),
    # item 8: the EXR's own scene hash against render.json's
    "exr_scene_hash": (None, lambda h: h.__setitem__("ssmc_scene_hash", "ef" * 32), "scene.hash"),
}


@pytest.mark.parametrize("case", sorted(EXR_CASES))
def test_hardening3_exr_value_exits_2(made, tmp_path, capsys, case):
    fc, fh, field = EXR_CASES[case]
    d = _copy(made, tmp_path)
    _edit_exr(d, fc, fh)
    out = tmp_path / "k"
    rc, err = _main(capsys, d / "radiance.exr", "--out", out, "--codes", CODES)
    line = _exit2(rc, err, out, "render.json" if field == "scene.hash" else "radiance.exr", field)
    if case == "negated_image":       # the band and the fraction of its pixels
        assert "band 'blue': 100.0% of the 120 valid px have negative radiance" in line
    if case == "all_nan_image":
        assert "no valid pixel" in line


def test_hardening3_negative_radiance_threshold_is_six_sigma_of_the_read_noise():
    """With read noise the radiance of a dark pixel can be negative: sigma(L = 0) = read_noise_e / k
    (core.sensing.noise: var(0) = (read_noise_e / k)^2). k = 4 e- per unit radiance, 20 e- read noise:
    sigma = 5 units; -29 (5.8 sigma) is accepted, -31 (6.2 sigma) refused, naming the band."""
    from ssmc_addon.core.classification.classify import check_radiance
    from ssmc_addon.core.sensing.sensor import preset_specs, to_bandset
    from ssmc_addon.errors import SSMCInputError
    bands = to_bandset(preset_specs("rgb"))
    n = (2, 3)
    model = {"enabled": True, "applied": [True] * 3, "electrons_per_radiance": [4.0] * 3, "read_noise_e": 20.0,
             "quantise": False}
    img = C.Image(radiance=np.full(n + (3,), 10.0), incidence_deg=np.full(n, 30.0), emission_deg=np.zeros(n),
                  azimuth_deg=np.zeros(n), sun_visibility=np.ones(n), sky_view=np.ones(n), valid=np.ones(n, bool),
                  bands=bands, direct=np.array(J), sky=np.zeros(3), transmittance=np.ones(3),
                  path_radiance=np.zeros(3), noise=model, sun_zenith_deg=30.0, source="x.exr")
    img.radiance[0, 0, 1] = -29.0
    check_radiance(img)
    img.radiance[1, 2, 1] = -31.0
    with pytest.raises(SSMCInputError) as ei:
        check_radiance(img)
    assert ei.value.field == "radiance.green" and "16.7% of the 6 valid px" in ei.value.message


def test_hardening3_snr_out_of_range_exits_2(made, tmp_path, capsys):
    out = tmp_path / "k"
    for snr in ("1e-320", "0", "-3", "nan", "1e300"):
        line = _exit2(*_main(capsys, made / "radiance.exr", "--out", out, "--codes", CODES, "--snr", snr), out, "",
                      "--snr")
        assert "out of range" in line or "finite" in line


def test_hardening3_dem_replaced_exits_2_and_moved_is_a_stated_warning(made, tmp_path, capsys):
    from ssmc_addon.core.terrain.rasters import write_geotiff
    d = _copy(made, tmp_path)
    _edit_json(d, lambda m: m["scene"]["resolved"]["terrain"].__setitem__("dem", str(d / "dem.tif")))
    write_geotiff(d / "dem.tif", _dem_z(bump=1.0), **GEO)          # the same grid, other heights
    out = tmp_path / "k"
    line = _exit2(*_main(capsys, d / "radiance.exr", "--out", out, "--codes", CODES), out, "render.json",
                  "scene.dem.sha256")
    assert "changed since the render" in line
    write_geotiff(d / "dem.tif", _dem_z(), **{**GEO, "x_ul": 500100.0})   # the same heights, moved grid
    _exit2(*_main(capsys, d / "radiance.exr", "--out", out, "--codes", CODES), out, "render.json",
           "scene.dem.sha256")
    (d / "dem.tif").rename(d / "dem_moved.tif")
    rc, err = _main(capsys, d / "radiance.exr", "--out", out, "--codes", CODES)
    assert rc == 0, err
    assert "warning: the render's DEM" in err and "is not there (moved or deleted since the render)" in err
    s = json.loads((out / "summary.json").read_text())
    assert "moved or deleted" in s["maps_skipped"] and not (out / "class_map.tif").exists()


def test_hardening3_dem_georeference_read_differently_exits_2(made, tmp_path, capsys):
    """The same file read with another georeference than at render time (render.json's record
    says another origin): the maps would be misplaced."""
    d = _copy(made, tmp_path)
    _edit_json(d, lambda m: (m["scene"]["resolved"]["terrain"].__setitem__("dem", str(d / "dem.tif")),
                             m["scene"]["dem"]["georef"].__setitem__("origin_src", [0.0, 0.0])))
    out = tmp_path / "k"
    _exit2(*_main(capsys, d / "radiance.exr", "--out", out, "--codes", CODES), out, "render.json",
           "scene.dem.georef.origin_src")


# --- the generic layout -------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def layout(tmp_path_factory):
    from tests.core.test_classify_generic import make_layout
    d = tmp_path_factory.mktemp("hardening3_layout")
    path, _codes = make_layout(d)
    return d


def _set(path, value):
    def fn(doc):
        *head, last = path
        t = doc
        for k in head:
            t = t[k]
        t[last] = value
    return fn


LAYOUT_CASES = {
    # item 8
    "band_zero": (_set(["bands", 0, "band"], 0), "bands[0].band"),
    "transmittance_negative": (_set(["bands", 1, "transmittance"], -1.0), "bands[1].transmittance"),
    "view_zenith_95": (_set(["view", "zenith_deg"], 95.0), "view.zenith_deg"),
    "direct_zero": (_set(["bands", 0, "direct_w_m2_um"], 0.0), "bands[0].direct_w_m2_um"),
    # item 14
    "band_string": (_set(["bands", 0, "band"], "x"), "bands[0].band"),
    "transmittance_string": (_set(["bands", 2, "transmittance"], "x"), "bands[2].transmittance"),
    "zenith_infinity": (_set(["view", "zenith_deg"], math.inf), "view.zenith_deg"),
    "view_azimuth_nan": (_set(["view", "azimuth_deg"], math.nan), "view.azimuth_deg"),
    "sun_azimuth_nan": (_set(["sun", "azimuth_deg"], math.nan), "sun.azimuth_deg"),
    # item 17
    "duplicate_band_name": (_set(["bands", 2, "name"], "blue"), "bands[2].name"),
    "noise_unknown_key": (_set(["noise"], {"snr": 100.0, "snrr": 50.0}), "noise.snrr"),
    "noise_dn_unknown_key": (_set(["noise"], {"quantise": True, "dn": {"bitz": 8}}), "noise.dn.bitz"),
    # k = 0: core.sensing.noise.check_model (inside model_for) names the key the user wrote
    "noise_snr_underflows": (_set(["noise"], {"snr": 1e-300}), "noise.snr"),
    "misspelt_band_key": (_set(["bands", 0, "transmitance"], 0.5), "bands[0].transmitance"),
}


@pytest.mark.parametrize("case", sorted(LAYOUT_CASES))
def test_hardening3_layout_value_exits_2(layout, tmp_path, capsys, case):
    fn, field = LAYOUT_CASES[case]
    d = _copy(layout, tmp_path)
    _edit_json(d, fn, name="image.json")       # json.dumps writes inf / nan as Infinity / NaN
    out = tmp_path / "k"
    _exit2(*_main(capsys, d / "image.json", "--out", out, "--snr", "100"), out, "image.json", field)


def test_hardening3_exit_status_is_2_in_a_subprocess(made, tmp_path):
    """The in-process calls above return main()'s status; the command line's own exit status."""
    d = _copy(made, tmp_path)
    _edit_json(d, RENDER_JSON_CASES["transmittance_string"][0])
    out = tmp_path / "k"
    r = subprocess.run([sys.executable, "-m", "ssmc_addon", "classify", str(d / "radiance.exr"), "--out", str(out),
                        "--codes", CODES], cwd=ROOT_DIR, capture_output=True, text=True, timeout=120)
    _exit2(r.returncode, r.stderr, out, "render.json", "bands[1].transmittance")
