"""`product-info FOLDER`: the parsed metadata of a Landsat Level-1 product folder as JSON on stdout
(core.sensing.imagery.read_landsat_product: spacecraft, sensor, scene id, date and UTC time, sun azimuth and
elevation in deg, Earth-Sun distance in AU, and the band table: file, RADIANCE_MULT gain in
W m^-2 sr^-1 um^-1 per DN, RADIANCE_ADD offset in W m^-2 sr^-1 um^-1, QUANTIZE_CAL_MIN/MAX in DN,
RADIANCE_MINIMUM/MAXIMUM, thermal or not). With --dem, also the bands' spectral responses
(core.sensing.srf) and the atmosphere the reader derives (core.sensing.atmosphere): per band J, E_sky (W m^-2 um^-1),
T and the dark-object path radiance (W m^-2 sr^-1 um^-1), each with its source. FOLDER may instead be
a surface-reflectance product's metadata file (a Landsat Collection 2 Level-2 *_MTL.txt, a Sentinel-2
L2A MTD_MSIL2A.xml or MTD_TL.xml: core.sensing.imagery.read_sr_metadata): its sensor, sun, time and
per-band scale / offset (reflectance factor per stored unit, added after scaling). Writes nothing."""
from __future__ import annotations

import json
import sys


def add_arguments(p):
    p.add_argument("folder", metavar="FOLDER", help="Landsat Level-1 product folder (band GeoTIFFs + *_MTL.txt), or "
                                                    "a Level-2 / Sentinel-2 L2A metadata file")
    p.add_argument("--dem", metavar="DEM", default=None,
                   help="the product's DEM: adds the band responses and the derived atmosphere per band")
    p.add_argument("--atmosphere", metavar="JSON", default=None,
                   help="atmosphere configuration as a JSON object, inline or a JSON file (core.sensing.atmosphere keys; "
                        "per-band values under \"bands\" override the model), with --dem")


def run(args) -> int:
    from pathlib import Path

    from ..core.sensing.imagery import read_landsat_l1, read_landsat_product, read_sr_metadata
    from ..errors import SSMCInputError
    from .cmd_imagery import read_atmosphere_option
    if Path(args.folder).is_file():
        if args.dem is not None or args.atmosphere is not None:
            raise SSMCInputError("--dem / --atmosphere go with a Level-1 product folder", file=args.folder,
                                 field="--dem" if args.dem is not None else "--atmosphere")
        md = read_sr_metadata([args.folder])
        md["time_utc"] = None if md["time_utc"] is None else md["time_utc"].isoformat().replace("+00:00", "Z")
        md["format"] = "surface-reflectance metadata"
        md["units"] = {"sun": "deg (azimuth clockwise from north, elevation)",
                       "scale": "reflectance factor per stored unit", "offset": "reflectance factor"}
        json.dump(md, sys.stdout, indent=1, allow_nan=False)
        sys.stdout.write("\n")
        return 0
    prod = read_landsat_product(args.folder)
    out = prod.to_dict()
    if args.atmosphere is not None and args.dem is None:
        raise SSMCInputError("needs --dem (the atmosphere is derived for the image on its DEM)", field="--atmosphere")
    if args.dem is not None:
        atm, atm_file = read_atmosphere_option(args.atmosphere) if args.atmosphere is not None else (None, None)
        img = read_landsat_l1(args.folder, args.dem, atmosphere=atm, atmosphere_file=atm_file)
        m = img.meta
        out["image"] = {"bands": list(img.bands.names), "shape_px": list(img.shape),
                        "valid_px": int(img.valid.sum()), "srf": m["srf"], "atmosphere": m["atmosphere"],
                        "nodata": m["nodata"], "bands_resampled": m.get("bands_resampled", {}),
                        "noise": img.noise, "warnings": m["warnings"]}
    json.dump(out, sys.stdout, indent=1, allow_nan=False)
    sys.stdout.write("\n")
    return 0
