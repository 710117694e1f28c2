"""Reports of a fit (bpy-free): JSON report, PNG figure, and the library entry with provenance.

* `report_dict(result)` / `write_json(result, path)`: everything a user needs to judge a fit
  (parameters with 1-sigma and units, correlation matrix, residuals per geometry, RMSE per band,
  the Lambertian baseline, every start, diagnostics in plain words, input file and sha256, fit
  settings, software version, date). Strict JSON (no NaN: a missing number is null).
* `write_figure(result, path)`: PNG (matplotlib, Agg backend) with measured and modelled REFF
  against phase angle, the principal plane (signed view angle, backscatter side negative), the
  residuals against phase angle and measured against modelled; outliers marked.
* `library_entry(result, code=, name=, ...)` builds a schema-v1 entry (core.materials.library_schema) whose
  provenance names the input file and its hash, the fit settings, RMSE and each parameter's
  uncertainty; `add_to_library(...)` writes it with `core.materials.library.write_entry` (validated,
  atomic, never overwriting an existing code unless `overwrite=True`).

All files are written atomically (core.files.atomic: temporary file in the same directory, os.replace).
"""
from __future__ import annotations

import datetime as _dt
import io
import math
from pathlib import Path

import numpy as np

from ... import __version__
from ...errors import SSMCInputError
from ..physics import paramspec
from .fit_model import PARAM_UNITS, FitResult, _kind
from .measurements import phase_angle_deg

REPORT_SCHEMA = "ssmc-fit-report/1"


def _num(v):
    """float or None (strict JSON has no NaN/Inf)."""
    if v is None:
        return None
    v = float(v)
    return v if math.isfinite(v) else None


def _list(a):
    return [_num(x) for x in np.ravel(a)]


def report_dict(result: FitResult) -> dict:
    r = result
    params = []
    for k, n in enumerate(r.names):
        lo, hi = r.bounds[k]
        params.append({
            "name": n, "value": _num(r.values[k]), "sigma": _num(r.sigma[k]),
            "sigma_note": (None if math.isfinite(r.sigma[k]) else
                           "not defined: at a bound" if math.isnan(r.sigma[k]) else "not constrained"),
            "unit": PARAM_UNITS[_kind(n)], "bounds": [lo, hi], "identifiable": r.identifiable(n),
            "flags": [d.code for d in r.flagged(parameter=n)],
        })
    g = phase_angle_deg(r.i_deg, r.e_deg, r.psi_deg)
    off = r.param("psi_offset_deg") if "psi_offset_deg" in r.names else 0.0
    g_eff = phase_angle_deg(r.i_deg, r.e_deg, (r.psi_deg + off) % 360.0)
    resid = []
    for k in range(len(r.i_deg)):
        resid.append({
            "line": int(r.lines[k]), "i_deg": float(r.i_deg[k]), "e_deg": float(r.e_deg[k]),
            "psi_deg": float(r.psi_deg[k]), "phase_deg": float(g[k]),
            "phase_deg_with_offset": float(g_eff[k]),
            "measured_reff": _list(r.measured[k]), "modelled_reff": _list(r.modelled[k]),
            "residual_reff": _list(r.modelled[k] - r.measured[k]), "used": [bool(u) for u in r.used[k]],
            **({"file": str(r.extra["parts"][int(r.extra["part"][k])][0])} if r.extra.get("parts") else {}),
            # the outlier mask (line numbers repeat across combined files)
            "outlier": (bool(r.extra["outlier_mask"][k].any()) if r.extra.get("outlier_mask") is not None
                        else int(r.lines[k]) in r.outlier_lines),
        })
    return {
        "schema": REPORT_SCHEMA,
        "software": {"ssmc_addon": __version__, "numpy": np.__version__, "scipy": _scipy_version()},
        "created_utc": _dt.datetime.now(_dt.timezone.utc).replace(microsecond=0).isoformat(),
        "ok": bool(r.ok),
        "input": {"file": r.source, "sha256": r.sha256, "quantity_in_file": r.quantity_in_file,
                  "fitted_quantity": "reff (reflectance factor, unitless)",
                  "bands": list(r.bands), "wavelength_um": _list(r.wavelength_um),
                  "n_values_used": r.n_values, "flags": list(r.flags), "geometry": r.geometry,
                  "files": [{"file": str(f), "sha256": h, "quantity_in_file": q}
                            for f, h, q in r.extra.get("parts", ())]},
        "model": {"equation": "Baer et al. 2000 Eq. 2 (diffuse + opposition; Shepard specular and "
                              "Hapke 1984 roughness when fitted), core.physics.hapke.evaluate",
                  "h_function": r.settings.h_function, "phase": r.settings.phase,
                  "b0": r.settings.b0},
        "settings": r.settings.to_dict(),
        "parameters": params,
        "fixed": {k: _num(v) for k, v in r.fixed.items()},
        "correlation": {"names": list(r.names),
                        "matrix": [[_num(x) for x in row] for row in r.correlation]},
        "rmse_reff": _num(r.rmse),
        "rmse_per_band_reff": dict(zip(r.bands, _list(r.rmse_per_band))),
        "chi2_reduced": _num(r.chi2_reduced),
        "bic": _num(r.bic),
        "lambertian": {"albedo_reff": _list(r.lambertian["albedo_reff"]),
                       "rmse_reff": _num(r.lambertian["rmse"]), "bic": _num(r.lambertian["bic"])},
        "outlier_lines_dropped": list(r.outlier_lines),
        "uncertainty_bootstrap": _strict(r.extra.get("bootstrap")),
        "sigma_repeat_noise": _strict(r.extra.get("repeat_noise")),
        "model_comparison": _strict(r.extra.get("model_comparison")),
        "starts": [{**{k: (_num(v) if isinstance(v, float) else v) for k, v in s.items() if k != "values"},
                    "values": {k: _num(v) for k, v in s["values"].items()}} for s in r.starts],
        "diagnostics": [d.to_dict() for d in r.diagnostics],
        "residuals": resid,
        "elapsed_s": _num(r.elapsed_s),
    }


def _strict(v):
    """A nested dict/list of numbers as strict JSON (non-finite -> null); None stays None."""
    if isinstance(v, dict):
        return {k: _strict(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_strict(x) for x in v]
    if isinstance(v, (bool, str)) or v is None:
        return v
    if isinstance(v, (int, np.integer)):
        return int(v)
    if isinstance(v, (float, np.floating)):
        return _num(v)
    return str(v)


def comparison_table(result: FitResult) -> str:
    """The model-comparison table (issue #15 item 6) as text, or '' when it was not computed."""
    rows = result.extra.get("model_comparison")
    if not rows:
        return ""
    out = [f"  {'model':34s} {'k':>3s} {'RMSE':>8s} {'AIC':>10s} {'BIC':>10s} {'dBIC':>8s}"]
    for r in sorted(rows, key=lambda r: r.get("bic", math.inf)):
        if "bic" not in r:
            out.append(f"  {r['model']:34s} not fitted: {r.get('note', '')}")
            continue
        out.append(f"  {r['model'] + (' *' if r['current'] else ''):34s} {r['k']:3d} {r['rmse']:8.4g} "
                   f"{r['aic']:10.5g} {r['bic']:10.5g} {r.get('delta_bic', math.nan):8.3g}")
    return "\n".join(["model comparison (* = this fit; lower AIC/BIC = better supported):"] + out)


def _scipy_version():
    import scipy
    return scipy.__version__


def write_json(result: FitResult, path) -> Path:
    import json
    from ..files.atomic import atomic_write_text
    text = json.dumps(report_dict(result), indent=2, allow_nan=False)
    return atomic_write_text(Path(path), text + "\n")


def summary_text(result: FitResult) -> str:
    """A few lines for the terminal / an operator report."""
    r = result
    lines = [f"fit {'OK' if r.ok else 'FAILED'}: {r.n_values} values, RMSE {r.rmse:.4g} REFF "
             f"(Lambertian {r.lambertian['rmse']:.4g}), {r.elapsed_s:.2f} s"]
    for k, n in enumerate(r.names):
        s = r.sigma[k]
        st = f"+- {s:.3g}" if math.isfinite(s) else ("(at bound)" if math.isnan(s) else "(unconstrained)")
        lines.append(f"  {n:18s} {r.values[k]:10.5g} {st}{'' if r.identifiable(n) else '  [not identifiable]'}")
    bs = r.extra.get("bootstrap") or {}
    if "p16" in bs:
        lines.append(f"  bootstrap ({bs['n']} refits) 68% intervals: " + "; ".join(
            f"{n} {lo:.4g}..{hi:.4g}" for n, lo, hi in zip(bs["names"], bs["p16"], bs["p84"])))
    rn = r.extra.get("repeat_noise")
    if rn:
        lines.append(f"  sigma from the repeat scatter (noise {rn['noise_weighted']:.3g} against misfit "
                     f"{rn['misfit_noise_weighted']:.3g}, weighted units): " + "; ".join(
                         f"{n} {s:.3g}" for n, s in zip(r.names, rn["sigma"]) if math.isfinite(s)))
    table = comparison_table(r)
    if table:
        lines.append(table)
    for d in r.diagnostics:
        if d.severity != "info":
            lines.append(f"  {d.severity.upper()}: {d.message}")
    return "\n".join(lines)


# --------------------------------------------------------------------------------------------
# figure

def figure_png_bytes(result: FitResult, *, dpi: int = 110) -> bytes:
    import matplotlib
    matplotlib.use("Agg", force=False)
    from matplotlib.figure import Figure  # no pyplot: no global state, no GUI backend

    r = result
    off = r.param("psi_offset_deg") if "psi_offset_deg" in r.names else 0.0
    g = phase_angle_deg(r.i_deg, r.e_deg, (r.psi_deg + off) % 360.0)   # effective geometry
    glabel = "phase angle g (deg)" + (f", azimuths + fitted offset {off:.1f}" if off else "")
    nb = len(r.bands)
    cmap = matplotlib.colormaps["viridis"]
    colours = [cmap(k / max(1, nb - 1)) for k in range(nb)]
    fig = Figure(figsize=(12, 8.5), dpi=dpi, layout="constrained")
    axs = fig.subplots(2, 2)
    out_rows = np.zeros(len(r.i_deg), bool)
    if r.extra.get("outlier_mask") is not None:
        out_rows = r.extra["outlier_mask"].any(axis=1)

    ax = axs[0, 0]
    for k in range(nb):
        u = r.used[:, k]
        ax.scatter(g[u], r.measured[u, k], s=14, color=colours[k], label=r.bands[k])
        order = np.argsort(g)
        ax.scatter(g[order], r.modelled[order, k], s=18, marker="x", color=colours[k], linewidths=0.8)
        nu = ~u & np.isfinite(r.measured[:, k])
        if nu.any():
            ax.scatter(g[nu], r.measured[nu, k], s=40, facecolors="none", edgecolors="red")
    ax.set_xlabel(glabel)
    ax.set_ylabel("reflectance factor REFF")
    ax.set_title("measured (dots) and modelled (crosses) by phase angle")
    ax.legend(fontsize=7, ncol=2)

    ax = axs[0, 1]
    _principal_plane(ax, r, colours)

    ax = axs[1, 0]
    for k in range(nb):
        u = r.used[:, k]
        ax.scatter(g[u], (r.modelled - r.measured)[u, k], s=12, color=colours[k])
    if out_rows.any():
        for k in range(nb):
            ax.scatter(g[out_rows], (r.modelled - r.measured)[out_rows, k], s=50,
                       facecolors="none", edgecolors="red")
    ax.axhline(0.0, color="k", lw=0.6)
    ax.set_xlabel(glabel)
    ax.set_ylabel("model - measured (REFF)")
    ax.set_title(f"residuals (RMSE {r.rmse:.4g}; Lambertian {r.lambertian['rmse']:.4g}); red = outlier/unused")

    ax = axs[1, 1]
    lim = [np.nanmin([np.nanmin(r.measured), np.nanmin(r.modelled)]),
           np.nanmax([np.nanmax(r.measured), np.nanmax(r.modelled)])]
    for k in range(nb):
        u = r.used[:, k]
        ax.scatter(r.measured[u, k], r.modelled[u, k], s=10, color=colours[k])
    ax.plot(lim, lim, "k-", lw=0.6)
    ax.set_xlabel("measured REFF")
    ax.set_ylabel("modelled REFF")
    txt = [f"{n} = {v:.4g}" + (f" ± {s:.2g}" if math.isfinite(s) else "")
           for n, v, s in zip(r.names, r.values, r.sigma) if not n.startswith("w[")]
    ax.set_title("measured vs modelled")
    ax.text(0.02, 0.98, "\n".join(txt + [f"H: {r.settings.h_function}"]), transform=ax.transAxes,
            va="top", fontsize=8, family="monospace")
    name = Path(r.source).name if r.source else "measurements"
    fig.suptitle(f"SSMC fit of {name}: {'ok' if r.ok else 'NOT OK'}", fontsize=11)
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    return buf.getvalue()


def _principal_plane(ax, r: FitResult, colours):
    """Rows within 10 deg of the instrument's principal plane (commanded psi ~ 0 or 180), against
    the signed view angle (backscatter side negative), with the fitted model as curves (any
    fitted azimuth offset is applied inside the model, as in the fit)."""
    psi = r.psi_deg % 360.0
    back = (np.minimum(psi, 360 - psi) <= 10.0) | (r.e_deg == 0)
    fwd = np.abs(psi - 180.0) <= 10.0
    sel = back | fwd
    signed = np.where(fwd & ~(r.e_deg == 0), r.e_deg, -r.e_deg)
    i_pp = None
    if sel.any():
        vals, counts = np.unique(np.round(r.i_deg[sel], 3), return_counts=True)
        i_pp = float(vals[np.argmax(counts)])
        sel &= np.abs(r.i_deg - i_pp) < 1e-3
    for k in range(len(r.bands)):
        u = sel & r.used[:, k]
        ax.scatter(signed[u], r.measured[u, k], s=16, color=colours[k])
        nu = sel & ~r.used[:, k] & np.isfinite(r.measured[:, k])      # dropped outliers: ringed
        if nu.any():
            ax.scatter(signed[nu], r.measured[nu, k], s=40, facecolors="none", edgecolors="red")
    if i_pp is not None:
        try:
            from .fit_model import _Model
            ev = np.linspace(-85, 85, 171)
            m = _Model(np.full(ev.size, i_pp), np.abs(ev), np.where(ev < 0, 0.0, 180.0), r.settings)
            curve = m.reff(r.hapke_dict())
            for k in range(len(r.bands)):
                ax.plot(ev, curve[:, k], color=colours[k], lw=1.0)
        except Exception as exc:  # the figure must not hide the fit; say why the curve is missing
            ax.text(0.5, 0.5, f"model curve unavailable: {exc}", transform=ax.transAxes, ha="center")
    ax.set_xlabel("signed view angle (deg): backscatter side < 0 < forward side")
    ax.set_ylabel("REFF")
    ttl = "principal plane" + (f" (i = {i_pp:g} deg; model = lines)" if i_pp is not None else ": no data")
    off = r.param("psi_offset_deg") if "psi_offset_deg" in r.names else 0.0
    if off:
        ttl += f"; fitted azimuth offset {off:.1f} deg"
    ax.set_title(ttl, fontsize=10)


def write_figure(result: FitResult, path) -> Path:
    from ..files.atomic import atomic_write_bytes
    return atomic_write_bytes(Path(path), figure_png_bytes(result))


# --------------------------------------------------------------------------------------------
# library entry

def library_entry(result: FitResult, *, code: int, name: str, klass: str = "soil",
                  description: str | None = None, allow_flagged: bool = True) -> dict:
    """A schema-v1 library entry from a fit, with provenance per parameter.

    Refuses (SSMCInputError) a fit that failed (error diagnostics). Parameters the data could not
    constrain are written with their flags in the provenance `reasoning` (or refused with
    `allow_flagged=False`).
    """
    r = result
    if not r.ok:
        errs = "; ".join(d.message for d in r.diagnostics if d.severity == "error") or "fit not ok"
        raise SSMCInputError(f"the fit failed and cannot become a library entry: {errs}",
                             file=r.source, entry=code, field="fit")
    flagged = [n for n in r.names if not r.identifiable(n)]
    if flagged and not allow_flagged:
        raise SSMCInputError(f"parameters not identifiable from these data: {', '.join(flagged)} "
                             "(refused because allow_flagged=False; hold them at a value with "
                             "FitSettings(fixed=...), or allow_flagged=True writes them with their flags)",
                             file=r.source, entry=code, field="fit")
    fname = Path(r.source).name if r.source else "arrays"
    src = (f"fit of {fname} (sha256 {r.sha256})" if r.sha256 else f"fit of {fname}")
    settings_txt = ", ".join(f"{k}={v}" for k, v in r.settings.to_dict().items()
                             if k not in ("fixed", "bounds") and v not in (None, ()))
    method = (f"ssmc_addon {__version__} least-squares fit (scipy least_squares, TRF, bounds) of "
              f"Baer et al. 2000 Eq. 2 to {r.n_values} REFF values; {settings_txt}; "
              f"RMSE {r.rmse:.4g} REFF")
    d = r.hapke_dict()
    params: dict = {}
    prov: dict = {}

    def reason(names):
        msgs = [dd.message for n in names for dd in r.flagged(parameter=n) if dd.severity != "info"]
        return " | ".join(dict.fromkeys(msgs)) if msgs else None

    def entry_prov(names, unc):
        p = {"source": src, "method": method, "nominal": False}
        if unc is not None:
            p["uncertainty"] = unc
        why = reason(names)
        if why:
            p["reasoning"] = "Flagged by the fit diagnostics: " + why
        return p

    wl = np.asarray(r.wavelength_um, float)
    # a spectral table needs 2 wavelengths (library schema); one band is stored as a named band,
    # its wavelength stated in the provenance (docs/fitting.md, "One band")
    spectral = bool(np.all(np.isfinite(wl)) and np.all(np.diff(wl) > 0) and wl.size >= 2
                    and wl.min() >= 0.2 and wl.max() <= 100.0)
    wvals = [float(x) for x in d["w"]]
    wsig = [r.uncertainty(f"w[{b}]") for b in r.bands]
    wsig_ok = [s for s in wsig if math.isfinite(s)]
    if spectral:
        params["w"] = {"wavelength_um": [float(x) for x in wl], "value": wvals}
        wunc = [float(s) if math.isfinite(s) else 0.0 for s in wsig] if len(wsig_ok) == len(wsig) else None
    else:
        params["w"] = {"bands": dict(zip(r.bands, wvals))}
        wunc = max(wsig_ok) if wsig_ok and len(wsig_ok) == len(wsig) else None
    prov["w"] = entry_prov([f"w[{b}]" for b in r.bands], wunc)
    if len(r.bands) == 1:
        at = f" at {wl[0]:g} um" if wl.size == 1 and np.isfinite(wl[0]) else ""
        prov["w"]["method"] += (f"; measured in one band ('{r.bands[0]}'{at}): valid for that band only, "
                                "stored as a named band (no spectral table of one wavelength)")
    if d["b0"] is not None:
        if isinstance(d["b0"], list):
            params["b0"] = ({"wavelength_um": [float(x) for x in wl], "value": [float(x) for x in d["b0"]]}
                            if spectral else {"bands": dict(zip(r.bands, (float(x) for x in d["b0"])))})
            names = [f"b0[{b}]" for b in r.bands]
            s = [r.uncertainty(n) for n in names]
            unc = (s if spectral else max(s)) if all(math.isfinite(x) for x in s) else None
        else:
            params["b0"] = float(d["b0"])
            names = ["b0"]
            unc = _unc(r, "b0")
        prov["b0"] = _maybe_fixed(r, "b0", entry_prov(names, unc))
    params["h"] = float(d["h"])
    prov["h"] = _maybe_fixed(r, "h", entry_prov(["h"], _unc(r, "h")))
    params["phase"] = d["phase"]
    for n in paramspec.phase_params(d["phase"]):
        params[n] = float(d[n])
        prov[n] = _maybe_fixed(r, n, entry_prov([n], _unc(r, n)))
    params["theta_bar_deg"] = float(d["theta_bar_deg"])
    prov["theta_bar_deg"] = _maybe_fixed(r, "theta_bar_deg", entry_prov(["theta_bar_deg"], _unc(r, "theta_bar_deg")))
    if d.get("s") is not None:
        params["n"], params["s"] = float(d["n"]), float(d["s"])
        prov["n"] = _maybe_fixed(r, "n", entry_prov(["n"], _unc(r, "n")))
        prov["s"] = _maybe_fixed(r, "s", entry_prov(["s"], _unc(r, "s")))
    corr_flat = [(_num(x) if _num(x) is not None else 0.0) for x in np.ravel(r.correlation)]
    metadata = {
        "fit_input_file": str(r.source), "fit_input_sha256": r.sha256 or "",
        "fit_date_utc": _dt.datetime.now(_dt.timezone.utc).replace(microsecond=0).isoformat(),
        "fit_software": f"ssmc_addon {__version__}",
        "fit_settings": {k: (v if isinstance(v, (str, bool, int, float)) else str(v))
                         for k, v in r.settings.to_dict().items() if v is not None},
        "fit_rmse_reff": float(r.rmse), "fit_lambertian_rmse_reff": float(r.lambertian["rmse"]),
        "fit_n_values": int(r.n_values), "fit_bands": list(r.bands),
        "fit_parameters": list(r.names),
        "fit_sigma": [(_num(s) if _num(s) is not None else -1.0) for s in r.sigma],
        "fit_correlation_flat": corr_flat,
        "fit_diagnostics": [f"{dd.severity}: {dd.code}" for dd in r.diagnostics if dd.severity != "info"],
        "fit_psi_offset_deg": float(d.get("psi_offset_deg") or 0.0),
    }
    if r.extra.get("parts"):
        metadata["fit_input_files"] = [f"{f} (sha256 {h})" for f, h, _ in r.extra["parts"]]
    entry = {"schema_version": 1, "code": int(code), "name": str(name), "class": klass,
             "description": description or (f"Fitted to {fname} ({len(r.bands)} bands, "
                                            f"H {r.settings.h_function}); RMSE {r.rmse:.3g} REFF."),
             "params": params, "provenance": prov, "metadata": metadata}
    return entry


def _unc(r: FitResult, n):
    if n not in r.names:
        return None
    s = r.uncertainty(n)
    return float(s) if math.isfinite(s) else None


def _maybe_fixed(r: FitResult, n, prov):
    if n in r.fixed:
        return {"source": prov["source"], "method": prov["method"], "nominal": True,
                "reasoning": f"held fixed at {r.fixed[n]:g} in the fit (fit setting), not fitted"}
    return prov


def add_to_library(result: FitResult, path, *, code: int, name: str, klass: str = "soil",
                   description: str | None = None, overwrite: bool = False,
                   allow_flagged: bool = True) -> Path:
    """Build the entry and write it with `core.materials.library.write_entry` (validated, atomic)."""
    from ..materials.library import write_entry
    entry = library_entry(result, code=code, name=name, klass=klass, description=description,
                          allow_flagged=allow_flagged)
    return write_entry(entry, path, overwrite=overwrite)
