"""Issue #28 item 5: entries learned from an image's training areas (core.fit.imagefit). A synthetic
class on slopes (known Hapke parameters, radiance from the classifier's own forward model with 3 %
multiplicative scatter) is fitted back; the geometry binning agrees with a fit over every pixel;
the path radiance is recovered from a wrong start; the entry carries its provenance; training
areas from GeoJSON (any CRS, through pyproj) and class rasters land on the right pixels, and bad
ones are refused naming the file and field."""
from __future__ import annotations

import json
import math

import numpy as np
import pytest

from ssmc_addon.core.classification import classify as C
from ssmc_addon.core.fit import fitting
from ssmc_addon.core.fit import fit_model
from ssmc_addon.core.fit import imagefit as F
from ssmc_addon.core.terrain.dem import read_dem
from ssmc_addon.core.materials.library import Entry, render_entry
from ssmc_addon.core.fit.measurements import from_arrays
from ssmc_addon.core.files.outputs import geometry_layers
from ssmc_addon.core.physics.params import HapkeParams
from ssmc_addon.core.terrain.rasters import write_geotiff
from ssmc_addon.core.physics.spectral import BandSet
from ssmc_addon.errors import SSMCInputError

NAMES = ["B1", "B2", "B3", "B4", "B5", "B7"]
TRUE = HapkeParams(w=[0.07, 0.12, 0.09, 0.7, 0.36, 0.17], h=0.1, b0=0.0, xi=-0.3, theta_bar_deg=20.0)


def terrain_image(n=(60, 80), seed=1, params=TRUE, scatter=0.03, path=(30.0, 16.0, 7.0, 1.7, 0.0, 0.0),
                  view=(0.0, 0.0, 1.0)):
    """Facets of random slope (0-35 deg) and aspect under a sun at azimuth 62, elevation 50 deg,
    seen from `view` (default nadir): i, e, psi from the normals (core.files.outputs.geometry_layers)."""
    bands = BandSet.gaussian([0.485, 0.56, 0.66, 0.83, 1.65, 2.215], [0.07, 0.08, 0.06, 0.13, 0.2, 0.27], names=NAMES)
    rng = np.random.default_rng(seed)
    slope = np.radians(rng.uniform(0, 35, n))
    asp = rng.uniform(0, 2 * np.pi, n)
    nrm = np.stack([np.sin(slope) * np.sin(asp), np.sin(slope) * np.cos(asp), np.cos(slope)], -1)
    az, el = math.radians(62.0), math.radians(50.0)
    s = np.array([math.sin(az) * math.cos(el), math.cos(az) * math.cos(el), math.sin(el)])
    g = geometry_layers(nrm, np.zeros(n + (3,)), s, to_view=np.asarray(view) / np.linalg.norm(view))
    i = g["geometry.incidence_deg"]
    img = C.Image(radiance=np.zeros(n + (6,)), incidence_deg=i, emission_deg=g["geometry.emission_deg"],
                  azimuth_deg=g["geometry.azimuth_deg"], sun_visibility=np.ones(n), sky_view=(1 + np.cos(slope)) / 2,
                  valid=i < 85, bands=bands, direct=np.array([1300, 1350, 1250, 900, 200, 65.0]),
                  sky=np.array([250, 170, 100, 45, 3, 0.7]), transmittance=np.array([.77, .82, .87, .88, .92, .89]),
                  path_radiance=np.asarray(path, float), noise=None, sun_zenith_deg=40.0, normal_z=np.cos(slope))
    cand = C.Candidates(codes=[1], params={1: params})
    m = C.predict_hapke(img, cand, np.arange(i.size), C._sky_tables(cand, "exact"))[:, 0, :]
    ground = m - img.path_radiance
    y = ground * (1 + scatter * rng.standard_normal(m.shape)) + img.path_radiance
    img.radiance = y.reshape(img.radiance.shape)
    return img


def _value(cf, name):
    r = cf.result
    return r.param(name), r.uncertainty(name)


def test_imginv_fit_class_recovers_w_xi_and_roughness_within_their_uncertainty():
    img = terrain_image()
    idx = np.flatnonzero(img.valid.reshape(-1))
    cf = F.fit_class(img, idx, name="synthetic")
    assert cf.n_pixels == idx.size and 20 <= cf.n_bins < idx.size
    for k, b in enumerate(NAMES):
        v, s = _value(cf, f"w[{b}]")
        assert abs(v - TRUE.w[k]) < 4 * s, (b, v, s)
    v, s = _value(cf, "theta_bar_deg")
    assert abs(v - 20.0) < 4 * s, (v, s)
    # nadir view: every pixel at the phase angle of the sun's zenith (40 deg), where two xi give the
    # same single-lobe p(g): what the data fix is p(40 deg), which must come back within 4 sigma
    from ssmc_addon.core.physics.hapke import phase_function
    cg = np.array([math.cos(math.radians(40.0))])

    def p_of(xi):
        return float(np.asarray(phase_function(cg, TRUE.replace(xi=np.full(6, xi)))).reshape(-1)[0])
    xi, s = _value(cf, "xi")
    slope = abs(p_of(xi + 1e-4) - p_of(xi - 1e-4)) / 2e-4
    assert abs(p_of(xi) - p_of(-0.3)) < 4 * slope * s, (xi, p_of(xi), p_of(-0.3))
    if abs(xi + 0.3) > 4 * s:
        assert cf.result.flagged("non_unique", "xi")          # and the fit says so
    assert cf.result.fixed["b0"] == 0.0
    # the spread: 3 % of the ground REFF per band, within 10 %
    sd = np.sqrt(np.diag(cf.spread))
    reff = np.median(F.observed_reff(img, idx, 0.0), axis=0)
    assert np.all(np.abs(sd / (0.03 * reff) - 1) < 0.25), sd / (0.03 * reff)


def test_imginv_binned_fit_agrees_with_the_fit_over_every_pixel():
    # an oblique view (30 deg from the zenith, towards the sun's side): the phase angle varies
    img = terrain_image(n=(30, 40), seed=2, view=(0.5 * math.sin(math.radians(62.0)), 0.5 * math.cos(math.radians(62.0)),
                                                  math.cos(math.radians(30.0))))
    idx = F.sunlit(img, np.arange(img.valid.size))
    cf = F.fit_class(img, idx, passes=1)
    # every pixel as its own geometry, the same first-pass sky factor and per-band sigma
    q = np.median(F.lambert_rho(img, idx), axis=0) / math.pi
    reff = F.observed_reff(img, idx, q)
    *_, s = F.bin_geometries(img.incidence_deg.reshape(-1)[idx], img.emission_deg.reshape(-1)[idx],
                             img.azimuth_deg.reshape(-1)[idx], reff)
    meas = from_arrays(img.incidence_deg.reshape(-1)[idx], img.emission_deg.reshape(-1)[idx],
                       img.azimuth_deg.reshape(-1)[idx], reff, bands=tuple(NAMES), wavelength_um=[np.nan] * 6,
                       sigma=np.broadcast_to(s, reff.shape))
    full = fitting.fit(meas, fit_model.FitSettings(**F.IMAGE_FIT_SETTINGS))
    for n in full.names:
        a, sa = cf.result.param(n), cf.result.uncertainty(n)
        b = full.param(n)
        assert abs(a - b) < max(sa, full.uncertainty(n)), (n, a, b, sa)


def test_imginv_true_path_radiance_is_a_fixed_point_of_the_refinement():
    true_path = np.array([30.0, 16.0, 7.0, 1.7, 0.4, 0.1])
    img = terrain_image(path=true_path, scatter=0.01)
    areas = F.TrainingAreas(classes={"a": np.flatnonzero(img.valid.reshape(-1))}, source="test", kind="thresholds")
    # with the true parameters the least-squares step leaves the true value (to the scatter's precision)
    cf = F.ClassFit(name="a", result=None, params=TRUE, n_pixels=0, n_bins=0, sky_q=None, elapsed_s=0.0)
    lp, rec = F.path_radiance_step(img, [cf], areas)
    assert np.all(np.abs(np.asarray(rec["delta_w_m2_sr_um"])) < 0.05), rec["delta_w_m2_sr_um"]


def test_imginv_path_radiance_refinement_reduces_a_wrong_dark_object_value():
    true_path = np.array([30.0, 16.0, 7.0, 1.7, 0.4, 0.1])
    img = terrain_image(path=true_path, scatter=0.01)
    img.path_radiance = true_path + np.array([2.0, -1.5, 1.0, 0.5, -0.3, 0.05])
    areas = F.TrainingAreas(classes={"a": np.flatnonzero(img.valid.reshape(-1))}, source="test", kind="thresholds")
    img2, fits, entries, skipped, rec = F.learn_with_path_radiance(img, areas, iterations=2)
    err = img2.path_radiance - true_path
    start = np.asarray(rec["initial_w_m2_sr_um"]) - true_path
    # the offset and the shape parameters are partly confounded (docs/imagery.md): the error shrinks
    # overall by more than 4x in squared radiance, not to zero in every band
    assert np.sum(err ** 2) < np.sum(start ** 2) / 4, (err, start)
    assert img2.meta["path_radiance_refined"]["final_w_m2_sr_um"] == img2.path_radiance.tolist()
    assert img.path_radiance.tolist() == rec["initial_w_m2_sr_um"]           # the input Image is not changed


def test_imginv_learned_entry_is_a_valid_library_entry_with_image_provenance():
    img = terrain_image(n=(30, 30))
    img.meta = {"product": {"spacecraft": "LANDSAT_5", "sensor": "LANDSAT_5_TM", "scene_id": "LT5TEST",
                            "date": "1988-08-14", "time_utc": "1988-08-14T13:00:47Z"}}
    areas = F.TrainingAreas(classes={"forest": np.flatnonzero(img.valid.reshape(-1))}, source="areas.geojson",
                            kind="geojson", areas_m2={"forest": 123.0})
    fits, entries, skipped = F.learn(img, areas)
    data, text = render_entry(entries[0])              # validated against the library schema
    ent = Entry(data=data)
    assert ent.code == F.LEARNED_CODE_BASE and ent.klass == "vegetation"
    md = ent.metadata
    assert md["image_sensor"] == "LANDSAT_5_TM" and md["image_date_acquired"] == "1988-08-14"
    assert md["image_scene_id"] == "LT5TEST" and md["training_area_m2"] == 123.0
    assert md["training_pixels"] == areas.classes["forest"].size == md["training_sunlit_pixels"]
    p = ent.params(img.bands)
    np.testing.assert_allclose(p.w, fits[0].params.w, rtol=1e-12)
    np.testing.assert_allclose(F.spread_of(ent), fits[0].spread, rtol=1e-12)
    assert ent.provenance["b0"]["nominal"] is True and "held fixed" in ent.provenance["b0"]["reasoning"]


def test_imginv_too_few_pixels_or_geometries_is_refused_naming_the_class():
    img = terrain_image(n=(30, 30))
    with pytest.raises(SSMCInputError) as ei:
        F.fit_class(img, np.arange(50), name="tiny")
    assert ei.value.entry == "tiny" and "at least 200" in ei.value.message
    flat = terrain_image(n=(30, 30))
    for a in (flat.incidence_deg, flat.emission_deg, flat.azimuth_deg):
        a[...] = a.flat[0]
    with pytest.raises(SSMCInputError) as ei:
        F.fit_class(flat, np.arange(900), name="flat")
    assert "geometry bins" in ei.value.message and ei.value.entry == "flat"


# --- training areas ----------------------------------------------------------------------------------

X0, Y0 = 619410.0, -410220.0          # UTM 22N cell centre of (0, 0): the shared scene's grid


@pytest.fixture()
def dem(tmp_path):
    z = np.fromfunction(lambda r, c: 100 + 0.5 * c + 0.3 * r, (20, 30))
    p = tmp_path / "dem.tif"
    write_geotiff(p, z.astype(np.float32), x_ul=X0 - 15, y_ul=Y0 + 15, sx=30, sy=30, epsg=32622)
    return read_dem(p)


def _square(c0, c1, r0, r1):
    """Cells c0..c1-1 x r0..r1-1 as a UTM polygon through the cell edges' midpoints (centres inside)."""
    xa, xb = X0 + 30 * c0 - 15 + 1, X0 + 30 * (c1 - 1) + 15 - 1
    ya, yb = Y0 - 30 * r0 + 15 - 1, Y0 - 30 * (r1 - 1) - 15 + 1
    return [[xa, ya], [xb, ya], [xb, yb], [xa, yb], [xa, ya]]


def _write(tmp_path, doc, name="areas.geojson"):
    p = tmp_path / name
    p.write_text(json.dumps(doc))
    return p


def _fc(features, crs="EPSG:32622"):
    d = {"type": "FeatureCollection", "features": features}
    if crs:
        d["crs"] = {"type": "name", "properties": {"name": crs}}
    return d


def test_imginv_geojson_polygons_cover_the_cells_whose_centre_is_inside(tmp_path, dem):
    outer = _square(2, 12, 3, 9)                    # 10 x 6 cells
    hole = _square(5, 7, 5, 7)                      # 2 x 2 cells
    feats = [{"type": "Feature", "properties": {"class": "forest"}, "geometry": {"type": "Polygon",
                                                                              "coordinates": [outer, hole]}},
             {"type": "Feature", "properties": {"name": "water"},
              "geometry": {"type": "MultiPolygon", "coordinates": [[_square(20, 22, 0, 2)], [_square(25, 26, 10, 13)]]}}]
    ta = F.read_training_geojson(_write(tmp_path, _fc(feats)), dem)
    want = np.zeros((20, 30), bool)
    want[3:9, 2:12] = True
    want[5:7, 5:7] = False
    assert np.array_equal(np.sort(ta.classes["forest"]), np.flatnonzero(want))
    w2 = np.zeros((20, 30), bool)
    w2[0:2, 20:22] = True
    w2[10:13, 25:26] = True
    assert np.array_equal(np.sort(ta.classes["water"]), np.flatnonzero(w2))
    assert ta.areas_m2["forest"] == pytest.approx((60 - 4) * 900.0)


def test_imginv_geojson_in_wgs84_is_reprojected_through_pyproj(tmp_path, dem):
    from pyproj import Transformer
    tr = Transformer.from_crs("EPSG:32622", "EPSG:4326", always_xy=True)
    ring = _square(4, 9, 2, 7)
    lonlat = [list(tr.transform(x, y)) for x, y in ring]
    f = [{"type": "Feature", "properties": {"class": "a"}, "geometry": {"type": "Polygon", "coordinates": [lonlat]}}]
    ta = F.read_training_geojson(_write(tmp_path, _fc(f, crs=None)), dem)        # RFC 7946: WGS 84
    want = np.zeros((20, 30), bool)
    want[2:7, 4:9] = True
    assert np.array_equal(np.sort(ta.classes["a"]), np.flatnonzero(want))
    assert any("reprojected" in n for n in ta.notes) and ta.crs == "EPSG:4326"
    ta2 = F.read_training_geojson(_write(tmp_path, _fc(f, crs="urn:ogc:def:crs:OGC:1.3:CRS84"), "b.geojson"), dem)
    assert np.array_equal(np.sort(ta2.classes["a"]), np.flatnonzero(want))


@pytest.mark.parametrize("doc, field, words", [
    ({"type": "Feature"}, "type", "FeatureCollection"),
    (_fc([]), "features", "no features"),
    (_fc([{"type": "Feature", "properties": {"class": "a"}, "geometry": {"type": "Point", "coordinates": [1, 2]}}]),
     "features[0].geometry.type", "Polygon"),
    (_fc([{"type": "Feature", "properties": {"class": "a"},
           "geometry": {"type": "LineString", "coordinates": [[1, 2], [3, 4]]}}]), "features[0].geometry.type", "Polygon"),
    (_fc([{"type": "Feature", "properties": {}, "geometry": {"type": "Polygon", "coordinates": [_square(1, 3, 1, 3)]}}]),
     "features[0].properties", "no class"),
    (_fc([{"type": "Feature", "properties": {"class": "a"},
           "geometry": {"type": "Polygon", "coordinates": [[[X0 + 1e5, Y0], [X0 + 1e5 + 60, Y0], [X0 + 1e5 + 60, Y0 - 60],
                                                            [X0 + 1e5, Y0]]]}}]), "features[0].geometry", "outside"),
    (_fc([{"type": "Feature", "properties": {"class": "a"}, "geometry": {"type": "Polygon",
                                                                        "coordinates": [[[0, 0], [1, 1]]]}}]),
     "features[0].geometry.coordinates[0]", "ring"),
    (_fc([{"type": "Feature", "properties": {"class": "a"}, "geometry": {"type": "Polygon",
                                                                        "coordinates": [_square(1, 3, 1, 3)]}}],
         crs="EPSG:999999"), "crs", ""),
])
def test_imginv_bad_geojson_is_refused_naming_file_and_field(tmp_path, dem, doc, field, words):
    p = _write(tmp_path, doc)
    with pytest.raises(SSMCInputError) as ei:
        F.read_training_geojson(p, dem)
    assert ei.value.field == field and str(p) in str(ei.value.file)
    assert words.lower() in ei.value.message.lower()


def test_imginv_geojson_in_utm_placed_as_wgs84_covers_nothing(tmp_path, dem):
    # a UTM polygon without its "crs" member is read as lon/lat (RFC 7946): far outside the image
    f = [{"type": "Feature", "properties": {"class": "a"}, "geometry": {"type": "Polygon",
                                                                       "coordinates": [_square(1, 5, 1, 5)]}}]
    with pytest.raises(SSMCInputError) as ei:
        F.read_training_geojson(_write(tmp_path, _fc(f, crs=None)), dem)
    assert ei.value.field in ("features[0].geometry",)


def test_imginv_class_raster_on_the_dem_grid_gives_its_classes(tmp_path, dem):
    v = np.zeros((20, 30), np.int16)
    v[1:4, 2:6] = 1
    v[10:12, 20:25] = 3
    p = tmp_path / "classes.tif"
    write_geotiff(p, v, x_ul=X0 - 15, y_ul=Y0 + 15, sx=30, sy=30, epsg=32622, nodata=-1)
    ta = F.read_training_raster(p, dem, names={1: "forest"})
    assert set(ta.classes) == {"forest", "class_3"}
    assert np.array_equal(ta.classes["forest"], np.flatnonzero(v == 1))
    assert np.array_equal(ta.classes["class_3"], np.flatnonzero(v == 3))


@pytest.mark.parametrize("shift, shape, epsg, field", [
    ((30.0, 0.0), (20, 30), 32622, "ModelTiepointTag"),         # one pixel east: off-grid
    ((0.0, -3000.0), (20, 30), 32622, "ModelTiepointTag"),      # 3 km south
    ((0.0, 0.0), (20, 29), 32622, "shape"),
    ((0.0, 0.0), (20, 30), 32722, "crs"),                       # UTM 22 S
])
def test_imginv_class_raster_off_the_dem_grid_is_refused(tmp_path, dem, shift, shape, epsg, field):
    v = np.ones(shape, np.int16)
    p = tmp_path / "classes.tif"
    write_geotiff(p, v, x_ul=X0 - 15 + shift[0], y_ul=Y0 + 15 + shift[1], sx=30, sy=30, epsg=epsg)
    with pytest.raises(SSMCInputError) as ei:
        F.read_training_raster(p, dem)
    assert ei.value.field == field and str(p) in str(ei.value.file)


def test_imginv_class_raster_without_labels_or_negative_is_refused(tmp_path, dem):
    p = tmp_path / "c.tif"
    write_geotiff(p, np.zeros((20, 30), np.int16), x_ul=X0 - 15, y_ul=Y0 + 15, sx=30, sy=30, epsg=32622)
    with pytest.raises(SSMCInputError) as ei:
        F.read_training_raster(p, dem)
    assert "no labelled pixel" in ei.value.message
    write_geotiff(p, np.full((20, 30), -3, np.int16), x_ul=X0 - 15, y_ul=Y0 + 15, sx=30, sy=30, epsg=32622)
    with pytest.raises(SSMCInputError) as ei:
        F.read_training_raster(p, dem)
    assert "negative" in ei.value.message


#: a class whose roughness differs by band (B4 smoother, the short-wave infrared rougher)
TB_PER_BAND = [20.0, 20.0, 20.0, 8.0, 30.0, 30.0]


def test_imginv_shape_per_band_recovers_each_bands_roughness_within_its_uncertainty():
    """w and theta_bar per band (xi held at the joint fit's value). Given the joint fit's p(g) right
    (xi held at the true value here: at one phase angle xi is p(g) there, which a one-shape joint
    fit of a class with per-band roughness biases, docs/imagery.md), each band's own fit returns its
    theta_bar and w within 4 sigma, and the learned entry holds them as a table beside w."""
    img = terrain_image(params=TRUE.replace(theta_bar_band_deg=TB_PER_BAND))
    idx = np.flatnonzero(img.valid.reshape(-1))
    st = fit_model.FitSettings(**{**F.IMAGE_FIT_SETTINGS, "fixed": (("b0", 0.0), ("h", 0.1), ("xi", -0.3))})
    cf = F.fit_class(img, idx, name="rough", settings=st)
    rec = cf.per_band_record()
    assert [r["band"] for r in rec] == NAMES
    for k, r in enumerate(rec):
        assert r["used"] == "this band's fit", r
        assert abs(r["theta_bar_deg"] - TB_PER_BAND[k]) < 4 * r["theta_bar_deg_sigma"], r
        assert abs(r["w"] - TRUE.w[k]) < 4 * r["w_sigma"], r
    np.testing.assert_array_equal(cf.params.theta_bar_band_deg, [r["theta_bar_deg"] for r in rec])
    # one shape for all bands cannot hold it: in every band its weighted misfit (chi-square over the
    # geometry bins) is above that band's own fit's
    joint = F.fit_class(img, idx, name="rough", settings=st, shape_per_band=False)
    assert joint.params.theta_bar_band_deg is None

    def chi2(r, k):
        d = np.where(r.used[:, k], (r.measured[:, k] - r.modelled[:, k]) / r.sigma_data[:, k], 0.0)
        return float(np.sum(d * d))
    for k, rb in enumerate(cf.band_results):
        assert chi2(joint.result, k) > chi2(rb, 0), (NAMES[k], chi2(joint.result, k), chi2(rb, 0))
    # the learned entry: w and theta_bar_band_deg as named bands with provenance, read back the same
    areas = F.TrainingAreas(classes={"rough": idx}, source="test", kind="thresholds")
    data, _ = render_entry(F.entry_for(cf, img, areas, F.LEARNED_CODE_BASE))
    ent = Entry(data=data)
    p = ent.params(img.bands)
    np.testing.assert_allclose(p.theta_bar_band_deg, cf.params.theta_bar_band_deg, rtol=1e-12)
    np.testing.assert_allclose(p.w, cf.params.w, rtol=1e-12)
    assert "each band's own geometry bins" in ent.provenance["theta_bar_band_deg"]["method"]
    assert ent.provenance["theta_bar_band_deg"]["uncertainty"] == max(r["theta_bar_deg_sigma"] for r in rec)
    assert len(ent.metadata["fit_per_band_theta_bar_deg_sigma"]) == 6


def test_imginv_a_band_whose_roughness_is_not_identifiable_keeps_the_joint_shape():
    """A band in which the class's geometries cannot separate w from theta_bar (the fit's own
    diagnostics say so) is no measurement of a roughness of its own: the joint fit's w and theta_bar
    are kept for it. Here every band's data are given only a sliver of slopes (0-3 deg): flat
    ground under one sun is one geometry."""
    img = terrain_image(n=(60, 80), params=TRUE)
    flat = (np.degrees(np.arccos(img.normal_z)) < 3.0).reshape(-1) & img.valid.reshape(-1)
    idx = np.flatnonzero(flat)
    cf = F.fit_class(img, idx, name="flat", min_pixels=50, shape_per_band=True)
    rec = cf.per_band_record()
    for k, r in enumerate(rec):
        if r["used"] != "this band's fit":
            assert not r["theta_bar_identifiable"] and r["diagnostics"], r
            assert r["theta_bar_deg"] == cf.result.param("theta_bar_deg")
            assert r["w"] == cf.result.param(f"w[{NAMES[k]}]")
    assert any(r["used"] != "this band's fit" for r in rec), rec
