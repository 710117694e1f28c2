"""docs/cli.md is generated from the argparse definitions (ssmc_addon/cli/clidocs.py, written by
tools/gen_docs.py) and cannot drift: the committed file equals the generated text, every command,
sub-command and option is in it, every example parses, and every exit status a command returns is
documented (issue #20 item 4)."""
from __future__ import annotations

import argparse
import ast
import os
import subprocess
import sys
from pathlib import Path

import pytest

from ssmc_addon import cli
from ssmc_addon.cli import clidocs

ROOT = Path(__file__).resolve().parents[2]
CLI_MD = ROOT / "docs" / "cli.md"


def _sub(parser):
    return next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))


def test_committed_cli_md_equals_the_generated_text():
    assert CLI_MD.read_text(encoding="utf-8") == clidocs.markdown(), \
        "docs/cli.md differs from the argparse definitions: run tools/gen_docs.py"


def test_gen_docs_check_passes_and_the_text_does_not_depend_on_the_terminal():
    env = dict(os.environ, PYTHONPATH=str(ROOT), PYTHONNOUSERSITE="1", COLUMNS="37")
    res = subprocess.run([sys.executable, str(ROOT / "tools" / "gen_docs.py"), "--check"], capture_output=True,
                         text=True, cwd=ROOT, env=env, timeout=120)
    assert res.returncode == 0, res.stdout + res.stderr


def test_every_command_subcommand_and_option_is_documented():
    text = CLI_MD.read_text(encoding="utf-8")
    parser = cli.build_parser()
    for name, p in _sub(parser).choices.items():
        assert f"\n## {name}\n" in text, name
        parsers = [(name, p)]
        inner = next((a for a in p._actions if isinstance(a, argparse._SubParsersAction)), None)
        if inner is not None:
            for sname, sp in inner.choices.items():
                assert f"\n### {name} {sname}\n" in text, (name, sname)
                parsers.append((f"{name} {sname}", sp))
        for where, pp in parsers:
            for a in pp._actions:
                if isinstance(a, (argparse._HelpAction, argparse._SubParsersAction)):
                    continue
                for o in a.option_strings:
                    assert f"`{o}`" in text, (where, o)
    assert "cli.md" in (ROOT / "ssmc_addon" / "cli" / "__init__.py").read_text(encoding="utf-8")


def test_every_command_has_an_example_and_every_example_parses():
    parser = cli.build_parser()
    assert set(clidocs.EXAMPLES) == set(cli.COMMANDS)
    for name, examples in clidocs.EXAMPLES.items():
        assert examples, name
        for argv, why in examples:
            assert argv[0] == name and why
            args = parser.parse_args(argv)            # exits 2 (fails the test) if it does not parse
            assert args.command == name


def _returned_codes(path: Path) -> set:
    """Integer literals a command module's run() path returns (return 3, return 2 if ... else 0)."""
    codes = set()

    def status_literals(node):       # int literals of the returned value itself, not a call's arguments
        if isinstance(node, ast.Constant) and type(node.value) is int:
            codes.add(node.value)
        elif not isinstance(node, (ast.Call, ast.Subscript, ast.Dict, ast.List, ast.ListComp, ast.DictComp)):
            for child in ast.iter_child_nodes(node):
                status_literals(child)

    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.Return) and node.value is not None:
            status_literals(node.value)
    return codes


@pytest.mark.parametrize("name", sorted(cli.COMMANDS))
def test_every_exit_status_a_command_returns_is_documented(name):
    modname = cli.COMMANDS[name][0]
    codes = _returned_codes(ROOT / "ssmc_addon" / "cli" / f"{modname}.py")
    documented = set(clidocs.EXIT_CODES) | set(clidocs.COMMAND_EXIT_CODES.get(name, {}))
    assert codes <= documented, (name, codes - documented)
    if name == "fit":
        assert 3 in codes
