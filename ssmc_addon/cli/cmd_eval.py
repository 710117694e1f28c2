"""`python -m ssmc_addon eval`: a material's Hapke-Shepard terms at geometries, as JSON on stdout.

    python -m ssmc_addon eval --params '{"w": [0.6, 0.3], "h": 0.06, "xi": -0.3, "s": 5}' \
        --geometry 30,0,0 --geometry 60,45,180 --quantity reff
    python -m ssmc_addon eval --code 12 --wavelength 0.55,0.86 --geometry-file geoms.csv

Material: ``--params JSON`` (the HapkeParams.from_dict form; ``@FILE`` reads it from a file) or
``--code N`` (a library entry; with ``--wavelength`` its w/b0 are resampled to Gaussian bands of
``--fwhm`` at those centres, otherwise its own samples are the bands, and their wavelengths are
the band wavelengths of the thermal term). Geometries in degrees:
repeated ``--geometry I,E,PSI`` and/or ``--geometry-file CSV`` (header with columns i, e, psi).
Output: for each geometry i, e, psi, g (deg) and every term plus the total per band, with the
quantity's unit. Exit 2 on bad input, naming the argument / file, row and column.
"""
from __future__ import annotations

import json
import math
import sys

import numpy as np

from ..errors import SSMCInputError


def add_arguments(parser):
    # parameter keys, bounds and choices come from core.physics.paramspec, the H-functions from core.physics.hfunc
    # and the quantities from core.physics.hapke, so that the help and the checks cannot disagree
    from ..core.physics import paramspec
    from ..core.physics.hapke import QUANTITIES, QUANTITY_UNITS
    from ..core.physics.hfunc import H_METHODS
    keys = "; ".join(
        f"{s.public} ({'per band or one value' if s.per_band else 'choice' if s.choices else 'one value'}"
        + (f", {s.unit}" if s.unit not in ("", "1") else "")
        + (f": {' | '.join(s.choices)}" if s.choices else f", {s.bound.text(s.public)}" if s.bound else "")
        + ")" for s in paramspec.PARAMS.values())
    src = parser.add_mutually_exclusive_group(required=True)
    src.add_argument("--params", metavar="JSON",
                     help=f"parameters as JSON, e.g. {{\"w\": [0.6, 0.3], \"h\": 0.06, \"xi\": -0.3}}; keys: "
                          f"{keys}; required: w, h; @FILE reads a JSON file")
    src.add_argument("--code", type=int, metavar="N", help="SSMC library entry code")
    parser.add_argument("--geometry", action="append", default=[], metavar="I,E,PSI",
                        help="incidence, emission, relative azimuth in degrees (psi 0 = backscatter); repeatable")
    parser.add_argument("--geometry-file", metavar="CSV", help="CSV with header columns i, e, psi (degrees)")
    parser.add_argument("--h-function", default="exact", choices=H_METHODS,
                        help="H-function (default exact Chandrasekhar)")
    parser.add_argument("--quantity", default="r", choices=QUANTITIES,
                        help=", ".join(f"{q} ({QUANTITY_UNITS[q]})" for q in QUANTITIES)
                        + " (reff: reflectance factor; radiance needs --irradiance)")
    parser.add_argument("--irradiance", metavar="J[,J...]", action="append",
                        help="collimated irradiance per band (W m^-2 um^-1; one value = every band)")
    parser.add_argument("--temperature", type=float, metavar="K",
                        help="surface temperature for thermal emission (radiance only; default: the material's)")
    parser.add_argument("--wavelength", metavar="UM[,UM...]", action="append",
                        help="band centre wavelengths (um): thermal emission, and --code band resampling")
    parser.add_argument("--fwhm", type=float, default=0.01, metavar="UM",
                        help="band width (FWHM, um) for --code with --wavelength (default 0.01)")
    parser.add_argument("--indent", type=int, default=2, help="JSON indentation, 0..16 spaces (0 = one line)")


#: the widest --indent (spaces per JSON level)
MAX_INDENT = 16


def _floats(text: str, field: str, count: int | None = None) -> list[float]:
    try:
        vals = [float(t) for t in text.split(",") if t.strip() != ""]
    except ValueError:
        raise SSMCInputError(f"expected comma-separated numbers, got {text!r}", field=field) from None
    if not vals or any(not math.isfinite(v) for v in vals):
        raise SSMCInputError(f"expected finite numbers, got {text!r}", field=field)
    if count is not None and len(vals) != count:
        raise SSMCInputError(f"expected {count} numbers, got {len(vals)} in {text!r}", field=field)
    return vals


def _check_angles(i, e, psi, *, file=None, entry=None, field="--geometry"):
    for name, v, lo, hi in (("i", i, 0.0, 90.0), ("e", e, 0.0, 90.0)):
        if not (lo <= v <= hi):
            raise SSMCInputError(f"{name} = {v} deg is outside [0, 90]", file=file, entry=entry,
                                 field=name if file else field)
    if not math.isfinite(psi):
        raise SSMCInputError(f"psi = {psi} is not finite", file=file, entry=entry, field="psi" if file else field)
    if not -360.0 <= psi <= 360.0:           # a relative azimuth: one turn either way (as [sun] azimuth_deg)
        raise SSMCInputError(f"psi = {psi} deg is outside [-360, 360]", file=file, entry=entry,
                             field="psi" if file else field)


def _read_geometry_file(path: str):
    from ..core.files.textread import csv_cells, read_text
    text = read_text(path, entry=None, field=None, what="geometry CSV file")
    rows = [csv_cells(line, file=path, entry=f"line {k}")
            for k, line in enumerate(text.splitlines(), start=1)
            if line.strip() and not line.lstrip().startswith("#")]
    if not rows:
        raise SSMCInputError("geometry file is empty (expected a header with columns i, e, psi)", file=path)
    header = [h.strip().lower() for h in rows[0]]
    cols = {}
    for name in ("i", "e", "psi"):
        if name not in header:
            raise SSMCInputError(f"missing column {name!r} in header {rows[0]!r}", file=path, entry="header",
                                 field=name)
        cols[name] = header.index(name)
    out = []
    for k, row in enumerate(rows[1:], start=2):
        vals = {}
        for name, c in cols.items():
            try:
                vals[name] = float(row[c])
            except (IndexError, ValueError):
                raise SSMCInputError(f"expected a number, got {row[c] if c < len(row) else '(missing)'!r}",
                                     file=path, entry=f"row {k}", field=name) from None
        _check_angles(vals["i"], vals["e"], vals["psi"], file=path, entry=f"row {k}")
        out.append((vals["i"], vals["e"], vals["psi"]))
    if not out:
        raise SSMCInputError("geometry file has a header but no rows", file=path)
    return out


def _material(args):
    from ..core.physics.params import HapkeParams
    if args.params is not None:
        text = args.params
        src = {"params": "--params"}
        fname = None
        from ..core.files.textread import parse_json, read_text
        if text.startswith("@"):
            fname = text[1:]
            text = read_text(fname, field=None, what="JSON parameter file")
            src = {"params_file": fname}
        d = parse_json(text, file=fname, field=None if fname else "--params")
        return HapkeParams.from_dict(d, file=fname), src
    try:
        from ..core.materials import library
    except ModuleNotFoundError:
        raise SSMCInputError("--code needs the SSMC library (ssmc_addon.core.materials.library), which is not "
                             "available in this build; use --params", field="--code") from None
    lib = library.load_library(strict=False)   # an invalid file blocks only its own code
    entry = lib.get(args.code)
    bands = None
    if not (args.fwhm > 0 and math.isfinite(args.fwhm)):     # checked whether --wavelength uses it or not
        raise SSMCInputError(f"--fwhm must be > 0 um, got {args.fwhm}", field="--fwhm")
    if args.wavelength is not None:
        from ..core.physics.spectral import BandSet
        wl = _floats(args.wavelength, "--wavelength")
        bands = BandSet.gaussian(wl, args.fwhm)
    p = entry.params(bands)
    src = {"code": args.code, "file": str(getattr(entry, "source_file", "")),
           "name": getattr(entry, "name", None)}
    if bands is not None:
        src["bands"] = {"center_um": list(map(float, bands.centers_um)), "fwhm_um": args.fwhm}
    else:
        wl = getattr(entry, "wavelengths_um", None)
        if wl is not None and len(wl) == p.nbands:
            src["wavelength_um"] = [float(x) for x in wl]   # the entry's own samples are the bands
    return p, src


def _check_finite(terms, temp, source, irr):
    """Exit 2 (naming the input) where a term overflows float64: Planck's law at temperature
    1e308 K, or J r beyond 1.8e308 -- the output would otherwise hold NaN / Infinity (not JSON)."""
    bad = [name for name in ("diffuse", "specular", "thermal", "total")
           if not np.all(np.isfinite(getattr(terms, name)))]
    if not bad:
        return
    if "thermal" in bad or (bad == ["total"] and "thermal" in terms.included):
        if temp is not None:
            where = dict(field="--temperature")
        elif "params_file" in source:
            where = dict(file=source["params_file"], field="temperature")
        elif "code" in source:
            where = dict(file=source.get("file") or None, entry=source["code"], field="thermal.temperature_k")
        else:
            where = dict(field="--params")
        raise SSMCInputError("the thermal radiance overflows the float64 range (Planck's law at this "
                             "temperature is beyond 1.8e308 W m^-2 sr^-1 um^-1): no finite output", **where)
    raise SSMCInputError(f"the {', '.join(bad)} term(s) overflow the float64 range (irradiance "
                         f"{np.max(irr) if irr is not None else None!r} W m^-2 um^-1 times r): no finite output",
                         field="--irradiance")


def run(args) -> int:
    from ..core.physics import hapke
    from ..core.physics.geometry import geometry_from_angles

    if not 0 <= args.indent <= MAX_INDENT:     # json.dump would build indent x depth spaces per line
        raise SSMCInputError(f"must be 0..{MAX_INDENT} spaces, got {args.indent}", field="--indent")
    # per-band lists: "--wavelength 0.55,0.86" and "--wavelength 0.55 --wavelength 0.86" are the same
    for name in ("wavelength", "irradiance"):
        if getattr(args, name) is not None:
            setattr(args, name, ",".join(getattr(args, name)))

    params, source = _material(args)
    nb = params.nbands
    geoms = []
    for text in args.geometry:
        i, e, psi = _floats(text, "--geometry", 3)
        _check_angles(i, e, psi)
        geoms.append((i, e, psi))
    if args.geometry_file:
        geoms.extend(_read_geometry_file(args.geometry_file))
    if not geoms:
        raise SSMCInputError("no geometry given: use --geometry I,E,PSI or --geometry-file CSV", field="--geometry")
    irr = None
    if args.irradiance is not None:
        irr = np.array(_floats(args.irradiance, "--irradiance"))
        if irr.size not in (1, nb):
            raise SSMCInputError(f"{irr.size} irradiance values for {nb} bands", field="--irradiance")
        if np.any(irr < 0):
            raise SSMCInputError("irradiance must be >= 0 (W m^-2 um^-1)", field="--irradiance")
    if args.quantity == "radiance" and irr is None:
        raise SSMCInputError("--quantity radiance needs --irradiance J (per band, W m^-2 um^-1)", field="--irradiance")
    if args.quantity != "radiance" and irr is not None:
        raise SSMCInputError("--irradiance only applies to --quantity radiance", field="--irradiance")
    wl = None
    temp = args.temperature
    if temp is not None and not (math.isfinite(temp) and temp > 0):
        raise SSMCInputError(f"--temperature must be > 0 K, got {temp}", field="--temperature")
    if temp is not None and args.quantity != "radiance":
        raise SSMCInputError("thermal emission is a radiance: --temperature needs --quantity radiance",
                             field="--temperature")
    thermal_t = temp if temp is not None else params.temperature_k
    if args.quantity == "radiance" and thermal_t is not None:
        if args.wavelength is None and "wavelength_um" in source:
            args.wavelength = ",".join(repr(x) for x in source["wavelength_um"])
        if args.wavelength is None:
            raise SSMCInputError("thermal emission needs --wavelength (one band centre per band, um)",
                                 field="--wavelength")
        wl = np.array(_floats(args.wavelength, "--wavelength"))
        if wl.size != nb:
            raise SSMCInputError(f"{wl.size} wavelengths for {nb} bands", field="--wavelength")
        if np.any(wl <= 0):
            raise SSMCInputError("wavelengths must be > 0 um", field="--wavelength")

    a = np.array(geoms, dtype=np.float64)
    g = geometry_from_angles(a[:, 0], a[:, 1], a[:, 2])
    with np.errstate(over="ignore", invalid="ignore"):   # an overflow is reported by _check_finite
        terms = hapke.evaluate(params, g, h_function=args.h_function, quantity=args.quantity,
                               irradiance=irr, temperature_k=temp, wavelength_um=wl)
    _check_finite(terms, temp, source, irr)
    out = {
        "quantity": terms.quantity, "unit": terms.unit, "h_function": terms.h_function,
        "terms_included": list(terms.included), "nbands": nb, "material": source,
        "params": params.to_dict(),
        "geometries": [],
    }
    if irr is not None:
        out["irradiance_W_m2_um"] = np.broadcast_to(irr, (nb,)).tolist()
    if "thermal" in terms.included:
        out["temperature_k"] = float(thermal_t)
        out["wavelength_um"] = wl.tolist()
    for k, (i, e, psi) in enumerate(geoms):
        out["geometries"].append({
            "i_deg": i, "e_deg": e, "psi_deg": psi, "g_deg": math.degrees(float(g.g[k])),
            "diffuse": terms.diffuse[k].tolist(), "specular": terms.specular[k].tolist(),
            "thermal": terms.thermal[k].tolist(), "total": terms.total[k].tolist(),
        })
    # RFC 8259 JSON: every number finite (checked above; allow_nan=False makes a miss a bug, not NaN)
    json.dump(out, sys.stdout, indent=args.indent or None, allow_nan=False)
    sys.stdout.write("\n")
    return 0
