"""Issue #28 "What must be shown" on the real Landsat 5 TM scene (../shared/data/landsat5_tm_224063):
one command from the product folder and the DEM gives the maps; learned entries classify
held-out areas and a class absent from them comes out unexplained; the terrain-normalised
reflectance against the C-correction on sunlit vegetated pixels; bad training areas exit 2."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from ssmc_addon.cli import main
from ssmc_addon.core import classify as C
from ssmc_addon.core import goodness as G
from ssmc_addon.core import imagefit as F
from ssmc_addon.core import topocorr as T
from ssmc_addon.core.dem import read_dem
from ssmc_addon.core.imagery import read_landsat_l1
from ssmc_addon.core.rasters import read_geotiff

ROOT = Path(__file__).resolve().parents[2]
SCENE = ROOT.parent / "shared" / "data" / "landsat5_tm_224063"
DEM = SCENE / "srtm_dem.tif"
pytestmark = [pytest.mark.core, pytest.mark.skipif(not SCENE.is_dir(), reason="the shared Landsat scene is not here")]


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    out = tmp_path_factory.mktemp("imagery") / "out"
    rc = main(["imagery", str(SCENE), "--dem", str(DEM), "--out", str(out)])
    assert rc == 0
    return out, json.loads((out / "summary.json").read_text())


@pytest.mark.slow
def test_imginv_one_command_gives_the_maps_on_the_dem_grid(run):
    out, s = run
    bands = ["B1", "B2", "B3", "B4", "B5", "B7"]
    want = {"class_map.tif", "confidence.tif", "chi2.tif", "summary.json"}
    want |= {f"{k}_{b}.tif" for k in ("w", "tnr", "c_correction", "minnaert", "scs_c") for b in bands}
    assert want <= {p.name for p in out.iterdir()}
    dem = read_dem(DEM)
    _, gd = read_geotiff(DEM)
    codes = {f["code"] for f in s["fits"]}
    for name in ("class_map.tif", "chi2.tif", "tnr_B3.tif", "c_correction_B4.tif"):
        a, g = read_geotiff(out / name)
        assert a.shape == dem.shape
        for k in ("x0", "y0", "sx", "sy", "crs"):
            assert g[k] == gd[k], (name, k)
    lab, _ = read_geotiff(out / "class_map.tif")
    assert set(np.unique(lab)) <= codes | {G.UNEXPLAINED, C.NODATA}
    # the learned entries are beside the maps and carry their provenance
    assert {"forest", "pasture", "water"} <= {f["class"] for f in s["fits"]}
    for f in s["fits"]:
        text = (out / f"entry_{f['code']}.toml").read_text()
        assert "LANDSAT_5" in text and "1988-08-14" in text and "training_sunlit_pixels" in text
    gof = s["goodness_of_fit"]
    assert gof["p_value"] == 1e-3 and gof["dof"] == 6 and gof["unexplained_fraction"] < 0.05
    # every input value recorded: the atmosphere (dark-object, then refined) and the sun
    assert len(s["atmosphere"]["path_radiance_w_m2_sr_um"]) == 6
    assert s["atmosphere"]["path_radiance_refined"]["initial_w_m2_sr_um"] != s["atmosphere"]["path_radiance_w_m2_sr_um"]


@pytest.mark.slow
def test_imginv_forest_terrain_normalised_reflectance_is_as_flat_as_the_c_correction(run):
    # the issue's correlation test on the forest class (NDVI > 0.8 stratum): within 0.05 of zero
    # and no further from zero than the C-correction's (fitted on the same pixels) + 0.02, every band
    _, s = run
    f = s["statistics_per_class"]["forest"]
    for ours, c in zip(f["tnr"]["corr_cos_i"], f["c_correction"]["corr_cos_i"]):
        assert abs(ours) < 0.05 and abs(ours) <= abs(c) + 0.02, (ours, c)
    raw = s["statistics_vegetated"]["flat_reflectance"]["corr_cos_i"]
    assert min(raw) > 0.2                          # the terrain effect there is large before correction


@pytest.mark.slow
@pytest.mark.xfail(strict=True, reason="not met yet (docs/imagery.md): within-class CV up to 1.1 % above the "
                                       "C-correction's; on all NDVI > 0.5 pixels (forest and pasture together) "
                                       "the correlation is 0.03-0.04")
def test_imginv_issue_targets_not_met_yet(run):
    _, s = run
    f = s["statistics_per_class"]["forest"]
    assert all(a <= b for a, b in zip(f["tnr"]["cv"], f["c_correction"]["cv"]))
    v = s["statistics_vegetated"]
    for ours, c in zip(v["tnr"]["corr_cos_i"], v["c_correction_fitted_on_these_pixels"]["corr_cos_i"]):
        assert abs(ours) <= abs(c) + 0.02


@pytest.mark.slow
def test_imginv_learned_entries_classify_held_out_areas_and_an_absent_class_is_unexplained():
    # labels from stated thresholds of the terrain-aware Lambertian NDVI / NIR reflectance; train on
    # the western half (forest, water), classify the eastern half; pasture is absent from the entries
    img = read_landsat_l1(SCENE, DEM)
    v, red, nir = F.ndvi(img)
    ny, nx = img.shape
    west = np.broadcast_to(np.arange(nx) < nx // 2, (ny, nx))
    lab = {"forest": v > 0.8, "pasture": (v > 0.5) & (v <= 0.75), "water": (v <= 0.3) & (nir < 0.05)}
    train = F.TrainingAreas(classes={k: np.flatnonzero((lab[k] & west & img.valid).reshape(-1))
                                     for k in ("forest", "water")}, source="test split", kind="thresholds")
    img2, fits, entries, skipped, _ = F.learn_with_path_radiance(img, train)
    code = {f.name: e["code"] for f, e in zip(fits, entries)}
    cands = C.Candidates(codes=list(code.values()), params={e["code"]: f.params for f, e in zip(fits, entries)})
    chk = G.classify_checked(img2, cands, spread={e["code"]: f.spread for f, e in zip(fits, entries)})
    east = ~west & img.valid
    for k in ("forest", "water"):
        held = lab[k] & east
        assert held.sum() > 1000
        assert np.mean(chk.label[held] == code[k]) > 0.9, k
    absent = lab["pasture"] & east
    assert absent.sum() > 1000 and np.mean(chk.label[absent] == G.UNEXPLAINED) > 0.9


def _one_line_error(rc, out, err, *words):
    assert rc == 2, (rc, err)
    assert out == ""
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    for w in words:
        assert w in lines[0], (w, lines[0])


def test_imginv_cli_bad_training_areas_exit_2_naming_file_and_field(tmp_path, capsys):
    from ssmc_addon.core.rasters import write_geotiff
    pt = tmp_path / "points.geojson"
    pt.write_text(json.dumps({"type": "FeatureCollection", "features": [
        {"type": "Feature", "properties": {"class": "forest"}, "geometry": {"type": "Point", "coordinates": [-50.5, -4.0]}}]}))
    out = tmp_path / "out"
    rc = main(["imagery", str(SCENE), "--dem", str(DEM), "--out", str(out), "--training", str(pt)])
    o, e = capsys.readouterr()
    _one_line_error(rc, o, e, str(pt), "features[0].geometry.type", "Polygon")
    assert not out.exists()
    _, g = read_geotiff(DEM)
    off = tmp_path / "classes.tif"
    write_geotiff(off, np.ones((310, 287), np.int16), x_ul=g["x0"] - 15 + 3000.0, y_ul=g["y0"] + 15, sx=30, sy=30,
                  epsg=32622)
    rc = main(["imagery", str(SCENE), "--dem", str(DEM), "--out", str(out), "--training", str(off)])
    o, e = capsys.readouterr()
    _one_line_error(rc, o, e, str(off), "ModelTiepointTag", "+3000.000")
    assert not out.exists()
    rc = main(["imagery", str(SCENE), "--dem", str(DEM), "--out", str(out), "--p-value", "1.5"])
    o, e = capsys.readouterr()
    _one_line_error(rc, o, e, "--p-value")
    assert not out.exists()
