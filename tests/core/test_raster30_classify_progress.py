"""`classify --tiles` keeps a per-run progress history as `render --tiles` does (issue #30 item 5,
the classify side): each run creates its own DIR/classify-tiles/progress/run-NNNN-<UTC>-<pid>.json
(core.scale.scaleout.ProgressLog, the render's helper) and never writes another run's file, so a tiled
render's progress file in the same output folder and an earlier classify run's file survive.

The image is a raster-method render (no bpy) of the tests/scaleout_scene.py scene (32 x 32 px); the
render's progress file is made by the helper a tiled render uses (core.scale.scaleout.ProgressLog in
DIR/tiles), with a tiled render's fields."""
from __future__ import annotations

import json
import os
import subprocess
import sys

from ssmc_addon.core.files.paths import ROOT_DIR
from ssmc_addon.core.scale.scaleout import ProgressLog
from tests.scaleout_scene import make_scene

import distributed  # noqa: F401  (pinned test dependency: missing fails, never skips)


def _cli(*args):
    return subprocess.run([sys.executable, "-m", "ssmc_addon", *map(str, args)], cwd=ROOT_DIR, capture_output=True,
                          text=True, timeout=600, env={**os.environ, "PYTHONNOUSERSITE": "1"})


def test_classify_tiles_progress_per_run_and_a_render_progress_file_survives(tmp_path):
    out = tmp_path / "out"
    r = _cli("render", make_scene(tmp_path / "s", n=32, extra='method = "auto"\n'), "--out", out)
    assert r.returncode == 0, r.stderr
    (out / "tiles").mkdir()
    render_log = ProgressLog(out / "tiles")                 # as core.scale.scaleout.run_tiled makes it
    render_log.write({"run": render_log.name, "earlier_runs": [], "total": 4, "done": 4, "status": "done",
                      "tiles": {}})
    render_bytes = render_log.path.read_bytes()
    runs = []
    for k in range(2):
        c = _cli("classify", out / "radiance.exr", "--out", out, "--tiles", "2x2", "--local-workers", "1",
                 "--codes", "4,5,11", "--snr", "100")
        assert c.returncode == 0, c.stderr
        files = sorted((out / "classify-tiles" / "progress").iterdir())
        assert len(files) == k + 1
        runs.append(files[-1])
        if k == 0:
            first_bytes = files[0].read_bytes()
    assert not (out / "classify-tiles" / "progress.json").exists()
    assert render_log.path.read_bytes() == render_bytes                   # the render's file survives
    assert runs[0].read_bytes() == first_bytes                            # the first classify run's too
    p0, p1 = (json.loads(p.read_text()) for p in runs)
    assert p0["run"] == runs[0].name and p0["status"] == "done" and p0["done"] == 4 and p0["skipped"] == 0
    assert p1["earlier_runs"] == [runs[0].name] and p1["status"] == "done" and p1["skipped"] == 4
    assert runs[0].name.startswith("run-0001-") and runs[1].name.startswith("run-0002-")
    summary = json.loads((out / "summary.json").read_text())
    assert summary["tiled"]["progress"]["run"] == runs[1].name
