"""core.files.outputs: EXR + render.json round trip, atomic publication, DN (Eq. 4.1-2), preview, geometry."""
import json
import zlib

import numpy as np
import pytest

from ssmc_addon.core.files import outputs


def _meta(names):
    return {"format": outputs.FORMAT, "scene": {"hash": "ab" * 32},
            "bands": [{"name": n, "center_um": 0.5 + 0.1 * k, "fwhm_um": 0.05, "unit": outputs.RADIANCE_UNIT}
                      for k, n in enumerate(names)],
            "versions": {"ssmc_addon": "0.1.0"}}


def _write(tmp_path, dn=False):
    names = ["a", "b"]
    rad = np.random.default_rng(1).random((4, 5, 2)).astype(np.float32)
    layers = {"geometry.incidence_deg": np.full((4, 5), 30.0), "id.ssmc_code": np.full((4, 5), 7.0)}
    d = outputs.digital_numbers(rad, i_min=0, i_sat=1, gamma=1, bits=8) if dn else None
    files = {"exr": "r.exr", "json": "render.json", "preview": "p.png"}
    paths = outputs.write_outputs(tmp_path, files, radiance=rad, band_names=names, layers=layers,
                                  metadata=_meta(names), preview_rgb8=np.zeros((4, 5, 3), np.uint8), dn=d)
    return paths, rad, d


def test_render_outputs_exr_json_round_trip(tmp_path):
    paths, rad, d = _write(tmp_path, dn=True)
    chans, header, meta = outputs.read_exr(paths["exr"])
    js = json.loads(paths["json"].read_text())
    assert meta == js                              # header and render.json are the same document
    assert [b["name"] for b in meta["bands"]] == header["ssmc_bands"].split(",")
    np.testing.assert_array_equal(chans["radiance.b"], rad[..., 1])
    assert chans["radiance.a"].dtype == np.float32 and chans["dn.a"].dtype == np.uint32
    np.testing.assert_array_equal(chans["dn.b"], d[..., 1])
    names = {c["name"] for c in js["channels"]}
    assert {"radiance.a", "dn.a", "geometry.incidence_deg"} <= names
    assert all(c["unit"] for c in js["channels"])
    assert sorted(p.name for p in tmp_path.iterdir()) == ["p.png", "r.exr", "render.json"]  # no temp left


def test_render_outputs_failure_leaves_nothing(tmp_path, monkeypatch):
    def boom(*a, **k):
        raise RuntimeError("disk full")
    monkeypatch.setattr(outputs, "png_bytes", boom)
    with pytest.raises(RuntimeError):
        _write(tmp_path)
    assert list(tmp_path.iterdir()) == []


def test_render_outputs_old_set_never_mixed(tmp_path, monkeypatch):
    """A publication that fails half-way (the preview's rename) puts the complete old set back,
    byte for byte, and leaves no temporary (core.files.atomic.OutputRun.publish)."""
    _write(tmp_path)                     # a complete old set
    before = {p.name: p.read_bytes() for p in tmp_path.iterdir()}
    import os
    real = os.rename
    calls = []

    def flaky(src, dst):
        calls.append(dst)
        if str(dst).endswith("p.png") and "new" in str(src):
            raise OSError("killed")
        return real(src, dst)
    monkeypatch.setattr(os, "rename", flaky)
    with pytest.raises(OSError):
        _write(tmp_path, dn=True)
    assert any(str(c).endswith("r.exr") for c in calls)   # the new EXR had been renamed in
    assert {p.name: p.read_bytes() for p in tmp_path.iterdir()} == before


def test_render_dn_eq_4_1_2():
    I = np.array([-1.0, 0.0, 25.0, 50.0, 100.0, 1e9, np.nan])
    dn = outputs.digital_numbers(I, i_min=0.0, i_sat=100.0, gamma=1.0, bits=8)
    assert dn.tolist() == [0, 0, 64, 128, 255, 255, 0]
    dn2 = outputs.digital_numbers(np.array([25.0]), i_min=0.0, i_sat=100.0, gamma=0.5, bits=12)
    assert dn2[0] == round(4095 * 0.5)


def test_render_preview_grey_is_neutral_and_exposure_documented():
    from ssmc_addon.core.sensing.sensor import preset_specs, to_bandset
    from ssmc_addon.core.physics.illumination import band_illumination
    bs = to_bandset(preset_specs("rgb"))
    white = band_illumination(bs).direct / np.pi
    # reflectance factor 0.18 grey card facing the sun at 0 EV: linear 0.18 -> sRGB 118
    img, how = outputs.preview_srgb(np.ones((2, 2, 3)) * 0.18 * white, bs.centers_um, white, exposure_ev=0.0)
    assert np.all(np.abs(img.astype(int) - 118) <= 1), img[0, 0]
    assert "white Lambertian" in how
    assert outputs.png_bytes(img)[:8] == b"\x89PNG\r\n\x1a\n"


def test_render_png_decodes():
    from PIL import Image as PIL  # pinned runtime dependency (pillow): missing fails, never skips
    import io
    img = (np.arange(2 * 3 * 3).reshape(2, 3, 3) * 10).astype(np.uint8)
    back = np.asarray(PIL.open(io.BytesIO(outputs.png_bytes(img))))
    np.testing.assert_array_equal(back, img)


def test_render_geometry_layers_flat():
    i, e, psi = 40.0, 20.0, 60.0
    ri, re, rp = np.radians([i, e, psi])
    s = np.array([np.sin(ri), 0, np.cos(ri)])
    v = np.array([np.sin(re) * np.cos(rp), np.sin(re) * np.sin(rp), np.cos(re)])
    n = np.tile([0, 0, 1.0], (3, 3, 1))
    L = outputs.geometry_layers(n, np.zeros((3, 3, 3)), s, to_view=v)
    assert np.allclose(L["geometry.incidence_deg"], i)
    assert np.allclose(L["geometry.emission_deg"], e)
    assert np.allclose(L["geometry.azimuth_deg"], psi)
    cos_g = np.cos(ri) * np.cos(re) + np.sin(ri) * np.sin(re) * np.cos(rp)   # paper Eq. 1
    assert np.allclose(L["geometry.phase_deg"], np.degrees(np.arccos(cos_g)))


@pytest.mark.parametrize("codec", sorted(outputs.EXR_COMPRESSION))
def test_exr_compression_is_lossless_and_recorded(tmp_path, codec):
    """[output] exr_compression: every codec offered reads back the same float32 / uint32 pixels,
    render.json says which, and OpenEXR's thread pool is back as it was after the write."""
    import OpenEXR
    names = ["a", "b", "c"]
    rng = np.random.default_rng(2)
    rad = rng.random((33, 17, 3)) * 300.0
    layers = {"geometry.incidence_deg": rng.random((33, 17)) * 90.0}
    d = outputs.digital_numbers(rad, i_min=0, i_sat=300, gamma=1, bits=12)
    files = {"exr": "r.exr", "json": "render.json", "preview": "p.png"}
    before = OpenEXR.global_thread_count()
    paths = outputs.write_outputs(tmp_path, files, radiance=rad, band_names=names, layers=layers,
                                  metadata=_meta(names), preview_rgb8=np.zeros((33, 17, 3), np.uint8), dn=d,
                                  exr_compression=codec, threads=2)
    assert OpenEXR.global_thread_count() == before
    chans, header, meta = outputs.read_exr(paths["exr"])
    for k, n in enumerate(names):
        assert np.array_equal(chans[f"radiance.{n}"], rad[..., k].astype(np.float32))
        assert np.array_equal(chans[f"dn.{n}"], d[..., k])
    assert meta["exr"] == {"compression": codec, "lossless": True}
    assert str(header["compression"]).endswith(outputs.EXR_COMPRESSION[codec])


def test_exr_compression_unknown_names_the_field(tmp_path):
    from ssmc_addon.errors import SSMCInputError
    with pytest.raises(SSMCInputError) as exc:
        outputs.write_exr(tmp_path / "x.exr", {"radiance.a": np.zeros((2, 2), np.float32)},
                          _meta(["a"]), compression="dwaa")
    assert exc.value.field == "exr_compression" and not (tmp_path / "x.exr").exists()


def test_band_major_blocks_equal_one_copy():
    """exr_channels' band-major planes, copied a few image rows at a time: the same values as one
    whole-array cast and transpose, for any row count (blocks not dividing it included)."""
    rng = np.random.default_rng(3)
    for shape in [(1, 1, 1), (7, 5, 3), (301, 64, 224), (3, 4)]:
        a = rng.random(shape) * 1e3
        want = np.empty((shape[-1],) + shape[:-1], np.float32)
        np.copyto(want, np.moveaxis(a, -1, 0), casting="unsafe")
        got = outputs._band_major(a, np.float32)
        assert got.flags["C_CONTIGUOUS"] and np.array_equal(got, want)


def test_at_sensor_skips_an_identity_atmosphere():
    L = np.random.default_rng(4).random((3, 4, 2))
    assert outputs.at_sensor(L, [1.0, 1.0], [0.0, 0.0]) is L
    np.testing.assert_array_equal(outputs.at_sensor(L, [0.5, 1.0], [0.0, 2.0]), L * [0.5, 1.0] + [0.0, 2.0])
    np.testing.assert_array_equal(outputs.at_sensor(L, [1.0, 1.0], [0.0, 2.0]), L + [0.0, 2.0])
