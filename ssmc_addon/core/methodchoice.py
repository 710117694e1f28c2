"""The automatic method choice (issue #14 item 3): `[render] accuracy` (relative, 99th percentile)
with `[render] method = "auto"` renders with the cheapest rung of the ladder whose measured error
bound is within it.

The ladder and its bounds are the table `ssmc_addon/data/method_bounds.json` written by
`bench pareto` (benchmarks/bench_pareto.py, core.pareto.bounds_table): per rung its settings
(render method, shader method, H choice, pruning tolerance, mesh spacing, samples), the worst
99th-percentile / maximum relative error over the benchmark scenes and bands, and the worst render
time as a ratio to a Principled BSDF render of the same scene. The table is parsed (JSON), never
executed; a malformed one is an SSMCInputError naming the file, the rung and the field.

Rungs a renderer can execute: RENDER_METHODS. The cheap end of the ladder is the Lambertian rung
(`lambert`: the same directional-hemispherical albedo, core.pareto.lambert_shade) and the real-time
mapped materials of issue #17 (PLUGIN_RUNGS: `phong`, `realtime`; core.rtrung), all rendered by
blender.rungs.RUNG_RENDERERS.
"""
from __future__ import annotations

from dataclasses import dataclass

from ..errors import SSMCInputError
from .paths import DATA_DIR

BOUNDS_FILE = DATA_DIR / "method_bounds.json"

#: render methods of a rung: the deferred method (core.deferred), one Cycles render per 3 bands with
#: the SSMC shaders, and the Lambertian rung (deferred buffers, core.pareto.lambert_shade)
RENDER_METHODS = ("deferred", "passes", "lambert")

#: render methods plugged in by other features (issue #17's real-time mapped material goes here:
#: name -> a one-line description); rungs naming them are chosen only when the renderer knows them
PLUGIN_RUNGS: dict[str, str] = {
    "phong": "the OpenGL lighting model (paper Eq. 3) with each material's least-squares Phong fit, "
             "evaluated by the core per point sample from one buffer render (core.rtrung.phong_shade)",
    "realtime": "Cycles rendering each material's real-time Principled BSDF (issue #17), fitted over each "
                "pass's 3 bands (blender.rungs.render_realtime)",
}

#: the rungs' mesh spacing: "full" = the DEM's own posts, or a multiple of the camera's GSD
MESHES = ("full", 1, 2, 4)

_SETTING_KEYS = {"method": str, "shader_method": str, "h_function": str, "prune_tolerance": (int, float),
                 "mesh": (str, int), "samples": int}


@dataclass(frozen=True)
class Choice:
    """The chosen rung: its name and settings, the predicted error (the rung's measured p99 and
    maximum relative error) and the bound asked for ([render] accuracy), the predicted time ratio."""
    rung: str
    settings: dict
    predicted_p99: float
    predicted_max: float
    bound: float
    time_ratio: float
    considered: int

    def record(self) -> dict:
        """The render.json block."""
        return {"rung": self.rung, "settings": dict(self.settings), "accuracy_bound": self.bound,
                "predicted_error_p99": self.predicted_p99, "predicted_error_max": self.predicted_max,
                "predicted_time_ratio": self.time_ratio, "rungs_considered": self.considered,
                "table": BOUNDS_FILE.name}


def load_bounds(path=None) -> dict:
    """Parse and check the bounds table (module doc). Returns the document."""
    from .textread import parse_json, read_text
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
        if s["mesh"] not in MESHES:
            raise SSMCInputError(f"settings.mesh {s['mesh']!r} is not one of {MESHES}", file=path, entry=entry,
                                 field="settings.mesh")
    return doc


def choose(render_cfg: dict, table: dict | None = None, *, file=None) -> Choice | None:
    """The cheapest rung predicted within `[render] accuracy` (None when accuracy is not set or
    the method is not "auto": the scene's own settings are used). Rungs are limited to what the
    scene allows: with max_bounces > 0 or sky_view "ao" only per-pass ("passes") rungs."""
    acc = render_cfg.get("accuracy")
    if acc is None or render_cfg.get("method", "auto") != "auto":
        return None
    table = load_bounds() if table is None else table
    allowed = set(RENDER_METHODS) | set(PLUGIN_RUNGS)
    if int(render_cfg.get("max_bounces", 0)) > 0 or render_cfg.get("sky_view", "dem") == "ao":
        allowed = {"passes"}
    cands = [r for r in table["rungs"] if r["settings"]["method"] in allowed]
    ok = [r for r in cands if r["p99"] <= acc]
    if not ok:
        best = min((r["p99"] for r in cands), default=None)
        raise SSMCInputError(f"no method is known to reach accuracy {acc:g} (the best measured p99 relative "
                             f"error of the allowed rungs is {best:.3g})" if best is not None else
                             "no rung of the bounds table applies to this scene", file=file, entry="[render]",
                             field="accuracy")
    r = min(ok, key=lambda r: (r["time_ratio"], r["p99"]))
    return Choice(rung=r["rung"], settings=dict(r["settings"]), predicted_p99=float(r["p99"]),
                  predicted_max=float(r["max"]), bound=float(acc), time_ratio=float(r["time_ratio"]),
                  considered=len(cands))


def scene_overrides(choice: Choice, *, camera_gsd_m: float | None, dem_pixel_m: float | None) -> dict:
    """The [render] / [terrain] values the chosen rung sets (as core.scene overrides)."""
    s = choice.settings
    r = {"shader_method": s["shader_method"], "h_function": s["h_function"],
         "prune_tolerance": float(s["prune_tolerance"]), "samples": int(s["samples"]),
         "method": "passes" if s["method"] == "passes" else "deferred"}
    t = {}
    if s["mesh"] == "full":
        if dem_pixel_m is not None:
            t["target_gsd_m"] = float(dem_pixel_m)
    elif camera_gsd_m is not None:
        t["target_gsd_m"] = float(s["mesh"]) * float(camera_gsd_m)
    return {"render": r, **({"terrain": t} if t else {})}
