"""Issue #28 items 1, 3 and 6 audit, through the command (`python -m ssmc_addon imagery`): a
surface-reflectance stack (a multi-band GeoTIFF of reflectance factors with band names) with its
product metadata (a Landsat Collection 2 Level-2 MTL: REFLECTANCE_MULT 2.75e-5 / ADD -0.2 of GROUP
LEVEL2_SURFACE_REFLECTANCE_PARAMETERS; a Sentinel-2 L2A MTD_MSIL2A.xml + MTD_TL.xml: BOA_ADD_OFFSET
-1000, BOA_QUANTIFICATION_VALUE 10000) end to end; `--atmosphere` values overriding the model and
recorded; the products as GeoTIFFs on the DEM grid with CRS, geotransform, nodata, band
descriptions and units, read back with GDAL (rasterio, a test-only oracle).

The fixture is made here: a 90 x 90 DEM of 30 m posts (EPSG:32622) with hills of every aspect, a
class raster (left: vegetation, right: soil), and the stored integers of the reflectance factors
R = rho cos(i) / cos(z) (Lambertian on the slopes, as a flat-terrain surface-reflectance product
gives them), with the cos(i) from the DEM's normals by hand (numpy.gradient). Expected values are
the inverse of the stated scale and offset applied by hand to the stored integers."""
from __future__ import annotations

import json
import math
import subprocess
import sys

import numpy as np
import pytest

from ssmc_addon.core.files.paths import ROOT_DIR
from ssmc_addon.core.terrain.rasters import write_geotiff
from ssmc_addon.errors import SSMCInputError

NY = NX = 90
PX = 30.0
GEO = dict(x_ul=600000.0, y_ul=-400000.0, sx=PX, sy=PX, epsg=32622)
SUN = (60.0, 50.0)                        # azimuth, elevation (deg)
#: Lambertian reflectance per class, OLI bands 2-7 (blue, green, red, NIR, SWIR1, SWIR2)
RHO = {1: [0.03, 0.06, 0.035, 0.40, 0.18, 0.08], 2: [0.10, 0.14, 0.18, 0.26, 0.32, 0.26]}
OLI = ["SR_B2", "SR_B3", "SR_B4", "SR_B5", "SR_B6", "SR_B7"]
S2 = ["B02", "B03", "B04", "B8A", "B11", "B12"]


def _scene():
    yy, xx = np.mgrid[0:NY, 0:NX].astype(float)
    z = 200.0 + 90.0 * np.sin(xx / 7.0) * np.cos(yy / 9.0) + 40.0 * np.sin((xx + yy) / 5.0)
    dzdy, dzdx = np.gradient(z, PX)
    n = np.stack([-dzdx, dzdy, np.ones_like(z)], -1)                  # rows run south: north = -row
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    az, el = math.radians(SUN[0]), math.radians(SUN[1])
    s = np.array([math.sin(az) * math.cos(el), math.cos(az) * math.cos(el), math.sin(el)])
    cos_i = np.clip(n @ s, 0.02, None)
    cls = np.where(xx < NX / 2, 1, 2).astype(np.int32)
    R = np.stack([np.where(cls == 1, RHO[1][b], RHO[2][b]) * cos_i / math.sin(el) for b in range(6)])
    return z, cls, R


def _stack(path, planes, names, nodata=0):
    """A multi-band GeoTIFF with GDAL band descriptions (tag 42112) and GeoKeys (the project's writer's tags)."""
    import tifffile

    from ssmc_addon.core.terrain.rasters import geotiff_tags
    tags = geotiff_tags(x_ul=GEO["x_ul"], y_ul=GEO["y_ul"], sx=PX, sy=PX, epsg=GEO["epsg"], nodata=nodata)
    xml = "<GDALMetadata>" + "".join(f'<Item name="DESCRIPTION" sample="{k}" role="description">{n}</Item>'
                                     for k, n in enumerate(names)) + "</GDALMetadata>"
    tags.append((42112, "s", 0, xml, True))
    tifffile.imwrite(path, np.stack(planes).astype(np.uint16), planarconfig="separate", photometric="minisblack",
                     extratags=tags, metadata=None)


L2_MTL = """GROUP = LANDSAT_METADATA_FILE
  GROUP = PRODUCT_CONTENTS
    LANDSAT_PRODUCT_ID = "LC08_L2SP_224063_20200814_20200920_02_T1"
    PROCESSING_LEVEL = "L2SP"
  END_GROUP = PRODUCT_CONTENTS
  GROUP = IMAGE_ATTRIBUTES
    SPACECRAFT_ID = "LANDSAT_8"
    SENSOR_ID = "OLI_TIRS"
    DATE_ACQUIRED = 2020-08-14
    SCENE_CENTER_TIME = "13:28:10.1234560Z"
    SUN_AZIMUTH = 60.00000000
    SUN_ELEVATION = 50.00000000
  END_GROUP = IMAGE_ATTRIBUTES
  GROUP = LEVEL2_SURFACE_REFLECTANCE_PARAMETERS
{l2}
  END_GROUP = LEVEL2_SURFACE_REFLECTANCE_PARAMETERS
  GROUP = LEVEL1_RADIOMETRIC_RESCALING
{l1}
  END_GROUP = LEVEL1_RADIOMETRIC_RESCALING
END_GROUP = LANDSAT_METADATA_FILE
END
"""


def _l2_mtl(path):
    l2 = "\n".join(f"    REFLECTANCE_MULT_BAND_{b} = 2.75E-05\n    REFLECTANCE_ADD_BAND_{b} = -0.200000"
                   for b in range(1, 8))
    # the Level-1 group's top-of-atmosphere factors carry the same key names: never the SR scale
    l1 = "\n".join(f"    REFLECTANCE_MULT_BAND_{b} = 2.0000E-05\n    REFLECTANCE_ADD_BAND_{b} = -0.100000"
                   for b in range(1, 10))
    path.write_text(L2_MTL.format(l2=l2, l1=l1))
    return path


S2_MTD = """<?xml version="1.0" encoding="UTF-8"?>
<n1:Level-2A_User_Product xmlns:n1="https://psd-14.sentinel2.eo.esa.int/PSD/User_Product_Level-2A.xsd">
 <n1:General_Info>
  <Product_Info>
   <PRODUCT_START_TIME>2021-07-03T13:41:21.024Z</PRODUCT_START_TIME>
   <PRODUCT_URI>S2B_MSIL2A_20210703T134121_N0500_R124_T22MDA_20230130T000000.SAFE</PRODUCT_URI>
   <Datatake datatakeIdentifier="GS2B_20210703T134121_022590_N05.00">
    <SPACECRAFT_NAME>Sentinel-2B</SPACECRAFT_NAME>
   </Datatake>
  </Product_Info>
  <Product_Image_Characteristics>
   <QUANTIFICATION_VALUES_LIST>
    <BOA_QUANTIFICATION_VALUE unit="none">10000</BOA_QUANTIFICATION_VALUE>
   </QUANTIFICATION_VALUES_LIST>
   <BOA_ADD_OFFSET_VALUES_LIST>
{offsets}
   </BOA_ADD_OFFSET_VALUES_LIST>
   <Spectral_Information_List>
{spectral}
   </Spectral_Information_List>
  </Product_Image_Characteristics>
 </n1:General_Info>
</n1:Level-2A_User_Product>
"""
S2_TL = """<?xml version="1.0" encoding="UTF-8"?>
<n1:Level-2A_Tile_ID xmlns:n1="https://psd-14.sentinel2.eo.esa.int/PSD/S2_PDI_Level-2A_Tile_Metadata.xsd">
 <n1:Geometric_Info>
  <Tile_Angles>
   <Mean_Sun_Angle>
    <ZENITH_ANGLE unit="deg">40.0</ZENITH_ANGLE>
    <AZIMUTH_ANGLE unit="deg">60.0</AZIMUTH_ANGLE>
   </Mean_Sun_Angle>
  </Tile_Angles>
 </n1:Geometric_Info>
</n1:Level-2A_Tile_ID>
"""
S2_PHYSICAL = ["B1", "B2", "B3", "B4", "B5", "B6", "B7", "B8", "B8A", "B9", "B10", "B11", "B12"]


def _s2_mtd(folder, *, drop=None):
    offsets = "\n".join(f'    <BOA_ADD_OFFSET band_id="{k}">-1000</BOA_ADD_OFFSET>' for k in range(13))
    spectral = "\n".join(f'    <Spectral_Information bandId="{k}" physicalBand="{b}"/>' for k, b in enumerate(S2_PHYSICAL))
    text = S2_MTD.format(offsets=offsets, spectral=spectral)
    if drop:
        text = "\n".join(ln for ln in text.splitlines() if drop not in ln)
    (folder / "MTD_MSIL2A.xml").write_text(text)
    (folder / "MTD_TL.xml").write_text(S2_TL)
    return [folder / "MTD_MSIL2A.xml", folder / "MTD_TL.xml"]


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    d = tmp_path_factory.mktemp("imgaudit_stack")
    z, cls, R = _scene()
    write_geotiff(d / "dem.tif", z.astype(np.float32), **GEO)
    write_geotiff(d / "classes.tif", cls, **GEO)
    stored = np.rint((R + 0.2) / 2.75e-5)
    stored[:, 3, 4] = 0                                           # Collection 2 fill: one pixel
    _stack(d / "l2.tif", list(stored), OLI)
    _l2_mtl(d / "LC08_L2SP_224063_20200814_20200920_02_T1_MTL.txt")
    return d, R, stored


def _cli(*args, timeout=600):
    r = subprocess.run([sys.executable, "-m", "ssmc_addon", *map(str, args)], cwd=ROOT_DIR, capture_output=True,
                       text=True, timeout=timeout)
    return r.returncode, r.stdout, r.stderr


def _eh_over_pi(img):
    cz = math.cos(math.radians(img.sun_zenith_deg))
    return (img.direct * cz + img.sky) / math.pi


def test_imgaudit_landsat_l2_metadata_scale_offset(scene):
    """The MTL's SR scale and offset (not the Level-1 group's TOA factors of the same names), its
    sensor, sun and time; the fill value 0 is nodata."""
    from ssmc_addon.cli.cmd_imagery import read_image
    d, R, stored = scene
    img = read_image(d / "l2.tif", d / "dem.tif", coregister=False,
                     stack={"metadata": [d / "LC08_L2SP_224063_20200814_20200920_02_T1_MTL.txt"]})
    assert list(img.bands.names) == ["B2", "B3", "B4", "B5", "B6", "B7"]
    assert img.meta["scale"] == {n: 2.75e-5 for n in img.bands.names}
    assert img.meta["offset"] == {n: -0.2 for n in img.bands.names}
    assert img.meta["sensor"] == "LANDSAT_8_OLI" and img.meta["product"]["scene_id"].startswith("LC08_L2SP")
    assert img.meta["geometry"]["sun_azimuth_deg"] == 60.0 and img.meta["geometry"]["sun_elevation_deg"] == 50.0
    assert img.meta["date"].startswith("2020-08-14T13:28:10")
    assert not img.valid[3, 4] and img.valid.sum() == NX * NY - 1
    got = img.radiance / _eh_over_pi(img)
    want = np.moveaxis(stored * 2.75e-5 - 0.2, 0, -1)
    np.testing.assert_allclose(got[img.valid], want[img.valid], rtol=1e-6, atol=1e-7)


def test_imgaudit_sentinel2_l2a_metadata_offset(tmp_path):
    """Sentinel-2 L2A from processing baseline 04.00: R = (stored + BOA_ADD_OFFSET) / BOA_QUANTIFICATION_VALUE
    = (stored - 1000) / 10000; sensor from SPACECRAFT_NAME, time PRODUCT_START_TIME, the sun from
    the tile's Mean_Sun_Angle (zenith 40 -> elevation 50)."""
    from ssmc_addon.cli.cmd_imagery import read_image
    z, _cls, R = _scene()
    write_geotiff(tmp_path / "dem.tif", z.astype(np.float32), **GEO)
    stored = np.rint(R * 10000.0 + 1000.0)
    _stack(tmp_path / "s2.tif", list(stored), S2)
    md = _s2_mtd(tmp_path)
    img = read_image(tmp_path / "s2.tif", tmp_path / "dem.tif", coregister=False, stack={"metadata": md})
    assert img.meta["sensor"] == "SENTINEL_2B_MSI" and list(img.bands.names) == S2
    assert img.meta["geometry"]["sun_elevation_deg"] == pytest.approx(50.0)
    assert img.meta["offset"]["B04"] == pytest.approx(-0.1) and img.meta["scale"]["B04"] == pytest.approx(1e-4)
    got = img.radiance / _eh_over_pi(img)
    want = np.moveaxis((stored - 1000.0) / 10000.0, 0, -1)
    np.testing.assert_allclose(got[img.valid], want[img.valid], rtol=1e-6, atol=1e-7)
    # without the offset (read as 1 / 10000 only) every factor would be 0.1 too high: the check above
    # tells the two apart by 0.1 >> the tolerance


@pytest.mark.parametrize("case, field", [
    ("no_quantification", "BOA_QUANTIFICATION_VALUE"),
    ("doctype", "--metadata"),
    ("truncated", "--metadata"),
    ("no_sun", "--sun-angles"),
])
def test_imgaudit_bad_stack_metadata_exit_2(tmp_path, case, field):
    z, _cls, R = _scene()
    write_geotiff(tmp_path / "dem.tif", z.astype(np.float32), **GEO)
    _stack(tmp_path / "s2.tif", list(np.rint(R * 10000.0 + 1000.0)), S2)
    md = _s2_mtd(tmp_path, drop="BOA_QUANTIFICATION_VALUE" if case == "no_quantification" else None)
    if case == "doctype":
        t = md[0].read_text().replace('<?xml version="1.0" encoding="UTF-8"?>',
                                      '<?xml version="1.0"?><!DOCTYPE x [<!ENTITY a "aaaa">]>')
        md[0].write_text(t)
    if case == "truncated":
        md[0].write_text(md[0].read_text()[:700])
    args = [m for m in md if not (case == "no_sun" and m.name == "MTD_TL.xml")]
    out = tmp_path / "out"
    rc, so, se = _cli("imagery", tmp_path / "s2.tif", "--dem", tmp_path / "dem.tif", "--out", out,
                      *[x for m in args for x in ("--metadata", m)], timeout=120)
    assert rc == 2, se
    lines = se.strip().splitlines()
    assert len(lines) == 1 and f"'{field}'" in lines[0], se
    assert not out.exists()


def test_imgaudit_stack_options_on_a_level1_folder_refused(shared_dir, tmp_path):
    d = shared_dir / "data" / "landsat5_tm_224063"
    rc, _so, se = _cli("imagery", d, "--dem", d / "srtm_dem.tif", "--out", tmp_path / "o", "--scale", "1e-4",
                       timeout=120)
    assert rc == 2 and "'--scale'" in se and len(se.strip().splitlines()) == 1
    assert not (tmp_path / "o").exists()


# --- the command end to end on the Level-2 stack ---------------------------------------------------------

ATMOSPHERE = {"aod500": 0.15, "bands": {"B4": {"direct_w_m2_um": 1234.5, "sky_w_m2_um": 101.0}}}


@pytest.fixture(scope="module")
def run(scene):
    d, _R, _stored = scene
    (d / "atm.json").write_text(json.dumps(ATMOSPHERE))
    out = d / "out"
    rc, so, se = _cli("imagery", d / "l2.tif", "--dem", d / "dem.tif", "--out", out, "--training", d / "classes.tif",
                      "--metadata", d / "LC08_L2SP_224063_20200814_20200920_02_T1_MTL.txt", "--atmosphere",
                      d / "atm.json")
    assert rc == 0, se[-3000:]
    return out, json.loads((out / "summary.json").read_text())


def test_imgaudit_stack_end_to_end(run):
    out, s = run
    names = ["B2", "B3", "B4", "B5", "B6", "B7"]
    assert s["image"]["bands"] == names and s["image"]["meta"]["format"] == "reflectance-stack"
    for f in ["class_map.tif", "confidence.tif", "chi2.tif"] + [f"{m}_{n}.tif" for n in names
                                                                  for m in ("w", "tnr", "c_correction", "minnaert",
                                                                            "scs_c")]:
        assert (out / f).is_file(), f
    assert len(s["fits"]) == 2


def test_imgaudit_given_atmosphere_overrides_and_is_recorded(run):
    """--atmosphere: the given B4 irradiances are the ones used (source 'given'), aod500 is the
    model's input, every value with its source in summary.json."""
    _out, s = run
    atm = s["image"]["meta"]["atmosphere"]
    k = s["image"]["bands"].index("B4")
    assert s["atmosphere"]["direct_w_m2_um"][k] == 1234.5 and s["atmosphere"]["sky_w_m2_um"][k] == 101.0
    assert atm["source"]["direct_w_m2_um"][k] == "given" and atm["source"]["direct_w_m2_um"][0] == "spectrl2"
    assert atm["model"]["aod500"] == 0.15
    for key in ("direct_w_m2_um", "sky_w_m2_um", "transmittance", "path_radiance_w_m2_sr_um"):
        assert len(s["atmosphere"][key]) == 6 and len(atm["source"][key]) == 6


@pytest.mark.parametrize("bad, field", [({"bands": {"B4": {"transmittance": 1.7}}}, "atmosphere.bands.B4.transmittance"),
                                        ({"bands": {"B4": {"path_radiance_w_m2_sr_um": -1}}},
                                         "atmosphere.bands.B4.path_radiance_w_m2_sr_um"),
                                        ([1, 2], "atmosphere")])
def test_imgaudit_impossible_atmosphere_file_exit_2(scene, tmp_path, bad, field):
    d, _R, _stored = scene
    (tmp_path / "atm.json").write_text(json.dumps(bad))
    rc, _so, se = _cli("imagery", d / "l2.tif", "--dem", d / "dem.tif", "--out", tmp_path / "o", "--metadata",
                       d / "LC08_L2SP_224063_20200814_20200920_02_T1_MTL.txt", "--atmosphere", tmp_path / "atm.json",
                       timeout=120)
    assert rc == 2 and f"'{field}'" in se and "atm.json" in se, se
    assert len(se.strip().splitlines()) == 1 and not (tmp_path / "o").exists()


def test_imgaudit_products_are_geotiffs_gdal_reads(run):
    """Item 6: every product GeoTIFF read by GDAL (rasterio): the DEM's CRS (EPSG:32622), geotransform
    (30 m, upper-left corner (600000, -400000) m) and shape, a nodata value, a band description and a
    unit; the terrain-normalised reflectance names its reference sun and view zenith."""
    import rasterio
    out, s = run
    ref = s["terrain_normalised_reflectance"]
    for f in s["files"]:
        if not f.endswith(".tif"):
            continue
        with rasterio.open(out / f) as ds:
            assert ds.crs.to_epsg() == 32622, f
            assert tuple(ds.transform)[:6] == (PX, 0.0, GEO["x_ul"], 0.0, -PX, GEO["y_ul"]), f
            assert (ds.height, ds.width, ds.count) == (NY, NX, 1), f
            assert ds.nodata is not None, f
            desc, unit = ds.descriptions[0], ds.units[0]
            assert desc and unit, f
            tags = ds.tags()
            assert tags["SSMC_COMMAND"] == "imagery"
            if f == "class_map.tif":
                assert ds.nodata == -1 and "-2 unexplained" in desc and unit == "code"
            elif f.startswith("tnr_"):
                assert float(tags["REFERENCE_SUN_ZENITH_DEG"]) == pytest.approx(ref["incidence_deg"])
                assert float(tags["REFERENCE_VIEW_ZENITH_DEG"]) == ref["emission_deg"] == 0.0
                assert "terrain-normalised reflectance" in desc and unit.startswith("1")
            elif f.startswith(("c_correction_", "minnaert_", "scs_c_")):
                assert any(w in desc for w in ("Teillet", "Minnaert", "Soenen")), desc
            if f[:-4].rsplit("_", 1)[-1] in s["image"]["bands"] and not f.startswith("class"):
                band = f[:-4].rsplit("_", 1)[-1]
                assert desc.startswith(f"{band}:"), (f, desc)
                assert float(ds.tags(1)["wavelength"]) > 0.4


def test_imgaudit_product_info_reads_sr_metadata(scene, tmp_path):
    """product-info on a Level-2 MTL / Sentinel-2 XML: the SR scale and offset per band, sensor, sun, time."""
    d, _R, _stored = scene
    rc, so, se = _cli("product-info", d / "LC08_L2SP_224063_20200814_20200920_02_T1_MTL.txt", timeout=120)
    assert rc == 0, se
    m = json.loads(so)
    assert m["sensor"] == "LANDSAT_8_OLI" and m["scale"]["4"] == 2.75e-5 and m["offset"]["4"] == -0.2
    assert m["sun"] == [60.0, 50.0] and m["time_utc"].startswith("2020-08-14T13:28:10")
    md = _s2_mtd(tmp_path)
    rc, so, se = _cli("product-info", md[0], timeout=120)
    assert rc == 0, se
    m = json.loads(so)
    assert m["sensor"] == "SENTINEL_2B_MSI" and m["offset"]["B8A"] == -0.1 and m["scale"]["B8A"] == 1e-4


def test_imgaudit_product_info_atmosphere_from_a_file(shared_dir, tmp_path):
    """--atmosphere takes a JSON file as well as inline JSON (one helper for both commands); an
    impossible value in the file is refused naming the file and the key."""
    folder = shared_dir / "data" / "landsat5_tm_224063"
    (tmp_path / "atm.json").write_text(json.dumps({"bands": {"B1": {"transmittance": 1.7}}}))
    rc, so, se = _cli("product-info", folder, "--dem", folder / "srtm_dem.tif", "--atmosphere", tmp_path / "atm.json",
                      timeout=120)
    assert rc == 2 and so == "" and "atm.json: field 'atmosphere.bands.B1.transmittance'" in se, se
    (tmp_path / "atm.json").write_text(json.dumps({"bands": {"B1": {"transmittance": 0.8}}}))
    rc, so, se = _cli("product-info", folder, "--dem", folder / "srtm_dem.tif", "--atmosphere", tmp_path / "atm.json",
                      timeout=120)
    assert rc == 0, se
    a = json.loads(so)["image"]["atmosphere"]
    assert a["transmittance"][0] == 0.8 and a["source"]["transmittance"][0] == "given"


@pytest.mark.parametrize("case, field", [("shifted_3km", "band 1 (B2)"), ("truncated_mtl", "END"),
                                         ("no_sr_group", "LEVEL2_SURFACE_REFLECTANCE_PARAMETERS")])
def test_imgaudit_bad_landsat_stack_exit_2(scene, tmp_path, case, field):
    """A Level-2 stack placed 3 km east of the DEM (a third of it off the DEM), a truncated Level-2
    MTL, a Level-1 MTL given as Level-2 metadata: exit 2, one line naming the file and the field."""
    d, _R, stored = scene
    stack, mtl = d / "l2.tif", d / "LC08_L2SP_224063_20200814_20200920_02_T1_MTL.txt"
    if case == "shifted_3km":
        import tifffile

        from ssmc_addon.core.terrain.rasters import geotiff_tags
        stack = tmp_path / "l2_off.tif"
        tags = geotiff_tags(x_ul=GEO["x_ul"] + 3000.0, y_ul=GEO["y_ul"], sx=PX, sy=PX, epsg=GEO["epsg"], nodata=0)
        xml = "<GDALMetadata>" + "".join(f'<Item name="DESCRIPTION" sample="{k}" role="description">{n}</Item>'
                                         for k, n in enumerate(OLI)) + "</GDALMetadata>"
        tags.append((42112, "s", 0, xml, True))
        tifffile.imwrite(stack, stored.astype(np.uint16), planarconfig="separate", photometric="minisblack",
                         extratags=tags, metadata=None)
    elif case == "truncated_mtl":
        text = mtl.read_text()
        mtl = tmp_path / mtl.name
        mtl.write_text(text[:text.index("REFLECTANCE_ADD_BAND_3")])
    else:
        text = mtl.read_text().replace("LEVEL2_SURFACE_REFLECTANCE_PARAMETERS", "LEVEL2_OTHER")
        mtl = tmp_path / mtl.name
        mtl.write_text(text)
    rc, _so, se = _cli("imagery", stack, "--dem", d / "dem.tif", "--out", tmp_path / "o", "--metadata", mtl,
                       timeout=120)
    assert rc == 2, se[-2000:]
    lines = se.strip().splitlines()
    want_file = stack.name if case == "shifted_3km" else mtl.name
    assert len(lines) == 1 and f"{want_file}: field '{field}'" in lines[0], se
    assert not (tmp_path / "o").exists()


def test_imgaudit_stack_options_without_metadata_and_overriding_it(scene):
    """--sensor, --sun-angles, --date, --scale, --offset, --band-names alone give the same factors as
    the MTL; given with --metadata they win (recorded); a bad --date names --date."""
    from ssmc_addon.cli.cmd_imagery import read_image
    d, _R, stored = scene
    opts = {"sensor": "LANDSAT_8_OLI", "sun_angles": (60.0, 50.0), "date": "2020-08-14T13:28:10Z",
            "scale": 2.75e-5, "offset": -0.2, "band_names": ",".join(OLI)}
    img = read_image(d / "l2.tif", d / "dem.tif", coregister=False, stack=opts)
    got = img.radiance / _eh_over_pi(img)
    want = np.moveaxis(stored * 2.75e-5 - 0.2, 0, -1)
    np.testing.assert_allclose(got[img.valid], want[img.valid], rtol=1e-6, atol=1e-7)
    mtl = d / "LC08_L2SP_224063_20200814_20200920_02_T1_MTL.txt"
    img2 = read_image(d / "l2.tif", d / "dem.tif", coregister=False,
                      stack={"metadata": [mtl], "sun_angles": (70.0, 45.0)})
    assert img2.meta["geometry"]["sun_azimuth_deg"] == 70.0 and img2.meta["geometry"]["sun_elevation_deg"] == 45.0
    assert img2.meta["product"]["given_on_the_command_line"] == ["sun"]
    with pytest.raises(SSMCInputError) as ei:
        read_image(d / "l2.tif", d / "dem.tif", coregister=False, stack={**opts, "date": "2020-13-01"})
    assert ei.value.field == "--date"
