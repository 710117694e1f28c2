"""Issue #19 item 3: `classify --tiles` (core.scale.scaleclassify) on a LocalCluster of 2 workers equals
the untiled classification of the same noisy render of the synthetic hill (48 x 32 px, SNR 100):
the same codes, margins and confidences. Tolerance: exact. Every pixel is classified by the same
function (core.classification.classify.classify, groups and sky tables decided once on the whole image) on the same
float32 inputs, so nothing but the block boundaries differs (measured: bit-identical). A re-run
skips finished blocks; block files are keyed by content; an image over the in-memory limit gets
the TIFFs only, with the same label counts. Bad input (a grid that does not divide the image, an
unreachable scheduler): exit 2 naming the field, nothing written."""
from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys

import numpy as np
import pytest

from ssmc_addon.core.files.paths import ROOT_DIR
from tests.render.test_classify_render import CODES, _run, _scene

import distributed  # noqa: F401  (pinned test dependency: missing fails, never skips)


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("classify_tiles")
    r = _run("render", _scene(tmp), "--out", tmp / "r")
    assert r.returncode == 0, r.stderr
    img = tmp / "r" / "radiance.exr"
    full = _run("classify", img, "--out", tmp / "full", "--codes", CODES)
    assert full.returncode == 0, full.stderr
    tiled = _run("classify", img, "--out", tmp / "tiled", "--codes", CODES, "--tiles", "2x2", "--local-workers", "2")
    assert tiled.returncode == 0, tiled.stderr
    return tmp, img, tiled.stderr


def test_tiled_classification_equals_untiled(runs):
    tmp, _img, err = runs
    from ssmc_addon.core.files.outputs import read_exr
    a, _h, _m = read_exr(tmp / "full" / "classes.exr")
    b, _h, _m = read_exr(tmp / "tiled" / "classes.exr")
    assert sorted(a) == sorted(b)
    for k in a:
        assert np.array_equal(a[k], b[k], equal_nan=True), k
    assert "4/4 blocks done" in err
    import tifffile
    for name, ch in (("class_image.tif", "class.hapke"), ("class_image_lambert.tif", "class.lambert")):
        with tifffile.TiffFile(tmp / "tiled" / name) as tf:
            page = tf.pages[0]
            assert page.is_tiled and page.compression == 8 and page.tags["GDAL_NODATA"].value == "-1"
            t = page.asarray()
        assert t.dtype == np.int32 and np.array_equal(t, np.where(np.isfinite(a[ch]), a[ch], -1).astype(np.int32))
    conf = tifffile.imread(tmp / "tiled" / "confidence_image.tif")
    assert np.array_equal(conf, a["confidence.hapke"], equal_nan=True)
    s0 = json.loads((tmp / "full" / "summary.json").read_text())
    s1 = json.loads((tmp / "tiled" / "summary.json").read_text())
    for m in ("hapke", "lambert", "sam"):
        assert s1[m] == s0[m]
    assert s1["tiled"]["grid"] == [2, 2] and s1["tiled"]["workers"] == 2
    assert s1["files"][-1] == "summary.json" and sorted(p.name for p in (tmp / "tiled").iterdir()) == sorted(
        s1["files"] + ["classify-tiles"])


def test_rerun_skips_blocks_and_streamed_summary(runs, tmp_path):
    tmp, img, _err = runs
    out = tmp_path / "again"
    out.mkdir()
    shutil.copytree(tmp / "tiled" / "classify-tiles", out / "classify-tiles")   # keyed by content
    # the Python API (max_pixels forces the large-image path) in its own process: a LocalCluster
    # started inside the pytest process kept it from exiting on Python 3.11 (bpy 4.5 series)
    code = ("import io, json, sys; from ssmc_addon.cli.cmd_classify import classify_tiled_file; "
            "s = io.StringIO(); "
            f"pub = classify_tiled_file({str(img)!r}, {str(out)!r}, '2x2', local_workers=1, codes={CODES!r}, "
            "stream=s, max_pixels=100); "
            "print(json.dumps({'log': s.getvalue(), 'pub': sorted(pub)}))")
    r = subprocess.run([sys.executable, "-c", code], cwd=ROOT_DIR, capture_output=True, text=True, timeout=300,
                       env={**os.environ, "PYTHONNOUSERSITE": "1"})
    assert r.returncode == 0, r.stderr
    res = json.loads(r.stdout.strip().splitlines()[-1])
    assert "4 of 4 blocks done already; 0 to classify" in res["log"]
    assert res["pub"] == ["class_image.tif", "class_image_lambert.tif", "confidence_image.tif", "summary.json",
                          "summary.stac.json"]
    s0 = json.loads((tmp / "full" / "summary.json").read_text())
    s1 = json.loads((out / "summary.json").read_text())
    for m in ("hapke", "lambert"):
        assert s1[m]["label_pixels"] == s0[m]["label_pixels"] and s1[m]["groups"] == s0[m]["groups"]
        assert s1[m]["confidence_mean"] == pytest.approx(s0[m]["confidence_mean"], rel=1e-6)   # float32 sums
        assert s1[m]["mixed_mean"] == pytest.approx(s0[m]["mixed_mean"], rel=1e-6) and s1[m]["priors"] == s0[m]["priors"]
    assert s1["sam"]["label_pixels"] == s0["sam"]["label_pixels"]
    assert s1["sam"]["reference_angle_deg"] == s0["sam"]["reference_angle_deg"]
    import tifffile
    assert np.array_equal(tifffile.imread(out / "class_image.tif"), tifffile.imread(tmp / "tiled" / "class_image.tif"))


@pytest.mark.parametrize("extra,field", [(("--tiles", "3x3", "--local-workers", "2"), "--tiles"),
                                         (("--tiles", "2x2", "--scheduler", "tcp://127.0.0.1:9"), "--scheduler")])
def test_bad_input_exit_2_nothing_written(runs, tmp_path, extra, field):
    _tmp, img, _err = runs
    out = tmp_path / "bad"
    r = _run("classify", img, "--out", out, "--codes", CODES, *extra, timeout=120)
    assert r.returncode == 2, r.stderr
    assert field in r.stderr.strip().splitlines()[-1]
    assert not out.exists()
