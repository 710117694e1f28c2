"""Hardening round 5, item 1 (render's share): the scene file itself was not among the inputs an
output may not replace. Its suffix is not checked (a TOML scene may be called anything), so a scene
called render.json in --out was replaced by the render's metadata: now exit 2 naming both, before
rendering (core.files.outputs.check_scene_outputs_spare_inputs, from the render command and run_tiled)."""
import os
import subprocess
import sys
from pathlib import Path

import pytest

pytestmark = pytest.mark.blender


def _render(root, scene, out):
    env = dict(os.environ, PYTHONNOUSERSITE="1", PYTHONPATH=str(root))
    return subprocess.run([sys.executable, "-m", "ssmc_addon", "render", str(scene), "--out", str(out)],
                          capture_output=True, text=True, env=env, timeout=600)


def test_render_never_replaces_its_scene_file(tmp_path):
    root = Path(__file__).resolve().parents[2]
    out = tmp_path / "out"
    out.mkdir()
    text = (root / "scenes" / "jacksboro.toml").read_text()
    text = text.replace("jacksboro/dem.tif", str(root / "scenes" / "jacksboro" / "dem.tif"))
    text = text.replace("jacksboro/classmap.tif", str(root / "scenes" / "jacksboro" / "classmap.tif"))
    text = text.replace("resolution = [256, 272]", "resolution = [32, 34]")
    scene = out / "render.json"                      # a TOML scene under the metadata's default name
    scene.write_text(text)
    r = _render(root, scene, out)
    assert r.returncode == 2, r.stderr
    line = r.stderr.strip().splitlines()
    assert len(line) == 1 and f"SCENE ({scene})" in line[0] and "[output] json" in line[0], r.stderr
    assert scene.read_text() == text
    assert sorted(p.name for p in out.iterdir()) == ["render.json"]
    # the same scene under another name renders into that folder (the check refuses only the clash)
    other = out / "jacksboro_small.toml"
    scene.rename(other)
    r = _render(root, other, out)
    assert r.returncode == 0, r.stderr
    assert other.read_text() == text and (out / "render.json").is_file()
