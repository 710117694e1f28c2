"""The shipped example scene through the real render path: DN (Eq. 4.1-2), atmosphere, oblique and
perspective cameras, and geometry layers on the synthetic terrain's tilted plane."""
import math

import numpy as np
import pytest

import bpy  # pinned (requirements/*.txt): a missing bpy fails, never skips

from ssmc_addon.core.physics.geometry import sun_vector  # noqa: E402
from ssmc_addon.cli.cmd_render import render_file  # noqa: E402
from ssmc_addon.core.files import outputs  # noqa: E402
from ssmc_addon.core.files.paths import SCENES_DIR  # noqa: E402

EXAMPLE = SCENES_DIR / "example.toml"


def test_render_example_dn_and_atmosphere(tmp_path):
    ov = {"camera": {"resolution": [24, 16]}, "render": {"samples": 1}}
    paths = render_file(EXAMPLE, tmp_path / "o", ov)
    ch, header, meta = outputs.read_exr(paths["exr"])
    names = [b["name"] for b in meta["bands"]]
    assert names == ["blue", "green", "red"]
    L = np.stack([ch[f"radiance.{n}"] for n in names], axis=-1)
    dn = np.stack([ch[f"dn.{n}"] for n in names], axis=-1)
    d = meta["dn"]
    # DN channels are Eq. 4.1-2 of the stored (at-sensor) radiance; float32 storage of L can move
    # a value across a rounding boundary by one count at most
    expect = outputs.digital_numbers(L, i_min=d["i_min_w_m2_sr_um"], i_sat=d["i_sat_w_m2_sr_um"],
                                     gamma=d["gamma"], bits=d["bits"])
    assert np.abs(dn.astype(np.int64) - expect.astype(np.int64)).max() <= 1
    # atmosphere: at-sensor L >= path radiance everywhere (T L_ground >= 0), = L_path off-terrain
    lp = np.array(meta["atmosphere"]["path_radiance_w_m2_sr_um"])
    assert np.all(L >= lp - 1e-4)
    assert meta["geometry"]["view_zenith_deg"] == 30.0
    valid = np.isfinite(ch["geometry.emission_deg"])
    assert valid.mean() > 0.3      # the 96 x 64 m ground seen from azimuth 200 is a rotated rectangle
    assert np.all(np.isfinite(L))


def test_render_perspective_camera(tmp_path):
    ov = {"camera": {"resolution": [16, 12], "projection": "perspective", "view_zenith_deg": 20.0},
          "render": {"samples": 1}, "sensor": {"dn": {"enabled": False}}}
    paths = render_file(EXAMPLE, tmp_path / "p", ov)
    ch, _h, meta = outputs.read_exr(paths["exr"])
    assert meta["geometry"]["projection"] == "perspective"
    e = ch["geometry.emission_deg"]
    ok = np.isfinite(e)
    assert ok.any() and not any(k.startswith("dn.") for k in ch)
    # a perspective view's emission angle varies over a flat area; it stays < 90 on visible ground
    assert np.nanmax(e) < 90.0


def test_render_geometry_layers_on_tilted_plane(tmp_path):
    """Synthetic terrain: for x < 32 m the ground is the plane z = 0.25 (32 - x), normal
    (0.25, 0, 1)/|.| (14.04 deg towards the east). Nadir view, 1 m pixels = DEM cells: the incidence
    layer there must equal acos(n . s) to float32-normal precision (1e-3 deg; 0.01 allowed)."""
    ov = {"camera": {"resolution": [96, 64], "gsd_m": 1.0, "view_zenith_deg": 0.0},
          "render": {"samples": 1}, "atmosphere": {"transmittance": None, "path_radiance_w_m2_sr_um": None},
          "sensor": {"dn": {"enabled": False}}}
    paths = render_file(EXAMPLE, tmp_path / "t", ov)
    ch, _h, meta = outputs.read_exr(paths["exr"])
    n = np.array([0.25, 0.0, 1.0]) / math.hypot(0.25, 1.0)
    s = sun_vector(meta["geometry"]["sun_azimuth_deg"], meta["geometry"]["sun_elevation_deg"])
    i_expect = math.degrees(math.acos(float(n @ s)))
    # image columns run west -> east across the 96 m DEM; take x in [4, 26] m away from the kink
    x_m = ch["geometry.elevation_m"]
    nz = ch["normal.Z"]
    region = (np.abs(ch["normal.X"] - n[0]) < 2e-5) & (np.abs(nz - n[2]) < 2e-5)   # pixels wholly on the plane
    assert region.sum() > 200, region.sum()
    np.testing.assert_allclose(ch["geometry.incidence_deg"][region], i_expect, atol=0.01)
    np.testing.assert_allclose(ch["geometry.emission_deg"][region], math.degrees(math.acos(n[2])), atol=0.01)
    assert np.all(np.isfinite(x_m[region]))


def test_render_thermal_preset_black_body(tmp_path):
    """Thermal preset on the library's black body (w = 0, so gamma = 1, H = 1 and emissivity 1) at
    300 K: the TIR10 channel is the Planck radiance at the band centre (the shader's thermal input),
    core.physics.hapke.evaluate's thermal term; float32 + shader maths bound the difference far below 0.2%.
    Solar irradiance there is 0 (beyond ASTM G173), so the value is pure emission."""
    from ssmc_addon.core.physics.geometry import geometry_from_angles
    from ssmc_addon.core.physics.hapke import evaluate
    from ssmc_addon.core.materials.library import load_library
    from ssmc_addon.core.sensing.sensor import preset_specs, to_bandset
    scene = tmp_path / "thermal.toml"
    scene.write_text("[terrain]\ndefault_code = 904\n[sun]\nazimuth_deg = 135.0\nelevation_deg = 50.0\n"
                     "[sensor]\npreset = 'thermal'\ntemperature_k = 300.0\n"
                     "[camera]\nresolution = [8, 8]\ngsd_m = 2.0\n[render]\nsamples = 1\n")
    paths = render_file(scene, tmp_path / "o")
    ch, _h, meta = outputs.read_exr(paths["exr"])
    assert meta["bands"][0]["direct_w_m2_um"] == 0.0
    bands = to_bandset(preset_specs("thermal"))
    params = load_library().get(904).params(bands)
    t = evaluate(params, geometry_from_angles(np.array(40.0), np.array(0.0), np.array(0.0)), quantity="radiance",
                 irradiance=np.zeros(1), temperature_k=300.0, wavelength_um=bands.centers_um)
    expect = float(np.asarray(t.total).reshape(-1)[0])
    np.testing.assert_allclose(ch["radiance.TIR10"], expect, rtol=2e-3)


def test_render_demo_scene_small(tmp_path):
    """The demo's real-DEM scene at 32 x 34 px: every layer finite on terrain, codes from the class
    map legend, elevation layer within the DEM's range, sun from core.physics.solar recorded."""
    import json
    legend = json.loads((SCENES_DIR / "jacksboro" / "classes.json").read_text())
    codes = {c["code"] for c in legend["classes"]}
    paths = render_file(SCENES_DIR / "jacksboro.toml", tmp_path / "d",
                        {"camera": {"resolution": [32, 34]}, "render": {"samples": 1, "method": "passes"}})
    ch, _h, meta = outputs.read_exr(paths["exr"])
    on = np.isfinite(ch["id.ssmc_code"])
    assert on.mean() > 0.8     # 1-px border: the decimated mesh ends half a ~1 km cell inside the tile
    assert set(np.unique(ch["id.ssmc_code"][on]).astype(int)) <= codes
    z = ch["geometry.elevation_m"][on]
    assert 200.0 < z.min() and z.max() < 1200.0          # the Jacksboro tile spans ~ 250-900 m
    for b in meta["bands"]:
        L = ch[f"radiance.{b['name']}"]
        assert np.all(np.isfinite(L)) and np.all(L[on] >= 0.0) and L[on].mean() > 0.0
    assert meta["geometry"]["sun_from"].startswith("core.physics.solar")
    assert len(meta["bands"]) == 10 and len(meta["render"]["passes"]) == 4
