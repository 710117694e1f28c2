"""`demo [--out DIR] [--hyperspectral]`: render the bundled real-DEM scene (scenes/jacksboro.toml:
matplotlib's Jacksboro fault DEM, SSMC class map, multispectral preset) to DIR (default out/demo):
radiance.exr, render.json and preview.png. `--hyperspectral`: the same scene with the 224-band
AVIRIS-like sensor (scenes/jacksboro_hyperspectral.toml; default DIR out/demo_hyperspectral).
What `./ssmc demo` runs; each sized to finish within 2 minutes on 2 cores."""
from __future__ import annotations

import os

from ..core.files.paths import ROOT_DIR, SCENES_DIR
from ..errors import SSMCInputError

DEMO_SCENE = SCENES_DIR / "jacksboro.toml"
HYPERSPECTRAL_SCENE = SCENES_DIR / "jacksboro_hyperspectral.toml"


def add_arguments(parser) -> None:
    parser.add_argument("--out", default=None, help="output directory (default out/demo, out/demo_hyperspectral)")
    parser.add_argument("--scene", default=None, help="scene file (default scenes/jacksboro.toml)")
    parser.add_argument("--hyperspectral", action="store_true",
                        help="the 224-band AVIRIS-like variant (scenes/jacksboro_hyperspectral.toml)")
    parser.add_argument("--samples", type=int, default=None, help="override [render] samples")


def run(args) -> int:
    import time
    from pathlib import Path
    from .cmd_render import render_file
    hyper = getattr(args, "hyperspectral", False)
    if hyper and args.scene is not None:
        raise SSMCInputError("give --scene or --hyperspectral, not both", field="--hyperspectral")
    if args.scene is None:
        args.scene = str(HYPERSPECTRAL_SCENE if hyper else DEMO_SCENE)
    if args.out is None:
        args.out = str(ROOT_DIR / "out" / ("demo_hyperspectral" if hyper else "demo"))
    if not os.path.lexists(args.scene):
        raise SSMCInputError("demo scene not found", file=args.scene, field="--scene")
    from ..core.files.textread import check_regular_file    # a folder / FIFO / device: say which
    check_regular_file(args.scene, field="--scene", what="scene file (TOML)")
    t = time.perf_counter()
    ov = {"render": {"samples": args.samples}} if args.samples is not None else None
    paths = render_file(args.scene, args.out, ov)
    print(f"demo: done in {time.perf_counter() - t:.1f} s -> {Path(paths['json']).parent}")
    for kind, p in paths.items():
        print(f"  {kind:8s} {p}")
    return 0
