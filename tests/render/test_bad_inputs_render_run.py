"""Issue #12 catalogue, the render-side items that need Blender or a real render (the scene-file
items are in tests/core/test_bad_inputs_render.py): the output folder's lock (item 2), a run's
private folder and the cleanup of what dead runs left (item 3), the size estimate printed (item 5),
and Cycles' OSL compile leaving nothing in the temporary folder (item 19). Renders run through the
real command line (`python -m ssmc_addon render`) in a subprocess with a private TMPDIR, into
tmp_path; tiny flat scenes (8 x 8 px, 1 sample)."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import tempfile
import textwrap
import time
from pathlib import Path

import pytest

from ssmc_addon.core.files import atomic, outputs
from ssmc_addon.core.files.paths import ROOT_DIR

SCENE = """
    [terrain]
    default_code = 4
    [sun]
    azimuth_deg = 135.0
    elevation_deg = 50.0
    [sensor]
    preset = "{preset}"
    [camera]
    resolution = [{res}, {res}]
    gsd_m = 1.0
    [render]
    samples = {samples}
    seed = {seed}
    method = "{method}"
"""
NAMES = ("preview.png", "radiance.exr", "render.json", "render.stac.json")   # STAC Item: issue #29


def scene_file(tmp_path, name="s.toml", *, preset="rgb", res=8, samples=1, seed=0, method="auto") -> Path:
    p = tmp_path / name
    p.write_text(textwrap.dedent(SCENE.format(preset=preset, res=res, samples=samples, seed=seed, method=method)))
    return p


def env_for(tmp_path) -> dict:
    sys_tmp = tmp_path / "systmp"
    sys_tmp.mkdir(exist_ok=True)
    return dict(os.environ, PYTHONNOUSERSITE="1", TMPDIR=str(sys_tmp))


def render(tmp_path, scene, out, *extra, timeout=300):
    return subprocess.run([sys.executable, "-m", "ssmc_addon", "render", str(scene), "--out", str(out), *extra],
                          cwd=ROOT_DIR, capture_output=True, text=True, env=env_for(tmp_path), timeout=timeout)


def snapshot(out: Path) -> dict:
    return {p.name: p.read_bytes() for p in sorted(out.iterdir())}


def assert_clean(tmp_path, out, expect_top=("out", "s.toml", "systmp")):
    """Only the outputs in out, nothing hidden; nothing new beside it; the system temp empty."""
    assert sorted(p.name for p in out.iterdir()) == list(NAMES), sorted(p.name for p in out.iterdir())
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(expect_top)
    assert list((tmp_path / "systmp").iterdir()) == []


def json_matches_exr(out: Path) -> None:
    """render.json and the EXR are from one run: the EXR header carries the same document."""
    _ch, _hdr, meta = outputs.read_exr(out / "radiance.exr")
    assert json.loads((out / "render.json").read_text()) == meta


# --- item 2: lock -----------------------------------------------------------------------------------

@pytest.mark.slow
def test_second_writer_gets_exit_2_naming_folder_and_owner_pid(tmp_path):
    scene = scene_file(tmp_path)
    out = tmp_path / "out"
    assert render(tmp_path, scene, out).returncode == 0
    before = snapshot(out)
    with atomic.dir_lock(out, what="render"):     # a live owner: this test process
        p = render(tmp_path, scene, out)
        assert p.returncode == 2, p.stderr
        last = p.stderr.strip().splitlines()[-1]
        assert str(out) in last and f"pid {os.getpid()}" in last and "'--out'" in last, last
        assert "Traceback" not in p.stderr
    assert snapshot(out) == before
    assert_clean(tmp_path, out)


@pytest.mark.slow
def test_concurrent_renders_one_set_from_one_run_never_a_crash(tmp_path):
    """Three renders started together into one folder: each exits 0 or 2 (never 1: no
    FileNotFoundError in publish), at least one is refused (they reach the lock within a fraction of
    a second of one another and each holds it for its 4 passes), and the folder ends with
    render.json beside its own EXR."""
    out = tmp_path / "out"
    scenes = [scene_file(tmp_path, f"s{k}.toml", preset="multispectral", res=32, samples=4, seed=k)
              for k in range(3)]
    procs = [subprocess.Popen([sys.executable, "-m", "ssmc_addon", "render", str(s), "--out", str(out)],
                              cwd=ROOT_DIR, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                              env=env_for(tmp_path)) for s in scenes]
    res = [(p.wait(timeout=300), p.communicate()[1]) for p in procs]
    assert all(rc in (0, 2) for rc, _ in res), res
    assert any(rc == 0 for rc, _ in res) and any(rc == 2 for rc, _ in res), res
    for rc, err in res:
        if rc == 2:
            assert "another render is writing to this folder" in err and str(out) in err, err
    json_matches_exr(out)
    assert_clean(tmp_path, out, expect_top=("out", "s0.toml", "s1.toml", "s2.toml", "systmp"))


# --- item 3: leftovers of dead runs, private folders, signals --------------------------------------

def _dead_pid() -> int:
    p = subprocess.Popen([sys.executable, "-c", "pass"])
    p.wait()
    return p.pid


@pytest.mark.slow
def test_leftovers_of_dead_runs_are_removed_by_the_next_render_untagged_names_kept(tmp_path):
    scene = scene_file(tmp_path)
    out = tmp_path / "out"
    out.mkdir()
    dead = atomic.owner_tag(_dead_pid())
    (out / atomic.LOCK_NAME).write_text(json.dumps({"pid": _dead_pid(), "host": __import__("socket").gethostname(),
                                                    "started_utc": "2026-01-01T00:00:00Z"}))
    (out / f".radiance.exr.{dead}x1.tmp").write_bytes(b"partial exr" * 1000)
    (out / f".ssmc-run.{dead}x2.tmp" / "ssmc_render_x" / "sub").mkdir(parents=True)
    legacy = out / ".render.json.abcd1234.tmp"           # no owner tag: may be the user's (issue #25 item 1)
    legacy.write_text("{")
    old = time.time() - 7200
    os.utime(legacy, (old, old))
    sys_tmp = tmp_path / "systmp"
    sys_tmp.mkdir()
    (sys_tmp / f"ssmc_render_{dead}x3.tmp").mkdir()      # a killed render's pass folder
    (sys_tmp / f"ssmc_cli_{dead}x5.tmp" / "blender_Ab12Cd").mkdir(parents=True)   # bpy's session folder
    (sys_tmp / f"ssmc_osl_{dead}x4.tmp" / "tmpab.oso").mkdir(parents=True)
    (sys_tmp / "ssmc_render_k2j3h4g5").mkdir()           # an older version's (TemporaryDirectory)
    os.utime(sys_tmp / "ssmc_render_k2j3h4g5", (old, old))
    p = render(tmp_path, scene, out)
    assert p.returncode == 0, p.stderr
    assert "ssmc render: estimate" in p.stderr and "GiB peak" in p.stderr       # item 5: printed
    json_matches_exr(out)
    # names without the owner tag are never removed, whatever their age (issue #25 item 1): they
    # stay byte for byte; everything the dead owners left is gone
    assert legacy.read_text() == "{" and (sys_tmp / "ssmc_render_k2j3h4g5").is_dir()
    legacy.unlink()
    (sys_tmp / "ssmc_render_k2j3h4g5").rmdir()
    assert_clean(tmp_path, out)


@pytest.mark.slow
def test_signal_mid_render_is_a_clean_exit(tmp_path):
    """SIGTERM (and SIGINT) in the middle of the passes: exit 128 + signal, previous outputs
    byte-identical, no run folder, lock or pass folder left, system temp empty."""
    scene = scene_file(tmp_path)
    out = tmp_path / "out"
    assert render(tmp_path, scene, out).returncode == 0
    before = snapshot(out)
    # method 'passes': four Cycles passes, so there is a "pass 1/4" to interrupt (the deferred
    # default renders this scene's buffers once and would be done before the signal)
    slow = scene_file(tmp_path, "slow.toml", preset="multispectral", res=96, samples=64, seed=1, method="passes")
    for sig, rc in ((signal.SIGTERM, 143), (signal.SIGINT, 130)):
        # SIGINT at its default in the child: a shell runs a background job (`.ci/run &`) with SIGINT
        # ignored, the child would inherit that and rightly ignore the signal (Python installs its
        # KeyboardInterrupt handler only where SIGINT is not ignored at start)
        p = subprocess.Popen([sys.executable, "-m", "ssmc_addon", "render", str(slow), "--out", str(out)],
                             cwd=ROOT_DIR, stderr=subprocess.PIPE, text=True, env=env_for(tmp_path),
                             preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
        for line in p.stderr:
            if "pass 1/4" in line:
                break
        p.send_signal(sig)
        err = p.stderr.read()
        assert p.wait(timeout=120) == rc, err
        assert "interrupted" in err and "Traceback" not in err, err
        assert snapshot(out) == before
        assert_clean(tmp_path, out, expect_top=("out", "s.toml", "slow.toml", "systmp"))


# --- item 19: OSL compile leaves nothing in the temporary folder -----------------------------------

def test_osl_compile_leaves_no_oso_in_the_temp_folder(tmp_path, monkeypatch):
    import bpy

    from ssmc_addon.blender import compat, osl
    from ssmc_addon.core.shading.shaderparams import program_for
    sys_tmp = tmp_path / "systmp"
    sys_tmp.mkdir()
    monkeypatch.setattr(tempfile, "tempdir", str(sys_tmp))
    bpy.context.scene.render.engine = "CYCLES"
    flags = osl.REFERENCE_FLAGS[sorted(osl.REFERENCE_FLAGS)[0]]
    for k in range(2):                    # build, then a second material (a fresh compile)
        mat = bpy.data.materials.new(f"SSMC_osl_{k}")
        tree = compat.set_material_use_nodes(mat)
        node, _extra = osl.build_osl_node(tree, mat, program_for(flags), {}, "SSMC OSL", "SSMC AO")
        assert node.bytecode
    assert os.listdir(sys_tmp) == []       # both compiles (script assignment + _compile) were private
    txt = bpy.data.texts.new("direct.osl")
    txt.from_string("shader s(output color c = 0) { c = 1; }\n")
    node = tree.nodes.new("ShaderNodeScript")
    node.mode = "INTERNAL"
    node.script = txt                     # Cycles compiles on assignment too: outside our code here
    before = set(os.listdir(sys_tmp))
    osl._compile(node)
    assert set(os.listdir(sys_tmp)) == before
