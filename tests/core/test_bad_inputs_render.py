"""Issue #12 catalogue, render side (items 1-5, 15 BOM, 19 in tests/render/test_bad_inputs_render_run.py):
bad scene files and options exit 2 through the real command line (`python -m ssmc_addon render` in a
subprocess) with the file, section and key named, and nothing is written or left anywhere: the
scene's folder holds only the scene, the system temporary folder (TMPDIR, private to the test) is
empty. Plus the core pieces behind them (output names, lock, stale temporaries, budget) in-process.
Validation runs before bpy is imported, so these run in the core tier."""
from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from ssmc_addon.core.files import atomic, outputs
from ssmc_addon.core.files.paths import ROOT_DIR
from ssmc_addon.core.render.scene import load_scene
from ssmc_addon.errors import SSMCInputError
from tests.flat_scene import GOOD


def cli(tmp_path, *args, timeout=120):
    """Run the command line with a private system temporary folder; returns (process, tmpdir)."""
    sys_tmp = tmp_path / "systmp"
    sys_tmp.mkdir(exist_ok=True)
    env = dict(os.environ, PYTHONNOUSERSITE="1", TMPDIR=str(sys_tmp))
    p = subprocess.run([sys.executable, "-m", "ssmc_addon", *map(str, args)], cwd=ROOT_DIR,
                       capture_output=True, text=True, env=env, timeout=timeout)
    return p, sys_tmp


def run_bad(tmp_path, text, *extra, encoding="utf-8", raw=None):
    """A scene in tmp_path/scenes rendered into tmp_path/work/out: must exit 2 and write nothing."""
    sdir = tmp_path / "scenes"
    sdir.mkdir()
    scene = sdir / "bad.toml"
    if raw is not None:
        scene.write_bytes(raw)
    else:
        scene.write_text(textwrap.dedent(text), encoding=encoding)
    work = tmp_path / "work"
    work.mkdir()
    out = work / "out"
    p, sys_tmp = cli(tmp_path, "render", scene, "--out", out, *extra)
    assert p.returncode == 2, p.stderr
    lines = [ln for ln in p.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and "Traceback" not in p.stderr, p.stderr
    assert [x.name for x in sdir.iterdir()] == ["bad.toml"]          # nothing beside the scene
    assert list(work.iterdir()) == []                                # --out not created
    assert sorted(x.name for x in tmp_path.iterdir()) == ["scenes", "systmp", "work"]
    assert list(sys_tmp.iterdir()) == []                             # nothing in the system temp
    return lines[0], scene


# --- item 1: output names -------------------------------------------------------------------------

OUTPUT_CASES = {
    "parent_escape_exr": ('exr = "../escape.exr"', "exr"),
    "parent_escape_png": ('preview = "../../x.png"', "preview"),
    "absolute_exr": ('exr = "{ABS}"', "exr"),          # {ABS}: tmp_path/abs.exr
    "subfolder_exr": ('exr = "sub/x.exr"', "exr"),
    "backslash_json": ('json = "sub\\\\render.json"', "json"),
    "empty_exr": ('exr = ""', "exr"),
    "dot_exr": ('exr = "."', "exr"),
    "dotdot_json": ('json = ".."', "json"),
    "json_equals_exr": ('json = "radiance.exr"', "json"),
    "same_name_other_case": ('exr = "out.exr"\npreview = "OUT.EXR"', "preview"),
    "wrong_suffix_exr": ('exr = "radiance.png"', "exr"),
    "wrong_suffix_json": ('json = "render.txt"', "json"),
    "suffix_only": ('json = ".json"', "json"),
    "nul_char": ('exr = "a\\u0000.exr"', "exr"),
    "newline": ('preview = "a\\nb.png"', "preview"),
    "drive_letter": ('exr = "C:x.exr"', "exr"),
    "hidden_name": ('json = ".render.json"', "json"),
    "windows_device": ('preview = "con.png"', "preview"),
}


@pytest.mark.parametrize("case", sorted(OUTPUT_CASES))
def test_output_name_not_plain_exits_2_before_anything_renders(tmp_path, case):
    body, key = OUTPUT_CASES[case]
    body = body.replace("{ABS}", (tmp_path / "abs.exr").as_posix())
    line, scene = run_bad(tmp_path, GOOD + "[output]\n" + body + "\n")   # checks tmp_path's listing
    assert str(scene) in line and "[output]" in line and f"'{key}'" in line, line


def test_writer_itself_refuses_non_plain_names(tmp_path):
    """Defence in depth: core.files.outputs.write_outputs and OutputRun.publish refuse a path as a name,
    whoever calls them, and write nothing (not even the lock)."""
    out = tmp_path / "out"
    out.mkdir()
    rad = __import__("numpy").zeros((2, 2, 1))
    for files in ({"exr": "../x.exr", "json": "render.json", "preview": "p.png"},
                  {"exr": "r.exr", "json": "r.exr", "preview": "p.png"},
                  {"exr": "r.exr", "json": "/abs/render.json", "preview": "p.png"}):
        with pytest.raises(SSMCInputError) as ei:
            outputs.write_outputs(out, files, radiance=rad, band_names=["b"], layers={}, metadata={},
                                  preview_rgb8=__import__("numpy").zeros((2, 2, 3), "uint8"))
        assert "'json'" in str(ei.value) or "'exr'" in str(ei.value)
    with atomic.output_run(out) as run:
        (run.staging / "x.txt").write_text("x")
        for names in (["../x.txt"], ["sub/x.txt"], [""], ["x.txt", "X.TXT"]):
            with pytest.raises(SSMCInputError):
                run.publish(names)
    assert list(out.iterdir()) == [] and sorted(x.name for x in tmp_path.iterdir()) == ["out"]


# --- item 4: integers Blender stores as 32-bit ints --------------------------------------------------

INT_CASES = {
    "seed_huge": ("[render]\nseed = 99999999999999", "[render]", "seed"),
    "seed_int32_plus_1": ("[render]\nseed = 2147483648", "[render]", "seed"),
    "samples_huge": ("[render]\nsamples = 1000000000000", "[render]", "samples"),
    "max_bounces_huge": ("[render]\nmax_bounces = 10000000000", "[render]", "max_bounces"),
    "threads_huge": ("[render]\nthreads = 1099511627776", "[render]", "threads"),
    "schema_huge": ("schema = 99999999999999", "top level", "schema"),
    "default_code_over_pass_index": ("[terrain]\ndefault_code = 40000", "[terrain]", "default_code"),
    "dn_bits_huge": ("[sensor.dn]\nbits = 99999999999", "[sensor.dn]", "bits"),
    "resolution_below_blender_min": ("[camera]\nresolution = [3, 8]", "[camera]", "resolution"),
    "resolution_huge": ("[camera]\nresolution = [1099511627776, 8]", "[camera]", "resolution"),
}


def test_integer_out_of_blender_range_exits_2(tmp_path):
    """Every integer key Blender keeps in a C int (or a short: pass_index) is range-checked; the
    ones main already bounded are here too, so the table stays complete."""
    for case, (body, section, key) in sorted(INT_CASES.items()):
        sub = tmp_path / case
        sub.mkdir()
        text = textwrap.dedent(GOOD)
        if section == "top level":
            text = body + "\n" + text
        elif section in ("[terrain]", "[camera]"):          # a key of a table GOOD has: replace its line
            new = body.split("\n", 1)[1]
            text = "\n".join(new if ln.startswith(new.split(" ")[0] + " ") else ln for ln in text.splitlines())
        else:
            text = text + body + "\n"
        line, scene = run_bad(sub, text)
        assert str(scene) in line and section in line and f"'{key}'" in line, (case, line)
    p = tmp_path / "s.toml"
    p.write_text(textwrap.dedent(GOOD) + "[render]\nseed = 2147483647\n")
    assert load_scene(p)["render"]["seed"] == 2**31 - 1          # the largest seed Blender takes


def test_seed_on_the_command_line_is_checked_too(tmp_path):
    line, _ = run_bad(tmp_path, GOOD, "--seed", "99999999999999")
    assert "[render]" in line and "'seed'" in line and "2147483647" in line, line


# --- item 5: size budget ---------------------------------------------------------------------------

def test_huge_resolution_is_refused_with_its_estimate(tmp_path):
    line, scene = run_bad(tmp_path, GOOD.replace("[8, 8]", "[16384, 16384]"))
    assert str(scene) in line and "[camera]" in line and "'resolution'" in line, line
    assert "budget" in line and "GiB" in line and "--allow-large" in line and "allow_large" in line, line


def test_huge_sample_count_is_refused_naming_samples(tmp_path):
    line, _ = run_bad(tmp_path, GOOD.replace("[8, 8]", "[1024, 1024]") + "[render]\nsamples = 65536\n")
    assert "[render]" in line and "'samples'" in line and "budget" in line, line


def test_budget_can_be_lifted_by_scene_key_or_flag(tmp_path):
    p = tmp_path / "big.toml"
    p.write_text(textwrap.dedent(GOOD.replace("[8, 8]", "[16384, 16384]")))
    with pytest.raises(SSMCInputError, match="budget"):
        load_scene(p)
    assert load_scene(p, overrides={"render": {"allow_large": True}})["render"]["allow_large"] is True
    from ssmc_addon.cli import build_parser
    from ssmc_addon.cli.cmd_render import overrides_from_args
    args = build_parser().parse_args(["render", str(p), "--out", str(tmp_path / "o"), "--allow-large"])
    assert overrides_from_args(args) == {"render": {"allow_large": True}}
    # permission, not input: the scene hash does not change
    small = tmp_path / "small.toml"
    small.write_text(textwrap.dedent(GOOD))
    assert load_scene(small).hash == load_scene(small, overrides={"render": {"allow_large": True}}).hash


def test_estimate_scales_and_default_scenes_are_within_budget():
    small = outputs.estimate_render(256, 272, 10, 4)
    assert small["over"] == [] and small["passes"] == 4
    big = outputs.estimate_render(16384, 16384, 10, 4)
    assert set(big["over"]) == {"pixels", "memory_bytes", "seconds"}
    assert big["memory_bytes"] > 100 * 2**30 and big["exr_bytes"] == 16384**2 * 19 * 4
    for name in ("example.toml", "jacksboro.toml", "calibration_flat.toml"):
        load_scene(ROOT_DIR / "scenes" / name)       # within budget: no error


# --- item 15 (BOM) --------------------------------------------------------------------------------

def test_scene_with_utf8_bom_is_accepted(tmp_path):
    p = tmp_path / "bom.toml"
    p.write_bytes(b"\xef\xbb\xbf" + textwrap.dedent(GOOD).encode())
    assert load_scene(p)["camera"]["resolution"] == [8, 8]


def test_scene_with_bom_and_a_bad_key_names_the_key_not_line_1(tmp_path):
    raw = b"\xef\xbb\xbf" + (textwrap.dedent(GOOD) + "[render]\nseed = -1\n").encode()
    line, scene = run_bad(tmp_path, None, raw=raw)
    assert str(scene) in line and "[render]" in line and "'seed'" in line, line
    assert "Invalid statement" not in line


# --- item 2: the lock --------------------------------------------------------------------------------

def _dead_pid() -> int:
    p = subprocess.Popen([sys.executable, "-c", "pass"])
    p.wait()
    return p.pid


def test_lock_refuses_a_live_owner_naming_folder_and_pid(tmp_path):
    with atomic.dir_lock(tmp_path, what="render"):
        doc = json.loads((tmp_path / atomic.LOCK_NAME).read_text())
        assert doc["pid"] == os.getpid() and doc["host"] == socket.gethostname() and doc["started_utc"]
        code = ("import sys; sys.path.insert(0, sys.argv[1]); from ssmc_addon.core.files import atomic\n"
                "from ssmc_addon.errors import SSMCInputError\n"
                "try:\n  atomic.dir_lock(sys.argv[2]).__enter__()\n"
                "except SSMCInputError as e:\n  print(e); sys.exit(2)\n")
        p = subprocess.run([sys.executable, "-c", code, str(ROOT_DIR), str(tmp_path)],
                           capture_output=True, text=True, timeout=60)
        assert p.returncode == 2 and str(tmp_path) in p.stdout and f"pid {os.getpid()}" in p.stdout, p.stdout
    assert list(tmp_path.iterdir()) == []          # released


def test_lock_released_on_error_and_stale_locks_taken_over(tmp_path):
    with pytest.raises(RuntimeError):
        with atomic.dir_lock(tmp_path):
            raise RuntimeError("boom")
    assert list(tmp_path.iterdir()) == []
    lock = tmp_path / atomic.LOCK_NAME
    for stale in ({"pid": _dead_pid(), "host": socket.gethostname(), "started_utc": "x"},      # dead
                  {"pid": os.getpid(), "host": socket.gethostname(), "proc_start": "1",       # reused pid
                   "started_utc": "x"}):
        if stale.get("proc_start") and atomic._proc_start(os.getpid()) is None:
            continue                                                   # not Linux: cannot tell
        lock.write_text(json.dumps(stale))
        with atomic.dir_lock(tmp_path):
            assert json.loads(lock.read_text())["pid"] == os.getpid()
        assert not lock.exists()
    lock.write_text("")                            # crash between create and write, long ago
    old = time.time() - 60
    os.utime(lock, (old, old))
    with atomic.dir_lock(tmp_path):
        pass
    assert list(tmp_path.iterdir()) == []


def test_lock_of_another_host_is_not_taken(tmp_path):
    (tmp_path / atomic.LOCK_NAME).write_text(json.dumps({"pid": 1, "host": "elsewhere.example",
                                                         "started_utc": "2026-01-01T00:00:00Z"}))
    with pytest.raises(SSMCInputError, match="pid 1 on elsewhere.example"):
        with atomic.dir_lock(tmp_path):
            pass


# --- item 3: temporaries carry their owner; stale ones are removed --------------------------------

def test_temp_names_carry_the_owner_pid(tmp_path, monkeypatch):
    seen = []
    real = atomic.os.replace
    monkeypatch.setattr(atomic.os, "replace", lambda a, b: (seen.append(Path(a).name), real(a, b))[1])
    atomic.atomic_write_text(tmp_path / "x.toml", "x")
    assert seen and atomic.owner_tag() in seen[0] and seen[0].startswith(".x.toml.")


def test_cleanup_removes_dead_owners_exactly_and_keeps_live_ones(tmp_path):
    dead, me = atomic.owner_tag(_dead_pid()), atomic.owner_tag()
    fresh_dead = [tmp_path / f".radiance.exr.{dead}abc.tmp.exr", tmp_path / f".t.blend.{dead}q.tmp.blend",
                  tmp_path / f".t.blend.{dead}q.tmp.blend@"]
    for p in fresh_dead:
        p.write_bytes(b"half")                     # new: only the pid says it is stale
    run_dir = tmp_path / f".ssmc-run.{dead}z.tmp"
    (run_dir / "passes").mkdir(parents=True)
    live = tmp_path / f".render.json.{me}k.tmp"
    live.write_text("mine")
    legacy_old, legacy_new = tmp_path / ".render.json.abc123.tmp", tmp_path / ".preview.png.def456.tmp"
    legacy_old.write_text("old")
    legacy_new.write_text("new")
    old = time.time() - 7200
    os.utime(legacy_old, (old, old))
    keep = tmp_path / "radiance.exr"
    keep.write_text("ok")
    removed = atomic.cleanup_stale_temps(tmp_path)
    # untagged names are never removed, whatever their age (they may be the user's: issue 25 item 1)
    assert sorted(removed) == sorted(fresh_dead + [run_dir])
    assert sorted(x.name for x in tmp_path.iterdir()) == sorted([live.name, legacy_old.name, legacy_new.name,
                                                                 keep.name])


def test_private_tempdir_removed_on_error_and_dead_ones_cleaned(tmp_path):
    stale = tmp_path / f"ssmc_render_{atomic.owner_tag(_dead_pid())}x.tmp"
    stale.mkdir()
    with pytest.raises(KeyboardInterrupt):
        with atomic.private_tempdir(prefix="ssmc_render_", dir=tmp_path) as d:
            (d / "pass_000.exr").write_bytes(b"x")
            assert not stale.exists()
            raise KeyboardInterrupt
    assert list(tmp_path.iterdir()) == []


def test_failed_first_run_leaves_no_output_folder(tmp_path):
    out = tmp_path / "a" / "b"
    with pytest.raises(RuntimeError):
        with atomic.output_run(out):
            raise RuntimeError("render failed")
    assert list(tmp_path.iterdir()) == []


def test_sigterm_becomes_a_clean_exit(tmp_path):
    """SIGTERM during an output run: the run folder and lock are removed, exit status 143."""
    code = textwrap.dedent("""
        import os, signal, sys, time
        sys.path.insert(0, sys.argv[1])
        from ssmc_addon.core.files import atomic
        try:
            with atomic.output_run(sys.argv[2]) as run:
                (run.staging / "radiance.exr").write_bytes(b"x" * 1000)
                print("ready", flush=True)
                time.sleep(60)
        except atomic.Interrupted as e:
            sys.exit(128 + e.signum)
    """)
    out = tmp_path / "out"
    out.mkdir()
    (out / "render.json").write_text("previous")
    p = subprocess.Popen([sys.executable, "-c", code, str(ROOT_DIR), str(out)], stdout=subprocess.PIPE, text=True)
    assert p.stdout.readline().strip() == "ready"
    p.terminate()
    assert p.wait(timeout=30) == 143
    assert [x.name for x in out.iterdir()] == ["render.json"] and (out / "render.json").read_text() == "previous"


def test_import_terrain_into_a_locked_blend_exits_2(tmp_path):
    """import-terrain holds `.<name>.lock` beside its output: a second import of the same .blend
    is refused naming the owner's pid, before the DEM is read; nothing else is written."""
    out = tmp_path / "t.blend"
    with atomic.dir_lock(tmp_path, what="import-terrain", lock_name=".t.blend.lock"):
        p, sys_tmp = cli(tmp_path, "import-terrain", ROOT_DIR / "scenes" / "synthetic" / "dem.asc", "--out", out)
        assert p.returncode == 2, p.stderr
        line = p.stderr.strip().splitlines()[-1]
        assert f"pid {os.getpid()}" in line and str(tmp_path) in line and "'--out'" in line, line
        assert "reading" not in p.stderr                    # refused before the DEM was read
    assert sorted(x.name for x in tmp_path.iterdir()) == ["systmp"] and list(sys_tmp.iterdir()) == []


_LOCK_STRESS = r"""
import os, sys, time
sys.path.insert(0, sys.argv[1])
from ssmc_addon.core.files import atomic
from ssmc_addon.errors import SSMCInputError
d, held = sys.argv[2], 0
end = time.time() + 1.5
while time.time() < end:
    try:
        with atomic.dir_lock(d):
            fd = os.open(os.path.join(d, "inside"), os.O_CREAT | os.O_EXCL | os.O_WRONLY)  # two inside: error
            time.sleep(0.002)
            os.close(fd)
            os.unlink(os.path.join(d, "inside"))
            held += 1
    except SSMCInputError:
        pass
print(held)
"""


def test_lock_is_exclusive_under_contention_with_a_stale_lock_to_take_over(tmp_path):
    (tmp_path / atomic.LOCK_NAME).write_text(json.dumps({"pid": _dead_pid(), "host": socket.gethostname(),
                                                         "started_utc": "x"}))
    procs = [subprocess.Popen([sys.executable, "-c", _LOCK_STRESS, str(ROOT_DIR), str(tmp_path)],
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) for _ in range(4)]
    res = [(p.wait(timeout=60), *p.communicate()) for p in procs]
    assert all(rc == 0 for rc, _o, _e in res), res            # never two holders at once
    assert sum(int(o) for _rc, o, _e in res) > 0
    assert list(tmp_path.iterdir()) == []
