"""Hardening round 7, item 2 (SIGTERM during a write no test covered): only the commands that write
through core.files.atomic.output_run (render, classify, imagery) and import-terrain turned SIGTERM
into a clean exit. `library add`, `fit` (entry, report, figure) and `realtime --table` died at once:
the pid-tagged temporary of the file being written stayed in the user's folder (until a later run
there cleaned it) and the command's private folder in the system temporary folder stayed too. Now
the dispatcher (ssmc_addon.cli.main) runs every command under signals_as_exceptions: the write's
temporary is removed, the target is untouched, exit 143 with one line.

The signal is sent at a fixed point, not after a delay: the child replaces os.replace (the rename
that publishes every atomic write) by one that first sends SIGTERM to its own process."""
from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import textwrap

import pytest

from ssmc_addon.core.files.paths import ROOT_DIR

CHILD = textwrap.dedent("""
    import os, signal, sys
    sys.path.insert(0, sys.argv[1])
    real = os.replace
    def replace(a, b, *args, **kw):
        os.kill(os.getpid(), signal.SIGTERM)    # delivered before the rename: mid-write
        return real(a, b, *args, **kw)
    os.replace = replace
    from ssmc_addon.cli import main
    sys.exit(main(sys.argv[2:]))
""")


def _run_killed(tmp_path, *argv):
    sys_tmp = tmp_path / "systmp"
    sys_tmp.mkdir(exist_ok=True)
    return subprocess.run([sys.executable, "-c", CHILD, str(ROOT_DIR), *map(str, argv)], capture_output=True,
                          text=True, timeout=300, env=dict(os.environ, PYTHONNOUSERSITE="1", TMPDIR=str(sys_tmp)))


def _clean_exit(r, tmp_path, folder, expect):
    assert r.returncode == 128 + signal.SIGTERM, (r.returncode, r.stderr)
    assert "interrupted (signal 15)" in r.stderr.strip().splitlines()[-1], r.stderr
    assert "Traceback" not in r.stderr, r.stderr
    assert sorted(p.name for p in folder.iterdir()) == expect       # no .<name>.~pid-host~*.tmp left
    assert list((tmp_path / "systmp").iterdir()) == []               # the private folder removed


def test_sigterm_during_library_add(tmp_path):
    src = sorted((ROOT_DIR / "materials_library").glob("00004_*.toml"))[0]
    entry = tmp_path / "e.toml"
    entry.write_text(src.read_text().replace("code = 4\n", "code = 9001\n", 1))
    lib = tmp_path / "lib"
    lib.mkdir()
    (lib / "README.txt").write_text("my library\n")
    r = _run_killed(tmp_path, "library", "add", entry, "--to", lib)
    _clean_exit(r, tmp_path, lib, ["README.txt"])


def test_sigterm_during_fit(tmp_path, shared_dir):
    meas = tmp_path / "m.csv"
    shutil.copyfile(shared_dir / "data" / "gonio" / "BC03-01_run1_dry_i40_extract.csv", meas)
    out = tmp_path / "out"
    out.mkdir()
    r = _run_killed(tmp_path, "fit", meas, "--code", "9001", "--name", "x", "--out", out / "e.toml",
                    "--starts", "1", "--no-sigma")
    _clean_exit(r, tmp_path, out, [])


def test_sigterm_during_realtime_table(tmp_path):
    table = tmp_path / "t.md"
    text = "# my notes\n<!-- realtime-table:begin -->\nold\n<!-- realtime-table:end -->\n"
    table.write_text(text)
    r = _run_killed(tmp_path, "realtime", "--table", table)
    _clean_exit(r, tmp_path, tmp_path, ["systmp", "t.md"])
    assert table.read_text() == text


@pytest.mark.parametrize("sig", [signal.SIGINT])
def test_ctrl_c_during_library_add_is_clean_too(tmp_path, sig):
    """SIGINT (KeyboardInterrupt) already ended cleanly: the same child with SIGINT, for comparison."""
    src = sorted((ROOT_DIR / "materials_library").glob("00004_*.toml"))[0]
    entry = tmp_path / "e.toml"
    entry.write_text(src.read_text().replace("code = 4\n", "code = 9001\n", 1))
    lib = tmp_path / "lib"
    lib.mkdir()
    # SIGINT as a terminal delivers it: a test run may inherit it ignored (./ssmc test runs the two
    # series as background jobs of a script, which start with SIGINT ignored, as nohup-ed jobs do)
    child = CHILD.replace("signal.SIGTERM", "signal.SIGINT").replace(
        "import os, signal, sys\n", "import os, signal, sys\nsignal.signal(signal.SIGINT, signal.default_int_handler)\n", 1)
    assert "default_int_handler" in child
    (tmp_path / "systmp").mkdir()
    r = subprocess.run([sys.executable, "-c", child, str(ROOT_DIR), "library", "add", str(entry), "--to", str(lib)],
                       capture_output=True, text=True, timeout=300,
                       env=dict(os.environ, PYTHONNOUSERSITE="1", TMPDIR=str(tmp_path / "systmp")))
    assert r.returncode == 128 + sig, r.stderr
    assert list(lib.iterdir()) == [] and list((tmp_path / "systmp").iterdir()) == []
