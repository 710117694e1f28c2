"""HapkeParams: validation names parameter, value and bound; from_dict accepts the --params JSON form."""
import json

import numpy as np
import pytest

from ssmc_addon.core.physics.params import HapkeParams
from ssmc_addon.errors import SSMCInputError

pytestmark = pytest.mark.core


def test_from_dict_issue_example():
    d = json.loads('{"w": [0.6, 0.3], "b0": 1.0, "h": 0.06, "xi": -0.3, "theta_bar": 0, "n": 1.5, "s": 5}')
    p = HapkeParams.from_dict(d)
    assert p.nbands == 2 and p.w.tolist() == [0.6, 0.3] and p.b0.tolist() == [1.0, 1.0]
    assert p.phase == "hg1" and p.xi.tolist() == [-0.3, -0.3] and p.s == 5.0 and p.theta_bar_deg == 0.0
    assert HapkeParams.from_dict(p.to_dict()) == p
    with pytest.raises(ValueError):
        p.w[0] = 0.1  # read-only arrays: the dataclass is really frozen


def test_scalar_w_with_nbands_and_defaults():
    p = HapkeParams.from_dict({"w": 0.4, "h": 0.1}, nbands=3)
    assert p.w.tolist() == [0.4] * 3
    np.testing.assert_allclose(p.b0_effective, np.exp(-0.2))   # paper default exp(-w/2)
    assert p.s is None and p.temperature_k is None and p.specular_norm == "paper"
    q = HapkeParams.from_dict({"w": [0.2, 0.3], "h": 0.1, "b": 0.3, "c": 0.5, "temperature": 300})
    assert q.phase == "dhg" and q.temperature_k == 300.0


@pytest.mark.parametrize("d,field,fragment", [
    ({"w": 1.2, "h": 0.1}, "w", "1.2"),
    ({"w": [0.5, -0.1], "h": 0.1}, "w", "w[1]"),
    ({"w": 0.5, "h": -1}, "h", ">= 0.0"),
    ({"w": 0.5, "h": 0.1, "xi": 1.0}, "xi", "< 1.0"),
    ({"w": 0.5, "h": 0.1, "theta_bar": 75}, "theta_bar", "<= 60.0"),
    ({"w": 0.5, "h": 0.1, "n": 0.9}, "n", ">= 1.0"),
    ({"w": 0.5, "h": 0.1, "s": float("nan")}, "s", "finite"),
    ({"w": 0.5, "h": 0.1, "s": 1e13}, "s", "<= 1000000000000.0"),
    ({"w": 0.5, "h": 0.1, "temperature": 0}, "temperature", "> 0.0"),
    ({"w": 0.5, "h": 0.1, "b": 0.3}, "c", "both b and c"),
    ({"w": 0.5, "h": 0.1, "xi": 0.1, "b": 0.3, "c": 0.1}, "xi", "not both"),
    ({"w": 0.5, "h": 0.1, "wat": 1}, "wat", "unknown"),
    ({"h": 0.1}, "w", "missing"),
    ({"w": 0.5}, "h", "missing"),
    ({"w": "0.5", "h": 0.1}, "w", "number"),
    ({"w": [0.5, 0.4], "h": 0.1, "b0": [1, 2, 3]}, "b0", "3 values"),
    ({"w": 0.5, "h": 0.1, "specular_norm": "unit"}, "specular_norm", "paper"),
])
def test_validation_names_field_value_bound(d, field, fragment):
    with pytest.raises(SSMCInputError) as ei:
        HapkeParams.from_dict(d, file="x.json", entry=7)
    err = ei.value
    assert err.field == field and fragment in str(err) and "x.json" in str(err) and err.entry == 7


def test_nbands_mismatch():
    with pytest.raises(SSMCInputError, match="3 bands"):
        HapkeParams.from_dict({"w": [0.1, 0.2], "h": 0.1}, nbands=3)
