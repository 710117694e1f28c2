"""`python -m ssmc_addon library list|show CODE|validate [PATH...]|add FILE` (docs/library.md).

Exit status: 0 ok, 2 bad input (every message names the file, the entry and the field).
User library directories: ``--path DIR`` (repeatable) and the environment variable
``SSMC_LIBRARY_PATH`` (os.pathsep-separated), layered over the bundled ``materials_library/``.
"""
from __future__ import annotations

import json
import math
import os
import stat
import sys
from pathlib import Path

from ..core.materials.library_schema import control_character
from ..errors import SSMCInputError


def add_arguments(parser):
    sub = parser.add_subparsers(dest="library_command", metavar="SUBCOMMAND")
    sub.required = True

    def common(p):
        p.add_argument("--path", action="append", default=None, metavar="DIR",
                       help="user library directory or entry file, over the bundled library (repeatable; "
                            "also $SSMC_LIBRARY_PATH)")
        p.add_argument("--allow-shadow", action="store_true",
                       help="let a user entry replace a bundled entry with the same code")
        p.add_argument("--json", action="store_true", help="machine-readable output on stdout")

    p = sub.add_parser("list", help="list the entries of the layered library")
    common(p)
    p = sub.add_parser("show", help="show one entry with its parameters and provenance")
    p.add_argument("code", help="SSMC code (integer)")
    common(p)
    p = sub.add_parser("validate", help="validate entry files/directories (default: the layered library)")
    p.add_argument("paths", nargs="*", metavar="PATH", help="entry files or directories")
    common(p)
    p = sub.add_parser("add", help="add an entry: a .toml entry, a reflectance CSV or an ENVI .sli "
                                   "(w by exact inversion of r_h = 1 - gamma H(mu0))")
    p.add_argument("file", help=".toml entry, .csv (wavelength, reflectance) or .sli/.hdr ENVI library")
    p.add_argument("--to", metavar="DIR", help="library directory to write into (default: the first "
                                               "directory of $SSMC_LIBRARY_PATH)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing entry with the same code")
    p.add_argument("--dry-run", action="store_true", help="validate and print, write nothing")
    g = p.add_argument_group("importing a spectrum (.csv, .sli)")
    g.add_argument("--code", type=int, help="SSMC code of the new entry")
    g.add_argument("--name", help="entry name")
    g.add_argument("--class", dest="klass", help="entry class (soil, sand, rock, vegetation, ...)")
    g.add_argument("--spectrum", help="ENVI .sli: spectrum name or index")
    g.add_argument("--template", type=int, metavar="CODE",
                   help="copy the non-w parameters (with provenance) from this library entry; default: "
                        "documented nominal values")
    g.add_argument("--mu0", default=None,
                   help="cosine of the incidence the reflectance corresponds to (default cos 45 deg), or "
                        "'hemispherical' for a bihemispherical albedo")
    g.add_argument("--step-um", type=float, default=0.05, help="wavelength step of the stored w table (um)")
    g.add_argument("--wavelength-unit", choices=("um", "nm"), help="CSV wavelength unit (default: header/magnitude)")
    g.add_argument("--scale", type=float, help="multiply reflectance (0.01 for percent)")
    g.add_argument("--source", help="provenance text for the spectrum (default: file and spectrum name)")
    g.add_argument("--licence", help="licence of the spectrum data")
    g.add_argument("--description", default="", help="entry description")
    common(p)


def _lib(args, **kw):
    from ..core.materials.library import load_library
    return load_library(args.path, allow_shadow=args.allow_shadow, **kw)


def _print_json(obj):
    json.dump(obj, sys.stdout, indent=2, allow_nan=False)
    sys.stdout.write("\n")


def run(args) -> int:
    return {"list": _list, "show": _show, "validate": _validate, "add": _add}[args.library_command](args)


def _list(args) -> int:
    lib = _lib(args)
    if args.json:
        _print_json({"count": len(lib), "entries": [e.summary() for e in lib],
                     "shadowed": [{"code": c, "bundled": a, "by": b} for c, a, b in lib.shadowed]})
        return 0
    print(f"{'code':>5}  {'class':<10} {'w':<16} {'spec':<4} {'layer':<7} name")
    for e in lib:
        s = e.summary()
        w = s["w_range"]
        wtxt = f"{w[0]:.3f}" if math.isclose(w[0], w[1]) else f"{w[0]:.3f}-{w[1]:.3f}"
        wtxt += " (spec)" if s["w_kind"] == "spectral" else ""
        print(f"{e.code:>5}  {e.klass:<10} {wtxt:<16} {'yes' if s['specular'] else '-':<4} "
              f"{e.layer:<7} {e.name}")
    print(f"{len(lib)} entries")
    return 0


def _show(args) -> int:
    lib = _lib(args)
    e = lib.get(args.code)
    if args.json:
        _print_json({"code": e.code, "source_file": str(e.source_file), "layer": e.layer, "entry": e.data})
        return 0
    print(f"SSMC {e.code}: {e.name}  [{e.klass}]  ({e.layer}: {e.source_file})")
    if e.description:
        print(f"  {e.description}")
    p = e.raw_params
    for k, v in p.items():
        if k == "w" or k == "b0":
            if isinstance(v, dict) and "wavelength_um" in v:
                wl, val = v["wavelength_um"], v["value"]
                txt = (f"spectral, {len(wl)} samples {wl[0]:g}-{wl[-1]:g} um, "
                       f"{min(val):.4f}..{max(val):.4f}")
            elif isinstance(v, dict):
                txt = ", ".join(f"{b}={x:g}" for b, x in v["bands"].items())
            else:
                txt = f"{v:g}"
        else:
            txt = f"{v:g}" if isinstance(v, float) else str(v)
        pr = e.provenance.get(k)
        tag = "" if pr is None else (" [nominal]" if pr.get("nominal") else " [measured/derived]")
        print(f"  {k:<16} {txt}{tag}")
        if pr is not None:
            print(f"  {'':<16}   source: {pr['source']}")
            why = pr.get("reasoning") or pr.get("method")
            print(f"  {'':<16}   {'why' if pr.get('reasoning') else 'method'}: {why}")
            if "uncertainty" in pr:
                u = pr["uncertainty"]
                utxt = f"{u:g}" if isinstance(u, float) else f"{min(u):.4g}..{max(u):.4g} (per sample)"
                print(f"  {'':<16}   uncertainty: {utxt}")
            if "licence" in pr:
                print(f"  {'':<16}   licence: {pr['licence']}")
    for k, v in e.thermal.items():
        print(f"  thermal.{k:<8} {v}")
    return 0


def _validate(args) -> int:
    from ..core.materials.library import LIBRARY_DIR, _files_in, collect_library, library_layers
    if args.paths:
        # the given files/directories are one layer (a code twice among them is a duplicate),
        # checked over the bundled library (shadowing a bundled code is a problem too)
        given = [Path(p) for p in args.paths]
        bundled = LIBRARY_DIR.resolve()
        inside = any(p.resolve() == bundled or bundled in p.resolve().parents for p in given)
        layers = [("user", given)] + ([] if inside else [("bundled", [LIBRARY_DIR])])
    else:
        layers = library_layers(args.path)
    lib, problems = collect_library(layers, allow_shadow=args.allow_shadow)
    for p in (Path(x) for x in args.paths):
        # a folder given to validate that holds no entry at all is a mistake (a wrong folder, or
        # entries not named *.toml), not "OK: 0 entries"
        if p.is_dir() and not _files_in(p):
            problems.append(SSMCInputError("no entry files (*.toml) in this folder: nothing to "
                                           "validate", file=p, entry="?", field="(path)"))
    n = len(lib) if not args.paths else sum(1 for e in lib if e.layer == "user")
    where = ", ".join(args.paths) if args.paths else ", ".join(str(p) for _, ps in layers for p in ps)
    if args.json:
        _print_json({"ok": not problems, "entries": n, "paths": where,
                     "errors": [{"file": e.file, "entry": e.entry, "field": e.field, "message": e.message,
                                 "text": str(e)} for e in problems]})
    else:
        for e in problems:
            print(f"ssmc_addon library: error: {e}", file=sys.stderr)
        if not problems:
            print(f"OK: {n} entries valid ({where})")
        else:
            print(f"{len(problems)} problem(s) in {where}", file=sys.stderr)
    return 2 if problems else 0


def _target_dir(args) -> Path:
    if args.to:
        return Path(args.to).expanduser()
    env = [s for s in os.environ.get("SSMC_LIBRARY_PATH", "").split(os.pathsep) if s.strip()]
    if env:
        return Path(env[0]).expanduser()
    raise SSMCInputError("where to? give --to DIR or set SSMC_LIBRARY_PATH (the bundled library is "
                         "written only by tools/derive_library.py)", field="--to")


def _add(args) -> int:
    from ..core.materials import importers
    from ..core.materials.library import Entry, read_entry_file, refuse_bundled, render_entry, write_entry
    src = Path(args.file)
    if not src.exists():
        raise SSMCInputError("no such file", file=src, entry="?", field="(file)")
    if args.to or os.environ.get("SSMC_LIBRARY_PATH", "").strip():
        # the bundled library (also through a symlink or a relative path) is refused before any work
        refuse_bundled(_target_dir(args), field="--to" if args.to else "SSMC_LIBRARY_PATH")
    for opt, text in (("--name", args.name), ("--class", args.klass)):
        if text is not None:
            bad = control_character(text)
            if bad:
                raise SSMCInputError(f"{bad} (not allowed in a one-line name)", file=src, entry="?",
                                     field=opt)
    suffix = src.suffix.lower()
    if suffix == ".toml":
        data, errs = read_entry_file(src)
        if errs:
            raise errs[0]
    elif suffix in (".csv", ".txt", ".sli", ".hdr"):
        missing = [o for o, v in (("--code", args.code), ("--name", args.name), ("--class", args.klass))
                   if v is None]
        if missing:
            raise SSMCInputError(f"importing a spectrum needs {', '.join(missing)}", file=src, entry="?",
                                 field=missing[0])
        mu0 = None
        if args.mu0 is not None:
            if args.mu0 == "hemispherical":
                mu0 = "hemispherical"
            else:
                try:
                    mu0 = float(args.mu0)
                except ValueError:
                    raise SSMCInputError(f"--mu0 must be a number in (0, 1] or 'hemispherical', got "
                                         f"{args.mu0!r}", field="--mu0") from None
                if not 0 < mu0 <= 1:
                    raise SSMCInputError(f"--mu0 must be in (0, 1], got {mu0}", field="--mu0")
        if suffix in (".sli", ".hdr"):
            if args.spectrum is None:
                raise SSMCInputError("an ENVI library holds many spectra: choose one with --spectrum NAME|INDEX",
                                     file=src, entry="?", field="--spectrum")
            sli = importers.read_envi_sli(src)
            spec = sli.spectrum(args.spectrum)
        else:
            spec = importers.read_csv_spectrum(src, wavelength_unit=args.wavelength_unit, scale=args.scale)
        # the grid is counted (and the step checked) before anything is allocated or inverted
        importers.grid_count(spec.wavelength_um, args.step_um, file=src, entry=args.code, field="--step-um")
        template = None
        if args.template is not None:
            template = _lib(args).get(args.template)
        print(f"importing '{spec.name}' ({spec.wavelength_um.size} samples, "
              f"{spec.wavelength_um[0]:g}-{spec.wavelength_um[-1]:g} um): inverting w ...",
              file=sys.stderr, flush=True)
        data = importers.entry_from_spectrum(
            spec, code=args.code, name=args.name, klass=args.klass, template=template, mu0=mu0,
            step_um=args.step_um, source=args.source, licence=args.licence, description=args.description)
    else:
        raise SSMCInputError(f"unsupported file type '{src.suffix}' (.toml entry, .csv spectrum, .sli/.hdr "
                             f"ENVI library)", file=src, entry="?", field="(file)")
    data, text = render_entry(data)
    code = data["code"]
    target = _target_dir(args)
    if not target.is_dir():
        if os.path.lexists(target):             # a file, FIFO or dangling link: not "does not exist"
            from ..core.files.textread import file_kind
            st = os.lstat(target)
            what = ("a dangling symbolic link" if stat.S_ISLNK(st.st_mode) and not target.exists() else
                    "a file" if target.is_file() else "a " + file_kind(os.stat(target).st_mode))
            raise SSMCInputError(f"is {what}, not a library directory", file=target, entry=code, field="--to")
        raise SSMCInputError("target library directory does not exist (create it first)", file=target,
                             entry=code, field="--to")
    # a code held elsewhere in the layered library would be shadowed by (or shadow) the new entry;
    # a code already in the target directory is write_entry's to refuse (without --overwrite)
    lib = _lib(args)
    if code in lib:
        other = lib.get(code)
        elsewhere = other.source_file is None or Path(other.source_file).parent.resolve() != target.resolve()
        if elsewhere and not args.allow_shadow:
            raise SSMCInputError(f"code {code} is the {other.layer} entry '{other.name}' ({other.source_file}); "
                                 f"choose another code or pass --allow-shadow", file=src, entry=code,
                                 field="code")
    if args.dry_run:
        sys.stdout.write(text)
        return 0
    # the entry file it would write is never the file it read (--overwrite on an entry already in
    # --to rewrote the input itself, dropping the user's comments and layout)
    from ..core.files.atomic import check_distinct_files
    from ..core.materials.library import entry_target
    if args.overwrite:           # (without it write_entry refuses any existing file already)
        check_distinct_files([("FILE", src)], [("--to", entry_target(data, target))])
    path = write_entry(data, target, overwrite=args.overwrite)
    entry = Entry(data, path)
    if args.json:
        _print_json({"written": str(path), "entry": entry.summary()})
    else:
        print(f"wrote SSMC {code} '{data['name']}' to {path}")
    return 0
