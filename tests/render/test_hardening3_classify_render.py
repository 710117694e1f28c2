"""Issue #25 item 8 on real renders (the synthetic hill, 48 x 32 px, 1 sample, deferred, SNR 100, as
tests/render/test_classify_render.py): render.json records the DEM's sha256 and georeference
(scene.dem), classify verifies them, and another scene's render.json beside an EXR is refused
(exit 2 naming render.json and scene.hash, nothing written)."""
from __future__ import annotations

import hashlib
import json
import shutil

import pytest

from ssmc_addon.core.files.paths import SCENES_DIR
from tests.render.test_classify_render import CODES, _run, _scene


@pytest.fixture(scope="module")
def two_renders(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("hardening3_classify_render")
    a = _scene(tmp, name="a.toml")
    b = tmp / "b.toml"
    b.write_text(a.read_text().replace("elevation_deg = 40.0", "elevation_deg = 55.0"))
    for s, d in ((a, "ra"), (b, "rb")):
        r = _run("render", s, "--out", tmp / d)
        assert r.returncode == 0, r.stderr
    return tmp / "ra", tmp / "rb"


def test_hardening3_render_json_records_the_dem(two_renders, tmp_path):
    ra, _rb = two_renders
    dem = SCENES_DIR / "synthetic" / "dem.asc"
    rec = json.loads((ra / "render.json").read_text())["scene"]["dem"]
    assert rec["file"] == str(dem)
    assert rec["sha256"] == hashlib.sha256(dem.read_bytes()).hexdigest()
    head = dict(line.split() for line in dem.read_text().splitlines()[:5])     # the ESRI ASCII header
    g = rec["georef"]
    assert g["shape"] == [int(head["nrows"]), int(head["ncols"])] and g["pixel_size_src"] == [float(head["cellsize"])] * 2
    assert g["first_centre_src"] == [float(head["xllcorner"]) + 0.5, float(head["yllcorner"]) + int(head["nrows"]) - 0.5]
    out = tmp_path / "k"
    r = _run("classify", ra / "radiance.exr", "--out", out, "--codes", CODES)
    assert r.returncode == 0, r.stderr
    assert json.loads((out / "summary.json").read_text())["dem_check"].endswith(
        "(sha256 and georeference as render.json records)")


def test_hardening3_another_scenes_render_json_exits_2(two_renders, tmp_path):
    ra, rb = two_renders
    d = tmp_path / "img"
    shutil.copytree(ra, d)
    shutil.copy(rb / "render.json", d / "render.json")     # the other scene's, same size and bands
    before = sorted(p.name for p in d.iterdir())
    out = tmp_path / "k"
    r = _run("classify", d / "radiance.exr", "--out", out, "--codes", CODES)
    assert r.returncode == 2, r.stderr
    line = r.stderr.strip().splitlines()[-1]
    assert "render.json" in line and "field 'scene.hash'" in line and "another render's" in line
    assert not out.exists() and sorted(p.name for p in d.iterdir()) == before
