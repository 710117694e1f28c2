"""core.render.scene: defaults with units, validation errors naming the key, the scene hash."""
import textwrap

import pytest

from ssmc_addon.core.render import scene as sc
from ssmc_addon.core.sensing.sensor import PRESETS, preset_specs, read_srf_table
from ssmc_addon.errors import SSMCInputError


def write(tmp_path, text, name="s.toml"):
    p = tmp_path / name
    p.write_text(textwrap.dedent(text), encoding="utf-8")
    return p


FLAT = """
    [terrain]
    default_code = 1
    [sun]
    azimuth_deg = 135.0
    elevation_deg = 50.0
"""


def test_render_scene_defaults_filled(tmp_path):
    s = sc.load_scene(write(tmp_path, FLAT))
    assert s.flat
    assert s["render"]["samples"] == 4 and s["render"]["threads"] == 2
    assert s["camera"]["projection"] == "orthographic"
    assert s["sensor"]["preset"] == "multispectral"
    assert len(s["sensor"]["resolved_bands"]) == 10
    assert s["sun"]["resolved_elevation_deg"] == 50.0
    for section, keys in sc.SCHEMA.items():   # every key documented (a doc line), numbers have units
        for k, spec in keys.items():
            assert spec.doc, f"{section}.{k} has no documentation"


def test_render_scene_hash_stable_and_sensitive(tmp_path):
    a = sc.load_scene(write(tmp_path, FLAT, "a.toml")).hash
    b = sc.load_scene(write(tmp_path, FLAT, "b.toml")).hash
    assert a == b and len(a) == 64
    c = sc.load_scene(write(tmp_path, FLAT + "\n[render]\nsamples = 8\n", "c.toml")).hash
    assert c != a


def test_render_scene_hash_follows_file_content(tmp_path):
    dem = tmp_path / "dem.asc"
    dem.write_text("x")
    text = "[terrain]\ndem = 'dem.asc'\ndefault_code = 1\n"
    h1 = sc.load_scene(write(tmp_path, text)).hash
    dem.write_text("y")
    assert sc.load_scene(write(tmp_path, text)).hash != h1


@pytest.mark.parametrize("extra,field,words", [
    ("[render]\nsamples = -4\n", "samples", "out of range"),
    ("[render]\nsampels = 4\n", "sampels", "unknown key"),
    ("[sensor]\npreset = 'hyperspectral-9000'\n", "preset", "unknown preset"),
    ("[sensor]\nbands = [{name='x', center_um=30.0, fwhm_um=0.1}]\n", "bands[0].center_um", "out of range"),
    ("[sensor]\nbands = [{name='x', center_um=0.5, fwhm_um=-0.1}]\n", "bands[0].fwhm_um", "FWHM"),
    ("[camera]\nresolution = [0, 10]\n", "resolution", "16384"),
    ("[camera]\nprojection = 'fisheye'\n", "projection", "unknown value"),
    ("[illumination]\ndirect_w_m2_um = [1.0, 2.0]\n", "direct_w_m2_um", "10 bands"),
    ("[atmosphere]\ntransmittance = [1,1,1,1,1,1,1,1,1,1.5]\n", "transmittance", "out of range"),
    ("[render]\nsamples = 4.5\n", "samples", "expected integer"),
    ("[render]\nthreads = true\n", "threads", "expected integer"),
    ("[render]\nshader_method = 'table'\n", "shader_method", "unknown value"),
    ("[render]\nlut_tolerance = 0.0\n", "lut_tolerance", "out of range"),
    ("bogus = 1\n", "bogus", "unknown key"),
])
def test_render_scene_bad_values_name_the_key(tmp_path, extra, field, words):
    with pytest.raises(SSMCInputError) as ei:
        sc.load_scene(write(tmp_path, FLAT + "\n" + extra))
    assert ei.value.field == field
    assert words in str(ei.value)
    assert str(tmp_path / "s.toml") in str(ei.value)


def test_render_scene_sun_below_horizon(tmp_path):
    bad = "[terrain]\ndefault_code = 1\n[sun]\nazimuth_deg = 10.0\nelevation_deg = -5.0\n"
    with pytest.raises(SSMCInputError, match="below the horizon") as ei:
        sc.load_scene(write(tmp_path, bad))
    assert ei.value.field == "elevation_deg"
    night = ("[terrain]\ndefault_code = 1\n[sun]\nlatitude_deg = 52.0\nlongitude_deg = 5.0\n"
             "time_utc = '2025-06-21T23:30:00Z'\n")
    with pytest.raises(SSMCInputError, match="below the horizon") as ei:
        sc.load_scene(write(tmp_path, night))
    assert ei.value.field == "time_utc"


def test_render_scene_sun_from_site_and_time(tmp_path):
    day = ("[terrain]\ndefault_code = 1\n[sun]\nlatitude_deg = 33.2\nlongitude_deg = -98.2\n"
           "time_utc = '2025-06-21T18:30:00Z'\n")
    s = sc.load_scene(write(tmp_path, day))
    assert 70.0 < s["sun"]["resolved_elevation_deg"] < 90.0


def test_render_scene_missing_dem_names_key(tmp_path):
    with pytest.raises(SSMCInputError, match="file not found") as ei:
        sc.load_scene(write(tmp_path, "[terrain]\ndem = 'nope.tif'\ndefault_code = 1\n"))
    assert ei.value.field == "dem"


def test_render_scene_flat_needs_code(tmp_path):
    with pytest.raises(SSMCInputError) as ei:
        sc.load_scene(write(tmp_path, "[sun]\nelevation_deg = 40.0\n"))
    assert ei.value.field == "default_code"


def test_render_sensor_presets():
    assert set(PRESETS) >= {"rgb", "multispectral", "thermal"}
    ms = preset_specs("multispectral")
    assert len(ms) >= 8
    assert min(b["center_um"] for b in ms) < 0.7 and max(b["center_um"] for b in ms) > 1.5  # VNIR-SWIR
    assert preset_specs("thermal")[0]["center_um"] > 8.0


def test_render_sensor_srf_table(tmp_path):
    p = tmp_path / "srf.csv"
    p.write_text("# test\nwavelength_um,a,b\n0.50,0,0\n0.55,1,0\n0.60,0,0\n0.65,0,2\n0.70,0,0\n")
    specs = read_srf_table(p)
    assert [s["name"] for s in specs] == ["a", "b"]
    assert specs[0]["center_um"] == pytest.approx(0.55)
    assert max(specs[1]["srf"]["response"]) == 1.0
    p.write_text("wavelength_um,a\n0.5,1\n0.4,1\n0.6,0\n")
    with pytest.raises(SSMCInputError, match="increase"):
        read_srf_table(p)


def test_render_example_scene_documents_every_key():
    from ssmc_addon.core.files.paths import SCENES_DIR
    text = (SCENES_DIR / "example.toml").read_text()
    for section, keys in sc.SCHEMA.items():
        if section:
            assert f"[{section}]" in text, section
        for k in keys:
            assert f"{k} =" in text, f"scenes/example.toml does not document {section}.{k}"
    for name in ("example.toml", "jacksboro.toml", "calibration_flat.toml"):
        sc.load_scene(SCENES_DIR / name)       # every shipped scene validates
