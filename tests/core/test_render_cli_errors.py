"""`render` with bad scene files: exit 2, one line naming the file, section and key; nothing written.

Runs the real command line in a subprocess (`python -m ssmc_addon render`); the scene is validated
before bpy is imported, so these run in the core tier."""
import os
import subprocess
import sys
import textwrap

import pytest

from ssmc_addon.core.files.paths import ROOT_DIR
from tests.flat_scene import GOOD

CASES = {
    "missing_dem": ("[terrain]\ndem = 'no_such_dem.tif'\ndefault_code = 4\n", "[terrain]", "'dem'"),
    "unknown_preset": (GOOD + "[sensor]\npreset = 'hyperspectral-9000'\n", "[sensor]", "'preset'"),
    "negative_samples": (GOOD + "[render]\nsamples = -1\n", "[render]", "'samples'"),
    "band_out_of_range": (GOOD + "[sensor]\nbands = [{name = 'far', center_um = 42.0, fwhm_um = 1.0}]\n",
                          "[sensor]", "'bands[0].center_um'"),
    "sun_below_horizon": ("[terrain]\ndefault_code = 4\n[sun]\nazimuth_deg = 90.0\nelevation_deg = -3.0\n",
                          "[sun]", "'elevation_deg'"),
    "night_time": ("[terrain]\ndefault_code = 4\n[sun]\nlatitude_deg = 33.2\nlongitude_deg = -98.2\n"
                   "time_utc = '2025-01-15T06:00:00Z'\n", "[sun]", "'time_utc'"),
    "unknown_ssmc_code": ("[terrain]\ndefault_code = 77777\n", "[terrain]", "'default_code'"),
    "unknown_key": (GOOD + "[render]\nzoom = 2\n", "[render]", "'zoom'"),
    # the deferred method needs band-independent light transport (no terrain bounces)
    "deferred_with_bounces": (GOOD + "[render]\nmethod = 'deferred'\nmax_bounces = 2\n", "[render]", "'method'"),
    "unknown_method": (GOOD + "[render]\nmethod = 'fast'\n", "[render]", "'method'"),
    "deferred_with_ao": (GOOD + "[render]\nmethod = 'deferred'\nsky_view = 'ao'\n", "[render]", "'sky_view'"),
}


def test_render_out_is_a_file_exits_2(tmp_path):
    scene = tmp_path / "ok.toml"
    scene.write_text(textwrap.dedent(GOOD))
    out = tmp_path / "out"
    out.write_text("not a directory")
    p = subprocess.run([sys.executable, "-m", "ssmc_addon", "render", str(scene), "--out", str(out)],
                       cwd=ROOT_DIR, capture_output=True, text=True, timeout=120,
                       env=dict(os.environ, PYTHONNOUSERSITE="1"))
    assert p.returncode == 2 and "--out" in p.stderr and out.read_text() == "not a directory"


@pytest.mark.parametrize("case", sorted(CASES))
def test_render_bad_scene_exits_2_and_writes_nothing(tmp_path, case):
    text, section, key = CASES[case]
    scene = tmp_path / "bad.toml"
    scene.write_text(textwrap.dedent(text))
    out = tmp_path / "out"
    env = dict(os.environ, PYTHONNOUSERSITE="1")
    p = subprocess.run([sys.executable, "-m", "ssmc_addon", "render", str(scene), "--out", str(out)],
                       cwd=ROOT_DIR, capture_output=True, text=True, env=env, timeout=120)
    assert p.returncode == 2, p.stderr
    lines = [ln for ln in p.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1, p.stderr
    assert str(scene) in lines[0] and section in lines[0] and key in lines[0], lines[0]
    assert not out.exists()
    assert sorted(x.name for x in tmp_path.iterdir()) == ["bad.toml"]
