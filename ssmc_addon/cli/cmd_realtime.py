"""`python -m ssmc_addon realtime`: a library entry mapped to the OpenGL lighting model and to a
Principled BSDF (paper Section 4; core.shading.realtime), with the error of each mapping.

    python -m ssmc_addon realtime 4
    python -m ssmc_addon realtime 8 --bands multispectral --json
    python -m ssmc_addon realtime --table docs/realtime.md

Prints, per band, the paper's mapped parameters (rho_a from r_hd, rho_d, rho_s, zeta = s/0.34),
the least-squares Phong fit and the Principled fit, with their relative RMS error against the
Hapke-Shepard r overall, in the hot spot (g < 10 deg) and at grazing angles (i or e >= 70 deg),
and the gamma step (Eq. 4.1-2 linearised: 0-255 colour parameters and the linearisation error).
``--table FILE`` writes the error table of every bundled entry into FILE (atomically; between the
markers ``<!-- realtime-table:begin -->`` / ``<!-- realtime-table:end -->`` if the file has them).
No bpy: a core-only command.
"""
from __future__ import annotations

import json
import math
import sys

from ..errors import SSMCInputError


def add_arguments(parser):
    from ..core.shading import realtime
    from ..core.sensing import sensor
    from ..core.physics.hfunc import H_METHODS
    parser.add_argument("code", nargs="?", type=int, metavar="CODE", help="SSMC library entry code")
    parser.add_argument("--bands", default="rgb", choices=list(sensor.PRESETS),
                        help="sensor band preset (core.sensing.sensor; default rgb: blue, green, red)")
    parser.add_argument("--json", action="store_true", help="print the whole result as JSON")
    parser.add_argument("--sun", type=float, default=realtime.DEFAULT_SUN_I_DEG, metavar="DEG",
                        help=f"reference sun incidence i of the mapping (deg, default {realtime.DEFAULT_SUN_I_DEG:g})")
    parser.add_argument("--view", type=float, default=realtime.DEFAULT_VIEW_E_DEG, metavar="DEG",
                        help=f"reference view emission e (deg, default {realtime.DEFAULT_VIEW_E_DEG:g} = nadir)")
    parser.add_argument("--gamma", type=float, default=realtime.DEFAULT_GAMMA, metavar="G",
                        help="sensor/monitor gamma of Eq. 4.1-2 (default 1/2.2; 1 = linear, exact)")
    parser.add_argument("--i-min", type=float, default=0.0, metavar="I",
                        help="I_min of Eq. 4.1-2, W m^-2 sr^-1 um^-1 (default 0)")
    parser.add_argument("--i-sat", type=float, default=None, metavar="I",
                        help="I_sat of Eq. 4.1-2, W m^-2 sr^-1 um^-1 (default: the largest radiance "
                             "over the geometry set under ASTM G173 direct sun)")
    parser.add_argument("--h-function", default="exact", choices=H_METHODS, help="H-function (default exact)")
    parser.add_argument("--table", metavar="FILE",
                        help="write the error table of every bundled entry into FILE (markdown)")


def _finite(v, field, lo=None, lo_open=False, hi=None):
    if v is None:
        return
    if not math.isfinite(v) or (lo is not None and (v <= lo if lo_open else v < lo)) \
            or (hi is not None and v > hi):
        rng = ("" if lo is None else f"{'>' if lo_open else '>='} {lo:g}") + \
              ("" if hi is None else f"{' and ' if lo is not None else ''}<= {hi:g}")
        raise SSMCInputError(f"{v} is out of range (must be finite{', ' + rng if rng else ''})", field=field)


def _options(args):
    from ..core.shading import realtime
    _finite(args.gamma, "--gamma", 0.0, True, hi=realtime.MAX_GAMMA)
    _finite(args.i_min, "--i-min")
    _finite(args.i_sat, "--i-sat")
    if args.i_sat is not None and args.i_sat <= args.i_min:
        raise SSMCInputError(f"--i-sat {args.i_sat} must exceed --i-min {args.i_min}", field="--i-sat")
    try:
        ref = realtime.Reference(sun_i_deg=args.sun, view_e_deg=args.view)
    except SSMCInputError as exc:
        raise SSMCInputError(exc.message, field="--sun" if exc.field == "sun_i_deg" else "--view") from None
    return dict(ref=ref, h_function=args.h_function, gamma=args.gamma, i_min=args.i_min, i_sat=args.i_sat)


def _pct(v):
    return "n/a" if v is None else f"{100.0 * v:.1f}%"


PHONG_COLS = (("rho_a", "rho_a"), ("rho_d", "rho_d"), ("rho_s", "rho_s"))
PRINCIPLED_COLS = (("base", "base_color"), ("spec lvl", "specular_ior_level"))


def _text(r) -> str:
    names = [b["name"] for b in r["bands"]]
    w = max(10, *(len(n) for n in names))
    lines = [f"SSMC {r['code']} {r['name']} ({r['class']}); bands {', '.join(names)}",
             f"reference: sun i = {r['reference']['sun_i_deg']:g} deg, view e = {r['reference']['view_e_deg']:g} deg; "
             f"geometry set: {r['geometry_set']}",
             "r in sr^-1 (radiance per unit sun irradiance); rho_a per unit sky irradiance; errors: relative "
             "RMS vs Hapke-Shepard (overall / hot spot / grazing)"]
    blocks = [(r[key], f"{title}: zeta = {r[key]['zeta']:.4g}", cols)
              for key, title, cols in (("mapped", "paper mapping (Sec. 4.2-4.4, zeta = s/0.34)", PHONG_COLS),
                                       ("phong_fit", "Phong least-squares fit", PHONG_COLS))]
    p = r["principled"]
    blocks.append((p, f"Principled fit: roughness = {p['roughness']:.3f}, IOR = {p['ior']:.3f}", PRINCIPLED_COLS))
    for b, title, cols in blocks:
        lines.append(title)
        lines.append(f"  {'band':<{w}} " + " ".join(f"{c:>10}" for c, _ in cols) + "   overall  hot spot  grazing")
        e = b["errors"]
        for k, n in enumerate(names):
            lines.append(f"  {n:<{w}} " + " ".join(f"{b[key][k]:10.5f}" for _, key in cols) + "   "
                         f"{_pct(e['overall']['rms_rel'][k]):>7} {_pct(e['hot_spot']['rms_rel'][k]):>9} "
                         f"{_pct(e['grazing']['rms_rel'][k]):>8}")
    lines.append("ambient (constant rho_a vs r_hd(mu)/pi over e = 0..80 deg): "
                 + ", ".join(f"{n} {_pct(v)}" for n, v in zip(names, r["ambient_error"])))
    s = r["gamma_step"]
    if s is None:
        lines.append("gamma step: no radiance above I_min (a black surface): no colour scale")
    else:
        c = r["mapped"]["colour"]
        lines.append(f"gamma step (Eq. 4.1-2, gamma {s['gamma']:.4g}, I_min {s['i_min']:g}; I_av = mean radiance):")
        lines.append(f"  {'band':<{w}} {'I_sat':>9} {'slope DN':>9} {'offset':>7} {'mu_a':>7} {'mu_d':>7} {'mu_s':>7}"
                     f"  max err DN (samples / range)")
        for k, n in enumerate(names):
            lines.append(f"  {n:<{w}} {s['i_sat'][k]:9.3f} {s['slope_dn'][k]:9.3f} {s['offset_dn'][k]:7.2f} "
                         f"{c['mu_a'][k]:7.2f} {c['mu_d'][k]:7.2f} {c['mu_s'][k]:7.2f}  "
                         f"{s['max_err_dn'][k]:.2f} / {s['max_err_dn_range'][k]:.2f}")
    return "\n".join(lines)


def run(args) -> int:
    from ..core.shading import realtime
    from ..core.materials.library import load_library
    opts = _options(args)
    if args.table:
        if args.code is not None:
            raise SSMCInputError("give either CODE or --table (every bundled entry), not both", field="--table")
        from ..core.files.atomic import check_output_file
        check_output_file(args.table, field="--table")     # before the (slow) mapping of every entry
        path = realtime.write_table(args.table, bands=args.bands, progress=lambda t: print(t, file=sys.stderr),
                                    **opts)
        print(f"wrote {path}")
        return 0
    if args.code is None:
        raise SSMCInputError("give an SSMC code (or --table FILE)", field="CODE")
    entry = load_library(strict=False).get(args.code)   # an invalid file blocks only its own code
    try:
        r = realtime.realtime_mapping(entry, args.bands, **opts)
    except SSMCInputError as exc:   # the core names its argument; the user typed the option
        opt = {"i_min": "--i-min", "i_sat": "--i-sat", "gamma": "--gamma"}.get(exc.field)
        if opt is None:
            raise
        raise SSMCInputError(exc.message, file=exc.file, entry=args.code, field=opt) from None
    # RFC 8259 JSON: a non-finite number is a bug (never printed as NaN / Infinity)
    print(json.dumps(r, indent=2, allow_nan=False) if args.json else _text(r))
    return 0
