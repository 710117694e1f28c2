"""Catalogue of bad terrain inputs (issue #12, items 6, 7, 8, 9, 15 (terrain), 17, 18): each one
through the real command line (`python -m ssmc_addon import-terrain ...`) exits 2 with one line
naming the file and the tag / header key / option, writes nothing, and leaves nothing behind: the
command runs in an empty working directory with TMPDIR pointing at a private empty folder, and the
input folder holds exactly the inputs afterwards. Every refusal here happens before bpy is imported
(the readers and argument checks run first), so these are core tests. The import of a compressed
DEM that now opens (item 18) and the CRS given for a key-less lon/lat GeoTIFF (item 15) build a
mesh: tests/blender/test_bad_inputs_terrain_import.py (with the warning an .asc without .prj
whose numbers look like degrees gets: metric local grids without .prj are common, so it is not
refused)."""
from __future__ import annotations

import importlib.metadata as md
import os
import re
import struct
import subprocess
import sys
import zipfile
import zlib
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from ssmc_addon.core.terrain import dem as D
from ssmc_addon.core.terrain import rasters

ROOT = Path(__file__).resolve().parents[2]

# GeoTIFF tags (GeoTIFF 1.1, OGC 19-008r4)
PIXEL_SCALE, TIEPOINT, TRANSFORM, GEOKEYS = 33550, 33922, 34264, 34735
PROJECTED_UTM16N = (1, 1, 0, 3, 1024, 0, 1, 1, 1025, 0, 1, 1, 3072, 0, 1, 32616)


def _tree(d: Path):
    return sorted(str(p.relative_to(d)) for p in d.rglob("*"))


def _cli(tmp_path, *args):
    """Run import-terrain in an empty cwd with a private TMPDIR; return (result, inputs before)."""
    cwd, private = tmp_path / "cwd", tmp_path / "private_tmp"
    cwd.mkdir(exist_ok=True)
    private.mkdir(exist_ok=True)
    env = dict(os.environ, PYTHONNOUSERSITE="1", PYTHONPATH=str(ROOT), TMPDIR=str(private),
               TMP=str(private), TEMP=str(private))
    before = _tree(tmp_path / "in")
    r = subprocess.run([sys.executable, "-m", "ssmc_addon", "import-terrain", *map(str, args)],
                       cwd=cwd, capture_output=True, text=True, env=env, timeout=300)
    return r, before


def _refused(tmp_path, args, *needles):
    """Exit 2, no traceback, the last stderr line is the one error line and names every needle;
    nothing written into the inputs' folder, the working directory or the temporary folder."""
    r, before = _cli(tmp_path, *args)
    assert r.returncode == 2, (r.returncode, r.stderr[-3000:])
    assert "Traceback" not in r.stderr, r.stderr[-3000:]
    last = r.stderr.strip().splitlines()[-1]
    assert last.startswith("ssmc_addon import-terrain: error: "), last
    for n in needles:
        assert n in last, (n, last)
    assert _tree(tmp_path / "in") == before
    assert _tree(tmp_path / "cwd") == [] and _tree(tmp_path / "private_tmp") == []
    return last


@pytest.fixture
def inp(tmp_path):
    d = tmp_path / "in"
    d.mkdir()
    return d


def _tiff(path, arr, extratags):
    import tifffile
    tifffile.imwrite(path, arr, extratags=[(c, t, len(v), v, True) for c, t, v in extratags],
                     photometric="minisblack", metadata=None)


def _z(ny=6, nx=8):
    return np.add.outer(np.arange(ny, dtype=np.float32), np.arange(nx, dtype=np.float32))


def _transform(sx, sy, tx, ty):
    return (sx, 0.0, 0.0, tx, 0.0, -sy, 0.0, ty, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0)


# ----------------------------------------------------------------------------------------------
# item 6: non-finite georeferencing, coordinates that overflow float32
# ----------------------------------------------------------------------------------------------
@pytest.mark.parametrize("case, tags, field", [
    ("nan_scale", [(TRANSFORM, 12, _transform(float("nan"), 10.0, 300000.0, 4e6))],
     "ModelTransformationTag"),
    ("inf_translation", [(TRANSFORM, 12, _transform(10.0, 10.0, float("inf"), 4e6))],
     "ModelTransformationTag"),
    ("nan_y_scale", [(TRANSFORM, 12, _transform(10.0, float("nan"), 300000.0, 4e6))],
     "ModelTransformationTag"),
    ("huge_transform_scale", [(TRANSFORM, 12, _transform(1e300, 10.0, 300000.0, 4e6))],
     "ModelTransformationTag"),
    ("huge_pixel_scale", [(PIXEL_SCALE, 12, (1e300, 1e300, 0.0)),
                          (TIEPOINT, 12, (0.0, 0.0, 0.0, 300000.0, 4e6, 0.0))], "ModelPixelScaleTag"),
    ("huge_tiepoint", [(PIXEL_SCALE, 12, (10.0, 10.0, 0.0)),
                       (TIEPOINT, 12, (0.0, 0.0, 0.0, 1e300, 4e6, 0.0))], "ModelTiepointTag"),
])
def test_geotiff_bad_georeference_is_refused(tmp_path, inp, case, tags, field):
    p = inp / f"{case}.tif"
    _tiff(p, _z(), [(GEOKEYS, 3, PROJECTED_UTM16N), *tags])
    _refused(tmp_path, (p, "--out", inp / "x.blend"), p.name, field)


@settings(max_examples=300, deadline=None)
@given(sx=st.floats(1e-300, 1e300), sy=st.floats(1e-300, 1e300),
       x0=st.floats(-1e300, 1e300), y0=st.floats(-1e300, 1e300),
       nx=st.integers(2, 64), ny=st.integers(2, 64), unit=st.sampled_from([1.0, 0.3048]))
def test_accepted_georeference_gives_finite_centred_float32_vertices(sx, sy, x0, y0, nx, ny, unit):
    """Property: whatever check_georeference accepts makes local coordinates that are finite in
    float32, centred on the tile to 1/500 of a sample, with the stated spacing."""
    from ssmc_addon.core.terrain import georef as G
    from ssmc_addon.errors import SSMCInputError
    try:
        G.check_georeference(file="f", x0=x0, y0=y0, sx=sx, sy=sy, ny=ny, nx=nx,
                             geographic=False, unit=unit)
    except SSMCInputError as e:
        assert e.field == "georeference"   # (no fields given) and one line
        return
    x, y, ps, _, _ = G.local_grid(crs="LOCAL", geographic=False, x0=x0, y0=y0, sx=sx, sy=sy,
                                  ny=ny, nx=nx, unit=unit)
    for a, s in ((x.ravel(), sx * unit), (y.ravel(), sy * unit)):
        assert np.isfinite(a.astype(np.float32)).all() and np.abs(a).max() <= G.MESH_COORD_LIMIT_M
        assert abs(a.mean()) <= 2e-3 * s
        assert np.allclose(np.abs(np.diff(a)), s, rtol=1e-9, atol=0.0)


@pytest.mark.parametrize("key, header", [
    ("cellsize", "xllcorner 0\nyllcorner 0\ncellsize 1e300\n"),
    ("dx", "xllcorner 0\nyllcorner 0\ndx 1e300\ndy 1\n"),
    ("xllcorner", "xllcorner 1e300\nyllcorner 0\ncellsize 1\n"),
    ("yllcenter", "xllcenter 0\nyllcenter -1e300\ncellsize 1\n"),
])
def test_asc_bad_georeference_is_refused(tmp_path, inp, key, header):
    p = inp / f"bad_{key}.asc"
    p.write_text("ncols 3\nnrows 3\n" + header + "1 2 3\n4 5 6\n7 8 9\n")
    _refused(tmp_path, (p, "--out", inp / "x.blend"), p.name, key)


# ----------------------------------------------------------------------------------------------
# item 7: class-map codes above 32767 (Blender's Material.pass_index range) even with --no-code-check
# ----------------------------------------------------------------------------------------------
def test_classmap_code_above_pass_index_range_is_refused(tmp_path, inp):
    dem, cm = inp / "dem.tif", inp / "cm.tif"
    rasters.write_geotiff(dem, _z(), x_ul=300000.0, y_ul=4000060.0, sx=10.0, sy=10.0, epsg=32616)
    codes = np.full((6, 8), 4, np.uint16)
    codes[:2, :3] = 40000
    rasters.write_geotiff(cm, codes, x_ul=300000.0, y_ul=4000060.0, sx=10.0, sy=10.0, epsg=32616)
    last = _refused(tmp_path, (dem, "--classmap", cm, "--out", inp / "x.blend", "--no-code-check"),
                    "cm.tif", "codes", "40000 (6 px)", "32767")
    assert "pass_index" in last


# ----------------------------------------------------------------------------------------------
# item 8: declared sizes above the memory budget are refused before decoding
# ----------------------------------------------------------------------------------------------
def _png_chunk(t, b):
    return struct.pack(">I", len(b)) + t + b + struct.pack(">I", zlib.crc32(t + b))


def test_png_declaring_30000_squared_is_refused_before_decoding(tmp_path, inp):
    p = inp / "bomb.png"
    raw = zlib.compressobj(9)
    row = b"\x00" + bytes(2 * 30000)
    body = b"".join(raw.compress(row) for _ in range(200)) + raw.flush()  # a few rows of the stream
    p.write_bytes(b"\x89PNG\r\n\x1a\n"
                  + _png_chunk(b"IHDR", struct.pack(">IIBBBBB", 30000, 30000, 16, 0, 0, 0, 0))
                  + _png_chunk(b"IDAT", body) + _png_chunk(b"IEND", b""))
    last = _refused(tmp_path, (p, "--out", inp / "x.blend", "--pixel-size", "1", "--z-scale", "0.01"),
                    "bomb.png", "IHDR", "30000 x 30000", "--max-samples")
    assert "GB" in last


def _patch_tiff_size(path, ny, nx):
    """Rewrite ImageWidth / ImageLength of a little-endian classic TIFF's first IFD in place."""
    b = bytearray(path.read_bytes())
    assert b[:4] == b"II*\x00"
    ifd = struct.unpack_from("<I", b, 4)[0]
    for k in range(struct.unpack_from("<H", b, ifd)[0]):
        e = ifd + 2 + 12 * k
        tag, typ = struct.unpack_from("<HH", b, e)
        if tag in (256, 257):
            val = nx if tag == 256 else ny
            if typ == 3:
                struct.pack_into("<HH", b, e + 8, val, 0)
            else:
                struct.pack_into("<I", b, e + 8, val)
    path.write_bytes(bytes(b))


def test_geotiff_declaring_a_huge_grid_is_refused_before_decoding(tmp_path, inp):
    p = inp / "huge.tif"
    _tiff(p, np.zeros((2, 2), np.uint8), [(GEOKEYS, 3, PROJECTED_UTM16N),
                                          (PIXEL_SCALE, 12, (1.0, 1.0, 0.0)),
                                          (TIEPOINT, 12, (0.0, 0.0, 0.0, 300000.0, 4e6, 0.0))])
    _patch_tiff_size(p, 20000, 20000)
    _refused(tmp_path, (p, "--out", inp / "x.blend"), "huge.tif", "ImageLength", "20000 x 20000",
             "--max-samples")


def test_asc_declaring_a_huge_grid_is_refused_before_parsing(tmp_path, inp):
    p = inp / "huge.asc"
    p.write_text("ncols 100000\nnrows 100000\nxllcorner 0\nyllcorner 0\ncellsize 1\n1 2 3 4\n")
    _refused(tmp_path, (p, "--out", inp / "x.blend"), "huge.asc", "nrows", "100000 x 100000",
             "--max-samples")


def _npy_header(shape, dtype="<f8"):
    h = repr({"descr": dtype, "fortran_order": False, "shape": shape}).encode("latin1")
    h += b" " * (63 - (len(h) + 10) % 64) + b"\n"
    return b"\x93NUMPY\x01\x00" + struct.pack("<H", len(h)) + h


def test_npz_declaring_a_huge_grid_is_refused_before_loading(tmp_path, inp):
    p = inp / "huge.npz"
    with zipfile.ZipFile(p, "w", zipfile.ZIP_DEFLATED) as z:
        z.writestr("elevation.npy", _npy_header((30000, 30000)) + bytes(1 << 16))
        for k, v in dict(dx=1e-3, dy=1e-3, xmin=0.0, xmax=30.0, ymin=30.0, ymax=0.0).items():
            z.writestr(f"{k}.npy", _npy_header(()) + struct.pack("<d", v))
    _refused(tmp_path, (p, "--out", inp / "x.blend"), "huge.npz", "elevation",
             "30000 x 30000", "--max-samples")


def test_classmap_declaring_a_huge_grid_is_refused(tmp_path, inp):
    dem, cm = inp / "dem.tif", inp / "cm.png"
    rasters.write_geotiff(dem, _z(), x_ul=300000.0, y_ul=4000060.0, sx=10.0, sy=10.0, epsg=32616)
    cm.write_bytes(b"\x89PNG\r\n\x1a\n"
                   + _png_chunk(b"IHDR", struct.pack(">IIBBBBB", 40000, 40000, 8, 0, 0, 0, 0))
                   + _png_chunk(b"IDAT", zlib.compress(b"\x00" * 100)) + _png_chunk(b"IEND", b""))
    _refused(tmp_path, (dem, "--classmap", cm, "--out", inp / "x.blend", "--no-code-check"),
             "cm.png", "IHDR", "--max-samples")


def test_max_samples_must_be_a_positive_integer(tmp_path, inp):
    dem = inp / "dem.tif"
    rasters.write_geotiff(dem, _z(), x_ul=300000.0, y_ul=4000060.0, sx=10.0, sy=10.0, epsg=32616)
    _refused(tmp_path, (dem, "--out", inp / "x.blend", "--max-samples", "0"), "--max-samples",
             "positive")


def test_budget_is_exact_overridable_and_png_inflation_stops_at_the_declared_size(tmp_path):
    from ssmc_addon.errors import SSMCInputError
    dem = tmp_path / "dem.tif"
    rasters.write_geotiff(dem, _z(), x_ul=300000.0, y_ul=4000060.0, sx=10.0, sy=10.0, epsg=32616)
    with pytest.raises(SSMCInputError, match="6 x 8 = 48 samples") as e:
        D.read_dem(dem, max_samples=47)
    assert e.value.field == "ImageLength x ImageWidth"
    assert D.read_dem(dem, max_samples=48).shape == (6, 8)
    with pytest.raises(SSMCInputError, match="positive integer"):
        D.read_dem(dem, max_samples=0)
    p = tmp_path / "over.png"          # IHDR 4 x 4, 8 bit; the stream inflates to 10 MB
    p.write_bytes(b"\x89PNG\r\n\x1a\n"
                  + _png_chunk(b"IHDR", struct.pack(">IIBBBBB", 4, 4, 8, 0, 0, 0, 0))
                  + _png_chunk(b"IDAT", zlib.compress(bytes(10 << 20)))
                  + _png_chunk(b"IEND", b""))
    with pytest.raises(SSMCInputError, match="more than the 20 bytes its IHDR"):
        rasters.read_png(p)


# ----------------------------------------------------------------------------------------------
# item 9: --out names an existing directory
# ----------------------------------------------------------------------------------------------
def test_out_is_an_existing_directory(tmp_path, inp):
    dem = inp / "dem.tif"
    rasters.write_geotiff(dem, _z(), x_ul=300000.0, y_ul=4000060.0, sx=10.0, sy=10.0, epsg=32616)
    out = inp / "x.blend"
    out.mkdir()
    (out / "keep.txt").write_text("mine")
    _refused(tmp_path, (dem, "--out", out, "--overwrite"), "x.blend", "--out", "directory")
    assert (out / "keep.txt").read_text() == "mine"


# ----------------------------------------------------------------------------------------------
# item 15 (terrain): --z-scale overflow; lon/lat numbers without a CRS
# ----------------------------------------------------------------------------------------------
@pytest.mark.parametrize("opt, value", [("--z-scale", "1e308"), ("--z-scale", "1e38"),
                                        ("--z-offset", "1e39")])
def test_z_scale_overflow_names_the_option(tmp_path, inp, opt, value):
    dem = inp / "dem.tif"
    rasters.write_geotiff(dem, _z() + 3.0, x_ul=300000.0, y_ul=4000060.0, sx=10.0, sy=10.0, epsg=32616)
    last = _refused(tmp_path, (dem, "--out", inp / "x.blend", opt, value), "dem.tif", opt)
    assert "overflow" in last and "2x2 block" not in last


def test_lonlat_pixel_scale_without_geokeys_is_refused(tmp_path, inp):
    p = inp / "nokeys.tif"
    _tiff(p, _z(), [(PIXEL_SCALE, 12, (1 / 3600, 1 / 3600, 0.0)),
                    (TIEPOINT, 12, (0.0, 0.0, 0.0, -84.25, 36.59, 0.0))])
    _refused(tmp_path, (p, "--out", inp / "x.blend"), "nokeys.tif", "GeoKeyDirectoryTag",
             "--crs")


# ----------------------------------------------------------------------------------------------
# item 18: compressed DEM products open (value-exact, georeference read, overviews ignored)
# ----------------------------------------------------------------------------------------------
def _lonlat_keys():
    return (1, 1, 0, 3, 1024, 0, 1, 2, 1025, 0, 1, 1, 2048, 0, 1, 4326)


def _product(path, arr, *, geographic, **kw):
    """A GeoTIFF as DEM products are distributed, written with tifffile + imagecodecs."""
    import tifffile
    keys = _lonlat_keys() if geographic else PROJECTED_UTM16N
    sx = 1 / 3600 if geographic else 1.0
    x_ul, y_ul = (-84.5, 36.75) if geographic else (400000.0, 4100000.0)
    tags = [(PIXEL_SCALE, 12, 3, (sx, sx, 0.0), True),
            (TIEPOINT, 12, 6, (0.0, 0.0, 0.0, x_ul, y_ul, 0.0), True),
            (GEOKEYS, 3, len(keys), keys, True)]
    levels = kw.pop("overviews", 0)
    with tifffile.TiffWriter(path) as tw:
        tw.write(arr, extratags=tags, photometric="minisblack", metadata=None, **kw)
        # cloud-optimised layout (GDAL COG): the full-resolution IFD first, then one IFD per
        # overview (NewSubfileType 1 = reduced resolution), tiled like it; decoy values
        for k in range(1, levels + 1):
            tw.write(np.full(arr[::2 ** k, ::2 ** k].shape, -1, arr.dtype),
                     subfiletype=1, photometric="minisblack", metadata=None, **kw)
    return x_ul, y_ul, sx


@pytest.mark.parametrize("kind", ["deflate_pred3_float32_tiled", "lzw_pred2_int16",
                                  "cog_deflate_pred3_overviews"])
def test_compressed_dem_products_read_value_exact(tmp_path, kind):
    rng = np.random.default_rng(7)
    if kind == "lzw_pred2_int16":
        a = rng.integers(-400, 4000, size=(300, 260)).astype(np.int16)
        kw = dict(compression="lzw", predictor=2)
    else:
        a = (rng.standard_normal((300, 260)) * 300 + 1000).astype(np.float32)
        a[5, 7] = np.nan
        kw = dict(compression="zlib", predictor=3, tile=(128, 128))
    if kind.startswith("cog"):
        kw["overviews"] = 2
    p = tmp_path / f"{kind}.tif"
    x_ul, y_ul, sx = _product(p, a, geographic=kind != "lzw_pred2_int16", **kw)
    d = D.read_dem(p)
    np.testing.assert_array_equal(d.elevation_m, a.astype(np.float64))   # NaN == NaN here
    assert d.shape == (300, 260)
    assert d.georef["first_centre_src"] == pytest.approx([x_ul + sx / 2, y_ul - sx / 2], abs=1e-12)
    assert d.georef["pixel_size_src"] == pytest.approx([sx, sx], rel=1e-15)
    if kind == "lzw_pred2_int16":
        assert d.crs == "EPSG:32616" and d.pixel_size_m == (1.0, 1.0)
    else:
        assert d.crs == "EPSG:4326" and d.geographic
        assert d.pixel_size_m[1] == pytest.approx(30.8, rel=0.01)   # 1 arc-second of latitude


# ----------------------------------------------------------------------------------------------
# item 17: every installed package of both series is pinned, test-only ones marked
# ----------------------------------------------------------------------------------------------
def _norm(n):
    return re.sub(r"[-_.]+", "-", n).lower()


def test_requirements_pin_every_installed_distribution():
    series = "current" if sys.version_info[:2] >= (3, 13) else "lts"
    text = (ROOT / "requirements" / f"{series}.txt").read_text()
    pins, section = {}, "runtime"
    for line in text.splitlines():
        if line.startswith("#") and "test" in line.lower() and "only" in line.lower():
            section = "test"
        s = line.split("#", 1)[0].strip()
        if s:
            name, _, ver = s.partition("==")
            assert ver, f"requirements/{series}.txt: {s!r} is not pinned with =="
            pins[_norm(name)] = (ver, section)
    installed = {_norm(d.metadata["Name"]): d.version for d in md.distributions()}
    for tool in ("pip", "setuptools", "wheel"):
        installed.pop(tool, None)
    missing = {n: v for n, v in installed.items() if n not in pins}
    assert not missing, f"requirements/{series}.txt does not pin {missing}"
    wrong = {n: (pins[n][0], v) for n, v in installed.items() if pins[n][0] != v}
    assert not wrong, f"pinned != installed: {wrong}"
    for n in ("pytest", "hypothesis", "pvlib", "earthlib", "pandas"):
        assert pins[n][1] == "test", f"{n} is test-only and must be listed under the test comment"
    for n in ("bpy", "numpy", "scipy", "tifffile", "imagecodecs"):
        assert pins[n][1] == "runtime", n
