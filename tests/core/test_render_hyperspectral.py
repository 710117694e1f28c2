"""Item 6 of issue #13: the AVIRIS-like hyperspectral preset and the spectral-response-table example."""
import math

import numpy as np
import pytest

from ssmc_addon.core.render import scene as sc
from ssmc_addon.core.sensing import sensor
from ssmc_addon.core.physics.illumination import band_illumination
from ssmc_addon.core.materials.library import load_library
from ssmc_addon.core.files.paths import ROOT_DIR, SCENES_DIR
from ssmc_addon.core.physics.spectral import resample

pytestmark = pytest.mark.core


def test_hyperspectral_preset_is_224_contiguous_10nm_bands_inside_the_library_range():
    specs = sensor.preset_specs("hyperspectral")
    assert len(specs) == 224
    c = np.array([s["center_um"] for s in specs])
    fwhm = np.array([s["fwhm_um"] for s in specs])
    assert np.all(fwhm == 0.010)
    assert np.all(np.diff(c) > 0)
    step = np.diff(c)
    assert step.max() - step.min() < 1e-5 and 0.008 < step.mean() <= fwhm[0]       # contiguous: spacing <= FWHM
    assert c[0] - 0.40 > fwhm[0] and 2.45 - c[-1] > fwhm[0]
    names = [s["name"] for s in specs]
    assert names[0] == "H001" and names[-1] == "H224" and len(set(names)) == 224


def test_every_library_entry_and_the_sun_resample_onto_the_hyperspectral_bands():
    """core.physics.spectral never extrapolates: every band must lie inside every entry's table."""
    bands = sensor.to_bandset(sensor.preset_specs("hyperspectral"))
    lib = load_library(include_bundled=True, env=False)
    for entry in lib:
        p = entry.params(bands)
        assert p.nbands == 224 and np.all((p.w >= 0) & (p.w <= 1)), entry.code
    il = band_illumination(bands)
    assert np.all(il.direct > 0) and np.all(il.sky >= 0) and not il.notes
    # a band in the 1.4 um water band gets less sun than one at 1.25 um
    c = np.array([b.center_um for b in bands])
    assert il.direct[np.argmin(abs(c - 1.38))] < 0.2 * il.direct[np.argmin(abs(c - 1.25))]


def test_a_scene_with_the_hyperspectral_preset_validates(tmp_path):
    text = (SCENES_DIR / "calibration_flat.toml").read_text().replace('preset = "multispectral"',
                                                                      'preset = "hyperspectral"')
    p = tmp_path / "h.toml"
    p.write_text(text)
    s = sc.load_scene(p)
    assert len(s.data["sensor"]["resolved_bands"]) == 224


def test_srf_table_example_scene():
    s = sc.load_scene(SCENES_DIR / "example_srf.toml")
    bands = s.data["sensor"]["resolved_bands"]
    assert [b["name"] for b in bands] == ["OLI_B2", "OLI_B3", "OLI_B4", "OLI_B5"]
    nominal = {"OLI_B2": (0.452, 0.512), "OLI_B3": (0.533, 0.590), "OLI_B4": (0.636, 0.673), "OLI_B5": (0.851, 0.879)}
    for b in bands:
        lo, hi = nominal[b["name"]]
        assert b["srf"] is not None
        # centre near the passband middle (the 10 % tilt moves it red-wards), FWHM = the nominal width
        assert lo < b["center_um"] < hi and abs(b["center_um"] - (lo + hi) / 2) < 0.1 * (hi - lo)
        assert b["fwhm_um"] == pytest.approx(hi - lo, abs=0.004)
    bs = sensor.to_bandset(bands)
    # a tabulated band averages a spectrum over its response: a linear spectrum gives its value at
    # the response-weighted centre
    wl = np.linspace(0.4, 1.0, 601)
    np.testing.assert_allclose(resample(wl, 2.0 * wl + 1.0, bs), [2 * b["center_um"] + 1 for b in bands], rtol=1e-6)
    lib = load_library(include_bundled=True, env=False)
    for entry in lib:
        assert entry.params(bs).nbands == 4


def test_srf_example_file_is_reproducible(tmp_path, monkeypatch):
    import importlib.util
    spec = importlib.util.spec_from_file_location("make_example_srf", ROOT_DIR / "tools" / "make_example_srf.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    monkeypatch.setattr(mod, "OUT", tmp_path / "srf.csv")
    assert mod.main() == 0
    assert (tmp_path / "srf.csv").read_bytes() == (SCENES_DIR / "srf" / "oli_like_vnir.csv").read_bytes()
