"""One tile of a tiled render (core.scale.scaleout): `python -m ssmc_addon.blender.tile_render SPEC_JSON`.

Runs in its own bpy process (started by the Dask task core.scale.scaleout.run_tile). SPEC (core.scale.scaleout
.tile_spec): the scene file and CLI overrides, the tile's key, its DEM window, resolution, the
whole job's gsd, camera box and horizon search distance. The tile is the ordinary render pipeline
(blender.render.render_scene_file) on the scene with the tile's resolution, the DEM window
(core.scale.scaleout.read_dem_window: only the GeoTIFF segments under it are decoded) and the whole
image's camera and resolution, of which only the tile's region is rendered (a cropped render border,
blender.scene_setup.set_render_region: every ray is the untiled render's). No preview and no GIS
files (the mosaic makes its own). It renders into a hidden attempt folder
`tiles/.<key>.~<pid>-<host>~.tmp` and renames it to `tiles/<key>` when complete (an attempt that
finds the key already there, from a retry that won, removes itself): a partial tile never has the
key's name. The process exits if its parent (the Dask worker) dies, so a killed worker leaves no
render running. Exit 0 done, 2 bad input, 1 internal error. The last line on stdout is
`SSMC_TILE_STATS {json}` (seconds, peak RSS, whether this attempt committed the tile). The committed
folder holds `attempt.json` naming the attempt (spec["attempt_id"], core.scale.scaleout.mark_attempt).
"""
from __future__ import annotations

import json
import os
import sys
import threading
import time
from pathlib import Path


def _exit_with_parent(poll_s=0.5):
    parent = os.getppid()

    def watch():
        while True:
            time.sleep(poll_s)
            if os.getppid() != parent:
                os._exit(3)        # the worker died: stop at once (the attempt folder is a dead temporary)
    threading.Thread(target=watch, daemon=True, name="ssmc-parent-watch").start()


def prepare_tile(spec: dict):
    """(scene, core.render.renderplan.Prepared) of the tile `spec`: the scene at the tile's
    resolution, its DEM (and class map) window, the whole job's horizon search, the noise's global
    origin and crop, and the whole image's camera frame of which the tile renders its region."""
    from ..core.scale.scaleout import read_classmap_window, read_dem_window
    from ..core.render.scene import load_scene
    from ..core.render.renderplan import prepare
    ov = json.loads(json.dumps(spec.get("overrides") or {}))
    ov.setdefault("camera", {}).update({"resolution": list(spec["resolution"]), "gsd_m": spec["gsd_m"]})
    sc = load_scene(spec["scene"], overrides=ov)
    t = sc["terrain"]
    win = tuple(spec["window"])
    dem = read_dem_window(t["dem"], win, max_samples=spec.get("max_dem_samples"))
    cm = read_classmap_window(t["classmap"], win, dem) if t["classmap"] is not None else None
    prep = prepare(sc, dem=dem, classmap=cm)
    prep.camera_bounds = tuple(tuple(float(v) for v in b) for b in spec["camera_bounds"])
    prep.sky_max_distance_m = float(spec["sky_max_distance_m"])
    prep.noise_origin = tuple(int(v) for v in spec.get("noise_origin", (0, 0)))
    prep.crop = tuple(int(v) for v in spec["crop"]) if spec.get("crop") else None
    prep.camera_frame = spec.get("frame")      # the whole image's camera; this tile's region rendered
    return sc, prep


def render_tile(spec: dict, stream=None) -> tuple[Path, bool]:
    """(the tile folder, whether this attempt committed it: False where another attempt had)."""
    from ..core.scale.scaleout import commit_tile, tile_done
    stream = stream or sys.stderr
    tiles_dir = Path(spec["tiles_dir"])
    final = tiles_dir / spec["key"]
    if tile_done(tiles_dir, spec["key"]):
        return final, False
    sc, prep = prepare_tile(spec)
    win = tuple(spec["window"])
    import bpy

    from .render import render_scene_file
    print(f"ssmc tile {spec['name']}: DEM window rows {win[0]}:{win[1]}, columns {win[2]}:{win[3]}, "
          f"{spec['resolution'][0]}x{spec['resolution'][1]} px", file=stream, flush=True)
    bpy.ops.wm.read_factory_settings(use_empty=True)
    # no GIS files nor preview: the mosaic makes its own (and colour-science is not imported); the
    # attempt folder, its attempt.json and the commit by rename: core.scale.scaleout.commit_tile
    committed = commit_tile(tiles_dir, spec["key"], spec.get("attempt_id"),
                            lambda attempt: render_scene_file(sc, attempt, prepared=prep, stream=stream, gis=False,
                                                              preview=False))
    return final, committed


def main(argv=None) -> int:
    import resource
    import traceback

    from ..cli import _private_tmp
    from ..errors import SSMCInputError
    argv = sys.argv[1:] if argv is None else argv
    t0 = time.perf_counter()
    _exit_with_parent()
    try:
        spec = json.loads(argv[0])
        with _private_tmp():
            _final, committed = render_tile(spec)
    except SSMCInputError as exc:
        print(f"ssmc tile: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt as exc:
        return 128 + getattr(exc, "signum", 2)
    except Exception:
        traceback.print_exc()
        return 1
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    rss_mb = rss / 2**20 if sys.platform == "darwin" else rss / 1024.0
    print("SSMC_TILE_STATS " + json.dumps({"seconds": round(time.perf_counter() - t0, 3),
                                           "peak_rss_mb": round(rss_mb, 1), "committed": committed}), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
