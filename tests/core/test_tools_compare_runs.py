"""tools/compare_runs.py: identical folders pass; a one-ulp change in one EXR channel, a changed
JSON field, a changed PNG pixel or a changed byte of another file fail (exit 1, naming it); the
listed timing fields and paths under the two --root checkouts do not count. The files are written
here with OpenEXR, json and Pillow directly (not with the project's writers)."""
from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import OpenEXR
from PIL import Image

ROOT = Path(__file__).resolve().parents[2]
TOOL = ROOT / "tools" / "compare_runs.py"


def _write(d: Path, *, radiance=None, meta=None, png=None, tif=b"II*\x00data"):
    d.mkdir(parents=True, exist_ok=True)
    rad = np.linspace(0.0, 1.0, 12, dtype=np.float32).reshape(3, 4) if radiance is None else radiance
    chans = {"radiance.B1": rad, "radiance.B2": rad * 2, "id.ssmc_code": np.full((3, 4), np.nan, np.float32)}
    hdr = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage,
           "ssmc_metadata": json.dumps(meta or {"created_utc": "2026-01-01T00:00:00Z", "x": 1})}
    with OpenEXR.File(hdr, chans) as f:
        f.write(str(d / "radiance.exr"))
    doc = meta or {"created_utc": "2026-01-01T00:00:00Z", "render": {"passes": [{"seconds": 1.0, "bands": ["B1"]}]},
                   "scene": {"file": "/checkout_a/scenes/s.toml"}}
    (d / "render.json").write_text(json.dumps(doc))
    Image.fromarray(np.zeros((3, 4, 3), np.uint8) if png is None else png).save(d / "preview.png")
    (d / "radiance.tif").write_bytes(tif)


def _run(a, b, *extra):
    return subprocess.run([sys.executable, str(TOOL), str(a), str(b), *extra], capture_output=True, text=True)


def test_identical_folders_pass(tmp_path):
    _write(tmp_path / "a")
    shutil.copytree(tmp_path / "a", tmp_path / "b")
    p = _run(tmp_path / "a", tmp_path / "b")
    assert p.returncode == 0, p.stdout + p.stderr
    assert "radiance.exr: 3 channels bit-identical" in p.stdout


def test_one_ulp_in_one_channel_fails_naming_it(tmp_path):
    _write(tmp_path / "a")
    rad = np.linspace(0.0, 1.0, 12, dtype=np.float32).reshape(3, 4)
    rad[1, 2] = np.nextafter(rad[1, 2], np.float32(2.0))
    _write(tmp_path / "b", radiance=rad)
    p = _run(tmp_path / "a", tmp_path / "b")
    assert p.returncode == 1
    lines = [ln for ln in p.stdout.splitlines() if "channel" in ln]
    assert len(lines) == 2 and "radiance.B1: 1 of 12 px differ" in lines[0] and "radiance.B2: 1 of 12" in lines[1]


def test_json_png_and_bytes_differences_fail(tmp_path):
    _write(tmp_path / "a")
    meta = {"created_utc": "2026-01-01T00:00:00Z", "render": {"passes": [{"seconds": 1.0, "bands": ["B9"]}]},
            "scene": {"file": "/checkout_a/scenes/s.toml"}}
    png = np.zeros((3, 4, 3), np.uint8)
    png[0, 0, 1] = 1
    _write(tmp_path / "b", meta=meta, png=png, tif=b"II*\x00datb")
    p = _run(tmp_path / "a", tmp_path / "b")
    assert p.returncode == 1
    assert "render.passes[0].bands[0]: B1 != B9" in p.stdout
    assert "preview.png: DIFFERS" in p.stdout and "1 px differ" in p.stdout
    assert "radiance.tif: DIFFERS" in p.stdout


def test_timings_and_checkout_roots_do_not_count(tmp_path):
    _write(tmp_path / "a")
    shutil.copytree(tmp_path / "a", tmp_path / "b")
    doc = json.loads((tmp_path / "b" / "render.json").read_text())
    doc["created_utc"] = "2027-05-05T05:05:05Z"
    doc["render"]["passes"][0]["seconds"] = 9.5
    doc["scene"]["file"] = "/checkout_b/scenes/s.toml"
    (tmp_path / "b" / "render.json").write_text(json.dumps(doc))
    assert _run(tmp_path / "a", tmp_path / "b").returncode == 1          # the path differs
    p = _run(tmp_path / "a", tmp_path / "b", "--root", "/checkout_a", "/checkout_b")
    assert p.returncode == 0, p.stdout


def test_a_missing_folder_exits_2(tmp_path):
    assert _run(tmp_path / "nope", tmp_path).returncode == 2
