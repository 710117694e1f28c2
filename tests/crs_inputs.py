"""GIS test inputs written by GDAL (rasterio) the way real products ship, shared by
tests/core/test_crs_proj.py and tests/render/test_crs_render.py (issue #29 item 1): a UTM
(EPSG:32616) float32 COG DEM (DEFLATE, predictor 3, tiles, overviews) and uint8 class maps in any
CRS covering it; GDAL's own nearest-neighbour reprojection as the oracle."""
import math

import numpy as np
import rasterio
from rasterio.enums import Resampling
from rasterio.transform import from_origin
from rasterio.warp import reproject, transform_bounds

CODES = (3, 4, 6, 11)            # SSMC codes of the bundled library (scenes/jacksboro/classes.json)

# the DEM: 30 m UTM 16N cells near Jacksboro, Tennessee (~36.1 N, 84.6 W)
DEM_X_UL, DEM_Y_UL, DEM_CELL, DEM_NY, DEM_NX = 753000.0, 4002000.0, 30.0, 150, 180


def write_cog_dem(path, *, crs="EPSG:32616", x_ul=DEM_X_UL, y_ul=DEM_Y_UL, cell=DEM_CELL,
                  ny=DEM_NY, nx=DEM_NX):
    """float32 DEM written by GDAL as a COG: DEFLATE, predictor 3, 64 px tiles, overviews."""
    yy, xx = np.mgrid[0:ny, 0:nx]
    z = (300.0 + 40.0 * np.sin(xx / 17.0) * np.cos(yy / 23.0) + 0.5 * yy).astype(np.float32)
    prof = dict(driver="COG", width=nx, height=ny, count=1, dtype="float32", crs=crs,
                transform=from_origin(x_ul, y_ul, cell, cell), compress="DEFLATE", predictor=3,
                blocksize=64, overviews="AUTO", nodata=-9999.0)
    with rasterio.open(path, "w", **prof) as ds:
        ds.write(z, 1)
    with rasterio.open(path) as ds:       # what GDAL made of it
        assert ds.profile["compress"].upper() == "DEFLATE" and ds.profile["tiled"]
        assert ds.overviews(1), "COG without overviews"
        assert ds.tags(ns="IMAGE_STRUCTURE").get("PREDICTOR") == "3"
    return z


def _blobs(ny, nx, seed):
    """A land-cover-like pattern of the four codes: a smoothed random field cut at quantiles."""
    from scipy import ndimage
    rng = np.random.default_rng(seed)
    f = ndimage.gaussian_filter(rng.standard_normal((ny, nx)), 3.0)
    q = np.quantile(f, [0.25, 0.5, 0.75])
    return np.asarray(CODES, np.uint8)[np.searchsorted(q, f)]


def write_classmap(path, crs, res, *, margin=0.15, seed=1, shift=(0.0, 0.0), driver="GTiff"):
    """uint8 class map in `crs` at `res` (its units) covering the DEM with a margin, nodata 0
    outside a 2-pixel border (so nodata exists in the file but not over the DEM)."""
    dem_bounds = (DEM_X_UL, DEM_Y_UL - DEM_CELL * DEM_NY, DEM_X_UL + DEM_CELL * DEM_NX, DEM_Y_UL)
    w, s, e, n = transform_bounds("EPSG:32616", crs, *dem_bounds, densify_pts=51)
    mx, my = (e - w) * margin, (n - s) * margin
    w, e, s, n = w - mx + shift[0], e + mx + shift[0], s - my + shift[1], n + my + shift[1]
    nx, ny = int(math.ceil((e - w) / res)), int(math.ceil((n - s) / res))
    codes = _blobs(ny, nx, seed)
    codes[:2], codes[-2:], codes[:, :2], codes[:, -2:] = 0, 0, 0, 0
    prof = dict(driver=driver, width=nx, height=ny, count=1, dtype="uint8", crs=crs,
                transform=from_origin(w, n, res, res), nodata=0, compress="DEFLATE")
    with rasterio.open(path, "w", **prof) as ds:
        ds.write(codes, 1)
    return codes


def gdal_nearest(cm_path, dem_path):
    """GDAL's own nearest-neighbour reprojection of the class map onto the DEM grid."""
    with rasterio.open(dem_path) as d:
        dst_crs, dst_tr, shape = d.crs, d.transform, (d.height, d.width)
    out = np.zeros(shape, np.uint8)
    with rasterio.open(cm_path) as s:
        reproject(rasterio.band(s, 1), out, dst_transform=dst_tr, dst_crs=dst_crs,
                  resampling=Resampling.nearest, src_nodata=0, dst_nodata=0)
    return out


def on_boundary(ref, mask):
    """Cells of `mask` whose 3 x 3 neighbourhood in `ref` holds more than one code."""
    from scipy import ndimage
    mixed = ndimage.maximum_filter(ref, 3) != ndimage.minimum_filter(ref, 3)
    return mask & mixed


