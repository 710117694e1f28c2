"""Issue 25, items 1-7: files the user did not write must not delete, overwrite, hang or fool the
program. One test (or one parametrised case) per finding; each asserts exit 2 (or the documented
behaviour), the named file and field, and that nothing was written, deleted or left behind (the
folders are snapshotted byte for byte, with modification times).

Cases that hang (a FIFO) or exhaust memory (/dev/zero, a 60000 x 60000 px EXR) on a broken build
run in a subprocess with a timeout and an address-space limit, so that a regression fails instead
of hanging the suite or the machine."""
from __future__ import annotations

import json
import os
import shutil
import struct
import subprocess
import sys
import tempfile
import textwrap
import time
from pathlib import Path

import pytest

from ssmc_addon.core.files import atomic
from ssmc_addon.core.files.paths import ROOT_DIR
from ssmc_addon.errors import SSMCInputError

pytestmark = pytest.mark.skipif(not hasattr(os, "mkfifo"), reason="POSIX FIFOs")

TIMEOUT_S = 120          # a hang fails the test after this; a good run takes ~2 s
ADDRESS_LIMIT = 4 << 30  # bytes: /dev/zero read whole, or 13.4 GiB of EXR pixels, fail fast instead


def _limit_memory():
    import resource
    resource.setrlimit(resource.RLIMIT_AS, (ADDRESS_LIMIT, ADDRESS_LIMIT))


def _cli(*args, cwd, env=None):
    """``python -m ssmc_addon ARGS`` in a subprocess (timeout, address-space limit)."""
    e = {**os.environ, "PYTHONPATH": str(ROOT_DIR), "SSMC_LIBRARY_PATH": "", **(env or {})}
    p = subprocess.run([sys.executable, "-m", "ssmc_addon", *map(str, args)], cwd=cwd, env=e,
                       capture_output=True, text=True, timeout=TIMEOUT_S, preexec_fn=_limit_memory)
    return p.returncode, p.stdout, p.stderr


def _py(code, *args, cwd):
    """Python ``code`` in a subprocess (timeout, address-space limit); sys.argv[1:] = args."""
    e = {**os.environ, "PYTHONPATH": str(ROOT_DIR), "SSMC_LIBRARY_PATH": ""}
    p = subprocess.run([sys.executable, "-c", textwrap.dedent(code), *map(str, args)], cwd=cwd, env=e,
                       capture_output=True, text=True, timeout=TIMEOUT_S, preexec_fn=_limit_memory)
    return p.returncode, p.stdout, p.stderr


def _snapshot(root: Path) -> dict:
    """Every entry under ``root`` (not following links): kind, bytes and mtime of regular files."""
    out = {}
    for dirpath, dirnames, filenames in os.walk(root):
        for name in dirnames + filenames:
            p = Path(dirpath) / name
            st = p.lstat()
            if p.is_symlink():
                out[str(p.relative_to(root))] = ("link", os.readlink(p))
            elif p.is_dir():   # (its mtime changes when our own temporaries come and go)
                out[str(p.relative_to(root))] = ("dir",)
            elif p.is_file():
                out[str(p.relative_to(root))] = ("file", p.read_bytes(), st.st_mtime_ns)
            else:
                out[str(p.relative_to(root))] = ("special", st.st_mode, st.st_mtime_ns)
    return out


def _dead_pid() -> int:
    p = subprocess.Popen([sys.executable, "-c", "pass"])
    p.wait()
    return p.pid


TWO_HOURS_AGO = time.time() - 7200


def _plant_user_files(d: Path) -> list[Path]:
    """The user's own dot-files and folders that look like temporaries, two hours old."""
    d.mkdir(parents=True, exist_ok=True)
    files = {".env.tmpl": b"SECRET=1\n", ".bashrc.old": b"alias ll='ls -l'\n",
             ".notes.tmp.txt": b"mine\n", ".x.toml.abc123.tmp": b"untagged, like an old version's\n",
             f".y.toml.~{_dead_pid()}-zzzzzz~abcdefgh.tmp": b"not our host tag shape\n"}
    planted = []
    for name, data in files.items():
        (d / name).write_bytes(data)
        planted.append(d / name)
    cfg = d / ".config.old"
    cfg.mkdir()
    (cfg / "settings.ini").write_bytes(b"[x]\ny = 1\n")
    planted.append(cfg)
    for p in [*planted, cfg / "settings.ini"]:
        os.utime(p, (TWO_HOURS_AGO, TWO_HOURS_AGO), follow_symlinks=False)
    return planted


# ================================================================================================
# item 1: cleanup removes only this program's pid-tagged temporaries of dead owners
# ================================================================================================

def test_item1_cleanup_keeps_the_users_dot_files(tmp_path):
    d = tmp_path / "D"
    _plant_user_files(d)
    dead = d / f".radiance.exr.{atomic.owner_tag(_dead_pid())}k3j4l5m6.tmp.exr"   # ours, owner dead
    dead.write_bytes(b"half")
    before = _snapshot(d)
    removed = atomic.cleanup_stale_temps(d)
    assert removed == [dead]
    del before[dead.name]
    assert _snapshot(d) == before                     # every user file byte-identical, same mtime


def test_item1_a_run_into_the_folder_keeps_the_users_dot_files(tmp_path):
    # output_run is what render, classify and the tiled commands do with --out (lock, recovery,
    # cleanup); import-terrain runs cleanup_stale_temps on the .blend's folder (the home folder)
    d = tmp_path / "D"
    _plant_user_files(d)
    before = _snapshot(d)
    with atomic.output_run(d, what="classify") as run:
        (run.staging / "summary.json").write_text("{}\n")
        run.publish(["summary.json"])
    after = _snapshot(d)
    assert after.pop("summary.json")[1] == b"{}\n"
    # every file of the user byte-identical with its mtime; every folder still there
    assert {k: v for k, v in after.items() if v[0] != "dir"} == \
        {k: v for k, v in before.items() if v[0] != "dir"}
    assert {k for k, v in after.items() if v[0] == "dir"} == {k for k, v in before.items() if v[0] == "dir"}


def test_item1_system_temp_cleanup_keeps_untagged_names(tmp_path, monkeypatch):
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))
    mine = [tmp_path / "ssmc_render_notes", tmp_path / "ssmc_cli_backup.tmp", tmp_path / "ssmc_osl_x.old"]
    for p in mine:
        p.mkdir()
        os.utime(p, (TWO_HOURS_AGO, TWO_HOURS_AGO))
    dead = tmp_path / f"ssmc_cli_{atomic.owner_tag(_dead_pid())}abcdefgh.tmp"
    dead.mkdir()
    before = _snapshot(tmp_path)
    assert atomic.cleanup_system_temps() == [dead]
    del before[dead.name]
    assert _snapshot(tmp_path) == before


# ================================================================================================
# item 2: no output may be an input or another output
# ================================================================================================

@pytest.fixture
def meas(tmp_path, shared_dir):
    d = tmp_path / "w"
    d.mkdir()
    m = d / "m.csv"
    shutil.copyfile(shared_dir / "data" / "gonio" / "sp2_run1_dry_i40_extract.csv", m)
    return m


def _fit(*args, cwd):
    from ssmc_addon.cli import main
    old = os.getcwd()
    os.chdir(cwd)
    try:
        return main(["fit", *map(str, args), "--code", "9001", "--name", "x", "--starts", "1"])
    finally:
        os.chdir(old)


@pytest.mark.parametrize("case", ["report_is_input", "figure_is_input", "report_is_entry",
                                  "report_is_figure", "report_links_to_input"])
def test_item2_fit_refuses_an_output_that_is_an_input_or_another_output(meas, case, capsys):
    d = meas.parent
    if case == "report_links_to_input":
        (d / "alias.json").symlink_to(meas.name)
    args = {"report_is_input": ["--dry-run", "--report", meas.name],
            "figure_is_input": ["--dry-run", "--figure", meas.name],
            "report_is_entry": ["--out", "e.toml", "--report", "e.toml"],
            "report_is_figure": ["--dry-run", "--report", "r.png", "--figure", "r.png"],
            "report_links_to_input": ["--dry-run", "--report", "alias.json"]}[case]
    before = _snapshot(d)
    assert _fit(meas.name, *args, cwd=d) == 2
    err = capsys.readouterr().err
    field = {"report_is_input": "--report", "figure_is_input": "--figure", "report_is_entry": "--report",
             "report_is_figure": "--figure", "report_links_to_input": "--report"}[case]
    other = {"report_is_input": "MEASUREMENTS", "figure_is_input": "MEASUREMENTS", "report_is_entry": "--out",
             "report_is_figure": "--report", "report_links_to_input": "MEASUREMENTS"}[case]
    assert f"field '{field}'" in err and other in err and "same file" in err, err
    assert len(err.strip().splitlines()) == 1
    assert _snapshot(d) == before                     # the measurements untouched, nothing written


def test_item2_hard_link_is_the_same_file(tmp_path):
    a = tmp_path / "a.csv"
    a.write_text("x")
    os.link(a, tmp_path / "b.json")
    with pytest.raises(SSMCInputError) as ei:
        atomic.check_distinct_files([("MEASUREMENTS", a)], [("--report", tmp_path / "b.json")])
    assert ei.value.field == "--report" and "MEASUREMENTS" in ei.value.message
    atomic.check_distinct_files([("MEASUREMENTS", a)], [("--report", tmp_path / "c.json"),
                                                        ("--figure", tmp_path / "c.png")])   # distinct: fine


# ================================================================================================
# item 3: special files (FIFO, /dev/zero, directories) are refused before they are read
# ================================================================================================

@pytest.fixture
def specials(tmp_path):
    """A folder with a FIFO and a link to /dev/zero under several names."""
    d = tmp_path / "sp"
    d.mkdir()
    for name in ("fifo.json", "fifo.csv", "fifo.toml", "fifo.md", "fifo.exr"):
        os.mkfifo(d / name)
    for name in ("zero.json", "zero.csv", "zero.toml", "zero.md", "zero.exr"):
        (d / name).symlink_to("/dev/zero")
    return d


def _kind(name):
    return "FIFO" if name.startswith("fifo") else "character device"


@pytest.mark.parametrize("name", ["fifo.json", "zero.json"])
def test_item3_eval_params_file(specials, name):
    before = _snapshot(specials)
    rc, out, err = _cli("eval", "--params", f"@{specials / name}", "--geometry", "30,0,0", cwd=specials)
    assert rc == 2 and str(specials / name) in err and _kind(name) in err and "not a regular file" in err, err
    assert out == "" and _snapshot(specials) == before


@pytest.mark.parametrize("name", ["fifo.csv", "zero.csv"])
def test_item3_eval_geometry_file(specials, name):
    before = _snapshot(specials)
    rc, out, err = _cli("eval", "--params", '{"w": 0.5, "h": 0.06}', "--geometry-file", specials / name,
                        cwd=specials)
    assert rc == 2 and str(specials / name) in err and _kind(name) in err, err
    assert out == "" and _snapshot(specials) == before


@pytest.mark.parametrize("sub", ["validate", "list", "add"])
@pytest.mark.parametrize("name", ["fifo.toml", "zero.toml"])
def test_item3_library_paths(specials, sub, name):
    to = specials / "to"
    to.mkdir()
    before = _snapshot(specials)
    args = {"validate": ["library", "validate", specials / name],
            "list": ["library", "list", "--path", specials / name],
            "add": ["library", "add", specials / name, "--to", to]}[sub]
    rc, out, err = _cli(*args, cwd=specials)
    assert rc == 2 and str(specials / name) in err and _kind(name) in err, err
    assert _snapshot(specials) == before


@pytest.mark.parametrize("name", ["fifo.toml", "zero.toml"])
def test_item3_library_entry_in_a_folder(tmp_path, name):
    lib = tmp_path / "lib"
    lib.mkdir()
    (lib / name).symlink_to("/dev/zero") if name.startswith("zero") else os.mkfifo(lib / name)
    before = _snapshot(tmp_path)
    rc, out, err = _cli("library", "list", "--path", lib, cwd=tmp_path)
    assert rc == 2 and str(lib / name) in err and _kind(name) in err, err
    rc, out, err = _cli("library", "list", cwd=tmp_path, env={"SSMC_LIBRARY_PATH": str(lib)})
    assert rc == 2 and str(lib / name) in err and _kind(name) in err, err
    assert _snapshot(tmp_path) == before


@pytest.mark.parametrize("name", ["fifo.json", "zero.json", "fifo.exr", "zero.exr"])
def test_item3_classify_image_or_layout(specials, name):
    # (classify --library goes through the library loader `library list --path` is tested with)
    out = specials / "out"
    before = _snapshot(specials)
    rc, _o, err = _cli("classify", specials / name, "--out", out, "--snr", "50", cwd=specials)
    field = "'LAYOUT'" if name.endswith(".json") else "'IMAGE'"
    assert rc == 2 and str(specials / name) in err and _kind(name) in err and field in err, err
    assert _snapshot(specials) == before and not out.exists()


@pytest.mark.parametrize("name", ["fifo.md", "zero.md"])
def test_item3_realtime_table(specials, name):
    before = _snapshot(specials)
    rc, _o, err = _cli("realtime", "--table", specials / name, cwd=specials)
    assert rc == 2 and str(specials / name) in err and _kind(name) in err and "'--table'" in err, err
    assert _snapshot(specials) == before


_LOAD_SCENE = """
import sys
from ssmc_addon.core.render.scene import load_scene
from ssmc_addon.errors import SSMCInputError
try:
    load_scene(sys.argv[1])
except SSMCInputError as exc:
    print(exc.file, "|", exc.entry, "|", exc.field, "|", exc.message)
    sys.exit(2)
"""


@pytest.mark.parametrize("key", ["srf_table", "library_paths", "library_entry", "dem"])
@pytest.mark.parametrize("kind", ["fifo", "zero"])
def test_item3_scene_inputs(tmp_path, key, kind):
    target = tmp_path / {"srf_table": "srf.csv", "library_paths": "lib.toml", "library_entry": "lib/e.toml",
                         "dem": "dem.tif"}[key]
    target.parent.mkdir(exist_ok=True)
    target.symlink_to("/dev/zero") if kind == "zero" else os.mkfifo(target)
    rel = "lib" if key == "library_entry" else target.name
    flat = "[terrain]\ndefault_code = 1\n"
    section = {"srf_table": f"{flat}[sensor]\nsrf_table = '{rel}'\n",
               "library_paths": f"{flat}[library]\npaths = ['{rel}']\n",
               "library_entry": f"{flat}[library]\npaths = ['{rel}']\n",
               "dem": f"[terrain]\ndem = '{rel}'\n"}[key]
    scene = tmp_path / "s.toml"
    scene.write_text(section)
    before = _snapshot(tmp_path)
    rc, out, err = _py(_LOAD_SCENE, scene, cwd=tmp_path)
    assert rc == 2, (out, err)
    file, entry, field, message = (x.strip() for x in out.split("|"))
    assert file == str(scene) and str(target) in message, out
    assert ("FIFO" if kind == "fifo" else "character device") in message, out
    assert field == {"srf_table": "srf_table", "library_paths": "paths[0]", "library_entry": "paths[0]",
                     "dem": "dem"}[key]
    assert _snapshot(tmp_path) == before


_TAKE_LOCK = """
import sys
from ssmc_addon.core.files.atomic import output_run
from ssmc_addon.errors import SSMCInputError
try:
    with output_run(sys.argv[1], what="render"):
        pass
except SSMCInputError as exc:
    print(exc.file, "|", exc.field, "|", exc.message)
    sys.exit(2)
"""


@pytest.mark.parametrize("kind", ["fifo", "zero"])
def test_item3_lock_that_is_a_special_file(tmp_path, kind):
    out = tmp_path / "out"
    out.mkdir()
    lock = out / atomic.LOCK_NAME
    lock.symlink_to("/dev/zero") if kind == "zero" else os.mkfifo(lock)
    before = _snapshot(tmp_path)
    rc, o, err = _py(_TAKE_LOCK, out, cwd=tmp_path)
    assert rc == 2, (o, err)
    file, field, message = (x.strip() for x in o.split("|"))
    assert file == str(out) and field == "--out" and str(lock) in message
    assert ("FIFO" if kind == "fifo" else "character device") in message
    assert _snapshot(tmp_path) == before               # never removed: we did not make it


@pytest.mark.parametrize("kind", ["dir", "fifo", "zero"])
@pytest.mark.parametrize("reader", ["dem", "classmap"])
def test_item3_dem_that_is_not_a_regular_file_says_so(tmp_path, kind, reader):
    from ssmc_addon.core.terrain.dem import read_classmap, read_dem
    p = tmp_path / "dem.tif"
    if kind == "dir":
        p.mkdir()
    elif kind == "fifo":
        os.mkfifo(p)
    else:
        p.symlink_to("/dev/zero")
    expect = {"dir": "is a directory", "fifo": "is a FIFO", "zero": "is a character device"}[kind]
    with pytest.raises(SSMCInputError) as ei:
        read_dem(p) if reader == "dem" else read_classmap(p, dem=None)
    assert ei.value.file == str(p) and ei.value.field == reader and expect in ei.value.message
    assert "no such file" not in ei.value.message


def test_item3_size_limit_before_reading(tmp_path):
    from ssmc_addon.core.files.textread import MAX_TEXT_BYTES
    big = tmp_path / "big.json"
    with open(big, "wb") as fh:            # sparse: no disk used
        fh.truncate(MAX_TEXT_BYTES + 1)
    rc, out, err = _cli("eval", "--params", f"@{big}", "--geometry", "30,0,0", cwd=tmp_path)
    assert rc == 2 and str(big) in err and f"{MAX_TEXT_BYTES + 1} bytes" in err and f"at most {MAX_TEXT_BYTES}" in err


# ================================================================================================
# item 4 and 7: the EXR header is not trusted
# ================================================================================================

def _exr(path: Path, files_json, *, declare=None):
    import numpy as np
    import OpenEXR
    meta = {} if files_json is None else {"files": {"json": files_json}}
    hdr = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage,
           "ssmc_metadata": json.dumps(meta)}
    OpenEXR.File(hdr, {"radiance.b1": np.zeros((8, 8), np.float32)}).write(str(path))
    if declare is not None:   # rewrite the header's data and display windows (box2i: 4 int32)
        b = bytearray(path.read_bytes())
        for name in (b"dataWindow\x00box2i\x00", b"displayWindow\x00box2i\x00"):
            i = b.index(name) + len(name)
            assert struct.unpack("<i", b[i:i + 4])[0] == 16
            b[i + 4:i + 20] = struct.pack("<4i", 0, 0, declare - 1, declare - 1)
        path.write_bytes(bytes(b))
    return path


@pytest.mark.parametrize("name", ["/etc/hostname", "../elsewhere/render.json", "sub/render.json", ".render.json",
                                  "render.txt"])
def test_item4_files_json_only_a_sibling_by_plain_name(tmp_path, name):
    from ssmc_addon.core.classification.classify_read import read_render
    d = tmp_path / "img"
    d.mkdir()
    (tmp_path / "elsewhere").mkdir()
    (tmp_path / "elsewhere" / "render.json").write_text('{"format": "ssmc-render/1"}\n')
    exr = _exr(d / "radiance.exr", name)
    before = _snapshot(tmp_path)
    with pytest.raises(SSMCInputError) as ei:
        read_render(exr)
    assert ei.value.file == str(exr) and ei.value.field == "ssmc_metadata.files.json", ei.value
    assert "--meta" in ei.value.message
    assert _snapshot(tmp_path) == before


def test_item4_a_plain_sibling_name_is_read(tmp_path):
    from ssmc_addon.core.classification.classify_read import read_render
    exr = _exr(tmp_path / "radiance.exr", "scene_a.json")
    with pytest.raises(SSMCInputError) as ei:         # the sibling it names (absent here) is the one sought
        read_render(exr)
    assert ei.value.file == str(tmp_path / "scene_a.json") and ei.value.field == "--meta"


_READ_RENDER = """
import sys
from ssmc_addon.core.classification.classify_read import read_render
from ssmc_addon.errors import SSMCInputError
try:
    read_render(sys.argv[1])
except SSMCInputError as exc:
    print(exc.file, "|", exc.field, "|", exc.message)
    sys.exit(2)
"""


def test_item7_exr_declared_size_checked_before_reading(tmp_path):
    exr = _exr(tmp_path / "radiance.exr", None, declare=60000)
    assert exr.stat().st_size < 40_000
    before = _snapshot(tmp_path)
    rc, out, err = _py(_READ_RENDER, exr, cwd=tmp_path)      # 4 GiB address limit: no 13.4 GiB allocation
    assert rc == 2, (out, err)
    file, field, message = (x.strip() for x in out.split("|"))
    assert file == str(exr) and field == "IMAGE dataWindow"
    assert "60000 x 60000 px" in message and "13.4 GiB" in message and "budget" in message
    assert _snapshot(tmp_path) == before


# ================================================================================================
# item 5: a dead owner's temporary that cannot be removed is skipped with a warning
# ================================================================================================

def test_item5_undeletable_dead_temp_in_system_temp_is_skipped(tmp_path, monkeypatch, capsys):
    from ssmc_addon.cli import main
    sysdir = tmp_path / "systmp"
    sysdir.mkdir()
    monkeypatch.setattr(tempfile, "tempdir", str(sysdir))
    theirs = sysdir / f"ssmc_cli_{atomic.owner_tag(_dead_pid())}qwertyui.tmp"
    theirs.mkdir()
    (theirs / "x").write_bytes(b"another user's")
    real_rm = atomic._rm

    def rm(p):                       # what another user's folder in a sticky /tmp does (we are root here)
        if Path(p) == theirs:
            raise PermissionError(13, "Permission denied", str(p))
        real_rm(p)

    monkeypatch.setattr(atomic, "_rm", rm)
    monkeypatch.setenv("SSMC_LIBRARY_PATH", "")
    assert main(["library", "list"]) == 0
    err = capsys.readouterr().err
    assert "warning" in err and str(theirs) in err and "PermissionError" in err
    assert (theirs / "x").read_bytes() == b"another user's"
    assert [p.name for p in sysdir.iterdir()] == [theirs.name]     # our own private folder is gone


# ================================================================================================
# item 6: the lock is written in full before it gets its name
# ================================================================================================

_KILLED_WHILE_LOCKING = """
import os, signal, sys
from ssmc_addon.core.files import atomic
real = os.fdopen
def fdopen(*a, **k):               # the first file opened while taking the lock: die right there
    os.kill(os.getpid(), signal.SIGKILL)
os.fdopen = fdopen
with atomic.dir_lock(sys.argv[1]):
    pass
"""


def test_item6_a_kill_while_locking_leaves_no_empty_lock(tmp_path, monkeypatch):
    out = tmp_path / "out"
    out.mkdir()
    rc, o, err = _py(_KILLED_WHILE_LOCKING, out, cwd=tmp_path)
    assert rc == -9, (rc, o, err)
    assert not (out / atomic.LOCK_NAME).exists()            # never an empty lock under the real name

    def no_waiting(_s):
        raise AssertionError("waited for a lock nobody holds")

    monkeypatch.setattr(atomic.time, "sleep", no_waiting)
    with atomic.output_run(out, what="render"):            # taken at once; the dead temporary cleaned
        pass
    assert list(out.iterdir()) == []


def test_item6_lock_content_complete_when_it_appears(tmp_path, monkeypatch):
    seen = []
    real_link = atomic.os.link

    def link(src, dst, *a, **k):     # the moment the lock gets its name, it already holds the owner
        seen.append(json.loads(Path(src).read_text()))
        return real_link(src, dst, *a, **k)

    monkeypatch.setattr(atomic.os, "link", link)
    with atomic.dir_lock(tmp_path, what="render") as lock:
        assert json.loads(lock.read_text()) == seen[0] and seen[0]["pid"] == os.getpid()
    assert list(tmp_path.iterdir()) == []
