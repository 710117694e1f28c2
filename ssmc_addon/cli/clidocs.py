"""docs/cli.md, written from the argparse definitions (`build_parser()`), so that it cannot drift.

`markdown()` walks the parser: every command (and sub-command), its synopsis, every option with its
metavar, default, choices and help, the exit statuses and examples. `python tools/gen_docs.py`
writes the file; tests/core/test_structure_clidocs.py checks that the committed file equals this
text, that every example parses, and that every exit status a command returns is documented.
Nothing here imports bpy.
"""
from __future__ import annotations

import argparse

from ..core.files import paths

#: exit statuses of every command (cli.main); a command adds its own below
EXIT_CODES = {
    0: "success",
    1: "internal error (a traceback on stderr: a bug to report)",
    2: "bad input: one line on stderr naming the file or argument, the entry and the field "
       "(also argparse's own errors: an unknown option, a missing argument)",
    130: "interrupted (Ctrl-C)",
    141: "the reader of stdout went away (e.g. `... | head`): ended quietly",
}
COMMAND_EXIT_CODES = {
    "fit": {3: "the fit failed (nothing written to the library; the report says why)"},
    "bench": {1: "a benchmark failed (the others still ran)"},
    "library": {2: "`validate`: any problem in any file (one line per problem)"},
}

#: examples per command: argument lists (parsed by the test) with one line of explanation
EXAMPLES = {
    "product-info": [
        (["product-info", "../shared/data/landsat5_tm_224063"], "the MTL's band table, sun, date as JSON"),
        (["product-info", "../shared/data/landsat5_tm_224063", "--dem", "../shared/data/landsat5_tm_224063/srtm_dem.tif",
          "--atmosphere", '{"aod500": 0.2, "bands": {"B1": {"transmittance": 0.8}}}'],
         "also the band responses and the per-band atmosphere the reader derives (B1's transmittance given)"),
    ],
    "realtime": [
        (["realtime", "4"], "entry 4's OpenGL and Principled parameters (RGB) with their errors"),
        (["realtime", "8", "--bands", "multispectral", "--gamma", "1", "--json"], "10 bands, linear sensor, JSON"),
        (["realtime", "--table", "docs/realtime.md"], "the error table of every bundled entry into docs/realtime.md"),
    ],
    "eval": [
        (["eval", "--params", '{"w": [0.6, 0.3], "h": 0.06, "xi": -0.3, "s": 5}',
          "--geometry", "30,0,0", "--geometry", "60,45,180", "--quantity", "reff"],
         "reflectance factor of a two-band material at two geometries"),
        (["eval", "--code", "4", "--wavelength", "0.55,0.86", "--geometry-file", "geoms.csv"],
         "a library entry resampled to two bands, geometries from a CSV (columns i, e, psi)"),
    ],
    "library": [
        (["library", "list"], "the layered library, one line per entry"),
        (["library", "show", "4", "--json"], "one entry with its parameters and provenance"),
        (["library", "validate", "my_library/"], "every problem of every file, not only the first"),
        (["library", "add", "soil.csv", "--code", "9001", "--name", "My soil", "--class", "soil",
          "--to", "my_library/"], "w from a reflectance spectrum by exact inversion"),
    ],
    "import-terrain": [
        (["import-terrain", "dem.tif", "--classmap", "classes.tif", "--out", "terrain.blend"],
         "a terrain .blend from a GeoTIFF DEM and an SSMC class map"),
    ],
    "render": [
        (["render", "scenes/example.toml", "--out", "out/example"],
         "radiance.exr, render.json and preview.png into out/example"),
        (["render", "scenes/jacksboro.toml", "--out", "out/j", "--samples", "8", "--resolution", "320", "240"],
         "with render overrides"),
    ],
    "fit": [
        (["fit", "measurements.csv", "--code", "9002", "--name", "Fitted soil", "--out", "my_library/"],
         "fit, then write the entry, its JSON report and PNG figure"),
        (["fit", "measurements.csv", "--code", "9002", "--name", "Fitted soil", "--theta-bar", "--specular",
          "--bound", "xi=-0.5,0.5", "--dry-run", "--json"], "fit roughness and the specular term too; "
         "print the report, write nothing"),
    ],
    "bench": [
        (["bench", "--list"], "the benchmarks there are"),
        (["bench", "physics"], "run benchmarks/bench_physics.py (numbers and charts into benchmarks/results/)"),
        (["bench", "pareto", "--quick"], "speed against accuracy of every render method and setting, tiny "
         "renders (< 5 min; docs/benchmarks.md)"),
    ],
    "demo": [
        (["demo"], "render the bundled Jacksboro scene to out/demo"),
    ],
    "classify": [
        (["classify", "out/example/radiance.exr", "--out", "out/example-classes", "--truth", "render"],
         "classify a noisy render (its render.json noise model), accuracy against its code layer"),
        (["classify", "out/j/radiance.exr", "--out", "out/j-classes", "--codes", "12,901,902", "--snr", "100"],
         "three candidate codes, shot noise of SNR 100 at J/pi assumed"),
    ],
    "imagery": [
        (["imagery", "../shared/data/landsat5_tm_224063", "--dem", "../shared/data/landsat5_tm_224063/srtm_dem.tif",
          "--out", "out/landsat"], "the Landsat 5 scene: default NDVI strata learned, every map on the DEM grid"),
        (["imagery", "L1_FOLDER", "--dem", "dem.tif", "--out", "out/l1", "--training", "areas.geojson",
          "--p-value", "0.01"], "training polygons (GeoJSON, any CRS); unexplained below p = 0.01"),
    ],
}

HEADER = """# Command line reference

<!-- generated by tools/gen_docs.py from the argparse definitions (ssmc_addon/cli/clidocs.py):
do not edit; tests/core/test_structure_clidocs.py checks that this file equals the generated text -->

`python -m ssmc_addon <command> ...` under the bpy module, or inside Blender's binary
`blender -b --python-exit-code 2 -P tools/blender_cli.py -- <command> ...`. Each command is a
module `ssmc_addon/cli/cmd_<name>.py` (docs/developer.md, "The command line").
"""


def _subparsers(parser: argparse.ArgumentParser):
    for a in parser._actions:
        if isinstance(a, argparse._SubParsersAction):
            return a
    return None


def _default(v) -> str:
    if isinstance(v, str):
        root = str(paths.ROOT_DIR)
        if v.startswith(root):
            v = v[len(root):].lstrip("/\\") or "."
        return f"`{v}`"
    return f"`{v!r}`"


def _metavar(a: argparse.Action) -> str:
    if a.nargs == 0:
        return ""
    mv = a.metavar
    if mv is None:
        mv = "{" + ",".join(str(c) for c in a.choices) + "}" if a.choices else a.dest.upper()
    if isinstance(mv, tuple):
        return " ".join(mv)
    if a.nargs == "*":
        return f"[{mv} ...]"
    if a.nargs == "+":
        return f"{mv} [{mv} ...]"
    if a.nargs == "?":
        return f"[{mv}]"
    if isinstance(a.nargs, int) and a.nargs > 1:
        return " ".join([mv] * a.nargs)
    return mv


def _synopsis(prog: str, parser: argparse.ArgumentParser) -> str:
    in_group = {}
    for g in parser._mutually_exclusive_groups:
        for a in g._group_actions:
            in_group[a] = g
    parts, done = [prog], set()
    for a in parser._actions:
        if isinstance(a, argparse._HelpAction) or a.help == argparse.SUPPRESS:
            continue
        if isinstance(a, argparse._SubParsersAction):
            parts.append(a.metavar or "COMMAND")
            continue
        g = in_group.get(a)
        if g is not None:
            if id(g) in done:
                continue
            done.add(id(g))
            alts = " | ".join(f"{x.option_strings[0]} {_metavar(x)}".strip() for x in g._group_actions)
            parts.append(f"({alts})" if g.required else f"[{alts}]")
            continue
        if not a.option_strings:
            parts.append(_metavar(a))
            continue
        s = f"{a.option_strings[-1]} {_metavar(a)}".strip()
        parts.append(s if a.required else f"[{s}]")
    return " ".join(parts)


def _options(parser: argparse.ArgumentParser) -> list[str]:
    out = []
    for group in parser._action_groups:
        acts = [a for a in group._group_actions
                if not isinstance(a, (argparse._HelpAction, argparse._SubParsersAction)) and a.help != argparse.SUPPRESS]
        if not acts:
            continue
        title = group.title if group.title not in ("options", "optional arguments") else "options"
        out += ["", f"{title.capitalize()}:", "", "| argument | default | description |", "|---|---|---|"]
        for a in acts:
            name = ", ".join(f"`{o}`" for o in a.option_strings) if a.option_strings else ""
            mv = _metavar(a)
            if mv:
                name = f"{name} `{mv}`".strip()
            if a.required and a.option_strings:
                default = "required"
            elif a.nargs == 0 or a.default in (None, [], argparse.SUPPRESS) or isinstance(a, argparse._VersionAction):
                default = ""
            else:
                default = _default(a.default)
            text = (a.help or "").replace("%%", "%").replace("|", "\\|").replace("\n", " ").rstrip()
            if text and not text.endswith("."):
                text += "."
            if a.choices and not isinstance(a.choices, dict):
                text += " Choices: " + ", ".join(f"`{c}`" for c in a.choices) + "."
            if isinstance(a, argparse._AppendAction) and "repeatable" not in text.lower():
                text += " Repeatable."
            out.append(f"| {name} | {default} | {text} |")
    return out


def _exit_codes(extra: dict | None) -> list[str]:
    """Every status for the program (extra None); for a command, those it adds to them."""
    if extra is None:
        return ["", "Exit status (every command):", ""] + [f"- `{k}`: {t}" for k, t in sorted(EXIT_CODES.items())]
    lines = ["", "Exit status: " + ", ".join(f"`{k}`" for k in sorted(EXIT_CODES)) + " as for every command"
             + (", and:" if extra else ".")]
    if extra:
        lines.append("")
        lines += [f"- `{k}`: {t}" for k, t in sorted(extra.items())]
    return lines


def markdown(parser: argparse.ArgumentParser | None = None) -> str:
    """The whole of docs/cli.md."""
    from . import COMMANDS, build_parser
    parser = parser or build_parser()
    lines = [HEADER.rstrip("\n"), "", "## Synopsis", "", "```", _synopsis("python -m ssmc_addon", parser), "```"]
    lines += _options(parser)
    lines += _exit_codes(None)
    lines += ["", "## Commands", ""]
    sub = _subparsers(parser)
    for name, (_mod, help_) in COMMANDS.items():
        lines.append(f"- [`{name}`](#{name}): {help_}")
    for name, p in sub.choices.items():
        lines += ["", f"## {name}", "", COMMANDS[name][1][:1].upper() + COMMANDS[name][1][1:] + ".", "",
                  "```", _synopsis(f"python -m ssmc_addon {name}", p), "```"]
        lines += _options(p)
        inner = _subparsers(p)
        if inner is not None:
            helps = {a.dest: a.help for a in inner._choices_actions}
            for sname, sp in inner.choices.items():
                lines += ["", f"### {name} {sname}", "", (helps.get(sname) or "").rstrip(".") + ".", "",
                          "```", _synopsis(f"python -m ssmc_addon {name} {sname}", sp), "```"]
                lines += _options(sp)
        lines += _exit_codes(COMMAND_EXIT_CODES.get(name, {}))
        ex = EXAMPLES.get(name, [])
        if ex:
            lines += ["", "Examples:", "", "```"]
            for argv, why in ex:
                lines += [f"# {why}", "python -m ssmc_addon " + " ".join(_quote(a) for a in argv)]
            lines.append("```")
    return "\n".join(lines) + "\n"


def _quote(a: str) -> str:
    import shlex
    return shlex.quote(a)
