"""Issue #28 item 1: a mean slope per band (HapkeParams.theta_bar_band_deg, library
[params].theta_bar_band_deg). Every consumer either honours it or refuses it naming the field:
the core forward model and the band kernel give each band what a one-band material with that
band's own theta_bar gives (the existing one-roughness code path, band by band, is the
independent reference); the library validates it like w and hands it to HapkeParams; the shader,
which holds one theta_bar per material, takes it where one value holds and refuses it otherwise."""
from __future__ import annotations

import copy
import math
import tomllib
import types
from pathlib import Path

import numpy as np
import pytest

from ssmc_addon.core.materials import library_schema as LS
from ssmc_addon.core.materials.library import Entry
from ssmc_addon.core.physics import hapke
from ssmc_addon.core.physics.geometry import angles_to_vectors, geometry_from_angles
from ssmc_addon.core.physics.params import HapkeParams
from ssmc_addon.core.physics.spectral import BandSet
from ssmc_addon.core.render import bandkernel as K
from ssmc_addon.errors import SSMCInputError

pytestmark = pytest.mark.core

TB = [4.0, 30.0, 4.0]                   # bands 0 and 2 share a roughness, band 1 has its own
W = [0.08, 0.45, 0.8]
BANDS = BandSet.gaussian([0.56, 0.83, 1.65], [0.08, 0.13, 0.2], names=["B2", "B4", "B5"])


def _per_band(**kw):
    return HapkeParams(w=W, h=0.1, b0=0.4, xi=-0.25, theta_bar_deg=12.0, theta_bar_band_deg=TB, **kw)


def _one_band(b, **kw):
    """Band b as a material of its own with a single theta_bar (the one-roughness code path)."""
    return HapkeParams(w=[W[b]], h=0.1, b0=0.4, xi=-0.25, theta_bar_deg=TB[b], **kw)


def _geometry(n=300, seed=3):
    rng = np.random.default_rng(seed)
    return rng.uniform(0, 85, n), rng.uniform(0, 85, n), rng.uniform(0, 180, n)


def test_imginv_core_model_and_band_kernel_use_each_bands_own_roughness():
    i, e, psi = _geometry()
    g = geometry_from_angles(i, e, psi)
    ref = np.stack([np.asarray(hapke.evaluate(_one_band(b), g, quantity="reff").total)[:, 0] for b in range(3)], -1)
    p = _per_band()
    np.testing.assert_allclose(np.asarray(hapke.evaluate(p, g, quantity="reff").total), ref, rtol=1e-12, atol=0)
    np.testing.assert_allclose(np.asarray(K.evaluate(p, g, quantity="reff").total), ref, rtol=1e-10, atol=1e-15)
    fd, _ = K.brdf_bands(p, g)
    np.testing.assert_allclose(fd, np.stack([K.brdf_bands(_one_band(b), g)[0][:, 0] for b in range(3)], -1),
                               rtol=1e-12)
    # the roughness matters: the single theta_bar_deg (12 deg) gives other values in every band
    other = np.asarray(hapke.evaluate(p.replace(theta_bar_band_deg=None), g, quantity="reff").total)
    assert np.all(np.max(np.abs(other - ref) / ref, axis=0) > 1e-3)
    # the sky factor q(mu) = r_hd / pi and the directional-hemispherical reflectance, band by band
    mu = np.linspace(0.0, 1.0, 21)
    np.testing.assert_allclose(K.sky_table(p)(mu), np.stack([K.sky_table(_one_band(b))(mu)[:, 0] for b in range(3)], -1),
                               rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(np.ravel(hapke.directional_hemispherical_r(p, np.array([0.6]))),
                               [float(np.ravel(hapke.directional_hemispherical_r(_one_band(b), np.array([0.6])))[0])
                                for b in range(3)], rtol=1e-12)


def test_imginv_a_table_of_one_value_is_that_theta_bar():
    """A per-band table whose bands all hold one value (a learned class none of whose bands has an
    identifiable roughness of its own) is the one-roughness material of that value, on every path."""
    i, e, psi = _geometry(n=100, seed=5)
    g = geometry_from_angles(i, e, psi)
    same = HapkeParams(w=W, h=0.1, b0=0.4, xi=-0.25, theta_bar_deg=12.0, theta_bar_band_deg=[20.0] * 3)
    plain = HapkeParams(w=W, h=0.1, b0=0.4, xi=-0.25, theta_bar_deg=20.0)
    for f in (lambda p: hapke.evaluate(p, g, quantity="reff").total, lambda p: K.evaluate(p, g, quantity="reff").total,
              lambda p: K.sky_table(p)(np.linspace(0, 1, 11))):
        np.testing.assert_allclose(np.asarray(f(same)), np.asarray(f(plain)), rtol=1e-13, atol=0)


def test_imginv_band_radiance_mixes_per_band_and_one_roughness_materials():
    """The deferred render's / classifier's kernel with two materials, one with a mean slope per band."""
    i, e, psi = _geometry(n=200, seed=4)
    s, v = angles_to_vectors(i, e, psi)
    nrm = np.broadcast_to([0.0, 0.0, 1.0], (200, 3))
    codes = np.array([1, 2] * 100)
    vis = np.linspace(0.0, 1.0, 200)
    svf = np.linspace(0.5, 1.0, 200)
    il = types.SimpleNamespace(direct=np.array([1500.0, 1000.0, 250.0]), sky=np.array([200.0, 60.0, 5.0]))
    p2 = HapkeParams(w=[0.2, 0.3, 0.4], h=0.1, b0=0.4, xi=-0.25, theta_bar_deg=12.0)
    L = K.band_radiance({1: _per_band(), 2: p2}, codes, nrm, s, v, vis, svf, BANDS, il)
    for b in range(3):
        one = {1: _one_band(b), 2: HapkeParams(w=[p2.w[b]], h=0.1, b0=0.4, xi=-0.25, theta_bar_deg=12.0)}
        il_b = types.SimpleNamespace(direct=il.direct[b:b + 1], sky=il.sky[b:b + 1])
        ref = K.band_radiance(one, codes, nrm, s, v, vis, svf, BandSet([BANDS[b]]), il_b)[:, 0]
        np.testing.assert_allclose(L[:, b], ref, rtol=1e-12, atol=1e-12)


def test_imginv_per_band_roughness_is_validated_naming_the_field():
    with pytest.raises(SSMCInputError) as ei:
        HapkeParams(w=[0.1, 0.2], h=0.1, theta_bar_band_deg=[5.0, 61.0])
    assert ei.value.field == "theta_bar_band" and "<= 60" in str(ei.value)
    with pytest.raises(SSMCInputError) as ei:
        HapkeParams(w=[0.1, 0.2], h=0.1, theta_bar_band_deg=[5.0, 6.0, 7.0])
    assert ei.value.field == "theta_bar_band"
    p = HapkeParams.from_dict({"w": [0.1, 0.2], "h": 0.1, "theta_bar_band": [5.0, 25.0]})
    assert p.theta_bar_band_deg.tolist() == [5.0, 25.0]
    assert HapkeParams.from_dict(p.to_dict()) == p                      # round trip of the --params form
    assert [(idx.tolist(), q.theta_bar_deg) for idx, q in p.band_groups()] == [([0], 5.0), ([1], 25.0)]


FIXTURE = Path(__file__).resolve().parent / "data" / "library_valid" / "07001_fixture.toml"


def _entry_doc():
    """A named-band entry with a mean slope per band (the form a learned entry has)."""
    doc = tomllib.loads(FIXTURE.read_text(encoding="utf-8"))
    doc = copy.deepcopy(doc)
    doc["params"]["w"] = {"bands": {"B2": 0.1, "B4": 0.6, "B5": 0.4}}
    doc["params"].pop("b0", None)
    doc["provenance"].pop("b0", None)
    doc["params"]["theta_bar_deg"] = 12.0
    doc["provenance"]["theta_bar_deg"] = dict(doc["provenance"]["w"])
    doc["params"]["theta_bar_band_deg"] = {"bands": {"B2": 4.0, "B4": 30.0, "B5": 4.0}}
    doc["provenance"]["theta_bar_band_deg"] = dict(doc["provenance"]["w"])
    return doc


def test_imginv_library_entry_holds_a_mean_slope_per_band_beside_w():
    doc = _entry_doc()
    norm, errs = LS.check_entry(doc, "x.toml")
    assert errs == [], [str(e) for e in errs]
    p = Entry(data=norm).params(BANDS)
    assert p.theta_bar_band_deg.tolist() == [4.0, 30.0, 4.0] and p.theta_bar_deg == 12.0
    # without it the entry is the one-roughness entry it was
    d = copy.deepcopy(doc)
    del d["params"]["theta_bar_band_deg"], d["provenance"]["theta_bar_band_deg"]
    norm, errs = LS.check_entry(d, "x.toml")
    assert errs == [] and Entry(data=norm).params(BANDS).theta_bar_band_deg is None


@pytest.mark.parametrize("change, field, words", [
    (lambda d: d["params"]["theta_bar_band_deg"]["bands"].update(B4=61.0), "params.theta_bar_band_deg.bands.B4",
     "theta_bar_band_deg"),
    (lambda d: d["provenance"].pop("theta_bar_band_deg"), "provenance.theta_bar_band_deg", "provenance"),
    (lambda d: d["params"].update(theta_bar_band_deg={"bands": {"B4": 30.0, "B2": 4.0, "B5": 4.0}}),
     "params.theta_bar_band_deg.bands", "same bands"),
    (lambda d: d["params"].update(theta_bar_band_deg={"wavelength_um": [0.5, 0.9], "value": [4.0, 30.0]}),
     "params.theta_bar_band_deg", "tabulated the same way"),
])
def test_imginv_bad_per_band_roughness_in_an_entry_is_refused_naming_the_field(change, field, words):
    doc = _entry_doc()
    change(doc)
    _, errs = LS.check_entry(doc, "x.toml")
    assert errs, "accepted"
    assert any(e.field == field and words in str(e) for e in errs), [(e.field, str(e)) for e in errs]


def test_imginv_shader_takes_one_mean_slope_or_refuses_the_table():
    from ssmc_addon.core.shading import shaderparams as SP
    bands3 = types.SimpleNamespace(j=[1500.0, 1000.0, 250.0], e_sky=[0.0, 0.0, 0.0], wavelength_um=[0.56, 0.83, 1.65],
                                   temperature_k=None)
    # one value in every shaded band: the shader uses it, as it would a theta_bar_deg of that value
    same = HapkeParams(w=W, h=0.1, xi=-0.25, theta_bar_deg=12.0, theta_bar_band_deg=[20.0, 20.0, 20.0])
    plain = HapkeParams(w=W, h=0.1, xi=-0.25, theta_bar_deg=20.0)
    a = SP.input_values(same, bands3, [0.3, 0.2, 0.9])
    b = SP.input_values(plain, bands3, [0.3, 0.2, 0.9])
    assert a["tan_tb"] == b["tan_tb"] == math.tan(math.radians(20.0)) and a["chi"] == b["chi"]
    # a table that varies across the three shaded bands has no one value: refused, naming the field
    with pytest.raises(SSMCInputError) as ei:
        SP.input_values(_per_band(), bands3, [0.3, 0.2, 0.9])
    assert ei.value.field == "theta_bar_band_deg" and "one value per material" in str(ei.value)
