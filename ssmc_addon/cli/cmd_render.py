"""`render SCENE --out DIR`: render a scene file to multi-band radiance OpenEXR + render.json + preview.

Runs under the bpy module (`python -m ssmc_addon render ...`) or inside Blender's binary
(`blender -b --python-exit-code 2 -P tools/blender_cli.py -- render ...`). The scene is validated
and every input loaded (DEM, class map, library entries resampled to the bands) before Blender data
is created or a file written: bad input exits 2 with one line naming the file, section and key, and
DIR is left untouched. A render estimated over the size budget (pixels, peak memory, time;
docs/render.md) is refused unless --allow-large. The run holds DIR's lock (a second render into DIR
exits 2 naming the owner's pid), works in a private folder inside DIR that is removed on every exit
path (SIGTERM/SIGINT included) and publishes the outputs atomically (core.files.outputs, core.files.atomic):
render.json appears last, and what a killed run left is rolled back by the next one.
Blender starts from empty factory settings (the command line renders only what the scene describes).
With --tiles the image is rendered as tiles on a Dask cluster (core.scale.scaleout, docs/scaleout.md):
each tile in its own bpy process (with [render] method "raster": each tile a task of
core.scale.rastertiles in the worker, no Blender), stitched into one mosaic (EXR, GeoTIFF, render.json);
the optional `distributed` package is needed (exit 2 naming it otherwise).
"""
from __future__ import annotations

from pathlib import Path

from ..errors import SSMCInputError


def add_arguments(parser) -> None:
    parser.add_argument("scene", help="scene file (TOML, see scenes/example.toml)")
    parser.add_argument("--out", required=True, help="output directory (created; existing outputs replaced)")
    parser.add_argument("--samples", type=int, default=None, help="override [render] samples")
    parser.add_argument("--seed", type=int, default=None, help="override [render] seed")
    parser.add_argument("--resolution", type=int, nargs=2, metavar=("W", "H"), default=None,
                        help="override [camera] resolution (pixels)")
    parser.add_argument("--allow-large", action="store_true",
                        help="render even when the size estimate is over the budget (= [render] allow_large)")
    parser.add_argument("--verify", action="store_true",
                        help="with [render] accuracy: also measure the error against a reference render (the "
                             "DEM's own mesh, exact H, 64 samples; 1024 where the 64-sample mean's own error may exceed a "
                             "quarter of the budget) of a pixel sample, recorded in render.json")
    parser.add_argument("--tiles", default=None, metavar="GRID",
                        help="GRID = NxM (N columns, M rows) or AUTO (tiles of at most 1024 px; with [render] method "
                             "'raster' 2048 posts, no Blender): render as tiles on "
                             "a Dask cluster, each tile with a halo for shadows and the sky-view horizon; "
                             "finished tiles in DIR/tiles are reused (needs dask + distributed)")
    parser.add_argument("--scheduler", default=None, metavar="ADDRESS",
                        help="with --tiles: the Dask scheduler to use, e.g. tcp://10.0.0.5:8786 (checked to "
                             "be one within 5 s)")
    parser.add_argument("--local-workers", type=int, default=None, metavar="K",
                        help="with --tiles: start a local cluster of K worker processes, 1..256 (default 2)")


def overrides_from_args(args) -> dict:
    ov: dict = {}
    if args.samples is not None:
        ov.setdefault("render", {})["samples"] = args.samples
    if args.seed is not None:
        ov.setdefault("render", {})["seed"] = args.seed
    if getattr(args, "resolution", None) is not None:
        ov.setdefault("camera", {})["resolution"] = list(args.resolution)
    if getattr(args, "allow_large", False):
        ov.setdefault("render", {})["allow_large"] = True
    return ov


def check_out_dir(out) -> Path:
    """--out checked before any work (core.files.atomic.check_output_dir: a folder that exists or can be
    created; not below a file, not a dangling symbolic link)."""
    from ..core.files.atomic import check_output_dir
    return check_output_dir(out, field="--out")


def render_file(scene_path, out, overrides=None, *, verify=False) -> dict:
    from ..core.render.scene import load_scene
    out = check_out_dir(out)
    sc = load_scene(scene_path, overrides=overrides)
    from ..core.files.outputs import check_scene_outputs_spare_inputs
    check_scene_outputs_spare_inputs(sc, out)
    from ..core.render.methodchoice import check_accuracy
    check_accuracy(sc["render"], file=sc.path)    # [render] accuracy where its estimate applies
    from ..core.render.renderplan import prepare
    from ..core.render.renderrun import raster_choice, render_raster_scene
    prep = prepare(sc)                         # every input error before Blender data exists
    use_raster, why = raster_choice(prep)
    if use_raster:                             # core.render.raster: no Blender process, bpy never imported
        return render_raster_scene(prep, out, why)
    import bpy

    from ..blender.render import render_scene_file
    bpy.ops.wm.read_factory_settings(use_empty=True)
    return render_scene_file(sc, out, prepared=prep, verify=verify)


def run(args) -> int:
    if args.tiles is None:
        if args.scheduler is not None or args.local_workers is not None:
            raise SSMCInputError("needs --tiles", field="--scheduler" if args.scheduler else "--local-workers")
        render_file(args.scene, args.out, overrides_from_args(args), verify=getattr(args, "verify", False))
        return 0
    from ..core.scale.rastertiles import run_tiled      # core.scale.scaleout.run_tiled + the raster tiles
    run_tiled(args.scene, args.out, args.tiles, scheduler=args.scheduler, local_workers=args.local_workers,
              overrides=overrides_from_args(args))
    return 0
