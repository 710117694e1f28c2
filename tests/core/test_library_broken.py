"""The catalogue of broken library files (tests/core/data/library_broken/): each one gives exit 2
from `library validate` and a one-line message naming the file, the entry (SSMC code) and the field."""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from ssmc_addon.cli import main

ROOT = Path(__file__).resolve().parents[2]
BROKEN = Path(__file__).resolve().parent / "data" / "library_broken"
VALID = Path(__file__).resolve().parent / "data" / "library_valid"

# file -> (entry as printed, field as printed, words of the message)
CATALOGUE = {
    "01_w_above_one.toml": ("7001", "params.w", "out of bounds (0 <= w <= 1)"),
    "02_w_negative_in_table.toml": ("7002", "params.w.value[3]", "out of bounds"),
    "03_xi_at_limit.toml": ("7003", "params.xi", "|xi| < 1"),
    "04_h_zero.toml": ("7004", "params.h", "h > 0"),
    "05_n_below_one.toml": ("7005", "params.n", "1 <= n <= 10"),
    "06_s_negative.toml": ("7006", "params.s", "0 <= s <= 1e+12"),
    "07_theta_bar_90.toml": ("7007", "params.theta_bar_deg", "0 <= theta_bar_deg <= 60"),
    "08_missing_name.toml": ("7008", "name", "missing required key"),
    "09_missing_provenance_h.toml": ("7009", "provenance.h", "missing provenance"),
    "10_nominal_without_reasoning.toml": ("7010", "provenance.xi.reasoning", "reasoning"),
    "11_unknown_key.toml": ("7011", "params.albedo", "unknown key"),
    "12_code_wrong_type.toml": ("'seven'", "code", "must be an integer"),
    "13_h_wrong_type.toml": ("7013", "params.h", "must be a number"),
    "14_unsorted_spectrum.toml": ("7014", "params.w.wavelength_um[2]", "strictly increasing"),
    "15_wavelength_in_nm.toml": ("7015", "params.w.wavelength_um[0]", "micrometres"),
    "16_table_length_mismatch.toml": ("7016", "params.w.value", "5 values for 6 wavelengths"),
    "17_malformed_toml.toml": ("7017", "h", "malformed TOML at line 7"),
    "18_empty.toml": ("?", "(file)", "empty file"),
    "19_binary_garbage.toml": ("?", "(file)", "binary data"),
    "20_unknown_class.toml": ("7020", "class", "unknown class"),
    "21_schema_version_2.toml": ("7021", "schema_version", "unsupported schema version 2"),
    "22_nan_value.toml": ("7022", "params.h", "finite"),
    "23_code_out_of_range.toml": ("40000", "code", "out of range 1..32767"),
    "24_phase_mismatch.toml": ("7024", "params.b", "does not belong to phase"),
    "25_s_without_n.toml": ("7025", "params.n", "needs the refractive index"),
    "26_theta_bar_beyond_physics.toml": ("7026", "params.theta_bar_deg", "0 <= theta_bar_deg <= 60"),
    "27_not_utf8.toml": ("7027", "(file)", "not UTF-8"),
    "28_duplicate_key.toml": ("7028", "h", "malformed TOML at line 8"),
    "29_provenance_for_unset_param.toml": ("7029", "provenance.b0", "does not set"),
    "30_shadows_bundled_code.toml": ("1", "code", "shadows the bundled entry"),
    "31_duplicate_code": ("7031", "code", "duplicate code 7031"),
}


def test_catalogue_is_complete_and_large_enough():
    on_disk = {p.name for p in BROKEN.iterdir() if not p.name.startswith((".", "README"))}
    assert on_disk == set(CATALOGUE)
    assert len(CATALOGUE) >= 15


def test_the_unbroken_fixture_is_valid(capsys):
    # the catalogue's files are one-edit mutations of this fixture: it must itself pass
    assert main(["library", "validate", str(VALID)]) == 0
    assert "OK: 1 entries" in capsys.readouterr().out


@pytest.mark.parametrize("name", sorted(CATALOGUE))
def test_broken_file_exit_2_names_file_entry_field(name, capsys):
    entry, field, words = CATALOGUE[name]
    path = BROKEN / name
    rc = main(["library", "validate", str(path)])
    err = capsys.readouterr().err
    assert rc == 2
    first = err.splitlines()[0]
    assert str(path) in first  # the file (for the directory case: the file inside it)
    assert f"entry {entry}:" in first
    assert f"field '{field}'" in first
    assert words in first


def test_real_exit_status_of_the_command(tmp_path):
    """The process exit status, not only main()'s return value."""
    r = subprocess.run([sys.executable, "-m", "ssmc_addon", "library", "validate",
                        str(BROKEN / "03_xi_at_limit.toml")], cwd=ROOT, capture_output=True, text=True)
    assert r.returncode == 2
    assert "field 'params.xi'" in r.stderr
    r = subprocess.run([sys.executable, "-m", "ssmc_addon", "library", "validate"], cwd=ROOT,
                       capture_output=True, text=True, env={"PATH": "/usr/bin:/bin"})
    assert r.returncode == 0, r.stderr
    assert "OK: " in r.stdout


def test_validate_reports_every_problem_at_once(capsys):
    files = [str(BROKEN / n) for n in ("03_xi_at_limit.toml", "04_h_zero.toml", "18_empty.toml")]
    assert main(["library", "validate", *files]) == 2
    err = capsys.readouterr().err
    assert err.count("error:") == 3


def test_load_library_raises_first_error_with_count(tmp_path):
    from ssmc_addon.core.materials.library import load_library
    from ssmc_addon.errors import SSMCInputError
    with pytest.raises(SSMCInputError) as ei:
        load_library([BROKEN], include_bundled=False, env=False)
    assert "more problem(s)" in str(ei.value)


def test_validate_json_output(capsys):
    import json
    assert main(["library", "validate", "--json", str(BROKEN / "05_n_below_one.toml")]) == 2
    out = json.loads(capsys.readouterr().out)
    assert out["ok"] is False and out["errors"][0]["field"] == "params.n" and out["errors"][0]["entry"] == 7005
    assert main(["library", "validate", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["entries"] >= 16
