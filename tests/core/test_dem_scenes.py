"""The bundled terrain scene data (scenes/jacksboro, scenes/synthetic): small, reproducible,
faithful to their sources, and made of codes of the bundled library."""
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from ssmc_addon.core.terrain import dem as D
from ssmc_addon.core.materials.library import load_library

ROOT = Path(__file__).resolve().parents[2]
JB = ROOT / "scenes" / "jacksboro"
SY = ROOT / "scenes" / "synthetic"


def test_jacksboro_dem_equals_matplotlib_sample():
    import matplotlib
    src = os.path.join(matplotlib.get_data_path(), "sample_data", "jacksboro_fault_dem.npz")
    a, b = D.read_dem(src), D.read_dem(JB / "dem.tif")
    np.testing.assert_array_equal(a.elevation_m, b.elevation_m)
    np.testing.assert_array_equal(a.xy()[0], b.xy()[0])
    np.testing.assert_array_equal(a.xy()[1], b.xy()[1])
    assert b.crs == "EPSG:4326" and b.geographic


def test_jacksboro_small_and_classes_consistent():
    total = sum((JB / n).stat().st_size for n in ("dem.tif", "classmap.tif", "classes.json"))
    assert total < 1_000_000
    dem = D.read_dem(JB / "dem.tif")
    lib = load_library()
    cm = D.read_classmap(JB / "classmap.tif", dem, known_codes=set(lib.codes()))
    legend = json.loads((JB / "classes.json").read_text())
    counts = cm.counts()
    assert {c["code"]: c["pixels"] for c in legend["classes"]} == counts
    for c in legend["classes"]:
        assert lib.get(c["code"]).name == c["name"]
    # plausibility: rock only on steep ground, grass only low and flat
    import importlib.util
    spec = importlib.util.spec_from_file_location("mk", ROOT / "tools" / "make_jacksboro_scene.py")
    mk = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mk)
    s = mk.slope_deg(dem)
    th = legend["thresholds"]
    rock = lib.by_name("Flat brown sand stone").code
    grass = lib.by_name("Cut grass").code
    assert (s[cm.codes == rock] >= th["rock_slope_deg"]).all()
    assert (dem.elevation_m[cm.codes == grass] < th["valley_elevation_m"]).all()
    assert len(counts) == 4 and min(counts.values()) > 1000


@pytest.mark.parametrize("tool,out", [("make_jacksboro_scene.py", JB), ("make_synthetic_scene.py", SY)])
def test_scene_data_is_reproducible(tool, out):
    r = subprocess.run([sys.executable, str(ROOT / "tools" / tool), "--check", "--out", str(out)],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stdout + r.stderr


def test_synthetic_scene_reads_and_has_known_geometry():
    dem = D.read_dem(SY / "dem.asc")
    assert dem.shape == (64, 96) and dem.pixel_size_m == (1.0, 1.0)
    cm = D.read_classmap(SY / "classmap.asc", dem, known_codes=set(load_library().codes()))
    assert len(cm.counts()) == 5
    X, Y = dem.xy()
    west = X + dem.origin[0] < 20
    # the western plane falls 0.25 m per metre eastwards (hill contribution < 3e-4 m there)
    gx = np.gradient(dem.elevation_m, axis=1)
    assert np.allclose(gx[:, 1:19], -0.25, atol=1e-3)
    assert west.sum() == 64 * 20
