"""Issue #12 fault test: renders and terrain imports killed with SIGKILL leave the previous outputs
intact (byte-identical) and no stray temporary file once the next run has started.

- publication (core.files.atomic.OutputRun.publish): a child process publishes a new output set and
  SIGKILLs itself just before or just after each of its renames (every point, not a sample), and
  the recovery of such a publication is itself killed at each of its renames;
- render (`python -m ssmc_addon render`, tiny flat scene): killed at seeded random moments;
- import-terrain (scenes/synthetic DEM): killed at seeded random moments, and just before the
  rename of the saved .blend.
After each kill the next run's first step (`atomic.recover_output_dir`, what `output_run` does
under the lock) must restore the previous set byte for byte (or, killed after the commit, leave the
complete new set); a final real run must succeed and leave nothing hidden in the output folder,
nothing beside it, and nothing in the (private) system temporary folder."""
from __future__ import annotations

import json
import os
import random
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from ssmc_addon.core.files import atomic, outputs
from ssmc_addon.core.files.paths import ROOT_DIR, SCENES_DIR

pytestmark = pytest.mark.slow

SCENE = """
    [terrain]
    default_code = 4
    [sun]
    azimuth_deg = {az}
    elevation_deg = 50.0
    [sensor]
    preset = "multispectral"
    [camera]
    resolution = [16, 16]
    gsd_m = 1.0
    [render]
    samples = 2
"""
NAMES = ["preview.png", "radiance.exr", "render.json", "render.stac.json"]   # STAC Item: issue #29
PUBLISH_NAMES = ["preview.png", "radiance.exr", "render.json"]    # write_outputs without gis=


def env_for(tmp_path) -> dict:
    sys_tmp = tmp_path / "systmp"
    sys_tmp.mkdir(exist_ok=True)
    return dict(os.environ, PYTHONNOUSERSITE="1", TMPDIR=str(sys_tmp))


def snapshot(d: Path) -> dict:
    return {p.name: p.read_bytes() for p in sorted(d.iterdir())}


def no_strays(tmp_path, out: Path, top: set) -> None:
    assert [p.name for p in out.iterdir() if p.name.startswith(".")] == []
    assert {p.name for p in tmp_path.iterdir()} == top
    assert list((tmp_path / "systmp").iterdir()) == []


def consistent(out: Path, names=None) -> None:
    """render.json present -> the complete set of one run (the EXR header is the same document).
    names: the set's files (default NAMES, a render's)."""
    if (out / "render.json").exists():
        assert sorted(p.name for p in out.iterdir() if not p.name.startswith(".")) == (names or NAMES)
        _c, _h, meta = outputs.read_exr(out / "radiance.exr")
        assert json.loads((out / "render.json").read_text()) == meta


# --- publication: every rename ------------------------------------------------------------------------

#: child-program lines: `wrap(real)` counts the calls of `real` in calls[0] and SIGKILLs this process
#: just before or just after call k (k, when set by the program before wrapping)
_KILL_AT_CALL = r"""calls = [0]
def wrap(real):
    def f(a, b, *args, **kw):
        calls[0] += 1
        if calls[0] == k and when == "before":
            os.kill(os.getpid(), signal.SIGKILL)
        r = real(a, b, *args, **kw)
        if calls[0] == k and when == "after":
            os.kill(os.getpid(), signal.SIGKILL)
        return r
    return f
"""

_PUBLISH_CHILD = r"""
import os, signal, sys
sys.path.insert(0, sys.argv[1])
import numpy as np
from ssmc_addon.core.files import outputs
out, k, when, value = sys.argv[2], int(sys.argv[3]), sys.argv[4], float(sys.argv[5])
gis = None
if sys.argv[6] == "gis":       # issue #29: the COG and STAC Item in the same publication
    from ssmc_addon.core.files.cog import Georef
    gis = {"georef": Georef(crs="EPSG:32616", epsg=32616, geographic=False, x_ul=5e5, y_ul=4e6, sx=1.0, sy=1.0,
                            shape=(4, 4), mode="image_grid", note="test"), "reason": "test", "datetime_utc": None}
""" + _KILL_AT_CALL + r"""os.rename, os.replace = wrap(os.rename), wrap(os.replace)
bands = [{"name": "a", "center_um": 0.5, "fwhm_um": 0.01}, {"name": "b", "center_um": 0.6, "fwhm_um": 0.01}]
meta = {"scene": {"hash": str(value)}, "bands": bands, "versions": {"ssmc_addon": "test"},
        "created_utc": "2026-01-01T00:00:00Z"}
outputs.write_outputs(out, {"exr": "radiance.exr", "json": "render.json", "preview": "preview.png"},
                      radiance=np.full((4, 4, 2), value), band_names=["a", "b"], layers={}, metadata=meta,
                      preview_rgb8=np.full((4, 4, 3), int(value) % 256, np.uint8), gis=gis)
print("calls", calls[0])
"""


def _publish(out, k, when, value, gis="none"):
    return subprocess.run([sys.executable, "-c", _PUBLISH_CHILD, str(ROOT_DIR), str(out), str(k), when, str(value),
                           gis], capture_output=True, text=True, timeout=120)


@pytest.mark.parametrize("gis", ["none", "gis"])
def test_kill_at_every_rename_of_a_publication(tmp_path, gis):
    out = tmp_path / "out"
    names = PUBLISH_NAMES if gis == "none" else sorted(PUBLISH_NAMES + ["radiance.tif", "render.stac.json"])
    for _ in range(2):                                 # the previous set (twice: count the renames
        r = _publish(out, 0, "never", 1.0, gis)        # of a publication over an existing set)
        assert r.returncode == 0, r.stderr
    n = int(r.stdout.split()[-1])
    assert n >= 1 + 2 * len(names)                     # journal + each old aside + each new in
    previous = snapshot(out)
    for k in range(1, n + 1):
        for when in ("before", "after"):
            r = _publish(out, k, when, 2.0, gis)
            assert r.returncode == -signal.SIGKILL, (k, when, r.stderr)
            consistent(out, names)                     # even before recovery: never a mixed set
            atomic.recover_output_dir(out)
            now = snapshot(out)
            if (k, when) == (n, "after"):              # killed after the commit: the new set, complete
                assert now != previous and sorted(now) == names
                consistent(out, names)
                r = _publish(out, 0, "never", 1.0, gis)   # back to the previous content for the next point
                previous = snapshot(out)
            else:
                assert now == previous, (k, when)
            assert [p.name for p in out.iterdir() if p.name.startswith(".")] == []


_RECOVER_CHILD = r"""
import os, signal, sys
sys.path.insert(0, sys.argv[1])
from ssmc_addon.core.files import atomic
k, when = int(sys.argv[3]), sys.argv[4]
""" + _KILL_AT_CALL + r"""os.replace = wrap(os.replace)
atomic.recover_output_dir(sys.argv[2])
print("calls", calls[0])
"""


def test_a_recovery_killed_itself_is_finished_by_the_next_one(tmp_path):
    """The roll back is idempotent: kill the recovery at each of its renames, recover again."""
    out = tmp_path / "out"
    for _ in range(2):
        assert _publish(out, 0, "never", 1.0).returncode == 0
    previous = snapshot(out)
    k = 0
    while True:
        k += 1
        # a publication killed with the new EXR in and the old preview aside (the 5th rename)
        assert _publish(out, 5, "after", 2.0).returncode == -signal.SIGKILL
        r = subprocess.run([sys.executable, "-c", _RECOVER_CHILD, str(ROOT_DIR), str(out), str(k), "before"],
                           capture_output=True, text=True, timeout=120)
        if r.returncode == 0:                       # fewer than k renames: every point was tried
            assert snapshot(out) == previous
            break
        assert r.returncode == -signal.SIGKILL, r.stderr
        atomic.recover_output_dir(out)
        assert snapshot(out) == previous, k
    assert k > 2


# --- a real render killed at random moments ------------------------------------------------------

def _render_cmd(scene, out):
    return [sys.executable, "-m", "ssmc_addon", "render", str(scene), "--out", str(out)]


def test_render_killed_at_random_moments(tmp_path):
    s1, s2 = tmp_path / "a.toml", tmp_path / "b.toml"
    s1.write_text(textwrap.dedent(SCENE.format(az=135.0)))
    s2.write_text(textwrap.dedent(SCENE.format(az=200.0)))
    out = tmp_path / "out"
    env = env_for(tmp_path)
    t = time.perf_counter()
    p = subprocess.run(_render_cmd(s1, out), cwd=ROOT_DIR, env=env, capture_output=True, text=True, timeout=300)
    total = time.perf_counter() - t
    assert p.returncode == 0, p.stderr
    previous = snapshot(out)
    rng = random.Random(12)
    for delay in sorted(rng.uniform(0.2, total) for _ in range(3)):
        child = subprocess.Popen(_render_cmd(s2, out), cwd=ROOT_DIR, env=env, stdout=subprocess.DEVNULL,
                                 stderr=subprocess.DEVNULL)
        time.sleep(delay)
        child.kill()
        child.wait()
        consistent(out)
        atomic.recover_output_dir(out)            # the next run's first step
        now = snapshot(out)
        if now != previous:                       # only if the kill came after the commit
            consistent(out)
            previous = now
    p = subprocess.run(_render_cmd(s1, out), cwd=ROOT_DIR, env=env, capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr
    consistent(out)
    no_strays(tmp_path, out, {"a.toml", "b.toml", "out", "systmp"})


# --- import-terrain killed ----------------------------------------------------------------------------

def _import_cmd(out, name):
    return [sys.executable, "-m", "ssmc_addon", "import-terrain", str(SCENES_DIR / "synthetic" / "dem.asc"),
            "--out", str(out), "--overwrite", "--name", name]


_KILL_BEFORE_RENAME = r"""
import os, signal, sys
sys.path.insert(0, sys.argv[1])
real = os.replace
def replace(a, b, *args, **kw):
    if str(b).endswith(".blend"):
        os.kill(os.getpid(), signal.SIGKILL)     # the temporary .blend is complete, not renamed
    return real(a, b, *args, **kw)
os.replace = replace
from ssmc_addon.cli import main
sys.exit(main(sys.argv[2:]))
"""


def _blend_object_names(path):
    import bpy
    bpy.ops.wm.open_mainfile(filepath=str(path))
    return sorted(o.name for o in bpy.data.objects)


def test_import_terrain_killed_at_random_moments_and_before_the_rename(tmp_path):
    out = tmp_path / "t.blend"
    env = env_for(tmp_path)
    t = time.perf_counter()
    p = subprocess.run(_import_cmd(out, "first"), cwd=ROOT_DIR, env=env, capture_output=True, text=True,
                       timeout=300)
    total = time.perf_counter() - t
    assert p.returncode == 0, p.stderr
    previous = out.read_bytes()
    p = subprocess.run([sys.executable, "-c", _KILL_BEFORE_RENAME, str(ROOT_DIR), *_import_cmd(out, "second")[3:]],
                       cwd=ROOT_DIR, env=env, capture_output=True, text=True, timeout=300)
    assert p.returncode == -signal.SIGKILL, p.stderr
    assert out.read_bytes() == previous
    assert [q.name for q in tmp_path.iterdir() if ".tmp.blend" in q.name]      # the kill left one
    rng = random.Random(7)
    for delay in sorted(rng.uniform(0.2, total) for _ in range(3)):
        child = subprocess.Popen(_import_cmd(out, "second"), cwd=ROOT_DIR, env=env, stdout=subprocess.DEVNULL,
                                 stderr=subprocess.DEVNULL)
        time.sleep(delay)
        child.kill()
        child.wait()
        if out.read_bytes() != previous:          # killed after the rename: the complete new file
            assert _blend_object_names(out) == ["second"]
            previous = out.read_bytes()
    p = subprocess.run(_import_cmd(out, "third"), cwd=ROOT_DIR, env=env, capture_output=True, text=True,
                       timeout=300)
    assert p.returncode == 0, p.stderr
    assert sorted(q.name for q in tmp_path.iterdir()) == ["systmp", "t.blend"]     # no .tmp.blend, no lock
    assert list((tmp_path / "systmp").iterdir()) == []
    assert _blend_object_names(out) == ["third"]
