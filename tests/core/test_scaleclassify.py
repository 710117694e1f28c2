"""core.scale.scaleclassify without a cluster (issue #19 item 3): the block grid, the block function
against the whole-image classifier (exactly: the same per-pixel function on the same float32
inputs, groups decided once), content keys, the streamed TIFF."""
from __future__ import annotations

import numpy as np
import pytest

from ssmc_addon.core.classification import classify as C
from ssmc_addon.core.sensing import noise
from ssmc_addon.core.scale import scaleclassify as SC
from ssmc_addon.core.materials.library import load_library
from ssmc_addon.errors import SSMCInputError
from tests.core.test_classify_core import fill, make_image


def test_plan_blocks_grid_auto_and_bad():
    assert SC.plan_blocks((32, 48), "2x2") == ((2, 2), (16, 16), (24, 24))
    assert SC.plan_blocks((32, 48), "AUTO") == ((1, 1), (32,), (48,))
    assert SC.plan_blocks((1000, 3000), "auto") == ((3, 1), (1000,), (1000,) * 3)
    for bad in ("3x3", "0x2", "two"):
        with pytest.raises(SSMCInputError) as e:
            SC.plan_blocks((32, 48), bad)
        assert e.value.field == "--tiles"


def _image():
    img = make_image(preset="rgb", n=(12, 20))
    lib = load_library()
    p = lib.get(12).params(img.bands)
    cands = C.Candidates(codes=[12, 13, 901, 902], params={12: p, 13: p, 901: lib.get(901).params(img.bands),
                                                           902: lib.get(902).params(img.bands)})
    truth = np.array([12, 901, 902])[np.random.default_rng(3).integers(0, 3, img.shape)]
    fill(img, cands, truth)
    img.radiance = noise.apply(img.radiance, noise.model_for({"enabled": True, "snr": 50.0}, img.bands, img.direct))
    for k in ("radiance", "incidence_deg", "emission_deg", "azimuth_deg", "sun_visibility", "sky_view"):
        setattr(img, k, np.asarray(getattr(img, k), np.float32))      # as read_render holds an EXR's layers
    img.valid[0, :3] = False
    return img, cands


def test_blocks_equal_the_whole_image_exactly():
    img, cands = _image()
    shared = SC.decide(img, cands, 50.0)
    ctx = {"proto": SC._proto(img), "cands": cands, "snr": 50.0, **shared}
    packed = SC.pack(img)
    _g, rows, cols = SC.plan_blocks(img.shape, "4x3")
    out = np.empty(img.shape + (len(SC.CHANNELS),))
    r0 = 0
    for h in rows:
        c0 = 0
        for w in cols:
            out[r0:r0 + h, c0:c0 + w] = SC.classify_block(packed[r0:r0 + h, c0:c0 + w], ctx)
            c0 += w
        r0 += h
    for k, m in enumerate(("hapke", "lambert")):
        r = C.classify(img, cands, snr=50.0, method=m)
        assert r.groups == shared["groups"][m][0]
        if m == "hapke":
            assert r.groups == [[12, 13]]                                 # identical candidates: a group
        for j, a in enumerate((r.label, r.confidence, r.margin, r.best_code)):
            assert np.array_equal(np.asarray(a, np.float64), out[..., 4 * k + j], equal_nan=True), (m, j)
        assert r.priors == shared["priors"][m]
        assert np.array_equal(np.asarray(r.mixed, np.float64), out[..., SC.CHANNELS.index(f"mixed.{m}")],
                              equal_nan=True), m
    s = C.classify_sam(img, cands)
    assert np.array_equal(np.asarray(s.label, np.float64), out[..., SC.CHANNELS.index("label.sam")])
    assert np.array_equal(np.asarray(s.margin, np.float64), out[..., SC.CHANNELS.index("margin.sam")], equal_nan=True)


def test_block_keys_follow_content_and_tiff_streams(tmp_path):
    img, cands = _image()
    shared = SC.decide(img, cands, 50.0)
    packed = SC.pack(img)
    _g, rows, cols = SC.plan_blocks(img.shape, "2x2")
    k1 = SC.block_keys(packed, rows, cols, img, cands, 50.0, shared)
    assert k1 == SC.block_keys(packed.copy(), rows, cols, img, cands, 50.0, shared)
    assert len({k for r in k1 for k in r}) == 4
    packed2 = packed.copy()
    packed2[0, 0, 6] += 1.0
    k2 = SC.block_keys(packed2, rows, cols, img, cands, 50.0, shared)
    assert k2[0][0] != k1[0][0] and k2[1] == k1[1] and k2[0][1] == k1[0][1]
    assert SC.block_keys(packed, rows, cols, img, cands, 60.0, shared)[1][1] != k1[1][1]     # snr
    ctx = {"proto": SC._proto(img), "cands": cands, "snr": 50.0, **shared}
    full = SC.classify_block(packed, ctx)
    for i, h in enumerate(rows):
        for j, w in enumerate(cols):
            SC.save_block(tmp_path, k1[i][j], full[i * h:(i + 1) * h, j * w:(j + 1) * w])
            assert SC.block_done(tmp_path, k1[i][j], (h, w)) and not SC.block_done(tmp_path, k1[i][j], (h, w + 1))
    assert not list(tmp_path.glob(".*"))                   # no temporaries left
    import tifffile
    SC.write_channel_streamed(tmp_path / "c.tif", img.shape, tmp_path, k1, rows, cols, "label.hapke",
                              dtype=np.int32, nodata=C.NODATA, description="{}")
    t = tifffile.imread(tmp_path / "c.tif")
    assert t.dtype == np.int32 and np.array_equal(t, np.where(np.isfinite(full[..., 0]), full[..., 0], -1))
    assert t[0, 0] == C.NODATA
