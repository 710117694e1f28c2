"""`classify IMAGE --out DIR`: per-pixel SSMC codes from a radiance image (issue #16; core.classification.classify).

IMAGE is our own render's radiance EXR with its render.json (per-pixel incidence, emission,
azimuth, sun visibility and sky-view layers: the deferred render method writes them; per-band
irradiance, atmosphere and the noise model in render.json), or the JSON of the generic layout
(at-sensor radiance GeoTIFFs on a DEM's grid, bands with irradiance and atmosphere, sun and view
direction, optional noise model: core.classification.classify_read.read_generic, docs/classify.md). Every valid pixel is classified three
times: by maximum likelihood with the Hapke-Shepard forward model at the pixel's own geometry (pure
candidates and two-class mixtures, priors estimated from the image), by the flat-ground Lambertian
baseline and by the spectral angle mapper (docs/classify.md). Outputs, published atomically into DIR
(core.files.atomic.output_run: the folder's lock, a private run folder, summary.json last):
- `classes.exr`: image-space layers class/confidence/margin/best_code/mixed for both likelihood
  methods, class/margin for SAM (and with --retrieve-w the per-pixel w and its 1-sigma
  uncertainty per band);
- `class_map.tif`, `confidence_map.tif`, `class_map_lambert.tif`: GeoTIFFs on the terrain's DEM
  grid with its georeference (each DEM cell takes the most confident pixel that falls in it;
  only when the render.json's DEM is readable and projected);
- `summary.json`: candidates, confusable groups, label counts, the priors, and with a truth map the
  confusion matrices, group-lenient, strict and best-code accuracy and kappa of the three methods
  (all pixels, flat nadir, sloped or oblique, four terrain slope classes) and the confidence's
  reliability table.
Bad input (image and metadata disagreeing in scene hash, size, bands or units, missing geometry
layers, values of the wrong type or out of their physical range (core.classification.classify_inputs), a DEM
changed since the render, negative radiance beyond the noise, no valid pixel, unknown codes) exits
2 naming the file and field before anything is written.
With --tiles AUTO|NxM [--scheduler ADDRESS | --local-workers K] (`classify_tiled_file`,
core.scale.scaleclassify, docs/scaleout.md "Classification"): the same classifier over the image as
chunked Dask arrays, one task per block, the same result per pixel; class / confidence written
tile by tile as image-grid TIFFs, classes.exr where the image fits, one summary.json.
"""
from __future__ import annotations

import json
import math
import sys
import time
from pathlib import Path

import numpy as np

from ..errors import SSMCInputError

FILES = {"exr": "classes.exr", "class_map": "class_map.tif", "confidence_map": "confidence_map.tif",
         "class_map_lambert": "class_map_lambert.tif", "summary": "summary.json"}


def add_arguments(parser) -> None:
    parser.add_argument("image", help="radiance EXR of an SSMC render (render.json beside it), or the "
                                      "JSON of the generic layout (GeoTIFF radiance on a DEM grid; docs/classify.md)")
    parser.add_argument("--out", required=True, help="output directory (created; existing outputs replaced)")
    parser.add_argument("--meta", default=None, help="the image's render.json (default: beside the image)")
    parser.add_argument("--library", action="append", default=[], metavar="PATH",
                        help="extra library directory/file over the bundled one (repeatable)")
    parser.add_argument("--codes", default=None, metavar="C1,C2,...",
                        help="candidate SSMC codes (default: every library entry that covers the bands)")
    parser.add_argument("--snr", type=float, default=None,
                        help="noise model: shot-noise SNR at J/pi per band (0.01 to 1e8), instead of the "
                             "image's render.json noise model (needed for a noise-free render)")
    parser.add_argument("--retrieve-w", action="store_true",
                        help="also retrieve w per band and pixel for its best code, with 1-sigma "
                             "uncertainty (classes.exr layers w.<band>, w_sigma.<band>)")
    parser.add_argument("--truth", default=None, metavar="render|PATH",
                        help="truth for the confusion matrices: 'render' (the EXR's id.ssmc_code layer) "
                             "or a class map on the render's DEM grid")
    parser.add_argument("--tiles", default=None, metavar="GRID",
                        help="GRID = NxM (N columns, M rows) or AUTO (blocks of at most 1024 px): classify the "
                             "image as chunked Dask arrays, one task per block, outputs written tile by tile; "
                             "finished blocks in DIR/classify-tiles are reused (needs dask + distributed; "
                             "docs/scaleout.md)")
    parser.add_argument("--scheduler", default=None, metavar="ADDRESS",
                        help="with --tiles: the Dask scheduler to use, e.g. tcp://10.0.0.5:8786 (checked to "
                             "be one within 5 s)")
    parser.add_argument("--local-workers", type=int, default=None, metavar="K",
                        help="with --tiles: start a local cluster of K worker processes, 1..256 (default 2)")


def _codes(text):
    if text is None:
        return None
    out = []
    for k, tok in enumerate(str(text).split(",")):
        try:
            out.append(int(tok.strip()))
        except ValueError:
            raise SSMCInputError(f"value {k} ({tok!r}) is not an integer SSMC code", field="--codes") from None
    return out


def _given_inputs(image, meta, library, truth) -> list:
    """[(label, path)] of the inputs named on the command line (before anything is read): IMAGE,
    --meta (default: render.json beside an EXR), --truth (a class map), each --library."""
    img = Path(image)
    ins = [("IMAGE", img)]
    if not str(image).lower().endswith(".json"):
        ins.append(("--meta", Path(meta) if meta is not None else img.with_name("render.json")))
    if truth is not None and truth != "render":
        ins.append(("--truth", Path(truth)))
    ins += [("--library", Path(p)) for p in library]
    return ins


def _read_inputs(img) -> list:
    """[(label, path)] of the files the loaded image was read from besides IMAGE: its render.json
    and the render's DEM / class map / SRF table (core.files.outputs.scene_inputs), or the generic
    layout's DEM and band GeoTIFFs."""
    from ..core.files.outputs import scene_inputs
    ins = [] if img.meta_file is None else [("--meta", Path(img.meta_file))]
    m = img.meta or {}
    if "dem" in m:                                # the generic layout
        ins.append(("LAYOUT dem", Path(m["dem"])))
        ins += [(f"LAYOUT bands[{k}].file", Path(f)) for k, f in enumerate(m.get("band_files", []))]
    else:
        resolved = (m.get("scene") or {}).get("resolved")
        if isinstance(resolved, dict):
            ins += [(f"render.json {label}", p) for label, p in scene_inputs(resolved)]
    return ins


def _scene_dem(img):
    """The render's DEM (core.terrain.dem.DEM) from render.json's resolved scene, checked against the
    sha256 and georeference render.json recorded (core.classification.classify_inputs.render_dem; a changed DEM
    raises SSMCInputError), or the generic layout's DEM. Returns (dem or None, why no maps, note)."""
    from ..core.classification import classify_inputs as V
    if "dem" in img.meta:                      # the generic layout: its own DEM, just read
        from ..core.terrain.dem import read_dem
        dem, why, note = read_dem(img.meta["dem"]), None, None
    else:
        dem, why, note = V.render_dem(img.meta, file=img.meta_file or img.source)
    if dem is not None and (dem.geographic or np.asarray(dem.x_m).shape[0] != 1):
        return None, "geographic DEM: the map rasters are written for projected DEMs only", note
    return dem, why, note


def _grid(dem):
    x = np.asarray(dem.x_m, float)[0]
    y = np.asarray(dem.y_m, float)[:, 0]
    return float(x[0]), float(y[0]), abs(float(dem.pixel_size_m[0])), abs(float(dem.pixel_size_m[1]))


def _truth(img, spec, dem):
    from ..core.classification import classify as C
    if spec is None:
        return None
    if spec == "render":
        if img.truth is None:
            raise SSMCInputError("the image has no id.ssmc_code layer", file=img.source, field="--truth")
        return img.truth
    if dem is None or img.position is None:
        raise SSMCInputError("a truth class map needs the render's DEM and the position.X/Y layers",
                             file=spec, field="--truth")
    from ..core.terrain.dem import classmap_notes, read_classmap
    cm = read_classmap(spec, dem, known_codes=None)
    for line in classmap_notes(cm):            # another CRS: resampled through PROJ, said so
        print(f"ssmc classify: --truth {line}", file=sys.stderr)
    x0, y0, dx, dy = _grid(dem)
    p = img.position.reshape(-1, 2)
    col = np.rint((p[:, 0] - x0) / dx)
    row = np.rint((y0 - p[:, 1]) / dy)
    ny, nx = cm.codes.shape
    ok = img.valid.reshape(-1) & np.isfinite(col) & np.isfinite(row) & (col >= 0) & (col < nx) & (row >= 0) & (row < ny)
    out = np.full(p.shape[0], C.NODATA, np.int64)
    r, c = row[ok].astype(np.int64), col[ok].astype(np.int64)
    out[ok] = np.where(cm.valid[r, c], cm.codes[r, c], C.NODATA)
    return out.reshape(img.shape)


def _progress(stream):
    from .progress import throttled
    return throttled(stream, "classify", percent=True)


SAM_METHOD = ("spectral angle mapper: smallest angle between (y - L_path) / T and each candidate's ground radiance "
              "on flat ground, nadir view, the image's sun (core.classification.classify.classify_sam)")


def _result_block(res, cands, img, truth):
    from ..core.classification import classify as C
    labels, counts = np.unique(res.label[res.label != C.NODATA], return_counts=True)
    if res.method == "sam":
        block = {"method": SAM_METHOD,
                 "label_pixels": {str(int(a)): int(b) for a, b in zip(labels, counts)},
                 "margin_median_deg": _nanmedian(res.margin),
                 "reference_angle_deg": {"codes": list(res.codes),
                                         "angle": [[round(float(v), 4) for v in row] for row in res.distances]}}
    else:
        block = {**_groups_block(res.groups, res.distances, res.codes, cands),
                 "label_pixels": {str(int(a)): int(b) for a, b in zip(labels, counts)},
                 "confidence_mean": _nanmean(res.confidence), "margin_median": _nanmedian(res.margin),
                 **_mixture_block(res.priors, cands, None if res.mixed is None else _nanmean(res.mixed))}
    if truth is not None:
        block["accuracy"] = C.accuracy_report(img, res, truth)
        if res.method != "sam":
            block["reliability"] = C.reliability(res, truth)
    return block


def _mixture_block(priors, cands, mixed_mean):
    """summary.json: the priors the classifier estimated from the image and the mean P(mixed)."""
    if priors is None:
        return {"priors": None, "mixed_mean": None}
    return {"priors": {"source": priors["source"], "iterations": priors["iterations"],
                       "converged": priors["converged"], "mixture": priors["mixture"],
                       "pure": {str(c): float(v) for c, v in zip(cands.codes, priors["pure"])}},
            "mixed_mean": mixed_mean}


def _groups_block(groups, distances, codes, cands):
    """summary.json: the confusable groups and the pairwise median distances (noise sigmas)."""
    from ..core.classification import classify as C
    return {"groups": [{"label": C.GROUP_LABEL_BASE + k, "codes": g,
                        "names": [cands.names.get(c, "") for c in g]} for k, g in enumerate(groups)],
            "distance_sigma": {"codes": list(codes), "median_mahalanobis": [[None if not math.isfinite(v) else
                                                                             round(float(v), 4) for v in row]
                                                                            for row in distances]}}


def _nanmean(a):
    a = np.asarray(a, float)
    return float(np.nanmean(a)) if np.isfinite(a).any() else None


def _nanmedian(a):
    a = np.asarray(a, float)
    return float(np.nanmedian(a)) if np.isfinite(a).any() else None


def _load(image, meta, library, codes, snr):
    """(Image, Candidates, skipped) of the command's inputs; bad input raises SSMCInputError."""
    from ..core.classification import classify as C
    from ..core.classification.classify_read import read_generic, read_render
    from ..core.materials.library import load_library
    from ..core.classification import classify_inputs as V
    V.check_snr(snr)                           # SNR_RANGE, before anything is read
    if str(image).lower().endswith(".json"):
        img = read_generic(image)              # the generic layout (docs/classify.md)
    else:
        img = read_render(image, meta)
    V.check_snr(snr, img.direct)               # k = SNR^2 / (J/pi) finite > 0 in every band
    lib = load_library(list(library) or None)
    if str(image).lower().endswith(".json") and codes is None:
        # imagery from elsewhere: the synthetic test entries are never default candidates (issue #28
        # item 4; core.classification.goodness.imagery_candidates); --codes names them where wanted
        from ..core.classification.goodness import imagery_candidates
        cands, skipped, _excluded = imagery_candidates(lib, img.bands)
    else:
        cands, skipped = C.candidates_from_library(lib, img.bands, _codes(codes))
    if snr is None and img.noise is None:
        raise SSMCInputError("the image has no noise model (rendered without [sensor.noise]): give --snr",
                             file=img.source, field="--snr")
    C.check_radiance(img, snr)                 # a valid pixel; no radiance negative beyond the noise
    return img, cands, skipped


def classify_file(image, out, *, meta=None, library=(), codes=None, snr=None, truth=None, retrieve_w=False,
                  stream=None) -> dict:
    """The command (module doc). Returns {kind: Path}."""
    from ..core.classification import classify as C
    from ..core.files.atomic import output_run
    from ..core.files.outputs import jsonable as _jsonable  # NaN / Inf -> None (an empty subset's accuracy)
    from ..core.files.outputs import check_names_spare_inputs   # no output is an input: exit 2
    from .cmd_render import check_out_dir
    stream = stream if stream is not None else sys.stderr
    t0 = time.perf_counter()
    out = check_out_dir(out)                     # before any work (below a file: exit 2 at once)
    names = [*FILES.values(), _stac_name(FILES["summary"])]
    check_names_spare_inputs(out, names, _given_inputs(image, meta, library, truth))
    img, cands, skipped = _load(image, meta, library, codes, snr)
    check_names_spare_inputs(out, names, _read_inputs(img), ours=True)    # before the classification
    dem, no_map, dem_note = _scene_dem(img)
    if dem_note and dem_note.startswith("warning"):
        print(f"ssmc classify: {dem_note}", file=stream, flush=True)
    if img.position is None and no_map is None:
        no_map = "the image has no position.X/Y layers"
    map_geo = _map_geo(dem) if no_map is None else None     # the maps' CRS: checked before the work
    tr = _truth(img, truth, dem)
    ny, nx = img.shape
    print(f"ssmc classify: {nx} x {ny} px, {len(img.bands)} bands, {len(cands.codes)} candidates "
          f"{cands.codes}, {int(img.valid.sum()):,} valid px", file=stream, flush=True)
    prog = _progress(stream)
    t1 = time.perf_counter()
    res = C.classify(img, cands, snr=snr, method="hapke", progress=prog)
    t_h = time.perf_counter() - t1
    t1 = time.perf_counter()
    base = C.classify(img, cands, snr=snr, method="lambert", progress=prog)
    t_l = time.perf_counter() - t1
    t1 = time.perf_counter()
    sam = C.classify_sam(img, cands)
    t_s = time.perf_counter() - t1
    wret = None
    if retrieve_w:
        t1 = time.perf_counter()
        wret = C.retrieve_w(img, cands, res, snr=snr, progress=prog)
        t_w = time.perf_counter() - t1
    nvalid = int(img.valid.sum())
    summary = {
        **_summary_head(image, img, cands, skipped, snr),
        "hapke": _result_block(res, cands, img, tr), "lambert": _result_block(base, cands, img, tr),
        "sam": _result_block(sam, cands, img, tr),
        "seconds": {"hapke": round(t_h, 3), "lambert": round(t_l, 3), "sam": round(t_s, 3)},
        "pixels_per_second": {"hapke": nvalid / t_h if t_h > 0 else None,
                              "lambert": nvalid / t_l if t_l > 0 else None,
                              "sam": nvalid / t_s if t_s > 0 else None},
        "w_retrieval": None if wret is None else _w_block(wret, res, cands, img, t_w),
        "maps": None if no_map else "class_map.tif, confidence_map.tif, class_map_lambert.tif on the DEM grid",
        "maps_skipped": no_map,
        "dem_check": dem_note,
    }
    names = [FILES["exr"]]
    with output_run(out, what="classify") as run:
        st = run.staging
        _write_exr(st / FILES["exr"], res, base, summary, wret, list(img.bands.names), sam=sam)
        if no_map is None:
            names += _write_maps(st, dem, img, res, base, map_geo)
        stac_name = _write_stac(st, names, FILES["summary"], img, None if no_map else dem)
        summary["files"] = names + [stac_name, FILES["summary"]]
        (st / FILES["summary"]).write_text(json.dumps(_jsonable(summary), indent=2, sort_keys=True, allow_nan=False,
                                                      default=_json_default) + "\n", encoding="utf-8")
        published = run.publish(names + [stac_name, FILES["summary"]])
    for m in ("hapke", "lambert", "sam"):
        acc = summary[m].get("accuracy")
        extra = ""
        if acc:
            extra = ", ".join(f"{k} {v['overall_accuracy']:.3f} (strict {v['strict_accuracy']:.3f}, {v['pixels']} px)"
                              for k, v in acc.items() if v["pixels"])
        print(f"ssmc classify: {m}: groups {({'hapke': res, 'lambert': base, 'sam': sam})[m].groups}"
              + (f", accuracy {extra}" if extra else ""), file=stream, flush=True)
    print(f"ssmc classify: wrote {', '.join(str(p) for p in published.values())} in "
          f"{time.perf_counter() - t0:.1f} s", file=stream, flush=True)
    return published


def _write_stac(stage, names, summary_name, img, dem) -> str:
    """The STAC Item (core.files.stac) of classify's output set into `stage`; returns its file name.
    dem: the DEM whose grid the map GeoTIFFs are on (geometry, proj: fields), or None (maps on the
    image's pixel grid or none: geometry null). datetime: the render's sun time."""
    from ..core.files import stac
    from ..core.files.cog import dem_georef
    georef = dem_georef(dem) if dem is not None else None
    titles = {"classes.exr": "per-pixel classes, confidence, margin (OpenEXR)"}
    assets = {}
    for n in names:
        key = Path(n).stem
        assets[key] = {"href": n, "roles": ["data"], "title": titles.get(n, key.replace("_", " ")),
                       "georef": n.endswith(".tif") and georef is not None, "bands": False}
    assets["summary"] = {"href": summary_name, "roles": ["metadata"], "title": "summary.json"}
    meta = img.meta or {}
    sc = meta.get("scene") or {}
    sun = ((sc.get("resolved") or {}).get("sun") or {})
    from .. import __version__
    doc = stac.item(item_id=f"classify-{str(sc.get('hash', 'image'))[:12]}", assets=assets, georef=georef,
                    bands=None, datetime_utc=stac.rfc3339(sun.get("time_utc")),
                    created_utc=time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()), scene=sc or None,
                    version=__version__, fmt="ssmc-classify/1",
                    properties={"ssmc:bands": [b.get("name") for b in meta.get("bands", [])]})
    name = stac.item_name(summary_name)
    (stage / name).write_text(json.dumps(doc, indent=2, allow_nan=False) + "\n", encoding="utf-8")
    return name


def _stac_name(summary_name) -> str:
    from ..core.files import stac
    return stac.item_name(summary_name)


def _summary_head(image, img, cands, skipped, snr):
    """summary.json: what the untiled and the tiled run (classify_tiled_file) say alike."""
    from ..core.classification import classify as C
    ny, nx = img.shape
    return {
        "format": "ssmc-classify/1", "image": str(image), "meta": img.meta.get("scene", {}).get("hash"),
        "shape_px": [nx, ny], "valid_px": int(img.valid.sum()), "bands": list(img.bands.names),
        "candidates": [{"code": c, "name": cands.names.get(c, "")} for c in cands.codes],
        "skipped": [{"code": c, "why": w} for c, w in skipped],
        "noise": ({"source": "--snr", "snr": snr, "reference": "J / pi per band", "model": "shot noise"}
                  if snr is not None else {"source": "render.json", **img.noise}),
        "likelihood": "NLL = 1/2 sum_b [(y - m)^2 / v(m) + ln v(m)] (Gaussian, core.sensing.noise variance)",
        "confusable_sigma": C.CONFUSABLE_D, "group_label_base": C.GROUP_LABEL_BASE, "nodata": C.NODATA,
        "subsets": {"flat_nadir": f"normal within {C.FLAT_DEG} deg of vertical and emission < {C.NADIR_DEG} deg",
                    "sloped_or_oblique": "every other valid pixel",
                    **{name: f"terrain slope (angle of the normal from vertical) in [{lo:g}, {hi:g}"
                                 + ("] deg" if last else ") deg") for name, lo, hi, last in C.slope_classes()}},
        "mixtures": {"prior": "estimated from the image by EM (core.classification.classify.estimate_priors), starting from "
                              f"{C.MIXTURE_PRIOR}", "model": "two-class linear mixtures, area fraction uniform in [0, 1], "
                              "a mixture's posterior counted for its majority class"},
        "accuracy_kinds": {"overall_accuracy": "group-lenient: a truth code in a confusable group is right when the "
                                               "pixel gets the group's label",
                           "strict_accuracy": "the label must be the truth code itself",
                           "best_code_accuracy": "the most likely pure code (a guess inside a group) is the truth code"},
    }


def _json_default(o):
    if isinstance(o, (np.integer,)):
        return int(o)
    if isinstance(o, (np.floating,)):
        v = float(o)
        return v if math.isfinite(v) else None
    if isinstance(o, np.ndarray):
        return o.tolist()
    raise TypeError(type(o).__name__)


def _w_block(wret, res, cands, img, seconds):
    """summary.json: per best code, the median retrieved w and sigma per band, the library's w."""
    w, sig = wret
    out = {"method": "core.classification.classify.retrieve_w: grid uniform in gamma = sqrt(1 - w), linear in gamma; "
                     "sigma = sqrt(var(y)) / |dm/dw|", "seconds": round(seconds, 3), "bands": list(img.bands.names),
           "by_code": {}}
    for c in cands.codes:
        sel = res.best_code == c
        if not sel.any():
            continue
        out["by_code"][str(c)] = {"pixels": int(sel.sum()), "library_w": [float(x) for x in cands.params[c].w],
                                  "median_w": [_nanmedian(w[..., b][sel]) for b in range(w.shape[-1])],
                                  "median_sigma": [_nanmedian(sig[..., b][sel]) for b in range(w.shape[-1])],
                                  "retrieved_fraction": float(np.isfinite(w[sel]).mean())}
    return out


def _write_exr(path, res, base, summary, wret=None, band_names=(), sam=None):
    import OpenEXR
    ch = {}
    if wret is not None:
        for b, name in enumerate(band_names):
            ch[f"w.{name}"] = np.ascontiguousarray(wret[0][..., b], np.float32)
            ch[f"w_sigma.{name}"] = np.ascontiguousarray(wret[1][..., b], np.float32)
    for tag, r in (("hapke", res), ("lambert", base)):
        lab = np.where(r.label >= 0, r.label, np.nan).astype(np.float32)
        ch[f"class.{tag}"] = lab
        ch[f"confidence.{tag}"] = np.ascontiguousarray(r.confidence, np.float32)
        ch[f"margin.{tag}"] = np.ascontiguousarray(r.margin, np.float32)
        ch[f"best_code.{tag}"] = np.where(r.best_code >= 0, r.best_code, np.nan).astype(np.float32)
        if r.mixed is not None:
            ch[f"mixed.{tag}"] = np.ascontiguousarray(r.mixed, np.float32)
    if sam is not None:
        ch["class.sam"] = np.where(sam.label >= 0, sam.label, np.nan).astype(np.float32)
        ch["margin.sam"] = np.ascontiguousarray(sam.margin, np.float32)
    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage,
              "ssmc_classify": json.dumps({"format": summary["format"], "image": summary["image"],
                                           "groups": summary["hapke"]["groups"]}, sort_keys=True)}
    OpenEXR.File(header, ch).write(str(path))


def _map_geo(dem) -> dict:
    """write_geotiff's georeference of the DEM-grid maps: the DEM's grid, its CRS by EPSG code
    (core.files.cog.geotiff_epsg: a stated CRS with no EPSG code is refused, exit 2 naming the DEM;
    called before the classification). Was: only a CRS named "EPSG:n" got into the maps' GeoKeys (a
    WKT with an EPSG code, e.g. from a .prj, or a CRS without one gave maps with no CRS at all)."""
    from ..core.files.cog import geotiff_epsg
    g = dem.georef
    x0, y0, _dx, _dy = _grid(dem)
    psx, psy = (abs(float(v)) for v in g.get("pixel_size_src", dem.pixel_size_m))
    cx, cy = g.get("first_centre_src", (x0 + dem.origin[0], y0 + dem.origin[1]))
    epsg = geotiff_epsg(g, file=dem.source)
    return dict(x_ul=float(cx) - psx / 2, y_ul=float(cy) + psy / 2, sx=psx, sy=psy, epsg=epsg,
                geographic=bool(dem.geographic), compression="zlib")


#: the DEM-grid maps: (description, unit) of their one band (GDAL_METADATA, what GDAL and QGIS show)
MAP_BANDS = {"class_map": ("class map: SSMC code of the most probable label (group label >= group_label_base), "
                           "hapke; -1 nodata", "code"),
             "confidence_map": ("confidence: posterior probability of the label (equal priors), hapke; NaN nodata",
                                "1"),
             "class_map_lambert": ("class map: SSMC code, flat-ground Lambertian baseline; -1 nodata", "code")}


def _write_maps(stage, dem, img, res, base, geo=None):
    from ..core.classification import classify as C
    from ..core.files.cog import gdal_metadata
    from ..core.terrain.rasters import write_geotiff
    x0, y0, dx, dy = _grid(dem)
    shape = dem.shape
    geo = _map_geo(dem) if geo is None else geo

    def meta(kind):
        desc, unit = MAP_BANDS[kind]
        return gdal_metadata([{"description": desc}], unit, {"QUANTITY": desc.split(":")[0],
                                                            "SSMC_GRID": "the DEM's grid"})
    lab, _hit = C.to_map(res.label.astype(np.int32), img.position, img.valid, shape, x0, y0, dx, dy,
                         priority=res.confidence, fill=np.int32(C.NODATA))
    conf, _ = C.to_map(res.confidence.astype(np.float32), img.position, img.valid, shape, x0, y0, dx, dy,
                       priority=res.confidence, fill=np.float32(np.nan))
    lab_l, _ = C.to_map(base.label.astype(np.int32), img.position, img.valid, shape, x0, y0, dx, dy,
                        priority=base.confidence, fill=np.int32(C.NODATA))
    write_geotiff(stage / FILES["class_map"], lab, nodata=C.NODATA, gdal_metadata=meta("class_map"), **geo)
    write_geotiff(stage / FILES["confidence_map"], conf, nodata="nan", gdal_metadata=meta("confidence_map"), **geo)
    write_geotiff(stage / FILES["class_map_lambert"], lab_l, nodata=C.NODATA, gdal_metadata=meta("class_map_lambert"),
                  **geo)
    return [FILES["class_map"], FILES["confidence_map"], FILES["class_map_lambert"]]


TILED_FILES = {"exr": "classes.exr", "class": "class_image.tif", "confidence": "confidence_image.tif",
               "class_lambert": "class_image_lambert.tif", "summary": "summary.json"}


def classify_tiled_file(image, out, tiles, *, scheduler=None, local_workers=None, meta=None, library=(),
                        codes=None, snr=None, stream=None, max_pixels=None) -> dict:
    """`classify --tiles` (core.scale.scaleclassify, docs/scaleout.md): the classifier over the image as
    chunked Dask arrays, one task per block; each finished block saved in DIR/classify-tiles (re-runs
    skip it); class / confidence written tile by tile as TIFFs on the image's pixel grid, classes.exr
    where the image fits `max_pixels` (core.files.outputs.RENDER_BUDGET's), summary.json last, published
    as one set. Bad input (a grid that does not divide, an unreachable scheduler, ...) raises
    SSMCInputError before anything is written. Returns {name: Path}."""
    from ..core.classification import classify as C
    from ..core.scale import scaleclassify as SC
    from ..core.files.atomic import cleanup_stale_temps, output_run
    from ..core.files.outputs import RENDER_BUDGET
    from ..core.files.outputs import jsonable as _jsonable
    from ..core.scale.scaleout import ProgressLog, check_cluster_options, dask_run, require_distributed
    from ..core.files.outputs import check_names_spare_inputs
    from .cmd_render import check_out_dir
    stream = stream if stream is not None else sys.stderr
    t0 = time.perf_counter()
    require_distributed()
    check_cluster_options(scheduler, local_workers)
    out = check_out_dir(out)                     # before any work
    names = [*TILED_FILES.values(), _stac_name(TILED_FILES["summary"])]
    check_names_spare_inputs(out, names, _given_inputs(image, meta, library, None))
    img, cands, skipped = _load(image, meta, library, codes, snr)
    check_names_spare_inputs(out, names, _read_inputs(img), ours=True)
    ny, nx = img.shape
    grid, rows, cols = SC.plan_blocks(img.shape, tiles)
    print(f"ssmc classify: {nx} x {ny} px, {len(img.bands)} bands, {len(cands.codes)} candidates "
          f"{cands.codes}, {int(img.valid.sum()):,} valid px; {grid[0]}x{grid[1]} blocks of "
          f"{cols[0]} x {rows[0]} px", file=stream, flush=True)
    shared = SC.decide(img, cands, snr)          # groups + sky tables of the whole image
    packed = SC.pack(img)
    keys = SC.block_keys(packed, rows, cols, img, cands, snr, shared)
    with dask_run(scheduler, local_workers, label="ssmc classify", t0=t0, stream=stream) as (client, written):
        with output_run(out, what="classify") as run:
            tiles_dir = out / SC.TILES_DIR
            tiles_dir.mkdir(exist_ok=True)
            cleanup_stale_temps(tiles_dir)
            todo = [(i, j) for i in range(len(rows)) for j in range(len(cols))
                    if not SC.block_done(tiles_dir, keys[i][j], (rows[i], cols[j]))]
            total = len(rows) * len(cols)
            # this run's own progress file, DIR/classify-tiles/progress/run-NNNN-<UTC>-<pid>.json (the
            # render's helper: an earlier run's file, classify's or a tiled render's, is never written)
            log = ProgressLog(tiles_dir)
            prog = {"run": log.name, "earlier_runs": log.earlier, "total": total, "done": total - len(todo),
                    "skipped": total - len(todo), "status": "running", "dashboard": client.dashboard_link,
                    "eta_s": None if todo else 0.0}
            log.write(prog)
            print(f"ssmc classify: {prog['skipped']} of {total} blocks done already; {len(todo)} to classify",
                  file=stream, flush=True)
            t1 = time.perf_counter()
            try:
                done = SC.compute_blocks(client, img, cands, snr, shared, rows, cols, todo, packed=packed)
                for n, ((i, j), arr) in enumerate(done, 1):
                    SC.save_block(tiles_dir, keys[i][j], arr)
                    prog["done"] += 1
                    prog["eta_s"] = round((time.perf_counter() - t1) / n * (len(todo) - n), 1)
                    log.write(prog)
                    print(f"ssmc classify: {prog['done']}/{total} blocks done, ETA {prog['eta_s']:.0f} s",
                          file=stream, flush=True)
            except BaseException as exc:
                log.write(dict(prog, status="failed", error=f"{type(exc).__name__}: {exc}"[:500]))
                raise
            t_cls = time.perf_counter() - t1
            prog["status"] = "done"
            log.write(prog)
            nvalid = int(img.valid.sum())
            summary = {**_summary_head(image, img, cands, skipped, snr),
                       "tiled": {"grid": list(grid), "block_px": [cols[0], rows[0]], "engine": "dask.array map_blocks",
                                 "blocks": [[k for k in r] for r in keys], "progress": prog,
                                 "workers": len(client.scheduler_info().get("workers", {}))},
                       "seconds": {"hapke+lambert": round(t_cls, 3)},
                       "pixels_per_second": {"hapke+lambert": (nvalid / t_cls if t_cls > 0 and todo else None)},
                       "w_retrieval": None, "maps": None,
                       "maps_skipped": "a tiled run writes the image-grid rasters (class_image*.tif); "
                                       "the DEM-grid maps are the untiled run's"}
            st = run.staging
            desc = {"class": "label (SSMC code, group label >= group_label_base, nodata -1), hapke",
                    "confidence": "posterior probability of the label (equal priors), hapke",
                    "class_lambert": "label, flat-ground Lambertian baseline"}
            units = {"class": "code", "confidence": "1", "class_lambert": "code"}
            for name, ch, dt, nd in (("class", "label.hapke", np.int32, C.NODATA),
                                     ("confidence", "confidence.hapke", np.float32, "nan"),
                                     ("class_lambert", "label.lambert", np.int32, C.NODATA)):
                SC.write_channel_streamed(st / TILED_FILES[name], img.shape, tiles_dir, keys, rows, cols, ch,
                                       dtype=dt, nodata=nd, description=json.dumps(
                                           {"quantity": desc[name], "grid": "the image's pixels (row 0 = top)"}),
                                       band=(desc[name], units[name]))
            names = [TILED_FILES["class"], TILED_FILES["confidence"], TILED_FILES["class_lambert"]]
            if ny * nx <= (max_pixels or RENDER_BUDGET["pixels"]):
                res = {m: _tiled_result(SC, tiles_dir, keys, rows, cols, img.shape, m, shared, cands)
                       for m in ("hapke", "lambert", "sam")}
                for m in ("hapke", "lambert", "sam"):
                    summary[m] = _result_block(res[m], cands, img, None)
                _write_exr(st / TILED_FILES["exr"], res["hapke"], res["lambert"], summary, sam=res["sam"])
                names.insert(0, TILED_FILES["exr"])
            else:
                for m in ("hapke", "lambert", "sam"):
                    summary[m] = _tiled_block_streamed(SC, tiles_dir, keys, rows, cols, m, shared, cands)
                summary["tiled"]["exr"] = (f"{nx} x {ny} px is over the {max_pixels or RENDER_BUDGET['pixels']:,} px "
                                           "an in-memory output may hold: TIFFs only")
            stac_name = _write_stac(st, names, TILED_FILES["summary"], img, None)
            summary["files"] = names + [stac_name, TILED_FILES["summary"]]
            (st / TILED_FILES["summary"]).write_text(json.dumps(_jsonable(summary), indent=2, sort_keys=True,
                                                                allow_nan=False, default=_json_default) + "\n",
                                                     encoding="utf-8")
            published = run.publish(names + [stac_name, TILED_FILES["summary"]])
        written.update(published)
    return published


def _tiled_result(SC, tiles_dir, keys, rows, cols, shape, method, shared, cands):
    """core.classification.classify.Result of one method assembled from the block files (an image that fits)."""
    from ..core.classification import classify as C
    H, W = shape

    def ch(name, dtype, fill):
        return SC.load_channel(tiles_dir, keys, rows, cols, f"{name}.{method}", 0, H, 0, W, dtype, fill)
    if method == "sam":
        lab = ch("label", np.int64, C.NODATA)
        return C.Result(method="sam", label=lab, confidence=np.full(shape, np.nan, np.float32),
                        margin=ch("margin", np.float32, np.nan), best_code=lab.copy(), groups=[],
                        distances=C.sam_angles(shared["sam_reference"]), codes=list(cands.codes))
    groups, dist = shared["groups"][method]
    return C.Result(method=method, label=ch("label", np.int64, C.NODATA), confidence=ch("confidence", np.float32, np.nan),
                    margin=ch("margin", np.float32, np.nan), best_code=ch("best_code", np.int64, C.NODATA),
                    groups=groups, distances=dist, codes=list(cands.codes), mixed=ch("mixed", np.float32, np.nan),
                    priors=shared["priors"][method])


def _tiled_block_streamed(SC, tiles_dir, keys, rows, cols, method, shared, cands):
    """summary.json's block of one method from the block files one block at a time (an image over
    the in-memory limit): label counts, the mean confidence and mean P(mixed) exact, no margin
    median."""
    from ..core.classification import classify as C
    counts, csum, cn, msum, mn = {}, 0.0, 0, 0.0, 0
    r0 = 0
    for i, h in enumerate(rows):
        c0 = 0
        for j, w in enumerate(cols):
            lab = SC.load_channel(tiles_dir, keys, rows, cols, f"label.{method}", r0, r0 + h, c0, c0 + w,
                                  np.int64, C.NODATA)
            a, b = np.unique(lab[lab != C.NODATA], return_counts=True)
            for v, k in zip(a.tolist(), b.tolist()):
                counts[str(v)] = counts.get(str(v), 0) + k
            if method != "sam":
                conf = SC.load_channel(tiles_dir, keys, rows, cols, f"confidence.{method}", r0, r0 + h, c0, c0 + w,
                                       np.float64, np.nan)
                mix = SC.load_channel(tiles_dir, keys, rows, cols, f"mixed.{method}", r0, r0 + h, c0, c0 + w,
                                      np.float64, np.nan)
                ok = np.isfinite(conf)
                csum += float(conf[ok].sum())
                cn += int(ok.sum())
                ok = np.isfinite(mix)
                msum += float(mix[ok].sum())
                mn += int(ok.sum())
            c0 += w
        r0 += h
    counts = dict(sorted(counts.items(), key=lambda kv: int(kv[0])))
    if method == "sam":
        return {"method": SAM_METHOD, "label_pixels": counts, "margin_median_deg": None,
                "reference_angle_deg": {"codes": list(cands.codes),
                                        "angle": [[round(float(v), 4) for v in row]
                                                  for row in C.sam_angles(shared["sam_reference"])]}}
    groups, dist = shared["groups"][method]
    return {**_groups_block(groups, dist, cands.codes, cands), "label_pixels": counts,
            "confidence_mean": csum / cn if cn else None, "margin_median": None,
            **_mixture_block(shared["priors"][method], cands, msum / mn if mn else None)}


def run(args) -> int:
    if args.tiles is not None:
        if args.truth is not None or args.retrieve_w:
            raise SSMCInputError("a tiled classification writes the classes only (no --truth, --retrieve-w)",
                                 field="--truth" if args.truth is not None else "--retrieve-w")
        classify_tiled_file(args.image, args.out, args.tiles, scheduler=args.scheduler,
                            local_workers=args.local_workers, meta=args.meta, library=args.library,
                            codes=args.codes, snr=args.snr)
        return 0
    if args.scheduler is not None or args.local_workers is not None:
        raise SSMCInputError("needs --tiles", field="--scheduler" if args.scheduler else "--local-workers")
    classify_file(args.image, args.out, meta=args.meta, library=args.library, codes=args.codes, snr=args.snr,
                  truth=args.truth, retrieve_w=args.retrieve_w)
    return 0
