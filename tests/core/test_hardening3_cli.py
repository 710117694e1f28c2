"""Issue #25 ("Hardening, third round"), the command-line items of eval, realtime and fit: each bad
input exits 2 with one line naming the file, entry and field, prints nothing on stdout and writes
nothing; every JSON the commands print is RFC 8259 JSON (no NaN / Infinity).

Item 11: NaN / Infinity in JSON output. Item 12: one invalid library file blocks every code, the
same folder twice shadows itself. Item 17 (fit, realtime): a 1e308 CSV value, --fix with --bound,
realtime --i-min above every radiance."""
from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path

import pytest

from ssmc_addon.cli import main
from ssmc_addon.errors import SSMCInputError

pytestmark = pytest.mark.core
ROOT = Path(__file__).resolve().parents[2]
LIBRARY = ROOT / "materials_library"
BROKEN = Path(__file__).resolve().parent / "data" / "library_broken"
GONIO = ROOT.parent / "shared" / "data" / "gonio"
SP2 = GONIO / "sp2_run1_dry_i40_extract.csv"


def _strict_json(text):
    """json.loads that refuses NaN, Infinity and -Infinity (RFC 8259 has no such numbers)."""
    def refuse(name):
        raise ValueError(f"non-RFC 8259 JSON constant {name}")
    return json.loads(text, parse_constant=refuse)


def _run(capsys, *argv):
    rc = main(list(argv))
    out, err = capsys.readouterr()
    return rc, out, err


def _one_line_error(rc, out, err, *words):
    assert rc == 2, (rc, err)
    assert out == "", "nothing may be printed on stdout for bad input"
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    for w in words:
        assert w in lines[0], (w, lines[0])
    return lines[0]


def _snapshot(folder: Path) -> dict:
    return {str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest() if p.is_file() else "dir"
            for p in sorted(folder.rglob("*"))}


# ---------------------------------------------------------------------------- item 11
def test_realtime_gamma_1e308_json_exit_2_names_gamma(capsys):
    rc, out, err = _run(capsys, "realtime", "4", "--gamma", "1e308", "--json")
    _one_line_error(rc, out, err, "'--gamma'", "1e+308", "<= 10")


def test_realtime_json_is_rfc8259_at_the_largest_gamma(capsys):
    rc, out, err = _run(capsys, "realtime", "4", "--gamma", "10", "--json")
    assert rc == 0, err
    r = _strict_json(out)
    assert r["gamma_step"]["gamma"] == 10.0


@pytest.mark.parametrize("how", ["--temperature", "--params", "@file"])
def test_eval_temperature_1e308_exit_2_names_the_temperature(capsys, tmp_path, how):
    geo = ["--geometry", "30,0,0", "--quantity", "radiance", "--irradiance", "1", "--wavelength", "0.5"]
    params = {"w": 0.5, "h": 0.1}
    if how == "--temperature":
        argv = ["eval", "--params", json.dumps(params), "--temperature", "1e308", *geo]
        words = ("'--temperature'",)
    else:
        params["temperature"] = 1e308
        if how == "--params":
            argv = ["eval", "--params", json.dumps(params), *geo]
            words = ("'--params'",)
        else:
            f = tmp_path / "p.json"
            f.write_text(json.dumps(params))
            argv = ["eval", "--params", f"@{f}", *geo]
            words = (str(f), "'temperature'")
    before = _snapshot(tmp_path)
    rc, out, err = _run(capsys, *argv)
    _one_line_error(rc, out, err, *words, "overflows")
    assert _snapshot(tmp_path) == before


def test_eval_huge_irradiance_overflow_exit_2_names_irradiance(capsys):
    # a normalised s = 1000 lobe at its mirror geometry: r ~ 1e3 sr^-1, J r overflows
    lobe = '{"w": 0.1, "h": 0.1, "s": 1000, "specular_norm": "normalised"}'
    rc, out, err = _run(capsys, "eval", "--params", lobe, "--geometry", "0,0,0",
                        "--quantity", "radiance", "--irradiance", "1.7e308")
    _one_line_error(rc, out, err, "'--irradiance'", "overflow")


def test_eval_thermal_output_is_rfc8259(capsys):
    rc, out, err = _run(capsys, "eval", "--params", '{"w": 0.5, "h": 0.1}', "--geometry", "30,0,0",
                        "--quantity", "radiance", "--irradiance", "1", "--temperature", "9000",
                        "--wavelength", "0.5")
    assert rc == 0, err
    assert _strict_json(out)["geometries"][0]["thermal"][0] > 0


# ---------------------------------------------------------------------------- item 12
def _entry(tmp: Path, code: int, name: str) -> Path:
    """A copy of bundled entry 4 (garden dirt) under another code and name."""
    text = (LIBRARY / "00004_garden_dirt.toml").read_text()
    assert "code = 4\n" in text and 'name = "Garden dirt"' in text
    text = text.replace("code = 4\n", f"code = {code}\n").replace('name = "Garden dirt"', f'name = "{name}"')
    p = tmp / f"{code:05d}_{name.lower().replace(' ', '_')}.toml"
    p.write_text(text)
    return p


@pytest.fixture
def lib_dir(tmp_path, monkeypatch):
    d = tmp_path / "lib"
    d.mkdir()
    good = _entry(d, 952, "Good copy")
    from ssmc_addon.core.materials.library import read_entry_file
    assert read_entry_file(good)[1] == []
    bad = d / "00951_bad_copy.toml"
    bad.write_text((BROKEN / "01_w_above_one.toml").read_text().replace("code = 7001", "code = 951"))
    assert read_entry_file(bad)[1][0].field == "params.w"
    monkeypatch.setenv("SSMC_LIBRARY_PATH", str(d))
    return d


def test_eval_one_invalid_file_blocks_only_its_code(capsys, lib_dir):
    before = _snapshot(lib_dir)
    rc, out, err = _run(capsys, "eval", "--code", "952", "--geometry", "30,0,0")
    assert rc == 0, err
    assert _strict_json(out)["material"]["code"] == 952
    rc, out, err = _run(capsys, "eval", "--code", "4", "--geometry", "30,0,0")   # bundled codes too
    assert rc == 0, err
    rc, out, err = _run(capsys, "eval", "--code", "951", "--geometry", "30,0,0")
    line = _one_line_error(rc, out, err, "00951_bad_copy.toml", "entry 951", "'params.w'")
    assert "952" not in line
    assert _snapshot(lib_dir) == before


def test_realtime_one_invalid_file_blocks_only_its_code(capsys, lib_dir):
    rc, out, err = _run(capsys, "realtime", "952", "--json")
    assert rc == 0, err
    assert _strict_json(out)["code"] == 952
    rc, out, err = _run(capsys, "realtime", "951")
    _one_line_error(rc, out, err, "00951_bad_copy.toml", "entry 951", "'params.w'")


def test_asking_for_952_never_reports_951(capsys, tmp_path, monkeypatch):
    # the issue's report: 951 is invalid, 952 is not defined at all -> "unknown code 952", not 951's error
    d = tmp_path / "lib"
    d.mkdir()
    (d / "00951_bad.toml").write_text((BROKEN / "01_w_above_one.toml").read_text().replace("code = 7001", "code = 951"))
    (d / "empty.toml").write_text("")
    monkeypatch.setenv("SSMC_LIBRARY_PATH", str(d))
    rc, out, err = _run(capsys, "eval", "--code", "952", "--geometry", "30,0,0")
    line = _one_line_error(rc, out, err, "unknown SSMC code 952", "empty.toml")
    assert "951" not in line.split("known:")[0]


def test_same_folder_in_env_and_path_is_one_layer(capsys, lib_dir, tmp_path, monkeypatch):
    (lib_dir / "00951_bad_copy.toml").unlink()
    link = tmp_path / "link"
    os.symlink(lib_dir, link)
    for env in (str(lib_dir), str(link), os.pathsep.join([str(lib_dir), str(lib_dir)])):
        monkeypatch.setenv("SSMC_LIBRARY_PATH", env)
        for path in (str(lib_dir), str(link)):
            rc, out, err = _run(capsys, "library", "list", "--path", path)
            assert rc == 0, (env, path, err)
            assert "shadows" not in err and "952" in out
    from ssmc_addon.core.materials.library import library_layers
    layers = library_layers([lib_dir], include_bundled=True, env=True)
    assert [n for n, _ in layers] == ["user", "bundled"]
    monkeypatch.setenv("SSMC_LIBRARY_PATH", str(LIBRARY))    # the bundled folder named again
    from ssmc_addon.core.materials.library import load_library
    assert 4 in load_library()


# ---------------------------------------------------------------------------- item 17: fit
def _fit_out(tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    return out


@pytest.mark.skipif(not SP2.is_file(), reason="needs ../shared/data/gonio")
def test_fit_csv_value_1e308_names_line_and_column(capsys, tmp_path):
    lines = SP2.read_text().splitlines()
    header = lines[0].split(",")
    cells = lines[3].split(",")
    col = header.index("BRF_650nm")
    cells[col] = "1e308"
    lines[3] = ",".join(cells)
    csv = tmp_path / "m.csv"
    csv.write_text("\n".join(lines) + "\n")
    out = _fit_out(tmp_path)
    before = _snapshot(tmp_path)
    rc, o, err = _run(capsys, "fit", str(csv), "--code", "9301", "--name", "x", "--out", str(out))
    _one_line_error(rc, o, err, str(csv), "entry line 4", "'BRF_650nm'", "1e+308")
    assert "converge" not in err
    assert _snapshot(tmp_path) == before


def test_fit_long_layout_value_1e308_names_line_and_column(tmp_path):
    from ssmc_addon.core.fit.measurements import read_measurements
    csv = tmp_path / "long.csv"
    csv.write_text("# quantity: reff\ni_deg,e_deg,psi_deg,band,value\n30,0,0,red,0.3\n30,20,0,red,0.31\n"
                   "30,40,0,red,1e308\n30,60,0,red,0.35\n")
    with pytest.raises(SSMCInputError) as ei:
        read_measurements(csv)
    assert ei.value.file == str(csv) and ei.value.entry == "line 5" and ei.value.field.startswith("value")


def test_fit_csv_largest_plausible_value_is_kept(tmp_path):
    # the limit refuses nothing a surface can give: a grazing glint of REFF 3e8 reads fine
    from ssmc_addon.core.fit.measurements import MAX_VALUE_REFF, read_measurements
    assert MAX_VALUE_REFF == 1e12
    csv = tmp_path / "glint.csv"
    csv.write_text("# quantity: reff\ni_deg,e_deg,psi_deg,band,value\n30,0,0,red,0.3\n30,20,0,red,0.31\n"
                   "89.99,89.99,180,red,3.1e8\n30,60,0,red,0.35\n")
    assert read_measurements(csv).values.max() == 3.1e8


@pytest.mark.skipif(not SP2.is_file(), reason="needs ../shared/data/gonio")
def test_fit_fix_and_bound_same_parameter_exit_2_names_both(capsys, tmp_path):
    out = _fit_out(tmp_path)
    before = _snapshot(tmp_path)
    rc, o, err = _run(capsys, "fit", str(SP2), "--code", "9301", "--name", "x", "--out", str(out),
                      "--fix", "h=0.06", "--bound", "h=0.01,0.1")
    _one_line_error(rc, o, err, "--fix h=0.06", "--bound h=0.01,0.1", "'h'")
    assert _snapshot(tmp_path) == before


def test_fit_settings_fix_and_bound_same_parameter():
    from ssmc_addon.core.fit.fit_model import FitSettings
    with pytest.raises(SSMCInputError) as ei:
        FitSettings(fixed=(("xi", 0.1),), bounds=(("xi", -0.5, 0.5),)).validate()
    assert ei.value.field == "fixed, bounds" and "'xi'" in ei.value.message
    FitSettings(fixed=(("xi", 0.1),), bounds=(("h", 0.01, 0.1),)).validate()   # different ones: fine


# ---------------------------------------------------------------------------- item 17: realtime
def test_realtime_i_min_above_every_radiance_is_not_a_black_surface(capsys):
    rc, out, err = _run(capsys, "realtime", "1", "--i-min", "1e9")
    line = _one_line_error(rc, out, err, "'--i-min'", "entry 1", "largest radiance")
    assert "black" not in line


def test_realtime_black_body_is_still_a_black_surface(capsys):
    rc, out, err = _run(capsys, "realtime", "904")
    assert rc == 0, err
    assert "a black surface" in out
