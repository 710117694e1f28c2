"""The method bounds table and the starting point of a render with `[render] accuracy` (issues #14, #27).

`[render] accuracy = A` (relative p99, in (ACCURACY_MIN, ACCURACY_MAX] = (0, 1]) with method "auto"
or "deferred" runs the adaptive deferred render (blender.adaptive): it estimates its own error on
the scene being rendered (core.render.accuracy) and refines until the estimate meets A, or exits 2. This
module gives it its starting point only (`starting_guess`): the cheapest deferred rung of the
table `ssmc_addon/data/method_bounds.json` whose measured p99 is within A *and* whose recorded
conditions (bounces, projection, view zenith and sun elevation ranges, SSMC codes: the benchmark
scenes it was measured on) cover the scene; else DEFAULT_GUESS. A bound is never applied outside
those conditions, and never as the final word. `check_accuracy` refuses what the estimate does not
cover (method "passes", max_bounces > 0, sky_view "ao"), before anything is built.

The table is written by `bench pareto --write-table` (benchmarks/bench_pareto.py,
core.render.pareto.bounds_table): per rung its settings (render method, shader method, H choice, pruning
tolerance, mesh spacing, samples), the worst 99th-percentile / maximum relative error over the
benchmark scenes and bands, the worst median CPU-time ratio to a Principled BSDF render of the same
scene, and the conditions; the file records the command, commit and machine. It is parsed (JSON),
never executed; a malformed one is an SSMCInputError naming the file, the rung and the field.
The rungs other than "deferred" (the Lambertian rung, the real-time mapped materials of issue #17:
PLUGIN_RUNGS, blender.rungs.RUNG_RENDERERS; per-pass shaders) are in the table for the speed /
accuracy chart; the adaptive render has no run-time estimate for them, so `accuracy` never picks them.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

from ...errors import SSMCInputError
from ..files.paths import DATA_DIR
from .rendermethods import METHODS, RUNGS, runners, sky_view_of

BOUNDS_FILE = DATA_DIR / "method_bounds.json"

#: render methods of a rung (core.render.rendermethods.RUNGS: the registry's): the deferred method
#: (core.render.deferred), one Cycles render per 3 bands with the SSMC shaders, the Lambertian rung and the
#: real-time mapped materials of issue #17
RENDER_METHODS = RUNGS

#: the rungs a function of blender.rungs renders (name -> the registry's one-line summary): in the
#: table for the speed / accuracy chart, never chosen by the adaptive render (no run-time estimate)
PLUGIN_RUNGS: dict[str, str] = {n: METHODS[n].summary for n in runners("rungs")}

#: the rungs' mesh spacing: "full" = the DEM's own posts, or a multiple of the camera's GSD
MESHES = ("full", 1, 2, 4)

_SETTING_KEYS = {"method": str, "shader_method": str, "h_function": str, "prune_tolerance": (int, float),
                 "mesh": (str, int), "samples": int}


#: the accuracy range the schema (core.render.scene: [render] accuracy), this table and docs/benchmarks.md
#: agree on: a relative p99 error in (ACCURACY_MIN, ACCURACY_MAX] (1 = 100 %)
ACCURACY_MIN, ACCURACY_MAX = 0.0, 1.0

#: the starting guess where no measured rung applies: the DEM's own mesh (the reference's: no mesh
#: error, no second mesh to build and check -- a decimated mesh was the largest error source on every
#: scene measured: p99 0.46 on the demo at 1x its GSD, bench pareto; 1.6-1.8 at the pixel centres of
#: the rough held-out scenes at 2x their posts) and 4 point samples per pixel (2 x 2: the fewest
#: that give a standard error)
DEFAULT_GUESS = {"mesh": "full", "samples": 4}


@dataclass(frozen=True)
class Guess:
    """Where the adaptive render starts (blender.adaptive): a mesh spacing and samples per pixel,
    from the cheapest applicable deferred rung of the table whose measured p99 is within the budget,
    or DEFAULT_GUESS with the reason none applied."""
    mesh: object
    samples: int
    rung: str | None
    why: str
    table_sha256: str | None

    def record(self) -> dict:
        return {"mesh": self.mesh, "samples": self.samples, "rung": self.rung, "why": self.why,
                "table": BOUNDS_FILE.name, "table_sha256": self.table_sha256}


def table_sha256(path=None) -> str:
    """SHA-256 of the bounds table file (render.json render.auto records it)."""
    import hashlib
    path = BOUNDS_FILE if path is None else path
    with open(path, "rb") as fh:
        return hashlib.sha256(fh.read(4 << 20)).hexdigest()


def load_bounds(path=None) -> dict:
    """Parse and check the bounds table (module doc). Returns the document."""
    from ..files.textread import parse_json, read_text
    path = BOUNDS_FILE if path is None else path
    doc = parse_json(read_text(path, what="method bounds table", max_bytes=4 << 20), file=path)
    if not isinstance(doc, dict) or doc.get("format") != "ssmc-method-bounds/1":
        raise SSMCInputError("not an ssmc-method-bounds/1 table", file=path, field="format")
    rungs = doc.get("rungs")
    if not isinstance(rungs, list) or not rungs:
        raise SSMCInputError("no rungs", file=path, field="rungs")
    for k, r in enumerate(rungs):
        entry = f"rungs[{k}]"
        if not isinstance(r, dict) or not isinstance(r.get("rung"), str):
            raise SSMCInputError("a rung needs a name", file=path, entry=entry, field="rung")
        entry = f"rungs[{k}] {r['rung']}"
        for f in ("p99", "max", "time_ratio"):
            v = r.get(f)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not (v >= 0.0) or v != v:
                raise SSMCInputError(f"{f} must be a number >= 0, got {v!r}", file=path, entry=entry, field=f)
        s = r.get("settings")
        if not isinstance(s, dict):
            raise SSMCInputError("settings must be a table", file=path, entry=entry, field="settings")
        for f, t in _SETTING_KEYS.items():
            if not isinstance(s.get(f), t) or isinstance(s.get(f), bool):
                raise SSMCInputError(f"settings.{f} missing or of the wrong type", file=path, entry=entry,
                                     field=f"settings.{f}")
        if s["method"] not in RUNGS:
            raise SSMCInputError(f"settings.method {s['method']!r} is not a rung of core.render.rendermethods "
                                 f"({', '.join(RUNGS)})", file=path, entry=entry, field="settings.method")
        if s["mesh"] not in MESHES:
            raise SSMCInputError(f"settings.mesh {s['mesh']!r} is not one of {MESHES}", file=path, entry=entry,
                                 field="settings.mesh")
    rng = doc.get("accuracy_range")
    if rng is not None and rng != [ACCURACY_MIN, ACCURACY_MAX]:
        raise SSMCInputError(f"accuracy_range {rng!r} differs from the scene schema's "
                             f"[{ACCURACY_MIN:g}, {ACCURACY_MAX:g}]", file=path, field="accuracy_range")
    return doc


def check_accuracy(render_cfg: dict, *, file=None) -> float | None:
    """The budget of `[render] accuracy` where it applies, None where it is unset. Refused
    (SSMCInputError naming `[render] accuracy`, before anything is built): method "passes" or "raster" (the
    estimate needs the deferred method's point samples; "auto" and "deferred" both run the adaptive
    deferred render), max_bounces > 0 and sky_view "ao" (the estimate's reference is single
    scattering with the DEM's sky-view factor), a value outside (ACCURACY_MIN, ACCURACY_MAX]."""
    acc = render_cfg.get("accuracy")
    if acc is None:
        return None
    def bad(msg):
        return SSMCInputError(msg, file=file, entry="[render]", field="accuracy")
    if isinstance(acc, bool) or not isinstance(acc, (int, float)) or not (ACCURACY_MIN < acc <= ACCURACY_MAX):
        raise bad(f"{acc!r} is out of range: must be > {ACCURACY_MIN:g} and <= {ACCURACY_MAX:g} (relative p99)")
    m = render_cfg.get("method", "auto")
    if m in METHODS and METHODS[m].scene and not METHODS[m].estimable:     # passes, raster
        raise bad("accuracy needs method 'auto' or 'deferred' (the error estimate is made from the deferred "
                  f"method's point samples); method {m!r} has none: unset accuracy or the method")
    if int(render_cfg.get("max_bounces", 0)) > 0:
        raise bad(f"accuracy is estimated against single scattering (max_bounces 0); max_bounces "
                  f"{render_cfg['max_bounces']} is outside it: unset accuracy or set max_bounces 0")
    if sky_view_of(render_cfg) == "ao":
        raise bad("accuracy is estimated with the DEM's sky-view factor (sky_view 'dem'); sky_view 'ao' is "
                  "outside it")
    return float(acc)


def scene_conditions(render_cfg: dict, camera_cfg: dict, sun_cfg: dict, codes) -> dict:
    """The conditions a bound is measured under / applied to: bounces, projection, view zenith,
    sun elevation (deg) and the SSMC codes present."""
    return {"max_bounces": int(render_cfg.get("max_bounces", 0)), "projection": camera_cfg["projection"],
            "view_zenith_deg": float(camera_cfg["view_zenith_deg"]),
            "sun_elevation_deg": float(sun_cfg["resolved_elevation_deg"]),
            "codes": sorted(int(c) for c in codes)}


def outside_conditions(rung: dict, cond: dict) -> str | None:
    """Why rung `rung`'s measured bound does not apply to a scene of conditions `cond` (None: it
    applies). A rung without recorded conditions never applies."""
    rc = rung.get("conditions")
    if not isinstance(rc, dict):
        return "the table records no conditions for it"
    if cond["max_bounces"] not in rc.get("max_bounces", []):
        return f"max_bounces {cond['max_bounces']} not among the measured {rc.get('max_bounces')}"
    if cond["projection"] not in rc.get("projection", []):
        return f"projection {cond['projection']} not among the measured {rc.get('projection')}"
    for f in ("view_zenith_deg", "sun_elevation_deg"):
        lo, hi = rc.get(f, [math.inf, -math.inf])
        if not (lo <= cond[f] <= hi):
            return f"{f} {cond[f]:g} outside the measured {lo:g}-{hi:g}"
    extra = sorted(set(cond["codes"]) - set(rc.get("codes", [])))
    if extra:
        return f"SSMC codes {extra} never measured"
    return None


def starting_guess(budget: float, cond: dict, table: dict | None = None, *, path=None) -> Guess:
    """The adaptive render's starting point (Guess): the cheapest deferred rung (by time ratio) whose
    measured p99 is within `budget` and whose conditions cover `cond`; DEFAULT_GUESS otherwise."""
    path = BOUNDS_FILE if path is None else path
    table = load_bounds(path) if table is None else table
    sha = table_sha256(path)
    why_not = []
    ok = []
    for r in table["rungs"]:
        if r["settings"]["method"] != "deferred":
            continue
        w = outside_conditions(r, cond)
        if w is not None:
            why_not.append(f"{r['rung']}: {w}")
        elif r["p99"] <= budget:
            ok.append(r)
    if ok:
        r = min(ok, key=lambda r: (r["time_ratio"], r["p99"]))
        s = r["settings"]
        return Guess(mesh=s["mesh"], samples=max(int(s["samples"]), DEFAULT_GUESS["samples"]), rung=r["rung"],
                     why=f"table rung {r['rung']} (measured p99 {r['p99']:.3g} <= {budget:g}, conditions cover "
                         "the scene)", table_sha256=sha)
    why = "no deferred rung of the table within the budget applies" + (f" ({why_not[0]})" if why_not else "")
    return Guess(mesh=DEFAULT_GUESS["mesh"], samples=DEFAULT_GUESS["samples"], rung=None, why=why,
                 table_sha256=sha)
