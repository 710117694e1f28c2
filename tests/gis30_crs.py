"""A GeoTIFF in a CRS with no EPSG code (tests/core/test_gis30_*.py): a custom transverse Mercator
given only as WKT in the GeoTIFF's PCS citation (ProjectedCSTypeGeoKey = 32767, user-defined), the
way GDAL writes a CRS it cannot name by code. PROJ reads the WKT (pyproj: to_epsg() is None)."""
from __future__ import annotations

import numpy as np

#: WGS 84 / a transverse Mercator on the meridian 87.3 W (no EPSG code: UTM 16N's is 87 W)
CUSTOM_WKT = ('PROJCS["custom TM 87.3W",GEOGCS["WGS 84",DATUM["WGS_1984",SPHEROID["WGS 84",6378137,'
              '298.257223563]],PRIMEM["Greenwich",0],UNIT["degree",0.0174532925199433]],'
              'PROJECTION["Transverse_Mercator"],PARAMETER["latitude_of_origin",0],'
              'PARAMETER["central_meridian",-87.3],PARAMETER["scale_factor",0.9996],'
              'PARAMETER["false_easting",500000],PARAMETER["false_northing",0],UNIT["metre",1]]')


def write_custom_crs_geotiff(path, arr, *, x_ul=500000.0, y_ul=4000000.0, sx=1.0, sy=1.0, tile=(16, 16)):
    """`arr` as a tiled GeoTIFF at `path` whose only CRS is CUSTOM_WKT (GeoKeys: model type projected,
    PixelIsArea, ProjectedCSTypeGeoKey 32767, PCSCitationGeoKey -> the WKT in GeoAsciiParams)."""
    import tifffile
    keys = (1, 1, 0, 4,
            1024, 0, 1, 1,                  # GTModelTypeGeoKey: projected
            1025, 0, 1, 1,                  # GTRasterTypeGeoKey: PixelIsArea
            3072, 0, 1, 32767,              # ProjectedCSTypeGeoKey: user-defined
            3073, 34737, len(CUSTOM_WKT) + 1, 0)    # PCSCitationGeoKey: GeoAsciiParams[0:]
    tags = [(33550, 12, 3, (float(sx), float(sy), 0.0), True),                    # ModelPixelScale
            (33922, 12, 6, (0.0, 0.0, 0.0, float(x_ul), float(y_ul), 0.0), True),  # ModelTiepoint
            (34735, 3, len(keys), keys, True), (34737, 2, 0, CUSTOM_WKT + "|", True)]
    tifffile.imwrite(path, np.asarray(arr), tile=tile, extratags=tags, photometric="minisblack", metadata=None)


def custom_crs_scene(folder, extra="", n=32, relief=0.1):
    """tests/scaleout_scene.py's scene (n x n posts of 1 m) with its DEM and class map rewritten in
    CUSTOM_WKT (same samples, same grid); asserts PROJ finds no EPSG code for it."""
    from pathlib import Path

    import pyproj

    from ssmc_addon.core.terrain.rasters import read_geotiff
    from tests.scaleout_scene import make_scene
    folder = Path(folder)
    scene = make_scene(folder, n=n, relief=relief, extra=extra)
    for name in ("dem.tif", "classes.tif"):
        a, _g = read_geotiff(folder / name)
        write_custom_crs_geotiff(folder / name, a)
    _z, g = read_geotiff(folder / "dem.tif")
    assert pyproj.CRS.from_user_input(g["extra"]["crs_wkt"]).to_epsg() is None       # the premise
    return scene
