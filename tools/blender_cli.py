"""The SSMC command line inside Blender's own binary (not the pip bpy module):

    blender -b --python-exit-code 2 -P tools/blender_cli.py -- <command> [args ...]

e.g. `blender -b --python-exit-code 2 -P tools/blender_cli.py -- render scenes/default.toml --out out/r`.
Everything after `--` goes to the same parser and dispatcher as `python -m ssmc_addon <command>`
(ssmc_addon/cli), with the same exit status: 0 success, 2 bad input, 1 internal error
(`--python-exit-code 2` also makes an uncaught exception in this script itself exit 2 instead of 0).
Run from a repository checkout: the checkout's ssmc_addon/ is put first on sys.path. Under the pip
bpy module the same file works with plain Python: `python tools/blender_cli.py -- --help`.
"""
from __future__ import annotations

import os
import sys


def command_argv(argv: list[str]) -> list[str]:
    """Blender passes its own options in sys.argv: the command is everything after the first '--'
    (with no '--', e.g. under plain Python, everything after the script name)."""
    return argv[argv.index("--") + 1:] if "--" in argv else argv[1:]


def main(argv: list[str] | None = None) -> int:
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    if root not in sys.path:
        sys.path.insert(0, root)
    from ssmc_addon.cli import main as cli_main
    try:
        return cli_main(command_argv(sys.argv if argv is None else argv))
    except SystemExit as exc:  # argparse (--help: 0, bad argument: 2)
        return exc.code if isinstance(exc.code, int) else (0 if exc.code is None else 2)


if __name__ == "__main__":
    code = main()
    sys.stdout.flush()
    sys.stderr.flush()
    # Blender's binary keeps running after a -P script unless told otherwise: exit with the status.
    sys.exit(code)
