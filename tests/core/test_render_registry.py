"""core.render.rendermethods is the one registry of render methods / rungs (issue #26 item 2): every
consumer's list IS the registry's, no list of method names is spelled anywhere else, each
registered runner exists where the registry says, and the one chooser honours the registry's
conditions. No bpy (the Blender modules are parsed, not imported)."""
from __future__ import annotations

import ast
import importlib.util
import sys
from pathlib import Path

import pytest

from ssmc_addon.core.render import methodchoice, rendermethods, scene
from ssmc_addon.core.shading import shaderparams
from ssmc_addon.core.render.rendermethods import METHODS, RUNGS, SCENE_METHODS, choose_method
from ssmc_addon.errors import SSMCInputError

ROOT = Path(__file__).resolve().parents[2]

#: files allowed to name several methods in one literal, and why
ALLOWED = {
    "ssmc_addon/core/render/rendermethods.py": "the registry itself",
    "benchmarks/bench_deferred.py": "a benchmark of exactly two methods side by side (deferred against passes)",
}


def method_lists(text: str, names) -> list[tuple[int, list[str]]]:
    """(line, values) of every tuple / list / set literal, and every dict literal's keys, made of
    two or more distinct strings that are all method names."""
    out = []
    for node in ast.walk(ast.parse(text)):
        if isinstance(node, (ast.Tuple, ast.List, ast.Set)):
            elts = node.elts
        elif isinstance(node, ast.Dict):
            elts = [k for k in node.keys if k is not None]
        else:
            continue
        vals = [e.value for e in elts if isinstance(e, ast.Constant) and isinstance(e.value, str)]
        if len(vals) == len(elts) and len(set(vals)) >= 2 and set(vals) <= set(names):
            out.append((node.lineno, vals))
    return out


def _sources():
    for base, pattern in (("ssmc_addon", "**/*.py"), ("benchmarks", "*.py"), ("tools", "*.py")):
        yield from sorted((ROOT / base).glob(pattern))


def test_no_list_of_method_names_outside_the_registry():
    found = []
    for f in _sources():
        rel = f.relative_to(ROOT).as_posix()
        if rel in ALLOWED:
            continue
        found += [f"{rel}:{line}: {vals}" for line, vals in method_lists(f.read_text(), METHODS)]
    assert not found, "method names spelled outside core.render.rendermethods: " + "; ".join(found)


def test_the_scan_finds_a_respelled_list():
    code = ('RENDER = ("deferred", "passes", "lambert")\nX = {"phong": 1, "realtime": 2}\n'
            'ok = ("deferred", "o-")\nsingle = ("raster",)\n')
    assert method_lists(code, METHODS) == [(1, ["deferred", "passes", "lambert"]), (2, ["phong", "realtime"])]


def test_the_scene_schema_reads_the_registry():
    r = scene.SCHEMA["render"]
    assert r["method"].choices is SCENE_METHODS and r["method"].default == rendermethods.DEFAULT_METHOD
    assert r["sky_view"].choices is rendermethods.SKY_VIEWS
    assert r["sky_view"].default == rendermethods.DEFAULT_SKY_VIEW == "dem"
    assert rendermethods.SKY_VIEWS is rendermethods.SKY_VIEWS
    assert set(SCENE_METHODS) == {"auto", "deferred", "passes", "raster"}


def test_the_method_choice_reads_the_registry():
    assert methodchoice.RENDER_METHODS is RUNGS
    assert set(methodchoice.PLUGIN_RUNGS) == {"lambert", "phong", "realtime"}
    assert all(methodchoice.PLUGIN_RUNGS[n] == METHODS[n].summary for n in methodchoice.PLUGIN_RUNGS)
    # every rung of the committed bounds table is a registered rung (load_bounds refuses others)
    table = methodchoice.load_bounds()
    assert {r["settings"]["method"] for r in table["rungs"]} <= set(RUNGS)


def test_the_bounds_table_refuses_an_unregistered_rung(tmp_path):
    import json
    doc = json.loads(methodchoice.BOUNDS_FILE.read_text())
    doc["rungs"][0]["settings"]["method"] = "gouraud"
    p = tmp_path / "bounds.json"
    p.write_text(json.dumps(doc))
    with pytest.raises(SSMCInputError) as ei:
        methodchoice.load_bounds(p)
    assert ei.value.field == "settings.method" and "gouraud" in ei.value.message


def _functions(module_path: Path) -> set[str]:
    return {n.name for n in ast.parse(module_path.read_text()).body if isinstance(n, ast.FunctionDef)}


def test_every_runner_is_a_function_where_the_registry_says():
    for name, m in METHODS.items():
        if m.runner is None:
            continue
        mod, fn = m.runner.rsplit(".", 1)
        path = ROOT / "ssmc_addon" / (mod.replace(".", "/") + ".py")
        assert mod.startswith("blender.") and path.is_file(), f"{name}: runner module {mod} missing"
        assert fn in _functions(path), f"{name}: {m.runner} is not a function of {path.name}"
    # blender.rungs resolves its runners from the registry (no name table of its own)
    text = (ROOT / "ssmc_addon/blender/rungs.py").read_text()
    assert 'RUNG_RENDERERS = {name: globals()[fn] for name, fn in runners("rungs").items()}' in text
    assert set(rendermethods.runners("rungs")) == {"lambert", "phong", "realtime"}
    tile = ROOT / (rendermethods.TILE_RUNNER.replace(".", "/") + ".py")
    assert tile.is_file() and "render_tile" in _functions(tile)


def _bench_pareto():
    sys.path.insert(0, str(ROOT / "benchmarks"))
    try:
        spec = importlib.util.spec_from_file_location("bench_pareto_registry", ROOT / "benchmarks/bench_pareto.py")
        mod = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(mod)
    finally:
        sys.path.remove(str(ROOT / "benchmarks"))
    return mod


def test_the_benchmark_sweeps_every_registered_rung_and_nothing_else():
    bp = _bench_pareto()
    assert not hasattr(bp, "PLUGIN_CONFIGS")
    for quick in (True, False):
        assert {c["method"] for c in bp.configs(quick)} == set(RUNGS)
    # the rung names of the committed table are what the registry's labels make
    table = methodchoice.load_bounds()
    for r in table["rungs"]:
        assert bp.rung_name(r["settings"]) == r["rung"]


@pytest.mark.parametrize("method", SCENE_METHODS)
@pytest.mark.parametrize("bounces", [0, 2])
@pytest.mark.parametrize("sky_view", ["dem", "ao"])
def test_the_chooser_honours_the_registry_conditions(method, bounces, sky_view):
    cfg = {"method": method, "max_bounces": bounces, "sky_view": sky_view}
    want = METHODS[method]
    excluded = (want.max_bounces_0 and bounces > 0) or (want.sky_view_dem and sky_view == "ao")
    if excluded:
        with pytest.raises(SSMCInputError) as ei:
            choose_method(cfg, file="s.toml")
        assert ei.value.entry == "[render]" and ei.value.field in ("method", "sky_view")
        return
    got, why = choose_method(cfg)
    assert got in SCENE_METHODS and got != "auto" and why.startswith(f"{got}: ")
    m = METHODS[got]
    assert not (m.max_bounces_0 and bounces > 0) and not (m.sky_view_dem and sky_view == "ao")
    if method != "auto":
        assert got == method                  # a request the conditions allow is honoured
    elif bounces == 0 and sky_view == "dem":
        assert got == "deferred"              # auto: the band-independent method where it applies


def test_job_sky_view_default_is_the_scenes():
    """A render table without sky_view gets the registry's default ("dem", what every scene render
    uses), not the shader's "ao" (on main, core.render.renderplan.job_for fell back to "ao")."""
    import numpy as np

    from ssmc_addon.core.render.renderplan import job_for
    from ssmc_addon.core.sensing.sensor import preset_specs, to_bandset
    bands = to_bandset(preset_specs("rgb"))

    class Il:
        direct = np.ones(len(bands))
        sky = np.full(len(bands), 0.1)
    cfg = {"render": {"shader_method": "svm", "h_function": "exact", "prune_tolerance": 1e-3,
                      "lut_tolerance": 1e-3}, "sensor": {"temperature_k": None}}
    job = job_for(cfg, bands, Il, {}, (0.0, 0.0, 1.0))
    assert job.settings.sky_view == "dem"
    cfg["render"]["sky_view"] = "ao"
    assert job_for(cfg, bands, Il, {}, (0.0, 0.0, 1.0)).settings.sky_view == "ao"
