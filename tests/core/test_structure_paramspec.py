"""The material parameters are declared once (core/physics/paramspec.py) and every layer derives from it:
params validation, the library schema, the fit bounds and free parameters, the shader inputs, the
command line's choices and help, and the parameter table of docs/library.md (issue #20 item 1).

The central test changes a bound, a fit range and a choice in the table (in a fresh interpreter,
before any layer is imported) and checks that each layer follows."""
from __future__ import annotations

import ast
import json
import os
import subprocess
import sys
import tomllib
from pathlib import Path
from types import SimpleNamespace

import pytest

from ssmc_addon.core.fit import fit_model
from ssmc_addon.core.physics import hfunc, paramspec, params
from ssmc_addon.core.materials import library_schema
from ssmc_addon.core.render import scene
from ssmc_addon.core.shading import shaderparams
from ssmc_addon.core.shading.shaderexpr import load_program
from ssmc_addon.errors import SSMCInputError

ROOT = Path(__file__).resolve().parents[2]
FIXTURE = Path(__file__).resolve().parent / "data" / "library_valid" / "07001_fixture.toml"

# Runs in a fresh interpreter: patch the table, then import the layers and report what they see.
_PATCHED = r'''
import dataclasses, json, sys, tomllib
from ssmc_addon.core.physics import paramspec as ps
if sys.argv[2] == "patch":
    P = ps.PARAMS
    P["theta_bar_deg"] = dataclasses.replace(P["theta_bar_deg"], bound=ps.Bound(0.0, 30.0),
                                             fit=ps.FitSpec((0.0, 20.0), (2.0, 10.0)))
    P["phase"] = dataclasses.replace(P["phase"], choices=("hg1",))
    P["n"] = dataclasses.replace(P["n"], bound=ps.Bound(1.0, 4.0),
                                 fit=ps.FitSpec((1.0, 2.5), (1.3, 2.0), when="specular"))
from ssmc_addon.core.physics import params; from ssmc_addon.core.materials import library_schema; from ssmc_addon.core.fit import fit_model; from ssmc_addon.core.shading import shaderparams
from ssmc_addon.cli import build_parser, clidocs
from ssmc_addon.errors import SSMCInputError
from types import SimpleNamespace

def err(f, *a, **k):
    try:
        f(*a, **k)
    except SSMCInputError as exc:
        return str(exc)
    return None

out = {}
# params validation
out["params_tb40"] = err(params.HapkeParams, w=[0.5], h=0.1, theta_bar_deg=40.0)
out["params_n5"] = err(params.HapkeParams, w=[0.5], h=0.1, n=5.0)
out["params_dhg"] = err(params.HapkeParams, w=[0.5], h=0.1, phase="dhg", b=0.3, c=0.2)
# the library validator
doc = tomllib.loads(open(sys.argv[1], encoding="utf-8").read())
def lib_err(**changes):
    d = json.loads(json.dumps(doc)); d["params"].update(changes)
    if "phase" in changes:
        d["params"].pop("xi"); d["params"].update(b=0.3, c=0.2)
        d["provenance"]["b"] = d["provenance"]["c"] = d["provenance"].pop("xi")
    _, errs = library_schema.check_entry(d, "x.toml")
    return [str(e) for e in errs]
out["lib_tb40"] = lib_err(theta_bar_deg=40.0)
out["lib_n5"] = lib_err(n=5.0)
out["lib_dhg"] = lib_err(phase="dhg")
out["lib_bounds_tb"] = list(library_schema.BOUNDS["theta_bar_deg"])
# the fit
out["fit_bounds_tb"] = list(fit_model.DEFAULT_BOUNDS["theta_bar_deg"])
out["fit_bounds_n"] = list(fit_model.DEFAULT_BOUNDS["n"])
out["fit_start_tb"] = list(fit_model.START_RANGES["theta_bar_deg"])
out["fit_dhg"] = err(fit_model.FitSettings(phase="dhg").validate)
free, _ = fit_model._layout(("B1",), fit_model.FitSettings(fit_theta_bar=True, specular=True))
out["fit_free"] = [n for n, _k, _b in free]
# the shader
out["shader_dhg"] = err(shaderparams._phase_kind, SimpleNamespace(phase="dhg"))
# the command line
p = build_parser()
sub = next(a for a in p._actions if a.__class__.__name__ == "_SubParsersAction")
fitp = sub.choices["fit"]
out["cli_fit_phase"] = list(next(a for a in fitp._actions if a.dest == "phase").choices)
out["cli_fit_help"] = fitp.format_help()
out["cli_eval_help"] = sub.choices["eval"].format_help()
out["cli_md"] = clidocs.markdown(p)
out["doc_table"] = ps.markdown_table()
print(json.dumps(out))
'''


def _layers(patch: bool) -> dict:
    res = subprocess.run([sys.executable, "-c", _PATCHED, str(FIXTURE), "patch" if patch else "as-declared"],
                         capture_output=True, text=True, cwd=ROOT, timeout=120,
                         env=dict(os.environ, PYTHONPATH=str(ROOT), COLUMNS="200"))
    assert res.returncode == 0, res.stderr
    return json.loads(res.stdout)


def test_every_layer_takes_bounds_and_choices_from_the_table():
    base, new = _layers(False), _layers(True)
    # as declared: theta_bar <= 60 deg, fit range 0..45, n <= 10, both phase functions
    assert base["params_tb40"] is None and base["params_n5"] is None and base["params_dhg"] is None
    assert base["lib_tb40"] == [] and base["lib_n5"] == [] and base["lib_dhg"] == []
    assert base["lib_bounds_tb"] == [0.0, True, 60.0, True, "0 <= theta_bar_deg <= 60"]
    assert base["fit_bounds_tb"] == [0.0, 45.0] and base["fit_bounds_n"] == [1.0, 3.0]
    assert base["fit_dhg"] is None and base["shader_dhg"] is None
    assert base["cli_fit_phase"] == ["hg1", "dhg"]
    # the table changed: theta_bar <= 30 deg (fit 0..20, starts 2..10), n <= 4 (fit 1..2.5), hg1 only
    assert "theta_bar" in new["params_tb40"] and "<= 30.0" in new["params_tb40"]
    assert "n = 5.0 is above its bound (<= 4.0)" in new["params_n5"]
    assert "phase model 'dhg' is not one of hg1" in new["params_dhg"]
    assert len(new["lib_tb40"]) == 1 and "field 'params.theta_bar_deg'" in new["lib_tb40"][0]
    assert "(0 <= theta_bar_deg <= 30)" in new["lib_tb40"][0]
    assert len(new["lib_n5"]) == 1 and "(1 <= n <= 4)" in new["lib_n5"][0]
    assert any("unknown phase function 'dhg' (allowed: hg1)" in e for e in new["lib_dhg"])
    assert new["lib_bounds_tb"] == [0.0, True, 30.0, True, "0 <= theta_bar_deg <= 30"]
    assert new["fit_bounds_tb"] == [0.0, 20.0] and new["fit_start_tb"] == [2.0, 10.0]
    assert new["fit_bounds_n"] == [1.0, 2.5]
    assert "'dhg' is not one of hg1" in new["fit_dhg"]
    assert new["fit_free"] == base["fit_free"] == ["w[B1]", "b0", "h", "xi", "theta_bar_deg", "n", "s"]
    assert "'dhg' not supported by the shader (hg1)" in new["shader_dhg"]
    assert new["cli_fit_phase"] == ["hg1"]
    flat = lambda t: " ".join(t.split())  # noqa: E731 (argparse wraps help text)
    assert "theta_bar_deg 0..20" in flat(new["cli_fit_help"]) and "theta_bar_deg 0..45" in flat(base["cli_fit_help"])
    assert "0 <= theta_bar <= 30" in flat(new["cli_eval_help"]) and "0 <= theta_bar <= 60" in flat(base["cli_eval_help"])
    assert "1 <= n <= 4" in flat(new["cli_eval_help"])
    assert "0 <= theta_bar_deg <= 30" in new["doc_table"] and "0 <= theta_bar_deg <= 60" in base["doc_table"]
    assert "theta_bar_deg 0..20" in new["cli_md"] and "theta_bar_deg 0..45" in base["cli_md"]


def test_h_function_names_are_declared_once():
    assert fit_model.H_FUNCTIONS is hfunc.H_METHODS
    assert shaderparams.H_FUNCTIONS is hfunc.H_METHODS
    assert scene.SCHEMA["render"]["h_function"].choices is hfunc.H_METHODS
    from ssmc_addon.cli import build_parser
    sub = next(a for a in build_parser()._actions if a.__class__.__name__ == "_SubParsersAction")
    for cmd in ("fit", "eval"):
        act = next(a for a in sub.choices[cmd]._actions if a.dest == "h_function")
        assert act.choices is hfunc.H_METHODS, cmd


def test_no_layer_spells_the_choices_again():
    """The tuples of phase functions and H-functions appear only where they are declared."""
    spelled = {("hg1", "dhg"): "core/physics/paramspec.py", ("hapke1981", "hapke2002", "exact"): "core/physics/hfunc.py"}
    for path in sorted((ROOT / "ssmc_addon").rglob("*.py")):
        rel = path.relative_to(ROOT / "ssmc_addon").as_posix()
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            if isinstance(node, ast.Tuple) and all(isinstance(e, ast.Constant) for e in node.elts):
                t = tuple(e.value for e in node.elts)
                for choice, home in spelled.items():
                    if set(t) == set(choice):
                        assert rel == home, f"{rel}:{node.lineno} spells {t} (declared in {home})"


def test_theta_bar_has_one_bound_and_the_library_respects_it():
    assert params.THETA_BAR_MAX_DEG == 60.0
    lo, lo_inc, hi, hi_inc, text = library_schema.BOUNDS["theta_bar_deg"]
    assert (lo, hi, hi_inc) == (0.0, params.THETA_BAR_MAX_DEG, True)
    assert fit_model.DEFAULT_BOUNDS["theta_bar_deg"][1] <= params.THETA_BAR_MAX_DEG
    # every bundled entry is within it
    for f in sorted((ROOT / "materials_library").glob("*.toml")):
        tb = tomllib.loads(f.read_text(encoding="utf-8"))["params"].get("theta_bar_deg", 0.0)
        assert 0.0 <= tb <= params.THETA_BAR_MAX_DEG, f


def test_library_bounds_equal_params_bounds_except_the_declared_stricter_ones():
    for s in paramspec.PARAMS.values():
        if s.choices:
            continue
        lib = library_schema.BOUNDS[s.name]
        if s.library_bound is None:
            assert lib[:4] == s.bound.as_tuple(), s.name
        else:   # stricter: every library-valid value is params-valid
            assert s.library_reason
            lb = s.library_bound
            assert (lb.lo if lb.lo is not None else -1e300) >= (s.bound.lo if s.bound.lo is not None else -1e300)
            assert (lb.hi if lb.hi is not None else 1e300) <= (s.bound.hi if s.bound.hi is not None else 1e300)


def test_fit_ranges_lie_inside_the_physical_bounds():
    for name, (lo, hi) in fit_model.DEFAULT_BOUNDS.items():
        if name in paramspec.PARAMS:
            b = paramspec.bound(name)
            for v in (lo, hi):
                assert b.contains(v) or v in (b.lo, b.hi), (name, v)
        if name in fit_model.START_RANGES:
            slo, shi = fit_model.START_RANGES[name]
            assert lo <= slo < shi <= hi, name
    assert set(fit_model.PARAM_UNITS) == set(fit_model.DEFAULT_BOUNDS)


def test_params_defaults_and_keys_come_from_the_table():
    p = params.HapkeParams(w=[0.5], h=0.1)
    for name in ("phase", "theta_bar_deg", "specular_norm", "specular_masking"):
        assert getattr(p, name) == paramspec.spec(name).default
    assert float(p.n[0]) == paramspec.spec("n").default and float(p.xi[0]) == paramspec.spec("xi").default
    assert set(params.HapkeParams.from_dict({"w": 0.5, "h": 0.1}).to_dict()) <= set(paramspec.aliases())
    assert library_schema.PARAM_KEYS == tuple(k for k in paramspec.PARAMS if k != "temperature_k")
    with pytest.raises(SSMCInputError) as exc:
        params.HapkeParams.from_dict({"w": 0.5, "h": 0.1, "albedo": 1})
    assert "known: " + ", ".join(sorted(paramspec.aliases())) in exc.value.message


def test_shader_inputs_correspond_to_the_table():
    """Each parameter the table gives a shader input is declared in the shading program, as a
    per-band input exactly when the parameter is per band, with the parameter's unit."""
    decls = {}
    for flags in ({"PHASE": "hg1"}, {"PHASE": "dhg"}):
        prog = load_program(shaderparams.PROGRAM_FILE, {"H": "exact", "SPEC_NORM": "paper", "MASKING": "smith",
                                                         "OPPOSITION": True, "ROUGH": True, "SPECULAR": True,
                                                         "THERMAL": False, "SKY": False, "AO_SAMPLES": 16, **flags})
        decls.update({d.name: d for d in prog.inputs})
    assert shaderparams.PARAM_INPUTS, "the table names no shader input"
    for name, inp in shaderparams.PARAM_INPUTS.items():
        s = paramspec.spec(name)
        assert inp in decls, (name, inp)
        assert (decls[inp].kind == "band") == s.per_band, (name, decls[inp].kind)
        assert decls[inp].unit == s.unit, (name, decls[inp].unit)
    p = params.HapkeParams(w=[0.3, 0.4, 0.5], h=0.1, xi=[0.1, 0.2, 0.3], s=2.0)
    vals = shaderparams.input_values(p, None, (0.0, 0.0, 1.0))
    for name, inp in shaderparams.PARAM_INPUTS.items():
        if name in ("b", "c"):
            continue
        assert inp in vals, inp


def test_docs_library_table_is_the_generated_one():
    text = (ROOT / "docs" / "library.md").read_text(encoding="utf-8")
    assert paramspec.replace_doc_block(text, paramspec.markdown_table()) == text, \
        "docs/library.md's parameter table differs from core/physics/paramspec.py: run tools/gen_docs.py"


def test_units_names_no_longer_clash():
    from ssmc_addon.core.physics import hapke
    assert not hasattr(hapke, "UNITS") and not hasattr(fit_model, "UNITS")
    assert set(hapke.QUANTITY_UNITS) == set(hapke.QUANTITIES)
    assert fit_model.PARAM_UNITS["theta_bar_deg"] == "deg"
