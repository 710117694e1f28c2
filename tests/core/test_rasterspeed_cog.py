"""Issue #30 (the raster pipeline's throughput): the COG's ZSTD codec ([output] cog_compression =
"zstd", core.files.cog.COG_COMPRESSION), a faster lossless codec that keeps the file a valid COG.

Expected values come from the field's tools: GDAL (rasterio) reads the file and names its codec,
rio-cogeo validates it (strict), and the pixels are numpy's input arrays, never the writer's."""
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import rasterio
from rio_cogeo import cogeo

from ssmc_addon.core.files import cog
from ssmc_addon.core.files.outputs import RADIANCE_UNIT
from ssmc_addon.errors import SSMCInputError
from tests.scaleout_scene import make_scene

ROOT = Path(__file__).resolve().parents[2]


def _georef(shape):
    return cog.Georef(crs="EPSG:32616", epsg=32616, geographic=False, x_ul=500000.0, y_ul=4000000.0, sx=1.0,
                      sy=1.0, shape=shape, mode="image_grid", note="test")


def _bands(n):
    return [{"name": f"B{k}", "center_um": 0.45 + 0.1 * k, "fwhm_um": 0.05} for k in range(n)]


@pytest.mark.parametrize("dtype", [np.float32, np.uint16])
def test_zstd_cog_is_valid_and_lossless(tmp_path, dtype):
    rng = np.random.default_rng(3)
    a = (rng.random((3, 300, 520)) * 80.0).astype(dtype)
    if dtype == np.float32:
        a[:, :5, :7] = np.nan
    path = tmp_path / "z.tif"
    info = cog.write_cog(path, a, _georef((300, 520)), bands=_bands(3), unit=RADIANCE_UNIT,
                         nodata="nan" if dtype == np.float32 else None, compression="zstd")
    assert info["compression"].startswith("zstd")
    ok, errors, warnings = cogeo.cog_validate(str(path), strict=True)
    assert ok and errors == [] and warnings == []
    with rasterio.open(path) as d:
        assert d.compression.name.lower() == "zstd"
        np.testing.assert_array_equal(d.read(), a)            # lossless, NaN where NaN
        assert d.overviews(1) == [2, 4]
    # the default stays DEFLATE (every reader)
    cog.write_cog(tmp_path / "d.tif", a, _georef((300, 520)), bands=_bands(3), unit=RADIANCE_UNIT)
    with rasterio.open(tmp_path / "d.tif") as d:
        assert d.compression.name.lower() == "deflate"


def test_unknown_cog_compression_refused(tmp_path):
    with pytest.raises(SSMCInputError) as ei:
        cog.write_cog(tmp_path / "x.tif", np.zeros((1, 8, 8), np.float32), _georef((8, 8)), bands=_bands(1),
                      unit=RADIANCE_UNIT, compression="lz4")
    assert ei.value.field == "cog_compression"
    assert not (tmp_path / "x.tif").exists()
    from ssmc_addon.core.render.scene import validate_scene
    with pytest.raises(SSMCInputError) as ei:
        validate_scene({"terrain": {"default_code": 1}, "sun": {"azimuth_deg": 100.0, "elevation_deg": 30.0},
                        "output": {"cog_compression": "lz4"}})
    assert ei.value.field == "cog_compression" and "[output]" in str(ei.value)


def test_render_cog_compression_zstd_same_pixels(tmp_path):
    """A raster render with [output] cog_compression = "zstd": GDAL reads a ZSTD COG with the very
    pixels of the DEFLATE render of the same scene; the scene hash is the same (lossless)."""
    outs = {}
    for codec in ("deflate", "zstd"):
        sc = make_scene(tmp_path / codec, n=40, extra=f'method = "auto"\n[output]\nproducts = ["cog"]\n'
                                                      f'cog_compression = "{codec}"\n')
        p = subprocess.run([sys.executable, "-m", "ssmc_addon", "render", str(sc), "--out", str(tmp_path / f"o_{codec}")],
                           cwd=ROOT, capture_output=True, text=True,
                           env={"PYTHONPATH": str(ROOT), "PATH": "/usr/bin:/bin", "PYTHONNOUSERSITE": "1"})
        assert p.returncode == 0, p.stderr[-2000:]
        meta = json.loads((tmp_path / f"o_{codec}" / "render.json").read_text())
        assert meta["gis"]["geotiff"]["compression"].startswith(codec)
        with rasterio.open(tmp_path / f"o_{codec}" / "radiance.tif") as d:
            assert d.compression.name.lower() == codec
            outs[codec] = (d.read(), meta["scene"]["hash"])
    assert np.array_equal(outs["deflate"][0], outs["zstd"][0], equal_nan=True)
    assert outs["deflate"][1] == outs["zstd"][1]
