"""`fit MEASUREMENTS --code N --name NAME [--out PATH] [--json]`: fit Hapke-Shepard parameters to
measured reflectance and write a library entry, a JSON report and a PNG figure (docs/fitting.md).

Writes (each atomically; nothing is written when the input, the settings or the entry are bad):
- the library entry: PATH (a .toml file or a library directory: there the file that already holds
  the code, else `<code>_<name>.toml`), default `./<code>_<name>.toml`; an existing code is never
  overwritten without --overwrite. That file is resolved once, before the fit, and is the one
  checked against the inputs and the other outputs and the one written;
- the report `<entry stem>.fit.json` and the figure `<entry stem>.fit.png` beside it (or
  --report / --figure); an existing report or figure is not replaced without --overwrite
  (checked before the fit, with --dry-run too).
`--dry-run` fits and reports without writing the entry. `--json` prints the report on stdout.
Exit 0 when the fit is written, 2 for bad input, 3 when the fit failed (nothing written to the
library), 1 for an internal error.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from ..errors import SSMCInputError


def add_arguments(p: argparse.ArgumentParser) -> None:
    # choices, defaults and bounds come from their declarations (core.physics.paramspec, core.physics.hfunc,
    # core.fit.fitting), so that the help and the checks cannot disagree
    from ..core.physics import paramspec
    from ..core.fit.fit_model import B0_MODES, DEFAULT_BOUNDS, LOSSES, FitSettings
    from ..core.physics.hfunc import H_METHODS
    phase = paramspec.spec("phase")
    ranges = ", ".join(f"{k} {lo:g}..{hi:g}" for k, (lo, hi) in DEFAULT_BOUNDS.items())
    p.add_argument("measurements", metavar="MEASUREMENTS", nargs="+",
                   help="measurement CSV(s) (docs/fitting.md); several files (e.g. one per incidence "
                        "angle, same bands) are fitted together: shape parameters shared, w per band")
    p.add_argument("--code", type=int, required=True, help="SSMC code of the new entry (1..32767)")
    p.add_argument("--name", required=True, help="name of the new entry")
    p.add_argument("--class", dest="klass", default="soil",
                   help="material class of the entry (default soil; see docs/library.md)")
    p.add_argument("--description", default=None, help="description of the entry")
    p.add_argument("--out", default=None, metavar="PATH",
                   help="entry file (.toml) or library directory (default: ./<code>_<name>.toml)")
    p.add_argument("--report", default=None, metavar="FILE", help="JSON report (default beside the entry)")
    p.add_argument("--figure", default=None, metavar="FILE", help="PNG figure (default beside the entry)")
    p.add_argument("--json", action="store_true", help="print the JSON report on stdout")
    p.add_argument("--dry-run", action="store_true", help="fit and report, do not write the entry")
    p.add_argument("--overwrite", action="store_true", help="replace an existing entry with this code, and an existing report or figure")
    p.add_argument("--strict", action="store_true",
                   help="refuse to write an entry with parameters the data cannot constrain (the "
                        "report and figure are still written, saying why)")
    p.add_argument("--quantity", default=None,
                   help="quantity of the values if the file does not say (reff|radiance_factor|brdf|r|radiance)")
    p.add_argument("--percent", action="store_true",
                   help="the values are reflectance in percent (0-100): divide them (and sigma) by 100 "
                        "(a file whose median reflectance factor exceeds 1.5 is refused without it)")
    g = p.add_argument_group("fit settings")
    g.add_argument("--h-function", default=FitSettings.h_function, choices=H_METHODS,
                   help=f"H-function (default {FitSettings.h_function})")
    g.add_argument("--phase", default=FitSettings.phase, choices=phase.choices,
                   help="phase function: " + ", ".join(
                       f"{c} ({phase.choice_docs[c][1]}: {', '.join(paramspec.phase_params(c))})"
                       for c in phase.choices) + f" (default {FitSettings.phase})")
    g.add_argument("--b0", default=FitSettings.b0, choices=B0_MODES,
                   help="opposition amplitude: paper = exp(-w/2), shared = one fitted b0, per_band")
    g.add_argument("--theta-bar", action="store_true", help="fit Hapke 1984 roughness theta-bar")
    g.add_argument("--specular", action="store_true", help="fit the Shepard specular term (n, s)")
    g.add_argument("--azimuth-offset", action="store_true",
                   help="fit an offset (deg) added to every azimuth (instrument/sample alignment)")
    g.add_argument("--loss", default=FitSettings.loss, choices=LOSSES,
                   help="least-squares loss (robust losses reduce the weight of outliers)")
    g.add_argument("--f-scale", type=float, default=None,
                   help="robust-loss scale in weighted-residual units (default 3 x 1.4826 MAD)")
    g.add_argument("--starts", type=int, default=8, help="number of Latin-hypercube starts (default 8)")
    g.add_argument("--seed", type=int, default=0, help="seed of the starts, 0..2147483647 (default 0)")
    g.add_argument("--no-sigma", action="store_true", help="ignore sigma columns (unweighted fit)")
    g.add_argument("--outliers", default="flag", choices=("flag", "drop"),
                   help="flag outliers in the report, or drop them and refit (default flag)")
    g.add_argument("--outlier-threshold", type=float, default=5.0,
                   help="robust z-score beyond which a value is an outlier (default 5)")
    g.add_argument("--bootstrap", type=int, default=None, metavar="N",
                   help="also bootstrap over geometries: N refits, 68%%/95%% percentile intervals in the "
                        "report (uncertainty beyond the linearised sigma; e.g. 100)")
    g.add_argument("--compare-models", action="store_true",
                   help="also fit hg1/dhg x roughness on/off x specular on/off on the same values and "
                        "report a table with AIC and BIC")
    g.add_argument("--fix", action="append", default=[], metavar="NAME=VALUE",
                   help="hold a parameter fixed, e.g. --fix h=0.06 (repeatable)")
    g.add_argument("--bound", action="append", default=[], metavar="NAME=LO,HI",
                   help=f"narrow a parameter's bounds, e.g. --bound xi=-0.5,0.5 (repeatable); default "
                        f"bounds: {ranges}")


def settings_from_args(args):
    from ..core.fit.fit_model import FitSettings
    from ..core.render.scene import INT32_MAX
    if not 0 <= args.seed <= INT32_MAX:      # numpy refuses a negative seed (a traceback after reading)
        raise SSMCInputError(f"must be an integer in 0..{INT32_MAX}, got {args.seed}", field="--seed")
    fixed = []
    for item in args.fix:
        name, _, val = item.partition("=")
        try:
            fixed.append((name.strip(), float(val)))
        except ValueError:
            raise SSMCInputError(f"--fix needs NAME=VALUE, got {item!r}", field="--fix") from None
    bounds = []
    for item in args.bound:
        name, _, val = item.partition("=")
        try:
            lo, hi = (float(x) for x in val.split(","))
        except ValueError:
            raise SSMCInputError(f"--bound needs NAME=LO,HI, got {item!r}", field="--bound") from None
        bounds.append((name.strip(), lo, hi))
    both = sorted({n for n, _ in fixed} & {n for n, _, _ in bounds})
    if both:   # the fixed value wins inside the fit, so the bound would be silently ignored
        n = both[0]
        fx = next(item for item in args.fix if item.partition("=")[0].strip() == n)
        bd = next(item for item in args.bound if item.partition("=")[0].strip() == n)
        raise SSMCInputError(f"--fix {fx} and --bound {bd} name the same parameter '{n}': a fixed parameter is "
                             "not fitted, so the bound would be ignored; give one or the other",
                             field="--fix/--bound")
    return FitSettings(h_function=args.h_function, phase=args.phase, b0=args.b0,
                       fit_theta_bar=args.theta_bar, specular=args.specular,
                       azimuth_offset=args.azimuth_offset, loss=args.loss, f_scale=args.f_scale,
                       n_starts=args.starts, seed=args.seed, use_sigma=not args.no_sigma,
                       outliers=args.outliers, outlier_threshold=args.outlier_threshold,
                       fixed=tuple(fixed), bounds=tuple(bounds),
                       uncertainty="linear" if args.bootstrap is None else "bootstrap",
                       n_bootstrap=FitSettings.n_bootstrap if args.bootstrap is None else args.bootstrap,
                       compare_models=args.compare_models).validate()


def check_code_free(code: int, *, overwrite: bool, target: Path | None = None):
    """An SSMC code already in the loaded library (bundled or SSMC_LIBRARY_PATH) is an error: a
    fitted entry must not silently shadow it (an entry in the target file/dir itself may be
    replaced with overwrite)."""
    from ..core.materials.library import load_library
    try:
        lib = load_library()
    except SSMCInputError:
        return  # a broken user library is reported by `library validate`, not here
    if code in lib:
        e = lib.get(code)
        same = target is not None and e.source_file is not None and (
            Path(e.source_file).resolve() == target.resolve()
            or (target.is_dir() and Path(e.source_file).resolve().parent == target.resolve()))
        if not (same and overwrite):
            raise SSMCInputError(f"code {code} is already used by '{e.name}' ({e.source_file}); "
                                 "choose another code" + ("" if same else ""),
                                 file=e.source_file, entry=code, field="--code")


def run(args) -> int:
    from ..core.fit import fit_report
    from ..core.fit.fitting import fit
    from ..core.materials.library import entry_filename, entry_target, refuse_bundled, render_entry
    from ..core.fit.measurements import combine, read_measurements

    settings = settings_from_args(args)
    if not (1 <= args.code <= 32767):
        raise SSMCInputError(f"code {args.code} is outside 1..32767", field="--code")
    meas = combine([read_measurements(f, quantity=args.quantity, percent=args.percent)
                    for f in args.measurements])
    out = Path(args.out) if args.out else None
    for label, pth in (("--out", out or Path.cwd()), ("--report", args.report), ("--figure", args.figure)):
        if pth is None:
            continue
        pth = Path(pth)
        folder = pth if (label == "--out" and pth.suffix != ".toml") else pth.parent
        from ..core.files.atomic import (check_output_dir, check_output_file)  # not below a file, no dangling link
        (check_output_dir if folder == pth else check_output_file)(pth, field=label)
        if not folder.is_dir():
            raise SSMCInputError(f"folder {folder} does not exist", file=pth, field=label)
        refuse_bundled(pth, field=label, entry=args.code)   # before the fit, nothing written
    # the one file the entry goes to, resolved once: checked against the inputs and the other
    # outputs here and written after the fit under exactly this name (in a library folder the file
    # that already holds the code, as write_entry would pick it, else <code>_<name>.toml)
    stub = {"code": args.code, "name": args.name}
    base = (Path.cwd() / entry_filename(stub) if out is None else entry_target(stub, out))
    stem = base.with_suffix("")
    report_path = Path(args.report) if args.report else stem.with_name(stem.name + ".fit.json")
    figure_path = Path(args.figure) if args.figure else stem.with_name(stem.name + ".fit.png")
    # no output may be an input or another output (same file after symlinks / hard links): before
    # the fit, so that nothing is computed in vain and nothing is replaced
    from ..core.files.atomic import check_distinct_files
    check_distinct_files([("MEASUREMENTS", f) for f in args.measurements],
                         ([] if args.dry_run else [("--out", base)])
                         + [("--report", report_path), ("--figure", figure_path)])
    # the report and the figure are replaced only with --overwrite, as the entry (they may be a file
    # the user already has: --report notes.json, or an earlier fit's beside the entry)
    for label, pth in (("--report", report_path), ("--figure", figure_path)):
        if (pth.exists() or pth.is_symlink()) and not args.overwrite:
            raise SSMCInputError("file exists; refusing to overwrite (use --overwrite)", file=pth,
                                 entry=args.code, field=label)
    if not args.dry_run:
        check_code_free(args.code, overwrite=args.overwrite, target=base)
        if (base.exists() or base.is_symlink()) and not args.overwrite:  # before spending time on the fit
            raise SSMCInputError("file exists; refusing to overwrite (use --overwrite)", file=base,
                                 entry=args.code, field="--out")

    def progress(frac, text):
        print(f"fit: {frac:4.0%} {text}", file=sys.stderr, flush=True)

    print(f"fit: {meas.source}: {meas.n_geometries} geometries x {meas.n_bands} bands "
          f"({meas.quantity}), {settings.n_starts} starts, H {settings.h_function}", file=sys.stderr)
    result = fit(meas, settings, progress=progress)

    entry = None
    flagged = [n for n in result.names if not result.identifiable(n)] if result.ok else []
    strict_refused = bool(args.strict and flagged)
    if result.ok and not strict_refused:
        entry = fit_report.library_entry(result, code=args.code, name=args.name, klass=args.klass,
                                         description=args.description)
        render_entry(entry)  # validated before anything is written
    written = None
    if entry is not None and not args.dry_run:
        from ..core.materials.library import write_entry
        written = write_entry(entry, base, overwrite=args.overwrite)   # the file checked above
    fit_report.write_json(result, report_path)
    fit_report.write_figure(result, figure_path)
    if strict_refused:
        # the report and figure say why; the entry is refused with what the user can do about it
        raise SSMCInputError(
            f"--strict: parameters not identifiable from these data: {', '.join(flagged)} (the report "
            f"{report_path} says why); no entry written. Hold them at a value (--fix NAME=VALUE, e.g. "
            f"--fix h=0.06), narrow them (--bound NAME=LO,HI), add geometries, or leave out --strict "
            "to write them with their flags", file=meas.source, entry=args.code, field="--strict")

    if args.json:
        rep = fit_report.report_dict(result)
        rep["outputs"] = {"entry": None if written is None else str(written),
                          "report": str(report_path), "figure": str(figure_path)}
        json.dump(rep, sys.stdout, indent=2, allow_nan=False)
        sys.stdout.write("\n")
    else:
        print(fit_report.summary_text(result))
        print(f"report: {report_path}\nfigure: {figure_path}")
        if written is not None:
            print(f"entry:  {written} (code {args.code})")
        elif args.dry_run:
            print("entry:  not written (--dry-run)")
    if not result.ok:
        print("fit: the fit failed; no library entry was written", file=sys.stderr)
        return 3
    return 0
