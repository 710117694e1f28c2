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


def _both_venvs_ready():
    """Both series' venvs exist and are up to date (CI bootstraps both first): the test must not
    make ./ssmc install anything."""
    for venv, req in ((".venv", "current"), (".venv-lts", "lts")):
        stamp = ROOT / venv / ".ssmc-requirements.sha256"
        want = __import__("hashlib").sha256((ROOT / "requirements" / f"{req}.txt").read_bytes()).hexdigest()
        if not stamp.is_file() or stamp.read_text().strip() != want:
            return False
    return True


def test_both_series_side_by_side_or_in_turn(tmp_path):
    """`./ssmc test` runs the two series at once on >= 2 cores, each line prefixed with its series,
    and fails naming the series that failed (the other's result still shown); --sequential runs them
    one after the other, unprefixed."""
    import pytest
    if os.environ.get("SSMC_SERIES") == "lts":
        pytest.skip("./ssmc is one bash script for both series: run from the current series only")
    if not _both_venvs_ready():
        pytest.skip("needs both series' venvs bootstrapped (./ssmc venv both), as CI does")
    bad = tmp_path / "test_bad.py"
    bad.write_text("import os\ndef test_bad():\n    assert os.environ['SSMC_SERIES'] != 'lts'\n")
    env = {**os.environ, "SSMC_TEST_PARALLEL": "1"}
    args = ("-q", "-p", "no:cacheprovider", "--rootdir", str(tmp_path))
    res = _ssmc("test", str(bad), *args, env=env)
    assert res.returncode == 1 and "tests FAILED on series: lts" in res.stderr, res.stderr
    if (os.cpu_count() or 1) >= 2:
        assert "in parallel with the other series" in res.stderr
        assert "[current] 1 passed" in res.stdout and "[lts] 1 failed" in res.stdout, res.stdout
    res = _ssmc("test", "--sequential", str(bad), *args, env=env)
    assert res.returncode == 1 and "tests FAILED on series: lts" in res.stderr
    assert "in parallel" not in res.stderr and "[current]" not in res.stdout
    assert res.stdout.count("1 passed") == 1 and res.stdout.count("1 failed") == 1, res.stdout
