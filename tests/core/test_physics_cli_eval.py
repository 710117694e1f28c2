"""`python -m ssmc_addon eval`: JSON output, the issue's --params form, exit 2 on bad input."""
import json
import subprocess
import sys
from pathlib import Path

import pytest

from ssmc_addon.cli import main

pytestmark = pytest.mark.core
ROOT = Path(__file__).resolve().parents[2]
PARAMS = '{"w": [0.6, 0.3], "b0": 1.0, "h": 0.06, "xi": -0.3, "theta_bar": 0, "n": 1.5, "s": 5}'


def run(capsys, *argv):
    rc = main(["eval", *argv])
    out, err = capsys.readouterr()
    return rc, out, err


def test_params_geometries_json(capsys):
    rc, out, _ = run(capsys, "--params", PARAMS, "--geometry", "30,0,0", "--geometry", "60,45,180",
                     "--quantity", "reff")
    assert rc == 0
    d = json.loads(out)
    assert d["unit"] == "1" and d["quantity"] == "reff" and d["nbands"] == 2
    assert d["terms_included"] == ["diffuse", "specular"]
    g0, g1 = d["geometries"]
    assert abs(g0["g_deg"] - 30.0) < 1e-9 and abs(g1["g_deg"] - 105.0) < 1e-9
    for g in d["geometries"]:
        for k in ("diffuse", "specular", "thermal", "total"):
            assert len(g[k]) == 2
        assert all(abs(t - (a + b + c)) < 1e-15 for t, a, b, c in
                   zip(g["total"], g["diffuse"], g["specular"], g["thermal"]))


def test_reference_value_through_cli(capsys):
    # notes §2 Eq. 2 reference, exact H: (60, 45, 180; w 0.9, xi -0.3, h 0.05) -> 0.06839855
    rc, out, _ = run(capsys, "--params", '{"w": 0.9, "xi": -0.3, "h": 0.05}', "--geometry", "60,45,180")
    assert rc == 0 and abs(json.loads(out)["geometries"][0]["total"][0] - 0.06839855) < 1e-7
    rc, out, _ = run(capsys, "--params", '{"w": 0.9, "xi": -0.3, "h": 0.05}', "--geometry", "60,45,180",
                     "--h-function", "hapke1981")
    assert rc == 0 and abs(json.loads(out)["geometries"][0]["total"][0] - 0.06541493) < 1e-7


def test_geometry_file_radiance_thermal(tmp_path, capsys):
    f = tmp_path / "g.csv"
    f.write_text("i,e,psi\n30,0,0\n# comment\n45,60,90\n")
    rc, out, _ = run(capsys, "--params", '{"w": [0.5, 0.2], "h": 0.1}', "--geometry-file", str(f),
                     "--quantity", "radiance", "--irradiance", "1000,800", "--temperature", "300",
                     "--wavelength", "10,11")
    assert rc == 0
    d = json.loads(out)
    assert len(d["geometries"]) == 2 and d["unit"] == "W m^-2 sr^-1 um^-1"
    assert "thermal" in d["terms_included"] and d["geometries"][0]["thermal"][0] > 0


def test_code_resolves_through_library(capsys):
    rc, out, _ = run(capsys, "--code", "12", "--geometry", "30,0,0", "--wavelength", "0.55,0.86")
    assert rc == 0
    d = json.loads(out)
    assert d["material"]["code"] == 12 and d["nbands"] == 2


@pytest.mark.parametrize("argv,fragment", [
    (["--params", "{bad json", "--geometry", "30,0,0"], "--params"),
    (["--params", '{"w": 1.5, "h": 0.1}', "--geometry", "30,0,0"], "'w'"),
    (["--params", PARAMS, "--geometry", "30,95,0"], "e = 95"),
    (["--params", PARAMS, "--geometry", "30,0"], "3 numbers"),
    (["--params", PARAMS], "no geometry"),
    (["--params", PARAMS, "--geometry", "30,0,0", "--quantity", "radiance"], "--irradiance"),
    (["--params", PARAMS, "--geometry", "30,0,0", "--quantity", "radiance", "--irradiance", "1,2,3"], "3 irradiance"),
    (["--params", PARAMS, "--geometry", "30,0,0", "--temperature", "300"], "--quantity radiance"),
    (["--params", PARAMS, "--geometry", "30,0,0", "--quantity", "radiance", "--irradiance", "1",
      "--temperature", "300"], "--wavelength"),
    (["--code", "99999", "--geometry", "30,0,0"], "99999"),
    (["--params", "@/nonexistent/p.json", "--geometry", "30,0,0"], "/nonexistent/p.json"),
])
def test_bad_input_exits_2(capsys, argv, fragment):
    rc, out, err = run(capsys, *argv)
    assert rc == 2 and out == "" and fragment in err


def test_bad_geometry_file_names_row_and_column(tmp_path, capsys):
    f = tmp_path / "g.csv"
    f.write_text("i,e,psi\n30,0,0\n30,abc,0\n")
    rc, _, err = run(capsys, "--params", PARAMS, "--geometry-file", str(f))
    assert rc == 2 and str(f) in err and "row 3" in err and "'e'" in err
    f.write_text("i,psi\n30,0\n")
    rc, _, err = run(capsys, "--params", PARAMS, "--geometry-file", str(f))
    assert rc == 2 and "missing column 'e'" in err


def test_module_entry_point():
    res = subprocess.run([sys.executable, "-m", "ssmc_addon", "eval", "--params", PARAMS, "--geometry", "30,0,0",
                          "--indent", "0"], cwd=ROOT, capture_output=True, text=True)
    assert res.returncode == 0 and json.loads(res.stdout)["nbands"] == 2


def test_code_thermal_uses_entry_wavelengths(capsys):
    # without --wavelength the entry's own samples are the bands: the thermal term uses them
    rc, out, _ = run(capsys, "--code", "12", "--geometry", "0,0,0", "--quantity", "radiance",
                     "--irradiance", "0", "--temperature", "300")
    assert rc == 0
    d = json.loads(out)
    assert d["wavelength_um"] == d["material"]["wavelength_um"] and len(d["wavelength_um"]) == d["nbands"]
    assert all(t > 0 for t in d["geometries"][0]["thermal"])


def test_repeated_band_options_accumulate(capsys):
    """`--wavelength A --wavelength B` means two bands, like `--wavelength A,B` (never the last only)."""
    outs = []
    for argv in (["--wavelength", "0.55", "--wavelength", "0.85"], ["--wavelength", "0.55,0.85"]):
        rc, out, _ = run(capsys, "--code", "4", "--geometry", "30,0,0", "--quantity", "reff", *argv)
        assert rc == 0
        outs.append(json.loads(out))
    assert outs[0]["nbands"] == 2 and outs[0]["material"]["bands"]["center_um"] == [0.55, 0.85]
    assert outs[0]["geometries"] == outs[1]["geometries"]
