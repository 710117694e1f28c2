"""`imagery PRODUCT --dem DEM --out DIR`: a sensor product and its DEM in, intrinsic maps out
(issue #28 items 4-6; docs/imagery.md).

PRODUCT is a Landsat Level-1 product folder (band GeoTIFFs + MTL; core.sensing.imagery.read_landsat_l1:
calibration, sun, date, band responses, atmosphere; the sun at the DEM's centre, --sun product for
the MTL's; the DEM co-registered to the image, --no-coregister to keep it as georeferenced), or a
surface-reflectance stack: a multi-band GeoTIFF of reflectance factors with band names
(core.sensing.imagery.read_reflectance_stack; sensor, sun, time and per-band scale / offset from
--metadata: a Landsat Collection 2 Level-2 MTL, or Sentinel-2 L2A MTD_MSIL2A.xml + MTD_TL.xml,
core.sensing.imagery.read_sr_metadata; or given with --sensor, --sun-angles, --date, --scale,
--offset, --band-names, which override the metadata). --atmosphere: a JSON object of
core.sensing.atmosphere's configuration (per-band values override the model). Steps:
1. training classes: --training (GeoJSON polygons, or a class raster on the DEM grid) or, without
   it, the default strata of stated NDVI thresholds (core.fit.imagefit.STRATA);
2. per class, w per band and the shape parameters fitted jointly over its sunlit pixels
   (core.fit.imagefit.fit_class: the multi-geometry fit of core.fit.fitting over the slopes' geometries),
   alternated with the path radiance's refinement by the terrain (core.fit.imagefit.
   learn_with_path_radiance; --no-refine-path-radiance keeps the dark-object values); each class
   written as a library entry with its provenance (sensor, date, area, pixels);
3. every valid pixel classified with those entries (and with --with-library the bundled natural
   entries; the synthetic test entries never), its chi-square and the "unexplained" label at
   --p-value (core.classification.goodness);
4. per pixel w for its class (core.classification.classify.retrieve_w), the terrain-normalised reflectance at the
   reference geometry, and the C-correction, Minnaert and SCS+C side by side (core.sensing.topocorr).
Outputs, GeoTIFFs on the DEM grid published atomically into DIR (core.files.atomic.output_run; the
summary last): class_map.tif (int32: learned codes, -2 unexplained, -1 nodata), confidence.tif,
chi2.tif, and per band b: w_<b>.tif, tnr_<b>.tif, c_correction_<b>.tif, minnaert_<b>.tif,
scs_c_<b>.tif (float32, NaN nodata); entry_<code>.toml per learned class; summary.json (every
input value, the atmosphere and path radiance, the fits with uncertainties and diagnostics, the
chi-square summary, the statistics of every correction on the sunlit vegetated pixels). Bad input
exits 2 naming the file and field before anything is written.
"""
from __future__ import annotations

import json
import math
import sys
import time
from pathlib import Path

import numpy as np

from ..errors import SSMCInputError

METHOD_FILES = ("tnr", "c_correction", "minnaert", "scs_c")
#: the evaluation pixels of the summary: sunlit (core.sensing.topocorr.sunlit_mask) with NDVI above this
VEGETATED_NDVI = 0.5


#: the options that only a surface-reflectance stack takes
STACK_OPTIONS = ("metadata", "sensor", "sun_angles", "date", "scale", "offset", "band_names")


def add_arguments(parser) -> None:
    parser.add_argument("product", help="Landsat Level-1 product folder (band GeoTIFFs + *_MTL.txt), or a "
                                        "surface-reflectance GeoTIFF stack (band names in the file or --band-names)")
    parser.add_argument("--dem", required=True, help="the DEM (GeoTIFF, .asc, .npz, .png; core.terrain.dem.read_dem)")
    parser.add_argument("--out", required=True, help="output directory (created; our earlier outputs replaced)")
    parser.add_argument("--training", default=None, metavar="PATH",
                        help="training areas: GeoJSON polygons (property 'class'; any CRS PROJ reads, default "
                             "WGS 84) or a class raster (positive integers, 0 = unlabelled) on the DEM grid; "
                             "default: the NDVI strata of core.fit.imagefit.STRATA")
    parser.add_argument("--class-property", default=None, help="GeoJSON property naming the class "
                                                               "(default: class, name or label)")
    parser.add_argument("--p-value", type=float, default=None,
                        help="chi-square p-value below which a pixel is 'unexplained' (default 0.001)")
    parser.add_argument("--with-library", action="store_true",
                        help="also offer the library's entries as candidates (never the synthetic test entries)")
    parser.add_argument("--library", action="append", default=[], metavar="PATH",
                        help="extra library directory/file over the bundled one (with --with-library)")
    parser.add_argument("--no-refine-path-radiance", action="store_true",
                        help="keep the dark-object path radiance (no refinement by the terrain)")
    parser.add_argument("--no-coregister", action="store_true",
                        help="keep the DEM where its georeference puts it (default: its sub-pixel offset against "
                             "the image is estimated and removed, core.sensing.imagery.estimate_dem_shift)")
    parser.add_argument("--sun", choices=("dem_centre", "product"), default="dem_centre",
                        help="the sun's position (Level-1 folders): at the DEM's centre and the scene time (core.physics.solar; default) "
                             "or the MTL's SUN_AZIMUTH / SUN_ELEVATION (the whole scene's centre)")
    parser.add_argument("--reference-incidence", type=float, default=None, metavar="DEG",
                        help="sun zenith of the terrain-normalised reflectance (default: the scene's); view nadir")
    parser.add_argument("--atmosphere", default=None, metavar="JSON",
                        help="atmosphere configuration, a JSON object inline or a JSON file (core.sensing.atmosphere: aod500, precipitable_water_cm, ..., "
                             "bands: {NAME: {direct_w_m2_um, sky_w_m2_um, transmittance, path_radiance_w_m2_sr_um}} "
                             "overriding the model); default: SPECTRL2 with the standard atmosphere, dark objects")
    g = parser.add_argument_group("surface-reflectance stacks (PRODUCT a GeoTIFF)")
    g.add_argument("--metadata", action="append", default=[], metavar="PATH",
                   help="the product's metadata: a Landsat Collection 2 Level-2 *_MTL.txt, or Sentinel-2 L2A "
                        "MTD_MSIL2A.xml and its tile's MTD_TL.xml (repeat): sensor, sun, time, per-band scale "
                        "and offset (2.75e-5 / -0.2; BOA_ADD_OFFSET / BOA_QUANTIFICATION_VALUE), fill value 0")
    g.add_argument("--sensor", default=None, help="core.sensing.srf sensor of the stack (e.g. SENTINEL_2A_MSI, "
                                                  "LANDSAT_8_OLI)")
    g.add_argument("--sun-angles", type=float, nargs=2, default=None, metavar=("AZIMUTH_DEG", "ELEVATION_DEG"),
                   help="the sun's azimuth (clockwise from north) and elevation, deg")
    g.add_argument("--date", default=None, help="acquisition date or UTC time, ISO-8601 (the Earth-Sun distance)")
    g.add_argument("--scale", type=float, default=None, help="reflectance factor per stored unit, every band")
    g.add_argument("--offset", type=float, default=None, help="reflectance factor added after scaling, every band")
    g.add_argument("--band-names", default=None, metavar="B1,B2,...",
                   help="the stack's band names in order (default: the file's GDAL band descriptions)")


def _progress(stream):
    from .progress import throttled
    return throttled(stream, "imagery")


def _geo(dem):
    """write_geotiff's georeference of the DEM grid: the DEM's CRS as its EPSG code (core.files.cog.epsg_of:
    an "EPSG:n" name or a WKT PROJ identifies; a CRS it does not identify is refused: a product
    without its CRS would be misplaced silently; a DEM without any CRS gives products without one)."""
    from ..core.files.cog import geotiff_epsg
    g = dem.georef
    psx, psy = (abs(float(v)) for v in g["pixel_size_src"])
    cx, cy = g["first_centre_src"]
    epsg = geotiff_epsg(g, file=dem.source)    # a DEM without any CRS: its products have none either
    return dict(x_ul=float(cx) - psx / 2, y_ul=float(cy) + psy / 2, sx=psx, sy=psy, epsg=epsg,
                geographic=bool(dem.geographic), compression="zlib")


def _fit_block(cf, entry):
    r = cf.result
    return {"class": cf.name, "code": entry["code"], "library_class": entry["class"], "sunlit_pixels": cf.n_pixels,
            "geometry_bins": cf.n_bins, "seconds": round(cf.elapsed_s, 3),
            "parameters": {n: {"value": float(v), "sigma": (float(s) if math.isfinite(s) else None)}
                           for n, v, s in zip(r.names, r.values, r.sigma)},
            "fixed": {k: float(v) for k, v in r.fixed.items()}, "rmse_reff": float(r.rmse),
            "chi2_reduced": float(r.chi2_reduced),
            "diagnostics": [d.to_dict() for d in r.diagnostics if d.severity != "info"],
            "spread_sd_reff": np.sqrt(np.diag(cf.spread)).tolist(), "passes": cf.passes,
            "shape_per_band": cf.per_band_record()}


def _load_training(spec, dem, class_property, img):
    from ..core.fit import imagefit as F
    if spec is None:
        return F.threshold_strata(img), True
    p = Path(spec)
    if not p.exists():
        raise SSMCInputError("training areas file not found", file=p, field="--training")
    if p.suffix.lower() in (".json", ".geojson"):
        return F.read_training_geojson(p, dem, class_property=class_property), False
    return F.read_training_raster(p, dem), False


def read_atmosphere_option(value):
    """(config, file) of an --atmosphere value: a JSON object given inline ("{...}") or the path of a
    JSON file holding one (file None for inline text); checked by core.sensing.atmosphere.check_config
    when the image is read, which names `file` in its errors. Shared with `product-info`."""
    from ..core.files.textread import parse_json, read_text
    if str(value).lstrip().startswith("{"):
        try:
            doc = parse_json(str(value), field="--atmosphere")
        except SSMCInputError as exc:
            raise SSMCInputError(exc.message, field="--atmosphere") from None
        return doc, None
    p = Path(value)
    if not p.exists():
        raise SSMCInputError("atmosphere file not found (or give the JSON object inline)", file=p, field="--atmosphere")
    doc = parse_json(read_text(p, field="--atmosphere", what="atmosphere configuration (JSON)"), file=p)
    if not isinstance(doc, dict):
        raise SSMCInputError(f"expected a JSON object, got {type(doc).__name__}", file=p, field="atmosphere")
    return doc, p


def read_image(product, dem, *, coregister=True, sun="dem_centre", atmosphere=None, stack=None):
    """The Image of PRODUCT (module doc): a Level-1 folder, or a reflectance stack with `stack` =
    {metadata: [paths], sensor, sun_angles, date, scale, offset, band_names} (None values unset)."""
    from ..core.sensing.imagery import read_landsat_l1, read_reflectance_stack, read_sr_metadata
    stack = {k: v for k, v in (stack or {}).items() if v not in (None, [], ())}
    atm, atm_file = read_atmosphere_option(atmosphere) if atmosphere is not None else (None, None)
    p = Path(product)
    if p.is_dir():
        if stack:
            k = sorted(stack)[0]
            raise SSMCInputError(f"--{k.replace('_', '-')} is for surface-reflectance stacks; {p} is a Level-1 "
                                 "product folder (its MTL gives the sensor, sun, date and calibration)", file=p,
                                 field=f"--{k.replace('_', '-')}")
        return read_landsat_l1(p, dem, coregister=coregister, sun=sun, atmosphere=atm, atmosphere_file=atm_file)
    if not p.exists():
        raise SSMCInputError("not found (a Landsat Level-1 folder or a reflectance GeoTIFF)", file=p, field="PRODUCT")
    md = read_sr_metadata(stack.get("metadata", [])) if stack.get("metadata") else {}
    if stack.get("date") is not None:
        from ..core.physics.solar import parse_utc
        try:
            stack["date"] = parse_utc(stack["date"])
        except SSMCInputError as exc:
            raise SSMCInputError(exc.message, field="--date") from None
    given = {"sensor": stack.get("sensor"), "sun": tuple(stack["sun_angles"]) if "sun_angles" in stack else None,
             "time_utc": stack.get("date"), "scale": stack.get("scale"), "offset": stack.get("offset")}
    chosen = {k: (given[k] if given[k] is not None else md.get(k)) for k in given}
    if chosen["scale"] in (None, {}):
        chosen["scale"] = 1.0
    if chosen["offset"] in (None, {}):
        chosen["offset"] = 0.0
    for k, opt in (("sensor", "--sensor"), ("sun", "--sun-angles"), ("time_utc", "--date")):
        if chosen[k] is None:
            raise SSMCInputError(f"a reflectance stack needs its {k.replace('_utc', '')}: give {opt} or --metadata "
                                 "(a Landsat Level-2 MTL; Sentinel-2 MTD_MSIL2A.xml + MTD_TL.xml)", file=p, field=opt)
    names = None if stack.get("band_names") is None else [n.strip() for n in stack["band_names"].split(",")]
    product_rec = None
    if md:
        t = md.get("time_utc")
        product_rec = {"spacecraft": md.get("spacecraft"), "scene_id": md.get("scene_id"),
                       "time_utc": None if t is None else str(t), "date": None if t is None else str(t)[:10],
                       "metadata": md["sources"],
                       "given_on_the_command_line": sorted(k for k, v in given.items() if v is not None)}
    return read_reflectance_stack(p, dem, sun=chosen["sun"], date=chosen["time_utc"], band_names=names,
                                  sensor=chosen["sensor"], scale=chosen["scale"], offset=chosen["offset"],
                                  nodata=md.get("nodata"), atmosphere=atm, atmosphere_file=atm_file,
                                  coregister=coregister, product=product_rec)


#: imagery's outputs whatever the product (the per-band and per-class names: `_output_names`)
FIXED_FILES = ("class_map.tif", "confidence.tif", "chi2.tif", "summary.json")


def _output_names(bands=(), n_classes=0) -> list:
    """Every name imagery may write into --out: FIXED_FILES, per band w_/tnr_/<method>_<band>.tif,
    per training class (at most `n_classes`) entry_<code>.toml."""
    from ..core.fit.imagefit import LEARNED_CODE_BASE
    names = list(FIXED_FILES)
    for n in bands:
        names += [f"w_{n}.tif", *(f"{m}_{n}.tif" for m in METHOD_FILES)]
    return names + [f"entry_{LEARNED_CODE_BASE + k}.toml" for k in range(n_classes)]


def _inputs(product, dem_path, training, atmosphere, stack, library) -> list:
    """[(label, path)] of the files imagery reads, as given: PRODUCT (a Level-1 folder: its
    *_MTL.txt; the band files it names: `_product_inputs`), --dem, --training, an --atmosphere
    file, each --metadata and --library. (Not every file of the folder: an earlier run's outputs
    in it are not inputs.)"""
    ins = []
    p = Path(product)
    if p.is_dir():
        ins += [("PRODUCT", f) for f in sorted(p.glob("*_MTL.txt"))]
    else:
        ins.append(("PRODUCT", p))
    ins.append(("--dem", Path(dem_path)))
    if training is not None:
        ins.append(("--training", Path(training)))
    if atmosphere is not None and not str(atmosphere).lstrip().startswith("{"):
        ins.append(("--atmosphere", Path(atmosphere)))
    ins += [("--metadata", Path(m)) for m in (stack or {}).get("metadata") or []]
    return ins + [("--library", Path(x)) for x in library]


def _product_inputs(img) -> list:
    """[(label, path)] of a Level-1 product's files the image was read from (its MTL and the band
    GeoTIFFs it names, from img.meta["product"])."""
    prod = (img.meta or {}).get("product") or {}
    if "folder" not in prod:
        return []
    folder = Path(prod["folder"])
    return ([("PRODUCT MTL", Path(prod["mtl"]))] if prod.get("mtl") else []) + [
        (f"PRODUCT FILE_NAME_BAND_{b.get('id')}", folder / b["file"]) for b in prod.get("bands", []) if b.get("file")]


def imagery_run(product, dem_path, out, *, training=None, class_property=None, p_value=None, with_library=False,
                library=(), refine_path=True, reference_incidence=None, coregister=True, sun="dem_centre",
                stream=None, atmosphere=None, stack=None) -> dict:
    """The command (module doc). Returns {name: Path}. atmosphere: a JSON file's path (--atmosphere);
    stack: read_image's options of a reflectance stack."""
    from ..core.classification import classify as C
    from ..core.classification import goodness as G
    from ..core.fit import imagefit as F
    from ..core.sensing import topocorr as T
    from ..core.files.atomic import output_run
    from ..core.terrain.dem import read_dem
    from ..core.materials.library import render_entry
    from ..core.terrain.rasters import write_geotiff
    from ..core.files.outputs import jsonable as _jsonable
    from .cmd_render import check_out_dir
    stream = stream if stream is not None else sys.stderr
    t0 = time.perf_counter()
    from ..core.files.outputs import check_names_spare_inputs
    out = check_out_dir(out)
    inputs = _inputs(product, dem_path, training, atmosphere, stack, library)
    check_names_spare_inputs(out, _output_names(), inputs)          # before anything is read
    pv = G.check_p_value(G.P_VALUE if p_value is None else p_value)
    if reference_incidence is not None:
        from ..core.classification.classify_inputs import Num, number
        reference_incidence = number(reference_incidence, Num(0.0, 90.0, hi_open=True, unit="deg"), file=None,
                                     field="--reference-incidence")
    dem = read_dem(dem_path)
    geo = _geo(dem)
    img = read_image(product, dem, coregister=coregister, sun=sun, atmosphere=atmosphere, stack=stack)
    areas, auto = _load_training(training, dem, class_property, img)
    names = list(img.bands.names)
    check_names_spare_inputs(out, _output_names(names, len(areas.classes)),
                             inputs + _product_inputs(img), ours=True)                # before the fits
    ny, nx = img.shape
    print(f"ssmc imagery: {nx} x {ny} px, bands {', '.join(names)}, {int(img.valid.sum()):,} valid px; training "
          f"{areas.kind}: " + ", ".join(f"{k} {v.size:,} px" for k, v in areas.classes.items()), file=stream, flush=True)
    prog = _progress(stream)
    t1 = time.perf_counter()
    if refine_path:
        img, fits, entries, skipped, lp_rec = F.learn_with_path_radiance(img, areas, skip_unfittable=auto, progress=prog)
    else:
        fits, entries, skipped = F.learn(img, areas, skip_unfittable=auto, progress=prog)
        lp_rec = None
    t_fit = time.perf_counter() - t1
    if not fits:
        raise SSMCInputError(f"no training class could be fitted: {skipped}"[:400], file=areas.source,
                             field="--training")
    for name, why in skipped:
        print(f"ssmc imagery: class {name!r} not learned: {why}", file=stream, flush=True)
    # candidates: the learned entries as written (rendered and read back: what a later run loads)
    from ..core.materials.library import Entry
    cands = C.Candidates(codes=[], params={}, names={})
    spread = {}
    for e in entries:
        data, _ = render_entry(e)
        ent = Entry(data=data)
        cands.codes.append(ent.code)
        cands.params[ent.code] = ent.params(img.bands)
        cands.names[ent.code] = ent.name
        spread[ent.code] = F.spread_of(ent)
    excluded, lib_skipped = [], []
    if with_library:
        from ..core.materials.library import load_library
        lc, lib_skipped, excluded = G.imagery_candidates(load_library(list(library) or None), img.bands)
        for c in lc.codes:
            if c not in cands.params:
                cands.codes.append(c)
                cands.params[c] = lc.params[c]
                cands.names[c] = lc.names.get(c, str(c))
    t1 = time.perf_counter()
    chk = G.classify_checked(img, cands, spread=spread, p_value=pv, progress=prog)
    t_cls = time.perf_counter() - t1
    t1 = time.perf_counter()
    lab = np.where(chk.best_code >= 0, chk.best_code, C.NODATA)
    res = C.Result(method="hapke", label=lab, confidence=chk.confidence, margin=chk.confidence, best_code=lab,
                   groups=[], distances=np.zeros((0, 0)), codes=list(cands.codes))
    w, w_sig = C.retrieve_w(img, cands, res, progress=prog)
    ref = None if reference_incidence is None else {"incidence_deg": reference_incidence}
    tnr, ref_rec = T.terrain_normalised(img, cands, lab, w, reference=ref)
    t_tnr = time.perf_counter() - t1
    t1 = time.perf_counter()
    emp, coefs = T.empirical(img, strata=lab)
    t_emp = time.perf_counter() - t1
    # the statistics on the sunlit vegetated pixels (the test) and per learned class
    v, _, _ = F.ndvi(img)
    ci = T.cos_incidence(img)
    veg = T.sunlit_mask(img) & (v > VEGETATED_NDVI)
    emp_veg, coef_veg = T.empirical(img, mask=veg)
    stats = {"pixels": f"sunlit (visibility 1, cos i > {T.COS_I_MIN}) with NDVI > {VEGETATED_NDVI}",
             "ndvi": "of the terrain-aware Lambertian reflectance (core.fit.imagefit.ndvi)",
             "flat_reflectance": T.stats(T.flat_reflectance(img), ci, veg), "tnr": T.stats(tnr, ci, veg),
             **{f"{m}_fitted_on_these_pixels": T.stats(emp_veg[m], ci, veg) for m in T.METHODS},
             **{f"{m}_stratified_by_class_map": T.stats(emp[m], ci, veg) for m in T.METHODS}}
    per_class = {}
    lit = T.sunlit_mask(img)
    for cf, e in zip(fits, entries):
        m = lit & (chk.label == e["code"])
        if int(m.sum()) < T.MIN_STRATUM_PIXELS:
            continue
        ec, _ = T.empirical(img, mask=m)
        per_class[cf.name] = {"code": e["code"], "tnr": T.stats(tnr, ci, m),
                              **{m_: T.stats(ec[m_], ci, m) for m_ in T.METHODS}}
    summary = {
        "format": "ssmc-imagery/1", "product": str(product), "dem": str(dem_path),
        "image": {"shape": [ny, nx], "bands": names, "valid_pixels": int(img.valid.sum()),
                  "sun_zenith_deg": img.sun_zenith_deg, "meta": img.meta},
        "atmosphere": {"direct_w_m2_um": img.direct.tolist(), "sky_w_m2_um": img.sky.tolist(),
                       "transmittance": img.transmittance.tolist(),
                       "path_radiance_w_m2_sr_um": img.path_radiance.tolist(), "path_radiance_refined": lp_rec},
        "training": {"kind": areas.kind, "source": areas.source, "notes": areas.notes,
                     "classes": {k: int(v.size) for k, v in areas.classes.items()}, "areas_m2": areas.areas_m2,
                     "crs": areas.crs, "not_learned": [{"class": n, "why": w_} for n, w_ in skipped]},
        "fits": [_fit_block(cf, e) for cf, e in zip(fits, entries)],
        "candidates": {"codes": list(cands.codes), "names": {str(k): v for k, v in cands.names.items()},
                       "library_excluded_synthetic": excluded,
                       "library_skipped": [{"code": c, "why": w_} for c, w_ in lib_skipped]},
        "goodness_of_fit": {**chk.summary(img.valid), "doc": "core.classification.goodness: chi2 of the best code with the "
                            "sensor noise and the class's spread; unexplained (-2) above chi2_crit"},
        "terrain_normalised_reflectance": ref_rec,
        "empirical_corrections": {"input": "rho = pi (y - L_path) / T / (J cos z_s + E_sky) (core.sensing.topocorr)",
                                  "strata": "the class map's labels (best code)",
                                  "coefficients": {str(k): v for k, v in coefs.items()}},
        "statistics_vegetated": stats, "statistics_per_class": per_class,
        "seconds": {"fit_classes": round(t_fit, 3), "classify": round(t_cls, 3), "w_and_tnr": round(t_tnr, 3),
                    "empirical": round(t_emp, 3)},
        "units": {"radiance": "W m^-2 sr^-1 um^-1", "irradiance": "W m^-2 um^-1", "reflectance": "1 (REFF / rho)",
                  "chi2": "1 (noise-normalised squared residual, dof = bands)", "w": "1", "angles": "deg"},
    }
    files = []
    from ..core.files.cog import gdal_metadata
    common = {"SSMC_COMMAND": "imagery", "SSMC_PRODUCT": str(product), "SSMC_DEM": str(dem_path),
              "SSMC_SUMMARY": "summary.json (every input value)"}
    ref_items = {"REFERENCE_SUN_ZENITH_DEG": ref_rec.get("incidence_deg"),
                 "REFERENCE_VIEW_ZENITH_DEG": ref_rec.get("emission_deg"),
                 "REFERENCE_RELATIVE_AZIMUTH_DEG": ref_rec.get("azimuth_deg"),
                 "REFERENCE_TERRAIN": "flat (horizontal); direct sun only"}
    with output_run(out, what="imagery") as run:
        st = run.staging

        def tif(name, arr, nodata, description, unit, band=None, items=None):
            b = {"description": description, **({"name": band.name, "center_um": band.center_um,
                                                 "fwhm_um": band.fwhm_um} if band is not None else {})}
            write_geotiff(st / name, arr, nodata=nodata, **geo,
                          gdal_metadata=gdal_metadata([b], unit, {**common, **(items or {})}))
            files.append(name)
        tif("class_map.tif", chk.label.astype(np.int32), C.NODATA,
            f"class map: code of the learned entry ({F.LEARNED_CODE_BASE} + k), {G.UNEXPLAINED} unexplained at "
            f"p = {pv:g}, {C.NODATA} nodata", "code")
        tif("confidence.tif", chk.confidence.astype(np.float32), "nan",
            "confidence: posterior of the label with the reject hypothesis (core.classification.goodness)", "1")
        tif("chi2.tif", chk.chi2.astype(np.float32), "nan",
            f"chi-square of the best code: noise-normalised squared residual, {len(names)} degrees of freedom", "1")
        label = {"c_correction": "C-correction (Teillet, Guindon and Goodenough 1982)",
                 "minnaert": "Minnaert with slope (Smith, Lin and Ranson 1980; Colby 1991)",
                 "scs_c": "SCS+C (Soenen, Peddle and Coburn 2005)"}
        for b, n in enumerate(names):
            band = img.bands[n]
            tif(f"w_{n}.tif", w[..., b].astype(np.float32), "nan",
                f"{n}: single-scattering albedo w of the pixel's class (core.classification.classify.retrieve_w)",
                "1", band)
            tif(f"tnr_{n}.tif", tnr[..., b].astype(np.float32), "nan",
                f"{n}: terrain-normalised reflectance factor (REFF on flat ground, sun zenith "
                f"{ref_rec.get('incidence_deg', float('nan')):.4f} deg, view zenith {ref_rec.get('emission_deg', 0):g} "
                "deg)", "1 (reflectance factor)", band, ref_items)
            for m in T.METHODS:
                tif(f"{m}_{n}.tif", emp[m][..., b].astype(np.float32), "nan",
                    f"{n}: {label.get(m, m)} reflectance factor, coefficients per class stratum",
                    "1 (reflectance factor)", band)
        for e in entries:
            name = f"entry_{e['code']}.toml"
            _, text = render_entry(e)
            (st / name).write_text(text, encoding="utf-8")
            files.append(name)
        summary["files"] = files + ["summary.json"]
        summary["seconds"]["total"] = round(time.perf_counter() - t0, 3)
        (st / "summary.json").write_text(json.dumps(_jsonable(summary), indent=2, sort_keys=True, allow_nan=False,
                                                    default=_json_default) + "\n", encoding="utf-8")
        published = run.publish(files + ["summary.json"])
    s = stats["tnr"]["corr_cos_i"]
    c = stats["c_correction_fitted_on_these_pixels"]["corr_cos_i"]
    print("ssmc imagery: sunlit vegetated pixels, correlation with cos(i): terrain-normalised "
          + ", ".join(f"{n} {x:+.3f}" for n, x in zip(names, s)) + "; C-correction "
          + ", ".join(f"{n} {x:+.3f}" for n, x in zip(names, c)), file=stream, flush=True)
    print(f"ssmc imagery: unexplained {chk.summary(img.valid)['unexplained_fraction']:.2%} at p = {pv:g}; wrote "
          f"{len(published)} files to {out} in {time.perf_counter() - t0:.1f} s", file=stream, flush=True)
    return published


def _json_default(o):
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, (np.integer,)):
        return int(o)
    if isinstance(o, (np.floating,)):
        return float(o)
    if isinstance(o, Path):
        return str(o)
    return str(o)


def run(args) -> int:
    imagery_run(args.product, args.dem, args.out, training=args.training, class_property=args.class_property,
                p_value=args.p_value, with_library=args.with_library, library=args.library,
                refine_path=not args.no_refine_path_radiance, reference_incidence=args.reference_incidence,
                coregister=not args.no_coregister, sun=args.sun, atmosphere=args.atmosphere,
                stack={k: getattr(args, k) for k in STACK_OPTIONS})
    return 0
