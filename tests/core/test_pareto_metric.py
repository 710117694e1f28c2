"""core.render.pareto (issue #14): the error metric on a case with a known answer -- the flat-plane
calibration -- and the Pareto front; core.render.methodchoice: the cheapest rung within the accuracy, the
bounds table parsed and checked (never executed).

Known answer: a flat plane lit at incidence i and seen at emission e. The Lambertian rung (albedo
A = r_h(mu0), core.render.pareto.lambert_shade) renders L = A J mu0 / pi; the exact model L = J r(i, e, psi)
(core.physics.hapke.evaluate). So the metric must give |A mu0 / (pi r) - 1| in every pixel and band --
median, p99 and max equal to it -- and exactly 0 for the exact model against itself."""
import json
import math

import numpy as np
import pytest

from ssmc_addon.core.physics import hapke
from ssmc_addon.core.render import methodchoice, pareto
from ssmc_addon.core.render.deferred import Buffers
from ssmc_addon.core.physics.geometry import geometry_from_angles
from ssmc_addon.core.physics.params import HapkeParams
from ssmc_addon.errors import SSMCInputError

J = np.array([1500.0, 1700.0, 900.0])


def _flat(i_deg, k=2, n=4):
    mu0 = math.cos(math.radians(i_deg))
    shape = (n * k, n * k)
    return Buffers(normal=np.broadcast_to([0.0, 0.0, 1.0], shape + (3,)).copy(), position=np.zeros(shape + (3,)),
                   code=np.full(shape, 7), sun=np.full(shape, mu0), alpha=np.ones(shape), k=k), mu0


@pytest.mark.parametrize("i,e,psi", [(30.0, 0.0, 0.0), (60.0, 40.0, 150.0), (10.0, 70.0, 0.0)])
def test_pareto_metric_flat_plane_known_answer(i, e, psi):
    p = HapkeParams.from_dict(dict(w=[0.3, 0.6, 0.9], h=0.06, xi=-0.2, theta_bar=15), nbands=3)
    buf, mu0 = _flat(i)
    geom = geometry_from_angles(np.array(i), np.array(e), np.array(psi))
    exact = np.asarray(hapke.evaluate(p, geom, quantity="radiance", irradiance=J).total).reshape(3)
    ref = np.broadcast_to(exact, (4, 4, 3))
    a = pareto.lambert_albedo(p, mu0)
    lam = pareto.lambert_shade(buf, {7: a}, direct=J, sky=np.zeros(3))
    np.testing.assert_allclose(lam, np.broadcast_to(a * J * mu0 / math.pi, (4, 4, 3)), rtol=1e-12)
    st = pareto.error_stats(lam, ref, J, np.ones((4, 4), bool))
    want = np.abs(a * mu0 / (math.pi * np.asarray(hapke.evaluate(p, geom).total).reshape(3)) - 1.0)
    for key in ("median", "p99", "max"):
        np.testing.assert_allclose(st[key], want, rtol=1e-9)
    assert st["pixels"] == 16
    assert pareto.error_stats(ref, ref, J, np.ones((4, 4), bool))["max"] == [0.0, 0.0, 0.0]


def test_pareto_metric_floor_and_nonfinite():
    ref = np.zeros((2, 2, 1))
    img = np.full((2, 2, 1), 1e-6 * 1000.0 / math.pi)       # exactly the floor: relative error 1
    assert pareto.error_stats(img, ref, [1000.0], np.ones((2, 2), bool))["max"] == pytest.approx([1.0])
    img[0, 0, 0] = np.nan
    assert pareto.error_stats(img, ref, [1000.0], np.ones((2, 2), bool))["max"] == [math.inf]


def test_pareto_front_marks_the_non_dominated_points():
    t = [1.0, 2.0, 3.0, 0.5, 2.5]
    e = [0.1, 0.05, 0.2, 0.3, 0.01]
    assert pareto.pareto_front(t, e) == [3, 0, 1, 4]


def test_pareto_pixel_classes():
    buf, _ = _flat(30.0, k=2, n=3)
    buf.code[0, 1] = 8                   # pixel (0, 0) mixes two codes: an edge
    buf.sun[5, 5] = 0.0                  # pixel (2, 2): lit and shadowed samples
    buf.alpha[2, 3] = 0.0                # pixel (1, 1): partly covered
    c = pareto.pixel_classes(buf)
    assert c["edge"][0, 0] and c["edge"][1, 1] and c["shadow_boundary"][2, 2]
    assert c["interior"].sum() == 9 - 3


def _table(rows):
    return {"format": "ssmc-method-bounds/1", "rungs": [
        {"rung": n, "p99": p, "max": 2 * p, "time_ratio": t,
         "settings": {"method": m, "shader_method": "svm", "h_function": "exact", "prune_tolerance": 0.001,
                      "mesh": 1, "samples": 4}} for n, m, p, t in rows]}


TABLE = _table([("cheap", "lambert", 0.3, 0.5), ("mid", "deferred", 0.05, 1.0), ("exact", "deferred", 1e-3, 4.0),
                ("shader", "passes", 2e-3, 9.0)])


def test_methodchoice_starting_guess_is_the_cheapest_deferred_rung_within_accuracy(tmp_path):
    cond = {"max_bounces": 0, "projection": "orthographic", "view_zenith_deg": 0.0, "sun_elevation_deg": 40.0,
            "codes": [4]}
    t = json.loads(json.dumps(TABLE))
    for r in t["rungs"]:
        r["conditions"] = {"max_bounces": [0], "projection": ["orthographic"], "view_zenith_deg": [0, 30],
                           "sun_elevation_deg": [10, 60], "codes": [4]}
    f = tmp_path / "t.json"
    f.write_text(json.dumps(t))
    pick = lambda acc: methodchoice.starting_guess(acc, cond, t, path=f)
    # the Lambertian and per-pass rungs are never a start (no run-time estimate for them)
    assert pick(0.5).rung == "mid" and pick(0.1).rung == "mid" and pick(0.01).rung == "exact"
    assert pick(1e-4).rung is None and "no deferred rung" in pick(1e-4).why
    assert json.loads(json.dumps(pick(0.1).record()))["table_sha256"] == methodchoice.table_sha256(f)


def test_methodchoice_bounds_table_is_checked(tmp_path):
    assert methodchoice.load_bounds()["rungs"]          # the committed table parses
    bad = _table([("x", "deferred", 0.1, 1.0)])
    bad["rungs"][0]["settings"]["mesh"] = 3
    f = tmp_path / "b.json"
    f.write_text(json.dumps(bad))
    with pytest.raises(SSMCInputError) as ex:
        methodchoice.load_bounds(f)
    assert ex.value.field == "settings.mesh" and "rungs[0] x" in ex.value.entry
    f.write_text('{"format": "ssmc-method-bounds/1", "rungs": [{"rung": "y", "p99": "nan"}]}')
    with pytest.raises(SSMCInputError) as ex:
        methodchoice.load_bounds(f)
    assert ex.value.field == "p99"


@pytest.mark.parametrize("bad", [0.0, -0.1, 1.5, "0.01", True])
def test_scene_accuracy_key_is_checked(bad):
    from ssmc_addon.core.files.paths import SCENES_DIR
    from ssmc_addon.core.render.scene import load_scene
    with pytest.raises(SSMCInputError) as ex:
        load_scene(SCENES_DIR / "calibration_flat.toml", overrides={"render": {"accuracy": bad}})
    assert ex.value.field == "accuracy" and ex.value.entry == "[render]"


def test_scene_accuracy_unset_keeps_the_hash_and_set_changes_it():
    """Unset, the key is left out of the hashed document (scenes hash as before the key existed)."""
    import hashlib

    from ssmc_addon.core.render import scene as S
    from ssmc_addon.core.files.paths import SCENES_DIR
    a = S.load_scene(SCENES_DIR / "calibration_flat.toml")
    b = S.load_scene(SCENES_DIR / "calibration_flat.toml", overrides={"render": {"accuracy": 0.05}})
    assert a["render"]["accuracy"] is None and b["render"]["accuracy"] == 0.05
    assert a.hash != b.hash
    d = a.to_dict()
    del d["render"]["accuracy"]
    old = S.Scene(path=a.path, data=d, file_hashes=a.file_hashes)
    assert old.hash == a.hash
