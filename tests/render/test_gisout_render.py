"""Issue #29 items 2-4 end to end: renders read by the field's tools. A UTM DEM written by GDAL as a
COG (DEFLATE, predictor 3, overviews): the radiance and DN COGs open in GDAL with the DEM's CRS and
the image's transform, values equal to the EXR, valid COGs, a valid STAC Item. The demo (a lon/lat
DEM) at reduced resolution: its radiance COG has the DEM's CRS and transform, the 10 wavelengths in
its band descriptions, values equal to the EXR pixel under each DEM cell (PROJ's transverse
Mercator); the 224-band demo's ENVI header read by SPy with the 224 wavelengths."""
import json

import numpy as np
import pytest

import bpy
import rasterio
from rio_cogeo import cogeo
import pystac
import spectral
import pyproj

from ssmc_addon.cli.cmd_render import render_file  # noqa: E402
from ssmc_addon.core.files.outputs import read_exr  # noqa: E402
from ssmc_addon.core.files.paths import SCENES_DIR  # noqa: E402

GDAL_COG = dict(driver="GTiff", tiled=True, blockxsize=32, blockysize=32, compress="deflate", predictor=3)


def _utm_scene(d):
    """A 96 x 80 float32 DEM of 10 m cells in EPSG:32616 (a tilted plane with a bump), written by GDAL."""
    n_y, n_x = 80, 96
    yy, xx = np.mgrid[0:n_y, 0:n_x].astype(float)
    z = (200.0 + 0.5 * xx + 30.0 * np.exp(-((xx - 50) ** 2 + (yy - 40) ** 2) / 200.0)).astype(np.float32)
    tr = rasterio.Affine(10.0, 0.0, 512340.0, 0.0, -10.0, 4050960.0)
    with rasterio.open(d / "dem.tif", "w", width=n_x, height=n_y, count=1, dtype="float32", crs="EPSG:32616",
                       transform=tr, **GDAL_COG) as f:
        f.write(z, 1)
        f.build_overviews([2, 4], rasterio.enums.Resampling.average)
    (d / "s.toml").write_text("""schema = 1
name = "gis-utm"
[terrain]
dem = "dem.tif"
default_code = 4
[sun]
latitude_deg = 36.6
longitude_deg = -86.9
time_utc = "2024-06-21T17:00:00Z"
[sensor]
preset = "multispectral"
[sensor.dn]
enabled = true
bits = 12
i_sat_w_m2_sr_um = 300.0
[camera]
projection = "orthographic"
view_zenith_deg = 0.0
resolution = [40, 32]
gsd_m = 20.0
[render]
samples = 1
""", encoding="utf-8")
    return d / "s.toml", tr, (n_y, n_x)


def test_utm_render_cog_dn_stac(tmp_path):
    scene, tr, (n_y, n_x) = _utm_scene(tmp_path)
    paths = render_file(scene, tmp_path / "o")
    out = tmp_path / "o"
    ch, _h, meta = read_exr(paths["exr"])
    assert {"geotiff", "dn_geotiff", "stac"} <= set(meta["files"]) and "envi" not in meta["files"]   # 10 bands
    # expected transform: the DEM's centre (GDAL's bounds) is local (0, 0); the camera's target and
    # GSD from render.json; the image is W x H pixels, north up
    left, top = tr.c, tr.f
    cx, cy = left + 10.0 * n_x / 2, top - 10.0 * n_y / 2
    W, H = meta["geometry"]["resolution_px"]
    gsd = meta["geometry"]["gsd_m"]
    assert gsd == 20.0
    tx, ty = meta["geometry"]["target_m"][:2]
    want = (gsd, 0.0, cx + tx - W * gsd / 2, 0.0, -gsd, cy + ty + H * gsd / 2)
    for name, kind, nodata in (("radiance.tif", "radiance", True), ("radiance_dn.tif", "dn", False)):
        assert cogeo.cog_validate(str(out / name), strict=True)[0]
        with rasterio.open(out / name) as f:
            assert f.crs == rasterio.crs.CRS.from_epsg(32616)
            assert tuple(f.transform)[:6] == pytest.approx(want, abs=1e-6)
            assert (f.width, f.height, f.count) == (W, H, len(meta["bands"]))
            assert (np.isnan(f.nodata) if nodata else f.nodata is None)
            for k, b in enumerate(meta["bands"]):
                assert f.descriptions[k].startswith(b["name"]) and f"{b['center_um']:g} um" in f.descriptions[k]
                np.testing.assert_array_equal(f.read(k + 1), ch[f"{kind}.{b['name']}"])
    item = pystac.Item.from_file(str(out / "render.stac.json"))
    item.validate()
    assert item.datetime.isoformat() == "2024-06-21T17:00:00+00:00"
    assert item.properties["ssmc:scene_hash"] == meta["scene"]["hash"]
    assert item.assets["geotiff"].extra_fields["proj:code"] == "EPSG:32616"
    assert item.assets["geotiff"].extra_fields["proj:shape"] == [H, W]
    from rasterio.warp import transform_bounds
    x0, y0 = want[2], want[5]
    w, s, e, n = transform_bounds("EPSG:32616", "EPSG:4326", x0, y0 - H * gsd, x0 + W * gsd, y0, densify_pts=21)
    assert item.bbox == pytest.approx([w, s, e, n], abs=1e-7)
    assert sorted(a.href[2:] for a in item.assets.values()) == sorted(
        v for k, v in meta["files"].items() if k != "stac")


def _tm_cell_pixels(dem_path, meta):
    """Row / column of the image pixel under each DEM cell centre (independent of the writer): the cell
    centres of GDAL's transform projected by PROJ onto the transverse Mercator about the grid centre
    (docs/terrain.md: the mesh's local frame), then the orthographic image grid of render.json."""
    with rasterio.open(dem_path) as f:
        tr, (ny, nx) = f.transform, f.shape
    lon0, lat0 = tr.c + tr.a * nx / 2, tr.f + tr.e * ny / 2
    tm = pyproj.Transformer.from_crs("EPSG:4326", f"+proj=tmerc +lat_0={lat0!r} +lon_0={lon0!r} +k_0=1 "
                                     "+ellps=WGS84", always_xy=True)
    cols, rows = np.meshgrid(np.arange(nx) + 0.5, np.arange(ny) + 0.5)
    x, y = tm.transform(tr.c + tr.a * cols, tr.f + tr.e * rows)
    W, H = meta["geometry"]["resolution_px"]
    gsd = meta["geometry"]["gsd_m"]
    tx, ty = meta["geometry"]["target_m"][:2]
    c = np.floor((x - (tx - W * gsd / 2)) / gsd)
    r = np.floor(((ty + H * gsd / 2) - y) / gsd)
    inside = (c >= 0) & (c < W) & (r >= 0) & (r < H)
    return np.where(inside, r, 0).astype(int), np.where(inside, c, 0).astype(int), inside


def test_demo_cog_has_the_dem_crs_transform_and_wavelengths(tmp_path):
    paths = render_file(SCENES_DIR / "jacksboro.toml", tmp_path / "d",
                        {"camera": {"resolution": [32, 34]}, "render": {"samples": 1}})
    ch, _h, meta = read_exr(paths["exr"])
    tif = tmp_path / "d" / "radiance.tif"
    assert cogeo.cog_validate(str(tif), strict=True)[0]
    dem_path = SCENES_DIR / "jacksboro" / "dem.tif"
    with rasterio.open(dem_path) as dem, rasterio.open(tif) as f:
        assert f.crs == dem.crs and f.crs.to_epsg() == 4326
        assert f.transform.almost_equals(dem.transform, precision=1e-12) and f.shape == dem.shape
        # Sentinel-2A MSI nominal centres (ESA Sentinel-2 User Handbook 2015, Table 1), um
        s2 = [0.490, 0.560, 0.665, 0.705, 0.740, 0.783, 0.842, 0.865, 1.610, 2.190]
        assert f.count == 10
        for k, c in enumerate(s2):
            assert f"centre {c:g} um" in f.descriptions[k]
            assert float(f.tags(k + 1)["wavelength"]) == c
            assert float(f.tags(k + 1, ns="IMAGERY")["CENTRAL_WAVELENGTH_UM"]) == c
        rows, cols, inside = _tm_cell_pixels(dem_path, meta)
        assert inside.mean() > 0.9
        for k, b in enumerate(meta["bands"]):
            img = ch[f"radiance.{b['name']}"]
            want = np.where(inside, img[rows, cols], np.nan)
            got = f.read(k + 1)
            same = (got == want) | (np.isnan(got) & np.isnan(want))
            # a cell centre within 1e-6 px of a pixel edge may fall either side (the mesh's own
            # projection differs from PROJ's by nanometres): none expected on this grid
            assert same.all(), f"band {b['name']}: {(~same).sum()} cells differ"
    item = pystac.Item.from_file(str(tmp_path / "d" / "render.stac.json"))
    item.validate()
    assert item.datetime.isoformat() == "2024-10-15T15:30:00+00:00"
    assert item.bbox == pytest.approx([dem.bounds.left, dem.bounds.bottom, dem.bounds.right, dem.bounds.top],
                                      abs=1e-9)


def test_hyperspectral_demo_envi_header_read_by_spy(tmp_path):
    render_file(SCENES_DIR / "jacksboro_hyperspectral.toml", tmp_path / "h",
                {"camera": {"resolution": [16, 17]}, "render": {"samples": 1}})
    out = tmp_path / "h"
    meta = json.loads((out / "render.json").read_text())
    img = spectral.open_image(str(out / "radiance.hdr"))
    # the preset: 224 centres evenly spaced 0.412 .. 2.438 um (core.sensing.sensor docstring), 10 nm FWHM
    want = [round(0.412 + (2.438 - 0.412) * k / 223, 6) for k in range(224)]
    assert len(img.bands.centers) == 224
    np.testing.assert_allclose(img.bands.centers, want, rtol=0, atol=1e-12)
    assert img.bands.bandwidths == [0.010] * 224 and img.bands.band_unit == "Micrometers"
    assert img.metadata["band names"] == [b["name"] for b in meta["bands"]]
    with rasterio.open(out / "radiance.tif") as f:
        cube = f.read()
        assert f.count == 224
    with pytest.warns(Warning):              # SPy: the cube holds NaN (cells outside the image)
        spy = np.moveaxis(np.asarray(img.load()), -1, 0)
    np.testing.assert_array_equal(spy, cube)   # ENVI cube = the COG, cell for cell
    pystac.Item.from_file(str(out / "render.stac.json")).validate()


def test_off_nadir_render_cog_is_orthorectified_on_the_dem_grid(tmp_path):
    """An oblique orthographic render (view 35 deg off nadir): radiance.tif on the DEM's grid (GDAL's
    own transform), each seen cell holding the EXR value of the pixel whose seen surface point
    (the EXR's position layers) is nearest the cell centre (brute force here), NaN elsewhere."""
    scene, tr, (n_y, n_x) = _utm_scene(tmp_path)
    text = scene.read_text().replace("view_zenith_deg = 0.0", "view_zenith_deg = 35.0\nview_azimuth_deg = 200.0")
    text = text.replace("gsd_m = 20.0", "gsd_m = 12.0")
    scene.write_text(text)
    paths = render_file(scene, tmp_path / "o")
    ch, _h, meta = read_exr(paths["exr"])
    assert "geotiff" in meta["files"] and "orthorectified" in meta["gis"]["reason"]
    with rasterio.open(tmp_path / "o" / "radiance.tif") as f:
        assert f.crs == rasterio.crs.CRS.from_epsg(32616) and f.shape == (n_y, n_x)
        assert tuple(f.transform)[:6] == pytest.approx(tuple(tr)[:6])
        got = f.read()
    assert cogeo.cog_validate(str(tmp_path / "o" / "radiance.tif"), strict=True)[0]
    px, py = ch["position.X"].astype(float), ch["position.Y"].astype(float)
    ok = np.isfinite(px) & np.isfinite(py)
    cols, rows = np.meshgrid(np.arange(n_x) + 0.5, np.arange(n_y) + 0.5)
    cx, cy = (cols - n_x / 2) * 10.0, (n_y / 2 - rows) * 10.0          # local metres (docs/terrain.md)
    p = np.column_stack([px[ok], py[ok]])
    d = np.hypot(p[:, None, 0] - cx.reshape(1, -1), p[:, None, 1] - cy.reshape(1, -1))
    near = np.argmin(d, axis=1)
    dn = d[np.arange(len(p)), near]
    b0 = meta["bands"][0]["name"]
    want = np.full(n_y * n_x, np.nan, np.float32)
    vals = ch[f"radiance.{b0}"][ok]
    for cell in range(n_y * n_x):
        mine = np.flatnonzero((near == cell) & (dn <= 7.5))
        if mine.size:
            want[cell] = vals[mine[np.argmin(dn[mine])]]
    np.testing.assert_array_equal(got[0].reshape(-1), want)
    # 40 x 32 px of 12 m see about a fifth of the 960 x 800 m DEM
    frac = float(np.isfinite(want).mean())
    assert 0.1 < frac < 0.4 and f"{frac:.1%} of the cells seen" in meta["gis"]["reason"]
