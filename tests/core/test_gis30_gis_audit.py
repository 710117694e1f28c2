"""Issue #30, noticed and left alone, item 5: an audit of every GeoTIFF / COG the project writes for
a render and its classification: the untiled render's COG (raster method), the tiled render's
in-memory mosaic COG and its streamed GeoTIFF, classify's DEM-grid maps and the tiled classify's
image-grid TIFFs. Each is read back by GDAL (rasterio, the test-only oracle) for its CRS, geotransform,
nodata, band descriptions and units, and every STAC Item beside them validates with pystac (the
schemas it ships, offline) with proj:code / proj:shape / proj:transform equal to what GDAL reads.
What was missing (fixed, failing on main):
- classify's class_map.tif / confidence_map.tif / class_map_lambert.tif had no band description and
  no unit (GDAL_METADATA), and a lon/lat DEM's maps were written with projected GeoKeys; their CRS
  came only from a DEM CRS spelt "EPSG:n" (a WKT with an EPSG code or a CRS without one gave maps
  with no CRS at all; the latter is now refused before the classification, exit 2 naming the DEM
  and crs: core.files.cog.geotiff_epsg, as the imagery products already did);
- the tiled classify's class_image*.tif / confidence_image.tif had no band description or unit;
- the streamed mosaic took its EPSG code from a CRS spelt "EPSG:n" only (a WKT: no CRS keys) and
  said nothing of its georeference in render.json ("gis"), and its STAC Item lacked "ssmc:gis".
Expected values: the scene's own numbers (tests/scaleout_scene.py: UTM 16N, EPSG:32616, upper-left
corner (500000, 4000000) m, 1 m posts), not the code's."""
from __future__ import annotations

import json
import math
import os
import subprocess
import sys

import numpy as np
import pytest

from ssmc_addon.core.files.paths import ROOT_DIR
from tests.gis30_crs import custom_crs_scene
from tests.scaleout_scene import make_scene

import pystac  # noqa: E402  test-only oracles (requirements/*.txt): missing fails, never skips
import pystac.validation  # noqa: E402,F401
import rasterio  # noqa: E402

pytestmark = pytest.mark.slow
N = 64
RADIANCE_UNIT = "W m^-2 sr^-1 um^-1"
_STREAM = ("import sys\nfrom ssmc_addon.core.scale.rastertiles import run_tiled\n"
           "run_tiled(sys.argv[1], sys.argv[2], '2x2', local_workers=1, max_pixels=1000)\n")


def _run(*cmd):
    r = subprocess.run([sys.executable, *map(str, cmd)], capture_output=True, text=True,
                       env=dict(os.environ, PYTHONPATH=str(ROOT_DIR)), timeout=900)
    return r


@pytest.fixture(scope="module")
def sets(tmp_path_factory):
    d = tmp_path_factory.mktemp("audit")
    scene = make_scene(d / "s", n=N, extra='method = "raster"\n')
    cog_only = make_scene(d / "c", n=N, extra='method = "raster"\n[output]\nproducts = ["cog"]\n')
    jobs = {"render": ("-m", "ssmc_addon", "render", scene, "--out", d / "render"),
            "mosaic": ("-m", "ssmc_addon", "render", scene, "--out", d / "mosaic", "--tiles", "2x2",
                       "--local-workers", "1"),
            "streamed": ("-c", _STREAM, cog_only, d / "streamed")}
    for k, cmd in jobs.items():
        r = _run(*cmd)
        assert r.returncode == 0, (k, r.stderr)
    for k, extra in (("classify", ()), ("classify_tiled", ("--tiles", "2x2", "--local-workers", "1"))):
        r = _run("-m", "ssmc_addon", "classify", d / "render" / "radiance.exr", "--out", d / k, "--snr", "100", *extra)
        assert r.returncode == 0, (k, r.stderr)
    return d


def _check_georeferenced(path, *, units, descriptions, nodata):
    """CRS, transform, nodata, descriptions and units as GDAL reads them; returns (crs, shape, transform)."""
    with rasterio.open(path) as ds:
        assert ds.crs is not None and ds.crs.to_epsg() == 32616, path
        t = ds.transform
        assert (t.a, t.b, t.c, t.d, t.e, t.f) == (1.0, 0.0, 500000.0, 0.0, -1.0, 4000000.0), (path, t)
        assert (ds.width, ds.height) == (N, N)
        if nodata is None:
            assert ds.nodata is None, path
        elif isinstance(nodata, float) and math.isnan(nodata):
            assert ds.nodata is not None and math.isnan(ds.nodata), path
        else:
            assert ds.nodata == nodata, path
        assert list(ds.descriptions) == descriptions, path
        assert list(ds.units) == [units] * ds.count, path
        return ds.crs.to_epsg(), [ds.height, ds.width], list(ds.transform)[:6]


def _check_stac(item_path, georef_assets):
    """The Item validates (pystac, offline schemas) and every georeferenced asset's proj: fields are
    what GDAL reads from the file."""
    it = pystac.Item.from_file(str(item_path))
    it.validate()
    folder = item_path.parent
    assert {k for k, a in it.assets.items() if "proj:code" in a.extra_fields} == set(georef_assets)
    for k in georef_assets:
        a = it.assets[k]
        with rasterio.open(folder / a.href) as ds:
            assert a.extra_fields["proj:code"] == f"EPSG:{ds.crs.to_epsg()}"
            assert a.extra_fields["proj:shape"] == [ds.height, ds.width]
            assert a.extra_fields["proj:transform"] == list(ds.transform)[:6]
    return it


def _band_descriptions(folder):
    meta = json.loads((folder / "render.json").read_text())
    return [f"{b['name']}: centre {b['center_um']:.6g} um, FWHM {b['fwhm_um']:.6g} um" for b in meta["bands"]], meta


@pytest.mark.parametrize("kind", ["render", "mosaic", "streamed"])
def test_radiance_geotiffs_carry_crs_transform_nodata_descriptions_units(sets, kind):
    folder = sets / kind
    desc, meta = _band_descriptions(folder)
    assert len(desc) == 3
    _check_georeferenced(folder / "radiance.tif", units=RADIANCE_UNIT, descriptions=desc, nodata=float("nan"))
    it = _check_stac(folder / "render.stac.json", ["geotiff"])
    assert it.geometry is not None and it.properties.get("ssmc:gis")
    assert meta["gis"]["georef"]["crs"] == "EPSG:32616"


def test_classify_maps_carry_crs_transform_nodata_descriptions_units(sets):
    folder = sets / "classify"
    names = {"class_map.tif": ("code", -1.0), "confidence_map.tif": ("1", float("nan")),
             "class_map_lambert.tif": ("code", -1.0)}
    for name, (unit, nodata) in names.items():
        with rasterio.open(folder / name) as ds:
            (d,) = ds.descriptions
        assert d and ("class map" in d or "confidence" in d), (name, d)
        _check_georeferenced(folder / name, units=unit, descriptions=[d], nodata=nodata)
    _check_stac(folder / "summary.stac.json", ["class_map", "confidence_map", "class_map_lambert"]
                if "class_map" in json.loads((folder / "summary.stac.json").read_text())["assets"] else [])


def test_tiled_classify_tiffs_carry_nodata_descriptions_units(sets):
    """The tiled classify writes the image's pixel grid (not georeferenced: docs/scaleout.md), with
    nodata, a description and a unit for each."""
    folder = sets / "classify_tiled"
    for name, unit in (("class_image.tif", "code"), ("confidence_image.tif", "1"), ("class_image_lambert.tif", "code")):
        with rasterio.open(folder / name) as ds:
            assert ds.nodata is not None and ds.descriptions[0] and ds.units == (unit,), name
    it = pystac.Item.from_file(str(folder / "summary.stac.json"))
    it.validate()
    assert it.geometry is None


def test_classify_maps_refused_for_a_dem_crs_without_epsg_before_the_work(tmp_path):
    """A raster render of a DEM in a CRS with no EPSG code (tests/gis30_crs.py: no COG, its reason
    said); classify would write its DEM-grid maps with no CRS at all: exit 2 naming the DEM and crs
    before the classification, nothing written."""
    scene = custom_crs_scene(tmp_path / "s", extra='method = "raster"\n')
    r = _run("-m", "ssmc_addon", "render", scene, "--out", tmp_path / "render")
    assert r.returncode == 0, r.stderr
    assert not (tmp_path / "render" / "radiance.tif").exists()
    out = tmp_path / "k"
    r = _run("-m", "ssmc_addon", "classify", tmp_path / "render" / "radiance.exr", "--out", out, "--snr", "100")
    assert r.returncode == 2, r.stderr
    err = r.stderr.strip().splitlines()
    assert len(err) == 1 and str(tmp_path / "s" / "dem.tif") in err[0] and "field 'crs'" in err[0], r.stderr
    assert "EPSG" in err[0] and "ssmc classify: 32 x 32 px" not in r.stderr
    assert not out.exists()
