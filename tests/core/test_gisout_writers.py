"""Issue #29 items 2-4, the writers with synthetic arrays: core.files.cog's Cloud-Optimised GeoTIFF read by
GDAL (rasterio) and validated by rio-cogeo, its ENVI cube read by SPy and GDAL, core.files.stac's Item
validated by pystac (the schemas it ships: offline), core.files.outputs.write_outputs' GIS set.

Expected values come from the field's tools (GDAL's reading and reprojection, PROJ through rasterio,
SPy) and from numpy on the input arrays, never from the writers."""
import json

import numpy as np
import pytest

import rasterio
from rio_cogeo import cogeo
import pystac
import pystac.validation  # noqa: F401
import spectral

from ssmc_addon.core.files import cog, stac  # noqa: E402
from ssmc_addon.core.files.outputs import RADIANCE_UNIT  # noqa: E402

UNIT = RADIANCE_UNIT


def _bands(n, c0=0.40, step=0.01, fwhm=0.01):
    return [{"name": f"B{k:03d}", "center_um": round(c0 + step * k, 6), "fwhm_um": fwhm} for k in range(n)]


def _utm(shape, x_ul=500000.0, y_ul=4000000.0, s=30.0):
    return cog.Georef(crs="EPSG:32616", epsg=32616, geographic=False, x_ul=x_ul, y_ul=y_ul, sx=s, sy=s,
                      shape=shape, mode="image_grid", note="test")


def _cube(nb, h, w, seed=0):
    a = np.random.default_rng(seed).random((nb, h, w)).astype(np.float32) * 80.0
    a[:, :5, :7] = np.nan            # off-terrain corner
    a[-1, 10:14, 3:4] = np.nan      # a NaN line inside one band
    return a


def _nanmean2(a):
    """2 x 2 block mean of the finite samples of (nb, h, w), edges padded with NaN (ceil sizes)."""
    nb, h, w = a.shape
    p = np.full((nb, h + h % 2, w + w % 2), np.nan, np.float64)
    p[:, :h, :w] = a
    blocks = np.stack([p[:, 0::2, 0::2], p[:, 1::2, 0::2], p[:, 0::2, 1::2], p[:, 1::2, 1::2]])
    n = np.isfinite(blocks).sum(axis=0)
    total = np.nansum(blocks, axis=0)
    return np.where(n > 0, total / np.maximum(n, 1), np.nan).astype(np.float32)


def test_cog_read_by_gdal_crs_transform_descriptions_values(tmp_path):
    a = _cube(3, 300, 520)
    bands = _bands(3)
    path = tmp_path / "r.tif"
    info = cog.write_cog(path, a, _utm((300, 520)), bands=bands, unit=UNIT, nodata="nan", threads=2)
    is_valid, errors, warnings = cogeo.cog_validate(str(path), strict=True)
    assert is_valid and errors == [] and warnings == []
    with rasterio.open(path) as d:
        assert d.crs.to_epsg() == 32616
        assert tuple(d.transform)[:6] == (30.0, 0.0, 500000.0, 0.0, -30.0, 4000000.0)
        assert (d.count, d.width, d.height) == (3, 520, 300)
        assert d.dtypes == ("float32",) * 3 and np.isnan(d.nodata)
        assert d.block_shapes == [(256, 256)] * 3 and d.compression.name.lower() == "deflate"
        assert d.overviews(1) == [2, 4]
        assert d.units == (UNIT,) * 3
        for k, b in enumerate(bands):
            desc = d.descriptions[k]
            assert desc.startswith(b["name"] + ":")
            assert f"{b['center_um']:g} um" in desc and f"FWHM {b['fwhm_um']:g} um" in desc
            assert float(d.tags(k + 1)["wavelength"]) == b["center_um"]
            assert float(d.tags(k + 1)["fwhm"]) == b["fwhm_um"]
            assert d.tags(k + 1)["wavelength_units"] == "Micrometers"
            assert float(d.tags(k + 1, ns="IMAGERY")["CENTRAL_WAVELENGTH_UM"]) == b["center_um"]
        np.testing.assert_array_equal(d.read(), a)          # NaN where NaN, bit-equal elsewhere
    assert info["overviews"] == [[150, 260], [75, 130]] and not info["bigtiff"]


def test_cog_overviews_are_nan_aware_means(tmp_path):
    a = _cube(2, 301, 517, seed=1)          # odd sizes: the last row / column averages what exists
    path = tmp_path / "o.tif"
    cog.write_cog(path, a, _utm(a.shape[1:]), bands=_bands(2), unit=UNIT, nodata="nan")
    lv1 = _nanmean2(a)
    lv2 = _nanmean2(lv1)
    for level, want in ((0, lv1), (1, lv2)):
        with rasterio.open(path, OVERVIEW_LEVEL=level) as d:
            got = d.read()
            assert got.shape == want.shape
            np.testing.assert_allclose(got, want, rtol=2e-7, equal_nan=True)   # float32 rounding of the mean


def test_cog_bigtiff_and_unsigned_dn(tmp_path):
    dn = np.random.default_rng(2).integers(0, 4096, (4, 600, 300)).astype(np.uint16)
    path = tmp_path / "dn.tif"
    info = cog.write_cog(path, dn, _utm(dn.shape[1:]), bands=_bands(4), unit="DN", bigtiff=True)
    assert info["bigtiff"]
    assert open(path, "rb").read(4) == b"II+\x00"
    assert cogeo.cog_validate(str(path), strict=True)[0]
    with rasterio.open(path) as d:
        assert d.dtypes == ("uint16",) * 4 and d.nodata is None and d.units == ("DN",) * 4
        np.testing.assert_array_equal(d.read(), dn)
    with rasterio.open(path, OVERVIEW_LEVEL=0) as d:
        np.testing.assert_array_equal(d.read(), dn[:, ::2, ::2])


def test_cog_geographic_keys(tmp_path):
    a = _cube(1, 40, 60)
    g = cog.Georef(crs="EPSG:4326", epsg=4326, geographic=True, x_ul=-84.41375, y_ul=36.73291666666667,
                   sx=1 / 1200, sy=1 / 1200, shape=(40, 60), mode="dem_grid", note="test")
    path = tmp_path / "g.tif"
    cog.write_cog(path, a, g, bands=_bands(1), unit=UNIT, nodata="nan")
    with rasterio.open(path) as d:
        assert d.crs.to_epsg() == 4326
        assert d.transform.almost_equals(rasterio.Affine(1 / 1200, 0, -84.41375, 0, -1 / 1200, 36.73291666666667),
                                         precision=1e-15)


def test_envi_cube_read_by_spy_and_gdal(tmp_path):
    nb = 224
    a = _cube(nb, 20, 30, seed=3)
    bands = _bands(nb, c0=0.412, step=0.00913, fwhm=0.010)
    hdr = cog.write_envi(tmp_path / "c.img", a, _utm((20, 30)), bands=bands, unit=UNIT, nodata="nan",
                         description="test cube")
    assert hdr == tmp_path / "c.hdr"
    img = spectral.open_image(str(hdr))
    assert img.shape == (20, 30, nb)
    assert img.bands.centers == [b["center_um"] for b in bands]
    assert img.bands.bandwidths == [b["fwhm_um"] for b in bands]
    assert img.bands.band_unit == "Micrometers"
    assert img.metadata["band names"] == [b["name"] for b in bands]
    with pytest.warns(Warning):         # SPy warns that the cube holds NaN (the off-terrain nodata)
        cube = np.asarray(img.load())
    np.testing.assert_array_equal(np.moveaxis(cube, -1, 0), a)
    with rasterio.open(tmp_path / "c.img") as d:          # GDAL's ENVI driver
        assert d.crs.to_epsg() == 32616 and d.count == nb
        assert tuple(d.transform)[:6] == (30.0, 0.0, 500000.0, 0.0, -30.0, 4000000.0)
        assert float(d.tags(1)["wavelength"]) == bands[0]["center_um"]


def test_stac_footprint_equals_proj_and_item_validates(tmp_path):
    from rasterio.warp import transform as gdal_transform
    g = _utm((300, 520))
    geom, bbox = stac.wgs84_footprint(g)
    ring = np.array(geom["coordinates"][0])
    assert (ring[0] == ring[-1]).all()
    xs = [g.x_ul, g.x_ul + 520 * 30.0, g.x_ul + 520 * 30.0, g.x_ul]
    ys = [g.y_ul - 300 * 30.0, g.y_ul - 300 * 30.0, g.y_ul, g.y_ul]
    lon, lat = gdal_transform("EPSG:32616", "EPSG:4326", xs, ys)        # GDAL / PROJ
    for x, y in zip(lon, lat):
        assert np.min(np.hypot(ring[:, 0] - x, ring[:, 1] - y)) < 1e-8      # each corner on the outline
    assert bbox[0] <= min(lon) and bbox[2] >= max(lon) and bbox[1] <= min(lat) and bbox[3] >= max(lat)
    assert bbox[0] == pytest.approx(min(lon), abs=1e-4) and bbox[3] == pytest.approx(max(lat), abs=1e-4)
    doc = stac.item(item_id="x-1", assets={"cog": {"href": "r.tif", "roles": ["data"], "bands": True,
                                                   "georef": True},
                                           "json": {"href": "render.json", "roles": ["metadata"]}},
                    georef=g, bands=_bands(3), datetime_utc="2024-10-15T15:30:00Z",
                    created_utc="2026-01-01T00:00:00Z", scene={"hash": "ab" * 32, "name": "t"}, version="9.9")
    path = tmp_path / "item.json"
    path.write_text(json.dumps(doc))
    it = pystac.Item.from_file(str(path))
    assert stac.EO in it.validate() and stac.PROJ in it.validate()
    assert it.datetime.isoformat() == "2024-10-15T15:30:00+00:00"
    assert it.assets["cog"].extra_fields["proj:code"] == "EPSG:32616"
    assert it.assets["cog"].extra_fields["proj:transform"] == [30.0, 0.0, 500000.0, 0.0, -30.0, 4000000.0]
    assert [b["center_wavelength"] for b in it.properties["eo:bands"]] == [0.4, 0.41, 0.42]
    assert it.properties["ssmc:scene_hash"] == "ab" * 32 and it.properties["ssmc:version"] == "9.9"
    bad = dict(doc, properties={k: v for k, v in doc["properties"].items() if k != "datetime"})
    with pytest.raises(pystac.errors.STACValidationError):       # the validator does reject a bad Item
        pystac.validation.validate_dict(bad)


def test_stac_rfc3339():
    assert stac.rfc3339("2024-06-21T17:00:00Z") == "2024-06-21T17:00:00Z"
    assert stac.rfc3339("2024-06-21T19:00:00+02:00") == "2024-06-21T17:00:00Z"
    assert stac.rfc3339("2024-06-21T17:00:00") == "2024-06-21T17:00:00Z"
    assert stac.rfc3339(None) is None


def _dem(tmp_path, epsg=32616):
    """A projected DEM written by GDAL (rasterio), read by core.terrain.dem."""
    from ssmc_addon.core.terrain.dem import read_dem
    z = (100.0 + np.add.outer(np.arange(50.0), np.arange(70.0))).astype(np.float32)
    p = tmp_path / "dem.tif"
    with rasterio.open(p, "w", driver="GTiff", width=70, height=50, count=1, dtype="float32",
                       crs=f"EPSG:{epsg}", transform=rasterio.Affine(10.0, 0, 600000.0, 0, -10.0, 3800000.0)) as d:
        d.write(z, 1)
    return read_dem(p), p


def test_ortho_georef_projected_dem_from_gdal_bounds(tmp_path):
    dem, p = _dem(tmp_path)
    with rasterio.open(p) as d:
        b = d.bounds
    cx, cy = (b.left + b.right) / 2, (b.bottom + b.top) / 2     # local (0, 0): the grid's centre (docs/terrain.md)
    cam = {"projection": "orthographic", "view_zenith_deg": 0.0, "gsd_m": 7.5, "target_m": [12.0, -4.0, 150.0],
           "resolution_px": [40, 30]}
    g, why = cog.ortho_georef(dem, cam)
    assert g.mode == "image_grid" and g.epsg == 32616 and "EPSG:32616" in why
    assert g.shape == (30, 40) and g.sx == g.sy == 7.5
    assert g.x_ul == pytest.approx(cx + 12.0 - 20 * 7.5, abs=1e-6)
    assert g.y_ul == pytest.approx(cy - 4.0 + 15 * 7.5, abs=1e-6)
    for bad, word in (({"projection": "perspective"}, "perspective"), ({"view_zenith_deg": 20.0}, "off-nadir")):
        g2, why2 = cog.ortho_georef(dem, dict(cam, **bad))
        assert g2 is None and word in why2


def test_ortho_georef_geographic_dem_is_the_dem_grid(tmp_path):
    """A lon/lat DEM: the GeoTIFF is on the DEM's own grid; each cell's pixel is the one containing the
    cell centre projected by PROJ onto the mesh's local transverse Mercator (tile centre, WGS84)."""
    import pyproj

    from ssmc_addon.core.terrain.dem import read_dem
    nx, ny, s = 60, 48, 1 / 1200
    p = tmp_path / "geo.tif"
    tr = rasterio.Affine(s, 0, -84.4, 0, -s, 36.7)
    with rasterio.open(p, "w", driver="GTiff", width=nx, height=ny, count=1, dtype="float32", crs="EPSG:4326",
                       transform=tr) as d:
        d.write(np.full((ny, nx), 300.0, np.float32), 1)
    dem = read_dem(p)
    gsd, W, H = 150.0, 30, 28
    cam = {"projection": "orthographic", "view_zenith_deg": 0.0, "gsd_m": gsd, "target_m": [10.0, 20.0, 300.0],
           "resolution_px": [W, H]}
    g, _why = cog.ortho_georef(dem, cam)
    assert g.mode == "dem_grid" and g.epsg == 4326 and g.shape == (ny, nx)
    assert tuple(g.transform) == pytest.approx((s, 0.0, -84.4, 0.0, -s, 36.7), abs=1e-12)
    lon0, lat0 = -84.4 + s * (nx - 1) / 2 + s / 2, 36.7 - s * (ny - 1) / 2 - s / 2
    tm = pyproj.Transformer.from_crs("EPSG:4326", f"+proj=tmerc +lat_0={lat0} +lon_0={lon0} +k_0=1 +ellps=WGS84",
                                     always_xy=True)
    cols, rows = np.meshgrid(np.arange(nx) + 0.5, np.arange(ny) + 0.5)
    lon, lat = tr.c + tr.a * cols, tr.f + tr.e * rows
    x, y = tm.transform(lon, lat)
    c = np.floor((x - (10.0 - W * gsd / 2)) / gsd)
    r = np.floor(((20.0 + H * gsd / 2) - y) / gsd)
    inside = (c >= 0) & (c < W) & (r >= 0) & (r < H)
    img = np.arange(W * H, dtype=np.float32).reshape(1, H, W)
    got = g.sample(img, np.nan)[0]
    want = np.where(inside, img[0][np.where(inside, r, 0).astype(int), np.where(inside, c, 0).astype(int)], np.nan)
    assert inside.sum() > 100 and (~inside).sum() > 100
    np.testing.assert_array_equal(got, want)


def test_write_outputs_gis_set_and_render_json(tmp_path):
    """write_outputs with gis: the COG, ENVI cube (11 bands), DN COG + ENVI, STAC Item published with
    the EXR, recorded in render.json files; the COG equals the EXR's radiance channels."""
    from ssmc_addon.core.files.outputs import read_exr, write_outputs
    nb, H, W = 11, 20, 24
    bands = _bands(nb)
    rad = np.moveaxis(_cube(nb, H, W, seed=4), 0, -1)
    dn = np.random.default_rng(5).integers(0, 255, (H, W, nb)).astype(np.uint32)
    meta = {"format": "ssmc-render/1", "created_utc": "2026-12-24T09:00:00Z",
            "scene": {"name": "t", "hash": "cd" * 32, "file": "t.toml"}, "bands": bands,
            "versions": {"ssmc_addon": "0.0-test"}, "dn": {"bits": 8}}
    g = _utm((H, W))
    files = {"exr": "radiance.exr", "json": "render.json", "preview": "preview.png"}
    paths = write_outputs(tmp_path, files, radiance=rad, band_names=[b["name"] for b in bands], layers={},
                          metadata=meta, preview_rgb8=np.zeros((H, W, 3), np.uint8), dn=dn,
                          gis={"georef": g, "reason": "test", "datetime_utc": "2024-10-15T15:30:00Z"})
    names = sorted(p.name for p in tmp_path.iterdir())
    assert names == sorted(["radiance.exr", "render.json", "preview.png", "radiance.tif", "radiance.img",
                            "radiance.hdr", "radiance_dn.tif", "radiance_dn.img", "radiance_dn.hdr",
                            "render.stac.json"])
    assert sorted(p.name for p in paths.values()) == names
    m = json.loads((tmp_path / "render.json").read_text())
    assert sorted(m["files"].values()) == names
    ch, _h, _m = read_exr(tmp_path / "radiance.exr")
    with rasterio.open(tmp_path / "radiance.tif") as d:
        for k, b in enumerate(bands):
            np.testing.assert_array_equal(d.read(k + 1), ch[f"radiance.{b['name']}"])
    with rasterio.open(tmp_path / "radiance_dn.tif") as d:
        assert d.dtypes == ("uint16",) * nb          # 8-bit DN stored as uint16 (cog.dn_dtype)
        np.testing.assert_array_equal(d.read(), np.moveaxis(dn, -1, 0))
    for f in ("radiance.tif", "radiance_dn.tif"):
        assert cogeo.cog_validate(str(tmp_path / f), strict=True)[0]
    it = pystac.Item.from_file(str(tmp_path / "render.stac.json"))
    it.validate()
    assert sorted(a.href for a in it.assets.values()) == sorted("./" + n for n in names if n != "render.stac.json")
    assert it.assets["geotiff"].roles == ["data"] and it.assets["json"].roles == ["metadata"]
    assert it.assets["preview"].roles == ["overview"]
    img = spectral.open_image(str(tmp_path / "radiance.hdr"))
    assert img.bands.centers == [b["center_um"] for b in bands]


def test_output_names_too_long_for_the_gis_names_refused():
    """An EXR name of 198 bytes is plain, but its DN files (<stem>_dn.tif, 201 bytes) would not:
    refused by the scene's name check (before any render), naming the exr entry."""
    from ssmc_addon.core.files.outputs import check_output_names
    ok = {"exr": "r" * 193 + ".exr", "json": "render.json", "preview": "p.png"}      # stem 193: _dn.hdr 200 bytes
    assert check_output_names(ok) is None
    bad = dict(ok, exr="r" * 194 + ".exr")
    why = check_output_names(bad)
    assert why.startswith("exr:") and "_dn." in why and "longer than 200 bytes" in why
    why = check_output_names(dict(ok, json="j" * 192 + ".json"))                    # .stac.json: 202 bytes
    assert why.startswith("json:") and "stac" in why


def test_dem_without_crs_gets_a_georeferenced_cog_without_crs(tmp_path):
    """A DEM that states no CRS (.asc without .prj: "LOCAL"): the COG has the transform in its local
    metres and no CRS (GDAL: none or an engineering CS), the STAC Item no geometry and no proj:
    fields, and still validates; the flat plane (no georeference) gets no COG."""
    from ssmc_addon.core.terrain.dem import read_dem
    from ssmc_addon.core.render.renderplan import _flat_dem
    (tmp_path / "d.asc").write_text("ncols 4\nnrows 3\nxllcorner 1000\nyllcorner 2000\ncellsize 5\n"
                                    + "\n".join(" ".join(["1"] * 4) for _ in range(3)) + "\n")
    dem = read_dem(tmp_path / "d.asc")
    cam = {"projection": "orthographic", "view_zenith_deg": 0.0, "gsd_m": 2.5, "target_m": [0.0, 0.0, 1.0],
           "resolution_px": [8, 6]}
    g, why = cog.ortho_georef(dem, cam)
    assert g.epsg is None and g.crs == "LOCAL" and "LOCAL" in why
    assert (g.x_ul, g.y_ul) == (1010.0 - 10.0, 2007.5 + 7.5)   # grid centre (1010, 2007.5) -/+ half the image
    cog.write_cog(tmp_path / "r.tif", np.ones((1, 6, 8), np.float32), g, bands=_bands(1), unit=UNIT, nodata="nan")
    with rasterio.open(tmp_path / "r.tif") as d:
        assert d.crs is None or d.crs.to_epsg() is None
        assert tuple(d.transform)[:6] == (2.5, 0.0, 1000.0, 0.0, -2.5, 2015.0)
    doc = stac.item(item_id="l", assets={"cog": {"href": "r.tif", "roles": ["data"], "georef": True}}, georef=g,
                    bands=_bands(1), datetime_utc="2024-10-15T15:30:00Z")
    assert doc["geometry"] is None and "bbox" not in doc and "proj:code" not in doc["assets"]["cog"]
    pystac.validation.validate_dict(doc)
    g_flat, why_flat = cog.ortho_georef(_flat_dem(100.0), cam)
    assert g_flat is None and "flat" in why_flat


def test_envi_cube_without_georeference(tmp_path):
    """A perspective render's cube (no georeference): an ENVI header with the wavelengths and no map
    info, on the image's pixel grid."""
    a = _cube(12, 6, 9, seed=6)
    bands = _bands(12)
    hdr = cog.write_envi(tmp_path / "p.img", a, None, bands=bands, unit=UNIT, nodata="nan")
    text = hdr.read_text()
    assert "map info" not in text and "coordinate system string" not in text
    img = spectral.open_image(str(hdr))
    assert img.shape == (6, 9, 12) and img.bands.centers == [b["center_um"] for b in bands]
