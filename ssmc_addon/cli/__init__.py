"""Command line: `python -m ssmc_addon <command> ...` (bpy module) or, inside Blender's binary,
`blender -b --python-exit-code 2 -P tools/blender_cli.py -- <command> ...`.

Exit status: 0 success, 2 bad input (one line naming the file or argument), 1 internal error,
128 + N after signal N (SIGINT 130, SIGTERM 143: a clean exit, temporaries removed).
Every command runs with its own temporary folder (`_private_tmp`): TMPDIR/TEMP/TMP and `tempfile`
point at ``<system temp>/ssmc_cli_~<pid>-<host>~<random>.tmp`` while it runs, so what bpy (its
``blender_*`` session folder) and any library put there is removed when the command ends, and what
a killed command left there (and in older versions' ``ssmc_render_*`` folders) is removed by the
next one (core.files.atomic.cleanup_system_temps).
Each sub-command lives in its own module `ssmc_addon.cli.cmd_<name>` exposing
`add_arguments(parser)` and `run(args) -> int`; modules are imported lazily so that `--help`
and core-only commands never import bpy. docs/cli.md (every command, option, exit status and
example) is generated from these parsers by `tools/gen_docs.py` (`cli.clidocs`); a test checks it.
"""
from __future__ import annotations

import argparse
import contextlib
import importlib
import os
import sys
import traceback

from ..errors import SSMCInputError

# name -> (module, one-line help); docs/cli.md is generated from the parsers (tools/gen_docs.py).
COMMANDS = {
    "eval": ("cmd_eval", "evaluate a material's Hapke-Shepard terms at geometries (JSON out)"),
    "library": ("cmd_library", "list, show, validate and add SSMC library entries"),
    "import-terrain": ("cmd_terrain", "build a terrain .blend from a DEM and an optional SSMC class map"),
    "render": ("cmd_render", "render a scene file to multi-band radiance OpenEXR + metadata"),
    "fit": ("cmd_fit", "fit Hapke-Shepard parameters to measurements -> library entry"),
    "bench": ("cmd_bench", "run benchmarks (numbers and charts into benchmarks/results/)"),
    "demo": ("cmd_demo", "render the bundled default scene (what ./ssmc demo runs)"),
    "classify": ("cmd_classify", "per-pixel SSMC codes from a radiance image (maximum likelihood, noise model)"),
    "imagery": ("cmd_imagery", "a sensor product and its DEM in: learned entries, class / chi-square / w / "
                               "terrain-normalised reflectance maps"),
    "realtime": ("cmd_realtime", "map an entry to OpenGL / Principled real-time parameters, with their errors"),
    "product-info": ("cmd_product_info", "the parsed metadata of a Landsat Level-1 product folder as JSON"),
}


class _Parser(argparse.ArgumentParser):
    """argparse exits 2 on bad arguments already; keep its message to one line plus usage."""


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="python -m ssmc_addon",
                     description="SSMC terrain: Hapke-Shepard materials, terrain and band rendering.")
    from .. import __version__
    parser.add_argument("--version", action="version", version=f"ssmc_addon {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    for name, (modname, help_) in COMMANDS.items():
        mod = _load(modname)
        p = sub.add_parser(name, help=help_ if mod is not None else f"{help_} [not in this build]",
                           description=help_)
        if mod is not None:
            mod.add_arguments(p)
            p.set_defaults(_run=mod.run)
        else:
            p.set_defaults(_run=None)
    return parser


def _load(modname: str):
    try:
        return importlib.import_module(f"{__name__}.{modname}")
    except ModuleNotFoundError as exc:
        if exc.name == f"{__name__}.{modname}":
            return None  # command not built yet
        raise


def main(argv: list[str] | None = None) -> int:
    if argv is None:
        argv = sys.argv[1:]
    parser = build_parser()
    args = parser.parse_args(argv)  # exits 2 with a message on a wrong argument
    if args._run is None:
        print(f"ssmc_addon: command '{args.command}' is not available in this build", file=sys.stderr)
        return 2
    from ..core.files.atomic import signals_as_exceptions
    try:
        # SIGTERM / SIGHUP anywhere in any command raise core.files.atomic.Interrupted, so that every
        # atomic write removes its temporary and the private folder goes (exit 128 + signum)
        with signals_as_exceptions(), _private_tmp():
            rc = args._run(args)
        return 0 if rc is None else int(rc)
    except SSMCInputError as exc:
        print(f"ssmc_addon {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except BrokenPipeError:  # e.g. `... | head`: the reader left; end quietly like a SIGPIPE'd tool
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        return 141
    except KeyboardInterrupt as exc:   # SIGINT, or SIGTERM/SIGHUP as core.files.atomic.Interrupted
        signum = getattr(exc, "signum", 2)
        print(f"ssmc_addon {args.command}: interrupted (signal {signum})", file=sys.stderr)
        return 128 + signum
    except Exception:  # internal error: full traceback, exit 1
        traceback.print_exc()
        return 1


@contextlib.contextmanager
def _private_tmp():
    """The command's private temporary folder (see the module docstring). bpy reads TMPDIR when it
    is imported, which every command does lazily, inside this block."""
    from ..core.files.atomic import cleanup_system_temps, private_tempdir
    cleanup_system_temps()         # what killed commands left there (dead owners; see core.files.atomic)
    saved = {k: os.environ.get(k) for k in ("TMPDIR", "TEMP", "TMP")}
    with private_tempdir(prefix="ssmc_cli_", as_default=True) as d:
        os.environ.update({k: str(d) for k in saved})
        try:
            yield d
        finally:
            for k, v in saved.items():
                if v is None:
                    os.environ.pop(k, None)
                else:
                    os.environ[k] = v
