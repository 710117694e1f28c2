"""Flat-plane calibration through the real `render` path (terrain, build_material, sun, camera, EXR).

Oracle: core.physics.hapke.evaluate at the scene's (i, e, psi) with the same band J (core.physics.illumination) and
the library entry resampled to the same bands. Tolerance 0.2% (the issue's), derived: the direct
sun is collimated (angle 0), the world black, bounces 0 and the plane fills the frame, so Cycles'
sampling adds no noise (every sample of every pixel has the same geometry); what remains is float32
arithmetic in the shader (~1e-6 relative), the shader's exact-H lookup table interpolation error
(bounded in docs/shaders.md well below 1e-3) and float32 storage in the EXR (6e-8). The measured
maximum is printed. Geometry layers: float32 normals and positions -> angles to 1e-3 deg.
"""
import json
import math

import numpy as np
import pytest

import bpy  # pinned (requirements/*.txt): a missing bpy fails, never skips

from ssmc_addon.cli.cmd_render import render_file  # noqa: E402
from ssmc_addon.core.files import outputs  # noqa: E402
from ssmc_addon.core.physics.geometry import geometry_from_angles  # noqa: E402
from ssmc_addon.core.physics.hapke import evaluate  # noqa: E402
from ssmc_addon.core.physics.illumination import scene_illumination  # noqa: E402
from ssmc_addon.core.materials.library import load_library  # noqa: E402
from ssmc_addon.core.files.paths import SCENES_DIR  # noqa: E402
from ssmc_addon.core.render.scene import load_scene  # noqa: E402
from ssmc_addon.core.sensing.sensor import to_bandset  # noqa: E402

SCENE = SCENES_DIR / "calibration_flat.toml"


def _oracle(sc):
    bands = to_bandset(sc["sensor"]["resolved_bands"])
    J = scene_illumination(sc, bands).direct
    i = 90.0 - sc["sun"]["resolved_elevation_deg"]
    e = sc["camera"]["view_zenith_deg"]
    d = abs(sc["sun"]["resolved_azimuth_deg"] - sc["camera"]["view_azimuth_deg"]) % 360.0
    psi = 360.0 - d if d > 180.0 else d
    params = load_library().get(sc["terrain"]["default_code"]).params(bands)
    geom = geometry_from_angles(np.array(i), np.array(e), np.array(psi))
    terms = evaluate(params, geom, h_function=sc["render"]["h_function"], quantity="radiance",
                     irradiance=J, wavelength_um=bands.centers_um)
    return bands, np.asarray(terms.total).reshape(-1), (i, e, psi, math.degrees(float(geom.g)))


@pytest.mark.parametrize("method,h", [("svm", "exact"), ("osl", "exact"), ("svm", "hapke2002"), ("lut", "exact")])
def test_render_calibration_flat_plane_matches_core(tmp_path, method, h):
    ov = {"render": {"shader_method": method, "h_function": h, "method": "passes"}}   # the shaders, per pass
    sc = load_scene(SCENE, overrides=ov)
    paths = render_file(SCENE, tmp_path / "out", ov)
    chans, header, meta = outputs.read_exr(paths["exr"])
    bands, expect, (i, e, psi, g) = _oracle(sc)
    worst = 0.0
    for k, b in enumerate(bands):
        img = chans[f"radiance.{b.name}"]
        assert img.dtype == np.float32 and np.all(np.isfinite(img))
        rel = np.abs(img / expect[k] - 1.0)
        worst = max(worst, float(rel.max()))
        assert rel.max() < 2e-3, f"band {b.name}: {img.mean()} vs core {expect[k]} ({rel.max():.2e})"
    print(f"calibration {method}/{h}: max relative error over {len(bands)} bands = {worst:.2e}")
    np.testing.assert_allclose(chans["geometry.incidence_deg"], i, atol=1e-3)
    np.testing.assert_allclose(chans["geometry.emission_deg"], e, atol=1e-3)
    np.testing.assert_allclose(chans["geometry.azimuth_deg"], psi, atol=1e-2)
    np.testing.assert_allclose(chans["geometry.phase_deg"], g, atol=1e-3)
    np.testing.assert_allclose(chans["normal.Z"], 1.0, atol=1e-6)
    np.testing.assert_allclose(chans["geometry.elevation_m"], 0.0, atol=1e-3)
    np.testing.assert_array_equal(chans["id.ssmc_code"], sc["terrain"]["default_code"])
    # metadata round trip: the EXR header and render.json describe the same bands and units
    js = json.loads(paths["json"].read_text())
    assert js == meta
    assert [b["name"] for b in js["bands"]] == bands.names == header["ssmc_bands"].split(",")
    assert all(b["unit"] == "W m^-2 sr^-1 um^-1" for b in js["bands"])
    assert header["ssmc_scene_hash"] == js["scene"]["hash"] == sc.hash
    assert len(js["render"]["passes"]) == math.ceil(len(bands) / 3)
    assert js["render"]["shader_method"] == method and js["render"]["h_function"] == h
    if method == "lut":     # the table was built (no fallback), and later passes rebaked it in place
        first = js["render"]["passes"][0]["materials"][0]
        assert ": LUT " in first and "table " in first, first
    assert len(js["versions"]["library_entries_sha256"]) == 64 and js["versions"]["blender"]
    assert paths["preview"].read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_render_same_scene_same_hash_identical_pixels(tmp_path):
    a = render_file(SCENE, tmp_path / "a")
    b = render_file(SCENE, tmp_path / "b")
    ca, ha, ma = outputs.read_exr(a["exr"])
    cb, hb, mb = outputs.read_exr(b["exr"])
    assert ma["scene"]["hash"] == mb["scene"]["hash"]
    assert sorted(ca) == sorted(cb)
    for k in ca:
        np.testing.assert_array_equal(ca[k], cb[k], err_msg=k)


def test_render_interrupted_leaves_nothing_complete(tmp_path, monkeypatch):
    """A render killed in pass 3 of 4 (here: an exception from the renderer) writes no file; an
    older complete set in the same directory loses its render.json only when the new set is
    being renamed in (core.files.outputs), never before the render has finished."""
    from ssmc_addon.blender import render as render_mod
    out = tmp_path / "out"
    calls = {"n": 0}
    real = render_mod.render_still_to

    def dying(scene, path):
        calls["n"] += 1
        if calls["n"] == 3:
            raise KeyboardInterrupt("simulated Ctrl-C during pass 3")
        return real(scene, path)
    monkeypatch.setattr(render_mod, "render_still_to", dying)
    with pytest.raises(KeyboardInterrupt):
        render_file(SCENE, out, {"render": {"method": "passes"}})
    assert not out.exists() or list(out.iterdir()) == []
