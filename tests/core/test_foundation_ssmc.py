"""The ./ssmc entry point (bash): finds the series' Python or says what is missing, rejects unknown
commands with exit 2, lists its commands."""
from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def _ssmc(*args, env=None):
    return subprocess.run([str(ROOT / "ssmc"), *args], capture_output=True, text=True, env=env, timeout=120)


def test_find_python_of_this_series():
    want = "%d.%d" % sys.version_info[:2]
    res = _ssmc("find-python", want)
    assert res.returncode == 0, res.stderr
    out = subprocess.run([res.stdout.strip(), "-c", "import sys; print('%d.%d' % sys.version_info[:2])"],
                         capture_output=True, text=True)
    assert out.stdout.strip() == want


def test_missing_python_is_named(tmp_path):
    env = {"PATH": "/usr/bin:/bin", "HOME": str(tmp_path), "PYENV_ROOT": str(tmp_path / "pyenv")}
    res = _ssmc("find-python", "3.99", env=env)
    assert res.returncode == 2
    assert "Python 3.99 is required" in res.stderr and str(tmp_path / "pyenv") in res.stderr


def test_unknown_command_and_help():
    res = _ssmc("no-such-command")
    assert res.returncode == 2 and "unknown command 'no-such-command'" in res.stderr
    res = _ssmc("help")
    assert res.returncode == 0
    for cmd in ("demo", "test", "build", "bench", "cli", "py", "venv"):
        assert f"./ssmc {cmd}" in res.stdout
    res = _ssmc("test", "--series", "nope")
    assert res.returncode == 2 and "unknown series 'nope'" in res.stderr


def test_cli_runs_in_the_callers_directory(tmp_path):
    """`./ssmc cli` resolves relative paths against where the user called it, not the repo root
    (runs in the current-series venv, which ./ssmc test has already bootstrapped)."""
    (tmp_path / "m.csv").write_text("not,a,measurement\n")
    res = subprocess.run([str(ROOT / "ssmc"), "cli", "fit", "m.csv", "--code", "5001", "--name", "x"],
                         cwd=tmp_path, capture_output=True, text=True, timeout=300)
    assert res.returncode == 2, res.stderr
    assert "m.csv" in res.stderr and "No such file" not in res.stderr
