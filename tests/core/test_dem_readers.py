"""DEM readers: round trips for every format and dtype, georeference, orientation, nodata, bad input."""
import struct
import zlib

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from ssmc_addon.core.terrain import dem as D
from ssmc_addon.core.terrain import rasters
from ssmc_addon.errors import SSMCInputError

DTYPES = ["int16", "uint16", "int32", "float32", "float64"]


def _grid(dtype, ny=13, nx=17, seed=0):
    rng = np.random.default_rng(seed)
    a = rng.integers(0, 3000, size=(ny, nx))
    return a.astype(dtype) if np.dtype(dtype).kind != "f" else (a + 0.25).astype(dtype)


# ------------------------------------------------------------------ GeoTIFF
@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("layout", ["strips", "tiles", "tiles+deflate"])
def test_geotiff_roundtrip(tmp_path, dtype, layout):
    ny, nx = (40, 48) if layout.startswith("tiles") else (13, 17)
    a = _grid(dtype, ny, nx)
    p = tmp_path / f"d_{dtype}.tif"
    rasters.write_geotiff(p, a, x_ul=500000.0, y_ul=4100000.0, sx=2.0, sy=3.0, epsg=32616,
                    tile=(16, 16) if layout.startswith("tiles") else None,
                    compression="zlib" if "deflate" in layout else None)
    d = D.read_dem(p)
    assert d.elevation_m.dtype == np.float64
    np.testing.assert_array_equal(d.elevation_m, a.astype(np.float64))
    assert d.crs == "EPSG:32616" and not d.geographic
    assert d.pixel_size_m == (2.0, 3.0)
    # tile centre in the CRS; the first sample's centre is half a pixel inside the corner
    cx, cy = 500000.0 + 2.0 * nx / 2, 4100000.0 - 3.0 * ny / 2
    assert d.origin == pytest.approx((cx, cy), abs=1e-9)
    X, Y = d.xy()
    assert X[0, 0] == pytest.approx(500001.0 - cx) and Y[0, 0] == pytest.approx(4099998.5 - cy)
    assert X[0, 1] - X[0, 0] == pytest.approx(2.0) and Y[1, 0] - Y[0, 0] == pytest.approx(-3.0)
    assert d.georef["sha256"] and d.georef["format"] == "tif"


def test_geotiff_nodata_pixel_is_point_and_feet(tmp_path):
    a = _grid("int16")
    a[2, 3] = -9999
    p = tmp_path / "ft.tif"
    rasters.write_geotiff(p, a, x_ul=1000.0, y_ul=2000.0, sx=10.0, sy=10.0, epsg=2264, nodata=-9999,
                    pixel_is_point=True, linear_unit=9002)
    d = D.read_dem(p)
    assert np.isnan(d.elevation_m[2, 3]) and np.isfinite(d.elevation_m).sum() == a.size - 1
    assert d.pixel_size_m == pytest.approx((3.048, 3.048))
    X, Y = d.xy()
    # PixelIsPoint: the tiepoint is the first sample's centre
    assert d.georef["first_centre_src"] == [1000.0, 2000.0]
    assert X[0, 1] - X[0, 0] == pytest.approx(3.048)


def test_geotiff_geographic_is_projected(tmp_path):
    a = _grid("float32", 20, 30)
    p = tmp_path / "geo.tif"
    rasters.write_geotiff(p, a, x_ul=-84.4, y_ul=36.7, sx=1 / 1200, sy=1 / 1200, geographic=True)
    d = D.read_dem(p)
    assert d.geographic and d.crs == "EPSG:4326"
    assert d.x_m.shape == (20, 30) and "+proj=tmerc" in d.local_crs
    assert abs(d.pixel_size_m[1] - 92.5) < 0.5


def test_geotiff_multiband_selects_band(tmp_path):
    import tifffile
    a = np.stack([_grid("int16"), _grid("int16", seed=1)], axis=-1)
    p = tmp_path / "mb.tif"
    tifffile.imwrite(p, a, photometric="minisblack", planarconfig="contig", extratags=[
        (33550, 12, 3, (1.0, 1.0, 0.0), True), (33922, 12, 6, (0, 0, 0, 0.0, 0.0, 0), True)])
    np.testing.assert_array_equal(D.read_dem(p, band=1).elevation_m, a[..., 1])
    with pytest.raises(SSMCInputError, match="band"):
        D.read_dem(p, band=5)


# ------------------------------------------------------------------ ESRI ASCII
@pytest.mark.parametrize("dtype", ["int16", "float64"])
def test_asc_roundtrip(tmp_path, dtype):
    a = _grid(dtype)
    a_f = a.astype(np.float64)
    a_f[0, 0] = np.nan
    p = tmp_path / "g.asc"
    rasters.write_asc(p, a_f, xllcorner=100.0, yllcorner=200.0, cellsize=5.0, nodata_value=-9999,
                fmt="%.17g")
    d = D.read_dem(p)
    np.testing.assert_array_equal(d.elevation_m, a_f)
    ny, nx = a.shape
    assert d.origin == pytest.approx((100 + 5 * nx / 2, 200 + 5 * ny / 2))
    X, Y = d.xy()
    # first row is the NORTHERN row: its centre is at yll + (ny - 0.5) cell
    assert Y[0, 0] + d.origin[1] == pytest.approx(200 + 5 * (ny - 0.5))
    assert X[0, 0] + d.origin[0] == pytest.approx(102.5)
    assert "warning" in d.georef   # no .prj: projected metres assumed, and said so


def test_asc_center_header_and_prj(tmp_path):
    p = tmp_path / "c.asc"
    p.write_text("ncols 3\nnrows 2\nxllcenter -84.0\nyllcenter 36.0\ncellsize 0.001\n"
                 "1 2 3\n4 5 6\n")
    # the ESRI WKT 1 of WGS84 as ArcGIS writes it in a .prj
    (tmp_path / "c.prj").write_text('GEOGCS["GCS_WGS_1984",DATUM["D_WGS_1984",SPHEROID["WGS_1984",'
                                    '6378137.0,298.257223563]],PRIMEM["Greenwich",0.0],'
                                    'UNIT["Degree",0.0174532925199433]]')
    d = D.read_dem(p)
    assert d.geographic and d.crs == "GCS_WGS_1984"
    assert d.georef["first_centre_src"] == pytest.approx([-84.0, 36.001])
    # a WKT PROJ cannot parse (no ellipsoid) is refused naming the .prj (issue #25 item 10)
    (tmp_path / "c.prj").write_text('GEOGCS["GCS_WGS_1984",DATUM["D_WGS_1984"]]')
    with pytest.raises(SSMCInputError, match="PROJ cannot parse") as e:
        D.read_dem(p)
    assert e.value.file.endswith("c.prj") and e.value.field == ".prj (WKT)"


# ------------------------------------------------------------------ npz (matplotlib layout)
def test_npz_real_jacksboro_orientation():
    import matplotlib, os
    p = os.path.join(matplotlib.get_data_path(), "sample_data", "jacksboro_fault_dem.npz")
    raw = np.load(p)
    d = D.read_dem(p)
    # rows are kept as stored: row 0 = the file's first row = the north edge (its `ymin` key)
    np.testing.assert_array_equal(d.elevation_m, raw["elevation"].astype(np.float64))
    assert float(raw["ymin"]) > float(raw["ymax"])
    assert d.georef["first_centre_src"][1] == pytest.approx(float(raw["ymin"]) - float(raw["dy"]) / 2)


def test_npz_south_first_layout_is_flipped(tmp_path):
    z = _grid("int16", 10, 12)
    dx = dy = 0.001
    p1, p2 = tmp_path / "n.npz", tmp_path / "s.npz"
    np.savez(p1, elevation=z, dx=dx, dy=dy, xmin=10.0, xmax=10.012, ymin=45.01, ymax=45.0)
    np.savez(p2, elevation=z[::-1], dx=dx, dy=dy, xmin=10.0, xmax=10.012, ymin=45.0, ymax=45.01)
    a, b = D.read_dem(p1), D.read_dem(p2)
    np.testing.assert_array_equal(a.elevation_m, b.elevation_m)
    np.testing.assert_allclose(a.xy()[1], b.xy()[1], atol=1e-6)


# ------------------------------------------------------------------ PNG
def _png_with_filters(arr, filters):
    """Independent encoder: every row filtered with the given PNG filter type (RFC 2083 6)."""
    depth = 16 if arr.dtype == np.uint16 else 8
    bpp = depth // 8
    h, w = arr.shape
    raw = arr.astype(">u2").tobytes() if depth == 16 else arr.tobytes()
    stride = w * bpp
    out = bytearray()
    prev = bytes(stride)
    for r in range(h):
        line = raw[r * stride:(r + 1) * stride]
        f = filters[r % len(filters)]
        enc = bytearray(stride)
        for i in range(stride):
            a = line[i - bpp] if i >= bpp else 0
            b = prev[i]
            c = prev[i - bpp] if i >= bpp else 0
            if f == 0:
                pred = 0
            elif f == 1:
                pred = a
            elif f == 2:
                pred = b
            elif f == 3:
                pred = (a + b) // 2
            else:
                p = a + b - c
                pa, pb, pc = abs(p - a), abs(p - b), abs(p - c)
                pred = a if pa <= pb and pa <= pc else (b if pb <= pc else c)
            enc[i] = (line[i] - pred) & 0xFF
        out += bytes([f]) + enc
        prev = line

    def chunk(t, b):
        return struct.pack(">I", len(b)) + t + b + struct.pack(">I", zlib.crc32(t + b))
    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, depth, 0, 0, 0, 0))
            + chunk(b"IDAT", zlib.compress(bytes(out))) + chunk(b"IEND", b""))


@pytest.mark.parametrize("dtype", ["uint16", "uint8"])
@pytest.mark.parametrize("shape", [(11, 9), (5, 6), (40, 23)])   # wavefront and row-by-row paths
def test_png_all_filters_roundtrip(tmp_path, dtype, shape):
    rng = np.random.default_rng(3)
    a = rng.integers(0, np.iinfo(dtype).max, size=shape).astype(dtype)
    p = tmp_path / "h.png"
    p.write_bytes(_png_with_filters(a, [0, 1, 2, 3, 4]))
    got, depth = rasters.read_png(p)
    np.testing.assert_array_equal(got, a)
    for how in ("rows", "wavefront"):
        np.testing.assert_array_equal(rasters.read_png(p, unfilter=how)[0], a)
    d = D.read_dem(p, z_scale=0.01, z_offset_m=-100.0, pixel_size_m=2.0)
    np.testing.assert_allclose(d.elevation_m, a * 0.01 - 100.0)
    assert d.pixel_size_m == (2.0, 2.0)


def test_png_pillow_written_and_own_writer(tmp_path):
    from PIL import Image
    a = (np.add.outer(np.arange(50), np.arange(60)) * 97 % 65535).astype(np.uint16)
    p = tmp_path / "pil.png"
    Image.fromarray(a).save(p)      # pillow picks its own filters
    np.testing.assert_array_equal(rasters.read_png(p)[0], a)
    q = tmp_path / "own.png"
    rasters.write_png(q, a)
    np.testing.assert_array_equal(np.asarray(Image.open(q)), a)


def test_png_requires_scale_inputs(tmp_path):
    q = tmp_path / "own.png"
    rasters.write_png(q, np.ones((4, 4), np.uint16))
    with pytest.raises(SSMCInputError, match="pixel_size_m"):
        D.read_dem(q)
    with pytest.raises(SSMCInputError, match="pixel_size_m"):
        D.read_dem(q, pixel_size_m=-1.0)


# ------------------------------------------------------------------ nodata
def _asc_with_hole(tmp_path, all_nodata=False):
    a = np.arange(20.0).reshape(4, 5)
    a[1, 2] = np.nan
    if all_nodata:
        a[:] = np.nan
    p = tmp_path / "h.asc"
    rasters.write_asc(p, a, xllcorner=0.0, yllcorner=0.0, cellsize=1.0, nodata_value=-9999)
    return p, a


def test_nodata_modes(tmp_path):
    p, a = _asc_with_hole(tmp_path)
    hole = D.read_dem(p)
    assert np.isnan(hole.elevation_m[1, 2]) and hole.georef["nodata_count"] == 1
    filled = D.read_dem(p, nodata="fill")
    assert filled.filled[1, 2] and filled.filled.sum() == 1
    assert filled.elevation_m[1, 2] in (a[0, 2], a[2, 2], a[1, 1], a[1, 3])   # nearest sample
    with pytest.raises(SSMCInputError, match="1 of 20 samples are nodata"):
        D.read_dem(p, nodata="error")
    with pytest.raises(SSMCInputError, match="nodata"):
        D.read_dem(p, nodata="zero")


def test_nodata_is_never_zero_and_nan_is_nodata(tmp_path):
    a = np.full((5, 5), 100.0, np.float32)
    a[2, 2] = np.nan
    p = tmp_path / "nan.tif"
    rasters.write_geotiff(p, a, x_ul=0.0, y_ul=5.0, sx=1.0, sy=1.0, epsg=32616)
    d = D.read_dem(p)
    assert np.isnan(d.elevation_m[2, 2]) and not (d.elevation_m == 0).any()


def test_all_nodata_and_inf(tmp_path):
    p, _ = _asc_with_hole(tmp_path, all_nodata=True)
    with pytest.raises(SSMCInputError, match="every sample is nodata") as e:
        D.read_dem(p)
    assert str(p) in str(e.value)
    a = np.full((4, 4), 1.0)
    a[0, 0] = np.inf
    q = tmp_path / "inf.tif"
    rasters.write_geotiff(q, a, x_ul=0.0, y_ul=4.0, sx=1.0, sy=1.0)
    with pytest.raises(SSMCInputError, match="Inf"):
        D.read_dem(q)


# ------------------------------------------------------------------ bad input: every error names the file
def _good_tif(tmp_path):
    p = tmp_path / "good.tif"
    rasters.write_geotiff(p, _grid("int16", 32, 32), x_ul=0.0, y_ul=32.0, sx=1.0, sy=1.0, epsg=32616)
    return p


def _bad_files(tmp_path):
    good = _good_tif(tmp_path).read_bytes()
    cases = {}
    cases["truncated.tif"] = good[: len(good) // 2]
    cases["garbage.tif"] = b"\x00\xff" * 500
    cases["empty.tif"] = b""
    corrupt = bytearray(good)
    corrupt[2:4] = b"\x00\x00"           # magic number 42 destroyed
    cases["corrupt.tif"] = bytes(corrupt)
    cases["negsize.asc"] = b"ncols 2\nnrows 2\nxllcorner 0\nyllcorner 0\ncellsize -1\n1 2\n3 4\n"
    cases["zerosize.asc"] = b"ncols 0\nnrows 2\nxllcorner 0\nyllcorner 0\ncellsize 1\n"
    cases["truncated.asc"] = b"ncols 3\nnrows 3\nxllcorner 0\nyllcorner 0\ncellsize 1\n1 2 3\n4 5\n"
    cases["word.asc"] = b"ncols 2\nnrows 2\nxllcorner 0\nyllcorner 0\ncellsize 1\n1 2\n3 x\n"
    cases["nanpix.asc"] = b"ncols 2\nnrows 2\nxllcorner 0\nyllcorner 0\ncellsize nan\n1 2\n3 4\n"
    cases["tiny.asc"] = b"ncols 1\nnrows 1\nxllcorner 0\nyllcorner 0\ncellsize 1\n1\n"
    cases["binary.asc"] = bytes(range(256))
    png = bytearray(_png_with_filters(np.ones((4, 4), np.uint16), [0]))
    cases["crc.png"] = bytes(png[:40]) + bytes([png[40] ^ 0xFF]) + bytes(png[41:])
    cases["truncated.png"] = bytes(png[:-20])
    cases["notpng.png"] = b"GIF89a" + bytes(50)
    cases["garbage.npz"] = b"PK\x03\x04" + bytes(100)
    return cases


def test_bad_files_raise_clear_errors(tmp_path):
    for name, data in _bad_files(tmp_path).items():
        p = tmp_path / name
        p.write_bytes(data)
        with pytest.raises(SSMCInputError) as e:
            D.read_dem(p, pixel_size_m=1.0 if name.endswith(".png") else None)
        assert str(p) in str(e.value), (name, str(e.value))


def test_negative_pixel_size_geotiff_and_npz(tmp_path):
    p = tmp_path / "neg.tif"
    rasters.write_geotiff(p, _grid("int16"), x_ul=0.0, y_ul=0.0, sx=1.0, sy=-1.0)
    with pytest.raises(SSMCInputError, match="ModelPixelScale"):
        D.read_dem(p)
    q = tmp_path / "neg.npz"
    np.savez(q, elevation=_grid("int16"), dx=-0.001, dy=0.001, xmin=0.0, xmax=0.017, ymin=1.0,
             ymax=0.987)
    with pytest.raises(SSMCInputError, match="dx"):
        D.read_dem(q)
    r = tmp_path / "extent.npz"
    np.savez(r, elevation=_grid("int16"), dx=0.001, dy=0.001, xmin=0.0, xmax=0.5, ymin=1.0,
             ymax=0.987)
    with pytest.raises(SSMCInputError, match="xmin/xmax"):
        D.read_dem(r)


def test_missing_and_unknown(tmp_path):
    with pytest.raises(SSMCInputError, match="no such file"):
        D.read_dem(tmp_path / "nope.tif")
    (tmp_path / "x.xyz").write_text("1")
    with pytest.raises(SSMCInputError, match="unknown DEM format"):
        D.read_dem(tmp_path / "x.xyz")


@settings(max_examples=25, deadline=None)
@given(ny=st.integers(2, 12), nx=st.integers(2, 12), seed=st.integers(0, 10 ** 6),
       cell=st.floats(0.01, 1000.0))
def test_asc_roundtrip_property(tmp_path_factory, ny, nx, seed, cell):
    rng = np.random.default_rng(seed)
    a = rng.normal(500, 300, size=(ny, nx))
    a[rng.random((ny, nx)) < 0.2] = np.nan
    if not np.isfinite(a).any():
        a[0, 0] = 1.0
    p = tmp_path_factory.mktemp("asc") / "p.asc"
    rasters.write_asc(p, a, xllcorner=0.0, yllcorner=0.0, cellsize=cell, nodata_value=-99999,
                fmt="%.17g")
    d = D.read_dem(p)
    np.testing.assert_array_equal(d.elevation_m, a)
    X, Y = d.xy()
    assert np.isfinite(X).all() and np.isfinite(Y).all()
    assert abs(X.mean()) < 1e-6 * cell * nx and abs(Y.mean()) < 1e-6 * cell * ny   # centred
