"""`import-terrain DEM [--classmap FILE] --out FILE.blend`: build a terrain .blend from a DEM.

The DEM (GeoTIFF, ESRI .asc, matplotlib-layout .npz, 16-bit PNG with --pixel-size and --z-scale)
and the optional SSMC class map go through `core.terrain.dem` and `blender.terrain.build_terrain` (the same
code as File > Import > SSMC Terrain) into an empty scene, which is saved atomically: the .blend is
written to a temporary name in the target directory and renamed only when complete, so an error or
an interrupt never leaves a file that looks finished. An existing output is refused unless
--overwrite. While it runs it holds the lock ``.<name>.lock`` beside the output (a second import to
the same file exits 2 naming the owner's pid), SIGTERM/SIGINT end it cleanly, and temporaries that
dead runs left in the output's folder (``.<name>.~<pid>-<host>~*.tmp.blend``, Blender's ``@`` save
files) are removed first (core.files.atomic). Progress goes to stderr; a JSON summary (sizes, stage
times, georeference) to stdout with --json. Exit 0 on success, 2 on bad input (message names the file and field; an error caused
by an option's value names the option, e.g. --z-scale).
"""
from __future__ import annotations

import argparse
import contextlib
import json
import os
import sys
import time
from pathlib import Path

from ..errors import SSMCInputError


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("dem", help="elevation raster: .tif/.tiff (GeoTIFF), .asc, .npz, .png")
    p.add_argument("--classmap", default=None,
                   help="raster of SSMC codes on the DEM grid; on another grid or CRS it is "
                        "resampled by nearest neighbour (through PROJ), said on stderr")
    p.add_argument("--out", required=True, help="output .blend file")
    p.add_argument("--overwrite", action="store_true", help="replace an existing output file")
    p.add_argument("--name", default=None, help="object name (default: the DEM file's stem)")
    p.add_argument("--nodata", choices=("hole", "fill", "error"), default="hole",
                   help="nodata samples: holes in the mesh (default), filled from the nearest "
                        "valid sample, or an error")
    p.add_argument("--target-gsd", type=float, default=None, metavar="M",
                   help="decimate to this ground sample distance, metres (default: full resolution)")
    p.add_argument("--z-scale", type=float, default=1.0,
                   help="elevation = z_offset + z_scale * sample (metres per DN for PNG; 0.3048 for feet)")
    p.add_argument("--z-offset", type=float, default=0.0, metavar="M", help="added to elevations, metres")
    p.add_argument("--pixel-size", type=float, default=None, metavar="M",
                   help="sample spacing of a PNG heightmap, metres (required for PNG)")
    p.add_argument("--crs", default=None, metavar="CRS",
                   help="state the DEM's CRS: any EPSG code, WKT or PROJ string PROJ reads (exit 2 "
                        "if it cannot); a geographic one (EPSG:4326, EPSG:4269, EPSG:4267, WGS84, "
                        "LONLAT) makes an .asc or a GeoTIFF without GeoKeys lon/lat degrees; LOCAL "
                        "or a projected code means metres. Required for files that state no CRS "
                        "and whose numbers look like degrees")
    p.add_argument("--max-samples", type=int, default=None, metavar="N",
                   help="memory budget: refuse rasters declaring more than N samples before "
                        "decoding them (default 2^26 = 67108864, about 8 GB to import; "
                        "docs/terrain.md)")
    p.add_argument("--flat", action="store_true", help="flat shading (default: smooth)")
    p.add_argument("--no-code-check", action="store_true",
                   help="accept class-map codes that are not in the SSMC library")
    p.add_argument("--json", action="store_true", help="print a JSON summary on stdout")


def _progress(frac: float, msg: str) -> None:
    print(f"import-terrain: {100 * frac:5.1f}%  {msg}", file=sys.stderr, flush=True)


@contextlib.contextmanager
def _stdout_to_stderr():
    sys.stdout.flush()
    saved = os.dup(1)
    try:
        os.dup2(2, 1)
        yield
    finally:
        sys.stdout.flush()
        os.dup2(saved, 1)
        os.close(saved)


#: core field names that are this command's options: errors about them name the option
_OPTION_OF_FIELD = {"z_scale": "--z-scale", "z_offset_m": "--z-offset",
                    "pixel_size_m": "--pixel-size", "max_samples": "--max-samples",
                    "crs": "--crs"}


@contextlib.contextmanager
def _options_named():
    """Re-raise an SSMCInputError about an option's value (core field z_scale, ...) naming the
    command-line option instead (same file, same message)."""
    try:
        yield
    except SSMCInputError as exc:
        opt = _OPTION_OF_FIELD.get(exc.field)
        if opt is None:
            raise
        raise SSMCInputError(exc.message, file=exc.file, entry=exc.entry, field=opt) from None


def run(args) -> int:
    from ..core.files.atomic import cleanup_stale_temps, dir_lock, signals_as_exceptions
    out = Path(args.out)
    if out.suffix.lower() == ".blend" and not out.is_dir():   # other refusals: _import's own messages
        from ..core.files.atomic import check_output_file
        check_output_file(out, field="--out")    # before any work: not below a file, no dangling link
    if not out.parent.is_dir():
        return _import(args)           # refused there, naming the folder
    with signals_as_exceptions(), dir_lock(out.parent, what="import-terrain", lock_name=f".{out.name}.lock"):
        cleanup_stale_temps(out.parent)   # what killed imports left (pid-tagged: exact)
        return _import(args)


def _import(args) -> int:
    out = Path(args.out)
    if out.suffix.lower() != ".blend":
        raise SSMCInputError("output must end in .blend", file=out, field="--out")
    if out.is_dir():
        raise SSMCInputError("is a directory (--out names the .blend file to write)", file=out,
                             field="--out")
    if out.exists() and not out.is_file():
        raise SSMCInputError("exists and is not a regular file", file=out, field="--out")
    if out.exists() and not args.overwrite:
        raise SSMCInputError("output exists (use --overwrite to replace it)", file=out, field="--out")
    if not out.parent.is_dir():
        raise SSMCInputError("output directory does not exist", file=out.parent, field="--out")
    if args.target_gsd is not None and not args.target_gsd > 0:
        raise SSMCInputError(f"must be > 0 metres, got {args.target_gsd}", field="--target-gsd")
    if args.max_samples is not None and args.max_samples <= 0:
        raise SSMCInputError(f"must be a positive number of samples, got {args.max_samples}",
                             field="--max-samples")

    from ..core.terrain import dem as D
    t0 = time.perf_counter()
    opts = dict(nodata=args.nodata, z_scale=args.z_scale, z_offset_m=args.z_offset)
    if args.pixel_size is not None:
        opts["pixel_size_m"] = args.pixel_size
    if args.crs is not None:
        opts["crs"] = args.crs
    budget = {} if args.max_samples is None else {"max_samples": args.max_samples}
    _progress(0.0, f"reading {args.dem}")
    with _options_named():
        dem = D.read_dem(args.dem, **opts, **budget)
    t_read = time.perf_counter() - t0
    if dem.georef.get("warning"):
        print(f"import-terrain: warning: {args.dem}: {dem.georef['warning']}", file=sys.stderr)
    known = None if args.no_code_check else "library"
    cm = None
    if args.classmap:
        _progress(0.05, f"reading class map {args.classmap}")
        with _options_named():
            cm = D.read_classmap(args.classmap, dem, known_codes=known, **budget)
        for line in D.classmap_notes(cm):      # a CRS assumed or a resampling, with its coverage
            print(f"import-terrain: {line}", file=sys.stderr)

    import bpy

    from ..blender.terrain import build_terrain
    from ..core.files.atomic import atomic_path

    bpy.ops.wm.read_factory_settings(use_empty=True)
    bpy.context.scene.unit_settings.system = "METRIC"
    bpy.context.scene.unit_settings.scale_length = 1.0
    stats = {}
    obj = build_terrain(dem, cm, name=args.name or Path(args.dem).stem,
                        target_gsd_m=args.target_gsd,
                        progress=lambda f, m: _progress(0.1 + 0.8 * f, m), known_codes=known,
                        smooth=not args.flat, stats=stats)
    stats["read"] = t_read
    _progress(0.92, f"saving {out}")
    t = time.perf_counter()
    with atomic_path(out) as tmp:
        tmp.unlink()           # let Blender create it (no .blend1 backup of the placeholder)
        with _stdout_to_stderr():   # Blender prints "Info: Saved ..." on stdout (keep --json clean)
            bpy.ops.wm.save_as_mainfile(filepath=str(tmp), copy=True, compress=True)
        for backup in tmp.parent.glob(tmp.name + "1"):
            backup.unlink()
    stats["save"] = time.perf_counter() - t
    stats["total"] = time.perf_counter() - t0
    _progress(1.0, f"wrote {out}: {stats['vertices']} vertices, {stats['faces']} faces, "
                   f"{len(obj.data.materials)} SSMC code(s), {stats['total']:.2f} s")
    if args.json:
        summary = {"out": str(out), "object": obj.name, "stats": stats,
                   "codes": [int(m["ssmc_code"]) for m in obj.data.materials],
                   "crs": obj["ssmc_crs"], "local_crs": obj["ssmc_local_crs"],
                   "origin": list(obj["ssmc_origin"]), "pixel_size_m": list(obj["ssmc_pixel_size"]),
                   "georef": json.loads(obj["ssmc_georef"])}
        print(json.dumps(summary, indent=2, default=str))
    return 0
