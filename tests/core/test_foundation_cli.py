"""The command line: `python -m ssmc_addon --help` lists every command without importing bpy, a
wrong argument exits 2 with a one-line message, bad input (SSMCInputError) exits 2 naming the
file/field, an internal error exits 1 with a traceback; tools/blender_cli.py shares all of it."""
from __future__ import annotations

import os
import subprocess
import sys
import types
from pathlib import Path

import pytest

from ssmc_addon import cli
from ssmc_addon.errors import SSMCInputError

ROOT = Path(__file__).resolve().parents[2]


def _run(*args, script=None):
    cmd = [sys.executable, *( [str(script)] if script else ["-m", "ssmc_addon"]), *args]
    env = dict(os.environ, PYTHONNOUSERSITE="1", PYTHONPATH=str(ROOT))
    return subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT, env=env, timeout=120)


def test_help_lists_every_command_and_imports_no_bpy():
    code = ("import sys; from ssmc_addon.cli import main\n"
            "try:\n    main(['--help'])\nexcept SystemExit as e:\n    rc = e.code\n"
            "print('BPY_IMPORTED' if 'bpy' in sys.modules else 'NO_BPY', rc)")
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT,
                         env=dict(os.environ, PYTHONPATH=str(ROOT)), timeout=120)
    assert res.returncode == 0, res.stderr
    for name in cli.COMMANDS:
        assert name in res.stdout
    assert res.stdout.strip().endswith("NO_BPY 0")


def test_help_of_each_available_command():
    for name, (modname, _) in cli.COMMANDS.items():
        with pytest.raises(SystemExit) as exc:
            cli.main([name, "--help"])
        assert exc.value.code == 0, name


def test_module_entry_help_and_version():
    res = _run("--help")
    assert res.returncode == 0 and "bench" in res.stdout
    res = _run("--version")
    assert res.returncode == 0 and res.stdout.startswith("ssmc_addon ")


@pytest.mark.parametrize("argv", [["--no-such-option"], ["no-such-command"], [], ["bench", "--bogus"]])
def test_wrong_argument_exits_2_with_a_message(argv):
    res = _run(*argv)
    assert res.returncode == 2
    last = res.stderr.strip().splitlines()[-1]
    assert "error:" in last and "Traceback" not in res.stderr


def _fake_command(monkeypatch, run):
    mod = types.SimpleNamespace(add_arguments=lambda p: p.add_argument("--x"), run=run)
    monkeypatch.setitem(cli.COMMANDS, "zz-test", ("cmd_zz_test", "test command"))
    real = cli._load
    monkeypatch.setattr(cli, "_load", lambda m: mod if m == "cmd_zz_test" else real(m))


def test_input_error_exits_2_naming_file_and_field(monkeypatch, capsys):
    def run(args):
        raise SSMCInputError("must be in [0, 1], got 1.5", file="lib/x.toml", entry=17, field="w")
    _fake_command(monkeypatch, run)
    assert cli.main(["zz-test"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1
    assert "lib/x.toml" in err and "entry 17" in err and "'w'" in err and "1.5" in err


def test_internal_error_exits_1_with_traceback(monkeypatch, capsys):
    def run(args):
        raise ZeroDivisionError("boom")
    _fake_command(monkeypatch, run)
    assert cli.main(["zz-test"]) == 1
    err = capsys.readouterr().err
    assert "Traceback" in err and "ZeroDivisionError: boom" in err


def test_success_returns_0_and_passes_arguments(monkeypatch):
    seen = {}
    _fake_command(monkeypatch, lambda args: seen.setdefault("x", args.x) and None)
    assert cli.main(["zz-test", "--x", "7"]) == 0 and seen["x"] == "7"


def test_blender_cli_script_shares_argument_handling():
    script = ROOT / "tools" / "blender_cli.py"
    # Blender's binary puts its own options before '--'.
    res = _run("-b", "--python-exit-code", "2", "-P", "tools/blender_cli.py", "--", "--help", script=script)
    assert res.returncode == 0 and "bench" in res.stdout
    res = _run("--", "no-such-command", script=script)
    assert res.returncode == 2 and "invalid choice" in res.stderr


def test_bench_list_and_unknown_name(tmp_path, monkeypatch, capsys):
    from ssmc_addon.cli import cmd_bench
    (tmp_path / "bench_alpha.py").write_text('"""Alpha: prints its args."""\nimport sys\nprint(sys.argv[1:])\n')
    (tmp_path / "bench_fails.py").write_text('"""Fails."""\nraise SystemExit(3)\n')
    monkeypatch.setattr(cmd_bench, "BENCH_DIR", tmp_path)
    assert cli.main(["bench", "--list"]) == 0
    out = capsys.readouterr().out
    assert "alpha" in out and "Alpha: prints its args." in out and "fails" in out
    assert cli.main(["bench", "nope"]) == 2
    assert "unknown benchmark 'nope'" in capsys.readouterr().err
    assert cli.main(["bench", "alpha", "--args", "--quick 2"]) == 0
    assert cli.main(["bench", "fails"]) == 1
