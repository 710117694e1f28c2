"""Raster tiles of `render --tiles` (`[render] method = "raster"`, core.scale.rastertiles) with a worker
killed mid-tile, and with the whole command killed and then run again (issue #30's follow-ups): the
mosaic's EXR channels bit-equal to the untiled raster render, no half-written tile folder adopted,
nothing left in the output folder but what the command publishes (the mosaic set and `tiles/`:
the tile folders and the progress files), and the attempts counted as docs/scaleout.md says.

The kill is deterministic, not timed (as tests/core/test_scalemtn_raster_tiles.py): the tiled job runs
in a driver process of its own (`python -c`, `scaleout.run_tiled` as the command line calls it, with
the raster tiler of this module: core.scale.rastertiles.RasterTiler whose task holds one tile). That
tile's first attempt writes its whole attempt folder (EXR + render.json, `render_raster_tile`), writes
its worker's pid to a hold file and waits there, before the rename that would commit it; the test then
SIGKILLs that worker (or the driver's whole process group). Every other attempt, and the re-run, is
the plain raster task (`run_raster_tile`). A raster tile runs inside its Dask worker (no subprocess),
so a killed worker is the tile's writer killed: its attempt folder stays behind.

Before (main, 7c96ff8): the killed worker's attempt folder `tiles/.<key>.~<pid>-<host>~.tmp` stayed in
the output folder after the job had finished and published its mosaic (only the next job's start
removed it: core.files.atomic.cleanup_stale_temps)."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from ssmc_addon.core.files.outputs import read_exr
from ssmc_addon.core.files.paths import ROOT_DIR
from ssmc_addon.core.scale import rastertiles, scaleout
from tests.scaleout_scene import make_scene, progress_runs

import distributed  # noqa: F401  (pinned test dependency: missing fails, never skips)

pytestmark = pytest.mark.slow
N = 128                       # posts a side (1 m): 2 x 2 tiles of 64 posts
VICTIM = "tile-001-000"       # the held tile (north-east)
#: what the mosaic publishes with the default [output] products (3 bands: no ENVI cube)
PUBLISHED = ["preview.png", "radiance.exr", "radiance.tif", "render.json", "render.stac.json", "tiles"]


def _env():
    return dict(os.environ, PYTHONPATH=str(ROOT_DIR))


def _held_task(spec, area):
    """The raster tile task (rastertiles.run_raster_tile); for the spec that names a hold file, its
    first attempt stops after writing its attempt folder in full, before the commit, and waits up
    to 120 s to be killed (module doc)."""
    hold = spec.get("hold")
    if not hold:
        return rastertiles.run_raster_tile(spec, area)
    plain = rastertiles.render_raster_tile

    def render_then_hold(spec_, area_, folder):
        paths = plain(spec_, area_, folder)          # the attempt folder: EXR + render.json, not renamed
        try:
            with open(hold, "x") as f:               # the first attempt only
                f.write(f"{os.getpid()} {folder}")
            t0 = time.monotonic()
            while time.monotonic() - t0 < 120.0:
                time.sleep(0.1)
        except FileExistsError:
            pass
        return paths
    rastertiles.render_raster_tile = render_then_hold    # in this worker process, for this task
    try:
        return rastertiles.run_raster_tile(spec, area)
    finally:
        rastertiles.render_raster_tile = plain


class HeldRasterTiler(rastertiles.RasterTiler):
    """rastertiles.RasterTiler whose VICTIM tile's spec names the hold file (os.environ SSMC_TEST_HOLD)."""

    @staticmethod
    def spec(plan, tile, scene_path, overrides, tiles_dir):
        s = rastertiles.raster_tile_spec(plan, tile, scene_path, overrides, tiles_dir)
        return dict(s, hold=os.environ["SSMC_TEST_HOLD"] if tile.name == VICTIM else None)

    task = staticmethod(_held_task)


def driver(scene, out):
    """The tiled job with the held tiler (what cli.cmd_render calls, tilers= this module's)."""
    import cloudpickle
    cloudpickle.register_pickle_by_value(sys.modules[__name__])     # the task travels by value
    scaleout.run_tiled(scene, out, "2x2", local_workers=2, tilers=(HeldRasterTiler,))


def _start_driver(scene, out, hold):
    code = (f"import sys; sys.path.insert(0, {str(ROOT_DIR)!r})\n"
            "import tests.core.test_tiles7_raster_kill as T\n"
            "T.driver(sys.argv[1], sys.argv[2])\n")
    return subprocess.Popen([sys.executable, "-c", code, str(scene), str(out)], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env=dict(_env(), SSMC_TEST_HOLD=str(hold)),
                            start_new_session=True)


def _wait_for_hold(job, hold, timeout=240.0):
    """(pid of the worker holding the tile, its attempt folder) once the hold file is written."""
    t0 = time.monotonic()
    while True:
        text = hold.read_text() if hold.exists() else ""
        if text.strip():
            pid, folder = text.split(" ", 1)
            return int(pid), Path(folder)
        if job.poll() is not None:
            raise AssertionError(f"the job ended before the tile was held: {job.communicate()[1][-3000:]}")
        assert time.monotonic() - t0 < timeout, "the held tile never started"
        time.sleep(0.05)


def _progress_done(out, n) -> bool:
    """The running job's progress file counts n tiles done (it is rewritten atomically)."""
    d = out / "tiles" / "progress"
    files = sorted(d.glob("run-*.json")) if d.is_dir() else []
    if not files:
        return False
    doc = json.loads(files[-1].read_text() or "{}")
    return doc.get("done", 0) >= n


def _render(*args, timeout=600):
    return subprocess.run([sys.executable, "-m", "ssmc_addon", "render", *map(str, args)], capture_output=True,
                          text=True, env=_env(), timeout=timeout)


def _untiled(tmp_path):
    scene = make_scene(tmp_path / "s", n=N, extra='method = "raster"\n')
    r = _render(scene, "--out", tmp_path / "u")
    assert r.returncode == 0, r.stderr
    ch, _h, _m = read_exr(tmp_path / "u" / "radiance.exr")
    return scene, ch


def _assert_equal_to_untiled(ch_u, out):
    ch_t, _h, _m = read_exr(out / "radiance.exr")
    assert sorted(ch_t) == sorted(ch_u) and "geometry.sky_view" in ch_t
    for n in ch_u:
        np.testing.assert_array_equal(ch_t[n], ch_u[n], err_msg=n)       # bit for bit (NaN where NaN)


def _assert_only_published(out, plan):
    """The output folder holds the mosaic set and tiles/ only; tiles/ the 4 tile folders (each with its
    attempt.json and render.json) and progress/; no attempt folder, run folder or lock."""
    assert sorted(p.name for p in out.iterdir()) == PUBLISHED
    keys = sorted(t["key"] for t in plan["tiles"])
    assert sorted(p.name for p in (out / "tiles").iterdir()) == sorted(keys + ["progress"])
    for k in keys:
        assert (out / "tiles" / k / "render.json").is_file() and (out / "tiles" / k / "attempt.json").is_file()


def test_raster_tiles_with_a_worker_killed_mid_tile_equal_the_untiled_render(tmp_path):
    scene, ch_u = _untiled(tmp_path)
    out, hold = tmp_path / "t", tmp_path / "held-by"
    job = _start_driver(scene, out, hold)
    try:
        killed, attempt_dir = _wait_for_hold(job, hold)
        assert attempt_dir.parent == out / "tiles" and (attempt_dir / "render.json").is_file()
        assert attempt_dir.name.startswith(".ssmc-tile-") and attempt_dir.name.endswith(".tmp")
        os.kill(killed, signal.SIGKILL)
        _stdout, stderr = job.communicate(timeout=300)
    finally:
        if job.poll() is None:
            os.killpg(job.pid, signal.SIGKILL)
    assert job.returncode == 0, stderr
    _assert_equal_to_untiled(ch_u, out)
    meta = json.loads((out / "render.json").read_text())
    plan = meta["tiled"]["plan"]
    assert plan["method"] == "raster" and plan["grid"] == [2, 2]
    # the killed attempt's complete-but-uncommitted folder is not the tile, and is gone (was: left behind)
    assert not attempt_dir.exists()
    _assert_only_published(out, plan)
    key = next(t["key"] for t in plan["tiles"] if t["name"] == VICTIM)
    [(_name, prog)] = progress_runs(out)
    assert prog["status"] == "done" and prog["done"] == prog["total"] == 4 and prog["skipped"] == 0
    # docs/scaleout.md "Outputs": a done tile's attempts - 1 (used) - duplicates are failed; the
    # killed worker's is the only failed one (the hold is the first attempt of that tile only)
    assert prog["tiles"][key]["attempts"] == 2 and prog["tiles"][key]["worker_pid"] != killed
    assert prog["failed_attempts"] == 1 and prog["duplicate_successes"] == 0
    assert all(t["attempts"] == 1 for k, t in prog["tiles"].items() if k != key)
    used = json.loads((out / "tiles" / key / "attempt.json").read_text())["attempt"]
    assert used == prog["tiles"][key]["attempt_used"] and used.split(".")[1] != str(killed)
    assert meta["tiled"]["progress"]["failed_attempts"] == 1


def test_raster_tiles_whole_command_killed_then_rerun_resumes_and_equals_the_untiled_render(tmp_path):
    scene, ch_u = _untiled(tmp_path)
    out, hold = tmp_path / "t", tmp_path / "held-by"
    job = _start_driver(scene, out, hold)
    try:
        _killed, attempt_dir = _wait_for_hold(job, hold)
        t0 = time.monotonic()               # the other worker does the other 3 tiles meanwhile
        while not _progress_done(out, 3):
            assert time.monotonic() - t0 < 240, "the other tiles were not done"
            time.sleep(0.1)
    finally:
        os.killpg(job.pid, signal.SIGKILL)  # the driver and its cluster: the whole command
        job.communicate(timeout=60)
    assert attempt_dir.is_dir() and not (out / "render.json").exists()      # killed before any mosaic
    committed = sorted(p.name for p in (out / "tiles").iterdir() if p.name.startswith("ssmc-tile-"))
    assert len(committed) == 3
    stamp = {k: (out / "tiles" / k / "radiance.exr").stat().st_mtime_ns for k in committed}
    # the re-run: the plain command line (no hold)
    r = _render(scene, "--out", out, "--tiles", "2x2", "--local-workers", "2")
    assert r.returncode == 0, r.stderr
    assert "3 of 4 tiles done already; 1 to render" in r.stderr
    _assert_equal_to_untiled(ch_u, out)
    meta = json.loads((out / "render.json").read_text())
    plan = meta["tiled"]["plan"]
    _assert_only_published(out, plan)                # the killed run's attempt, run folder and lock: gone
    assert not attempt_dir.exists()
    for k in committed:                              # the earlier run's tiles reused, not rendered again
        assert (out / "tiles" / k / "radiance.exr").stat().st_mtime_ns == stamp[k]
    key = next(t["key"] for t in plan["tiles"] if t["name"] == VICTIM)
    assert key not in committed
    [(first_name, first), (second_name, second)] = progress_runs(out)
    # the killed run's file: its last state (running, 3 tiles done, no failure counted: the held
    # attempt's marks went with its run folder); the re-run's: 3 skipped, the held tile rendered once
    assert first["status"] == "running" and first["done"] == 3 and first["failed_attempts"] == 0
    assert second["status"] == "done" and second["earlier_runs"] == [first_name]
    assert second["skipped"] == 3 and second["done"] == 4 and second["failed_attempts"] == 0
    assert second["tiles"][key]["attempts"] == 1
    assert sorted(second["tiles"]) == sorted(t["key"] for t in plan["tiles"])
    used = json.loads((out / "tiles" / key / "attempt.json").read_text())["attempt"]
    assert used == second["tiles"][key]["attempt_used"]
    assert second_name.startswith("run-0002-") and meta["tiled"]["progress"]["run"] == second_name
