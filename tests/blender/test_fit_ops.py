"""File > Import > SSMC Measurements and SSMC: Add Fit to Library (Blender layer of issue #8)."""
import json

import numpy as np
import pytest

import bpy

from ssmc_addon.core.physics.geometry import geometry_from_angles
from ssmc_addon.core.physics.hapke import evaluate
from ssmc_addon.core.materials.library import load_library
from ssmc_addon.core.physics.params import HapkeParams

FAST = dict(h_function="hapke2002", n_starts=2)


@pytest.fixture
def csv_file(tmp_path):
    I, E, P = np.meshgrid([20.0, 50.0], [0.0, 15, 30, 50, 70], [0.0, 4, 60, 180], indexing="ij")
    i, e, psi = I.ravel(), E.ravel(), P.ravel()
    p = HapkeParams(w=[0.4, 0.8], b0=[1.0, 1.0], h=0.1, xi=-0.15)
    y = evaluate(p, geometry_from_angles(i, e, psi), h_function="hapke2002", quantity="reff").total
    rows = ["i_deg,e_deg,psi_deg,BRF_550nm,BRF_850nm"]
    rows += [f"{a:g},{b:g},{c:g},{u!r},{v!r}" for a, b, c, (u, v) in zip(i, e, psi, y.tolist())]
    f = tmp_path / "sample.csv"
    f.write_text("\n".join(rows) + "\n")
    return f


def test_menu_and_operators_registered(registered):
    assert hasattr(bpy.ops.import_scene, "ssmc_measurements")
    assert hasattr(bpy.ops.ssmc, "fit_add_to_library")
    assert not bpy.ops.ssmc.fit_add_to_library.poll()      # no fit yet


def test_import_fits_shows_figure_and_adds_to_library(registered, csv_file, tmp_path):
    out = tmp_path / "reports"
    res = bpy.ops.import_scene.ssmc_measurements(filepath=str(csv_file), code=9301, entry_name="Op fit",
                                                 klass="synthetic", output_dir=str(out), **FAST)
    assert res == {"FINISHED"}
    img = bpy.data.images["SSMC Fit"]
    assert img.size[0] > 500 and img.packed_file is not None
    fit = json.loads(bpy.context.scene["ssmc_fit"])
    assert fit["ok"] and fit["entry"]["code"] == 9301 and fit["rmse_reff"] < 1e-6
    assert (out / "09301_op_fit.fit.json").is_file() and (out / "09301_op_fit.fit.png").is_file()
    # a second fit reuses the image: no "SSMC Fit.001"
    assert bpy.ops.import_scene.ssmc_measurements(filepath=str(csv_file), code=9301, entry_name="Op fit",
                                                  output_dir=str(out), **FAST) == {"FINISHED"}
    assert [i.name for i in bpy.data.images if i.name.startswith("SSMC Fit")] == ["SSMC Fit"]

    lib = tmp_path / "lib"
    assert bpy.ops.ssmc.fit_add_to_library(library_dir=str(lib)) == {"FINISHED"}
    entry = load_library([lib], include_bundled=False, env=False).get(9301)
    np.testing.assert_allclose(entry.params().w, [0.4, 0.8], atol=1e-4)
    assert "sha256" in entry.provenance["w"]["source"]
    with pytest.raises(RuntimeError, match="already exists"):
        bpy.ops.ssmc.fit_add_to_library(library_dir=str(lib))
    assert bpy.ops.ssmc.fit_add_to_library(library_dir=str(lib), code=9302, entry_name="Op fit 2") == {"FINISHED"}
    assert len(list(lib.glob("*.toml"))) == 2


def test_bad_file_reports_and_creates_nothing(registered, tmp_path):
    bad = tmp_path / "bad.csv"
    bad.write_text("i_deg,e_deg,psi_deg,BRF_550nm\n40,120,0,0.3\n")
    n_img = len(bpy.data.images)
    with pytest.raises(RuntimeError, match=r"bad.csv.*line 2.*e_deg"):
        bpy.ops.import_scene.ssmc_measurements(filepath=str(bad), output_dir=str(tmp_path / "r"), **FAST)
    assert len(bpy.data.images) == n_img and "ssmc_fit" not in bpy.context.scene
    assert not (tmp_path / "r").exists()
