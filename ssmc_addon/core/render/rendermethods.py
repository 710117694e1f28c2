"""The one registry of render methods and rungs (issue #26 item 2), and the one method chooser.

bpy-free. Every render method the project knows is one `RenderMethod` in `METHODS`: its name, a
one-line summary, where it applies (a value of `[render] method`, a rung of the speed / accuracy
chart, needs max_bounces 0, needs sky_view "dem", covered by `[render] accuracy`'s run-time
estimate), the function that executes it (`runner`: "blender.<module>.<function>", a name the
Blender layer resolves; None for the raster method, which runs in the core without Blender), its
cost model (`cost`: the branch of core.files.outputs.estimate_render) and its label in the rung names of
benchmarks/bench_pareto.py and ssmc_addon/data/method_bounds.json. Every other list is read from
here: the scene schema's choices (core.render.scene: `SCENE_METHODS`, `SKY_VIEWS`, the defaults
`DEFAULT_METHOD`, `DEFAULT_SKY_VIEW`), core.render.methodchoice (RENDER_METHODS, PLUGIN_RUNGS),
blender.rungs.RUNG_RENDERERS, benchmarks/bench_pareto.py; tests/core/test_render_registry.py fails
when a list of method names is spelled anywhere else.

`choose_method(render_cfg, file=)` is the one chooser: (method, why) for a resolved `[render]`
table, "auto" resolved by the methods' conditions (raster where requested; whether the view allows
it is core.render.raster.applies, which needs the DEM and the camera: core.render.renderrun.raster_choice).
"""
from __future__ import annotations

from dataclasses import dataclass

from ...errors import SSMCInputError


@dataclass(frozen=True)
class RenderMethod:
    """One render method / rung (module doc). `cost`: "buffers" (one Cycles render of point-sample
    buffers, then every band per point sample in the core), "passes" (one Cycles render per 3
    bands) or "none" ("auto": the chosen method's)."""
    name: str
    summary: str
    scene: bool                 # a value of [render] method
    rung: bool                  # a rung of the speed / accuracy chart (bench_pareto, method_bounds.json)
    max_bounces_0: bool         # applies only with [render] max_bounces 0
    sky_view_dem: bool          # applies only with [render] sky_view "dem"
    estimable: bool             # [render] accuracy's run-time error estimate covers it (blender.adaptive)
    runner: str | None          # "blender.<module>.<function>" that executes it; None: no Blender runner
    cost: str                   # core.files.outputs.estimate_render's model
    label: str                  # head of its rung names (bench_pareto.rung_name)


METHODS: dict[str, RenderMethod] = {m.name: m for m in (
    RenderMethod("auto", "raster where the nadir camera's pixels are the DEM grid's posts, else deferred where "
                 "it applies (max_bounces 0, sky_view 'dem'), else passes", scene=True, rung=False,
                 max_bounces_0=False, sky_view_dem=False, estimable=True, runner=None, cost="none", label="auto"),
    RenderMethod("deferred", "one Cycles render of band-independent point-sample buffers, every band's radiance "
                 "from the core (core.render.deferred.shade)", scene=True, rung=True, max_bounces_0=True,
                 sky_view_dem=True, estimable=True, runner="blender.deferred.render_deferred", cost="buffers",
                 label="deferred"),
    RenderMethod("passes", "one Cycles render per 3 bands with the SSMC shaders", scene=True, rung=True,
                 max_bounces_0=False, sky_view_dem=False, estimable=False, runner="blender.render.render_bands",
                 cost="passes", label="passes"),
    RenderMethod("raster", "no Blender: the orthorectified image on the DEM's grid (core.render.raster; orthographic "
                 "views)", scene=True, rung=False, max_bounces_0=True, sky_view_dem=True, estimable=False,
                 runner=None, cost="buffers", label="raster"),   # estimated as deferred (no Cycles render)
    RenderMethod("lambert", "a Lambertian of albedo r_h(mu0) per material from the deferred buffers "
                 "(core.render.pareto.lambert_shade)", scene=False, rung=True, max_bounces_0=True, sky_view_dem=True,
                 estimable=False, runner="blender.rungs.render_lambert", cost="buffers", label="lambert"),
    RenderMethod("phong", "the OpenGL lighting model (paper Eq. 3) with each material's least-squares Phong fit, "
                 "evaluated by the core per point sample from one buffer render (core.shading.rtrung.phong_shade)",
                 scene=False, rung=True, max_bounces_0=True, sky_view_dem=True, estimable=False,
                 runner="blender.rungs.render_phong", cost="buffers", label="phong-eq3-core"),
    RenderMethod("realtime", "Cycles rendering each material's real-time Principled BSDF (issue #17), fitted over "
                 "each pass's 3 bands (blender.rungs.render_realtime)", scene=False, rung=True,
                 max_bounces_0=False, sky_view_dem=False, estimable=False, runner="blender.rungs.render_realtime",
                 cost="passes", label="realtime-principled"),
)}

#: the chosen methods (choose_method) whose final word is the view's (core.render.renderrun.raster_choice:
#: core.render.raster.applies): a requested raster is checked, an automatic deferred may become raster
VIEW_DECIDES = ("raster", "deferred")
#: the values of [render] method (core.render.scene's choices) and its default
SCENE_METHODS = tuple(n for n, m in METHODS.items() if m.scene)
DEFAULT_METHOD = "auto"
#: the rungs of the speed / accuracy chart (bench_pareto's configurations, method_bounds.json's settings.method)
RUNGS = tuple(n for n, m in METHODS.items() if m.rung)
#: [render] sky_view: the DEM's sky-view factor or Cycles' ambient occlusion; the default is the one
#: every render uses when the key is unset
SKY_VIEWS = ("dem", "ao")
DEFAULT_SKY_VIEW = "dem"
#: the module a tiled render's tile subprocess runs (`python -m TILE_RUNNER SPEC_JSON`, core.scale.scaleout.run_tile):
#: the Blender layer's executor of one tile's plan (core.scale.scaleout.tile_spec)
TILE_RUNNER = "ssmc_addon.blender.tile_render"
#: the sky view of a material built outside a scene render (the Blender UI's materials and its
#: render of the artist's scene, blender.ops_render): the artist's mesh carries no DEM sky-view
#: attribute, so Cycles' ambient occlusion (core.shading.shaderparams.ShaderSettings' default)
SHADER_SKY_VIEW = "ao"


def get(name: str) -> RenderMethod:
    """The registry entry of `name` (KeyError naming the known ones)."""
    try:
        return METHODS[name]
    except KeyError:
        raise KeyError(f"unknown render method {name!r}; known: {', '.join(METHODS)}") from None


def runners(module: str) -> dict[str, str]:
    """{method: function name} of the methods whose runner is in blender.<module>."""
    out = {}
    for n, m in METHODS.items():
        if m.runner is not None and m.runner.rsplit(".", 1)[0] == f"blender.{module}":
            out[n] = m.runner.rsplit(".", 1)[1]
    return out


def sky_view_of(render_cfg: dict) -> str:
    """[render] sky_view of a (possibly partial) render table: DEFAULT_SKY_VIEW where unset."""
    return render_cfg.get("sky_view", DEFAULT_SKY_VIEW)


def choose_method(render_cfg: dict, *, file=None) -> tuple[str, str]:
    """(method, why) for a resolved `[render]` table: 'deferred' where it applies (max_bounces 0),
    'passes' otherwise or when requested, 'raster' when requested (max_bounces 0, sky_view 'dem';
    whether the view allows it is core.render.raster.applies; 'auto' becomes 'raster' there too). A request
    the method's conditions exclude raises SSMCInputError naming `[render] method` (bounces) or
    `sky_view` ('ao')."""
    m = render_cfg.get("method", DEFAULT_METHOD)
    nb = int(render_cfg["max_bounces"])
    if m not in SCENE_METHODS:
        raise SSMCInputError(f"unknown value {m!r}; expected one of {', '.join(SCENE_METHODS)}", file=file,
                             entry="[render]", field="method")
    want = METHODS[m]
    if not want.sky_view_dem and not want.max_bounces_0 and m != DEFAULT_METHOD:
        return m, f"{m}: requested"
    if sky_view_of(render_cfg) == "ao":
        if want.sky_view_dem:
            raise SSMCInputError(f"method {m!r} cannot be honoured with sky_view 'ao': ambient occlusion "
                                 "is Cycles light transport (use sky_view 'dem', or method 'passes' / 'auto')",
                                 file=file, entry="[render]", field="sky_view")
        return "passes", "passes: sky_view 'ao' needs Cycles' ambient occlusion"
    if nb > 0:
        if want.max_bounces_0:
            raise SSMCInputError(f"method {m!r} cannot be honoured with max_bounces {nb}: light "
                                 "bouncing between facets differs per band (use method 'passes' or "
                                 "'auto', or max_bounces 0)", file=file, entry="[render]", field="method")
        return "passes", f"passes: max_bounces {nb} needs light transport per band"
    if m == "raster":    # where the view allows it: core.render.raster.applies (needs the DEM and camera)
        return "raster", "raster: requested"
    return "deferred", "deferred: max_bounces 0" + (" (requested)" if m == "deferred" else "")


__all__ = ["RenderMethod", "METHODS", "SCENE_METHODS", "DEFAULT_METHOD", "RUNGS", "SKY_VIEWS",
           "DEFAULT_SKY_VIEW", "SHADER_SKY_VIEW", "TILE_RUNNER", "VIEW_DECIDES", "get", "runners", "sky_view_of", "choose_method"]
